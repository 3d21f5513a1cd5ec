"""The report's tables, as Markdown: the paper's layout (mean (std) over seeds), the IQM and
mean with their intervals, the probability of improvement of DeePS, the crossing's success per
unseen layout, each cart-pole run's evaluations, and the code versions of the runs."""

from __future__ import annotations

from collections import Counter
from typing import Optional

import numpy as np

from bench.claims import OPTIMAL_RETURN
from bench.experiments import METHODS
from bench.runs import final_scores
from bench.stats import iqm_and_mean, normalized, probability_of_improvement


def metric_columns(experiment: str) -> list[tuple[str, str, str]]:
    """(column label, summary metric, TensorBoard tag) of the experiment's table."""
    if experiment == "crossing":
        return [
            ("Train", "final_train_return", "charts/train_return"),
            ("Test", "final_test_return", "eval/test_return"),
            ("Unseen 32", "final_unseen_return", "eval/unseen_return"),
            ("Unseen 32 greedy", "final_unseen_return_greedy", "eval/unseen_return_greedy"),
        ]
    return [("Return", "final_eval_return", "eval/episodic_return")]


def table_columns(experiment: str, runs: list[dict]) -> list[tuple[str, str, Optional[float]]]:
    """(label, summary metric, noise level) of each column of the experiment's tables: one per
    noise level that has runs, or crossing's train / test columns."""
    noises = sorted({r["noise"] for r in runs if r["noise"] is not None})
    if noises:
        return [(f"sigma = {n}", "final_eval_return", n) for n in noises]
    return [(label, metric, None) for label, metric, _ in metric_columns(experiment)]


def format_table(experiment: str, runs: list[dict]) -> str:
    """The paper's layout: one row per method, a column per noise level (or train/test)."""
    methods = [m for m in METHODS[experiment] if any(r["method"] == m for r in runs)]
    columns = table_columns(experiment, runs)
    cells = {
        (m, c): final_scores(runs, m, metric, noise)
        for m in methods
        for c, (_, metric, noise) in enumerate(columns)
    }
    best = {
        c: max((cells[m, c].mean() for m in methods if len(cells[m, c])), default=None)
        for c in range(len(columns))
    }
    lines = [
        "| method | " + " | ".join(label for label, _, _ in columns) + " | seeds | steps/s |",
        "|---|" + "---|" * (len(columns) + 2),
    ]
    for m in methods:
        row = []
        for c in range(len(columns)):
            v = cells[m, c]
            if not len(v):
                row.append("–")
                continue
            text = (
                f"{v.mean():.3f} ({v.std():.3f})"
                if experiment == "crossing"
                else f"{v.mean():.1f} ({v.std():.1f})"
            )
            row.append(f"**{text}**" if np.isclose(v.mean(), best[c]) else text)
        # runs per column, in the columns' order; one number where every column has as many
        counts = [str(len(cells[m, c])) for c in range(len(columns))]
        seeds = counts[:1] if len(set(counts)) == 1 else counts
        mine = [r["summary"] for r in runs if r["method"] == m]
        # a diverged run's steps/s is of a shorter run: its initial burst weighs more
        sps = np.mean([s["sps"] for s in mine if not s.get("diverged")] or [s["sps"] for s in mine])
        label = METHODS[experiment][m][0]
        lines.append(f"| {label} | " + " | ".join(row) + f" | {'/'.join(seeds)} | {sps:.0f} |")
    return "\n".join(lines)


def format_interval(point: float, low: float, high: float, digits: int = 3) -> str:
    return f"{point:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"


def format_statistics(experiment: str, runs: list[dict]) -> str:
    """IQM and mean of the normalized final scores with 95% intervals, per method and column
    (and over all noise levels), and the number of runs of each column."""
    columns = table_columns(experiment, runs)
    pooled = experiment != "crossing"  # noise levels are tasks to pool; train and test are not
    labels = [label for label, _, _ in columns] + (["all sigma"] if pooled else [])
    header = [
        "| method | " + " | ".join(labels) + " | runs |",
        "|---|" + "---|" * (len(labels) + 1),
    ]
    tables = {"IQM": list(header), "Mean": list(header)}
    for m in METHODS[experiment]:
        scores = [
            normalized(experiment, final_scores(runs, m, metric, n)) for _, metric, n in columns
        ]
        filled = [c for c, s in enumerate(scores) if len(s)]
        if not filled:
            continue
        iqms, means = iqm_and_mean([scores[c] for c in filled])
        counts = "/".join(str(len(s)) for s in scores)
        for name, estimates in (("IQM", iqms), ("Mean", means)):
            cells = ["–"] * len(labels)
            for j, c in enumerate(filled):
                cells[c] = format_interval(*estimates[:, j])
            if pooled:
                cells[-1] = format_interval(*estimates[:, -1])
            tables[name].append(
                f"| {METHODS[experiment][m][0]} | " + " | ".join(cells) + f" | {counts} |"
            )
    return "\n\n".join(f"{name}:\n\n" + "\n".join(lines) for name, lines in tables.items())


def improvement_scores(experiment: str) -> list[tuple[str, str, str]]:
    """(label, summary metric, what it is scored on) of the scores the probability of
    improvement compares; cart-pole's are scored per noise level (named where tabulated)."""
    if experiment == "crossing":
        return [
            ("Test", "final_test_return", "the 3 test layouts"),
            ("Unseen 32", "final_unseen_return", "the 32 unseen layouts"),
        ]
    return [("Return", "final_eval_return", "")]


def deeps_counterpart(experiment: str, method: str) -> str:
    """The DeePS arm a method is compared with: the one on the same task, so a method with 32
    noise dimensions meets DeePS with 32 (where the experiment has it), not DeePS with 8."""
    if method.endswith("-32d") and "deeps-32d" in METHODS[experiment]:
        return "deeps-32d"
    return "deeps"


def format_improvement(experiment: str, runs: list[dict]) -> str:
    """Probability of improvement of DeePS over each other method, with its 95% interval:
    cart-pole over the noise levels where both have runs, crossing per score column."""
    lines = [
        "| X | score | tasks | runs of DeePS / X | P(DeePS > X) | 95% CI |",
        "|---|---|---|---|---|---|",
    ]
    noises = sorted({r["noise"] for r in runs}, key=lambda n: -1.0 if n is None else n)
    for m in METHODS[experiment]:
        deeps_arm = deeps_counterpart(experiment, m)
        if m == deeps_arm:
            continue
        for label, metric, layouts in improvement_scores(experiment):
            deeps = {n: final_scores(runs, deeps_arm, metric, n) for n in noises}
            other = {n: final_scores(runs, m, metric, n) for n in noises}
            tasks = [n for n in noises if len(deeps[n]) and len(other[n])]
            if not tasks:
                continue
            x_tasks, y_tasks = [deeps[n] for n in tasks], [other[n] for n in tasks]
            point, low, high = probability_of_improvement(x_tasks, y_tasks)
            task_names = layouts if tasks == [None] else "sigma " + ", ".join(map(str, tasks))
            runs_xy = f"{sum(map(len, x_tasks))} / {sum(map(len, y_tasks))}"
            lines.append(
                f"| {METHODS[experiment][m][0]} | {label} | {task_names} | {runs_xy} | "
                f"{point:.2f} | [{low:.2f}, {high:.2f}] |"
            )
    return (
        "\n".join(lines) if len(lines) > 2 else "No setting has runs of DeePS and another method."
    )


PAPER_TEST_LAYOUTS = ("12", "13", "14")  # envs.TEST_LAYOUTS, as summary.json's keys


def format_layout_success(runs: list[dict]) -> str:
    """Success rate (return > 0) per unseen crossing layout and method at the end of the runs:
    sampled actions (mean over episodes and seeds) / greedy (fraction of seeds)."""
    runs = [r for r in runs if "unseen_layout_success" in r["summary"]]
    methods = [m for m in METHODS["crossing"] if any(r["method"] == m for r in runs)]
    if not methods:
        return "No run has the unseen-layout evaluation."
    layouts = list(runs[0]["summary"]["unseen_layout_success"])
    lines = [
        "| layout | " + " | ".join(METHODS["crossing"][m][0] for m in methods) + " |",
        "|---|" + "---|" * len(methods),
    ]
    for k in layouts:
        cells = []
        for m in methods:
            mine = [r["summary"] for r in runs if r["method"] == m]
            sampled = np.mean([s["unseen_layout_success"][k] for s in mine])
            greedy = np.mean([s["unseen_layout_success_greedy"][k] for s in mine])
            cells.append(f"{sampled:.2f} / {greedy:.2f}")
        test = " (test)" if k in PAPER_TEST_LAYOUTS else ""
        lines.append(f"| {k}{test} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def format_runs(experiment: str, runs: list[dict]) -> str:
    """One row per cart-pole run: final return, the best evaluation and its step, and the first
    evaluation at or above OPTIMAL_RETURN (190), so that a run that learned and then collapsed
    reads apart from one that never learned."""
    order = list(METHODS[experiment])
    rows = [
        f"| method | sigma | seed | final | best (step) | first ≥ {OPTIMAL_RETURN:g} |",
        "|---|---|---|---|---|---|",
    ]
    for r in sorted(runs, key=lambda r: (order.index(r["method"]), r["noise"], r["seed"])):
        curve = r["summary"]["eval_curve"]
        best_step, best = max(curve, key=lambda point: (point[1], -point[0]))
        first = next((f"{step:,}" for step, value in curve if value >= OPTIMAL_RETURN), "never")
        final = r["summary"]["metrics"]["final_eval_return"]
        rows.append(
            f"| {METHODS[experiment][r['method']][0]} | {r['noise']:g} | {r['seed']} | "
            f"{final:.1f} | {best:.1f} ({best_step:,}) | {first} |"
        )
    return "\n".join(rows)


def format_code_versions(runs: list[dict]) -> str:
    """Which commits produced the runs (summary.json's code_version), so that a table that mixes
    code versions says so."""
    counts = Counter(r["summary"].get("code_version") or "not recorded" for r in runs)
    listed = ", ".join(
        f"{v if v == 'not recorded' else f'`{v}`'} ({n} run{'s' * (n > 1)})"
        for v, n in sorted(counts.items(), key=lambda item: (-item[1], item[0]))
    )
    return f"Code versions (git commit of each run): {listed}."
