"""Tests of bench/cli.py: the dry run, the exit statuses of `run`, the errors of bad options and
the subcommands' help."""

from __future__ import annotations

import shlex
import subprocess
import sys

import pytest
from _bench_helpers import GRIDS, expected_options, options, script_of
from conftest import REPO_ROOT, squash

from bench import cli, local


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
    monkeypatch.setattr(local, "run_grid", must_not_run)
    monkeypatch.setattr(local, "run_job", must_not_run)
    assert cli.main(argv) == 0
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


def test_the_dry_run_counts_the_runs_still_to_do(tmp_path, monkeypatch, capsys):
    """Finished runs are listed too (the grid's commands), and counted apart on stderr."""
    monkeypatch.chdir(tmp_path)
    argv = "run --experiment crossing --seeds 3 --methods ppo rapid --root r --dry-run".split()
    for name in ("ppo__seed1", "rapid__seed3"):
        (tmp_path / "r" / "crossing" / name).mkdir(parents=True)
        (tmp_path / "r" / "crossing" / name / "summary.json").write_text('{"metrics": {}}')
    interrupted = tmp_path / "r" / "crossing" / "ppo__seed2"
    interrupted.mkdir()
    (interrupted / "summary.json").write_text('{"metrics": {}, "interrupted": true}')
    assert cli.main(argv) == 0
    captured = capsys.readouterr()
    assert len(captured.out.splitlines()) == 6
    assert captured.err.splitlines()[-1] == (
        "# 4 of 6 runs to do; 2 finished under r (run skips them)"
    )


def test_main_rejects_an_unknown_method(capsys):
    argv = ["run", "--experiment", "crossing", "--methods", "sac", "--dry-run"]
    assert cli.main(argv) == 2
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

    monkeypatch.setattr(local, "run_job", fake_run_job)
    argv = ["run", "--experiment", "crossing", "--seeds", "1", "--methods", "ppo", "--root"]
    assert cli.main([*argv, str(tmp_path), "--workers", "1"]) == expected
    assert [j.run_path for j in started] == [tmp_path / "crossing" / "ppo__seed1"]


@pytest.mark.parametrize("workers", [0, -1])
def test_main_rejects_no_workers(workers, capsys, tmp_path):
    args = ["run", "--experiment", "crossing", "--seeds", "1", "--root", str(tmp_path)]
    assert cli.main([*args, "--workers", str(workers)]) == 2
    assert f"error: --workers must be >= 1, got {workers}" in capsys.readouterr().err
    assert not (tmp_path / "crossing").exists()  # nothing ran


@pytest.mark.parametrize("experiment", [e for e in GRIDS if e != "mujoco-distractors"])
def test_report_without_runs_exits_with_an_error(experiment, tmp_path):
    (tmp_path / "bench" / experiment / "logs").mkdir(parents=True)
    with pytest.raises(SystemExit) as exit_info:
        cli.main(
            ["report", "--experiment", experiment, "--root", str(tmp_path / "bench")]
            + ["--out-dir", str(tmp_path / "results")]
        )
    assert "no finished runs" in str(exit_info.value.code)
    assert not (tmp_path / "results").exists()


@pytest.mark.parametrize("subcommand", ["run", "report", "diagnostics", "speed"])
def test_help_names_each_value_and_default(subcommand, capsys):
    """`--help` shows a metavar and a meaning for every flag, never tyro's `{None}|` type."""
    with pytest.raises(SystemExit):
        cli.main([subcommand, "--help"])
    text = capsys.readouterr().out
    assert "--experiment" in text or subcommand == "speed"
    assert "{None}" not in text and "(default: None)" not in text


def help_of(subcommand: str, capsys) -> str:
    """`SUBCOMMAND --help` with the box drawing removed and white space folded."""
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:
        cli.main([subcommand, "--help"])
    assert exit_info.value.code == 0
    return squash(capsys.readouterr().out.replace("│", " "))


def test_run_help_lists_the_methods_of_each_experiment(capsys):
    text = help_of("run", capsys)
    listed = text[text.index("--methods") : text.index("--first-seed")]
    for experiment, methods in GRIDS.items():
        assert f"{experiment}: {' '.join(methods)}" in listed, experiment


@pytest.mark.parametrize("subcommand", ["run", "report", "diagnostics"])
def test_experiment_help_says_which_experiments_are_the_papers(subcommand, capsys):
    text = help_of(subcommand, capsys)
    assert "the paper's (sparse-cartpole, randomized-cartpole, crossing)" in text
    assert (
        "the project's extensions (noise-frontier, randomized-frontier, mujoco-distractors)" in text
    )


def test_the_seeds_default_is_the_one_the_readme_states(capsys):
    """The README names the default of --seeds and the number its commands use."""
    readme = squash((REPO_ROOT / "README.md").read_text())
    assert "`--seeds` (default 2; the commands here use 5)" in readme
    assert "--seeds INT seeds per (method, setting)" in help_of("run", capsys)
    assert "(the README uses 5) (default: 2)" in help_of("run", capsys)


def test_benchmark_py_and_deeps_bench_run_the_cli(tmp_path):
    """`python benchmark.py` from any folder, and the console script pyproject.toml declares."""
    command = [sys.executable, str(REPO_ROOT / "benchmark.py"), "run", "--experiment", "crossing"]
    command += ["--seeds", "1", "--methods", "ppo", "--root", "r", "--dry-run"]
    out = subprocess.run(command, cwd=tmp_path, capture_output=True, text=True, check=True).stdout
    (line,) = out.splitlines()
    assert line.endswith("ppo_crossing.py --seed 1 --run-dir r/crossing --run-name ppo__seed1")
    pyproject = (REPO_ROOT / "pyproject.toml").read_text()
    assert '[project.scripts]\ndeeps-bench = "bench.cli:main"\n' in pyproject


def test_the_mujoco_report_is_its_own(tmp_path, monkeypatch):
    """Its returns are not the cart-pole's 0 .. 200: `report` hands it to bench.mujoco."""
    calls = []
    monkeypatch.setattr(cli, "write_mujoco_report", lambda *a: calls.append(a))
    monkeypatch.setattr(cli, "write_report", lambda *a: pytest.fail("the cart-pole report"))
    argv = ["report", "--experiment", "mujoco-distractors", "--root", str(tmp_path)]
    assert cli.main(argv) == 0
    assert calls == [(str(tmp_path), "results")]
