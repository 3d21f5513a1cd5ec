"""The commit check: do the commits a results table draws on compute what the final code does?

A table's cells can hold runs made at several commits. For every (commit, method) among an
experiment's runs, the check makes a short run of that method, same seed, same setting, once
with the scripts at that commit and once at the final code (HEAD), here, one torch thread each,
and compares the two summaries bitwise: every metric, curve and diagnostic, the timings and the
recorded code version and arguments aside. Identical short runs do not prove the full runs
identical, but a commit whose update differs from the final code's shows up within its first
updates (every update feeds the next). A commit at which the method's script and envs.py are
byte for byte the final code's (the scripts import nothing else of the project) computes what
the final code does on this machine by construction: it is reported as "same source" and not
rerun."""

from __future__ import annotations

import json
import shlex
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from bench.experiments import METHODS, PROJECT_DIR, Job
from bench.local import run_job
from bench.options import CheckOptions
from bench.runs import load_runs, read_summary

CHECK_SEED = 1
# Short runs that reach every update rule: the SAC family past its burst of updates and through
# two evaluations, the PPO family through several PPO updates, RAPID's imitation steps, DeePS's
# switch to its auxiliary loss, and one unseen-layout evaluation.
SAC_SHORT_RUN = (
    "--total-timesteps 1000 --learning-starts 300 --eval-frequency 500 --eval-episodes 2"
)
PPO_SHORT_RUN = (
    "--total-timesteps 2048 --eval-frequency 1024 --eval-episodes 2 "
    "--unseen-eval-frequency 2048 --unseen-eval-episodes 1"
)
SHORT_RUNS = {
    "sac_continuous_cartpole.py": SAC_SHORT_RUN,
    "dbc_sac.py": SAC_SHORT_RUN,
    "deeps_sac.py": SAC_SHORT_RUN,
    "ppo_crossing.py": PPO_SHORT_RUN,
    "rapid_ppo.py": PPO_SHORT_RUN,
    "dbc_ppo_crossing.py": PPO_SHORT_RUN,
    "deeps_ppo_crossing.py": f"{PPO_SHORT_RUN} --aggregation-start 1024",
}
# What a method's computation is made of: its script and the environments beside it.
COMPUTING_FILES = ("envs.py",)
SAME_SOURCE = "same source: the script and envs.py are the final code's"
# What a summary records about the run rather than computes: not compared.
NOT_COMPARED = {
    "code_version",
    "args",
    "wall_time",
    "sps",
    "train_sps",
    "eval_time",
    "unseen_eval_time",
    "interrupted",
}


@dataclass(frozen=True)
class Pair:
    """One (commit, method) of a table, with the setting its short runs use."""

    experiment: str
    commit: str
    method: str
    noise: Optional[float]
    runs: int
    """the table's runs of the method made at the commit"""


def table_pairs(experiment: str, runs: list[dict]) -> list[Pair]:
    """Every (commit, method) among the runs, with the lowest noise level it has runs at and
    their number, in a stable order."""
    found: dict[tuple[str, str], list[Optional[float]]] = {}
    for run in runs:
        key = (run["summary"].get("code_version") or "unknown", run["method"])
        found.setdefault(key, []).append(run["noise"])
    return [
        Pair(
            experiment,
            commit,
            method,
            min(noises, key=lambda n: -1.0 if n is None else n),
            len(noises),
        )  # fmt: skip
        for (commit, method), noises in sorted(found.items())
    ]


def made_at(pairs: list[Pair], commits: list[str]) -> list[Pair]:
    """The pairs made at one of `commits` (prefixes of the commit hash); all when none given."""
    if not commits:
        return pairs
    return [p for p in pairs if any(p.commit.startswith(c[:12]) for c in commits)]


def differences(a: dict, b: dict, where: str = "") -> list[str]:
    """The paths at which two summaries differ (values compared exactly; NOT_COMPARED left out
    at the top level; a key in one summary only is not a difference: an older script may record
    fewer diagnostics)."""
    if isinstance(a, dict) and isinstance(b, dict):
        keys = [k for k in a if k in b and not (not where and k in NOT_COMPARED)]
        return [d for k in keys for d in differences(a[k], b[k], f"{where}/{k}")]
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [f"{where} (length {len(a)} vs {len(b)})"]
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in differences(x, y, f"{where}[{i}]")]
    return [] if a == b or (a != a and b != b) else [where or "/"]  # NaN equals NaN


def short_job(pair: Pair, code_dir: Path, out_dir: Path, label: str) -> Job:
    """The short run of the pair's method with the scripts in `code_dir`."""
    _, script, flags = METHODS[pair.experiment][pair.method]
    name = f"{pair.method}__{label}"
    command = [sys.executable, str(code_dir / script), *flags.split(), *SHORT_RUNS[script].split()]
    command += ["--seed", str(CHECK_SEED), "--no-progress-bar"]
    if pair.noise is not None:
        command += ["--noise", str(float(pair.noise))]
    command += ["--run-dir", str(out_dir), "--run-name", name]
    return Job(name, pair.method, pair.noise, CHECK_SEED, tuple(command), out_dir / name,
               out_dir / "logs" / f"{name}.log")  # fmt: skip


def git(*args: str, cwd: Path = PROJECT_DIR) -> str:
    return subprocess.run(
        ["git", *args], cwd=cwd, check=True, capture_output=True, text=True
    ).stdout.strip()


def checkout(commit: str, dest: Path, repo: Path = PROJECT_DIR) -> Path:
    """The repository's files at `commit` in `dest` (a detached worktree)."""
    if not dest.exists():
        git("worktree", "add", "--detach", "--force", str(dest), commit, cwd=repo)
    return dest


FINAL_ITSELF = "the final code itself"


def agrees(outcome: dict) -> bool:
    """Whether the pair computes what the final code does."""
    return outcome["result"] in ("identical", FINAL_ITSELF, SAME_SOURCE)


def same_source(commit: str, head: str, script: str, repo: Path = PROJECT_DIR) -> bool:
    """Whether the script and envs.py are byte for byte the same at the two commits."""
    diff = ["git", "diff", "--quiet", commit, head, "--", script, *COMPUTING_FILES]
    return subprocess.run(diff, cwd=repo).returncode == 0


def run_short(job: Job, cwd: Path) -> tuple[Optional[dict], str]:
    """The job's summary, or None and why not."""
    code = run_job(job, str(cwd))
    summary, why = read_summary(job.run_path)
    if code != 0 or summary is None:
        return None, f"failed (exit {code}; log {job.log_path})"
    return summary, ""


def check_pairs(pairs: list[Pair], work_dir: Path, repo: Path = PROJECT_DIR) -> list[dict]:
    """Each pair's outcome: "identical", "differs" with the paths that differ, or why it could
    not be compared. The final code is HEAD; a pair at HEAD itself, or at a commit whose script
    and envs.py are HEAD's, is not rerun."""
    head = git("rev-parse", "HEAD", cwd=repo)
    trees = {head[:12]: checkout(head, work_dir / "code" / head[:12], repo)}
    finals: dict[tuple[str, str, Optional[float]], tuple[Optional[dict], str]] = {}
    outcomes = []
    for pair in pairs:
        outcome = {"pair": pair, "final": head[:12]}
        if head.startswith(pair.commit):
            outcomes.append({**outcome, "result": FINAL_ITSELF})
            continue
        try:
            full = git("rev-parse", "--verify", f"{pair.commit}^{{commit}}", cwd=repo)
        except subprocess.CalledProcessError:
            outcomes.append(
                {**outcome, "result": f"not a commit of this repository: {pair.commit}"}
            )
            continue
        if same_source(full, head, METHODS[pair.experiment][pair.method][1], repo):
            outcomes.append({**outcome, "result": SAME_SOURCE})
            print(f"{pair.experiment} {pair.commit} {pair.method}: {SAME_SOURCE}", flush=True)
            continue
        tree = trees.setdefault(pair.commit, checkout(full, work_dir / "code" / pair.commit, repo))
        key = (pair.experiment, pair.method, pair.noise)
        if key not in finals:
            out = work_dir / "runs" / "final" / pair.experiment
            finals[key] = run_short(
                short_job(pair, trees[head[:12]], out, "final"), trees[head[:12]]
            )
        out = work_dir / "runs" / pair.commit / pair.experiment
        at_commit, why = run_short(short_job(pair, tree, out, pair.commit), tree)
        final, final_why = finals[key]
        if at_commit is None or final is None:
            result = f"at the commit: {why}" if at_commit is None else f"final code: {final_why}"
            outcomes.append({**outcome, "result": result})
            continue
        diff = differences(at_commit, final)
        outcomes.append(
            {**outcome, "result": "identical" if not diff else "differs", "differences": diff}
        )
        print(
            f"{pair.experiment} {pair.commit} {pair.method}: {outcomes[-1]['result']}", flush=True
        )
    return outcomes


def format_check(outcomes: list[dict], command: str) -> str:
    """The check's Markdown page: one row per (experiment, commit, method)."""
    finals = sorted({o["final"] for o in outcomes})
    lines = [
        "# Commit check",
        "",
        f"`{command}`: for every commit that a results table's runs were made at, a short run of "
        "each of its methods, same seed and setting, at that commit and at the final code "
        f"({', '.join(f'`{f}`' for f in finals)}), on one machine with one torch thread each, "
        "compared bitwise: every metric, curve and diagnostic of the two summary.json files "
        "(timings, the code version and the arguments aside). Short runs (SAC family: "
        f"`{SAC_SHORT_RUN}`; PPO family: `{PPO_SHORT_RUN}`, DeePS with `--aggregation-start "
        f"1024` so that its loss is on) with seed {CHECK_SEED}. A commit whose update differs "
        "from the final code's differs within its first updates, since each update feeds the "
        "next; identical short runs do not show the full runs identical beyond the steps run. "
        "A commit whose script and envs.py are the final code's byte for byte is not rerun: "
        "it computes the same by construction (the scripts import nothing else of the project).",
        "",
        "| experiment | commit | method | sigma | runs in the table | result |",
        "|---|---|---|---|---|---|",
    ]
    for o in outcomes:
        p = o["pair"]
        result = o["result"]
        if o.get("differences"):
            shown = ", ".join(f"`{d}`" for d in o["differences"][:3])
            result += f" ({len(o['differences'])} values, first {shown})"
        sigma = "–" if p.noise is None else f"{p.noise:g}"
        lines.append(
            f"| {p.experiment} | `{p.commit}` | {p.method} | {sigma} | {p.runs} | {result} |"
        )
    return "\n".join(lines) + "\n"


def commit_check(
    experiments: list[str],
    root: str,
    out: Path,
    work_dir: Optional[str] = None,
    commits: Optional[list[str]] = None,
) -> list[dict]:
    """Checks the commits of the experiments' runs under `root` (only those made at `commits`,
    given as prefixes, when given) and writes the page `out` (and its outcomes as JSON beside
    it)."""
    pairs = [p for e in experiments for p in table_pairs(e, load_runs(e, root))]
    pairs = made_at(pairs, commits or [])
    command = ["python", "benchmark.py", "check", "--experiments", *experiments, "--root", root]
    if commits:
        command += ["--commits", *commits]
    if str(out) != CheckOptions.out:
        command += ["--out", str(out)]
    command = shlex.join(command)
    with tempfile.TemporaryDirectory(dir=work_dir) as tmp:
        outcomes = check_pairs(pairs, Path(tmp))
        for tree in (Path(tmp) / "code").glob("*"):
            git("worktree", "remove", "--force", str(tree))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(format_check(outcomes, command))
    records = [
        {**{k: v for k, v in o.items() if k != "pair"}, **o["pair"].__dict__} for o in outcomes
    ]
    out.with_suffix(".json").write_text(json.dumps(records, indent=1) + "\n")
    return outcomes
