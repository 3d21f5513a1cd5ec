"""Tests of bench/claims.py: the paper's claims, the judge of an interval, and each effect's
verdict on synthetic runs whose answer is known."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from _bench_helpers import cell

from bench.claims import (
    CLAIMS,
    EFFECTS,
    EQUIVALENCE_MARGIN,
    MIN_RUNS_FOR_VERDICT,
    NOT_A_LEVEL,
    TOST_CONFIDENCE,
    Claim,
    equivalence_margin,
    equivalent,
    format_verdicts,
    judge,
    measure_claim,
)
from bench.experiments import METHODS
from bench.scores import SCORES


def claim_named(experiment: str, start: str) -> Claim:
    (claim,) = [c for c in CLAIMS[experiment] if c.text.startswith(start)]
    return claim


def around(center: float, runs: int = 6, spread: float = 1.0, seed: int = 0) -> np.ndarray:
    return center + np.random.default_rng(seed).uniform(-spread, spread, runs)


def test_claims_name_the_experiment_s_methods_and_known_effects():
    for experiment, claims in CLAIMS.items():
        assert claims
        for claim in claims:
            assert set(claim.methods) <= set(METHODS[experiment]), claim.text
            assert claim.effect in EFFECTS, claim.text
            assert claim.claimed[0] in {">", ">=", "<", "="}, claim.text


@pytest.mark.parametrize(
    "claimed, low, high, expected",
    [
        ((">", 0.0), 1.0, 2.0, "holds"),
        ((">", 0.0), -2.0, -1.0, "does not hold"),
        ((">", 0.0), -1.0, 1.0, "inconclusive"),
        ((">", 0.0), 0.0, 0.0, "does not hold"),  # equal is not above
        ((">=", 190.0), 190.0, 200.0, "holds"),
        ((">=", 190.0), 150.0, 189.0, "does not hold"),
        (("<", 190.0), 180.0, 195.0, "inconclusive"),
        (("<", 0.0), -5.0, -0.5, "holds"),
        (("=", 0.403), 0.3, 0.5, "inconclusive"),  # contains the value: only TOST says more
        (("=", 0.403), 0.1, 0.2, "does not hold"),
        (("=", 0.403), 0.41, 0.6, "does not hold"),
    ],
)
def test_judge(claimed, low, high, expected):
    assert judge(claimed, low, high) == expected


@pytest.mark.parametrize(
    "dbc, deeps, expected",
    [
        (around(150.0), around(100.0, seed=1), "holds"),  # a clear win
        (around(100.0), around(150.0, seed=1), "does not hold"),  # a clear loss
        ([100.0, 120, 140, 160, 180], [110.0, 130, 150, 170, 190], "inconclusive"),  # overlap
    ],
)
def test_difference_claim_on_synthetic_runs(dbc, deeps, expected):
    claim = claim_named("randomized-cartpole", "DBC marginally ahead")
    # runs at sigma = 1 do not enter a claim about sigma = 0
    runs = cell("dbc", 0.0, dbc) + cell("deeps", 0.0, deeps) + cell("dbc", 1.0, [0.0] * 5)
    result = measure_claim(claim, runs)
    point, low, high = result["effect"]
    assert point == pytest.approx(np.mean(dbc) - np.mean(deeps))
    assert low <= point <= high
    assert result["settings"] == [0.0]
    assert result["verdict"] == expected


def test_a_claim_without_runs_of_a_method_is_inconclusive():
    claim = claim_named("randomized-cartpole", "DBC marginally ahead")
    result = measure_claim(claim, cell("deeps", 0.0, around(100.0)))
    assert result["verdict"] == "inconclusive (no runs)"
    crossing = claim_named("crossing", "DeePS above PPO")
    runs = [
        run
        for m in ("deeps", "ppo", "dbc")  # no RAPID
        for run in cell(m, None, around(0.5, spread=0.01), "final_test_return")
    ]
    assert measure_claim(crossing, runs)["verdict"] == "inconclusive (no runs)"


def test_too_few_runs_is_inconclusive_and_says_what_the_interval_says():
    claim = claim_named("randomized-cartpole", "DBC marginally ahead")
    few = MIN_RUNS_FOR_VERDICT - 1
    runs = cell("dbc", 0.0, around(150.0, few)) + cell("deeps", 0.0, around(100.0, few + 3))
    assert measure_claim(claim, runs)["verdict"] == (
        f"inconclusive ({few} runs in a cell; the interval alone: holds)"
    )


def test_relative_improvement_is_the_ratio_of_the_means_over_sigma():
    claim = claim_named("randomized-cartpole", "DeePS +53.5% over SAC")
    values = {
        ("deeps", 0.0): around(160.0),
        ("deeps", 1.0): around(140.0, seed=2),
        ("sac", 0.0): around(110.0, seed=3),
        ("sac", 1.0): around(90.0, seed=4),
    }
    runs = [run for (m, n), v in values.items() for run in cell(m, n, v)]
    result = measure_claim(claim, runs)
    deeps = np.mean([values["deeps", n].mean() for n in (0.0, 1.0)])
    sac = np.mean([values["sac", n].mean() for n in (0.0, 1.0)])
    assert result["effect"][0] == pytest.approx(100 * (deeps / sac - 1))
    assert result["verdict"] == "holds"


def test_change_with_noise_compares_the_largest_sigma_with_zero():
    claim = claim_named("sparse-cartpole", "SAC fails")
    values = {0.0: around(200.0), 0.5: around(100.0, seed=1), 1.0: around(20.0, seed=2)}
    runs = [run for n, v in values.items() for run in cell("sac", n, v)]
    result = measure_claim(claim, runs)
    assert result["settings"] == [0.0, 1.0]
    assert result["effect"][0] == pytest.approx(values[1.0].mean() - values[0.0].mean())
    assert result["verdict"] == "holds"


def test_never_optimal_fails_when_one_noise_level_is_optimal():
    claim = claim_named("sparse-cartpole", "DBC never optimal")
    runs = cell("dbc", 0.0, around(100.0)) + cell("dbc", 1.0, around(197.0, seed=1))
    result = measure_claim(claim, runs)
    assert result["effect"][0] == pytest.approx(around(197.0, seed=1).mean())
    assert result["verdict"] == "does not hold"


@pytest.mark.parametrize(
    "center, spread, expected",
    [
        (0.40, 0.02, "consistent with the paper's value (90% interval"),  # tight, within 0.1
        (0.40, 0.35, "inconclusive (90% interval"),  # contains 0.403, too wide for the margin
        (0.10, 0.05, "does not hold (90% interval"),  # excludes 0.403
    ],
)
def test_a_claimed_value_is_consistent_only_by_the_equivalence_test(center, spread, expected):
    claim = claim_named("crossing", "DeePS 0.403")
    runs = cell("deeps", None, around(center, runs=8, spread=spread), "final_test_return")
    verdict = measure_claim(claim, runs)["verdict"]
    assert verdict.startswith(expected)
    # the 90% interval in the effect column's digits (3 on the crossing), not 0.38 beside 0.243
    assert re.search(r"\(90% interval \[-?\d\.\d{3}, -?\d\.\d{3}\] ", verdict), verdict


def test_the_equivalence_test_is_two_one_sided_tests_at_the_margin():
    """TOST at 5%: equivalent when the 90% interval lies strictly within value +- margin."""
    assert EQUIVALENCE_MARGIN == 0.1 and TOST_CONFIDENCE == 0.90
    assert equivalent(0.4, 0.1, 0.31, 0.49)
    assert not equivalent(0.4, 0.1, 0.29, 0.45)  # the lower test fails
    assert not equivalent(0.4, 0.1, 0.35, 0.51)  # the upper test fails
    assert equivalence_margin("final_test_return") == pytest.approx(0.1)
    assert equivalence_margin("final_eval_return") == pytest.approx(20.0)  # 0.1 of 200


def test_the_minimum_of_runs_reaches_95_percent_confidence_and_one_fewer_does_not():
    """All n runs on the claimed side: sign test p = 0.5^n, under 5% from 5 runs on; two cells
    of 5: the exact permutation test's smallest p, 1 / C(10, 5), is under 5% too."""
    assert 0.5**MIN_RUNS_FOR_VERDICT < 0.05 <= 0.5 ** (MIN_RUNS_FOR_VERDICT - 1)
    assert 1 / math.comb(2 * MIN_RUNS_FOR_VERDICT, MIN_RUNS_FOR_VERDICT) < 0.05


def verdict_rows(text: str) -> dict[tuple[str, str], list[str]]:
    """(claim, score) -> the row's cells; a claim's later rows leave its columns blank."""
    rows, claim = {}, ""
    for line in text.splitlines()[2:]:
        cells = [c.strip() for c in line.strip("|").split(" | ")]
        claim = cells[0] or claim
        rows[claim, cells[6]] = cells
    return rows


def test_verdict_table_has_a_row_per_claim_and_score():
    runs = cell("sac", 0.0, around(199.0, spread=0.5)) + cell("sac", 1.0, around(30.0, seed=1))
    rows = verdict_rows(format_verdicts("sparse-cartpole", runs))
    assert list(rows) == [(c.text, s) for c in CLAIMS["sparse-cartpole"] for s in SCORES]
    assert rows["SAC optimal (about 200) without noise", "final"][9] == "holds"
    assert rows["SAC fails as the noise grows", "final"][9] == "holds"
    assert rows["DBC never optimal", "final"][9] == "inconclusive (no runs)"
    # cell() runs have no curve: no last-5 or AUC score, so no runs for them
    assert rows["SAC fails as the noise grows", "AUC"][9] == "inconclusive (no runs)"
    assert rows["SAC fails as the noise grows", "final"][10] == "disagree"
    assert rows["DBC never optimal", "final"][10] == "agree"


def curve_runs(method: str, noise, curves: list[list[float]]) -> list[dict]:
    """Runs whose evaluations are the curves (one per run, the final being the last value)."""
    return [
        {
            "method": method,
            "noise": noise,
            "summary": {
                "metrics": {"final_eval_return": values[-1]},
                "eval_curve": [[2000 * (i + 1), v] for i, v in enumerate(values)],
            },
        }
        for values in curves
    ]


def test_the_verdicts_on_the_three_scores_and_where_they_disagree():
    """SAC at sigma = 0 learns late: its final and last-5 scores are at 200 (optimal holds),
    its area under the curve is (6 * 10 + 5 * 200) / 11 = 96.4, shown but not judged against
    the level 190. SAC's change from sigma = 0 to 1 is judged on all three; DeePS learns late
    at sigma = 1 (final above SAC, area below), so there the scores disagree."""
    late = [10.0] * 6 + [200.0] * 5
    runs = curve_runs("sac", 0.0, [late] * 5) + curve_runs("sac", 1.0, [[5.0] * 11] * 5)
    claim = claim_named("sparse-cartpole", "SAC optimal")
    results = {score: measure_claim(claim, runs, score) for score in SCORES}
    assert results["final"]["effect"][0] == pytest.approx(200.0)
    assert results["last 5"]["effect"][0] == pytest.approx(200.0)
    assert results["AUC"]["effect"][0] == pytest.approx((6 * 10 + 5 * 200) / 11)
    assert [results[s]["verdict"] for s in SCORES] == ["holds", "holds", NOT_A_LEVEL]
    runs += curve_runs("deeps", 1.0, [[0.0] * 10 + [50.0]] * 5)  # final 50, last 5 10, AUC 4.5
    rows = verdict_rows(format_verdicts("sparse-cartpole", runs))
    assert rows["SAC optimal (about 200) without noise", "final"][10] == "agree"
    assert rows["SAC fails as the noise grows", "final"][10] == "agree"  # all three hold
    deeps_over_sac = [rows["DeePS above SAC with noise", s][9] for s in SCORES]
    assert deeps_over_sac == ["holds", "holds", "does not hold"]  # against SAC's 5 on all three
    assert rows["DeePS above SAC with noise", "final"][10] == "disagree"
    assert rows["SAC optimal (about 200) without noise", "AUC"][7] == "96.4"


def test_an_experiment_without_paper_claims_says_so():
    runs = cell("deeps", 1.0, around(150.0))
    assert format_verdicts("noise-frontier", runs) == (
        "No claim of the paper concerns this experiment."
    )


CEILING = "not reproduced: saturated (all 10 baseline runs at the maximum, 200"


@pytest.mark.parametrize(
    "sac_at_sigma_1, deeps, expected",
    [
        ([200.0] * 5, 200.0, CEILING),  # DeePS ties SAC
        ([200.0] * 5, 150.0, CEILING),  # DeePS below: the interval says so too
        ([200.0] * 4, 200.0, "inconclusive (1 run in a cell"),  # too few baseline runs
        ([199.9] + [200.0] * 4, 200.0, "inconclusive (1 run in a cell"),  # one run below 200
    ],
)
def test_an_improvement_over_baselines_at_the_maximum_does_not_hold(
    sac_at_sigma_1, deeps, expected
):
    """DeePS has one run per sigma; SAC five at sigma = 0, all at 200, and sac_at_sigma_1."""
    claim = claim_named("randomized-cartpole", "DeePS +53.5% over SAC")
    runs = cell("sac", 0.0, [200.0] * 5) + cell("sac", 1.0, sac_at_sigma_1)
    runs += cell("deeps", 0.0, [deeps]) + cell("deeps", 1.0, [deeps])
    verdict = measure_claim(claim, runs)["verdict"]
    assert verdict.startswith(expected)
    if expected == CEILING:  # it says what it refutes: the paper's magnitude, not the direction
        assert verdict.endswith(
            "this refutes the paper's +53.5% on this benchmark, not the direction of the claim)"
        )


def test_the_ceiling_rule_holds_for_a_difference_with_the_subject_below():
    claim = claim_named("randomized-cartpole", "DBC marginally ahead")  # DBC - DeePS at sigma = 0
    runs = cell("dbc", 0.0, [120.0]) + cell("deeps", 0.0, [200.0] * 5)
    assert measure_claim(claim, runs)["verdict"].startswith(
        "not reproduced: saturated (all 5 baseline runs at the maximum, 200"
    )


def test_the_ceiling_rule_leaves_other_claims_to_the_interval():
    """The rule is for improvements over baselines only: not for a claim "<" or ">=", nor for an
    effect of the subject alone."""
    claim = claim_named("sparse-cartpole", "no latent constraint fails")  # claimed <
    runs = cell("deeps-none", 0.0, [120.0]) + cell("deeps", 0.0, [200.0] * 5)
    assert measure_claim(claim, runs)["verdict"] == (
        "inconclusive (1 run in a cell; the interval alone: holds)"
    )
    claim = claim_named("sparse-cartpole", "projection at least as good")  # claimed >=
    runs = cell("deeps", 0.0, [200.0]) + cell("deeps-normalize", 0.0, [200.0] * 5)
    assert measure_claim(claim, runs)["verdict"].startswith("inconclusive (1 run in a cell")
    # an effect of the subject alone ("mean"): a second method at 200 says nothing about it
    alone = Claim(
        "DeePS scores", measured="DeePS", effect="mean", methods=("deeps", "sac"),
        settings="zero", claimed=(">", 0.0),
    )  # fmt: skip
    runs = cell("deeps", 0.0, [150.0]) + cell("sac", 0.0, [200.0] * 5)
    assert (
        measure_claim(alone, runs)["verdict"]
        == "inconclusive (1 run in a cell; the interval alone: holds)"
    )
