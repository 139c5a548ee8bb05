"""The console command's entry point: kept free of imports so that a signal while the rest of encmc loads
(numpy, h5py, gmpy2: a few hundred milliseconds) is one line too, not a traceback from inside an import, and
SIGTERM or SIGHUP do not kill it silently before :mod:`encmc_cli.interrupts` is installed."""

from __future__ import annotations

import signal
import sys

_received = signal.SIGINT


def _early(signum: int, frame: object) -> None:
    global _received
    _received = signum
    raise KeyboardInterrupt


_early.encmc_early = True  # type: ignore[attr-defined]  # interrupts.install() replaces it


def main() -> None:
    for name in ("SIGTERM", "SIGHUP"):
        sig = getattr(signal, name, None)
        if sig is not None and signal.getsignal(sig) is signal.SIG_DFL:  # not if ignored (nohup)
            signal.signal(sig, _early)
    try:
        from encmc_cli.cli import main as run
    except KeyboardInterrupt:
        if sys.stderr is not None:
            sys.stderr.write("error: interrupted while starting; nothing was written\n")
        sys.exit(128 + int(_received))
    run()
