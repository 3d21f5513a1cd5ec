"""`diagnostics`: the metric's diagnostics of the DBC and DeePS runs, what each loss term pulls
on the encoder and the learned distance against its target over training, as
results/<experiment>-metric.md and .png; each run's curve is saved beside its summary.json."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import numpy as np

from bench.experiments import METHODS
from bench.runs import known_code, load_runs
from bench.tables import format_code_versions

DIAGNOSTIC_PREFIXES = ("grad_norms/", "metric/")
# Kept in the saved curve too (not plotted): the SAC family's temperature and the encoder's
# output norm, which the results quote.
TRAINING_TAGS = ("losses/alpha", "charts/latent_norm")
CURVE_FILE = "diagnostics_curve.json"


def diagnostics_curve(run_path: Path, points: int = 100) -> dict[str, list[list[float]]]:
    """Each diagnostic tag (and TRAINING_TAGS) of a run's event file as at most `points` [step,
    median] pairs: the median of consecutive logged values, so a curve fits in a small file
    beside summary.json."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_path), size_guidance={"scalars": 0})
    acc.Reload()
    curves = {}
    for tag in acc.Tags()["scalars"]:
        if not tag.startswith(DIAGNOSTIC_PREFIXES) and tag not in TRAINING_TAGS:
            continue
        events = acc.Scalars(tag)
        chunks = np.array_split(np.arange(len(events)), min(points, len(events)))
        curves[tag] = [
            [events[c[-1]].step, float(np.median([events[i].value for i in c]))] for c in chunks
        ]
    return curves


def load_diagnostics_curve(run: dict) -> dict[str, np.ndarray]:
    """The run's diagnostics curve: from its event file (and saved beside summary.json), or
    from the saved file where no event file is left."""
    path = run["path"] / CURVE_FILE
    if list(run["path"].glob("events.out.tfevents.*")):
        curves = diagnostics_curve(run["path"])
        if curves:
            path.write_text(json.dumps(curves))
    if not path.exists():
        return {}
    return {tag: np.array(points) for tag, points in json.loads(path.read_text()).items()}


def format_diagnostics(runs: list[dict]) -> str:
    """Per run, the second-half medians that summary.json keeps: each term's gradient norm on the
    encoder, the metric's over the forward model's, the learned distance against its target, and
    the next states' distance as the forward model predicts it over the observed one (DeePS)."""
    lines = [
        "| run | metric grad | model grad | RL grad | metric / model | learned distance "
        "| target | policy or reward distance | embedding std | predicted / observed next |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for run in runs:
        d = run["summary"].get("diagnostics", {})
        metric_grad = d.get("grad_norms/deeps_loss", d.get("grad_norms/bisim_loss"))
        model_grad = d.get("grad_norms/transition_loss")
        distance = d.get("metric/policy_distance", d.get("metric/reward_distance"))
        ratio = metric_grad / model_grad if metric_grad is not None and model_grad else None
        predicted = d.get("metric/predicted_next_distance")
        observed = d.get("metric/observed_next_distance")
        next_ratio = predicted / observed if predicted is not None and observed else None
        cells = [
            metric_grad,
            model_grad,
            d.get("grad_norms/rl_loss"),
            ratio,
            d.get("metric/learned_distance"),
            d.get("metric/target"),
            distance,
            d.get("metric/embedding_std"),
            next_ratio,
        ]
        text = ["–" if v is None else f"{v:.3g}" for v in cells]
        lines.append(f"| {run['path'].name} | " + " | ".join(text) + " |")
    return "\n".join(lines)


def diagnostics_cells(experiment: str, runs: list[dict]) -> list[tuple[str, list[dict]]]:
    """The runs grouped by (method, noise) in the tables' order, each group's title and its runs
    by seed."""
    cells = []
    for method, (label, _, _) in METHODS[experiment].items():
        points = {(r["noise"], r.get("steps")) for r in runs if r["method"] == method}
        for noise, steps in sorted(points, key=lambda p: (p[0] or 0.0, p[1] or 0)):
            group = [
                r
                for r in runs
                if (r["method"], r["noise"], r.get("steps")) == (method, noise, steps)
            ]
            group.sort(key=lambda r: r["seed"] or 0)
            title = label if noise is None else f"{label}, σ = {noise:g}"
            title += f", {steps:,} steps" if steps else ""
            seeds = ", ".join(str(r["seed"]) for r in group)
            cells.append((f"{title} (seed{'s' if len(group) > 1 else ''} {seeds})", group))
    return cells


DIAGNOSTICS_COLUMNS = 4  # cells per row of the diagnostics plot
DIAGNOSTICS_DPI = 90


def diagnostics_figure(experiment: str, runs: list[dict], curves: Optional[dict] = None):
    """One cell per (method, noise), DIAGNOSTICS_COLUMNS to a row: gradient norms per term (log
    scale) above, learned distance, target, policy or reward distance and embedding spread
    below, over training; one line per seed, one colour per quantity. curves: each run's
    load_diagnostics_curve by its path, if already read."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = diagnostics_cells(experiment, runs)
    curves = curves or {r["path"]: load_diagnostics_curve(r) for r in runs}
    tags = sorted({tag for curve in curves.values() for tag in curve})
    tags = [tag for tag in tags if tag.startswith(DIAGNOSTIC_PREFIXES)]
    colours = {tag: f"C{i % 10}" for i, tag in enumerate(tags)}
    columns = min(DIAGNOSTICS_COLUMNS, len(cells))
    rows = -(-len(cells) // columns)
    fig, axes = plt.subplots(2 * rows, columns, figsize=(4.5 * columns, 6 * rows), squeeze=False)
    for i in range(len(cells), rows * columns):  # the last row's empty places
        row, col = divmod(i, columns)
        axes[2 * row][col].axis("off")
        axes[2 * row + 1][col].axis("off")
    for i, (title, group) in enumerate(cells):
        row, col = divmod(i, columns)
        top, bottom = axes[2 * row][col], axes[2 * row + 1][col]
        for tag in tags:
            ax = top if tag.startswith("grad_norms/") else bottom
            for k, run in enumerate(r for r in group if tag in curves[r["path"]]):
                points = curves[run["path"]][tag]
                label = tag.split("/", 1)[1] if k == 0 else None
                ax.plot(points[:, 0], points[:, 1], color=colours[tag], label=label, linewidth=0.8)
        top.set_yscale("log")
        top.set_title(title, fontsize=8)
        top.set_ylabel("gradient norm on the encoder")
        bottom.set_ylabel("batch mean")
        bottom.set_xlabel("environment steps")
        for ax in (top, bottom):
            if ax.lines:
                ax.legend(fontsize=6)
    fig.tight_layout()
    return fig


def plot_diagnostics(
    experiment: str, runs: list[dict], out_png: Path, curves: Optional[dict] = None
) -> None:
    """diagnostics_figure saved to out_png as a 256-colour palette PNG at DIAGNOSTICS_DPI: the
    figure is rewritten with every committed run, and for the sparse cart-pole's 27 cells its
    antialiased lines made 4.4 MB in full colour at 110 dpi, against 1.0 MB this way."""
    import io

    import matplotlib.pyplot as plt
    from PIL import Image  # a dependency of matplotlib

    fig = diagnostics_figure(experiment, runs, curves)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    rendered = io.BytesIO()
    fig.savefig(rendered, format="png", dpi=DIAGNOSTICS_DPI)
    plt.close(fig)
    rendered.seek(0)
    with Image.open(rendered) as image:
        image.convert("RGB").quantize(colors=256).save(out_png, format="PNG", optimize=True)


def write_diagnostics_report(
    experiment: str, root: str = "bench_runs", out_dir: str = "results"
) -> Path:
    """results/<experiment>-metric.md and .png: the diagnostics of every run that has them. Every
    versioned run with an event file (SAC's too) gets its curve saved beside its summary.json."""
    versioned = [r for r in load_runs(experiment, root) if known_code(r)]
    # Read (and saved) once per run, while the event file is there; the plot reuses them.
    curves = {r["path"]: load_diagnostics_curve(r) for r in versioned}
    runs = [r for r in versioned if r["summary"].get("diagnostics")]
    if not runs:
        raise SystemExit(f"error: no run with diagnostics under {Path(root) / experiment}")
    out_md = Path(out_dir) / f"{experiment}-metric.md"
    out_png = out_md.with_suffix(".png")
    plot_diagnostics(experiment, runs, out_png, curves)
    text = "\n\n".join(
        [
            f"# {experiment}: the metric's diagnostics",
            "Medians over the second half of each run (summary.json's `diagnostics`). Gradient "
            "norms are of each loss term as weighted in the total loss, on the encoder's "
            "parameters; the metric is DeePS's or DBC's loss, the model the forward-model loss, "
            "RL the critic (SAC) or PPO loss. Distances are batch means; the embedding std is "
            "the spread of the metric's embedding (psi(phi(s)) for DeePS, phi(s) for DBC) across "
            "the batch, averaged over its dimensions.",
            format_diagnostics(runs),
            format_code_versions(runs),
            f"![diagnostics]({out_png.name})",
        ]
    )
    out_md.write_text(text + "\n")
    print(f"wrote {out_md} and {out_png}")
    return out_md
