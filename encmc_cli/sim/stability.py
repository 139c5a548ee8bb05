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
        S = _controller_input(M, (theta, omega), sensed[side] if velocity_pole is not None else None,
                              velocity_pole, Ts, arms[other[side]][0], x_index[side].start, prev_tau[side],
                              prev_tau[other[side]], (m_theta, m_omega))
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


def _controller_input(M: np.ndarray, arm: tuple[int, int], sensed: tuple[int, int] | None,
                      velocity_pole: float | None, Ts: float, theta_other: int, x_at: int, tau_self: int,
                      tau_other: int, slopes: tuple[float, float]) -> np.ndarray:
    """S with ξ = S z for one arm, its θ and ω at ``arm`` in z, its controller state from ``x_at`` on and the τ̂e
    it sends at ``tau_self``, the other arm's θ and τ̂e at ``theta_other`` and ``tau_other``; the plant side's
    ω̂ = a ω̂_k-1 + (1 - a)(θ_k - θ_k-1) / Ts where ``sensed`` holds (θ_k-1, ω̂_k-1), whose rows of ``M`` it
    fills (None: the true ω), and the friction model linearized with ``slopes`` (∂f/∂θ, ∂f/∂ω)."""
    theta, omega = arm
    n = M.shape[0]
    omega_row = np.zeros(n)  # the plant side's ω as a row over z
    if sensed is None:
        omega_row[omega] = 1.0
    else:
        last, estimate = sensed
        a = velocity_pole
        omega_row[[theta, last, estimate]] = (1 - a) / Ts, -(1 - a) / Ts, a
        M[last, theta] = 1.0
        M[estimate] = omega_row
    S = np.zeros((11, n))
    S[:5, x_at : x_at + 5] = np.eye(5)
    S[d.THETA_OTHER, theta_other] = 1.0
    S[d.THETA_SELF, theta] = 1.0
    S[d.OMEGA_SELF] = omega_row
    S[d.TAU_EXT_OTHER, tau_other] = 1.0
    S[d.TAU_EXT_SELF, tau_self] = 1.0
    S[d.FRICTION_SELF] = slopes[1] * omega_row  # the plant side's friction model, linearized
    S[d.FRICTION_SELF, theta] += slopes[0]
    return S


def delayed_loop_matrix(
    phi: np.ndarray,
    Ts: float,
    arm: ArmParameters,
    leader_load: tuple[float, float],
    follower_load: tuple[float, float],
    delay: float,
    model: FrictionModel | None = None,
    velocity_pole: float | None = None,
) -> np.ndarray:
    """M of z_{k+1} = M z_k for the loop of :func:`closed_loop_matrix` with a round trip of ``delay`` seconds
    between the plant and the controller sides, as :mod:`encmc_cli.sim.network` runs it (exact discrete delay
    states; the simulation applies a reply from the first integration sub-step at or after its arrival, so the
    two are the same loop where the delay is a whole number of sub-steps, 0.5 ms by default):

    with delay = m Ts + τ (0 <= τ < Ts), reply j governs the slot [t_j + delay, t_j+1 + delay), so in period
    j the arm holds reply j-m-1's current for τ and reply j-m's for the rest:
    [θ, ω]_j+1 = A_d [θ, ω]_j + B_1 i_j-m-1 + B_0 i_j-m, with B_0 = ∫_0^(Ts-τ) e^(As) ds B and B_1 =
    e^(A (Ts-τ)) ∫_0^τ e^(As) ds B (their sum is the ZOH's B_d); and the request of period j carries the
    state x and τ̂e of the newest reply arrived before t_j, reply j-m-1 (at one period of delay the controller
    state is a period old: a pipelined loop). z = [θ_l, ω_l, θ_f, ω_f], the sensing states as in
    :func:`closed_loop_matrix`, then the last m+1 replies of each arm, [x (5), τ̂e, i] each, newest first. At
    zero delay its eigenvalues are :func:`closed_loop_matrix`'s (and zeros)."""
    m = int(np.floor(delay / Ts + 1e-9))
    tau = max(0.0, delay - m * Ts)
    m_theta, m_omega = (model or arm).friction_slope()
    arms = {"l": (0, 1), "f": (2, 3)}
    sensed = {"l": (4, 5), "f": (6, 7)}
    other = {"l": "f", "f": "l"}
    base = 4 if velocity_pole is None else 8
    slots = m + 1

    def reply(side: str, r: int) -> int:  # where reply j-r (r = 1 … m+1) of ``side`` starts in z
        return base + ((r - 1) * 2 + (0 if side == "l" else 1)) * 7

    n = base + 2 * 7 * slots
    M = np.zeros((n, n))
    for side, load in (("l", leader_load), ("f", follower_load)):
        theta, omega = arms[side]
        oldest, oldest_other = reply(side, slots), reply(other[side], slots)
        # ξ_j = S z_j: the state and τ̂e of reply j-m-1
        S = _controller_input(M, (theta, omega), sensed[side] if velocity_pole is not None else None,
                              velocity_pole, Ts, arms[other[side]][0], oldest, oldest + 5, oldest_other + 5,
                              (m_theta, m_omega))
        psi = phi @ S
        newest = reply(side, 1)
        M[newest : newest + 5] = psi[:5]
        M[newest + 5] = psi[d.TAU_EXT_OUT]
        M[newest + 6] = psi[d.CURRENT_OUT]
        for r in range(1, slots):  # the older replies move one place on
            M[reply(side, r + 1) : reply(side, r + 1) + 7] = np.eye(7, n, reply(side, r))
        ad, _ = _arm_zoh(arm, load[0], load[1], Ts)
        _, b0 = _arm_zoh(arm, load[0], load[1], Ts - tau)
        b1 = np.zeros(2)
        if tau > 0:
            late, part = _arm_zoh(arm, load[0], load[1], Ts - tau)[0], _arm_zoh(arm, load[0], load[1], tau)[1]
            b1 = late @ part
        M[np.ix_([theta, omega], [theta, omega])] = ad
        current = psi[d.CURRENT_OUT] if m == 0 else np.eye(1, n, reply(side, m) + 6)[0]  # reply j-m's current
        M[[theta, omega]] += np.outer(b0, current)
        M[[theta, omega]] += np.outer(b1, np.eye(1, n, oldest + 6)[0])  # reply j-m-1's, for τ
    return M


def delay_margins(scenario: "Scenario", step: float = 2.5e-4, longest: float | None = None,
                  nominal_plant: bool = False) -> dict[str, dict]:
    """The linearized loop's delay margin in free space and in contact: the largest delay, on a grid of
    ``step`` seconds up to ``longest`` (default 2 Ts), before the first at which its spectral radius reaches 1
    (:func:`delayed_loop_matrix`), and that first delay (None: stable over the whole grid). ``nominal_plant``
    as in :func:`spectral_radii`: without friction, whose slope at rest damps the linearized loop far more than
    a moving arm's friction does."""
    from encmc_cli.sim.sensing import velocity_pole

    ctrl = scenario.controller
    pole = (velocity_pole(scenario.sensing.velocity_cutoff, ctrl.Ts)
            if scenario.sensing.velocity == "difference" else None)
    phi = d.controller_matrix(ctrl)
    arm, model = _plant(scenario, nominal_plant)
    grid = np.arange(0.0, (longest if longest is not None else 2 * ctrl.Ts) + step / 2, step)
    out = {}
    for name, (leader, follower) in loads(scenario).items():
        margin, first = None, None
        for delay in grid:
            rho = spectral_radius(delayed_loop_matrix(phi, ctrl.Ts, arm, leader, follower, float(delay), model,
                                                      pole))
            if rho >= 1.0:
                first = float(delay)
                break
            margin = float(delay)
        out[name] = {"margin": margin, "first_unstable": first}
    return out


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
    arm, model = _plant(scenario, nominal_plant)
    return {name: spectral_radius(scenario_loop(scenario, pair, arm, model)[0])
            for name, pair in loads(scenario).items()}


def _plant(scenario: "Scenario", nominal: bool) -> tuple[ArmParameters, FrictionModel | ArmParameters]:
    """(arm, the plant side's friction model) of a linearization: the scenario's, or with ``nominal`` J̄, K̄ and
    no friction in either."""
    if not nominal:
        return scenario.arm, scenario.model
    ctrl = scenario.controller
    arm = dataclasses.replace(scenario.arm, J=ctrl.J_nom, K=ctrl.K_nom, a1=0.0, a2=0.0)
    return arm, arm


def deviation_estimate(scenario: "Scenario", output_error: np.ndarray) -> float:
    """An estimate of |θ_encrypted - θ_plaintext| from the decoding errors of the controller outputs: a bound for
    the loop linearized at rest, an estimate for the true one (what it is not is said at the end).

    The encrypted loop is the plaintext one with each step's outputs perturbed by e_k = ψ_Dec+ - Φ ξ: the
    rounding of ξ and Φ to γ-multiples and the few units by which each encoding moves to the nearest element of
    the group, summed over a row of products. Linearized, the deviation obeys δz_{k+1} = M δz_k + E e_k, so

        |δθ_k| = |Σ_j (M^j E e_{k-1-j})_θ| <= Σ_i Σ_j |(M^j E)_θi| |e_{k-1-j,i}|,

    the error sequence of each output convolved with the magnitude of its impulse response to θ_l and θ_f, taken
    at its worst step and over free space and contact. ``output_error`` is that sequence, (steps, 16) as
    [leader (8), follower (8)], measured on the plant side (:attr:`Trace.psi_error`); a (16,) vector of maxima
    gives the looser ℓ1 form Σ_i ||h_i||_1 max_k |e_k,i|. Unlike :func:`quantization_deviation_estimate` it uses the
    errors that occurred, not 16.5 units on every product at once. It is exact for the linearized loop and an
    estimate for the true one (friction and contact are not linear, and an encoder's counts are not even
    continuous: the bound assumes continuous angle sensing); tests/loops/test_saving.py checks that the measured
    deviation stays below it over several decades of both gains. It is not a guarantee: with the friction slope of a
    moving arm (a2 a3 / (1 + (a3 ω + a4)²) falls from its value at rest) the loop's ℓ1 gain rises about 1.7x (a
    review measured 12.2 to 20.7), and the worse of two linearizations (free space, contact) does not bound a loop
    that switches between them; proving one would need a small-gain or switched-system argument over the whole slope
    range, which encmc does not make. Hence "estimate" wherever it is reported (``encmc study quantization``, docs).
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


def quantization_deviation_estimate(scenario: "Scenario", xi_max: np.ndarray, shift_units: float) -> float:
    """An a-priori estimate of |θ_encrypted - θ_plaintext| from the quantization gains, via the linearized loop.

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
