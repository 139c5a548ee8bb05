"""SIGKILL at random moments: the final name never holds an incomplete archive; a source is never altered or lost.

Each command is first timed (the shorter of two runs); then it is killed KILLS times at moments drawn uniformly
over that time (seeded).
After every kill the final name holds nothing or an archive that passes every check; every source still
passes every check, byte-identical to before unless the command was `scale --in-place` and it completed; and
no worker process of the killed command is left running.
"""

from __future__ import annotations

import hashlib
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import beside_weak_key_warnings, write_long_archive

from encmc_cli.memory import reader, writer

KILLS = 6  # per command: 18 kills at random moments in all (14 each before the suite outgrew 10 minutes)
pytestmark = pytest.mark.slow


def _encmc(*args: str, cwd: Path) -> subprocess.Popen:
    exe = Path(sys.executable).with_name("encmc")
    return subprocess.Popen([str(exe), *args], cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _valid(path: Path) -> bool:
    with reader.open_archive(path) as archive:
        return archive.steps > 0


def _children(pid: int) -> list[int]:
    """Processes whose parent is ``pid`` (from /proc; empty where there is no /proc)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:  # the process ended while we looked
            continue
        if int(fields[1]) == pid:
            found.append(int(stat.parent.name))
    return found


def _workers(pid: int) -> list[int]:
    """The children of ``pid`` that are encmc's own worker processes (forked: the same command line), not
    helpers a library runs while it loads (e.g. `uname -p`)."""
    try:
        command = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return []
    found = []
    for child in _children(pid):
        try:
            if Path(f"/proc/{child}/cmdline").read_bytes() == command:
                found.append(child)
        except OSError:
            continue
    return found


def _gone(pids: list[int], timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if not any(Path(f"/proc/{pid}").exists() for pid in pids):
            return True
        time.sleep(0.05)
    return False


def _kill_campaign(args: list[str], cwd: Path, check, seed: int) -> dict[str, int]:
    # the shorter of two timed runs: the first (cold files, a slow moment of a noisy machine) can take twice
    # as long, and kill moments drawn over it then mostly find the command finished
    durations = []
    for _ in range(2):
        started = time.perf_counter()
        assert _encmc(*args, cwd=cwd).wait() == 0
        durations.append(time.perf_counter() - started)
    duration = min(durations)
    rng = random.Random(seed)
    outcome = {"killed": 0, "finished": 0, "workers": 0}
    for _ in range(KILLS):
        proc = _encmc(*args, cwd=cwd)
        # within the first 80 % of the shorter run: under load a command often ends sooner than its timed runs,
        # and a kill moment after the end kills nothing
        time.sleep(rng.uniform(0.0, 0.8 * duration))
        if proc.poll() is None:
            workers = _workers(proc.pid)  # the randomness or scaling worker, if it has started
            os.kill(proc.pid, signal.SIGKILL)
            outcome["killed"] += 1
            outcome["workers"] += len(workers)
            # a worker holds copies of its parent's pipes and files: it must not outlive a killed command
            assert _gone(workers), f"worker processes {workers} outlived the killed {args[0]}"
        else:
            outcome["finished"] += 1
        proc.wait()
        check()
    print(f"{args[0]}: {outcome}")  # quoted in the closing note (pytest -s shows it)
    return outcome


@pytest.fixture(scope="module")
def lab(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("crash")
    write_long_archive(root, 96 * 1024)  # long enough that scaling takes over half a second (128-bit: cheap checks)
    return root


def test_record_killed_never_leaves_a_half_archive(lab: Path) -> None:
    target = lab / "rec.h5"

    def check() -> None:
        assert not target.exists() or _valid(target)

    args = ["record", "--key", "k.key", "--duration", "15", "--out", "rec.h5", "--force"]
    outcome = _kill_campaign(args, lab, check, seed=1)
    assert outcome["killed"] >= KILLS // 2, outcome
    # the killed runs' temporary files are swept by the next run that writes rec.h5
    assert subprocess.run([str(Path(sys.executable).with_name("encmc")), *args], cwd=lab, capture_output=True,
                          timeout=120).returncode == 0
    assert not [p for p in lab.iterdir() if p.name.startswith(".rec.h5.")]


def test_scale_killed_never_alters_the_source(lab: Path) -> None:
    source, target = lab / "source.h5", lab / "scaled.h5"
    before = _digest(source)

    def check() -> None:
        assert _digest(source) == before
        assert not target.exists() or _valid(target)

    outcome = _kill_campaign(["scale", "source.h5", "--alpha", "2,1", "--out", "scaled.h5", "--force"], lab,
                             check, seed=2)
    assert outcome["killed"] >= KILLS // 2, outcome


def test_scale_in_place_killed_leaves_the_old_or_the_new_archive(lab: Path) -> None:
    source = lab / "inplace.h5"
    source.write_bytes((lab / "source.h5").read_bytes())
    seen = {_digest(source)}

    def check() -> None:
        assert _valid(source)  # never gone, never half-written
        with reader.open_archive(source, content=False) as archive:
            assert archive.history and all(h["operation"] == "scale" for h in archive.history)
        seen.add(_digest(source))

    # alpha 1,1 keeps the headroom constant, so the campaign can run as long as it likes
    outcome = _kill_campaign(["scale", "inplace.h5", "--alpha", "1,1", "--alpha-bound", "1", "--gain", "1",
                              "--in-place"], lab, check, seed=3)
    assert outcome["killed"] >= KILLS // 2, outcome
    stray = [p for p in lab.iterdir() if p.name.startswith(".") and p.name.endswith(".tmp")]
    assert all(p.name.startswith((".inplace.h5.", ".scaled.h5.", ".rec.h5.")) for p in stray)


@pytest.mark.parametrize("command", ["record", "scale"])
def test_ctrl_c_is_one_line_and_leaves_nothing(lab: Path, command: str) -> None:
    """Ctrl-C (SIGINT to the whole process group, as a terminal sends it) once the worker runs: one line, exit
    130, nothing under the requested name, no temporary file, no worker left behind."""
    target = lab / f"interrupted-{command}.h5"
    if command == "scale" and not (lab / "long.h5").exists():  # long enough to be interrupted mid-work
        with reader.open_archive(lab / "source.h5") as source:
            rows = {name: source._f[f"signals/{name}/ciphertext"][:1024] for name in source.signals}
            session = {**source.session, "steps": 8 * source.steps}
            writer.write_archive(lab / "long.h5", source.public_key, session, list(source.signals.values()), [],
                            (rows for _ in range(8 * source.steps // 1024)))
    args = (["record", "--key", "k.key", "--duration", "60", "--out", target.name] if command == "record"
            else ["scale", "long.h5", "--alpha", "2,1", "--out", target.name])
    exe = Path(sys.executable).with_name("encmc")
    proc = subprocess.Popen([str(exe), *args], cwd=lab, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    deadline = time.monotonic() + 20
    workers: list[int] = []
    while not workers and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
        workers = _workers(proc.pid)
    assert workers, (f"{command} should have started its worker (this machine has one core?); "
                     f"exit {proc.poll()}, stderr {proc.stderr.read() if proc.poll() is not None else ''}")
    assert proc.poll() is None, "the command finished before it could be interrupted"
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    lines = beside_weak_key_warnings(err)
    assert len(lines) == 1 and lines[0].startswith("error: interrupted"), err
    assert "Traceback" not in err
    assert not target.exists()
    assert not [p for p in lab.iterdir() if p.name.startswith(f".{target.name}.")]
    assert _gone(workers)


def _wait_for_mapping(proc: subprocess.Popen, marker: str, timeout: float = 60.0) -> bool:
    """Poll /proc/<pid>/maps until a shared object whose path contains `marker` is mapped: the moment the process
    is inside that extension's import (True), or the process has ended first (False)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            if marker in Path(f"/proc/{proc.pid}/maps").read_text():
                return True
        except OSError:
            return False
        time.sleep(0.0005)
    return False


@pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="needs /proc/<pid>/maps to see the imports")
@pytest.mark.parametrize("marker", ["_multiarray_umath", "/h5py/", "gmpy2"])
def test_ctrl_c_while_starting_is_one_line(lab: Path, marker: str) -> None:
    """Ctrl-C while encmc is still importing numpy (the command line's own imports, under the entry point's
    early handler), then h5py and gmpy2 (the command's, after :mod:`encmc_cli.infra.interrupts` took over).

    The signal is sent when the extension's shared object appears in the process's memory map, not after a fixed
    delay: on a loaded machine the interpreter's own start-up (site, the console script's `import re`) can outlast
    any fixed delay, and a signal there is Python's, before a line of encmc has run."""
    exe = Path(sys.executable).with_name("encmc")
    proc = subprocess.Popen([str(exe), "record", "--key", "k.key", "--duration", "60", "--out", "starting.h5"],
                            cwd=lab, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    seen = _wait_for_mapping(proc, marker)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    assert seen, (marker, proc.returncode, err)
    assert proc.returncode == 130, (marker, proc.returncode, err)
    lines = beside_weak_key_warnings(err)
    assert len(lines) == 1 and lines[0].startswith("error: interrupted"), (marker, err)
    if marker == "_multiarray_umath":
        assert "while starting" in lines[0], err  # the entry point's handler, not the command's
    assert not (lab / "starting.h5").exists()


_SWALLOWED_AT_START = """
import builtins, os, signal, sys
import encmc_cli.entry as entry
sys.argv = ["encmc", "record", "--key", "k.key", "--duration", "60", "--out", "starting.h5"]
class Finalized:
    def __del__(self):  # the handler's KeyboardInterrupt is raised in here, and the interpreter swallows it
        os.kill(os.getpid(), signal.SIGINT)
        for _ in range(1000):
            pass
real_import = builtins.__import__
def importing(name, *args, **kwargs):
    if name == "encmc_cli.cli":
        builtins.__import__ = real_import
        Finalized()
    return real_import(name, *args, **kwargs)
builtins.__import__ = importing
entry.main()
"""


def test_ctrl_c_swallowed_while_starting_still_ends_the_command(lab: Path) -> None:
    """A Ctrl-C during the start-up whose KeyboardInterrupt an import's finalizer swallowed ("Exception ignored")
    is remembered: the command ends with the one line instead of recording for a minute (seen once in CI)."""
    proc = subprocess.run([sys.executable, "-c", _SWALLOWED_AT_START], cwd=lab, capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 130, (proc.returncode, proc.stderr)
    lines = beside_weak_key_warnings(proc.stderr)
    assert len(lines) == 1 and lines[0].startswith("error: interrupted"), proc.stderr
    assert not (lab / "starting.h5").exists()
