"""Tests of bench/report.py: the report of a tiny sweep of real runs, and of made-up summaries (run
lengths, diverged runs, the crossing's columns, a frontier, runs without a code version)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from _bench_helpers import (
    UNFINISHED_SUMMARIES,
    as_if_committed,
    crossing_summary,
    hand_probability_of_improvement,
    table_row,
    write_curves,
    write_run,
    write_summary,
)
from conftest import NOISE, SAC, TOTAL_STEPS, assert_plot_image, run_tiny

import envs
from bench import cli, report, runs, stats
from bench.claims import CLAIMS
from bench.scores import SCORES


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
    out_md = report.write_report(
        "randomized-cartpole", root=str(tmp / "bench"), out_dir=str(tmp / "results")
    )
    return {"md": out_md, "sac": sac, "dbc": dbc, "out_dir": tmp / "results"}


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


def test_report_iqm(sweep):
    """The IQM row of SAC: normalized returns (over 200), two runs so nothing is trimmed (marked
    as the mean), the interval within the runs' range; a single noise level, so no column over
    the noise levels."""
    text = sweep["md"].read_text()
    iqm_section = text[text.index("IQM:") : text.index("Mean:")]
    assert table_row(iqm_section, "method") == ["method", f"sigma = {NOISE}", "runs"]
    label, cell, runs = table_row(iqm_section, "SAC")
    scores = np.array([s["metrics"]["final_eval_return"] for s in sweep["sac"]]) / 200
    assert (label, runs) == ("SAC", "2")
    assert cell.endswith(" (mean)")
    shown_point, interval = cell.removesuffix(" (mean)").split(" [")
    low, high = (float(x) for x in interval.rstrip("]").split(", "))
    assert shown_point == f"{scores.mean():.3f}"
    point = float(shown_point)
    assert scores.min() - 1e-3 <= low <= point <= high <= scores.max() + 1e-3


def test_report_plot(sweep):
    assert_plot_image(sweep["out_dir"] / "randomized-cartpole.png")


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
        out = report.write_report(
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
    out = report.write_report("sparse-cartpole", str(tmp_path / "bench"), str(tmp_path / "out"))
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
    out = report.write_report("sparse-cartpole", str(tmp_path / "bench"), str(tmp_path / "out"))
    assert "Diverged: no run ended on a NaN or infinite loss." in out.read_text()
    assert table_row(out.read_text(), "DBC")[3] == "54"  # (10 + 99) / 2, rounded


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
    out = report.write_report("crossing", root=str(tmp_path / "bench"), out_dir=str(tmp_path))
    text = out.read_text()
    assert "| method | Train | Test | Unseen 32 | Unseen 32 greedy | seeds | steps/s |" in text
    sampled_means = [0.5 * unseen[s][0].mean() for s in (1, 2)]
    assert (
        table_row(text, "DeePS")[3]
        == f"**{np.mean(sampled_means):.3f} ({np.std(sampled_means):.3f})**"
    )
    assert table_row(text, "PPO")[3:5] == ["–", "–"]
    # DeePS's test 0.3 and 0.1 against PPO's 0.2: one pair won, one lost; PPO has no unseen score
    improvement = text[text.index("| X | DeePS arm |") : text.index("Performance profile")]
    assert table_row(improvement, "PPO")[:6] == [
        "PPO",
        "DeePS",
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
    steps, values = runs.run_curve(run, "eval/unseen_return_greedy")
    np.testing.assert_array_equal(steps, [500, 1000])
    np.testing.assert_array_equal(values, [0.2, 0.4])


def test_noise_frontier_report_plots_return_against_noise(tmp_path):
    finals = {("sac-alpha1", 1.0): 200.0, ("sac-alpha1", 4.0): 10.0, ("deeps-32d", 1.0): 150.0}
    write_curves(
        tmp_path / "bench",
        {("noise-frontier", m, noise, 1): [[1000, final]] for (m, noise), final in finals.items()},
    )
    out = report.write_report("noise-frontier", root=str(tmp_path / "bench"), out_dir=str(tmp_path))
    text = out.read_text()
    assert "![frontier](noise-frontier-frontier.png)" in text
    assert table_row(text, "SAC, α₀ = 1")[1:4] == ["**200.0 (0.0)**", "**10.0 (0.0)**", "1"]
    assert table_row(text, "DeePS, 32 dims")[1:3] == ["150.0 (0.0)", "–"]
    assert (tmp_path / "noise-frontier-frontier.png").stat().st_size > 5_000


def test_one_standard_value_at_a_time_has_a_figure_of_its_own(tmp_path, monkeypatch):
    """The main curves leave the sac-alpha1-<value> runs out; their figure shows them beside
    sac-alpha1 and sac-standard at their noise level only; without them there is no such figure
    (and an earlier one is removed)."""
    finals = {
        ("sac-alpha1", 1.0): 200.0,
        ("sac-alpha1", 2.0): 9.0,
        ("sac-standard", 2.0): 200.0,
        ("sac-standard", 4.0): 190.0,
        ("deeps-alpha1", 2.0): 200.0,
        ("sac-alpha1-batch256", 2.0): 110.0,
    }
    root = tmp_path / "bench"
    write_curves(
        root, {("noise-frontier", m, n, 1): [[1000, final]] for (m, n), final in finals.items()}
    )
    drawn = {}
    original = report.plot_curves

    def recording(experiment, runs, out_png):
        drawn[Path(out_png).name] = sorted({(r["method"], r["noise"]) for r in runs})
        return original(experiment, runs, out_png)

    monkeypatch.setattr(report, "plot_curves", recording)
    text = report.write_report("noise-frontier", root=str(root), out_dir=str(tmp_path)).read_text()
    assert ("sac-alpha1-batch256", 2.0) not in drawn["noise-frontier.png"]
    assert len(drawn["noise-frontier.png"]) == 5
    assert drawn["noise-frontier-one-value.png"] == [
        ("sac-alpha1", 2.0),
        ("sac-alpha1-batch256", 2.0),
        ("sac-standard", 2.0),
    ]
    assert "![one value at a time](noise-frontier-one-value.png)" in text
    assert (tmp_path / "noise-frontier-one-value.png").stat().st_size > 5_000
    assert table_row(text, "SAC, α₀ = 1, batch 256")[2] == "110.0 (0.0)"  # still in the tables
    frontier_caption = text[text.index("![frontier]") :].split("\n\n")[1]
    assert "batch 256" not in frontier_caption
    shutil.rmtree(root / "noise-frontier" / "sac-alpha1-batch256__noise2.0__seed1")
    text = report.write_report("noise-frontier", root=str(root), out_dir=str(tmp_path)).read_text()
    assert "one value at a time" not in text
    assert not (tmp_path / "noise-frontier-one-value.png").exists()


def test_report_leaves_out_runs_without_a_code_version(tmp_path):
    """Tables rest only on runs whose code is known; the others are named, not tabulated."""
    root = tmp_path / "bench" / "crossing"
    unversioned = crossing_summary(0.9, 0.75)
    del unversioned["code_version"]
    dirty = {**crossing_summary(0.7, 0.5), "code_version": "abc123-dirty"}
    hashed = {**crossing_summary(0.6, 0.5), "code_version": "sha256:0123456789ab"}
    runs = (("ppo__seed1", crossing_summary(0.8, 0.25)), ("ppo__seed2", unversioned))
    for name, summary in (*runs, ("ppo__seed3", dirty), ("ppo__seed4", hashed)):
        (root / name).mkdir(parents=True)
        (root / name / "summary.json").write_text(json.dumps(summary))
    text = report.write_report(
        "crossing", str(tmp_path / "bench"), str(tmp_path / "out")
    ).read_text()
    assert "| PPO | **0.800 (0.000)** | **0.250 (0.000)** |" in text  # seed 1 alone
    assert (
        "Left out: 3 runs whose summary.json records no clean code version "
        "(ppo__seed2, ppo__seed3, ppo__seed4)." in text
    )
    (root / "ppo__seed1" / "summary.json").write_text(json.dumps(unversioned))
    text = report.write_report(
        "crossing", str(tmp_path / "bench"), str(tmp_path / "out")
    ).read_text()
    assert "No run with a recorded code version" in text and "ppo__seed1, ppo__seed2" in text
    assert "ppo__seed3" in text
    assert not (tmp_path / "out" / "crossing.png").exists()


@pytest.fixture(scope="module")
def cartpole_report(tmp_path_factory):
    """A sparse-cartpole report of three methods, three seeds each at sigma 0 and 1 (fewer
    bootstrap resamples, for speed: these tests read what the report says, not its intervals)."""
    tmp = tmp_path_factory.mktemp("report")
    returns = {"sac": (200.0, 20.0), "dbc": (60.0, 40.0), "deeps": (190.0, 150.0)}
    for method, (at_zero, at_one) in returns.items():
        for seed in range(1, 4):
            for noise, value in ((0.0, at_zero), (1.0, at_one)):
                name = f"{method}__noise{noise}__seed{seed}"
                write_summary(
                    tmp / "bench", "sparse-cartpole", name, {"final_eval_return": value - seed}
                )
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(stats, "BOOTSTRAP_REPS", 200)
        out = report.write_report("sparse-cartpole", str(tmp / "bench"), str(tmp / "results"))
    return out, returns


def test_report_has_the_statistics_and_a_verdict_per_claim(cartpole_report):
    out, returns = cartpole_report
    text = out.read_text()
    assert "cart-pole returns divided by their maximum, 200" in text
    verdicts = text[text.index("## The paper's claims") :]
    rows = [line for line in verdicts.splitlines() if line.startswith("| ") and "---" not in line]
    assert len(rows) == 1 + len(CLAIMS["sparse-cartpole"]) * len(SCORES)  # a row per score
    improvement = text[text.index("Probability of improvement") :]
    sac_row = [line for line in improvement.splitlines() if line.startswith("| SAC |")][0]
    cells = [c.strip() for c in sac_row.strip("|").split("|")]
    x_tasks = [np.array([v - s for s in range(1, 4)]) for v in returns["deeps"]]
    y_tasks = [np.array([v - s for s in range(1, 4)]) for v in returns["sac"]]
    assert cells[1] == "DeePS"
    assert cells[5] == f"{hand_probability_of_improvement(x_tasks, y_tasks):.2f}"


def test_report_writes_a_performance_profile_image(cartpole_report):
    out, _ = cartpole_report
    png = out.parent / "sparse-cartpole_profile.png"
    assert f"![performance profile]({png.name})" in out.read_text()
    assert_plot_image(png)


@pytest.mark.parametrize("subcommand", ["report", "diagnostics"])
def test_a_summary_that_does_not_count_is_left_out_and_named(subcommand, tmp_path, capsys):
    """Beside two finished crossing runs, a truncated, an empty, a non-object and an interrupted
    summary.json (each with a higher test return, were it read): the tables rest on the two,
    and each left-out file is named in one line on stderr."""
    root = tmp_path / "bench"
    for seed, test in ((1, 0.25), (2, 0.75)):
        summary = crossing_summary(0.5, test)
        summary["diagnostics"] = {"metric/target": 0.5 * seed}
        write_run(root, "crossing", f"deeps__seed{seed}", summary)
    for seed, case in enumerate(UNFINISHED_SUMMARIES, 3):
        path = write_run(root, "crossing", f"deeps__seed{seed}")
        (path / "summary.json").write_text(UNFINISHED_SUMMARIES[case][0])
    argv = [subcommand, "--experiment", "crossing", "--root", str(root), "--out-dir", str(tmp_path)]
    assert cli.main(argv) == 0
    captured = capsys.readouterr()
    if subcommand == "report":
        text = (tmp_path / "crossing.md").read_text()
        assert table_row(text, "DeePS")[1:3] == ["**0.500 (0.000)**", "**0.500 (0.250)**"]
        assert table_row(text, "DeePS")[-2] == "2/2/0/0"  # runs per column: no unseen scores
        assert "2 finished runs" in text
    else:
        text = (tmp_path / "crossing-metric.md").read_text()
        assert "deeps__seed2" in text and "deeps__seed3" not in text
    lines = captured.err.splitlines()
    assert len(lines) == len(UNFINISHED_SUMMARIES)
    for seed, (case, line) in enumerate(zip(UNFINISHED_SUMMARIES, lines), 3):
        path = root / "crossing" / f"deeps__seed{seed}" / "summary.json"
        assert line.startswith(f"left out of the report: {path}: ")
        assert UNFINISHED_SUMMARIES[case][1] in line
