"""pytest plugin of tools/mutation.py: each test's coverage context, in the test process and in the processes it
starts (through the environment, which ``context = ${ENCMC_MUTATION_CONTEXT}`` in their configuration reads),
each test's duration (so that a mutant runs its fastest tests first), and the tests that fail without a mutant
(which would otherwise "kill" every mutant they run against).

When a mutant's tests run, two more jobs: each test is stopped after its own time limit (a mutant that hangs
one test is killed at once, not after the limit of all of them; ``ENCMC_MUTATION_LIMITS`` names the file of
limits), and the first failing test is written down (``ENCMC_MUTATION_KILLER``), so the next mutants run it
first. A process that does not exit once its tests are done (a mutant that leaves a ZeroMQ socket open blocks
the context's end at exit, outside any test's limit) is stopped after ``EXIT_SECONDS`` and counts as killed: a
command of encmc's would hang the same way.

The limits apply only where ``ENCMC_MUTATION_LIMITS`` is set (a mutant's run), never to the coverage run."""

from __future__ import annotations

import json
import os
import threading
import time

import pytest

_durations: dict[str, float] = {}
_failed: list[str] = []
#: Seconds a mutant's test process may take to exit after its last test.
EXIT_SECONDS = 20.0
_limits: dict[str, float] | None = None


def _limit(nodeid: str) -> float | None:
    global _limits
    path = os.environ.get("ENCMC_MUTATION_LIMITS")
    if not path:
        return None
    if _limits is None:
        with open(path) as f:
            _limits = json.load(f)
    return _limits.get(nodeid)


def _killed(nodeid: str) -> None:
    path = os.environ.get("ENCMC_MUTATION_KILLER")
    if path and not os.path.exists(path):
        with open(path, "w") as f:
            f.write(nodeid)


def _hung(nodeid: str) -> None:
    # the test is in a loop or a wait it will not leave; the process and what it started are stopped (the
    # caller kills the process group), and the exit status says the mutant was killed
    _killed(nodeid)
    os._exit(70)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):  # noqa: ANN001, ANN201
    os.environ["ENCMC_MUTATION_CONTEXT"] = item.nodeid
    try:
        import coverage

        current = coverage.Coverage.current()
    except ImportError:
        current = None
    if current is not None:
        current.switch_context(item.nodeid)
    limit = _limit(item.nodeid)
    timer = threading.Timer(limit, _hung, (item.nodeid,)) if limit else None
    if timer is not None:
        timer.daemon = True
        timer.start()
    started = time.perf_counter()
    yield
    _durations[item.nodeid] = time.perf_counter() - started
    if timer is not None:
        timer.cancel()
    if current is not None:
        current.switch_context("")
    os.environ.pop("ENCMC_MUTATION_CONTEXT", None)


def pytest_runtest_logreport(report) -> None:  # noqa: ANN001
    if report.failed and report.nodeid not in _failed:
        _failed.append(report.nodeid)
        _killed(report.nodeid)


def pytest_sessionfinish(session) -> None:  # noqa: ANN001
    path = os.environ.get("ENCMC_MUTATION_DURATIONS")
    if path and _durations:  # one file per test process (pytest-xdist's workers each write theirs)
        with open(f"{path}.{os.getpid()}.json", "w") as f:
            json.dump({"durations": _durations, "failed": _failed}, f)
    if os.environ.get("ENCMC_MUTATION_LIMITS"):  # a mutant's run: its process must also exit
        watchdog = threading.Timer(EXIT_SECONDS, _hung, ("(the test process did not exit after its tests)",))
        watchdog.daemon = True
        watchdog.start()
