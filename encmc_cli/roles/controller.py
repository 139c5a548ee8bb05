"""The controller side (paper fig. 2): Enc(Φ) ⊗ Enc(ξ), with no key of any kind.

It holds Φ's entries (their ciphertexts, or floats in a plaintext run) and their columns, assembles ξ from its
own arm's and the other arm's (or the archive's) ciphertexts and returns the products. Nothing here can decrypt:
this module imports neither the secret key nor anything that holds one (tests/roles/test_roles.py).
"""

from __future__ import annotations

import numpy as np

from encmc_cli.crypto import elgamal
from encmc_cli.crypto.elgamal import CipherArray
from encmc_cli.roles.layout import SHARED, XI_ORDER

#: What travels between the roles: ciphertexts, or floats in a plaintext run.
Payload = np.ndarray | CipherArray


def shared(own: Payload) -> Payload:
    """What an arm shares with the other arm's controller: its θ and τ̂e (ciphertexts, or floats)."""
    return own.take(SHARED)  # CipherArray.take or ndarray.take: same result


class ControllerSide:
    """Holds Φ's entries (or their ciphertexts) and their columns, nothing else; returns the products."""

    def __init__(self, phi: Payload, cols: np.ndarray, fast: bool = True) -> None:
        self.phi = phi
        self.cols = np.asarray(cols, dtype=int)
        self._gather = np.ascontiguousarray(XI_ORDER[self.cols], dtype=np.int64)  # entry e's factor in [own; other]
        # Enc(Φ) is multiplied by a new Enc(ξ) every step: its components are kept in Montgomery form once.
        # fast=False runs the reference ⊗ (gmpy2, one product at a time), for the bit-for-bit tests.
        self._multiplier = elgamal.Multiplier(phi, self._gather) if isinstance(phi, CipherArray) and fast else None

    @staticmethod
    def assemble(own: Payload, other: Payload) -> Payload:
        """ξ (11) from an arm's own 9 entries and the other arm's [θ, τ̂e] (eq. (8)); works on either kind."""
        return _join(own, other)[XI_ORDER]

    def products(self, own: Payload, other: Payload) -> Payload:
        """f× of eq. (9): Enc(Φ_e) ⊗ Enc(ξ_col(e)) for every entry e (or Φ_e ξ_col(e) in plaintext).

        ξ_col(e) is gathered straight from [own; other]: ξ itself is never materialized, and each product is one
        Montgomery product in C over the whole array (:class:`elgamal.Multiplier`)."""
        if self._multiplier is not None:
            return self._multiplier.times(_join(own, other))
        return self.phi * _join(own, other)[self._gather]


def _join(own: Payload, other: Payload) -> Payload:
    if isinstance(own, CipherArray):
        return elgamal.concatenate([own, other])
    return np.concatenate([own, other])
