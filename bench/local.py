"""The local launcher: runs a grid's jobs on a pool of worker processes here, one torch thread
each, each job's output into its log, skipping finished runs (so rerunning resumes) and runs
that another `run` process holds, and lists the failed ones with their logs."""

from __future__ import annotations

import os
import shutil
import subprocess
from concurrent.futures import ThreadPoolExecutor, as_completed
from typing import Optional

from tqdm import tqdm

from bench.experiments import Job
from bench.runs import is_finished, lock_path, print_diverged, take_lock


def run_job(job: Job, cwd: str, threads: int = 1, keep_open: tuple[int, ...] = ()) -> int:
    """Runs one job with `threads` torch threads, its output into its log file; returns the exit
    code. `keep_open`: file descriptors the job's process inherits (the run's lock).

    A command that cannot start returns 127 with the reason in its log (the sweep goes on).
    """
    job.log_path.parent.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)}
    with open(job.log_path, "w") as log:
        try:
            return subprocess.run(
                job.command,
                cwd=cwd,
                env=env,
                stdout=log,
                stderr=subprocess.STDOUT,
                pass_fds=keep_open,
            ).returncode
        except OSError as error:
            log.write(f"could not start {job.command[:2]}: {error}\n")
            return 127


def run_locked(job: Job, cwd: str) -> Optional[int]:
    """run_job under the run's lock, in a clean run folder (an interrupted attempt's partial
    folder is removed). None: another `run` process holds the lock, or finished the run after
    this sweep listed it."""
    fd = take_lock(job)
    if fd is None:
        return None
    try:
        if is_finished(job.run_path):
            return None
        # An interrupted attempt left a partial folder (or a summary.json that does not count):
        # start clean, so no event files mix.
        shutil.rmtree(job.run_path, ignore_errors=True)
        return run_job(job, cwd, keep_open=(fd,))
    finally:
        os.close(fd)


def run_grid(jobs: list[Job], workers: int, cwd: str = ".") -> dict[str, list]:
    """Runs the unfinished jobs (runs.is_finished) on `workers` processes; one failure stops
    nothing. A run that another `run` process is running (its lock is held) or has finished is
    left to it ("busy")."""
    todo = [job for job in jobs if not is_finished(job.run_path, "runs again")]
    result = {"skipped": [j for j in jobs if j not in todo], "done": [], "failed": [], "busy": []}
    print(
        f"{len(jobs)} runs in the grid, {len(result['skipped'])} already finished, {len(todo)} to run"
    )
    with ThreadPoolExecutor(max_workers=workers) as pool, tqdm(total=len(todo), desc="runs") as bar:
        futures = {pool.submit(run_locked, job, cwd): job for job in todo}
        for future in as_completed(futures):
            job = futures[future]
            code = future.result()
            if code is None:
                result["busy"].append(job)
            else:
                ok = code == 0 and is_finished(job.run_path)
                result["done" if ok else "failed"].append((job, code))
            bar.update(1)
            bar.set_postfix(failed=len(result["failed"]))
    for job in result["busy"]:
        print(f"run or finished by another process (lock {lock_path(job)}): {job.name}")
    for job, code in result["failed"]:
        print(f"FAILED (exit {code}): {job.name}; log: {job.log_path}")
    print_diverged([job for job, _ in result["done"]])
    return result
