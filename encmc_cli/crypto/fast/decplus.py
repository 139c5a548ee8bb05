"""Dec+ from decryption hints: the plant side decrypts the controller side's products without exponentiations.

A product Enc(Φ_e) ⊗ Enc(ξ_j) has c1 = g^(r_e) g^(r_j). The plant side stored h^(-r_e) when it encrypted Φ and
gets h^(-r_j) back from its own encryption of ξ_j (a *hint*, kept in a :class:`HintBook`), so c1^(-s) =
h^(-r_e) h^(-r_j) costs two multiplications. :class:`HintDecPlus` checks each c1 against g^(r_e) times its
column's c1 first and decrypts in full wherever they differ (a re-randomizing or tampering controller side), so
the result is always exactly Dec+'s. :class:`NativeDecPlus` runs the same check and products in C, where the
optional extension was built.

No arithmetic with s happens here: the two operations that need it, a full Dec of a ciphertext and c1^(-s) of a
column without a hint, are handed in by the plant side (:mod:`encmc_cli.roles.plant`) as callables.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from gmpy2 import jacobi, mpz

from encmc_cli.crypto.elgamal import CipherArray, gatherer
from encmc_cli.crypto.encoding import RowSums
from encmc_cli.crypto.fast import native
from encmc_cli.crypto.fast.tables import batch_invert
from encmc_cli.crypto.groups import Group
from encmc_cli.errors import CiphertextError


class HintBook:
    """Decryption hints c1 -> c1^(-s) = h^(-r) of the ciphertexts made this step, by plant side (slot).

    A plant side's slot is replaced every step, so an old ciphertext replayed by a controller side finds no hint
    and is decrypted in full: hints are an optimization, never a way to get a wrong plaintext.
    """

    def __init__(self) -> None:
        self._slots: list[dict[mpz, mpz]] = []

    def new_slot(self) -> int:
        self._slots.append({})
        return len(self._slots) - 1

    def put(self, slot: int, c1: list[mpz], hints: list[mpz]) -> None:
        self._slots[slot] = dict(zip(c1, hints))

    def clear(self, slot: int) -> None:
        self._slots[slot] = {}

    def add(self, slot: int, c1: list[mpz], hints: list[mpz]) -> None:
        """Add to a slot (hints prepared a few at a time, as a real-time replay does in idle time)."""
        self._slots[slot].update(zip(c1, hints))

    def get(self, c1: mpz) -> mpz | None:
        for slot in self._slots:
            hint = slot.get(c1)
            if hint is not None:
                return hint
        return None


#: Dec of a list of ciphertexts (c1, c2) to elements of Z_p, and c1 -> c1^(-s): the plant side's two secret
#: operations, as this module receives them.
Decrypt = Callable[[list[mpz], list[mpz]], list[mpz]]
InversePower = Callable[[mpz], mpz]


class HintDecPlus:
    """Dec+ (eq. (10)) of Enc(Φ) ⊗ Enc(ξ) for one Enc(Φ), from hints; exactly the reference Dec+'s result.

    ``phi_c1`` and ``phi_hints`` are Enc(Φ)'s c1 and h^(-r_e) per entry, ``cols`` each entry's column (of
    ``n_cols``) and ``row_sums`` the plant side's decoder of the entries' rows. ``full_decryptions`` counts the entries (or columns) that had to be decrypted in full.
    """

    def __init__(self, group: Group, phi_c1: list[mpz], phi_hints: list[mpz], row_sums: RowSums,
                 cols: list[int], n_cols: int, hints: HintBook, decrypt: Decrypt, inverse_power: InversePower,
                 use_native: bool = True) -> None:
        self.group = group
        self.g_inv = batch_invert(phi_c1, group.p)  # g^(-r_e) per entry
        self.h_inv = list(phi_hints)  # h^(-r_e) per entry
        self.cols = list(cols)
        self.hints = hints
        self.row_sums = row_sums
        self._decrypt, self._inverse_power = decrypt, inverse_power
        self._by_entry = gatherer(self.cols)  # a per-column list, spread out to one item per entry
        self.first_entry = [-1] * n_cols  # each column's first entry (-1: no entry in it)
        for e, j in reversed(list(enumerate(self.cols))):
            self.first_entry[j] = e
        self.native = (NativeDecPlus(group, self.g_inv, self.h_inv)
                       if use_native and NativeDecPlus.applies(group) else None)
        self.full_decryptions = 0

    def covers(self, products: CipherArray) -> bool:
        """Whether ``products`` has one entry per encrypted entry of Φ (anything else: the reference Dec+)."""
        return products.size == len(self.h_inv)

    def __call__(self, products: CipherArray, limit: int | None = None) -> np.ndarray:
        """ψ: each product decoded with its own gain, summed row by row; in C where it runs, else in Python; a
        row sum beyond ``limit`` is refused (:meth:`RowSums.finish`)."""
        if self.native is not None:
            psi = self._native_sums(products, limit)
            if psi is not None:
                return psi
        return self.row_sums(self.elements(products), products.gain, self.group, limit)

    def column_hints(self, column_c1: list[mpz | None]) -> list[mpz | None]:
        """c1^-s of each column's ciphertext: its hint, or the plant side's full exponentiation where there is none
        (the other arm's column on a separate plant, the archive's, or altered)."""
        column_y = []
        p = self.group.p
        for c in column_c1:
            y = None if c is None else self.hints.get(c)
            if y is None and c is not None:
                if jacobi(c, p) != 1:  # c1 -> p - c1 would make Dec depend on s's parity: never decrypt it
                    raise CiphertextError("a product's c1 is outside the quadratic-residue subgroup",
                                          "the controller side's products were altered")
                y = self._inverse_power(c)
                self.full_decryptions += 1
            column_y.append(y)
        return column_y

    def elements(self, products: CipherArray) -> list[mpz]:
        """Dec of each product from the hints; exact: any entry whose c1 is not g^(r_e) times its column's c1
        (the column's c1 taken from its first entry) is decrypted on its own.

        Whole-list passes and C-level gathers rather than one loop with branches: at 128 bits the interpreter,
        not the arithmetic, is most of the cost."""
        p = self.group.p
        c1, c2 = products.c1, products.c2
        expected = [a * g % p for a, g in zip(c1, self.g_inv)]  # c1 of Enc(ξ_col(e)) if e is untouched
        column_c1 = [expected[e] if e >= 0 else None for e in self.first_entry]
        column_y = self.column_hints(column_c1)
        # one reduction for two products: b h y is at most 3 moduli long, and one long division beats two short
        out = [b * h * y % p for b, h, y in zip(c2, self.h_inv, self._by_entry(column_y))]
        reference = self._by_entry(column_c1)
        if expected != reference:  # one comparison of whole lists in the usual case
            for e in [e for e, (x, r) in enumerate(zip(expected, reference)) if x != r]:
                out[e] = self._decrypt_one(c1[e], c2[e])  # re-randomized or tampered: on its own
        return out

    def _decrypt_one(self, c1: mpz, c2: mpz) -> mpz:
        """The reference Dec of one product the hints cannot take, counted, after checking that it is a
        ciphertext of G (Jacobi symbols: microseconds, against a millisecond exponentiation)."""
        p = self.group.p
        if jacobi(c1, p) != 1 or jacobi(c2, p) != 1:
            raise CiphertextError("a product is not a ciphertext of the quadratic-residue subgroup",
                                  "the controller side's products were altered")
        self.full_decryptions += 1
        return self._decrypt([c1], [c2])[0]

    def _native_sums(self, products: CipherArray, limit: int | None) -> np.ndarray | None:
        """ψ by :class:`NativeDecPlus`: the same check, the same fallbacks, the same ψ; None where the C path does
        not cover the operands."""
        p, q = self.group.p, self.group.q
        c1, c2, g_inv = products.c1, products.c2, self.g_inv
        column_c1 = [c1[e] * g_inv[e] % p if e >= 0 else None for e in self.first_entry]
        column_y = self.column_hints(column_c1)
        plan = self.row_sums.plan(products.gain)
        out = self.native(c1, c2, self.cols, column_c1, column_y, plan.order, plan.ends)
        if out is None:
            return None
        sums, mismatched = out
        for e in mismatched:  # re-randomized or tampered: decrypted on its own, added to its group exactly
            m = self._decrypt_one(c1[e], c2[e])
            sums[plan.group_of[e]] += m if m <= q else m - p
        return self.row_sums.finish(sums, plan, limit)


class NativeDecPlus:
    """Dec+ from hints in C (``_rowmath.dec_sums``) for one Enc(Φ), summed per group of entries.

    It runs the Python path's check and products with Montgomery's reduction, on the operands read in place;
    for that the constants are kept in Montgomery form: g^(-r_e) R and h^(-r_e) R^2 mod p (R = 2^(64 n) for
    p of n words), so that REDC(c1 · g^(-r_e) R) = c1 g^(-r_e) and REDC(REDC(c2 · h^(-r_e) R^2) · y) =
    c2 h^(-r_e) y mod p exactly. Entries whose c1 fails the check come back as a list, for a full decryption.
    A whole receive() (Python's share included) measured 2.4x faster than the Python path at 128 bits and
    1.5x at 2048 bits (time PlantSide.receive with ``dec_plus.native`` set and set to None).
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
