"""Mutation testing of the training scripts' update rules.

Each mutant is one textual change of one rule in one script (a sign, a mask, a detach, a
coefficient, a schedule, min for max, ...). For every mutant the script is changed in a copy
of the repository in a temporary folder and the script's fast rule tests run there; a mutant
is *killed* when a test fails. A mutant that no test can kill because it computes the same
numbers is listed with the reason (``equivalent``). A mutant whose text is no longer found
(the script changed) is an error, so the list cannot go stale silently. The mutants of each
script are in tools/mutants/<script's stem>.json.

    python tools/mutation.py                      # all mutants
    python tools/mutation.py --script ppo_crossing.py --list
    python tools/mutation.py -k clip              # mutants whose name contains "clip"

Exit status 0 when every mutant is killed or marked equivalent. See docs/testing.md.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

REPO_ROOT = Path(__file__).resolve().parents[1]
SAC_FAMILY = ("sac_continuous_cartpole.py", "dbc_sac.py", "deeps_sac.py")
PPO_FAMILY = ("ppo_crossing.py", "rapid_ppo.py", "dbc_ppo_crossing.py", "deeps_ppo_crossing.py")

SAC_FEATURE_TESTS = (
    "tests/test_sac_features.py::test_without_the_initial_burst_learning_makes_one_update_per_step",
    "tests/test_sac_features.py::test_the_policys_log_sigma_spans_its_floor_to_2",
)
# The tests each script's mutants run: its cases of the rule tests (ids name the script) and
# the unit tests of its method.
TESTS = {
    "sac_continuous_cartpole.py": [
        "tests/test_sac_rules.py",
        *SAC_FEATURE_TESTS,
        "-k",
        "sac_continuous_cartpole",
    ],
    **{
        script: [
            "tests/test_sac_rules.py",
            *SAC_FEATURE_TESTS,
            "tests/test_dbc_sac.py",  # with -k, the cases of this script
            "tests/test_deeps_sac.py",
            "tests/test_sac_scripts.py::test_replay_buffer_transitions",
            "tests/test_sac_scripts.py::test_tensorboard_scalars",
            "-k",
            name.split("_")[0],
        ]
        for script, name in (("dbc_sac.py", "dbc_sac"), ("deeps_sac.py", "deeps_sac"))
    },
    **{
        script: [
            "tests/test_ppo_rules.py",
            "tests/test_crossing_units.py",
            "tests/test_crossing_scripts.py::test_rewards_bootstrap_only_true_truncations",
            "tests/test_crossing_scripts.py::test_stored_next_observations_are_final_at_ends",
            "tests/test_crossing_scripts.py::test_ranking_buffer_rows_are_the_episodes_steps",
            "-k",
            keyword,
        ]
        for script, keyword in (
            ("ppo_crossing.py", "ppo_crossing and not dbc and not deeps"),
            ("rapid_ppo.py", "rapid_ppo"),
            # the module-level unit tests of the method have no script in their ids
            ("dbc_ppo_crossing.py", "dbc or bisimulation or reward_decoder"),
            (
                "deeps_ppo_crossing.py",
                "deeps or policy_distance or latent_distance or next_distance or projection"
                " or next_latents",
            ),
        )
    },
}


@dataclass(frozen=True)
class Mutant:
    script: str
    name: str
    rule: str  # what the mutant changes, in words
    old: str
    new: str
    equivalent: Optional[str] = None  # why no test can kill it


# One JSON file per script: its mutants in order, each {"name", "rule": the rule it changes,
# "old": the text to mutate, "new": its mutated form[, "equivalent": why no test can kill it]}.
MUTANTS_DIR = REPO_ROOT / "tools" / "mutants"


def load_mutants(folder: Path = MUTANTS_DIR) -> list[Mutant]:
    """Every script's mutants, from `<folder>/<script's stem>.json`, script by script."""
    mutants = []
    for script in (*SAC_FAMILY, *PPO_FAMILY):
        rows = json.loads((folder / f"{Path(script).stem}.json").read_text())
        mutants += [
            Mutant(script, row["name"], row["rule"], row["old"], row["new"], row.get("equivalent"))
            for row in rows
        ]
    return mutants


MUTANTS: list[Mutant] = load_mutants()


def copy_repository(dest: Path) -> None:
    """The scripts, envs.py, pyproject.toml and tests/ (no git, no runs)."""
    for path in REPO_ROOT.glob("*.py"):
        shutil.copy2(path, dest / path.name)
    shutil.copy2(REPO_ROOT / "pyproject.toml", dest / "pyproject.toml")
    shutil.copytree(
        REPO_ROOT / "tests", dest / "tests", ignore=shutil.ignore_patterns("__pycache__")
    )


def run_tests(workdir: Path, script: str, timeout: int) -> tuple[int, str]:
    """pytest's exit status on the script's tests in ``workdir`` (-1 on timeout) and the first
    failing test (or the last line of pytest's output)."""
    command = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *TESTS[script]]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONDONTWRITEBYTECODE": "1"}
    try:
        result = subprocess.run(
            command, cwd=workdir, env=env, capture_output=True, text=True, timeout=timeout
        )
    except subprocess.TimeoutExpired:
        return -1, f"timeout after {timeout} s"
    lines = result.stdout.strip().splitlines() or [""]
    failed = [line for line in lines if line.startswith(("FAILED", "ERROR"))]
    return result.returncode, (failed or lines)[0 if failed else -1]


# pytest's exit statuses: 1 a test failed, 2 interrupted (an import or collection error of the
# mutant), -1 our timeout. Anything else (usage error, no test collected) is a broken setup.
KILLED_CODES = (1, 2, -1)


def main(argv: Optional[list[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--script", help="only the mutants of this script")
    parser.add_argument("-k", dest="keyword", help="only mutants whose name contains this")
    parser.add_argument("--list", action="store_true", help="list the mutants and exit")
    parser.add_argument("--timeout", type=int, default=600, help="seconds per mutant")
    args = parser.parse_args(argv)
    mutants = [
        m
        for m in MUTANTS
        if (args.script is None or m.script == args.script)
        and (args.keyword is None or args.keyword in m.name)
    ]
    if args.list:
        for m in mutants:
            reason = f"  (equivalent: {m.equivalent})" if m.equivalent else ""
            print(f"{m.script:28} {m.name}{reason}")
        return 0
    sources = {m.script: (REPO_ROOT / m.script).read_text() for m in mutants}
    for m in mutants:
        if (count := sources[m.script].count(m.old)) != 1:
            print(f"error: {m.script} {m.name}: the text to mutate occurs {count} times")
            return 2
    verdicts: dict[str, list[Mutant]] = {"killed": [], "equivalent": [], "SURVIVED": []}
    wrongly_equivalent, start = [], time.time()
    with tempfile.TemporaryDirectory() as tmp:
        workdir = Path(tmp)
        copy_repository(workdir)
        for script in sources:
            code, detail = run_tests(workdir, script, args.timeout)
            if code != 0:
                print(f"error: the tests of {script} do not pass unmutated ({code}): {detail}")
                return 2
        for i, m in enumerate(mutants, 1):
            (workdir / m.script).write_text(sources[m.script].replace(m.old, m.new))
            t0 = time.time()
            code, detail = run_tests(workdir, m.script, args.timeout)
            (workdir / m.script).write_text(sources[m.script])
            if code not in (0, *KILLED_CODES):
                print(f"error: {m.script} {m.name}: pytest exited with {code}: {detail}")
                return 2
            killed = code != 0
            verdict = "killed" if killed else "equivalent" if m.equivalent else "SURVIVED"
            verdicts[verdict].append(m)
            if killed and m.equivalent:
                wrongly_equivalent.append(m)
            elapsed = time.time() - t0
            print(f"[{i}/{len(mutants)}] {verdict:10} {m.script:28} {m.name} ({elapsed:.0f} s)")
            if killed:
                print(f"    {detail}")
    counts = ", ".join(f"{len(ms)} {verdict.lower()}" for verdict, ms in verdicts.items())
    print(f"\n{len(mutants)} mutants: {counts} ({time.time() - start:.0f} s)")
    for m in verdicts["SURVIVED"]:
        print(f"  survived: {m.script} {m.name}")
    for m in wrongly_equivalent:
        print(f"  marked equivalent but killed: {m.script} {m.name}")
    return 1 if verdicts["SURVIVED"] or wrongly_equivalent else 0


if __name__ == "__main__":
    sys.exit(main())
