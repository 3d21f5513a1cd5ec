"""The report's figures: the performance profile, the mean evaluation curves with 95% bands,
and a frontier's return against the noise sigma. Each plotting function writes a PNG."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bench.experiments import METHODS
from bench.runs import final_scores, run_curve
from bench.stats import normalized, performance_profile
from bench.tables import metric_columns

# One colour per method family, one line style per variant (the same variant in every family
# and on every page); unknown variants take the extra styles in order.
FAMILIES = {
    "sac": ("SAC", "tab:blue"),
    "dbc": ("DBC", "tab:orange"),
    "ppo": ("PPO", "tab:purple"),
    "rapid": ("RAPID", "tab:brown"),
    "deeps": ("DeePS", "tab:green"),  # last: drawn on top
}
VARIANT_STYLES = {  # variant -> (matplotlib linestyle, its name in a caption)
    "": ("-", "solid"),
    "-alpha1": ("--", "dashed"),
    "-32d": (":", "dotted"),
    "-alpha1-32d": ("-.", "dash-dotted"),
    "-model-only": ((0, (5, 1, 1, 1)), "dense dash-dotted"),
    "-polyak": ((0, (1, 1)), "densely dotted"),
    "-observed": ((0, (8, 2, 2, 2)), "long dash-dotted"),
    "-ir": ((0, (3, 1, 1, 1, 1, 1)), "dash-dot-dotted"),
    "-none": ((0, (6, 3)), "long dashed"),
    "-normalize": ((0, (2, 2, 6, 2)), "short-long dashed"),
    "-normalize-ir": ((0, (4, 1, 4, 1, 1, 1)), "dash-dash-dotted"),
    "-standard": ((0, (3, 3)), "evenly dashed"),
    "-standard-32d": ((0, (1, 2)), "loosely dotted"),
    "-model-only-alpha1": ((0, (5, 2, 1, 2)), "loose dash-dotted"),
    # sac-alpha1 with one standard value at a time (noise-frontier, sigma = 2)
    "-alpha1-batch256": ((0, (10, 3)), "very long dashed"),
    "-alpha1-policy-lr3e-4": ((0, (1, 3)), "sparsely dotted"),
    "-alpha1-starts5000": ((0, (10, 2, 2, 2)), "very long dash-dotted"),
    "-alpha1-no-burst": ((0, (2, 1)), "densely dashed"),
    "-alpha1-targets1": ((0, (6, 2, 1, 2, 1, 2)), "long dash-dot-dotted"),
    "-alpha1-log-std-min-5": ((0, (4, 4, 1, 4)), "sparse dash-dotted"),
}
EXTRA_STYLES = [((0, (7, 1)), "long dashes"), ((0, (2, 4)), "sparse dashes")]
BAND = "shaded: 95% Student-t interval of that mean"


def family(method: str) -> str:
    return method.split("-")[0]


def variant(method: str) -> str:
    return method[len(family(method)) :]


def method_styles(experiment: str, methods: list[str]) -> dict[str, dict]:
    """matplotlib keywords (color, linestyle, linewidth, zorder) per method: the family's
    colour, the variant's style, DeePS above the others, and lines drawn earlier wider, so that a
    line drawn over another leaves it showing at its edges."""
    return {
        m: {k: v for k, v in style.items() if k != "style name"}
        for m, style in _styles(methods).items()
    }


def _styles(methods: list[str]) -> dict[str, dict]:
    extra = iter(EXTRA_STYLES * len(methods))
    unknown = {
        v: next(extra) for v in dict.fromkeys(map(variant, methods)) if v not in VARIANT_STYLES
    }
    order = sorted(methods, key=lambda m: (list(FAMILIES).index(family(m)), variant(m) != ""))
    styles = {}
    for k, m in enumerate(order):
        linestyle, name = VARIANT_STYLES.get(variant(m)) or unknown[variant(m)]
        styles[m] = {
            "color": FAMILIES[family(m)][1],
            "linestyle": linestyle,
            "linewidth": max(1.2, 3.0 - 0.35 * k),
            "zorder": 2 + k,
            "style name": name,
        }
    return styles


def style_caption(experiment: str, methods: list[str]) -> str:
    """The figures' key in words: which colour is which family, which style which variant."""
    families = [f for f in FAMILIES if any(family(m) == f for m in methods)]
    colours = ", ".join(f"{FAMILIES[f][0]} {FAMILIES[f][1].removeprefix('tab:')}" for f in families)
    styles = _styles(methods)
    variants: dict[str, str] = {}
    for m in methods:
        label, name = METHODS[experiment][m][0], FAMILIES[family(m)][0]
        what = label[len(name) :].lstrip(", ").strip() or "the method as the paper runs it"
        variants.setdefault(styles[m]["style name"], what)
    lines = "; ".join(f"{style}: {what}" for style, what in variants.items())
    on_top = " DeePS is drawn last, over the other lines." if "deeps" in families else ""
    return f"Colour: the method family ({colours}); line style: the variant ({lines}).{on_top}"


def profile_panels(experiment: str, runs: list[dict]) -> tuple[str, list[list]]:
    """The score and the settings of each panel of the performance profile: one panel over every
    setting where every method with runs covers the same settings, else one panel per setting
    (the methods with runs there); crossing: its Test column."""
    metric = "final_test_return" if experiment == "crossing" else "final_eval_return"
    noises = {r["noise"] for r in runs}
    levels = {
        m: {n for n in noises if len(final_scores(runs, m, metric, n))} for m in METHODS[experiment]
    }
    covered = [own for own in levels.values() if own]
    if not covered:
        return metric, []
    if all(own == covered[0] for own in covered):
        return metric, [sorted(covered[0], key=lambda n: -1.0 if n is None else n)]
    return metric, [[n] for n in sorted(set().union(*covered))]


def plot_profile(experiment: str, runs: list[dict], out_png: Path):
    """Performance profile: per method, the fraction of runs whose normalized final score
    exceeds tau (each setting weighted equally), with a 95% stratified-bootstrap band, one panel
    per profile_panels entry and one legend for the figure. Returns the (closed) figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from rliable import plot_utils

    metric, panels = profile_panels(experiment, runs)
    taus = np.linspace(0.0, 1.0, 101)
    shown = [
        m
        for m in METHODS[experiment]
        if any(len(final_scores(runs, m, metric, n)) for n in noises_of(runs))
    ]
    styles = method_styles(experiment, shown)
    fig, axes = plt.subplots(
        1, max(len(panels), 1), figsize=(4.6 * max(len(panels), 1), 3.6), squeeze=False
    )
    handles: dict[str, object] = {}
    for ax, settings in zip(axes[0], panels):
        here = [m for m in styles if all(len(final_scores(runs, m, metric, n)) for n in settings)]
        profiles, bands = {}, {}
        for m in here:
            tasks = [normalized(experiment, final_scores(runs, m, metric, n)) for n in settings]
            label = METHODS[experiment][m][0]
            profile, low, high = performance_profile(tasks, taus)
            profiles[label], bands[label] = profile, (low, high)
        labels = {METHODS[experiment][m][0]: m for m in here}
        plot_utils.plot_performance_profiles(
            profiles,
            taus,
            performance_profile_cis=bands,
            ax=ax,
            colors={lab: styles[m]["color"] for lab, m in labels.items()},
            linestyles={lab: styles[m]["linestyle"] for lab, m in labels.items()},
            xlabel=r"normalized score $\tau$",
            ylabel=r"fraction of runs with score $> \tau$",
            labelsize="medium",
            ticklabelsize="medium",
        )
        for line in ax.get_lines():
            m = labels.get(line.get_label())
            if m is not None:
                line.set_linewidth(styles[m]["linewidth"])
                line.set_zorder(styles[m]["zorder"])
                handles.setdefault(m, line)
        ax.set_title(
            "test return"
            if experiment == "crossing"
            else "sigma = " + ", ".join(map(str, settings))
        )
    finish(
        fig, [handles[m] for m in styles if m in handles], "shaded: 95% stratified-bootstrap band"
    )
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=120)
    plt.close(fig)
    return fig


def noises_of(runs: list[dict]) -> list:
    return sorted({r["noise"] for r in runs}, key=lambda n: -1.0 if n is None else n)


def finish(fig, handles: list, band: str) -> None:
    """One legend for the whole figure, under its panels, and the band's meaning above them."""
    columns = min(len(handles), 4) or 1
    rows = -(-len(handles) // columns)
    if handles:
        fig.legend(
            handles,
            [h.get_label() for h in handles],
            loc="lower center",
            ncol=columns,
            fontsize=8,
            frameon=False,
        )
    fig.suptitle(band, fontsize=9)
    height = fig.get_size_inches()[1]
    fig.tight_layout(rect=(0, min(0.45, (0.25 * rows + 0.1) / height), 1, 0.95))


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


def draw_cell(ax, cell: list[dict], tag: str, label: str, style: dict):
    """The mean curve of a cell's runs (cell_curves) with its 95% Student-t band (none for a
    single run); returns the line, or None where no run has the curve."""
    from scipy import stats

    curves = [(*run_curve(r, tag), bool(r["summary"].get("diverged"))) for r in cell]
    curves = [c for c in curves if len(c[0])]
    if not curves:
        return None
    steps, values = cell_curves(curves)
    mean = values.mean(axis=0)
    (line,) = ax.plot(steps, mean, label=label, **style)
    if len(values) > 1:
        half = stats.t.ppf(0.975, len(values) - 1) * values.std(axis=0, ddof=1)
        half /= np.sqrt(len(values))
        ax.fill_between(steps, mean - half, mean + half, color=style["color"], alpha=0.12, lw=0)
    return line


def plot_curves(experiment: str, runs: list[dict], out_png: Path):
    """Mean evaluation curve per method with a 95% Student-t confidence band, one panel per
    setting, in method_styles' colour and style (the same in every panel), and one legend for
    the figure. Returns the (closed) figure, for inspection."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    noises = sorted({r["noise"] for r in runs if r["noise"] is not None})
    panels = [(f"sigma = {n}", n, metric_columns(experiment)[0][2]) for n in noises]
    if not noises:
        panels = [(label, None, tag) for label, _, tag in metric_columns(experiment)]
    # at least two panels wide: the legend's four columns fit under one panel
    width = 4.2 * max(len(panels), 2)
    fig, axes = plt.subplots(1, len(panels), figsize=(width, 3.6), squeeze=False)
    styles = method_styles(
        experiment, [m for m in METHODS[experiment] if any(r["method"] == m for r in runs)]
    )
    legend: dict[str, object] = {}
    for ax, (title, noise, tag) in zip(axes[0], panels):
        for m in styles:  # in drawing order: DeePS last
            cell = [r for r in runs if r["method"] == m and r["noise"] == noise]
            line = draw_cell(ax, cell, tag, METHODS[experiment][m][0], styles[m])
            if line is not None:
                legend.setdefault(m, line)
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
    finish(fig, handles, f"lines: mean over seeds; {BAND}")
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=120)
    plt.close(fig)
    return fig


def plot_frontier(experiment: str, runs: list[dict], out_png: Path):
    """Final evaluation return against the noise sigma, one line per method (mean and each seed's
    run), with the mean best evaluation as a thin line of the same style; the 32-dimension
    methods are single points (squares) at their sigma. Returns the (closed) figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.0, 4.4))
    styles = method_styles(
        experiment, [m for m in METHODS[experiment] if any(r["method"] == m for r in runs)]
    )
    handles = {}
    for m, style in styles.items():
        mine = [r for r in runs if r["method"] == m]
        noises = sorted({r["noise"] for r in mine})
        by_noise = [[r for r in mine if r["noise"] == n] for n in noises]
        finals = [[r["summary"]["metrics"]["final_eval_return"] for r in rs] for rs in by_noise]
        bests = [[max(v for _, v in r["summary"]["eval_curve"]) for r in rs] for rs in by_noise]
        marker = "s" if m.endswith("-32d") else "o"
        (handles[m],) = ax.plot(
            noises,
            [np.mean(f) for f in finals],
            marker=marker,
            label=METHODS[experiment][m][0],
            **style,
        )
        # The best evaluation beside the final one: a run that learned and then collapsed
        # reads apart from one that never learned.
        ax.plot(
            noises, [np.mean(b) for b in bests], color=style["color"], ls=style["linestyle"],
            lw=0.8, alpha=0.5, zorder=style["zorder"],
        )  # fmt: skip
        for n, f in zip(noises, finals):
            ax.scatter([n] * len(f), f, color=style["color"], alpha=0.3, s=12, marker=marker)
    ax.set_xscale("log", base=2)
    ax.set_xlabel("noise sigma (8 noise dimensions; squares: 32)")
    ax.set_ylabel("final evaluation return")
    ax.set_ylim(0, 205)
    finish(
        fig,
        [handles[m] for m in METHODS[experiment] if m in handles],
        "thick: mean final return; thin: mean best evaluation; dots: each seed's final return",
    )
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=120)
    plt.close(fig)
    return fig
