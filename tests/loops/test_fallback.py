"""The plant side's local fallback after a safe stop (loops.arms.RobotSide.hold_still, DESIGN.md section 6): a
position hold in plaintext whose current saturates at the joint's bound, which lets go of an arm that is past
its bounds (nothing commanded), and which starts from the refused period's own reading."""

from __future__ import annotations

import numpy as np

from encmc_cli.loops.arms import FOLLOWER, make_arm
from encmc_cli.loops.faults import MissedPeriods
from encmc_cli.roles.plant import LoopOptions
from encmc_cli.sim import design as d
from encmc_cli.sim.scenarios import get_scenario


def _arm(changes: dict):  # noqa: ANN202
    scenario = get_scenario("free").override(changes)
    side = make_arm(scenario, None, LoopOptions(), FOLLOWER, None, None, MissedPeriods(3))
    commands: list[np.ndarray] = []
    command = side.robot.command
    side.robot.command = lambda current: (commands.append(np.array(current)), command(current))
    return scenario, side, commands


def test_the_fallback_lets_go_of_an_arm_beyond_its_bounds() -> None:
    """At rest within its bounds the arm is held; standing past ±bounds.theta (a braking current would not be
    refused as such), the fallback commands nothing and says so."""
    scenario, side, commands = _arm({"bounds.theta": 0.5})
    side.robot.place(np.array([0.4]))
    side.own(side.robot.read())
    assert side.hold_still(scenario.Ts, True) and len(commands) == 1
    side.robot.place(np.array([0.52]))
    assert not side.hold_still(scenario.Ts, False) and len(commands) == 1


def test_the_fallback_brakes_with_its_current_saturated_at_the_bound() -> None:
    """An arm moving at 5 rad/s when the fallback begins: the hold brakes it with the joint's whole current (here
    a limit of 2 mA), and the state's i is the current applied; within the fallback's 0.5 s it is all but at
    rest (from 5 rad/s to under 0.1)."""
    scenario, side, commands = _arm({"arm.current_limit": 0.002})
    arm = side.robot._arm
    side.robot.place(np.array([0.0]))
    side.own(side.robot.read())
    arm.theta, arm.omega = 0.1, 5.0  # a period at 5 rad/s: the two readings tell the fallback
    side.robot._sample()
    side.own(side.robot.read())
    assert side.hold_still(scenario.Ts, True)
    assert commands[0][0] == -0.002 and side.joints[0].x[d.I_PREV] == -0.002
    for _ in range(24):
        assert side.hold_still(scenario.Ts, False)
    assert abs(arm.omega) < 0.1 and max(abs(float(c[0])) for c in commands) == 0.002
