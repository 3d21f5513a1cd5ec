"""The command line: `run`, `report`, `diagnostics`, `check` and `speed` (python benchmark.py SUBCOMMAND
--help, or deeps-bench SUBCOMMAND --help).

Usage:
    python benchmark.py run --experiment randomized-cartpole --seeds 2 --workers 2
    python benchmark.py run --experiment crossing --seeds 5 --workers 8 --dry-run
    python benchmark.py report --experiment randomized-cartpole
    python benchmark.py check          # same-seed short runs at each commit of the tables
    python benchmark.py speed          # steps/s of every script on a short run -> results/speed.md

`run` starts each script invocation of the grid on a pool of worker processes (one torch
thread each, bench/local.py), writes each run's output to `<root>/<experiment>/logs/<run>.log`,
skips finished runs (an interrupted sweep resumes; bench/runs.py says what counts as finished)
and lists failed runs at the end. `run --launcher slurm` submits the same commands as one Slurm
job array (bench/slurm.py, docs/cluster.md). `report` reads the runs' summaries and TensorBoard
event files and writes `results/<experiment>.md` (mean (std) table in the paper's layout; with
rliable, interquartile mean and mean with 95% stratified-bootstrap intervals, the probability
of improvement of DeePS over each method, and a verdict per paper claim),
`results/<experiment>.png` (curves, 95% CI bands) and `results/<experiment>_profile.png`
(performance profiles).
"""

from __future__ import annotations

import os
import shlex
import sys
from pathlib import Path
from typing import Optional

import tyro

from bench import local, slurm
from bench.check import agrees, commit_check
from bench.diagnostics import write_diagnostics_report
from bench.experiments import PROJECT_DIR, Job, build_grid
from bench.mujoco import write_mujoco_report
from bench.options import CheckOptions, DiagnosticsOptions, ReportOptions, RunOptions, SpeedOptions
from bench.report import write_report
from bench.runs import is_finished
from bench.speed import measure_speed


def launch_on_slurm(cmd: RunOptions, jobs: list[Job], argv: list[str]) -> int:
    """`run --launcher slurm`: submits the grid; without --wait, says how to follow it."""
    try:
        parameters = slurm.slurm_parameters(cmd)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    executor = slurm.make_slurm_executor(slurm.slurm_folder(jobs[0]) / "submitit", parameters)
    threads = cmd.slurm_cpus_per_task
    result = slurm.submit_grid(
        jobs, executor, threads, cmd.wait, slurm.squeue_states, slurm.SLURM_POLL_SECONDS
    )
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
        {
            "run": RunOptions,
            "report": ReportOptions,
            "diagnostics": DiagnosticsOptions,
            "check": CheckOptions,
            "speed": SpeedOptions,
        },
        args=argv,
    )
    if isinstance(cmd, DiagnosticsOptions):
        write_diagnostics_report(cmd.experiment, cmd.root, cmd.out_dir)
        return 0
    if isinstance(cmd, ReportOptions):
        if cmd.experiment == "mujoco-distractors":  # its scores are not the cart-pole's 0 .. 200
            write_mujoco_report(cmd.root, cmd.out_dir)
            return 0
        write_report(cmd.experiment, cmd.root, cmd.out_dir, cmd.total_timesteps)
        return 0
    if isinstance(cmd, CheckOptions):
        short = [c for c in cmd.commits if len(c) < 7]
        if short:
            print(f"error: --commits needs 7 hex digits or more, got {short}", file=sys.stderr)
            return 2
        outcomes = commit_check(
            list(cmd.experiments), cmd.root, Path(cmd.out), cmd.work_dir, list(cmd.commits)
        )
        differ = [o for o in outcomes if not agrees(o)]
        print(f"{len(outcomes)} (commit, method) pairs, {len(differ)} not identical; {cmd.out}")
        return 1 if differ else 0
    if isinstance(cmd, SpeedOptions):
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
        finished = sum(is_finished(job.run_path) for job in jobs)
        print(
            f"# {len(jobs) - finished} of {len(jobs)} runs to do; {finished} finished under "
            f"{cmd.root} (run skips them)",
            file=sys.stderr,
        )
        return 0
    if cmd.launcher == "slurm":
        return launch_on_slurm(cmd, jobs, argv if argv is not None else sys.argv[1:])
    result = local.run_grid(jobs, cmd.workers)
    return 1 if result["failed"] else 0
