"""Shared helpers of the SAC-family tests: running a script in-process or as a CLI, reading its
TensorBoard scalars, parsing its ``Args`` docstrings, and tiny batches for the unit tests."""

from __future__ import annotations

import ast
import json
import os
import runpy
import struct
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

torch.set_num_threads(1)

REPO_ROOT = Path(__file__).resolve().parents[1]
SAC, DBC, DEEPS = "sac_continuous_cartpole.py", "dbc_sac.py", "deeps_sac.py"
SCRIPTS = (SAC, DBC, DEEPS)

# A budget that reaches every update: `learning_starts` random steps, then a burst of as many
# updates at once, then one update per step (SPEC 3): 100 + (300 - 100) = 300 updates.
TOTAL_STEPS, LEARNING_STARTS, LOG_FREQUENCY, EVAL_FREQUENCY, EVAL_EPISODES = 300, 100, 10, 150, 2
EXPECTED_UPDATES = LEARNING_STARTS + (TOTAL_STEPS - LEARNING_STARTS)
NOISE = 0.1
TINY_ARGS = (
    f"--total-timesteps {TOTAL_STEPS} --learning-starts {LEARNING_STARTS} --batch-size 32 "
    f"--buffer-size 1000 --hidden-dim 32 --eval-frequency {EVAL_FREQUENCY} "
    f"--eval-episodes {EVAL_EPISODES} --log-frequency {LOG_FREQUENCY} --noise {NOISE}"
).split()
# The representation models of DBC / DeePS are shrunk too (their default width is 512).
SMALL_MODEL = ("--transition-hidden-dim", "32")
# Extra flags of the smoke runs that several test files share (one cached run per config).
SMOKE = ("--save-model",)

# (script, extra flags) of every configuration the smoke tests run; ids name them in reports.
CONFIGS = {
    "sac": (SAC, ()),
    "dbc-none-ir": (DBC, (*SMALL_MODEL, "--latent-constraint", "none", "--intrinsic-reward")),
    "dbc-normalize-ir": (
        DBC,
        (*SMALL_MODEL, "--latent-constraint", "normalize", "--intrinsic-reward"),
    ),
    "deeps-projection": (DEEPS, (*SMALL_MODEL, "--latent-constraint", "projection")),
    "deeps-normalize-ir": (
        DEEPS,
        (*SMALL_MODEL, "--latent-constraint", "normalize", "--intrinsic-reward"),
    ),
    "deeps-none": (DEEPS, (*SMALL_MODEL, "--latent-constraint", "none")),
}


@dataclass
class Run:
    """One finished in-process run: its folder, summary.json, and the script's globals."""

    path: Path
    summary: dict
    namespace: dict
    _scalars: dict | None = field(default=None, repr=False)

    @property
    def scalars(self) -> dict[str, list[tuple[int, float]]]:
        """TensorBoard scalars of the run, tag -> [(step, value), ...] (read once)."""
        if self._scalars is None:
            self._scalars = read_scalars(self.path)
        return self._scalars


def run_in_process(script: str, argv: list[str]) -> dict:
    """Runs ``script`` as ``__main__`` with ``sys.argv`` patched; returns its globals."""
    saved = sys.argv
    sys.argv = [script, *argv]
    try:
        return runpy.run_path(str(REPO_ROOT / script), run_name="__main__")
    finally:
        sys.argv = saved


def run_tiny(script: str, run_dir: Path, run_name: str, *extra: str) -> Run:
    """A tiny training run of ``script`` (TINY_ARGS plus ``extra``) into ``run_dir/run_name``."""
    argv = [*TINY_ARGS, "--run-dir", str(run_dir), "--run-name", run_name, *extra]
    namespace = run_in_process(script, argv)
    path = run_dir / run_name
    with open(path / "summary.json") as f:
        summary = json.load(f)
    return Run(path, summary, namespace)


def read_scalars(path: Path) -> dict[str, list[tuple[int, float]]]:
    """All scalars of the TensorBoard event file(s) in ``path``."""
    acc = EventAccumulator(str(path))
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def read_tensor_tags(path: Path) -> list[str]:
    """Tensor tags (text summaries such as the hyperparameter table) of the event file."""
    acc = EventAccumulator(str(path))
    acc.Reload()
    return acc.Tags()["tensors"]


@pytest.fixture(scope="session")
def tiny_runs(tmp_path_factory):
    """Factory of tiny runs, cached for the session: ``tiny_runs(config, *extra, repeat=0)``.

    Tests that ask for the same configuration, flags and ``repeat`` share one run; another
    ``repeat`` runs the same command again (the determinism tests).
    """
    cache: dict[tuple, Run] = {}
    root = tmp_path_factory.mktemp("runs")

    def get(config: str, *extra: str, repeat: int = 0) -> Run:
        key = (config, *extra, repeat)
        if key not in cache:
            script, flags = CONFIGS[config]
            name = f"{config}-{len(cache)}"
            cache[key] = run_tiny(script, root, name, *flags, *extra)
        return cache[key]

    return get


def run_cli(script: str, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    """The script as a real command line, one torch thread, in ``cwd``."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "COLUMNS": "100"}
    return subprocess.run(
        [sys.executable, str(REPO_ROOT / script), *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


def help_text(script: str, capsys) -> str:
    """The ``--help`` output of ``script`` (run in-process; tyro exits 0 after printing it)."""
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_info:
        run_in_process(script, ["--help"])
    assert exit_info.value.code == 0
    return capsys.readouterr().out.replace("│", " ")


def args_docstrings(script: str) -> dict[str, tuple[str, str]]:
    """Field name -> (annotation source, docstring) of the script's ``Args`` (every flag: the
    scripts are self-contained), read from its source with ``ast`` (independently of tyro)."""
    tree = ast.parse((REPO_ROOT / script).read_text())
    cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "Args")
    fields, body = {}, cls.body
    for stmt, nxt in zip(body, [*body[1:], None]):
        if isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name):
            doc = ""
            if isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant):
                doc = nxt.value.value
            fields[stmt.target.id] = (ast.unparse(stmt.annotation), doc)
    return fields


def squash(text: str) -> str:
    """``text`` with every run of whitespace made one space (help text wraps lines)."""
    return " ".join(text.split())


OBS_DIM = 4 + 8  # the cart-pole state and its default 8 noise dimensions


def encoder_and_model(module, seed: int = 0, max_norm: float | None = None):
    """A seeded encoder (OBS_DIM -> 50) and forward model (hidden 64, 1 action) of ``module``."""
    torch.manual_seed(seed)
    encoder = module.Encoder(OBS_DIM, 50, max_norm)
    return encoder, module.TransitionModel(50, 1, 64, max_norm)


def make_batch(
    batch_size: int = 8, obs_dim: int = OBS_DIM, action_dim: int = 1, seed: int = 0
) -> dict[str, torch.Tensor]:
    """A replay-buffer-like batch of random transitions (rewards in {0, 1})."""
    g = torch.Generator().manual_seed(seed)
    return {
        "obs": torch.randn(batch_size, obs_dim, generator=g),
        "next_obs": torch.randn(batch_size, obs_dim, generator=g),
        "actions": torch.rand(batch_size, action_dim, generator=g) * 2 - 1,
        "rewards": (torch.rand(batch_size, 1, generator=g) < 0.5).float(),
        "dones": torch.zeros(batch_size, 1),
    }


def grads_are_none(module: torch.nn.Module) -> bool:
    return all(p.grad is None for p in module.parameters())


def grads_are_nonzero(module: torch.nn.Module) -> bool:
    return any(p.grad is not None and p.grad.abs().sum() > 0 for p in module.parameters())


def manual_eval_returns(module, encoder, actor, args, seed: int, episodes: int) -> np.ndarray:
    """Undiscounted env return of one tanh(mean) episode per seed seed, seed+1, ..., each in a
    fresh single eval env of ``module`` (the per-env seeds a vector env's reset(seed) uses)."""
    returns = np.zeros(episodes)
    for i in range(episodes):
        env = module.make_env(args, evaluation=True)
        obs, _ = env.reset(seed=seed + i)
        done = False
        while not done:
            with torch.no_grad():
                mean, _ = actor(encoder(torch.as_tensor(obs).unsqueeze(0)))
            obs, reward, terminated, truncated, _ = env.step(torch.tanh(mean)[0].numpy())
            returns[i] += reward
            done = terminated or truncated
        env.close()
    return returns


def assert_plot_image(png: Path) -> None:
    """A real PNG image whose colored lines (not white, gray or black) cross most of its width:
    the plotted curves, not a legend alone, which would cover a few columns."""
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5_000
    width, height = struct.unpack(">II", data[16:24])
    assert width >= 300 and height >= 200
    from matplotlib import image

    pixels = image.imread(png)[..., :3]
    colored = pixels.max(axis=-1) - pixels.min(axis=-1) > 0.1
    assert colored.any(axis=0).sum() > width / 2


def assert_target_copies_moved(namespace: dict, frozen_target_nets) -> None:
    """A run's Polyak copies of T and psi (its `target_nets`) differ from its online T and psi,
    and from the copies of the same run moved at a vanishing rate (their initial weights)."""
    for moved, name, kept in zip(
        namespace["target_nets"], ("transition_model", "projection"), frozen_target_nets
    ):
        for other in (namespace[name].state_dict(), kept.state_dict()):
            assert any(not torch.equal(v, other[k]) for k, v in moved.state_dict().items()), name
