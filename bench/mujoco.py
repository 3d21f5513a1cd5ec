"""`report --experiment mujoco-distractors`: results/mujoco-distractors.md and its curves.

MuJoCo returns have no maximum to normalize by, so every statistic stays within one task, in
the task's own return: per task and setting the mean (std), the IQM and mean with 95%
stratified-bootstrap intervals, the drop from no distractors to 32 dimensions per method, and
the probability of improvement of DeePS over each method in the same task and setting (free of
the return's scale)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bench import stats
from bench.experiments import MUJOCO_TASKS
from bench.plots import BAND, draw_cell, finish, method_styles
from bench.runs import final_scores, known_code, load_runs
from bench.tables import format_code_versions, format_interval, why_degenerate

EXPERIMENT = "mujoco-distractors"
BASES = ("sac", "dbc", "deeps", "deeps-model-only")  # in the table's order
SETTINGS = (("", "no distractors"), ("-32d", "32 dims"))
LABELS = {"sac": "SAC", "dbc": "DBC", "deeps": "DeePS", "deeps-model-only": "DeePS, model only"}
METRIC, CURVE = "final_eval_return", "eval/episodic_return"
GRID_SEEDS = 5  # seeds per cell of the grid in results/README.md
ONE_RUN = "(one run: no interval)"


def task_of(method: str) -> str:
    """`deeps-model-only-halfcheetah-32d` -> `halfcheetah`."""
    return method.removesuffix("-32d").rsplit("-", 1)[1]


def cell(runs: list[dict], base: str, task: str, setting: str) -> np.ndarray:
    """The final evaluation returns of one (method, task, setting)."""
    return final_scores(runs, f"{base}-{task}{setting}", METRIC, 1.0)


def mean_std(scores: np.ndarray) -> str:
    if not len(scores):
        return "–"
    std = f" ({scores.std(ddof=1):.0f})" if len(scores) > 1 else ""
    return f"{scores.mean():.0f}{std}"


def format_scores(runs: list[dict], task: str) -> str:
    """Mean (std) per method and setting, and the drop from no distractors to 32 dimensions
    (difference of the means, with its 95% interval) and as a share of the first."""
    lines = [
        "| method | no distractors | 32 dims | runs | drop, 0 -> 32 dims [95% CI] | drop, % |",
        "|---|---|---|---|---|---|",
    ]
    for base in BASES:
        clean, noisy = (cell(runs, base, task, s) for s, _ in SETTINGS)
        if not len(clean) and not len(noisy):
            continue
        drop, share = "–", "–"
        if len(clean) and len(noisy):
            point = clean.mean() - noisy.mean()
            if len(clean) == len(noisy) == 1:
                drop = f"{point:.0f} (one run each: no interval)"
            else:
                _, low, high = (
                    v[0]
                    for v in stats.stratified_bootstrap(
                        [clean, noisy], lambda a, b: np.array([a.mean() - b.mean()])
                    )
                )
                drop = format_interval(point, low, high, digits=0)
            share = f"{100 * point / abs(clean.mean()):.0f}%" if clean.mean() else "–"
        lines.append(
            f"| {LABELS[base]} | {mean_std(clean)} | {mean_std(noisy)} | {len(clean)}/{len(noisy)} "
            f"| {drop} | {share} |"
        )
    return "\n".join(lines)


def format_iqm(runs: list[dict], task: str) -> str:
    """IQM and mean per method and setting with 95% intervals, in the task's return; an IQM of
    fewer than MIN_RUNS_FOR_IQM runs is the mean, and marked so."""
    lines = ["| method | setting | runs | IQM [95% CI] | mean [95% CI] |", "|---|---|---|---|---|"]
    for base in BASES:
        for setting, name in SETTINGS:
            scores = cell(runs, base, task, setting)
            if not len(scores):
                continue
            if len(scores) == 1:  # a bootstrap of one run is that run: no interval to give
                iqm = mean = f"{scores[0]:.0f} {ONE_RUN}"
            else:
                iqms, means = stats.iqm_and_mean([scores])
                iqm = format_interval(*iqms[:, 0], digits=0)
                mean = format_interval(*means[:, 0], digits=0)
            if 1 < len(scores) < stats.MIN_RUNS_FOR_IQM:
                iqm += " (mean)"
            lines.append(f"| {LABELS[base]} | {name} | {len(scores)} | {iqm} | {mean} |")
    return "\n".join(lines)


def format_improvement(runs: list[dict], task: str) -> str:
    """P(DeePS > X) for each other method X, task and setting, with its 95% interval."""
    lines = [
        "| X | setting | runs of DeePS / X | P(DeePS > X) | 95% CI | note |",
        "|---|---|---|---|---|---|",
    ]
    for base in BASES:
        if base == "deeps":
            continue
        for setting, name in SETTINGS:
            deeps, other = cell(runs, "deeps", task, setting), cell(runs, base, task, setting)
            if not len(deeps) or not len(other):
                continue
            point, low, high = stats.probability_of_improvement([deeps], [other])
            note = why_degenerate([deeps], [other], [name]) if low == high else ""
            lines.append(
                f"| {LABELS[base]} | {name} | {len(deeps)} / {len(other)} | {point:.2f} "
                f"| [{low:.2f}, {high:.2f}] | {note} |"
            )
    return (
        "\n".join(lines) if len(lines) > 2 else "No setting has runs of DeePS and another method."
    )


def plot_mujoco_curves(runs: list[dict], tasks: list[str], out_png: Path) -> None:
    """Mean evaluation curve per method with its 95% Student-t band, a panel per task and
    setting, one colour per method family and one line style per variant."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [(task, setting, name) for task in tasks for setting, name in SETTINGS]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.6), squeeze=False)
    styles = method_styles(EXPERIMENT, list(BASES))
    legend: dict[str, object] = {}
    for ax, (task, setting, name) in zip(axes[0], panels):
        for base in styles:
            chosen = [r for r in runs if r["method"] == f"{base}-{task}{setting}"]
            line = draw_cell(ax, chosen, CURVE, LABELS[base], styles[base])
            if line is not None:
                legend.setdefault(base, line)
        ax.set_title(f"{MUJOCO_TASKS[task][1]}, {name}")
        ax.set_xlabel("environment steps")
        ax.set_ylabel("evaluation return")
    finish(fig, [legend[b] for b in BASES if b in legend], f"lines: mean over seeds; {BAND}")
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=120)
    plt.close(fig)


def write_mujoco_report(root: str = "bench_runs", out_dir: str = "results") -> Path:
    """results/mujoco-distractors.md and .png from the finished full-length runs."""
    found = [r for r in load_runs(EXPERIMENT, root) if r["steps"] is None]
    runs = [r for r in found if known_code(r)]
    if not runs:
        raise SystemExit(
            f"error: no finished runs with a clean code version under {Path(root) / EXPERIMENT}"
        )
    tasks = [t for t in MUJOCO_TASKS if any(task_of(r["method"]) == t for r in runs)]
    out_md = Path(out_dir) / f"{EXPERIMENT}.md"
    out_png = out_md.with_suffix(".png")
    plot_mujoco_curves(runs, tasks, out_png)
    steps = sorted({r["summary"]["args"]["total_timesteps"] for r in runs})
    left_out = sorted(r["path"].name for r in found if not known_code(r))
    diverged = sorted(r["path"].name for r in runs if r["summary"].get("diverged"))
    sections = [
        f"# {EXPERIMENT}: results",
        f"{len(runs)} finished run{'s' * (len(runs) != 1)} under `{Path(root) / EXPERIMENT}`, "
        f"{'/'.join(map(str, steps))} environment steps each (short of the usual 1,000,000: "
        "see results/README.md). Score: the final evaluation's mean return over 10 episodes "
        "with the deterministic action, in the task's own return (no maximum to normalize by, "
        "so nothing is pooled over tasks). 32 dims: 32 N(0, 1) distractor dimensions appended "
        "to the state. Intervals: 95% stratified bootstrap (rliable, percentile method, "
        f"{stats.BOOTSTRAP_REPS} resamples of the runs within each cell, seed "
        f"{stats.BOOTSTRAP_SEED}). The grid has {GRID_SEEDS} seeds per (method, task, "
        "setting); a cell with fewer runs (the `runs` columns) is a first look, not a result.",
        format_code_versions(runs),
        f"Left out (no clean code version): {', '.join(left_out) or 'none'}. Diverged (a loss "
        f"became NaN or infinite; scored at the last evaluation): {', '.join(diverged) or 'none'}.",
        f"![curves]({out_png.name})",
    ]
    for task in tasks:
        sections += [
            f"## {MUJOCO_TASKS[task][1]}",
            "Mean (sample std, ddof = 1) over seeds, and the drop from no distractors to 32 "
            "dimensions (difference of the means with its 95% interval; as a share of the mean "
            "without):",
            format_scores(runs, task),
            f"IQM and mean (an IQM of fewer than {stats.MIN_RUNS_FOR_IQM} runs is the mean, "
            "marked (mean)):",
            format_iqm(runs, task),
            "Probability of improvement of DeePS over each method in the same setting: the "
            "chance that a DeePS run scores higher than a run of X, ties counting half:",
            format_improvement(runs, task),
        ]
    out_md.parent.mkdir(parents=True, exist_ok=True)
    out_md.write_text("\n\n".join(sections) + "\n")
    print(f"wrote {out_md} and {out_png}")
    return out_md
