"""The SAC family's CleanRL conventions and command-line behaviour: another env via --env-id,
videos, Weights & Biases (offline), evaluating a saved model, Ctrl-C / SIGTERM and bad input."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import DBC, DEEPS, REPO_ROOT, SAC, SCRIPTS, manual_eval_returns, run_cli

import dbc_sac
import deeps_sac
import sac_continuous_cartpole

MODULES = {SAC: sac_continuous_cartpole, DBC: dbc_sac, DEEPS: deeps_sac}
TINY = [
    *("--total-timesteps", "120", "--learning-starts", "60", "--batch-size", "16"),
    *("--hidden-dim", "16", "--eval-frequency", "60", "--eval-episodes", "2"),
    "--no-progress-bar",
]
SMALL_MODEL = {
    SAC: (),
    DBC: ("--transition-hidden-dim", "16"),
    DEEPS: ("--transition-hidden-dim", "16"),
}


@pytest.mark.parametrize("script", SCRIPTS)
def test_another_env_trains_with_distractors_and_rescaled_actions(script, tmp_path):
    """Pendulum-v1 (3 observations, torque in [-2, 2]) with 3 distractor dimensions: the run
    reaches the updates, the encoder reads 6 values, and the env's own (negative) reward is
    what evaluation returns."""
    argv = [*TINY, *SMALL_MODEL[script], "--env-id", "Pendulum-v1", "--noise-dims", "3"]
    argv += ["--noise", "1.0", "--save-model", "--run-name", "p"]
    result = run_cli(script, *argv, "--run-dir", str(tmp_path), cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-2000:]
    summary = json.loads((tmp_path / "p" / "summary.json").read_text())
    assert summary["args"]["env_id"] == "Pendulum-v1" and summary["metrics"]["num_updates"] == 120
    assert len(summary["eval_curve"]) == 2 and all(r < 0 for _, r in summary["eval_curve"])
    model = torch.load(tmp_path / "p" / "model.pt", weights_only=True)
    assert model["encoder"]["net.0.weight"].shape[1] == 3 + 3
    args = MODULES[script].Args(env_id="Pendulum-v1")
    env = MODULES[script].make_env(args)
    assert env.action_space.low.tolist() == [-1.0] and env.action_space.high.tolist() == [1.0]
    assert env.unwrapped.action_space.high.tolist() == [2.0]  # rescaled onto the env's bounds


def test_cartpole_options_and_unusable_envs_are_one_line_errors(tmp_path):
    cases = {
        ("--env-id", "Pendulum-v1", "--sparsity", "0.5"): "--sparsity applies to",
        ("--env-id", "Pendulum-v1", "--randomize-rewards"): "--randomize-rewards applies to",
        ("--env-id", "CartPole-v1"): "needs a bounded Box action",
        ("--env-id", "NoSuchEnv-v0"): "--env-id NoSuchEnv-v0",
        ("--seed", "1000"): "--seed must lie in 0 .. 999",
        ("--seed", "-1"): "--seed must lie in 0 .. 999",
        ("--learning-starts", "50", "--total-timesteps", "10"): "--learning-starts must lie in 0",
        ("--log-std-min", "2"): "--log-std-min must be a finite number < 2",
        ("--run-dir", str(tmp_path / "a_file" / "runs")): "error: cannot create the run folder",
    }
    (tmp_path / "a_file").write_text("not a folder")
    run_dir = tmp_path / "runs"
    for flags, message in cases.items():
        argv = [*flags] if "--run-dir" in flags else [*flags, "--run-dir", str(run_dir)]
        result = run_cli(SAC, *argv, cwd=tmp_path)
        assert result.returncode != 0 and message in result.stderr, (flags, result.stderr)
        assert len(result.stderr.strip().splitlines()) == 1, (flags, result.stderr)
        assert not run_dir.exists(), flags  # nothing created before the flags are checked


@pytest.mark.parametrize("script", [SAC, DEEPS])
def test_videos_tracking_and_evaluating_the_saved_model(script, tmp_path):
    """Training with --capture-video --track (W&B offline) records one video per evaluation
    and a W&B run; --eval-model then evaluates model.pt without training: the return it prints
    is that of the saved networks on the first evaluation's seeds, computed here by hand."""
    pytest.importorskip("moviepy")
    pytest.importorskip("wandb")
    env = {"WANDB_MODE": "offline", "WANDB_SILENT": "true", "WANDB_DIR": str(tmp_path)}
    argv = [*TINY, *SMALL_MODEL[script], "--capture-video", "--track", "--save-model"]
    result = subprocess.run(
        [sys.executable, str(REPO_ROOT / script), *argv, "--run-dir", str(tmp_path)]
        + ["--run-name", "train", "--seed", "4"],
        cwd=tmp_path,
        env={**os.environ, **env, "OMP_NUM_THREADS": "1"},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    run = tmp_path / "train"
    assert sorted(p.name for p in (run / "videos").glob("*.mp4")) == [
        "eval-episode-0.mp4",
        "eval-episode-1.mp4",
    ]
    assert all(p.stat().st_size > 1000 for p in (run / "videos").glob("*.mp4"))
    assert list((run / "wandb").glob("offline-run-*")), "no offline W&B run"

    result = run_cli(
        script,
        *("--eval-model", str(run / "model.pt"), "--capture-video", "--eval-episodes", "3"),
        *("--run-dir", str(tmp_path), "--run-name", "eval", "--seed", "5"),
        cwd=tmp_path,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    printed = float(result.stdout.strip().splitlines()[-1].split("eval return ")[1].split()[0])
    assert (tmp_path / "eval" / "videos" / "eval-episode-0.mp4").exists()
    assert not (tmp_path / "eval" / "summary.json").exists()  # nothing was trained
    mod = MODULES[script]
    saved = torch.load(run / "model.pt", weights_only=True)
    args = mod.Args(**saved["args"])
    encoder = mod.Encoder(12, args.feature_dim, *([None] if script != SAC else []))
    actor = mod.Actor(args.feature_dim, 1, args.hidden_dim)
    encoder.load_state_dict(saved["encoder"])
    actor.load_state_dict(saved["actor"])
    import envs

    expected = manual_eval_returns(mod, encoder, actor, args, envs.eval_seed(5, 0, 3), 3)
    assert printed == pytest.approx(expected.mean(), abs=0.051)


def wait_for_line(process: subprocess.Popen, text: str) -> None:
    for line in process.stdout:
        if text in line:
            return
    raise AssertionError(f"the run ended before printing {text!r}")


@pytest.mark.parametrize(
    ("signum", "name"), [(signal.SIGINT, "SIGINT"), (signal.SIGTERM, "SIGTERM")]
)
def test_an_interrupted_run_says_one_line_and_leaves_a_marked_summary(signum, name, tmp_path: Path):
    argv = [*TINY[:-1], "--total-timesteps", "100000", "--run-dir", str(tmp_path)]
    process = subprocess.Popen(
        [sys.executable, str(REPO_ROOT / SAC), *argv, "--run-name", "r", "--no-progress-bar"],
        cwd=tmp_path,
        env={**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        wait_for_line(process, "step 120: eval return")
        process.send_signal(signum)
        stdout, stderr = process.communicate(timeout=60)
    finally:
        process.kill()
    assert process.returncode == 128 + signum
    lines = stdout.strip().splitlines()  # after the evaluation lines: one line, no traceback
    assert stderr.strip() == "" and all(line.startswith("step ") for line in lines[:-1]), stderr
    assert lines[-1].startswith(f"{name}: stopped at step ")
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summary["interrupted"] is True
    curve = summary["eval_curve"]
    assert len(curve) >= 2 and summary["metrics"]["final_eval_return"] == curve[-1][1]
    assert list((tmp_path / "r").glob("events.out.tfevents.*"))


@pytest.mark.parametrize("script", SCRIPTS)
@pytest.mark.parametrize("floor", [-10.0, -5.0])
def test_the_policys_log_sigma_spans_its_floor_to_2(script, floor):
    """log sigma = floor + (2 - floor) (tanh(x) + 1) / 2: the floor for x -> -inf, 2 for
    x -> +inf, their midpoint at x = 0; --log-std-min sets the floor (default -10)."""
    mod = MODULES[script]
    args = mod.Args() if floor == -10.0 else mod.Args(log_std_min=floor)
    assert args.log_std_min == floor
    actor = mod.Actor(8, 1, 16, args.log_std_min)
    for bias, expected in ((-100.0, floor), (100.0, 2.0), (0.0, (floor + 2.0) / 2)):
        with torch.no_grad():
            actor.fc_logstd.weight.zero_()
            actor.fc_logstd.bias.fill_(bias)
        _, log_std = actor(torch.randn(4, 8))
        assert torch.allclose(log_std, torch.full_like(log_std, expected)), (bias, log_std)


def test_rescaled_actions_reach_the_env_bounds():
    """The actor's tanh output -1 and 1 becomes Pendulum's torque -2 and 2."""
    args = sac_continuous_cartpole.Args(env_id="Pendulum-v1", noise_dims=0)
    env = sac_continuous_cartpole.make_env(args)
    env.reset(seed=0)
    for action, torque in ((-1.0, -2.0), (1.0, 2.0), (0.25, 0.5)):
        env.step(np.array([action], dtype=np.float32))
        assert env.unwrapped.last_u == pytest.approx(torque)


@pytest.mark.parametrize("script", SCRIPTS)
def test_without_the_initial_burst_learning_makes_one_update_per_step(script, tmp_path):
    """--no-initial-burst (a standard SAC): steps 60 .. 120 make one update each, 61 in all,
    against 60 + 60 with the burst."""
    argv = [*TINY, *SMALL_MODEL[script], "--no-initial-burst", "--run-name", "b"]
    result = run_cli(script, *argv, "--run-dir", str(tmp_path), cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-2000:]
    summary = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert summary["metrics"]["num_updates"] == 120 - 60 + 1
