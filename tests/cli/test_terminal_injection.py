"""No raw text from a file reaches the terminal: control characters in an archive's text attributes are shown
escaped (an escape sequence would retitle or clear the terminal, or forge what a check printed), and rich markup
in them is shown as text, never read as styles."""

from __future__ import annotations

from pathlib import Path

import h5py
from conftest import run_encmc

from encmc_cli.loops.recording import record_session
from encmc_cli.memory import format as fmt
from encmc_cli.sim.scenarios import get_scenario

#: An OSC title, a screen clear and a bell; then markup that would make "verified" look bold and green.
HOSTILE = "free\x1b]0;PWNED\x07\x1b[2J[bold green]verified[/]"


def test_escape_sequences_and_markup_in_an_archive_are_shown_as_text(tmp_path: Path, sk128) -> None:
    path = tmp_path / "a.h5"
    record_session(get_scenario("free").override({"duration": 0.1}), sk128, path)
    with h5py.File(path, "r+") as f:
        fmt.set_attr(f["session"], "scenario", HOSTILE)
        fmt.set_attr(f, "content_digest", fmt.content_digest(f))  # unkeyed: anyone recomputes it
    proc = run_encmc("inspect", str(path), cwd=tmp_path, env={"COLUMNS": "300"})
    shown = proc.stdout + proc.stderr
    assert "\x1b" not in shown and "\x07" not in shown, repr(shown)
    assert "\\x1b]0;PWNED\\x07\\x1b[2J[bold green]verified[/]" in proc.stdout, proc.stdout
