"""Helper processes on the second core (encryption randomness, scaling arithmetic): one way to start them.

A worker is a daemon child of the command: it dies with it, and it ignores Ctrl-C, which the terminal sends to
the whole process group; the parent handles the interrupt (one line, non-zero exit) and stops the worker, so the
user never sees a second traceback from the child.

"Dies with it" must hold when the parent is killed outright (SIGKILL, the OOM killer), when no exit handler
runs: on Linux the kernel is asked to kill the worker then (PR_SET_PDEATHSIG); elsewhere, and as a second line
of defence, the workers' loops wait with a timeout and stop once :func:`parent_alive` says the parent is gone.
A forked worker holds copies of its parent's pipe ends and open files, so it would otherwise wait forever.

A worker needs none of its parent's files (it computes on what it was handed and talks through its pipe), so it
lets them go as it starts (:func:`_release_inherited_files`): otherwise it kept whatever the parent had open at
the fork, such as HDF5's lock on an archive another job of a memory service had read, or a temporary file a
failed command had removed (its space came back only when the worker ended).
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import signal
import stat
import sys
from collections.abc import Callable
from typing import Any

from encmc_cli.config import tunable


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



def poll() -> float:
    """How often a waiting worker checks that its parent is still there (s): ``workers.poll``."""
    return tunable("workers.poll")

_parent: int | None = None


def parent_alive() -> bool:
    """In a worker: whether the process that started it is still its parent (False once it has died)."""
    return _parent is None or os.getppid() == _parent


def _die_with_parent() -> None:
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG: SIGKILL this process when its parent dies
        except (OSError, AttributeError):
            pass


def _release_inherited_files() -> None:
    """In a new worker: every regular file inherited from the parent (stdin, stdout and stderr excepted) is
    pointed at /dev/null, which drops this process's share of the open file and of any lock on it.

    Pointed, not closed: objects inherited from the parent may still own these numbers and close them one day,
    which must not close something else. Pipes and sockets are left alone (this worker's own pipe among them, and
    multiprocessing's, whose end tells the parent that the child has ended). Where /proc is missing, nothing
    changes."""
    try:
        fds = [int(name) for name in os.listdir("/proc/self/fd")]
    except OSError:
        return
    null = os.open(os.devnull, os.O_RDWR)
    try:
        for fd in fds:
            if fd <= 2 or fd == null:
                continue
            try:
                if stat.S_ISREG(os.fstat(fd).st_mode):
                    os.dup2(null, fd, inheritable=False)
            except OSError:  # closed since the listing (the listing's own descriptor)
                continue
    finally:
        os.close(null)


def _run(target: Callable[..., None], args: tuple, parent: int) -> None:
    global _parent
    _parent = parent
    _release_inherited_files()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    for sig in (signal.SIGTERM, getattr(signal, "SIGHUP", signal.SIGTERM)):  # the parent's handlers are not ours:
        signal.signal(sig, signal.SIG_DFL)  # stop() terminates a worker, and that must simply end it
    _die_with_parent()
    if not parent_alive():  # the parent died before the kernel was told
        return
    target(*args)


def start(target: Callable[..., None], args: tuple) -> multiprocessing.process.BaseProcess:
    """Start ``target(*args)`` in a daemon worker process that ignores SIGINT and dies with this process."""
    process = context().Process(target=_run, args=(target, args, os.getpid()), daemon=True)
    process.start()
    return process


def stop(process: multiprocessing.process.BaseProcess, timeout: float = 5.0) -> None:
    """Terminate a worker and wait for it."""
    process.terminate()
    process.join(timeout=timeout)
