"""The plant side (paper fig. 2): the only role that holds the secret key.

Each step it encodes and encrypts its own measurements and controller state, checked first against their
declared bounds, and runs Dec+ on the products the controller side returns. It alone may decrypt: the archive's
signals after a replay (:func:`decrypt_signals`), and the c1^(-s) hints of the archive's ciphertexts that let a
replay's Dec+ run without exponentiations (:meth:`PlantSide.prepare_hints`).

Without a key the same class runs the plaintext loop: Φ and ξ are then floats, the controller side returns the
products Φ_ij ξ_j and the plant side sums them row by row. The loops are therefore literally the same code in
both modes, which is what lets the encrypted run be compared with the plaintext one.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from gmpy2 import mpz

from encmc_cli.config import default, tunable
from encmc_cli.crypto import elgamal
from encmc_cli.crypto.elgamal import CipherArray, SecondComponents, first_invalid
from encmc_cli.crypto.encoding import RowSums, centred, integer_bound_bits
from encmc_cli.crypto.fast.decplus import HintBook, HintDecPlus
from encmc_cli.crypto.fast.pool import Encryptor
from encmc_cli.crypto.fast.steps import OwnEncryption, UsualDecPlus
from encmc_cli.crypto.fast.stored import StoredRandomness
from encmc_cli.crypto.secret import SecretKey, decrypt
from encmc_cli.errors import CiphertextError, KeyFileError, PlaintextOverflowError, SafeStop
from encmc_cli.infra import workers
from encmc_cli.memory.format import PIN_ROWS
from encmc_cli.memory.rows import RowSource
from encmc_cli.roles.controller import Payload
from encmc_cli.roles.layout import GATHER, OWN_NAMES, TAU_EXT_OTHER_B, THETA_OTHER_B
from encmc_cli.sim.bounds import SignalBounds
from encmc_cli.sim.design import PSI_NAMES, TAU_EXT_OTHER, THETA_OTHER


@dataclass(frozen=True)
class LoopOptions:
    """How the encrypted loop is run; none of it changes what is computed, only how fast and what is revealed.

    - ``fast``: the plant side's fast paths (fixed-base tables, pooled randomness, Dec+ from decryption hints,
      with a full decryption wherever a ciphertext is not the one expected).
    - ``sparse``: encrypt and multiply only Φ's non-zero entries. 2.5x less work, but the controller side then
      learns Φ's zero pattern (the structure of the controller, not its gains). Off by default.
    - ``shared_plant``: both arms' plant sides are one trusted computer (as on a bench with both motors on one
      PC) and share their decryption hints; otherwise each decrypts the other arm's columns in full.
    - ``worker``: a second process computes encryption randomness ahead (None: when there is a second core and
      no file, and, on the wall clock at a ``period``, only where the idle part of a period cannot make the
      period's randomness: :func:`make_encryptor`).
    - ``period``: the wall clock's sampling period where idle time prepares the randomness (set by
      :func:`~encmc_cli.loops.clock.realtime_options`), else None.
    - ``pool``: randomness triples to keep ready per plant side (filled in idle time in a real-time loop).
    - ``max_misses``: consecutive periods without a valid reply of a remote controller side (each one with zero
      current) after which the loop stops.
    - ``randomness``: a file of encryption randomness made ahead (``encmc randomness``,
      :mod:`encmc_cli.crypto.fast.stored`), taken before any is made here or by the worker.

    Plain data: nothing starts until :func:`make_encryptor` is called.
    """

    fast: bool = True
    sparse: bool = False
    shared_plant: bool = True
    worker: bool | None = None
    period: float | None = None
    pool: int = default("loops.pool")
    max_misses: int = default("net.max_misses")
    randomness: str | None = None


def make_encryptor(secret_key: SecretKey | None, options: LoopOptions) -> Encryptor | None:
    """The fast encryptor of the plant side(s) (starting its worker where asked), or None for the reference
    path and the plaintext loop. Whoever makes it closes it.

    By default (``options.worker`` None) the worker runs where there is a second core and no file of randomness
    made ahead (with a file it would only compete with the loop for the cores, and the file's thread). On the wall
    clock at a long ``options.period`` it is left to :func:`worker_where_needed`, once the plant sides exist."""
    if secret_key is None or not options.fast:
        return None
    stored = StoredRandomness(options.randomness, secret_key.public) if options.randomness is not None else None
    auto = stored is None and options.period is None and workers.available_cores() >= 2
    worker = options.worker if options.worker is not None else auto
    return Encryptor(secret_key.public, worker=worker, stored=stored)


def _period_needs(plants: list[PlantSide]) -> list[tuple[Encryptor, int]]:
    """Each fast encryptor of ``plants`` with the encryptions its plant sides make in one period."""
    needs: dict[int, list] = {}
    for plant in plants:
        if plant._encryptor is not None and plant._secret_key is not None:
            entry = needs.setdefault(id(plant._encryptor), [plant._encryptor, 0])
            entry[1] += period_encryptions([plant])
    return [(encryptor, count) for encryptor, count in needs.values()]


def worker_where_needed(plants: list[PlantSide], options: LoopOptions) -> None:
    """On the wall clock at a long period (``options.period``, the worker left to the default): start the worker
    of each fast encryptor of ``plants`` whose period's randomness would take more than ``loops.idle_share`` of
    the period to make in idle time, at the cost of a triple measured now. Six joints' 108 encryptions a period
    at 2048 bits do not fit a 20-ms period's idle share; one joint's 18 do, and a worker would then only compete
    with the loop for the cores."""
    if options.worker is not None or options.period is None or options.randomness is not None \
            or workers.available_cores() < 2:
        return
    for encryptor, count in _period_needs(plants):
        if count * encryptor.triple_seconds() > tunable("loops.idle_share") * options.period:
            encryptor.start_worker()


def period_encryptions(plants: list[PlantSide]) -> int:
    """The encryptions ``plants`` make in one period: one per own signal of each (eq. (8))."""
    return sum(plant.own_bounds.size for plant in plants)


def randomness_ahead(plants: list[PlantSide]) -> Callable[[], None] | None:
    """What a loop off the wall clock calls before each period: every fast encryptor of ``plants`` given the
    triples its plant sides' encryptions of one period need (one per own signal, eq. (8)), so that the period's
    step never makes randomness (a loop on the wall clock makes it in its idle time instead); None where no
    plant side encrypts on the fast path."""
    needs = _period_needs(plants)
    if not needs:
        return None
    pairs = [(encryptor.prepare, count) for encryptor, count in needs]

    def prepare() -> None:
        for ready, count in pairs:
            ready(count)
    return prepare


class PlantSide:
    """Encodes (and, with a key, encrypts) one arm's signals and decodes the controller's products (Dec+)."""

    def __init__(self, secret_key: SecretKey | None, gain: float, own_bounds: np.ndarray,
                 options: LoopOptions = LoopOptions(), hints: HintBook | None = None,
                 encryptor: Encryptor | None = None) -> None:
        self._secret_key = secret_key
        self._group = secret_key.public.group if secret_key is not None else None
        self.gain = gain
        self.own_bounds = np.ascontiguousarray(own_bounds, dtype=float)  # C-contiguous: the C send reads it
        self.psi_bounds = psi_bounds(self.own_bounds)
        self._own_gains = np.full(self.own_bounds.shape, float(gain))  # constant: computed once, not per step
        self._own_bits = integer_bound_bits(self._own_gains, self.own_bounds)
        self.options = options
        self.hints = hints if hints is not None else HintBook()
        self._slot = self.hints.new_slot()
        self._own_encryptor = encryptor is None
        self._encryptor = encryptor if encryptor is not None else make_encryptor(secret_key, options)
        self.rows = self.cols = np.zeros(0, dtype=int)
        self._n_rows = self._n_cols = 0
        self._row_sums: RowSums | None = None
        self.dec_plus: HintDecPlus | None = None  # Dec+ from hints, once Enc(Φ) was made on the fast path
        # what every reply of the controller side is checked against: Enc(Φ), prepared as the controller side
        # prepares it (so the honest products are computed here as there), and this side's last Enc(own)
        self._honest: elgamal.Multiplier | None = None
        self._sent: CipherArray | None = None
        self._column_index = np.zeros(0, dtype=np.int64)  # each used column of ξ as an index into [own; other]
        self._column_reach = 0  # how many entries [own; other] must have for it (the largest index + 1)
        # ``other``'s gains and magnitude bounds at the last step the reference accepted: the shortcut's plan is
        # for the products' metadata, which an ``other`` of other metadata would no longer imply
        self._other_metadata: tuple | None = None
        # the fast steps, chosen here and in parameters() (None: the reference path only)
        self._fast_send = (OwnEncryption(self._encryptor, self.hints, self._slot, self._group, self._own_gains,
                                         self._own_bits)
                           if self._encryptor is not None and secret_key is not None else None)
        self._fast_receive: UsualDecPlus | None = None

    @property
    def encrypted(self) -> bool:
        return self._secret_key is not None

    @property
    def full_decryptions(self) -> int:
        """Entries (or columns) the fast Dec+ could not take from hints and decrypted in full."""
        return self.dec_plus.full_decryptions if self.dec_plus is not None else 0

    def close(self) -> None:
        """Release what the fast path started (a randomness worker), if this side owns it."""
        if self._encryptor is not None and self._own_encryptor:
            self._encryptor.close()

    def top_up(self, target: int) -> int:
        """Prepare a little randomness for later steps (idle time, see Encryptor.top_up); returns the pool size."""
        return self._encryptor.top_up(target) if self._encryptor else 0

    def _encrypt(self, values: np.ndarray, gains: np.ndarray, bound: np.ndarray,
                 bits: np.ndarray) -> tuple[CipherArray, np.ndarray | None]:
        """Enc with this side's fast encryptor (returning the hints h^-r as a limb buffer) or the reference path
        (no hints); ``gains``, ``bound`` and ``bits`` (the magnitude bound) have the shape of ``values``."""
        pk = self._secret_key.public
        if self._encryptor is None:
            return elgamal.encrypt(pk, values, gains, bound=bound), None
        data, hints = self._encryptor.encrypt_values(values, gains)
        return CipherArray.from_limbs(pk.group, data, values.shape, gains, bits), hints

    def parameters(self, phi: np.ndarray, gain: float, bound: float | None = None,
                   paired: bool = False) -> tuple[Payload, np.ndarray]:
        """Φ for the controller side, as entries (all 88, or the non-zero ones when sparse) and their columns.

        Every entry is encrypted with one declared bound (``bound``, default the power of two at or above
        max |Φ|), so that the magnitudes stay hidden; on the fast path the plant side keeps each entry's g^(-r)
        and h^(-r) for its Dec+ from hints. ``paired`` (a replay of a retimed archive, whose steps hold two terms
        per signal): the entries of the θ_other and τ̂e_other columns come twice, the second time for the
        second terms (columns 11 and 12, see roles.layout), so that Dec+ sums each pair into the interpolation.
        """
        phi = np.asarray(phi, dtype=float)
        self._fast_receive = self.dec_plus = None  # a new Φ: chosen again below, with its Dec+
        mask = phi != 0 if self.options.sparse else np.ones(phi.shape, dtype=bool)
        rows, cols = (a.astype(int) for a in np.nonzero(mask))
        n_cols = phi.shape[1]
        if paired:
            again = np.isin(cols, (THETA_OTHER, TAU_EXT_OTHER))
            rows = np.r_[rows, rows[again]]
            cols = np.r_[cols, np.where(cols[again] == THETA_OTHER, THETA_OTHER_B, TAU_EXT_OTHER_B)]
            n_cols += 2
        self.rows, self.cols = rows, cols
        self._n_rows, self._n_cols = phi.shape[0], n_cols
        self._row_sums = RowSums(self.rows, self._n_rows)
        values = phi[self.rows, np.where(cols == THETA_OTHER_B, THETA_OTHER, np.where(cols == TAU_EXT_OTHER_B,
                                                                                      TAU_EXT_OTHER, cols))]
        if self._secret_key is None:
            return values, self.cols
        declared = SignalBounds(phi=bound).phi_bound(phi)
        gains, bounds = np.full(values.shape, float(gain)), np.full(values.shape, declared)
        enc, hints = self._encrypt(values, gains, bounds, integer_bound_bits(gains, bounds))
        self._honest = elgamal.Multiplier(enc, GATHER[self.cols])  # the controller side's gather (roles.controller)
        if hints is not None:
            self.dec_plus = HintDecPlus(enc.group, enc.data[:, 0], hints, self._row_sums, self.cols.tolist(),
                                        n_cols, self.hints, self._secret_key.decrypt_elements, _inverse_power(self._secret_key),
                                        _codes(enc, hints), enc.data[:, 1])
            self._column_index = np.ascontiguousarray(GATHER[self.dec_plus.used_columns], dtype=np.int64)
            self._column_reach = int(self._column_index.max(initial=-1)) + 1
            if enc.group.field.native is not None:  # the usual step in one C call
                self._fast_receive = UsualDecPlus(self.dec_plus, self._group)
        return enc, self.cols

    def send(self, own: np.ndarray) -> Payload:
        """One step's own signals, checked against their declared bounds, then encrypted (or passed as floats)."""
        if self._fast_send is not None:
            enc = self._fast_send.try_send(own, self.own_bounds)
            if enc is not None:
                self._sent = enc
                return enc
        _check_bounds(own, self.own_bounds, OWN_NAMES)
        if self._secret_key is None:
            return np.asarray(own, dtype=float)
        enc, hints = self._encrypt(np.asarray(own, dtype=float), self._own_gains, self.own_bounds, self._own_bits)
        if hints is not None:
            self.hints.put(self._slot, enc.data[:, 0], hints)
        self._sent = enc
        return enc

    def receive(self, products: Payload, other: Payload | None) -> np.ndarray:
        """ψ from the products of Φ's entries: Dec+ (eq. (10), each decoded with its own gain), summed row by row,
        and checked before anything uses it. ``other`` is what the controller side received besides this side's
        last send (the other arm's θ and τ̂e, or the archive's row), as it was sent.

        The plant side is the actuator's last line of defence, so nothing from the controller side is taken on
        trust: the products must be exactly Enc(Φ) ⊗ Enc(ξ) of this step (:meth:`_check_honest`: a deviating
        controller side, one that re-randomizes, and an old or replayed reply are all refused at the first such
        step, before any row of ψ is used, whatever the data); then any ψ outside its declared bound (the
        commanded current included) stops the loop with :class:`SafeStop` too. Before the comparison, the cheap
        diagnoses of malformed replies: components outside 1..p-1, invalid gains or magnitude bounds.
        """
        if self._secret_key is None:
            psi = np.bincount(self.rows, weights=np.asarray(products, dtype=float), minlength=self._n_rows)
        else:
            fast = self._fast_receive
            if fast is not None and fast.dec_plus is self.dec_plus:  # the same ψ, in one C call
                columns = self._sent_columns(other)
                if columns is not None:
                    psi = fast.try_receive(products, self.psi_bounds, columns)
                    if psi is not None:
                        return psi
            psi = self._dec_plus_checked(products, other)
        _check_bounds(psi, self.psi_bounds, PSI_NAMES)
        return psi

    def _sent_columns(self, other: object) -> np.ndarray | None:
        """The ciphertexts sent this step in each used column of ξ ((used, 2, limbs), the fast Dec+'s order), from
        this side's last send and ``other``; None where they are not of the usual kind (the reference decides)."""
        sent = self._sent
        if sent is None or type(other) is not CipherArray:
            return None
        mine, theirs = sent.data, other.data
        if not (len(other.shape) == 1 and theirs.dtype == mine.dtype and theirs.shape[1:] == mine.shape[1:]
                and 0 < self._column_reach <= len(mine) + len(theirs)):
            return None
        kept = self._other_metadata
        if kept is None or _metadata(other) != kept:
            return None
        # take() along the rows, not fancy indexing: a third of its time on arrays this small, twice a period
        return np.concatenate((mine, theirs)).take(self._column_index, axis=0)

    def _check_honest(self, products: SecondComponents, other: object) -> CipherArray:
        """The products of this step, whole, if ``products`` are exactly the second components of Enc(Φ) ⊗ Enc(ξ) of
        this step (else SafeStop): ξ gathered from this side's last send and ``other`` as the controller side
        gathers it, the products computed here as it computes them, and the c2 it sent compared with theirs in
        full (every entry, the gains and the magnitude bounds). Each product's c1 is this side's own (c1(Enc(Φ_e))
        times the column's c1 as sent): the controller side sends none, so the honest products are these.

        Why ciphertexts and not decoded values within the quantization: a comparison of plaintexts lets a
        controller side that sends Enc(guess) learn whether its guess was right (whether a signal is exactly at
        rest, say), a safe stop or none telling it; a comparison of ciphertexts fails exactly where the controller
        side deviated, which it knows already, so the outcome tells it nothing of Φ or ξ. ξ's ciphertexts are
        fresh every step, which binds each reply to its step: an old reply fails as any other deviation does."""
        sent, honest = self._sent, self._honest
        if sent is None or honest is None or type(other) is not CipherArray:
            raise SafeStop("xi", "this step's Enc(ξ) is not known to the plant side, so the controller side's "
                                 "products cannot be checked")
        try:
            expected = honest.times(elgamal.concatenate([sent, other]))
        except (ArithmeticError, ValueError, CiphertextError, PlaintextOverflowError):
            raise SafeStop("xi", "this step's Enc(ξ) does not fit Enc(Φ), so the controller side's products "
                                 "cannot be checked") from None
        if not (products.data.shape == expected.data.shape[:1] + expected.data.shape[2:]
                and np.array_equal(expected.data[:, 1], products.data)
                and np.array_equal(expected.gain, products.gain)
                and np.array_equal(expected.magnitude_bits, products.magnitude_bits)):
            raise SafeStop("products", DEVIATED)
        self._other_metadata = _metadata(other)
        return expected

    def _dec_plus_checked(self, products: SecondComponents, other: object) -> np.ndarray:
        """Dec+ with every check; whatever goes wrong with what came from outside is a SafeStop, never a crash."""
        group = self._secret_key.public.group  # this side's own group: never the one the products claim
        field = group.field
        if type(products) is not SecondComponents:
            raise SafeStop("products", "the controller side's reply is not the second components of products")
        data = products.data
        if (type(data) is not np.ndarray or data.ndim != 2 or not len(data) or data.shape[1] != field.n
                or data.dtype != np.uint64 or getattr(products.group, "p", None) != group.p):
            raise SafeStop("products", "the products are not ciphertexts of this plant side's key")
        if field.first_outside(data) >= 0:
            raise SafeStop("products", "a product's component is outside 1..p-1 (not a ciphertext)")
        gains, claimed = products.gain, products.magnitude_bits
        if not (type(gains) is np.ndarray and type(claimed) is np.ndarray and gains.dtype.kind == claimed.dtype.kind
                == "f" and gains.shape == claimed.shape == products.shape and gains.size == len(data)):
            raise SafeStop("products", "the products' gains or magnitude bounds are invalid")
        # reductions by method, not by np.max's wrapper: this runs every step; NaN fails every comparison
        bits = float(claimed.max())
        if not (0 <= bits < group.log2_q and 0 < gains.min() and gains.max() < math.inf):
            raise SafeStop("products", "the products' gains or magnitude bounds are invalid")
        whole = self._check_honest(products, other)
        # from here on the products are the honest ones: what still fails is in ξ (an archive's row beyond its
        # declared magnitude, say), not the controller side's doing ("xi": SafeStop.cause "signal")
        # the largest |row sum| that entries within their magnitude bounds can give
        limit = (1 << math.ceil(bits)) * self._n_cols
        try:
            if self.dec_plus is not None and self.dec_plus.covers(whole):
                return self.dec_plus(whole, limit)
            if first_invalid(group, whole.c1, whole.c2) is not None:
                raise CiphertextError("a product is not a ciphertext of the quadratic-residue subgroup",
                                      "the controller side's products were altered")
            return self._row_sums(self._secret_key.decrypt_elements(whole.c1, whole.c2), gains, group, limit)
        except (CiphertextError, PlaintextOverflowError) as exc:
            raise SafeStop("xi", exc.what) from None
        except (ArithmeticError, ValueError) as exc:  # e.g. a decoded sum that does not fit a float
            raise SafeStop("xi", f"the products cannot be decoded ({type(exc).__name__})") from None

    def decrypt_products(self, products: CipherArray) -> list[mpz]:
        """Dec of every product (elements of Z_p, not yet decoded): from the hints where the fast path has them,
        otherwise the reference decryption; both give exactly the same elements."""
        if self.dec_plus is not None and self.dec_plus.covers(products):
            return self.dec_plus.elements(products)
        return self._secret_key.decrypt_elements(products.c1, products.c2)

    def new_hint_slot(self) -> int:
        """A slot of this side's hint book for ciphertexts it did not make (a replay's archive rows)."""
        return self.hints.new_slot()

    def prepare_hints(self, slot: int, c1: list[mpz]) -> None:
        """c1^(-s) of ciphertexts this side did not make, added to ``slot``: the plant side's privilege (it holds
        s), so that Dec+ needs no exponentiation in the step that meets them."""
        if c1:
            field = self._secret_key.public.group.field
            self.hints.add(slot, field.from_ints(c1), field.from_ints(self._secret_key.inverse_powers(c1)))


#: What a safe stop says of products that are not Enc(Φ) ⊗ Enc(ξ) of this step.
DEVIATED = ("the controller side's products are not Enc(Φ) ⊗ Enc(ξ) of this step (it deviated from the protocol, "
            "or an old reply was replayed)")


def _inverse_power(secret_key: SecretKey) -> Callable[[mpz], mpz]:
    """c1 -> c1^(-s) of one ciphertext without a hint, holding the key alone: a bound method of the plant side
    would make a reference cycle of it and its Dec+, which left an unused plant side (and its randomness worker)
    alive until a garbage collection, rather than gone with its last reference."""
    return lambda c1: secret_key.inverse_powers([c1])[0]


def _metadata(enc: CipherArray) -> tuple:
    """An array's gains and magnitude bounds, exactly (types, shapes and bytes), to tell whether two are the same."""
    gain, bits = enc.gain, enc.magnitude_bits
    if type(gain) is not np.ndarray or type(bits) is not np.ndarray:
        return None  # not the loop's kind: the shortcut is for arrays only
    return gain.dtype.str, gain.shape, gain.tobytes(), bits.dtype.str, bits.shape, bits.tobytes()


def _codes(enc: CipherArray, hints: np.ndarray) -> np.ndarray | None:
    """Each entry's plaintext integer (eq. (1)'s, centred) from its c2 and hint h^-r: what the fast check of the
    products compares their decryptions with (:meth:`HintDecPlus.usual_psi`); None where one does not fit int64."""
    field = enc.group.field
    codes = centred(field.to_ints(field.mul(field.to_mont(np.ascontiguousarray(enc.data[:, 1])), hints)), enc.group)
    if any(abs(c) >= 1 << 63 for c in codes):
        return None
    return np.array([int(c) for c in codes], dtype=np.int64)


def psi_bounds(own_bounds: np.ndarray) -> np.ndarray:
    """Declared bounds for ψ = [x_next (5), τ̂d, τ̂e, i] from a plant side's bounds on [x, θ, ω, τ̂e, f]: the
    state as sent next step, τ̂e and the current as declared, and τ̂d = c q + d w - J̄ g ω within 3 w (the
    Tustin low-pass's c and d are below 1, and J̄ g |ω| is part of w's bound)."""
    own = np.asarray(own_bounds, dtype=float)
    return np.r_[own[:5], 3 * own[2], own[7], own[4]]


def _check_bounds(values: np.ndarray, bounds: np.ndarray, names: tuple[str, ...]) -> None:
    """SafeStop at the first value outside its bound (NaN included)."""
    within = np.abs(values) <= bounds
    if not within.all():
        n = int(np.flatnonzero(~within)[0])
        raise SafeStop(names[n], f"signal '{names[n]}' = {values[n]:.4g} exceeds its declared bound {bounds[n]:.4g}",
                       float(values[n]), float(bounds[n]))


def require_matching_key(archive: RowSource, secret_key: SecretKey) -> None:
    """Refuse a secret key whose fingerprint is not the archive's, before anything is decrypted."""
    if secret_key.public.fingerprint != archive.public_key.fingerprint:
        raise KeyFileError(
            f"the key (fingerprint {secret_key.public.fingerprint[:16]}…) is not the archive's "
            f"({archive.public_key.fingerprint[:16]}…)",
            "use the secret key the archive was recorded with",
        )


def decrypt_signals(archive: RowSource, secret_key: SecretKey) -> dict[str, np.ndarray]:
    """{"t": ..., signal: values} for every stored signal, decrypted chunk by chunk (eq. (2), each signal with its
    own total gain, so the values are in SI units after any scaling; a retimed signal's two terms summed)."""
    require_matching_key(archive, secret_key)
    out: dict[str, np.ndarray] = {"t": np.arange(archive.steps) * float(archive.session["Ts"])}
    parts: dict[str, list[np.ndarray]] = {name: [] for name in archive.signals}
    # a verified archive is read pinned to what was verified; Dec (secret.decrypt) refuses non-members either way
    for _, block in archive.blocks():
        values: dict[str, np.ndarray] = {}
        for key, name, _ in archive.streams:  # a retimed signal's value is the sum of its two terms (Dec+)
            term = decrypt(secret_key, archive.cipher_array(name, *block[key]))
            values[name] = values[name] + term if name in values else term
        for name, value in values.items():
            parts[name].append(value)
    for name, values in parts.items():
        out[name] = np.concatenate(values) if values else np.zeros(0)
    return out


def start_pose(archive: RowSource, secret_key: SecretKey, names: list[str], counts: list[int],
               bound: float) -> np.ndarray:
    """Where the replayed motion begins: the first step's θ_l of each joint (signals ``names``), decrypted from the
    archive's first block only (a retimed signal's two terms summed) and rounded to the joint's encoder
    ``counts`` per revolution, as the follower's encoder would read it (so that a recording's rest at 0, which
    decodes within a few 1/γ of 0, is 0 exactly)."""
    require_matching_key(archive, secret_key)
    _, block = next(iter(archive.blocks(PIN_ROWS)))  # one small block: the first row is all it needs
    pose = np.zeros(len(names))
    streams = {name: [key for key, signal, _ in archive.streams if signal == name] for name in names}
    for n, name in enumerate(names):
        for key in streams[name]:
            c1, c2 = block[key]
            pose[n] += float(decrypt(secret_key, archive.cipher_array(name, c1[:1], c2[:1]))[0])
    return encoder_pose(pose, names, counts, bound)


def encoder_pose(pose: np.ndarray, names: list[str], counts: list[int], bound: float) -> np.ndarray:
    """A decrypted first pose, checked against its declared bound (|θ| <= bounds.theta) before anything uses it
    and rounded to each joint's encoder ``counts`` per revolution (:func:`start_pose`)."""
    pose = np.asarray(pose, dtype=float)
    _check_bounds(pose, np.full(len(pose), float(bound)), tuple(names))
    steps = np.array([2 * math.pi / c if c > 0 else 0.0 for c in counts])
    return np.where(steps > 0, np.round(pose / np.where(steps > 0, steps, 1)) * steps, pose)


def decrypt_scalings(archive: RowSource, secret_key: SecretKey) -> dict[str, float]:
    """The total spatial scaling α per signal ({"theta": α_x, "tau_ext": α_y}): the product of every scaling's
    Enc(α) in the archive's history, decrypted (the memory stores α encrypted only; the plant side may read it)."""
    require_matching_key(archive, secret_key)
    group = archive.public_key.group
    total = {name: 1.0 for name in archive.signals}
    for index, entry in enumerate(archive.history):
        if entry.get("operation") != "scale":
            continue
        stored = archive.history_ciphertexts(index)
        gain, bound = float(entry["gain_alpha"]), float(entry["alpha_bound"])
        for name in total:
            c1, c2 = stored[f"alpha_{name}"]
            bits = integer_bound_bits(np.array([gain]), np.array([bound]))
            total[name] *= float(decrypt(secret_key, CipherArray(group, c1, c2, (1,), gain, bits))[0])
    return total
