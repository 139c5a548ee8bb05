"""The ``encmc`` command line: one module per command group, each parsing its options, calling the public API
(:mod:`encmc_cli.api`) and rendering the result. No math here. :mod:`encmc_cli.cli.commands` says which module
registers which command; :func:`main` loads the one a command line needs.
"""

from __future__ import annotations

from encmc_cli.cli.app import app, main

__all__ = ["app", "main"]
