"""Tests of bench/slurm.py, `run --launcher slurm`, on submitit's local executor (no Slurm daemons):
the submitit parameters, one submission per run, resume, requeue, failures, and a real tiny run
through the CLI (tests/slurm_integration.sh runs a sweep against real Slurm daemons)."""

from __future__ import annotations

import json
import os
import shlex
from dataclasses import replace

import pytest
import tyro
from _bench_helpers import UNFINISHED_SUMMARIES, fake_job

from bench import cli, experiments, slurm
from bench.options import RunOptions
from bench.slurm import (
    make_slurm_executor,
    read_submission,
    run_on_cluster,
    slurm_parameters,
    submit_grid,
)

submitit = pytest.importorskip("submitit")


class LocalCluster:
    """submitit's local executor standing in for Slurm, and the queue that squeue would show:
    every job that has not ended is RUNNING."""

    def __init__(self, folder, parameters=None):
        parameters = parameters or {"timeout_min": 2, "cpus_per_task": 1}
        self.executor = make_slurm_executor(folder, parameters, cluster="local")
        self.jobs = []

    def map_array(self, *args):
        jobs = self.executor.map_array(*args)
        self.jobs += jobs
        return jobs

    def queue(self) -> dict[str, str]:
        return {job.job_id: "RUNNING" for job in self.jobs if not job.done()}


class NoCluster:
    """An executor that must not be used."""

    def map_array(self, *args):
        raise AssertionError("submitted a job")


def submit(jobs, cluster, **kwargs):
    return submit_grid(jobs, cluster, queue_states=cluster.queue, poll_seconds=0.1, **kwargs)


def parse_run(argv: list[str]) -> RunOptions:
    return tyro.cli(RunOptions, args=argv)


def test_slurm_options_become_submitit_parameters():
    cmd = parse_run(
        "--experiment crossing --slurm-partition gpu --slurm-time 90 --slurm-cpus-per-task 4 "
        "--slurm-mem 8G --slurm-array-parallelism 16 "
        "--slurm-additional account=rl qos=low constraint=a|b".split()
    )
    assert slurm_parameters(cmd) == {
        "timeout_min": 90,
        "cpus_per_task": 4,
        "slurm_job_name": "deeps-crossing",
        "slurm_partition": "gpu",
        "slurm_mem": "8G",
        "slurm_array_parallelism": 16,
        "slurm_additional_parameters": {"account": "rl", "qos": "low", "constraint": "a|b"},
    }
    defaults = slurm_parameters(parse_run(["--experiment", "crossing"]))
    assert defaults == {
        "timeout_min": 1440,
        "cpus_per_task": 1,
        "slurm_job_name": "deeps-crossing",
        "slurm_additional_parameters": {},
    }


def test_slurm_parameters_reach_the_sbatch_script(tmp_path, monkeypatch):
    # submitit's Slurm executor wants an `srun` on PATH; writing the script needs no cluster
    fake_bin = tmp_path / "bin"
    fake_bin.mkdir()
    (fake_bin / "srun").write_text("#!/bin/sh\nexit 1\n")
    (fake_bin / "srun").chmod(0o755)
    monkeypatch.setenv("PATH", f"{fake_bin}{os.pathsep}{os.environ['PATH']}")
    cmd = parse_run(
        "--experiment crossing --slurm-partition gpu --slurm-time 90 --slurm-mem 8G "
        "--slurm-additional account=rl".split()
    )
    executor = make_slurm_executor(tmp_path, slurm_parameters(cmd))
    script = executor._executor._make_submission_file_text("python -c pass", "UID")
    for line in ("--partition=gpu", "--time=90", "--mem=8G", "--cpus-per-task=1", "--account=rl"):
        assert f"#SBATCH {line}\n" in script


def test_a_bad_additional_option_is_an_error(capsys, monkeypatch):
    monkeypatch.setattr(slurm, "make_slurm_executor", NoCluster)
    argv = "run --experiment crossing --launcher slurm --slurm-additional account".split()
    assert cli.main(argv) == 2
    assert "--slurm-additional takes key=value items, got 'account'" in capsys.readouterr().err


def test_the_dry_run_is_the_same_for_both_launchers(capsys, monkeypatch):
    monkeypatch.setattr(slurm, "make_slurm_executor", NoCluster)
    argv = "run --experiment sparse-cartpole --seeds 2 --noise-levels 0.0 --dry-run".split()
    assert cli.main(argv) == 0
    local = capsys.readouterr().out
    assert cli.main([*argv, "--launcher", "slurm"]) == 0
    assert capsys.readouterr().out == local
    assert len(local.splitlines()) == 2 * len(experiments.METHODS["sparse-cartpole"])


def test_a_grid_is_submitted_once_and_finished_runs_are_skipped(tmp_path, capsys):
    jobs = [fake_job(tmp_path, name) for name in ("a", "b", "c")]
    # c's run diverges (its summary names the loss): it counts as done, and is named
    jobs[2] = replace(jobs[2], command=(*jobs[2].command[:-1], "loss x became nan at step 9"))
    jobs[1].run_path.mkdir(parents=True)
    (jobs[1].run_path / "summary.json").write_text("{}")
    cluster = LocalCluster(tmp_path / "submitit")
    result = submit(jobs, cluster, threads=2, wait=True)
    assert result["skipped"] == [jobs[1]]
    assert result["submitted"] == result["done"] == [jobs[0], jobs[2]]
    assert result["failed"] == []
    ids = [job.job_id for job in cluster.jobs]
    assert len(ids) == 2
    assert [read_submission(job)["job_id"] for job in (jobs[0], jobs[2])] == ids
    assert read_submission(jobs[0])["command"] == list(jobs[0].command)
    assert read_submission(jobs[1]) is None
    assert sorted((tmp_path / "calls.txt").read_text().split()) == ["a", "c"]
    for job in (jobs[0], jobs[2]):  # one thread per CPU asked for, the submitting folder
        assert f"stdout of {job.name} threads 2 cwd " in job.log_path.read_text()
    out = capsys.readouterr().out
    assert "3 runs in the grid, 1 already finished, 0 queued or running, 2 to submit" in out
    assert "3 of 3 runs finished, 0 failed" in out
    assert "DIVERGED, scored at its last evaluation: c: loss x became nan at step 9" in out
    assert "DIVERGED, scored at its last evaluation: a" not in out

    again = submit_grid(jobs, NoCluster(), wait=True, queue_states=lambda: {})
    assert again["skipped"] == jobs and again["submitted"] == []
    assert "nothing to submit" in capsys.readouterr().out


@pytest.mark.parametrize("state", ["PENDING", "RUNNING", "REQUEUED", "COMPLETING"])
def test_runs_queued_or_running_are_not_submitted_twice(state, tmp_path, capsys):
    jobs = [fake_job(tmp_path, name) for name in ("a", "b")]
    for task, job in enumerate(jobs):
        slurm.write_submission(job, f"41_{task}")
    queue = {"41_0": state, "41_1": state, "99": "RUNNING"}
    result = submit_grid(jobs, NoCluster(), queue_states=lambda: queue)
    assert result["queued"] == jobs and result["submitted"] == []
    out = capsys.readouterr().out
    assert "2 runs in the grid, 0 already finished, 2 queued or running, 0 to submit" in out
    assert "nothing to submit" in out


@pytest.mark.parametrize("queue", [{}, {"41_0": "FAILED"}, {"41_0": "TIMEOUT"}])
def test_a_run_whose_job_ended_without_a_summary_is_resubmitted(queue, tmp_path, capsys):
    job = fake_job(tmp_path, "a")
    slurm.write_submission(job, "41_0")
    cluster = LocalCluster(tmp_path / "submitit")
    queue_states = lambda: {**queue, **cluster.queue()}  # noqa: E731
    result = submit_grid([job], cluster, wait=True, queue_states=queue_states, poll_seconds=0.1)
    assert result["submitted"] == result["done"] == [job]
    assert read_submission(job)["job_id"] == cluster.jobs[0].job_id != "41_0"
    out = capsys.readouterr().out
    assert f"resubmitting a: Slurm job 41_0; log: {job.log_path}" in out


def test_failed_runs_are_listed_with_their_log_and_job_id(tmp_path, capsys):
    jobs = [
        fake_job(tmp_path, "crashes", code=3, writes_summary=False),
        fake_job(tmp_path, "ok"),
        fake_job(tmp_path, "no-summary", code=0, writes_summary=False),
    ]
    cluster = LocalCluster(tmp_path / "submitit")
    result = submit(jobs, cluster, wait=True)
    assert result["failed"] == [jobs[0], jobs[2]] and result["done"] == [jobs[1]]
    out = capsys.readouterr().out
    for job, slurm_job, code in zip(jobs, cluster.jobs, (3, 0, 0)):
        if job in result["failed"]:
            line = f"FAILED {job.name}: Slurm job {slurm_job.job_id}; log: {job.log_path}"
            assert line in out
            # the job itself failed, with the reason in submitit's stderr file
            assert f"{job.name} failed (exit {code}); log: {job.log_path}" in str(
                slurm_job.exception()
            )
    assert "1 of 3 runs finished, 2 failed" in out


def test_a_requeued_run_starts_over_in_a_clean_folder(tmp_path):
    job = fake_job(tmp_path, "a")
    # what an attempt killed by a preemption leaves: events, a model, a partial summary
    job.run_path.mkdir(parents=True)
    for name in ("events.out.tfevents.1.old", "model.pt", "summary.json.tmp"):
        (job.run_path / name).write_text("first attempt")
    job.log_path.parent.mkdir(parents=True)
    job.log_path.write_text("first attempt\n")
    assert run_on_cluster(job, str(tmp_path), threads=1) == 0
    assert sorted(p.name for p in job.run_path.iterdir()) == ["summary.json"]
    assert "first attempt" not in job.log_path.read_text()
    # a run that has finished is not run again
    assert run_on_cluster(job, str(tmp_path), threads=1) == 0
    assert (tmp_path / "calls.txt").read_text().split() == ["a"]


def test_a_run_that_fails_inside_its_job_raises(tmp_path):
    job = fake_job(tmp_path, "a", code=0, writes_summary=False)
    with pytest.raises(RuntimeError, match=f"a failed \\(exit 0\\); log: {job.log_path}"):
        run_on_cluster(job, str(tmp_path), threads=1)


def test_main_submits_a_real_tiny_run_and_resumes(tmp_path, monkeypatch, capsys):
    """A real 300-step SAC run through `main`, over a partial folder of an earlier attempt."""
    clusters = []

    def local_executor(folder, parameters):
        assert parameters["cpus_per_task"] == 1 and parameters["timeout_min"] == 5
        clusters.append(LocalCluster(folder, parameters))
        return clusters[-1]

    monkeypatch.setattr(slurm, "make_slurm_executor", local_executor)
    queue = lambda: {k: v for c in clusters for k, v in c.queue().items()}  # noqa: E731
    monkeypatch.setattr(slurm, "squeue_states", queue)
    monkeypatch.setattr(slurm, "SLURM_POLL_SECONDS", 0.2)
    root = tmp_path / "bench"
    argv = [
        *"run --experiment sparse-cartpole --methods sac --noise-levels 1.0 --seeds 1".split(),
        *"--total-timesteps 300 --launcher slurm --slurm-time 5 --root".split(),
        str(root),
    ]
    run_path = root / "sparse-cartpole" / "sac__noise1.0__seed1__steps300"
    run_path.mkdir(parents=True)
    (run_path / "events.out.tfevents.1.old").write_text("first attempt")
    assert cli.main(argv) == 0  # submits, does not wait
    out = capsys.readouterr().out
    assert "submitted 1 runs as Slurm job array" in out
    assert f"progress: squeue -u $USER; logs: {root / 'sparse-cartpole' / 'logs'}/" in out
    wait_command = shlex.join(["python", "benchmark.py", *argv, "--wait"])
    report = f"python benchmark.py report --experiment sparse-cartpole --root {root} "
    assert f"  {wait_command}\n" in out and f"  {report}--total-timesteps 300\n" in out
    assert cli.main([*argv, "--wait"]) == 0  # the run is queued: waits, submits nothing
    out = capsys.readouterr().out
    assert "1 queued or running, 0 to submit" in out and "1 of 1 runs finished, 0 failed" in out
    assert len(clusters[0].jobs) == 1 and len(clusters) == 2 and clusters[1].jobs == []
    files = sorted(p.name for p in run_path.iterdir())
    assert len(files) == 2 and files[0].startswith("events.out.tfevents.") and "old" not in files[0]
    assert files[1] == "summary.json"
    summary = json.loads((run_path / "summary.json").read_text())
    assert summary["args"]["total_timesteps"] == 300 and summary["args"]["noise"] == 1.0
    assert (
        "final eval return"
        in (root / "sparse-cartpole" / "logs" / f"{run_path.name}.log").read_text()
    )


@pytest.mark.parametrize("case", list(UNFINISHED_SUMMARIES))
def test_a_run_whose_summary_does_not_count_is_submitted_again(case, tmp_path, capsys):
    """A corrupt, truncated or interrupted summary.json: the run is not skipped (named in one
    line on stderr), and its job starts it over in a clean folder."""
    job = fake_job(tmp_path, "a")
    job.run_path.mkdir(parents=True)
    (job.run_path / "events.out.tfevents.1.old").write_text("first attempt")
    (job.run_path / "summary.json").write_text(UNFINISHED_SUMMARIES[case][0])
    assert run_on_cluster(job, str(tmp_path), threads=1) == 0
    assert sorted(p.name for p in job.run_path.iterdir()) == ["summary.json"]
    assert (job.run_path / "summary.json").read_text() == "{}"
    (job.run_path / "summary.json").write_text(UNFINISHED_SUMMARIES[case][0])
    with pytest.raises(AssertionError, match="submitted a job"):  # not skipped: submitted
        submit_grid([job], NoCluster(), queue_states=lambda: {})
    captured = capsys.readouterr()
    assert (
        "1 runs in the grid, 0 already finished, 0 queued or running, 1 to submit" in captured.out
    )
    (line,) = captured.err.splitlines()
    assert line.startswith(f"runs again: {job.run_path / 'summary.json'}: ")
    assert UNFINISHED_SUMMARIES[case][1] in line
