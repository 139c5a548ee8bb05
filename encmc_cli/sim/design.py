"""The four-channel bilateral controller Φ = [[A_c, B_c], [C_c, D_c]] (8x11), built from physical parameters.

Paper section 2.3 (and Takanashi et al. 2023 for the derivation). Per arm, with x = [e, ė, q, z, i] and
v = [θ_other, θ_self, ω_self, τ̂e_other, τ̂e_self, f_self], the controller is ψ = Φ ξ with ξ = [x; v] and
ψ = [x_next; u], u = [τ̂d, τ̂e, i]:

- position error e = θ_other - θ_self (row 1) and its backward difference ė over Ts (row 2);
- disturbance observer (DOB): τ̂d = LPF(K̄ i_prev + J̄ g ω) - J̄ g ω, LPF = g/(s+g) discretized by Tustin
  (state q, rows 3 and C row 1);
- reaction-force observer (RFOB): τ̂e = LPF(K̄ i_prev + J̄ g ω - f) - J̄ g ω (state z, rows 4 and C row 2);
- current: i = (J̄/K̄) [½(Kp e + Kd ė) - ½ Kf (τ̂e_self + τ̂e_other)] + τ̂d / K̄, with the new e and ė,
  (row 5 of A_c/B_c, which stores i for the observers, and C_c/D_c row 3).

The observers' low-pass filter is discretized by Tustin (:func:`bilinear`, scipy's formula);
with J̄ = 4.1e-5, K̄ = 0.5, g = 50, Ts = 0.02 the result carries every legible printed digit of the paper's
matrices. The paper's printed current row is internally inconsistent (D_c row 3 repeats B_c row 4), so the gains
Kp, Kd, Kf are ours; see :data:`DEFAULT_GAINS` in :class:`ControllerParameters`.
"""

from __future__ import annotations

from dataclasses import dataclass

from functools import lru_cache

import numpy as np

from encmc_cli.config import default

# Column indices of ξ = [x; v] and row indices of ψ = [x_next; u].
E, E_DOT, Q, Z, I_PREV = range(5)
THETA_OTHER, THETA_SELF, OMEGA_SELF, TAU_EXT_OTHER, TAU_EXT_SELF, FRICTION_SELF = range(5, 11)
TAU_DIST_OUT, TAU_EXT_OUT, CURRENT_OUT = range(5, 8)
N_STATE, N_INPUT, N_OUTPUT = 5, 6, 3
XI_NAMES = ("e", "e_dot", "q", "z", "i_prev", "theta_other", "theta_self", "omega_self", "tau_ext_other",
            "tau_ext_self", "friction_self")
PSI_NAMES = ("e", "e_dot", "q", "z", "i", "tau_dist", "tau_ext", "current")


@dataclass(frozen=True)
class ControllerParameters:
    """Nominal plant, observer cutoff, sampling period and feedback gains (SI units).

    Defaults: J̄, K̄, g and Ts are the paper's (they reproduce its printed matrices). Kp = 2500 s^-2 and
    Kd = 100 s^-1 put the position-error mode at ω_n = 50 rad/s with ζ = 1 (critically damped in continuous
    time; its discrete poles stay inside the unit circle at Ts = 20 ms), Kf = 1.2e4 (N m s^2)^-1 makes the force
    channel's loop gain Kf J̄ ~ 0.5. The paper's printed -0.615 implies Kd = 300 s^-1, which with Kp = 5000 is
    unstable at 20 ms in our simulation: see tests/sim/test_design.py.

    ``feedforward``: the input f is the plant side's model of every torque on the joint but the current and the
    external one (its friction model and, for an arm modelled whole, gravity and the links' coupling from the
    arm's inverse dynamics), and enters as feedforward: the DOB estimates what the model leaves out (its input
    is K̄ i_prev + J̄ g ω - f, as the RFOB's), and the current adds f / K̄. Without it (the paper's Φ), f enters
    the RFOB only and the DOB absorbs gravity and coupling itself.
    """

    J_nom: float = default("controller.J_nom")
    K_nom: float = default("controller.K_nom")
    g: float = default("controller.g")
    Ts: float = default("controller.Ts")
    Kp: float = default("controller.Kp")
    Kd: float = default("controller.Kd")
    Kf: float = default("controller.Kf")
    feedforward: bool = False


def bilinear(a: np.ndarray, b: np.ndarray, c: np.ndarray, d: np.ndarray, Ts: float):
    """Tustin (bilinear) discretization of (A, B, C, D): the generalized bilinear transform with α = 1/2,
    the same formula as ``scipy.signal.cont2discrete(..., method="bilinear")`` (tests/sim/test_design.py checks
    that they agree). Written out because importing scipy.signal costs every command more than recording a
    short session at 128 bits takes; scipy still does the zero-order-hold discretization of the stability
    analysis."""
    n = a.shape[0]
    ima = np.eye(n) - 0.5 * Ts * a
    ad = np.linalg.solve(ima, np.eye(n) + 0.5 * Ts * a)
    bd = np.linalg.solve(ima, Ts * b)
    cd = np.linalg.solve(ima.T, c.T).T
    dd = d + 0.5 * c @ bd
    return ad, bd, cd, dd


@lru_cache(maxsize=32)
def observer_filter(g: float, Ts: float) -> tuple[float, float, float, float]:
    """Tustin discretization (a, b, c, d) of the low-pass g/(s+g): q' = a q + b w, y = c q + d w."""
    ad, bd, cd, dd = bilinear(np.array([[-g]]), np.array([[g]]), np.array([[1.0]]), np.array([[0.0]]), Ts)
    return float(ad[0, 0]), float(bd[0, 0]), float(cd[0, 0]), float(dd[0, 0])


def controller_matrix(params: ControllerParameters = ControllerParameters()) -> np.ndarray:
    """Φ (8x11) of eq. (7)-(8) from the physical parameters; the same Φ serves leader and follower."""
    J, K, g, Ts = params.J_nom, params.K_nom, params.g, params.Ts
    a, b, c, d = observer_filter(g, Ts)
    phi = np.zeros((N_STATE + N_OUTPUT, N_STATE + N_INPUT))

    # e_next = θ_other - θ_self;  ė_next = (e_next - e) / Ts
    phi[E, [THETA_OTHER, THETA_SELF]] = 1.0, -1.0
    phi[E_DOT, E] = -1.0 / Ts
    phi[E_DOT, [THETA_OTHER, THETA_SELF]] = 1.0 / Ts, -1.0 / Ts

    # Observers: LPF of w = K̄ i_prev + J̄ g ω (- f for the RFOB, and for the DOB with feedforward), output
    # minus J̄ g ω.
    for state, out, with_friction in ((Q, TAU_DIST_OUT, params.feedforward), (Z, TAU_EXT_OUT, True)):
        phi[state, state] = a
        phi[state, I_PREV] = b * K
        phi[state, OMEGA_SELF] = b * J * g
        phi[out, state] = c
        phi[out, I_PREV] = d * K
        phi[out, OMEGA_SELF] = d * J * g - J * g
        if with_friction:
            phi[state, FRICTION_SELF] = -b
            phi[out, FRICTION_SELF] = -d

    # Current from the new e and ė (rows E and E_DOT of ψ), the previous reaction forces and τ̂d.
    row = (J / K) * (0.5 * params.Kp * phi[E] + 0.5 * params.Kd * phi[E_DOT]) + phi[TAU_DIST_OUT] / K
    row[[TAU_EXT_SELF, TAU_EXT_OTHER]] += -(J / K) * 0.5 * params.Kf
    if params.feedforward:  # the modelled torque itself, which the DOB then leaves out
        row[FRICTION_SELF] += 1.0 / K
    phi[CURRENT_OUT] = row
    phi[I_PREV] = row  # the state i holds the current just commanded, for the observers' next step
    return phi


def split(phi: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(A_c, B_c, C_c, D_c) of Φ."""
    return phi[:N_STATE, :N_STATE], phi[:N_STATE, N_STATE:], phi[N_STATE:, :N_STATE], phi[N_STATE:, N_STATE:]
