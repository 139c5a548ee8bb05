"""atomic.py's rules for publishing an output, each at its edge: an existing file is kept unless forced, the
published mode, the longest name, an edit in place that cannot keep the owner, and the sweep of dead writers'
temporary files (which writer is dead, on which host, and what the sweep leaves)."""

from __future__ import annotations

import os
import socket
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest

from encmc_cli.errors import EncmcError, ParameterError
from encmc_cli.infra import atomic


def test_an_existing_file_is_kept_unless_force_is_asked(tmp_path: Path) -> None:
    """atomic_output's default is to keep what is there: nothing is written, the file is unchanged."""
    final = tmp_path / "a.h5"
    final.write_bytes(b"precious")
    with pytest.raises(EncmcError, match="already exists"):
        with atomic.atomic_output(final) as tmp:
            tmp.write_bytes(b"new")
    assert final.read_bytes() == b"precious" and sorted(p.name for p in tmp_path.iterdir()) == ["a.h5"]
    with atomic.atomic_output(final, force=True) as tmp:
        tmp.write_bytes(b"new")
    assert final.read_bytes() == b"new"


def test_published_files_get_0644_unless_a_mode_is_asked(tmp_path: Path) -> None:
    """Data files are readable by all and writable by the owner (never executable); a key's own mode is asked
    for (0600)."""
    finals = [tmp_path / "a.csv", tmp_path / "b.png"]
    with atomic.atomic_outputs(finals) as temps:
        for tmp in temps:
            tmp.write_bytes(b"x")
    assert [stat.S_IMODE(f.stat().st_mode) for f in finals] == [0o644, 0o644]
    with atomic.atomic_output(tmp_path / "c.csv") as tmp:
        tmp.write_bytes(b"x")
    assert stat.S_IMODE((tmp_path / "c.csv").stat().st_mode) == 0o644
    with atomic.atomic_output(tmp_path / "k.key", mode=0o600) as tmp:
        tmp.write_bytes(b"x")
    assert stat.S_IMODE((tmp_path / "k.key").stat().st_mode) == 0o600


def test_a_sweep_removes_dead_writers_files_only_and_counts_them(tmp_path: Path) -> None:
    """What a crashed memory service left is swept at its start: only temporary files of this host's writers
    that no longer run, and the count it reports is theirs."""
    assert atomic.sweep_leftovers(tmp_path) == 0
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    host = atomic._host()
    stale = [tmp_path / f".a.h5.{host}.{gone.pid}.k3j2.tmp", tmp_path / f".b.h5.{host}.{gone.pid}.x9y8.tmp"]
    live = tmp_path / f".c.h5.{host}.{os.getppid()}.a1b2.tmp"
    for path in (*stale, live):
        path.write_bytes(b"half-written")
    assert atomic.sweep_leftovers(tmp_path) == 2
    assert not any(p.exists() for p in stale) and live.exists()
    assert atomic.sweep_leftovers(tmp_path) == 0


def test_another_users_live_process_keeps_its_temporary_file(tmp_path: Path, monkeypatch) -> None:
    """os.kill(pid, 0) on another user's process is refused (EPERM): that process runs, its file is not ours
    to remove."""
    def refused(pid: int, sig: int) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(atomic.os, "kill", refused)
    assert atomic._alive(4242) is True
    path = tmp_path / f".a.h5.{atomic._host()}.4242.k3j2.tmp"
    path.write_bytes(b"half-written")
    assert atomic.leftovers(tmp_path / "a.h5") == [] and atomic.sweep_leftovers(tmp_path) == 0 and path.exists()


def test_a_host_name_becomes_a_file_name_part_without_dots_or_separators(monkeypatch) -> None:
    for name, part in (("lab-1.example.org", "lab-1-example-org"), ("robot_2", "robot_2"), ("a/b c", "a-b-c"),
                       ("", "host")):
        monkeypatch.setattr(socket, "gethostname", lambda name=name: name)
        assert atomic._host() == part


def _like(path: Path, uid: int, mode: int) -> os.stat_result:
    st = os.stat(path)
    return os.stat_result((mode, st.st_ino, st.st_dev, st.st_nlink, uid, 4242, st.st_size, int(st.st_atime),
                           int(st.st_mtime), int(st.st_ctime)))


def test_an_edit_in_place_keeps_the_owner_or_refuses_when_it_cannot(tmp_path: Path, monkeypatch) -> None:
    """The temporary file takes the original's owner and group (``like``). Where that is refused (EPERM, as for
    any user but root): another owner's file is refused in one line and nothing is left; a group that is not
    ours is let go, and the original's mode is kept."""
    original = tmp_path / "a.h5"
    original.write_bytes(b"old")

    def refused(fd: int, uid: int, gid: int) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(atomic.os, "fchown", refused)
    with pytest.raises(EncmcError, match="is owned by another user \\(uid 4243\\); an edit in place would change "
                                         "its owner"):
        with atomic.atomic_output(original, force=True, like=_like(original, 4243, 0o100640)):
            pass
    assert original.read_bytes() == b"old" and [p.name for p in tmp_path.iterdir()] == ["a.h5"]
    with atomic.atomic_output(original, force=True, like=_like(original, os.getuid(), 0o100640)) as tmp:
        tmp.write_bytes(b"new")
    assert original.read_bytes() == b"new" and stat.S_IMODE(original.stat().st_mode) == 0o640


def test_a_final_name_may_take_180_bytes_and_no_more(tmp_path: Path) -> None:
    """The temporary name adds host, pid and a random part to the final one; file systems stop at 255 bytes."""
    atomic.check_writable(tmp_path / ("a" * 177 + ".h5"), force=False)  # 180 bytes
    name = "é" * 89 + ".h5"  # 181 bytes in UTF-8, in 92 characters: the limit counts bytes
    with pytest.raises(ParameterError, match=f"the file name '{'é' * 40}…' is too long \\(181 bytes\\); choose a "
                                             "name of at most 180 bytes"):
        atomic.check_writable(tmp_path / name, force=False)


def test_asking_whether_a_writer_still_runs_sends_it_nothing(tmp_path: Path) -> None:
    """The check is signal 0 (no signal at all): a live writer asked about must keep running."""
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        assert atomic._alive(child.pid)
        time.sleep(0.3)
        assert child.poll() is None and atomic._alive(child.pid)
    finally:
        child.kill()
        child.wait()


def test_a_name_with_the_delete_character_is_refused_as_a_control_character(tmp_path: Path) -> None:
    """DEL (127) is a control character as those below 32 are; the first printable one beyond ASCII is not."""
    for name in ("x\x7f.h5", "x\x1f.h5", "x\x00.h5"):
        with pytest.raises(ParameterError, match="control character"):
            atomic.check_writable(tmp_path / name, force=False)
    atomic.check_writable(tmp_path / "x~ .h5", force=False)  # '~' (126) and ' ' (32) are printable
    atomic.check_writable(tmp_path / "x\x80.h5", force=False)  # refused by nothing here (a file system may)


def test_every_output_is_checked_before_the_block_runs(tmp_path: Path) -> None:
    """The outputs are refused before anything is written: one in a folder that does not exist (the first
    output's folder does), an existing file without force; the block never runs and nothing is left."""
    existing = tmp_path / "old.csv"
    existing.write_text("kept")
    missing = tmp_path / "missing" / "x.csv"
    for finals, force, said in (([tmp_path / "new.csv", missing], True, f"folder {missing.parent} does not exist"),
                                ([existing], False, f"{existing} already exists; use force to overwrite it or "
                                                    "choose another output name")):
        ran = []
        with pytest.raises(EncmcError) as caught:
            with atomic.atomic_outputs(finals, force=force):
                ran.append(True)
        assert str(caught.value).startswith(said) and ran == []
    assert [p.name for p in tmp_path.iterdir()] == ["old.csv"] and existing.read_text() == "kept"


def test_a_full_disk_while_two_outputs_are_written_names_both(tmp_path: Path) -> None:
    """A write that fails inside the block (before any output is published) cannot say which file it was: the
    error names every output, and none of them is left."""
    import errno

    finals = [tmp_path / "t.csv", tmp_path / "t.npz"]
    with pytest.raises(EncmcError) as caught:
        with atomic.atomic_outputs(finals):
            raise OSError(errno.ENOSPC, "No space left on device")
    assert f"cannot write {finals[0]}, {finals[1]}: the file system is full" in str(caught.value)
    assert list(tmp_path.iterdir()) == []


def _replace_by_another_program(final: Path) -> None:
    other = final.with_name("other")
    other.write_bytes(b"theirs")
    os.replace(other, final)


@pytest.mark.parametrize("meanwhile, left", [(_replace_by_another_program, {"a.h5": b"theirs"}),
                                             (Path.unlink, {})], ids=["replaced", "deleted"])
def test_an_edit_in_place_whose_file_changed_meanwhile_is_refused_and_leaves_nothing_beside_it(
        tmp_path: Path, meanwhile, left: dict) -> None:  # noqa: ANN001
    """One output replaced in place needs no second name for the old file (nothing else is published with it):
    when the edit is refused (another program published or deleted the file meanwhile), the folder holds what
    that program left and nothing else."""
    final = tmp_path / "a.h5"
    final.write_bytes(b"old")
    like = os.stat(final)
    with pytest.raises(EncmcError, match="was replaced by another program"):
        with atomic.atomic_outputs([final], force=True, like=like) as (tmp,):
            tmp.write_bytes(b"edited")
            meanwhile(final)
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == left


def test_a_file_named_as_a_key_is_a_key_whatever_it_holds(tmp_path: Path) -> None:
    """protect_keys refuses to write over a file by its name alone (.key, .pub, ...), as over one that begins like
    a key whatever its name."""
    named = tmp_path / "notes.key"
    named.write_bytes(b"plain text, not a key")
    with pytest.raises(EncmcError, match="is a key file"):
        atomic.check_writable(named, force=True, protect_keys=True)
    unnamed = tmp_path / "out.h5"
    unnamed.write_bytes(b"-----BEGIN PRIVATE KEY-----\n")
    with pytest.raises(EncmcError, match="is a key file"):
        atomic.check_writable(unnamed, force=True, protect_keys=True)
    plain = tmp_path / "data.h5"
    plain.write_bytes(b"plain")
    atomic.check_writable(plain, force=True, protect_keys=True)


def test_a_sweep_removes_only_files_of_the_temporary_form(tmp_path: Path) -> None:
    """NAME.HOST.PID.RANDOM.tmp, of this host, of a writer that no longer runs: a name without the random part
    is not one encmc wrote, and stays."""
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    foreign = tmp_path / f".x.{atomic._host()}.{gone.pid}.tmp"
    foreign.write_bytes(b"someone else's")
    assert atomic.sweep_leftovers(tmp_path) == 0 and foreign.exists()
