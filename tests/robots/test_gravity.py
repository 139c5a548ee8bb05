"""Gravity on the plant side (issue 36): the modelled weight starts the controller state, so that the pitch
link of the yaw-pitch arm does not sag at the start, and it is identified in K̄'s units, so that it leaves no
phantom force in the force channel. tools/pitch_start.py prints the same figures."""

from __future__ import annotations

import numpy as np

from encmc_cli.loops.arms import JointSide, robot_joints
from encmc_cli.loops.saving import run_saving
from encmc_cli.roles.plant import PlantSide
from encmc_cli.sim import design as d
from encmc_cli.sim.scenarios import get_scenario


def test_the_pitch_link_does_not_sag_at_the_start_and_leaves_no_phantom_force() -> None:
    """On main (a zero state, a weight 10 % low) it sagged 0.14 rad in 0.1 s and the follower's τ̂e carried a
    bias of 1.6 mN m; now under 5 mrad over the first 0.2 s (the operator's reference stays within 0.3 mrad of
    0 then) and under 0.5 mN m."""
    pitch = run_saving(get_scenario("arm2-free"))[1]
    first = pitch["t"] <= 0.2 + 1e-9
    assert np.abs(pitch["theta_ref"][first]).max() < 3e-4
    for arm in ("theta_l", "theta_f"):
        assert np.abs(pitch[arm][first]).max() < 5e-3, arm
    assert abs(pitch["tau_hat_f"].mean()) < 5e-4 and abs(pitch["tau_hat_l"].mean()) < 5e-4


def test_the_first_period_holds_the_links_weight() -> None:
    """settle(): the observers at their steady state under Ḡ cos θ and i_prev = Ḡ cos θ / K̄, so that the first
    ψ's τ̂d is the weight, its τ̂e zero and its current the weight's (the arm at rest, no error)."""
    scenario = get_scenario("arm2-free")
    joint = robot_joints(scenario)[1]
    assert joint.name == "pitch" and joint.gravity > 0.01
    plant = PlantSide(None, 1e6, scenario.bounds.for_joint(joint).own(scenario.controller))
    side = JointSide(scenario, joint, plant, 1)
    theta = 0.3
    own = side.own(theta, 0.0)
    weight = joint.gravity * np.cos(own[5])  # at the encoder's reading of θ
    assert own[d.I_PREV] == weight / joint.K_nom
    phi = d.controller_matrix(side.controller)
    xi = np.concatenate((own[: d.N_STATE], [own[5], own[5], own[6], 0.0, own[7], own[8]]))
    psi = phi @ xi
    assert abs(psi[d.TAU_DIST_OUT] - weight) < 1e-9 * weight
    assert abs(psi[d.TAU_EXT_OUT]) < 1e-12 and abs(psi[d.CURRENT_OUT] - weight / joint.K_nom) < 1e-9
    # a joint without a weight starts from zero, as the paper's loop does (the one-axis arm's known answers)
    yaw = JointSide(scenario, robot_joints(scenario)[0], plant, 0)
    assert not yaw.own(theta, 0.0)[: d.N_STATE].any()
