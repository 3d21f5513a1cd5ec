"""The mujoco-distractors grid end to end, shrunk: each HalfCheetah method's own command with a
tiny budget runs, lands in the grid's layout, counts as finished, and feeds the diagnostics
report."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from conftest import REPO_ROOT

from bench import diagnostics
from bench.experiments import build_grid
from bench.runs import load_runs

pytest.importorskip("mujoco")

# Appended to each command (the last value of a flag wins): 300 steps, 100 of them random.
TINY = [
    *("--total-timesteps", "300", "--learning-starts", "100", "--buffer-size", "1000"),
    *("--batch-size", "32", "--hidden-dim", "32", "--eval-frequency", "300"),
    *("--eval-episodes", "1", "--transition-hidden-dim", "32", "--no-progress-bar"),
]


def test_a_tiny_halfcheetah_grid_runs_and_reports(tmp_path):
    root = tmp_path / "bench"
    jobs = [
        job
        for job in build_grid("mujoco-distractors", 1, root=str(root))
        if job.method.endswith("-halfcheetah-32d") or job.method == "sac-halfcheetah"
    ]
    assert len(jobs) == 5
    for job in jobs:
        sac = job.command[1].endswith("sac_continuous_cartpole.py")  # no forward model
        extra = TINY[:-3] + TINY[-1:] if sac else TINY
        result = subprocess.run(
            [sys.executable, *job.command[1:], *extra],
            cwd=REPO_ROOT,
            capture_output=True,
            text=True,
            timeout=600,
            env={**os.environ, "OMP_NUM_THREADS": "1"},
        )
        assert result.returncode == 0, (job.name, result.stderr[-2000:])
        summary = json.loads((job.run_path / "summary.json").read_text())
        assert summary["args"]["env_id"] == "HalfCheetah-v5"
        assert summary["args"]["noise_dims"] == (0 if job.method == "sac-halfcheetah" else 32)
        # no burst: one update per step from step 100 on
        assert summary["metrics"]["num_updates"] == 300 - 100 + 1
        assert summary["args"]["initial_burst"] is False and summary["args"]["init_alpha"] == 1.0
        # the report reads clean commits only; the working tree under test may be edited
        summary["code_version"] = "0123456789ab"
        (job.run_path / "summary.json").write_text(json.dumps(summary))
    runs = load_runs("mujoco-distractors", str(root))
    assert sorted(r["method"] for r in runs) == sorted(j.method for j in jobs)
    diagnostics.write_diagnostics_report("mujoco-distractors", str(root), str(tmp_path / "out"))
    text = (tmp_path / "out" / "mujoco-distractors-metric.md").read_text()
    for method in ("dbc", "deeps", "deeps-model-only"):  # the three runs with a metric
        assert f"| {method}-halfcheetah-32d__noise1.0__seed1 |" in text
