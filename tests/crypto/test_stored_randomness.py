"""Randomness made ahead (``encmc randomness``, crypto/fast/stored.py) is handled as a secret: a file of the user's
own with mode 0600, each triple used at most once, even across a kill, zeroed on disk before it is used, and
zeroed in memory when the run ends; a file that is not for this key, or not private, is refused in one line."""

from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import assert_one_line_error, run_encmc

import encmc_cli as encmc
from encmc_cli.crypto import keyfiles, secret
from encmc_cli.crypto.fast import stored
from encmc_cli.crypto.fast.pool import Encryptor
from encmc_cli.errors import EncmcError, ParameterError
from encmc_cli.memory import reader


def _cursor(path: Path) -> int:
    return struct.unpack("<Q", path.read_bytes()[stored._CURSOR : stored._CURSOR + 8])[0]


def _triples(path: Path, pk) -> np.ndarray:  # noqa: ANN001
    """Every triple of the file as it is on disk now ((count, 3, n) limbs)."""
    n = pk.group.field.n
    return np.frombuffer(path.read_bytes()[stored.HEADER.size :], dtype=np.uint64).reshape(-1, 3, n)


def _archive_c1(path: Path, pk) -> set[int]:  # noqa: ANN001
    """Every c1 of the archive's rows, as integers."""
    found: set[int] = set()
    with reader.open_archive(path) as archive:
        for _, block in archive.stream(raw=True):
            for rows in block.values():
                found.update(int.from_bytes(bytes(row[0]), "big") for row in np.asarray(rows))
    return found


def _g_r(triples: np.ndarray, pk) -> set[int]:  # noqa: ANN001
    return {int(x) for x in pk.group.field.to_ints(np.ascontiguousarray(triples[:, 0]))}


def test_a_file_is_private_and_each_take_is_zeroed_on_disk_before_it_is_returned(tmp_path: Path, sk128) -> None:
    path = stored.make(sk128.public, tmp_path / "a.rnd", 100)
    assert (path.stat().st_mode & 0o777) == 0o600
    before = _triples(path, sk128.public).copy()
    assert np.all(np.any(before[:, 0] != 0, axis=1))
    with stored.StoredRandomness(path, sk128.public) as pool:
        first = pool.take(30)
        assert np.array_equal(first, before[:30]) and first.flags.writeable
        assert _cursor(path) == 30 and pool.remaining == 70
        assert not _triples(path, sk128.public)[:30].any()  # gone from the disk
        assert np.array_equal(_triples(path, sk128.public)[30:], before[30:])
        rest = pool.take(500)
        assert np.array_equal(rest, before[30:]) and pool.take(1).shape == (0, 3, sk128.public.group.field.n)
    # a triple made of g^r, h^r R, h^-r: (g^r)^s = h^r, and h^r h^-r = 1
    field, p = sk128.public.group.field, sk128.public.group.p
    g_r, h_inv = (field.to_ints(np.ascontiguousarray(before[:3, k])) for k in (0, 2))
    h_r = [int(x) for x in field.to_ints(field.from_mont(np.ascontiguousarray(before[:3, 1])))]
    assert h_r == [pow(int(x), int(sk128.s), p) for x in g_r]
    assert all(a * int(b) % p == 1 for a, b in zip(h_r, h_inv))


@pytest.mark.parametrize("zeroed", [4, 10, 16])
def test_zeros_a_crash_left_before_the_cursor_moved_are_skipped(tmp_path: Path, sk128, zeroed: int) -> None:
    """A block's zeros written, the cursor not (a kill between the two writes): a take reads on past them, and
    still gives as many triples as asked (a block of zeros alone is no end of the file)."""
    path = stored.make(sk128.public, tmp_path / "a.rnd", 30)
    before = _triples(path, sk128.public).copy()
    with open(path, "r+b") as f:
        f.seek(stored.HEADER.size)
        f.write(bytes(zeroed * before[0].nbytes))
    with stored.StoredRandomness(path, sk128.public) as pool:
        assert np.array_equal(pool.take(10), before[zeroed : zeroed + 10])
        assert pool.remaining == 30 - zeroed - 10


def test_a_block_a_kill_left_unzeroed_behind_the_cursor_is_zeroed_at_the_next_open(tmp_path: Path, sk128) -> None:
    path = stored.make(sk128.public, tmp_path / "a.rnd", 2000)
    before = _triples(path, sk128.public).copy()
    with open(path, "r+b") as f:  # blocks up to 600 zeroed, then the cursor moved to 1300 and the kill came
        f.seek(stored.HEADER.size)
        f.write(bytes(600 * before[0].nbytes))
        f.seek(stored._CURSOR)
        f.write(struct.pack("<Q", 1300))
    with stored.StoredRandomness(path, sk128.public) as pool:
        on_disk = _triples(path, sk128.public)
        assert not on_disk[:1300].any() and np.array_equal(on_disk[1300:], before[1300:])
        assert np.array_equal(pool.take(5), before[1300:1305])


def test_two_plant_sides_on_one_file_never_take_the_same_triple(tmp_path: Path, sk128) -> None:
    path = stored.make(sk128.public, tmp_path / "a.rnd", 300)
    a, b = stored.StoredRandomness(path, sk128.public), stored.StoredRandomness(path, sk128.public)
    taken = [a.take(50), b.take(70), a.take(100), b.take(100)]
    seen = _g_r(np.concatenate(taken), sk128.public)
    assert len(seen) == 300 and sum(len(t) for t in taken) == 300
    a.close(), b.close()


def test_what_an_encryptor_holds_is_zeroed_when_it_closes(tmp_path: Path, sk128) -> None:
    path = stored.make(sk128.public, tmp_path / "a.rnd", 2000)
    encryptor = Encryptor(sk128.public, stored=stored.StoredRandomness(path, sk128.public))
    deadline = time.monotonic() + 10
    while not encryptor._stored_ready and time.monotonic() < deadline:
        time.sleep(0.01)
    data, hints = encryptor.encrypt_values(np.zeros(9), np.full(9, 1e6))
    assert _g_r(_triples(tmp_path / "a.rnd", sk128.public), sk128.public).isdisjoint(
        {int(x) for x in sk128.public.group.field.to_ints(np.ascontiguousarray(data[:, 0]))})
    held = list(encryptor._stored_ready)
    assert held and all(b.any() for b in held)
    encryptor.close()
    assert not any(b.any() for b in held)  # zeroed, not only dropped


@pytest.mark.parametrize("case", ["mode", "other key", "damaged", "not one", "missing"])
def test_a_file_that_cannot_be_used_is_one_line(tmp_path: Path, sk128, case: str) -> None:
    keyfiles.save_key_pair(sk128, tmp_path / "k")
    path = tmp_path / "a.rnd"
    other = secret.generate(128)
    stored.make(other.public if case == "other key" else sk128.public, path, 20)
    if case == "mode":
        os.chmod(path, 0o644)
    elif case == "damaged":
        with open(path, "r+b") as f:
            f.truncate(path.stat().st_size - 1)
    elif case == "not one":
        path.write_bytes(b"hello" * 40)
        os.chmod(path, 0o600)
    elif case == "missing":
        path.unlink()
    proc = run_encmc("record", "--key", str(tmp_path / "k.key"), "--duration", "0.2", "--out",
                     str(tmp_path / "r.h5"), "--randomness", str(path), cwd=tmp_path)
    needle = {"mode": "readable by others", "other key": "made for another key", "damaged": "is damaged",
              "not one": "not an encmc randomness file", "missing": "does not exist"}[case]
    assert_one_line_error(proc, needle)
    assert not (tmp_path / "r.h5").exists()


def test_a_recording_encrypts_with_the_files_triples_and_the_command_makes_it_private(tmp_path: Path,
                                                                                      sk128) -> None:
    keyfiles.save_key_pair(sk128, tmp_path / "k")
    made = run_encmc("randomness", str(tmp_path / "k.pub"), "--seconds", "2", "--rate", "50", "--out",
                     str(tmp_path / "a.rnd"), "--json", cwd=tmp_path)
    assert made.returncode == 0, made.stderr
    path = tmp_path / "a.rnd"
    assert (path.stat().st_mode & 0o777) == 0o600 and stored.StoredRandomness(path, sk128.public).count == 1800
    before = _g_r(_triples(path, sk128.public), sk128.public)
    proc = run_encmc("record", "--key", str(tmp_path / "k.key"), "--duration", "0.5", "--out",
                     str(tmp_path / "r.h5"), "--randomness", str(path), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    recorded = _archive_c1(tmp_path / "r.h5", sk128.public)
    assert recorded and recorded <= before  # every ciphertext of the archive made with a triple of the file
    assert _cursor(path) > 0 and not _triples(path, sk128.public)[: _cursor(path)].any()


def test_a_file_used_up_mid_run_is_said_once_and_the_run_goes_on(tmp_path: Path, sk128) -> None:
    """A file smaller than the session: its triples are used first, then the run makes the rest itself and says
    so in one warning line (never silently: at high rates that can make periods late)."""
    keyfiles.save_key_pair(sk128, tmp_path / "k")
    path = stored.make(sk128.public, tmp_path / "small.rnd", 600)
    before = _g_r(_triples(path, sk128.public), sk128.public)
    proc = run_encmc("record", "--key", str(tmp_path / "k.key"), "--duration", "0.5", "--out",
                     str(tmp_path / "r.h5"), "--randomness", str(path), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    said = [line for line in proc.stderr.splitlines() if "is used up" in line]
    assert len(said) == 1 and said[0].startswith("warning:") and "small.rnd" in said[0], proc.stderr
    assert _cursor(path) == 600 and not _triples(path, sk128.public).any()
    recorded = _archive_c1(tmp_path / "r.h5", sk128.public)
    assert recorded & before and not recorded <= before  # the file's triples first, then the run's own


def test_a_killed_run_uses_no_triple_the_next_run_uses(tmp_path: Path, sk128) -> None:
    """A recording killed (SIGKILL) mid-session: every triple it took is behind the cursor, and zeroed on disk by
    the next open at the latest; the
    next run's ciphertexts are all made with triples from beyond it, none with one the killed run could have used."""
    keyfiles.save_key_pair(sk128, tmp_path / "k")
    path = stored.make(sk128.public, tmp_path / "a.rnd", 40_000)
    snapshot = _triples(path, sk128.public).copy()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    killed = subprocess.Popen([sys.executable, "-m", "encmc_cli", "record", "--key", str(tmp_path / "k.key"),
                               "--duration", "30", "--realtime", "--out", str(tmp_path / "killed.h5"),
                               "--randomness", str(path)], cwd=tmp_path, env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while _cursor(path) < 3000 and time.monotonic() < deadline:  # a few blocks in: the loop is running
        time.sleep(0.05)
    killed.send_signal(signal.SIGKILL)
    killed.wait()
    used = _cursor(path)
    assert 3000 <= used < 40_000 and not (tmp_path / "killed.h5").exists()
    # behind the cursor nothing is left once the file is opened again (a kill between a take's cursor and its
    # zeros leaves that block for the next open to zero); beyond it, the file as it was made
    stored.StoredRandomness(path, sk128.public).close()
    on_disk = _triples(path, sk128.public)
    assert not on_disk[:used].any() and np.array_equal(on_disk[used:], snapshot[used:])
    proc = run_encmc("record", "--key", str(tmp_path / "k.key"), "--duration", "0.5", "--out",
                     str(tmp_path / "next.h5"), "--randomness", str(path), cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    recorded = _archive_c1(tmp_path / "next.h5", sk128.public)
    assert recorded <= _g_r(snapshot[used:], sk128.public)
    assert recorded.isdisjoint(_g_r(snapshot[:used], sk128.public))


def test_the_api_sizes_the_file_by_seconds_rate_and_joints(tmp_path: Path, sk128) -> None:
    made = encmc.make_randomness(sk128.public, tmp_path / "a.rnd", seconds=0.5, rate=100, joints=2)
    assert made["triples"] == 0.5 * 100 * 9 * 2 * 2
    assert made["bytes"] == stored.HEADER.size + made["triples"] * stored.triple_bytes(sk128.public)
    for bad in ({"seconds": 0}, {"rate": float("nan")}, {"joints": 0}):
        with pytest.raises(ParameterError, match="out of range"):
            encmc.make_randomness(sk128.public, tmp_path / "b.rnd", **{"seconds": 1, "rate": 50, **bad})


def test_the_command_never_writes_over_a_key_and_refuses_a_size_beyond_its_limit(tmp_path: Path, sk128) -> None:
    keyfiles.save_key_pair(sk128, tmp_path / "k")
    key_bytes = (tmp_path / "k.key").read_bytes()
    proc = run_encmc("randomness", str(tmp_path / "k.pub"), "--seconds", "1", "--out", str(tmp_path / "k.key"),
                     "--force", cwd=tmp_path)
    assert proc.returncode != 0 and "Traceback" not in proc.stderr
    assert (tmp_path / "k.key").read_bytes() == key_bytes
    proc = run_encmc("randomness", str(tmp_path / "k.pub"), "--seconds", "1e18", "--out", str(tmp_path / "b.rnd"),
                     cwd=tmp_path)
    assert_one_line_error(proc, "triples, not")
    assert not (tmp_path / "b.rnd").exists()


def test_the_header_is_the_documented_layout(tmp_path: Path, sk128) -> None:
    """The module's format, byte for byte: magic, the key's fingerprint (32 bytes), limbs n (u32), triples (u64),
    the cursor (u64) at byte 52, 4 zero bytes; then the triples, 3 n limbs each."""
    pk = sk128.public
    path = stored.make(pk, tmp_path / "a.rnd", 7)
    with stored.StoredRandomness(path, pk) as pool:
        pool.take(3)
    data = path.read_bytes()
    assert len(data) == 64 + 7 * 3 * 8 * pk.group.field.n == stored.HEADER.size + 7 * stored.triple_bytes(pk)
    assert data[:8] == b"EMCRND01" and data[8:40] == bytes.fromhex(pk.fingerprint)
    assert struct.unpack_from("<IQQ", data, 40) == (pk.group.field.n, 7, 3) and data[60:64] == bytes(4)


def test_a_file_of_the_wrong_size_is_damaged_whatever_its_header_says(tmp_path: Path, sk128) -> None:
    """One byte more than the header's count of triples (the limbs right) is refused as damaged, as one less is:
    a file's size is checked on its own, not only with n."""
    path = stored.make(sk128.public, tmp_path / "a.rnd", 5)
    with open(path, "ab") as f:
        f.write(b"\x01")
    with pytest.raises(stored.RandomnessError, match="is damaged .its size does not match its header"):
        stored.StoredRandomness(path, sk128.public)


def test_another_keys_file_names_both_fingerprints_by_16_characters(tmp_path: Path, sk128) -> None:
    other = secret.generate(128)
    path = stored.make(other.public, tmp_path / "a.rnd", 5)
    with pytest.raises(stored.RandomnessError) as caught:
        stored.StoredRandomness(path, sk128.public)
    assert f"({other.public.fingerprint[:16]}, not {sk128.public.fingerprint[:16]})" in str(caught.value)


def test_the_first_triple_a_kill_left_unzeroed_is_zeroed_too(tmp_path: Path, sk128) -> None:
    """The cursor moved past triple 0 and the kill came before its zeros: the next open zeroes it (the wipe runs
    back to the file's first triple, not to the second)."""
    path = stored.make(sk128.public, tmp_path / "a.rnd", 4)
    before = _triples(path, sk128.public).copy()
    with open(path, "r+b") as f:
        f.seek(stored._CURSOR)
        f.write(struct.pack("<Q", 1))
    with stored.StoredRandomness(path, sk128.public) as pool:
        assert not _triples(path, sk128.public)[0].any()
        assert np.array_equal(pool.take(3), before[1:])


def test_a_take_that_would_wait_for_another_thread_gives_none_at_once(tmp_path: Path, sk128) -> None:
    """``wait=False`` while another thread takes: an empty (0, 3, n) array, nothing moved on disk."""
    path = stored.make(sk128.public, tmp_path / "a.rnd", 4)
    with stored.StoredRandomness(path, sk128.public) as pool:
        with pool._lock:  # what another thread's take holds
            got = pool.take(2, wait=False)
        assert got.shape == (0, 3, sk128.public.group.field.n) and _cursor(path) == 0
        assert pool.take(2, wait=False).shape == (2, 3, sk128.public.group.field.n)


def test_make_refuses_a_count_beyond_two_to_the_32_and_an_existing_file_without_force(tmp_path: Path, sk128) -> None:
    with pytest.raises(stored.RandomnessError, match="holds 1 to 4294967296 triples, not 4294967297"):
        stored.make(sk128.public, tmp_path / "a.rnd", (1 << 32) + 1)
    with pytest.raises(stored.RandomnessError, match="not 0"):
        stored.make(sk128.public, tmp_path / "a.rnd", 0)
    first = stored.make(sk128.public, tmp_path / "a.rnd", 3).read_bytes()
    with pytest.raises(EncmcError, match="a.rnd already exists"):
        stored.make(sk128.public, tmp_path / "a.rnd", 3)
    assert (tmp_path / "a.rnd").read_bytes() == first  # nothing already stored is lost
    assert stored.make(sk128.public, tmp_path / "a.rnd", 3, force=True).read_bytes() != first


def test_encryptions_per_second_are_nine_per_joint_and_arm() -> None:
    """Eq. (8): each arm sends 9 own signals per joint each step; one joint and two arms by default."""
    assert stored.encryptions_per_second(500) == 9000
    assert stored.encryptions_per_second(50, joints=6) == 5400 and stored.encryptions_per_second(1000, arms=1) == 9000


def test_closing_twice_closes_no_other_descriptor(tmp_path: Path, sk128) -> None:
    """A second close (a with-block's exit after an explicit close) closes nothing: not descriptor 0, which a
    closed file's number must never be taken for."""
    os.fstat(0)  # this process's stdin is open
    pool = stored.StoredRandomness(stored.make(sk128.public, tmp_path / "a.rnd", 2), sk128.public)
    fd = pool._fd
    pool.close()
    with pytest.raises(OSError):
        os.fstat(fd)  # the file's descriptor is closed
    pool.close()
    os.fstat(0)  # still open


def test_a_used_up_file_opens_with_none_left_and_a_file_of_one_triple_is_made(tmp_path: Path, sk128) -> None:
    path = stored.make(sk128.public, tmp_path / "a.rnd", 1)
    with stored.StoredRandomness(path, sk128.public) as pool:
        assert pool.take(5).shape[0] == 1
    with stored.StoredRandomness(path, sk128.public) as pool:  # the cursor at the end is no damage
        assert pool.remaining == 0 and pool.take(1).shape[0] == 0


def test_a_folder_or_a_link_is_not_opened_as_a_randomness_file(tmp_path: Path, sk128) -> None:
    with pytest.raises(stored.RandomnessError, match="cannot open randomness file"):
        stored.StoredRandomness(tmp_path, sk128.public)
    target = stored.make(sk128.public, tmp_path / "a.rnd", 2)
    (tmp_path / "link.rnd").symlink_to(target)
    with pytest.raises(stored.RandomnessError, match="cannot open randomness file"):
        stored.StoredRandomness(tmp_path / "link.rnd", sk128.public)  # O_NOFOLLOW: a link could be swapped


def test_the_zeros_of_a_wipe_are_synced_to_disk(tmp_path: Path, sk128, monkeypatch: pytest.MonkeyPatch) -> None:
    """A block a kill left unzeroed is zeroed at the next open, and the zeros are made durable (fsync) before the
    file is used: a crash right after must not bring the triples back."""
    path = stored.make(sk128.public, tmp_path / "a.rnd", 4)
    with open(path, "r+b") as f:
        f.seek(stored._CURSOR)
        f.write(struct.pack("<Q", 2))
    synced: list[bytes] = []
    real_fsync = os.fsync

    def fsync(fd: int) -> None:  # the real fsync, and what the file held when it was called
        synced.append(path.read_bytes())
        real_fsync(fd)

    monkeypatch.setattr(stored.os, "fsync", fsync)
    with stored.StoredRandomness(path, sk128.public):
        pass
    assert synced and not _triples(path, sk128.public)[:2].any()
    header = stored.HEADER.size
    assert not any(synced[-1][header : header + 2 * stored.triple_bytes(sk128.public)])


def test_a_take_waits_for_another_threads_by_default(tmp_path: Path, sk128) -> None:
    import threading

    path = stored.make(sk128.public, tmp_path / "a.rnd", 4)
    with stored.StoredRandomness(path, sk128.public) as pool:
        pool._lock.acquire()
        threading.Timer(0.2, pool._lock.release).start()  # another thread's take ends in 0.2 s
        assert pool.take(2).shape[0] == 2  # waited for it, then took


def test_the_triples_made_are_zeroed_in_memory_once_written(tmp_path: Path, sk128, monkeypatch) -> None:  # noqa: ANN001
    """``make`` keeps no copy of a secret in memory: each batch the real generator returns is zeroed once it is
    in the file."""
    made: list[np.ndarray] = []
    real = stored.fresh_triples

    def kept(*args):  # noqa: ANN002, ANN202 - the real generator; its batches kept to look at afterwards
        made.append(real(*args))
        return made[-1]

    monkeypatch.setattr(stored, "_MAKE_BATCH", 3)
    monkeypatch.setattr(stored, "fresh_triples", kept)
    path = stored.make(sk128.public, tmp_path / "a.rnd", 7)
    assert [len(b) for b in made] == [3, 3, 1] and not any(b.any() for b in made)
    assert np.all(np.any(_triples(path, sk128.public)[:, 0] != 0, axis=1))  # what was written is no zeros


def test_parts_joined_are_zeroed_once_copied() -> None:
    parts = [np.arange(1, 7, dtype=np.uint64).reshape(1, 3, 2), np.arange(7, 13, dtype=np.uint64).reshape(1, 3, 2)]
    joined = stored._joined(parts)
    assert joined.tolist() == np.arange(1, 13).reshape(2, 3, 2).tolist() and not any(p.any() for p in parts)
