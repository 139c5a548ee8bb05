"""Help in one style: commands in the order of the workflow, each with a whole one-line summary, and metavars
that say what a value is (FILE, ARCHIVE, KEY, AX,AY, N), not Python types (issue: first contact)."""

from __future__ import annotations

import re

import pytest
from conftest import run_encmc

from encmc_cli.cli.commands import COMMANDS


def _help(*args: str) -> str:
    proc = run_encmc(*args, "--help", env={"COLUMNS": "80"})
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


def test_the_commands_are_listed_in_the_workflows_order_with_whole_summaries() -> None:
    text = _help()
    listed = re.findall(r"^  (\w+) {2,}(.+)$", text.split("Commands:", 1)[1], re.MULTILINE)
    assert [name for name, _ in listed] == list(COMMANDS)
    assert list(COMMANDS)[:3] == ["keygen", "seal", "unseal"] and list(COMMANDS)[-1] == "demo"
    for name, summary in listed:
        assert not summary.endswith("...") and summary.endswith("."), (name, summary)


@pytest.mark.parametrize("command", [*COMMANDS, "serve controller", "serve memory", "study delay",
                                     "study quantization"])
def test_every_value_has_a_metavar_of_the_house_style(command: str) -> None:
    text = _help(*command.split())
    assert not re.search(r"<[a-z][^>]*>", text), text  # no <str>, <list[Path]>, <int range>
    assert not re.search(r"\{[A-Z]+\}", text), text  # no {FILE} in the usage line
    if command in ("scale", "inspect", "replay", "export", "retime", "cut"):
        assert f"encmc {command} [OPTIONS] ARCHIVE" in text
