"""The six-joint arm with its whole dynamics (robots/models/ur5e.xml): the plant side's own MuJoCo model gives
every joint's gravity and coupling as feedforward, each joint's J̄ is its inertia at the start pose, and the
encrypted loops copy the leader on every joint and scale a joint's force without the key."""

from __future__ import annotations

import numpy as np
import pytest

import encmc_cli as encmc
from encmc_cli.loops.arms import joint_controller, joint_phis, robot_joints
from encmc_cli.robots.mujoco import MujocoArmModel, MujocoRobot, load_model, start_inertias
from encmc_cli.sim import design as d
from encmc_cli.sim.scenarios import get_scenario

JOINTS = ["shoulder_pan", "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3"]


def test_the_joints_take_their_inertia_at_the_start_pose_and_declare_the_arms_ratings() -> None:
    joints = robot_joints(get_scenario("ur5e-free"))
    assert [j.name for j in joints] == JOINTS
    inertia = start_inertias(load_model("ur5e"))
    assert [j.J_nom for j in joints] == pytest.approx(list(inertia))
    assert inertia[1] > inertia[2] > inertia[3] > 0 and inertia[0] > 3.0  # the shoulder's arm stretched out
    # 150 N m on the size-3 joints, 28 N m on the wrists: current limit times K̄
    assert [round(j.current_limit * j.K_nom) for j in joints] == [156, 156, 156, 29, 29, 29]
    assert all(j.velocity_limit == pytest.approx(3.14) and j.gravity == 0 for j in joints)
    assert joints[2].position_limits == pytest.approx((-3.1416, 3.1416))


def test_the_arm_model_is_the_inverse_dynamics_at_the_state_read() -> None:
    """At rest, the arm model's torques hold the arm: commanding them as currents through the true gear
    leaves the simulated arm (whose own gear is 4 % below K̄) nearly still."""
    model = MujocoArmModel("ur5e")
    theta = np.array([0.3, -0.4, 0.8, -0.2, 0.5, 0.1])
    torques = model.torques(theta, np.zeros(6))
    assert abs(torques[1]) > 20 and abs(torques[0]) < 1e-9  # gravity loads the shoulder's lift, not its pan
    # a velocity adds Coriolis and centrifugal torques on the other joints
    moving = model.torques(theta, np.array([0, 2.0, 0, 0, 0, 0]))
    assert abs(moving[2] - torques[2]) > 0.5
    robot = MujocoRobot("ur5e", 0.02, 40)
    robot.place(theta)
    gears = robot.model.actuator_gear[:, 0]
    for _ in range(10):
        robot.command(model.torques(*robot.read()) / gears)
        robot.hold(0.02)
    # friction holds it too; what is left is the integrator's drift over 0.2 s
    assert np.max(np.abs(robot.read()[0] - theta)) < 1e-3


def test_a_modelled_joints_controller_takes_its_torques_as_feedforward() -> None:
    scenario = get_scenario("ur5e-free")
    joint = robot_joints(scenario)[1]
    params = joint_controller(scenario, joint, modelled=True)
    assert params.feedforward and params.Kf * params.J_nom == pytest.approx(
        scenario.controller.Kf * scenario.controller.J_nom)  # the scenario's force-channel loop gain
    phi = d.controller_matrix(params)
    plain = d.controller_matrix(joint_controller(scenario, joint))
    # the DOB leaves the modelled torque out, as the RFOB does, and the current adds it through K̄
    assert phi[d.Q, d.FRICTION_SELF] == phi[d.Z, d.FRICTION_SELF] != 0 and plain[d.Q, d.FRICTION_SELF] == 0
    assert phi[d.CURRENT_OUT, d.FRICTION_SELF] == pytest.approx((1 + phi[d.TAU_DIST_OUT, d.FRICTION_SELF])
                                                               / params.K_nom)  # f / K̄, less the DOB's share
    assert [p.shape for p in joint_phis(scenario, modelled=True)] == [(8, 11)] * 6


@pytest.mark.parametrize("seed", [11, 15])
def test_the_free_motion_runs_to_its_end_whatever_the_seed(seed: int) -> None:
    """The operator's seeded motion at the scenario's own duration: the operator and the arm together never swing
    the shoulder's pan toward its velocity rating (with an underdamped operator these two seeds did, and the plant
    side stopped the loop at 11 and 15 s); plaintext, as the dynamics do not depend on the key."""
    from encmc_cli.loops.saving import saving_steps

    scenario = encmc.build_scenario("ur5e-free", seed=seed)
    periods = list(saving_steps(scenario, None))
    assert len(periods) == scenario.steps
    rating = robot_joints(scenario)[0].velocity_limit
    assert max(abs(period[0].omega_l) for period in periods) < 0.7 * rating


@pytest.fixture(scope="module")
def contact(tmp_path_factory, sk128) -> dict:  # noqa: ANN001
    """A recording of the six-joint arm pressing its forearm on the block, its truth, and the archive scaled
    on the shoulder's pan by α = (1, 2)."""
    folder = tmp_path_factory.mktemp("ur5e")
    scenario = encmc.build_scenario("ur5e-contact", duration=12.0, seed=4)
    rec = encmc.record(sk128, scenario, out=folder / "c.h5", truth=folder / "c.npz")
    encmc.scale(folder / "c.h5", "shoulder_pan=1,2", out=folder / "c2.h5")
    return {"folder": folder, "recording": rec}


@pytest.mark.parametrize("name", ["ur5e-free", "contact"])
def test_the_follower_copies_the_leader_on_every_joint(contact: dict, sk128, tmp_path, name: str) -> None:
    """Encrypted, every joint moving (free: 0.15 to 2 rad each in 8 s), the follower within 0.05 rad of the leader on
    every joint for the whole run; in contact, the forearm pressing on the block meanwhile."""
    rec = contact["recording"] if name == "contact" else encmc.record(
        sk128, encmc.build_scenario(name, duration=8.0, seed=2), out=tmp_path / "f.h5")
    m = rec.metrics
    assert list(m["joints"]) == JOINTS
    for joint, jm in m["joints"].items():
        assert jm["max_position_error"] < 0.05, (joint, jm["max_position_error"])
        assert np.ptp(rec.joint_traces[joint]["theta_l"]) > (0.15 if name == "ur5e-free" else 0.02), joint
    if name == "contact":
        assert np.max(rec.joint_traces["shoulder_pan"]["tau_f"]) > 5.0  # the forearm pressed on the block


def test_alpha_y_2_on_one_joint_doubles_its_true_contact_torque(contact: dict, sk128) -> None:
    folder = contact["folder"]
    rep = encmc.replay(folder / "c2.h5", sk128, truth=folder / "c.npz")
    pan = rep.metrics["joints"]["shoulder_pan"]
    assert pan["alpha"] == pytest.approx([1.0, 2.0], abs=1e-5) and pan["tau_env_steps"] > 50
    assert pan["tau_env_ratio"] == pytest.approx(1.0, rel=0.10), pan  # α_y times the saving run's: doubled
    for joint in JOINTS[1:]:  # the others keep α = (1, 1) and copy the position
        assert rep.metrics["joints"][joint]["alpha"] == pytest.approx([1.0, 1.0], abs=1e-5)
        assert rep.metrics["joints"][joint]["rms_reproduction_error"] < 0.05


def test_the_six_joint_archive_is_cut_retimed_replayed_and_exported(contact: dict, sk128, tmp_path) -> None:
    """The contact recording cut to 3-5 s and retimed by 1.5 without the key: the replay copies it on every joint
    (ψ from the interpolating pairs), and its MCAP export holds one JointState of six named joints per step,
    each position and effort the table export's."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    folder = contact["folder"]
    encmc.cut(folder / "c.h5", 3.0, 5.0, tmp_path / "cut.h5")
    encmc.retime(tmp_path / "cut.h5", 1.5, tmp_path / "slow.h5")
    rep = encmc.replay(tmp_path / "slow.h5", sk128)
    assert list(rep.metrics["joints"]) == JOINTS
    for joint, jm in rep.metrics["joints"].items():
        assert jm["rms_reproduction_error"] < 0.05, (joint, jm)
    encmc.export(tmp_path / "slow.h5", sk128, tmp_path / "slow.npz")
    encmc.export(tmp_path / "slow.h5", sk128, tmp_path / "slow.mcap")
    table = np.load(tmp_path / "slow.npz")
    with open(tmp_path / "slow.mcap", "rb") as f:
        states = [decoded for *_, decoded in make_reader(f, decoder_factories=[DecoderFactory()])
                  .iter_decoded_messages()]
    # 100 steps cut, retimed: step k at 1.5 k periods of the cut's, up to its last step (99 periods in)
    assert len(states) == len(table["t"]) == int(99 * 1.5) + 1
    for k in (0, len(states) // 2, len(states) - 1):
        assert list(states[k].name) == JOINTS
        np.testing.assert_allclose(states[k].position, [table[f"theta.{j}"][k] for j in JOINTS], rtol=1e-12)
        np.testing.assert_allclose(states[k].effort, [table[f"tau_ext.{j}"][k] for j in JOINTS], rtol=1e-12)
