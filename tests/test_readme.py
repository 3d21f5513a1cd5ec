"""The README is a front page that links what it names, and `--help` documents every flag."""

import re
from pathlib import Path

import pytest
from conftest import args_docstrings, help_text, squash

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text()
# The suite's command, the same in the README and in CI.
TEST_COMMAND = "python -m pytest -n 2 --dist loadfile"
SCRIPTS = [
    "sac_continuous_cartpole",
    "dbc_sac",
    "deeps_sac",
    "ppo_crossing",
    "rapid_ppo",
    "dbc_ppo_crossing",
    "deeps_ppo_crossing",
]


@pytest.mark.parametrize("module_name", SCRIPTS)
def test_help_is_the_reference_for_every_flag(module_name, capsys):
    """The README sends readers to ``--help`` for flags: it must show each one's docstring."""
    text = help_text(f"{module_name}.py", capsys)
    for name, (_, doc) in args_docstrings(f"{module_name}.py").items():
        flag = "--" + name.replace("_", "-")
        assert flag in text, flag
        assert doc and squash(doc) in squash(text), f"help of {flag} does not show its docstring"


def test_readme_is_a_front_page():
    """At most 250 lines, and every local link resolves."""
    assert len(README.splitlines()) <= 250
    for target in re.findall(r"\]\(([^)#]+)(?:#[^)]*)?\)", README):
        if not target.startswith("http"):
            assert (ROOT / target).exists(), target


def test_quick_start_commands():
    assert 'pip install -e ".[dev]"' in README
    assert "python deeps_sac.py --noise 0.1 --seed 3" in README
    assert TEST_COMMAND in README


def test_ci_runs_the_readme_test_command():
    ci = (ROOT / ".ci" / "run").read_text()
    assert 'pip install --quiet -e ".[dev]"' in ci
    assert f"{TEST_COMMAND}\n" in ci
