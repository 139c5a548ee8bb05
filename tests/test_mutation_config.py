"""tools/mutation.toml and tools/mutation-equivalent.toml name the code as it is: every module a mutation run
covers exists, with its test folders, and every equivalent mutant is listed at a line its module still has (a
stale entry would stop skipping silently, and the mutant would be counted a survivor)."""

from __future__ import annotations

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_every_module_of_a_mutation_run_exists_with_its_test_folders() -> None:
    config = tomllib.loads((ROOT / "tools" / "mutation.toml").read_text())
    assert len(config["modules"]) >= 20
    for module, folders in config["modules"].items():
        assert (ROOT / "encmc_cli" / module).is_file(), module
        assert folders and all((ROOT / folder).is_dir() for folder in folders), module


def test_every_equivalent_mutant_is_at_a_line_its_module_has() -> None:
    config = tomllib.loads((ROOT / "tools" / "mutation.toml").read_text())
    listed = tomllib.loads((ROOT / "tools" / "mutation-equivalent.toml").read_text())["equivalent"]
    assert len(listed) > 50
    stale = []
    for entry in listed:
        path = ROOT / "encmc_cli" / entry["module"]
        lines = {line.strip() for line in path.read_text().splitlines()} if path.is_file() else set()
        if entry["module"] not in config["modules"] or entry["line"] not in lines or not entry.get("reason"):
            stale.append(f"{entry['module']}: {entry['line'][:70]}")
    assert stale == []


def test_every_hand_made_mutant_still_finds_its_text_once() -> None:
    """tools/hand_mutants.py applies each bug by replacing a piece of code that must occur exactly once: a
    refactoring that moves it (the centring into one helper, a loop's stop behind its fallback) must update it."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("hand_mutants", ROOT / "tools" / "hand_mutants.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    assert len(module.MUTANTS) >= 20
    for mid, path, old, new, folders in module.MUTANTS:
        assert (ROOT / "encmc_cli" / path).read_text().count(old) == 1, mid
        assert old != new and all((ROOT / folder).exists() for folder in folders), mid
