"""The controller side (paper fig. 2): Enc(Φ) ⊗ Enc(ξ), with no key of any kind.

It holds Φ's entries (their ciphertexts, or floats in a plaintext run) and their columns, assembles ξ from its
own arm's and the other arm's (or the archive's) ciphertexts and returns the products. Nothing here can decrypt:
this module imports neither the secret key nor anything that holds one (tests/roles/test_roles.py).
"""

from __future__ import annotations

import numpy as np

from encmc_cli.crypto import elgamal
from encmc_cli.crypto.elgamal import CipherArray, SecondComponents
from encmc_cli.crypto.fast.steps import JoinedProducts
from encmc_cli.roles.layout import GATHER, SHARED, XI_ORDER

#: What travels between the roles: ciphertexts (the controller side's products: their second components alone),
#: or floats in a plaintext run.
Payload = np.ndarray | CipherArray | SecondComponents


def shared(own: Payload) -> Payload:
    """What an arm shares with the other arm's controller: its θ and τ̂e (ciphertexts, or floats)."""
    return own.take(SHARED)  # CipherArray.take or ndarray.take: same result


class ControllerSide:
    """Holds Φ's entries (or their ciphertexts) and their columns, nothing else; returns the products."""

    def __init__(self, phi: Payload, cols: np.ndarray, fast: bool = True, gather: np.ndarray | None = None) -> None:
        self.phi = phi
        self.cols = np.asarray(cols, dtype=int)
        # entry e's factor in [own; other]; a remote plant side sends it directly (any layout of [own; other])
        self._gather = np.ascontiguousarray(GATHER[self.cols] if gather is None else gather, dtype=np.int64)
        # Enc(Φ) is multiplied by a new Enc(ξ) every step: its second components are kept in Montgomery form once
        # (the first components of the products are the plant side's to compute, see SecondComponents).
        # fast=False runs the reference ⊗ (gmpy2, one product at a time), for the bit-for-bit tests.
        self._multiplier = (elgamal.Multiplier(phi, self._gather, second_only=True)
                            if isinstance(phi, CipherArray) and fast else None)
        self._joined = JoinedProducts.of(self._multiplier)  # the fast step, where the C part runs
        self._pending: Payload | None = None

    @property
    def gather(self) -> np.ndarray:
        """Each entry's index into [own; other] (what :meth:`times` multiplies it by)."""
        return self._gather

    @classmethod
    def gathering(cls, phi: Payload, gather: np.ndarray, fast: bool = True) -> ControllerSide:
        """A controller side that knows only each entry's index into [own; other] (a service's: what a remote
        plant side sends), not Φ's columns."""
        return cls(phi, np.full(len(gather), -1), fast, gather=np.asarray(gather, dtype=np.int64))

    @staticmethod
    def assemble(own: Payload, other: Payload) -> Payload:
        """ξ (11) from an arm's own 9 entries and the other arm's [θ, τ̂e] (eq. (8)); works on either kind."""
        return _join(own, other)[XI_ORDER]

    def products(self, own: Payload, other: Payload) -> Payload:
        """f× of eq. (9): Enc(Φ_e) ⊗ Enc(ξ_col(e)) for every entry e, as the products' second components c2(Φ_e)
        c2(ξ_col(e)) (:class:`~encmc_cli.crypto.elgamal.SecondComponents`: their first are the plant side's to
        compute); Φ_e ξ_col(e) in plaintext.

        ξ_col(e) is gathered straight from [own; other]: ξ itself is never materialized, and each product is one
        Montgomery product in C over the whole array (:class:`elgamal.Multiplier`,
        :class:`~encmc_cli.crypto.fast.steps.JoinedProducts`)."""
        if self._joined is not None:
            products = self._joined.try_times(own, other)  # the same products, [own; other] never joined
            if products is not None:
                return products
        return self.times(_join(own, other))

    def submit(self, own: Payload, other: Payload) -> None:
        """Start one step's products; :meth:`collect` returns them. In one process the products are computed
        here; a remote controller side (:class:`encmc_cli.net.controller_client.RemoteController`) sends the
        request, so that the two arms' requests travel together."""
        self._pending = self.products(own, other)

    def collect(self) -> Payload:
        """The products of the last :meth:`submit`."""
        products, self._pending = self._pending, None
        return products

    def times(self, joined: Payload) -> Payload:
        """The same products from [own; other] already joined (what a remote plant side sends, see
        :mod:`encmc_cli.net.protocol`)."""
        if self._multiplier is not None:
            return self._multiplier.times(joined)
        if isinstance(self.phi, CipherArray):  # the reference ⊗, of which only c2 leaves
            return SecondComponents.of(self.phi * joined[self._gather])
        return self.phi * joined[self._gather]


def _join(own: Payload, other: Payload) -> Payload:
    if isinstance(own, CipherArray):
        return elgamal.concatenate([own, other])
    return np.concatenate([own, other])
