"""Modules the command line loads on first use, not at start-up.

Every ``encmc`` command builds the whole typer application first, so whatever the command modules import at
their top is paid by every command, including ``--help``, ``--version`` and each refusal of a bad argument:
importing :mod:`encmc_cli.api` (the loops, the roles, HDF5, the signatures) is most of a second-long start.
The command modules therefore hold :data:`api` as a lazy module (the standard library's
:class:`importlib.util.LazyLoader`): it is executed the first time a command body reads one of its names.
"""

from __future__ import annotations

import importlib.util
import sys
from types import ModuleType


def lazy_module(name: str) -> ModuleType:
    """``name`` as a module that executes on its first attribute access (already imported: that module)."""
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.find_spec(name)
    if spec is None or spec.loader is None:  # pragma: no cover - the package is broken
        raise ImportError(f"no module named {name!r}")
    spec.loader = importlib.util.LazyLoader(spec.loader)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    parent, _, child = name.rpartition(".")
    if parent:  # what a normal import does, so that "from parent import child" finds it
        setattr(sys.modules[parent], child, module)
    return module


api = lazy_module("encmc_cli.api")
