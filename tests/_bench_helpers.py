"""Helpers of the bench package's tests: each experiment's grid written out independently of
bench.experiments.METHODS, a stand-in training script for the launchers' jobs, and run folders
and summaries made up in a test's tmp_path."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
from conftest import REPO_ROOT

import envs
from bench.experiments import Job

NOISES = (0.0, 0.1, 0.2, 0.5, 1.0)


RANDOMIZED = (
    "--sparsity 1.0 --randomize-rewards --hidden-dim 128 --batch-size 1024 --lr-decay 0.99"
).split()


RANDOMIZED_ATTRS = {
    "sparsity": 1.0,
    "randomize_rewards": True,
    "hidden_dim": 128,
    "batch_size": 1024,
    "lr_decay": 0.99,
}


# A standard SAC's values (CleanRL's sac_continuous_action.py) where the scripts have the flag.
STANDARD = (
    *("--batch-size", "256", "--q-lr", "1e-3", "--policy-lr", "3e-4", "--init-alpha", "1.0"),
    *("--learning-starts", "5000", "--no-initial-burst", "--buffer-size", "1000000"),
    *("--tau", "0.005", "--target-network-frequency", "1", "--log-std-min", "-5"),
)
STANDARD_ATTRS = {
    **{"batch_size": 256, "q_lr": 1e-3, "policy_lr": 3e-4, "init_alpha": 1.0, "tau": 0.005},
    **{"learning_starts": 5000, "initial_burst": False, "buffer_size": 1_000_000},
    **{"target_network_frequency": 1, "log_std_min": -5.0},
}


# sac-alpha1 with one of the standard values: method suffix -> (flags, attributes of the Args)
ONE_VALUE = {
    "batch256": (("--batch-size", "256"), {"batch_size": 256}),
    "policy-lr3e-4": (("--policy-lr", "3e-4"), {"policy_lr": 3e-4}),
    "starts5000": (("--learning-starts", "5000"), {"learning_starts": 5000}),
    "no-burst": (("--no-initial-burst",), {"initial_burst": False}),
    "targets1": (("--target-network-frequency", "1"), {"target_network_frequency": 1}),
    "log-std-min-5": (("--log-std-min", "-5"), {"log_std_min": -5.0}),
}


IR, NO_IR = {"intrinsic_reward": True}, {"intrinsic_reward": False}


# experiment -> method -> (script, extra flags, attributes of the parsed Args), written out
# independently of experiments.METHODS.
GRIDS: dict[str, dict[str, tuple[str, tuple[str, ...], dict]]] = {
    "sparse-cartpole": {
        "sac": ("sac_continuous_cartpole.py", (), {"sparsity": 0.01}),
        "dbc": ("dbc_sac.py", (), {**NO_IR, "latent_constraint": "none"}),
        "dbc-ir": ("dbc_sac.py", ("--intrinsic-reward",), {**IR, "latent_constraint": "none"}),
        "dbc-normalize": (
            "dbc_sac.py",
            ("--latent-constraint", "normalize"),
            {**NO_IR, "latent_constraint": "normalize"},
        ),
        "deeps": ("deeps_sac.py", (), {**NO_IR, "latent_constraint": "projection"}),
        "deeps-ir": (
            "deeps_sac.py",
            ("--intrinsic-reward",),
            {**IR, "latent_constraint": "projection"},
        ),
        "deeps-none": (
            "deeps_sac.py",
            ("--latent-constraint", "none"),
            {**NO_IR, "latent_constraint": "none"},
        ),
        "deeps-normalize": (
            "deeps_sac.py",
            ("--latent-constraint", "normalize"),
            {**NO_IR, "latent_constraint": "normalize"},
        ),
        "deeps-normalize-ir": (
            "deeps_sac.py",
            ("--latent-constraint", "normalize", "--intrinsic-reward"),
            {**IR, "latent_constraint": "normalize"},
        ),
        "deeps-model-only": (
            "deeps_sac.py",
            ("--deeps-coef", "0"),
            {**NO_IR, "latent_constraint": "projection", "deeps_coef": 0.0},
        ),
        "deeps-polyak": (
            "deeps_sac.py",
            ("--deeps-target-tau", "0.005"),
            {**NO_IR, "deeps_target_tau": 0.005, "deeps_coef": 0.5},
        ),
        "sac-alpha1": ("sac_continuous_cartpole.py", ("--init-alpha", "1.0"), {"init_alpha": 1.0}),
        "dbc-alpha1": ("dbc_sac.py", ("--init-alpha", "1.0"), {"init_alpha": 1.0, **NO_IR}),
        "deeps-alpha1": ("deeps_sac.py", ("--init-alpha", "1.0"), {"init_alpha": 1.0, **NO_IR}),
    },
    "randomized-cartpole": {
        "sac": ("sac_continuous_cartpole.py", tuple(RANDOMIZED), RANDOMIZED_ATTRS),
        "dbc": ("dbc_sac.py", tuple(RANDOMIZED), {**RANDOMIZED_ATTRS, **NO_IR}),
        "deeps": (
            "deeps_sac.py",
            tuple(RANDOMIZED),
            {**RANDOMIZED_ATTRS, **NO_IR, "latent_constraint": "projection"},
        ),
        "deeps-model-only": (
            "deeps_sac.py",
            (*RANDOMIZED, "--deeps-coef", "0"),
            {**RANDOMIZED_ATTRS, **NO_IR, "deeps_coef": 0.0},
        ),
    },
    "crossing": {
        "ppo": ("ppo_crossing.py", (), {}),
        "rapid": ("rapid_ppo.py", (), {}),
        "dbc": ("dbc_ppo_crossing.py", (), {}),
        "deeps": ("deeps_ppo_crossing.py", (), {}),
        "deeps-model-only": ("deeps_ppo_crossing.py", ("--deeps-coef", "0"), {"deeps_coef": 0.0}),
        "deeps-polyak": (
            "deeps_ppo_crossing.py",
            ("--deeps-target-tau", "0.001"),
            {"deeps_target_tau": 0.001},
        ),
        "deeps-observed": (
            "deeps_ppo_crossing.py",
            ("--deeps-next-states", "observed"),
            {"deeps_next_states": "observed", "deeps_target_tau": 1.0},
        ),
    },
    "noise-frontier": {
        "sac-alpha1": ("sac_continuous_cartpole.py", ("--init-alpha", "1.0"), {"sparsity": 0.01}),
        "deeps-alpha1": ("deeps_sac.py", ("--init-alpha", "1.0"), {"init_alpha": 1.0}),
        "deeps": ("deeps_sac.py", (), {"init_alpha": 0.01, "noise_dims": 8}),
        "sac-alpha1-32d": (
            "sac_continuous_cartpole.py",
            ("--init-alpha", "1.0", "--noise-dims", "32"),
            {"init_alpha": 1.0, "noise_dims": 32},
        ),
        "deeps-alpha1-32d": (
            "deeps_sac.py",
            ("--init-alpha", "1.0", "--noise-dims", "32"),
            {"init_alpha": 1.0, "noise_dims": 32},
        ),
        "deeps-32d": ("deeps_sac.py", ("--noise-dims", "32"), {"noise_dims": 32}),
        "deeps-model-only-alpha1": (
            "deeps_sac.py",
            ("--deeps-coef", "0", "--init-alpha", "1.0"),
            {"deeps_coef": 0.0, "init_alpha": 1.0},
        ),
        "sac-standard": ("sac_continuous_cartpole.py", STANDARD, STANDARD_ATTRS),
        "deeps-standard": ("deeps_sac.py", STANDARD, STANDARD_ATTRS),
        "sac-standard-32d": (
            "sac_continuous_cartpole.py",
            (*STANDARD, "--noise-dims", "32"),
            {**STANDARD_ATTRS, "noise_dims": 32},
        ),
        "deeps-standard-32d": (
            "deeps_sac.py",
            (*STANDARD, "--noise-dims", "32"),
            {**STANDARD_ATTRS, "noise_dims": 32},
        ),
        # alpha_0 = 1 and one standard value at a time
        **{
            f"sac-alpha1-{name}": (
                "sac_continuous_cartpole.py",
                ("--init-alpha", "1.0", *flags),
                {"init_alpha": 1.0, **attrs},
            )
            for name, (flags, attrs) in ONE_VALUE.items()
        },
    },
    "randomized-frontier": {
        "sac": ("sac_continuous_cartpole.py", tuple(RANDOMIZED), RANDOMIZED_ATTRS),
        "dbc": ("dbc_sac.py", tuple(RANDOMIZED), {**RANDOMIZED_ATTRS, "noise_dims": 8}),
        "deeps": ("deeps_sac.py", tuple(RANDOMIZED), {**RANDOMIZED_ATTRS, "init_alpha": 0.01}),
        "sac-32d": (
            "sac_continuous_cartpole.py",
            (*RANDOMIZED, "--noise-dims", "32"),
            {**RANDOMIZED_ATTRS, "noise_dims": 32},
        ),
        "dbc-32d": (
            "dbc_sac.py",
            (*RANDOMIZED, "--noise-dims", "32"),
            {**RANDOMIZED_ATTRS, "noise_dims": 32},
        ),
        "deeps-32d": (
            "deeps_sac.py",
            (*RANDOMIZED, "--noise-dims", "32"),
            {**RANDOMIZED_ATTRS, "noise_dims": 32},
        ),
    },
}


# mujoco-distractors (SPEC 12): CleanRL's SAC values, no burst, 0 or 32 distractor dimensions.
MUJOCO = (*STANDARD, *("--eval-frequency", "5000", "--eval-episodes", "10"))
MUJOCO_ATTRS = {
    **STANDARD_ATTRS,
    **{"eval_frequency": 5000, "eval_episodes": 10},
    **{"lr_decay": 1.0, "sparsity": 0.01, "randomize_rewards": False},
}
GRIDS["mujoco-distractors"] = {
    f"{method}-{task}{suffix}": (
        script,
        ("--env-id", env_id, *MUJOCO, "--noise-dims", str(dims), *extra),
        {**MUJOCO_ATTRS, "env_id": env_id, "noise_dims": dims, **attrs},
    )
    for task, env_id in (("halfcheetah", "HalfCheetah-v5"), ("walker2d", "Walker2d-v5"))
    for suffix, dims in (("", 0), ("-32d", 32))
    for method, script, extra, attrs in (
        ("sac", "sac_continuous_cartpole.py", (), {}),
        ("dbc", "dbc_sac.py", (), {"bisim_coef": 0.5}),
        ("deeps", "deeps_sac.py", (), {"deeps_coef": 0.5}),
        ("deeps-model-only", "deeps_sac.py", ("--deeps-coef", "0"), {"deeps_coef": 0.0}),
    )
}

SETTINGS = {
    "sparse-cartpole": NOISES,
    "randomized-cartpole": NOISES,
    "crossing": (None,),
    "noise-frontier": (1.0, 2.0, 4.0),
    "randomized-frontier": (1.0, 2.0, 4.0),
    "mujoco-distractors": (1.0,),
}


# Methods that run at some settings only: the 32-dimension frontiers at sigma = 1.
ONLY_AT = {
    **{
        ("noise-frontier", m): (1.0,)
        for m in ("sac-alpha1-32d", "deeps-alpha1-32d", "deeps-32d")
        + ("sac-standard-32d", "deeps-standard-32d")
    },
    **{("noise-frontier", m): (2.0, 4.0) for m in ("sac-standard", "deeps-standard")},
    **{("noise-frontier", f"sac-alpha1-{name}"): (2.0,) for name in ONE_VALUE},
    **{("randomized-frontier", m): (1.0,) for m in ("sac-32d", "dbc-32d", "deeps-32d")},
}


# noise-frontier's points that are sparse-cartpole's (same script, flags and noise): they run in
# sparse-cartpole's folder.
SHARED = {
    **{
        ("noise-frontier", m, 1.0): "sparse-cartpole"
        for m in ("sac-alpha1", "deeps-alpha1", "deeps")
    },
    **{("randomized-frontier", m, 1.0): "randomized-cartpole" for m in ("sac", "dbc", "deeps")},
}


def settings_of(experiment: str, method: str) -> tuple:
    return ONLY_AT.get((experiment, method), SETTINGS[experiment])


def options(tokens) -> dict[str, str | None]:
    """The ``--flag value`` / bare ``--flag`` tokens of a command line as a dict; no flag twice."""
    out: dict[str, str | None] = {}
    tokens = list(tokens)
    while tokens:
        flag = tokens.pop(0)
        assert flag.startswith("--") and flag not in out, flag
        out[flag] = tokens.pop(0) if tokens and not tokens[0].startswith("--") else None
    return out


def expected_name(method, noise, seed, steps=None) -> str:
    name = method if noise is None else f"{method}__noise{float(noise)}"
    return f"{name}__seed{seed}" + ("" if steps is None else f"__steps{steps}")


def expected_options(experiment, method, noise, seed, run_dir, steps=None) -> dict:
    out = {**options(GRIDS[experiment][method][1]), "--seed": str(seed)}
    if noise is not None:
        out["--noise"] = str(float(noise))
    if steps is not None or experiment == "mujoco-distractors":  # its runs are 100,000 steps
        out["--total-timesteps"] = str(steps or 100_000)
    name = expected_name(method, noise, seed, steps)
    return {**out, "--run-dir": str(run_dir), "--run-name": name}


def script_of(path: str, cwd: Path) -> Path:
    """The script a command's (possibly relative) path names, checked to exist in the repo."""
    script = (cwd / path).resolve()
    assert script.is_file() and script.parent == REPO_ROOT, script
    return script


def check_job(job: Job, experiment: str, root: Path, steps=None, python=sys.executable) -> None:
    """The job's command line, run name and folders are the ones its method and setting call for."""
    out = root / SHARED.get((experiment, job.method, job.noise), experiment)
    assert job.command[0] == python
    assert script_of(job.command[1], Path.cwd()).name == GRIDS[experiment][job.method][0]
    assert options(job.command[2:]) == expected_options(
        experiment, job.method, job.noise, job.seed, out, steps
    )
    assert job.name == expected_name(job.method, job.noise, job.seed, steps)
    assert job.run_path == out / job.name
    assert job.log_path == out / "logs" / f"{job.name}.log"


# A stand-in for a training script: argv = run path, file of calls, exit code, write summary?
CHILD = """
import os, pathlib, sys
run_path, calls, code, write = sys.argv[1:5]
name = pathlib.Path(run_path).name
with open(calls, "a") as f:
    f.write(name + "\\n")
print("stdout of", name, "threads", os.environ["OMP_NUM_THREADS"], "cwd", os.getcwd())
print("stderr of", name, file=sys.stderr)
if write != "0":  # "1": a summary; other text: the summary of a run that diverged so
    pathlib.Path(run_path).mkdir(parents=True, exist_ok=True)
    diverged = "" if write == "1" else '"diverged": "' + write + '"'
    (pathlib.Path(run_path) / "summary.json").write_text("{" + diverged + "}")
sys.exit(int(code))
"""


def fake_job(tmp_path: Path, name: str, code: int = 0, writes_summary: bool = True) -> Job:
    run_path = tmp_path / "runs" / name
    command = (sys.executable, "-c", CHILD, str(run_path), str(tmp_path / "calls.txt"))
    command += (str(code), str(int(writes_summary)))
    return Job(name, "sac", None, 1, command, run_path, tmp_path / "runs" / "logs" / f"{name}.log")


def calls(tmp_path: Path) -> list[str]:
    path = tmp_path / "calls.txt"
    return sorted(path.read_text().split()) if path.exists() else []


def names(pairs) -> set:
    return {(job.name, code) for job, code in pairs}


def write_run(root: Path, experiment: str, name: str, summary: dict | None = None) -> Path:
    path = root / experiment / name
    path.mkdir(parents=True)
    if summary is not None:
        (path / "summary.json").write_text(json.dumps(summary))
    return path


def as_if_committed(run_path: Path) -> dict:
    """Gives a tiny run made from a checkout with uncommitted .py edits (code_version ending in
    "-dirty") a clean code_version, as a run from a commit has: the reports read only such runs,
    and these tests are about the reports, not about the checkout they run in."""
    summary_path = run_path / "summary.json"
    summary = json.loads(summary_path.read_text())
    if str(summary.get("code_version")).endswith("-dirty"):
        summary["code_version"] = summary["code_version"].removesuffix("-dirty")
        summary_path.write_text(json.dumps(summary))
    return summary


def table_row(text: str, label: str) -> list[str]:
    rows = [line for line in text.splitlines() if line.startswith(f"| {label} |")]
    return [cell.strip() for cell in rows[0].strip("|").split("|")]


def crossing_summary(train, test, unseen=None) -> dict:
    """A crossing summary.json; ``unseen`` = (sampled, greedy) per-layout success, or None for a
    run from before the unseen-layout evaluation."""
    metrics = {"final_train_return": train, "final_test_return": test}
    summary = {"metrics": metrics, "sps": 100.0, "code_version": "abc", "args": {}}
    summary["args"]["total_timesteps"] = 1000
    summary["eval_curve"], summary["train_curve"] = [[1000, test]], [[1000, train]]
    if unseen is not None:
        sampled, greedy = unseen
        layouts = [str(k) for k in envs.ALL_UNSEEN_LAYOUTS]
        summary["unseen_layout_success"] = dict(zip(layouts, sampled))
        summary["unseen_layout_success_greedy"] = dict(zip(layouts, greedy))
        metrics["final_unseen_return"] = 0.5 * float(np.mean(sampled))
        metrics["final_unseen_return_greedy"] = 0.5 * float(np.mean(greedy))
        summary["unseen_curve"] = [[500, 0.1, 0.2], [1000, metrics["final_unseen_return"], 0.4]]
    return summary


def write_curves(root: Path, curves: dict[tuple, list[list[float]]]) -> None:
    """A versioned run per (experiment, method, noise, seed) whose evaluations are the curve."""
    for (experiment, method, noise, seed), curve in curves.items():
        summary = {
            "metrics": {"final_eval_return": curve[-1][1]},
            "eval_curve": curve,
            "sps": 10.0,
            "code_version": "abc",
            "args": {"total_timesteps": 1000},
        }
        write_run(root, experiment, f"{method}__noise{noise}__seed{seed}", summary)


def cell(method, noise, values, metric="final_eval_return") -> list[dict]:
    """Runs of one (method, noise level) cell as load_runs gives them."""
    return [{"method": method, "noise": noise, "summary": {"metrics": {metric: v}}} for v in values]


def hand_probability_of_improvement(x_tasks, y_tasks) -> float:
    """P(X > Y) + P(X = Y) / 2 by counting every pair of runs, averaged over the tasks."""
    per_task = []
    for xs, ys in zip(x_tasks, y_tasks):
        wins = sum(1.0 if x > y else 0.5 if x == y else 0.0 for x in xs for y in ys)
        per_task.append(wins / (len(xs) * len(ys)))
    return float(np.mean(per_task))


def write_summary(root, experiment, name, metrics) -> None:
    folder = root / experiment / name
    folder.mkdir(parents=True)
    value = next(iter(metrics.values()))
    summary = {"metrics": metrics, "sps": 10.0, "args": {"total_timesteps": 1000}}
    summary["code_version"] = "abc"
    summary["eval_curve"] = [[500, value / 2], [1000, value]]
    (folder / "summary.json").write_text(json.dumps(summary))


# summary.json texts that leave a run unfinished, and the words that say why: a file cut short
# while written, an empty one, one that is valid JSON but no object, and an interrupted run's.
UNFINISHED_SUMMARIES = {
    "truncated": ('{"metrics": {"final_eval_return": 12', "corrupt or truncated"),
    "empty": ("", "corrupt or truncated"),
    "not an object": ("[1, 2]", "corrupt or truncated"),
    "interrupted": (
        '{"interrupted": true, "metrics": {"final_eval_return": 12.0}}',
        '"interrupted": true',
    ),
}
