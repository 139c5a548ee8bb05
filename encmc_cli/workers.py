"""Helper processes on the second core (encryption randomness, scaling arithmetic): one way to start them.

A worker is a daemon child of the command: it dies with it, and it ignores Ctrl-C, which the terminal sends to
the whole process group; the parent handles the interrupt (one line, non-zero exit) and stops the worker, so the
user never sees a second traceback from the child.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
from collections.abc import Callable
from typing import Any


def available_cores() -> int:
    """Cores this process may run on (the affinity mask, which a container or taskset may restrict)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def context() -> Any:
    """fork where the platform has it (instant start, nothing to pickle), spawn elsewhere."""
    methods = multiprocessing.get_all_start_methods()
    return multiprocessing.get_context("fork" if "fork" in methods else "spawn")


def _run(target: Callable[..., None], args: tuple) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    target(*args)


def start(target: Callable[..., None], args: tuple) -> multiprocessing.process.BaseProcess:
    """Start ``target(*args)`` in a daemon worker process that ignores SIGINT."""
    process = context().Process(target=_run, args=(target, args), daemon=True)
    process.start()
    return process


def stop(process: multiprocessing.process.BaseProcess, timeout: float = 5.0) -> None:
    """Terminate a worker and wait for it."""
    process.terminate()
    process.join(timeout=timeout)
