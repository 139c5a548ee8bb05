"""A Ctrl-C that cannot be lost.

Python raises KeyboardInterrupt wherever the main thread happens to be, and when that is a finalizer or a
weak-reference callback the interpreter prints "Exception ignored" and carries on: the command then runs to
the end as if nothing had happened (seen in tests/reliability/test_crashes.py, about one time in twenty).
The handler installed here also remembers the interrupt, the long loops call :func:`check` once per step or
block, so a swallowed interrupt is raised again within one step, and the "Exception ignored" report of a
swallowed KeyboardInterrupt is left out (the user gets the one line of the raised one instead).
"""

from __future__ import annotations

import contextlib
import signal
import sys
from collections.abc import Iterator
from pathlib import Path

_pending = False
_signum = signal.SIGINT
_deferring = 0
_written: list[str] = []

#: The signals that end a command the way Ctrl-C does: its temporary files are removed and nothing appears under
#: a final name (a terminal closing sends SIGHUP, a service manager SIGTERM).
HANDLED = tuple(getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, name))


def _handler(signum: int, frame: object) -> None:
    global _pending, _signum
    _pending, _signum = True, signum
    if not _deferring:
        raise KeyboardInterrupt


@contextlib.contextmanager
def deferred() -> Iterator[None]:
    """Within the block a signal is only remembered, and raised by the next :func:`check`.

    For code that must not be interrupted at an arbitrary point: HDF5 writing an archive (a KeyboardInterrupt
    raised inside one of HDF5's callbacks into Python leaves the library unable to close the file, and the
    interpreter crashes at exit) and the publishing of finished files (an interrupt between two renames would
    leave half a pair, or report as unwritten a file that was written). A deferred region must therefore
    reach a :func:`check` within a step or a block; SIGKILL remains for a hung one.
    """
    global _deferring
    _deferring += 1
    try:
        yield
    finally:
        _deferring -= 1


def note_written(path: Path | str) -> None:
    """A file was published: an interrupt from now on must say so rather than 'nothing was written'."""
    _written.append(str(path))


def forget_written(path: Path | str) -> None:
    """A published file was taken back (its group could not be completed)."""
    if str(path) in _written:
        _written.remove(str(path))


def written() -> list[str]:
    """Files published by this command so far."""
    return list(_written)


def remember(signum: int) -> None:
    """A signal taken by a handler of its own (a service's, which stops its loop): raised by the next
    :func:`check` anywhere in the process, so that work in other threads (an archive being written) ends at its
    next safe point and publishes nothing."""
    global _pending, _signum
    _pending, _signum = True, signum


def pending() -> bool:
    """Whether a signal arrived (and has not ended the command yet)."""
    return _pending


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
        if (current is signal.default_int_handler or current is signal.SIG_DFL
                or getattr(current, "encmc_early", False)):  # the entry point's, for the start-up
            signal.signal(sig, _handler)
    sys.unraisablehook = _unraisable
    entry = sys.modules.get("encmc_cli.entry")
    if entry is not None and entry.received:  # a signal during the start-up that an import swallowed
        remember(entry._received)


def exit_code() -> int:
    """The exit code of a command ended by a signal: 128 + its number, as shells report it (130 for Ctrl-C)."""
    return 128 + int(_signum)


def check() -> None:
    """Raise KeyboardInterrupt if a Ctrl-C arrived and was swallowed somewhere."""
    if _pending:
        raise KeyboardInterrupt
