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
from bench.stats import MIN_RUNS_FOR_IQM, iqm_and_mean, normalized, probability_of_improvement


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


def pooled_settings(experiment: str, runs: list[dict]) -> list[float]:
    """The noise levels the over-sigma column aggregates: those where every method with runs
    has some (crossing: none, its columns are not tasks to pool)."""
    if experiment == "crossing":
        return []
    columns = table_columns(experiment, runs)
    covered = [
        {n for _, metric, n in columns if len(final_scores(runs, m, metric, n))}
        for m in METHODS[experiment]
    ]
    covered = [c for c in covered if c]
    return sorted(set.intersection(*covered)) if covered else []


def format_statistics(experiment: str, runs: list[dict]) -> str:
    """IQM and mean of the normalized final scores with 95% intervals, per method and column
    (and over the noise levels every row has, pooled_settings, where they are more than one),
    and the number of runs of each column. An IQM of fewer than MIN_RUNS_FOR_IQM runs is the
    mean, and marked so."""
    columns = table_columns(experiment, runs)
    common = pooled_settings(experiment, runs)
    pooled = len(common) > 1  # over one level the column would repeat that level's
    labels = [label for label, _, _ in columns] + (["over common sigma"] if pooled else [])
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
        in_common = [j for j, c in enumerate(filled) if columns[c][2] in common]
        iqms, means = iqm_and_mean([scores[c] for c in filled], pooled=in_common or None)
        counts = "/".join(str(len(s)) for s in scores)
        pooled_runs = sum(len(scores[filled[j]]) for j in in_common)
        for name, estimates in (("IQM", iqms), ("Mean", means)):
            cells = ["–"] * len(labels)
            for j, c in enumerate(filled):
                cells[c] = format_interval(*estimates[:, j])
                if name == "IQM" and len(scores[c]) < MIN_RUNS_FOR_IQM:
                    cells[c] += " (mean)"
            if pooled:
                cells[-1] = format_interval(*estimates[:, -1])
                if name == "IQM" and pooled_runs < MIN_RUNS_FOR_IQM:
                    cells[-1] += " (mean)"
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


# The variants a like-for-like comparison keeps apart: a method with one meets the DeePS arm
# with the same (the same initial temperature alpha_0, the same number of noise dimensions).
COMPARED_VARIANTS = ("-alpha1", "-standard", "-32d")


def deeps_counterpart(experiment: str, method: str) -> Optional[str]:
    """The DeePS arm a method is compared with: the one with the same alpha_0 (or standard
    values) and noise dimensions (a `-alpha1` method meets `deeps-alpha1`, a `-32d` one
    `deeps-32d`, both `deeps-alpha1-32d`, a `-standard` one `deeps-standard`); None where the
    experiment has no such arm, or the method is that arm."""
    arm = "deeps" + "".join(v for v in COMPARED_VARIANTS if v in method)
    return arm if arm in METHODS[experiment] and arm != method else None


def why_degenerate(x_tasks: list[np.ndarray], y_tasks: list[np.ndarray], names: list) -> str:
    """Why a probability of improvement's interval is a point: in every task (named by `names`)
    each pair of runs compares the same way (DeePS above, tied, or X above), so no resample of
    the runs changes it."""
    how: dict[str, list[str]] = {}
    for xs, ys, name in zip(x_tasks, y_tasks, names):
        signs = {int(np.sign(x - y)) for x in xs for y in ys}
        if len(signs) > 1:
            return "a point interval although the pairs differ: the resamples all agreed"
        word = {
            1: "every DeePS run above every X run",
            0: "every pair tied",
            -1: "every X run above",
        }
        how.setdefault(word[signs.pop()], []).append(str(name))
    said = "; ".join(
        f"{what} at {'sigma ' if isinstance(names[0], float) else ''}{', '.join(at)}"
        for what, at in how.items()
    )
    return f"point interval: {said}, so no resample can vary it"


def format_improvement(experiment: str, runs: list[dict]) -> str:
    """Probability of improvement of DeePS over each other method with the same alpha_0 and
    noise dimensions (deeps_counterpart), with its 95% interval: cart-pole over the noise levels
    where both have runs, crossing per score column; a point interval says why."""
    lines = [
        "| X | DeePS arm | score | tasks | runs of DeePS / X | P(DeePS > X) | 95% CI | note |",
        "|---|---|---|---|---|---|---|---|",
    ]
    noises = sorted({r["noise"] for r in runs}, key=lambda n: -1.0 if n is None else n)
    for m in METHODS[experiment]:
        deeps_arm = deeps_counterpart(experiment, m)
        if deeps_arm is None or m in {
            deeps_counterpart(experiment, o) for o in METHODS[experiment]
        }:
            continue  # no like-for-like DeePS arm, or m is one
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
            names = [layouts] if tasks == [None] else tasks
            note = why_degenerate(x_tasks, y_tasks, names) if low == high else ""
            lines.append(
                f"| {METHODS[experiment][m][0]} | {METHODS[experiment][deeps_arm][0]} | {label} | "
                f"{task_names} | {runs_xy} | {point:.2f} | [{low:.2f}, {high:.2f}] | {note} |"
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
