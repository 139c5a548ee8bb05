"""Declared physical bounds and quantization gains: public design data that every overflow check starts from."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from encmc_cli.config import default
from encmc_cli.errors import ParameterError
from encmc_cli.sim.design import ControllerParameters


@dataclass(frozen=True)
class SignalBounds:
    """Declared physical bounds (public design data): every encrypted signal must stay within them, and the
    plaintext headroom of every product is computed from them."""

    theta: float = default("bounds.theta")
    omega: float = default("bounds.omega")
    tau_ext: float = default("bounds.tau_ext")
    friction: float = default("bounds.friction")
    current: float = default("bounds.current")
    phi: float | None = default("bounds.phi")

    def own(self, params: ControllerParameters) -> np.ndarray:
        """Bounds for a plant side's [e, ė, q, z, i, θ, ω, τ̂e, f].

        e = θ_other - θ_self is at most 2 θmax and ė at most 2 θmax / Ts; the observers' low-pass states are
        bounded by the bound on their input w = K̄ i + J̄ g ω + |f| (the filter's DC gain b / (1 - a) is 1).
        """
        w = params.K_nom * self.current + params.J_nom * params.g * self.omega + self.friction
        return np.array([2 * self.theta, 2 * self.theta / params.Ts, w, w, self.current,
                         self.theta, self.omega, self.tau_ext, self.friction])

    def phi_bound(self, phi: np.ndarray) -> float:
        """The declared bound on |Φ|'s entries: what Enc(Φ)'s overflow checks and the archive use, so that
        neither reveals max |Φ| itself. Without a declared one, the power of two at or above max |Φ|."""
        largest = float(np.max(np.abs(phi)))
        if self.phi is None:
            return float(2.0 ** math.ceil(math.log2(largest))) if largest > 0 else 1.0
        if self.phi < largest:
            raise ParameterError(f"the controller's largest entry |Φ| = {largest:.4g} exceeds bounds.phi = "
                                 f"{self.phi:g}", f"--set bounds.phi={2.0 ** math.ceil(math.log2(largest)):g} "
                                 "or more")
        return float(self.phi)


@dataclass(frozen=True)
class Gains:
    """Quantization gains γ_ξ (signals) and γ_Φ (parameters); the paper used 10^6 for both."""

    xi: float = default("gains.xi")
    phi: float = default("gains.phi")
