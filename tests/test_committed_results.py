"""The committed tables are what results/README.md's commands make of the committed summaries
alone: each `benchmark.py report` and `diagnostics` command it lists, run through the command
line on a copy of results/summaries, writes the committed .md byte for byte (the plots are not
compared)."""

import re
import shutil
from pathlib import Path

import pytest

from bench import cli

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "results"
COMMAND = re.compile(
    r"^python benchmark\.py (report|diagnostics) --experiment (\S+) --root (\S+)$", re.M
)
COMMANDS = COMMAND.findall((RESULTS / "README.md").read_text())


def test_the_results_page_lists_a_command_for_every_committed_table():
    """Every generated .md beside results/README.md has its command there, and no command is
    listed for a table that is not committed."""
    listed = {
        f"{exp}-metric.md" if kind == "diagnostics" else f"{exp}.md" for kind, exp, _ in COMMANDS
    }
    committed = {p.name for p in RESULTS.glob("*.md")} - {"README.md", "speed.md"}
    committed -= {p.name for p in RESULTS.glob("commit-check*.md")}  # `benchmark.py check`
    assert listed == committed


@pytest.mark.parametrize("kind, experiment, root", COMMANDS)
def test_a_committed_table_regenerates_from_the_committed_summaries(
    kind, experiment, root, tmp_path, monkeypatch
):
    # Run on a copy at the same relative path (the tables name it), so that nothing the command
    # saves beside a summary lands in the repository.
    shutil.copytree(ROOT / root, tmp_path / root)
    monkeypatch.chdir(tmp_path)
    assert cli.main([kind, "--experiment", experiment, "--root", root, "--out-dir", "out"]) == 0
    name = f"{experiment}-metric.md" if kind == "diagnostics" else f"{experiment}.md"
    out = tmp_path / "out" / name
    committed = RESULTS / name
    assert out.read_text() == committed.read_text(), (
        f"{committed.relative_to(ROOT)} is not what `python benchmark.py {kind} --experiment "
        f"{experiment} --root {root}` makes of the committed summaries: rerun it and commit"
    )
