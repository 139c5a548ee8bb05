"""pytest plugin of tools/mutation.py: each test's coverage context, in the test process and in the processes it
starts (through the environment, which ``context = ${ENCMC_MUTATION_CONTEXT}`` in their configuration reads),
each test's duration (so that a mutant runs its fastest tests first), and the tests that fail without a mutant
(which would otherwise "kill" every mutant they run against)."""

from __future__ import annotations

import json
import os
import time

import pytest

_durations: dict[str, float] = {}
_failed: list[str] = []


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
    started = time.perf_counter()
    yield
    _durations[item.nodeid] = time.perf_counter() - started
    if current is not None:
        current.switch_context("")
    os.environ.pop("ENCMC_MUTATION_CONTEXT", None)


def pytest_runtest_logreport(report) -> None:  # noqa: ANN001
    if report.failed and report.nodeid not in _failed:
        _failed.append(report.nodeid)


def pytest_sessionfinish(session) -> None:  # noqa: ANN001
    path = os.environ.get("ENCMC_MUTATION_DURATIONS")
    if path and _durations:  # one file per test process (pytest-xdist's workers each write theirs)
        with open(f"{path}.{os.getpid()}.json", "w") as f:
            json.dump({"durations": _durations, "failed": _failed}, f)
