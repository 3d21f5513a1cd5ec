"""The experiments: each one's methods (label, script, flags), noise grid and seeds, the points
two experiments share, what the paper reports, and the grid of script invocations (`Job`s) that
`run` starts.

The paper's experiments (SPEC.md section 10; paper Tables 2, 3 and 5):
  sparse-cartpole       SAC, DBC, DBC+ir, DeePS, DeePS+ir and the DeePS latent-constraint
                        ablation (none, normalize, normalize+ir), over the noise grid
  randomized-cartpole   SAC, DBC, DeePS with randomized rewards (experiment-2 settings)
  crossing              PPO, RAPID, DBC, DeePS on MiniGrid simple crossing (train / test)
The project's extensions (not the paper's), sigma in {1, 2, 4} with 8 noise dimensions and
sigma = 1 with 32:
  noise-frontier        SAC and DeePS at alpha_0 = 1, and DeePS, on the sparse reward
  randomized-frontier   SAC, DBC, DeePS with randomized rewards
  mujoco-distractors    SAC, DBC, DeePS and DeePS model only on HalfCheetah-v5 and Walker2d-v5,
                        without distractors and with 32 N(0, 1) distractor dimensions
"""

from __future__ import annotations

import os
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Optional

PROJECT_DIR = Path(__file__).resolve().parents[1]  # the training scripts' folder
Experiment = Literal[
    "sparse-cartpole",
    "randomized-cartpole",
    "crossing",
    "noise-frontier",
    "randomized-frontier",
    "mujoco-distractors",
]
NOISE_LEVELS = (0.0, 0.1, 0.2, 0.5, 1.0)  # SPEC 2.1, Decision: the project's sigma grid
# The project's extension (not the paper's): where on the noise axis each method breaks.
FRONTIER_NOISE_LEVELS = (1.0, 2.0, 4.0)
ALPHA1 = "--init-alpha 1.0"  # a standard SAC's initial temperature, beside the paper's 0.01
# A standard SAC's values where the SAC-family scripts have a flag for them (CleanRL's
# sac_continuous_action.py): batch 256, actor lr 3e-4, 5,000 random steps and no burst of
# updates, a 1M buffer, targets every step, log sigma >= -5; the encoder stays.
STANDARD_SAC = (
    "--batch-size 256 --q-lr 1e-3 --policy-lr 3e-4 --init-alpha 1.0 --learning-starts 5000 "
    "--no-initial-burst --buffer-size 1000000 --tau 0.005 --target-network-frequency 1 "
    "--log-std-min -5"
)
# Each of STANDARD_SAC's values that differs from the scripts' defaults, alone beside ALPHA1:
# (method suffix, label, flags). --q-lr and --tau are the defaults; the 1M buffer holds the
# whole 50,000-step run, as the default 50,000 does.
STANDARD_ONE_AT_A_TIME = (
    ("batch256", "batch 256", f"{ALPHA1} --batch-size 256"),
    ("policy-lr3e-4", "actor lr 3e-4", f"{ALPHA1} --policy-lr 3e-4"),
    ("starts5000", "5,000 random steps", f"{ALPHA1} --learning-starts 5000"),
    ("no-burst", "no initial burst", f"{ALPHA1} --no-initial-burst"),
    ("targets1", "targets every step", f"{ALPHA1} --target-network-frequency 1"),
    ("log-std-min-5", "log σ ≥ −5", f"{ALPHA1} --log-std-min -5"),
)
# Their methods on noise-frontier, which the report plots in a figure of their own (at sigma = 2,
# beside sac-alpha1 and sac-standard) so that the main curves stay readable.
ONE_VALUE_METHODS = tuple(f"sac-alpha1-{name}" for name, _, _ in STANDARD_ONE_AT_A_TIME)
ONE_VALUE_BESIDE = ("sac-alpha1", "sac-standard")
RANDOMIZED_FLAGS = (
    "--sparsity 1.0 --randomize-rewards --hidden-dim 128 --batch-size 1024 --lr-decay 0.99"
)

# method -> (label in the tables, script, extra flags), in the paper's row order.
METHODS: dict[str, dict[str, tuple[str, str, str]]] = {
    "sparse-cartpole": {
        "sac": ("SAC", "sac_continuous_cartpole.py", ""),
        "dbc": ("DBC", "dbc_sac.py", ""),
        "dbc-ir": ("DBC w/ ir", "dbc_sac.py", "--intrinsic-reward"),
        "dbc-normalize": ("DBC, normalize", "dbc_sac.py", "--latent-constraint normalize"),
        "deeps": ("DeePS", "deeps_sac.py", ""),
        "deeps-ir": ("DeePS w/ ir", "deeps_sac.py", "--intrinsic-reward"),
        "deeps-none": ("DeePS, no constraint", "deeps_sac.py", "--latent-constraint none"),
        "deeps-normalize": ("DeePS, normalize", "deeps_sac.py", "--latent-constraint normalize"),
        "deeps-normalize-ir": (
            "DeePS, normalize w/ ir",
            "deeps_sac.py",
            "--latent-constraint normalize --intrinsic-reward",
        ),
        # The project's ablation: the forward-model loss alone shapes the encoder.
        "deeps-model-only": ("DeePS, model only", "deeps_sac.py", "--deeps-coef 0"),
        # The candidate fix of the metric's collapse: Polyak copies of T and psi in the target.
        "deeps-polyak": ("DeePS, Polyak target", "deeps_sac.py", "--deeps-target-tau 0.005"),
        # The project's extension: every method with a standard SAC's initial temperature.
        "sac-alpha1": ("SAC, α₀ = 1", "sac_continuous_cartpole.py", ALPHA1),
        "dbc-alpha1": ("DBC, α₀ = 1", "dbc_sac.py", ALPHA1),
        "deeps-alpha1": ("DeePS, α₀ = 1", "deeps_sac.py", ALPHA1),
    },
    "randomized-cartpole": {
        "sac": ("SAC", "sac_continuous_cartpole.py", RANDOMIZED_FLAGS),
        "dbc": ("DBC", "dbc_sac.py", RANDOMIZED_FLAGS),
        "deeps": ("DeePS", "deeps_sac.py", RANDOMIZED_FLAGS),
        "deeps-model-only": (
            "DeePS, model only",
            "deeps_sac.py",
            f"{RANDOMIZED_FLAGS} --deeps-coef 0",
        ),
    },
    "crossing": {
        "ppo": ("PPO", "ppo_crossing.py", ""),
        "rapid": ("RAPID", "rapid_ppo.py", ""),
        "dbc": ("DBC", "dbc_ppo_crossing.py", ""),
        "deeps": ("DeePS", "deeps_ppo_crossing.py", ""),
        "deeps-model-only": ("DeePS, model only", "deeps_ppo_crossing.py", "--deeps-coef 0"),
        "deeps-polyak": (
            "DeePS, Polyak target",
            "deeps_ppo_crossing.py",
            "--deeps-target-tau 0.001",
        ),
        # Without T in the target: one sample of W from the observed (on-policy) next states.
        "deeps-observed": (
            "DeePS, observed next states",
            "deeps_ppo_crossing.py",
            "--deeps-next-states observed",
        ),
    },
    # Sparse reward, sigma in FRONTIER_NOISE_LEVELS with 8 noise dimensions, and sigma = 1 with
    # 32 (the "-32d" methods run at sigma = 1 only, see METHOD_NOISE_LEVELS).
    "noise-frontier": {
        "sac-alpha1": ("SAC, α₀ = 1", "sac_continuous_cartpole.py", ALPHA1),
        "deeps-alpha1": ("DeePS, α₀ = 1", "deeps_sac.py", ALPHA1),
        "deeps": ("DeePS", "deeps_sac.py", ""),
        "sac-alpha1-32d": (
            "SAC, α₀ = 1, 32 dims",
            "sac_continuous_cartpole.py",
            f"{ALPHA1} --noise-dims 32",
        ),
        "deeps-alpha1-32d": ("DeePS, α₀ = 1, 32 dims", "deeps_sac.py", f"{ALPHA1} --noise-dims 32"),
        "deeps-32d": ("DeePS, 32 dims", "deeps_sac.py", "--noise-dims 32"),
        "deeps-model-only-alpha1": (
            "DeePS, model only, α₀ = 1",
            "deeps_sac.py",
            f"--deeps-coef 0 {ALPHA1}",
        ),
        # SAC at a standard SAC's values, and DeePS at the same (sigma = 2 and 4; 32 dims at 1)
        "sac-standard": ("SAC, standard values", "sac_continuous_cartpole.py", STANDARD_SAC),
        "deeps-standard": ("DeePS, standard values", "deeps_sac.py", STANDARD_SAC),
        "sac-standard-32d": (
            "SAC, standard values, 32 dims",
            "sac_continuous_cartpole.py",
            f"{STANDARD_SAC} --noise-dims 32",
        ),
        "deeps-standard-32d": (
            "DeePS, standard values, 32 dims",
            "deeps_sac.py",
            f"{STANDARD_SAC} --noise-dims 32",
        ),
        # SAC at alpha_0 = 1 with one of a standard SAC's values at a time (sigma = 2): which
        # of them keeps sac-standard from collapsing where sac-alpha1 does
        **{
            method: (f"SAC, α₀ = 1, {label}", "sac_continuous_cartpole.py", flags)
            for method, (_, label, flags) in zip(ONE_VALUE_METHODS, STANDARD_ONE_AT_A_TIME)
        },
    },
}
# The randomized-reward task of randomized-cartpole on noise-frontier's axis: where SAC, DBC and
# DeePS separate once SAC reaches 200 at every sigma of the paper's grid.
_RANDOMIZED_BASE = {m: METHODS["randomized-cartpole"][m] for m in ("sac", "dbc", "deeps")}
METHODS["randomized-frontier"] = {
    **_RANDOMIZED_BASE,
    **{
        f"{m}-32d": (f"{label}, 32 dims", script, f"{flags} --noise-dims 32")
        for m, (label, script, flags) in _RANDOMIZED_BASE.items()
    },
}
# MuJoCo locomotion with distractors (SPEC 12): a standard SAC's values where the scripts have
# the flag (CleanRL's sac_continuous_action.py), no initial burst, 100,000 steps.
MUJOCO_FLAGS = f"{STANDARD_SAC} --eval-frequency 5000 --eval-episodes 10"
MUJOCO_TASKS = {
    "halfcheetah": ("HalfCheetah", "HalfCheetah-v5"),
    "walker2d": ("Walker2d", "Walker2d-v5"),
}
_MUJOCO_BASE = {
    "sac": ("SAC", "sac_continuous_cartpole.py", ""),
    "dbc": ("DBC", "dbc_sac.py", ""),
    "deeps": ("DeePS", "deeps_sac.py", ""),
    "deeps-model-only": ("DeePS, model only", "deeps_sac.py", "--deeps-coef 0"),
}
METHODS["mujoco-distractors"] = {
    f"{m}-{task}{suffix}": (
        f"{label}, {task_label}{label_suffix}",
        script,
        f"--env-id {env_id} {MUJOCO_FLAGS} --noise-dims {dims} {flags}".strip(),
    )
    for task, (task_label, env_id) in MUJOCO_TASKS.items()
    for suffix, label_suffix, dims in (("", "", 0), ("-32d", ", 32 dims", 32))
    for m, (label, script, flags) in _MUJOCO_BASE.items()
}
# The experiments that lay methods along the noise axis (a frontier plot beside the per-run table).
FRONTIER_EXPERIMENTS = ("noise-frontier", "randomized-frontier")

# Methods that run at some noise levels only (default: every level of the grid).
METHOD_NOISE_LEVELS = {
    experiment: {m: (1.0,) for m in METHODS[experiment] if m.endswith("-32d")}
    for experiment in FRONTIER_EXPERIMENTS
}
# the standard-values arms where SAC at alpha_0 = 1 collapses: sigma = 2 and 4
METHOD_NOISE_LEVELS["noise-frontier"].update(
    {"sac-standard": (2.0, 4.0), "deeps-standard": (2.0, 4.0)}
    | {method: (2.0,) for method in ONE_VALUE_METHODS}
)
DEFAULT_NOISE_LEVELS = {experiment: FRONTIER_NOISE_LEVELS for experiment in FRONTIER_EXPERIMENTS}
# The distractors are N(0, 1); the methods without them append none (--noise-dims 0).
DEFAULT_NOISE_LEVELS["mujoco-distractors"] = (1.0,)
# Run lengths other than the scripts' own (50,000 SAC-family steps): --total-timesteps overrides.
DEFAULT_TOTAL_TIMESTEPS = {"mujoco-distractors": 100_000}

# Points that two experiments share: a frontier's methods at sigma = 1 with 8 noise dimensions
# are those of the paper's grid on the same task (same script, flags and noise, so the same
# command). They run and are read in that grid's folder, once for both.
SHARED_POINTS = {
    "noise-frontier": ("sparse-cartpole", (1.0,)),
    "randomized-frontier": ("randomized-cartpole", (1.0,)),
}


def shared_with(experiment: str, method: str, noise: Optional[float]) -> Optional[str]:
    """The experiment whose folder holds this point's runs, where another holds them."""
    other, levels = SHARED_POINTS.get(experiment, (None, ()))
    if other is None or noise not in levels or method not in METHODS[other]:
        return None
    return other if METHODS[other][method][1:] == METHODS[experiment][method][1:] else None


# What the paper reports (SPEC 10); its Table 2 and 3 bodies were lost with the extraction.
PAPER_RESULTS = {
    "sparse-cartpole": "SAC about 200 at sigma = 0, then fails as the noise grows; DBC never "
    "optimal; DeePS above SAC with noise; DeePS w/ ir above DeePS; no constraint fails; "
    "projection at least as good as normalize (20 runs, last 10 evaluation episodes).",
    "randomized-cartpole": "DeePS +53.5% over SAC and +79.0% over DBC on average; DBC only "
    "marginally ahead of DeePS at sigma = 0 (20 runs).",
    "crossing": "test: DeePS 0.403, PPO and DBC about 0.224, RAPID about 0.202; DBC best on "
    "train (5 runs; 100 train / 30 test episodes).",
    "noise-frontier": "none: this experiment is the project's extension. The paper's SAC rows "
    "use the initial temperature 0.01; the alpha_0 = 1 rows are a standard SAC's.",
    "randomized-frontier": "none: this experiment is the project's extension. The paper's "
    "randomized-reward grid stops at sigma = 1 with 8 noise dimensions.",
    "mujoco-distractors": "none: this experiment is the project's extension. The paper's "
    "continuous-control evidence is the cart-pole alone.",
}

PAPER_EXPERIMENTS = ("sparse-cartpole", "randomized-cartpole", "crossing")
EXTENSIONS = (*FRONTIER_EXPERIMENTS, "mujoco-distractors")  # the project's own, not the paper's


@dataclass(frozen=True)
class Job:
    """One script invocation of a grid."""

    name: str
    method: str
    noise: Optional[float]
    seed: int
    command: tuple[str, ...]
    run_path: Path
    log_path: Path


def learning_starts(script: str, flags: str) -> Optional[int]:
    """The step a SAC-family run starts learning at: its `--learning-starts` flag, else the
    script's default (read from its Args); None for a script without one (the PPO family)."""
    given = re.search(r"--learning-starts (\d+)", flags)
    if given:
        return int(given.group(1))
    default = re.search(
        r"^    learning_starts: int = ([\d_]+)$", (PROJECT_DIR / script).read_text(), re.M
    )
    return int(default.group(1).replace("_", "")) if default else None


def run_name(method: str, noise: Optional[float], seed: int, total_timesteps: Optional[int]) -> str:
    name = method if noise is None else f"{method}__noise{float(noise)}"
    name += f"__seed{seed}"
    return name if total_timesteps is None else f"{name}__steps{total_timesteps}"


def build_grid(
    experiment: str,
    seeds: int,
    root: str = "bench_runs",
    noise_levels: Optional[tuple[float, ...]] = None,
    total_timesteps: Optional[int] = None,
    methods: Optional[tuple[str, ...]] = None,
    first_seed: int = 1,
    python: str = sys.executable,
) -> list[Job]:
    """Every (method, setting, seed) invocation of an experiment, in a stable order."""
    table = METHODS[experiment]
    unknown = sorted(set(methods or ()) - set(table))
    if unknown:
        raise ValueError(f"unknown methods {unknown} for {experiment}; choose from {list(table)}")
    if seeds < 1:
        raise ValueError(f"seeds must be >= 1, got {seeds}")
    settings: tuple[Optional[float], ...] = (None,)
    if experiment != "crossing":
        default = DEFAULT_NOISE_LEVELS.get(experiment, NOISE_LEVELS)
        settings = tuple(noise_levels) if noise_levels is not None else default
    jobs = []
    for seed in range(first_seed, first_seed + seeds):
        for noise in settings:
            for method in methods or tuple(table):
                only_at = METHOD_NOISE_LEVELS.get(experiment, {}).get(method)
                if only_at is not None and noise not in only_at:
                    continue
                _, script, flags = table[method]
                name = run_name(method, noise, seed, total_timesteps)
                out = Path(root) / (shared_with(experiment, method, noise) or experiment)
                script_path = os.path.relpath(PROJECT_DIR / script)
                command = [python, script_path, *flags.split(), "--seed", str(seed)]
                if noise is not None:
                    command += ["--noise", str(float(noise))]
                steps = total_timesteps or DEFAULT_TOTAL_TIMESTEPS.get(experiment)
                if steps is not None:
                    command += ["--total-timesteps", str(steps)]
                starts = learning_starts(script, flags)
                if total_timesteps is not None and starts is not None and starts > steps:
                    # a smaller sweep shorter than the run's random steps learns at its last step
                    # (the scripts refuse --learning-starts above --total-timesteps)
                    command += ["--learning-starts", str(steps)]
                command += ["--run-dir", str(out), "--run-name", name]
                jobs.append(
                    Job(
                        name,
                        method,
                        noise,
                        seed,
                        tuple(command),
                        out / name,
                        out / "logs" / f"{name}.log",
                    )
                )
    return jobs
