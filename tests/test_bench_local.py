"""Tests of bench/local.py: the local sweep runner (resume, locks, failures, logs, one thread per
run) on a stand-in training script."""

from __future__ import annotations

import os
import sys
from dataclasses import replace

import pytest
from _bench_helpers import UNFINISHED_SUMMARIES, calls, fake_job, names

from bench import local, runs
from bench.experiments import Job
from bench.local import run_grid, run_job


def test_run_grid_names_the_runs_that_diverged(tmp_path, capsys):
    jobs = [fake_job(tmp_path, "a"), fake_job(tmp_path, "b")]
    command = (*jobs[1].command[:-1], "loss qf1_loss became inf at step 9")
    jobs[1] = replace(jobs[1], command=command)
    result = run_grid(jobs, workers=1, cwd=str(tmp_path))
    assert names(result["done"]) == {("a", 0), ("b", 0)}
    out = capsys.readouterr().out
    assert "DIVERGED, scored at its last evaluation: b: loss qf1_loss became inf at step 9" in out
    assert "DIVERGED, scored at its last evaluation: a" not in out


def test_run_grid_resumes(tmp_path, capsys):
    jobs = [fake_job(tmp_path, name) for name in ("a", "b", "c")]
    jobs[1].run_path.mkdir(parents=True)
    (jobs[1].run_path / "summary.json").write_text("{}")
    result = run_grid(jobs, workers=2, cwd=str(tmp_path))
    assert result["skipped"] == [jobs[1]] and result["failed"] == []
    assert names(result["done"]) == {("a", 0), ("c", 0)}
    assert calls(tmp_path) == ["a", "c"]
    assert not jobs[1].log_path.exists()
    assert "3 runs in the grid, 1 already finished, 2 to run" in capsys.readouterr().out

    again = run_grid(jobs, workers=2, cwd=str(tmp_path))
    assert again["skipped"] == jobs and again["done"] == [] and again["failed"] == []
    assert calls(tmp_path) == ["a", "c"]  # nothing ran the second time


def test_run_grid_leaves_a_locked_run_to_its_holder_and_runs_once(tmp_path, capsys):
    """Two sweeps over one grid never run the same run: a run whose lock another holder has (here
    a second open file of this test) is left to it; a lock file nobody holds (a sweep that was
    killed) does not stop a run; a run finished by another sweep after this one listed it is not
    run again. Each lock is released after its run."""
    busy, stale, free = (fake_job(tmp_path, name) for name in ("busy", "stale", "free"))
    holder = runs.take_lock(busy)
    runs.lock_path(stale).write_text("some-host 12345\n")  # left behind, not held
    result = run_grid([busy, stale, free], workers=1, cwd=str(tmp_path))
    assert result["busy"] == [busy]
    assert names(result["done"]) == {("stale", 0), ("free", 0)}
    assert calls(tmp_path) == ["free", "stale"]
    assert "run or finished by another process" in capsys.readouterr().out
    assert runs.take_lock(busy) is None  # still held by its holder
    os.close(holder)
    again = runs.take_lock(stale)  # released after the run
    assert again is not None
    os.close(again)
    # Listed before another sweep finished it: the lock is free, but summary.json now exists.
    late = fake_job(tmp_path, "late")
    late.run_path.mkdir(parents=True)
    (late.run_path / "summary.json").write_text("{}")
    assert local.run_locked(late, str(tmp_path)) is None
    assert "late" not in calls(tmp_path)


def test_an_interrupted_run_restarts_in_a_clean_folder(tmp_path):
    """A run killed before its summary.json left a partial folder (an event file): the resumed
    sweep removes it, so the new run's events do not mix with the old ones."""
    job = fake_job(tmp_path, "resumed")
    job.run_path.mkdir(parents=True)
    (job.run_path / "events.out.tfevents.1.old").write_text("partial")
    result = run_grid([job], workers=1, cwd=str(tmp_path))
    assert names(result["done"]) == {("resumed", 0)}
    assert sorted(p.name for p in job.run_path.iterdir()) == ["summary.json"]


def test_a_failed_run_is_reported_and_the_others_finish(tmp_path, capsys):
    jobs = [
        fake_job(tmp_path, "crashes", code=3, writes_summary=False),
        fake_job(tmp_path, "ok1"),
        fake_job(tmp_path, "no-summary", code=0, writes_summary=False),
        fake_job(tmp_path, "ok2"),
    ]
    result = run_grid(jobs, workers=2, cwd=str(tmp_path))
    assert names(result["failed"]) == {("crashes", 3), ("no-summary", 0)}
    assert names(result["done"]) == {("ok1", 0), ("ok2", 0)}
    assert calls(tmp_path) == sorted(job.name for job in jobs)
    out = capsys.readouterr().out
    for job, code in result["failed"]:
        assert f"FAILED (exit {code}): {job.name}; log: {job.log_path}" in out
    for job in jobs:
        log = job.log_path.read_text()
        assert f"stdout of {job.name}" in log and f"stderr of {job.name}" in log


def test_a_run_that_cannot_start_is_reported_and_the_others_finish(tmp_path, capsys):
    broken = fake_job(tmp_path, "broken")
    broken = Job(**{**vars(broken), "command": (str(tmp_path / "no-such-python"), "-c", "")})
    jobs = [broken, fake_job(tmp_path, "ok")]
    result = run_grid(jobs, workers=1, cwd=str(tmp_path))
    assert names(result["done"]) == {("ok", 0)}
    assert [job.name for job, _ in result["failed"]] == ["broken"]
    assert f"broken; log: {broken.log_path}" in capsys.readouterr().out


@pytest.mark.parametrize("code", [0, 5])
def test_run_job_uses_one_thread_and_the_cwd(code, tmp_path, monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "7")
    job = fake_job(tmp_path, "threads", code=code)
    assert run_job(job, cwd=str(tmp_path)) == code
    assert f"threads 1 cwd {tmp_path}" in job.log_path.read_text()


@pytest.mark.parametrize("case", list(UNFINISHED_SUMMARIES))
def test_a_run_whose_summary_does_not_count_runs_again_in_a_clean_folder(case, tmp_path, capsys):
    """A corrupt, truncated or interrupted run's summary.json leaves the run unfinished: the
    sweep names it in one line on stderr and runs it again from an empty folder."""
    job, finished = fake_job(tmp_path, "again"), fake_job(tmp_path, "finished")
    for run_path in (job.run_path, finished.run_path):
        run_path.mkdir(parents=True)
        (run_path / "events.out.tfevents.1.old").write_text("first attempt")
    (job.run_path / "summary.json").write_text(UNFINISHED_SUMMARIES[case][0])
    (finished.run_path / "summary.json").write_text("{}")  # no "interrupted" key: finished
    result = run_grid([job, finished], workers=1, cwd=str(tmp_path))
    assert names(result["done"]) == {("again", 0)} and result["skipped"] == [finished]
    assert calls(tmp_path) == ["again"]
    assert sorted(p.name for p in job.run_path.iterdir()) == ["summary.json"]
    assert (job.run_path / "summary.json").read_text() == "{}"
    captured = capsys.readouterr()
    assert "2 runs in the grid, 1 already finished, 1 to run" in captured.out
    # stderr holds the progress bar too: the summary's line is the one that names a file
    (line,) = [line for line in captured.err.splitlines() if "summary.json" in line]
    assert line.startswith(f"runs again: {job.run_path / 'summary.json'}: ")
    assert UNFINISHED_SUMMARIES[case][1] in line


def test_a_run_that_ends_with_an_interrupted_summary_has_failed(tmp_path, capsys):
    """A script stopped by a signal writes "interrupted": true; even with exit status 0 the run
    is listed as failed, not done."""
    job = fake_job(tmp_path, "stopped")
    write = "import pathlib, sys; p = pathlib.Path(sys.argv[1]); p.mkdir(parents=True); "
    write += '(p / "summary.json").write_text(\'{"interrupted": true}\')'
    job = replace(job, command=(sys.executable, "-c", write, str(job.run_path)))
    result = run_grid([job], workers=1, cwd=str(tmp_path))
    assert names(result["failed"]) == {("stopped", 0)} and result["done"] == []
    assert f"FAILED (exit 0): stopped; log: {job.log_path}" in capsys.readouterr().out
