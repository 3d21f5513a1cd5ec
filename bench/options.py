"""The options of the CLI's subcommands (`run`, `report`, `diagnostics`, `speed`), one dataclass
each: tyro reads their flags, defaults and help from the fields and their docstrings."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Literal, Optional

import tyro

from bench.experiments import EXTENSIONS, METHODS, PAPER_EXPERIMENTS, Experiment

EXPERIMENT_HELP = (
    f"which experiment: the paper's ({', '.join(PAPER_EXPERIMENTS)}) or one of the project's "
    f"extensions ({', '.join(EXTENSIONS)})"
)
METHODS_HELP = "a subset of the experiment's methods: " + "; ".join(
    f"{experiment}: {' '.join(methods)}" for experiment, methods in METHODS.items()
)


def _hint(metavar: str, default: str, help: Optional[str] = None):
    """A flag whose None default means something: its metavar and what the default is (and its
    help, where the field's docstring cannot hold it)."""
    return tyro.conf.arg(metavar=metavar, help=help, help_behavior_hint=f"(default: {default})")


@dataclass
class RunOptions:
    """Run an experiment's grid (skipping finished runs)."""

    experiment: Annotated[Experiment, tyro.conf.arg(help=EXPERIMENT_HELP)]
    seeds: int = 2
    """seeds per (method, setting): first-seed .. first-seed + seeds - 1 (the README uses 5)"""
    workers: int = 2
    """parallel runs (one torch thread each)"""
    root: str = "bench_runs"
    """where the run folders and logs go"""
    noise_levels: Annotated[
        Optional[tuple[float, ...]], _hint("SIGMA [SIGMA ...]", "the grid's")
    ] = None
    """cartpole noise levels"""
    total_timesteps: Annotated[Optional[int], _hint("STEPS", "each script's own")] = None
    """override every script's run length (for a smaller sweep; the run names record it; a
    SAC-family run shorter than its --learning-starts then starts learning at its last step)"""
    methods: Annotated[
        Optional[tuple[str, ...]], _hint("METHOD [METHOD ...]", "all", METHODS_HELP)
    ] = None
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
class ReportOptions:
    """Tabulate and plot an experiment's finished runs."""

    experiment: Annotated[Experiment, tyro.conf.arg(help=EXPERIMENT_HELP)]
    root: str = "bench_runs"
    """where the run folders are"""
    out_dir: str = "results"
    """where results/<experiment>.md and .png go"""
    total_timesteps: Annotated[Optional[int], _hint("STEPS", "the full-length runs")] = None
    """report the `run --total-timesteps N` sweep instead of the full-length runs"""


@dataclass
class DiagnosticsOptions:
    """Tabulate and plot the metric's diagnostics of an experiment's DBC and DeePS runs."""

    experiment: Annotated[Experiment, tyro.conf.arg(help=EXPERIMENT_HELP)]
    root: str = "bench_runs"
    """where the run folders are (each run's curve is saved beside its summary.json)"""
    out_dir: str = "results"
    """where results/<experiment>-metric.md and .png go"""


@dataclass
class CheckOptions:
    """Rerun a short same-seed run of every (commit, method) the experiments' runs were made at,
    at that commit and at the final code (HEAD), and compare them bitwise."""

    experiments: tuple[Experiment, ...] = (
        "sparse-cartpole",
        "randomized-cartpole",
        "crossing",
        "noise-frontier",
        "randomized-frontier",
        "mujoco-distractors",
    )
    """the experiments whose runs' commits are checked (default: those with a results page)"""
    commits: Annotated[tuple[str, ...], _hint("COMMIT", "every commit of the runs")] = ()
    """only the runs made at these commits (a prefix of at least 7 hex digits each)"""
    root: str = "results/summaries"
    """where the run folders are"""
    out: str = "results/commit-check.md"
    """the page written (and its outcomes beside it as .json)"""
    work_dir: Annotated[Optional[str], _hint("DIR", "the system's temporary folder")] = None
    """where the commits' checkouts and the short runs go (removed at the end)"""


@dataclass
class SpeedOptions:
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
