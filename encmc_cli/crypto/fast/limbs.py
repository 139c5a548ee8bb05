"""Residues mod p as fixed-width buffers: the one representation of encmc's ciphertext arrays.

A residue is ``n`` 64-bit limbs, least significant first, in the host's byte order (n = p's 64-bit words), and
an array of them is a C-contiguous NumPy ``uint64`` array whose last axis is the limbs: a CipherArray's
ciphertexts are one (size, 2, n) array. The archive's rows (big-endian bytes, see archives/README.md) and the
network's payload are one byte-order conversion of the same buffer (:meth:`Field.from_rows`, :meth:`Field.rows`).

Products are Montgomery's: ``mont(a, b) = a b R^-1 mod p`` with R = 2^(64 n). A constant that many residues are
multiplied by is stored once in Montgomery form (x R mod p), so that ``mont(a, x R) = a x mod p`` costs one
product and no division; every stored ciphertext stays in normal form, so that what the archive and the network
carry does not depend on the arithmetic. The products run in C (``_montgomery.c``) where setup.py could build it,
else here, in Python with gmpy2, with the same results (tests/crypto/test_limbs.py compares both for every width).

A constant multiplied in every step (Enc(Φ), the plant side's g^-r and h^-r of Φ's entries, scale's Enc(α)) is
expanded once into a table (:meth:`Field.constants`) from which the C part computes the same product with about
half of Montgomery's rows (the derivation is in ``_montgomery.c``); the table form exists only in memory.

Side channels: the C products are branch-free, but the fixed-base tables are indexed by digits of the secret
randomness (as in GMP's own powm), so a process sharing the plant side's cache could time them. The plant side
is the robot's own computer in this system's model; a deployment that shares it should use a scan of the whole
table row instead.
"""

from __future__ import annotations

import os

import gmpy2
import numpy as np
from gmpy2 import mpz

try:  # built by setup.py wherever a C compiler exists; optional
    from encmc_cli.crypto.fast import _montgomery as native
except ImportError:  # pragma: no cover - depends on the machine that installed encmc
    native = None

Limbs = np.ndarray  # (..., n) uint64


#: ENCMC_PRODUCTS=scalar keeps the C part on its scalar products where the CPU has AVX-512 IFMA, and
#: ENCMC_PRODUCTS=portable also keeps those on the plain C code where the CPU has mulx and adcx / adox (to compare
#: the kernels, or to rule one out). "portable" is read when this module is imported (workers inherit it), the
#: kernel on every Field made.
KERNEL_VARIABLE = "ENCMC_PRODUCTS"


def _chosen() -> str:
    return os.environ.get(KERNEL_VARIABLE, "").strip().lower()


def scalar_code(portable: bool | None = None) -> str:
    """Which code runs the scalar products: "adx" (mulx with two carry chains, for 4 to 64 limbs where the CPU
    has BMI2 and ADX) or "portable" (C); ``portable`` chooses, for this process (its workers read
    ENCMC_PRODUCTS)."""
    if native is None:
        return "portable"
    return native.scalar_products(portable)


if native is not None and _chosen() == "portable":
    scalar_code(True)


#: Moduli of at most this many 64-bit limbs take the scalar products even where IFMA runs: converting eight
#: operands to radix 2^52 and back costs more than it saves there; from 384 bits IFMA wins (benchmarks/README.md,
#: mont_vs_gmp, measures both).
IFMA_ABOVE_LIMBS = 4

#: Moduli of at least this many limbs multiply by constants from their tables (:meth:`Field.constants`): at 1024
#: bits and more a table's product takes about n + 5 rows against Montgomery's 2 n; below, the rows saved do not
#: pay for the tables. Not where IFMA runs: its eight products at once were not measured against the tables.
TABLES_FROM_LIMBS = 16
#: The most bytes one call of :meth:`Field.constants` turns into tables (more constants stay plain residues): a
#: table is n / 4 times its constant's size, and a controller service holds one Enc(Φ) per session, of up to
#: 4096 entries at up to 16384 bits (1 GiB as tables). A dense bilateral arm takes 352 KiB at 2048 bits.
MAX_TABLE_BYTES = 4 << 20


def default_kernel(limbs: int | None = None) -> int:
    """The fastest product kernel this machine runs for moduli of ``limbs`` 64-bit words (None: large ones):
    1 (AVX-512 IFMA, eight products at once) or 0 (scalar)."""
    if native is None or _chosen() in ("scalar", "portable"):
        return 0
    if limbs is not None and limbs <= IFMA_ABOVE_LIMBS:
        return 0
    return max(native.kernels())


def arithmetic() -> str:
    """Which implementation runs the products, for ``encmc selfcheck`` and the benchmarks."""
    if native is None:
        return "Python (gmpy2; the C part was not built)"
    if default_kernel() == 1:
        return (f"C (Montgomery products, AVX-512 IFMA: eight at once in radix 2^52, above "
                f"{64 * IFMA_ABOVE_LIMBS} bits)")
    code = " with mulx, adcx and adox" if scalar_code() == "adx" else ""
    return (f"C (Montgomery products on 64-bit limbs{code}; constants from tables from "
            f"{64 * TABLES_FROM_LIMBS} bits)")


class Field:
    """Arithmetic mod an odd p > 1 on limb buffers; one per group (:attr:`Group.field`)."""

    def __init__(self, p: int, q: int | None = None, use_native: bool = True, kernel: int | None = None,
                 tables: bool | None = None) -> None:
        """``tables``: whether constants take the form of tables (:meth:`constants`); None: where that pays
        (the C part, the scalar kernel, at least :data:`TABLES_FROM_LIMBS` limbs)."""
        p = int(p)
        if p < 3 or p % 2 == 0:
            raise ValueError("Montgomery arithmetic needs an odd modulus > 1")
        self.p_int = p
        self.n = (p.bit_length() + 63) // 64
        self.width = 8 * self.n
        self.limit = 1 << (64 * self.n)  # what n limbs hold
        self.use_native = use_native and native is not None
        # the kernel fixes R; the Python path computes with either R (so that it can stand in for both)
        self.kernel = default_kernel(self.n) if kernel is None else kernel
        if self.kernel not in (0, 1) or (self.use_native and self.kernel not in native.kernels()):
            raise ValueError(f"product kernel {self.kernel} does not run here")
        # Montgomery's R is the kernel's: 2^(64 n) for the scalar products, 2^(52 L) for IFMA's radix 2^52
        self.R = 1 << (52 * ((64 * self.n + 51) // 52) if self.kernel == 1 else 64 * self.n)
        self.r_inv = mpz(gmpy2.invert(self.R % p, p))
        self.ninv = (-pow(p, -1, 1 << 64)) % (1 << 64)
        self.mod = (self.ninv, self.kernel)  # what the C functions take with p
        self.digit = native.FIXED_DIGIT if self.use_native else 0  # limbs per digit of a table's product
        if tables is None:
            tables = self.kernel == 0 and self.n >= TABLES_FROM_LIMBS
        self.table_rows = -(-self.n // self.digit) if tables and self.use_native else 0
        self.cmod = (self.ninv, self.kernel, self.table_rows)  # the same, for constants in the form of constants()
        self.p = self.from_ints([p])[0]
        self.q = self.from_ints([q if q is not None else (p - 1) // 2])[0]
        self.r2 = self.from_ints([self.R * self.R % p])  # mont(x, R^2) = x R: into Montgomery form
        self.one = self.from_ints([1])  # mont(x R, 1) = x: out of it
        self._shifts: Limbs | None = None  # made on the first constants()

    @property
    def native(self):  # a property, not an attribute: a Field pickles (modules do not)
        return native if self.use_native else None

    # ---- conversions ---------------------------------------------------------------------------------------

    def from_ints(self, values: list[int] | list[mpz]) -> Limbs:
        """(len(values), n) limbs of non-negative integers below 2^(64 n)."""
        w = self.width
        raw = b"".join(int(v).to_bytes(w, "little") for v in values)
        return np.frombuffer(raw, dtype="<u8").astype(np.uint64).reshape(len(values), self.n)

    def to_ints(self, limbs: Limbs) -> list[mpz]:
        """The residues of a (..., n) buffer, flat, as mpz."""
        raw = np.ascontiguousarray(limbs, dtype="<u8").tobytes()
        w, from_bytes = self.width, mpz.from_bytes
        return [from_bytes(raw[i : i + w], "little") for i in range(0, len(raw), w)]

    def to_int(self, limbs: Limbs) -> int:
        """One residue (n limbs) as a Python int."""
        return int.from_bytes(np.ascontiguousarray(limbs, dtype="<u8").tobytes(), "little")

    def from_rows(self, rows: np.ndarray) -> Limbs:
        """Big-endian fixed-width byte rows (..., w) uint8, w <= 8 n, as (..., n) limbs: the archive's codec."""
        rows = np.asarray(rows, dtype=np.uint8)
        w = rows.shape[-1]
        if w > self.width:
            raise ValueError(f"{w}-byte rows are wider than p's {self.width} bytes")
        if w < self.width:  # pad on the left (the most significant end) to whole words
            padded = np.zeros(rows.shape[:-1] + (self.width,), dtype=np.uint8)
            padded[..., self.width - w :] = rows
            rows = padded
        words = np.ascontiguousarray(rows).view(">u8")
        return np.ascontiguousarray(words[..., ::-1], dtype=np.uint64)

    def rows(self, limbs: Limbs, w: int) -> np.ndarray:
        """(..., n) limbs as big-endian rows of ``w`` bytes (the inverse of :meth:`from_rows`)."""
        if not (self.p_int.bit_length() + 7) // 8 <= w <= self.width:
            raise ValueError(f"rows of {w} bytes do not fit residues mod a {self.p_int.bit_length()}-bit p")
        be = np.ascontiguousarray(np.asarray(limbs)[..., ::-1], dtype=">u8").view(np.uint8)
        return np.ascontiguousarray(be[..., self.width - w :])

    # ---- products ------------------------------------------------------------------------------------------

    def mul(self, a: Limbs, b: Limbs, ia: np.ndarray | None = None, ib: np.ndarray | None = None) -> Limbs:
        """mont(a[ia[k]], b[ib[k]]) = a b R^-1 mod p for every k (ia, ib default to k itself); b below p, a any
        value the limbs hold.

        ``a`` and ``b`` are (m, n) buffers; the result is (k, n), canonical (below p)."""
        count = len(ia) if ia is not None else len(a)
        out = np.empty((count, self.n), dtype=np.uint64)
        if self.native is not None:
            self.native.mul(out, _c(a), _c(b), self.p, self.mod, _ix(ia), _ix(ib))
            return out
        xs, ys = self.to_ints(a), self.to_ints(b)
        if ia is not None:
            xs = [xs[i] for i in np.asarray(ia).tolist()]
        if ib is not None:
            ys = [ys[i] for i in np.asarray(ib).tolist()]
        if len(xs) != count or len(ys) != count:
            raise ValueError("mul: the operands and the output differ in length")
        p, r_inv = mpz(self.p_int), self.r_inv
        return self.from_ints([x * y % p * r_inv % p for x, y in zip(xs, ys)])

    def constants(self, b: Limbs) -> Limbs:
        """Constants b (an (m, n) buffer below p, as :meth:`mul` takes them) in the form that
        :meth:`mul_constants` takes: the tables tab[k] = b R^-1 2^(64 (D k + D + 1)) mod p (m, rows, n) where the
        C part computes from them (:attr:`table_rows` > 0) and they take at most :data:`MAX_TABLE_BYTES`, else b
        itself (:meth:`modulus_for` gives the modulus the C functions take with either). Each table costs ``rows``
        products."""
        b = _c(b)
        rows = self.table_rows
        if not rows or b.size * rows * 8 > MAX_TABLE_BYTES:
            return b
        digit = self.digit
        if self._shifts is None:  # 2^(64 (D k + D + 1)) mod p: mont(b, it) = b R^-1 2^(64 (D k + D + 1))
            self._shifts = self.from_ints([pow(2, 64 * (digit * k + digit + 1), self.p_int) for k in range(rows)])
        count = len(b)
        tables = self.mul(b, self._shifts, np.repeat(np.arange(count, dtype=np.int64), rows),
                          np.tile(np.arange(rows, dtype=np.int64), count))
        return tables.reshape(count, rows, self.n)

    def mul_constants(self, a: Limbs, tables: Limbs, ia: np.ndarray | None = None,
                      ib: np.ndarray | None = None) -> Limbs:
        """:meth:`mul` by constants in the form of :meth:`constants` (the same residues)."""
        if tables.ndim == 2:  # plain residues
            return self.mul(a, tables, ia, ib)
        if tables.shape[1:] != (self.table_rows, self.n):  # the C part would read residues as whole tables
            raise ValueError(f"tables of {tables.shape[1:]} residues and limbs, not ({self.table_rows}, {self.n})")
        count = len(ia) if ia is not None else len(a)
        if self.native is None:  # tables made while the C part ran (the tests switch it off)
            return self._mul_tables(a, tables, ia, ib)
        out = np.empty((count, self.n), dtype=np.uint64)
        self.native.mul(out, _c(a), _c(tables), self.p, self.cmod, _ix(ia), _ix(ib))
        return out

    def modulus_for(self, constants: Limbs) -> tuple:
        """What the C functions take with p for constants in the form of :meth:`constants`."""
        return self.cmod if constants.ndim == 3 else self.mod

    def _mul_tables(self, a: Limbs, tables: Limbs, ia: np.ndarray | None, ib: np.ndarray | None) -> Limbs:
        """The C part's product from a table, in Python: sum_k (a's k-th digit of D limbs) tab[k], divided by
        2^(64 (D + 1)) mod p (the derivation in ``_montgomery.c``)."""
        rows, shift = self.table_rows, 64 * self.digit
        xs = self.to_ints(a)
        flat = self.to_ints(np.asarray(tables).reshape(-1, self.n))
        ys = [flat[k * rows : (k + 1) * rows] for k in range(len(flat) // rows)]
        if ia is not None:
            xs = [xs[i] for i in np.asarray(ia).tolist()]
        if ib is not None:
            ys = [ys[i] for i in np.asarray(ib).tolist()]
        if len(xs) != len(ys):
            raise ValueError("mul: the operands and the output differ in length")
        p, mask = mpz(self.p_int), (mpz(1) << shift) - 1
        unshift = mpz(gmpy2.invert(mpz(2) ** (shift + 64), p))
        return self.from_ints([sum(((x >> (shift * k)) & mask) * t for k, t in enumerate(tab)) * unshift % p
                               for x, tab in zip(xs, ys)])

    def to_mont(self, a: Limbs) -> Limbs:
        """x R mod p of each residue (for constants: Enc(Φ), factors, hints)."""
        return self.mul(a, self.r2, ib=np.zeros(len(a), dtype=np.int64))

    def from_mont(self, a: Limbs) -> Limbs:
        """x of each x R mod p."""
        return self.mul(a, self.one, ib=np.zeros(len(a), dtype=np.int64))

    def first_outside(self, a: Limbs) -> int:
        """Index of the first residue not in 1..p-1 (a (m, n) buffer), or -1."""
        a = _c(a)
        if self.native is not None:
            return int(self.native.first_outside(a, self.p))
        for k, x in enumerate(self.to_ints(a)):
            if not 0 < x < self.p_int:
                return k
        return -1

    def batch_invert_mont(self, x: Limbs) -> Limbs:
        """x[k]^-1 R of every x[k] R (Montgomery form in and out): one inversion and three products each."""
        if not len(x):
            return np.empty((0, self.n), dtype=np.uint64)
        x = _c(x)
        if self.native is None:
            p = self.p_int
            values = [v * self.r_inv % p for v in self.to_ints(x)]
            return self.from_ints([gmpy2.invert(v, p) * self.R % p for v in values])
        prefix = np.empty_like(x)
        self.native.prefix_products(prefix, x, self.p, self.mod)
        total = self.to_int(self.from_mont(prefix[-1:])[0])
        inverse = self.from_ints([gmpy2.invert(total, self.p_int) * self.R % self.p_int])
        out = np.empty_like(x)
        self.native.back_substitute(out, x, prefix, inverse, self.p, self.mod)
        prefix.fill(0)  # its rows are products of the inputs (the first is x[0] itself): secrets, where x is h^r
        return out


def _c(a: np.ndarray) -> np.ndarray:
    return a if a.flags.c_contiguous and a.dtype == np.uint64 else np.ascontiguousarray(a, dtype=np.uint64)


def _ix(index: np.ndarray | None) -> np.ndarray | None:
    if index is None:
        return None
    index = np.asarray(index)
    return index if index.dtype == np.int64 and index.flags.c_contiguous else np.ascontiguousarray(index, np.int64)
