"""Linearized closed-loop analysis of the discrete bilateral loop (leader, follower, both controllers).

The arms are linearized at rest (friction slopes ∂f/∂θ, ∂f/∂ω), the operator and a block in contact become
springs and dampers, and the plant is discretized exactly with a zero-order hold on the current (scipy). The
loop's state is z = [θ_l, ω_l, θ_f, ω_f, x_l (5), x_f (5), τ̂e_l(k-1), τ̂e_f(k-1)] and, where the plant side
estimates ω (the default), each arm's last reading and estimate [θ_l(k-1), ω̂_l(k-1), θ_f(k-1), ω̂_f(k-1)];
z_{k+1} = M z_k.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import numpy as np

from encmc_cli.sim import design as d
from encmc_cli.sim.arm import ArmParameters
from encmc_cli.sim.sensing import FrictionModel

if TYPE_CHECKING:
    from encmc_cli.sim.scenarios import Scenario


def _arm_zoh(arm: ArmParameters, stiffness: float, damping: float, Ts: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH discretization of J θ̈ = K i - (a1 + k) θ - (c + b) ω with the spring/damper (k, b) attached."""
    from scipy.signal import cont2discrete  # slow to import: only when an analysis runs

    f_theta, f_omega = arm.friction_slope()
    a = np.array([[0.0, 1.0], [-(f_theta + stiffness) / arm.J, -(f_omega + damping) / arm.J]])
    b = np.array([[0.0], [arm.K / arm.J]])
    ad, bd, *_ = cont2discrete((a, b, np.eye(2), np.zeros((2, 1))), Ts, method="zoh")
    return ad, bd[:, 0]


def closed_loop_matrix(
    phi: np.ndarray,
    Ts: float,
    arm: ArmParameters,
    leader_load: tuple[float, float],
    follower_load: tuple[float, float],
    model: FrictionModel | None = None,
    velocity_pole: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(M, E): z_{k+1} = M z_k + E δψ_k, where δψ = [δψ_l (8), δψ_f (8)] perturbs the controllers' outputs.

    ``leader_load`` and ``follower_load`` are (stiffness, damping) attached to each arm: the operator's
    impedance, and the block's while in contact (zero in free space). ``model`` is the plant side's friction
    model (default: the true arm's). ``velocity_pole`` is the pole a of the plant side's pseudo-differentiator
    (:mod:`encmc_cli.sim.sensing`; None: the true ω): then z also holds each arm's last reading θ_{k-1} and
    estimate ω̂_{k-1}, and the ξ entry ω is ω̂_k = a ω̂_{k-1} + (1 - a)(θ_k - θ_{k-1}) / Ts. The encoder's
    counts are not linear and are left out.
    """
    m_theta, m_omega = (model or arm).friction_slope()
    arms = {"l": (0, 1), "f": (2, 3)}
    x_index = {"l": slice(4, 9), "f": slice(9, 14)}
    prev_tau = {"l": 14, "f": 15}
    sensed = {"l": (16, 17), "f": (18, 19)}  # (θ_{k-1}, ω̂_{k-1}) with a pseudo-differentiator
    other = {"l": "f", "f": "l"}
    n = 16 if velocity_pole is None else 20
    M = np.zeros((n, n))
    E = np.zeros((n, 16))
    for side, load, offset in (("l", leader_load, 0), ("f", follower_load, 8)):
        theta, omega = arms[side]
        # the plant side's ω as a row over z
        omega_row = np.zeros(n)
        if velocity_pole is None:
            omega_row[omega] = 1.0
        else:
            last, estimate = sensed[side]
            a = velocity_pole
            omega_row[[theta, last, estimate]] = (1 - a) / Ts, -(1 - a) / Ts, a
            M[last, theta] = 1.0
            M[estimate] = omega_row
        S = np.zeros((11, n))  # ξ = S z
        S[:5, x_index[side]] = np.eye(5)
        S[d.THETA_OTHER, arms[other[side]][0]] = 1.0
        S[d.THETA_SELF, theta] = 1.0
        S[d.OMEGA_SELF] = omega_row
        S[d.TAU_EXT_OTHER, prev_tau[other[side]]] = 1.0
        S[d.TAU_EXT_SELF, prev_tau[side]] = 1.0
        S[d.FRICTION_SELF] = m_omega * omega_row  # the plant side's friction model, linearized
        S[d.FRICTION_SELF, theta] += m_theta
        psi = phi @ S
        M[x_index[side]] = psi[:5]
        M[prev_tau[side]] = psi[d.TAU_EXT_OUT]
        ad, bd = _arm_zoh(arm, load[0], load[1], Ts)
        M[np.ix_([theta, omega], [theta, omega])] = ad
        M[[theta, omega]] += np.outer(bd, psi[d.CURRENT_OUT])
        E[x_index[side], offset : offset + 5] = np.eye(5)
        E[prev_tau[side], offset + d.TAU_EXT_OUT] = 1.0
        E[[theta, omega], offset + d.CURRENT_OUT] = bd
    return M, E


def scenario_loop(scenario: "Scenario", load: tuple[tuple[float, float], tuple[float, float]],
                  arm: ArmParameters | None = None, model: FrictionModel | ArmParameters | None = None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`closed_loop_matrix` of ``scenario`` under ``load``: its controller, true arm, the plant side's
    friction model and velocity estimate (``arm`` and ``model`` replace the scenario's)."""
    from encmc_cli.sim.sensing import velocity_pole

    ctrl = scenario.controller
    pole = (velocity_pole(scenario.sensing.velocity_cutoff, ctrl.Ts)
            if scenario.sensing.velocity == "difference" else None)
    return closed_loop_matrix(d.controller_matrix(ctrl), ctrl.Ts, arm or scenario.arm, *load,
                              model or scenario.model, pole)


def impulse_response(M: np.ndarray, E: np.ndarray, rows: list[int], horizon: int = 20000) -> np.ndarray:
    """|(M^j E)[rows]| for j = 0, 1, ... until it has decayed: shape (steps, len(rows), perturbations)."""
    terms, total = [], 0.0
    power = E.copy()
    for _ in range(horizon):
        term = np.abs(power[rows])
        terms.append(term)
        total += float(term.sum())
        if term.max() < 1e-12 * max(total, 1e-300):
            break
        power = M @ power
    return np.array(terms)


def spectral_radius(M: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(M))))


def impulse_l1(M: np.ndarray, E: np.ndarray, rows: list[int], horizon: int = 20000) -> np.ndarray:
    """Σ_k |(M^k E)[rows]|, entry by entry: how much a per-step perturbation of each controller output can move
    each output row, summed over all time (the ℓ1 norm of the impulse response, truncated once it has decayed)."""
    total = np.zeros((len(rows), E.shape[1]))
    power = E.copy()
    for _ in range(horizon):
        term = np.abs(power[rows])
        total += term
        if term.max() < 1e-12 * max(total.max(), 1e-300):
            break
        power = M @ power
    return total


def loads(scenario: "Scenario") -> dict[str, tuple[tuple[float, float], tuple[float, float]]]:
    """(leader load, follower load) for the linearizations that matter: free space, and in contact."""
    operator = (scenario.operator.stiffness, scenario.operator.damping)
    env = scenario.environment
    return {"free": (operator, (0.0, 0.0)), "contact": (operator, (env.stiffness, env.damping))}


def spectral_radii(scenario: "Scenario", nominal_plant: bool = False) -> dict[str, float]:
    """Spectral radius of the linearized loop in free space and in contact (< 1: asymptotically stable).

    ``nominal_plant`` uses J̄, K̄ and no friction (neither in the arm nor in the plant side's model) instead of the
    scenario's true arm and model.
    """
    ctrl = scenario.controller
    arm, model = scenario.arm, scenario.model
    if nominal_plant:
        arm = dataclasses.replace(arm, J=ctrl.J_nom, K=ctrl.K_nom, a1=0.0, a2=0.0)
        model = arm
    return {name: spectral_radius(scenario_loop(scenario, pair, arm, model)[0])
            for name, pair in loads(scenario).items()}


def deviation_bound(scenario: "Scenario", output_error: np.ndarray) -> float:
    """A bound on |θ_encrypted - θ_plaintext| from the decoding errors of the controller outputs.

    The encrypted loop is the plaintext one with each step's outputs perturbed by e_k = ψ_Dec+ - Φ ξ: the
    rounding of ξ and Φ to γ-multiples and the few units by which each encoding moves to the nearest element of
    the group, summed over a row of products. Linearized, the deviation obeys δz_{k+1} = M δz_k + E e_k, so

        |δθ_k| = |Σ_j (M^j E e_{k-1-j})_θ| <= Σ_i Σ_j |(M^j E)_θi| |e_{k-1-j,i}|,

    the error sequence of each output convolved with the magnitude of its impulse response to θ_l and θ_f, taken
    at its worst step and over free space and contact. ``output_error`` is that sequence, (steps, 16) as
    [leader (8), follower (8)], measured on the plant side (:attr:`Trace.psi_error`); a (16,) vector of maxima
    gives the looser ℓ1 form Σ_i ||h_i||_1 max_k |e_k,i|. Unlike :func:`quantization_deviation_bound` it uses the
    errors that occurred, not 16.5 units on every product at once. It is exact for the linearized loop and an
    estimate for the true one (friction and contact are not linear, and an encoder's counts are not even
    continuous: the bound assumes continuous angle sensing); tests/loops/test_saving.py checks that the measured
    deviation stays below it over several decades of both gains.
    """
    from scipy.signal import fftconvolve  # slow to import: only when an analysis runs

    errors = np.asarray(output_error, dtype=float)
    worst = 0.0
    for pair in loads(scenario).values():
        M, E = scenario_loop(scenario, pair)
        if errors.ndim == 1:
            worst = max(worst, float(np.max(impulse_l1(M, E, [0, 2]) @ errors)))
            continue
        h = impulse_response(M, E, [0, 2])  # (lags, 2, 16)
        for row in range(2):
            total = np.zeros(errors.shape[0] + h.shape[0] - 1)
            for i in range(errors.shape[1]):
                if errors[:, i].any():
                    total += fftconvolve(errors[:, i], h[:, row, i])
            worst = max(worst, float(total.max()))
    return worst


def quantization_deviation_bound(scenario: "Scenario", xi_max: np.ndarray, shift_units: float) -> float:
    """A bound on |θ_encrypted - θ_plaintext| from the quantization gains, via the linearized loop.

    Each decoded product Φ_ij ξ_j errs by at most |Φ_ij| δξ + |ξ_j| δΦ + δΦ δξ with δ = shift_units / γ (rounding
    plus the nearest-element shift); the row sums give a per-step bound on each controller output, and
    :func:`impulse_l1` carries it to θ_l and θ_f. Linearization makes this an estimate, not a theorem.
    """
    phi = d.controller_matrix(scenario.controller)
    d_xi, d_phi = shift_units / scenario.gains.xi, shift_units / scenario.gains.phi
    # Zero entries count too: Enc(0) holds the nearest subgroup element to 0, i.e. a few units of 1/γΦ.
    per_output = (np.abs(phi) * d_xi + np.asarray(xi_max) * d_phi + d_phi * d_xi).sum(axis=1)
    eps = np.concatenate([per_output, per_output])
    worst = 0.0
    for pair in loads(scenario).values():
        M, E = scenario_loop(scenario, pair)
        worst = max(worst, float(np.max(impulse_l1(M, E, [0, 2]) @ eps)))
    return worst
