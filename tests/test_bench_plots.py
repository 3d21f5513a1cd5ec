"""Tests of bench/plots.py: one color per method across the curves' panels, and a cell's curves
where a run diverged."""

from __future__ import annotations

import numpy as np
import pytest

from bench import experiments, mujoco, plots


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
    (legend,) = fig.legends  # one legend for the whole figure, none in a panel
    assert [t.get_text() for t in legend.get_texts()] == ["SAC", "DBC", "DeePS"]
    assert all(ax.get_legend() is None for ax in fig.axes)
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


def test_one_colour_per_family_and_one_line_style_per_variant(monkeypatch, tmp_path):
    """SAC and DeePS at alpha_0 = 0.01 and 1 and with 32 dimensions: a family keeps its colour
    over its variants, a variant its style over the families, and DeePS is drawn on top."""
    pytest.importorskip("matplotlib")
    methods = ["sac-alpha1", "deeps-alpha1", "deeps", "sac-alpha1-32d", "deeps-alpha1-32d"]
    runs = [{"method": m, "noise": 1.0, "seed": 1, "summary": {}} for m in methods]
    monkeypatch.setattr(
        plots, "run_curve", lambda run, tag: (np.array([1, 2]), np.array([200.0, 200.0]))
    )
    fig = plots.plot_curves("noise-frontier", runs, tmp_path / "curves.png")
    lines = {line.get_label(): line for line in fig.axes[0].get_lines()}
    sac, deeps = lines["SAC, α₀ = 1"], lines["DeePS, α₀ = 1"]
    assert sac.get_color() == lines["SAC, α₀ = 1, 32 dims"].get_color() != deeps.get_color()
    assert deeps.get_color() == lines["DeePS"].get_color()
    assert sac.get_linestyle() == deeps.get_linestyle() != lines["DeePS"].get_linestyle()
    assert lines["SAC, α₀ = 1, 32 dims"].get_linestyle() == (
        lines["DeePS, α₀ = 1, 32 dims"].get_linestyle()
    )
    assert len({line.get_linestyle() for line in lines.values()}) == 3  # three variants
    # the five curves lie on one another: DeePS's above SAC's, each narrower than those below
    assert min(lines[m].get_zorder() for m in lines if m.startswith("DeePS")) > max(
        lines[m].get_zorder() for m in lines if m.startswith("SAC")
    )
    by_order = sorted(lines.values(), key=lambda line: line.get_zorder())
    widths = [line.get_linewidth() for line in by_order]
    assert widths == sorted(widths, reverse=True) and widths[0] > widths[-1]
    caption = plots.style_caption("noise-frontier", methods)
    assert caption.startswith("Colour: the method family (SAC blue, DeePS green); line style:")
    assert "dashed: α₀ = 1" in caption and "dash-dotted: α₀ = 1, 32 dims" in caption


def test_no_two_methods_of_a_family_share_a_line_style_on_any_page():
    """On every page's figures (all of an experiment's methods; MuJoCo's pages style its four
    base methods, one panel per task and setting) each method of a family has a style of its
    own, and each style its own name in the caption."""
    pages = {e: list(table) for e, table in experiments.METHODS.items()}
    pages["mujoco-distractors"] = list(mujoco.BASES)
    for experiment, methods in pages.items():
        styles = plots._styles(methods)
        pairs = {(plots.family(m), str(s["linestyle"])) for m, s in styles.items()}
        assert len(pairs) == len(methods), experiment
        names = {(plots.family(m), s["style name"]) for m, s in styles.items()}
        assert len(names) == len(methods), experiment
    assert len({str(style) for style, _ in plots.VARIANT_STYLES.values()}) == len(
        plots.VARIANT_STYLES
    )


def test_a_profile_per_setting_where_the_methods_cover_different_settings():
    def runs_at(method, noises):
        return [
            {"method": method, "noise": n, "summary": {"metrics": {"final_eval_return": 1.0}}}
            for n in noises
        ]

    same = runs_at("sac", [0.0, 1.0]) + runs_at("deeps", [0.0, 1.0])
    assert plots.profile_panels("sparse-cartpole", same)[1] == [[0.0, 1.0]]  # one over both
    different = same + runs_at("dbc", [1.0])
    assert plots.profile_panels("sparse-cartpole", different)[1] == [[0.0], [1.0]]
