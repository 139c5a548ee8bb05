"""Encryption randomness for the plant side: (g^r, h^r, h^-r) triples from the fixed-base tables, pooled, and made
ahead by a worker process on the second core.

The triples are plant-side secrets (h^r masks a plaintext): they stay on this machine, in a pipe between the two
processes of the plant side.
"""

from __future__ import annotations

import select
import threading
import time
import warnings
from collections import deque
from multiprocessing import BufferTooShort
from multiprocessing.connection import Connection
from typing import TYPE_CHECKING

import numpy as np
from gmpy2 import mpz

from encmc_cli.config import default
from encmc_cli.crypto.encoding import MAX_SHIFT, encode
from encmc_cli.crypto.fast.tables import FixedBaseTable, fixed_base_tables
from encmc_cli.crypto.public import PublicKey
from encmc_cli.errors import EncmcError, EncmcWarning
from encmc_cli.infra import workers

if TYPE_CHECKING:
    from encmc_cli.crypto.fast.stored import StoredRandomness


class RandomnessError(EncmcError):
    """A randomness file that cannot be used as it is (:mod:`encmc_cli.crypto.fast.stored`)."""


def fresh_triples(pk: PublicKey, tables: tuple[FixedBaseTable, FixedBaseTable], n: int) -> np.ndarray:
    """n fresh randomness triples for independent random r, as one (n, 3, limbs) buffer: g^r, h^r R (Montgomery
    form: c2 = mont(m, h^r R) = m h^r is then one product) and h^-r (the decryption hint)."""
    g_table, h_table = tables
    field = g_table.field
    rs = pk.random_exponents(n)
    h_mont = h_table.powers_mont(rs)
    out = np.empty((n, 3, field.n), dtype=np.uint64)
    out[:, 0] = field.from_mont(g_table.powers_mont(rs))
    out[:, 1] = h_mont
    out[:, 2] = field.from_mont(field.batch_invert_mont(h_mont))
    # the working copy of h^r zeroed, the exponents dropped (Python's ints are immutable: they cannot be overwritten,
    # only released; docs/guide/security.md says what that leaves in memory)
    h_mont.fill(0)
    rs.clear()
    return out


def _produce(pk: PublicKey, window: int | None, conn: Connection, batch: int) -> None:
    """Worker process: keep the pipe full of randomness triples until the parent goes away."""
    tables = fixed_base_tables(pk, window)
    try:
        while workers.parent_alive():  # the buffer's bytes: nothing to pickle
            payload = fresh_triples(pk, tables, batch).tobytes()
            while workers.parent_alive():
                if select.select([], [conn], [], workers.poll())[1]:  # room in the pipe (else check the parent)
                    conn.send_bytes(payload)
                    break
    except (BrokenPipeError, ConnectionResetError):  # the parent closed its end: nobody wants more
        pass


def _widen(conn: Connection, size: int = 1 << 20) -> None:
    """Let the pipe hold ``size`` bytes (Linux; the default 64 KiB holds one batch at 2048 bits), if allowed."""
    try:
        import fcntl

        fcntl.fcntl(conn.fileno(), getattr(fcntl, "F_SETPIPE_SZ", 1031), size)
    except (ImportError, OSError):
        pass


class Encryptor:
    """ElGamal encryption for one public key with fixed-base tables and a pool of (g^r, h^r, h^-r) triples.

    With ``worker=True`` a child process (the second core) computes triples ahead while this process runs the
    loop; whenever it falls behind, triples are computed here, so the worker only ever adds throughput. The
    triples are plant-side secrets (h^r masks a plaintext): they stay on this machine, in a pipe between the
    two processes of the plant side. A bare pipe (widened where Linux allows) rather than a multiprocessing.Queue:
    the queue's feeder thread often had not written what the worker had made, so the loop found it empty. Taking
    a batch still costs system calls, hence batches of 64 triples (benchmarks/README.md, randomness, measures the
    batch sizes). A batch travels
    as the raw bytes of its (64, 3, limbs) buffer, h^r in Montgomery form: the worker is forked from this
    process and computes with the key's own Field, so both use the same kernel and the same R.
    """

    BATCH = default("crypto.randomness_batch")
    #: Small keys send more triples a message, about this many bytes: at 128 bits BATCH triples are 3 KiB, and a
    #: message costs its system calls more than its bytes (README, Performance); from 1024 bits on, BATCH triples
    #: are this much already.
    MESSAGE_BYTES = 24 << 10

    #: Triples taken from a randomness file at a time, and how many to keep taken ahead of the loop (at 500 Hz a
    #: quarter of a second; a run's last ones are lost with it, never used again)
    STORED_BLOCK = 512
    STORED_AHEAD = 2048

    def __init__(self, pk: PublicKey, window: int | None = None, worker: bool = False,
                 stored: StoredRandomness | None = None) -> None:
        self.pk = pk
        self._tables = fixed_base_tables(pk, window)
        self._field = pk.group.field
        # the C encoder takes |k| < 2^62 (plus the search's shift); it must stay below q / 2, as encode requires
        self._small_codes = pk.group.half > (1 << 62) + MAX_SHIFT
        self._batch = max(self.BATCH, self.MESSAGE_BYTES // (24 * self._field.n))  # triples per worker message
        self._pool: deque[np.ndarray] = deque()  # batches of triples, (k, 3, limbs) each
        self._pooled = 0
        self._window = window
        self._conn: Connection | None = None
        self._process = None
        if worker:
            self.start_worker()
        # randomness made ahead (a file): taken a block at a time by a thread, so that the loop never waits for the
        # file's reads, writes and fsync; the worker and this process make what it cannot give
        self._stored = stored
        self._stored_ready: deque[np.ndarray] = deque()
        self._stored_count = 0  # triples in _stored_ready
        self._stored_lock = threading.Lock()  # the thread appends while the loop takes
        self._stored_wanted = threading.Event()
        self._stored_thread: threading.Thread | None = None
        self._closing = False
        self._stored_done = stored is None  # the file used up (or none)
        self._unsaid: str | None = None  # the file's end, for the loop's thread to say
        if stored is not None:  # the first block now, so that the set-up's encryptions (Enc(Φ)) use the file too
            self._add_stored(stored.take(self.STORED_BLOCK))
            self._stored_wanted.set()
            self._stored_thread = threading.Thread(target=self._take_stored, name="encmc-randomness", daemon=True)
            self._stored_thread.start()

    def start_worker(self) -> None:
        """Start the worker process (the second core) that keeps a pipe full of triples for this encryptor."""
        if self._process is not None:
            return
        self._conn, writer = workers.context().Pipe(duplex=False)
        _widen(writer)
        self._process = workers.start(_produce, (self.pk, self._window, writer, self._batch))
        writer.close()  # the worker's copy is the one that writes

    def triple_seconds(self, sample: int = 8) -> float:
        """What one triple costs this process now (s), from making ``sample`` of them into the pool (not wasted);
        the best of two halves, so that one interruption does not count."""
        costs = []
        for _ in range(2):
            started = time.perf_counter()
            self._put(fresh_triples(self.pk, self._tables, max(1, sample // 2)))
            costs.append((time.perf_counter() - started) / max(1, sample // 2))
        return min(costs)

    def _take_stored(self) -> None:
        """The file's thread: keep STORED_AHEAD triples taken ahead, until the file is used up or the run ends."""
        stored = self._stored
        try:
            while not self._closing:
                self._stored_wanted.wait(0.05)
                if self._closing:
                    break
                if self._stored_count >= self.STORED_AHEAD:
                    self._stored_wanted.clear()
                    continue
                if not self._add_stored(stored.take(self.STORED_BLOCK)):
                    self._stored_ended("is used up")
                    break  # the worker and this process make the rest
        except (OSError, RandomnessError) as exc:  # a file that fails gives nothing more; the worker and this
            self._stored_ended(f"failed ({exc})")   # process make the rest

    def _stored_ended(self, why: str) -> None:
        """The file gives nothing more: said once (the rest of the run computes its randomness, which at high
        rates can make periods late), never silently; by the loop's thread (:meth:`_say`), not the file's, where a
        warning made an error by the caller's filters would end the thread instead."""
        with self._stored_lock:
            said, self._stored_done = self._stored_done, True
        if not said:
            self._unsaid = (f"randomness file {self._stored.path} {why}: the rest of this run makes its randomness "
                            "as it goes (slower); make a larger one with 'encmc randomness'")

    def _say(self) -> None:
        text, self._unsaid = self._unsaid, None
        if text:
            warnings.warn(EncmcWarning(text), stacklevel=3)

    def _add_stored(self, block: np.ndarray) -> bool:
        if not len(block):
            return False
        with self._stored_lock:
            self._stored_ready.append(block)
            self._stored_count += len(block)
        return True

    def close(self) -> None:
        """Stop the worker process and the file's thread, if any, and zero every triple still held in memory (they
        are as secret as the key, and a triple taken from a file is never given back to it)."""
        self._stop_worker()
        self._closing = True
        if self._stored_thread is not None:
            self._stored_wanted.set()
            self._stored_thread.join()
            self._stored_thread = None
        if self._unsaid:  # the file ended after the run's last take (the thread has ended: nothing comes later)
            self._say()
        if self._stored is not None:
            self._stored.close()
        for held in (self._pool, self._stored_ready):
            while held:
                batch = held.popleft()
                if batch.flags.writeable:
                    batch.fill(0)
        self._pooled = self._stored_count = 0

    def _stop_worker(self) -> None:
        if self._process is not None:
            workers.stop(self._process)
            self._conn.close()
            self._process = self._conn = None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # interpreter shutdown: the daemon process dies with us anyway
            pass

    def _drain(self, need: int) -> None:
        """Take the worker's batches until the pool holds ``need`` triples (or the pipe is empty); no more,
        because converting a full pipe (thousands of triples) at once would stall the step that happens to do it.
        A worker that died leaves this side computing every triple itself, nothing worse."""
        conn = self._conn
        if conn is None:
            return
        n = self._field.n
        try:
            while self._pooled < need and conn.poll():
                raw = bytearray(24 * n * self._batch)  # writable, so that close() can zero what is left of it
                size = conn.recv_bytes_into(raw)
                if size % (24 * n):  # not whole triples: the worker is not what it should be
                    raise OSError("malformed randomness batch")
                self._put(np.frombuffer(raw, dtype=np.uint64)[: size // 8].reshape(-1, 3, n))
        except (EOFError, OSError, BufferTooShort):
            self._stop_worker()

    def _put(self, batch: np.ndarray) -> None:
        if len(batch):
            self._pool.append(batch)
            self._pooled += len(batch)

    def _take(self, count: int) -> np.ndarray:
        """``count`` triples from the pool (computed here for whatever it lacks); each is used once."""
        if self._unsaid:
            self._say()
        parts: list[np.ndarray] = []
        missing = count
        if self._stored_ready:  # randomness made ahead first, taken from its file by the thread
            with self._stored_lock:
                taken = _pop(self._stored_ready, missing, parts)
                self._stored_count -= taken
            missing -= taken
            self._stored_wanted.set()
        if missing and self._stored is not None and not self._stored_done:
            # the thread is behind (a loop faster than the file's takes, off the wall clock): a block now, which
            # costs less than computing the triples here
            try:  # never waiting for the thread's own take (its fsync): computed here then, as without a file
                block = self._stored.take(max(missing, self.STORED_BLOCK), wait=False)
            except (OSError, RandomnessError) as exc:  # a file that fails gives nothing more; the rest is made here
                block = np.zeros((0, 3, self._field.n), dtype=np.uint64)
                self._stored_ended(f"failed ({exc})")
            if len(block) > missing:
                self._add_stored(block[missing:])
            if len(block):
                parts.append(block[:missing])
                missing -= min(missing, len(block))
        taken = _pop(self._pool, missing, parts)
        self._pooled -= taken
        missing -= taken
        if missing:  # whole batches of eight: the IFMA kernel computes eight powers in the time of one
            made = fresh_triples(self.pk, self._tables, -(-missing // 8) * 8)
            parts.append(made[:missing])
            self._put(made[missing:])
        if len(parts) == 1:
            return parts[0]
        out = np.concatenate(parts)
        for part in parts:  # the copy is the one used (and zeroed as it is used): no second copy left behind
            if part.flags.writeable:
                part.fill(0)
        return out

    def refill(self, target: int) -> int:
        """Fill the pool up to ``target`` triples (call it when there is time to spare); returns the pool size."""
        self._drain(target)
        missing = target - self._pooled
        if missing > 0:
            self._put(fresh_triples(self.pk, self._tables, missing))
        return self._pooled

    def prepare(self, count: int) -> None:
        """Make sure the next ``count`` encryptions find their triples ready (the file's, the worker's, or made here
        now): a loop off the wall clock calls it before each period, as a loop on it tops up in its idle time, so
        that a period's encryptions take randomness made ahead of it and never make it."""
        missing = count - self._stored_count - self._pooled
        if missing > 0 and self._stored is not None and not self._stored_done:
            try:
                if not self._add_stored(self._stored.take(max(missing, self.STORED_BLOCK))):
                    self._stored_ended("is used up")
            except (OSError, RandomnessError) as exc:
                self._stored_ended(f"failed ({exc})")
            missing = count - self._stored_count - self._pooled
        if missing > 0:  # the worker's, then made here
            self.refill(self._pooled + missing)

    def top_up(self, target: int, step: int = default("loops.idle_triples")) -> int:
        """Idle-time work on the wall clock: at most ``step`` more triples, never beyond ``target``, so that one
        call stays short next to a period; returns the pool size."""
        return self.refill(min(self._pooled + step, target))

    def encrypt_values(self, values: np.ndarray, gains: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Enc(γ x) of a flat float array (eq. (1), then ElGamal): the ciphertexts as one (len, 2, limbs) buffer
        and the hints h^-r as (len, limbs).

        In C where it runs (``_montgomery.encode_encrypt``: the encoding, the nearest-element search with Jacobi
        symbols of small integers, and c2's product, with no Python object per value); it is the plant side's
        hot path, where the reference encoder's mpz arithmetic cost more than the products. Values the C path
        does not take (NaN, infinite, |γ x| >= 2^62) go to :func:`~encmc_cli.crypto.encoding.encode`, which
        refuses or encodes them; both give exactly the same elements (tests/crypto/test_fastpath.py)."""
        x = np.ascontiguousarray(values, dtype=float).reshape(-1)
        gain = gains if (type(gains) is np.ndarray and gains.dtype == float and gains.shape == x.shape
                         and gains.flags.c_contiguous) else \
            np.ascontiguousarray(np.broadcast_to(np.asarray(gains, dtype=float), np.shape(values))).reshape(-1)
        field, n = self._field, len(x)
        if self._pooled < n:
            self._drain(n + self._batch)
        triples = self._take(n)
        out = np.empty((n, 2, field.n), dtype=np.uint64)
        native = field.native
        if not (native is not None and self._small_codes and native.encode_encrypt(
                out, x, gain, triples if triples.flags.c_contiguous else np.ascontiguousarray(triples), field.p,
                field.mod, MAX_SHIFT)):
            out[:, 0] = triples[:, 0]
            out[:, 1] = field.mul(field.from_ints(encode(x, gain, self.pk.group)), triples[:, 1])
        return out, _used(triples)[:, 2]

    def encrypt_within(self, values: np.ndarray, gains: np.ndarray,
                       bounds: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """:meth:`encrypt_values` of a plant side's step, with its bounds checked in the same C call: the
        ciphertexts and the triples they used ((len, 3, limbs): their hints are the last component), or None where
        the C path declines (a value beyond its bound, NaN included, or one the reference encoder must take), the
        triples it took then discarded. ``values``, ``gains`` and ``bounds`` are C-contiguous float64 arrays of one
        length. Why: this is half of the plant side's Python per step at small keys."""
        field = self._field
        native = field.native
        if native is None or not self._small_codes:
            return None
        n = len(values)
        if self._pooled < n:
            self._drain(n + self._batch)
        triples = self._take(n)
        if not triples.flags.c_contiguous:
            triples = np.ascontiguousarray(triples)
        out = np.empty((n, 2, field.n), dtype=np.uint64)
        made = native.encode_encrypt(out, values, gains, triples, field.p, field.mod, MAX_SHIFT, bounds)
        _used(triples)
        return (out, triples) if made else None

    def encrypt_elements(self, elements: list[mpz]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(c1, c2, hints) as (len, limbs) buffers: c1 = g^r, c2 = m h^r and the hint h^-r = c1^-s for each
        element; each triple is used once and discarded."""
        n = len(elements)
        if self._pooled < n:
            self._drain(n + self._batch)
        triples = self._take(n)
        field = self._field
        c2 = field.mul(field.from_ints(elements), triples[:, 1])
        _used(triples)
        return triples[:, 0], c2, triples[:, 2]


def _used(triples: np.ndarray) -> np.ndarray:
    """A triple's h^r R zeroed once its encryption is made: the mask of a plaintext has no use after it, and c1 and
    the hint h^-r, which the loop still needs, stay."""
    if triples.flags.writeable:
        triples[:, 1] = 0
    return triples


def _pop(held: deque[np.ndarray], count: int, parts: list[np.ndarray]) -> int:
    """Up to ``count`` triples from the front of ``held`` into ``parts`` (a batch split where it is larger than
    what is asked); returns how many."""
    taken = 0
    while taken < count and held:
        batch = held.popleft()
        if len(batch) > count - taken:
            held.appendleft(batch[count - taken :])
            batch = batch[: count - taken]
        parts.append(batch)
        taken += len(batch)
    return taken
