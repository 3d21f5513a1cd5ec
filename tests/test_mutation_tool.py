"""tools/mutation.py stays runnable: each mutant's text occurs exactly once in its script, so an
edit of a script cannot silently drop a mutant from the mutation run (docs/testing.md)."""

import importlib.util
import sys

from conftest import REPO_ROOT


def test_every_mutant_applies_to_exactly_one_place():
    spec = importlib.util.spec_from_file_location("mutation", REPO_ROOT / "tools" / "mutation.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["mutation"] = module  # dataclasses look their module up by name
    try:
        spec.loader.exec_module(module)
    finally:
        del sys.modules["mutation"]
    assert len(module.MUTANTS) > 300
    misplaced = [
        (m.script, m.name, count)
        for m in module.MUTANTS
        if (count := (REPO_ROOT / m.script).read_text().count(m.old)) != 1
    ]
    assert not misplaced, misplaced
