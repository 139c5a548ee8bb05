"""The console command's entry point: kept free of imports so that a Ctrl-C while the rest of encmc loads
(numpy, h5py, gmpy2: a few hundred milliseconds) is one line too, not a traceback from inside an import."""

from __future__ import annotations

import sys


def main() -> None:
    try:
        from encmc_cli.cli import main as run
    except KeyboardInterrupt:
        if sys.stderr is not None:
            sys.stderr.write("error: interrupted while starting; nothing was written\n")
        sys.exit(130)
    run()
