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
import numpy as np
from gmpy2 import mpz

from encmc_cli.config import default
from encmc_cli.crypto.fast.limbs import Field
from encmc_cli.crypto.public import PublicKey

def default_window(bits: int) -> int:
    """Window width by modulus size, from benchmarks/ (the table's multiplications against its size and build
    time), unless the tunable ``crypto.table_window`` sets one."""
    return default("crypto.table_window") or (10 if bits >= 2048 else 8)


class FixedBaseTable:
    """base^e mod p for 0 <= e < 2^bits: table[i][d] = base^(d 2^(w i)), so base^e = Π_i table[i][e_i].

    The table is one (rows, 2^w, n) limb buffer in Montgomery form (:mod:`encmc_cli.crypto.fast.limbs`), built
    and used in C where the C part was built: a power then costs one product per non-zero digit and no Python
    object. Without the C part the same table and the same products run through gmpy2.
    """

    def __init__(self, base: mpz, p: mpz, bits: int, window: int = 8, field: Field | None = None) -> None:
        if not 1 <= window <= 16:
            raise ValueError("the window must be 1..16 bits")
        self.p = mpz(p)
        self.field = field = field if field is not None else Field(int(p))
        self.window = window
        self.mask = (1 << window) - 1
        self.limbs = math.ceil(bits / window)  # rows of the table (one per digit)
        self.bits = bits
        digits = 1 << window
        base_mont = field.to_mont(field.from_ints([mpz(base) % self.p]))
        one_mont = field.to_mont(field.one)
        self.table = np.empty((self.limbs, digits, field.n), dtype=np.uint64)
        if field.native is not None:
            field.native.fixed_base_table(self.table, base_mont, one_mont, field.p, field.mod, self.limbs, window)
            return
        step = mpz(base) % self.p
        rows = []
        for _ in range(self.limbs):
            row = [mpz(1), step]
            for _ in range(digits - 2):
                row.append(row[-1] * step % self.p)
            rows.append(row)
            step = row[-1] * step % self.p  # base^(2^(w (i+1)))
        self.table[...] = field.from_ints([x * field.R % self.p for row in rows for x in row]).reshape(self.table.shape)

    def powers_mont(self, exponents: list[int]) -> np.ndarray:
        """base^e R mod p for each exponent, as (len, n) limbs (Montgomery form)."""
        if any(e >> self.bits or e < 0 for e in exponents):
            raise ValueError("exponent longer than the table")
        field = self.field
        out = np.empty((len(exponents), field.n), dtype=np.uint64)
        if field.native is not None:
            ewidth = (self.bits + 7) // 8 or 1
            raw = b"".join(int(e).to_bytes(ewidth, "little") for e in exponents)
            field.native.powers(out, self.table, field.p, field.mod, self.limbs, self.window, raw, ewidth)
            return out
        p, r_inv, mask, w = self.p, field.r_inv, self.mask, self.window
        flat = self.table.reshape(-1, field.n)
        values = []
        for e in exponents:
            result = mpz(field.R) % p  # 1 in Montgomery form
            for i in range(self.limbs):
                digit = (e >> (w * i)) & mask
                if digit:
                    entry = field.to_ints(flat[i * (1 << w) + digit : i * (1 << w) + digit + 1])[0]
                    result = result * entry % p * r_inv % p
            values.append(result)
        return field.from_ints(values)

    def pow(self, e: int) -> mpz:
        return self.powers([e])[0]

    def powers(self, exponents: list[int], inverses: bool = False) -> list[mpz]:
        """[base^e for e in exponents], each followed by base^-e when ``inverses`` (one inversion in all)."""
        field = self.field
        mont = self.powers_mont(exponents)
        out = field.to_ints(field.from_mont(mont))
        if not inverses:
            return out
        inv = field.to_ints(field.from_mont(field.batch_invert_mont(mont)))
        return [x for pair in zip(out, inv) for x in pair]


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
    # the group's own Field: the tables' Montgomery form must have the R of every other product of this key
    field = pk.group.field
    return (FixedBaseTable(pk.group.g, p, pk.randomness_bits, window, field),
            FixedBaseTable(pk.h, p, pk.randomness_bits, window, field))
