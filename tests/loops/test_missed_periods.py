"""What a joint commands in a period without a reply (faults.on_miss, faults.ramp; DESIGN.md section 6): the last
current held, then ramped to zero, or zero at once; the controller state's i is then the current applied, so the
observers (K̄ i_prev) are not told of a current the arm never got. In a contact, holding keeps the follower on the
block where zero current lets it spring back."""

from __future__ import annotations

import numpy as np
import pytest

from encmc_cli.errors import SafeStop
from encmc_cli.loops.arms import JointSide, robot_joints, joint_bounds
from encmc_cli.loops.saving import run_saving
from encmc_cli.roles.plant import PlantSide
from encmc_cli.sim import design as d
from encmc_cli.sim.scenarios import SCENARIOS


def _joint(changes: dict) -> JointSide:
    scenario = SCENARIOS["contact"].override(changes)
    plant = PlantSide(None, scenario.gains.xi, joint_bounds(scenario))
    return JointSide(scenario, robot_joints(scenario)[0], plant, 1)


def _psi(current: float) -> np.ndarray:
    psi = np.arange(1.0, 9.0)
    psi[d.CURRENT_OUT] = psi[d.I_PREV] = current
    return psi


def test_a_missed_period_holds_the_last_current_and_further_misses_ramp_it_to_zero() -> None:
    side = _joint({"faults.ramp": 0.06})  # three periods of 20 ms
    psi = _psi(0.004)
    assert side.apply(psi) == 0.004
    state = side.x.copy()
    currents = [side.apply(None) for _ in range(5)]
    assert currents == pytest.approx([0.004, 0.004 * 2 / 3, 0.004 / 3, 0, 0])
    assert side.x[d.I_PREV] == currents[-1]  # the observers see what was applied
    assert np.array_equal(side.x[: d.I_PREV], state[: d.I_PREV])  # the rest of the state kept
    assert psi[d.I_PREV] == 0.004  # the reply itself (which a trace keeps) is not rewritten
    assert side.apply(_psi(-0.002)) == -0.002 and side.apply(None) == -0.002  # a reply resets the ramp


def test_zero_current_on_a_miss_is_a_choice_and_the_state_then_says_zero() -> None:
    side = _joint({"faults.on_miss": "zero"})
    side.apply(_psi(0.004))
    assert side.apply(None) == 0.0 and side.x[d.I_PREV] == 0.0


def test_in_contact_under_loss_holding_keeps_the_follower_on_the_block() -> None:
    """Contact with 20 % of the replies lost (the issue's case): with the current held (and ramped over the
    default 0.2 s) the follower's error stays within 25 mrad and its peak contact torque within 10 % of the
    lossless run's; with zero current, 196 mrad and 2.7 times the torque (the follower springs back and hits)."""
    base = SCENARIOS["contact"]
    lossless = run_saving(base)[0]
    lossy = {"network.loss": 0.2, "network.seed": 0}
    # with zero current the leader, released under the operator's push, runs past its velocity limit: the plant
    # side stops the run; with the limit lifted, the run shows what zero current does to the contact
    with pytest.raises(SafeStop, match="velocity bound 10 rad/s"):
        run_saving(base.override({**lossy, "faults.on_miss": "zero"}))
    runs = {policy: run_saving(base.override({**lossy, "faults.on_miss": policy, "arm.velocity_limit": 1e3}))[0]
            for policy in ("hold", "zero")}

    def error(t) -> float:  # noqa: ANN001
        return float(np.max(np.abs(t["theta_l"] - t["theta_f"])))

    def peak(t) -> float:  # noqa: ANN001
        return float(np.max(np.abs(t["tau_f"])))

    assert error(runs["hold"]) < 0.025 and error(runs["hold"]) < error(runs["zero"])
    assert abs(peak(runs["hold"]) / peak(lossless) - 1) < 0.10 < abs(peak(runs["zero"]) / peak(lossless) - 1)


def test_a_controller_that_stops_answering_mid_contact_lets_the_follower_down_gently() -> None:
    """The controller side falls silent at step 400 (3 s into the contact): the held current ramps down, the
    misses end the run after 10 periods, the plant side's fallback holds the arm where it is, then zero current.
    The follower never presses harder than before, and never springs back (on zero current at once it did)."""
    from encmc_cli.errors import ControllerLost, ControllerMiss
    from encmc_cli.loops.arms import FOLLOWER, LEADER, make_robot
    from encmc_cli.loops.saving import saving_steps
    from encmc_cli.roles.controller import ControllerSide
    from encmc_cli.roles.plant import LoopOptions

    class FallsSilent(ControllerSide):  # an in-process controller side whose replies stop coming at step 400
        def __init__(self, *parameters) -> None:  # noqa: ANN002
            super().__init__(*parameters)
            self.k = 0

        def submit(self, own, other) -> None:  # noqa: ANN001
            super().submit(own, other)
            self.k += 1

        def collect(self):  # noqa: ANN201
            if self.k > 400:
                raise ControllerMiss("no reply within the period")
            return super().collect()

    scenario = SCENARIOS["contact"]
    leader, follower = make_robot(scenario, LEADER), make_robot(scenario, FOLLOWER)
    seen = []
    hold = follower.hold

    def watched(Ts: float) -> None:
        hold(Ts)
        seen.append((follower.read()[0][0], follower.read()[1][0], follower.true_external_torque()[0]))

    follower.hold = watched
    with pytest.raises(ControllerLost, match="missed 10 consecutive periods, the last at step 409"):
        for _ in saving_steps(scenario, None, LoopOptions(max_misses=10), controllers=FallsSilent,
                              robots=(leader, follower)):
            pass
    theta, omega, torque = np.array(seen).T
    assert torque[:400].max() > 0.01  # it was pressing on the block, the press still rising
    assert torque[400:].max() <= 1.001 * torque[:400].max()  # never harder after the loss (the held period:
    assert torque[-2] < 0.6 * torque[:400].max()  # 1e-6 of it), then down to half and held there
    assert np.abs(omega[400:]).max() < 0.1 and np.ptp(theta[400:]) < 0.01  # no spring-back
    assert len(seen) == 409 + 25 + 1  # periods 0-408 (the tenth miss, at 409, ends it), the fallback, the stop
