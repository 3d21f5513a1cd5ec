"""Tests of bench/tables.py: the code versions line, the seeds column, each cart-pole run's row, and
the probability of improvement's pairing of a 32-dimension method with DeePS on 32 dimensions."""

from __future__ import annotations

import pytest
from _bench_helpers import cell, table_row, write_curves

from bench import experiments, report, tables


def test_code_versions_are_counted_most_common_first():
    runs = [{"summary": {"code_version": v}} for v in ("b", "a", "b", None)] + [{"summary": {}}]
    assert tables.format_code_versions(runs) == (
        "Code versions (git commit of each run): `b` (2 runs), not recorded (2 runs), `a` (1 run)."
    )


def test_the_seeds_column_counts_runs_per_column_in_order():
    """seeds: one number where every noise level has as many runs, else the count of each
    column in the columns' order (a method missing at a level counts 0 there)."""

    def run(method, noise, seed):
        summary = {"metrics": {"final_eval_return": 10.0 * seed}, "sps": 10.0}
        return {"method": method, "noise": noise, "summary": summary}

    runs = [run("sac", 0.0, k) for k in (1, 2, 3)] + [run("sac", 1.0, 1)]
    runs += [run("dbc", n, k) for n in (0.0, 1.0) for k in (1, 2)]
    text = tables.format_table("sparse-cartpole", runs)
    assert table_row(text, "SAC")[-2] == "3/1"
    assert table_row(text, "DBC")[-2] == "2"
    runs.append(run("deeps", 1.0, 1))
    text = tables.format_table("sparse-cartpole", runs)
    assert table_row(text, "DeePS")[-2] == "0/1"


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
    text = report.write_report(
        experiment, root=str(tmp_path / "bench"), out_dir=str(tmp_path)
    ).read_text()
    rows = text.splitlines()
    assert "| method | sigma | seed | final | best (step) | first ≥ 190 |" in rows
    assert all(row in rows for row in expected_rows), text
    assert rows.index(expected_rows[0]) < rows.index(expected_rows[-1])
    frontier_png = tmp_path / f"{experiment}-frontier.png"
    if experiment in experiments.FRONTIER_EXPERIMENTS:
        assert frontier_png.stat().st_size > 5_000
    else:
        assert not frontier_png.exists()


def test_a_32_dimension_method_is_compared_with_deeps_on_32_dimensions():
    # DeePS with 8 dimensions loses to every run, with 32 it wins: only the latter is SAC-32d's task.
    runs = (
        cell("deeps", 1.0, [0.0, 0.0, 0.0])
        + cell("deeps-32d", 1.0, [200.0, 200.0])
        + cell("sac-32d", 1.0, [100.0, 100.0, 100.0])
        + cell("sac", 1.0, [100.0, 100.0])
    )
    rows = {
        line.split(" | ")[0].removeprefix("| "): line
        for line in tables.format_improvement("randomized-frontier", runs).splitlines()[2:]
    }
    assert (
        "| DeePS, 32 dims | Return | sigma 1.0 | 2 / 3 | 1.00 | [1.00, 1.00] |"
        in rows["SAC, 32 dims"]
    )
    assert "| DeePS | Return | sigma 1.0 | 3 / 2 | 0.00 | [0.00, 0.00] |" in rows["SAC"]
    assert "DeePS, 32 dims" not in rows  # DeePS is not compared with itself


def improvement_rows(experiment: str, runs: list[dict]) -> dict[str, list[str]]:
    lines = tables.format_improvement(experiment, runs).splitlines()[2:]
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in lines]
    return {cells[0]: cells for cells in rows}


def test_the_probability_of_improvement_compares_like_with_like():
    """alpha_0 = 1 against alpha_0 = 1 and 32 dimensions against 32: on the noise frontier SAC
    at alpha_0 = 1 meets DeePS at alpha_0 = 1 (which loses every pair), not DeePS at 0.01
    (which wins every pair); no DeePS arm is compared with another."""
    runs = (
        cell("deeps", 2.0, [200.0, 190.0])
        + cell("deeps-alpha1", 2.0, [10.0, 20.0])
        + cell("sac-alpha1", 2.0, [100.0, 150.0, 120.0])
        + cell("deeps-alpha1-32d", 1.0, [200.0, 200.0])
        + cell("sac-alpha1-32d", 1.0, [6.0, 7.0])
        + cell("deeps-32d", 1.0, [0.0])
    )
    rows = improvement_rows("noise-frontier", runs)
    assert sorted(rows) == ["SAC, α₀ = 1", "SAC, α₀ = 1, 32 dims"]
    assert rows["SAC, α₀ = 1"][1:7] == [
        "DeePS, α₀ = 1", "Return", "sigma 2.0", "2 / 3", "0.00", "[0.00, 0.00]",
    ]  # fmt: skip
    assert rows["SAC, α₀ = 1, 32 dims"][1] == "DeePS, α₀ = 1, 32 dims"
    assert tables.deeps_counterpart("sparse-cartpole", "dbc-alpha1") == "deeps-alpha1"
    assert tables.deeps_counterpart("sparse-cartpole", "deeps-model-only") == "deeps"
    assert tables.deeps_counterpart("noise-frontier", "deeps-alpha1") is None  # itself


def test_a_point_interval_says_why():
    """Tied at sigma = 0, DeePS above every run at 1.0: 0.75 on every resample; where the runs
    overlap the interval has a width and no note."""
    runs = cell("deeps", 0.0, [200.0] * 3) + cell("sac", 0.0, [200.0] * 2)
    runs += cell("deeps", 1.0, [150.0, 200.0]) + cell("sac", 1.0, [10.0, 20.0, 30.0])
    runs += cell("dbc", 1.0, [100.0, 160.0, 199.0]) + cell("dbc", 0.0, [120.0, 210.0])
    rows = improvement_rows("sparse-cartpole", runs)
    assert rows["SAC"][5:] == [
        "0.75",
        "[0.75, 0.75]",
        "point interval: every pair tied at sigma 0.0; every DeePS run above every X run at "
        "sigma 1.0, so no resample can vary it",
    ]
    low, high = rows["DBC"][6].strip("[]").split(", ")
    assert low != high and rows["DBC"][7] == ""


def test_the_over_sigma_column_covers_only_the_levels_every_row_has():
    """SAC at 0, 0.5 and 1; DBC at 0.5 and 1: the column pools 0.5 and 1 for both, SAC's sigma
    = 0 runs (at 200) left out; with 3 runs a cell's IQM is marked as the mean."""
    runs = cell("sac", 0.0, [200.0] * 4) + cell("sac", 0.5, [20.0] * 4)
    runs += cell("sac", 1.0, [60.0] * 4)
    runs += cell("dbc", 0.5, [100.0, 100.0, 100.0]) + cell("dbc", 1.0, [0.0, 0.0, 0.0])
    assert tables.pooled_settings("sparse-cartpole", runs) == [0.5, 1.0]
    text = tables.format_statistics("sparse-cartpole", runs)
    iqm, mean = text[: text.index("Mean:")], text[text.index("Mean:") :]
    assert table_row(iqm, "method")[-2] == "over common sigma"
    assert table_row(iqm, "SAC")[-2] == "0.200 [0.200, 0.200]"  # (20 + 60) / 2 / 200
    assert table_row(mean, "SAC")[-2] == "0.200 [0.200, 0.200]"
    assert table_row(iqm, "DBC")[2] == "0.500 [0.500, 0.500] (mean)"
    assert table_row(mean, "DBC")[2] == "0.500 [0.500, 0.500]"
    assert table_row(iqm, "SAC")[1] == "1.000 [1.000, 1.000]"  # 4 runs: an IQM
    runs += cell("deeps", 1.0, [200.0] * 4)  # only sigma = 1 in common: no such column
    assert tables.pooled_settings("sparse-cartpole", runs) == [1.0]
    text = tables.format_statistics("sparse-cartpole", runs)
    assert table_row(text, "method") == [
        "method",
        "sigma = 0.0",
        "sigma = 0.5",
        "sigma = 1.0",
        "runs",
    ]
