"""The run plumbing each of the seven scripts holds inline (its run flags, flag rules, the code
version, NaN checks, summary.json, Ctrl-C and SIGTERM), the blocks that must stay the same in
every script, and the promise that a script copied with envs.py runs on its own."""

from __future__ import annotations

import ast
import dataclasses
import hashlib
import importlib
import json
import os
import shutil
import signal
import subprocess
import sys
import types
from pathlib import Path

import pytest
import torch
from conftest import REPO_ROOT

ALL_SCRIPTS = (
    "sac_continuous_cartpole.py",
    "dbc_sac.py",
    "deeps_sac.py",
    "ppo_crossing.py",
    "rapid_ppo.py",
    "dbc_ppo_crossing.py",
    "deeps_ppo_crossing.py",
)
# (first line, last line) of each block that is byte-identical in every script.
SHARED_BLOCKS = {
    "run flags": (
        "    # Run (the same in every script)\n",
        '    """CPU threads of torch; 0: OMP_NUM_THREADS if set, else 1 (small MLPs gain nothing from more)"""\n',
    ),
    "plumbing": (
        "# Run plumbing, the same in every script",
        "        self.signal = signal.Signals(signum).name\n",
    ),
    "prologue": ('if __name__ == "__main__":\n', "    stop = StopRequest()\n"),
}


def module(script: str) -> types.ModuleType:
    return importlib.import_module(script[: -len(".py")])


def block(text: str, first: str, last: str) -> str:
    start = text.index(first)
    return text[start : text.index(last, start) + len(last)]


@pytest.mark.parametrize("name", SHARED_BLOCKS)
def test_shared_blocks_are_byte_identical_in_every_script(name):
    first, last = SHARED_BLOCKS[name]
    texts = {s: block((REPO_ROOT / s).read_text(), first, last) for s in ALL_SCRIPTS}
    reference = texts[ALL_SCRIPTS[0]]
    assert len(reference.splitlines()) > 10
    assert [s for s, text in texts.items() if text != reference] == []


@pytest.mark.parametrize("script", ALL_SCRIPTS)
def test_run_flags_are_the_first_fields_of_args_and_kept_by_eval_model(script):
    """RUN_FLAGS (the flags --eval-model takes from the command line) are the fields of Args'
    first block, in order, plus --eval-episodes."""
    tree = ast.parse((REPO_ROOT / script).read_text())
    args = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "Args")
    names = [s.target.id for s in args.body if isinstance(s, ast.AnnAssign)]
    run_flags = module(script).RUN_FLAGS
    assert run_flags[-1] == "eval_episodes" and "eval_episodes" in names
    assert tuple(names[: len(run_flags) - 1]) == run_flags[:-1]
    assert names[len(run_flags) - 1] == "env_id"  # the env comes first after the run flags


# Flags for which -1 is a valid value, and a value that is not.
INVALID = {"log_std_min": 2.0}  # the policy's log sigma floor must lie below its ceiling, 2


@pytest.mark.parametrize("script", ALL_SCRIPTS)
def test_every_numeric_flag_has_a_rule_and_the_defaults_pass(script):
    """No implicit rule: each int or float flag set to -1 (or to INVALID's value, where -1 is
    valid) is named in check_args' errors."""
    mod = module(script)
    defaults = mod.Args()
    assert mod.check_args(defaults) == []
    numeric = [
        f.name
        for f in dataclasses.fields(defaults)
        if type(getattr(defaults, f.name)) in (int, float)
    ]
    assert "seed" in numeric and len(numeric) > 15
    for name in numeric:
        bad = INVALID.get(name, -1)
        errors = mod.check_args(dataclasses.replace(defaults, **{name: bad}))
        flag = "--" + name.replace("_", "-")
        assert any(e.startswith(f"{flag} must") for e in errors), (name, errors)


@pytest.mark.parametrize("script", ALL_SCRIPTS)
def test_seed_range_follows_the_evaluation_seeds(script):
    mod = module(script)
    assert mod.check_args(mod.Args(seed=999)) == []
    assert mod.check_args(mod.Args(seed=1000)) == ["--seed must lie in 0 .. 999, got 1000"]


@pytest.mark.parametrize("script", ALL_SCRIPTS)
def test_code_version_is_the_commit_only_for_a_tracked_unmodified_script(
    script, tmp_path, monkeypatch
):
    mod = module(script)
    monkeypatch.setattr(mod, "__file__", str(tmp_path / "script.py"))
    monkeypatch.setattr(mod, "envs", types.SimpleNamespace(__file__=str(tmp_path / "envs.py")))
    monkeypatch.setenv("GIT_CEILING_DIRECTORIES", str(tmp_path.parent))  # no repository above
    git = ["git", "-C", str(tmp_path), "-c", "user.name=t", "-c", "user.email=t@t"]

    def content_hash() -> str:
        data = (tmp_path / "script.py").read_bytes() + (tmp_path / "envs.py").read_bytes()
        return "sha256:" + hashlib.sha256(data).hexdigest()[:12]

    def commit(*paths: str) -> str:
        subprocess.run([*git, "add", *paths], check=True)
        subprocess.run([*git, "commit", "-q", "-m", "c"], check=True)
        return subprocess.run(
            [*git, "rev-parse", "--short=12", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()

    (tmp_path / "script.py").write_text("A = 1\n")
    (tmp_path / "envs.py").write_text("B = 1\n")
    assert mod.code_version() == content_hash()  # outside git
    if shutil.which("git") is None:
        pytest.skip("git is not available")
    subprocess.run([*git, "init", "-q"], check=True)
    assert mod.code_version() == content_hash()  # no commit yet
    commit("script.py")
    assert mod.code_version() == content_hash()  # envs.py untracked
    head = commit("envs.py")
    assert mod.code_version() == head and len(head) == 12
    (tmp_path / "other.py").write_text("untracked")
    (tmp_path / "README.md").write_text("docs")
    head = commit("README.md")
    (tmp_path / "README.md").write_text("edited")
    assert mod.code_version() == head  # other files do not count
    (tmp_path / "script.py").write_text("A = 2\n")
    assert mod.code_version() == content_hash() != head
    (tmp_path / "script.py").write_text("A = 1\n")
    subprocess.run([*git, "add", "envs.py"], check=True)
    (tmp_path / "envs.py").write_text("B = 2\n")
    assert mod.code_version() == content_hash()  # a modified envs.py


def test_check_finite_and_divergence_name_the_loss():
    mod = module(ALL_SCRIPTS[0])  # the same block in every script (checked above)
    assert mod.check_finite({"value_loss": torch.tensor(0.5)}, 7) == {"value_loss": 0.5}
    with pytest.raises(FloatingPointError, match="'policy_loss' became nan at step 7"):
        mod.check_finite(
            {"value_loss": torch.tensor(0.5), "policy_loss": torch.tensor(float("nan"))}, 7
        )
    finite = {"qf1_loss": torch.tensor(3.0), "actor_loss": torch.tensor(-1e30)}
    assert mod.divergence(finite, 5) is None
    losses = {**finite, "qf2_loss": torch.tensor(float("inf")), "x": torch.tensor(float("nan"))}
    assert mod.divergence(losses, 5) == "loss 'qf2_loss' became inf at step 5"


def test_invalid_flags_adds_the_run_rules():
    mod = module(ALL_SCRIPTS[0])
    args = types.SimpleNamespace(seed=-3, torch_threads=-1, x=0.5)
    errors = mod.invalid_flags(args, {"x": mod.POSITIVE})
    assert errors == [
        "--seed must lie in 0 .. 999, got -3",
        "--torch-threads must be >= 0, got -1",
    ]


def test_write_summary_leaves_one_whole_file(tmp_path):
    module(ALL_SCRIPTS[0]).write_summary(str(tmp_path), {"metrics": {"x": 1.5}})
    assert [p.name for p in tmp_path.iterdir()] == ["summary.json"]
    assert json.loads((tmp_path / "summary.json").read_text()) == {"metrics": {"x": 1.5}}


def test_stop_request_names_the_signal_and_a_second_one_stops_at_once():
    mod = module(ALL_SCRIPTS[0])
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        stop = mod.StopRequest()
        assert stop.signal is None
        os.kill(os.getpid(), signal.SIGTERM)
        assert stop.signal == "SIGTERM"
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
        assert stop.signal == "SIGTERM"
    finally:
        for s, handler in saved.items():
            signal.signal(s, handler)


def blocked_packages(tmp_path: Path, *names: str) -> str:
    """A folder whose packages `names` fail to import (put first on PYTHONPATH)."""
    folder = tmp_path / "blocked"
    for name in names:
        (folder / name).mkdir(parents=True)
        (folder / name / "__init__.py").write_text(f"raise ImportError('{name} is blocked')\n")
    return str(folder)


def test_envs_needs_only_gymnasium_and_numpy_for_the_cartpole(tmp_path):
    blocked = blocked_packages(tmp_path, "torch", "tyro", "tqdm", "tensorboard", "minigrid")
    code = (
        "import sys, envs\n"
        "env = envs.make_cartpole(noise=1.0)\n"
        "obs, _ = env.reset(seed=0)\n"
        "assert obs.shape == (12,) and 'minigrid' not in sys.modules\n"
        "print('ok')\n"
    )
    result = subprocess.run(
        [sys.executable, "-c", code],
        cwd=REPO_ROOT,
        env={**os.environ, "PYTHONPATH": f"{blocked}{os.pathsep}{REPO_ROOT}"},
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.stdout.strip() == "ok", result.stderr


@pytest.mark.parametrize("script", ALL_SCRIPTS[:3])
def test_a_cartpole_script_copied_with_envs_runs_alone_without_minigrid(script, tmp_path):
    """The two files in an empty folder (no git, no MiniGrid): a short run writes its summary,
    its code version the hash of the two files."""
    folder = tmp_path / "copy"
    folder.mkdir()
    for name in (script, "envs.py"):
        shutil.copy(REPO_ROOT / name, folder / name)
    blocked = blocked_packages(tmp_path, "minigrid")
    argv = [
        *("--total-timesteps", "120", "--learning-starts", "60", "--batch-size", "16"),
        *("--hidden-dim", "16", "--eval-frequency", "120", "--eval-episodes", "2"),
        *("--transition-hidden-dim", "16")[: 2 if script != ALL_SCRIPTS[0] else 0],
        *("--run-name", "r", "--no-progress-bar"),
    ]
    result = subprocess.run(
        [sys.executable, script, *argv],
        cwd=folder,
        env={
            **{k: v for k, v in os.environ.items() if k != "PYTHONPATH"},
            "PYTHONPATH": blocked,
            "OMP_NUM_THREADS": "1",
            "GIT_CEILING_DIRECTORIES": str(tmp_path),
        },
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    summary = json.loads((folder / "runs" / "r" / "summary.json").read_text())
    data = (folder / script).read_bytes() + (folder / "envs.py").read_bytes()
    assert summary["code_version"] == "sha256:" + hashlib.sha256(data).hexdigest()[:12]
    assert summary["metrics"]["num_updates"] == 120 and summary["interrupted"] is False


def test_a_crossing_script_copied_with_envs_runs_alone(tmp_path):
    """deeps_ppo_crossing.py (the longest script) and envs.py in an empty folder, no git."""
    folder = tmp_path / "copy"
    folder.mkdir()
    for name in ("deeps_ppo_crossing.py", "envs.py"):
        shutil.copy(REPO_ROOT / name, folder / name)
    argv = [
        *("--total-timesteps", "256", "--aggregation-start", "128", "--eval-frequency", "256"),
        *("--unseen-eval-frequency", "256", "--eval-episodes", "1", "--unseen-eval-episodes", "1"),
        *("--ranking-buffer-size", "200", "--imitation-batch-size", "16"),
        *("--run-name", "r", "--no-progress-bar"),
    ]
    result = subprocess.run(
        [sys.executable, "deeps_ppo_crossing.py", *argv],
        cwd=folder,
        env={
            **{k: v for k, v in os.environ.items() if k != "PYTHONPATH"},
            "OMP_NUM_THREADS": "1",
            "GIT_CEILING_DIRECTORIES": str(tmp_path),
        },
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    summary = json.loads((folder / "runs" / "r" / "summary.json").read_text())
    data = (folder / "deeps_ppo_crossing.py").read_bytes() + (folder / "envs.py").read_bytes()
    assert summary["code_version"] == "sha256:" + hashlib.sha256(data).hexdigest()[:12]
    assert summary["eval_curve"][0][0] == 256 and len(summary["unseen_layout_success"]) == 32
