"""The Slurm launcher: one job array per grid through submitit. Each Slurm job runs one run's
command (the one `--dry-run` prints); `<root>/<experiment>/slurm/<run>.json` records its job id,
so that a run that is still queued or running is not submitted again."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Optional

from bench.experiments import Job
from bench.local import run_job
from bench.options import RunOptions
from bench.runs import is_finished, print_diverged

SLURM_POLL_SECONDS = 30  # how often `run --launcher slurm --wait` asks squeue

# squeue states of a job that has finished (squeue shows them for a few minutes after the end);
# every other state means the job is queued, running, or about to run again.
SLURM_ENDED_STATES = {
    "BOOT_FAIL",
    "CANCELLED",
    "COMPLETED",
    "DEADLINE",
    "FAILED",
    "NODE_FAIL",
    "OUT_OF_MEMORY",
    "PREEMPTED",
    "TIMEOUT",
}


def run_on_cluster(job: Job, cwd: str, threads: int) -> int:
    """The body of one Slurm job: runs `job` from a clean run folder, raises if it failed.

    A job that Slurm requeues (preemption, node failure) starts here again: the earlier
    attempt's partial folder is removed first, so that no event files of two attempts mix.
    """
    job = replace(job, run_path=Path(cwd) / job.run_path, log_path=Path(cwd) / job.log_path)
    if is_finished(job.run_path):
        return 0
    shutil.rmtree(job.run_path, ignore_errors=True)
    code = run_job(job, cwd, threads)
    if code != 0 or not is_finished(job.run_path):
        # an exception marks the Slurm job FAILED and puts the message into its .err file
        raise RuntimeError(f"{job.name} failed (exit {code}); log: {job.log_path}")
    return code


def squeue_states() -> dict[str, str]:
    """Job id -> state of the user's jobs in the Slurm queue, one line per array task."""
    out = subprocess.run(
        ["squeue", "--me", "--array", "--noheader", "--format=%i %T"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    return dict(line.split() for line in out.splitlines() if line.strip())


def slurm_folder(job: Job) -> Path:
    """`<root>/<experiment>/slurm/`: the grid's submission records and submitit's files."""
    return job.run_path.parent / "slurm"


def submission_path(job: Job) -> Path:
    return slurm_folder(job) / f"{job.name}.json"


def read_submission(job: Job) -> Optional[dict]:
    path = submission_path(job)
    return json.loads(path.read_text()) if path.exists() else None


def write_submission(job: Job, job_id: str) -> dict:
    path = submission_path(job)
    path.parent.mkdir(parents=True, exist_ok=True)
    record = {"job_id": job_id, "submitted": time.strftime("%Y-%m-%d %H:%M:%S")}
    record["command"] = list(job.command)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(record, indent=2))
    os.replace(tmp, path)
    return record


def slurm_parameters(cmd: RunOptions) -> dict:
    """submitit's executor parameters from the `run --slurm-*` options."""
    additional = {}
    for item in cmd.slurm_additional:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--slurm-additional takes key=value items, got {item!r}")
        additional[key] = value
    parameters = {
        "timeout_min": cmd.slurm_time,
        "cpus_per_task": cmd.slurm_cpus_per_task,
        "slurm_job_name": f"deeps-{cmd.experiment}",
        "slurm_additional_parameters": additional,
    }
    if cmd.slurm_partition is not None:
        parameters["slurm_partition"] = cmd.slurm_partition
    if cmd.slurm_mem is not None:
        parameters["slurm_mem"] = cmd.slurm_mem
    if cmd.slurm_array_parallelism is not None:
        parameters["slurm_array_parallelism"] = cmd.slurm_array_parallelism
    return parameters


def is_queued(record: Optional[dict], states: dict[str, str]) -> bool:
    """Whether the job of a submission record is pending, running or requeued."""
    return (
        record is not None and states.get(record["job_id"], "COMPLETED") not in SLURM_ENDED_STATES
    )


def submit_grid(
    jobs: list[Job],
    executor,
    threads: int = 1,
    wait: bool = False,
    queue_states: Callable[[], dict[str, str]] = squeue_states,
    poll_seconds: float = 30.0,
) -> dict[str, list]:
    """Submits the unfinished runs (runs.is_finished) that are not queued or running already,
    as one job array of `executor` (a submitit executor); with `wait`, waits for every queued
    run of the grid to end and lists the failed ones with their log and Slurm job id."""
    finished = [job for job in jobs if is_finished(job.run_path, "runs again")]
    records = {job.name: read_submission(job) for job in jobs if job not in finished}
    records = {name: record for name, record in records.items() if record}
    states = queue_states() if records else {}  # nothing submitted before: no need for Slurm
    queued = [job for job in jobs if is_queued(records.get(job.name), states)]
    todo = [job for job in jobs if job not in finished and job not in queued]
    result = {"skipped": finished, "queued": queued, "submitted": todo, "done": [], "failed": []}
    print(
        f"{len(jobs)} runs in the grid, {len(finished)} already finished, {len(queued)} queued "
        f"or running, {len(todo)} to submit"
    )
    for job in todo:
        if job.name in records:  # its job ended without finishing the run
            print(f"resubmitting {job.name}: {failure_note(job, records[job.name])}")
    if todo:
        cwd = os.getcwd()
        submitted = executor.map_array(
            run_on_cluster, todo, [cwd] * len(todo), [threads] * len(todo)
        )
        for job, slurm_job in zip(todo, submitted):
            records[job.name] = write_submission(job, slurm_job.job_id)
        print(f"submitted {len(todo)} runs as Slurm job array {submitted[0].job_id.split('_')[0]}")
    else:
        print("nothing to submit")
    if not wait:
        return result
    waiting = queued + todo
    while True:
        states = queue_states()  # one squeue call per poll, for the whole grid
        if not any(is_queued(records[job.name], states) for job in waiting):
            break
        time.sleep(poll_seconds)
    for job in waiting:
        ok = is_finished(job.run_path)
        result["done" if ok else "failed"].append(job)
    for job in result["failed"]:
        print(f"FAILED {job.name}: {failure_note(job, records[job.name])}")
    print_diverged(result["done"])
    finished_now = len(finished) + len(result["done"])
    print(f"{finished_now} of {len(jobs)} runs finished, {len(result['failed'])} failed")
    return result


def failure_note(job: Job, record: dict) -> str:
    """Where to look: the run's log, and submitit's Slurm output (time limit, memory, ...)."""
    slurm_err = slurm_folder(job) / "submitit" / f"{record['job_id']}_0_log.err"
    return f"Slurm job {record['job_id']}; log: {job.log_path}; Slurm's stderr: {slurm_err}"


def make_slurm_executor(folder: Path, parameters: dict, cluster: str = "slurm"):
    """A submitit executor (its scripts and Slurm's output go into `folder`)."""
    import submitit  # optional: pip install -e ".[cluster]"

    executor = submitit.AutoExecutor(folder=folder, cluster=cluster)
    executor.update_parameters(**parameters)
    return executor


# ---------------------------------------------------------------------------------------------
# Statistics on rliable (Agarwal et al. 2021, "Deep RL at the edge of the statistical
# precipice"): interquartile mean and mean with stratified-bootstrap intervals, probability of
# improvement, performance profiles. A cell is the runs of one method at one setting (noise
# level, or crossing's train / test column); the bootstrap resamples runs within each cell.
