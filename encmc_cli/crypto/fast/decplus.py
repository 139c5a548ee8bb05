"""Dec+ from decryption hints: the plant side decrypts the controller side's products without exponentiations.

A product Enc(Φ_e) ⊗ Enc(ξ_j) has c1 = g^(r_e) g^(r_j). The plant side stored h^(-r_e) when it encrypted Φ and
gets h^(-r_j) back from its own encryption of ξ_j (a *hint*, kept in a :class:`HintBook`), so c1^(-s) =
h^(-r_e) h^(-r_j) costs two multiplications. :class:`HintDecPlus` checks each c1 against g^(r_e) times its
column's c1 first and decrypts in full wherever they differ, so the result is always exactly Dec+'s. (The plant
side refuses such products before Dec+ runs: only Enc(Φ) ⊗ Enc(ξ) of the step, exactly, is accepted from a
controller side; see :meth:`PlantSide.receive <encmc_cli.roles.plant.PlantSide.receive>`. The usual step's one
C call checks that exactness itself, :meth:`HintDecPlus.usual_psi`.)

No arithmetic with s happens here: the two operations that need it, a full Dec of a ciphertext and c1^(-s) of a
column without a hint, are handed in by the plant side (:mod:`encmc_cli.roles.plant`) as callables.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from gmpy2 import jacobi, mpz

from encmc_cli.crypto.elgamal import CipherArray, SecondComponents
from encmc_cli.crypto.encoding import RowPlan, RowSums
from encmc_cli.crypto.fast.limbs import native
from encmc_cli.crypto.groups import Group
from encmc_cli.errors import CiphertextError


_WIDEST = (1 << 64) - 1  # the largest limit the C ending takes (its sums have 63 bits)


class HintBook:
    """Decryption hints c1 -> c1^(-s) = h^(-r) of the ciphertexts made this step, by plant side (slot).

    Keys are a c1's limbs as bytes, values its hint's limbs as bytes (joined into a buffer in one call). A plant
    side's slot is replaced every step, so an old ciphertext finds no hint (the plant side refuses a reply with one
    before Dec+; Dec+ alone would decrypt it in full): hints are an optimization, never a way to get a wrong
    plaintext. Every slot's hints are
    in one dictionary (a look-up per column per step, on the plant side's hot path), each slot keeping the list
    of its keys so that replacing it removes exactly its own. A c1 found in two slots has one hint (c1^-s), so
    sharing the dictionary cannot mix hints up; clearing one slot can at most cost the other a full decryption.
    """

    def __init__(self) -> None:
        self._hints: dict[bytes, bytes] = {}
        self._slots: list[list[bytes]] = []

    def new_slot(self) -> int:
        self._slots.append([])
        return len(self._slots) - 1

    def put(self, slot: int, c1: np.ndarray, hints: np.ndarray) -> None:
        self.clear(slot)
        self.add(slot, c1, hints)

    def put_made(self, slot: int, data: np.ndarray, triples: np.ndarray) -> None:
        """:meth:`put` of ciphertexts just made from ``triples`` ((k, 2, limbs) and (k, 3, limbs) C-contiguous
        buffers: each c1 is g^r, its hint h^-r the triple's last component), in one C call where it runs."""
        if native is None:
            self.put(slot, data[:, 0], triples[:, 2])
        else:
            self._slots[slot] = native.put_hints(self._hints, self._slots[slot], data, triples, data.shape[-1])

    def clear(self, slot: int) -> None:
        pop = self._hints.pop
        for key in self._slots[slot]:
            pop(key, None)
        self._slots[slot] = []

    def add(self, slot: int, c1: np.ndarray, hints: np.ndarray) -> None:
        """Add to a slot (hints prepared a few at a time, as a real-time replay does in idle time); c1 and hints
        are (k, limbs) buffers."""
        keys, raw, w = c1.tobytes(), hints.tobytes(), 8 * c1.shape[-1]  # tobytes: C order, contiguous or not
        new = [keys[i : i + w] for i in range(0, len(keys), w)]
        self._hints.update(zip(new, [raw[i : i + w] for i in range(0, len(raw), w)]))
        self._slots[slot].extend(new)

    @property
    def table(self) -> dict[bytes, bytes]:
        """Every slot's hints in one dictionary, c1 -> c1^(-s) (what the C Dec+ looks its columns up in)."""
        return self._hints

    def get(self, c1: bytes) -> bytes | None:
        return self._hints.get(c1)

    def lookup(self, c1: list[bytes]) -> list[bytes | None]:
        """:meth:`get` of each (one call per step, not one per column)."""
        return list(map(self._hints.get, c1))


#: Dec of a list of ciphertexts (c1, c2) to elements of Z_p, and c1 -> c1^(-s): the plant side's two secret
#: operations, as this module receives them.
Decrypt = Callable[[list[mpz], list[mpz]], list[mpz]]
InversePower = Callable[[mpz], mpz]


class HintDecPlus:
    """Dec+ (eq. (10)) of Enc(Φ) ⊗ Enc(ξ) for one Enc(Φ), from hints; exactly the reference Dec+'s result.

    ``phi_c1`` and ``phi_hints`` are Enc(Φ)'s c1 and h^(-r_e) per entry ((E, limbs) buffers), ``cols`` each
    entry's column (of ``n_cols``) and ``row_sums`` the plant side's decoder of the entries' rows.
    ``full_decryptions`` counts the entries (or columns) that had to be decrypted in full.

    Per entry e of column j the check c1_e g^(-r_e) = c1_j and the decryption c2_e h^(-r_e) y_j (y_j = c1_j^(-s),
    the column's hint) are three Montgomery products with the constants kept in Montgomery form: g^(-r_e) R and
    h^(-r_e) R^2, so that mont(c1_e, g^(-r_e) R) = c1_e g^(-r_e) and mont(mont(c2_e, h^(-r_e) R^2), y_j) =
    c2_e h^(-r_e) y_j exactly. The two constants of each entry are the same in every step, so they are kept in the
    form of :meth:`Field.constants <encmc_cli.crypto.fast.limbs.Field.constants>` (tables at large keys: the
    same products with about half the rows). In C they run with the centring and the sums
    (``_montgomery.dec_sums``); without the C part, the same products run through :class:`Field`'s Python path
    and the sums in :class:`RowSums`.
    """

    def __init__(self, group: Group, phi_c1: np.ndarray, phi_hints: np.ndarray, row_sums: RowSums,
                 cols: list[int], n_cols: int, hints: HintBook, decrypt: Decrypt, inverse_power: InversePower,
                 phi_codes: np.ndarray | None = None, phi_c2: np.ndarray | None = None) -> None:
        self.group = group
        field = self.field = group.field
        self.entries = len(phi_c1)
        # g^(-r_e) R and h^(-r_e) R^2 per entry, as constants
        self.g_mont = field.constants(field.batch_invert_mont(field.to_mont(phi_c1)))
        self.h_mont = field.constants(field.to_mont(field.to_mont(phi_hints)))
        self._mod = field.modulus_for(self.h_mont)
        self.cols = np.asarray(cols, dtype=np.int64)
        self.n_cols = n_cols
        self.hints = hints
        self.row_sums = row_sums
        self._decrypt, self._inverse_power = decrypt, inverse_power
        first = np.full(n_cols, -1, dtype=np.int64)  # each column's first entry (-1: no entry in it)
        for e, j in reversed(list(enumerate(cols))):
            first[j] = e
        self.used_columns = np.flatnonzero(first >= 0)
        self.first_entry = np.ascontiguousarray(first[self.used_columns])
        self._first_c1 = np.ascontiguousarray(2 * self.first_entry)  # their c1 rows in the products' buffer
        # each entry's column as a position among the used columns (the C Dec+ reads compact column arrays)
        position = np.full(n_cols, -1, dtype=np.int64)
        position[self.used_columns] = np.arange(self.used_columns.size)
        self.compact_cols = np.ascontiguousarray(position[self.cols])
        self.full_decryptions = 0
        self._second_shape = (self.entries, field.n)  # the usual step's products: their c2 alone
        # Φ's entries as the plant side encoded them (int64, or None where one does not fit) and c2(Enc(Φ_e)) R as
        # constants: the usual step's check (one product an entry) and its sums
        self.phi_codes = None if phi_codes is None else np.ascontiguousarray(phi_codes, dtype=np.int64)
        self.phi_c2 = None if phi_c2 is None else field.constants(field.to_mont(np.ascontiguousarray(phi_c2)))
        # the gains and bounds of the last products decrypted in C and their plan: what the usual step's carry
        self._usual: tuple[np.ndarray, np.ndarray, RowPlan] | None = None

    def covers(self, products: CipherArray) -> bool:
        """Whether ``products`` has one entry per encrypted entry of Φ (anything else: the reference Dec+)."""
        return products.size == self.entries

    def __call__(self, products: CipherArray, limit: int | None = None) -> np.ndarray:
        """ψ: each product decoded with its own gain, summed row by row; in C where it runs, else in Python; a
        row sum beyond ``limit`` is refused (:meth:`RowSums.finish`)."""
        if self.field.native is None:
            return self.row_sums(self.elements(products), products.gain, self.group, limit)
        field, n = self.field, self.field.n
        column_c1, column_y = self._columns(products)
        plan = self.row_sums.plan(products.gain)
        gains = products.gain
        bits = products.magnitude_bits
        if (type(gains) is np.ndarray and gains.dtype == float and gains.size == self.entries
                and type(bits) is np.ndarray and bits.dtype == float and bits.size == self.entries):
            # copies: the plan is made for these values
            self._usual = np.array(gains, dtype=float).ravel(), np.array(bits, dtype=float).ravel(), plan
        groups = len(plan.ends)
        plus = np.empty((groups, n + 1), dtype=np.uint64)
        minus = np.empty((groups, n + 1), dtype=np.uint64)
        mismatch = np.empty(products.size, dtype=np.uint8)
        failed = field.native.dec_sums(products.data, self.g_mont, self.h_mont, self.compact_cols, column_c1, column_y,
                                       plan.order_array, plan.ends_array, field.p, field.q, self._mod,
                                       plus, minus, mismatch)
        if not failed and groups and (limit is None or limit >= 0):  # the usual step: ψ made in C too
            psi = np.empty(self.row_sums.n_rows)
            if not field.native.sums_to_floats(plus, minus, plan.gains_array, plan.rows_array,
                                               _WIDEST if limit is None else min(limit, _WIDEST), psi):
                return psi
        raw_plus, raw_minus, w = plus.tobytes(), minus.tobytes(), 8 * (n + 1)
        sums = [int.from_bytes(raw_plus[i : i + w], "little") - int.from_bytes(raw_minus[i : i + w], "little")
                for i in range(0, len(raw_plus), w)]
        if failed:
            p, q = self.group.p, self.group.q
            c1, c2 = products.c1, products.c2
            for e in np.flatnonzero(mismatch).tolist():  # re-randomized or tampered: decrypted on its own
                m = self._decrypt_one(c1[e], c2[e])
                sums[plan.group_of[e]] += int(m if m <= q else m - p)
        return self.row_sums.finish(sums, plan, limit)

    def usual_psi(self, products: SecondComponents, log2_q: float, bounds: np.ndarray,
                  columns: np.ndarray) -> np.ndarray | None:
        """ψ of the usual step in one C call (``_montgomery.dec_plus_psi``), or None for anything else.

        Why: at small keys the step is the interpreter's, not the products'. The usual step is the one in which
        nothing is wrong: ``products`` are the second components of exactly Enc(Φ) ⊗ Enc(ξ) of this step,
        ``columns`` being the ciphertexts the plant side sent in each used column ((used, 2, limbs), in the order
        of :attr:`used_columns`); they pass every check of the plant side's :meth:`PlantSide.receive
        <encmc_cli.roles.plant.PlantSide.receive>` (components in 1..p-1, gains and magnitude bounds those of the
        last products checked here, whose plan is kept, every row sum within the products' headroom, every |ψ|
        within ``bounds``), and every column's hint is in the book. Where any of that is not so, None, and the
        caller runs the reference sequence, which gives the same ψ or says what is wrong.

        Exactness is checked by computing each honest c2 again: each product's c1 is c1(Enc(Φ_e)) times its
        column's c1 as sent, by definition (the controller side sends no c1), so the one honest c2 for it is
        c2(Enc(Φ_e)) times the column's c2, one product by a constant (against the two of decrypting it), and
        each c2 must be that exactly. The outcome depends on what the controller side sent, never on the
        plaintexts (a controller side cannot send Enc(guess) to learn whether guess = Φ_e ξ_j). The honest
        product's Dec is Φ_e's plaintext integer (:attr:`phi_codes`) times its column's (one decryption per
        column), and those are summed, where each is within q (beyond it, the reference's centring decides)."""
        usual = self._usual
        if usual is None or self.field.native is None or self.phi_codes is None or self.phi_c2 is None:
            return None
        gains, claimed = products.gain, products.magnitude_bits
        if not (type(products.data) is np.ndarray and type(gains) is np.ndarray and type(claimed) is np.ndarray
                and products.data.shape == self._second_shape and products.shape == self._second_shape[:1]
                and gains.shape == claimed.shape == products.shape):
            return None
        plan_gains, plan_bits, plan = usual
        field = self.field
        psi = np.empty(self.row_sums.n_rows)
        if field.native.dec_plus_psi(products.data, gains, claimed, plan_gains, plan_bits, self.phi_c2,
                                     self.compact_cols, columns, self.phi_codes, field.r2, self.hints.table,
                                     plan.order_array, plan.ends_array, plan.gains_array, plan.rows_array, field.p,
                                     field.q, self._mod, log2_q, self.n_cols, bounds, psi):
            return psi
        return None

    def _columns(self, products: CipherArray) -> tuple[np.ndarray, np.ndarray]:
        """Each used column's c1 as the products imply it (its first entry's c1 times g^(-r_e)) and that c1's
        c1^-s: its hint, or the plant side's full exponentiation where there is none (the other arm's column on a
        separate plant, the archive's, or altered); both compact, one row per used column."""
        field = self.field
        implied = field.mul_constants(products.data.reshape(-1, field.n), self.g_mont, self._first_c1,
                                      self.first_entry)
        raw, w = implied.tobytes(), field.width
        ys = self.hints.lookup([raw[i : i + w] for i in range(0, len(raw), w)])
        if None in ys:
            for k, y in enumerate(ys):
                if y is None:
                    c = field.to_ints(implied[k])[0]
                    if jacobi(c, self.group.p) != 1:  # c1 -> p - c1 would make Dec depend on s's parity: never
                        raise CiphertextError("a product's c1 is outside the quadratic-residue subgroup",
                                              "the controller side's products were altered")
                    ys[k] = field.from_ints([self._inverse_power(c)]).tobytes()
                    self.full_decryptions += 1
        return implied, np.frombuffer(b"".join(ys), dtype=np.uint64).reshape(implied.shape)

    def elements(self, products: CipherArray) -> list[mpz]:
        """Dec of each product from the hints; exact: any entry whose c1 is not g^(r_e) times its column's c1
        (the column's c1 taken from its first entry) is decrypted on its own."""
        field = self.field
        column_c1, column_y = self._columns(products)
        data = products.data
        implied = field.mul_constants(data[:, 0], self.g_mont)
        dec = field.mul(field.mul_constants(data[:, 1], self.h_mont), column_y, None, self.compact_cols)
        out = field.to_ints(dec)
        mismatched = np.flatnonzero(np.any(implied != column_c1[self.compact_cols], axis=1))
        if mismatched.size:
            c1, c2 = products.c1, products.c2
            for e in mismatched.tolist():  # re-randomized or tampered: on its own
                out[e] = self._decrypt_one(c1[e], c2[e])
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
