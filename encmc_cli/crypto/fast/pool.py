"""Encryption randomness for the plant side: (g^r, h^r, h^-r) triples from the fixed-base tables, pooled, and made
ahead by a worker process on the second core.

The triples are plant-side secrets (h^r masks a plaintext): they stay on this machine, in a pipe between the two
processes of the plant side.
"""

from __future__ import annotations

import pickle
import select
from collections import deque
from multiprocessing.connection import Connection

from gmpy2 import mpz

from encmc_cli import workers
from encmc_cli.config import default
from encmc_cli.crypto.fast.tables import FixedBaseTable, fixed_base_tables
from encmc_cli.crypto.public import PublicKey


def _triples(pk: PublicKey, tables: tuple[FixedBaseTable, FixedBaseTable], n: int) -> list[tuple[mpz, mpz, mpz]]:
    """n fresh (g^r, h^r, h^-r) for independent random r."""
    g_table, h_table = tables
    rs = [pk.random_exponent() for _ in range(n)]
    h = h_table.powers(rs, inverses=True)
    return list(zip(g_table.powers(rs), h[0::2], h[1::2]))


def _produce(pk: PublicKey, window: int | None, conn: Connection, batch: int) -> None:
    """Worker process: keep the pipe full of randomness triples until the parent goes away."""
    tables = fixed_base_tables(pk, window)
    try:
        while workers.parent_alive():  # flat ints pickle and unpickle faster than tuples of mpz
            payload = pickle.dumps([int(x) for t in _triples(pk, tables, batch) for x in t], pickle.HIGHEST_PROTOCOL)
            while workers.parent_alive():
                if select.select([], [conn], [], workers.POLL)[1]:  # room in the pipe (else check the parent)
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
    the queue's feeder thread often had not written what the worker had made, so the loop found it empty (32 of
    64 buffered batches reached it in one test). Taking a batch still costs about 40 µs at 128 bits, half of it
    system calls, hence batches of 64 triples (measured: 32 made the 128-bit step ~10 % slower).
    """

    BATCH = default("crypto.randomness_batch")

    def __init__(self, pk: PublicKey, window: int | None = None, worker: bool = False) -> None:
        self.pk = pk
        self._tables = fixed_base_tables(pk, window)
        self._pool: deque[tuple[mpz, mpz, mpz]] = deque()
        self._conn: Connection | None = None
        self._process = None
        if worker:
            self._conn, writer = workers.context().Pipe(duplex=False)
            _widen(writer)
            self._process = workers.start(_produce, (pk, window, writer, self.BATCH))
            writer.close()  # the worker's copy is the one that writes

    def close(self) -> None:
        """Stop the worker process, if any."""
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
        try:
            while len(self._pool) < need and conn.poll():
                flat = list(map(mpz, pickle.loads(conn.recv_bytes())))
                self._pool.extend(zip(flat[0::3], flat[1::3], flat[2::3]))
        except (EOFError, OSError):
            self.close()

    def refill(self, target: int) -> int:
        """Fill the pool up to ``target`` triples (call it when there is time to spare); returns the pool size."""
        self._drain(target)
        missing = target - len(self._pool)
        if missing > 0:
            self._pool.extend(_triples(self.pk, self._tables, missing))
        return len(self._pool)

    def top_up(self, target: int, step: int = default("loops.idle_triples")) -> int:
        """Idle-time work on the wall clock: at most ``step`` more triples, never beyond ``target``, so that one
        call stays short next to a period; returns the pool size."""
        return self.refill(min(len(self._pool) + step, target))

    def encrypt_elements(self, elements: list[mpz]) -> tuple[list[mpz], list[mpz], list[mpz]]:
        """(c1, c2, hints) with c1 = g^r, c2 = m h^r and hint h^-r = c1^-s for each element; each triple is
        used once and discarded."""
        n = len(elements)
        if len(self._pool) < n:
            self._drain(n + self.BATCH)
        take = min(n, len(self._pool))
        triples = [self._pool.popleft() for _ in range(take)] + _triples(self.pk, self._tables, n - take)
        p = self.pk.group.p
        c1 = [t[0] for t in triples]
        c2 = [m * t[1] % p for m, t in zip(elements, triples)]
        return c1, c2, [t[2] for t in triples]
