"""bench.check: which commits' short runs compute what the final code's do, on summaries made
up here and on a throwaway git repository whose script changes its computation at one commit."""

from __future__ import annotations

import subprocess

import pytest

from bench import check
from bench.check import NOT_COMPARED, Pair, check_pairs, differences, format_check, table_pairs

SUMMARY = {
    "code_version": "aaaaaaaaaaaa",
    "args": {"seed": 1},
    "wall_time": 3.0,
    "metrics": {"final_eval_return": 6.5, "best_eval_return": 7.0},
    "eval_curve": [[500, 6.0], [1000, 6.5]],
    "diagnostics": {"metric/target": [[1000, 0.25]]},
}


def with_value(path: list, value) -> dict:
    """SUMMARY with one value replaced (a deep copy)."""
    import copy

    summary = copy.deepcopy(SUMMARY)
    where = summary
    for key in path[:-1]:
        where = where[key]
    where[path[-1]] = value
    return summary


def test_identical_summaries_have_no_differences_whatever_they_record_about_the_run():
    other = {**SUMMARY, "code_version": "bbbbbbbbbbbb", "wall_time": 9.0, "args": {"seed": 2}}
    assert {"code_version", "wall_time", "args"} <= NOT_COMPARED
    assert differences(SUMMARY, other) == []
    nan = with_value(["metrics", "best_eval_return"], float("nan"))
    assert differences(nan, nan) == []  # a NaN in both is the same computation
    # an older script recorded fewer diagnostics: only the keys both have are compared
    fewer = with_value(["diagnostics"], {})
    assert differences(SUMMARY, fewer) == []


@pytest.mark.parametrize(
    "path, value, expected",
    [
        (["metrics", "final_eval_return"], 6.500000000000001, ["/metrics/final_eval_return"]),
        (["eval_curve", 0, 1], 6.0000001, ["/eval_curve[0][1]"]),
        (["eval_curve"], [[500, 6.0]], ["/eval_curve (length 2 vs 1)"]),
        (["diagnostics", "metric/target", 0, 1], 0.5, ["/diagnostics/metric/target[0][1]"]),
    ],
)
def test_any_computed_value_that_differs_in_the_last_bit_is_named(path, value, expected):
    assert differences(SUMMARY, with_value(path, value)) == expected


def test_a_table_pair_per_commit_and_method_at_its_lowest_setting():
    runs = [
        {"method": "sac", "noise": 1.0, "summary": {"code_version": "aaa"}},
        {"method": "sac", "noise": 0.5, "summary": {"code_version": "aaa"}},
        {"method": "sac", "noise": 0.0, "summary": {"code_version": "bbb"}},
        {"method": "deeps", "noise": 1.0, "summary": {"code_version": "aaa"}},
    ]
    assert table_pairs("sparse-cartpole", runs) == [
        Pair("sparse-cartpole", "aaa", "deeps", 1.0, 1),
        Pair("sparse-cartpole", "aaa", "sac", 0.5, 2),
        Pair("sparse-cartpole", "bbb", "sac", 0.0, 1),
    ]


# A stand-in for sac_continuous_cartpole.py: its "computation" is RESULT, read from the file.
FAKE_SCRIPT = """\
import json, pathlib, sys
RESULT = {result}
argv = sys.argv[1:]
folder = pathlib.Path(argv[argv.index("--run-dir") + 1]) / argv[argv.index("--run-name") + 1]
folder.mkdir(parents=True)
noise = float(argv[argv.index("--noise") + 1])
summary = {{"code_version": "x", "noise": noise, "metrics": {{"final_eval_return": RESULT}}}}
(folder / "summary.json").write_text(json.dumps(summary))
"""


def git(repo, *args) -> str:
    return subprocess.run(
        ["git", "-C", str(repo), *args], check=True, capture_output=True, text=True
    ).stdout.strip()


def commit(repo, result, message, envs="") -> str:
    (repo / "sac_continuous_cartpole.py").write_text(FAKE_SCRIPT.format(result=result))
    (repo / "envs.py").write_text(envs)
    (repo / "README.md").write_text(message)  # a commit that changes no computation too
    git(repo, "add", "-A")
    git(repo, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", message)
    return git(repo, "rev-parse", "HEAD")[:12]


def test_a_commit_that_computes_differently_is_told_from_one_that_does_not(tmp_path):
    repo = tmp_path / "repo"
    repo.mkdir()
    git(repo, "init", "-q")
    old = commit(repo, "0.1 + 0.2", "the old computation: 0.30000000000000004, one bit off")
    same = commit(repo, "3 / 10", "the final computation, written otherwise")
    other_envs = commit(repo, "0.3", "the final script, other environments", envs="X = 1\n")
    same_files = commit(repo, "0.3", "the final script and envs.py; another README")
    head = commit(repo, "0.3", "the final code")
    pairs = [
        Pair("sparse-cartpole", old, "sac", 1.0, 3),
        Pair("sparse-cartpole", same, "sac", 1.0, 2),
        Pair("sparse-cartpole", other_envs, "sac", 1.0, 2),
        Pair("sparse-cartpole", same_files, "sac", 1.0, 2),
        Pair("sparse-cartpole", head, "sac", 1.0, 1),
        Pair("sparse-cartpole", "0123456789ab", "sac", 1.0, 1),
    ]
    outcomes = check_pairs(pairs, tmp_path / "work", repo=repo)
    assert [o["result"] for o in outcomes] == [
        "differs",
        "identical",
        "identical",  # envs.py differs, so it is rerun (its computation here is the same)
        check.SAME_SOURCE,
        "the final code itself",
        "not a commit of this repository: 0123456789ab",
    ]
    assert [check.agrees(o) for o in outcomes] == [False, True, True, True, True, False]
    ran = {p.name for p in (tmp_path / "work" / "runs").iterdir()}
    assert ran == {"final", old, same, other_envs}  # the same-source commit was not rerun
    assert outcomes[0]["differences"] == ["/metrics/final_eval_return"]
    assert {o["final"] for o in outcomes} == {head}
    page = format_check(outcomes, "python benchmark.py check")
    assert f"| sparse-cartpole | `{old}` | sac | 1 | 3 | differs (1 values, first " in page
    assert f"| sparse-cartpole | `{same}` | sac | 1 | 2 | identical |" in page


def test_the_short_runs_reach_every_scripts_update(tmp_path):
    """Every script the experiments name has short-run flags its own Args accept, and they end
    the run past the SAC family's learning start and DeePS's switch to its loss."""
    import importlib

    import tyro

    from bench.experiments import METHODS

    scripts = {script for table in METHODS.values() for _, script, _ in table.values()}
    assert scripts == set(check.SHORT_RUNS)
    for script, flags in check.SHORT_RUNS.items():
        args = tyro.cli(importlib.import_module(script[:-3]).Args, args=flags.split())
        if hasattr(args, "learning_starts"):
            assert args.learning_starts < args.total_timesteps
        if hasattr(args, "aggregation_start"):
            assert args.aggregation_start < args.total_timesteps
        if hasattr(args, "num_steps"):
            assert args.total_timesteps >= 4 * args.num_steps  # several PPO updates


@pytest.mark.parametrize(
    "results, code",
    [
        (["identical", "the final code itself", check.SAME_SOURCE], 0),
        (["identical", "differs"], 1),
        (["not a commit of this repository: 0123456789ab"], 1),
    ],
)
def test_the_check_command_fails_when_a_commit_computes_differently(results, code, monkeypatch):
    from bench import cli

    calls = []

    def fake_check(experiments, root, out, work_dir, commits):
        calls.append((experiments, root, str(out), commits))
        return [{"result": r} for r in results]

    monkeypatch.setattr(cli, "commit_check", fake_check)
    assert cli.main(["check", "--experiments", "crossing", "--root", "r"]) == code
    assert calls == [(["crossing"], "r", "results/commit-check.md", [])]
    argv = ["check", "--commits", "0c7d3fe", "--out", "results/commit-check-0c7d3fe.md"]
    assert cli.main(argv) == code
    assert calls[-1][2:] == ("results/commit-check-0c7d3fe.md", ["0c7d3fe"])
    assert "mujoco-distractors" in calls[-1][0]  # every experiment with a results page


def test_the_check_refuses_a_commit_prefix_too_short_to_name_one_commit(capsys):
    from bench import cli

    assert cli.main(["check", "--commits", "0c7d"]) == 2
    assert "--commits needs 7 hex digits or more, got ['0c7d']" in capsys.readouterr().err


def test_only_the_pairs_made_at_the_given_commits_are_checked():
    pairs = [
        Pair("sparse-cartpole", "0c7d3fe27f59", "deeps-none", 1.0, 1),
        Pair("sparse-cartpole", "af0d3bcde52a", "deeps-none", 1.0, 4),
        Pair("mujoco-distractors", "0c7d3fe27f59", "sac-halfcheetah", 1.0, 1),
    ]
    assert check.made_at(pairs, []) == pairs
    assert check.made_at(pairs, ["0c7d3fe"]) == [pairs[0], pairs[2]]
    assert check.made_at(pairs, ["af0d3bcde52a1234", "1234567"]) == [pairs[1]]
