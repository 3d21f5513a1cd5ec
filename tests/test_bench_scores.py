"""Tests of bench/scores.py: a run's final score, the mean of its last 5 evaluations and the
area under its curve, on curves whose answer is worked out by hand, a diverged run's curve
held at its last evaluation, and a crossing run's train and test curves."""

from __future__ import annotations

import numpy as np
import pytest

from bench.scores import cell_scores, held_curve, run_score


def summary(values, final=None, diverged=None, total=None, key="eval_curve") -> dict:
    out = {
        "metrics": {"final_eval_return": values[-1] if final is None else final},
        key: [[2000 * (i + 1), v] for i, v in enumerate(values)],
        "diverged": diverged,
    }
    if total is not None:
        out["args"] = {"total_timesteps": total}
    return out


def test_the_three_scores_of_a_run():
    values = [0.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0]
    run = summary(values, final=71.0)  # the metric, not the curve's last point
    assert run_score(run, "final_eval_return", "final") == 71.0
    assert run_score(run, "final_eval_return", "last 5") == pytest.approx(50.0)  # 30..70
    assert run_score(run, "final_eval_return", "AUC") == pytest.approx(35.0)  # 0..70
    with pytest.raises(ValueError, match="unknown score"):
        run_score(run, "final_eval_return", "median")


def test_a_run_with_fewer_than_5_evaluations_scores_its_mean():
    run = summary([10.0, 20.0, 60.0])
    assert run_score(run, "final_eval_return", "last 5") == pytest.approx(30.0)


def test_a_diverged_run_is_held_at_its_last_evaluation_to_the_run_s_length():
    """Evaluations at 2,000-6,000 of a 10,000-step run that diverged: 8,000 and 10,000 count
    its last value, 30, as the run is scored (SPEC 1)."""
    run = summary([100.0, 50.0, 30.0], diverged="loss became inf", total=10_000)
    np.testing.assert_array_equal(held_curve(run, "final_eval_return"), [100, 50, 30, 30, 30])
    assert run_score(run, "final_eval_return", "AUC") == pytest.approx(48.0)
    assert run_score(run, "final_eval_return", "last 5") == pytest.approx(48.0)
    finished = summary([100.0, 50.0, 30.0], total=10_000)  # not diverged: nothing is added
    assert run_score(finished, "final_eval_return", "AUC") == pytest.approx(60.0)


def test_crossing_scores_read_the_curve_of_their_metric():
    run = {
        "metrics": {"final_train_return": 0.9, "final_test_return": 0.2},
        "train_curve": [[1000, 0.5], [2000, 0.9]],
        "eval_curve": [[1000, 0.0], [2000, 0.2]],
    }
    assert run_score(run, "final_train_return", "AUC") == pytest.approx(0.7)
    assert run_score(run, "final_test_return", "AUC") == pytest.approx(0.1)
    assert run_score(run, "final_unseen_return", "AUC") is None  # no curve for it


def test_cell_scores_skip_runs_without_the_curve():
    runs = [
        {"method": "sac", "noise": 0.0, "summary": summary([10.0, 30.0])},
        {"method": "sac", "noise": 0.0, "summary": {"metrics": {"final_eval_return": 5.0}}},
        {"method": "sac", "noise": 1.0, "summary": summary([99.0])},
    ]
    np.testing.assert_array_equal(cell_scores(runs, "sac", "final_eval_return", 0.0), [30, 5])
    np.testing.assert_array_equal(cell_scores(runs, "sac", "final_eval_return", 0.0, "AUC"), [20.0])
