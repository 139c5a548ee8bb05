"""ElGamal over the QR subgroup of a safe prime, on whole arrays of ciphertexts at once.

Enc(m; r) = (g^r, m h^r), Dec(c1, c2) = c2 c1^(-s), and ⊗ is the component-wise product mod p, which
multiplies plaintexts (the paper's section 2.1). Every value is encoded first (:mod:`encoding`), so a
:class:`CipherArray` carries, per element, the gain it was encoded with and a bound on the size of its integer
plaintext: ⊗ multiplies both and refuses a product that could leave the plaintext space.

Why by hand: the Python ElGamal packages either work in the whole of Z_p^* (leaking the Legendre symbol), use
pure-Python integers (three orders of magnitude slower than gmpy2) or have no array operations.

One API shape serves scalars, vectors and matrices: a CipherArray has a NumPy-style shape and ⊗ broadcasts as
NumPy does, so Enc(Φ) (8x11) ⊗ Enc(ξ) (11,) is the 8x11 matrix of products Enc(Φ_ij ξ_j).
"""

from __future__ import annotations

import math
from functools import lru_cache
from itertools import chain

import gmpy2
import numpy as np
from gmpy2 import mpz

from encmc_cli.crypto.encoding import encode, integer_bound_bits
from encmc_cli.crypto.fast.limbs import Field
from encmc_cli.crypto.groups import Group
from encmc_cli.crypto.public import PublicKey
from encmc_cli.errors import CiphertextError, PlaintextOverflowError


class CipherArray:
    """An array of ElGamal ciphertexts (c1, c2), flat in C order, with per-element gain and magnitude bound.

    The ciphertexts are one buffer, ``data``: (size, 2, n) uint64, each component n limbs in normal form (see
    :mod:`encmc_cli.crypto.fast.limbs`); ``c1`` and ``c2`` are the same values as lists of mpz, made when asked
    for (the reference path and the tests). ``gain`` is γ for each element (products: the product of the
    factors' gains); ``magnitude_bits`` is log2 of a public upper bound on |k|, the signed integer the element's
    plaintext encodes.
    """

    __slots__ = ("group", "data", "shape", "gain", "magnitude_bits", "_ints")

    def __init__(self, group: Group, c1: list[mpz], c2: list[mpz], shape: tuple[int, ...],
                 gain: np.ndarray | float, magnitude_bits: np.ndarray | float) -> None:
        shape = tuple(int(n) for n in shape)
        if len(c1) != math.prod(shape) or len(c2) != len(c1):
            raise ValueError(f"{len(c1)} ciphertexts do not fill shape {shape}")
        if any(not 0 <= x < group.field.limit for x in chain(c1, c2)):
            raise CiphertextError("a ciphertext component is negative or wider than p", "the data is corrupt")
        field = group.field
        data = np.stack([field.from_ints(c1), field.from_ints(c2)], axis=1) if c1 else _empty(field)
        self._set(group, data, shape, np.broadcast_to(np.asarray(gain, dtype=float), shape),
                  np.broadcast_to(np.asarray(magnitude_bits, dtype=float), shape))

    def _set(self, group: Group, data: np.ndarray, shape: tuple[int, ...], gain: np.ndarray,
             bits: np.ndarray) -> None:
        self.group, self.data, self.shape, self.gain, self.magnitude_bits = group, data, shape, gain, bits
        self._ints = None

    @classmethod
    def from_limbs(cls, group: Group, data: np.ndarray, shape: tuple[int, ...], gain: np.ndarray,
                   magnitude_bits: np.ndarray) -> CipherArray:
        """An array on a limb buffer, as it is: ``data`` (size, 2, n) uint64 in normal form (see
        :mod:`encmc_cli.crypto.fast.limbs`), ``gain`` and ``magnitude_bits`` arrays of ``shape``, all taken without
        a copy or a check. The constructor of the fast paths, whose buffers are this package's own results (an
        encryption, a product) or were checked where they came in (:meth:`Field.first_outside
        <encmc_cli.crypto.fast.limbs.Field.first_outside>`, :func:`first_invalid`); a second scheme's arrays
        will be made the same way. Anything else: the checked constructor or :meth:`from_rows`."""
        out = cls.__new__(cls)
        out._set(group, data, shape, gain, magnitude_bits)
        return out

    @classmethod
    def from_rows(cls, group: Group, rows: np.ndarray, gain: np.ndarray | float,
                  magnitude_bits: np.ndarray | float) -> CipherArray:
        """A 1-d array from the archive's (size, 2, w) big-endian rows: one byte-order conversion."""
        rows = np.asarray(rows, dtype=np.uint8)
        shape = (rows.shape[0],)
        return cls.from_limbs(group, group.field.from_rows(rows), shape,
                              np.broadcast_to(np.asarray(gain, dtype=float), shape),
                              np.broadcast_to(np.asarray(magnitude_bits, dtype=float), shape))

    def rows(self, w: int) -> np.ndarray:
        """The ciphertexts as (size, 2, w) big-endian rows (the archive's and the network's layout)."""
        return self.group.field.rows(self.data, w)

    def _components(self) -> tuple[list[mpz], list[mpz]]:
        if self._ints is None:
            values = self.group.field.to_ints(self.data)
            self._ints = (values[0::2], values[1::2])
        return self._ints

    @property
    def c1(self) -> list[mpz]:
        """The first components, as mpz."""
        return self._components()[0]

    @property
    def c2(self) -> list[mpz]:
        """The second components, as mpz."""
        return self._components()[1]

    @property
    def size(self) -> int:
        return int(self.data.shape[0])

    @property
    def headroom_bits(self) -> float:
        """log2(q) minus the largest element's magnitude bound: how many bits a further ⊗ may add."""
        return self.group.log2_q - float(np.max(self.magnitude_bits)) if self.size else self.group.log2_q

    def take(self, indices: list[int] | np.ndarray) -> CipherArray:
        """Entries ``indices`` of a 1-d array, as a 1-d array (ints, repeats allowed): the controller's gather
        of ξ, without the general indexing machinery of ``[]``."""
        if len(self.shape) != 1:
            raise ValueError("take works on 1-d CipherArrays")
        # ndarray.take, not [indices]: for integer indices (the loop's) the same entries and IndexError, in a third
        # of the time, once a step
        return CipherArray.from_limbs(self.group, self.data.take(indices, axis=0), (len(indices),),
                                      self.gain.take(indices), self.magnitude_bits.take(indices))

    def __mul__(self, other: CipherArray) -> CipherArray:
        return multiply(self, other)

    def __getitem__(self, key: object) -> CipherArray:
        """NumPy indexing (ints, slices, index arrays) on the ciphertext array; gains and bounds follow."""
        if type(key) is int and len(self.shape) == 1 and 0 <= key < self.shape[0]:
            # one entry (the loop keeps two a step): what the general path gives, without its index arrays
            return CipherArray.from_limbs(self.group, self.data[key : key + 1].copy(), (),
                                          np.asarray(self.gain[key]).reshape(()),
                                          np.asarray(self.magnitude_bits[key]).reshape(()))
        index = np.arange(self.size).reshape(self.shape)[key]
        shape = np.shape(index)
        flat = np.atleast_1d(index).ravel()
        gain, bits = np.asarray(self.gain[key]).reshape(shape), np.asarray(self.magnitude_bits[key]).reshape(shape)
        return CipherArray.from_limbs(self.group, self.data[flat], shape, gain, bits)


def _empty(field: Field) -> np.ndarray:
    return np.zeros((0, 2, field.n), dtype=np.uint64)


class SecondComponents:
    """The second components c2 of an array of ElGamal products, without their first: what the controller side
    returns (protocol version 3).

    Why the first can go: c1 of Enc(Φ_e) ⊗ Enc(ξ_j) is c1(Enc(Φ_e)) c1(Enc(ξ_j)), a product of first components the
    plant side knows without the controller side (it encrypted Φ, and it has ξ_j as it was sent), so the
    controller side computes half the products and sends half the bytes. With c1 fixed by the plant side, Dec is
    a bijection of c2: whatever the controller side puts here decrypts to exactly one plaintext, and no longer
    can it re-randomize a product or substitute another ciphertext of the same plaintext.

    ``data``: (size, n) uint64 in normal form; ``gain`` and ``magnitude_bits`` as a :class:`CipherArray`'s (those
    of the full products). Made without a copy or a check (from this package's products, or checked where they
    came in)."""

    __slots__ = ("group", "data", "shape", "gain", "magnitude_bits")

    def __init__(self, group: Group, data: np.ndarray, shape: tuple[int, ...], gain: np.ndarray,
                 magnitude_bits: np.ndarray) -> None:
        self.group, self.data, self.shape, self.gain, self.magnitude_bits = group, data, shape, gain, magnitude_bits

    @classmethod
    def of(cls, products: CipherArray) -> SecondComponents:
        """The second components of full products (the reference ⊗'s, or a test's)."""
        return cls(products.group, np.ascontiguousarray(products.data[:, 1]), products.shape, products.gain,
                   products.magnitude_bits)

    @classmethod
    def from_rows(cls, group: Group, rows: np.ndarray, shape: tuple[int, ...], gain: np.ndarray,
                  magnitude_bits: np.ndarray) -> SecondComponents:
        """From the network's (size, w) big-endian rows: one byte-order conversion."""
        return cls(group, group.field.from_rows(np.asarray(rows, dtype=np.uint8)), shape, gain, magnitude_bits)

    def rows(self, w: int) -> np.ndarray:
        """The components as (size, w) big-endian rows (the network's layout)."""
        return self.group.field.rows(self.data, w)

    @property
    def c2(self) -> list[mpz]:
        """The components, as mpz."""
        return self.group.field.to_ints(self.data)

    @property
    def size(self) -> int:
        return int(self.data.shape[0])


class Multiplier:
    """A CipherArray prepared to multiply others many times (Enc(Φ) on the controller side): its components are
    kept in Montgomery form, as constants (:meth:`Field.constants <encmc_cli.crypto.fast.limbs.Field.constants>`:
    tables at large keys), so that each product of ⊗ is one product by a constant
    (:mod:`encmc_cli.crypto.fast.limbs`) and the result comes out in normal form. ``gather`` fixes which entry
    of the other operand each factor meets (default: the same index), so that the index arithmetic is done
    once, not per call."""

    def __init__(self, factors: CipherArray, gather: np.ndarray | None = None, second_only: bool = False) -> None:
        self.factors = factors
        # the gains and bounds of the products, by the other operand's: a loop multiplies by the same ones every
        # step, and working them out again (with the headroom check) cost as much as the products at 128 bits
        self._metadata: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}
        field = factors.group.field
        # second_only (the controller side's): only the c2 products (SecondComponents), so only c2's constants
        self.second_only = second_only
        mine = factors.data[:, 1] if second_only else factors.data.reshape(-1, field.n)
        self.mont = field.constants(field.to_mont(np.ascontiguousarray(mine)))
        self.modulus = field.modulus_for(self.mont)  # what the C part takes with p for them
        self.gather = np.arange(factors.size) if gather is None else np.asarray(gather, dtype=np.int64)
        if self.gather.shape != (factors.size,):
            raise ValueError(f"{self.gather.size} gathered entries for {factors.size} factors")
        # each product's operand component: entry e's c1 and c2 (or its c2 alone) meet the other's gather[e]'s
        pairs = np.array([1]) if second_only else np.array([0, 1])
        self.components = np.ascontiguousarray((2 * self.gather[:, None] + pairs).ravel(), np.int64)
        self._bits = factors.magnitude_bits.ravel()
        self._gain = factors.gain.ravel()
        self._largest = int(self.gather.max(initial=-1))

    def times(self, other: CipherArray) -> CipherArray | SecondComponents:
        """factors ⊗ other[gather] (entry e times other's entry gather[e]), with the same overflow check as
        :func:`multiply`; their second components alone where the multiplier is ``second_only``. The result has
        the factors' shape."""
        a = self.factors
        gain, bits = self.product_metadata(other)
        field = a.group.field
        data = field.mul_constants(other.data.reshape(-1, field.n), self.mont, self.components, None)
        if self.second_only:
            return SecondComponents(a.group, data, a.shape, gain, bits)
        return CipherArray.from_limbs(a.group, data.reshape(a.size, 2, field.n), a.shape, gain, bits)

    def product_metadata(self, other: CipherArray) -> tuple[np.ndarray, np.ndarray]:
        """The gains and magnitude bounds of factors ⊗ other[gather] (shaped as the factors), with the overflow
        check: what a plant side knows of products computed elsewhere."""
        a = self.factors
        _same_group(a, other)
        if other.size <= self._largest:
            raise ValueError(f"{other.size} entries cannot be gathered by index {self._largest}")
        key = (other.shape, other.gain.dtype.str, other.magnitude_bits.dtype.str, other.gain.tobytes(),
               other.magnitude_bits.tobytes())
        known = self._metadata.get(key)
        if known is not None:
            return known
        bits = self._bits + other.magnitude_bits.ravel()[self.gather]
        _check_headroom(a.group, bits)
        gain = self._gain * other.gain.ravel()[self.gather]
        known = gain.reshape(a.shape), bits.reshape(a.shape)
        for array in known:  # shared by every product array made with them
            array.flags.writeable = False
        if len(self._metadata) >= 16:  # other operands than a loop's: do not grow without end
            self._metadata.clear()
        self._metadata[key] = known
        return known


def encrypt(
    pk: PublicKey,
    values: np.ndarray | float,
    gain: np.ndarray | float,
    bound: np.ndarray | float | None = None,
) -> CipherArray:
    """Enc(γ x) for every element of ``values``: encode (eq. (1)), then ElGamal with fresh randomness each.

    ``bound`` is the public magnitude bound the product checks rely on (declared physical bounds for
    signals, max |Φ| for parameters). Without it the values' own maximum is used, which makes that maximum
    public: pass a declared bound whenever the array leaves the plant side.
    """
    x = np.asarray(values, dtype=float)
    gains = np.broadcast_to(np.asarray(gain, dtype=float), x.shape)
    if np.any(~np.isfinite(gains)) or np.any(gains <= 0):
        raise PlaintextOverflowError("a gain must be a positive finite number", "check the gain settings")
    limit = np.max(np.abs(x)) if bound is None and x.size else bound if bound is not None else 0.0
    limit = np.broadcast_to(np.asarray(limit, dtype=float), x.shape)
    if np.any(np.abs(x) > limit):
        raise PlaintextOverflowError("a value exceeds its declared bound", "raise the bound or check the signal")
    c1, c2 = pk.encrypt_elements(encode(x, gains, pk.group))
    return CipherArray(pk.group, c1, c2, x.shape, gains, integer_bound_bits(gains, limit))


@lru_cache(maxsize=64)
def _broadcast_index(shape_a: tuple[int, ...], shape_b: tuple[int, ...]) -> tuple[tuple[int, ...], list, list]:
    ia, ib = np.broadcast_arrays(np.arange(int(np.prod(shape_a))).reshape(shape_a),
                                 np.arange(int(np.prod(shape_b))).reshape(shape_b))
    return ia.shape, ia.ravel().tolist(), ib.ravel().tolist()


def multiply(a: CipherArray, b: CipherArray) -> CipherArray:
    """a ⊗ b: component-wise product mod p, broadcasting as NumPy; Dec(a ⊗ b) = Dec(a) Dec(b) mod p.

    The reference ⊗: gmpy2 products of mpz, one by one (:class:`Multiplier` is the fast path, and the tests
    hold the two equal). Refuses (PlaintextOverflowError) when the product's magnitude bound reaches q, where
    decoding would fail.
    """
    _same_group(a, b)
    try:
        shape, ia, ib = _broadcast_index(a.shape, b.shape)
    except ValueError:
        raise ValueError(f"shapes {a.shape} and {b.shape} do not broadcast") from None
    bits = np.broadcast_to(a.magnitude_bits + b.magnitude_bits, shape)
    _check_headroom(a.group, bits)
    p = a.group.p
    a1, a2, b1, b2 = a.c1, a.c2, b.c1, b.c2
    return CipherArray(a.group, [a1[i] * b1[j] % p for i, j in zip(ia, ib)],
                       [a2[i] * b2[j] % p for i, j in zip(ia, ib)], shape,
                       np.broadcast_to(a.gain * b.gain, shape), bits)


def _same_group(a: CipherArray, b: CipherArray) -> None:
    if a.group.p != b.group.p:
        raise CiphertextError("cannot multiply ciphertexts of different groups", "use one key for both")


def _check_headroom(group: Group, bits: np.ndarray) -> None:
    if bits.size and bits.max() >= group.log2_q:
        raise PlaintextOverflowError(
            f"the product needs up to {float(bits.max()):.1f} bits but the plaintext space has "
            f"{group.log2_q:.1f}",
            "lower the gains or the bounds, or use a larger key",
        )


def concatenate(arrays: list[CipherArray]) -> CipherArray:
    """Join 1-d CipherArrays end to end (e.g. ξ = [x; v] from parts with different gains)."""
    if not arrays or any(len(a.shape) != 1 or a.group.p != arrays[0].group.p for a in arrays):
        raise ValueError("concatenate takes a non-empty list of 1-d CipherArrays of one group")
    data = np.concatenate([a.data for a in arrays])
    return CipherArray.from_limbs(arrays[0].group, data, (len(data),), np.concatenate([a.gain for a in arrays]),
                                  np.concatenate([a.magnitude_bits for a in arrays]))


def first_invalid(group: Group, c1: list[mpz], c2: list[mpz]) -> int | None:
    """Index of the first pair that is not a ciphertext of G (0 < c < p and Jacobi symbol 1), or None."""
    p, jacobi = group.p, gmpy2.jacobi
    for n, (a, b) in enumerate(zip(c1, c2)):
        if not (0 < a < p and 0 < b < p) or jacobi(a, p) != 1 or jacobi(b, p) != 1:
            return n
    return None


def check_ciphertexts(group: Group, c1: list[mpz], c2: list[mpz]) -> None:
    """Reject ciphertexts from outside that are not pairs of elements of G (0 < c < p, Jacobi symbol 1)."""
    n = first_invalid(group, c1, c2)
    if n is None:
        return
    a, b = c1[n], c2[n]
    if not (0 < a < group.p and 0 < b < group.p):
        raise CiphertextError(f"ciphertext {n} is out of range (not 0 < c < p)", "the data is corrupt")
    raise CiphertextError(f"ciphertext {n} is not in the quadratic-residue subgroup", "the data is corrupt")
