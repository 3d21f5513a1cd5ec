"""Tests of bench/claims.py: the paper's claims, the judge of an interval, and each effect's
verdict on synthetic runs whose answer is known."""

from __future__ import annotations

import numpy as np
import pytest
from _bench_helpers import cell

from bench.claims import (
    CLAIMS,
    EFFECTS,
    MIN_RUNS_FOR_VERDICT,
    Claim,
    format_verdicts,
    judge,
    measure_claim,
)
from bench.experiments import METHODS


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
        (("=", 0.403), 0.3, 0.5, "holds"),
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
        f"inconclusive ({few} runs in a cell; the interval: holds)"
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


@pytest.mark.parametrize("center, expected", [(0.40, "holds"), (0.10, "does not hold")])
def test_claimed_value_holds_when_the_interval_contains_it(center, expected):
    claim = claim_named("crossing", "DeePS 0.403")
    runs = cell("deeps", None, around(center, runs=8, spread=0.05), "final_test_return")
    assert measure_claim(claim, runs)["verdict"] == expected


def test_verdict_table_has_a_row_per_claim():
    runs = cell("sac", 0.0, around(199.0, spread=0.5)) + cell("sac", 1.0, around(30.0, seed=1))
    text = format_verdicts("sparse-cartpole", runs)
    rows = [line.strip("|").split(" | ") for line in text.splitlines()[2:]]
    assert [row[0].strip() for row in rows] == [c.text for c in CLAIMS["sparse-cartpole"]]
    verdicts = {row[0].strip(): row[-1].strip() for row in rows}
    assert verdicts["SAC optimal (about 200) without noise"] == "holds"
    assert verdicts["SAC fails as the noise grows"] == "holds"
    assert verdicts["DBC never optimal"] == "inconclusive (no runs)"


def test_an_experiment_without_paper_claims_says_so():
    runs = cell("deeps", 1.0, around(150.0))
    assert format_verdicts("noise-frontier", runs) == (
        "No claim of the paper concerns this experiment."
    )


CEILING = "does not hold (all 10 baseline runs at the maximum, 200"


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
    assert measure_claim(claim, runs)["verdict"].startswith(expected)


def test_the_ceiling_rule_holds_for_a_difference_with_the_subject_below():
    claim = claim_named("randomized-cartpole", "DBC marginally ahead")  # DBC - DeePS at sigma = 0
    runs = cell("dbc", 0.0, [120.0]) + cell("deeps", 0.0, [200.0] * 5)
    assert measure_claim(claim, runs)["verdict"].startswith(
        "does not hold (all 5 baseline runs at the maximum, 200"
    )


def test_the_ceiling_rule_leaves_other_claims_to_the_interval():
    """The rule is for improvements over baselines only: not for a claim "<" or ">=", nor for an
    effect of the subject alone."""
    claim = claim_named("sparse-cartpole", "no latent constraint fails")  # claimed <
    runs = cell("deeps-none", 0.0, [120.0]) + cell("deeps", 0.0, [200.0] * 5)
    assert measure_claim(claim, runs)["verdict"] == (
        "inconclusive (1 run in a cell; the interval: holds)"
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
        == "inconclusive (1 run in a cell; the interval: holds)"
    )
