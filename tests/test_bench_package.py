"""The bench package's layout: its modules import one another in one direction only (each
imports only modules listed before it here, so nothing imports the CLI), none imports
anything from envs.py but environment definitions, and each stays readable in one sitting."""

import ast

import pytest
from conftest import REPO_ROOT

BENCH = REPO_ROOT / "bench"
# The modules, each after every module it may import.
ORDER = [
    "experiments",
    "runs",
    "stats",
    "scores",
    "claims",
    "tables",
    "plots",
    "report",
    "mujoco",
    "diagnostics",
    "options",
    "local",
    "slurm",
    "check",
    "timing",
    "speed",
    "cli",
]
ENVIRONMENT_NAMES = {"make_crossing", "CROSSING_ID", "FAST_CROSSING_ID", "TRAIN_LAYOUTS"}


def imported_bench_modules(tree: ast.Module) -> set[str]:
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module == "bench":
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("bench."):
            found.add(node.module.split(".")[1])
        elif isinstance(node, ast.Import):
            found |= {a.name.split(".")[1] for a in node.names if a.name.startswith("bench.")}
    return found


def test_every_module_is_listed():
    assert sorted(p.stem for p in BENCH.glob("*.py") if p.stem != "__init__") == sorted(ORDER)


@pytest.mark.parametrize("module", ORDER)
def test_a_module_imports_only_the_modules_before_it(module):
    tree = ast.parse((BENCH / f"{module}.py").read_text())
    assert imported_bench_modules(tree) <= set(ORDER[: ORDER.index(module)])


@pytest.mark.parametrize("path", sorted(BENCH.rglob("*.py")), ids=lambda p: p.name)
def test_envs_gives_environment_definitions_only_and_modules_stay_short(path):
    text = path.read_text()
    assert len(text.splitlines()) <= 400
    uses = {node.attr for node in ast.walk(ast.parse(text)) if _is_envs_attribute(node)}
    assert uses <= ENVIRONMENT_NAMES, uses
    assert "from envs import" not in text


def _is_envs_attribute(node: ast.AST) -> bool:
    return isinstance(node, ast.Attribute) and getattr(node.value, "id", None) == "envs"
