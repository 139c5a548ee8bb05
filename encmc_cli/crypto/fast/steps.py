"""The roles' fast steps, each chosen once by its role: a ``try_...`` that does the usual step in one or two C
calls and returns None wherever it declines, after which the role runs its reference path.

The role objects (:class:`encmc_cli.roles.plant.PlantSide`, :class:`encmc_cli.roles.controller.ControllerSide`)
therefore hold no type checks of their own for speed: whether a fast step exists is decided when the role is
made (a key, a fast encryptor, the C part built), and whether an input is one it takes is this module's
question. A fast step never has rules of its own: it either gives exactly the reference's result or declines
(the tests in tests/roles/test_fast_steps.py hold both), so that the reference path alone says what is wrong
with an input. This is also where a second scheme's fast steps will plug in (see :mod:`encmc_cli.crypto`).

- :class:`OwnEncryption`: the plant side's send (bounds checked, eq. (1), Enc and the hints, in one C call).
- :class:`UsualDecPlus`: the plant side's receive (every check of the usual step, Dec+ from hints, ψ).
- :class:`JoinedProducts`: the controller side's ⊗ of Enc(Φ) by [own; other] without joining the two.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from encmc_cli.crypto.elgamal import CipherArray, Multiplier, SecondComponents, concatenate
from encmc_cli.crypto.groups import Group

if TYPE_CHECKING:  # the controller side imports this module: it loads neither the pool nor Dec+
    from encmc_cli.crypto.fast.decplus import HintBook, HintDecPlus
    from encmc_cli.crypto.fast.pool import Encryptor

__all__ = ["JoinedProducts", "OwnEncryption", "UsualDecPlus"]

#: The dtypes of a CipherArray's limbs and metadata (NumPy's dtype objects of built-in types are singletons).
_LIMB, _FLOAT = np.dtype(np.uint64), np.dtype(np.float64)


class OwnEncryption:
    """A plant side's send of its own signals: encoded (eq. (1)) with ``gains`` and encrypted in one C call that
    checks them against their bounds (:meth:`Encryptor.encrypt_within
    <encmc_cli.crypto.fast.pool.Encryptor.encrypt_within>`), their hints put in ``slot`` of ``hints``. ``bits`` are
    the magnitude bounds the ciphertexts carry."""

    def __init__(self, encryptor: Encryptor, hints: HintBook, slot: int, group: Group, gains: np.ndarray,
                 bits: np.ndarray) -> None:
        self.encryptor, self.hints, self.slot, self.group = encryptor, hints, slot, group
        self.gains, self.bits = gains, bits
        self._bounds: np.ndarray | None = None  # the last bounds taken: a loop's own, checked once

    def _takes(self, bounds: object) -> bool:
        """Whether the C path can read ``bounds``: a C-contiguous float64 array of the gains' shape (then kept, so
        that a loop's bounds, the same array every step, are checked once)."""
        if not (type(bounds) is np.ndarray and bounds.dtype is _FLOAT and bounds.shape == self.gains.shape
                and bounds.flags.c_contiguous):
            return False
        self._bounds = bounds
        return True

    def try_send(self, own: np.ndarray, bounds: np.ndarray) -> CipherArray | None:
        """Enc(own) with every value within ``bounds`` (the plant side's, as they are now), or None where the C
        path declines (not a C-contiguous float64 array of the gains' shape, a value beyond its bound or NaN, one
        the reference encoder must take): the reference send then checks and encrypts it, or says which signal
        is out of bounds."""
        if not (type(own) is np.ndarray and own.dtype is _FLOAT and own.shape == self.gains.shape
                and own.flags.c_contiguous and (bounds is self._bounds or self._takes(bounds))):
            return None
        made = self.encryptor.encrypt_within(own, self.gains, bounds)
        if made is None:
            return None
        data, triples = made
        self.hints.put_made(self.slot, data, triples)
        return CipherArray.from_limbs(self.group, data, own.shape, self.gains, self.bits)


class UsualDecPlus:
    """A plant side's receive of the usual step: ψ from the products in one C call
    (:meth:`HintDecPlus.usual_psi <encmc_cli.crypto.fast.decplus.HintDecPlus.usual_psi>`); ``group`` is the plant
    side's own (products claiming another object are the reference's)."""

    def __init__(self, dec_plus: HintDecPlus, group: Group) -> None:
        self.dec_plus, self.group = dec_plus, group
        self.log2_q = float(group.log2_q)

    def try_receive(self, products: object, bounds: np.ndarray, columns: np.ndarray) -> np.ndarray | None:
        """ψ with every |ψ_r| within ``bounds`` (the plant side's, as they are now) from the second components of
        products that are exactly Enc(Φ) ⊗ Enc(ξ) of ``columns`` (the ciphertexts sent in each used column of ξ),
        or None for anything but the usual step's (the reference receive then decides)."""
        if type(products) is not SecondComponents or products.group is not self.group:
            return None
        return self.dec_plus.usual_psi(products, self.log2_q, bounds, columns)


class JoinedProducts:
    """The controller side's ⊗ of a :class:`Multiplier` (Enc(Φ)) by ``concatenate([own, other])`` without joining
    them: one C call that gathers each factor's operand from either array (``_montgomery.mul`` with its ``a1``),
    the products' gains and bounds cached by the operands' own. Why: at small keys joining the arrays cost more
    than the products. Made only where the C part runs (:meth:`of`)."""

    def __init__(self, multiplier: Multiplier) -> None:
        self.multiplier = multiplier
        self._known: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}

    @classmethod
    def of(cls, multiplier: Multiplier | None) -> JoinedProducts | None:
        """The joined products of ``multiplier``, or None (no multiplier, or no C part on this machine)."""
        if multiplier is None or multiplier.factors.group.field.native is None:
            return None
        return cls(multiplier)

    def try_times(self, own: object, other: object) -> CipherArray | SecondComponents | None:
        """Enc(Φ) ⊗ [own; other] gathered, exactly :meth:`Multiplier.times` of the joined array; None for arrays
        of other kinds (not 1-d CipherArrays of the factors' group object with float64 metadata and contiguous
        uint64 limbs), which the controller side then joins and multiplies."""
        m = self.multiplier
        a = m.factors
        native = a.group.field.native  # read each call: the C part can be switched off (ENCMC_PRODUCTS, the tests)
        if not (native is not None and type(own) is CipherArray and type(other) is CipherArray
                and own.group is a.group and other.group is a.group
                and len(own.shape) == 1 and len(other.shape) == 1
                and own.data.dtype is _LIMB and other.data.dtype is _LIMB
                and own.data.flags.c_contiguous and other.data.flags.c_contiguous
                and own.gain.dtype is _FLOAT and own.magnitude_bits.dtype is _FLOAT
                and other.gain.dtype is _FLOAT and other.magnitude_bits.dtype is _FLOAT):
            return None
        key = (own.gain.tobytes(), own.magnitude_bits.tobytes(), other.gain.tobytes(), other.magnitude_bits.tobytes())
        known = self._known.get(key)
        if known is None:  # the metadata, its checks and its errors: product_metadata's, on the joined array
            known = m.product_metadata(concatenate([own, other]))
            if len(self._known) >= 16:  # other operands than a loop's: do not grow without end
                self._known.clear()
            self._known[key] = known
        field = a.group.field
        out = np.empty((len(m.components), field.n), dtype=np.uint64)
        native.mul(out, own.data, m.mont, field.p, m.modulus, m.components, None, other.data)
        if m.second_only:
            return SecondComponents(a.group, out, a.shape, *known)
        return CipherArray.from_limbs(a.group, out.reshape(a.size, 2, field.n), a.shape, *known)
