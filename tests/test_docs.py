"""The documentation site builds from the sources with warnings as errors, with the generated references
(the API from its docstrings, the command line from the Typer app) complete (issue: first contact)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from encmc_cli.cli.commands import COMMANDS

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Path:
    pytest.importorskip("sphinx")  # installed with the test extra ('.[test]' pulls in '.[docs]')
    out = tmp_path_factory.mktemp("site")
    proc = subprocess.run([sys.executable, "-m", "sphinx", "-W", "--keep-going", "-E", "-q", "-b", "html",
                           str(DOCS), str(out)], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return out


def test_the_site_has_every_page(site: Path) -> None:
    for page in ("index", "install", "tutorial", "guide/cli", "guide/networked", "guide/robots", "guide/editing",
                 "guide/studies", "guide/simulation", "guide/security", "guide/archive-format", "guide/protocol",
                 "reference/api", "reference/cli", "performance", "testing", "measurements", "guide/layout"):
        assert (site / f"{page}.html").is_file(), page
    assert (site / "_images" / "tutorial-contact-x2-loading.png").is_file()


def test_the_cli_reference_is_generated_from_the_program(site: Path) -> None:
    text = re.sub(r"<[^>]+>", "", (site / "reference" / "cli.html").read_text(encoding="utf-8"))
    for command in COMMANDS:
        assert f"encmc {command}" in text, command
    assert "--alpha" in text and "--passphrase-file" in text


def test_the_api_reference_documents_the_public_functions(site: Path) -> None:
    text = (site / "reference" / "api.html").read_text(encoding="utf-8")
    import encmc_cli

    functions = [name for name in encmc_cli.__all__ if name[0].islower() and name != "__version__"]
    assert len(functions) >= 15
    for name in functions:
        assert re.search(rf'id="encmc_cli\.[\w.]*\b{name}"', text), name


def test_no_page_reads_like_a_work_log() -> None:
    """Dated measurements live in one page (measurements.md); the others name no date, and none says
    'this machine' (a machine is named by its CPU)."""
    for page in sorted(DOCS.rglob("*.md")):
        if "_generated" in page.parts:
            continue
        text = page.read_text(encoding="utf-8")
        assert "this machine" not in text.lower(), page
        if page.name not in ("measurements.md", "testing.md"):  # the history; the scores' table dates its runs
            assert not re.search(r"\b20\d\d-\d\d-\d\d\b", text), page
