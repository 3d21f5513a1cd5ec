"""The paper's claims (SPEC 10) and their verdicts: how each claim's effect is measured from
the cells' mean scores (final evaluation, mean of the last 5, area under the curve), its 95%
interval from the stratified bootstrap, and on which side of which value the paper puts it
(holds / does not hold / not reproduced: saturated / consistent with the paper's value /
inconclusive)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, Optional

import numpy as np

from bench.experiments import METHODS
from bench.scores import SCORES, cell_scores
from bench.stats import CARTPOLE_MAX_RETURN, stratified_bootstrap

OPTIMAL_RETURN = 190.0  # "optimal" cart-pole: 95% of the maximum 200, the learning check's bar
# Fewer runs in a cell and the verdict is inconclusive. A directional claim is one-sided; the
# strongest evidence n runs can give for a side is that all of them lie on it, and a sign test
# puts the chance of that under no effect at 0.5**n: 3.1% for 5 runs (confidence 96.9% >= 95%),
# 6.25% for 4 (93.75% < 95%). Between two cells of 5 runs each, an exact permutation test's
# smallest one-sided p-value is 1 / C(10, 5) = 1/252 (0.4%). 5 is also the paper's smallest
# protocol (crossing).
MIN_RUNS_FOR_VERDICT = 5
# An equivalence margin for a claimed value, in normalized return (cart-pole: over its maximum
# 200; crossing's returns are already in [0, 1]): "consistent with the paper's value" when two
# one-sided tests at 5% (TOST) both reject a difference of the margin or more, that is when the
# 90% interval of the effect lies within value +- margin.
EQUIVALENCE_MARGIN = 0.1
TOST_CONFIDENCE = 0.90


@dataclass(frozen=True)
class Claim:
    """One of the paper's claims and how the report measures it."""

    text: str
    """the claim, as the paper makes it"""
    measured: str
    """the effect measured, in words"""
    effect: str
    """how the effect is computed from the cells' means: a key of EFFECTS"""
    methods: tuple[str, ...]
    """the methods of the effect, its subject first"""
    settings: Literal["zero", "noisy", "all", "zero and largest"]
    """its noise levels (of those where all its methods have runs): sigma = 0, sigma > 0, all,
    or sigma = 0 and the largest; "all" for crossing (one setting)"""
    claimed: tuple[str, float]
    """the claimed side of the effect, (">", 0.0), (">=", 190.0), ("<", 0.0), or ("=", value):
    the claimed value itself"""
    metric: str = "final_eval_return"
    """the summary metric of its cells"""
    paper: str = ""
    """the paper's number, where it gives one"""


# effect -> its value from the cells' means: one array per method of the claim (in the claim's
# order), with a mean per noise level (in increasing order).
EFFECTS: dict[str, Callable[[list[np.ndarray]], float]] = {
    "mean": lambda means: means[0].mean(),
    "highest": lambda means: means[0].max(),
    "change": lambda means: means[0][-1] - means[0][0],
    "difference": lambda means: (means[0] - means[1]).mean(),
    "relative %": lambda means: 100 * (means[0].mean() / means[1].mean() - 1),
    "lead": lambda means: (means[0] - np.max(means[1:], axis=0)).mean(),
}

# One entry per claim of the paper (SPEC 10): how its effect is measured and on which side of
# which value the paper puts it.
# fmt: off
CLAIMS: dict[str, list[Claim]] = {
    "sparse-cartpole": [
        Claim("SAC optimal (about 200) without noise",
              measured="SAC's return at sigma = 0",
              effect="mean", methods=("sac",), settings="zero", claimed=(">=", OPTIMAL_RETURN)),
        Claim("SAC fails as the noise grows",
              measured="SAC's return at the largest sigma - at sigma = 0",
              effect="change", methods=("sac",), settings="zero and largest", claimed=("<", 0.0)),
        Claim("DBC never optimal",
              measured="DBC's highest return over sigma",
              effect="highest", methods=("dbc",), settings="all", claimed=("<", OPTIMAL_RETURN)),
        Claim("DeePS above SAC with noise",
              measured="DeePS - SAC, mean over sigma > 0",
              effect="difference", methods=("deeps", "sac"), settings="noisy", claimed=(">", 0.0)),
        Claim("DeePS w/ ir above DeePS",
              measured="DeePS w/ ir - DeePS, mean over sigma",
              effect="difference", methods=("deeps-ir", "deeps"), settings="all",
              claimed=(">", 0.0)),
        Claim("no latent constraint fails",
              measured="DeePS, no constraint - DeePS, mean over sigma",
              effect="difference", methods=("deeps-none", "deeps"), settings="all",
              claimed=("<", 0.0)),
        Claim("projection at least as good as normalize",
              measured="DeePS - DeePS, normalize, mean over sigma",
              effect="difference", methods=("deeps", "deeps-normalize"), settings="all",
              claimed=(">=", 0.0)),
    ],
    "randomized-cartpole": [
        Claim("DeePS +53.5% over SAC on average",
              measured="DeePS / SAC - 1, means over sigma, %",
              effect="relative %", methods=("deeps", "sac"), settings="all", claimed=(">", 0.0),
              paper="+53.5%"),
        Claim("DeePS +79.0% over DBC on average",
              measured="DeePS / DBC - 1, means over sigma, %",
              effect="relative %", methods=("deeps", "dbc"), settings="all", claimed=(">", 0.0),
              paper="+79.0%"),
        Claim("DBC marginally ahead of DeePS at sigma = 0",
              measured="DBC - DeePS at sigma = 0",
              effect="difference", methods=("dbc", "deeps"), settings="zero", claimed=(">", 0.0)),
    ],
    "crossing": [
        Claim("DeePS 0.403 on test",
              measured="DeePS's test return",
              effect="mean", methods=("deeps",), settings="all", claimed=("=", 0.403),
              metric="final_test_return", paper="0.403"),
        Claim("DeePS above PPO, DBC and RAPID on test",
              measured="DeePS - best of PPO, DBC, RAPID, test",
              effect="lead", methods=("deeps", "ppo", "dbc", "rapid"), settings="all",
              claimed=(">", 0.0), metric="final_test_return", paper="0.403 vs 0.224, 0.224, 0.202"),
        Claim("DBC best on train",
              measured="DBC - best of PPO, RAPID, DeePS, train",
              effect="lead", methods=("dbc", "ppo", "rapid", "deeps"), settings="all",
              claimed=(">", 0.0), metric="final_train_return"),
    ],
}
# fmt: on


def claim_settings(claim: Claim, runs: list[dict], score: str = "final") -> list[Optional[float]]:
    """The noise levels (crossing: [None]) the claim's effect is measured at: those of its
    `settings` where every one of its methods has runs with the score."""
    noises = {r["noise"] for r in runs}
    common = sorted(
        n
        for n in noises
        if all(len(cell_scores(runs, m, claim.metric, n, score)) for m in claim.methods)
    )
    if claim.settings == "zero":
        return [n for n in common if n == 0.0]
    if claim.settings == "noisy":
        return [n for n in common if n > 0.0]
    if claim.settings == "zero and largest":
        return [0.0, common[-1]] if 0.0 in common and common[-1] > 0.0 else []
    return common


def judge(claimed: tuple[str, float], low: float, high: float) -> str:
    """A directional claim: holds when the interval lies on the claimed side, does not hold
    when it lies on the other side, inconclusive when it straddles the boundary. A claimed
    value ("="): "does not hold" when the interval excludes it, else "inconclusive" (only an
    equivalence test, `equivalent`, makes it consistent)."""
    side, value = claimed
    if side == "=":
        return "inconclusive" if low <= value <= high else "does not hold"
    on_claimed_side = {">": np.greater, ">=": np.greater_equal, "<": np.less}[side]
    ends_inside = [bool(on_claimed_side(end, value)) for end in (low, high)]
    return "holds" if all(ends_inside) else "inconclusive" if any(ends_inside) else "does not hold"


def equivalence_margin(metric: str) -> float:
    """EQUIVALENCE_MARGIN in the metric's own units (cart-pole returns: times 200)."""
    return EQUIVALENCE_MARGIN * (1.0 if metric != "final_eval_return" else CARTPOLE_MAX_RETURN)


def effect_digits(metric: str) -> int:
    """Decimals of an effect in the metric's units: cart-pole returns (0-200) 1, the rest 3."""
    return 1 if metric == "final_eval_return" else 3


def equivalent(value: float, margin: float, low90: float, high90: float) -> bool:
    """TOST at 5%: the effect differs from `value` by less than `margin` when its 90% interval
    lies within value +- margin."""
    return value - margin < low90 and high90 < value + margin


# The effects that compare a subject with baselines (EFFECTS): at most 0 when every baseline is at
# the maximum return.
IMPROVEMENT_EFFECTS = ("difference", "relative %", "lead")


def baselines_at_the_ceiling(claim: Claim, baselines: list[np.ndarray]) -> bool:
    """A claim that the subject's cart-pole return lies above its baselines' cannot be
    reproduced when every baseline run is at the maximum return: the effect is at most 0 whatever
    the subject's runs. Decisive with MIN_RUNS_FOR_VERDICT runs in each baseline cell, however
    few the subject has."""
    return (
        claim.claimed == (">", 0.0)
        and claim.effect in IMPROVEMENT_EFFECTS
        and claim.metric == "final_eval_return"  # cart-pole: returns at most CARTPOLE_MAX_RETURN
        and all(len(c) >= MIN_RUNS_FOR_VERDICT for c in baselines)
        and all(np.all(c >= CARTPOLE_MAX_RETURN) for c in baselines)
    )


# Effects that are a return's level, judged against a level (190, 0.403): the area under the
# curve measures how soon a run gets there too, so it is shown but not judged against them.
LEVEL_EFFECTS = ("mean", "highest")
NOT_A_LEVEL = "not applicable (a claim on the return's level; the area also counts learning time)"


def saturated_verdict(claim: Claim, runs_at_max: int) -> str:
    """The verdict where the benchmark's ceiling rules the claimed gain out, and what it does
    and does not refute."""
    refuted = f"the paper's {claim.paper}" if claim.paper else "the claimed gain"
    return (
        f"not reproduced: saturated (all {runs_at_max} baseline runs at the maximum, "
        f"{CARTPOLE_MAX_RETURN:g}, so no gain over them is possible: this refutes {refuted} on "
        "this benchmark, not the direction of the claim)"
    )


def measure_claim(claim: Claim, runs: list[dict], score: str = "final") -> dict:
    """The claim's effect on the score (bench.scores), its 95% interval, the runs of each cell,
    and the verdict."""
    settings = claim_settings(claim, runs, score)
    if not settings:
        return {"settings": [], "counts": {}, "verdict": "inconclusive (no runs)"}
    cells = [cell_scores(runs, m, claim.metric, n, score) for m in claim.methods for n in settings]

    def statistic(*matrices):
        means = np.array([m.mean() for m in matrices]).reshape(len(claim.methods), len(settings))
        return np.array([EFFECTS[claim.effect](list(means))])

    point, low, high = (float(v[0]) for v in stratified_bootstrap(cells, statistic))
    counts = {
        m: [len(cells[i * len(settings) + j]) for j in range(len(settings))]
        for i, m in enumerate(claim.methods)
    }
    fewest = min(len(c) for c in cells)
    verdict = judge(claim.claimed, low, high)
    if claim.claimed[0] == "=":
        value, margin = claim.claimed[1], equivalence_margin(claim.metric)
        _, low90, high90 = (
            float(v[0]) for v in stratified_bootstrap(cells, statistic, confidence=TOST_CONFIDENCE)
        )
        within = equivalent(value, margin, low90, high90)
        if within:
            verdict = "consistent with the paper's value"
        digits = effect_digits(claim.metric)
        verdict += (
            f" (90% interval [{low90:.{digits}f}, {high90:.{digits}f}] "
            f"{'within' if within else 'not within'} "
            f"{value:g} ± {margin:g})"
        )
    baselines = cells[len(settings) :]
    if score == "AUC" and claim.effect in LEVEL_EFFECTS:
        verdict = NOT_A_LEVEL
    elif baselines_at_the_ceiling(claim, baselines):
        verdict = saturated_verdict(claim, sum(len(c) for c in baselines))
    elif fewest < MIN_RUNS_FOR_VERDICT:  # what the interval alone says, for the record
        verdict = (
            f"inconclusive ({fewest} run{'s' * (fewest > 1)} in a cell; the interval alone: "
            f"{verdict})"
        )
    return {
        "settings": settings,
        "counts": counts,
        "effect": (point, low, high),
        "verdict": verdict,
    }


def verdict_kind(verdict: str) -> str:
    """The verdict without its parenthesis: what the scores are compared on."""
    return verdict.split(" (")[0]


def format_verdicts(experiment: str, runs: list[dict]) -> str:
    """A row per paper claim and score (SCORES): the effect measured, its 95% interval and the
    verdict, and whether the three scores' verdicts agree."""
    if not CLAIMS.get(experiment):  # the project's own experiments
        return "No claim of the paper concerns this experiment."
    lines = [
        "| paper's claim | effect measured | sigma | runs per cell | claimed | paper | score "
        "| effect | 95% CI | verdict | the three scores |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for claim in CLAIMS[experiment]:
        digits = effect_digits(claim.metric)
        results = {score: measure_claim(claim, runs, score) for score in SCORES}
        kinds = {verdict_kind(r["verdict"]) for r in results.values()} - {"not applicable"}
        agree = "agree" if len(kinds) == 1 else "disagree"
        unit = "%" if claim.effect == "relative %" else ""
        side, value = claim.claimed
        first_row: list[str] = []
        for i, (score, result) in enumerate(results.items()):
            effect, interval = "–", "–"
            if "effect" in result:
                point, low, high = result["effect"]
                effect = f"{point:.{digits}f}{unit}"
                interval = f"[{low:.{digits}f}, {high:.{digits}f}]{unit}"
            sigma = (
                "–"
                if result["settings"] in ([], [None])
                else ", ".join(map(str, result["settings"]))
            )
            counts = ", ".join(
                f"{METHODS[experiment][m][0]} {'/'.join(map(str, c))}"
                for m, c in result["counts"].items()
            )
            fixed = [claim.text, claim.measured, sigma, counts or "–"]
            fixed += [f"{side} {value:g}{unit}", claim.paper or "–"]
            if i:  # the claim's columns once, on its first score's row; sigma and runs again
                # where this score's differ (runs without the curve)
                shown = [c if c != f else "" for c, f in zip(fixed[2:4], first_row[2:4])]
                fixed = ["", "", *shown, "", ""]
            else:
                first_row = fixed
            lines.append(
                "| "
                + " | ".join(
                    [*fixed, score, effect, interval, result["verdict"], "" if i else agree]
                )
                + " |"
            )
    return "\n".join(lines)
