"""`report`: results/<experiment>.md (the tables, the statistics and a verdict per paper claim,
with the text that says how each is computed) and its figures, from an experiment's finished
runs."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

from bench import stats
from bench.claims import (
    CLAIMS,
    EQUIVALENCE_MARGIN,
    MIN_RUNS_FOR_VERDICT,
    OPTIMAL_RETURN,
    format_verdicts,
)
from bench.experiments import (
    FRONTIER_EXPERIMENTS,
    METHODS,
    ONE_VALUE_BESIDE,
    ONE_VALUE_METHODS,
    PAPER_RESULTS,
    SHARED_POINTS,
)
from bench.plots import plot_curves, plot_frontier, plot_profile, profile_panels, style_caption
from bench.runs import known_code, load_runs
from bench.scores import SCORE_NAMES
from bench.tables import (
    format_code_versions,
    format_improvement,
    format_layout_success,
    format_runs,
    format_statistics,
    format_table,
    pooled_settings,
)


def statistics_sections(experiment: str, runs: list[dict], out_profile: Path) -> list[str]:
    """The report's rliable statistics, probability of improvement, performance profile and
    verdicts per paper claim, with the text that says how they are computed."""
    crossing = experiment == "crossing"
    scale = (
        "crossing returns as they are, already in [0, 1]"
        if crossing
        else f"cart-pole returns divided by their maximum, {stats.CARTPOLE_MAX_RETURN:g}"
    )
    bootstrap = (
        f"95% stratified-bootstrap intervals (rliable, percentile method, {stats.BOOTSTRAP_REPS} "
        f"resamples of the runs within each cell, seed {stats.BOOTSTRAP_SEED})"
    )
    common = pooled_settings(experiment, runs)
    pooled_text = (
        ""
        if crossing
        else f"The over-common-sigma column aggregates sigma = {', '.join(map(str, common))}, "
        "the noise levels where every row has runs (IQM of those runs together, mean of the "
        "levels' means). "
        if len(common) > 1
        else "No column aggregates over noise levels: the rows have "
        + (
            f"only sigma = {common[0]} in common, whose column it would repeat. "
            if common
            else "no noise level in common. "
        )
    )
    _, panels = profile_panels(experiment, runs)
    profile_over = (
        "on the Test column"
        if crossing
        else "over every noise level, each weighted equally (every method has runs at each)"
        if len(panels) == 1
        else "in one panel per noise level, each with the methods that have runs there (the "
        "methods cover different noise levels)"
    )
    methods = [m for m in METHODS[experiment] if any(r["method"] == m for r in runs)]
    return [
        "## Statistics",
        f"Interquartile mean (IQM) and mean of the final scores, normalized to [0, 1] ({scale}), "
        f"with {bootstrap}. An IQM of fewer than {stats.MIN_RUNS_FOR_IQM} runs is marked "
        f"(mean): rliable's IQM trims a quarter of the runs from each side, rounded down, so "
        f"below {stats.MIN_RUNS_FOR_IQM} runs it trims none and is the mean. "
        + pooled_text
        + "The runs column: the number of runs (seeds) of each column's cell.",
        format_statistics(experiment, runs),
        "Probability of improvement of DeePS over each other method with the same initial "
        "temperature alpha_0 and the same number of noise dimensions (the DeePS arm column): "
        "the chance that a run of that DeePS arm scores higher than a run of X on the same task, "
        "ties counting half, averaged over "
        + (
            "the tasks (each score column on its own)"
            if crossing
            else "the noise levels where both have runs"
        )
        + f", with {bootstrap}. A note marks an interval that is a single point and says why.",
        format_improvement(experiment, runs),
        f"Performance profile ({out_profile.name}): the fraction of each method's runs whose "
        f"normalized final score exceeds tau, {profile_over}; the shaded band is its 95% "
        f"stratified-bootstrap interval. {style_caption(experiment, methods)}",
        f"![performance profile]({out_profile.name})",
        "## The paper's claims",
        *([claims_text(experiment)] if CLAIMS.get(experiment) else []),
        format_verdicts(experiment, runs),
    ]


def claims_text(experiment: str) -> str:
    """How the verdicts are computed, in words."""
    margin = EQUIVALENCE_MARGIN * (1.0 if experiment == "crossing" else stats.CARTPOLE_MAX_RETURN)
    return (
        "Each claim is measured on three scores of each run: "
        + ", ".join(f"{score} ({what})" for score, what in SCORE_NAMES.items())
        + ". The effect is computed from the cells' mean scores (not normalized), its 95% "
        "interval from the same bootstrap. Verdicts: *holds* when the interval lies entirely on "
        "the claimed side; *does not hold* when it lies entirely on the other side (a claimed "
        "value: when it excludes the value); *consistent with the paper's value* (a claimed "
        f"value) when an equivalence test says so: two one-sided tests at 5% (TOST) with a "
        f"margin of ±{EQUIVALENCE_MARGIN:g} normalized return (±{margin:g} here), that is the 90% "
        "interval lies within the value ± the margin; *inconclusive* otherwise, when a cell has "
        f"fewer than {MIN_RUNS_FOR_VERDICT} runs, or when a method has no runs at the claim's "
        f"settings. Why {MIN_RUNS_FOR_VERDICT} runs: a directional claim is one-sided, and the "
        "strongest evidence n runs give for a side is that all of them lie on it, which a sign "
        "test puts at p = 0.5^n under no effect: 3.1% for 5 runs (96.9% confidence), 6.25% for "
        "4 (93.75%, short of 95%); between two cells of 5 runs the smallest one-sided p-value "
        "of an exact permutation test is 1/252 (0.4%). Only noise levels where all the claim's "
        "methods have runs count."
        + (
            " *Not reproduced: saturated*: a claim that a method's return lies above its "
            f"baselines', where each baseline cell has at least {MIN_RUNS_FOR_VERDICT} runs and "
            f"every one of them is at the maximum return, {stats.CARTPOLE_MAX_RETURN:g}: the "
            "benchmark's ceiling makes any gain impossible, however few runs the method has. "
            "This refutes the paper's magnitude on this benchmark, not the direction of the "
            "claim."
            if experiment != "crossing" and CLAIMS.get(experiment)
            else ""
        )
        + (
            f" Optimal: a mean return of at least {OPTIMAL_RETURN:g}."
            if experiment == "sparse-cartpole"
            else ""
        )
        + " The last column says whether the three scores' verdicts agree."
    )


def one_value_figure(experiment: str, runs: list[dict], out_png: Path) -> list[str]:
    """The curves of SAC at alpha_0 = 1 with one standard value at a time, beside sac-alpha1 and
    sac-standard at the same noise levels, in a figure of their own (twelve lines in one panel of
    the main figure hide one another); its markdown, or none (and no figure) without such runs."""
    out_png.unlink(missing_ok=True)
    one_value = [r for r in runs if r["method"] in ONE_VALUE_METHODS]
    if not one_value:
        return []
    noises = {r["noise"] for r in one_value}
    shown = [r for r in runs if r["method"] in ONE_VALUE_BESIDE and r["noise"] in noises]
    plot_curves(experiment, shown + one_value, out_png)
    return [
        f"![one value at a time]({out_png.name})",
        "SAC at α₀ = 1 with one of a standard SAC's values at a time, beside SAC at α₀ = 1 and "
        "at all of them (standard values), at the same noise level. "
        + curves_caption(experiment, shown + one_value),
    ]


def curves_caption(experiment: str, runs: list[dict]) -> str:
    """What the curves' figure shows, in words."""
    methods = [m for m in METHODS[experiment] if any(r["method"] == m for r in runs)]
    shown = (
        "the mean over seeds of each score column's curve, one panel each (Train: the return of "
        "the last 100 training episodes; Test; Unseen 32; Unseen 32 greedy), the dotted line at "
        "step 1,000,000 DeePS's switch"
        if experiment == "crossing"
        else "the mean over seeds of the evaluation return, one panel per noise level"
    )
    return (
        f"The curves: {shown}; the shaded band is the 95% Student-t confidence interval of that "
        f"mean (none for a single run). {style_caption(experiment, methods)}"
    )


def write_report(
    experiment: str,
    root: str = "bench_runs",
    out_dir: str = "results",
    total_timesteps: Optional[int] = None,
) -> Path:
    """Writes results/<experiment>.md and .png from the runs of one run length.

    total_timesteps=None takes the runs at the scripts' default length; N takes a
    `--total-timesteps N` sweep (run names ending in `__stepsN`), so lengths never mix.
    """
    found = [r for r in load_runs(experiment, root) if r["steps"] == total_timesteps]
    if not found:
        raise SystemExit(
            f"error: no finished runs (summary.json) under {Path(root) / experiment}"
            + ("" if total_timesteps is None else f" with __steps{total_timesteps}")
        )
    # A table rests only on runs whose code is known (a clean code_version in summary.json).
    runs = [r for r in found if known_code(r)]
    # A diverged run counts at its last evaluation (SPEC 1), and is named.
    diverged = ", ".join(
        f"{r['path'].name} ({r['summary']['diverged']})"
        for r in sorted(runs, key=lambda r: r["path"].name)
        if r["summary"].get("diverged")
    )
    unversioned = sorted(r["path"].name for r in found if not known_code(r))
    left_out = (
        f"Left out: {len(unversioned)} run{'s' * (len(unversioned) != 1)} whose summary.json "
        f"records no clean code version ({', '.join(unversioned)})."
        if unversioned
        else "Left out: no run (every summary.json records its code version)."
    )
    diverged_note = (
        "Diverged: runs that ended when a loss became NaN or infinite, scored at their last "
        f"evaluation: {diverged}."
        if diverged
        else "Diverged: no run ended on a NaN or infinite loss."
    )
    out_md, out_png = Path(out_dir) / f"{experiment}.md", Path(out_dir) / f"{experiment}.png"
    out_profile = Path(out_dir) / f"{experiment}_profile.png"
    if not runs:  # nothing to tabulate: say so, and drop the figures of an earlier report
        out_md.parent.mkdir(parents=True, exist_ok=True)
        out_png.unlink(missing_ok=True)
        out_profile.unlink(missing_ok=True)
        out_md.write_text(
            f"# {experiment}: results\n\nNo run with a recorded code version. {left_out}\n"
        )
        print(f"wrote {out_md} (no run with a recorded code version)")
        return out_md
    # SAC with one standard value at a time gets a figure of its own (see one_value_figure)
    main_runs = [r for r in runs if r["method"] not in ONE_VALUE_METHODS]
    plot_curves(experiment, main_runs, out_png)
    plot_profile(experiment, runs, out_profile)
    if experiment in FRONTIER_EXPERIMENTS:
        plot_frontier(experiment, main_runs, out_png.with_name(f"{experiment}-frontier.png"))
    one_value_section = one_value_figure(
        experiment, runs, out_png.with_name(f"{experiment}-one-value.png")
    )
    steps = sorted({r["summary"]["args"]["total_timesteps"] for r in runs})
    text = "\n\n".join(
        [
            f"# {experiment}: results",
            f"{len(runs)} finished runs under `{Path(root) / experiment}`"
            + (
                f" (sigma = {', '.join(map(str, SHARED_POINTS[experiment][1]))} with 8 noise "
                f"dimensions under `{Path(root) / SHARED_POINTS[experiment][0]}`: the same "
                "runs as that experiment's)"
                if experiment in SHARED_POINTS
                else ""
            )
            + ", "
            f"{'/'.join(map(str, steps))} environment steps each. Cells: mean (std) over seeds of "
            + (
                "the mean return of the last 100 training episodes (Train), of 30 test "
                "episodes, 10 per test layout (Test, the paper's metric), and of the 32 layouts "
                "outside training: 10 sampled episodes each (Unseen 32) and one with the most "
                "likely action (Unseen 32 greedy); – where a run predates that evaluation."
                if experiment == "crossing"
                else "the final evaluation's mean return over 10 episodes (dense reward, max 200)."
            )
            + " Best mean per column in bold.",
            format_table(experiment, runs),
            f"Paper's reported result: {PAPER_RESULTS[experiment]}",
            format_code_versions(runs),
            left_out,
            diverged_note,
            f"![curves]({out_png.name})",
            curves_caption(experiment, main_runs)
            + (
                " The runs of one standard value at a time are in the next figure."
                if one_value_section
                else ""
            ),
        ]
        + one_value_section
        + (
            [
                f"![frontier]({experiment}-frontier.png)",
                "The final evaluation return against sigma (log scale): per method the mean over "
                "seeds (thick line), the mean of each run's best evaluation (thin line), and "
                "each seed's final return (dots); squares are the runs with 32 noise dimensions. "
                + style_caption(
                    experiment,
                    [m for m in METHODS[experiment] if any(r["method"] == m for r in main_runs)],
                ),
            ]
            if experiment in FRONTIER_EXPERIMENTS
            else []
        )
        + (
            [
                "Each run's evaluations (final, best and the step it came at, and the first "
                "evaluation at or above 190):",
                format_runs(experiment, runs),
            ]
            if experiment != "crossing"
            else []
        )
        + statistics_sections(experiment, runs, out_profile)
        + (
            [
                "Success rate per layout outside training at the end of the runs (the 32 layouts "
                "of `envs.ALL_UNSEEN_LAYOUTS`, named by their first reset seed), sampled actions "
                "(10 episodes per layout, mean over seeds) / most likely action (fraction of seeds):",
                format_layout_success(runs),
            ]
            if experiment == "crossing"
            else []
        )
    )
    out_md.write_text(text + "\n")
    print(f"wrote {out_md}, {out_png} and {out_profile}")
    return out_md
