"""The ``encmc`` command line: one module per command group, each parsing its options, calling the public API
(:mod:`encmc_cli.api`) and rendering the result. No math here.
"""

from __future__ import annotations

import sys as _sys

if _sys.argv[1:2] == ["serve"]:  # a service's process never loads the plant side's modules (tests/roles)
    from encmc_cli.cli import serve  # noqa: F401
else:
    # each module registers its commands
    from encmc_cli.cli import archives, demo, keys, loops, scenarios, serve, study  # noqa: F401
from encmc_cli.cli.app import app, main

__all__ = ["app", "main"]
