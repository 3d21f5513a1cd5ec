"""Reproduce the DeePS paper's three experiments: run the grids, then tabulate and plot them.

Experiments (SPEC.md section 10; paper Tables 2, 3 and 5):
  sparse-cartpole       SAC, DBC, DBC+ir, DeePS, DeePS+ir and the DeePS latent-constraint
                        ablation (none, normalize, normalize+ir), over the noise grid
  randomized-cartpole   SAC, DBC, DeePS with randomized rewards (experiment-2 settings)
  crossing              PPO, RAPID, DBC, DeePS on MiniGrid simple crossing (train / test)
The project's extensions (not the paper's), sigma in {1, 2, 4} with 8 noise dimensions and
sigma = 1 with 32:
  noise-frontier        SAC and DeePS at alpha_0 = 1, and DeePS, on the sparse reward
  randomized-frontier   SAC, DBC, DeePS with randomized rewards

Usage:
    python benchmark.py run --experiment randomized-cartpole --seeds 2 --workers 2
    python benchmark.py run --experiment crossing --seeds 5 --workers 8 --dry-run
    python benchmark.py report --experiment randomized-cartpole
    python benchmark.py speed          # steps/s of every script on a short run -> results/speed.md

`run` starts each script invocation of the grid on a pool of worker processes (one torch
thread each), writes each run's output to `<root>/<experiment>/logs/<run>.log`, skips runs
whose `summary.json` exists (an interrupted sweep resumes) and lists failed runs at the end.
`run --launcher slurm` submits the same commands as one Slurm job array (docs/cluster.md).
`report` reads the runs' summaries and TensorBoard event files and writes
`results/<experiment>.md` (mean (std) table in the paper's layout; with rliable, interquartile
mean and mean with 95% stratified-bootstrap intervals, the probability of improvement of DeePS
over each method, and a verdict per paper claim), `results/<experiment>.png` (curves, 95% CI
bands) and `results/<experiment>_profile.png` (performance profiles).
"""

from __future__ import annotations

import fcntl
import functools
import json
import os
import shlex
import shutil
import socket
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Annotated, Literal, Optional

import numpy as np
import tyro
from tqdm import tqdm

PROJECT_DIR = Path(__file__).resolve().parent
Experiment = Literal[
    "sparse-cartpole", "randomized-cartpole", "crossing", "noise-frontier", "randomized-frontier"
]
NOISE_LEVELS = (0.0, 0.1, 0.2, 0.5, 1.0)  # SPEC 2.1, Decision: the project's sigma grid
# The project's extension (not the paper's): where on the noise axis each method breaks.
FRONTIER_NOISE_LEVELS = (1.0, 2.0, 4.0)
ALPHA1 = "--init-alpha 1.0"  # a standard SAC's initial temperature, beside the paper's 0.01
RANDOMIZED_FLAGS = (
    "--sparsity 1.0 --randomize-rewards --hidden-dim 128 --batch-size 1024 --lr-decay 0.99"
)

# method -> (label in the tables, script, extra flags), in the paper's row order.
METHODS: dict[str, dict[str, tuple[str, str, str]]] = {
    "sparse-cartpole": {
        "sac": ("SAC", "sac_continuous_cartpole.py", ""),
        "dbc": ("DBC", "dbc_sac.py", ""),
        "dbc-ir": ("DBC w/ ir", "dbc_sac.py", "--intrinsic-reward"),
        "deeps": ("DeePS", "deeps_sac.py", ""),
        "deeps-ir": ("DeePS w/ ir", "deeps_sac.py", "--intrinsic-reward"),
        "deeps-none": ("DeePS, no constraint", "deeps_sac.py", "--latent-constraint none"),
        "deeps-normalize": ("DeePS, normalize", "deeps_sac.py", "--latent-constraint normalize"),
        "deeps-normalize-ir": (
            "DeePS, normalize w/ ir",
            "deeps_sac.py",
            "--latent-constraint normalize --intrinsic-reward",
        ),
        # The project's ablation: the forward-model loss alone shapes the encoder.
        "deeps-model-only": ("DeePS, model only", "deeps_sac.py", "--deeps-coef 0"),
        # The candidate fix of the metric's collapse: Polyak copies of T and psi in the target.
        "deeps-polyak": ("DeePS, Polyak target", "deeps_sac.py", "--deeps-target-tau 0.005"),
        # The project's extension: every method with a standard SAC's initial temperature.
        "sac-alpha1": ("SAC, α₀ = 1", "sac_continuous_cartpole.py", ALPHA1),
        "dbc-alpha1": ("DBC, α₀ = 1", "dbc_sac.py", ALPHA1),
        "deeps-alpha1": ("DeePS, α₀ = 1", "deeps_sac.py", ALPHA1),
    },
    "randomized-cartpole": {
        "sac": ("SAC", "sac_continuous_cartpole.py", RANDOMIZED_FLAGS),
        "dbc": ("DBC", "dbc_sac.py", RANDOMIZED_FLAGS),
        "deeps": ("DeePS", "deeps_sac.py", RANDOMIZED_FLAGS),
        "deeps-model-only": (
            "DeePS, model only",
            "deeps_sac.py",
            f"{RANDOMIZED_FLAGS} --deeps-coef 0",
        ),
    },
    "crossing": {
        "ppo": ("PPO", "ppo_crossing.py", ""),
        "rapid": ("RAPID", "rapid_ppo.py", ""),
        "dbc": ("DBC", "dbc_ppo_crossing.py", ""),
        "deeps": ("DeePS", "deeps_ppo_crossing.py", ""),
        "deeps-model-only": ("DeePS, model only", "deeps_ppo_crossing.py", "--deeps-coef 0"),
        "deeps-polyak": (
            "DeePS, Polyak target",
            "deeps_ppo_crossing.py",
            "--deeps-target-tau 0.001",
        ),
        # Without T in the target: one sample of W from the observed (on-policy) next states.
        "deeps-observed": (
            "DeePS, observed next states",
            "deeps_ppo_crossing.py",
            "--deeps-next-states observed",
        ),
    },
    # Sparse reward, sigma in FRONTIER_NOISE_LEVELS with 8 noise dimensions, and sigma = 1 with
    # 32 (the "-32d" methods run at sigma = 1 only, see METHOD_NOISE_LEVELS).
    "noise-frontier": {
        "sac-alpha1": ("SAC, α₀ = 1", "sac_continuous_cartpole.py", ALPHA1),
        "deeps-alpha1": ("DeePS, α₀ = 1", "deeps_sac.py", ALPHA1),
        "deeps": ("DeePS", "deeps_sac.py", ""),
        "sac-alpha1-32d": (
            "SAC, α₀ = 1, 32 dims",
            "sac_continuous_cartpole.py",
            f"{ALPHA1} --noise-dims 32",
        ),
        "deeps-alpha1-32d": ("DeePS, α₀ = 1, 32 dims", "deeps_sac.py", f"{ALPHA1} --noise-dims 32"),
        "deeps-32d": ("DeePS, 32 dims", "deeps_sac.py", "--noise-dims 32"),
    },
}
# The randomized-reward task of randomized-cartpole on noise-frontier's axis: where SAC, DBC and
# DeePS separate once SAC reaches 200 at every sigma of the paper's grid.
_RANDOMIZED_BASE = {m: METHODS["randomized-cartpole"][m] for m in ("sac", "dbc", "deeps")}
METHODS["randomized-frontier"] = {
    **_RANDOMIZED_BASE,
    **{
        f"{m}-32d": (f"{label}, 32 dims", script, f"{flags} --noise-dims 32")
        for m, (label, script, flags) in _RANDOMIZED_BASE.items()
    },
}
# The experiments that lay methods along the noise axis (a frontier plot beside the per-run table).
FRONTIER_EXPERIMENTS = ("noise-frontier", "randomized-frontier")

# Methods that run at some noise levels only (default: every level of the grid).
METHOD_NOISE_LEVELS = {
    experiment: {m: (1.0,) for m in METHODS[experiment] if m.endswith("-32d")}
    for experiment in FRONTIER_EXPERIMENTS
}
DEFAULT_NOISE_LEVELS = {experiment: FRONTIER_NOISE_LEVELS for experiment in FRONTIER_EXPERIMENTS}

# Points that two experiments share: a frontier's methods at sigma = 1 with 8 noise dimensions
# are those of the paper's grid on the same task (same script, flags and noise, so the same
# command). They run and are read in that grid's folder, once for both.
SHARED_POINTS = {
    "noise-frontier": ("sparse-cartpole", (1.0,)),
    "randomized-frontier": ("randomized-cartpole", (1.0,)),
}


def shared_with(experiment: str, method: str, noise: Optional[float]) -> Optional[str]:
    """The experiment whose folder holds this point's runs, where another holds them."""
    other, levels = SHARED_POINTS.get(experiment, (None, ()))
    if other is None or noise not in levels or method not in METHODS[other]:
        return None
    return other if METHODS[other][method][1:] == METHODS[experiment][method][1:] else None


# What the paper reports (SPEC 10); its Table 2 and 3 bodies were lost with the extraction.
PAPER_RESULTS = {
    "sparse-cartpole": "SAC about 200 at sigma = 0, then fails as the noise grows; DBC never "
    "optimal; DeePS above SAC with noise; DeePS w/ ir above DeePS; no constraint fails; "
    "projection at least as good as normalize (20 runs, last 10 evaluation episodes).",
    "randomized-cartpole": "DeePS +53.5% over SAC and +79.0% over DBC on average; DBC only "
    "marginally ahead of DeePS at sigma = 0 (20 runs).",
    "crossing": "test: DeePS 0.403, PPO and DBC about 0.224, RAPID about 0.202; DBC best on "
    "train (5 runs; 100 train / 30 test episodes).",
    "noise-frontier": "none: this experiment is the project's extension. The paper's SAC rows "
    "use the initial temperature 0.01; the alpha_0 = 1 rows are a standard SAC's.",
    "randomized-frontier": "none: this experiment is the project's extension. The paper's "
    "randomized-reward grid stops at sigma = 1 with 8 noise dimensions.",
}


@dataclass(frozen=True)
class Job:
    """One script invocation of a grid."""

    name: str
    method: str
    noise: Optional[float]
    seed: int
    command: tuple[str, ...]
    run_path: Path
    log_path: Path


def run_name(method: str, noise: Optional[float], seed: int, total_timesteps: Optional[int]) -> str:
    name = method if noise is None else f"{method}__noise{float(noise)}"
    name += f"__seed{seed}"
    return name if total_timesteps is None else f"{name}__steps{total_timesteps}"


def build_grid(
    experiment: str,
    seeds: int,
    root: str = "bench_runs",
    noise_levels: Optional[tuple[float, ...]] = None,
    total_timesteps: Optional[int] = None,
    methods: Optional[tuple[str, ...]] = None,
    first_seed: int = 1,
    python: str = sys.executable,
) -> list[Job]:
    """Every (method, setting, seed) invocation of an experiment, in a stable order."""
    table = METHODS[experiment]
    unknown = sorted(set(methods or ()) - set(table))
    if unknown:
        raise ValueError(f"unknown methods {unknown} for {experiment}; choose from {list(table)}")
    if seeds < 1:
        raise ValueError(f"seeds must be >= 1, got {seeds}")
    settings: tuple[Optional[float], ...] = (None,)
    if experiment != "crossing":
        default = DEFAULT_NOISE_LEVELS.get(experiment, NOISE_LEVELS)
        settings = tuple(noise_levels) if noise_levels is not None else default
    jobs = []
    for seed in range(first_seed, first_seed + seeds):
        for noise in settings:
            for method in methods or tuple(table):
                only_at = METHOD_NOISE_LEVELS.get(experiment, {}).get(method)
                if only_at is not None and noise not in only_at:
                    continue
                _, script, flags = table[method]
                name = run_name(method, noise, seed, total_timesteps)
                out = Path(root) / (shared_with(experiment, method, noise) or experiment)
                script_path = os.path.relpath(PROJECT_DIR / script)
                command = [python, script_path, *flags.split(), "--seed", str(seed)]
                if noise is not None:
                    command += ["--noise", str(float(noise))]
                if total_timesteps is not None:
                    command += ["--total-timesteps", str(total_timesteps)]
                command += ["--run-dir", str(out), "--run-name", name]
                jobs.append(
                    Job(
                        name,
                        method,
                        noise,
                        seed,
                        tuple(command),
                        out / name,
                        out / "logs" / f"{name}.log",
                    )
                )
    return jobs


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


def lock_path(job: Job) -> Path:
    return job.log_path.with_suffix(".lock")


def claim(job: Job) -> Optional[int]:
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


def run_claimed(job: Job, cwd: str) -> Optional[int]:
    """run_job under the run's lock, in a clean run folder (an interrupted attempt's partial
    folder is removed). None: another `run` process holds the lock, or finished the run after
    this sweep listed it (its summary.json exists now)."""
    fd = claim(job)
    if fd is None:
        return None
    try:
        if (job.run_path / "summary.json").exists():
            return None
        # An interrupted attempt left a partial folder: start clean, so no event files mix.
        shutil.rmtree(job.run_path, ignore_errors=True)
        return run_job(job, cwd, keep_open=(fd,))
    finally:
        os.close(fd)


def run_grid(jobs: list[Job], workers: int, cwd: str = ".") -> dict[str, list]:
    """Runs the jobs without a summary.json on `workers` processes; one failure stops nothing.
    A run that another `run` process is running (its lock is held) or has finished is left to
    it ("busy")."""
    todo = [job for job in jobs if not (job.run_path / "summary.json").exists()]
    result = {"skipped": [j for j in jobs if j not in todo], "done": [], "failed": [], "busy": []}
    print(
        f"{len(jobs)} runs in the grid, {len(result['skipped'])} already finished, {len(todo)} to run"
    )
    with ThreadPoolExecutor(max_workers=workers) as pool, tqdm(total=len(todo), desc="runs") as bar:
        futures = {pool.submit(run_claimed, job, cwd): job for job in todo}
        for future in as_completed(futures):
            job = futures[future]
            code = future.result()
            if code is None:
                result["busy"].append(job)
            else:
                ok = code == 0 and (job.run_path / "summary.json").exists()
                result["done" if ok else "failed"].append((job, code))
            bar.update(1)
            bar.set_postfix(failed=len(result["failed"]))
    for job in result["busy"]:
        print(f"run or finished by another process (lock {lock_path(job)}): {job.name}")
    for job, code in result["failed"]:
        print(f"FAILED (exit {code}): {job.name}; log: {job.log_path}")
    print_diverged([job for job, _ in result["done"]])
    return result


def print_diverged(jobs: list[Job]) -> None:
    """Names the finished runs that ended when a loss became NaN or infinite (SPEC 1)."""
    for job in jobs:
        diverged = json.loads((job.run_path / "summary.json").read_text()).get("diverged")
        if diverged:
            print(f"DIVERGED, scored at its last evaluation: {job.name}: {diverged}")


# ---------------------------------------------------------------------------------------------
# Slurm launcher: one job array per grid through submitit. Each Slurm job runs one run's command
# (the one `--dry-run` prints); `<root>/<experiment>/slurm/<run>.json` records its job id, so that
# a run that is still queued or running is not submitted again.
# ---------------------------------------------------------------------------------------------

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
    if (job.run_path / "summary.json").exists():
        return 0
    shutil.rmtree(job.run_path, ignore_errors=True)
    code = run_job(job, cwd, threads)
    if code != 0 or not (job.run_path / "summary.json").exists():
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


def slurm_parameters(cmd: Run) -> dict:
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
    """Submits the runs that have no summary.json and are not queued or running already, as one
    job array of `executor` (a submitit executor); with `wait`, waits for every queued run of
    the grid to end and lists the failed ones with their log and Slurm job id."""
    finished = [job for job in jobs if (job.run_path / "summary.json").exists()]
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
        if job.name in records:  # its job ended without a summary.json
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
        ok = (job.run_path / "summary.json").exists()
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
# ---------------------------------------------------------------------------------------------

BOOTSTRAP_REPS = 2000  # enough for stable 95% percentile intervals, and a report in seconds
BOOTSTRAP_SEED = 0
CARTPOLE_MAX_RETURN = 200.0


def normalized(experiment: str, scores: np.ndarray) -> np.ndarray:
    """Scores on [0, 1]: cart-pole returns over their maximum; crossing returns already are."""
    return scores if experiment == "crossing" else scores / CARTPOLE_MAX_RETURN


def stratified_bootstrap(
    cells: list[np.ndarray],
    statistic: Callable[..., np.ndarray],
    reps: Optional[int] = None,
    seed: int = BOOTSTRAP_SEED,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """statistic(*cells) (a 1-D array) and its 95% percentile interval, from rliable's bootstrap
    that resamples each cell's runs independently (cells may hold different numbers of runs).

    Returns (point, low, high); the statistic gets each cell as a (runs, 1) matrix, rliable's
    (runs x tasks) layout. reps=None: BOOTSTRAP_REPS, read at each call (a test may lower it)."""
    from rliable import library

    matrices = [np.asarray(c, dtype=float).reshape(-1, 1) for c in cells]
    # rliable draws its resamples from numpy's global generator (np.random.choice), whatever its
    # random_state argument says; seeding it here makes the report reproducible.
    saved_state = np.random.get_state()
    np.random.seed(seed)
    try:
        points, intervals = library.get_interval_estimates(
            {"cells": matrices}, statistic, reps=reps or BOOTSTRAP_REPS
        )
    finally:
        np.random.set_state(saved_state)
    return points["cells"], intervals["cells"][0], intervals["cells"][1]


def iqm_and_mean(cells: list[np.ndarray], **bootstrap) -> tuple[np.ndarray, np.ndarray]:
    """IQM and mean of each cell and of all cells together, with 95% intervals.

    Returns two (3, cells + 1) arrays, rows point / low / high: the IQMs and the means, the
    last column over all cells (the IQM of the pooled runs, rliable's mean of the cells' means).
    """
    from rliable import metrics

    def statistic(*matrices):
        iqms = [metrics.aggregate_iqm(m) for m in matrices]
        means = [metrics.aggregate_mean(m) for m in matrices]
        pooled_iqm = metrics.aggregate_iqm(np.concatenate(matrices))
        return np.array([*iqms, pooled_iqm, *means, np.mean(means)])

    estimates = np.stack(stratified_bootstrap(cells, statistic, **bootstrap))
    return estimates[:, : len(cells) + 1], estimates[:, len(cells) + 1 :]


def probability_of_improvement(
    x_tasks: list[np.ndarray], y_tasks: list[np.ndarray], **bootstrap
) -> tuple[float, float, float]:
    """P(X > Y) + P(X = Y) / 2 for a run of X and a run of Y on the same task, averaged over
    the tasks (rliable's probability_of_improvement, task by task so that the tasks may hold
    different numbers of runs), and its 95% interval. Returns (point, low, high)."""
    from rliable import metrics

    def statistic(*matrices):
        xs, ys = matrices[: len(x_tasks)], matrices[len(x_tasks) :]
        return np.array(
            [np.mean([metrics.probability_of_improvement(x, y) for x, y in zip(xs, ys)])]
        )

    point, low, high = stratified_bootstrap([*x_tasks, *y_tasks], statistic, **bootstrap)
    return float(point[0]), float(low[0]), float(high[0])


def performance_profile(
    tasks: list[np.ndarray], taus: np.ndarray, **bootstrap
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fraction of runs with a score above each tau, each task weighted equally (rliable's score
    distribution), and its 95% band. Returns (profile, low, high)."""

    def statistic(*matrices):
        # rliable's library.score_distributions, with numpy broadcasting over tau instead of
        # its np.vectorize (a hundred times faster, inside every resample)
        return np.mean([np.mean(m > taus, axis=0) for m in matrices], axis=0)

    return stratified_bootstrap(tasks, statistic, **bootstrap)


# ---------------------------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------------------------


def load_runs(experiment: str, root: str = "bench_runs") -> list[dict]:
    """The finished runs of an experiment: method, noise, seed, summary, run path (its shared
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
        with open(summary_path) as f:
            summary = json.load(f)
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


def metric_columns(experiment: str) -> list[tuple[str, str, str]]:
    """(column label, summary metric, TensorBoard tag) of the experiment's table."""
    if experiment == "crossing":
        return [
            ("Train", "final_train_return", "charts/train_return"),
            ("Test", "final_test_return", "eval/test_return"),
            ("Unseen 32", "final_unseen_return", "eval/unseen_return"),
            ("Unseen 32 greedy", "final_unseen_return_greedy", "eval/unseen_return_greedy"),
        ]
    return [("Return", "final_eval_return", "eval/episodic_return")]


def table_columns(experiment: str, runs: list[dict]) -> list[tuple[str, str, Optional[float]]]:
    """(label, summary metric, noise level) of each column of the experiment's tables: one per
    noise level that has runs, or crossing's train / test columns."""
    noises = sorted({r["noise"] for r in runs if r["noise"] is not None})
    if noises:
        return [(f"sigma = {n}", "final_eval_return", n) for n in noises]
    return [(label, metric, None) for label, metric, _ in metric_columns(experiment)]


def final_scores(runs: list[dict], method: str, metric: str, noise: Optional[float]) -> np.ndarray:
    """One cell's final scores, a value per run that has the metric (a run from before the
    metric existed has none)."""
    values = [
        r["summary"]["metrics"].get(metric)
        for r in runs
        if r["method"] == method and r["noise"] == noise
    ]
    return np.array([v for v in values if v is not None and np.isfinite(v)], dtype=float)


def format_table(experiment: str, runs: list[dict]) -> str:
    """The paper's layout: one row per method, a column per noise level (or train/test)."""
    methods = [m for m in METHODS[experiment] if any(r["method"] == m for r in runs)]
    columns = table_columns(experiment, runs)
    cells = {
        (m, c): final_scores(runs, m, metric, noise)
        for m in methods
        for c, (_, metric, noise) in enumerate(columns)
    }
    best = {
        c: max((cells[m, c].mean() for m in methods if len(cells[m, c])), default=None)
        for c in range(len(columns))
    }
    lines = [
        "| method | " + " | ".join(label for label, _, _ in columns) + " | seeds | steps/s |",
        "|---|" + "---|" * (len(columns) + 2),
    ]
    for m in methods:
        row = []
        for c in range(len(columns)):
            v = cells[m, c]
            if not len(v):
                row.append("–")
                continue
            text = (
                f"{v.mean():.3f} ({v.std():.3f})"
                if experiment == "crossing"
                else f"{v.mean():.1f} ({v.std():.1f})"
            )
            row.append(f"**{text}**" if np.isclose(v.mean(), best[c]) else text)
        # runs per column, in the columns' order; one number where every column has as many
        counts = [str(len(cells[m, c])) for c in range(len(columns))]
        seeds = counts[:1] if len(set(counts)) == 1 else counts
        mine = [r["summary"] for r in runs if r["method"] == m]
        # a diverged run's steps/s is of a shorter run: its initial burst weighs more
        sps = np.mean([s["sps"] for s in mine if not s.get("diverged")] or [s["sps"] for s in mine])
        label = METHODS[experiment][m][0]
        lines.append(f"| {label} | " + " | ".join(row) + f" | {'/'.join(seeds)} | {sps:.0f} |")
    return "\n".join(lines)


def format_interval(point: float, low: float, high: float, digits: int = 3) -> str:
    return f"{point:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"


def format_statistics(experiment: str, runs: list[dict]) -> str:
    """IQM and mean of the normalized final scores with 95% intervals, per method and column
    (and over all noise levels), and the number of runs of each column."""
    columns = table_columns(experiment, runs)
    pooled = experiment != "crossing"  # noise levels are tasks to pool; train and test are not
    labels = [label for label, _, _ in columns] + (["all sigma"] if pooled else [])
    header = [
        "| method | " + " | ".join(labels) + " | runs |",
        "|---|" + "---|" * (len(labels) + 1),
    ]
    tables = {"IQM": list(header), "Mean": list(header)}
    for m in METHODS[experiment]:
        scores = [
            normalized(experiment, final_scores(runs, m, metric, n)) for _, metric, n in columns
        ]
        filled = [c for c, s in enumerate(scores) if len(s)]
        if not filled:
            continue
        iqms, means = iqm_and_mean([scores[c] for c in filled])
        counts = "/".join(str(len(s)) for s in scores)
        for name, estimates in (("IQM", iqms), ("Mean", means)):
            cells = ["–"] * len(labels)
            for j, c in enumerate(filled):
                cells[c] = format_interval(*estimates[:, j])
            if pooled:
                cells[-1] = format_interval(*estimates[:, -1])
            tables[name].append(
                f"| {METHODS[experiment][m][0]} | " + " | ".join(cells) + f" | {counts} |"
            )
    return "\n\n".join(f"{name}:\n\n" + "\n".join(lines) for name, lines in tables.items())


def improvement_scores(experiment: str) -> list[tuple[str, str, str]]:
    """(label, summary metric, what it is scored on) of the scores the probability of
    improvement compares; cart-pole's are scored per noise level (named where tabulated)."""
    if experiment == "crossing":
        return [
            ("Test", "final_test_return", "the 3 test layouts"),
            ("Unseen 32", "final_unseen_return", "the 32 unseen layouts"),
        ]
    return [("Return", "final_eval_return", "")]


def deeps_counterpart(experiment: str, method: str) -> str:
    """The DeePS arm a method is compared with: the one on the same task, so a method with 32
    noise dimensions meets DeePS with 32 (where the experiment has it), not DeePS with 8."""
    if method.endswith("-32d") and "deeps-32d" in METHODS[experiment]:
        return "deeps-32d"
    return "deeps"


def format_improvement(experiment: str, runs: list[dict]) -> str:
    """Probability of improvement of DeePS over each other method, with its 95% interval:
    cart-pole over the noise levels where both have runs, crossing per score column."""
    lines = [
        "| X | score | tasks | runs of DeePS / X | P(DeePS > X) | 95% CI |",
        "|---|---|---|---|---|---|",
    ]
    noises = sorted({r["noise"] for r in runs}, key=lambda n: -1.0 if n is None else n)
    for m in METHODS[experiment]:
        deeps_arm = deeps_counterpart(experiment, m)
        if m == deeps_arm:
            continue
        for label, metric, layouts in improvement_scores(experiment):
            deeps = {n: final_scores(runs, deeps_arm, metric, n) for n in noises}
            other = {n: final_scores(runs, m, metric, n) for n in noises}
            tasks = [n for n in noises if len(deeps[n]) and len(other[n])]
            if not tasks:
                continue
            x_tasks, y_tasks = [deeps[n] for n in tasks], [other[n] for n in tasks]
            point, low, high = probability_of_improvement(x_tasks, y_tasks)
            task_names = layouts if tasks == [None] else "sigma " + ", ".join(map(str, tasks))
            runs_xy = f"{sum(map(len, x_tasks))} / {sum(map(len, y_tasks))}"
            lines.append(
                f"| {METHODS[experiment][m][0]} | {label} | {task_names} | {runs_xy} | "
                f"{point:.2f} | [{low:.2f}, {high:.2f}] |"
            )
    return (
        "\n".join(lines) if len(lines) > 2 else "No setting has runs of DeePS and another method."
    )


def profile_settings(experiment: str, runs: list[dict]) -> tuple[str, dict[str, list]]:
    """The score and, per method with runs, the settings of its performance profile: the noise
    levels that every such method has runs at (each method's own where none is common), or
    crossing's Test column."""
    metric = "final_test_return" if experiment == "crossing" else "final_eval_return"
    noises = {r["noise"] for r in runs}
    levels = {
        m: {n for n in noises if len(final_scores(runs, m, metric, n))} for m in METHODS[experiment]
    }
    levels = {m: own for m, own in levels.items() if own}
    common = set.intersection(*levels.values()) if levels else set()
    return metric, {m: sorted(common or own) for m, own in levels.items()}


def plot_profile(experiment: str, runs: list[dict], out_png: Path):
    """Performance profile: per method, the fraction of runs whose normalized final score
    exceeds tau (each setting weighted equally), with a 95% stratified-bootstrap band.
    Returns the (closed) figure, for inspection."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from rliable import plot_utils

    metric, settings = profile_settings(experiment, runs)
    taus = np.linspace(0.0, 1.0, 101)
    profiles, bands, colors = {}, {}, {}
    for i, m in enumerate(METHODS[experiment]):
        if m not in settings:
            continue
        tasks = [normalized(experiment, final_scores(runs, m, metric, n)) for n in settings[m]]
        label = METHODS[experiment][m][0]
        profile, low, high = performance_profile(tasks, taus)
        profiles[label], bands[label] = profile, (low, high)
        colors[label] = f"C{i % 10}"  # the curves' color of the method
    fig, ax = plt.subplots(figsize=(6, 4))
    plot_utils.plot_performance_profiles(
        profiles,
        taus,
        performance_profile_cis=bands,
        ax=ax,
        colors=colors,
        xlabel=r"normalized score $\tau$",
        ylabel=r"fraction of runs with score $> \tau$",
        labelsize="medium",
        ticklabelsize="medium",
    )
    ax.set_title("test return" if experiment == "crossing" else "final evaluation return")
    if profiles:
        ax.legend(fontsize=8)
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=120)
    plt.close(fig)
    return fig


# ---------------------------------------------------------------------------------------------
# The paper's claims (SPEC 10) and their verdicts
# ---------------------------------------------------------------------------------------------

OPTIMAL_RETURN = 190.0  # "optimal" cart-pole: 95% of the maximum 200, the learning check's bar
# Fewer runs in a cell than the paper's smallest protocol (5, crossing) and the verdict is
# inconclusive: a percentile-bootstrap interval lies within the range of the runs, and the range
# of n runs covers their median with probability 1 - 2 * 0.5**n only (50% at 2, 75% at 3).
MIN_RUNS_FOR_VERDICT = 5


@dataclass(frozen=True)
class Claim:
    """One of the paper's claims and how the report measures it."""

    text: str
    """the claim, as the paper makes it"""
    measured: str
    """the effect measured, in words"""
    effect: str
    """how the effect is computed from the cells' means: a key of EFFECTS"""
    methods: tuple[str, ...]
    """the methods of the effect, its subject first"""
    settings: Literal["zero", "noisy", "all", "zero and largest"]
    """its noise levels (of those where all its methods have runs): sigma = 0, sigma > 0, all,
    or sigma = 0 and the largest; "all" for crossing (one setting)"""
    claimed: tuple[str, float]
    """the claimed side of the effect, (">", 0.0), (">=", 190.0), ("<", 0.0), or ("=", value):
    the claimed value itself"""
    metric: str = "final_eval_return"
    """the summary metric of its cells"""
    paper: str = ""
    """the paper's number, where it gives one"""


# effect -> its value from the cells' means: one array per method of the claim (in the claim's
# order), with a mean per noise level (in increasing order).
EFFECTS: dict[str, Callable[[list[np.ndarray]], float]] = {
    "mean": lambda means: means[0].mean(),
    "highest": lambda means: means[0].max(),
    "change": lambda means: means[0][-1] - means[0][0],
    "difference": lambda means: (means[0] - means[1]).mean(),
    "relative %": lambda means: 100 * (means[0].mean() / means[1].mean() - 1),
    "lead": lambda means: (means[0] - np.max(means[1:], axis=0)).mean(),
}

# One entry per claim of the paper (SPEC 10): how its effect is measured and on which side of
# which value the paper puts it.
# fmt: off
CLAIMS: dict[str, list[Claim]] = {
    "sparse-cartpole": [
        Claim("SAC optimal (about 200) without noise",
              measured="SAC's return at sigma = 0",
              effect="mean", methods=("sac",), settings="zero", claimed=(">=", OPTIMAL_RETURN)),
        Claim("SAC fails as the noise grows",
              measured="SAC's return at the largest sigma - at sigma = 0",
              effect="change", methods=("sac",), settings="zero and largest", claimed=("<", 0.0)),
        Claim("DBC never optimal",
              measured="DBC's highest return over sigma",
              effect="highest", methods=("dbc",), settings="all", claimed=("<", OPTIMAL_RETURN)),
        Claim("DeePS above SAC with noise",
              measured="DeePS - SAC, mean over sigma > 0",
              effect="difference", methods=("deeps", "sac"), settings="noisy", claimed=(">", 0.0)),
        Claim("DeePS w/ ir above DeePS",
              measured="DeePS w/ ir - DeePS, mean over sigma",
              effect="difference", methods=("deeps-ir", "deeps"), settings="all",
              claimed=(">", 0.0)),
        Claim("no latent constraint fails",
              measured="DeePS, no constraint - DeePS, mean over sigma",
              effect="difference", methods=("deeps-none", "deeps"), settings="all",
              claimed=("<", 0.0)),
        Claim("projection at least as good as normalize",
              measured="DeePS - DeePS, normalize, mean over sigma",
              effect="difference", methods=("deeps", "deeps-normalize"), settings="all",
              claimed=(">=", 0.0)),
    ],
    "randomized-cartpole": [
        Claim("DeePS +53.5% over SAC on average",
              measured="DeePS / SAC - 1, means over sigma, %",
              effect="relative %", methods=("deeps", "sac"), settings="all", claimed=(">", 0.0),
              paper="+53.5%"),
        Claim("DeePS +79.0% over DBC on average",
              measured="DeePS / DBC - 1, means over sigma, %",
              effect="relative %", methods=("deeps", "dbc"), settings="all", claimed=(">", 0.0),
              paper="+79.0%"),
        Claim("DBC marginally ahead of DeePS at sigma = 0",
              measured="DBC - DeePS at sigma = 0",
              effect="difference", methods=("dbc", "deeps"), settings="zero", claimed=(">", 0.0)),
    ],
    "crossing": [
        Claim("DeePS 0.403 on test",
              measured="DeePS's test return",
              effect="mean", methods=("deeps",), settings="all", claimed=("=", 0.403),
              metric="final_test_return", paper="0.403"),
        Claim("DeePS above PPO, DBC and RAPID on test",
              measured="DeePS - best of PPO, DBC, RAPID, test",
              effect="lead", methods=("deeps", "ppo", "dbc", "rapid"), settings="all",
              claimed=(">", 0.0), metric="final_test_return", paper="0.403 vs 0.224, 0.224, 0.202"),
        Claim("DBC best on train",
              measured="DBC - best of PPO, RAPID, DeePS, train",
              effect="lead", methods=("dbc", "ppo", "rapid", "deeps"), settings="all",
              claimed=(">", 0.0), metric="final_train_return"),
    ],
}
# fmt: on


def claim_settings(claim: Claim, runs: list[dict]) -> list[Optional[float]]:
    """The noise levels (crossing: [None]) the claim's effect is measured at: those of its
    `settings` where every one of its methods has runs."""
    noises = {r["noise"] for r in runs}
    common = sorted(
        n for n in noises if all(len(final_scores(runs, m, claim.metric, n)) for m in claim.methods)
    )
    if claim.settings == "zero":
        return [n for n in common if n == 0.0]
    if claim.settings == "noisy":
        return [n for n in common if n > 0.0]
    if claim.settings == "zero and largest":
        return [0.0, common[-1]] if 0.0 in common and common[-1] > 0.0 else []
    return common


def judge(claimed: tuple[str, float], low: float, high: float) -> str:
    """holds: the interval lies on the claimed side (contains the claimed value); does not hold:
    it lies on the other side (excludes the value); inconclusive: it straddles the boundary."""
    side, value = claimed
    if side == "=":
        return "holds" if low <= value <= high else "does not hold"
    on_claimed_side = {">": np.greater, ">=": np.greater_equal, "<": np.less}[side]
    ends_inside = [bool(on_claimed_side(end, value)) for end in (low, high)]
    return "holds" if all(ends_inside) else "inconclusive" if any(ends_inside) else "does not hold"


# The effects that compare a subject with baselines (EFFECTS): at most 0 when every baseline is at
# the maximum return.
IMPROVEMENT_EFFECTS = ("difference", "relative %", "lead")


def baselines_at_the_ceiling(claim: Claim, baselines: list[np.ndarray]) -> bool:
    """A claim that the subject's cart-pole return lies above its baselines' cannot hold when
    every baseline run is at the maximum return: the effect is at most 0 whatever the subject's
    runs. Decisive with MIN_RUNS_FOR_VERDICT runs in each baseline cell, however few the
    subject has."""
    return (
        claim.claimed == (">", 0.0)
        and claim.effect in IMPROVEMENT_EFFECTS
        and claim.metric == "final_eval_return"  # cart-pole: returns at most CARTPOLE_MAX_RETURN
        and all(len(c) >= MIN_RUNS_FOR_VERDICT for c in baselines)
        and all(np.all(c >= CARTPOLE_MAX_RETURN) for c in baselines)
    )


def measure_claim(claim: Claim, runs: list[dict]) -> dict:
    """The claim's effect, its 95% interval, the runs of each cell, and the verdict."""
    settings = claim_settings(claim, runs)
    if not settings:
        return {"settings": [], "counts": {}, "verdict": "inconclusive (no runs)"}
    cells = [final_scores(runs, m, claim.metric, n) for m in claim.methods for n in settings]

    def statistic(*matrices):
        means = np.array([m.mean() for m in matrices]).reshape(len(claim.methods), len(settings))
        return np.array([EFFECTS[claim.effect](list(means))])

    point, low, high = (float(v[0]) for v in stratified_bootstrap(cells, statistic))
    counts = {
        m: [len(cells[i * len(settings) + j]) for j in range(len(settings))]
        for i, m in enumerate(claim.methods)
    }
    fewest = min(len(c) for c in cells)
    verdict = judge(claim.claimed, low, high)
    baselines = cells[len(settings) :]
    if baselines_at_the_ceiling(claim, baselines):
        runs_at_max = sum(len(c) for c in baselines)
        verdict = (
            f"does not hold (all {runs_at_max} baseline runs at the maximum, "
            f"{CARTPOLE_MAX_RETURN:g}: no return lies above it)"
        )
    elif fewest < MIN_RUNS_FOR_VERDICT:  # what the interval alone says, for the record
        verdict = (
            f"inconclusive ({fewest} run{'s' * (fewest > 1)} in a cell; the interval: {verdict})"
        )
    return {
        "settings": settings,
        "counts": counts,
        "effect": (point, low, high),
        "verdict": verdict,
    }


def format_verdicts(experiment: str, runs: list[dict]) -> str:
    """One row per paper claim: the effect measured, its 95% interval, and the verdict."""
    lines = [
        "| paper's claim | effect measured | sigma | runs per cell | effect | 95% CI | claimed "
        "| paper | verdict |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    if not CLAIMS.get(experiment):  # the project's own experiments
        return "No claim of the paper concerns this experiment."
    for claim in CLAIMS[experiment]:
        result = measure_claim(claim, runs)
        digits = 3 if experiment == "crossing" else 1
        unit = "%" if claim.effect == "relative %" else ""
        effect, interval = "–", "–"
        if "effect" in result:
            point, low, high = result["effect"]
            effect = f"{point:.{digits}f}{unit}"
            interval = f"[{low:.{digits}f}, {high:.{digits}f}]{unit}"
        sigma = (
            "–" if result["settings"] in ([], [None]) else ", ".join(map(str, result["settings"]))
        )
        counts = ", ".join(
            f"{METHODS[experiment][m][0]} {'/'.join(map(str, c))}"
            for m, c in result["counts"].items()
        )
        side, value = claim.claimed
        lines.append(
            f"| {claim.text} | {claim.measured} | {sigma} | {counts or '–'} | {effect} | {interval} "
            f"| {side} {value:g}{unit} | {claim.paper or '–'} | {result['verdict']} |"
        )
    return "\n".join(lines)


def cell_curves(
    curves: list[tuple[np.ndarray, np.ndarray, bool]],
) -> tuple[np.ndarray, np.ndarray]:
    """The steps that a cell's runs share and each run's values there, from (steps, values,
    diverged) per run. A diverged run's curve ends early: the steps are the other runs', and
    np.interp holds its last value on, the score it counts at (SPEC 1)."""
    grids = [s for s, _, diverged in curves if not diverged] or [curves[0][0]]
    steps = grids[0]
    for s in grids[1:]:
        steps = np.intersect1d(steps, s)
    return steps, np.stack([np.interp(steps, s, v) for s, v, _ in curves])


def plot_curves(experiment: str, runs: list[dict], out_png: Path):
    """Mean evaluation curve per method with a 95% Student-t confidence band, one panel per
    setting. Each method keeps one color in every panel, and one legend lists them all.
    Returns the (closed) figure, for inspection."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy import stats

    noises = sorted({r["noise"] for r in runs if r["noise"] is not None})
    panels = [(f"sigma = {n}", n, metric_columns(experiment)[0][2]) for n in noises]
    if not noises:
        panels = [(label, None, tag) for label, _, tag in metric_columns(experiment)]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.4), squeeze=False)
    # the color follows the method's row in METHODS, not its order within a panel
    colors = {m: f"C{i % 10}" for i, m in enumerate(METHODS[experiment])}
    legend: dict[str, object] = {}
    for ax, (title, noise, tag) in zip(axes[0], panels):
        for m in METHODS[experiment]:
            cell = [r for r in runs if r["method"] == m and r["noise"] == noise]
            curves = [(*run_curve(r, tag), bool(r["summary"].get("diverged"))) for r in cell]
            curves = [c for c in curves if len(c[0])]
            if not curves:
                continue
            steps, values = cell_curves(curves)
            mean = values.mean(axis=0)
            (line,) = ax.plot(steps, mean, color=colors[m], label=METHODS[experiment][m][0])
            legend.setdefault(m, line)
            if len(values) > 1:
                half = (
                    stats.t.ppf(0.975, len(values) - 1)
                    * values.std(axis=0, ddof=1)
                    / np.sqrt(len(values))
                )
                ax.fill_between(steps, mean - half, mean + half, color=colors[m], alpha=0.2)
        ax.set_title(title)
        ax.set_xlabel("environment steps")
        ax.set_ylabel(
            "train return (last 100)" if tag == "charts/train_return" else "evaluation return"
        )
        if experiment != "crossing":
            ax.set_ylim(0, 205)
        else:
            ax.set_ylim(0, 1)
            ax.axvline(1_000_000, color="gray", linestyle=":", linewidth=1)  # DeePS's switch
    handles = [legend[m] for m in METHODS[experiment] if m in legend]  # in the paper's order
    if handles:
        axes[0][0].legend(handles, [h.get_label() for h in handles], fontsize=8)
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=120)
    plt.close(fig)
    return fig


PAPER_TEST_LAYOUTS = ("12", "13", "14")  # envs.TEST_LAYOUTS, as summary.json's keys


def format_layout_success(runs: list[dict]) -> str:
    """Success rate (return > 0) per unseen crossing layout and method at the end of the runs:
    sampled actions (mean over episodes and seeds) / greedy (fraction of seeds)."""
    runs = [r for r in runs if "unseen_layout_success" in r["summary"]]
    methods = [m for m in METHODS["crossing"] if any(r["method"] == m for r in runs)]
    if not methods:
        return "No run has the unseen-layout evaluation."
    layouts = list(runs[0]["summary"]["unseen_layout_success"])
    lines = [
        "| layout | " + " | ".join(METHODS["crossing"][m][0] for m in methods) + " |",
        "|---|" + "---|" * len(methods),
    ]
    for k in layouts:
        cells = []
        for m in methods:
            mine = [r["summary"] for r in runs if r["method"] == m]
            sampled = np.mean([s["unseen_layout_success"][k] for s in mine])
            greedy = np.mean([s["unseen_layout_success_greedy"][k] for s in mine])
            cells.append(f"{sampled:.2f} / {greedy:.2f}")
        test = " (test)" if k in PAPER_TEST_LAYOUTS else ""
        lines.append(f"| {k}{test} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot_frontier(experiment: str, runs: list[dict], out_png: Path) -> None:
    """Final evaluation return against the noise sigma, one line per method (mean and each seed's
    run), with the mean best evaluation dashed; the 32-dimension methods are single points at
    their sigma."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    colors = {m: f"C{i % 10}" for i, m in enumerate(METHODS[experiment])}
    for m, (label, _, _) in METHODS[experiment].items():
        mine = [r for r in runs if r["method"] == m]
        if not mine:
            continue
        noises = sorted({r["noise"] for r in mine})
        by_noise = [[r for r in mine if r["noise"] == n] for n in noises]
        finals = [[r["summary"]["metrics"]["final_eval_return"] for r in rs] for rs in by_noise]
        bests = [[max(v for _, v in r["summary"]["eval_curve"]) for r in rs] for rs in by_noise]
        marker = "s" if m.endswith("-32d") else "o"
        ax.plot(noises, [np.mean(f) for f in finals], marker=marker, color=colors[m], label=label)
        # The best evaluation beside the final one: a run that learned and then collapsed
        # reads apart from one that never learned.
        ax.plot(noises, [np.mean(b) for b in bests], ls="--", lw=0.8, color=colors[m], alpha=0.6)
        for n, f in zip(noises, finals):
            ax.scatter([n] * len(f), f, color=colors[m], alpha=0.3, s=12, marker=marker)
    ax.set_xscale("log", base=2)
    ax.set_xlabel("noise sigma (8 noise dimensions; squares: 32)")
    ax.set_ylabel("final evaluation return (dashed: best)")
    ax.set_ylim(0, 205)
    ax.legend(fontsize=7)
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=120)
    plt.close(fig)


def format_runs(experiment: str, runs: list[dict]) -> str:
    """One row per cart-pole run: final return, the best evaluation and its step, and the first
    evaluation at or above OPTIMAL_RETURN (190), so that a run that learned and then collapsed
    reads apart from one that never learned."""
    order = list(METHODS[experiment])
    rows = [
        f"| method | sigma | seed | final | best (step) | first ≥ {OPTIMAL_RETURN:g} |",
        "|---|---|---|---|---|---|",
    ]
    for r in sorted(runs, key=lambda r: (order.index(r["method"]), r["noise"], r["seed"])):
        curve = r["summary"]["eval_curve"]
        best_step, best = max(curve, key=lambda point: (point[1], -point[0]))
        first = next((f"{step:,}" for step, value in curve if value >= OPTIMAL_RETURN), "never")
        final = r["summary"]["metrics"]["final_eval_return"]
        rows.append(
            f"| {METHODS[experiment][r['method']][0]} | {r['noise']:g} | {r['seed']} | "
            f"{final:.1f} | {best:.1f} ({best_step:,}) | {first} |"
        )
    return "\n".join(rows)


def known_code(run: dict) -> bool:
    """Whether the run's summary.json names the clean commit that made it (no "-dirty")."""
    version = run["summary"].get("code_version")
    return bool(version) and not version.endswith("-dirty")


def format_code_versions(runs: list[dict]) -> str:
    """Which commits produced the runs (summary.json's code_version), so that a table that mixes
    code versions says so."""
    counts = Counter(r["summary"].get("code_version") or "not recorded" for r in runs)
    listed = ", ".join(
        f"{v if v == 'not recorded' else f'`{v}`'} ({n} run{'s' * (n > 1)})"
        for v, n in sorted(counts.items(), key=lambda item: (-item[1], item[0]))
    )
    return f"Code versions (git commit of each run): {listed}."


def statistics_sections(experiment: str, runs: list[dict], out_profile: Path) -> list[str]:
    """The report's rliable statistics, probability of improvement, performance profile and
    verdicts per paper claim, with the text that says how they are computed."""
    scale = (
        "crossing returns as they are, already in [0, 1]"
        if experiment == "crossing"
        else f"cart-pole returns divided by their maximum, {CARTPOLE_MAX_RETURN:g}"
    )
    bootstrap = (
        f"95% stratified-bootstrap intervals (rliable, percentile method, {BOOTSTRAP_REPS} "
        f"resamples of the runs within each cell, seed {BOOTSTRAP_SEED})"
    )
    _, profile_levels = profile_settings(experiment, runs)
    profile_over = (
        "the Test column"
        if experiment == "crossing"
        else "noise levels "
        + "; ".join(
            f"{METHODS[experiment][m][0]} {', '.join(map(str, levels))}"
            for m, levels in profile_levels.items()
        )
    )
    return [
        "## Statistics",
        f"Interquartile mean and mean of the final scores, normalized to [0, 1] ({scale}), "
        f"with {bootstrap}. "
        + (
            "The all-sigma column pools a method's noise levels as tasks (IQM of all its runs, "
            "mean of the levels' means). "
            if experiment != "crossing"
            else ""
        )
        + "The runs column: the number of runs (seeds) of each column's cell.",
        format_statistics(experiment, runs),
        "Probability of improvement of DeePS over each other method: the chance that a DeePS "
        "run scores higher than a run of X on the same task"
        + (
            " (X with 32 noise dimensions against DeePS with 32)"
            if "deeps-32d" in METHODS[experiment]
            else ""
        )
        + ", ties counting half, averaged over "
        + (
            "the tasks (each score column on its own)"
            if experiment == "crossing"
            else "the noise levels where both have runs"
        )
        + f", with {bootstrap}.",
        format_improvement(experiment, runs),
        f"Performance profile ({out_profile.name}): the fraction of each method's runs whose "
        f"normalized final score exceeds tau, with its 95% band, over {profile_over}.",
        f"![performance profile]({out_profile.name})",
        "## The paper's claims",
        "The effect of each claim is computed from the cells' mean final returns (not normalized),"
        f" its interval from the same bootstrap. Verdict: holds when the 95% interval lies "
        "entirely on the claimed side (a claimed value: the interval contains it); does not hold "
        "when it lies entirely on the other side (excludes the value); inconclusive when it "
        f"straddles the boundary, when a cell has fewer than {MIN_RUNS_FOR_VERDICT} runs (the "
        "interval lies within the range of the runs, and the range of n runs covers their "
        "median with probability 1 - 2 * 0.5^n only: 50% for 2 runs, 75% for 3), or when a "
        "method has no runs at the claim's settings. Only noise levels where all the claim's "
        "methods have runs count."
        + (
            " A claim that a method's return lies above its baselines' does not hold, however "
            "few runs the method has, when each baseline cell has at least "
            f"{MIN_RUNS_FOR_VERDICT} runs and every one of them is at the maximum return, "
            f"{CARTPOLE_MAX_RETURN:g}."
            if experiment != "crossing" and CLAIMS.get(experiment)
            else ""
        )
        + (
            f" Optimal: a mean return of at least {OPTIMAL_RETURN:g}."
            if experiment == "sparse-cartpole"
            else ""
        ),
        format_verdicts(experiment, runs),
    ]


def write_report(
    experiment: str,
    root: str = "bench_runs",
    out_dir: str = "results",
    total_timesteps: Optional[int] = None,
) -> Path:
    """Writes results/<experiment>.md and .png from the runs of one run length.

    total_timesteps=None takes the runs at the scripts' default length; N takes a
    `--total-timesteps N` sweep (run names ending in `__stepsN`), so lengths never mix.
    """
    found = [r for r in load_runs(experiment, root) if r["steps"] == total_timesteps]
    if not found:
        raise SystemExit(
            f"error: no finished runs (summary.json) under {Path(root) / experiment}"
            + ("" if total_timesteps is None else f" with __steps{total_timesteps}")
        )
    # A table rests only on runs whose code is known (a clean code_version in summary.json).
    runs = [r for r in found if known_code(r)]
    # A diverged run counts at its last evaluation (SPEC 1), and is named.
    diverged = ", ".join(
        f"{r['path'].name} ({r['summary']['diverged']})"
        for r in sorted(runs, key=lambda r: r["path"].name)
        if r["summary"].get("diverged")
    )
    unversioned = sorted(r["path"].name for r in found if not known_code(r))
    left_out = (
        f"Left out: {len(unversioned)} run{'s' * (len(unversioned) != 1)} whose summary.json "
        f"records no clean code version ({', '.join(unversioned)})."
        if unversioned
        else "Left out: no run (every summary.json records its code version)."
    )
    diverged_note = (
        "Diverged: runs that ended when a loss became NaN or infinite, scored at their last "
        f"evaluation: {diverged}."
        if diverged
        else "Diverged: no run ended on a NaN or infinite loss."
    )
    out_md, out_png = Path(out_dir) / f"{experiment}.md", Path(out_dir) / f"{experiment}.png"
    out_profile = Path(out_dir) / f"{experiment}_profile.png"
    if not runs:  # nothing to tabulate: say so, and drop the figures of an earlier report
        out_md.parent.mkdir(parents=True, exist_ok=True)
        out_png.unlink(missing_ok=True)
        out_profile.unlink(missing_ok=True)
        out_md.write_text(
            f"# {experiment}: results\n\nNo run with a recorded code version. {left_out}\n"
        )
        print(f"wrote {out_md} (no run with a recorded code version)")
        return out_md
    plot_curves(experiment, runs, out_png)
    plot_profile(experiment, runs, out_profile)
    if experiment in FRONTIER_EXPERIMENTS:
        plot_frontier(experiment, runs, out_png.with_name(f"{experiment}-frontier.png"))
    steps = sorted({r["summary"]["args"]["total_timesteps"] for r in runs})
    text = "\n\n".join(
        [
            f"# {experiment}: results",
            f"{len(runs)} finished runs under `{Path(root) / experiment}`"
            + (
                f" (sigma = {', '.join(map(str, SHARED_POINTS[experiment][1]))} with 8 noise "
                f"dimensions under `{Path(root) / SHARED_POINTS[experiment][0]}`: the same "
                "runs as that experiment's)"
                if experiment in SHARED_POINTS
                else ""
            )
            + ", "
            f"{'/'.join(map(str, steps))} environment steps each. Cells: mean (std) over seeds of "
            + (
                "the mean return of the last 100 training episodes (Train), of 30 test "
                "episodes, 10 per test layout (Test, the paper's metric), and of the 32 layouts "
                "outside training: 10 sampled episodes each (Unseen 32) and one with the most "
                "likely action (Unseen 32 greedy); – where a run predates that evaluation."
                if experiment == "crossing"
                else "the final evaluation's mean return over 10 episodes (dense reward, max 200)."
            )
            + " Best mean per column in bold.",
            format_table(experiment, runs),
            f"Paper's reported result: {PAPER_RESULTS[experiment]}",
            format_code_versions(runs),
            left_out,
            diverged_note,
            f"![curves]({out_png.name})",
        ]
        + (
            [f"![frontier]({experiment}-frontier.png)"]
            if experiment in FRONTIER_EXPERIMENTS
            else []
        )
        + (
            [
                "Each run's evaluations (final, best and the step it came at, and the first "
                "evaluation at or above 190):",
                format_runs(experiment, runs),
            ]
            if experiment != "crossing"
            else []
        )
        + statistics_sections(experiment, runs, out_profile)
        + (
            [
                "Success rate per layout outside training at the end of the runs (the 32 layouts "
                "of `envs.ALL_UNSEEN_LAYOUTS`, named by their first reset seed), sampled actions "
                "(10 episodes per layout, mean over seeds) / most likely action (fraction of seeds):",
                format_layout_success(runs),
            ]
            if experiment == "crossing"
            else []
        )
    )
    out_md.write_text(text + "\n")
    print(f"wrote {out_md}, {out_png} and {out_profile}")
    return out_md


# ---------------------------------------------------------------------------------------------
# The metric's diagnostics (DBC and DeePS): what each loss term pulls on the encoder, and the
# learned distance against its target, over training
# ---------------------------------------------------------------------------------------------

DIAGNOSTIC_PREFIXES = ("grad_norms/", "metric/")
# Kept in the saved curve too (not plotted): the SAC family's temperature and the encoder's
# output norm, which the results quote.
TRAINING_TAGS = ("losses/alpha", "charts/latent_norm")
CURVE_FILE = "diagnostics_curve.json"


def diagnostics_curve(run_path: Path, points: int = 100) -> dict[str, list[list[float]]]:
    """Each diagnostic tag (and TRAINING_TAGS) of a run's event file as at most `points` [step,
    median] pairs: the median of consecutive logged values, so a curve fits in a small file
    beside summary.json."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_path), size_guidance={"scalars": 0})
    acc.Reload()
    curves = {}
    for tag in acc.Tags()["scalars"]:
        if not tag.startswith(DIAGNOSTIC_PREFIXES) and tag not in TRAINING_TAGS:
            continue
        events = acc.Scalars(tag)
        chunks = np.array_split(np.arange(len(events)), min(points, len(events)))
        curves[tag] = [
            [events[c[-1]].step, float(np.median([events[i].value for i in c]))] for c in chunks
        ]
    return curves


def load_diagnostics_curve(run: dict) -> dict[str, np.ndarray]:
    """The run's diagnostics curve: from its event file (and saved beside summary.json), or
    from the saved file where no event file is left."""
    path = run["path"] / CURVE_FILE
    if list(run["path"].glob("events.out.tfevents.*")):
        curves = diagnostics_curve(run["path"])
        if curves:
            path.write_text(json.dumps(curves))
    if not path.exists():
        return {}
    return {tag: np.array(points) for tag, points in json.loads(path.read_text()).items()}


def format_diagnostics(runs: list[dict]) -> str:
    """Per run, the second-half medians that summary.json keeps: each term's gradient norm on the
    encoder, the metric's over the forward model's, the learned distance against its target, and
    the next states' distance as the forward model predicts it over the observed one (DeePS)."""
    lines = [
        "| run | metric grad | model grad | RL grad | metric / model | learned distance "
        "| target | policy or reward distance | embedding std | predicted / observed next |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for run in runs:
        d = run["summary"].get("diagnostics", {})
        metric_grad = d.get("grad_norms/deeps_loss", d.get("grad_norms/bisim_loss"))
        model_grad = d.get("grad_norms/transition_loss")
        distance = d.get("metric/policy_distance", d.get("metric/reward_distance"))
        ratio = metric_grad / model_grad if metric_grad is not None and model_grad else None
        predicted = d.get("metric/predicted_next_distance")
        observed = d.get("metric/observed_next_distance")
        next_ratio = predicted / observed if predicted is not None and observed else None
        cells = [
            metric_grad,
            model_grad,
            d.get("grad_norms/rl_loss"),
            ratio,
            d.get("metric/learned_distance"),
            d.get("metric/target"),
            distance,
            d.get("metric/embedding_std"),
            next_ratio,
        ]
        text = ["–" if v is None else f"{v:.3g}" for v in cells]
        lines.append(f"| {run['path'].name} | " + " | ".join(text) + " |")
    return "\n".join(lines)


def diagnostics_cells(experiment: str, runs: list[dict]) -> list[tuple[str, list[dict]]]:
    """The runs grouped by (method, noise) in the tables' order, each group's title and its runs
    by seed."""
    cells = []
    for method, (label, _, _) in METHODS[experiment].items():
        points = {(r["noise"], r.get("steps")) for r in runs if r["method"] == method}
        for noise, steps in sorted(points, key=lambda p: (p[0] or 0.0, p[1] or 0)):
            group = [
                r
                for r in runs
                if (r["method"], r["noise"], r.get("steps")) == (method, noise, steps)
            ]
            group.sort(key=lambda r: r["seed"] or 0)
            title = label if noise is None else f"{label}, σ = {noise:g}"
            title += f", {steps:,} steps" if steps else ""
            seeds = ", ".join(str(r["seed"]) for r in group)
            cells.append((f"{title} (seed{'s' if len(group) > 1 else ''} {seeds})", group))
    return cells


DIAGNOSTICS_COLUMNS = 4  # cells per row of the diagnostics plot


def diagnostics_figure(experiment: str, runs: list[dict], curves: Optional[dict] = None):
    """One cell per (method, noise), DIAGNOSTICS_COLUMNS to a row: gradient norms per term (log
    scale) above, learned distance, target, policy or reward distance and embedding spread
    below, over training; one line per seed, one colour per quantity. curves: each run's
    load_diagnostics_curve by its path, if already read."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = diagnostics_cells(experiment, runs)
    curves = curves or {r["path"]: load_diagnostics_curve(r) for r in runs}
    tags = sorted({tag for curve in curves.values() for tag in curve})
    tags = [tag for tag in tags if tag.startswith(DIAGNOSTIC_PREFIXES)]
    colours = {tag: f"C{i % 10}" for i, tag in enumerate(tags)}
    columns = min(DIAGNOSTICS_COLUMNS, len(cells))
    rows = -(-len(cells) // columns)
    fig, axes = plt.subplots(2 * rows, columns, figsize=(4.5 * columns, 6 * rows), squeeze=False)
    for i in range(len(cells), rows * columns):  # the last row's empty places
        row, col = divmod(i, columns)
        axes[2 * row][col].axis("off")
        axes[2 * row + 1][col].axis("off")
    for i, (title, group) in enumerate(cells):
        row, col = divmod(i, columns)
        top, bottom = axes[2 * row][col], axes[2 * row + 1][col]
        for tag in tags:
            ax = top if tag.startswith("grad_norms/") else bottom
            for k, run in enumerate(r for r in group if tag in curves[r["path"]]):
                points = curves[run["path"]][tag]
                label = tag.split("/", 1)[1] if k == 0 else None
                ax.plot(points[:, 0], points[:, 1], color=colours[tag], label=label, linewidth=0.8)
        top.set_yscale("log")
        top.set_title(title, fontsize=8)
        top.set_ylabel("gradient norm on the encoder")
        bottom.set_ylabel("batch mean")
        bottom.set_xlabel("environment steps")
        for ax in (top, bottom):
            if ax.lines:
                ax.legend(fontsize=6)
    fig.tight_layout()
    return fig


def plot_diagnostics(
    experiment: str, runs: list[dict], out_png: Path, curves: Optional[dict] = None
) -> None:
    """diagnostics_figure saved to out_png."""
    import matplotlib.pyplot as plt

    fig = diagnostics_figure(experiment, runs, curves)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=110)
    plt.close(fig)


def write_diagnostics_report(
    experiment: str, root: str = "bench_runs", out_dir: str = "results"
) -> Path:
    """results/<experiment>-metric.md and .png: the diagnostics of every run that has them. Every
    versioned run with an event file (SAC's too) gets its curve saved beside its summary.json."""
    versioned = [r for r in load_runs(experiment, root) if known_code(r)]
    # Read (and saved) once per run, while the event file is there; the plot reuses them.
    curves = {r["path"]: load_diagnostics_curve(r) for r in versioned}
    runs = [r for r in versioned if r["summary"].get("diagnostics")]
    if not runs:
        raise SystemExit(f"error: no run with diagnostics under {Path(root) / experiment}")
    out_md = Path(out_dir) / f"{experiment}-metric.md"
    out_png = out_md.with_suffix(".png")
    plot_diagnostics(experiment, runs, out_png, curves)
    text = "\n\n".join(
        [
            f"# {experiment}: the metric's diagnostics",
            "Medians over the second half of each run (summary.json's `diagnostics`). Gradient "
            "norms are of each loss term as weighted in the total loss, on the encoder's "
            "parameters; the metric is DeePS's or DBC's loss, the model the forward-model loss, "
            "RL the critic (SAC) or PPO loss. Distances are batch means; the embedding std is "
            "the spread of the metric's embedding (psi(phi(s)) for DeePS, phi(s) for DBC) across "
            "the batch, averaged over its dimensions.",
            format_diagnostics(runs),
            format_code_versions(runs),
            f"![diagnostics]({out_png.name})",
        ]
    )
    out_md.write_text(text + "\n")
    print(f"wrote {out_md} and {out_png}")
    return out_md


def _hint(metavar: str, default: str):
    """A flag whose None default means something: its metavar and what the default is."""
    return tyro.conf.arg(metavar=metavar, help_behavior_hint=f"(default: {default})")


@dataclass
class Run:
    """Run an experiment's grid (skipping finished runs)."""

    experiment: Experiment
    """which of the paper's experiments"""
    seeds: int = 2
    """seeds per (method, setting): 1 .. seeds"""
    workers: int = 2
    """parallel runs (one torch thread each)"""
    root: str = "bench_runs"
    """where the run folders and logs go"""
    noise_levels: Annotated[
        Optional[tuple[float, ...]], _hint("SIGMA [SIGMA ...]", "the grid's")
    ] = None
    """cartpole noise levels"""
    total_timesteps: Annotated[Optional[int], _hint("STEPS", "each script's own")] = None
    """override every script's run length (for a smaller sweep; the run names record it)"""
    methods: Annotated[Optional[tuple[str, ...]], _hint("METHOD [METHOD ...]", "all")] = None
    """a subset of the experiment's methods"""
    first_seed: int = 1
    """first seed (to split seeds over machines)"""
    dry_run: bool = False
    """print the commands of the grid and exit"""
    launcher: Literal["local", "slurm"] = "local"
    """local: a pool of `workers` processes here; slurm: one Slurm job array (via submitit)"""
    wait: bool = False
    """slurm: wait for the jobs to end, then list the failed runs"""
    slurm_partition: Annotated[Optional[str], _hint("NAME", "the cluster's")] = None
    """slurm: the partition"""
    slurm_time: int = 1440
    """slurm: time limit of each run's job, in minutes"""
    slurm_cpus_per_task: int = 1
    """slurm: CPUs of each run's job (its torch threads)"""
    slurm_mem: Annotated[Optional[str], _hint("MEM", "the cluster's")] = None
    """slurm: memory of each run's job, e.g. 4G"""
    slurm_array_parallelism: Annotated[Optional[int], _hint("N", "submitit's, 256")] = None
    """slurm: at most this many runs of the array at once"""
    slurm_additional: tuple[str, ...] = ()
    """slurm: other sbatch options as key=value items, e.g. account=myproject qos=low"""


@dataclass
class Report:
    """Tabulate and plot an experiment's finished runs."""

    experiment: Experiment
    """which of the paper's experiments"""
    root: str = "bench_runs"
    """where the run folders are"""
    out_dir: str = "results"
    """where results/<experiment>.md and .png go"""
    total_timesteps: Annotated[Optional[int], _hint("STEPS", "the full-length runs")] = None
    """report the `run --total-timesteps N` sweep instead of the full-length runs"""


@dataclass
class Diagnostics:
    """Tabulate and plot the metric's diagnostics of an experiment's DBC and DeePS runs."""

    experiment: Experiment
    """which of the paper's experiments"""
    root: str = "bench_runs"
    """where the run folders are (each run's curve is saved beside its summary.json)"""
    out_dir: str = "results"
    """where results/<experiment>-metric.md and .png go"""


@dataclass
class Speed:
    """Speed of every script on a short run at its defaults, beside a baseline revision's, and
    the machine's floors: its matmul rate and MiniGrid's random-action rate."""

    baseline: str = ""
    """a git revision whose scripts run beside the working tree's, each pair back to back"""
    cartpole_steps: int = 3_000
    """run length of the cartpole scripts (the 1,000-update burst included)"""
    crossing_steps: int = 30_000
    """run length of the crossing scripts (DeePS switches to aggregation at half of it)"""
    short_episode_length: int = 21
    """the crossing runs again with episodes cut at this many steps (a trained policy's length)"""
    repeats: int = 1
    """timed runs per script and version, the pairs interleaved; each figure is their median
    (on a shared machine one run's ratios move by up to about 20%)"""
    root: str = "bench_runs/speed"
    """where the speed runs go"""
    out_dir: str = "results"
    """where results/speed.md goes"""


SPEED_SCRIPTS = {
    "cartpole": ("sac_continuous_cartpole.py", "dbc_sac.py", "deeps_sac.py"),
    "crossing": ("ppo_crossing.py", "rapid_ppo.py", "dbc_ppo_crossing.py", "deeps_ppo_crossing.py"),
}

# `python -c` programs that run a script as __main__ with its own folder first on sys.path (so a
# baseline copy imports its own envs.py). SHORT_EPISODES cuts every crossing episode at argv[2]
# steps; COUNT_FLOPS writes the matmul FLOPs of the whole run to argv[2].
_RUN_SCRIPT = """
import os, runpy, sys
script = os.path.abspath(sys.argv[1])
sys.path.insert(0, os.path.dirname(script))
"""
SHORT_EPISODES = (
    _RUN_SCRIPT
    + """
import gymnasium as gym
import envs
length, make_crossing = int(sys.argv[2]), envs.make_crossing
envs.make_crossing = lambda *a, **k: gym.wrappers.TimeLimit(make_crossing(*a, **k), length)
sys.argv = [script, *sys.argv[3:]]
runpy.run_path(script, run_name="__main__")
"""
)
COUNT_FLOPS = (
    _RUN_SCRIPT
    + """
import json
import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import FlopCounterMode
MATMULS = ("mm", "addmm", "bmm", "baddbmm")


class MatmulShapes(TorchDispatchMode):
    # Counts each matmul call by its op and its tensor arguments' shapes and strides.
    def __init__(self):
        super().__init__()
        self.counts = {}

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        name = func.overloadpacket.__name__
        if name in MATMULS:
            tensors = [[list(a.shape), list(a.stride())] for a in args if isinstance(a, torch.Tensor)]
            key = json.dumps([name, tensors])
            self.counts[key] = self.counts.get(key, 0) + 1
        return func(*args, **(kwargs or {}))


out, sys.argv = sys.argv[2], [script, *sys.argv[3:]]
with FlopCounterMode(display=False) as counter, MatmulShapes() as shapes:
    runpy.run_path(script, run_name="__main__")
matmuls = [[*json.loads(key), count] for key, count in shapes.counts.items()]
json.dump({"flops": counter.get_total_flops(), "matmuls": matmuls}, open(out, "w"))
"""
)


TIMED_BLOCKS = 5  # time_per_call's blocks; the fastest one is the figure


def time_per_call(call: Callable[[], object], seconds: float, blocks: int = TIMED_BLOCKS) -> float:
    """The least seconds per call of `call` over `blocks` timed blocks of `seconds / blocks`
    each (at least one call a block). On a shared machine another process's burst slows some
    blocks; the fastest block is the time the call itself takes."""
    best = float("inf")
    for _ in range(blocks):
        calls, start = 0, time.perf_counter()
        while True:
            call()
            calls += 1
            if (elapsed := time.perf_counter() - start) >= seconds / blocks:
                break
        best = min(best, elapsed / calls)
    return best


def matmul_rate(m: int = 512, k: int = 256, n: int = 256, seconds: float = 2.0) -> float:
    """FLOP/s of an fp32 (m x k) @ (k x n) matmul on one torch thread (the SAC heads' shape),
    at the fastest of `time_per_call`'s blocks."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    a, b = torch.randn(m, k), torch.randn(k, n)
    for _ in range(20):
        a @ b
    per_call = time_per_call(lambda: a @ b, seconds)
    torch.set_num_threads(threads)
    return 2 * m * k * n / per_call


def random_action_sps(
    steps: int, seed: int = 0, episode_length: Optional[int] = None, stock: bool = False
) -> float:
    """Steps per second of uniform random actions in the crossing env as the scripts wrap it
    (episodes cut at `episode_length` steps if given; `stock`: MiniGrid's own env, its gen_obs,
    under the same wrappers)."""
    import gymnasium as gym

    import envs

    def make():
        env_id = envs.CROSSING_ID if stock else envs.FAST_CROSSING_ID
        env = envs.make_crossing(envs.TRAIN_LAYOUTS, env_id=env_id)
        env = env if episode_length is None else gym.wrappers.TimeLimit(env, episode_length)
        return gym.wrappers.RecordEpisodeStatistics(env)

    vector_env = gym.vector.SyncVectorEnv([make], autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    vector_env.reset(seed=seed)
    actions = np.random.default_rng(seed).integers(0, vector_env.single_action_space.n, (steps, 1))
    start = time.perf_counter()
    for action in actions:
        vector_env.step(action)
    return steps / (time.perf_counter() - start)


def export_revision(revision: str, folder: Path) -> Path:
    """The project's files at a git revision, extracted into `folder` (the baseline's scripts)."""
    folder.mkdir(parents=True, exist_ok=True)
    archive = subprocess.run(
        ["git", "-C", str(PROJECT_DIR), "archive", revision], capture_output=True, check=False
    )
    if archive.returncode != 0:
        raise SystemExit(f"error: git archive {revision}: {archive.stderr.decode().strip()}")
    subprocess.run(["tar", "-x", "-C", str(folder)], input=archive.stdout, check=True)
    return folder


def speed_flags(script: str, steps: int) -> list[str]:
    """A short run at the script's defaults, evaluated only at its end."""
    flags = ["--total-timesteps", str(steps), "--eval-frequency", str(steps)]
    if script in SPEED_SCRIPTS["crossing"]:
        flags += ["--unseen-eval-frequency", str(steps)]
    if script == "deeps_ppo_crossing.py":
        flags += ["--aggregation-start", str(steps // 2)]
    return flags


def timed_run(cmd: Speed, name: str, command: list[str]) -> dict:
    """Runs one speed command (one torch thread) and returns its summary.json."""
    run_path = Path(cmd.root) / name
    command = [*command, "--run-dir", cmd.root, "--run-name", name]
    job = Job(
        name, name, None, 1, tuple(command), run_path, Path(cmd.root) / "logs" / f"{name}.log"
    )
    if run_job(job, ".") != 0:
        raise SystemExit(f"error: {name} failed; log: {job.log_path}")
    return json.loads((run_path / "summary.json").read_text())


def update_matmuls(cmd: Speed, script_path: Path, name: str) -> dict:
    """Matmul FLOPs per update of a SAC-family script, and the time its matmuls take per update
    replayed alone (`matmul_time`): a 300-step run (100 random steps, then the 100-update burst
    and 1 update per step) under torch's FLOP counter, over its updates."""
    out = Path(cmd.root) / f"{name}.flops"
    flags = ["--total-timesteps", "300", "--learning-starts", "100", "--eval-frequency", "300"]
    command = [sys.executable, "-c", COUNT_FLOPS, str(script_path), str(out), *flags]
    num_updates = timed_run(cmd, name, command)["metrics"]["num_updates"]
    counted = json.loads(out.read_text())
    return {
        "flops": counted["flops"] / num_updates,
        "matmul_ms": 1e3 * matmul_time(counted["matmuls"]) / num_updates,
    }


def matmul_time(matmuls: list, seconds: float = 0.1) -> float:
    """Seconds that the recorded matmuls take, each [op, [[shape, stride], ...], count] replayed
    alone on one torch thread on random tensors of its shapes and strides, at the fastest of
    `time_per_call`'s blocks (cache-warm: at most the time the update spends in them)."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    total = 0.0
    for op, tensors, count in matmuls:
        args = []
        for shape, stride in tensors:
            size = 1 + sum((n - 1) * step for n, step in zip(shape, stride))
            args.append(torch.randn(size).as_strided(shape, stride))
        call = getattr(torch.ops.aten, op).default
        call(*args)  # warm-up
        total += count * time_per_call(functools.partial(call, *args), seconds)
    torch.set_num_threads(threads)
    return total


def median_timing(timings: list[dict]) -> dict:
    """Each measurement's median over the repeats."""
    return {key: float(np.median([t[key] for t in timings])) for key in timings[0]}


def measure_speed(cmd: Speed) -> Path:
    """Runs each script (and its baseline copy) one after another and writes results/speed.md."""
    versions = {"": PROJECT_DIR}
    if cmd.baseline:
        versions = {
            "baseline": export_revision(cmd.baseline, Path(cmd.root) / "baseline"),
            "": PROJECT_DIR,
        }
    rate = matmul_rate()
    floor = random_action_sps(cmd.crossing_steps)
    short_floor = random_action_sps(cmd.crossing_steps, episode_length=cmd.short_episode_length)
    stock_floor = random_action_sps(cmd.crossing_steps, stock=True)
    results: dict[tuple[str, str], dict] = {}
    for family, scripts in SPEED_SCRIPTS.items():
        steps = cmd.cartpole_steps if family == "cartpole" else cmd.crossing_steps
        for script in scripts:
            timings: dict[str, list[dict]] = {version: [] for version in versions}
            for repeat in range(cmd.repeats):  # interleaved: a slow spell hits both versions
                for version, folder in versions.items():
                    path, stem = folder / script, f"{version or 'current'}__{Path(script).stem}"
                    stem += f"__{repeat + 1}" if cmd.repeats > 1 else ""
                    flags = speed_flags(script, steps)
                    summary = timed_run(cmd, stem, [sys.executable, str(path), *flags])
                    timing = {"train_sps": summary["train_sps"]}
                    if family == "cartpole":
                        train_time = steps / summary["train_sps"]
                        timing["ms_per_update"] = (
                            1e3 * train_time / summary["metrics"]["num_updates"]
                        )
                    else:
                        short = [sys.executable, "-c", SHORT_EPISODES, str(path)]
                        short += [str(cmd.short_episode_length), *flags]
                        timing["short_sps"] = timed_run(cmd, f"{stem}__short", short)["train_sps"]
                    timings[version].append(timing)
                    print(script, version or "current", timing)
            for version, folder in versions.items():
                results[script, version] = median_timing(timings[version])
                if family == "cartpole" and not version:  # the FLOP-bound fraction: current code
                    stem = f"current__{Path(script).stem}__flops"
                    results[script, version] |= update_matmuls(cmd, folder / script, stem)
    text = format_speed(cmd, results, rate, (floor, short_floor, stock_floor))
    out = Path(cmd.out_dir) / "speed.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    print(f"wrote {out}")
    return out


def version_cells(results: dict, script: str, key: str, digits: int, baseline: bool) -> list[str]:
    """A script's measurement `key`, and with a baseline: the baseline's, then the speed-up
    (a time per update shrinks, a rate grows)."""
    new = results[script, ""][key]
    if not baseline:
        return [f"{new:.{digits}f}"]
    old = results[script, "baseline"][key]
    speedup = old / new if key.startswith("ms_") else new / old
    return [f"{old:.{digits}f}", f"{new:.{digits}f}", f"{speedup:.2f}x"]


def format_speed(cmd: Speed, results: dict, rate: float, floors: tuple[float, ...]) -> str:
    """results/speed.md from the measurements of `measure_speed`; floors: the crossing env's
    random-action rates (the scripts' env, the same with short episodes, MiniGrid's own env)."""
    floor, short_floor, stock_floor = floors
    baseline = f" beside the scripts at `{cmd.baseline}`" if cmd.baseline else ""
    command = "python benchmark.py speed" + "".join(
        f" --{field.name.replace('_', '-')} {getattr(cmd, field.name)}"
        for field in fields(Speed)
        if field.name not in ("root", "out_dir") and getattr(cmd, field.name) != field.default
    )  # the options that change a measurement, where they differ from their defaults
    has_baseline = bool(cmd.baseline)
    sac, ppo = SPEED_SCRIPTS["cartpole"][0], SPEED_SCRIPTS["crossing"][0]
    lines = [
        "# Speed",
        "",
        f"`{command}`: the working tree's scripts (`{code_version_of_tree()}`){baseline}, one",
        "torch thread each, one run at a time, evaluation time excluded. The same seed and flags in",
        "both columns. "
        + (
            f"Each figure is the median of {cmd.repeats} runs, baseline and current interleaved."
            if cmd.repeats > 1
            else "Each figure is one run: on a shared machine its ratios move by up to about 20%."
        ),
        "",
        "- matmul rate, fp32 512x256 @ 256x256 on one thread (the fastest of "
        f"{TIMED_BLOCKS} timed blocks):",
        f"  {rate / 1e9:.1f} GFLOP/s",
        f"- crossing env with random actions (the PPO family's floor): {floor:.0f} steps/s; with",
        f"  episodes cut at {cmd.short_episode_length} steps: {short_floor:.0f} steps/s",
        "- MiniGrid's own crossing env (its `gen_obs`, which `envs.CrossingEnv` replaces with a",
        f"  numpy view giving the same observations), same wrappers: {stock_floor:.0f} steps/s",
        "",
        f"## SAC family: cart-pole, {cmd.cartpole_steps:,} steps at the defaults (batch 512)",
        "",
        "Time per update includes the step's env step and action. FLOP-bound: the update's matmul",
        "FLOPs (torch's FLOP counter) at the matmul rate above, as a fraction of the time taken.",
        "FLOPs vs SAC: the least a sibling can cost relative to SAC where matmuls bound the update.",
        "Matmuls alone: each matmul of the update (and the step's action), with its shapes and",
        "strides, timed alone on random data (the fastest of "
        f"{TIMED_BLOCKS} timed blocks, as the matmul rate),",
        "summed per update; their share of the time per update bounds what a change that keeps",
        "the matmuls can gain: at most 1 / share.",
        "",
    ]
    header = ["script"]
    header += ["ms/update, baseline", "ms/update", "speed-up"] if has_baseline else ["ms/update"]
    header += ["vs SAC", "matmul GFLOP/update", "FLOPs vs SAC", "FLOP-bound ms"]
    header += ["FLOP-bound fraction", "matmuls alone, ms", "matmul share"]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for script in SPEED_SCRIPTS["cartpole"]:
        new = results[script, ""]
        row = [f"`{script}`", *version_cells(results, script, "ms_per_update", 2, has_baseline)]
        bound_ms = 1e3 * new["flops"] / rate
        row += [f"{new['ms_per_update'] / results[sac, '']['ms_per_update']:.2f}x"]
        row += [
            f"{new['flops'] / 1e9:.2f}",
            f"{new['flops'] / results[sac, '']['flops']:.2f}x",
            f"{bound_ms:.2f}",
            f"{bound_ms / new['ms_per_update']:.2f}",
            f"{new['matmul_ms']:.2f}",
            f"{new['matmul_ms'] / new['ms_per_update']:.2f}",
        ]
        lines.append("| " + " | ".join(row) + " |")
    lines += [
        "",
        f"## PPO family: crossing, {cmd.crossing_steps:,} steps at the defaults",
        "",
        "Steps/s with the random initial policy (~300-step episodes) and, in the last three",
        f"columns, with every episode cut at {cmd.short_episode_length} steps as a trained policy's",
        "are (RAPID's imitation steps and buffer inserts come per finished episode). Per step vs",
        "PPO: time per step relative to `ppo_crossing.py` in the same regime. Of MiniGrid's own",
        "rate: steps/s over the stock env's random-action rate.",
        "",
    ]
    header = ["script"]
    header += ["steps/s, baseline", "steps/s", "speed-up"] if has_baseline else ["steps/s"]
    header += ["of the env rate", "of MiniGrid's own rate", "per step vs PPO"]
    header += ["short episodes: steps/s", "of the env rate", "per step vs PPO"]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for script in SPEED_SCRIPTS["crossing"]:
        new, base = results[script, ""], results[ppo, ""]
        row = [f"`{script}`", *version_cells(results, script, "train_sps", 0, has_baseline)]
        row += [f"{new['train_sps'] / floor:.2f}", f"{new['train_sps'] / stock_floor:.2f}"]
        row += [f"{base['train_sps'] / new['train_sps']:.2f}x"]
        row += [f"{new['short_sps']:.0f}", f"{new['short_sps'] / short_floor:.2f}"]
        row += [f"{base['short_sps'] / new['short_sps']:.2f}x"]
        lines.append("| " + " | ".join(row) + " |")
    lines += [
        "",
        "## Targets",
        "",
        "The project's speed targets, checked on the figures above. The PPO family's floor is given",
        "against both envs: MiniGrid's own (the target's wording) and the scripts' numpy view.",
        "",
        "| target | script | measured | met |",
        "|---|---|---|---|",
    ]
    for target, script, measured, met in speed_targets(results, floors, has_baseline):
        lines.append(f"| {target} | `{script}` | {measured} | {'yes' if met else 'no'} |")
    return "\n".join(lines) + "\n"


# The project's speed targets: SAC 1.5x faster per update than the baseline, DBC and DeePS at most
# 1.3x SAC per update, the PPO family at least half the env's random-action rate, and RAPID,
# DBC-PPO and DeePS-PPO at most 1.5x PPO per step with random and with trained-length episodes.
SAC_SPEEDUP_TARGET, SAC_SIBLING_TARGET = 1.5, 1.3
PPO_FLOOR_TARGET, PPO_SIBLING_TARGET = 0.5, 1.5


def speed_targets(
    results: dict, floors: tuple[float, ...], has_baseline: bool
) -> list[tuple[str, str, str, bool]]:
    """(target, script, measured value, met) for each target the measurements can check; the
    SAC speed-up only with a baseline. floors as in format_speed."""
    floor, _, stock_floor = floors
    sac, ppo = SPEED_SCRIPTS["cartpole"][0], SPEED_SCRIPTS["crossing"][0]
    rows = []
    if has_baseline:
        speedup = results[sac, "baseline"]["ms_per_update"] / results[sac, ""]["ms_per_update"]
        target = f"speed-up per update over the baseline >= {SAC_SPEEDUP_TARGET}x"
        rows.append((target, sac, f"{speedup:.2f}x", speedup >= SAC_SPEEDUP_TARGET))
    for script in SPEED_SCRIPTS["cartpole"][1:]:
        ratio = results[script, ""]["ms_per_update"] / results[sac, ""]["ms_per_update"]
        target = f"time per update <= {SAC_SIBLING_TARGET}x SAC's"
        rows.append((target, script, f"{ratio:.2f}x", ratio <= SAC_SIBLING_TARGET))
    for name, rate in (("MiniGrid's own env", stock_floor), ("the scripts' env", floor)):
        for script in SPEED_SCRIPTS["crossing"]:
            fraction = results[script, ""]["train_sps"] / rate
            target = f"steps/s >= {PPO_FLOOR_TARGET} of {name}'s random-action rate"
            rows.append((target, script, f"{fraction:.2f}", fraction >= PPO_FLOOR_TARGET))
    for script in SPEED_SCRIPTS["crossing"][1:]:
        ratios = [
            results[ppo, ""][key] / results[script, ""][key] for key in ("train_sps", "short_sps")
        ]
        target = f"time per step <= {PPO_SIBLING_TARGET}x PPO's, random / short episodes"
        measured = f"{ratios[0]:.2f}x / {ratios[1]:.2f}x"
        rows.append((target, script, measured, max(ratios) <= PPO_SIBLING_TARGET))
    return rows


def code_version_of_tree() -> str:
    """The working tree's commit, with `-dirty` if it has uncommitted changes (envs.code_version)."""
    sys.path.insert(0, str(PROJECT_DIR))
    import envs

    return envs.code_version()


def launch_on_slurm(cmd: Run, jobs: list[Job], argv: list[str]) -> int:
    """`run --launcher slurm`: submits the grid; without --wait, says how to follow it."""
    try:
        parameters = slurm_parameters(cmd)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    executor = make_slurm_executor(slurm_folder(jobs[0]) / "submitit", parameters)
    threads = cmd.slurm_cpus_per_task
    result = submit_grid(jobs, executor, threads, cmd.wait, squeue_states, SLURM_POLL_SECONDS)
    if cmd.wait:
        return 1 if result["failed"] else 0
    benchmark = ["python", os.path.relpath(PROJECT_DIR / "benchmark.py")]
    wait = [*benchmark, *argv, "--wait"]
    report = [*benchmark, "report", "--experiment", cmd.experiment, "--root", cmd.root]
    if cmd.total_timesteps is not None:
        report += ["--total-timesteps", str(cmd.total_timesteps)]
    print(
        f"progress: squeue -u $USER; logs: {jobs[0].log_path.parent}/\n"
        f"wait for the jobs and list the failed runs (submits nothing while they are queued):\n"
        f"  {shlex.join(wait)}\n"
        f"then tabulate and plot:\n  {shlex.join(report)}"
    )
    return 0


def main(argv: Optional[list[str]] = None) -> int:
    cmd = tyro.extras.subcommand_cli_from_dict(
        {"run": Run, "report": Report, "diagnostics": Diagnostics, "speed": Speed}, args=argv
    )
    if isinstance(cmd, Diagnostics):
        write_diagnostics_report(cmd.experiment, cmd.root, cmd.out_dir)
        return 0
    if isinstance(cmd, Report):
        write_report(cmd.experiment, cmd.root, cmd.out_dir, cmd.total_timesteps)
        return 0
    if isinstance(cmd, Speed):
        measure_speed(cmd)
        return 0
    try:
        jobs = build_grid(
            cmd.experiment,
            cmd.seeds,
            cmd.root,
            cmd.noise_levels,
            cmd.total_timesteps,
            cmd.methods,
            cmd.first_seed,
        )
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if cmd.workers < 1 and cmd.launcher == "local":
        print(f"error: --workers must be >= 1, got {cmd.workers}", file=sys.stderr)
        return 2
    if cmd.dry_run:
        for job in jobs:
            print(" ".join(["python", *job.command[1:]]))
        return 0
    if cmd.launcher == "slurm":
        return launch_on_slurm(cmd, jobs, argv if argv is not None else sys.argv[1:])
    result = run_grid(jobs, cmd.workers)
    return 1 if result["failed"] else 0


if __name__ == "__main__":
    sys.exit(main())
