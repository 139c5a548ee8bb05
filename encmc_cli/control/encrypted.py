"""The two roles of the encrypted controller: the plant side and the controller side (paper fig. 2).

The **plant side** holds the secret key: it encodes and encrypts its own measurements and controller state each
step, and runs Dec+ on the products that come back. The **controller side** holds Enc(Φ) and ciphertexts only
(no key object of any kind): it assembles Enc(ξ) from its own arm's and the other arm's ciphertexts and returns
Enc(Φ) ⊗ Enc(ξ).

The same two classes run the plaintext loop when the plant side has no key: Φ and ξ are then floats, the
controller returns the matrix of products Φ_ij ξ_j and the plant side sums its rows. The loops are therefore
literally the same code in both modes, which is what lets the encrypted run be compared with the plaintext one.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from encmc_cli.control import design as d
from encmc_cli.crypto import elgamal
from encmc_cli.crypto.elgamal import CipherArray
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


class PlantSide:
    """Encodes (and, with a key, encrypts) one arm's signals and decodes the controller's products (Dec+)."""

    def __init__(self, secret_key: SecretKey | None, gain: float, own_bounds: np.ndarray) -> None:
        self._secret_key = secret_key
        self.gain = gain
        self.own_bounds = np.asarray(own_bounds, dtype=float)

    @property
    def encrypted(self) -> bool:
        return self._secret_key is not None

    def parameters(self, phi: np.ndarray, gain: float) -> Payload:
        """Φ for the controller side: Enc(Φ) with the bound max |Φ| (its zero pattern stays hidden), or Φ."""
        if self._secret_key is None:
            return np.asarray(phi, dtype=float)
        return elgamal.encrypt(self._secret_key.public, phi, gain, bound=float(np.max(np.abs(phi))))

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
        return elgamal.encrypt(self._secret_key.public, own, self.gain, bound=self.own_bounds)

    def receive(self, products: Payload) -> np.ndarray:
        """ψ from the products: Dec+ (decrypt, decode each with its own gain, sum rows) or the plain row sums."""
        if self._secret_key is None:
            return np.asarray(products).sum(axis=-1)
        return elgamal.dec_plus(self._secret_key, products)


def shared(own: Payload) -> Payload:
    """What an arm shares with the other arm's controller: its θ and τ̂e (ciphertexts, or floats)."""
    return own[[OWN_THETA, OWN_TAU_EXT]]


class ControllerSide:
    """Holds Φ or Enc(Φ), nothing else; turns (own, other's θ and τ̂e) into the products Φ_ij ξ_j."""

    def __init__(self, phi: Payload) -> None:
        self.phi = phi

    @staticmethod
    def assemble(own: Payload, other: Payload) -> Payload:
        """ξ (11) from an arm's own 9 entries and the other arm's [θ, τ̂e] (eq. (8)); works on either kind."""
        if isinstance(own, CipherArray):
            return elgamal.concatenate([own, other])[XI_ORDER]
        return np.concatenate([own, other])[XI_ORDER]

    def products(self, own: Payload, other: Payload) -> Payload:
        """f× of eq. (9): Enc(Φ) ⊗ Enc(ξ), the 8x11 matrix of Enc(Φ_ij ξ_j) (or Φ_ij ξ_j in plaintext)."""
        return self.phi * self.assemble(own, other)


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
