"""The report's figures: the performance profile, the mean evaluation curves with 95% bands,
and a frontier's return against the noise sigma. Each plotting function writes a PNG."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bench.experiments import METHODS
from bench.runs import final_scores, run_curve
from bench.stats import normalized, performance_profile
from bench.tables import metric_columns


def profile_settings(experiment: str, runs: list[dict]) -> tuple[str, dict[str, list]]:
    """The score and, per method with runs, the settings of its performance profile: the noise
    levels that every such method has runs at (each method's own where none is common), or
    crossing's Test column."""
    metric = "final_test_return" if experiment == "crossing" else "final_eval_return"
    noises = {r["noise"] for r in runs}
    levels = {
        m: {n for n in noises if len(final_scores(runs, m, metric, n))} for m in METHODS[experiment]
    }
    levels = {m: own for m, own in levels.items() if own}
    common = set.intersection(*levels.values()) if levels else set()
    return metric, {m: sorted(common or own) for m, own in levels.items()}


def plot_profile(experiment: str, runs: list[dict], out_png: Path):
    """Performance profile: per method, the fraction of runs whose normalized final score
    exceeds tau (each setting weighted equally), with a 95% stratified-bootstrap band.
    Returns the (closed) figure, for inspection."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from rliable import plot_utils

    metric, settings = profile_settings(experiment, runs)
    taus = np.linspace(0.0, 1.0, 101)
    profiles, bands, colors = {}, {}, {}
    for i, m in enumerate(METHODS[experiment]):
        if m not in settings:
            continue
        tasks = [normalized(experiment, final_scores(runs, m, metric, n)) for n in settings[m]]
        label = METHODS[experiment][m][0]
        profile, low, high = performance_profile(tasks, taus)
        profiles[label], bands[label] = profile, (low, high)
        colors[label] = f"C{i % 10}"  # the curves' color of the method
    fig, ax = plt.subplots(figsize=(6, 4))
    plot_utils.plot_performance_profiles(
        profiles,
        taus,
        performance_profile_cis=bands,
        ax=ax,
        colors=colors,
        xlabel=r"normalized score $\tau$",
        ylabel=r"fraction of runs with score $> \tau$",
        labelsize="medium",
        ticklabelsize="medium",
    )
    ax.set_title("test return" if experiment == "crossing" else "final evaluation return")
    if profiles:
        ax.legend(fontsize=8)
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=120)
    plt.close(fig)
    return fig


def cell_curves(
    curves: list[tuple[np.ndarray, np.ndarray, bool]],
) -> tuple[np.ndarray, np.ndarray]:
    """The steps that a cell's runs share and each run's values there, from (steps, values,
    diverged) per run. A diverged run's curve ends early: the steps are the other runs', and
    np.interp holds its last value on, the score it counts at (SPEC 1)."""
    grids = [s for s, _, diverged in curves if not diverged] or [curves[0][0]]
    steps = grids[0]
    for s in grids[1:]:
        steps = np.intersect1d(steps, s)
    return steps, np.stack([np.interp(steps, s, v) for s, v, _ in curves])


def plot_curves(experiment: str, runs: list[dict], out_png: Path):
    """Mean evaluation curve per method with a 95% Student-t confidence band, one panel per
    setting. Each method keeps one color in every panel, and one legend lists them all.
    Returns the (closed) figure, for inspection."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy import stats

    noises = sorted({r["noise"] for r in runs if r["noise"] is not None})
    panels = [(f"sigma = {n}", n, metric_columns(experiment)[0][2]) for n in noises]
    if not noises:
        panels = [(label, None, tag) for label, _, tag in metric_columns(experiment)]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.4), squeeze=False)
    # the color follows the method's row in METHODS, not its order within a panel
    colors = {m: f"C{i % 10}" for i, m in enumerate(METHODS[experiment])}
    legend: dict[str, object] = {}
    for ax, (title, noise, tag) in zip(axes[0], panels):
        for m in METHODS[experiment]:
            cell = [r for r in runs if r["method"] == m and r["noise"] == noise]
            curves = [(*run_curve(r, tag), bool(r["summary"].get("diverged"))) for r in cell]
            curves = [c for c in curves if len(c[0])]
            if not curves:
                continue
            steps, values = cell_curves(curves)
            mean = values.mean(axis=0)
            (line,) = ax.plot(steps, mean, color=colors[m], label=METHODS[experiment][m][0])
            legend.setdefault(m, line)
            if len(values) > 1:
                half = (
                    stats.t.ppf(0.975, len(values) - 1)
                    * values.std(axis=0, ddof=1)
                    / np.sqrt(len(values))
                )
                ax.fill_between(steps, mean - half, mean + half, color=colors[m], alpha=0.2)
        ax.set_title(title)
        ax.set_xlabel("environment steps")
        ax.set_ylabel(
            "train return (last 100)" if tag == "charts/train_return" else "evaluation return"
        )
        if experiment != "crossing":
            ax.set_ylim(0, 205)
        else:
            ax.set_ylim(0, 1)
            ax.axvline(1_000_000, color="gray", linestyle=":", linewidth=1)  # DeePS's switch
    handles = [legend[m] for m in METHODS[experiment] if m in legend]  # in the paper's order
    if handles:
        axes[0][0].legend(handles, [h.get_label() for h in handles], fontsize=8)
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=120)
    plt.close(fig)
    return fig


def plot_frontier(experiment: str, runs: list[dict], out_png: Path) -> None:
    """Final evaluation return against the noise sigma, one line per method (mean and each seed's
    run), with the mean best evaluation dashed; the 32-dimension methods are single points at
    their sigma."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    colors = {m: f"C{i % 10}" for i, m in enumerate(METHODS[experiment])}
    for m, (label, _, _) in METHODS[experiment].items():
        mine = [r for r in runs if r["method"] == m]
        if not mine:
            continue
        noises = sorted({r["noise"] for r in mine})
        by_noise = [[r for r in mine if r["noise"] == n] for n in noises]
        finals = [[r["summary"]["metrics"]["final_eval_return"] for r in rs] for rs in by_noise]
        bests = [[max(v for _, v in r["summary"]["eval_curve"]) for r in rs] for rs in by_noise]
        marker = "s" if m.endswith("-32d") else "o"
        ax.plot(noises, [np.mean(f) for f in finals], marker=marker, color=colors[m], label=label)
        # The best evaluation beside the final one: a run that learned and then collapsed
        # reads apart from one that never learned.
        ax.plot(noises, [np.mean(b) for b in bests], ls="--", lw=0.8, color=colors[m], alpha=0.6)
        for n, f in zip(noises, finals):
            ax.scatter([n] * len(f), f, color=colors[m], alpha=0.3, s=12, marker=marker)
    ax.set_xscale("log", base=2)
    ax.set_xlabel("noise sigma (8 noise dimensions; squares: 32)")
    ax.set_ylabel("final evaluation return (dashed: best)")
    ax.set_ylim(0, 205)
    ax.legend(fontsize=7)
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=120)
    plt.close(fig)
