"""`scale --in-place` and the archive's other users: nothing lost, whoever else touches the file.

encmc 0.2 replaced the file whatever it was: two concurrent edits both exited 0 and one was lost, a symlink
became a regular file (its target unscaled), mode 0600 became 0644, a read-only file was replaced, and groups
and attributes it did not know were dropped.
"""

from __future__ import annotations

import fcntl
import hashlib
import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import h5py
import pytest
from conftest import assert_one_line_error, run_encmc


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("inplace")
    assert run_encmc("keygen", "--bits", "128", "--out", "k", cwd=root).returncode == 0
    proc = run_encmc("record", "--key", "k.key", "--duration", "2", "--out", "a.h5", cwd=root)
    assert proc.returncode == 0, proc.stderr
    return root / "a.h5"


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _edits(path: Path) -> int:
    with h5py.File(path, "r") as f:
        return len(f["history"])


def _copy(source: Path, folder: Path, name: str = "a.h5") -> Path:
    target = folder / name
    shutil.copyfile(source, target)
    return target


def _scale_in_place(path: Path | str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return run_encmc("scale", str(path), "--alpha", "2", "--in-place", cwd=cwd)


def test_an_archive_another_program_holds_is_refused_and_kept(source: Path, tmp_path: Path) -> None:
    archive = _copy(source, tmp_path)
    before = _digest(archive)
    with h5py.File(archive, "r"):  # a reader (HDF5's shared lock) ...
        assert_one_line_error(_scale_in_place(archive, tmp_path), "in use")
    with open(archive, "rb") as f:  # ... or another editor (an exclusive lock, as encmc takes)
        fcntl.flock(f, fcntl.LOCK_EX)
        assert_one_line_error(_scale_in_place(archive, tmp_path), "in use")
        assert_one_line_error(run_encmc("inspect", str(archive), cwd=tmp_path), "in use")
    assert _digest(archive) == before
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_an_archive_open_for_writing_elsewhere_is_in_use_not_damaged(source: Path, tmp_path: Path) -> None:
    archive = _copy(source, tmp_path)
    holder = subprocess.Popen([sys.executable, "-c", "import h5py, sys; f = h5py.File(sys.argv[1], 'r+'); "
                               "print('open', flush=True); sys.stdin.read()", str(archive)],
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "open"
        for args in (["inspect", "a.h5"], ["scale", "a.h5", "--alpha", "2", "--out", "b.h5"],
                     ["scale", "a.h5", "--alpha", "2", "--in-place"]):
            proc = run_encmc(*args, cwd=tmp_path)
            assert_one_line_error(proc, "in use")
            assert "damaged" not in proc.stderr
    finally:
        holder.communicate("")


def test_concurrent_edits_lose_nothing(source: Path, tmp_path: Path) -> None:
    archive = _copy(source, tmp_path)
    first = _edits(archive)
    command = [str(Path(sys.executable).with_name("encmc")), "scale", "a.h5", "--alpha", "2", "--in-place"]
    if not Path(command[0]).exists():
        command[:1] = [sys.executable, "-m", "encmc_cli"]
    runs = [subprocess.Popen(command, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            for _ in range(3)]
    results = [(run.wait(timeout=300), run.stderr.read()) for run in runs]
    done = sum(rc == 0 for rc, _ in results)
    for rc, stderr in results:
        assert rc == 0 or ("in use" in stderr or "was replaced while" in stderr), stderr
        assert "Traceback" not in stderr
    assert done >= 1
    assert _edits(archive) == first + done  # every edit that said it succeeded is in the file
    assert run_encmc("inspect", "a.h5", cwd=tmp_path).returncode == 0


def test_a_symlink_is_followed_and_stays_a_link(source: Path, tmp_path: Path) -> None:
    (tmp_path / "store").mkdir()
    target = _copy(source, tmp_path / "store")
    (tmp_path / "link.h5").symlink_to(target)
    proc = _scale_in_place("link.h5", tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "link.h5").is_symlink() and (tmp_path / "link.h5").resolve() == target.resolve()
    assert _edits(target) == _edits(source) + 1  # the target was scaled
    assert not [p for p in (tmp_path / "store").iterdir() if p.name != "a.h5"]


@pytest.mark.parametrize("mode", [0o600, 0o640, 0o664])
def test_mode_is_kept(source: Path, tmp_path: Path, mode: int) -> None:
    archive = _copy(source, tmp_path)
    archive.chmod(mode)
    assert _scale_in_place(archive, tmp_path).returncode == 0
    assert stat.S_IMODE(archive.stat().st_mode) == mode


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() != 0, reason="only root can give a file away")
def test_owner_is_kept(source: Path, tmp_path: Path) -> None:
    archive = _copy(source, tmp_path)
    os.chown(archive, 4321, 4321)
    assert _scale_in_place(archive, tmp_path).returncode == 0
    assert (archive.stat().st_uid, archive.stat().st_gid) == (4321, 4321)


@pytest.mark.parametrize("mode", [0o444, 0o400])
def test_a_read_only_archive_is_refused_even_for_root(source: Path, tmp_path: Path, mode: int) -> None:
    archive = _copy(source, tmp_path)
    archive.chmod(mode)
    before = _digest(archive)
    assert_one_line_error(_scale_in_place(archive, tmp_path), "read-only")
    assert _digest(archive) == before and stat.S_IMODE(archive.stat().st_mode) == mode


def test_a_hard_linked_archive_is_refused(source: Path, tmp_path: Path) -> None:
    archive = _copy(source, tmp_path)
    os.link(archive, tmp_path / "other-name.h5")
    before = _digest(archive)
    assert_one_line_error(_scale_in_place(archive, tmp_path), "hard link")
    assert _digest(archive) == before and os.path.samefile(archive, tmp_path / "other-name.h5")


UNKNOWN = {
    "a group": lambda f: f.create_group("notes"),
    "a root attribute": lambda f: f.attrs.create("owner", b"lab 3"),
    "a signal attribute": lambda f: f["signals/theta"].attrs.create("comment", b"calibrated"),
    "a dataset attribute": lambda f: f["signals/theta/ciphertext"].attrs.create("x", 1),
    "a dataset in a signal": lambda f: f["signals/theta"].create_dataset("extra", data=[1, 2]),
    "a key attribute": lambda f: f["key"].attrs.create("comment", b"x"),
}
#: Unknown content that no reader opens (a dataset could be any size, or stored anywhere): refused at open.
REFUSED_AT_OPEN = {"a dataset in a signal": "/signals/theta/extra is a dataset the archive format does not declare"}


@pytest.mark.parametrize("what", list(UNKNOWN))
@pytest.mark.parametrize("in_place", [True, False], ids=["in-place", "out"])
def test_content_encmc_does_not_know_is_never_dropped(source: Path, tmp_path: Path, what: str,
                                                      in_place: bool) -> None:
    archive = _copy(source, tmp_path)
    with h5py.File(archive, "r+") as f:
        UNKNOWN[what](f)
    before = _digest(archive)
    args = ["--in-place"] if in_place else ["--out", "b.h5"]
    proc = run_encmc("scale", "a.h5", "--alpha", "2", *args, cwd=tmp_path)
    assert_one_line_error(proc, REFUSED_AT_OPEN.get(what, "content encmc does not know"))
    assert _digest(archive) == before and not (tmp_path / "b.h5").exists()


def test_a_folder_one_cannot_write_is_refused_before_any_work(source: Path, tmp_path: Path) -> None:
    if os.geteuid() == 0:
        pytest.skip("root writes any folder")
    folder = tmp_path / "ro"
    folder.mkdir()
    archive = _copy(source, folder)
    folder.chmod(0o555)
    try:
        assert_one_line_error(_scale_in_place(archive, tmp_path), "not writable")
    finally:
        folder.chmod(0o755)


def _say_ready_and_wait(conn) -> None:  # noqa: ANN001
    conn.send_bytes(b"ready")
    conn.recv_bytes()


@pytest.mark.parametrize("how", ["flock", "hdf5"])
def test_a_worker_keeps_no_file_or_lock_its_parent_had_open(tmp_path: Path, how: str) -> None:
    """A worker forked while its parent holds an archive (a memory service's other job, an edit's lock) must not
    keep the archive, or its lock, once the parent lets it go: the lock would refuse the next edit as in use."""
    from encmc_cli.infra import workers

    path = tmp_path / "a.h5"
    if how == "flock":
        path.write_bytes(b"an archive")
        fd = os.open(path, os.O_RDWR)
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        let_go = lambda: os.close(fd)  # noqa: E731
    else:  # HDF5's own lock, as a reader of the memory service holds it
        with h5py.File(path, "w") as f:
            f["x"] = [1, 2, 3]
        held = h5py.File(path, "r", locking=True)
        let_go = held.close
    conn, child = workers.context().Pipe()
    process = workers.start(_say_ready_and_wait, (child,))
    child.close()
    try:
        assert conn.poll(30) and conn.recv_bytes() == b"ready"  # it started, and its pipe still works
        let_go()
        other = os.open(path, os.O_RDWR)
        try:
            fcntl.flock(other, fcntl.LOCK_EX | fcntl.LOCK_NB)  # BlockingIOError while the worker shares the lock
        finally:
            os.close(other)
        if how == "hdf5":
            with h5py.File(path, "r+", locking=True):  # HDF5 refuses a file another process holds locked
                pass
    finally:
        conn.send_bytes(b"")
        workers.stop(process)
