"""Products of many stored ciphertext components by a few fixed factors, mod p: the arithmetic of ``scale``.

Scaling an archive multiplies every c1 of a signal by the c1 of Enc(α) and every c2 by its c2 (section 3.1).
The components arrive as packed big-endian bytes (the archive's rows), so each product is computed straight
from and back to bytes.

The products run in C (``_montgomery.c``: the factor as a constant once, in Montgomery form and at large keys
as its table, then one product per residue, straight from and back to big-endian bytes) where the C part was
built, else in Python with gmpy2; next to them are the archive's reading, checksumming, hashing and writing, of
about the same cost. :class:`RowMultiplier` therefore hands a share of every block to a worker process on the
second core, pipelined so that the worker computes block k while this process writes block k-1 and computes its
own share of block k. The share is re-balanced after every block
from the measured speeds of both processes and of this process's other work, because on a shared machine the
two cores rarely run at the same speed for long. The blocks travel through a shared anonymous mapping (a pipe
copies too slowly: its copies cost as much as the work a block carries). The worker holds only public values (p
and the factors, which are ciphertexts) and returns exactly the bytes of the serial computation.
"""

from __future__ import annotations

import mmap
import multiprocessing
import struct
import time
from collections.abc import Sequence
from functools import lru_cache

import numpy as np
from gmpy2 import mpz

from encmc_cli.config import default
from encmc_cli.errors import EncmcError
from encmc_cli.infra import workers

from encmc_cli.crypto.fast import limbs
from encmc_cli.crypto.fast.limbs import Field

#: The worker's first share of a block (it does only arithmetic; this process also reads, hashes and writes), and
#: the weight of the newest block in the smoothed speeds.
INITIAL_SHARE, SMOOTHING = default("scale.initial_share"), default("scale.smoothing")


def multiply_bytes_python(raw: bytes, factor: mpz, p: mpz, width: int) -> bytes:
    """Each ``width``-byte big-endian residue c of ``raw`` replaced by c * factor mod p, in the same layout."""
    from_bytes = mpz.from_bytes
    return b"".join((from_bytes(raw[i : i + width], "big") * factor % p).to_bytes(width, "big")
                    for i in range(0, len(raw), width))


def multiply_bytes(raw: bytes, factor: mpz, p: mpz, width: int) -> bytes:
    """:func:`multiply_bytes_python`, in C where the C part was built: the same bytes."""
    if limbs.native is None:
        return multiply_bytes_python(raw, factor, p, width)
    field = _field(int(p))
    constant = _constant(field, int(factor) % int(p))
    return limbs.native.scale_rows(raw, constant, field.p, field.modulus_for(constant), width)


@lru_cache(maxsize=8)
def _field(p: int) -> Field:
    return Field(p)


@lru_cache(maxsize=64)
def _constant(field: Field, factor: int) -> np.ndarray:
    """factor R mod p as a constant (Field.constants): made once per factor, not once per block."""
    return field.constants(field.to_mont(field.from_ints([factor])))


def arithmetic() -> str:
    """Which implementation :func:`multiply_bytes` uses, for ``encmc selfcheck`` and the benchmarks."""
    return limbs.arithmetic()


def _serve(conn: object, shared: mmap.mmap, capacity: int, factors: list[int], p: int, width: int) -> None:
    """Worker process: per request ((factor index, length) per job; inputs at the start of ``shared``), write
    the products at ``capacity`` onwards, then answer with the seconds it computed."""
    mp_factors, mp_p = [mpz(f) for f in factors], mpz(p)
    while True:
        try:
            while not conn.poll(workers.poll()):
                if not workers.parent_alive():
                    return
            message = conn.recv_bytes()
        except (EOFError, OSError):
            return
        if not message:
            return
        started = time.perf_counter()
        offset = 0
        for index, length in struct.iter_unpack(">II", message):
            shared[capacity + offset : capacity + offset + length] = multiply_bytes(
                shared[offset : offset + length], mp_factors[index], mp_p, width)
            offset += length
        try:
            conn.send_bytes(struct.pack(">d", time.perf_counter() - started))
        except OSError:  # the parent went away
            return


class RowMultiplier:
    """Jobs of (factor index, packed residues) multiplied by their factor mod p, optionally on two cores.

    Use :meth:`submit` then :meth:`collect` in pairs: between them the worker computes its share of the
    submitted jobs while this process does other work (and its own share, inside :meth:`collect`). Blocks whose
    worker share would exceed ``capacity`` bytes are computed here alone.
    """

    def __init__(self, factors: Sequence[mpz], p: mpz, width: int, capacity: int = default("scale.worker_capacity"),
                 worker: bool | None = None) -> None:
        self.factors = [mpz(f) for f in factors]
        self.p = mpz(p)
        self.width = width
        self.capacity = capacity
        if worker is None:
            worker = workers.available_cores() >= 2
        # the mapping is inherited through fork; without fork there is no worker
        worker = worker and "fork" in multiprocessing.get_all_start_methods()
        self._conn = self._process = self._shared = None
        self._pending: list[tuple[int, bytes, int]] | None = None
        self._busy = False  # the worker holds a request whose answer was not read yet
        self.share = INITIAL_SHARE
        self._speeds: list[float] | None = None  # smoothed: s/row here, s/row in the worker, s/block other work
        self._submitted_at = 0.0
        if worker:
            self._shared = mmap.mmap(-1, 2 * capacity)
            self._conn, child = workers.context().Pipe()
            self._process = workers.start(
                _serve, (child, self._shared, capacity, [int(f) for f in self.factors], int(p), width))
            child.close()

    @property
    def parallel(self) -> bool:
        return self._process is not None

    def close(self) -> None:
        """Stop the worker (if any); safe to call twice. A worker still busy (the caller gave up) is killed."""
        if self._process is not None:
            if not self._busy:
                try:
                    self._conn.send_bytes(b"")
                    self._process.join(timeout=5)
                except OSError:
                    pass
            workers.stop(self._process)
            self._conn.close()
            self._shared.close()
        self._conn = self._process = self._shared = None
        self._pending, self._busy = None, False

    def __enter__(self) -> RowMultiplier:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def submit(self, jobs: Sequence[tuple[int, bytes]]) -> None:
        """Start on ``jobs``: the worker's share (the leading rows of each job) goes to the worker now."""
        if self._pending is not None:
            raise RuntimeError("collect() the previous jobs first")
        cuts = [0] * len(jobs)
        if self._process is not None:
            cuts = [self.width * round(len(raw) // self.width * self.share) for _, raw in jobs]
            if sum(cuts) > self.capacity:
                cuts = [0] * len(jobs)
        self._pending = [(index, raw, cut) for (index, raw), cut in zip(jobs, cuts)]
        if sum(cuts):
            offset = 0
            for (_, raw), cut in zip(jobs, cuts):
                self._shared[offset : offset + cut] = raw[:cut]
                offset += cut
            try:
                self._conn.send_bytes(b"".join(struct.pack(">II", index, cut)
                                               for (index, _), cut in zip(jobs, cuts)))
            except OSError:
                self._died()
            self._busy = True
            self._submitted_at = time.perf_counter()

    def collect(self) -> list[bytes]:
        """The products of the submitted jobs, in order: this process's share computed here, then the worker's."""
        if self._pending is None:
            raise RuntimeError("nothing was submitted")
        split, self._pending = self._pending, None
        started = time.perf_counter()
        mine = [multiply_bytes(raw[cut:], self.factors[index], self.p, self.width) for index, raw, cut in split]
        if not self._busy:
            return mine
        computed = time.perf_counter()
        try:
            (worker_seconds,) = struct.unpack(">d", self._conn.recv_bytes())
        except (EOFError, OSError, struct.error):
            self._died()
        self._busy = False
        total = sum(len(raw) for _, raw, _ in split) // self.width
        sent = sum(cut for _, _, cut in split) // self.width
        self._rebalance(total, sent, computed - started, worker_seconds, started)
        out, offset = [], self.capacity
        for (_, _, cut), rest in zip(split, mine):
            out.append(self._shared[offset : offset + cut] + rest)
            offset += cut
        return out

    def multiply(self, jobs: Sequence[tuple[int, bytes]]) -> list[bytes]:
        """submit then collect, for callers with nothing to overlap."""
        self.submit(jobs)
        return self.collect()

    def _rebalance(self, total: int, sent: int, mine_seconds: float, worker_seconds: float, started: float) -> None:
        """Choose the next share so that both finish together: sent x (worker s/row) = what this process did
        between submit and collect + the rest x (s/row here)."""
        if sent == total:
            return
        sample = [mine_seconds / (total - sent), worker_seconds / sent, started - self._submitted_at]
        if self._speeds is None:
            self._speeds = sample
        else:
            self._speeds = [(1 - SMOOTHING) * a + SMOOTHING * b for a, b in zip(self._speeds, sample)]
        here, there, other = self._speeds
        self.share = min(0.95, max(0.05, (other + here * total) / ((here + there) * total)))

    def _died(self) -> None:
        self._busy = True  # nothing more to say to it
        self.close()
        raise EncmcError("the scaling worker process stopped unexpectedly (nothing was written)",
                         "run the command again; if it recurs, check the machine's memory")
