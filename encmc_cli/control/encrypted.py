"""The two roles of the encrypted controller: the plant side and the controller side (paper fig. 2).

The **plant side** holds the secret key: it encodes and encrypts its own measurements and controller state each
step, and runs Dec+ on the products that come back. The **controller side** holds Enc(Φ) and ciphertexts only
(no key object of any kind): it assembles Enc(ξ) from its own arm's and the other arm's ciphertexts and returns
Enc(Φ) ⊗ Enc(ξ).

The same two classes run the plaintext loop when the plant side has no key: Φ and ξ are then floats, the
controller returns the products Φ_ij ξ_j and the plant side sums them row by row. The loops are therefore
literally the same code in both modes, which is what lets the encrypted run be compared with the plaintext one.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import gmpy2
import numpy as np
from gmpy2 import mpz

from encmc_cli import workers
from encmc_cli.control import design as d
from encmc_cli.crypto import elgamal
from encmc_cli.crypto.elgamal import CipherArray, gatherer
from encmc_cli.crypto.encoding import RowSums, encode, integer_bound_bits
from encmc_cli.crypto.fastpath import Encryptor, NativeDecPlus, batch_invert
from encmc_cli.crypto.keys import SecretKey
from encmc_cli.errors import PlaintextOverflowError

#: What a plant side sends each step: its own controller state and signals, in this order.
OWN_NAMES = ("e", "e_dot", "q", "z", "i_prev", "theta", "omega", "tau_ext", "friction")
OWN_THETA, OWN_TAU_EXT = 5, 7
#: ξ = [own (9), other's θ, other's τ̂e][XI_ORDER]: [x; θ_other, θ_self, ω_self, τ̂e_other, τ̂e_self, f_self].
XI_ORDER = np.array([0, 1, 2, 3, 4, 9, 5, 6, 10, 7, 8])
assert [(OWN_NAMES + ("theta_other", "tau_ext_other"))[i] for i in XI_ORDER][5:] == [
    "theta_other", "theta", "omega", "tau_ext_other", "tau_ext", "friction"]
Payload = np.ndarray | CipherArray


@dataclass(frozen=True)
class LoopOptions:
    """How the encrypted loop is run; none of it changes what is computed, only how fast and what is revealed.

    - ``fast``: the plant side's fast paths (fixed-base tables, pooled randomness, Dec+ from decryption hints,
      with a full decryption wherever a ciphertext is not the one expected).
    - ``sparse``: encrypt and multiply only Φ's non-zero entries. 2.5x less work, but the controller side then
      learns Φ's zero pattern (the structure of the controller, not its gains). Off by default.
    - ``shared_plant``: both arms' plant sides are one trusted computer (as on a bench with both motors on one
      PC) and share their decryption hints; otherwise each decrypts the other arm's columns in full.
    - ``worker``: a second process computes encryption randomness ahead (on a second core).
    - ``pool``: randomness triples to keep ready per plant side (filled in idle time in a real-time loop).
    """

    fast: bool = True
    sparse: bool = False
    shared_plant: bool = True
    worker: bool | None = None  # None: when there is a second core
    pool: int = 64

    def encryptor(self, secret_key: SecretKey | None) -> Encryptor | None:
        """The fast encryptor the plant side(s) use, or None for the reference path / plaintext."""
        if secret_key is None or not self.fast:
            return None
        worker = self.worker
        if worker is None:
            worker = workers.available_cores() >= 2
        return Encryptor(secret_key.public, worker=worker)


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


class PlantSide:
    """Encodes (and, with a key, encrypts) one arm's signals and decodes the controller's products (Dec+)."""

    def __init__(self, secret_key: SecretKey | None, gain: float, own_bounds: np.ndarray,
                 options: LoopOptions = LoopOptions(), hints: HintBook | None = None,
                 encryptor: Encryptor | None = None) -> None:
        self._secret_key = secret_key
        self.gain = gain
        self.own_bounds = np.asarray(own_bounds, dtype=float)
        self._own_gains = np.full(self.own_bounds.shape, float(gain))  # constant: computed once, not per step
        self._own_bits = integer_bound_bits(self._own_gains, self.own_bounds)
        self.options = options
        self.hints = hints if hints is not None else HintBook()
        self._slot = self.hints.new_slot()
        self._own_encryptor = encryptor is None
        self._encryptor = encryptor if encryptor is not None else options.encryptor(secret_key)
        self.rows = self.cols = np.zeros(0, dtype=int)
        self._phi_g_inv: list[mpz] = []  # g^(-r_e) for each encrypted entry of Φ
        self._phi_h_inv: list[mpz] = []  # h^(-r_e)
        self._native: NativeDecPlus | None = None  # the same Dec+ in C, where it was built
        self.full_decryptions = 0  # entries (or columns) the fast path could not take

    @property
    def encrypted(self) -> bool:
        return self._secret_key is not None

    def close(self) -> None:
        """Release what the fast path started (a randomness worker), if this side owns it."""
        if self._encryptor is not None and self._own_encryptor:
            self._encryptor.close()

    def top_up(self, target: int) -> int:
        """Prepare a little randomness for later steps (idle time, see Encryptor.top_up); returns the pool size."""
        return self._encryptor.top_up(target) if self._encryptor else 0

    def _encrypt(self, values: np.ndarray, gains: np.ndarray, bound: np.ndarray,
                 bits: np.ndarray) -> tuple[CipherArray, list]:
        """Enc with this side's fast encryptor (returning the hints h^-r) or the reference path (no hints);
        ``gains``, ``bound`` and ``bits`` (the magnitude bound) have the shape of ``values``."""
        pk = self._secret_key.public
        if self._encryptor is None:
            return elgamal.encrypt(pk, values, gains, bound=bound), []
        c1, c2, hints = self._encryptor.encrypt_elements(encode(values, gains, pk.group))
        return CipherArray._raw(pk.group, c1, c2, values.shape, gains, bits), hints

    def parameters(self, phi: np.ndarray, gain: float) -> tuple[Payload, np.ndarray]:
        """Φ for the controller side, as entries (all 88, or the non-zero ones when sparse) and their columns.

        Encrypted with the bound max |Φ|, so that the magnitudes stay hidden; the plant side keeps each entry's
        g^(-r) and h^(-r) for its fast Dec+.
        """
        phi = np.asarray(phi, dtype=float)
        mask = phi != 0 if self.options.sparse else np.ones(phi.shape, dtype=bool)
        self.rows, self.cols = (a.astype(int) for a in np.nonzero(mask))
        self._n_rows = phi.shape[0]
        self._cols = self.cols.tolist()
        self._by_entry = gatherer(self._cols)  # a per-column list, spread out to one item per entry
        self._row_sums = RowSums(self.rows, self._n_rows)
        self._first_entry = [-1] * phi.shape[1]  # each column's first entry (-1: no entry in it)
        for e, j in reversed(list(enumerate(self._cols))):
            self._first_entry[j] = e
        values = phi[self.rows, self.cols]
        if self._secret_key is None:
            return values, self.cols
        gains, bound = np.full(values.shape, float(gain)), np.full(values.shape, float(np.max(np.abs(phi))))
        enc, hints = self._encrypt(values, gains, bound, integer_bound_bits(gains, bound))
        if hints:
            self._phi_g_inv = batch_invert(enc.c1, enc.group.p)
            self._phi_h_inv = hints
            if NativeDecPlus.applies(enc.group):
                self._native = NativeDecPlus(enc.group, self._phi_g_inv, self._phi_h_inv)
        return enc, self.cols

    def send(self, own: np.ndarray) -> Payload:
        """One step's own signals, checked against their declared bounds, then encrypted (or passed as floats)."""
        over = np.flatnonzero(~(np.abs(own) <= self.own_bounds))
        if over.size:
            n = int(over[0])
            raise PlaintextOverflowError(
                f"signal '{OWN_NAMES[n]}' = {own[n]:.4g} exceeds its declared bound {self.own_bounds[n]:.4g}",
                "the loop went unstable or the scenario needs larger bounds",
            )
        if self._secret_key is None:
            return np.asarray(own, dtype=float)
        enc, hints = self._encrypt(np.asarray(own, dtype=float), self._own_gains, self.own_bounds, self._own_bits)
        if hints:
            self.hints.put(self._slot, enc.c1, hints)
        return enc

    def receive(self, products: Payload) -> np.ndarray:
        """ψ from the products of Φ's entries: Dec+ (each decoded with its own gain), summed row by row."""
        if self._secret_key is None:
            return np.bincount(self.rows, weights=np.asarray(products, dtype=float), minlength=self._n_rows)
        if self._native is not None and products.size == len(self._phi_h_inv):
            psi = self._native_receive(products)
            if psi is not None:
                return psi
        return self._row_sums(self.decrypt_products(products), products.gain, products.group)

    def decrypt_products(self, products: CipherArray) -> list[mpz]:
        """Dec of every product (elements of Z_p, not yet decoded): from the hints where the fast path has them,
        otherwise the reference decryption; both give exactly the same elements."""
        if self._phi_h_inv and products.size == len(self._phi_h_inv):
            return self._fast_elements(products)
        return self._secret_key.decrypt_elements(products.c1, products.c2)

    def _column_hints(self, column_c1: list[mpz | None], p: mpz) -> list[mpz | None]:
        """c1^-s of each column's ciphertext: its hint, or a full exponentiation where there is none (the other
        arm's column on a separate plant, the archive's, or altered)."""
        s, powmod, invert = self._secret_key.s, gmpy2.powmod, gmpy2.invert
        column_y = []
        for c in column_c1:
            y = None if c is None else self.hints.get(c)
            if y is None and c is not None:
                y = invert(powmod(c, s, p), p)
                self.full_decryptions += 1
            column_y.append(y)
        return column_y

    def _fast_elements(self, products: CipherArray) -> list[mpz]:
        """Dec of each product from the hints; exact: any entry whose c1 is not g^(r_e) times its column's c1
        (the column's c1 taken from its first entry) is decrypted on its own.

        Whole-list passes and C-level gathers rather than one loop with branches: at 128 bits the interpreter,
        not the arithmetic, is most of the cost."""
        p = products.group.p
        c1, c2 = products.c1, products.c2
        expected = [a * g % p for a, g in zip(c1, self._phi_g_inv)]  # c1 of Enc(ξ_col(e)) if e is untouched
        column_c1 = [expected[e] if e >= 0 else None for e in self._first_entry]
        column_y = self._column_hints(column_c1, p)
        # one reduction for two products: b h y is at most 3 moduli long, and one long division beats two short
        out = [b * h * y % p for b, h, y in zip(c2, self._phi_h_inv, self._by_entry(column_y))]
        reference = self._by_entry(column_c1)
        if expected != reference:  # one comparison of whole lists in the usual case
            for e in [e for e, (x, r) in enumerate(zip(expected, reference)) if x != r]:
                out[e] = self._decrypt_one(c1[e], c2[e])  # re-randomized or tampered: on its own
        return out

    def _decrypt_one(self, c1: mpz, c2: mpz) -> mpz:
        """The reference Dec of one product the hints cannot take, counted."""
        self.full_decryptions += 1
        return self._secret_key.decrypt_elements([c1], [c2])[0]

    def _native_receive(self, products: CipherArray) -> np.ndarray | None:
        """:meth:`receive` by :class:`NativeDecPlus`: the same check, the same fallbacks, the same ψ."""
        p, q = products.group.p, products.group.q
        c1, c2, g_inv = products.c1, products.c2, self._phi_g_inv
        column_c1 = [c1[e] * g_inv[e] % p if e >= 0 else None for e in self._first_entry]
        column_y = self._column_hints(column_c1, p)
        plan = self._row_sums.plan(products.gain)
        out = self._native(c1, c2, self._cols, column_c1, column_y, plan.order, plan.ends)
        if out is None:
            return None
        sums, mismatched = out
        for e in mismatched:  # re-randomized or tampered: decrypted on its own, added to its group exactly
            m = self._decrypt_one(c1[e], c2[e])
            sums[plan.group_of[e]] += m if m <= q else m - p
        return self._row_sums.finish(sums, plan)


def shared(own: Payload) -> Payload:
    """What an arm shares with the other arm's controller: its θ and τ̂e (ciphertexts, or floats)."""
    return own.take([OWN_THETA, OWN_TAU_EXT])  # CipherArray.take or ndarray.take: same result


class ControllerSide:
    """Holds Φ's entries (or their ciphertexts) and their columns, nothing else; returns the products."""

    def __init__(self, phi: Payload, cols: np.ndarray) -> None:
        self.phi = phi
        self.cols = np.asarray(cols, dtype=int)
        self._gather = XI_ORDER[self.cols].tolist()  # entry e's factor, as a position in [own; other]

    @staticmethod
    def assemble(own: Payload, other: Payload) -> Payload:
        """ξ (11) from an arm's own 9 entries and the other arm's [θ, τ̂e] (eq. (8)); works on either kind."""
        return _join(own, other)[XI_ORDER]

    def products(self, own: Payload, other: Payload) -> Payload:
        """f× of eq. (9): Enc(Φ_e) ⊗ Enc(ξ_col(e)) for every entry e (or Φ_e ξ_col(e) in plaintext).

        ξ_col(e) is gathered straight from [own; other]: ξ itself is never materialized."""
        return self.phi * _join(own, other).take(self._gather)


def _join(own: Payload, other: Payload) -> Payload:
    if isinstance(own, CipherArray):
        return elgamal.concatenate([own, other])
    return np.concatenate([own, other])



@dataclass(frozen=True)
class SignalBounds:
    """Declared physical bounds (public design data): every encrypted signal must stay within them, and the
    plaintext headroom of every product is computed from them."""

    theta: float = math.pi  # rad
    omega: float = 50.0  # rad/s
    tau_ext: float = 2.0  # N m
    friction: float = 0.5  # N m
    current: float = 20.0  # A

    def own(self, params: d.ControllerParameters) -> np.ndarray:
        """Bounds for a plant side's [e, ė, q, z, i, θ, ω, τ̂e, f].

        e = θ_other - θ_self is at most 2 θmax and ė at most 2 θmax / Ts; the observers' low-pass states are
        bounded by the bound on their input w = K̄ i + J̄ g ω + |f| (the filter's DC gain b / (1 - a) is 1).
        """
        w = params.K_nom * self.current + params.J_nom * params.g * self.omega + self.friction
        return np.array([2 * self.theta, 2 * self.theta / params.Ts, w, w, self.current,
                         self.theta, self.omega, self.tau_ext, self.friction])

    def to_dict(self) -> dict[str, float]:
        return asdict(self)
