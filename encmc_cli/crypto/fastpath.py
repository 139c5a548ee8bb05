"""The plant side's fast paths: what it may precompute because it holds the key and made the ciphertexts.

- :class:`FixedBaseTable`: g^r and h^r by w-bit windows over a table of base^(d 2^(w i)): an exponentiation
  becomes ceil(bits / w) - 1 modular multiplications instead of ~bits squarings.
- :class:`Encryptor`: Enc with those tables, drawing (g^r, h^r, h^-r) from a pool that can be filled ahead (in a
  real-time loop, during the idle part of each period) and returning h^-r as a decryption hint.
- :func:`batch_invert`: n inverses for one inversion and 3(n-1) multiplications (Montgomery's trick).
- :class:`NativeDecPlus`: Dec+ from hints in C, where the optional extension was built (see below).

Decryption with hints (used by the plant side's Dec+): a product Enc(Φ_e) ⊗ Enc(ξ_j) has c1 = g^(r_e) g^(r_j).
The plant side stored h^(-r_e) when it encrypted Φ and gets h^(-r_j) back from its own encryption of ξ_j, so
c1^(-s) = h^(-r_e) h^(-r_j) costs two multiplications. It checks c1 against g^(r_e) times the column's c1 first
and decrypts in full wherever they differ (a re-randomizing or tampering controller side), so the result is
always exactly Dec.
"""

from __future__ import annotations

import math
import pickle
import select
from collections import deque
from functools import lru_cache
from multiprocessing.connection import Connection

import gmpy2
from gmpy2 import mpz

from encmc_cli import workers
from encmc_cli.crypto import native
from encmc_cli.crypto.groups import Group
from encmc_cli.crypto.keys import PublicKey

#: Window width by modulus size, from benchmarks/ (the table's multiplications against its size and build time).
def default_window(bits: int) -> int:
    return 10 if bits >= 2048 else 8


class FixedBaseTable:
    """base^e mod p for 0 <= e < 2^bits: table[i][d] = base^(d 2^(w i)), so base^e = Π_i table[i][e_i].

    Where the C extension is built (and p is odd) the table lives in C, in Montgomery form, and whole batches
    of powers are computed there (``_rowmath.powers``). Measured at 2048 bits: a triple (g^r, h^r, h^-r) in
    65 against 102 µs, both tables built in 0.055 against 0.087 s; 5.2 against 8.4 µs a triple at 128 bits.
    """

    def __init__(self, base: mpz, p: mpz, bits: int, window: int = 8) -> None:
        self.p = p
        self.window = window
        self.mask = (1 << window) - 1
        self.limbs = math.ceil(bits / window)
        self.bits = bits
        self.table: list[list[mpz]] = []
        self._native: bytes | None = None
        self._width = 8 * ((int(p).bit_length() + 63) // 64)  # p's whole 64-bit words, in bytes
        if native.rowmath is not None and p % 2 == 1 and p > 1 and window <= 16:
            self._native = native.rowmath.fixed_base_table(
                int(mpz(base) % p).to_bytes(self._width, "big"), int(p).to_bytes(self._width, "big"),
                self.limbs, window)
            return
        step = mpz(base)
        for _ in range(self.limbs):
            row = [mpz(1), step]
            for _ in range((1 << window) - 2):
                row.append(row[-1] * step % p)
            self.table.append(row)
            step = row[-1] * step % p  # base^(2^(w (i+1)))

    def pow(self, e: int) -> mpz:
        if e >> self.bits:
            raise ValueError("exponent longer than the table")
        if self._native is not None:
            return self.powers([e])[0]
        p, w, mask = self.p, self.window, self.mask
        result = mpz(1)
        for row in self.table:
            digit = e & mask
            if digit:
                result = result * row[digit] % p
            e >>= w
        return result

    def powers(self, exponents: list[int], inverses: bool = False) -> list[mpz]:
        """[base^e for e in exponents], each followed by base^-e when ``inverses`` (one inversion in all)."""
        if any(e >> self.bits or e < 0 for e in exponents):
            raise ValueError("exponent longer than the table")
        if self._native is None:
            out = [self.pow(e) for e in exponents]
            if not inverses:
                return out
            return [x for pair in zip(out, batch_invert(out, self.p)) for x in pair]
        ewidth = (self.bits + 7) // 8 or 1
        raw = native.rowmath.powers(self._native, int(self.p).to_bytes(self._width, "big"), self.limbs,
                                    self.window, b"".join(int(e).to_bytes(ewidth, "little") for e in exponents),
                                    ewidth, inverses)
        return unpack(raw, self._width)


def unpack(raw: bytes, width: int) -> list[mpz]:
    """The big-endian ``width``-byte fields of ``raw``, as mpz."""
    from_bytes = mpz.from_bytes
    return [from_bytes(raw[i : i + width], "big") for i in range(0, len(raw), width)]


def batch_invert(values: list[mpz], p: mpz) -> list[mpz]:
    """[v^-1 mod p for v in values] with a single modular inversion."""
    if not values:
        return []
    prefix = [values[0]]
    for v in values[1:]:
        prefix.append(prefix[-1] * v % p)
    inverse = gmpy2.invert(prefix[-1], p)
    out = [mpz(0)] * len(values)
    for n in range(len(values) - 1, 0, -1):
        out[n] = inverse * prefix[n - 1] % p
        inverse = inverse * values[n] % p
    out[0] = inverse
    return out


@lru_cache(maxsize=8)
def fixed_base_tables(pk: PublicKey, window: int | None = None) -> tuple[FixedBaseTable, FixedBaseTable]:
    """The tables for g and h of ``pk``, built once per key and window (both plant sides share them)."""
    p = pk.group.p
    window = window or default_window(pk.group.bits)
    return (FixedBaseTable(pk.group.g, p, pk.exponent_bits, window),
            FixedBaseTable(pk.h, p, pk.exponent_bits, window))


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

    BATCH = 64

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

    def top_up(self, target: int, step: int = 4) -> int:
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


class NativeDecPlus:
    """Dec+ from hints in C (``_rowmath.dec_sums``) for one Enc(Φ), summed per group of entries.

    It runs the Python path's check and products with Montgomery's reduction, on the operands read in place;
    for that the constants are kept in Montgomery form: g^(-r_e) R and h^(-r_e) R^2 mod p (R = 2^(64 n) for
    p of n words), so that REDC(c1 · g^(-r_e) R) = c1 g^(-r_e) and REDC(REDC(c2 · h^(-r_e) R^2) · y) =
    c2 h^(-r_e) y mod p exactly. Entries whose c1 fails the check come back as a list, for a full decryption.
    A whole receive() (Python's share included) measured 2.4x faster than the Python path at 128 bits and
    1.5x at 2048 bits (time PlantSide.receive with ``_native`` set and set to None).
    """

    def __init__(self, group: Group, g_inv: list[mpz], h_inv: list[mpz]) -> None:
        p = group.p
        r = (mpz(1) << (64 * ((p.bit_length() + 63) // 64))) % p
        r2 = r * r % p
        self.group = group
        self.g_mont = [g * r % p for g in g_inv]
        self.h_mont = [h * r2 % p for h in h_inv]

    @staticmethod
    def applies(group: Group) -> bool:
        """Whether the C path can run for this group: extension built, mpz layout checked, p odd."""
        return native.reads_mpz and group.p % 2 == 1 and group.p > 1 and group.p.bit_length() <= 64 * 256

    def __call__(self, c1: list[mpz], c2: list[mpz], cols: list[int], column_c1: list[mpz | None],
                 column_y: list[mpz | None], order: list[int], ends: list[int]) -> tuple[list[int], list[int]] | None:
        """(each group's sum of centred Dec, the entries that failed the c1 check), or None where the C path does
        not cover the operands (the caller then takes the Python path)."""
        return native.rowmath.dec_sums(c1, c2, self.g_mont, self.h_mont, cols, column_c1, column_y, order, ends,
                                       self.group.p, self.group.q)
