"""Smoke, logging, checkpoint, determinism and CLI tests of the four crossing scripts (SPEC
sections 1, 6, 7, 8 and 9). Every run reaches the PPO update (and RAPID's imitation, DBC's and
DeePS's losses, DeePS's switch); the tests check the numbers the runs log and store."""

from __future__ import annotations

import json
import math
import os
import re
import shlex
import signal
import subprocess
import sys
from dataclasses import asdict

import numpy as np
import pytest
import torch
import tyro
from _crossing_helpers import (
    CROSSING_SCRIPTS,
    DBC,
    DEEPS,
    END_MODES,
    NUM_ACTIONS,
    PPO,
    RAPID,
    CycleEnv,
    cycle_obs,
)
from conftest import (
    REPO_ROOT,
    Run,
    assert_target_copies_moved,
    read_scalars,
    read_tensor_tags,
    run_cli,
    run_in_process,
)

import dbc_ppo_crossing
import deeps_ppo_crossing
import envs
import ppo_crossing
import rapid_ppo

torch.set_num_threads(1)

MODULES = {PPO: ppo_crossing, RAPID: rapid_ppo, DBC: dbc_ppo_crossing, DEEPS: deeps_ppo_crossing}
# The unseen evaluation (32 layouts, 324-step episodes for an untrained policy) costs most of a
# tiny run: at 640 the 1,024-step runs evaluate at 640 and at their end, the 512-step runs at
# their end only.
NUM_STEPS, EVAL_FREQUENCY, SWITCH, UNSEEN_EVAL_FREQUENCY = 64, 256, 512, 640
BASE_ARGS = [
    "--num-steps",
    str(NUM_STEPS),
    "--eval-frequency",
    str(EVAL_FREQUENCY),
    "--eval-episodes",
    "1",
    "--unseen-eval-frequency",
    str(UNSEEN_EVAL_FREQUENCY),
    "--unseen-eval-episodes",
    "2",
    "--no-progress-bar",
]
RANKING_ARGS = ["--ranking-buffer-size", "200", "--imitation-batch-size", "16"]
SMALL_MODEL = ["--transition-hidden-dim", "32", "--diagnostics-frequency", "2"]
# Crossing truncates at 324 steps, so a random policy ends an episode at least every 324 steps:
# 1024 steps give RAPID / DeePS finished episodes to imitate before DeePS's switch at 512.
CONFIGS = {
    "ppo": (PPO, 512, ["--save-model"]),
    "rapid": (RAPID, 1024, [*RANKING_ARGS, "--save-model"]),
    "dbc": (DBC, 512, [*SMALL_MODEL, "--save-model"]),
    "deeps": (DEEPS, 1024, [*RANKING_ARGS, *SMALL_MODEL, "--aggregation-start", str(SWITCH)]),
}
COMMON_TAGS = {
    "charts/episodic_return",
    "charts/episodic_length",
    "charts/train_return",
    "charts/SPS",
    "eval/test_return",
    "losses/value_loss",
    "losses/policy_loss",
    "losses/entropy",
    "losses/approx_kl",
}
SCRIPT_TAGS = {
    PPO: set(),
    RAPID: {"losses/imitation_loss", "charts/ranking_buffer_score"},
    DBC: {"losses/bisim_loss", "losses/transition_loss", "losses/reward_loss"},
    DEEPS: {
        "losses/imitation_loss",
        "charts/ranking_buffer_score",
        "losses/transition_loss",
        "losses/deeps_loss",
        "charts/phase",
    },
}
# The metric's diagnostics: per-term gradient norms on phi every --diagnostics-frequency
# iterations, the metric's batch means every iteration (the target only once DeePS aggregates).
GRAD_NORM_TAGS = {
    DBC: {f"grad_norms/{t}" for t in ("rl_loss", "bisim_loss", "transition_loss", "reward_loss")},
    DEEPS: {f"grad_norms/{t}" for t in ("rl_loss", "transition_loss", "deeps_loss")},
}
METRIC_TAGS = {
    DBC: {f"metric/{t}" for t in ("learned_distance", "target", "reward_distance")}
    | {"metric/embedding_std"},
    DEEPS: {f"metric/{t}" for t in ("learned_distance", "target", "policy_distance")}
    | {"metric/embedding_std", "metric/predicted_next_distance", "metric/observed_next_distance"},
}
SAVED_NETWORKS = {
    PPO: {"agent"},
    RAPID: {"agent"},
    DBC: {"agent", "transition_model", "reward_decoder"},
    DEEPS: {"agent", "transition_model", "projection"},
}


OTHER_ENV = "MiniGrid-Empty-5x5-v0"  # another MiniGrid env: 100-step limit, 7 actions


def value_of(agent, x):
    """V(x) = critic(phi(x)), the agent's value head on its encoder."""
    return agent.critic(agent.encoder(x))


def iteration_steps(total: int) -> list[int]:
    return list(range(NUM_STEPS, total + 1, NUM_STEPS))


def iteration_end(step: int) -> int:
    """The step at which the update of the rollout holding `step` is logged."""
    return math.ceil(step / NUM_STEPS) * NUM_STEPS


def load_run(run_dir, name: str, namespace: dict) -> Run:
    with open(run_dir / name / "summary.json") as f:
        return Run(run_dir / name, json.load(f), namespace)


@pytest.fixture(scope="session")
def crossing_runs(tmp_path_factory):
    """Factory of tiny crossing runs, cached for the session: ``crossing_runs(config, *extra,
    repeat=0)``; another ``repeat`` runs the same command again (determinism)."""
    root = tmp_path_factory.mktemp("crossing_runs")
    runs: dict[tuple, Run] = {}

    def run(config: str, *extra: str, repeat: int = 0) -> Run:
        if (config, *extra, repeat) not in runs:
            script, total, flags = CONFIGS[config]
            name = f"{config}-{len(runs)}"
            argv = [*BASE_ARGS, "--total-timesteps", str(total), *flags, *extra]
            argv += ["--run-dir", str(root), "--run-name", name]
            runs[(config, *extra, repeat)] = load_run(root, name, run_in_process(script, argv))
        return runs[(config, *extra, repeat)]

    return run


def values_at(scalars: dict, tag: str) -> list[float]:
    return [v for _, v in scalars[tag]]


def steps_of(scalars: dict, tag: str) -> list[int]:
    return [s for s, _ in scalars[tag]]


# ---------------------------------------------------------------------------------------------
# Smoke runs on the real crossing env
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("config", CONFIGS)
def test_summary_metrics(crossing_runs, config):
    _, total, _ = CONFIGS[config]
    run = crossing_runs(config)
    metrics, scalars = run.summary["metrics"], run.scalars
    episode_returns = values_at(scalars, "charts/episodic_return")
    assert metrics["num_episodes"] == len(episode_returns) >= total // 324
    # Each logged return is the env's for the logged length: 0, or 1 - 0.9 t / 324 at the goal.
    for r, length in zip(episode_returns, values_at(scalars, "charts/episodic_length")):
        assert r == 0.0 or r == pytest.approx(1 - 0.9 * length / 324, abs=1e-6), (r, length)
    assert metrics["final_train_return"] == pytest.approx(np.mean(episode_returns[-100:]), abs=1e-6)
    eval_steps = list(range(EVAL_FREQUENCY, total + 1, EVAL_FREQUENCY))
    assert [s for s, _ in run.summary["eval_curve"]] == eval_steps
    assert [s for s, _ in run.summary["train_curve"]] == eval_steps
    assert metrics["final_test_return"] == run.summary["eval_curve"][-1][1]
    assert metrics["final_train_return"] == run.summary["train_curve"][-1][1]
    assert run.summary["args"]["total_timesteps"] == total
    assert run.summary["sps"] == pytest.approx(total / run.summary["wall_time"])
    # The checkout the tests run in: its commit, or the files' hash in a modified tree.
    assert run.summary["code_version"] == MODULES[CONFIGS[config][0]].code_version()
    assert run.summary["interrupted"] is False


@pytest.mark.parametrize("config", CONFIGS)
def test_tensorboard_scalars(crossing_runs, config):
    script, total, _ = CONFIGS[config]
    run = crossing_runs(config)
    scalars = run.scalars
    expected = COMMON_TAGS | SCRIPT_TAGS[script]
    assert expected <= set(scalars), expected - set(scalars)
    # PPO's losses and SPS once per update; DeePS's deeps_loss only after the switch.
    per_update = {t for t in expected if t.startswith("losses/")} | {"charts/SPS"}
    for tag in per_update - {"losses/imitation_loss", "losses/deeps_loss"}:
        assert steps_of(scalars, tag) == iteration_steps(total), tag
        assert all(math.isfinite(v) for v in values_at(scalars, tag)), tag
    # SPS is steps over the time since the start: that time grows and stays within the run's.
    elapsed = [step / sps for step, sps in scalars["charts/SPS"]]
    assert elapsed == sorted(elapsed) and elapsed[-1] <= run.summary["wall_time"]
    assert steps_of(scalars, "eval/test_return") == [s for s, _ in run.summary["eval_curve"]]
    np.testing.assert_allclose(
        values_at(scalars, "eval/test_return"), [v for _, v in run.summary["eval_curve"]], rtol=1e-6
    )
    # train_return: the mean of the last 100 episode returns logged up to its step.
    episodes = scalars["charts/episodic_return"]
    for step, value in scalars["charts/train_return"]:
        window = [r for s, r in episodes if s <= step][-100:]
        assert value == pytest.approx(np.mean(window), abs=1e-6), step
    # The last logged losses are the summary's final ones.
    for tag in per_update - {"charts/SPS", "losses/imitation_loss"}:
        name = tag.removeprefix("losses/")
        assert scalars[tag][-1][1] == pytest.approx(
            run.summary["metrics"][f"final_{name}"], rel=1e-5
        )
    assert "hyperparameters/text_summary" in read_tensor_tags(run.path)


@pytest.mark.parametrize("config", CONFIGS)
def test_train_and_eval_env_layouts(crossing_runs, config):
    """The run's own vector envs: one training env drawing the 10 train layouts, and one eval
    env per test episode, each showing only its test layout (eval_episodes = 1)."""
    namespace = crossing_runs(config).namespace
    assert [env.env.layouts for env in namespace["train_envs"].envs] == [envs.TRAIN_LAYOUTS]
    assert namespace["train_envs"].envs[0].env.layout in envs.TRAIN_LAYOUTS
    eval_envs = namespace["eval_envs"].envs
    assert [env.env.layouts for env in eval_envs] == [(k,) for k in envs.TEST_LAYOUTS]
    assert [env.env.layout for env in eval_envs] == list(envs.TEST_LAYOUTS)


@pytest.mark.parametrize("config", ["rapid", "deeps"])
def test_imitation_follows_finished_episodes(crossing_runs, config):
    """Imitation runs (and is logged) after each update whose rollout finished an episode, and
    for DeePS only before the switch; the ranking buffer holds exactly those episodes."""
    script, total, _ = CONFIGS[config]
    run = crossing_runs(config)
    scalars, buffer = run.scalars, run.namespace["ranking_buffer"]
    last_ranked = SWITCH if script == DEEPS else total
    ranked = [s for s in steps_of(scalars, "charts/episodic_return") if s <= last_ranked]
    assert ranked, "the budget must finish an episode to imitate"
    assert steps_of(scalars, "losses/imitation_loss") == sorted({iteration_end(s) for s in ranked})
    assert buffer.num_episodes == len(ranked)
    assert 0 < len(buffer) <= 200
    assert scalars["charts/ranking_buffer_score"][-1][1] == pytest.approx(
        float(buffer.scores.mean()), rel=1e-6
    )


def test_deeps_switches_from_imitation_to_aggregation(crossing_runs):
    scalars = crossing_runs("deeps").scalars
    total = CONFIGS["deeps"][1]
    phase = dict(scalars["charts/phase"])
    assert list(phase) == iteration_steps(total)
    # The rollout logged at step s started at s - 64: aggregating from the one starting at 512.
    assert phase == {s: float(s > SWITCH) for s in iteration_steps(total)}
    assert steps_of(scalars, "losses/deeps_loss") == [
        s for s in iteration_steps(total) if s > SWITCH
    ]
    assert all(s <= SWITCH for s in steps_of(scalars, "losses/imitation_loss"))
    assert steps_of(scalars, "losses/transition_loss") == iteration_steps(total)


@pytest.mark.parametrize("config", ["dbc", "deeps"])
def test_metric_diagnostics(crossing_runs, config):
    """Gradient norms every 2nd iteration (DeePS's own only after the switch), the metric's means
    every iteration (DeePS's target only after it), and their second-half medians in summary.json."""
    script, total, _ = CONFIGS[config]
    run = crossing_runs(config)
    scalars, steps = run.scalars, iteration_steps(total)
    after = SWITCH if script == DEEPS else 0
    for tag in GRAD_NORM_TAGS[script]:
        start = after if tag == "grad_norms/deeps_loss" else 0
        assert steps_of(scalars, tag) == [s for s in steps[1::2] if s > start], tag
        assert all(v > 0 for v in values_at(scalars, tag)), tag
    for tag in METRIC_TAGS[script]:
        start = after if tag == "metric/target" else 0
        assert steps_of(scalars, tag) == [s for s in steps if s > start], tag
    diagnostics = run.summary["diagnostics"]
    assert set(diagnostics) == GRAD_NORM_TAGS[script] | METRIC_TAGS[script]
    for tag, value in diagnostics.items():
        late = [v for step, v in scalars[tag] if step > total / 2]
        assert value == pytest.approx(float(np.median(late)), rel=1e-6), tag


# Fresh networks of the tiny runs' sizes, to load the checkpoint into.
NETWORK_BUILDERS = {
    "agent": lambda m: m.Agent(envs.CROSSING_OBS_DIM, NUM_ACTIONS, 64),
    "transition_model": lambda m: m.TransitionModel(64, NUM_ACTIONS, 32),
    "reward_decoder": lambda m: m.RewardDecoder(64, 32),
    "projection": lambda m: m.Projection(64, 32),
}


@pytest.mark.parametrize("config", CONFIGS)
def test_saved_model(crossing_runs, config):
    """--save-model writes the final networks' state dicts, which load into fresh networks."""
    script, _, flags = CONFIGS[config]
    run = crossing_runs(config, *([] if "--save-model" in flags else ["--save-model"]))
    checkpoint = torch.load(run.path / "model.pt", map_location="cpu", weights_only=True)
    assert set(checkpoint) == SAVED_NETWORKS[script] | {"args"}
    assert checkpoint.pop("args") == asdict(run.namespace["args"]) == run.summary["args"]
    for name, state in checkpoint.items():
        live = run.namespace[name].state_dict()
        assert set(state) == set(live), name
        assert all(torch.equal(state[k], v) for k, v in live.items()), name
        NETWORK_BUILDERS[name](MODULES[script]).load_state_dict(state)


def greedy_unseen_returns(agent) -> np.ndarray:
    """One episode per unseen layout with the most likely action, stepped by hand."""
    returns = []
    for layout in envs.ALL_UNSEEN_LAYOUTS:
        env = envs.make_crossing((layout,))
        obs, _ = env.reset(seed=0)
        total, done = 0.0, False
        while not done:
            with torch.no_grad():
                logits = agent.actor(agent.encoder(torch.as_tensor(obs)[None]))
            obs, reward, terminated, truncated, _ = env.step(int(logits.argmax()))
            total, done = total + reward, terminated or truncated
        returns.append(total)
    return np.array(returns)


@pytest.mark.parametrize("config", CONFIGS)
def test_unseen_layout_evaluation(crossing_runs, config):
    """Every UNSEEN_EVAL_FREQUENCY steps and at the end: the 32 unseen layouts, sampled and greedy;
    the greedy score is a hand rollout of the final agent, the per-layout success rates agree."""
    script, total, _ = CONFIGS[config]
    run = crossing_runs(config)
    unseen_steps = [s for s in iteration_steps(total) if s % UNSEEN_EVAL_FREQUENCY < NUM_STEPS]
    if not unseen_steps or unseen_steps[-1] != total:
        unseen_steps.append(total)
    for tag in ("eval/unseen_return", "eval/unseen_return_greedy"):
        assert steps_of(run.scalars, tag) == unseen_steps, tag
    assert [s for s, _, _ in run.summary["unseen_curve"]] == unseen_steps
    metrics = run.summary["metrics"]
    greedy = greedy_unseen_returns(run.namespace["agent"])
    assert metrics["final_unseen_return_greedy"] == pytest.approx(greedy.mean(), abs=1e-6)
    success_greedy = run.summary["unseen_layout_success_greedy"]
    assert list(success_greedy) == [str(k) for k in envs.ALL_UNSEEN_LAYOUTS]
    assert list(success_greedy.values()) == [float(r > 0) for r in greedy]
    success = run.summary["unseen_layout_success"]
    assert list(success) == list(success_greedy)
    assert set(success.values()) <= {0.0, 0.5, 1.0}  # two sampled episodes per layout
    assert (metrics["final_unseen_return"] > 0) == (max(success.values()) > 0)
    assert 0 <= run.summary["unseen_eval_time"] < run.summary["wall_time"]


def logged(run: Run) -> str:
    """The run's numbers (NaN-safe, order-free) minus wall-clock ones."""
    numbers = {k: run.summary[k] for k in ("metrics", "eval_curve", "train_curve")}
    numbers["scalars"] = {tag: v for tag, v in run.scalars.items() if tag != "charts/SPS"}
    return json.dumps(numbers, sort_keys=True)


def test_ppo_same_seed_same_numbers_other_seed_differs(crossing_runs):
    first, again = crossing_runs("ppo"), crossing_runs("ppo", repeat=1)
    assert logged(first) == logged(again)
    other = crossing_runs("ppo", "--seed", "2")
    assert other.summary["metrics"] != first.summary["metrics"]
    assert logged(other) != logged(first)


def test_deeps_same_seed_same_numbers(crossing_runs):
    # The --save-model run is the same command plus the checkpoint (which draws no randomness).
    assert logged(crossing_runs("deeps")) == logged(crossing_runs("deeps", "--save-model"))


# ---------------------------------------------------------------------------------------------
# A stand-in env with known rewards and ends: bootstrapping, stored next observations, ranking
# ---------------------------------------------------------------------------------------------

CYCLE_LENGTH, CYCLE_REWARD = 5, 0.75


@pytest.fixture
def cycle_run(monkeypatch, tmp_path):
    """Runs a script on `CycleEnv` episodes (5 steps, reward 0.75 at the end) for 2 rollouts of
    64 steps; learning rate 1e-12, so the final agent is the one that collected the rollout."""

    def run(script: str, end_mode: str) -> dict:
        monkeypatch.setattr(
            envs,
            "make_crossing",
            lambda layouts=envs.TRAIN_LAYOUTS, **_: CycleEnv(CYCLE_LENGTH, CYCLE_REWARD, end_mode),
        )
        argv = [*BASE_ARGS, "--total-timesteps", "128", "--eval-frequency", "128"]
        argv += ["--learning-rate", "1e-12", "--run-dir", str(tmp_path), "--run-name", "c"]
        if script in (DBC, DEEPS):
            argv += SMALL_MODEL
        return run_in_process(script, argv)

    return run


@pytest.mark.parametrize("end_mode", END_MODES)
@pytest.mark.parametrize("script", CROSSING_SCRIPTS)
def test_rewards_bootstrap_only_true_truncations(cycle_run, script, end_mode):
    """Stored PPO rewards of the last rollout (global steps 65..128): at an episode end the env
    reward, plus gamma * V(final obs) where the episode was truncated and not terminated. An
    episode that reaches its goal on the time limit's last step (terminated and truncated, as
    MiniGrid reports it) is terminal: it must not be bootstrapped."""
    ns = cycle_run(script, end_mode)
    agent, gamma = ns["agent"], ns["args"].gamma
    steps = np.arange(NUM_STEPS, 2 * NUM_STEPS) + 1
    ends = steps % CYCLE_LENGTH == 0
    np.testing.assert_array_equal(ns["episode_ends"][:, 0], ends.astype(np.float32))
    with torch.no_grad():
        # The agent did not move (learning rate 1e-12): its values are those of the rollout.
        values = value_of(agent, torch.as_tensor(ns["obs"][:, 0]))[:, 0]
        torch.testing.assert_close(values, torch.as_tensor(ns["values"][:, 0]))
        final_value = float(value_of(agent, torch.as_tensor(cycle_obs(CYCLE_LENGTH))[None]))
    bootstrap = gamma * final_value if end_mode == "truncated" else 0.0
    expected = np.where(ends, CYCLE_REWARD + bootstrap, 0.0)
    np.testing.assert_allclose(ns["rewards"][:, 0], expected, rtol=1e-6, atol=1e-6)
    # No phantom step: the observation after an end is the next episode's first.
    np.testing.assert_array_equal(ns["obs"][:, 0, 0], (steps - 1) % CYCLE_LENGTH)
    assert ns["summary"]["metrics"]["final_test_return"] == pytest.approx(CYCLE_REWARD)
    assert ns["summary"]["metrics"]["final_train_return"] == pytest.approx(CYCLE_REWARD)


@pytest.mark.parametrize("script", [DBC, DEEPS])
def test_stored_next_observations_are_final_at_ends(cycle_run, script):
    """DBC's and DeePS's models read each step's real next observation: the final one
    (code 5) at an episode end, never the next episode's first (code 0); DBC's reward term
    reads the env's reward, unbootstrapped."""
    ns = cycle_run(script, "truncated")
    steps = np.arange(NUM_STEPS, 2 * NUM_STEPS) + 1
    expected_codes = (steps - 1) % CYCLE_LENGTH + 1
    np.testing.assert_array_equal(ns["next_obs_buf"][:, 0, 0], expected_codes)
    assert np.all(ns["next_obs_buf"][:, 0, 1] == 7)
    if script == DBC:
        expected = np.where(steps % CYCLE_LENGTH == 0, CYCLE_REWARD, 0.0)
        np.testing.assert_allclose(ns["env_rewards"][:, 0], expected)


@pytest.mark.parametrize("script", [RAPID, DEEPS])
def test_ranking_buffer_rows_are_the_episodes_steps(cycle_run, script):
    """25 finished episodes of 5 steps: the buffer holds their (obs, action) rows in order, each
    obs the one its action was taken in, scored 0.75 + 0.1 * 1 + 0.001 / sqrt(25)."""
    ns = cycle_run(script, "terminated")
    buffer, rows = ns["ranking_buffer"], 125
    assert len(buffer) == rows and buffer.num_episodes == 25
    np.testing.assert_array_equal(buffer.obs[:, 0], np.tile(np.arange(CYCLE_LENGTH), 25))
    # Row r is global step r + 1; the last rollout holds steps 65..128 (its rows 64..124).
    np.testing.assert_array_equal(buffer.actions[NUM_STEPS:], ns["actions"][: rows - NUM_STEPS, 0])
    np.testing.assert_allclose(buffer.scores, CYCLE_REWARD + 0.1 + 0.001 / 5, rtol=1e-12)


# ---------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------

BAD_FLAGS = [
    (PPO, ["--num-minibatches", "0"], "--num-minibatches"),
    (PPO, ["--learning-rate=-1"], "--learning-rate"),
    (RAPID, ["--gamma", "2"], "--gamma"),
    (RAPID, ["--imitation-steps=-1"], "--imitation-steps"),
    (DBC, ["--reward-coef=-1"], "--reward-coef"),
    (DEEPS, ["--aggregation-start=-5"], "--aggregation-start"),
    (DEEPS, ["--num-steps", "10"], "--num-minibatches"),  # 4 minibatches do not divide 10
    (PPO, ["--seed", "1000"], "--seed"),  # evaluation seeds are kept apart from 0 .. 999
    (RAPID, ["--env-id", "MiniGrid-NoSuchEnv-v0"], "--env-id"),
    (DBC, ["--env-id", "CartPole-v1"], "--env-id"),  # no MiniGrid view
    (DEEPS, ["--env-id", OTHER_ENV, "--unseen-eval-episodes", "3"], "--unseen-eval-episodes"),
]


@pytest.mark.parametrize(
    "script, argv, flag", BAD_FLAGS, ids=[f"{s[:-3]}{a[0]}" for s, a, _ in BAD_FLAGS]
)
def test_bad_values_stop_before_any_work(script, argv, flag, tmp_path):
    with pytest.raises(SystemExit) as exit_info:
        run_in_process(script, [*argv, "--run-dir", str(tmp_path)])
    message = exit_info.value.code
    assert isinstance(message, str) and message.startswith("error: ") and flag in message
    assert "\n" not in message
    assert list(tmp_path.iterdir()) == [], "nothing may be written before the arguments pass"


@pytest.mark.parametrize("script", [PPO, DEEPS])
def test_unwritable_run_dir_stops_with_one_line(script, tmp_path):
    """A --run-dir that cannot hold folders (here a file) stops before any work, in one line."""
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(SystemExit) as exit_info:
        run_in_process(script, ["--run-dir", str(blocker / "runs"), "--run-name", "r"])
    message = exit_info.value.code
    assert message.startswith("error: cannot create the run folder ") and "\n" not in message
    assert str(blocker / "runs" / "r") in message
    assert sorted(tmp_path.iterdir()) == [blocker] and blocker.read_text() == "x"


@pytest.mark.parametrize(
    "script, argv, exit_code, flag",
    [
        (DEEPS, ["--aggregation-start", "-5"], 1, "--aggregation-start"),
        (RAPID, ["--no-such"], 2, "--no-such"),
        (PPO, ["--env-id", "NoSuchEnv-v0"], 1, "--env-id"),
    ],
    ids=["deeps-negative-switch", "rapid-unknown-flag", "ppo-unknown-env"],
)
def test_cli_exit_code_and_message(script, argv, exit_code, flag, tmp_path):
    result = run_cli(script, *argv, cwd=tmp_path)
    assert result.returncode == exit_code
    assert flag in result.stderr, result.stderr
    assert "Traceback" not in result.stderr
    if exit_code == 1:  # the scripts' own checks: one line
        assert len(result.stderr.strip().splitlines()) == 1, result.stderr
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("script", CROSSING_SCRIPTS)
def test_docstring_run_commands_are_valid(script):
    """Each `python <script> ...` line of the docstring parses, passes check_args and sets no
    flag twice (a repeated flag silently keeps the last value)."""
    module = MODULES[script]
    commands = [
        shlex.split(line)[2:]
        for line in module.__doc__.splitlines()
        if line.strip().startswith(f"python {script}")
    ]
    assert commands, "the docstring shows how to run the script"
    for argv in commands:
        flags = [a.split("=")[0] for a in argv if a.startswith("--")]
        repeated = sorted({f for f in flags if flags.count(f) > 1})
        assert not repeated, f"{script} docstring repeats {repeated}: {' '.join(argv)}"
        assert module.check_args(tyro.cli(module.Args, args=argv)) == []


def test_deeps_polyak_target_changes_only_the_aggregation_phase(crossing_runs):
    """--deeps-target-tau < 1 draws no randomness and acts only through W: the run's numbers
    match the online form's until the switch and part after it; the copies lag the online T."""
    online, polyak = crossing_runs("deeps"), crossing_runs("deeps", "--deeps-target-tau", "0.5")
    for tag in ("losses/transition_loss", "losses/policy_loss"):
        before = [(s, v) for s, v in online.scalars[tag] if s <= SWITCH]
        assert [(s, v) for s, v in polyak.scalars[tag] if s <= SWITCH] == before, tag
    assert polyak.scalars["losses/deeps_loss"] != online.scalars["losses/deeps_loss"]
    # A copy moved at a vanishing rate keeps its initial weights: the moved ones left them.
    frozen = crossing_runs("deeps", "--deeps-target-tau", "1e-30").namespace["target_nets"]
    assert_target_copies_moved(polyak.namespace, frozen)
    assert online.namespace["target_nets"] is None


def test_deeps_observed_next_states_change_only_the_aggregation_phase(crossing_runs):
    online = crossing_runs("deeps")
    observed = crossing_runs("deeps", "--deeps-next-states", "observed")
    for tag in ("losses/transition_loss", "losses/policy_loss"):
        before = [(s, v) for s, v in online.scalars[tag] if s <= SWITCH]
        assert [(s, v) for s, v in observed.scalars[tag] if s <= SWITCH] == before, tag
    assert observed.scalars["losses/deeps_loss"] != online.scalars["losses/deeps_loss"]
    assert observed.summary["args"]["deeps_next_states"] == "observed"


# ---------------------------------------------------------------------------------------------
# Another MiniGrid env (--env-id), videos, --eval-model, and Ctrl-C
# ---------------------------------------------------------------------------------------------

OTHER_TOTAL, OTHER_EVAL_FREQUENCY, OTHER_EVAL_EPISODES, OTHER_SWITCH = 256, 128, 2, 128
OTHER_FLAGS = {
    PPO: [],
    RAPID: RANKING_ARGS,
    DBC: SMALL_MODEL,
    DEEPS: [*RANKING_ARGS, *SMALL_MODEL, "--aggregation-start", str(OTHER_SWITCH)],
}


@pytest.fixture(scope="session")
def other_env_runs(tmp_path_factory):
    """Factory of tiny runs on OTHER_ENV with --save-model, cached: ``other_env_runs(script,
    *extra)``; 4 rollouts of 64 steps, tests at steps 128 and 256."""
    root = tmp_path_factory.mktemp("other_env_runs")
    runs: dict[tuple, Run] = {}

    def run(script: str, *extra: str) -> Run:
        if (script, *extra) not in runs:
            name = f"{script[:-3]}-{len(runs)}"
            argv = ["--env-id", OTHER_ENV, "--num-steps", str(NUM_STEPS), "--no-progress-bar"]
            argv += ["--total-timesteps", str(OTHER_TOTAL), "--eval-frequency"]
            argv += [str(OTHER_EVAL_FREQUENCY), "--eval-episodes", str(OTHER_EVAL_EPISODES)]
            argv += [*OTHER_FLAGS[script], "--save-model", *extra]
            argv += ["--run-dir", str(root), "--run-name", name]
            runs[(script, *extra)] = load_run(root, name, run_in_process(script, argv))
        return runs[(script, *extra)]

    return run


def hand_test_returns(agent, first_seed: int, episodes: int) -> np.ndarray:
    """The first episode's return in each of `episodes` fresh OTHER_ENV envs seeded first_seed,
    first_seed + 1, ..., stepped in lockstep by hand: each step draws one uniform per env from
    default_rng(first_seed) and takes the policy's inverse-CDF action."""
    test_envs = [envs.make_minigrid(OTHER_ENV) for _ in range(episodes)]
    obs = np.stack([env.reset(seed=first_seed + i)[0] for i, env in enumerate(test_envs)])
    rng, returns = np.random.default_rng(first_seed), np.zeros(episodes)
    running = np.ones(episodes, dtype=bool)
    while running.any():
        with torch.no_grad():
            probs = torch.softmax(agent.actor(agent.encoder(torch.as_tensor(obs))), dim=-1)
        cdf = probs.cumsum(dim=-1).numpy()
        actions = (cdf < rng.random((episodes, 1)) * cdf[:, -1:]).sum(axis=1)
        for i in np.flatnonzero(running):
            obs[i], reward, terminated, truncated, _ = test_envs[i].step(int(actions[i]))
            returns[i] += reward
            running[i] = not (terminated or truncated)
    return returns


@pytest.mark.parametrize("script", CROSSING_SCRIPTS)
def test_another_minigrid_env_trains_and_tests_on_it(other_env_runs, script):
    """--env-id MiniGrid-Empty-5x5-v0: training and test envs are that env (no layouts), every
    update runs (RAPID's ranking, DeePS's switch included), the final test is a hand rollout of
    the final agent on the eval seeds, and the unseen-layout results are empty (NaN)."""
    run = other_env_runs(script)
    ns, summary, scalars = run.namespace, run.summary, run.scalars
    for vec, count in ((ns["train_envs"], 1), (ns["eval_envs"], OTHER_EVAL_EPISODES)):
        assert [type(env.unwrapped).__name__ for env in vec.envs] == ["EmptyEnv"] * count
    assert ns["train_envs"].single_observation_space.shape == (envs.CROSSING_OBS_DIM,)
    steps = list(range(NUM_STEPS, OTHER_TOTAL + 1, NUM_STEPS))
    for tag in ("losses/policy_loss", "losses/value_loss", "charts/SPS"):
        assert steps_of(scalars, tag) == steps, tag
    eval_steps = [OTHER_EVAL_FREQUENCY, OTHER_TOTAL]
    assert [s for s, _ in summary["eval_curve"]] == eval_steps
    first_seed = envs.eval_seed(ns["args"].seed, len(eval_steps) - 1, OTHER_EVAL_EPISODES)
    expected = hand_test_returns(ns["agent"], first_seed, OTHER_EVAL_EPISODES)
    assert summary["metrics"]["final_test_return"] == pytest.approx(expected.mean(), abs=1e-9)
    assert summary["metrics"]["final_test_return_std"] == pytest.approx(expected.std(), abs=1e-9)
    episode_returns = values_at(scalars, "charts/episodic_return")
    assert summary["metrics"]["num_episodes"] == len(episode_returns) >= OTHER_TOTAL // 100
    assert summary["unseen_curve"] == [] and not any(t.startswith("eval/unseen") for t in scalars)
    assert summary["unseen_layout_success"] == summary["unseen_layout_success_greedy"] == {}
    assert math.isnan(summary["metrics"]["final_unseen_return"])
    assert math.isnan(summary["metrics"]["final_unseen_return_greedy"])
    assert summary["unseen_eval_time"] == 0.0 and summary["interrupted"] is False
    if script in (RAPID, DEEPS):  # episodes ranked (DeePS's: before its switch only)
        last_ranked = OTHER_SWITCH if script == DEEPS else OTHER_TOTAL
        ranked = [s for s in steps_of(scalars, "charts/episodic_return") if s <= last_ranked]
        assert ns["ranking_buffer"].num_episodes == len(ranked) > 0
    if script == DEEPS:
        assert dict(scalars["charts/phase"]) == {s: float(s > OTHER_SWITCH) for s in steps}
        assert steps_of(scalars, "losses/deeps_loss") == [s for s in steps if s > OTHER_SWITCH]
    if script in (DBC, DEEPS):
        assert set(summary["diagnostics"]) == GRAD_NORM_TAGS[script] | METRIC_TAGS[script]


def test_capture_video_records_each_test_and_changes_no_number(other_env_runs):
    """--capture-video: one mp4 per test evaluation in videos/, and the run's numbers are those
    of the same run without it (the recorded episode draws from its own generator)."""
    plain, recorded = other_env_runs(PPO), other_env_runs(PPO, "--capture-video")
    videos = sorted((recorded.path / "videos").iterdir())
    assert [v.name for v in videos] == ["eval-episode-0.mp4", "eval-episode-1.mp4"]
    for video in videos:
        data = video.read_bytes()
        assert data[4:8] == b"ftyp" and len(data) > 1_000, video  # an MP4 container
    assert not (plain.path / "videos").exists()
    assert logged(recorded) == logged(plain)


@pytest.mark.parametrize("script", CROSSING_SCRIPTS)
def test_eval_model_evaluates_the_saved_networks_without_training(
    other_env_runs, script, tmp_path, capsys
):
    """--eval-model: the saved run's flags (--feature-dim 32 here is overridden by its 64), this
    command's run flags (seed, --eval-episodes); one test of the saved agent on eval index 0,
    logged at step 0 and printed in one line; no training, no summary.json."""
    trained = other_env_runs(script)
    model = trained.path / "model.pt"
    argv = ["--eval-model", str(model), "--feature-dim", "32", "--eval-episodes", "3"]
    argv += ["--seed", "5", "--run-dir", str(tmp_path), "--run-name", "ev", "--no-progress-bar"]
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:
        run_in_process(script, argv)
    assert exit_info.value.code == 0
    expected = hand_test_returns(trained.namespace["agent"], envs.eval_seed(5, 0, 3), 3)
    line = capsys.readouterr().out.strip()
    assert line == (
        f"{model}: test return {expected.mean():.3f} ({expected.std():.3f}) over 3 episodes; "
        f"{tmp_path / 'ev'}"
    )
    scalars = read_scalars(tmp_path / "ev")
    assert [s for s, _ in scalars["eval/test_return"]] == [0]
    assert scalars["eval/test_return"][0][1] == pytest.approx(expected.mean(), abs=1e-6)
    assert not any(t.startswith("losses/") for t in scalars)
    assert not (tmp_path / "ev" / "summary.json").exists()


def test_eval_model_records_a_video(other_env_runs, tmp_path):
    model = other_env_runs(PPO).path / "model.pt"
    argv = ["--eval-model", str(model), "--capture-video", "--eval-episodes", "1"]
    with pytest.raises(SystemExit) as exit_info:
        run_in_process(PPO, [*argv, "--run-dir", str(tmp_path), "--run-name", "ev"])
    assert exit_info.value.code == 0
    assert [v.name for v in (tmp_path / "ev" / "videos").iterdir()] == ["eval-episode-0.mp4"]


def test_unreadable_eval_model_stops_with_one_line(tmp_path):
    with pytest.raises(SystemExit) as exit_info:
        run_in_process(
            RAPID, ["--eval-model", str(tmp_path / "none.pt"), "--run-dir", str(tmp_path)]
        )
    message = exit_info.value.code
    assert message.startswith("error: cannot read --eval-model ") and "\n" not in message
    assert list(tmp_path.iterdir()) == []


def test_ctrl_c_stops_after_the_step_with_a_summary(tmp_path):
    """SIGINT once the first test is printed: the run stops (long before its budget), writes
    summary.json marked interrupted and scored at its last test, prints one line, exits 130."""
    argv = ["--env-id", OTHER_ENV, "--total-timesteps", "1000000", "--num-steps", "64"]
    argv += ["--eval-frequency", "64", "--eval-episodes", "1", *SMALL_MODEL, *RANKING_ARGS]
    argv += ["--run-dir", str(tmp_path), "--run-name", "c", "--no-progress-bar"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [sys.executable, str(REPO_ROOT / DEEPS), *argv],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    first = proc.stdout.readline()  # "step 64: train ..., test ..."
    assert first.startswith("step 64: "), first + proc.stderr.read()
    os.kill(proc.pid, signal.SIGINT)
    try:
        rest, stderr = proc.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        proc.kill()
        raise
    assert proc.returncode == 128 + signal.SIGINT == 130, stderr
    assert "Traceback" not in stderr, stderr
    stop_lines = [line for line in rest.splitlines() if not line.startswith("step ")]
    assert len(stop_lines) == 1, rest
    match = re.fullmatch(r"SIGINT: stopped at step (\d+), last test (\S+); (.+)", stop_lines[0])
    assert match and match[3] == str(tmp_path / "c"), stop_lines
    with open(tmp_path / "c" / "summary.json") as f:
        summary = json.load(f)
    assert summary["interrupted"] is True
    stopped_at = int(match[1])
    assert NUM_STEPS <= stopped_at < 1_000_000 and summary["eval_curve"][-1][0] <= stopped_at
    assert summary["metrics"]["final_test_return"] == summary["eval_curve"][-1][1]
    assert match[2] == f"{summary['eval_curve'][-1][1]:.3f}"
    assert summary["sps"] == pytest.approx(stopped_at / summary["wall_time"])
