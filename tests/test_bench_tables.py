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
    assert rows["SAC, 32 dims"].endswith("| 2 / 3 | 1.00 | [1.00, 1.00] |")
    assert rows["SAC"].endswith("| 3 / 2 | 0.00 | [0.00, 0.00] |")
    assert "DeePS, 32 dims" not in rows  # DeePS is not compared with itself
