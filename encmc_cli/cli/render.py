"""Where output goes: results on stdout, diagnostics and progress on stderr (rich), errors as one line."""

from __future__ import annotations

import contextlib
import functools
import json
import math
import os
import sys
from collections.abc import Callable
from typing import Any, TypeVar

import typer
from rich import box
from rich.console import Console
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table
from rich.text import Text

from encmc_cli.errors import EncmcError, ParameterError
from encmc_cli.infra import interrupts

err = Console(stderr=True, highlight=False, soft_wrap=True)
# Piped output gets a generous width, so tables are not squeezed into 80 columns for a file or another program,
# unless COLUMNS says how wide (as a terminal does; rich reads it).
# No markup on stdout: what it prints comes from file names, archives and services as often as from encmc, and a
# name such as lab[v2] must not lose its brackets (rich would read [v2] as a style).
out = Console(highlight=False, soft_wrap=True, markup=False,
              width=None if (sys.stdout is not None and sys.stdout.isatty()) or os.environ.get("COLUMNS") else 132)

F = TypeVar("F", bound=Callable[..., Any])


def warn(message: str) -> None:
    """A warning on stderr: one line, as an error is (a script filters them by line; a terminal folds them)."""
    err.print(f"[bold yellow]warning:[/] {escape(one_line(message))}")


#: Control characters (a newline in a file name, an escape sequence) shown escaped: an error stays one line and
#: cannot rewrite the terminal.
_CONTROL = {c: f"\\x{c:02x}" for c in [*range(32), 127]} | {10: "\\n", 13: "\\r", 9: "\\t"}


def one_line(text: str) -> str:
    """``text`` with control characters escaped (see _CONTROL)."""
    return text.translate(_CONTROL)


#: The command line's flag for each API parameter an error names where it is not --NAME-WITH-DASHES.
FLAGS = {"exponents": "--exponent", "passphrase": "--passphrase-file", "file_format": "--format",
         "robot_options": "--robot-option"}


def flag(parameter: str) -> str:
    """The command-line flag of API parameter ``parameter`` (``set:NAME``: ``--set NAME``)."""
    kind, _, name = parameter.partition(":")
    if kind == "set" and name:
        return f"--set {name}"
    return FLAGS.get(parameter, "--" + parameter.replace("_", "-"))


def described(exc: EncmcError) -> tuple[str, str, int]:
    """(what, fix, exit code) of an error as the command line says it: its parameters named by their flags,
    exit 2 for a usage error (ParameterError, as for Typer's own checks of an option), 1 for any other."""
    what, fix = exc.render(flag)
    return what, fix, 2 if isinstance(exc, ParameterError) else 1


def fail(what: str, fix: str = "", code: int = 1) -> typer.Exit:
    """Print the one-line error and return the Exit to raise (exit code 1, or ``code``)."""
    err.print(f"[bold red]error:[/] {escape(one_line(what))}" + (f"; {escape(one_line(fix))}" if fix else ""))
    return typer.Exit(code)


def path_error(exc: OSError) -> tuple[str, str]:
    """(what, fix) for an OSError that reached the command line: a name too long, a symlink loop, a permission."""
    name = str(exc.filename) if exc.filename is not None else ""
    if len(name) > 120:
        name = name[:60] + "…" + name[-40:]
    what = f"cannot use {name}: {exc.strerror or exc}" if name else f"a file operation failed: {exc.strerror or exc}"
    return what, "check the path (its length, its links, its permissions)"


def interrupted() -> str:
    """What an interrupted command says it left: the outputs already complete and in place, or nothing."""
    written = interrupts.written()
    if written:  # the signal came after some output was complete and in place: say so, not "nothing"
        return f"interrupted after {', '.join(written)} had been written (complete); nothing else was written"
    return "interrupted; nothing was written under the requested name"


def reports_errors(command: F) -> F:
    """Turn EncmcError (bad input) and the environment's OSError into one line on stderr and exit 1, never a
    traceback. With ``--json`` the error is also printed on stdout as ``{"error": what, "fix": fix}``, so that a
    program reading the JSON gets an object on failure too."""

    @functools.wraps(command)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        code = 1
        try:
            return command(*args, **kwargs)
        except KeyboardInterrupt:  # a signal: the entry point says so on stderr and exits 128 + N
            if kwargs.get("as_json"):
                with contextlib.suppress(EncmcError, OSError):
                    emit_json({"error": interrupted(), "fix": "run the command again"})
            raise
        except EncmcError as exc:
            if interrupts.pending():  # e.g. a worker killed by the same signal: the signal is the cause
                raise KeyboardInterrupt from None
            what, fix, code = described(exc)
            if getattr(exc, "json_reported", False):
                raise fail(what, fix) from None
        except OSError as exc:
            what, fix = path_error(exc)
        except RuntimeError as exc:
            if "symlink loop" not in str(exc).lower():  # pathlib's resolve() reports a loop so
                raise
            what, fix = f"a symbolic link loops: {exc}", "check the path's links"
        if kwargs.get("as_json"):
            with contextlib.suppress(EncmcError):
                emit_json({"error": what, "fix": fix})
        raise fail(what, fix, code) from None

    return wrapper  # type: ignore[return-value]


def _jsonable(value: Any) -> Any:
    import numpy as np  # here, not at the top: see encmc_cli.cli.deferred

    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)


def _strict(value: Any) -> Any:
    """``value`` with every NaN or infinity as null: strict JSON, which every parser reads."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _strict(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_strict(v) for v in value]
    np = sys.modules.get("numpy")  # a NumPy value exists only where numpy was loaded
    if np is not None and isinstance(value, (np.generic, np.ndarray)):
        return _strict(_jsonable(value))
    return value


def emit_json(payload: dict[str, Any]) -> None:
    """``payload`` as strict JSON on stdout (no NaN or Infinity: they become null)."""
    sys.stdout.write(json.dumps(_strict(payload), indent=2, default=_jsonable, allow_nan=False) + "\n")


def progress(description: str = "{task.description}") -> Progress:
    """A progress bar on stderr, shown only on a terminal (pipes and CI logs stay clean)."""
    return Progress(TextColumn(description), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                    console=err, transient=True, disable=not err.is_terminal)


def shown(text: str | Text) -> str | Text:
    """``text`` as stdout may show it, whatever file or peer it came from: control characters escaped (an escape
    sequence in an archive's attribute or a memory's listing must not retitle or clear the terminal: one_line),
    and on an ASCII stream transliterated before a table measures it (so that θ written as 'theta' does not push
    the table's border out); styled text keeps its styles. (stdout interprets no markup: see ``out``.)"""
    if isinstance(text, Text):
        return Text.assemble(*[(str(shown(segment.text)), segment.style) for segment in text.render(out)])
    text = one_line(text)
    if out.encoding.lower().replace("-", "").startswith("utf"):
        return text
    return text.encode("ascii", "encmc-ascii").decode("ascii")


def numbers_table(title: str, columns: tuple[str, ...]) -> Table:
    """A table of results within 80 columns: no vertical rules, names over units on two lines ("delay\\n[ms]"),
    the first column left and the numbers right, no cell ever wrapped or cut."""
    table = Table(title=title, title_justify="left", box=box.SIMPLE_HEAD, pad_edge=False, show_edge=False,
                  padding=(0, 1, 0, 0))
    for n, column in enumerate(columns):
        table.add_column(Text(column), justify="left" if n == 0 else "right", no_wrap=True)
    return table


def print_summary(title: str, rows: list[tuple[str, str | Text]]) -> None:
    """A two-column table; plain strings are shown literally (units like [rad] are not markup)."""
    table = Table(title=shown(title), show_header=False, title_justify="left")
    table.add_column("what", style="bold")
    table.add_column("value", overflow="fold")  # a digest or a path is folded, never cut with "…"
    for name, value in rows:
        table.add_row(Text(shown(name)), Text(shown(value)) if isinstance(value, str) else shown(value))
    out.print(table)


def realtime_rows(result: dict) -> list[tuple[str, str]]:
    if "deadline_misses" not in result:
        return []
    return [("real time", f"{result['deadline_misses']} deadline misses (worst lateness "
                          f"{result['worst_lateness_ms']:.2f} ms); latency median {result['latency_median_ms']:.3f}"
                          f" ms, p99 {result['latency_p99_ms']:.3f} ms")]


def report(result: dict, as_json: bool, title: str, rows: list[tuple[str, str | Text]]) -> None:
    """A command's result: JSON on stdout, or the table, ending with the rows the loop commands share
    (real-time figures, the result file, the figures) where the result has them."""
    if as_json:
        emit_json(result)
        return
    print_summary(title, [
        *rows,
        *realtime_rows(result),
        *([("result", result["result"])] if "result" in result else []),
        *([("figures", ", ".join(result["figures"]))] if "figures" in result else []),
    ])
