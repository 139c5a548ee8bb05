"""The delay in the linearized loop (sim.stability.delayed_loop_matrix, issue 36): exact discrete delay states,
checked against a period-by-period, sub-step-by-sub-step run of the same linear equations written the way
sim.network runs the loop (which reply's current holds at each sub-step, which reply's state each request
carries), and its margins beside the simulated ones."""

from __future__ import annotations

import numpy as np
import pytest

from encmc_cli.experiments import studies
from encmc_cli.sim import design as d
from encmc_cli.sim import stability
from encmc_cli.sim.scenarios import get_scenario
from encmc_cli.sim.sensing import velocity_pole


def _stepped(scenario, load, delay: float, z_arms: np.ndarray, periods: int,  # noqa: ANN001
             substeps: int = 40) -> np.ndarray:
    """[θ_l, ω_l, θ_f, ω_f] after ``periods`` of the linear loop, from the arms at ``z_arms`` and every
    controller state, reply and sensing state at zero: each arm integrated over sub-steps of Ts / ``substeps``
    (exact ZOH of each), the current at each sub-step that of the reply whose slot [t_j + delay, t_j+1 + delay)
    holds it (none yet: zero), each request's state and τ̂e the newest reply's arrived before t_j."""
    ctrl = scenario.controller
    Ts, phi = ctrl.Ts, d.controller_matrix(ctrl)
    a = velocity_pole(scenario.sensing.velocity_cutoff, Ts)
    dt = Ts / substeps
    slopes = scenario.model.friction_slope()
    steps = {side: stability._arm_zoh(scenario.arm, *load[n], dt) for n, side in enumerate("lf")}
    state = {"l": z_arms[:2].copy(), "f": z_arms[2:].copy()}
    last = {side: state[side][0] for side in "lf"}  # θ_k-1 (the first period: as now)
    estimate = {"l": 0.0, "f": 0.0}
    replies: dict[str, list[np.ndarray]] = {"l": [], "f": []}  # ψ of each period, in order
    for j in range(periods):
        arrived = [k for k in range(j) if k * Ts + delay < j * Ts - 1e-12]
        newest = max(arrived) if arrived else None
        omega_hat = {}
        for side in "lf":
            omega_hat[side] = a * estimate[side] + (1 - a) * (state[side][0] - last[side]) / Ts
        for side, other in (("l", "f"), ("f", "l")):
            x = replies[side][newest][:5] if newest is not None else np.zeros(5)
            tau_self = replies[side][newest][d.TAU_EXT_OUT] if newest is not None else 0.0
            tau_other = replies[other][newest][d.TAU_EXT_OUT] if newest is not None else 0.0
            theta = state[side][0]
            friction = slopes[0] * theta + slopes[1] * omega_hat[side]
            xi = np.concatenate((x, [state[other][0], theta, omega_hat[side], tau_other, tau_self, friction]))
            replies[side].append(phi @ xi)
        for side in "lf":
            last[side], estimate[side] = state[side][0], omega_hat[side]
        for n in range(substeps):
            t = j * Ts + n * dt
            slot = int(np.floor((t - delay) / Ts + 1e-9))
            for side in "lf":
                current = replies[side][slot][d.CURRENT_OUT] if slot >= 0 else 0.0
                ad, bd = steps[side]
                state[side] = ad @ state[side] + bd * current
    return np.concatenate((state["l"], state["f"]))


@pytest.mark.parametrize("delay", [0.0, 0.005, 0.0125, 0.02, 0.0275])
def test_the_delayed_model_is_the_loop_the_network_runs(delay: float) -> None:
    """M^K z_0 equals the stepped run to rounding, for delays of none, fractions of a period, one period (the
    pipelined state) and more than one; free space and contact."""
    scenario = get_scenario("contact")
    ctrl = scenario.controller
    pole = velocity_pole(scenario.sensing.velocity_cutoff, ctrl.Ts)
    for load in stability.loads(scenario).values():
        M = stability.delayed_loop_matrix(d.controller_matrix(ctrl), ctrl.Ts, scenario.arm, *load, delay,
                                          scenario.model, pole)
        z = np.zeros(M.shape[0])
        z[:4] = [0.01, 0.0, -0.02, 0.0]
        z[[4, 6]] = z[[0, 2]]  # the last readings: the arms at rest there
        expected = _stepped(scenario, load, delay, z[:4], 30)
        np.testing.assert_allclose((np.linalg.matrix_power(M, 30) @ z)[:4], expected, rtol=1e-7, atol=1e-12)


def test_at_zero_delay_it_is_the_undelayed_loop() -> None:
    for name in ("free", "contact"):
        scenario = get_scenario(name)
        ctrl = scenario.controller
        pole = velocity_pole(scenario.sensing.velocity_cutoff, ctrl.Ts)
        for load in stability.loads(scenario).values():
            delayed = stability.delayed_loop_matrix(d.controller_matrix(ctrl), ctrl.Ts, scenario.arm, *load, 0.0,
                                                    scenario.model, pole)
            plain = stability.scenario_loop(scenario, load)[0]
            assert stability.spectral_radius(delayed) == pytest.approx(stability.spectral_radius(plain), abs=1e-12)


def test_the_linearized_margins_beside_the_simulated_ones() -> None:
    """The delay study reports the linearized margins: about rest (friction's slope damps the loop) and without
    friction (a moving arm's slope is near zero). The simulated free-space margin lies between the two; in
    contact the block's stiffness keeps even the frictionless loop stable to about a period."""
    result = studies.delay_study(delays=[0.0, 0.0025, 0.005, 0.0075], overrides={"duration": 4.0},
                                 scenarios=("free",))
    free = result["margins"]["free"]
    linear = free["linearized"]
    assert linear["no_friction"]["margin"] == 0.00025 < free["margin"] == 0.005
    assert linear["at_rest"] == {"margin": 0.0075, "first_unstable": None}  # stable over the study's delays
    assert stability.delay_margins(get_scenario("free"), longest=0.04)["free"]["margin"] > 0.02
    contact = stability.delay_margins(get_scenario("contact"), longest=0.04, nominal_plant=True)["contact"]
    assert 0.015 < contact["margin"] < 0.025
