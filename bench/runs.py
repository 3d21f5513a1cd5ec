"""Run bookkeeping: a run's folder and its summary.json (finished, or why not), the lock that
keeps two `run` processes off one run, the finished runs of an experiment as the report reads
them (method, noise, seed, summary, path), their curves and final scores, and the git commit
of the working tree.

A run is finished when its folder holds a summary.json that is a JSON object and does not say
`"interrupted": true`. A corrupt or truncated summary.json, or an interrupted run's, leaves the
run unfinished: `run` runs it again in a clean folder and `report` leaves it out, each naming
the file in one line on stderr.
"""

from __future__ import annotations

import fcntl
import json
import os
import socket
import subprocess
import sys
from pathlib import Path
from typing import Optional

import numpy as np

from bench.experiments import METHODS, PROJECT_DIR, SHARED_POINTS, Job, shared_with

SUMMARY_FILE = "summary.json"


def read_summary(run_path: Path) -> tuple[Optional[dict], Optional[str]]:
    """A run's summary.json, and why it does not make the run finished: (summary, None) for a
    finished run, (None, None) where there is no summary.json, (None, why) where it cannot be
    read, is not a JSON object (a corrupt or truncated file) or says `"interrupted": true`."""
    path = run_path / SUMMARY_FILE
    try:
        summary = json.loads(path.read_text())
    except FileNotFoundError:
        return None, None
    except (ValueError, UnicodeDecodeError) as error:  # json.JSONDecodeError is a ValueError
        return None, f"corrupt or truncated ({error})"
    except OSError as error:
        return None, f"unreadable ({error})"
    if not isinstance(summary, dict):
        return None, f"corrupt or truncated (a JSON {type(summary).__name__}, not an object)"
    if summary.get("interrupted"):
        return None, 'the run was interrupted ("interrupted": true)'
    return summary, None


def is_finished(run_path: Path, note: str = "") -> bool:
    """Whether the run finished (read_summary). With `note`, a summary.json that does not
    count is named in one line on stderr: `<note>: <path>: <why>`."""
    summary, why = read_summary(run_path)
    if why and note:
        print(f"{note}: {run_path / SUMMARY_FILE}: {why}", file=sys.stderr)
    return summary is not None


def lock_path(job: Job) -> Path:
    return job.log_path.with_suffix(".lock")


def take_lock(job: Job) -> Optional[int]:
    """Takes the run's lock (an exclusive flock on `<logs>/<run>.lock`) so that two `run`
    processes never run the same run at once; returns its file descriptor, or None if another
    process holds it. The kernel drops the lock when every holder has exited, so a killed sweep
    leaves no stale lock; the run's own process inherits it and holds it to its end."""
    path = lock_path(job)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_CREAT | os.O_WRONLY, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return None
    os.ftruncate(fd, 0)
    os.write(fd, f"{socket.gethostname()} {os.getpid()}\n".encode())  # who holds it, for people
    return fd


def print_diverged(jobs: list[Job]) -> None:
    """Names the finished runs that ended when a loss became NaN or infinite (SPEC 1)."""
    for job in jobs:
        summary, _ = read_summary(job.run_path)
        diverged = (summary or {}).get("diverged")
        if diverged:
            print(f"DIVERGED, scored at its last evaluation: {job.name}: {diverged}")


def load_runs(experiment: str, root: str = "bench_runs") -> list[dict]:
    """The finished runs of an experiment (is_finished): method, noise, seed, summary, run path (its shared
    points' runs from the other experiment's folder, SHARED_POINTS)."""
    runs = []
    folders = [experiment] + ([SHARED_POINTS[experiment][0]] if experiment in SHARED_POINTS else [])
    for folder in folders:
        runs += load_folder_runs(experiment, Path(root) / folder, folder != experiment)
    return runs


def load_folder_runs(experiment: str, folder: Path, shared_only: bool) -> list[dict]:
    """The finished runs of an experiment's methods in one folder; shared_only: only the points
    it shares with the folder's experiment."""
    runs = []
    for summary_path in sorted(folder.glob("*/summary.json")):
        name = summary_path.parent.name
        method, *rest = name.split("__")
        if method not in METHODS[experiment]:
            continue
        parts = {"noise": None, "steps": None}
        for part in rest:
            for key in ("noise", "seed", "steps"):
                if part.startswith(key):
                    parts[key] = (
                        float(part[len(key) :]) if key == "noise" else int(part[len(key) :])
                    )
        if shared_only and shared_with(experiment, method, parts["noise"]) is None:
            continue  # the other experiment's own point, not one of the shared ones
        summary, why = read_summary(summary_path.parent)
        if summary is None:  # not finished after all
            if why:
                print(f"left out of the report: {summary_path}: {why}", file=sys.stderr)
            continue
        runs.append({"method": method, **parts, "summary": summary, "path": summary_path.parent})
    return runs


def read_curve(run_path: Path, tag: str) -> tuple[np.ndarray, np.ndarray]:
    """(steps, values) of one scalar tag from a run's TensorBoard event file."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_path), size_guidance={"scalars": 0})
    acc.Reload()
    if tag not in acc.Tags()["scalars"]:
        return np.zeros(0), np.zeros(0)
    events = acc.Scalars(tag)
    return np.array([e.step for e in events]), np.array([e.value for e in events])


# tag -> (summary.json curve, its value column): where a curve is kept beside the event file.
SUMMARY_CURVES = {
    "eval/episodic_return": ("eval_curve", 1),
    "eval/test_return": ("eval_curve", 1),
    "charts/train_return": ("train_curve", 1),
    "eval/unseen_return": ("unseen_curve", 1),
    "eval/unseen_return_greedy": ("unseen_curve", 2),
}


def run_curve(run: dict, tag: str) -> tuple[np.ndarray, np.ndarray]:
    """A run's curve from its event file, or from summary.json (coarser) where none is left."""
    steps, values = read_curve(run["path"], tag)
    key, column = SUMMARY_CURVES.get(tag, (None, 1))
    if not len(steps) and run["summary"].get(key):
        points = np.array(run["summary"][key], dtype=float)
        steps, values = points[:, 0], points[:, column]
    return steps, values


def final_scores(runs: list[dict], method: str, metric: str, noise: Optional[float]) -> np.ndarray:
    """One cell's final scores, a value per run that has the metric (a run from before the
    metric existed has none)."""
    values = [
        r["summary"]["metrics"].get(metric)
        for r in runs
        if r["method"] == method and r["noise"] == noise
    ]
    return np.array([v for v in values if v is not None and np.isfinite(v)], dtype=float)


def known_code(run: dict) -> bool:
    """Whether the run's summary.json names the clean commit that made it: not "-dirty" (the
    older scripts' mark), nor "sha256:..." (a script not unmodified in a commit)."""
    version = run["summary"].get("code_version")
    return bool(version) and not version.endswith("-dirty") and not version.startswith("sha256:")


def code_version(folder: Path = PROJECT_DIR) -> Optional[str]:
    """The git commit checked out in `folder` (12 characters), with "-dirty" if a tracked Python
    file differs from it (documentation edits do not count); None outside a git checkout. The
    training scripts record the same in each run's summary.json."""

    def git(*command: str) -> str:
        return subprocess.run(
            ["git", "-C", str(folder), *command], capture_output=True, text=True, check=True
        ).stdout.strip()

    try:
        commit = git("rev-parse", "--short=12", "HEAD")
        changes = git("status", "--porcelain", "-uno", "--", "*.py")
    except (OSError, subprocess.CalledProcessError):
        return None
    return commit + ("-dirty" if changes else "")
