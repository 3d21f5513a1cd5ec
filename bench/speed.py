"""`speed`: steps/s of every training script on a short run at its defaults, beside a baseline
revision's, the matmul FLOPs of the SAC family's updates, and the project's speed targets
checked on them, as results/speed.md. The programs that wrap a script's run (short episodes,
the FLOP count) are in bench/speed_programs/."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import fields
from pathlib import Path

import numpy as np

from bench.experiments import PROJECT_DIR, Job
from bench.local import run_job
from bench.options import SpeedOptions
from bench.runs import code_version
from bench.timing import TIMED_BLOCKS, matmul_rate, matmul_time, random_action_sps

SPEED_SCRIPTS = {
    "cartpole": ("sac_continuous_cartpole.py", "dbc_sac.py", "deeps_sac.py"),
    "crossing": ("ppo_crossing.py", "rapid_ppo.py", "dbc_ppo_crossing.py", "deeps_ppo_crossing.py"),
}

# `python -c` programs that run a script as __main__ with its own folder first on sys.path (so a
# baseline copy imports its own envs.py). SHORT_EPISODES cuts every crossing episode at argv[2]

# Programs that run a script as __main__ with its own folder first on sys.path (so a baseline
# copy imports its own envs.py): SHORT_EPISODES cuts every crossing episode at argv[2] steps;
# COUNT_FLOPS writes the matmul FLOPs of the whole run to argv[2].
PROGRAMS = Path(__file__).resolve().parent / "speed_programs"
SHORT_EPISODES = PROGRAMS / "short_episodes.py"
COUNT_FLOPS = PROGRAMS / "count_flops.py"


def export_revision(revision: str, folder: Path) -> Path:
    """The project's files at a git revision, extracted into `folder` (the baseline's scripts)."""
    folder.mkdir(parents=True, exist_ok=True)
    archive = subprocess.run(
        ["git", "-C", str(PROJECT_DIR), "archive", revision], capture_output=True, check=False
    )
    if archive.returncode != 0:
        raise SystemExit(f"error: git archive {revision}: {archive.stderr.decode().strip()}")
    subprocess.run(["tar", "-x", "-C", str(folder)], input=archive.stdout, check=True)
    return folder


def speed_flags(script: str, steps: int) -> list[str]:
    """A short run at the script's defaults, evaluated only at its end."""
    flags = ["--total-timesteps", str(steps), "--eval-frequency", str(steps)]
    if script in SPEED_SCRIPTS["crossing"]:
        flags += ["--unseen-eval-frequency", str(steps)]
    if script == "deeps_ppo_crossing.py":
        flags += ["--aggregation-start", str(steps // 2)]
    return flags


def timed_run(cmd: SpeedOptions, name: str, command: list[str]) -> dict:
    """Runs one speed command (one torch thread) and returns its summary.json."""
    run_path = Path(cmd.root) / name
    command = [*command, "--run-dir", cmd.root, "--run-name", name]
    job = Job(
        name, name, None, 1, tuple(command), run_path, Path(cmd.root) / "logs" / f"{name}.log"
    )
    if run_job(job, ".") != 0:
        raise SystemExit(f"error: {name} failed; log: {job.log_path}")
    return json.loads((run_path / "summary.json").read_text())


def update_matmuls(cmd: SpeedOptions, script_path: Path, name: str) -> dict:
    """Matmul FLOPs per update of a SAC-family script, and the time its matmuls take per update
    replayed alone (`matmul_time`): a 300-step run (100 random steps, then the 100-update burst
    and 1 update per step) under torch's FLOP counter, over its updates."""
    out = Path(cmd.root) / f"{name}.flops"
    flags = ["--total-timesteps", "300", "--learning-starts", "100", "--eval-frequency", "300"]
    command = [sys.executable, str(COUNT_FLOPS), str(script_path), str(out), *flags]
    num_updates = timed_run(cmd, name, command)["metrics"]["num_updates"]
    counted = json.loads(out.read_text())
    return {
        "flops": counted["flops"] / num_updates,
        "matmul_ms": 1e3 * matmul_time(counted["matmuls"]) / num_updates,
    }


def median_timing(timings: list[dict]) -> dict:
    """Each measurement's median over the repeats."""
    return {key: float(np.median([t[key] for t in timings])) for key in timings[0]}


def measure_speed(cmd: SpeedOptions) -> Path:
    """Runs each script (and its baseline copy) one after another and writes results/speed.md."""
    versions = {"": PROJECT_DIR}
    if cmd.baseline:
        versions = {
            "baseline": export_revision(cmd.baseline, Path(cmd.root) / "baseline"),
            "": PROJECT_DIR,
        }
    rate = matmul_rate()
    floor = random_action_sps(cmd.crossing_steps)
    short_floor = random_action_sps(cmd.crossing_steps, episode_length=cmd.short_episode_length)
    stock_floor = random_action_sps(cmd.crossing_steps, stock=True)
    results: dict[tuple[str, str], dict] = {}
    for family, scripts in SPEED_SCRIPTS.items():
        steps = cmd.cartpole_steps if family == "cartpole" else cmd.crossing_steps
        for script in scripts:
            timings: dict[str, list[dict]] = {version: [] for version in versions}
            for repeat in range(cmd.repeats):  # interleaved: a slow spell hits both versions
                for version, folder in versions.items():
                    path, stem = folder / script, f"{version or 'current'}__{Path(script).stem}"
                    stem += f"__{repeat + 1}" if cmd.repeats > 1 else ""
                    flags = speed_flags(script, steps)
                    summary = timed_run(cmd, stem, [sys.executable, str(path), *flags])
                    timing = {"train_sps": summary["train_sps"]}
                    if family == "cartpole":
                        train_time = steps / summary["train_sps"]
                        timing["ms_per_update"] = (
                            1e3 * train_time / summary["metrics"]["num_updates"]
                        )
                    else:
                        short = [sys.executable, str(SHORT_EPISODES), str(path)]
                        short += [str(cmd.short_episode_length), *flags]
                        timing["short_sps"] = timed_run(cmd, f"{stem}__short", short)["train_sps"]
                    timings[version].append(timing)
                    print(script, version or "current", timing)
            for version, folder in versions.items():
                results[script, version] = median_timing(timings[version])
                if family == "cartpole" and not version:  # the FLOP-bound fraction: current code
                    stem = f"current__{Path(script).stem}__flops"
                    results[script, version] |= update_matmuls(cmd, folder / script, stem)
    text = format_speed(cmd, results, rate, (floor, short_floor, stock_floor))
    out = Path(cmd.out_dir) / "speed.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    print(f"wrote {out}")
    return out


def version_cells(results: dict, script: str, key: str, digits: int, baseline: bool) -> list[str]:
    """A script's measurement `key`, and with a baseline: the baseline's, then the speed-up
    (a time per update shrinks, a rate grows)."""
    new = results[script, ""][key]
    if not baseline:
        return [f"{new:.{digits}f}"]
    old = results[script, "baseline"][key]
    speedup = old / new if key.startswith("ms_") else new / old
    return [f"{old:.{digits}f}", f"{new:.{digits}f}", f"{speedup:.2f}x"]


def format_speed(cmd: SpeedOptions, results: dict, rate: float, floors: tuple[float, ...]) -> str:
    """results/speed.md from the measurements of `measure_speed`; floors: the crossing env's
    random-action rates (the scripts' env, the same with short episodes, MiniGrid's own env)."""
    floor, short_floor, stock_floor = floors
    baseline = f" beside the scripts at `{cmd.baseline}`" if cmd.baseline else ""
    command = "python benchmark.py speed" + "".join(
        f" --{field.name.replace('_', '-')} {getattr(cmd, field.name)}"
        for field in fields(SpeedOptions)
        if field.name not in ("root", "out_dir") and getattr(cmd, field.name) != field.default
    )  # the options that change a measurement, where they differ from their defaults
    has_baseline = bool(cmd.baseline)
    sac, ppo = SPEED_SCRIPTS["cartpole"][0], SPEED_SCRIPTS["crossing"][0]
    lines = [
        "# Speed",
        "",
        f"`{command}`: the working tree's scripts (`{code_version()}`){baseline}, one",
        "torch thread each, one run at a time, evaluation time excluded. The same seed and flags in",
        "both columns. "
        + (
            f"Each figure is the median of {cmd.repeats} runs, baseline and current interleaved."
            if cmd.repeats > 1
            else "Each figure is one run: on a shared machine its ratios move by up to about 20%."
        ),
        "",
        "- matmul rate, fp32 512x256 @ 256x256 on one thread (the fastest of "
        f"{TIMED_BLOCKS} timed blocks):",
        f"  {rate / 1e9:.1f} GFLOP/s",
        f"- crossing env with random actions (the PPO family's floor): {floor:.0f} steps/s; with",
        f"  episodes cut at {cmd.short_episode_length} steps: {short_floor:.0f} steps/s",
        "- MiniGrid's own crossing env (its `gen_obs`, which `envs.CrossingEnv` replaces with a",
        f"  numpy view giving the same observations), same wrappers: {stock_floor:.0f} steps/s",
        "",
        f"## SAC family: cart-pole, {cmd.cartpole_steps:,} steps at the defaults (batch 512)",
        "",
        "Time per update includes the step's env step and action. FLOP-bound: the update's matmul",
        "FLOPs (torch's FLOP counter) at the matmul rate above, as a fraction of the time taken.",
        "FLOPs vs SAC: the least a sibling can cost relative to SAC where matmuls bound the update.",
        "Matmuls alone: each matmul of the update (and the step's action), with its shapes and",
        "strides, timed alone on random data (the fastest of "
        f"{TIMED_BLOCKS} timed blocks, as the matmul rate),",
        "summed per update; their share of the time per update bounds what a change that keeps",
        "the matmuls can gain: at most 1 / share.",
        "",
    ]
    header = ["script"]
    header += ["ms/update, baseline", "ms/update", "speed-up"] if has_baseline else ["ms/update"]
    header += ["vs SAC", "matmul GFLOP/update", "FLOPs vs SAC", "FLOP-bound ms"]
    header += ["FLOP-bound fraction", "matmuls alone, ms", "matmul share"]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for script in SPEED_SCRIPTS["cartpole"]:
        new = results[script, ""]
        row = [f"`{script}`", *version_cells(results, script, "ms_per_update", 2, has_baseline)]
        bound_ms = 1e3 * new["flops"] / rate
        row += [f"{new['ms_per_update'] / results[sac, '']['ms_per_update']:.2f}x"]
        row += [
            f"{new['flops'] / 1e9:.2f}",
            f"{new['flops'] / results[sac, '']['flops']:.2f}x",
            f"{bound_ms:.2f}",
            f"{bound_ms / new['ms_per_update']:.2f}",
            f"{new['matmul_ms']:.2f}",
            f"{new['matmul_ms'] / new['ms_per_update']:.2f}",
        ]
        lines.append("| " + " | ".join(row) + " |")
    lines += [
        "",
        f"## PPO family: crossing, {cmd.crossing_steps:,} steps at the defaults",
        "",
        "Steps/s with the random initial policy (~300-step episodes) and, in the last three",
        f"columns, with every episode cut at {cmd.short_episode_length} steps as a trained policy's",
        "are (RAPID's imitation steps and buffer inserts come per finished episode). Per step vs",
        "PPO: time per step relative to `ppo_crossing.py` in the same regime. Of MiniGrid's own",
        "rate: steps/s over the stock env's random-action rate.",
        "",
    ]
    header = ["script"]
    header += ["steps/s, baseline", "steps/s", "speed-up"] if has_baseline else ["steps/s"]
    header += ["of the env rate", "of MiniGrid's own rate", "per step vs PPO"]
    header += ["short episodes: steps/s", "of the env rate", "per step vs PPO"]
    lines += ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for script in SPEED_SCRIPTS["crossing"]:
        new, base = results[script, ""], results[ppo, ""]
        row = [f"`{script}`", *version_cells(results, script, "train_sps", 0, has_baseline)]
        row += [f"{new['train_sps'] / floor:.2f}", f"{new['train_sps'] / stock_floor:.2f}"]
        row += [f"{base['train_sps'] / new['train_sps']:.2f}x"]
        row += [f"{new['short_sps']:.0f}", f"{new['short_sps'] / short_floor:.2f}"]
        row += [f"{base['short_sps'] / new['short_sps']:.2f}x"]
        lines.append("| " + " | ".join(row) + " |")
    lines += [
        "",
        "## Targets",
        "",
        "The project's speed targets, checked on the figures above. The PPO family's floor is given",
        "against both envs: MiniGrid's own (the target's wording) and the scripts' numpy view.",
        "",
        "| target | script | measured | met |",
        "|---|---|---|---|",
    ]
    for target, script, measured, met in speed_targets(results, floors, has_baseline):
        lines.append(f"| {target} | `{script}` | {measured} | {'yes' if met else 'no'} |")
    return "\n".join(lines) + "\n"


# The project's speed targets: SAC 1.5x faster per update than the baseline, DBC and DeePS at most
# 1.3x SAC per update, the PPO family at least half the env's random-action rate, and RAPID,
# DBC-PPO and DeePS-PPO at most 1.5x PPO per step with random and with trained-length episodes.
SAC_SPEEDUP_TARGET, SAC_SIBLING_TARGET = 1.5, 1.3
PPO_FLOOR_TARGET, PPO_SIBLING_TARGET = 0.5, 1.5


def speed_targets(
    results: dict, floors: tuple[float, ...], has_baseline: bool
) -> list[tuple[str, str, str, bool]]:
    """(target, script, measured value, met) for each target the measurements can check; the
    SAC speed-up only with a baseline. floors as in format_speed."""
    floor, _, stock_floor = floors
    sac, ppo = SPEED_SCRIPTS["cartpole"][0], SPEED_SCRIPTS["crossing"][0]
    rows = []
    if has_baseline:
        speedup = results[sac, "baseline"]["ms_per_update"] / results[sac, ""]["ms_per_update"]
        target = f"speed-up per update over the baseline >= {SAC_SPEEDUP_TARGET}x"
        rows.append((target, sac, f"{speedup:.2f}x", speedup >= SAC_SPEEDUP_TARGET))
    for script in SPEED_SCRIPTS["cartpole"][1:]:
        ratio = results[script, ""]["ms_per_update"] / results[sac, ""]["ms_per_update"]
        target = f"time per update <= {SAC_SIBLING_TARGET}x SAC's"
        rows.append((target, script, f"{ratio:.2f}x", ratio <= SAC_SIBLING_TARGET))
    for name, rate in (("MiniGrid's own env", stock_floor), ("the scripts' env", floor)):
        for script in SPEED_SCRIPTS["crossing"]:
            fraction = results[script, ""]["train_sps"] / rate
            target = f"steps/s >= {PPO_FLOOR_TARGET} of {name}'s random-action rate"
            rows.append((target, script, f"{fraction:.2f}", fraction >= PPO_FLOOR_TARGET))
    for script in SPEED_SCRIPTS["crossing"][1:]:
        ratios = [
            results[ppo, ""][key] / results[script, ""][key] for key in ("train_sps", "short_sps")
        ]
        target = f"time per step <= {PPO_SIBLING_TARGET}x PPO's, random / short episodes"
        measured = f"{ratios[0]:.2f}x / {ratios[1]:.2f}x"
        rows.append((target, script, measured, max(ratios) <= PPO_SIBLING_TARGET))
    return rows
