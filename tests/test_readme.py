"""The README documents every flag of every script and the quick start it promises."""

import dataclasses
import importlib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text()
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
def test_every_flag_is_in_the_hyperparameter_tables(module_name):
    module = importlib.import_module(module_name)
    missing = [
        field.name
        for field in dataclasses.fields(module.Args)
        if field.name != "exp_name" and f"`--{field.name.replace('_', '-')}`" not in README
    ]
    assert not missing, f"{module_name} flags missing from README: {missing}"


def test_quick_start_commands():
    assert 'pip install -e ".[dev]"' in README
    assert "python deeps_sac.py --noise 0.1 --seed 3" in README
    assert "python -m pytest" in README


def test_ci_runs_the_readme_test_command():
    ci = (ROOT / ".ci" / "run").read_text()
    assert 'pip install --quiet -e ".[dev]"' in ci
    assert "python -m pytest" in ci
