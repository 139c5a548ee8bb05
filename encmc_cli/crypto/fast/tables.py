"""Fixed-base exponentiation for the plant side's encryption: tables of powers of g and h, and batch inversion.

- :class:`FixedBaseTable`: g^r and h^r by w-bit windows over a table of base^(d 2^(w i)): an exponentiation
  becomes ceil(bits / w) - 1 modular multiplications instead of ~bits squarings.
- :func:`batch_invert`: n inverses for one inversion and 3(n-1) multiplications (Montgomery's trick).

Only public values go in (g, h, p and exponents the caller chose); which exponents are secret is the caller's
business.
"""

from __future__ import annotations

import math
from functools import lru_cache

import gmpy2
from gmpy2 import mpz

from encmc_cli.config import default
from encmc_cli.crypto.fast import native
from encmc_cli.crypto.public import PublicKey

def default_window(bits: int) -> int:
    """Window width by modulus size, from benchmarks/ (the table's multiplications against its size and build
    time), unless the tunable ``crypto.table_window`` sets one."""
    return default("crypto.table_window") or (10 if bits >= 2048 else 8)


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
    return (FixedBaseTable(pk.group.g, p, pk.randomness_bits, window),
            FixedBaseTable(pk.h, p, pk.randomness_bits, window))
