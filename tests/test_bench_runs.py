"""Tests of bench/runs.py: run locks, the run-folder parser, curves read back from summary.json,
what counts as a finished run, and the working tree's git commit."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
from _bench_helpers import UNFINISHED_SUMMARIES, fake_job, write_run

from bench import runs
from bench.runs import load_runs


def test_a_run_holds_its_lock_until_its_own_process_ends(tmp_path):
    """The run's process inherits the lock: a sweep killed while its run goes on does not free
    the run for another sweep."""
    job = fake_job(tmp_path, "child")
    fd = runs.take_lock(job)
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"], pass_fds=(fd,))
    try:
        os.close(fd)  # the sweep lets go (or dies); the run's process still holds the lock
        assert runs.take_lock(job) is None
    finally:
        child.kill()
        child.wait()
    fd = runs.take_lock(job)
    assert fd is not None
    os.close(fd)


@pytest.mark.parametrize(
    "experiment, folders, expected",
    [
        (
            "sparse-cartpole",
            [
                "deeps-normalize-ir__noise0.5__seed3",
                "sac__noise1.0__seed12__steps5000",
                "ppo__seed1",  # a crossing method
                "bogus__noise0.0__seed1",
                "logs",
            ],
            [("deeps-normalize-ir", 0.5, 3, None), ("sac", 1.0, 12, 5000)],
        ),
        (
            "crossing",
            ["rapid__seed4__steps100", "deeps__seed2", "deeps-ir__noise0.1__seed1"],
            [("deeps", None, 2, None), ("rapid", None, 4, 100)],
        ),
    ],
)
def test_load_runs_parses_folder_names(experiment, folders, expected, tmp_path):
    for i, name in enumerate(folders):
        write_run(tmp_path, experiment, name, {"metrics": {"i": i}})
    write_run(tmp_path, experiment, "dbc__noise0.0__seed2")  # unfinished: no summary.json
    runs = load_runs(experiment, str(tmp_path))
    got = sorted((r["method"], r["noise"], r["seed"], r["steps"]) for r in runs)
    assert got == sorted(expected)
    for r in runs:
        assert r["summary"] == {"metrics": {"i": folders.index(r["path"].name)}}
        assert r["path"].parent == tmp_path / experiment


def test_curves_fall_back_to_the_summary_without_event_files(tmp_path):
    summary = {"eval_curve": [[100, 1.0], [200, 3.0]], "train_curve": [[100, 0.5]]}
    run = {"path": tmp_path, "summary": summary}
    steps, values = runs.run_curve(run, "eval/test_return")
    np.testing.assert_array_equal(steps, [100, 200])
    np.testing.assert_array_equal(values, [1.0, 3.0])
    steps, values = runs.run_curve(run, "charts/train_return")
    np.testing.assert_array_equal(values, [0.5])
    assert len(runs.run_curve({"path": tmp_path, "summary": {}}, "eval/test_return")[0]) == 0


@pytest.mark.parametrize("case", list(UNFINISHED_SUMMARIES))
def test_a_summary_that_does_not_count_leaves_the_run_unfinished(case, tmp_path, capsys):
    text, why = UNFINISHED_SUMMARIES[case]
    (tmp_path / "summary.json").write_text(text)
    summary, reason = runs.read_summary(tmp_path)
    assert summary is None and why in reason
    assert not runs.is_finished(tmp_path)
    assert capsys.readouterr().err == ""  # quiet without a note
    assert not runs.is_finished(tmp_path, "runs again")
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"runs again: {tmp_path / 'summary.json'}: ")
    assert why in lines[0]


@pytest.mark.parametrize(
    "text, expected",
    [
        ('{"metrics": {"final_eval_return": 3.5}}', {"metrics": {"final_eval_return": 3.5}}),
        ('{"interrupted": false, "sps": 1.0}', {"interrupted": False, "sps": 1.0}),
    ],
)
def test_a_summary_without_interrupted_true_is_finished(text, expected, tmp_path, capsys):
    (tmp_path / "summary.json").write_text(text)
    assert runs.read_summary(tmp_path) == (expected, None)
    assert runs.is_finished(tmp_path, "runs again")
    assert capsys.readouterr().err == ""


def test_a_missing_summary_is_unfinished_and_not_named(tmp_path, capsys):
    assert runs.read_summary(tmp_path) == (None, None)
    assert not runs.is_finished(tmp_path, "runs again")
    assert capsys.readouterr().err == ""


def test_load_runs_leaves_out_unfinished_summaries_and_names_each(tmp_path, capsys):
    write_run(tmp_path, "crossing", "ppo__seed1", {"metrics": {}})
    for seed, case in enumerate(UNFINISHED_SUMMARIES, 2):
        path = write_run(tmp_path, "crossing", f"ppo__seed{seed}")
        (path / "summary.json").write_text(UNFINISHED_SUMMARIES[case][0])
    assert [r["path"].name for r in load_runs("crossing", str(tmp_path))] == ["ppo__seed1"]
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == len(UNFINISHED_SUMMARIES)
    for seed, (case, line) in enumerate(zip(UNFINISHED_SUMMARIES, lines), 2):
        path = tmp_path / "crossing" / f"ppo__seed{seed}" / "summary.json"
        assert line.startswith(f"left out of the report: {path}: ")
        assert UNFINISHED_SUMMARIES[case][1] in line


def git(folder, *args: str) -> str:
    command = ["git", "-C", str(folder), "-c", "user.name=t", "-c", "user.email=t@example.org"]
    return subprocess.run([*command, *args], capture_output=True, text=True, check=True).stdout


def test_code_version_is_the_commit_and_dirty_only_for_tracked_python(tmp_path, monkeypatch):
    """12 characters of HEAD; "-dirty" once a tracked .py file differs, not for a Markdown edit
    or an untracked .py file; None outside a git checkout."""
    monkeypatch.setenv("GIT_CEILING_DIRECTORIES", str(tmp_path))
    repo = tmp_path / "repo"
    repo.mkdir()
    git(repo, "init", "-q")
    (repo / "train.py").write_text("x = 1\n")
    (repo / "notes.md").write_text("notes\n")
    git(repo, "add", "train.py", "notes.md")
    git(repo, "commit", "-q", "-m", "first")
    head = git(repo, "rev-parse", "HEAD").strip()
    assert runs.code_version(repo) == head[:12]
    (repo / "notes.md").write_text("more notes\n")
    (repo / "untracked.py").write_text("y = 2\n")
    assert runs.code_version(repo) == head[:12]
    (repo / "train.py").write_text("x = 2\n")
    assert runs.code_version(repo) == f"{head[:12]}-dirty"
    (tmp_path / "plain").mkdir()
    assert runs.code_version(tmp_path / "plain") is None
