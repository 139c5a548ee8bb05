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


def test_every_command_with_output_speaks_json_and_names_its_archive(tmp_path) -> None:  # noqa: ANN001
    """One name for the output archive (``archive``, with ``path`` kept beside it for one version), --json on
    every command that prints a result."""
    import json

    def ok(*args: str) -> dict:
        proc = run_encmc(*args, "--json", cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr
        return json.loads(proc.stdout)

    ok("keygen", "--bits", "128", "--out", "k")
    assert ok("signkey", "--out", "s")["public_key"] == "s.sign.pub"
    assert ok("record", "--key", "k.key", "--duration", "0.4", "--out", "a.h5")["archive"] == "a.h5"
    for args, out in ((("scale", "a.h5", "--alpha", "2"), "b.h5"), (("retime", "a.h5", "--factor", "2"), "c.h5"),
                      (("cut", "a.h5", "--start", "0", "--end", "0.2"), "d.h5"), (("concat", "a.h5", "a.h5"), "e.h5")):
        result = ok(*args, "--out", out)
        assert result["archive"] == result["path"] == out, args
