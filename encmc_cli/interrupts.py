"""A Ctrl-C that cannot be lost.

Python raises KeyboardInterrupt wherever the main thread happens to be, and when that is a finalizer or a
weak-reference callback the interpreter prints "Exception ignored" and carries on: the command then runs to
the end as if nothing had happened (seen in tests/reliability/test_crashes.py, about one time in twenty).
The handler installed here also remembers the interrupt, the long loops call :func:`check` once per step or
block, so a swallowed interrupt is raised again within one step, and the "Exception ignored" report of a
swallowed KeyboardInterrupt is left out (the user gets the one line of the raised one instead).
"""

from __future__ import annotations

import signal
import sys

_pending = False
_signum = signal.SIGINT

#: The signals that end a command the way Ctrl-C does: its temporary files are removed and nothing appears under
#: a final name (a terminal closing sends SIGHUP, a service manager SIGTERM).
HANDLED = tuple(getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, name))


def _handler(signum: int, frame: object) -> None:
    global _pending, _signum
    _pending, _signum = True, signum
    raise KeyboardInterrupt


def _unraisable(info: "sys.UnraisableHookArgs") -> None:
    if info.exc_type is not None and issubclass(info.exc_type, KeyboardInterrupt):
        return  # remembered by the handler and raised again by check(): no "Exception ignored" report
    _default_unraisable(info)


_default_unraisable = sys.unraisablehook


def install() -> None:
    """Use this module's handler for SIGINT, SIGTERM and SIGHUP, unless one is ignored (a background job, nohup,
    a worker)."""
    for sig in HANDLED:
        current = signal.getsignal(sig)
        if current is signal.default_int_handler or current is signal.SIG_DFL:
            signal.signal(sig, _handler)
    sys.unraisablehook = _unraisable


def exit_code() -> int:
    """The exit code of a command ended by a signal: 128 + its number, as shells report it (130 for Ctrl-C)."""
    return 128 + int(_signum)


def check() -> None:
    """Raise KeyboardInterrupt if a Ctrl-C arrived and was swallowed somewhere."""
    if _pending:
        raise KeyboardInterrupt
