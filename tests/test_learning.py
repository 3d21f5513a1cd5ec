"""Learning smoke tests, one per family: a short run of the script on an easy task must clearly
beat a random policy. Seeds are fixed, so each run is deterministic on one machine; the
thresholds are about 3x a random policy's return and well below what the runs reach (the
numbers in each docstring), so they test that the update learns, not a tuned outcome."""

from __future__ import annotations

from conftest import SAC, run_in_process


def test_sac_learns_the_dense_cartpole(tmp_path):
    """3,000 steps on the dense reward (--sparsity 1.0). A uniform random policy's eval return
    is 16.6 on average (200 episodes); seeds 1 and 2 end at 125 and 159 (best 178 and 200)."""
    argv = [
        *("--sparsity", "1.0", "--total-timesteps", "3000", "--learning-starts", "500"),
        *("--batch-size", "64", "--hidden-dim", "64", "--eval-frequency", "1000"),
        *("--eval-episodes", "5", "--no-progress-bar", "--run-dir", str(tmp_path)),
    ]
    summary = run_in_process(SAC, argv)["summary"]
    assert summary["metrics"]["final_eval_return"] > 50.0, summary["eval_curve"]


def test_sac_learns_another_continuous_control_task(tmp_path):
    """Pendulum-v1 through --env-id (torque rescaled to [-1, 1], no distractors), 4,000 steps.
    The evaluation return right after the first 1,000 updates is -1,502 and -1,844 on seeds 1
    and 2; at step 4,000 they reach -890 and -916. The threshold sits halfway."""
    argv = [
        *("--env-id", "Pendulum-v1", "--noise-dims", "0", "--total-timesteps", "4000"),
        *("--learning-starts", "1000", "--batch-size", "128", "--hidden-dim", "64"),
        *("--eval-frequency", "1000", "--eval-episodes", "5", "--seed", "1"),
        *("--no-progress-bar", "--run-dir", str(tmp_path)),
    ]
    summary = run_in_process(SAC, argv)["summary"]
    assert summary["metrics"]["final_eval_return"] > -1200.0, summary["eval_curve"]


def test_ppo_learns_an_empty_grid(tmp_path):
    """ppo_crossing.py on MiniGrid-Empty-5x5 (same 147-value view, 7 actions) through --env-id,
    16,384 steps. A uniform random policy's return is 0.18 on average (300 episodes); seeds 1
    and 2 reach train returns of 0.91 and 0.94, test returns of 0.92 and 0.93."""
    argv = [
        *("--env-id", "MiniGrid-Empty-5x5-v0"),
        *("--total-timesteps", "16384", "--eval-frequency", "16384"),
        *("--eval-episodes", "5", "--no-progress-bar", "--run-dir", str(tmp_path)),
    ]
    metrics = run_in_process("ppo_crossing.py", argv)["summary"]["metrics"]
    assert metrics["final_train_return"] > 0.6, metrics
    assert metrics["final_test_return"] > 0.6, metrics
