"""tools/mutation.py stays runnable: each mutant's text occurs exactly once in its script, so an
edit of a script cannot silently drop a mutant from the mutation run (docs/testing.md), and each
script's mutants file (tools/mutants/<script's stem>.json) is well formed."""

import importlib.util
import json
import sys

import pytest
from conftest import REPO_ROOT

MUTANTS_DIR = REPO_ROOT / "tools" / "mutants"
SCRIPTS = (
    "sac_continuous_cartpole.py",
    "dbc_sac.py",
    "deeps_sac.py",
    "ppo_crossing.py",
    "rapid_ppo.py",
    "dbc_ppo_crossing.py",
    "deeps_ppo_crossing.py",
)


@pytest.fixture(scope="module")
def mutation():
    spec = importlib.util.spec_from_file_location("mutation", REPO_ROOT / "tools" / "mutation.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["mutation"] = module  # dataclasses look their module up by name
    try:
        spec.loader.exec_module(module)
    finally:
        del sys.modules["mutation"]
    return module


def test_every_mutant_applies_to_exactly_one_place(mutation):
    assert len(mutation.MUTANTS) > 300
    misplaced = [
        (m.script, m.name, count)
        for m in mutation.MUTANTS
        if (count := (REPO_ROOT / m.script).read_text().count(m.old)) != 1
    ]
    assert not misplaced, misplaced


def test_each_script_has_one_mutants_file_and_the_tool_reads_them_all(mutation):
    assert sorted(p.name for p in MUTANTS_DIR.iterdir()) == sorted(
        f"{script[:-3]}.json" for script in SCRIPTS
    )
    for script in SCRIPTS:
        rows = json.loads((MUTANTS_DIR / f"{script[:-3]}.json").read_text())
        mine = [m for m in mutation.MUTANTS if m.script == script]
        assert [(m.name, m.old, m.new) for m in mine] == [
            (r["name"], r["old"], r["new"]) for r in rows
        ]


@pytest.mark.parametrize("script", SCRIPTS)
def test_a_scripts_mutants_are_distinct_changes_of_its_text(script):
    """Each row names a rule and changes the script's text; names are unique within a script,
    and every mutant applied to its script gives another source than the others do."""
    rows = json.loads((MUTANTS_DIR / f"{script[:-3]}.json").read_text())
    assert rows
    source = (REPO_ROOT / script).read_text()
    for row in rows:
        assert set(row) <= {"name", "rule", "old", "new", "equivalent"}, row["name"]
        assert row["rule"] and row["old"] != row["new"], row["name"]
    assert len({row["name"] for row in rows}) == len(rows)
    mutated = {source.replace(row["old"], row["new"], 1) for row in rows}
    assert source not in mutated and len(mutated) == len(rows)
