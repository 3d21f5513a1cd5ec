"""Tests of bench/plots.py: one color per method across the curves' panels, and a cell's curves
where a run diverged."""

from __future__ import annotations

import numpy as np
import pytest

from bench import plots


def test_plot_keeps_one_color_per_method_across_panels(monkeypatch, tmp_path):
    """A sparse grid where each panel holds different methods (SAC and DBC at sigma = 0, DeePS
    alone at 0.1): a method must not take another's color because it is first in its panel."""
    pytest.importorskip("matplotlib")
    settings = [("sac", 0.0), ("dbc", 0.0), ("deeps", 0.1), ("dbc", 1.0), ("sac", 1.0)]
    runs = [{"method": m, "noise": n, "seed": 1, "summary": {}} for m, n in settings]
    steps = np.array([2000, 4000])
    monkeypatch.setattr(plots, "run_curve", lambda run, tag: (steps, np.array([1.0, 2.0])))
    fig = plots.plot_curves("sparse-cartpole", runs, tmp_path / "curves.png")
    colors: dict[str, set[str]] = {}
    for ax in fig.axes:
        for line in ax.get_lines():
            if line.get_label() in {"SAC", "DBC", "DeePS"}:
                colors.setdefault(line.get_label(), set()).add(line.get_color())
    assert sorted(colors) == ["DBC", "DeePS", "SAC"]
    assert all(len(c) == 1 for c in colors.values())  # one color per method in every panel
    assert len(set().union(*colors.values())) == 3  # and different methods differ
    legend = fig.axes[0].get_legend()
    assert [t.get_text() for t in legend.get_texts()] == ["SAC", "DBC", "DeePS"]
    assert (tmp_path / "curves.png").read_bytes()[:4] == b"\x89PNG"


def test_cell_curves_hold_a_diverged_runs_last_value_on():
    finished = (np.array([1, 2, 3, 4]), np.array([1.0, 2.0, 3.0, 4.0]), False)
    other = (np.array([2, 3, 4, 5]), np.array([0.0, 0.0, 0.0, 0.0]), False)
    diverged = (np.array([1, 2]), np.array([7.0, 9.0]), True)
    steps, values = plots.cell_curves([finished, other, diverged])
    np.testing.assert_array_equal(steps, [2, 3, 4])
    np.testing.assert_array_equal(values, [[2, 3, 4], [0, 0, 0], [9, 9, 9]])
    steps, values = plots.cell_curves([diverged])
    np.testing.assert_array_equal(values, [[7, 9]])
