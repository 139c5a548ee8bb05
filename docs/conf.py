"""Sphinx configuration of encmc's documentation site.

Build: ``python -m sphinx -W -b html docs docs/_build/html`` (after ``pip install -e '.[docs]'``).

Why Sphinx: the API's docstrings are numpydoc already (tests/test_api.py holds every parameter to it), and
Sphinx with numpydoc and MyST renders them and these Markdown pages as python-control and h5py do. Two pages are
generated at build time into ``docs/_generated/`` (not committed): the command-line reference, from the Typer
app itself (Typer's own Markdown generator), and the performance tables, from ``benchmarks/results.json`` by the
functions of ``benchmarks/tables.py`` that print them.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parent
ROOT = DOCS.parent
GENERATED = DOCS / "_generated"

project = "encmc"
author = "the encmc developers"
copyright = "2026, the encmc developers"
release = version = __import__("encmc_cli").__version__

extensions = ["myst_parser", "sphinx.ext.autodoc", "numpydoc", "sphinx.ext.mathjax"]
source_suffix = {".md": "markdown", ".rst": "restructuredtext"}
exclude_patterns = ["_build", "_generated", "README.md"]
myst_heading_anchors = 3
numpydoc_show_class_members = False  # autodoc's :members: lists them once
numpydoc_class_members_toctree = False
autodoc_member_order = "bysource"
autodoc_typehints = "none"  # numpydoc's Parameters sections give every type
html_theme = "furo"
html_title = f"encmc {release}"
html_static_path: list[str] = []


def _cli_reference() -> str:
    """The command line's reference, from the Typer app (every command registered, as for ``encmc --help``)."""
    import typer._click.core as click_core
    import typer.cli
    import typer.main

    from encmc_cli.cli.app import app
    from encmc_cli.cli.commands import register

    register([])
    command = typer.main.get_command(app)
    ctx = click_core.Context(command, info_name="encmc")
    for name in command.list_commands(ctx):  # each in the help's style (cli/helpstyle.py), as the help shows it
        command.get_command(ctx, name)
    text = typer.cli.get_docs_for_click(obj=command, ctx=ctx, name="encmc", title="Command-line reference")
    return text.strip() + "\n"


def _performance_tables() -> str:
    """The performance tables from benchmarks/results.json (benchmarks/tables.py's), or how to make them."""
    results = ROOT / "benchmarks" / "results.json"
    if not results.exists():
        return ("No `benchmarks/results.json` in this checkout: `bash benchmarks/run.sh` measures every figure "
                "and writes it; the tables here are then generated from it.\n")
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import tables

    r = json.loads(results.read_text())
    machine = r["machine"]
    lines = [f"Measured {r.get('date', '?')} on {machine.get('cpu', '?')} ({machine['cpus']} cores), Python "
             f"{machine['python']}, {machine.get('arithmetic', '?')}.",
             *([""] + [f"Measured again on its own (`bench.py --only {name}`): {name}, {when}."
                       for name, when in r.get("updated", {}).items()] if r.get("updated") else []),
             "", "## The controller side's step", "",
             *tables.controller_table(r), "", "## The system", "",
             *(f"- {k}: {v}" for k, v in tables.system_rows(r).items()), "", "## Randomness made ahead", "",
             *tables.stored_randomness_table(r), "", "## How close each step is to its floor", "",
             "The products a bilateral step makes on its own path (the controller side's ⊗, the plant side's Dec+ "
             "and the last product of each encryption; the randomness is made ahead or by the worker, off the "
             "path), counted, at the measured cost of one product: the step's time cannot fall below that.", "",
             *tables.floor_table(r), "", "## The 500 Hz budget", "", *tables.budget_table(r), "",
             "## ElGamal and the lattice scheme", "", *tables.schemes_table(r)]
    turns = ROOT / "benchmarks" / "turns.json"
    if turns.exists():  # the figures a change must not make slower, beside an earlier commit
        lines += ["", "## Beside an earlier commit", "", *tables.beside_table(json.loads(turns.read_text()))]
    return "\n".join(lines) + "\n"


def _generate(app) -> None:  # noqa: ANN001 - Sphinx's application object
    GENERATED.mkdir(exist_ok=True)
    for name, make in (("cli.md", _cli_reference), ("performance.md", _performance_tables)):
        text = make()
        target = GENERATED / name
        if not target.exists() or target.read_text() != text:  # unchanged: no rebuild of the pages that include it
            target.write_text(text)


def setup(app) -> dict:  # noqa: ANN001
    app.connect("builder-inited", _generate)
    return {"parallel_read_safe": True}
