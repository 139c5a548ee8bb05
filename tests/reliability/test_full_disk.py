"""A full disk: one line naming the file, exit 1, nothing under a final name, no temporary file, inputs intact.

Two real ways to run out of space, both at the process boundary (the kernel refuses the write):

* ``RLIMIT_FSIZE`` on the child process: every write past the limit fails with EFBIG. It needs no privilege,
  so these cases run everywhere.
* A tmpfs of a few kilobytes, mounted in a user namespace (``unshare -rm``): the write fails with ENOSPC, as on
  a full disk. Skipped where user namespaces are not available.

encmc 0.2 crashed with SIGSEGV here (HDF5 could not close a file whose write had failed) and wrote half a key pair.
"""

from __future__ import annotations

import hashlib
import os
import resource
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import assert_one_line_error, run_encmc

from encmc_cli.errors import EncmcError
from encmc_cli.infra.atomic import atomic_outputs


def _encmc() -> list[str]:
    exe = Path(sys.executable).with_name("encmc")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "encmc_cli"]


def _snapshot(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def lab(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("full")
    assert run_encmc("keygen", "--bits", "128", "--out", "k", cwd=root).returncode == 0
    assert run_encmc("signkey", "--out", "lab", cwd=root).returncode == 0
    proc = run_encmc("record", "--key", "k.key", "--duration", "10", "--out", "a.h5", cwd=root)
    assert proc.returncode == 0, proc.stderr
    return root


def _limited(limit: int):
    def limit_file_size() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # the write fails with EFBIG instead of killing
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return limit_file_size


def _run_limited(args: list[str], cwd: Path, limit: int) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*_encmc(), *args], cwd=cwd, capture_output=True, text=True, timeout=600,
                          preexec_fn=_limited(limit), env={**os.environ, "PYTHONDONTWRITEBYTECODE": "1"})


def _assert_refused_cleanly(proc: subprocess.CompletedProcess[str], final: str, folder: Path,
                            before: dict[str, str]) -> None:
    assert proc.returncode == 1, (proc.returncode, proc.stderr)  # not -11: no segmentation fault
    assert_one_line_error(proc, "cannot write", final)
    assert _snapshot(folder) == before, "an input changed, or something was left under a final name"
    assert not [p for p in folder.iterdir() if p.name.endswith(".tmp")], "a temporary file was left"


CASES = {  # what to run, and the final name it must not leave
    "record": (["record", "--key", "k.key", "--duration", "4", "--out", "new.h5"], "new.h5"),
    "scale": (["scale", "a.h5", "--alpha", "2", "--out", "scaled.h5"], "scaled.h5"),
    "scale --in-place": (["scale", "a.h5", "--alpha", "2", "--in-place"], "a.h5"),
    "export csv": (["export", "a.h5", "--key", "k.key", "--out", "x.csv"], "x.csv"),
    "export npz": (["export", "a.h5", "--key", "k.key", "--out", "x.npz"], "x.npz"),
    "replay csv": (["replay", "a.h5", "--key", "k.key", "--out", "r.csv"], "r.csv"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_a_file_size_limit_is_one_line_and_leaves_nothing(lab: Path, tmp_path: Path, case: str) -> None:
    for name in ("k.key", "k.pub", "a.h5"):
        shutil.copy2(lab / name, tmp_path / name)
    args, final = CASES[case]
    before = _snapshot(tmp_path)
    proc = _run_limited(args, tmp_path, limit=6000)  # the key files fit; no archive or table does
    _assert_refused_cleanly(proc, final, tmp_path, before)


def _has_user_namespaces() -> bool:
    if shutil.which("unshare") is None:
        return False
    probe = subprocess.run(["unshare", "-rm", "sh", "-c", "mount -t tmpfs -o size=8k tmpfs /mnt 2>/dev/null || "
                            "mount -t tmpfs -o size=8k tmpfs \"$(mktemp -d)\""], capture_output=True)
    return probe.returncode == 0


needs_tmpfs = pytest.mark.skipif(not _has_user_namespaces(), reason="no user namespaces to mount a small tmpfs")


def _run_on_tmpfs(args: list[str], folder: Path, size: str, prepare: str = "") -> tuple[int, str, list[str]]:
    """Run encmc in ``folder`` with a tmpfs of ``size`` mounted over ``folder/disk`` (in a private mount
    namespace); returns (exit code, stderr, the names left on the tmpfs)."""
    (folder / "disk").mkdir(exist_ok=True)
    listing = folder / "listing.txt"
    script = (f'mount -t tmpfs -o size={size} tmpfs disk && {prepare or "true"} && '
              '"$@" 2>stderr.txt; rc=$?; ls -A disk > listing.txt; exit $rc')
    proc = subprocess.run(["unshare", "-rm", "sh", "-c", script, "sh", *_encmc(), *args], cwd=folder,
                          capture_output=True, text=True, timeout=600)
    return proc.returncode, (folder / "stderr.txt").read_text(), listing.read_text().split()


@needs_tmpfs
@pytest.mark.parametrize("case", ["record", "scale", "scale --in-place"])
def test_a_full_file_system_is_one_line_and_leaves_nothing(lab: Path, tmp_path: Path, case: str) -> None:
    for name in ("k.key", "k.pub", "a.h5"):
        shutil.copy2(lab / name, tmp_path / name)
    args, final = CASES[case]
    args = [a if a not in ("new.h5", "scaled.h5") else f"disk/{a}" for a in args]
    prepare = ""
    if case == "scale --in-place":  # the archive lives on the small disk, with room for itself only
        prepare = "cp a.h5 disk/a.h5 && dd if=/dev/zero of=disk/filler bs=4096 count=1000 2>/dev/null; true"
        args = [a if a != "a.h5" else "disk/a.h5" for a in args]
    rc, stderr, left = _run_on_tmpfs(args, tmp_path, "200k" if prepare else "64k", prepare)
    assert rc == 1, stderr
    assert "Traceback" not in stderr and "file system is full" in stderr, stderr
    assert not [n for n in left if n.endswith(".tmp")], left
    if case == "scale --in-place":
        assert "a.h5" in left  # the original is still there (its bytes are checked by the size-limit test)
    else:
        assert left == [], left


@needs_tmpfs
def test_a_figure_on_a_full_disk_is_one_line_and_the_archive_stays(lab: Path, tmp_path: Path) -> None:
    shutil.copy2(lab / "k.key", tmp_path / "k.key")
    shutil.copy2(lab / "k.pub", tmp_path / "k.pub")
    rc, stderr, left = _run_on_tmpfs(["record", "--key", "k.key", "--duration", "0.5", "--out", "p.h5", "--plot",
                                      "disk"], tmp_path, "16k")
    assert rc == 1 and "Traceback" not in stderr, stderr
    assert "cannot write disk/p-saving.png" in stderr and "file system is full" in stderr, stderr
    assert left == [] and (tmp_path / "p.h5").is_file()  # the archive was complete before the figure was drawn


@needs_tmpfs
def test_a_key_pair_is_written_as_a_pair_or_not_at_all(tmp_path: Path) -> None:
    """encmc 0.2 wrote PREFIX.key and then failed on PREFIX.pub: half a key pair."""
    rc, stderr, left = _run_on_tmpfs(["keygen", "--bits", "128", "--out", "disk/k"], tmp_path, "4k")
    assert rc == 1 and "Traceback" not in stderr and "error:" in stderr, stderr
    assert left == [], left
    rc, stderr, left = _run_on_tmpfs(["signkey", "--out", "disk/s"], tmp_path, "4k")
    assert rc == 1 and "Traceback" not in stderr, stderr
    assert left == [], left


def test_a_pair_whose_second_file_cannot_be_published_leaves_neither(tmp_path: Path) -> None:
    first, second = tmp_path / "k.key", tmp_path / "k.pub"
    with pytest.raises(EncmcError, match="already exists"):
        with atomic_outputs([first, second]) as (a, b):
            a.write_text("secret")
            b.write_text("public")
            second.write_text("someone else's")  # appears while the pair is being written
    assert not first.exists() and second.read_text() == "someone else's"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["k.pub"]


def test_a_forced_pair_that_fails_halfway_puts_the_old_pair_back(tmp_path: Path) -> None:
    first, second = tmp_path / "k.key", tmp_path / "k.pub"
    first.write_text("old secret")
    second.write_text("old public")
    with pytest.raises(OSError):
        with atomic_outputs([first, second], force=True) as (a, b):
            a.write_text("new secret")
            b.write_text("new public")
            second.unlink()
            second.mkdir()  # the second cannot be replaced
            (second / "x").write_text("")
    assert first.read_text() == "old secret"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["k.key", "k.pub"]


def test_a_failure_halfway_on_a_file_system_without_hard_links_undoes_what_it_can(tmp_path: Path,
                                                                                  monkeypatch) -> None:
    """Without hard links (vfat, some SMB shares: link() fails with EPERM) a replaced file has no second name to
    be put back from, so it stays replaced; every other output is still undone: the new one before it is gone."""
    import errno

    new, replaced, failing = tmp_path / "a.csv", tmp_path / "b.csv", tmp_path / "c.csv"
    replaced.write_text("old")
    failing.write_text("old c")

    def no_links(*args, **kwargs):  # noqa: ANN002, ANN003
        raise OSError(errno.EPERM, "Operation not permitted")

    monkeypatch.setattr(os, "link", no_links)
    with pytest.raises(OSError):
        with atomic_outputs([new, replaced, failing], force=True) as (a, b, c):
            a.write_text("new a")
            b.write_text("new b")
            c.write_text("new c")
            failing.unlink()
            failing.mkdir()  # the third cannot be replaced
            (failing / "x").write_text("")
    assert not new.exists()  # undone although the file after it could not be put back
    assert replaced.read_text() == "new b"  # nothing to put back from: it stays, as the docstring says
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b.csv", "c.csv"]
