"""Tests of the report's statistics in benchmark.py (on rliable): IQM and mean with
stratified-bootstrap intervals, the probability of improvement, performance profiles, and the
verdicts on the paper's claims, each against a computation written out here or a case whose
answer is known."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import assert_plot_image

import benchmark
from benchmark import CLAIMS, METHODS, iqm_and_mean, judge, measure_claim


def hand_iqm(scores) -> float:
    """Sort, drop a quarter of the scores on each side, average the rest."""
    x = np.sort(np.ravel(scores))
    k = len(x) // 4
    return float(x[k : len(x) - k].mean())


def random_cells(seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.normal(0, 1, 10), rng.normal(100, 20, 6), rng.normal(50, 5, 8)]


# ---------------------------------------------------------------------------------------------
# IQM and mean
# ---------------------------------------------------------------------------------------------


def test_iqm_and_mean_of_each_cell_and_of_all_cells():
    cells = random_cells()
    iqms, means = iqm_and_mean(cells, reps=300)
    pooled = np.concatenate(cells)
    np.testing.assert_allclose(iqms[0], [*map(hand_iqm, cells), hand_iqm(pooled)])
    cell_means = [c.mean() for c in cells]
    np.testing.assert_allclose(means[0], [*cell_means, np.mean(cell_means)])
    for point, low, high in (iqms, means):
        assert np.all(low <= point) and np.all(point <= high) and np.all(low < high)


@pytest.mark.parametrize(
    "scores",
    [
        [1, 2, 3, 4, 5, 6, 7, 8],
        [8, 1, 7, 2, 6, 3, 5, 4],
        [1, 2, 3, 4, 5, 6, 7, 1000],  # the outlier is trimmed
        [4, 9, 1, 7, 3, 3, 8, 2, 6, 5],  # 10 runs: two trimmed on each side
    ],
)
def test_iqm_trims_a_quarter_on_each_side(scores):
    iqms, _ = iqm_and_mean([np.array(scores, dtype=float)], reps=50)
    assert iqms[0][0] == pytest.approx(hand_iqm(scores))


def test_bootstrap_is_reproducible_and_leaves_numpy_s_generator_alone():
    cells = random_cells(1)
    np.random.seed(123)
    before = np.random.get_state()[1].copy()
    first = iqm_and_mean(cells, reps=300)
    assert np.array_equal(np.random.get_state()[1], before)
    second = iqm_and_mean(cells, reps=300)
    other_seed = iqm_and_mean(cells, reps=300, seed=1)
    assert all(np.array_equal(a, b) for a, b in zip(first, second))
    assert not np.array_equal(first[0][1:], other_seed[0][1:])


def test_equal_scores_give_a_degenerate_interval():
    iqms, means = iqm_and_mean([np.full(5, 2.5), np.full(3, 2.5)], reps=300)
    np.testing.assert_allclose(iqms, 2.5)
    np.testing.assert_allclose(means, 2.5)


def test_bootstrap_resamples_within_cells():
    """Every resample within cells holds four 0s and four 100s (pooled IQM 50); a bootstrap of
    the pooled runs would vary."""
    iqms, means = iqm_and_mean([np.zeros(4), np.full(4, 100.0)], reps=300)
    np.testing.assert_allclose(iqms[:, -1], 50.0)
    np.testing.assert_allclose(means[:, -1], 50.0)


def test_mean_interval_has_the_width_of_the_normal_approximation():
    x = np.random.default_rng(2).normal(10.0, 2.0, 60)
    _, means = iqm_and_mean([x], reps=2000)
    low, high = means[1][0], means[2][0]
    assert high - low == pytest.approx(2 * 1.96 * x.std() / np.sqrt(len(x)), rel=0.15)
    assert (low + high) / 2 == pytest.approx(x.mean(), abs=0.1)


# ---------------------------------------------------------------------------------------------
# Probability of improvement and performance profiles
# ---------------------------------------------------------------------------------------------


def hand_probability_of_improvement(x_tasks, y_tasks) -> float:
    """P(X > Y) + P(X = Y) / 2 by counting every pair of runs, averaged over the tasks."""
    per_task = []
    for xs, ys in zip(x_tasks, y_tasks):
        wins = sum(1.0 if x > y else 0.5 if x == y else 0.0 for x in xs for y in ys)
        per_task.append(wins / (len(xs) * len(ys)))
    return float(np.mean(per_task))


def test_probability_of_improvement_counts_pairs_of_runs():
    x_tasks = [np.array([1.0, 3.0, 3.0, 7.0]), np.array([5.0, 5.0])]
    y_tasks = [np.array([3.0, 4.0]), np.array([4.0, 5.0, 6.0])]
    point, low, high = benchmark.probability_of_improvement(x_tasks, y_tasks, reps=300)
    assert point == pytest.approx(hand_probability_of_improvement(x_tasks, y_tasks))
    assert point == pytest.approx((3 / 8 + 3 / 6) / 2)  # the pairs counted on paper
    assert low <= point <= high and low < high
    reverse, _, _ = benchmark.probability_of_improvement(y_tasks, x_tasks, reps=50)
    assert point + reverse == pytest.approx(1.0)


def test_probability_of_improvement_of_a_clear_winner_is_one():
    x_tasks, y_tasks = [np.array([5.0, 6.0, 7.0])], [np.array([1.0, 2.0])]
    assert benchmark.probability_of_improvement(x_tasks, y_tasks, reps=100) == (1.0, 1.0, 1.0)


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
        for line in benchmark.format_improvement("randomized-frontier", runs).splitlines()[2:]
    }
    assert rows["SAC, 32 dims"].endswith("| 2 / 3 | 1.00 | [1.00, 1.00] |")
    assert rows["SAC"].endswith("| 3 / 2 | 0.00 | [0.00, 0.00] |")
    assert "DeePS, 32 dims" not in rows  # DeePS is not compared with itself


def test_performance_profile_is_the_fraction_of_runs_above_tau():
    tasks = [np.array([0.1, 0.5, 0.9]), np.array([0.2, 0.8])]
    taus = np.array([0.0, 0.3, 0.6, 0.85, 1.0])
    profile, low, high = benchmark.performance_profile(tasks, taus, reps=300)
    expected = [np.mean([np.mean(t > tau) for t in tasks]) for tau in taus]
    np.testing.assert_allclose(profile, expected)
    assert np.all(low <= profile) and np.all(profile <= high)


# ---------------------------------------------------------------------------------------------
# Verdicts on the paper's claims
# ---------------------------------------------------------------------------------------------


def claim_named(experiment: str, start: str) -> benchmark.Claim:
    (claim,) = [c for c in CLAIMS[experiment] if c.text.startswith(start)]
    return claim


def cell(method, noise, values, metric="final_eval_return") -> list[dict]:
    """Runs of one (method, noise level) cell as load_runs gives them."""
    return [{"method": method, "noise": noise, "summary": {"metrics": {metric: v}}} for v in values]


def around(center: float, runs: int = 6, spread: float = 1.0, seed: int = 0) -> np.ndarray:
    return center + np.random.default_rng(seed).uniform(-spread, spread, runs)


def test_claims_name_the_experiment_s_methods_and_known_effects():
    for experiment, claims in CLAIMS.items():
        assert claims
        for claim in claims:
            assert set(claim.methods) <= set(METHODS[experiment]), claim.text
            assert claim.effect in benchmark.EFFECTS, claim.text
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
    few = benchmark.MIN_RUNS_FOR_VERDICT - 1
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
    text = benchmark.format_verdicts("sparse-cartpole", runs)
    rows = [line.strip("|").split(" | ") for line in text.splitlines()[2:]]
    assert [row[0].strip() for row in rows] == [c.text for c in CLAIMS["sparse-cartpole"]]
    verdicts = {row[0].strip(): row[-1].strip() for row in rows}
    assert verdicts["SAC optimal (about 200) without noise"] == "holds"
    assert verdicts["SAC fails as the noise grows"] == "holds"
    assert verdicts["DBC never optimal"] == "inconclusive (no runs)"


def test_an_experiment_without_paper_claims_says_so():
    runs = cell("deeps", 1.0, around(150.0))
    assert benchmark.format_verdicts("noise-frontier", runs) == (
        "No claim of the paper concerns this experiment."
    )


# ---------------------------------------------------------------------------------------------
# The report
# ---------------------------------------------------------------------------------------------


def write_summary(root, experiment, name, metrics) -> None:
    folder = root / experiment / name
    folder.mkdir(parents=True)
    value = next(iter(metrics.values()))
    summary = {"metrics": metrics, "sps": 10.0, "args": {"total_timesteps": 1000}}
    summary["code_version"] = "abc"
    summary["eval_curve"] = [[500, value / 2], [1000, value]]
    (folder / "summary.json").write_text(json.dumps(summary))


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
        patch.setattr(benchmark, "BOOTSTRAP_REPS", 200)
        out = benchmark.write_report("sparse-cartpole", str(tmp / "bench"), str(tmp / "results"))
    return out, returns


def test_report_has_the_statistics_and_a_verdict_per_claim(cartpole_report):
    out, returns = cartpole_report
    text = out.read_text()
    assert "cart-pole returns divided by their maximum, 200" in text
    verdicts = text[text.index("## The paper's claims") :]
    rows = [line for line in verdicts.splitlines() if line.startswith("| ") and "---" not in line]
    assert len(rows) == 1 + len(CLAIMS["sparse-cartpole"])
    improvement = text[text.index("Probability of improvement") :]
    sac_row = [line for line in improvement.splitlines() if line.startswith("| SAC |")][0]
    cells = [c.strip() for c in sac_row.strip("|").split("|")]
    x_tasks = [np.array([v - s for s in range(1, 4)]) for v in returns["deeps"]]
    y_tasks = [np.array([v - s for s in range(1, 4)]) for v in returns["sac"]]
    assert cells[4] == f"{hand_probability_of_improvement(x_tasks, y_tasks):.2f}"


def test_report_writes_a_performance_profile_image(cartpole_report):
    out, _ = cartpole_report
    png = out.parent / "sparse-cartpole_profile.png"
    assert f"![performance profile]({png.name})" in out.read_text()
    assert_plot_image(png)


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
    alone = benchmark.Claim(
        "DeePS scores", measured="DeePS", effect="mean", methods=("deeps", "sac"),
        settings="zero", claimed=(">", 0.0),
    )  # fmt: skip
    runs = cell("deeps", 0.0, [150.0]) + cell("sac", 0.0, [200.0] * 5)
    assert (
        measure_claim(alone, runs)["verdict"]
        == "inconclusive (1 run in a cell; the interval: holds)"
    )
