"""Where output goes: results on stdout, diagnostics and progress on stderr (rich), errors as one line."""

from __future__ import annotations

import functools
import json
import sys
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np
import typer
from rich.console import Console
from rich.markup import escape

from encmc_cli.errors import EncmcError

err = Console(stderr=True, highlight=False, soft_wrap=True)
# Piped output gets a generous width, so tables are not squeezed into 80 columns for a file or another program.
out = Console(highlight=False, soft_wrap=True, width=None if sys.stdout.isatty() else 132)

F = TypeVar("F", bound=Callable[..., Any])


def warn(message: str) -> None:
    err.print(f"[bold yellow]warning:[/] {escape(message)}")


def fail(what: str, fix: str = "") -> typer.Exit:
    """Print the one-line error and return the Exit to raise (exit code 1)."""
    err.print(f"[bold red]error:[/] {escape(what)}" + (f"; {escape(fix)}" if fix else ""))
    return typer.Exit(1)


def reports_errors(command: F) -> F:
    """Turn EncmcError (bad input) into one line on stderr and exit 1, never a traceback."""

    @functools.wraps(command)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return command(*args, **kwargs)
        except EncmcError as exc:
            raise fail(exc.what, exc.fix) from None

    return wrapper  # type: ignore[return-value]


def _jsonable(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)


def emit_json(payload: dict[str, Any]) -> None:
    sys.stdout.write(json.dumps(payload, indent=2, default=_jsonable) + "\n")
