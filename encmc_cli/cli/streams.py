"""The standard streams as a command meets them: closed, full, a pipe closed by its reader, or an encoding
without θ.

* A stream closed before encmc starts is ``None`` in Python. A closed stdin or stderr becomes the null device (no
  prompt can be answered; no diagnostic can be shown). A closed stdout is refused before any work: every command's
  result goes there, and the user redirects it to ``/dev/null`` to drop it on purpose.
* A failed write to stderr is dropped (a warning that cannot be shown must not end the command).
* A failed write to stdout (``/dev/full``, a broken disk) becomes :class:`OutputError`, one line; a pipe whose
  reader has gone (``encmc scenarios | head -1``) ends the command quietly with exit code 141 (128 + SIGPIPE), as
  shell tools do.
* On a stream whose encoding lacks a character (``PYTHONIOENCODING=ascii``, ``LANG=C`` on old systems) it is
  written in ASCII: Greek letters by name (θ as ``theta``), the paper's ⊗ as ``(x)``, other symbols as close as
  may be, the rest as ``?``.
"""

from __future__ import annotations

import codecs
import errno
import io
import os
import sys
import unicodedata
from typing import Any

from encmc_cli.errors import EncmcError
from encmc_cli.infra import interrupts

#: Exit code when stdout's reader has gone (128 + SIGPIPE).
BROKEN_PIPE = 141

_ASCII = {"⊗": "(x)", "×": "x", "·": "*", "−": "-", "–": "-", "—": "-", "…": "...", "≤": "<=", "≥": ">=",
          "≈": "~", "→": "->", "←": "<-", "±": "+/-", "°": "deg", "µ": "u", "²": "^2", "³": "^3", "√": "sqrt",
          "‖": "||", "’": "'", "‘": "'", "“": '"', "”": '"', "\u0302": "^", "\u0304": "-", "\u0303": "~"}


def _transliterate(exc: UnicodeError) -> tuple[str, int]:
    """Codec error handler 'encmc-ascii': what cannot be encoded, spelled in ASCII."""
    if not isinstance(exc, UnicodeEncodeError):
        raise exc
    out = []
    for char in exc.object[exc.start : exc.end]:
        name = unicodedata.name(char, "")
        if char in _ASCII:
            out.append(_ASCII[char])
        elif name.startswith("GREEK SMALL LETTER "):
            out.append(name.removeprefix("GREEK SMALL LETTER ").split()[0].lower())
        elif name.startswith("GREEK CAPITAL LETTER "):
            out.append(name.removeprefix("GREEK CAPITAL LETTER ").split()[0].capitalize())
        else:
            decomposed = unicodedata.normalize("NFKD", char).encode("ascii", "ignore").decode()
            out.append(decomposed or "?")
    return "".join(out), exc.end


codecs.register_error("encmc-ascii", _transliterate)


class OutputError(EncmcError):
    """Standard output cannot be written."""


class BrokenPipe(Exception):
    """Standard output's reader has gone: the command ends quietly."""


class GuardedOutput(io.TextIOBase):
    """Standard output whose write failures are :class:`OutputError` or :class:`BrokenPipe`, not tracebacks."""

    def __init__(self, stream: Any) -> None:
        super().__init__()
        self._stream = stream

    def _guard(self, call: Any, *args: Any) -> Any:
        try:
            return call(*args)
        except BrokenPipeError:
            raise BrokenPipe from None
        except OSError as exc:
            if exc.errno == errno.EPIPE:
                raise BrokenPipe from None
            written = interrupts.written()  # what the command published before it came to print its result
            raise OutputError(f"cannot write to standard output: {exc.strerror or exc}"
                              + (f"; {', '.join(written)} had been written (complete)" if written else ""),
                              "redirect it to a file on a disk with space, or to /dev/null") from None

    def write(self, text: str) -> int:
        return self._guard(self._stream.write, text)

    def flush(self) -> None:
        self._guard(self._stream.flush)

    def isatty(self) -> bool:
        return self._stream.isatty()

    def fileno(self) -> int:
        return self._stream.fileno()

    @property
    def encoding(self) -> str:  # type: ignore[override]
        return self._stream.encoding

    @property
    def errors(self) -> str | None:  # type: ignore[override]
        return self._stream.errors


class QuietOutput(GuardedOutput):
    """Standard error: a diagnostic that cannot be written (stderr to /dev/full, or closed) is dropped; it must
    not end a command whose work is fine."""

    def _guard(self, call: Any, *args: Any) -> Any:
        try:
            return call(*args)
        except (OSError, ValueError):
            return len(args[0]) if args else None


def _ascii_safe(stream: Any) -> None:
    if isinstance(stream, io.TextIOWrapper) and not (stream.encoding or "").lower().replace("-", "").startswith("utf"):
        stream.reconfigure(errors="encmc-ascii")


def install() -> None:
    """Prepare the three streams for a command (see the module docstring); raises OutputError if stdout is closed."""
    if sys.stdin is None:
        sys.stdin = open(os.devnull, encoding="utf-8")  # noqa: SIM115 (the process's stdin, open until exit)
    if sys.stderr is None:
        sys.stderr = open(os.devnull, "w", encoding="utf-8")  # noqa: SIM115
    _ascii_safe(sys.stderr)
    if not isinstance(sys.stderr, QuietOutput):
        sys.stderr = QuietOutput(sys.stderr)
    if sys.stdout is None:
        sys.stdout = open(os.devnull, "w", encoding="utf-8")  # noqa: SIM115 (nothing is written to it)
        raise OutputError("standard output is closed", "redirect it, e.g. >/dev/null to drop the summary")
    _ascii_safe(sys.stdout)
    if not isinstance(sys.stdout, GuardedOutput):
        sys.stdout = GuardedOutput(sys.stdout)


def silence_stdout() -> None:
    """After a failed write: point stdout at the null device, so that the interpreter's last flush at exit
    cannot fail again (it would print 'Exception ignored ...')."""
    try:
        null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(null, sys.stdout.fileno())
        os.close(null)
    except (OSError, ValueError, AttributeError):
        pass
