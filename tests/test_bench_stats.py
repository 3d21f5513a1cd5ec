"""Tests of bench/stats.py (on rliable): IQM and mean with stratified-bootstrap intervals, the
probability of improvement and performance profiles, each against a computation written out
here or a case whose answer is known."""

from __future__ import annotations

import numpy as np
import pytest
from _bench_helpers import hand_probability_of_improvement

from bench import stats
from bench.stats import iqm_and_mean


def hand_iqm(scores) -> float:
    """Sort, drop a quarter of the scores on each side, average the rest."""
    x = np.sort(np.ravel(scores))
    k = len(x) // 4
    return float(x[k : len(x) - k].mean())


def random_cells(seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.normal(0, 1, 10), rng.normal(100, 20, 6), rng.normal(50, 5, 8)]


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


def test_probability_of_improvement_counts_pairs_of_runs():
    x_tasks = [np.array([1.0, 3.0, 3.0, 7.0]), np.array([5.0, 5.0])]
    y_tasks = [np.array([3.0, 4.0]), np.array([4.0, 5.0, 6.0])]
    point, low, high = stats.probability_of_improvement(x_tasks, y_tasks, reps=300)
    assert point == pytest.approx(hand_probability_of_improvement(x_tasks, y_tasks))
    assert point == pytest.approx((3 / 8 + 3 / 6) / 2)  # the pairs counted on paper
    assert low <= point <= high and low < high
    reverse, _, _ = stats.probability_of_improvement(y_tasks, x_tasks, reps=50)
    assert point + reverse == pytest.approx(1.0)


def test_probability_of_improvement_of_a_clear_winner_is_one():
    x_tasks, y_tasks = [np.array([5.0, 6.0, 7.0])], [np.array([1.0, 2.0])]
    assert stats.probability_of_improvement(x_tasks, y_tasks, reps=100) == (1.0, 1.0, 1.0)


def test_performance_profile_is_the_fraction_of_runs_above_tau():
    tasks = [np.array([0.1, 0.5, 0.9]), np.array([0.2, 0.8])]
    taus = np.array([0.0, 0.3, 0.6, 0.85, 1.0])
    profile, low, high = stats.performance_profile(tasks, taus, reps=300)
    expected = [np.mean([np.mean(t > tau) for t in tasks]) for tau in taus]
    np.testing.assert_allclose(profile, expected)
    assert np.all(low <= profile) and np.all(profile <= high)


def test_the_pooled_column_aggregates_only_the_cells_named_and_leaves_the_others_alone():
    cells = random_cells(3)
    everything = iqm_and_mean(cells, reps=300)
    first_two = iqm_and_mean(cells, pooled=[0, 1], reps=300)
    np.testing.assert_allclose(first_two[0][0, -1], hand_iqm(np.concatenate(cells[:2])))
    np.testing.assert_allclose(first_two[1][0, -1], np.mean([c.mean() for c in cells[:2]]))
    for a, b in zip(everything, first_two):  # each cell's estimate and interval are the same
        np.testing.assert_array_equal(a[:, :-1], b[:, :-1])


@pytest.mark.parametrize("runs", [2, 3])
def test_an_iqm_of_fewer_than_the_minimum_runs_is_the_mean(runs):
    scores = np.array([0.0, 1.0, 100.0][:runs])
    iqms, means = iqm_and_mean([scores], reps=50)
    assert runs < stats.MIN_RUNS_FOR_IQM
    assert iqms[0][0] == pytest.approx(means[0][0])  # nothing trimmed


def test_from_the_minimum_runs_on_the_iqm_trims():
    scores = np.array([0.0, 1.0, 2.0, 100.0][: stats.MIN_RUNS_FOR_IQM])
    iqms, means = iqm_and_mean([scores], reps=50)
    assert iqms[0][0] == pytest.approx(1.5) != means[0][0]  # the best and the worst dropped
