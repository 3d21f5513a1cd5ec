"""Tests of bench/experiments.py (SPEC section 10): the experiments' grids and their command lines,
each parsed by its script's own ``Args``, and the points a frontier shares with the paper's grid."""

from __future__ import annotations

import importlib
import itertools
import shlex
from pathlib import Path

import pytest
import tyro
from _bench_helpers import GRIDS, RANDOMIZED, SHARED, check_job, settings_of, write_run

from bench.experiments import build_grid
from bench.runs import load_runs


@pytest.mark.parametrize("seeds", [1, 3])
@pytest.mark.parametrize("experiment", list(GRIDS))
def test_grid_is_methods_by_settings_by_seeds(experiment, seeds, tmp_path):
    jobs = build_grid(experiment, seeds, root=str(tmp_path), python="my-python")
    expected = {
        (m, n, s)
        for m in GRIDS[experiment]
        for n in settings_of(experiment, m)
        for s in range(1, seeds + 1)
    }
    assert len(jobs) == len(expected)
    assert {(j.method, j.noise, j.seed) for j in jobs} == expected
    for field in ("name", "run_path", "log_path"):
        assert len({getattr(j, field) for j in jobs}) == len(jobs), field
    for job in jobs:
        check_job(job, experiment, tmp_path, python="my-python")
        if experiment == "randomized-cartpole":
            assert shlex.join(RANDOMIZED) in shlex.join(job.command)


@pytest.mark.parametrize(
    "experiment, kwargs, expected",
    [
        (
            "sparse-cartpole",
            dict(noise_levels=(0.5, 1), total_timesteps=1234, methods=("deeps-ir", "sac")),
            dict(methods={"deeps-ir", "sac"}, noises={0.5, 1.0}, steps=1234),
        ),
        (
            "randomized-cartpole",
            dict(noise_levels=(0.2,), methods=("dbc",)),
            dict(methods={"dbc"}, noises={0.2}, steps=None),
        ),
        (
            "crossing",
            dict(noise_levels=(0.5,), total_timesteps=4096, methods=("rapid",)),
            dict(methods={"rapid"}, noises={None}, steps=4096),
        ),
    ],
)
def test_grid_options(experiment, kwargs, expected, tmp_path):
    jobs = build_grid(experiment, 2, root=str(tmp_path), first_seed=7, **kwargs)
    assert {(j.method, j.noise, j.seed) for j in jobs} == set(
        itertools.product(expected["methods"], expected["noises"], (7, 8))
    )
    for job in jobs:
        check_job(job, experiment, tmp_path, steps=expected["steps"])
        if expected["steps"] is not None:
            assert job.name.endswith(f"__steps{expected['steps']}")


@pytest.mark.parametrize(
    "experiment, seeds, methods",
    [
        ("sparse-cartpole", 1, ("sac", "nope")),
        ("crossing", 1, ("sac",)),  # a cart-pole method is unknown to crossing
        ("randomized-cartpole", 1, ("dbc-ir",)),  # not in experiment 2
        ("sparse-cartpole", 0, None),
        ("crossing", -1, None),
    ],
)
def test_grid_rejects_unknown_methods_and_no_seeds(experiment, seeds, methods):
    with pytest.raises(ValueError):
        build_grid(experiment, seeds, methods=methods)


@pytest.mark.parametrize("experiment", list(GRIDS))
def test_every_command_parses_with_its_scripts_args(experiment, tmp_path):
    """Each command's flags are accepted by the target script's own tyro ``Args``, and land on
    the fields they should (the method's flags, seed, noise, run folder, run length)."""
    for job in build_grid(experiment, 1, root=str(tmp_path), total_timesteps=1000):
        module = importlib.import_module(Path(job.command[1]).stem)
        args = tyro.cli(module.Args, args=list(job.command[2:]))
        assert (args.seed, args.run_dir, args.run_name) == (
            job.seed,
            str(tmp_path / SHARED.get((experiment, job.method, job.noise), experiment)),
            job.name,
        )
        assert args.total_timesteps == 1000
        if job.noise is not None:
            assert args.noise == job.noise
        for attr, value in GRIDS[experiment][job.method][2].items():
            if attr == "learning_starts":  # a run shorter than it learns at its last step
                value = min(value, 1000)
            assert getattr(args, attr) == value, (job.name, attr)


@pytest.mark.parametrize(
    "experiment, method, steps, starts",
    [
        ("sparse-cartpole", "sac", 300, 300),  # the script's default 1,000 is capped
        ("sparse-cartpole", "deeps", 5000, 1000),  # shorter than the run: kept
        ("mujoco-distractors", "dbc-halfcheetah", 4000, 4000),  # the method's 5,000 is capped
        ("mujoco-distractors", "sac-halfcheetah", 6000, 5000),
    ],
)
def test_a_smaller_sweep_learns_no_later_than_its_last_step(
    experiment, method, steps, starts, tmp_path
):
    """The scripts refuse --learning-starts above --total-timesteps: a shorter --total-timesteps
    override caps it, and leaves it alone otherwise."""
    (job,) = build_grid(
        experiment,
        1,
        root=str(tmp_path),
        total_timesteps=steps,
        methods=(method,),
        noise_levels=(1.0,),
    )
    module = importlib.import_module(Path(job.command[1]).stem)
    args = tyro.cli(module.Args, args=list(job.command[2:]))
    assert (args.total_timesteps, args.learning_starts) == (steps, starts)


@pytest.mark.parametrize(
    "frontier, grid",
    [("noise-frontier", "sparse-cartpole"), ("randomized-frontier", "randomized-cartpole")],
)
def test_a_frontier_shares_its_sigma_1_points_with_the_papers_grid(frontier, grid, tmp_path):
    """The shared points run once, in the grid's folder, with the grid's command; the frontier's
    report reads them there, and none of the grid's own points."""
    jobs = build_grid(frontier, 1, root=str(tmp_path))
    grid_jobs = {job.run_path: job for job in build_grid(grid, 1, root=str(tmp_path))}
    shared = [job for job in jobs if (job.run_path.parent.name == grid)]
    assert sorted(job.name for job in shared) == sorted(
        f"{m}__noise1.0__seed1" for (e, m, _) in SHARED if e == frontier
    )
    for job in shared:
        assert job.command == grid_jobs[job.run_path].command
    for name in ("deeps__noise1.0__seed1", "deeps__noise0.5__seed1", "sac__noise0.0__seed1"):
        write_run(tmp_path, grid, name, {"metrics": {}})
    write_run(tmp_path, frontier, "deeps__noise2.0__seed1", {"metrics": {}})
    got = sorted(
        (r["path"].parent.name, r["path"].name) for r in load_runs(frontier, str(tmp_path))
    )
    assert got == sorted([(frontier, "deeps__noise2.0__seed1"), (grid, "deeps__noise1.0__seed1")])
