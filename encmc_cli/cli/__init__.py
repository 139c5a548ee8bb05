"""The ``encmc`` command line: one module per command group, each parsing its options, calling the public API
(:mod:`encmc_cli.api`) and rendering the result. No math here.
"""

from __future__ import annotations

from encmc_cli.cli import archives, demo, keys, loops, scenarios, serve  # noqa: F401  (each registers its commands)
from encmc_cli.cli.app import app, main

__all__ = ["app", "main"]
