"""Statistics on rliable (Agarwal et al. 2021, "Deep RL at the edge of the statistical
precipice"): interquartile mean and mean with stratified-bootstrap intervals, probability of
improvement, performance profiles. A cell is the runs of one method at one setting (noise
level, or crossing's train / test column); the bootstrap resamples runs within each cell.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Optional

import numpy as np

BOOTSTRAP_REPS = 2000  # enough for stable 95% percentile intervals, and a report in seconds
BOOTSTRAP_SEED = 0
CARTPOLE_MAX_RETURN = 200.0
# rliable's IQM (scipy's trim_mean at 25%) trims floor(n / 4) runs from each side: with fewer
# than 4 runs it trims none and is the plain mean; from 4 on it drops the best and the worst.
MIN_RUNS_FOR_IQM = 4


def normalized(experiment: str, scores: np.ndarray) -> np.ndarray:
    """Scores on [0, 1]: cart-pole returns over their maximum; crossing returns already are."""
    return scores if experiment == "crossing" else scores / CARTPOLE_MAX_RETURN


def stratified_bootstrap(
    cells: list[np.ndarray],
    statistic: Callable[..., np.ndarray],
    reps: Optional[int] = None,
    seed: int = BOOTSTRAP_SEED,
    confidence: float = 0.95,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """statistic(*cells) (a 1-D array) and its percentile interval (95% unless `confidence`
    says otherwise; the same seed draws the same resamples whatever the confidence), from
    rliable's bootstrap that resamples each cell's runs independently (cells may hold different
    numbers of runs).

    Returns (point, low, high); the statistic gets each cell as a (runs, 1) matrix, rliable's
    (runs x tasks) layout. reps=None: BOOTSTRAP_REPS, read at each call (a test may lower it)."""
    from rliable import library

    matrices = [np.asarray(c, dtype=float).reshape(-1, 1) for c in cells]
    # rliable draws its resamples from numpy's global generator (np.random.choice), whatever its
    # random_state argument says; seeding it here makes the report reproducible.
    saved_state = np.random.get_state()
    np.random.seed(seed)
    try:
        points, intervals = library.get_interval_estimates(
            {"cells": matrices},
            statistic,
            reps=reps or BOOTSTRAP_REPS,
            confidence_interval_size=confidence,
        )
    finally:
        np.random.set_state(saved_state)
    return points["cells"], intervals["cells"][0], intervals["cells"][1]


def iqm_and_mean(
    cells: list[np.ndarray], pooled: Optional[list[int]] = None, **bootstrap
) -> tuple[np.ndarray, np.ndarray]:
    """IQM and mean of each cell and of the cells `pooled` (indices; None: all) together, with
    95% intervals.

    Returns two (3, cells + 1) arrays, rows point / low / high: the IQMs and the means, the
    last column over the pooled cells (the IQM of their runs together, rliable's mean of the
    cells' means). Every cell is resampled whichever are pooled, so a cell's interval does not
    depend on the pooling.
    """
    from rliable import metrics

    chosen = list(range(len(cells))) if pooled is None else list(pooled)

    def statistic(*matrices):
        iqms = [metrics.aggregate_iqm(m) for m in matrices]
        means = [metrics.aggregate_mean(m) for m in matrices]
        pooled_iqm = metrics.aggregate_iqm(np.concatenate([matrices[i] for i in chosen]))
        return np.array([*iqms, pooled_iqm, *means, np.mean([means[i] for i in chosen])])

    estimates = np.stack(stratified_bootstrap(cells, statistic, **bootstrap))
    return estimates[:, : len(cells) + 1], estimates[:, len(cells) + 1 :]


def probability_of_improvement(
    x_tasks: list[np.ndarray], y_tasks: list[np.ndarray], **bootstrap
) -> tuple[float, float, float]:
    """P(X > Y) + P(X = Y) / 2 for a run of X and a run of Y on the same task, averaged over
    the tasks (rliable's probability_of_improvement, task by task so that the tasks may hold
    different numbers of runs), and its 95% interval. Returns (point, low, high)."""
    from rliable import metrics

    def statistic(*matrices):
        xs, ys = matrices[: len(x_tasks)], matrices[len(x_tasks) :]
        return np.array(
            [np.mean([metrics.probability_of_improvement(x, y) for x, y in zip(xs, ys)])]
        )

    point, low, high = stratified_bootstrap([*x_tasks, *y_tasks], statistic, **bootstrap)
    return float(point[0]), float(low[0]), float(high[0])


def performance_profile(
    tasks: list[np.ndarray], taus: np.ndarray, **bootstrap
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fraction of runs with a score above each tau, each task weighted equally (rliable's score
    distribution), and its 95% band. Returns (profile, low, high)."""

    def statistic(*matrices):
        # rliable's library.score_distributions, with numpy broadcasting over tau instead of
        # its np.vectorize (a hundred times faster, inside every resample)
        return np.mean([np.mean(m > taus, axis=0) for m in matrices], axis=0)

    return stratified_bootstrap(tasks, statistic, **bootstrap)


# ---------------------------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------------------------
