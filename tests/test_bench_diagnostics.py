"""Tests of bench/diagnostics.py: the diagnostics table and saved curves of real tiny runs, and the
plot's layout."""

from __future__ import annotations

import json

import numpy as np
from _bench_helpers import as_if_committed, table_row
from conftest import DEEPS, NOISE, SAC, SMALL_MODEL, read_scalars, run_tiny
from PIL import Image

from bench import diagnostics


def test_diagnostics_report_from_summaries_and_saved_curves(tmp_path):
    """`diagnostics` tabulates summary.json's medians, saves each run's curve (medians of
    consecutive logged values, alpha and phi's norm included) beside it, SAC's too though SAC
    has no diagnostics to tabulate, and works from that file once the events are gone."""
    run_dir = tmp_path / "bench" / "sparse-cartpole"
    run = run_tiny(DEEPS, run_dir, f"deeps__noise{NOISE}__seed1", *SMALL_MODEL)
    sac = run_tiny(SAC, run_dir, f"sac__noise{NOISE}__seed1")
    as_if_committed(run.path)
    as_if_committed(sac.path)
    out = diagnostics.write_diagnostics_report(
        "sparse-cartpole", str(tmp_path / "bench"), str(tmp_path)
    )
    d = run.summary["diagnostics"]
    row = table_row(out.read_text(), f"deeps__noise{NOISE}__seed1")
    expected = [
        d["grad_norms/deeps_loss"],
        d["grad_norms/transition_loss"],
        d["grad_norms/rl_loss"],
        d["grad_norms/deeps_loss"] / d["grad_norms/transition_loss"],
        d["metric/learned_distance"],
        d["metric/target"],
        d["metric/policy_distance"],
        d["metric/embedding_std"],
        d["metric/predicted_next_distance"] / d["metric/observed_next_distance"],
    ]
    assert row[1:] == [f"{v:.3g}" for v in expected]
    saved = json.loads((run.path / diagnostics.CURVE_FILE).read_text())
    logged = read_scalars(run.path)["metric/target"]
    assert len(saved["metric/target"]) == min(100, len(logged))
    chunks = np.array_split(np.array(logged), len(saved["metric/target"]))
    expected_curve = [[c[-1][0], np.median(c[:, 1])] for c in chunks]
    np.testing.assert_allclose(saved["metric/target"], expected_curve, rtol=1e-6)
    for path in (run.path, sac.path):
        saved = json.loads((path / diagnostics.CURVE_FILE).read_text())
        for tag in ("losses/alpha", "charts/latent_norm"):
            logged = np.array(read_scalars(path)[tag])
            tag_chunks = np.array_split(logged, len(saved[tag]))
            tag_curve = [[c[-1][0], np.median(c[:, 1])] for c in tag_chunks]
            np.testing.assert_allclose(saved[tag], tag_curve, rtol=1e-6)
    assert f"sac__noise{NOISE}__seed1" not in out.read_text()
    for event_file in run.path.glob("events.out.tfevents.*"):
        event_file.unlink()
    reloaded = diagnostics.load_diagnostics_curve({"path": run.path})
    np.testing.assert_allclose(reloaded["metric/target"], expected_curve, rtol=1e-6)
    assert (tmp_path / "sparse-cartpole-metric.png").stat().st_size > 5_000


def test_diagnostics_plot_has_one_cell_per_method_and_noise_four_to_a_row(tmp_path):
    """Five (method, noise) cells from seven runs: the seeds of a cell share its panels, cells
    come in the tables' order, and the plot wraps after four cells (2 rows of cells, each 4.5 x
    6 inches at 90 dpi), so its width does not grow with the number of runs. It is saved as a
    palette PNG, whose pixels are those of the full-colour figure to within the palette's
    rounding."""
    runs = []
    for method, noise, seed in [
        ("deeps", 1.0, 2),
        ("dbc", 0.0, 1),
        ("deeps", 1.0, 1),
        ("deeps", 0.5, 1),
        ("deeps-model-only", 1.0, 1),
        ("dbc", 0.5, 1),
        ("dbc", 0.5, 3),
    ]:
        path = tmp_path / f"{method}__noise{noise}__seed{seed}"
        path.mkdir()
        curve = {"grad_norms/deeps_loss": [[100, 1.0], [200, 0.5]], "metric/target": [[100, 0.2]]}
        (path / diagnostics.CURVE_FILE).write_text(json.dumps(curve))
        runs.append({"method": method, "noise": noise, "seed": seed, "steps": None, "path": path})
    cells = diagnostics.diagnostics_cells("sparse-cartpole", runs)
    assert [title for title, _ in cells] == [
        "DBC, σ = 0 (seed 1)",
        "DBC, σ = 0.5 (seeds 1, 3)",
        "DeePS, σ = 0.5 (seed 1)",
        "DeePS, σ = 1 (seeds 1, 2)",
        "DeePS, model only, σ = 1 (seed 1)",
    ]
    assert [r["seed"] for r in cells[3][1]] == [1, 2]
    # the second row of cells has one cell: its two panels drawn, the three places beside it empty
    fig = diagnostics.diagnostics_figure("sparse-cartpole", runs)
    shown = [[ax.axison for ax in fig.axes[row * 4 : row * 4 + 4]] for row in range(4)]
    assert shown == [
        [True] * 4,
        [True] * 4,
        [True, False, False, False],
        [True, False, False, False],
    ]
    top = fig.axes[3]  # the 4th cell's gradient norms: one line per seed
    assert top.get_title() == "DeePS, σ = 1 (seeds 1, 2)" and len(top.lines) == 2
    out = tmp_path / "plot.png"
    diagnostics.plot_diagnostics("sparse-cartpole", runs, out)
    width, height = int.from_bytes(out.read_bytes()[16:20]), int.from_bytes(out.read_bytes()[20:24])
    assert (width, height) == (round(4 * 4.5 * 90), 2 * 6 * 90)
    with Image.open(out) as saved:
        assert saved.mode == "P"
        palette_pixels = np.asarray(saved.convert("RGB"), dtype=float)
    fig = diagnostics.diagnostics_figure("sparse-cartpole", runs)
    fig.set_dpi(90)  # the canvas is drawn at the figure's own dpi; compare at the saved one
    fig.canvas.draw()
    full_colour = np.asarray(fig.canvas.buffer_rgba())[..., :3].astype(float)
    assert full_colour.shape == palette_pixels.shape
    assert np.abs(full_colour - palette_pixels).mean() < 2.0
