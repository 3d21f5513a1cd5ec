"""The mujoco-distractors grid end to end, shrunk: each HalfCheetah method's own command with a
tiny budget runs, lands in the grid's layout, counts as finished, and feeds the diagnostics
report."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from _bench_helpers import hand_probability_of_improvement, write_run
from conftest import REPO_ROOT

from bench import diagnostics
from bench.experiments import build_grid
from bench.mujoco import task_of, write_mujoco_report
from bench.runs import load_runs

# Appended to each command (the last value of a flag wins): 300 steps, 100 of them random.
TINY = [
    *("--total-timesteps", "300", "--learning-starts", "100", "--buffer-size", "1000"),
    *("--batch-size", "32", "--hidden-dim", "32", "--eval-frequency", "300"),
    *("--eval-episodes", "1", "--transition-hidden-dim", "32", "--no-progress-bar"),
]


def test_a_tiny_halfcheetah_grid_runs_and_reports(tmp_path):
    pytest.importorskip("mujoco")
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
    write_mujoco_report(str(root), str(tmp_path / "out"))
    report = (tmp_path / "out" / "mujoco-distractors.md").read_text()
    assert "## HalfCheetah-v5" in report and "5 finished runs" in report
    assert (tmp_path / "out" / "mujoco-distractors.png").stat().st_size > 10_000


def test_task_of_a_method():
    assert task_of("deeps-model-only-halfcheetah-32d") == "halfcheetah"
    assert task_of("sac-walker2d") == "walker2d"


def summaries(root, method, finals):
    """A finished run per final return, with a clean code version and a two-point curve."""
    for seed, final in enumerate(finals, start=1):
        write_run(
            root,
            "mujoco-distractors",
            f"{method}__noise1.0__seed{seed}",
            {
                "code_version": "0123456789ab",
                "args": {"total_timesteps": 100_000},
                "metrics": {"final_eval_return": final},
                "eval_curve": [[50_000, final / 2, 0.0], [100_000, final, 0.0]],
            },
        )


def test_the_report_per_task_and_setting_on_known_scores(tmp_path):
    """SAC 1000..1400 without distractors (mean 1200, std 158) and 500, 600, 700, 800, 1500
    with 32 (mean 820, std 396): drop 380, 32% of 1200; an IQM of 5 runs trims one from each
    side: the mean of the middle three, 1200 and 700. DeePS above every SAC run with 32 dims:
    P = 1; interleaved without: by hand."""
    root = tmp_path / "bench"
    sac, sac32 = [1000.0, 1100.0, 1200.0, 1300.0, 1400.0], [500.0, 600.0, 700.0, 800.0, 1500.0]
    deeps, deeps32 = [1050.0, 1150.0, 1250.0, 1350.0, 1450.0], [2000.0] * 4 + [2100.0]
    summaries(root, "sac-halfcheetah", sac)
    summaries(root, "sac-halfcheetah-32d", sac32)
    summaries(root, "deeps-halfcheetah", deeps)
    summaries(root, "deeps-halfcheetah-32d", deeps32)
    summaries(root, "dbc-halfcheetah", [900.0, 950.0])  # too few runs for an IQM
    summaries(root, "deeps-model-only-halfcheetah", [1000.0])  # one run: no interval
    summaries(root, "deeps-model-only-halfcheetah-32d", [750.0])
    write_mujoco_report(str(root), str(tmp_path / "out"))
    text = (tmp_path / "out" / "mujoco-distractors.md").read_text()
    assert "## Walker2d-v5" not in text  # no runs there
    # mean (std), runs, drop with its interval, drop as a share
    row = next(line for line in text.splitlines() if line.startswith("| SAC | 1200 (158) |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1:4] == ["1200 (158)", "820 (396)", "5/5"]
    assert cells[4].startswith("380 [") and cells[5] == "32%"
    assert "| DBC | 925 (35) | – | 2/0 | – | – |" in text
    # IQM: the middle three of five; the two DBC runs' "IQM" is their mean
    assert "| SAC | no distractors | 5 | 1200 [" in text
    assert "| SAC | 32 dims | 5 | 700 [" in text
    assert "| DBC | no distractors | 2 | 925 [" in text and "(mean)" in text
    # probability of improvement, in the same setting only
    by_hand = hand_probability_of_improvement([np.array(deeps)], [np.array(sac)])
    assert f"| SAC | no distractors | 5 / 5 | {by_hand:.2f} |" in text
    interleaved = next(
        line for line in text.splitlines() if line.startswith("| SAC | no distractors | 5 / 5")
    )
    assert interleaved.endswith("|  |")  # an interval that is not a point needs no note
    assert (
        "| SAC | 32 dims | 5 / 5 | 1.00 | [1.00, 1.00] | point interval: every DeePS run " in text
    )
    # a cell of one run has no interval, and the intro says cells under 5 runs are a first look
    assert (
        "| DeePS, model only | 1000 | 750 | 1/1 | 250 (one run each: no interval) | 25% |" in text
    )
    assert "| DeePS, model only | no distractors | 1 | 1000 (one run: no interval) | " in text
    assert "a cell with fewer runs (the `runs` columns) is a first look" in text
    assert "| DeePS, model only | 32 dims | 5 / 1 | 1.00 | [1.00, 1.00] | point interval" in text
    assert "| DBC | 32 dims |" not in text
