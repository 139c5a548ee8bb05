"""CKKS over Microsoft SEAL (through TenSEAL's ``sealapi``): the public side — parameters, the public key with its
evaluation keys, encryption of packed real vectors, and the evaluations the roles and the keyless edits need.
The secret key (a seed) and decryption are in :mod:`encmc_cli.crypto.lattice.secret`, which the controller side
and the memory never load.

Nothing of the lattice arithmetic is written here: SEAL does it (``tenseal.sealapi`` is SEAL's own API). This
module holds what encmc adds around it:

- **A secret key is a 64-byte seed.** The key generator runs on a context whose random generator is seeded with
  it (Blake2xb), so the seed gives back the same secret key, public key and evaluation keys; the key file stores
  the seed only (a SEAL secret key is 270 KB). Encryptions run on a second context with the system's randomness:
  the seeded generator never makes an encryption's randomness.
- **The public key** carries the public encryption key and the evaluation keys (relinearization and the
  rotations :data:`ROTATIONS`): public material, which the controller side and the memory receive. Its
  fingerprint is SHA-256 over the parameters, the primes and every part of that material.
- **Decryption floods** (:meth:`~encmc_cli.crypto.lattice.secret.LatticeSecretKey.decrypt`): a CKKS decryption is the value plus the
  ciphertext's noise, and decryptions an adversary observes next to their ciphertexts give away the secret key
  (Li and Micciancio, EUROCRYPT 2021). Every decryption adds Gaussian noise of ``flooding`` (relative to the
  scale's precision) before the value leaves this module; docs/guide/security.md says what it costs and why the
  plant side's other rules (it decrypts only ciphertexts it computed itself) matter as much.
- SEAL's objects serialize to files only (``save(path)``), so bytes go through a private temporary folder in
  memory (/dev/shm where there is one); a secret key is never serialized at all.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from encmc_cli.crypto.lattice.params import ParameterSet, check_primes
from encmc_cli.errors import CiphertextError, EncmcError, KeyFileError

SCHEME = "ckks"
SEED_BYTES = 64
#: Rotations the evaluation keys hold: every power of two up to half the slots, both ways (SEAL composes any other
#: rotation from them, as few as its signed binary digits): sums over blocks of up to 16 slots, filters over time,
#: and the slot-to-slot moves of a packed archive's edits in time (memory/packed_maps.py).
ROTATIONS: tuple[int, ...] = tuple(sign * (1 << k) for k in range(12) for sign in (1, -1))


def sealapi() -> Any:
    try:
        from tenseal import sealapi
    except ImportError:  # pragma: no cover - the project's dependencies install it
        raise EncmcError("the lattice scheme needs the package tenseal, which is not installed",
                         "install encmc with its dependencies (pip install -e .)") from None
    return sealapi


def _scratch() -> str:
    """A folder for SEAL's file-only serialization: in memory where the machine has /dev/shm."""
    return "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else tempfile.gettempdir()


def to_bytes(obj: Any) -> bytes:
    """A SEAL object's serialization (its own compressed format)."""
    with tempfile.TemporaryDirectory(dir=_scratch()) as folder:  # mode 0700: nobody else reads it meanwhile
        path = os.path.join(folder, "o")
        obj.save(path)
        return Path(path).read_bytes()


def _from_bytes(obj: Any, context: Any, data: bytes, what: str) -> Any:
    with tempfile.TemporaryDirectory(dir=_scratch()) as folder:
        path = os.path.join(folder, "o")
        Path(path).write_bytes(data)
        try:
            obj.load(context, path)
        except (ValueError, RuntimeError, OSError, TypeError) as exc:
            raise CiphertextError(f"{what} is not valid for this key ({str(exc)[:120]})",
                                  "check that it was made with this key") from None
    return obj


def galois_element(step: int, degree: int) -> int:
    """SEAL's Galois element of a rotation by ``step`` slots (GaloisTool::get_elt_from_step)."""
    half = degree // 2
    exponent = half - abs(step) if step < 0 else step
    return pow(3, exponent, 2 * degree)


def encryption_parameters(params: ParameterSet, primes: list[int], seed: bytes | None = None) -> Any:
    sa = sealapi()
    parms = sa.EncryptionParameters(sa.SCHEME_TYPE.CKKS)
    parms.set_poly_modulus_degree(params.poly_degree)
    moduli = [sa.Modulus(p) for p in primes]
    parms.set_coeff_modulus(moduli)
    if seed is not None:
        parms.set_random_generator(sa.Blake2xbPRNGFactory(np.frombuffer(seed, dtype="<u8").tolist()))
    return parms


def seal_context(parms: Any) -> Any:
    sa = sealapi()
    context = sa.SEALContext(parms, True, sa.SEC_LEVEL_TYPE.TC128)  # SEAL's own check of the standard's bound
    if not context.parameters_set():
        raise KeyFileError(f"SEAL refuses the lattice parameters ({context.parameters_error_message()})",
                           "make a new key with 'encmc keygen --scheme lattice'")
    return context


def primes_for(params: ParameterSet) -> list[int]:
    """The chain's primes as SEAL chooses them for the set (the largest of each size ≡ 1 mod 2N)."""
    sa = sealapi()
    return [m.value() for m in sa.CoeffModulus.Create(params.poly_degree, list(params.coeff_bits))]


def ciphertext_coefficients(params: ParameterSet, primes: list[int], data: bytes, count: int
                            ) -> tuple[list[int], list[int]]:
    """The first ``count`` coefficients of a serialized ciphertext's two polynomials modulo the chain's first
    prime (as stored: NTT form), with the parameters only, no key: what the memory holds, to be drawn beside
    ElGamal's (c1, c2) (results.Result.panels)."""
    sa = sealapi()
    ct = _from_bytes(sa.Ciphertext(), keyless_context(params, primes), bytes(data), "a ciphertext")
    flat = ct.dyn_array()  # polynomial by polynomial, prime by prime, coefficient by coefficient
    second = ct.coeff_modulus_size() * ct.poly_modulus_degree()  # polynomial 1's first coefficient, first prime
    count = min(count, ct.poly_modulus_degree())
    return [int(flat.at(k)) for k in range(count)], [int(flat.at(second + k)) for k in range(count)]


def keyless_context(params: ParameterSet, primes: list[int]) -> Any:
    """A SEAL context of the parameters and primes alone (no key of any kind): what reads ciphertexts' shapes."""
    return seal_context(encryption_parameters(params, primes))


def ciphertext_shape(context: Any, data: bytes) -> tuple[int, int]:
    """(polynomials, level) of a serialized ciphertext under ``context`` (:func:`keyless_context`); CiphertextError
    for bytes SEAL does not load as a ciphertext of these parameters (SEAL's load checks every coefficient against
    its prime, and the parameters' id against the context's chain)."""
    sa = sealapi()
    ct = _from_bytes(sa.Ciphertext(), context, bytes(data), "a ciphertext")
    info = context.get_context_data(ct.parms_id())
    if info is None:  # pragma: no cover - SEAL's load already refuses a parameters' id not in the chain
        raise CiphertextError("a ciphertext is not of these parameters", "check the key")
    return int(ct.size()), int(info.chain_index())


class LatticeEvaluator:
    """What evaluates CKKS ciphertexts without any secret and without the public encryption key: the parameters
    and the relinearization keys. The controller service holds only this (a step's one product needs no more);
    :class:`LatticePublicKey` adds the encryption key and the rotation keys."""

    scheme = SCHEME

    def __init__(self, params: ParameterSet, primes: list[int], relin_keys: bytes) -> None:
        params.check()
        check_primes(params, primes)
        sa = sealapi()
        self.params, self.primes = params, list(primes)
        self.context = seal_context(encryption_parameters(params, primes))
        self._relin = _from_bytes(sa.RelinKeys(), self.context, relin_keys, "the relinearization keys")
        self.evaluator = sa.Evaluator(self.context)

    @property
    def slots(self) -> int:
        return self.params.slots

    @property
    def scale(self) -> float:
        return float(2 ** self.params.scale_bits)

    def parms_at(self, level: int) -> Any:
        """The parameters' id at ``level`` (0 to the set's levels): a ciphertext there allows ``level`` products,
        and costs less the lower it is."""
        data = self.context.first_context_data()
        while data is not None and data.chain_index() > level:
            data = data.next_context_data()
        if data is None or data.chain_index() != level or level < 0:
            raise ValueError(f"level {level} is not within 0 to {self.params.levels}")
        return data.parms_id()

    # --- the evaluations: no secret --------------------------------------------------------------------------

    def level(self, ct: Any) -> int:
        """Products left to ``ct`` (0: none; a further product is refused)."""
        data = self.context.get_context_data(ct.parms_id())
        if data is None:
            raise CiphertextError("a ciphertext is not of this key's parameters", "check the key")
        return int(data.chain_index())

    def _need_level(self, ct: Any, what: str) -> None:
        if self.level(ct) < 1:
            raise CiphertextError(f"{what}: the ciphertext has no product left (its modulus chain is used up)",
                                  "apply fewer products to it, or encrypt it again (the plant side)")

    def _aligned(self, a: Any, b: Any) -> tuple[Any, Any]:
        """``a`` and ``b`` at the same level (the deeper one's) and the same scale (rescaling by primes that are
        not exactly the scale leaves them apart by parts in 10^5); neither argument is changed."""
        la, lb = self.level(a), self.level(b)
        if la > lb:
            a = self._switched(a, b.parms_id())
        elif lb > la:
            b = self._switched(b, a.parms_id())
        if b.scale != a.scale:
            b = self._switched(b, b.parms_id())
            b.scale = a.scale
        return a, b

    def _switched(self, ct: Any, parms_id: Any) -> Any:
        """A copy of ``ct`` at the level ``parms_id`` (its own: a plain copy)."""
        sa = sealapi()
        out = sa.Ciphertext()
        if list(parms_id) == list(ct.parms_id()):
            self.evaluator.negate(ct, out)
            self.evaluator.negate_inplace(out)
        else:
            self.evaluator.mod_switch_to(ct, parms_id, out)
        return out

    def at_level(self, ct: Any, level: int) -> Any:
        """A copy of ``ct`` at ``level``, at most its own (a modulus switch: the same value, fewer products left)."""
        if level > self.level(ct):
            raise ValueError(f"a ciphertext at level {self.level(ct)} cannot be raised to {level}")
        return self._switched(ct, self.parms_at(level))

    def relinearize(self, ct: Any) -> Any:
        """``ct`` with two polynomials (a key switch): the same value, and less noise where its decryption is
        observed than the three-polynomial product gives (whose rescaling error is multiplied by s²)."""
        sa = sealapi()
        out = sa.Ciphertext()
        self.evaluator.relinearize(ct, self._relin, out)
        return out

    def copy(self, ct: Any) -> Any:
        """A ciphertext equal to ``ct`` that shares nothing with it (what crosses a role's boundary: the receiver
        may change its copy, never the sender's)."""
        return self._switched(ct, ct.parms_id())

    def add(self, a: Any, b: Any) -> Any:
        """Enc(x + y) of Enc(x) and Enc(y) (slot by slot)."""
        sa = sealapi()
        a, b = self._aligned(a, b)
        out = sa.Ciphertext()
        self.evaluator.add(a, b, out)
        return out

    def multiply(self, a: Any, b: Any, relinearize: bool = True) -> Any:
        """Enc(x · y) slot by slot of two ciphertexts: multiply, relinearize, rescale (one level). Without
        ``relinearize`` the product keeps three polynomials: a quarter of the time (the key switch is most of it),
        and the secret key still decrypts it, but it takes no further product (the controller's one product of a
        step, which the plant side decrypts)."""
        sa = sealapi()
        self._need_level(a, "a product of ciphertexts")
        self._need_level(b, "a product of ciphertexts")
        if a.size() != 2 or b.size() != 2:
            raise CiphertextError("a product of ciphertexts needs relinearized operands (two polynomials)",
                                  "relinearize the earlier product")
        a, b = self._aligned(a, b)
        out = sa.Ciphertext()
        self.evaluator.multiply(a, b, out)
        if relinearize:
            self.evaluator.relinearize_inplace(out, self._relin)
        self.evaluator.rescale_to_next_inplace(out)
        out.scale = self.scale  # within parts in 10^5 of it: said exactly, so that sums of such products align
        return out

    def tensor_relinearized(self, a: Any, b: Any) -> Any:
        """The product of two ciphertexts of one level and scale, relinearized, not yet rescaled: what
        :meth:`multiply` rescales. The key switch acts on the product's third polynomial alone, a1·b1, so where b is
        Enc(0) + m this is the one of Enc(0) plus a0·m, a1·m, exactly (:meth:`finish_product`)."""
        sa = sealapi()
        self._need_level(a, "a product of ciphertexts")
        out = sa.Ciphertext()
        self.evaluator.multiply(a, b, out)
        self.evaluator.relinearize_inplace(out, self._relin)
        return out

    def plus_plain(self, ct: Any, plain: Any) -> Any:
        """``ct`` + m of a plaintext at its level and scale (Enc(0) + m is Enc(m): what encryption does)."""
        sa = sealapi()
        out = sa.Ciphertext()
        self.evaluator.add_plain(ct, plain, out)
        return out

    def finish_product(self, zero_product: Any, a: Any, plain: Any) -> Any:
        """``multiply(a, z + m)`` from ``zero_product`` = :meth:`tensor_relinearized` (a, z) and the plaintext m,
        coefficient for coefficient the same ciphertext (the arithmetic is exact modulo the primes): the product
        of a step whose Enc(0) was made ahead costs a product with a plaintext and a rescale."""
        sa = sealapi()
        out = sa.Ciphertext()
        if plain.is_zero():  # a0·0, a1·0: SEAL refuses to make the all-zero ("transparent") term itself
            self.evaluator.rescale_to_next(zero_product, out)
        else:
            self.evaluator.multiply_plain(a, plain, out)
            self.evaluator.add_inplace(out, zero_product)
            self.evaluator.rescale_to_next_inplace(out)
        out.scale = self.scale  # as multiply says it
        return out

    def rescale(self, a: Any, scale: float) -> Any:
        """``a`` (a sum of :meth:`multiply_plain_unrescaled` products) rescaled to the next level, at ``scale``
        (its operands' own, which the rescale gives back exactly)."""
        sa = sealapi()
        out = sa.Ciphertext()
        self.evaluator.rescale_to_next(a, out)
        out.scale = float(scale)  # the exact quotient, said without the division's last bit of rounding
        return out

    def same(self, a: Any, b: Any) -> bool:
        """Whether ``a`` and ``b`` are the same ciphertext, every coefficient (and level, scale and form): their
        serializations compared (SEAL's Python binding gives no view of its buffers)."""
        try:
            if a.size() != b.size() or list(a.parms_id()) != list(b.parms_id()) or a.scale != b.scale:
                return False
            return to_bytes(a) == to_bytes(b)
        except (AttributeError, TypeError, RuntimeError):  # not a SEAL ciphertext
            return False

    # --- serialization --------------------------------------------------------------------------------------

    def ciphertext_bytes(self, ct: Any) -> bytes:
        return to_bytes(ct)

    def ciphertext_from_bytes(self, data: bytes, sizes: tuple[int, ...] = (2,)) -> Any:
        """A ciphertext of this key's parameters from its bytes, of ``sizes`` polynomials (CiphertextError for
        anything else)."""
        sa = sealapi()
        ct = _from_bytes(sa.Ciphertext(), self.context, bytes(data), "a ciphertext")
        if ct.size() not in sizes:
            raise CiphertextError(f"a ciphertext has {ct.size()} polynomials (expected "
                                  f"{' or '.join(map(str, sizes))})", "check that it was made with this key")
        self.level(ct)
        return ct


class LatticePublicKey(LatticeEvaluator):
    """A CKKS public key: the parameters, the encryption key and the evaluation keys (public material).

    ``encrypt`` packs a real vector of up to ``slots`` values; the evaluations (:meth:`multiply`,
    :meth:`multiply_plain`, :meth:`add`, :meth:`rotate`, :meth:`block_sums`) need no secret."""

    def __init__(self, params: ParameterSet, primes: list[int], public_key: bytes, relin_keys: bytes,
                 galois_keys: bytes) -> None:
        super().__init__(params, primes, relin_keys)
        sa = sealapi()
        self.material = {"public_key": public_key, "relin_keys": relin_keys, "galois_keys": galois_keys}
        self._public = _from_bytes(sa.PublicKey(), self.context, public_key, "the public key")
        self._galois = _from_bytes(sa.GaloisKeys(), self.context, galois_keys, "the rotation keys")
        self.encoder = sa.CKKSEncoder(self.context)
        self._encryptor = sa.Encryptor(self.context, self._public)
        # every part of the public material: a public file with another key's evaluation keys is another key
        self.fingerprint = hashlib.sha256(json.dumps({"scheme": SCHEME, "parameters": params.name,
                                                      "primes": [hex(p) for p in primes]}).encode()
                                          + b"".join(hashlib.sha256(part).digest()
                                                     for part in (public_key, relin_keys, galois_keys))
                                          ).hexdigest()[:32]

    # --- encoding and encryption ---------------------------------------------------------------------------

    def encode(self, values: np.ndarray, like: Any | None = None, level: int | None = None) -> Any:
        """A plaintext of ``values`` (the slots beyond them zero) at the scale: at ``like``'s level, else at
        ``level`` (products it allows), else at the top."""
        sa = sealapi()
        x = self._checked(values).tolist()  # only the values: SEAL pads with zeros (a list of all slots costs more)
        plain = sa.Plaintext()
        if like is not None:
            self.encoder.encode(x, like.parms_id(), self.scale, plain)
        elif level is not None:
            self.encoder.encode(x, self.parms_at(level), self.scale, plain)
        else:
            self.encoder.encode(x, self.scale, plain)
        return plain

    def _checked(self, values: np.ndarray) -> np.ndarray:
        x = np.asarray(values, dtype=float).reshape(-1)
        if len(x) > self.slots:
            raise ValueError(f"{len(x)} values do not fit a ciphertext's {self.slots} slots")
        if not np.all(np.isfinite(x)):
            raise ValueError("a value to encrypt is not finite")
        if len(x) and float(np.max(np.abs(x))) >= self.params.magnitude_bound:
            raise ValueError(f"a value of magnitude {float(np.max(np.abs(x))):.3g} does not fit the scheme's "
                             f"bound {self.params.magnitude_bound:.3g}")
        return x

    def encrypt(self, values: np.ndarray, level: int | None = None) -> Any:
        """Enc(values) under the public key, packed from slot 0 (the rest zero), at ``level`` (default: the top;
        a lower one is smaller and its products cheaper)."""
        sa = sealapi()
        ct = sa.Ciphertext()
        self._encryptor.encrypt(self.encode(values, level=level), ct)
        return ct

    # --- the evaluations: no secret --------------------------------------------------------------------------

    def multiply_plain(self, a: Any, values: np.ndarray) -> Any:
        """Enc(x · w) slot by slot with public weights ``w``: one level."""
        sa = sealapi()
        self._need_level(a, "a product with public weights")
        out = sa.Ciphertext()
        weights = self.encode(values, like=a)
        if weights.is_zero():
            # SEAL refuses a product that is zero in every slot (it would carry no randomness: a "transparent"
            # ciphertext); weights that encode to zero are public, so is the product: a fresh Enc(0) at its level
            self._encryptor.encrypt(self.encode(np.zeros(1), like=a), out)
            after = self.context.get_context_data(a.parms_id()).next_context_data().parms_id()
            self.evaluator.mod_switch_to_inplace(out, after)
        else:
            self.evaluator.multiply_plain(a, weights, out)
            self.evaluator.rescale_to_next_inplace(out)
        out.scale = self.scale
        return out

    def multiply_plain_unrescaled(self, a: Any, values: np.ndarray) -> Any:
        """Enc(x · w) slot by slot with public weights ``w``, not yet rescaled: ``w`` is encoded at the scale of the
        prime that :meth:`rescale` drops next, so that products of one level and scale can be summed first and
        rescaled once, back at ``a``'s scale exactly (weights that encode to zero: None, a term that is not)."""
        sa = sealapi()
        self._need_level(a, "a product with public weights")
        data = self.context.get_context_data(a.parms_id())
        weights = sa.Plaintext()
        x = self._checked(values).tolist()
        self.encoder.encode(x, a.parms_id(), float(data.parms().coeff_modulus()[-1].value()), weights)
        if weights.is_zero():
            return None
        out = sa.Ciphertext()
        self.evaluator.multiply_plain(a, weights, out)
        return out

    def rotates_any(self) -> bool:
        """Whether the rotation keys hold every power of two (the first lattice keys, of encmc 0.4.0's first
        release, hold ±1 to ±8 and ±2048 only, and cannot make a packed archive's edits in time)."""
        return all(self._galois.has_key(galois_element(step, self.params.poly_degree)) for step in ROTATIONS)

    def multiply_scalar(self, a: Any, weight: float) -> Any:
        """Enc(w · x) of a public constant ``w`` (every slot): one level."""
        return self.multiply_plain(a, np.full(self.slots, float(weight)))

    def rotate(self, a: Any, steps: int) -> Any:
        """Enc(x shifted ``steps`` slots to the left, cyclically)."""
        sa = sealapi()
        out = sa.Ciphertext()
        self.evaluator.rotate_vector(a, int(steps), self._galois, out)
        return out

    def block_sums(self, a: Any, block: int) -> Any:
        """Slot ``b·block`` of the result holds the sum of slots ``b·block`` to ``b·block + block - 1``
        (``block`` a power of two up to 16): log2(block) rotations and additions, no level."""
        if block < 1 or block & (block - 1) or block > 16:
            raise ValueError(f"a block of {block} slots is not a power of two up to 16")
        out, step = a, 1
        while step < block:
            out = self.add(out, self.rotate(out, step))
            step *= 2
        return out
