"""`report`: results/<experiment>.md (the tables, the statistics and a verdict per paper claim,
with the text that says how each is computed) and its figures, from an experiment's finished
runs."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

from bench import stats
from bench.claims import CLAIMS, MIN_RUNS_FOR_VERDICT, OPTIMAL_RETURN, format_verdicts
from bench.experiments import FRONTIER_EXPERIMENTS, METHODS, PAPER_RESULTS, SHARED_POINTS
from bench.plots import plot_curves, plot_frontier, plot_profile, profile_settings
from bench.runs import known_code, load_runs
from bench.tables import (
    format_code_versions,
    format_improvement,
    format_layout_success,
    format_runs,
    format_statistics,
    format_table,
)


def statistics_sections(experiment: str, runs: list[dict], out_profile: Path) -> list[str]:
    """The report's rliable statistics, probability of improvement, performance profile and
    verdicts per paper claim, with the text that says how they are computed."""
    scale = (
        "crossing returns as they are, already in [0, 1]"
        if experiment == "crossing"
        else f"cart-pole returns divided by their maximum, {stats.CARTPOLE_MAX_RETURN:g}"
    )
    bootstrap = (
        f"95% stratified-bootstrap intervals (rliable, percentile method, {stats.BOOTSTRAP_REPS} "
        f"resamples of the runs within each cell, seed {stats.BOOTSTRAP_SEED})"
    )
    _, profile_levels = profile_settings(experiment, runs)
    profile_over = (
        "the Test column"
        if experiment == "crossing"
        else "noise levels "
        + "; ".join(
            f"{METHODS[experiment][m][0]} {', '.join(map(str, levels))}"
            for m, levels in profile_levels.items()
        )
    )
    return [
        "## Statistics",
        f"Interquartile mean and mean of the final scores, normalized to [0, 1] ({scale}), "
        f"with {bootstrap}. "
        + (
            "The all-sigma column pools a method's noise levels as tasks (IQM of all its runs, "
            "mean of the levels' means). "
            if experiment != "crossing"
            else ""
        )
        + "The runs column: the number of runs (seeds) of each column's cell.",
        format_statistics(experiment, runs),
        "Probability of improvement of DeePS over each other method: the chance that a DeePS "
        "run scores higher than a run of X on the same task"
        + (
            " (X with 32 noise dimensions against DeePS with 32)"
            if "deeps-32d" in METHODS[experiment]
            else ""
        )
        + ", ties counting half, averaged over "
        + (
            "the tasks (each score column on its own)"
            if experiment == "crossing"
            else "the noise levels where both have runs"
        )
        + f", with {bootstrap}.",
        format_improvement(experiment, runs),
        f"Performance profile ({out_profile.name}): the fraction of each method's runs whose "
        f"normalized final score exceeds tau, with its 95% band, over {profile_over}.",
        f"![performance profile]({out_profile.name})",
        "## The paper's claims",
        "The effect of each claim is computed from the cells' mean final returns (not normalized),"
        f" its interval from the same bootstrap. Verdict: holds when the 95% interval lies "
        "entirely on the claimed side (a claimed value: the interval contains it); does not hold "
        "when it lies entirely on the other side (excludes the value); inconclusive when it "
        f"straddles the boundary, when a cell has fewer than {MIN_RUNS_FOR_VERDICT} runs (the "
        "interval lies within the range of the runs, and the range of n runs covers their "
        "median with probability 1 - 2 * 0.5^n only: 50% for 2 runs, 75% for 3), or when a "
        "method has no runs at the claim's settings. Only noise levels where all the claim's "
        "methods have runs count."
        + (
            " A claim that a method's return lies above its baselines' does not hold, however "
            "few runs the method has, when each baseline cell has at least "
            f"{MIN_RUNS_FOR_VERDICT} runs and every one of them is at the maximum return, "
            f"{stats.CARTPOLE_MAX_RETURN:g}."
            if experiment != "crossing" and CLAIMS.get(experiment)
            else ""
        )
        + (
            f" Optimal: a mean return of at least {OPTIMAL_RETURN:g}."
            if experiment == "sparse-cartpole"
            else ""
        ),
        format_verdicts(experiment, runs),
    ]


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
    plot_curves(experiment, runs, out_png)
    plot_profile(experiment, runs, out_profile)
    if experiment in FRONTIER_EXPERIMENTS:
        plot_frontier(experiment, runs, out_png.with_name(f"{experiment}-frontier.png"))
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
        ]
        + (
            [f"![frontier]({experiment}-frontier.png)"]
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
