"""Declared physical bounds and quantization gains: public design data that every overflow check starts from."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from encmc_cli.config import default
from encmc_cli.errors import ParameterError
from encmc_cli.sim.design import ControllerParameters

if TYPE_CHECKING:
    from encmc_cli.robots import Joint


@dataclass(frozen=True)
class SignalBounds:
    """Declared physical bounds (public design data): every encrypted signal must stay within them, and the
    plaintext headroom of every product is computed from them."""

    theta: float = default("bounds.theta")
    omega: float | None = default("bounds.omega")
    tau_ext: float = default("bounds.tau_ext")
    friction: float = default("bounds.friction")
    current: float | None = default("bounds.current")
    phi: float | None = default("bounds.phi")

    def for_joint(self, joint: Joint) -> SignalBounds:
        """The bounds one joint's plant side enforces (DESIGN.md section 6: the declared bounds come from the
        robot): |i| and |ω| within the joint's own limits (:class:`~encmc_cli.robots.Joint`) and within the
        declared ``bounds.current`` and ``bounds.omega`` where those are set (the tighter of the two), |θ| within
        ``bounds.theta`` and the farther end of the joint's range."""
        missing = [name for name, declared, limit in (("current", self.current, joint.current_limit),
                                                       ("omega", self.omega, joint.velocity_limit))
                   if declared is None and limit is None]
        if missing:  # both at once, so that one run says everything to set
            wanted = {"current": ("current", "bounds.current=A"), "omega": ("velocity", "bounds.omega=RAD_S")}
            raise ParameterError(f"joint {joint.name} declares no {' and no '.join(wanted[m][0] for m in missing)} "
                                 f"limit, and {' and '.join(f'bounds.{m}' for m in missing)} "
                                 f"{'is' if len(missing) == 1 else 'are'} not set",
                                 " ".join(f"--set {wanted[m][1]}" for m in missing) + ", or give the joint its "
                                 "limits (a MuJoCo model: its motor's ctrlrange and a velocity_<joint> numeric; a "
                                 "driver: Joint(current_limit=..., velocity_limit=...))")
        current = _tighter(self.current, joint.current_limit, "current", joint.name, "A")
        omega = _tighter(self.omega, joint.velocity_limit, "omega", joint.name, "rad/s")
        theta = self.theta
        if joint.position_limits is not None:
            low, high = (float(end) for end in joint.position_limits)
            if not (math.isfinite(low) and math.isfinite(high) and low < high):
                raise ParameterError(f"joint {joint.name} declares a range of [{low!r}, {high!r}] rad",
                                     "give the robot's joint a finite range, lower end first (robots.Joint)")
            theta = min(theta, max(abs(low), abs(high)))
        return dataclasses.replace(self, current=current, omega=omega, theta=theta)

    def own(self, params: ControllerParameters) -> np.ndarray:
        """Bounds for a plant side's [e, ė, q, z, i, θ, ω, τ̂e, f]: of one joint, so the current and velocity
        bounds must be known (:meth:`for_joint` gives them; :func:`encmc_cli.loops.arms.joint_bounds` the whole).

        e = θ_other - θ_self is at most 2 θmax and ė at most 2 θmax / Ts; the observers' low-pass states are
        bounded by the bound on their input w = K̄ i + J̄ g ω + |f| (the filter's DC gain b / (1 - a) is 1).
        """
        if self.current is None or self.omega is None:
            raise ParameterError("a plant side's bounds need the current and velocity bounds of its joint",
                                 "take them from the joint (SignalBounds.for_joint), or set bounds.current and "
                                 "bounds.omega")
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


def _tighter(declared: float | None, limit: float | None, name: str, joint: str, unit: str) -> float:
    """The declared bound ``bounds.<name>`` or the joint's own limit, whichever is tighter (one of them is known:
    :meth:`SignalBounds.for_joint` checks it first)."""
    if limit is not None and not (math.isfinite(limit) and limit > 0):
        raise ParameterError(f"joint {joint} declares a {name} limit of {limit!r} {unit}",
                             "give the robot's joint a positive, finite limit (robots.Joint)")
    return min(value for value in (declared, limit) if value is not None)  # one is known (for_joint)


@dataclass(frozen=True)
class Gains:
    """Quantization gains γ_ξ (signals) and γ_Φ (parameters); the paper used 10^6 for both."""

    xi: float = default("gains.xi")
    phi: float = default("gains.phi")
