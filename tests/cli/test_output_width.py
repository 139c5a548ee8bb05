"""Output that fits: every table of record, scale, replay, retime and inspect is complete at 80 columns (nothing
cut with rich's '…' that a wider terminal shows whole), and names from files are printed as they are, brackets
included (no markup read into them)."""

from __future__ import annotations

from pathlib import Path

import pytest

import encmc_cli as encmc
from conftest import run_encmc
from rich.cells import cell_len


def _at(width: int, *args: str, cwd: Path) -> str:
    proc = run_encmc(*args, cwd=cwd, env={"COLUMNS": str(width)})
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


@pytest.fixture(scope="module")
def lab(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder whose names carry brackets, as a user's might: a key, a recording, its scaling."""
    folder = tmp_path_factory.mktemp("width")
    assert run_encmc("keygen", "--bits", "128", "--out", "lab[v2]", cwd=folder).returncode == 0
    assert run_encmc("record", "--key", "lab[v2].key", "--scenario", "contact", "--duration", "6",
                     "--out", "run[1].h5", cwd=folder).returncode == 0
    assert run_encmc("keygen", "--scheme", "lattice", "--out", "lat[v2]", cwd=folder).returncode == 0
    assert run_encmc("record", "--key", "lat[v2].key", "--scenario", "contact", "--duration", "2",
                     "--out", "lat[1].h5", cwd=folder).returncode == 0
    return folder


COMMANDS = {
    "record": ("record", "--key", "lab[v2].key", "--duration", "1", "--out", "again[1].h5", "--force"),
    "inspect": ("inspect", "run[1].h5", "--verify"),
    "scale": ("scale", "run[1].h5", "--alpha", "1,2", "--out", "scaled[1].h5", "--force"),
    "replay": ("replay", "run[1].h5", "--key", "lab[v2].key"),
    "retime": ("retime", "run[1].h5", "--factor", "2", "--out", "slow[1].h5", "--force"),
    "selfcheck": ("selfcheck", "--key", "lab[v2].key", "--trials", "2"),
    "record-lattice": ("record", "--key", "lat[v2].key", "--duration", "1", "--out", "lat[2].h5", "--force"),
    "inspect-lattice": ("inspect", "lat[1].h5"),
    "smooth-lattice": ("smooth", "lat[1].h5", "--taps", "0.25,0.5,0.25", "--public-key", "lat[v2].pub", "--out",
                       "soft[1].h5", "--force"),
}


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_table_is_complete_at_80_columns(lab: Path, command: str) -> None:
    narrow, wide = _at(80, *COMMANDS[command], cwd=lab), _at(300, *COMMANDS[command], cwd=lab)
    assert max(cell_len(line) for line in narrow.splitlines()) <= 80, narrow
    # the only '…' are encmc's own abbreviations (a fingerprint's first 16 digits), which a wide terminal shows too
    assert narrow.count("…") == wide.count("…"), narrow


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_names_with_brackets_are_printed_as_they_are(lab: Path, command: str) -> None:
    text = _at(300, *COMMANDS[command], cwd=lab)
    names = [a for a in COMMANDS[command] if "[" in a]
    assert any(name in text for name in names), text


def test_keygen_and_signkey_print_their_files_names_whole(tmp_path: Path) -> None:
    text = _at(80, "keygen", "--bits", "128", "--out", "k[a]", cwd=tmp_path)
    assert "k[a].pub" in text and "k[a].key" in text
    text = _at(80, "signkey", "--out", "s[b]", cwd=tmp_path)
    assert "s[b].sign" in text and "s[b].sign.pub" in text


#: The other tables a new user meets: the scenarios' parameters (typed into --set) and the studies' results.
TABLES = {
    "scenarios": ("scenarios",),
    "scenarios contact": ("scenarios", "contact"),
    "study delay": ("study", "delay", "--scenario", "free", "--max-delay", "0.02", "--step", "0.02"),
    "study quantization": ("study", "quantization", "--bits", "128", "--scenario", "free", "--exponent", "3",
                           "--exponent", "30", "--duration", "0.4"),
}


@pytest.mark.parametrize("command", sorted(TABLES))
def test_the_scenario_and_study_tables_are_complete_at_80_columns(tmp_path: Path, command: str) -> None:
    """Nothing cut, no line beyond 80 columns; a parameter's name (what --set takes) never broken over lines."""
    narrow, wide = _at(80, *TABLES[command], cwd=tmp_path), _at(300, *TABLES[command], cwd=tmp_path)
    assert max(cell_len(line) for line in narrow.splitlines()) <= 80, narrow
    assert narrow.count("…") == wide.count("…") == 0, narrow
    if command.startswith("scenarios"):
        registry = encmc.scenarios()  # 'scenarios' lists the parameters and tunables, 'scenarios NAME' its values
        listed = registry["parameters"] + (registry["tunables"] if command == "scenarios" else [])
        for p in listed:  # each whole on one line, as --set takes it
            assert any(line.startswith(f"{p['name']} ") for line in narrow.splitlines()), p["name"]
