"""The console command's entry point: kept free of imports so that a signal while the rest of encmc loads
(numpy, h5py, gmpy2: a few hundred milliseconds) is one line too, not a traceback from inside an import, and
SIGTERM or SIGHUP do not kill it silently before :mod:`encmc_cli.infra.interrupts` is installed."""

from __future__ import annotations

import signal
import sys

_received = signal.SIGINT
#: Whether a signal arrived during the start-up. A KeyboardInterrupt raised inside a finalizer or a weak-reference
#: callback of an import is swallowed by the interpreter ("Exception ignored"), and the command would then run to
#: the end as if nothing had happened: :func:`encmc_cli.infra.interrupts.install` takes this over, so the first
#: ``check()`` raises it again.
received = False


def _early(signum: int, frame: object) -> None:
    global _received, received
    _received, received = signum, True
    raise KeyboardInterrupt


def _unraisable(info: "sys.UnraisableHookArgs") -> None:
    if info.exc_type is not None and issubclass(info.exc_type, KeyboardInterrupt):
        return  # remembered in `received`: the command ends with its one line, not "Exception ignored"
    _default_unraisable(info)


_default_unraisable = sys.unraisablehook
_early.encmc_early = True  # type: ignore[attr-defined]  # interrupts.install() replaces it


def main() -> None:
    for name in ("SIGINT", "SIGTERM", "SIGHUP"):
        sig = getattr(signal, name, None)
        # not if ignored (nohup, a background job)
        if sig is not None and signal.getsignal(sig) in (signal.SIG_DFL, signal.default_int_handler):
            signal.signal(sig, _early)
    sys.unraisablehook = _unraisable
    try:
        from encmc_cli.cli import main as run
        from encmc_cli.cli.commands import register

        register(sys.argv[1:])  # the command's module (every module for the help): part of starting
    except BaseException:
        # A signal during the imports is a KeyboardInterrupt, or another exception where the interpreter wraps
        # it: Python 3.11 turns one raised inside a __set_name__ (a dataclass field's) into a RuntimeError. What
        # decides is whether a signal arrived, not the exception's type; without one, an import bug is raised.
        if not received:
            raise
        if sys.stderr is not None:
            sys.stderr.write("error: interrupted while starting; nothing was written\n")
        sys.exit(128 + int(_received))
    run()
