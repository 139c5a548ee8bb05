"""The controller side on the lattice scheme: Enc(Φ) ⊙ Enc(ξ), slot by slot, once a step (eq. (9) without the
sum, which the plant side makes after decrypting, as Dec+ does for ElGamal).

It holds Enc(Φ) packed as :data:`~encmc_cli.roles.layout.LATTICE_ROW_SLOTS` blocks (every joint's rows of both
arms) and the public key with its evaluation keys; it never holds a secret key. The product is relinearized
before it is rescaled, although the secret key would decrypt a three-polynomial product as readily in a third of
the time: without the key switch the rescaling's error is multiplied by s², and the product carries 2^-22.9 of
noise instead of 2^-29.6, which the plant side's flooding must cover (docs/guide/security.md).
"""

from __future__ import annotations

from typing import Any

from encmc_cli.crypto.lattice.ckks import LatticePublicKey


class LatticeControllerSide:
    """One controller side for every joint of both arms (the plant side packs them into one ciphertext)."""

    def __init__(self, public: LatticePublicKey, phi: Any) -> None:
        self.public, self.phi = public, phi
        self._last: Any = None

    def times(self, xi: Any) -> Any:
        """Enc(Φ ⊙ ξ) of this step's Enc(ξ) (one product, one level)."""
        return self.public.multiply(self.phi, xi)

    def submit(self, xi: Any) -> None:
        self._last = self.times(xi)

    def collect(self) -> Any:
        """The last submit's product."""
        return self._last
