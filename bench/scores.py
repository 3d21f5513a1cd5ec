"""The three scores of a run that the verdicts are computed on: the final evaluation (the
paper's), the mean of the last 5 evaluations, and the area under the evaluation curve (the mean
of the curve over its evaluation points, in the return's own units: over the maximum return it
is the normalized area). A diverged run's curve ends early: it is held at its last evaluation
to the run's length, the value it is scored at (SPEC 1)."""

from __future__ import annotations

from typing import Optional

import numpy as np

from bench.runs import final_scores

SCORES = ("final", "last 5", "AUC")
SCORE_NAMES = {
    "final": "the final evaluation, the paper's score",
    "last 5": "the mean of the run's last 5 evaluations",
    "AUC": "the area under the run's curve: its mean over the evaluation points, in the "
    "return's units",
}
LAST_EVALUATIONS = 5
# summary metric -> the summary.json curve whose last point it is
CURVE_OF_METRIC = {
    "final_eval_return": "eval_curve",
    "final_test_return": "eval_curve",
    "final_train_return": "train_curve",
}


def held_curve(summary: dict, metric: str) -> Optional[np.ndarray]:
    """The values of the metric's curve at its evaluation points; a diverged run's last value is
    held at the points it did not reach (same spacing, up to args.total_timesteps). None where
    the summary has no such curve."""
    points = summary.get(CURVE_OF_METRIC.get(metric, ""))
    if not points:
        return None
    points = np.asarray(points, dtype=float)
    steps, values = points[:, 0], points[:, 1]
    total = summary.get("args", {}).get("total_timesteps")
    if summary.get("diverged") and total and len(steps) > 1:
        spacing = steps[-1] - steps[-2]
        missing = int((total - steps[-1]) // spacing)
        values = np.concatenate([values, np.full(max(missing, 0), values[-1])])
    return values


def run_score(summary: dict, metric: str, score: str) -> Optional[float]:
    """One run's score: "final" the summary metric, "last 5" the mean of the curve's last 5
    points, "AUC" the mean of the curve over all its points."""
    if score == "final":
        return summary["metrics"].get(metric)
    values = held_curve(summary, metric)
    if values is None:
        return None
    if score == "last 5":
        return float(values[-LAST_EVALUATIONS:].mean())
    if score == "AUC":
        return float(values.mean())
    raise ValueError(f"unknown score {score!r}")


def cell_scores(
    runs: list[dict], method: str, metric: str, noise: Optional[float], score: str = "final"
) -> np.ndarray:
    """One cell's scores, a value per run that has it (final: bench.runs.final_scores)."""
    if score == "final":
        return final_scores(runs, method, metric, noise)
    values = [
        run_score(r["summary"], metric, score)
        for r in runs
        if r["method"] == method and r["noise"] == noise
    ]
    return np.array([v for v in values if v is not None and np.isfinite(v)], dtype=float)
