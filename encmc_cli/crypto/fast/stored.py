"""Encryption randomness made ahead of a session and kept in a file: (g^r, h^r R, h^-r) triples, each used at most
once, even across a crash or a kill.

Why: at 2048 bits a triple costs a large part of a millisecond of a core and a step takes 18 (9 per arm), so at
high rates the worker on the second core cannot make them as fast as the loop uses them; they depend on nothing
but the public key, so they can be made before the session (``encmc randomness``) and only read during it.

The triples are as secret as the key: whoever holds h^r strips the mask of the ciphertext that used it (c2 / h^r
= m). Hence:

- the file is the user's own and readable by nobody else (mode 0600, checked when it is opened, like a secret key's
  file), and its contents never enter an archive, a log or a message;
- consumption is recorded before use: a block of triples is read, the header's cursor moved past it and synced,
  then its bytes on disk are overwritten with zeros and synced, and only then is any of it handed out; so a run
  killed at any moment has used only triples that no later run can read again (a block reserved but not used is
  lost, never reused), and a block a kill left unzeroed behind the cursor is zeroed when the file is next opened. A
  triple of zeros is never a triple (g^r is not 0): zeros are skipped. (Overwriting does not
  erase the blocks of a copy-on-write file system or an SSD's remapped pages: keep the file where the key is.);
- the file is locked (``flock``) while a block is taken, so that two plant sides, in one process or two, never
  take the same one;
- the copies in memory are zeroed when their run ends (:meth:`encmc_cli.crypto.fast.pool.Encryptor.close`);
- a ``make`` killed midway leaves its temporary file (0600, beside the final name, swept by the next write to that
  name): its triples were never published, so no ciphertext was made with them and they unmask nothing.

Format (little-endian): a 64-byte header (magic ``EMCRND01``, the key's fingerprint as 32 bytes, the limbs per
residue n as u32, the number of triples as u64, the cursor as u64: the first triple not yet taken, 4 bytes of
zero), then the triples, 3 n u64 limbs each. Why by hand: fixed-width records and a cursor; a container format
(HDF5, say) would add a library's own metadata writes to every take and nothing a reader needs.
"""

from __future__ import annotations

import fcntl
import os
import struct
import threading
from pathlib import Path

import numpy as np

from encmc_cli.crypto.fast.pool import RandomnessError, fresh_triples
from encmc_cli.crypto.fast.tables import fixed_base_tables
from encmc_cli.crypto.public import PublicKey
from encmc_cli.infra.atomic import atomic_output, check_writable
from encmc_cli.infra.safefiles import refuse_unsafe

MAGIC = b"EMCRND01"
HEADER = struct.Struct("<8s32sIQQ4x")
#: The cursor's place in the header (the only field that changes after the file is made).
_CURSOR = HEADER.size - 12
#: Triples made per batch while the file is written (a few MB at 2048 bits).
_MAKE_BATCH = 4096
#: The most one file holds: 2^32 triples are 3 TiB at 2048 bits, days of a session at 500 Hz.
MAX_TRIPLES = 1 << 32


def encryptions_per_second(rate: float, joints: int = 1, arms: int = 2) -> int:
    """Encryptions a loop makes per second at ``rate`` Hz: 9 own signals per joint and arm each step (eq. (8))."""
    return int(np.ceil(rate * 9 * joints * arms))


def triple_bytes(pk: PublicKey) -> int:
    """Bytes of one triple in the file (and in memory): three residues of the key's limbs."""
    return 3 * 8 * pk.group.field.n


def make(pk: PublicKey, path: str | os.PathLike[str], count: int, force: bool = False) -> Path:
    """Write ``count`` fresh triples for ``pk`` to ``path`` (mode 0600, published whole or not at all)."""
    if not 0 < count <= MAX_TRIPLES:
        raise RandomnessError(f"a randomness file holds 1 to {MAX_TRIPLES} triples, not {count}",
                              "ask for fewer seconds (or make several files)")
    tables = fixed_base_tables(pk)
    final = Path(path)
    check_writable(final, force, protect_keys=True)  # never over a key file, even with --force
    with atomic_output(final, force=force, mode=0o600) as tmp:
        with open(tmp, "wb") as f:
            f.write(HEADER.pack(MAGIC, bytes.fromhex(pk.fingerprint), pk.group.field.n, count, 0))
            done = 0
            while done < count:
                k = min(_MAKE_BATCH, count - done)
                batch = fresh_triples(pk, tables, k)
                f.write(memoryview(batch).cast("B"))  # no immutable copy of the secrets
                batch.fill(0)
                done += k
            f.flush()
            os.fsync(f.fileno())
    return final


class StoredRandomness:
    """A randomness file opened for taking triples (see the module docstring); ``remaining`` is how many are
    left."""

    def __init__(self, path: str | os.PathLike[str], pk: PublicKey) -> None:
        self.path = Path(path)
        self._n = pk.group.field.n
        self._record = triple_bytes(pk)
        self._lock = threading.Lock()
        try:
            fd = os.open(self.path, os.O_RDWR | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0))
        except FileNotFoundError:
            raise RandomnessError(f"randomness file {self.path} does not exist",
                                  "make one with 'encmc randomness'") from None
        except OSError as exc:
            raise RandomnessError(f"cannot open randomness file {self.path}: {exc.strerror}",
                                  "check the path and its permissions") from None
        self._fd = fd
        try:
            st = os.fstat(fd)  # the open file's, so that no other file can stand in for it after the checks
            refuse_unsafe(self.path, st, "randomness file", True, RandomnessError)  # as secret as a key
            head = os.pread(fd, HEADER.size, 0)
            if len(head) < HEADER.size or head[:8] != MAGIC:
                raise RandomnessError(f"{self.path} is not an encmc randomness file", "make one with 'encmc randomness'")
            _, fingerprint, n, count, _ = HEADER.unpack(head)
            if fingerprint.hex() != pk.fingerprint:
                raise RandomnessError(f"randomness file {self.path} was made for another key "
                                      f"({fingerprint.hex()[:16]}, not {pk.fingerprint[:16]})",
                                      "make one for this key with 'encmc randomness'")
            if n != self._n or st.st_size != HEADER.size + count * self._record:
                raise RandomnessError(f"randomness file {self.path} is damaged (its size does not match its header)",
                                      "make a new one with 'encmc randomness'")
            self.count = int(count)
            if self._cursor() > self.count:
                raise RandomnessError(f"randomness file {self.path} is damaged (its cursor is beyond its end)",
                                      "make a new one with 'encmc randomness'")
            self._finish_wipe()
        except BaseException:
            os.close(fd)
            raise

    def _finish_wipe(self) -> None:
        """Zero what a run killed between a take's two writes left behind the cursor (the cursor was durable, the
        block's zeros not yet): the triples just behind it, back to the first block that is zero already (the
        zeros are written in order, so that is at most the one block)."""
        fcntl.flock(self._fd, fcntl.LOCK_EX)
        try:
            end, wiped = self._cursor(), False
            while end > 0:
                start = max(0, end - 512)
                at, size = HEADER.size + start * self._record, (end - start) * self._record
                if not any(os.pread(self._fd, size, at)):
                    break
                _write(self._fd, bytes(size), at, self.path)
                wiped, end = True, start
            if wiped:
                os.fsync(self._fd)
        finally:
            fcntl.flock(self._fd, fcntl.LOCK_UN)

    @property
    def remaining(self) -> int:
        """Triples not yet taken (the cursor as it is on disk now)."""
        return self.count - self._cursor()

    def _cursor(self) -> int:
        return int(struct.unpack("<Q", os.pread(self._fd, 8, _CURSOR))[0])

    def take(self, count: int, wait: bool = True) -> np.ndarray:
        """Up to ``count`` unused triples ((k, 3, n) uint64, a writable copy; k < count only where the file is used
        up), recorded as used and zeroed on disk before they are returned. ``wait=False``: none (k = 0) where
        another thread of this process is taking some now, rather than wait for its writes."""
        # flock excludes other open files; threads share this one's lock, so they take turns here
        if not self._lock.acquire(blocking=wait):
            return np.zeros((0, 3, self._n), dtype=np.uint64)
        try:
            return self._take(count)
        finally:
            self._lock.release()

    def _take(self, count: int) -> np.ndarray:
        fd, parts, got = self._fd, [], 0
        fcntl.flock(fd, fcntl.LOCK_EX)
        try:
            cursor = self._cursor()
            while got < count and cursor < self.count:  # zeros a crash left are no triples: read on past them
                k = min(count - got, self.count - cursor)
                at = HEADER.size + cursor * self._record
                raw = bytearray(k * self._record)
                if os.preadv(fd, [raw], at) != len(raw):
                    raise RandomnessError(f"randomness file {self.path} is damaged (it ends early)",
                                          "make a new one with 'encmc randomness'")
                # the cursor past the block, durable, before anything else: then no later run reads the block,
                # whatever happens next (a kill in the middle of the zeros' write leaves no part-zeroed triple to use)
                cursor += k
                _write(fd, struct.pack("<Q", cursor), _CURSOR, self.path)
                os.fsync(fd)
                _write(fd, bytes(len(raw)), at, self.path)  # and the block's bytes overwritten on disk
                os.fsync(fd)
                triples = np.frombuffer(raw, dtype=np.uint64).reshape(k, 3, self._n)
                real = np.any(triples[:, 0] != 0, axis=1)  # g^r is never 0
                if not real.all():
                    kept = triples[real]
                    triples.fill(0)
                    triples = kept
                parts.append(triples)
                got += len(triples)
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
        if not parts:
            return np.zeros((0, 3, self._n), dtype=np.uint64)
        return parts[0] if len(parts) == 1 else _joined(parts)

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def __enter__(self) -> StoredRandomness:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _joined(parts: list[np.ndarray]) -> np.ndarray:
    """The parts as one array, each part zeroed once copied (no second copy of a triple left behind)."""
    out = np.concatenate(parts)
    for part in parts:
        part.fill(0)
    return out


def _write(fd: int, data: bytes, at: int, path: Path) -> None:
    if os.pwrite(fd, data, at) != len(data):
        raise RandomnessError(f"randomness file {path} could not be written in full", "check the disk")
