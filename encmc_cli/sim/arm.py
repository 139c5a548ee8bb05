"""The simulated robot arms, the operator and the environment (paper eq. (3)-(6)).

True plant: J θ̈ = K i - f(θ, ω) - τe, with f = a1 θ + a2 atan(a3 ω + a4) + a5 (cable tension and friction).
It differs from the nominal J̄ θ̈ = K̄ i - τd the controller is designed for; the difference is what the DOB
estimates. The arm is integrated by semi-implicit Euler on a fixed sub-step of Ts (contact with a stiff block
needs it) with the current held over each sampling period. Everything is deterministic.

The operator is an impedance (stiffness, damping) pulling the leader toward an intended trajectory; its torque is
the leader's external torque τe_l. The environment is free space or a stiff, damped block that pushes and never
pulls; its torque is the follower's τe_f.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from encmc_cli.config import default


class FrictionLaw:
    """f(θ, ω) = a1 θ + a2 atan(a3 ω + a4) + a5 (eq. (5)-(6)) of coefficients a1 … a5: the true arm's, and the
    plant side's model of them (:class:`encmc_cli.sim.sensing.FrictionModel`)."""

    a1: float
    a2: float
    a3: float
    a4: float
    a5: float

    def friction(self, theta: float, omega: float) -> float:
        """f(θ, ω) = a1 θ + a2 atan(a3 ω + a4) + a5."""
        return self.a1 * theta + self.a2 * math.atan(self.a3 * omega + self.a4) + self.a5

    def friction_slope(self) -> tuple[float, float]:
        """(∂f/∂θ, ∂f/∂ω) at rest, for the linearized stability analysis."""
        return self.a1, self.a2 * self.a3 / (1.0 + self.a4**2)


@dataclass(frozen=True)
class ArmParameters(FrictionLaw):
    """The true arm (ours: the paper does not give them). SI units."""

    J: float = default("arm.J")
    K: float = default("arm.K")
    a1: float = default("arm.a1")
    a2: float = default("arm.a2")
    a3: float = default("arm.a3")
    a4: float = default("arm.a4")
    a5: float = default("arm.a5")
    encoder_counts: int = default("arm.encoder_counts")  # read by the plant side's sensor (sim.sensing)
    # the joint's limits, which the plant side enforces (robots.Joint; an assumption, see the registry)
    current_limit: float = default("arm.current_limit")
    velocity_limit: float = default("arm.velocity_limit")
    substeps: int = default("arm.substeps")


@dataclass(frozen=True)
class Operator:
    """Human operator as an impedance pulling the leader toward the intended angle: τe = k (θ - θ*) + b (ω - ω*)."""

    stiffness: float = default("operator.stiffness")
    damping: float = default("operator.damping")

    def torque(self, theta: float, omega: float, theta_ref: float, omega_ref: float) -> float:
        return self.stiffness * (theta - theta_ref) + self.damping * (omega - omega_ref)


@dataclass(frozen=True)
class Environment:
    """Free space (``block_angle`` None) or a block at ``block_angle`` that pushes back, never pulls."""

    block_angle: float | None = default("environment.block_angle")
    stiffness: float = default("environment.stiffness")
    damping: float = default("environment.damping")

    def torque(self, theta: float, omega: float) -> float:
        if self.block_angle is None or theta <= self.block_angle:
            return 0.0
        return max(0.0, self.stiffness * (theta - self.block_angle) + self.damping * omega)


class Arm:
    """One yaw-axis arm: state (θ, ω), advanced one sampling period at a time."""

    def __init__(self, params: ArmParameters, theta: float = 0.0, omega: float = 0.0) -> None:
        self.params = params
        self.theta = theta
        self.omega = omega

    def advance(self, current: float | list[float], Ts: float, external: "ExternalTorque") -> float:
        """Hold ``current`` for Ts (or, a list, one current per sub-step); return the external torque at the end
        of the period (the true τe)."""
        p = self.params
        dt = Ts / p.substeps
        theta, omega = self.theta, self.omega
        J, friction = p.J, p.friction  # 40 sub-steps a period: look them up once
        drives = [p.K * c for c in current] if isinstance(current, list) else [p.K * current] * p.substeps
        for n, drive in enumerate(drives):
            tau = external(n, theta, omega)
            omega += dt * (drive - friction(theta, omega) - tau) / J
            theta += dt * omega
        self.theta, self.omega = theta, omega
        return external(p.substeps, theta, omega)


class ExternalTorque:
    """τe over one period: the operator's (sampled reference) or the environment's, at sub-step n."""

    def __init__(self, operator: Operator | None = None, environment: Environment | None = None) -> None:
        self.operator = operator
        self.environment = environment
        self.theta_ref = [0.0]
        self.omega_ref = [0.0]

    def set_reference(self, theta_ref: np.ndarray, omega_ref: np.ndarray) -> None:
        """The operator's intended trajectory on this period's sub-step grid (substeps + 1 points)."""
        # floats in lists: each is read once per sub-step, and indexing an ndarray costs more than the torque
        self.theta_ref, self.omega_ref = np.asarray(theta_ref, float).tolist(), np.asarray(omega_ref, float).tolist()

    def __call__(self, n: int, theta: float, omega: float) -> float:
        if self.operator is not None:
            return self.operator.torque(theta, omega, self.theta_ref[n], self.omega_ref[n])
        if self.environment is not None:
            return self.environment.torque(theta, omega)
        return 0.0
