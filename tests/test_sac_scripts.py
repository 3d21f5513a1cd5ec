"""Smoke, logging, checkpoint, determinism and CLI tests of the three SAC-family scripts
(SPEC sections 1, 3, 4 and 5): every run reaches the burst of updates and the per-step updates,
and the tests check the numbers they log, not only that they exit."""

from __future__ import annotations

import ast
import io
import json
import math
import re
import sys

import numpy as np
import pytest
import torch
from conftest import (
    CONFIGS,
    DBC,
    DEEPS,
    EVAL_EPISODES,
    EVAL_FREQUENCY,
    EXPECTED_UPDATES,
    LEARNING_STARTS,
    LOG_FREQUENCY,
    NOISE,
    OBS_DIM,
    SAC,
    SCRIPTS,
    SMALL_MODEL,
    SMOKE,
    TOTAL_STEPS,
    args_docstrings,
    assert_target_copies_moved,
    help_text,
    read_scalars,
    read_tensor_tags,
    run_cli,
    run_in_process,
    squash,
)

import dbc_sac
import deeps_sac
import envs
import sac_continuous_cartpole

MODULES = {SAC: sac_continuous_cartpole, DBC: dbc_sac, DEEPS: deeps_sac}

COMMON_TAGS = {
    "charts/episodic_return",
    "charts/episodic_length",
    "charts/SPS",
    "charts/latent_norm",
    "losses/qf1_loss",
    "losses/qf2_loss",
    "losses/actor_loss",
    "losses/alpha_loss",
    "eval/episodic_return",
}
# The metric's diagnostics (issue on DeePS's metric): each term's gradient norm on phi, and the
# batch means of the learned distance, its target and the policy or reward distance.
DIAGNOSTIC_TAGS = {
    DBC: {
        *(f"grad_norms/{t}" for t in ("rl_loss", "bisim_loss", "transition_loss", "reward_loss")),
        *(f"metric/{t}" for t in ("learned_distance", "target", "reward_distance")),
        "metric/embedding_std",
    },
    DEEPS: {
        *(f"grad_norms/{t}" for t in ("rl_loss", "deeps_loss", "transition_loss")),
        *(f"metric/{t}" for t in ("learned_distance", "target", "policy_distance")),
        "metric/embedding_std",
        "metric/predicted_next_distance",
        "metric/observed_next_distance",
    },
}
SCRIPT_TAGS = {
    SAC: set(),
    DBC: {"losses/bisim_loss", "losses/transition_loss", "losses/reward_loss"}
    | DIAGNOSTIC_TAGS[DBC],
    DEEPS: {"losses/deeps_loss", "losses/transition_loss"} | DIAGNOSTIC_TAGS[DEEPS],
}
SCRIPT_LOSSES = {
    SAC: {"qf1_loss", "qf2_loss", "actor_loss", "alpha_loss"},
    DBC: {
        "qf1_loss",
        "qf2_loss",
        "actor_loss",
        "alpha_loss",
        "bisim_loss",
        "transition_loss",
        "reward_loss",
    },
    DEEPS: {"qf1_loss", "qf2_loss", "actor_loss", "alpha_loss", "deeps_loss", "transition_loss"},
}
SCRIPT_NETWORKS = {
    SAC: {"encoder", "qf1", "qf2", "actor"},
    DBC: {"encoder", "qf1", "qf2", "actor", "transition_model", "reward_decoder"},
    DEEPS: {"encoder", "qf1", "qf2", "actor", "transition_model", "projection"},
}
# Radius of the latent ball under --latent-constraint normalize (SPEC 4 and 5).
BALL_RADIUS = {DBC: 0.5 / (1 - 0.99), DEEPS: math.sqrt(50)}


def flag_value(config: str, flag: str) -> str | None:
    flags = CONFIGS[config][1]
    return flags[flags.index(flag) + 1] if flag in flags else None


# ---------------------------------------------------------------------------------------------
# Smoke: summary.json, TensorBoard scalars, checkpoint, replay buffer
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("config", CONFIGS)
def test_summary_metrics(tiny_runs, config):
    script = CONFIGS[config][0]
    summary = tiny_runs(config, *SMOKE).summary
    metrics = summary["metrics"]
    assert metrics["num_updates"] == EXPECTED_UPDATES == 300
    assert [step for step, _ in summary["eval_curve"]] == [EVAL_FREQUENCY, TOTAL_STEPS]
    assert math.isfinite(metrics["final_eval_return"])
    assert metrics["final_eval_return"] == summary["eval_curve"][-1][1]
    assert metrics["best_eval_return"] == max(v for _, v in summary["eval_curve"])
    assert summary["sps"] == pytest.approx(TOTAL_STEPS / summary["wall_time"])
    assert summary["code_version"] == MODULES[script].code_version()  # what ran
    for name in SCRIPT_LOSSES[script]:
        assert math.isfinite(metrics[f"final_{name}"]), name
    assert summary["args"]["noise"] == NOISE
    assert summary["args"]["total_timesteps"] == TOTAL_STEPS
    if script != SAC:
        assert summary["args"]["latent_constraint"] == flag_value(config, "--latent-constraint")
        assert summary["args"]["intrinsic_reward"] == ("--intrinsic-reward" in CONFIGS[config][1])


@pytest.mark.parametrize("config", CONFIGS)
def test_eval_returns_are_env_returns(tiny_runs, config):
    """The eval env pays 1 per step (dense reward, the terminating step too): every episode's
    return is its length, so the mean over the episodes times their number is an integer -- an
    intrinsic bonus leaking into evaluation would break this."""
    for _, value in tiny_runs(config, *SMOKE).summary["eval_curve"]:
        total = value * EVAL_EPISODES
        assert total == pytest.approx(round(total), abs=1e-9)


@pytest.mark.parametrize("config", CONFIGS)
def test_tensorboard_scalars(tiny_runs, config):
    script, flags = CONFIGS[config]
    run = tiny_runs(config, *SMOKE)
    scalars = run.scalars
    expected = COMMON_TAGS | SCRIPT_TAGS[script]
    if "--intrinsic-reward" in flags:
        expected.add("charts/intrinsic_reward")
    assert expected <= set(scalars), expected - set(scalars)
    if "--intrinsic-reward" not in flags:
        assert "charts/intrinsic_reward" not in scalars

    # Losses every LOG_FREQUENCY updates: 10 logs during the burst at step LEARNING_STARTS,
    # then one every LOG_FREQUENCY steps.
    burst_logs = [LEARNING_STARTS] * (LEARNING_STARTS // LOG_FREQUENCY)
    later_logs = list(range(LEARNING_STARTS + LOG_FREQUENCY, TOTAL_STEPS + 1, LOG_FREQUENCY))
    for tag in expected - {"charts/episodic_return", "charts/episodic_length"}:
        if tag.startswith(("losses/", "grad_norms/", "metric/")) or tag in {
            "charts/SPS",
            "charts/latent_norm",
        }:
            assert [s for s, _ in scalars[tag]] == burst_logs + later_logs, tag
            assert all(math.isfinite(v) for _, v in scalars[tag]), tag
    assert [s for s, _ in scalars["eval/episodic_return"]] == [EVAL_FREQUENCY, TOTAL_STEPS]
    np.testing.assert_allclose(
        [v for _, v in scalars["eval/episodic_return"]],
        [v for _, v in run.summary["eval_curve"]],
        rtol=1e-6,
    )
    # SPS is steps over the time since the start: that time grows and stays within the run's.
    elapsed = [step / sps for step, sps in scalars["charts/SPS"]]
    assert elapsed == sorted(elapsed) and elapsed[-1] <= run.summary["wall_time"]
    # The last logged losses are the summary's final ones.
    for name in SCRIPT_LOSSES[script]:
        assert scalars[f"losses/{name}"][-1][1] == pytest.approx(
            run.summary["metrics"][f"final_{name}"], rel=1e-6
        )
    if "--intrinsic-reward" in flags:
        values = [v for _, v in scalars["charts/intrinsic_reward"]]
        assert values and all(0.0 <= v <= 0.2 + 1e-7 for v in values)
    if flag_value(config, "--latent-constraint") == "normalize":
        radius = BALL_RADIUS[script]
        assert all(v <= radius * (1 + 1e-5) for _, v in scalars["charts/latent_norm"])
        assert run.namespace["encoder"].max_norm == pytest.approx(radius)
        assert run.namespace["transition_model"].max_norm == pytest.approx(radius)
    assert "hyperparameters/text_summary" in read_tensor_tags(run.path)


@pytest.mark.parametrize("config", ["dbc-none-ir", "deeps-projection"])
def test_summary_diagnostics_are_second_half_medians(tiny_runs, config):
    """summary.json's diagnostics are the medians of the logged values after half the steps."""
    script = CONFIGS[config][0]
    run = tiny_runs(config, *SMOKE)
    diagnostics = run.summary["diagnostics"]
    assert set(diagnostics) == DIAGNOSTIC_TAGS[script]
    for tag, value in diagnostics.items():
        late = [v for step, v in run.scalars[tag] if step > TOTAL_STEPS / 2]
        assert late and value == pytest.approx(float(np.median(late)), rel=1e-6), tag
    assert all(v > 0 for k, v in diagnostics.items() if k.startswith("grad_norms/"))


@pytest.mark.parametrize(
    ("config", "flag", "term"),
    [
        ("dbc-none-ir", "--bisim-coef", "bisim_loss"),
        ("deeps-projection", "--deeps-coef", "deeps_loss"),
    ],
)
def test_grad_norms_are_of_the_weighted_terms(tiny_runs, config, flag, term):
    """A metric weighted 0 pulls nothing on phi: its logged gradient norm is exactly 0 while its
    loss is still computed and logged, and the other terms still pull."""
    run = tiny_runs(config, flag, "0")
    assert all(v == 0.0 for _, v in run.scalars[f"grad_norms/{term}"])
    assert all(v > 0.0 for _, v in run.scalars["grad_norms/transition_loss"])
    assert all(v > 0.0 for _, v in run.scalars["grad_norms/rl_loss"])
    assert any(v > 0.0 for _, v in run.scalars[f"losses/{term}"])


@pytest.mark.parametrize("module", [dbc_sac, deeps_sac])
def test_encoder_grad_norms_match_separate_backward_passes(module):
    torch.manual_seed(0)
    encoder = module.Encoder(OBS_DIM, 50)
    head = torch.nn.Linear(50, 1)
    x = torch.randn(16, OBS_DIM)
    h = encoder(x)
    terms = {"a": head(h).pow(2).mean(), "b": 3.0 * h.abs().mean(), "free": head.bias.sum()}
    norms = module.encoder_grad_norms(terms, encoder)
    for name in ("a", "b"):
        encoder.zero_grad()
        terms[name].backward(retain_graph=True)
        expected = torch.cat([p.grad.flatten() for p in encoder.parameters()]).pow(2).sum().sqrt()
        torch.testing.assert_close(norms[name], expected)
    assert norms["free"].item() == 0.0  # a term that does not reach the encoder


@pytest.mark.parametrize("config", CONFIGS)
def test_saved_model(tiny_runs, config):
    script = CONFIGS[config][0]
    run = tiny_runs(config, *SMOKE)
    checkpoint = torch.load(run.path / "model.pt", map_location="cpu", weights_only=True)
    assert SCRIPT_NETWORKS[script] <= set(checkpoint)
    # The saved weights are the final networks of the run.
    for name in SCRIPT_NETWORKS[script]:
        live = run.namespace[name].state_dict()
        assert set(checkpoint[name]) == set(live), name
        for key, value in live.items():
            assert torch.equal(checkpoint[name][key], value), f"{name}.{key}"
    # They load into freshly built networks of the script's module.
    module = MODULES[script]
    module.Encoder(OBS_DIM, 50).load_state_dict(checkpoint["encoder"])
    module.Actor(50, 1, 32).load_state_dict(checkpoint["actor"])
    module.QNetwork(50, 1, 32).load_state_dict(checkpoint["qf1"])
    if script != SAC:
        module.TransitionModel(50, 1, 32).load_state_dict(checkpoint["transition_model"])
    if script == DBC:
        module.RewardDecoder(50, 32).load_state_dict(checkpoint["reward_decoder"])
    if config == "deeps-projection":
        deeps_sac.Projection(50, 32).load_state_dict(checkpoint["projection"])
    elif script == DEEPS:
        assert checkpoint["projection"] == {}  # normalize / none: no projection parameters


@pytest.mark.parametrize("config", CONFIGS)
def test_replay_buffer_transitions(tiny_runs, config):
    """No stored transition crosses an episode boundary (SPEC 1 / STYLE: no phantom step), and
    stored rewards are the env's sparse 0/1 reward plus, with --intrinsic-reward, a bonus in
    [0, 0.2] whose per-episode mean is what charts/intrinsic_reward logs. The logged episodes
    are the buffer's: same ends, lengths and env returns."""
    run = tiny_runs(config, *SMOKE)
    rb = run.namespace["rb"]
    assert rb.size == TOTAL_STEPS
    obs, next_obs = rb.obs[: rb.size], rb.next_obs[: rb.size]
    dones, rewards = rb.dones[: rb.size, 0], rb.rewards[: rb.size, 0]
    continues = np.all(next_obs[:-1] == obs[1:], axis=1)
    length, ends = 0, []
    for i in range(rb.size - 1):
        length += 1
        episode_end = dones[i] == 1.0 or length == envs.CARTPOLE_MAX_STEPS
        assert continues[i] != episode_end, f"transition {i}: boundary mismatch"
        if episode_end:
            ends.append(i)
            length = 0
    assert ends, "the run should end several episodes"
    starts = [0, *(i + 1 for i in ends[:-1])]
    env_rewards = np.floor(rewards)  # a bonus is below 1, the env pays 0 or 1
    logged_lengths = run.scalars["charts/episodic_length"][: len(ends)]
    assert logged_lengths == [(end + 1, end - start + 1) for start, end in zip(starts, ends)]
    logged_returns = [v for _, v in run.scalars["charts/episodic_return"][: len(ends)]]
    expected_returns = [env_rewards[start : end + 1].sum() for start, end in zip(starts, ends)]
    np.testing.assert_allclose(logged_returns, expected_returns)

    if "--intrinsic-reward" not in CONFIGS[config][1]:
        assert set(np.unique(rewards)) <= {0.0, 1.0}
        return
    bonus = rewards - np.floor(rewards)
    assert bonus.min() >= 0.0 and bonus.max() <= 0.2 + 1e-6 and bonus.max() > 0.0
    logged = dict(run.scalars["charts/intrinsic_reward"])
    for start, end in zip(starts, ends):
        assert logged[end + 1] == pytest.approx(bonus[start : end + 1].mean(), abs=1e-5)


# ---------------------------------------------------------------------------------------------
# Determinism (SPEC 1: same seed, same machine, CPU -> identical logged numbers)
# ---------------------------------------------------------------------------------------------


def logged_numbers(run) -> dict:
    return {tag: values for tag, values in run.scalars.items() if tag != "charts/SPS"}


@pytest.mark.parametrize("config", ["sac", "dbc-none-ir", "deeps-projection"])
def test_same_seed_same_numbers(tiny_runs, config):
    first, again = tiny_runs(config, *SMOKE), tiny_runs(config, *SMOKE, repeat=1)
    other_seed = tiny_runs(config, *SMOKE, "--seed", "2")
    assert first.summary["metrics"] == again.summary["metrics"]
    assert first.summary["eval_curve"] == again.summary["eval_curve"]
    assert logged_numbers(first) == logged_numbers(again)
    assert other_seed.summary["metrics"] != first.summary["metrics"]
    assert logged_numbers(other_seed) != logged_numbers(first)


# ---------------------------------------------------------------------------------------------
# Valid flag values that must not crash
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("script", SCRIPTS)
def test_log_frequency_below_policy_frequency(script, tmp_path):
    """--log-frequency 1 is valid (check_args accepts it), but the first logged update (update 1)
    comes before the first actor update (update 2): the loss dict must not need actor_loss."""
    argv = "--total-timesteps 4 --learning-starts 1 --batch-size 4 --buffer-size 10".split()
    argv += "--hidden-dim 8 --eval-episodes 1 --log-frequency 1 --run-name r".split()
    namespace = run_in_process(script, [*argv, "--run-dir", str(tmp_path)])
    assert namespace["num_updates"] == 4
    scalars = read_scalars(tmp_path / "r")
    assert len(scalars["losses/qf1_loss"]) == 4
    assert "losses/actor_loss" in scalars


@pytest.mark.parametrize("script", SCRIPTS)
def test_diverged_run_ends_with_a_summary_scored_at_its_last_evaluation(script, tmp_path, capsys):
    """SPEC 1: a loss that becomes infinite ends the run at the next log; summary.json names the
    loss and step, and the final return is the last evaluation before it (step 20's here). A
    critic learning rate of 1e20 sends Adam's first step to weights of ~1e20, so the squared TD
    error overflows float32 at once."""
    argv = "--total-timesteps 200 --learning-starts 40 --batch-size 8 --buffer-size 200".split()
    argv += "--hidden-dim 8 --eval-frequency 20 --eval-episodes 2 --log-frequency 5".split()
    argv += [*SMALL_MODEL * (script != SAC), "--q-lr", "1e20", "--save-model", "--run-name", "r"]
    namespace = run_in_process(script, [*argv, "--run-dir", str(tmp_path)])
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["diverged"] == namespace["diverged"]
    assert re.fullmatch(r"loss '\w+' became (inf|nan) at step 40", summary["diverged"])
    assert namespace["num_updates"] == 5  # the first logged update of the burst
    assert [step for step, _ in summary["eval_curve"]] == [20]  # none at the burst's step
    assert summary["metrics"]["final_eval_return"] == summary["eval_curve"][-1][1]
    assert all(math.isfinite(v) for k, v in summary["metrics"].items() if k.startswith("final_"))
    assert summary["sps"] * summary["wall_time"] == pytest.approx(40)  # steps run, not 200
    assert "DIVERGED: loss '" in capsys.readouterr().err
    assert not (tmp_path / "r" / "model.pt").exists()  # not saved: its weights are NaN
    # Diverged before any evaluation: nothing to score it at, so it stops with the error.
    argv[argv.index("--eval-frequency") + 1] = "100"
    argv[argv.index("r")] = "r2"
    with pytest.raises(FloatingPointError, match="at step 40, before the first evaluation"):
        run_in_process(script, [*argv, "--run-dir", str(tmp_path)])
    assert not (tmp_path / "r2" / "summary.json").exists()


# ---------------------------------------------------------------------------------------------
# CLI: invalid values stop with one clear message; --help documents every flag
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("script", "argv", "exit_code", "flags"),
    [
        (
            SAC,
            ["--noise", "-1", "--sparsity", "0", "--batch-size", "0"],
            1,
            ["--noise", "--sparsity", "--batch-size"],
        ),
        (SAC, ["--sparsity", "1.5"], 1, ["--sparsity"]),
        (DBC, ["--latent-constraint", "projection"], 2, ["--latent-constraint"]),
        (DEEPS, ["--latent-constraint", "ball"], 2, ["--latent-constraint"]),
    ],
    ids=["sac-noise-sparsity-batch", "sac-sparsity-above-1", "dbc-choice", "deeps-choice"],
)
def test_invalid_values_exit_with_message(script, argv, exit_code, flags, tmp_path):
    result = run_cli(script, *argv, cwd=tmp_path)
    assert result.returncode == exit_code != 0
    for flag in flags:
        assert flag in result.stderr, (flag, result.stderr)
    assert "Traceback" not in result.stderr
    assert list(tmp_path.iterdir()) == [], "nothing may be written before the arguments pass"


@pytest.mark.parametrize(
    ("field", "value"),
    [("noise", -1.0), ("noise", math.inf), ("sparsity", 0.0), ("sparsity", 1.5), ("batch_size", 0)],
)
@pytest.mark.parametrize("script", SCRIPTS)
def test_check_args_names_the_flag(script, field, value):
    module = MODULES[script]
    assert module.check_args(module.Args()) == []
    errors = module.check_args(module.Args(**{field: value}))
    assert len(errors) == 1
    assert errors[0].startswith("--" + field.replace("_", "-") + " ")
    assert str(value) in errors[0]


@pytest.mark.parametrize(
    ("script", "field"), [(DBC, "transition_hidden_dim"), (DEEPS, "projection_dim")]
)
def test_check_args_method_fields(script, field):
    module = MODULES[script]
    errors = module.check_args(module.Args(**{field: 0}))
    assert len(errors) == 1 and errors[0].startswith("--" + field.replace("_", "-"))


REQUIRED_FLAGS = [
    "--noise",
    "--sparsity",
    "--hidden-dim",
    "--batch-size",
    "--lr-decay",
    "--randomize-rewards",
    "--save-model",
]


@pytest.mark.parametrize("script", SCRIPTS)
def test_help_documents_every_flag(script, capsys):
    text = help_text(script, capsys)
    flat = squash(text)
    fields = args_docstrings(script)
    required = REQUIRED_FLAGS + (
        [] if script == SAC else ["--intrinsic-reward", "--latent-constraint"]
    )
    assert set(required) <= {"--" + name.replace("_", "-") for name in fields}
    for name, (annotation, doc) in fields.items():
        flag = "--" + name.replace("_", "-")
        assert flag in text, flag
        assert doc, f"{name} has no docstring"
        assert squash(doc) in flat, f"help of {flag} does not show its docstring"
        if annotation == "bool":
            assert "--no-" + name.replace("_", "-") in text
        if annotation.startswith("Literal"):
            choices = ast.literal_eval(
                annotation[len("Literal") :].replace("[", "(").replace("]", ")")
            )
            assert f"{flag} {{{','.join(choices)}}}" in text
    module_defaults = MODULES[script].Args()
    assert f"(default: {module_defaults.sparsity})" in flat


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


@pytest.mark.parametrize("script", SCRIPTS)
def test_progress_bar_counts_the_initial_updates(script, tmp_path, monkeypatch):
    """The step count stands still during the burst of `learning_starts` updates: the bar says
    which initial update it is at, so it does not look frozen."""
    terminal = _Terminal()
    monkeypatch.setattr(sys, "stderr", terminal)
    argv = ["--total-timesteps", "210", "--learning-starts", "200", "--eval-frequency", "210"]
    run_in_process(script, [*argv, "--run-dir", str(tmp_path), "--feature-dim", "8"])
    shown = terminal.getvalue().replace("\r", "\n")
    for done in (0, 50, 100, 150):
        assert f"initial updates {done}/200" in shown, done


@pytest.mark.parametrize("config", ["deeps-none", "deeps-normalize-ir"])
def test_deeps_polyak_target_without_projection(tiny_runs, config):
    """Without a projection (psi = nn.Identity, no parameters) --deeps-target-tau < 1 still runs:
    the copy of T moves, and the loss differs from the online form's."""
    polyak = tiny_runs(config, "--deeps-target-tau", "0.5")
    frozen = tiny_runs(config, "--deeps-target-tau", "1e-30").namespace["target_nets"]
    moved = [
        not torch.equal(p, q)
        for p, q in zip(polyak.namespace["target_nets"][0].parameters(), frozen[0].parameters())
    ]
    assert all(moved)
    assert (
        polyak.summary["metrics"]["final_deeps_loss"]
        != (tiny_runs(config).summary["metrics"]["final_deeps_loss"])
    )


def test_deeps_polyak_target_copies_move_slowly(tiny_runs):
    """--deeps-target-tau < 1: the copies of T and psi are built, moved with the critic's
    targets (neither frozen nor equal to the online networks), and change the DeePS loss."""
    online = tiny_runs("deeps-projection")
    polyak = tiny_runs("deeps-projection", "--deeps-target-tau", "0.5")
    assert online.namespace["target_nets"] is None
    # A copy moved at a vanishing rate keeps its initial weights: the moved ones left them.
    frozen = tiny_runs("deeps-projection", "--deeps-target-tau", "1e-30").namespace["target_nets"]
    assert_target_copies_moved(polyak.namespace, frozen)
    assert (
        polyak.summary["metrics"]["final_deeps_loss"]
        != online.summary["metrics"]["final_deeps_loss"]
    )
