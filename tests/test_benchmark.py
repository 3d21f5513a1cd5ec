"""Tests of benchmark.py (SPEC section 10): the three experiments' grids and their command lines
(each parsed by its script's own ``Args``), the dry run, the sweep runner (resume, failures,
logs, one thread per run), the run-folder parser, and the report of a tiny sweep of real runs
(the report's statistics: tests/test_report_stats.py)."""

from __future__ import annotations

import importlib
import itertools
import json
import os
import shlex
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
import tyro
from conftest import (
    DEEPS,
    NOISE,
    REPO_ROOT,
    SAC,
    SMALL_MODEL,
    TOTAL_STEPS,
    assert_plot_image,
    read_scalars,
    run_tiny,
)

import benchmark
import envs
from benchmark import Job, build_grid, load_runs, run_grid, run_job

NOISES = (0.0, 0.1, 0.2, 0.5, 1.0)
RANDOMIZED = (
    "--sparsity 1.0 --randomize-rewards --hidden-dim 128 --batch-size 1024 --lr-decay 0.99"
).split()
RANDOMIZED_ATTRS = {
    "sparsity": 1.0,
    "randomize_rewards": True,
    "hidden_dim": 128,
    "batch_size": 1024,
    "lr_decay": 0.99,
}
IR, NO_IR = {"intrinsic_reward": True}, {"intrinsic_reward": False}

# experiment -> method -> (script, extra flags, attributes of the parsed Args), written out
# independently of benchmark.METHODS.
GRIDS: dict[str, dict[str, tuple[str, tuple[str, ...], dict]]] = {
    "sparse-cartpole": {
        "sac": ("sac_continuous_cartpole.py", (), {"sparsity": 0.01}),
        "dbc": ("dbc_sac.py", (), {**NO_IR, "latent_constraint": "none"}),
        "dbc-ir": ("dbc_sac.py", ("--intrinsic-reward",), {**IR, "latent_constraint": "none"}),
        "deeps": ("deeps_sac.py", (), {**NO_IR, "latent_constraint": "projection"}),
        "deeps-ir": (
            "deeps_sac.py",
            ("--intrinsic-reward",),
            {**IR, "latent_constraint": "projection"},
        ),
        "deeps-none": (
            "deeps_sac.py",
            ("--latent-constraint", "none"),
            {**NO_IR, "latent_constraint": "none"},
        ),
        "deeps-normalize": (
            "deeps_sac.py",
            ("--latent-constraint", "normalize"),
            {**NO_IR, "latent_constraint": "normalize"},
        ),
        "deeps-normalize-ir": (
            "deeps_sac.py",
            ("--latent-constraint", "normalize", "--intrinsic-reward"),
            {**IR, "latent_constraint": "normalize"},
        ),
        "deeps-model-only": (
            "deeps_sac.py",
            ("--deeps-coef", "0"),
            {**NO_IR, "latent_constraint": "projection", "deeps_coef": 0.0},
        ),
        "deeps-polyak": (
            "deeps_sac.py",
            ("--deeps-target-tau", "0.005"),
            {**NO_IR, "deeps_target_tau": 0.005, "deeps_coef": 0.5},
        ),
        "sac-alpha1": ("sac_continuous_cartpole.py", ("--init-alpha", "1.0"), {"init_alpha": 1.0}),
        "dbc-alpha1": ("dbc_sac.py", ("--init-alpha", "1.0"), {"init_alpha": 1.0, **NO_IR}),
        "deeps-alpha1": ("deeps_sac.py", ("--init-alpha", "1.0"), {"init_alpha": 1.0, **NO_IR}),
    },
    "randomized-cartpole": {
        "sac": ("sac_continuous_cartpole.py", tuple(RANDOMIZED), RANDOMIZED_ATTRS),
        "dbc": ("dbc_sac.py", tuple(RANDOMIZED), {**RANDOMIZED_ATTRS, **NO_IR}),
        "deeps": (
            "deeps_sac.py",
            tuple(RANDOMIZED),
            {**RANDOMIZED_ATTRS, **NO_IR, "latent_constraint": "projection"},
        ),
        "deeps-model-only": (
            "deeps_sac.py",
            (*RANDOMIZED, "--deeps-coef", "0"),
            {**RANDOMIZED_ATTRS, **NO_IR, "deeps_coef": 0.0},
        ),
    },
    "crossing": {
        "ppo": ("ppo_crossing.py", (), {}),
        "rapid": ("rapid_ppo.py", (), {}),
        "dbc": ("dbc_ppo_crossing.py", (), {}),
        "deeps": ("deeps_ppo_crossing.py", (), {}),
        "deeps-model-only": ("deeps_ppo_crossing.py", ("--deeps-coef", "0"), {"deeps_coef": 0.0}),
        "deeps-polyak": (
            "deeps_ppo_crossing.py",
            ("--deeps-target-tau", "0.001"),
            {"deeps_target_tau": 0.001},
        ),
        "deeps-observed": (
            "deeps_ppo_crossing.py",
            ("--deeps-next-states", "observed"),
            {"deeps_next_states": "observed", "deeps_target_tau": 1.0},
        ),
    },
    "noise-frontier": {
        "sac-alpha1": ("sac_continuous_cartpole.py", ("--init-alpha", "1.0"), {"sparsity": 0.01}),
        "deeps-alpha1": ("deeps_sac.py", ("--init-alpha", "1.0"), {"init_alpha": 1.0}),
        "deeps": ("deeps_sac.py", (), {"init_alpha": 0.01, "noise_dims": 8}),
        "sac-alpha1-32d": (
            "sac_continuous_cartpole.py",
            ("--init-alpha", "1.0", "--noise-dims", "32"),
            {"init_alpha": 1.0, "noise_dims": 32},
        ),
        "deeps-alpha1-32d": (
            "deeps_sac.py",
            ("--init-alpha", "1.0", "--noise-dims", "32"),
            {"init_alpha": 1.0, "noise_dims": 32},
        ),
        "deeps-32d": ("deeps_sac.py", ("--noise-dims", "32"), {"noise_dims": 32}),
    },
    "randomized-frontier": {
        "sac": ("sac_continuous_cartpole.py", tuple(RANDOMIZED), RANDOMIZED_ATTRS),
        "dbc": ("dbc_sac.py", tuple(RANDOMIZED), {**RANDOMIZED_ATTRS, "noise_dims": 8}),
        "deeps": ("deeps_sac.py", tuple(RANDOMIZED), {**RANDOMIZED_ATTRS, "init_alpha": 0.01}),
        "sac-32d": (
            "sac_continuous_cartpole.py",
            (*RANDOMIZED, "--noise-dims", "32"),
            {**RANDOMIZED_ATTRS, "noise_dims": 32},
        ),
        "dbc-32d": (
            "dbc_sac.py",
            (*RANDOMIZED, "--noise-dims", "32"),
            {**RANDOMIZED_ATTRS, "noise_dims": 32},
        ),
        "deeps-32d": (
            "deeps_sac.py",
            (*RANDOMIZED, "--noise-dims", "32"),
            {**RANDOMIZED_ATTRS, "noise_dims": 32},
        ),
    },
}
SETTINGS = {
    "sparse-cartpole": NOISES,
    "randomized-cartpole": NOISES,
    "crossing": (None,),
    "noise-frontier": (1.0, 2.0, 4.0),
    "randomized-frontier": (1.0, 2.0, 4.0),
}
# Methods that run at some settings only: the 32-dimension frontiers at sigma = 1.
ONLY_AT = {
    **{("noise-frontier", m): (1.0,) for m in ("sac-alpha1-32d", "deeps-alpha1-32d", "deeps-32d")},
    **{("randomized-frontier", m): (1.0,) for m in ("sac-32d", "dbc-32d", "deeps-32d")},
}


# noise-frontier's points that are sparse-cartpole's (same script, flags and noise): they run in
# sparse-cartpole's folder.
SHARED = {
    **{
        ("noise-frontier", m, 1.0): "sparse-cartpole"
        for m in ("sac-alpha1", "deeps-alpha1", "deeps")
    },
    **{("randomized-frontier", m, 1.0): "randomized-cartpole" for m in ("sac", "dbc", "deeps")},
}


def settings_of(experiment: str, method: str) -> tuple:
    return ONLY_AT.get((experiment, method), SETTINGS[experiment])


def options(tokens) -> dict[str, str | None]:
    """The ``--flag value`` / bare ``--flag`` tokens of a command line as a dict; no flag twice."""
    out: dict[str, str | None] = {}
    tokens = list(tokens)
    while tokens:
        flag = tokens.pop(0)
        assert flag.startswith("--") and flag not in out, flag
        out[flag] = tokens.pop(0) if tokens and not tokens[0].startswith("--") else None
    return out


def expected_name(method, noise, seed, steps=None) -> str:
    name = method if noise is None else f"{method}__noise{float(noise)}"
    return f"{name}__seed{seed}" + ("" if steps is None else f"__steps{steps}")


def expected_options(experiment, method, noise, seed, run_dir, steps=None) -> dict:
    out = {**options(GRIDS[experiment][method][1]), "--seed": str(seed)}
    if noise is not None:
        out["--noise"] = str(float(noise))
    if steps is not None:
        out["--total-timesteps"] = str(steps)
    name = expected_name(method, noise, seed, steps)
    return {**out, "--run-dir": str(run_dir), "--run-name": name}


def script_of(path: str, cwd: Path) -> Path:
    """The script a command's (possibly relative) path names, checked to exist in the repo."""
    script = (cwd / path).resolve()
    assert script.is_file() and script.parent == REPO_ROOT, script
    return script


def check_job(job: Job, experiment: str, root: Path, steps=None, python=sys.executable) -> None:
    """The job's command line, run name and folders are the ones its method and setting call for."""
    out = root / SHARED.get((experiment, job.method, job.noise), experiment)
    assert job.command[0] == python
    assert script_of(job.command[1], Path.cwd()).name == GRIDS[experiment][job.method][0]
    assert options(job.command[2:]) == expected_options(
        experiment, job.method, job.noise, job.seed, out, steps
    )
    assert job.name == expected_name(job.method, job.noise, job.seed, steps)
    assert job.run_path == out / job.name
    assert job.log_path == out / "logs" / f"{job.name}.log"


# ---------------------------------------------------------------------------------------------
# Grids
# ---------------------------------------------------------------------------------------------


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
            assert getattr(args, attr) == value, (job.name, attr)


# ---------------------------------------------------------------------------------------------
# CLI
# ---------------------------------------------------------------------------------------------


def crossing_expectation():
    return [
        (GRIDS["crossing"][m][0], expected_options("crossing", m, None, s, "bench_runs/crossing"))
        for s in (1, 2)
        for m in GRIDS["crossing"]
    ]


def sparse_expectation():
    return [
        (
            GRIDS["sparse-cartpole"][m][0],
            expected_options("sparse-cartpole", m, 0.5, 3, "r/sparse-cartpole", 1000),
        )
        for m in ("sac", "deeps")
    ]


@pytest.mark.parametrize(
    "argv, expectation",
    [
        (["run", "--experiment", "crossing", "--seeds", "2", "--dry-run"], crossing_expectation),
        (
            "run --experiment sparse-cartpole --seeds 1 --noise-levels 0.5 --methods sac deeps "
            "--total-timesteps 1000 --first-seed 3 --root r --dry-run".split(),
            sparse_expectation,
        ),
    ],
)
def test_dry_run_prints_the_commands_and_runs_nothing(
    argv, expectation, tmp_path, monkeypatch, capsys
):
    def must_not_run(*args, **kwargs):
        raise AssertionError("a dry run ran something")

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(benchmark, "run_grid", must_not_run)
    monkeypatch.setattr(benchmark, "run_job", must_not_run)
    assert benchmark.main(argv) == 0
    lines = capsys.readouterr().out.splitlines()
    expected = expectation()
    assert len(lines) == len(expected)
    printed = []
    for line in lines:
        tokens = shlex.split(line)
        assert tokens[0] == "python"
        printed.append((script_of(tokens[1], tmp_path).name, options(tokens[2:])))
    key = lambda item: item[1]["--run-name"]  # noqa: E731
    assert sorted(printed, key=key) == sorted(expected, key=key)
    assert list(tmp_path.iterdir()) == []  # no run folder, no log


def test_main_rejects_an_unknown_method(capsys):
    argv = ["run", "--experiment", "crossing", "--methods", "sac", "--dry-run"]
    assert benchmark.main(argv) == 2
    captured = capsys.readouterr()
    assert "unknown methods ['sac']" in captured.err and captured.out == ""


@pytest.mark.parametrize(
    "code, writes_summary, expected", [(3, False, 1), (0, False, 1), (0, True, 0)]
)
def test_main_returns_1_when_a_run_failed(code, writes_summary, expected, tmp_path, monkeypatch):
    started = []

    def fake_run_job(job, cwd, keep_open=()):
        started.append(job)
        if writes_summary:
            job.run_path.mkdir(parents=True)
            (job.run_path / "summary.json").write_text("{}")
        return code

    monkeypatch.setattr(benchmark, "run_job", fake_run_job)
    argv = ["run", "--experiment", "crossing", "--seeds", "1", "--methods", "ppo", "--root"]
    assert benchmark.main([*argv, str(tmp_path), "--workers", "1"]) == expected
    assert [j.run_path for j in started] == [tmp_path / "crossing" / "ppo__seed1"]


# ---------------------------------------------------------------------------------------------
# Runner
# ---------------------------------------------------------------------------------------------

# A stand-in for a training script: argv = run path, file of calls, exit code, write summary?
CHILD = """
import os, pathlib, sys
run_path, calls, code, write = sys.argv[1:5]
name = pathlib.Path(run_path).name
with open(calls, "a") as f:
    f.write(name + "\\n")
print("stdout of", name, "threads", os.environ["OMP_NUM_THREADS"], "cwd", os.getcwd())
print("stderr of", name, file=sys.stderr)
if write != "0":  # "1": a summary; other text: the summary of a run that diverged so
    pathlib.Path(run_path).mkdir(parents=True, exist_ok=True)
    diverged = "" if write == "1" else '"diverged": "' + write + '"'
    (pathlib.Path(run_path) / "summary.json").write_text("{" + diverged + "}")
sys.exit(int(code))
"""


def fake_job(tmp_path: Path, name: str, code: int = 0, writes_summary: bool = True) -> Job:
    run_path = tmp_path / "runs" / name
    command = (sys.executable, "-c", CHILD, str(run_path), str(tmp_path / "calls.txt"))
    command += (str(code), str(int(writes_summary)))
    return Job(name, "sac", None, 1, command, run_path, tmp_path / "runs" / "logs" / f"{name}.log")


def calls(tmp_path: Path) -> list[str]:
    path = tmp_path / "calls.txt"
    return sorted(path.read_text().split()) if path.exists() else []


def names(pairs) -> set:
    return {(job.name, code) for job, code in pairs}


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
    holder = benchmark.claim(busy)
    benchmark.lock_path(stale).write_text("some-host 12345\n")  # left behind, not held
    result = run_grid([busy, stale, free], workers=1, cwd=str(tmp_path))
    assert result["busy"] == [busy]
    assert names(result["done"]) == {("stale", 0), ("free", 0)}
    assert calls(tmp_path) == ["free", "stale"]
    assert "run or finished by another process" in capsys.readouterr().out
    assert benchmark.claim(busy) is None  # still held by its holder
    os.close(holder)
    again = benchmark.claim(stale)  # released after the run
    assert again is not None
    os.close(again)
    # Listed before another sweep finished it: the lock is free, but summary.json now exists.
    late = fake_job(tmp_path, "late")
    late.run_path.mkdir(parents=True)
    (late.run_path / "summary.json").write_text("{}")
    assert benchmark.run_claimed(late, str(tmp_path)) is None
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


def test_a_run_holds_its_lock_until_its_own_process_ends(tmp_path):
    """The run's process inherits the lock: a sweep killed while its run goes on does not free
    the run for another sweep."""
    job = fake_job(tmp_path, "child")
    fd = benchmark.claim(job)
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"], pass_fds=(fd,))
    try:
        os.close(fd)  # the sweep lets go (or dies); the run's process still holds the lock
        assert benchmark.claim(job) is None
    finally:
        child.kill()
        child.wait()
    fd = benchmark.claim(job)
    assert fd is not None
    os.close(fd)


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


# ---------------------------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------------------------


def write_run(root: Path, experiment: str, name: str, summary: dict | None = None) -> Path:
    path = root / experiment / name
    path.mkdir(parents=True)
    if summary is not None:
        (path / "summary.json").write_text(json.dumps(summary))
    return path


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


def as_if_committed(run_path: Path) -> dict:
    """Gives a tiny run made from a checkout with uncommitted .py edits (code_version ending in
    "-dirty") a clean code_version, as a run from a commit has: the reports read only such runs,
    and these tests are about the reports, not about the checkout they run in."""
    summary_path = run_path / "summary.json"
    summary = json.loads(summary_path.read_text())
    if str(summary.get("code_version")).endswith("-dirty"):
        summary["code_version"] = summary["code_version"].removesuffix("-dirty")
        summary_path.write_text(json.dumps(summary))
    return summary


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    """Two real tiny SAC runs of a randomized-cartpole sweep, plus a DBC run made from the
    first one's folder with a lower final return, and their report."""
    tmp = tmp_path_factory.mktemp("sweep")
    run_dir = tmp / "bench" / "randomized-cartpole"
    sac = [
        as_if_committed(
            run_tiny(
                SAC,
                run_dir,
                f"sac__noise{NOISE}__seed{seed}",
                *("--seed", str(seed), "--sparsity", "1.0", "--randomize-rewards"),
            ).path
        )
        for seed in (1, 2)
    ]
    dbc_path = run_dir / f"dbc__noise{NOISE}__seed1"
    shutil.copytree(run_dir / f"sac__noise{NOISE}__seed1", dbc_path)
    dbc = json.loads((dbc_path / "summary.json").read_text())
    dbc["metrics"]["final_eval_return"] = min(s["metrics"]["final_eval_return"] for s in sac) - 5
    dbc["sps"] = 123.0
    (dbc_path / "summary.json").write_text(json.dumps(dbc))
    out_md = benchmark.write_report(
        "randomized-cartpole", root=str(tmp / "bench"), out_dir=str(tmp / "results")
    )
    return {"md": out_md, "sac": sac, "dbc": dbc, "out_dir": tmp / "results"}


def table_row(text: str, label: str) -> list[str]:
    rows = [line for line in text.splitlines() if line.startswith(f"| {label} |")]
    return [cell.strip() for cell in rows[0].strip("|").split("|")]


def test_report_table(sweep):
    assert sweep["md"] == sweep["out_dir"] / "randomized-cartpole.md"
    text = sweep["md"].read_text()
    assert f"| method | sigma = {NOISE} | seeds | steps/s |" in text
    returns = np.array([s["metrics"]["final_eval_return"] for s in sweep["sac"]])
    sps = np.mean([s["sps"] for s in sweep["sac"]])
    assert table_row(text, "SAC")[:4] == [
        "SAC",
        f"**{returns.mean():.1f} ({returns.std():.1f})**",  # the best mean, in bold
        "2",
        f"{sps:.0f}",
    ]
    assert table_row(text, "DBC") == [
        "DBC",
        f"{sweep['dbc']['metrics']['final_eval_return']:.1f} (0.0)",
        "1",
        "123",
    ]
    assert "DeePS" not in table_row(text, "method")  # no row for a method without runs
    assert "3 finished runs" in text and f"{TOTAL_STEPS} environment steps each" in text
    assert "![curves](randomized-cartpole.png)" in text


def test_report_lists_code_versions(sweep):
    text = sweep["md"].read_text()
    version = sweep["sac"][0]["code_version"]
    assert all(s["code_version"] == version for s in sweep["sac"])
    # the two SAC runs and the DBC run copied from one of them share the version
    shown = "not recorded" if version is None else f"`{version}`"
    assert f"Code versions (git commit of each run): {shown} (3 runs)." in text


def test_code_versions_are_counted_most_common_first():
    runs = [{"summary": {"code_version": v}} for v in ("b", "a", "b", None)] + [{"summary": {}}]
    assert benchmark.format_code_versions(runs) == (
        "Code versions (git commit of each run): `b` (2 runs), not recorded (2 runs), `a` (1 run)."
    )


def test_report_iqm(sweep):
    """The IQM row of SAC: normalized returns (over 200), two runs so nothing is trimmed, the
    interval within the runs' range; a single noise level, so the pooled column agrees."""
    text = sweep["md"].read_text()
    iqm_section = text[text.index("IQM:") : text.index("Mean:")]
    assert table_row(iqm_section, "method") == ["method", f"sigma = {NOISE}", "all sigma", "runs"]
    label, cell, pooled, runs = table_row(iqm_section, "SAC")
    scores = np.array([s["metrics"]["final_eval_return"] for s in sweep["sac"]]) / 200
    assert (label, runs, pooled) == ("SAC", "2", cell)
    shown_point, interval = cell.split(" [")
    low, high = (float(x) for x in interval.rstrip("]").split(", "))
    assert shown_point == f"{scores.mean():.3f}"
    point = float(shown_point)
    assert scores.min() - 1e-3 <= low <= point <= high <= scores.max() + 1e-3


def test_report_plot(sweep):
    assert_plot_image(sweep["out_dir"] / "randomized-cartpole.png")


def test_plot_keeps_one_color_per_method_across_panels(monkeypatch, tmp_path):
    """A sparse grid where each panel holds different methods (SAC and DBC at sigma = 0, DeePS
    alone at 0.1): a method must not take another's color because it is first in its panel."""
    pytest.importorskip("matplotlib")
    settings = [("sac", 0.0), ("dbc", 0.0), ("deeps", 0.1), ("dbc", 1.0), ("sac", 1.0)]
    runs = [{"method": m, "noise": n, "seed": 1, "summary": {}} for m, n in settings]
    steps = np.array([2000, 4000])
    monkeypatch.setattr(benchmark, "run_curve", lambda run, tag: (steps, np.array([1.0, 2.0])))
    fig = benchmark.plot_curves("sparse-cartpole", runs, tmp_path / "curves.png")
    colors: dict[str, set[str]] = {}
    for ax in fig.axes:
        for line in ax.get_lines():
            if line.get_label() in {"SAC", "DBC", "DeePS"}:
                colors.setdefault(line.get_label(), set()).add(line.get_color())
    assert sorted(colors) == ["DBC", "DeePS", "SAC"]
    assert all(len(c) == 1 for c in colors.values())  # one color per method in every panel
    assert len(set().union(*colors.values())) == 3  # and different methods differ
    legend = fig.axes[0].get_legend()
    assert [t.get_text() for t in legend.get_texts()] == ["SAC", "DBC", "DeePS"]
    assert (tmp_path / "curves.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize("experiment", list(GRIDS))
def test_report_without_runs_exits_with_an_error(experiment, tmp_path):
    (tmp_path / "bench" / experiment / "logs").mkdir(parents=True)
    with pytest.raises(SystemExit) as exit_info:
        benchmark.main(
            ["report", "--experiment", experiment, "--root", str(tmp_path / "bench")]
            + ["--out-dir", str(tmp_path / "results")]
        )
    assert "no finished runs" in str(exit_info.value.code)
    assert not (tmp_path / "results").exists()


def test_report_never_mixes_run_lengths(tmp_path):
    """The default report takes the full-length runs; --total-timesteps N takes the __stepsN ones."""
    for name, value, steps in (
        ("sac__noise0.0__seed1", 111.0, 50000),
        ("sac__noise0.0__seed1__steps300", 7.0, 300),
    ):
        folder = tmp_path / "bench" / "randomized-cartpole" / name
        folder.mkdir(parents=True)
        summary = {
            "metrics": {"final_eval_return": value},
            "eval_curve": [[steps, value]],
            "sps": 1.0,
            "code_version": "abc",
            "args": {"total_timesteps": steps},
        }
        (folder / "summary.json").write_text(json.dumps(summary))
    for steps, shown, hidden in ((None, "111.0", "7.0 ("), (300, "7.0", "111.0")):
        out = benchmark.write_report(
            "randomized-cartpole", str(tmp_path / "bench"), str(tmp_path / "out"), steps
        )
        text = out.read_text()
        assert shown in text and hidden not in text


def test_report_counts_a_diverged_run_at_its_last_evaluation_and_names_it(tmp_path):
    """SPEC 1: a diverged run (summary.json's `diverged`) is tabulated at its final return, the
    last evaluation before the divergence, and named; its steps/s (a shorter run's) is not."""
    runs = {
        "dbc__noise0.5__seed1": (30.0, [[2000, 30.0]], None, 10.0),
        "dbc__noise0.5__seed2": (10.0, [[2000, 10.0]], "loss 'qf1_loss' became inf", 99.0),
    }
    for name, (final, curve, diverged, sps) in runs.items():
        summary = {
            "metrics": {"final_eval_return": final},
            "eval_curve": curve,
            "diverged": diverged,
            "sps": sps,
            "code_version": "abc",
            "args": {"total_timesteps": 50000},
        }
        write_run(tmp_path / "bench", "sparse-cartpole", name, summary)
    out = benchmark.write_report("sparse-cartpole", str(tmp_path / "bench"), str(tmp_path / "out"))
    text = out.read_text()
    # seeds 1 and 2: 30 and 10, mean 20, std 10 (population); the only row, so in bold; steps/s
    # seed 1's alone
    assert table_row(text, "DBC")[1:] == ["**20.0 (10.0)**", "2", "10"]
    assert (
        "Diverged: runs that ended when a loss became NaN or infinite, scored at their last "
        "evaluation: dbc__noise0.5__seed2 (loss 'qf1_loss' became inf)." in text
    )
    seed2 = tmp_path / "bench" / "sparse-cartpole" / "dbc__noise0.5__seed2" / "summary.json"
    seed2.write_text(seed2.read_text().replace("\"loss 'qf1_loss' became inf\"", "null"))
    out = benchmark.write_report("sparse-cartpole", str(tmp_path / "bench"), str(tmp_path / "out"))
    assert "Diverged: no run ended on a NaN or infinite loss." in out.read_text()
    assert table_row(out.read_text(), "DBC")[3] == "54"  # (10 + 99) / 2, rounded


def test_cell_curves_hold_a_diverged_runs_last_value_on():
    finished = (np.array([1, 2, 3, 4]), np.array([1.0, 2.0, 3.0, 4.0]), False)
    other = (np.array([2, 3, 4, 5]), np.array([0.0, 0.0, 0.0, 0.0]), False)
    diverged = (np.array([1, 2]), np.array([7.0, 9.0]), True)
    steps, values = benchmark.cell_curves([finished, other, diverged])
    np.testing.assert_array_equal(steps, [2, 3, 4])
    np.testing.assert_array_equal(values, [[2, 3, 4], [0, 0, 0], [9, 9, 9]])
    steps, values = benchmark.cell_curves([diverged])
    np.testing.assert_array_equal(values, [[7, 9]])


def test_random_action_floor_is_positive():
    assert benchmark.random_action_sps(200) > 0
    assert benchmark.random_action_sps(200, episode_length=5) > 0
    assert benchmark.random_action_sps(200, stock=True) > 0


def test_time_per_call_is_the_fastest_blocks_time(monkeypatch):
    """Five blocks of 0.4 s, the fake call moving the fake clock: by 1 s a call in the first
    block (one call), 0.125 s in the second (four calls in 0.5 s), 0.25 s in the third and
    fourth (two calls each) and 1 s in the last. The least time per call is the second
    block's 0.125 s, neither the first's, the last's nor a mean over the blocks."""
    now = [0.0]
    steps = iter([1.0] + [0.125] * 4 + [0.25] * 4 + [1.0])
    monkeypatch.setattr(benchmark.time, "perf_counter", lambda: now[0])

    def call():
        now[0] += next(steps)

    assert benchmark.time_per_call(call, seconds=2.0, blocks=5) == 0.125
    assert next(steps, None) is None  # every block ran the calls the docstring counts


def test_matmul_rate_is_the_flops_of_the_timed_calls(monkeypatch):
    """2 m k n FLOPs per call over the time per call. A fake clock that moves 0.5 s per read:
    each of the five 0.4 s blocks times one call at 0.5 s."""
    clock = iter(np.arange(0.0, 1000.0, 0.5))
    monkeypatch.setattr(benchmark.time, "perf_counter", lambda: next(clock))
    rate = benchmark.matmul_rate(8, 4, 2, seconds=2.0)
    assert rate == pytest.approx(2 * 8 * 4 * 2 / 0.5)


def test_flop_count_program_records_each_matmul_with_its_shapes(tmp_path):
    """COUNT_FLOPS on a script of two matmuls, one of them on a transposed view and a broadcast
    bias: torch's FLOP count (2 m k n each) and each call's op, shapes, strides and count."""
    script = tmp_path / "two_matmuls.py"
    script.write_text(
        "import torch\n"
        "a, b = torch.ones(8, 4), torch.ones(2, 4)\n"
        "for _ in range(3):\n"
        "    a @ b.t()\n"
        "torch.addmm(torch.zeros(2), a, b.t())\n"
    )
    out = tmp_path / "counted.json"
    command = [sys.executable, "-c", benchmark.COUNT_FLOPS, str(script), str(out)]
    subprocess.run(command, check=True, cwd=tmp_path)
    counted = json.loads(out.read_text())
    assert counted["flops"] == 4 * 2 * 8 * 4 * 2
    assert sorted(counted["matmuls"]) == [
        ["addmm", [[[2], [1]], [[8, 4], [4, 1]], [[4, 2], [1, 4]]], 1],
        ["mm", [[[8, 4], [4, 1]], [[4, 2], [1, 4]]], 3],
    ]


def test_matmul_time_is_each_calls_time_times_its_count(monkeypatch):
    """A fake clock that moves 0.5 s per read times every call at 0.5 s (as in the matmul-rate
    test); 3 + 1 calls replayed on tensors of their recorded shapes and strides (a transposed
    view, a broadcast bias) take 2 s."""
    replayed = []
    clock = iter(np.arange(0.0, 1000.0, 0.5))
    monkeypatch.setattr(benchmark.time, "perf_counter", lambda: next(clock))
    matmuls = [
        ["mm", [[[8, 4], [4, 1]], [[4, 2], [1, 4]]], 3],
        ["addmm", [[[2], [1]], [[8, 4], [4, 1]], [[4, 2], [1, 4]]], 1],
    ]
    real_addmm = torch.ops.aten.addmm.default

    def addmm(bias, a, b):
        replayed.append([(list(t.shape), list(t.stride())) for t in (bias, a, b)])
        return real_addmm(bias, a, b)

    monkeypatch.setattr(torch.ops.aten.addmm, "default", addmm)
    assert benchmark.matmul_time(matmuls, seconds=2.0) == pytest.approx(2.0)
    assert replayed[0] == [([2], [1]), ([8, 4], [4, 1]), ([4, 2], [1, 4])]


def fake_speed_run(monkeypatch, tmp_path, fake_timed_run, repeats: int) -> str:
    """results/speed.md of `measure_speed` with the timed runs faked (1 GFLOP and 5 ms of matmuls
    per update, 100 GFLOP/s, random actions at 8,000 steps/s and MiniGrid's own env at 4,000)."""
    monkeypatch.setattr(benchmark, "timed_run", fake_timed_run)
    matmuls = {"flops": 1e9, "matmul_ms": 5.0}
    monkeypatch.setattr(benchmark, "update_matmuls", lambda cmd, path, name: matmuls)
    monkeypatch.setattr(benchmark, "matmul_rate", lambda: 100e9)
    monkeypatch.setattr(
        benchmark,
        "random_action_sps",
        lambda steps, episode_length=None, stock=False: 4000.0 if stock else 8000.0,
    )
    monkeypatch.setattr(benchmark, "export_revision", lambda rev, folder: tmp_path / "old")
    cmd = benchmark.Speed(
        baseline="abc123",
        cartpole_steps=1000,
        crossing_steps=40,
        root=str(tmp_path / "r"),
        out_dir=str(tmp_path / "o"),
        repeats=repeats,
    )
    return benchmark.measure_speed(cmd).read_text()


def test_speed_repeats_interleave_the_versions_and_take_medians(tmp_path, monkeypatch):
    """--repeats 3: baseline, current, baseline, current, ... per script; each figure is the
    median of its three runs (a slow spell in one run does not move it)."""
    calls = []
    slow = {1: 1.0, 2: 3.0, 3: 1.1}  # the second repeat runs 3x slower

    def fake_timed_run(cmd, name, command):
        calls.append(name)
        version, stem, repeat = name.split("__")[:3]
        speedup = (1.0 if version == "baseline" else 2.0) / slow[int(repeat)]
        if stem in ("sac_continuous_cartpole", "dbc_sac", "deeps_sac"):
            return {"train_sps": 1e3 / (20.0 / speedup), "metrics": {"num_updates": 1000}}
        return {"train_sps": 1000.0 * speedup}

    text = fake_speed_run(monkeypatch, tmp_path, fake_timed_run, repeats=3)
    sac = [name for name in calls if "sac_continuous" in name]
    assert sac == [
        f"{v}__sac_continuous_cartpole__{r}" for r in (1, 2, 3) for v in ("baseline", "current")
    ]
    # medians: baseline 20 x 1.1 = 22 ms, current 11 ms; steps/s 1000 / 1.1 and 2000 / 1.1
    assert "| `sac_continuous_cartpole.py` | 22.00 | 11.00 | 2.00x | 1.00x |" in text
    assert "| `ppo_crossing.py` | 909 | 1818 | 2.00x |" in text
    # the options that differ from their defaults, so that the command reruns this measurement
    command = (
        "python benchmark.py speed --baseline abc123 --cartpole-steps 1000 --crossing-steps 40"
    )
    assert f"`{command} --repeats 3`" in text
    assert "Each figure is the median of 3 runs, baseline and current interleaved." in text


def test_speed_runs_each_script_beside_its_baseline_and_tabulates_ratios(tmp_path, monkeypatch):
    """measure_speed: each script's baseline copy, then the working tree's, with the same flags;
    the table's ratios recomputed here from the fake measurements."""
    calls = []
    ms = {"sac_continuous_cartpole": 20.0, "dbc_sac": 26.0, "deeps_sac": 28.0}
    sps = {"ppo_crossing": 2000.0, "rapid_ppo": 1800.0, "dbc_ppo_crossing": 1500.0}
    sps["deeps_ppo_crossing"] = 1400.0

    def fake_timed_run(cmd, name, command):
        calls.append((name, command))
        version, stem = name.split("__")[:2]
        speedup = 1.0 if version == "baseline" else 2.0
        if stem in ms:  # 1,000 updates over the run's 1,000 steps
            return {"train_sps": 1e3 / (ms[stem] / speedup), "metrics": {"num_updates": 1000}}
        short = 0.5 if name.endswith("__short") else 1.0
        return {"train_sps": sps[stem] * speedup * short}

    text = fake_speed_run(monkeypatch, tmp_path, fake_timed_run, repeats=1)
    scripts = [s for family in benchmark.SPEED_SCRIPTS.values() for s in family]
    timed = [(name, command) for name, command in calls if not name.endswith("__short")]
    assert [name for name, _ in timed] == [
        f"{version}__{script[:-3]}" for script in scripts for version in ("baseline", "current")
    ]
    for (_, old), (_, new) in zip(timed[::2], timed[1::2]):
        assert old[1] == str(tmp_path / "old" / Path(new[1]).name)  # the baseline's copy
        assert old[2:] == new[2:]  # the same flags
    deeps = dict(timed)["current__deeps_ppo_crossing"]
    assert deeps[deeps.index("--aggregation-start") + 1] == "20"
    # dbc_sac: 26 -> 13 ms (2.00x), 13 / 10 ms of SAC = 1.30x; 1 GFLOP at 100 GFLOP/s = 10 ms;
    # matmuls alone 5 ms, 0.38 of 13
    row = "| `dbc_sac.py` | 26.00 | 13.00 | 2.00x | 1.30x | 1.00 | 1.00x | 10.00 | 0.77 | 5.00 | 0.38 |"
    assert row in text
    # rapid: 1800 -> 3600 steps/s; 3600 / 8000 = 0.45 of the env, 3600 / 4000 = 0.90 of the
    # stock env; PPO 4000 / 3600 = 1.11x; short episodes: half of each
    row = "| `rapid_ppo.py` | 1800 | 3600 | 2.00x | 0.45 | 0.90 | 1.11x | 1800 | 0.23 | 1.11x |"
    assert row in text
    assert "--baseline abc123" in text


def test_curves_fall_back_to_the_summary_without_event_files(tmp_path):
    summary = {"eval_curve": [[100, 1.0], [200, 3.0]], "train_curve": [[100, 0.5]]}
    run = {"path": tmp_path, "summary": summary}
    steps, values = benchmark.run_curve(run, "eval/test_return")
    np.testing.assert_array_equal(steps, [100, 200])
    np.testing.assert_array_equal(values, [1.0, 3.0])
    steps, values = benchmark.run_curve(run, "charts/train_return")
    np.testing.assert_array_equal(values, [0.5])
    assert len(benchmark.run_curve({"path": tmp_path, "summary": {}}, "eval/test_return")[0]) == 0


def crossing_summary(train, test, unseen=None) -> dict:
    """A crossing summary.json; ``unseen`` = (sampled, greedy) per-layout success, or None for a
    run from before the unseen-layout evaluation."""
    metrics = {"final_train_return": train, "final_test_return": test}
    summary = {"metrics": metrics, "sps": 100.0, "code_version": "abc", "args": {}}
    summary["args"]["total_timesteps"] = 1000
    summary["eval_curve"], summary["train_curve"] = [[1000, test]], [[1000, train]]
    if unseen is not None:
        sampled, greedy = unseen
        layouts = [str(k) for k in envs.ALL_UNSEEN_LAYOUTS]
        summary["unseen_layout_success"] = dict(zip(layouts, sampled))
        summary["unseen_layout_success_greedy"] = dict(zip(layouts, greedy))
        metrics["final_unseen_return"] = 0.5 * float(np.mean(sampled))
        metrics["final_unseen_return_greedy"] = 0.5 * float(np.mean(greedy))
        summary["unseen_curve"] = [[500, 0.1, 0.2], [1000, metrics["final_unseen_return"], 0.4]]
    return summary


def test_crossing_report_has_the_unseen_columns_and_layout_table(tmp_path):
    n = len(envs.ALL_UNSEEN_LAYOUTS)
    rng = np.random.default_rng(0)
    unseen = {
        seed: (rng.random(n).round(1), rng.integers(0, 2, n).astype(float)) for seed in (1, 2)
    }
    root = tmp_path / "bench" / "crossing"
    summaries = {
        "deeps__seed1": crossing_summary(0.9, 0.3, unseen[1]),
        "deeps__seed2": crossing_summary(0.8, 0.1, unseen[2]),
        "ppo__seed1": crossing_summary(0.7, 0.2),  # no unseen evaluation
    }
    for name, summary in summaries.items():
        (root / name).mkdir(parents=True)
        (root / name / "summary.json").write_text(json.dumps(summary))
    out = benchmark.write_report("crossing", root=str(tmp_path / "bench"), out_dir=str(tmp_path))
    text = out.read_text()
    assert "| method | Train | Test | Unseen 32 | Unseen 32 greedy | seeds | steps/s |" in text
    sampled_means = [0.5 * unseen[s][0].mean() for s in (1, 2)]
    assert (
        table_row(text, "DeePS")[3]
        == f"**{np.mean(sampled_means):.3f} ({np.std(sampled_means):.3f})**"
    )
    assert table_row(text, "PPO")[3:5] == ["–", "–"]
    # DeePS's test 0.3 and 0.1 against PPO's 0.2: one pair won, one lost; PPO has no unseen score
    improvement = text[text.index("| X | score |") : text.index("Performance profile")]
    assert table_row(improvement, "PPO")[:5] == [
        "PPO",
        "Test",
        "the 3 test layouts",
        "2 / 1",
        "0.50",
    ]
    assert sum(line.startswith("| PPO |") for line in improvement.splitlines()) == 1
    details = text[text.index("Success rate per layout") :]
    assert table_row(details, "layout") == ["layout", "DeePS"]  # PPO's run has no such record
    for i, k in enumerate(envs.ALL_UNSEEN_LAYOUTS):
        label = f"{k} (test)" if k in envs.TEST_LAYOUTS else str(k)
        sampled = (unseen[1][0][i] + unseen[2][0][i]) / 2
        greedy = (unseen[1][1][i] + unseen[2][1][i]) / 2
        assert table_row(details, label) == [label, f"{sampled:.2f} / {greedy:.2f}"]
    run = {"path": tmp_path, "summary": summaries["deeps__seed1"]}
    steps, values = benchmark.run_curve(run, "eval/unseen_return_greedy")
    np.testing.assert_array_equal(steps, [500, 1000])
    np.testing.assert_array_equal(values, [0.2, 0.4])


@pytest.mark.parametrize("workers", [0, -1])
def test_main_rejects_no_workers(workers, capsys, tmp_path):
    args = ["run", "--experiment", "crossing", "--seeds", "1", "--root", str(tmp_path)]
    assert benchmark.main([*args, "--workers", str(workers)]) == 2
    assert f"error: --workers must be >= 1, got {workers}" in capsys.readouterr().err
    assert not (tmp_path / "crossing").exists()  # nothing ran


def test_diagnostics_report_from_summaries_and_saved_curves(tmp_path):
    """`diagnostics` tabulates summary.json's medians, saves each run's curve (medians of
    consecutive logged values, alpha and phi's norm included) beside it, SAC's too though SAC
    has no diagnostics to tabulate, and works from that file once the events are gone."""
    run_dir = tmp_path / "bench" / "sparse-cartpole"
    run = run_tiny(DEEPS, run_dir, f"deeps__noise{NOISE}__seed1", *SMALL_MODEL)
    sac = run_tiny(SAC, run_dir, f"sac__noise{NOISE}__seed1")
    as_if_committed(run.path)
    as_if_committed(sac.path)
    out = benchmark.write_diagnostics_report(
        "sparse-cartpole", str(tmp_path / "bench"), str(tmp_path)
    )
    d = run.summary["diagnostics"]
    row = table_row(out.read_text(), f"deeps__noise{NOISE}__seed1")
    expected = [
        d["grad_norms/deeps_loss"],
        d["grad_norms/transition_loss"],
        d["grad_norms/rl_loss"],
        d["grad_norms/deeps_loss"] / d["grad_norms/transition_loss"],
        d["metric/learned_distance"],
        d["metric/target"],
        d["metric/policy_distance"],
        d["metric/embedding_std"],
        d["metric/predicted_next_distance"] / d["metric/observed_next_distance"],
    ]
    assert row[1:] == [f"{v:.3g}" for v in expected]
    saved = json.loads((run.path / benchmark.CURVE_FILE).read_text())
    logged = read_scalars(run.path)["metric/target"]
    assert len(saved["metric/target"]) == min(100, len(logged))
    chunks = np.array_split(np.array(logged), len(saved["metric/target"]))
    expected_curve = [[c[-1][0], np.median(c[:, 1])] for c in chunks]
    np.testing.assert_allclose(saved["metric/target"], expected_curve, rtol=1e-6)
    for path in (run.path, sac.path):
        saved = json.loads((path / benchmark.CURVE_FILE).read_text())
        for tag in ("losses/alpha", "charts/latent_norm"):
            logged = np.array(read_scalars(path)[tag])
            tag_chunks = np.array_split(logged, len(saved[tag]))
            tag_curve = [[c[-1][0], np.median(c[:, 1])] for c in tag_chunks]
            np.testing.assert_allclose(saved[tag], tag_curve, rtol=1e-6)
    assert f"sac__noise{NOISE}__seed1" not in out.read_text()
    for event_file in run.path.glob("events.out.tfevents.*"):
        event_file.unlink()
    reloaded = benchmark.load_diagnostics_curve({"path": run.path})
    np.testing.assert_allclose(reloaded["metric/target"], expected_curve, rtol=1e-6)
    assert (tmp_path / "sparse-cartpole-metric.png").stat().st_size > 5_000


def test_diagnostics_plot_has_one_cell_per_method_and_noise_four_to_a_row(tmp_path):
    """Five (method, noise) cells from seven runs: the seeds of a cell share its panels, cells
    come in the tables' order, and the plot wraps after four cells (2 rows of cells, each 4.5 x
    6 inches at 110 dpi), so its width does not grow with the number of runs."""
    runs = []
    for method, noise, seed in [
        ("deeps", 1.0, 2),
        ("dbc", 0.0, 1),
        ("deeps", 1.0, 1),
        ("deeps", 0.5, 1),
        ("deeps-model-only", 1.0, 1),
        ("dbc", 0.5, 1),
        ("dbc", 0.5, 3),
    ]:
        path = tmp_path / f"{method}__noise{noise}__seed{seed}"
        path.mkdir()
        curve = {"grad_norms/deeps_loss": [[100, 1.0], [200, 0.5]], "metric/target": [[100, 0.2]]}
        (path / benchmark.CURVE_FILE).write_text(json.dumps(curve))
        runs.append({"method": method, "noise": noise, "seed": seed, "steps": None, "path": path})
    cells = benchmark.diagnostics_cells("sparse-cartpole", runs)
    assert [title for title, _ in cells] == [
        "DBC, σ = 0 (seed 1)",
        "DBC, σ = 0.5 (seeds 1, 3)",
        "DeePS, σ = 0.5 (seed 1)",
        "DeePS, σ = 1 (seeds 1, 2)",
        "DeePS, model only, σ = 1 (seed 1)",
    ]
    assert [r["seed"] for r in cells[3][1]] == [1, 2]
    # the second row of cells has one cell: its two panels drawn, the three places beside it empty
    fig = benchmark.diagnostics_figure("sparse-cartpole", runs)
    shown = [[ax.axison for ax in fig.axes[row * 4 : row * 4 + 4]] for row in range(4)]
    assert shown == [
        [True] * 4,
        [True] * 4,
        [True, False, False, False],
        [True, False, False, False],
    ]
    top = fig.axes[3]  # the 4th cell's gradient norms: one line per seed
    assert top.get_title() == "DeePS, σ = 1 (seeds 1, 2)" and len(top.lines) == 2
    out = tmp_path / "plot.png"
    benchmark.plot_diagnostics("sparse-cartpole", runs, out)
    width, height = int.from_bytes(out.read_bytes()[16:20]), int.from_bytes(out.read_bytes()[20:24])
    assert (width, height) == (round(4 * 4.5 * 110), 2 * 6 * 110)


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


def test_noise_frontier_report_plots_return_against_noise(tmp_path):
    finals = {("sac-alpha1", 1.0): 200.0, ("sac-alpha1", 4.0): 10.0, ("deeps-32d", 1.0): 150.0}
    write_curves(
        tmp_path / "bench",
        {("noise-frontier", m, noise, 1): [[1000, final]] for (m, noise), final in finals.items()},
    )
    out = benchmark.write_report(
        "noise-frontier", root=str(tmp_path / "bench"), out_dir=str(tmp_path)
    )
    text = out.read_text()
    assert "![frontier](noise-frontier-frontier.png)" in text
    assert table_row(text, "SAC, α₀ = 1")[1:4] == ["**200.0 (0.0)**", "**10.0 (0.0)**", "1"]
    assert table_row(text, "DeePS, 32 dims")[1:3] == ["150.0 (0.0)", "–"]
    assert (tmp_path / "noise-frontier-frontier.png").stat().st_size > 5_000


def write_curves(root: Path, curves: dict[tuple, list[list[float]]]) -> None:
    """A versioned run per (experiment, method, noise, seed) whose evaluations are the curve."""
    for (experiment, method, noise, seed), curve in curves.items():
        summary = {
            "metrics": {"final_eval_return": curve[-1][1]},
            "eval_curve": curve,
            "sps": 10.0,
            "code_version": "abc",
            "args": {"total_timesteps": 1000},
        }
        write_run(root, experiment, f"{method}__noise{noise}__seed{seed}", summary)


RUN_TABLE_CASES = {
    # A run that learns and collapses (best 189.4 at 12,000, final 9.7) reads apart from one
    # that reaches 190 (first at 6,000, the earlier of two 200s as its best's step).
    "noise-frontier": (
        {
            ("noise-frontier", "sac-alpha1", 2.0, 1): [
                [2000, 40.2],
                [12000, 189.4],
                [14000, 181.5],
                [50000, 9.7],
            ],
            ("noise-frontier", "deeps", 2.0, 2): [
                [2000, 6.0],
                [4000, 150.0],
                [6000, 200.0],
                [8000, 200.0],
            ],
        },
        [
            "| SAC, α₀ = 1 | 2 | 1 | 9.7 | 189.4 (12,000) | never |",
            "| DeePS | 2 | 2 | 200.0 | 200.0 (6,000) | 6,000 |",
        ],
    ),
    # Its own labels (SAC, DBC, DeePS and their 32-dimension runs), and sigma = 1 read from
    # randomized-cartpole's folder.
    "randomized-frontier": (
        {
            ("randomized-frontier", "sac", 4.0, 1): [[2000, 30.0], [4000, 12.5]],
            ("randomized-frontier", "dbc-32d", 1.0, 1): [[2000, 8.0], [4000, 191.0]],
            ("randomized-cartpole", "deeps", 1.0, 1): [[2000, 200.0], [4000, 199.0]],
        },
        [
            "| SAC | 4 | 1 | 12.5 | 30.0 (2,000) | never |",
            "| DBC, 32 dims | 1 | 1 | 191.0 | 191.0 (4,000) | 4,000 |",
            "| DeePS | 1 | 1 | 199.0 | 200.0 (2,000) | 2,000 |",
        ],
    ),
    # The paper's grids list their runs too (a DBC run that reached 190 and fell, a SAC run
    # that never reached it), ordered by method, then sigma, then seed.
    "randomized-cartpole": (
        {
            ("randomized-cartpole", "dbc", 0.0, 2): [[2000, 195.0], [4000, 5.9]],
            ("randomized-cartpole", "sac", 0.5, 3): [[2000, 120.0], [4000, 189.9]],
        },
        [
            "| SAC | 0.5 | 3 | 189.9 | 189.9 (4,000) | never |",
            "| DBC | 0 | 2 | 5.9 | 195.0 (2,000) | 2,000 |",
        ],
    ),
}


@pytest.mark.parametrize("experiment", list(RUN_TABLE_CASES))
def test_a_cartpole_report_lists_each_runs_best_and_first_190(experiment, tmp_path):
    curves, expected_rows = RUN_TABLE_CASES[experiment]
    write_curves(tmp_path / "bench", curves)
    text = benchmark.write_report(
        experiment, root=str(tmp_path / "bench"), out_dir=str(tmp_path)
    ).read_text()
    rows = text.splitlines()
    assert "| method | sigma | seed | final | best (step) | first ≥ 190 |" in rows
    assert all(row in rows for row in expected_rows), text
    assert rows.index(expected_rows[0]) < rows.index(expected_rows[-1])
    frontier_png = tmp_path / f"{experiment}-frontier.png"
    if experiment in benchmark.FRONTIER_EXPERIMENTS:
        assert frontier_png.stat().st_size > 5_000
    else:
        assert not frontier_png.exists()


@pytest.mark.parametrize("subcommand", ["run", "report", "diagnostics", "speed"])
def test_help_names_each_value_and_default(subcommand, capsys):
    """`--help` shows a metavar and a meaning for every flag, never tyro's `{None}|` type."""
    with pytest.raises(SystemExit):
        benchmark.main([subcommand, "--help"])
    text = capsys.readouterr().out
    assert "--experiment" in text or subcommand == "speed"
    assert "{None}" not in text and "(default: None)" not in text


def test_speed_table_without_a_baseline_has_no_baseline_columns(tmp_path):
    """Without --baseline: one measurement column per family, ratios to the family's base."""
    results = {
        (script, ""): {
            "ms_per_update": 10.0 * (i + 1),
            "flops": 5e8 * (1 + i / 4),
            "matmul_ms": 4.0 * (i + 1) ** 2,
        }
        for i, script in enumerate(benchmark.SPEED_SCRIPTS["cartpole"])
    }
    results |= {
        (script, ""): {"train_sps": 4000.0 / (i + 1), "short_sps": 2000.0 / (i + 1)}
        for i, script in enumerate(benchmark.SPEED_SCRIPTS["crossing"])
    }
    cmd = benchmark.Speed(root=str(tmp_path))
    text = benchmark.format_speed(cmd, results, 100e9, (8000.0, 4000.0, 2500.0))
    assert "baseline" not in text and "speed-up" not in text
    # dbc_sac: 20 ms, 2.00x SAC's 10 ms; 0.625 GFLOP (1.25x SAC's 0.5) at 100 GFLOP/s = 6.25 ms,
    # 0.31 of 20; matmuls alone 16 ms, 0.80 of 20
    assert "| `dbc_sac.py` | 20.00 | 2.00x | 0.62 | 1.25x | 6.25 | 0.31 | 16.00 | 0.80 |" in text
    # rapid: 2000 steps/s = 0.25 of 8000 and 0.80 of the stock env's 2500, 2.00x PPO's time per
    # step; short: 1000 of 4000
    assert "| `rapid_ppo.py` | 2000 | 0.25 | 0.80 | 2.00x | 1000 | 0.25 | 2.00x |" in text
    assert "MiniGrid's own crossing env" in text and "2500 steps/s" in text


def test_the_seeds_column_counts_runs_per_column_in_order():
    """seeds: one number where every noise level has as many runs, else the count of each
    column in the columns' order (a method missing at a level counts 0 there)."""

    def run(method, noise, seed):
        summary = {"metrics": {"final_eval_return": 10.0 * seed}, "sps": 10.0}
        return {"method": method, "noise": noise, "summary": summary}

    runs = [run("sac", 0.0, k) for k in (1, 2, 3)] + [run("sac", 1.0, 1)]
    runs += [run("dbc", n, k) for n in (0.0, 1.0) for k in (1, 2)]
    text = benchmark.format_table("sparse-cartpole", runs)
    assert table_row(text, "SAC")[-2] == "3/1"
    assert table_row(text, "DBC")[-2] == "2"
    runs.append(run("deeps", 1.0, 1))
    text = benchmark.format_table("sparse-cartpole", runs)
    assert table_row(text, "DeePS")[-2] == "0/1"


def test_speed_targets_are_checked_on_the_measurements(tmp_path):
    """The Targets section: each target's measured value, recomputed here, and whether it is met;
    a value exactly at a target's bound meets it."""
    ms = {"sac_continuous_cartpole.py": (15.0, 10.0), "dbc_sac.py": (30.0, 13.0)}
    ms["deeps_sac.py"] = (30.0, 14.0)
    results = {}
    for script, (old, new) in ms.items():
        results[script, "baseline"] = {"ms_per_update": old, "flops": 1e9, "matmul_ms": 1.0}
        results[script, ""] = {"ms_per_update": new, "flops": 1e9, "matmul_ms": 1.0}
    sps = {"ppo_crossing.py": (3000.0, 2000.0), "rapid_ppo.py": (2000.0, 1000.0)}
    sps |= {"dbc_ppo_crossing.py": (2400.0, 1600.0), "deeps_ppo_crossing.py": (1000.0, 1500.0)}
    for script, (train, short) in sps.items():
        for version in ("baseline", ""):
            results[script, version] = {"train_sps": train, "short_sps": short}
    cmd = benchmark.Speed(root=str(tmp_path), baseline="abc123")
    text = benchmark.format_speed(cmd, results, 100e9, (8000.0, 4000.0, 2500.0))
    targets = text.split("## Targets", 1)[1].splitlines()
    rows = {line for line in targets if line.startswith("| ") and not line.startswith("| target")}
    # SAC 15 -> 10 ms: 1.50x, at the bound
    assert (
        "| speed-up per update over the baseline >= 1.5x | `sac_continuous_cartpole.py` | 1.50x | yes |"
        in rows
    )
    # DBC 13 / 10 = 1.30x (met), DeePS 14 / 10 = 1.40x (not met)
    assert "| time per update <= 1.3x SAC's | `dbc_sac.py` | 1.30x | yes |" in rows
    assert "| time per update <= 1.3x SAC's | `deeps_sac.py` | 1.40x | no |" in rows
    # PPO 3000 / 2500 = 1.20 of MiniGrid's own env, 3000 / 8000 = 0.38 of the scripts' env
    assert (
        "| steps/s >= 0.5 of MiniGrid's own env's random-action rate | `ppo_crossing.py` | 1.20 | yes |"
        in rows
    )
    assert (
        "| steps/s >= 0.5 of the scripts' env's random-action rate | `ppo_crossing.py` | 0.38 | no |"
        in rows
    )
    # RAPID 3000 / 2000 = 1.50x, 2000 / 1000 = 2.00x: not met (short episodes);
    # DBC-PPO 1.25x / 1.25x: met; DeePS-PPO 3.00x / 1.33x: not met (random policy)
    assert (
        "| time per step <= 1.5x PPO's, random / short episodes | `rapid_ppo.py` | 1.50x / 2.00x | no |"
        in rows
    )
    assert (
        "| time per step <= 1.5x PPO's, random / short episodes | `dbc_ppo_crossing.py` | 1.25x / 1.25x | yes |"
        in rows
    )
    assert (
        "| time per step <= 1.5x PPO's, random / short episodes | `deeps_ppo_crossing.py` | 3.00x / 1.33x | no |"
        in rows
    )
    assert len(rows) == 1 + 2 + 8 + 3
    # without a baseline there is no speed-up to check
    no_baseline = benchmark.format_speed(
        benchmark.Speed(root=str(tmp_path)), results, 100e9, (8000.0, 4000.0, 2500.0)
    )
    assert (
        "over the baseline" not in no_baseline
        and "| time per update <= 1.3x SAC's |" in no_baseline
    )


def test_report_leaves_out_runs_without_a_code_version(tmp_path):
    """Tables rest only on runs whose code is known; the others are named, not tabulated."""
    root = tmp_path / "bench" / "crossing"
    unversioned = crossing_summary(0.9, 0.75)
    del unversioned["code_version"]
    dirty = {**crossing_summary(0.7, 0.5), "code_version": "abc123-dirty"}
    runs = (("ppo__seed1", crossing_summary(0.8, 0.25)), ("ppo__seed2", unversioned))
    for name, summary in (*runs, ("ppo__seed3", dirty)):
        (root / name).mkdir(parents=True)
        (root / name / "summary.json").write_text(json.dumps(summary))
    text = benchmark.write_report(
        "crossing", str(tmp_path / "bench"), str(tmp_path / "out")
    ).read_text()
    assert "| PPO | **0.800 (0.000)** | **0.250 (0.000)** |" in text  # seed 1 alone
    assert (
        "Left out: 2 runs whose summary.json records no clean code version (ppo__seed2, ppo__seed3)."
        in text
    )
    (root / "ppo__seed1" / "summary.json").write_text(json.dumps(unversioned))
    text = benchmark.write_report(
        "crossing", str(tmp_path / "bench"), str(tmp_path / "out")
    ).read_text()
    assert "No run with a recorded code version" in text and "ppo__seed1, ppo__seed2" in text
    assert "ppo__seed3" in text
    assert not (tmp_path / "out" / "crossing.png").exists()
