"""The robot interface, the MuJoCo arms and the loops of several joints (issue 19)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from conftest import assert_one_line_error, run_encmc

import encmc_cli as encmc
from encmc_cli.errors import ControllerLost, ControllerMiss, ParameterError, SafeStop
from encmc_cli.loops.arms import joint_phis, robot_joints
from encmc_cli.loops.faults import MissedPeriods
from encmc_cli.loops.saving import run_saving
from encmc_cli.memory.reader import open_archive
from encmc_cli.robots import Joint, Robot
from encmc_cli.robots.mujoco import MODELS, MujocoRobot, model_joints
from encmc_cli.robots.simulated import IntegratorRobot
from encmc_cli.roles.plant import LoopOptions
from encmc_cli.sim.arm import ArmParameters, Environment, Operator
from encmc_cli.sim.design import controller_matrix
from encmc_cli.sim.scenarios import SHIPPED_MODELS, get_scenario

#: the stated tolerance between MuJoCo's one-joint model and encmc's integrator: both are semi-implicit Euler on
#: the same sub-step, so they agree to rounding (seen: 2e-17 rad over 10 s)
ONE_JOINT_TOLERANCE = 1e-9  # rad


def _drive(robots: list, currents: np.ndarray, references: np.ndarray | None = None) -> np.ndarray:
    """θ of each robot after each period of ``currents`` (and, for leaders, the operator's reference)."""
    angles = np.zeros((len(currents), len(robots)))
    for k, current in enumerate(currents):
        for n, robot in enumerate(robots):
            if references is not None:
                robot.set_reference(references[k], np.zeros_like(references[k]))
            robot.command(np.array([current]))
            robot.hold(0.02)
            angles[k, n] = robot.read()[0][0]
    return angles


@pytest.mark.parametrize("leader", [False, True], ids=["free", "operator"])
def test_one_joint_mujoco_model_agrees_with_the_integrator(leader: bool) -> None:
    rng = np.random.default_rng(7)
    currents = 0.004 * np.sin(0.05 * np.arange(500)) + 0.002 * rng.normal(size=500)
    operator = Operator() if leader else None
    joint = robot_joints(get_scenario("free"))[0]
    robots = [MujocoRobot("yaw", 0.02, 40, operator=operator), IntegratorRobot(ArmParameters(), joint, operator)]
    references = (np.tile(np.linspace(0, 1, 41)[:, None], (500, 1, 1)) * 0.3) if leader else None
    angles = _drive(robots, currents, references)
    assert np.ptp(angles[:, 1]) > 0.05  # it moved
    assert np.max(np.abs(angles[:, 0] - angles[:, 1])) < ONE_JOINT_TOLERANCE


def test_shipped_models_and_the_interface() -> None:
    assert set(MODELS) == {"yaw", "yaw-pitch", "ur5e"} and tuple(MODELS) == SHIPPED_MODELS  # scenarios' own list
    pitch = model_joints("yaw-pitch")
    assert [j.name for j in pitch] == ["yaw", "pitch"]
    assert pitch[1].gravity > 0 and pitch[0].gravity == 0  # gravity loads pitch only
    for robot in (MujocoRobot("yaw-pitch", 0.02, 40), IntegratorRobot(ArmParameters(), Joint("yaw", 4.1e-5, 0.5, 51200))):
        assert isinstance(robot, Robot)
    # with no current, gravity pulls the pitch link down and leaves the vertical yaw axis alone
    robot = MujocoRobot("yaw-pitch", 0.02, 40)
    for _ in range(10):
        robot.command(np.zeros(2))
        robot.hold(0.02)
    theta, _ = robot.read()
    assert theta[1] < -0.05 and abs(theta[0]) < 1e-6


def test_the_block_is_mujoco_contact() -> None:
    """A follower pushed into the block stops at its angle and the contact holds the push, as the integrator's
    spring-damper block does (averaged: MuJoCo's contact chatters at the sub-millirad level); with no block angle
    the arm passes."""
    push = np.array([0.01])  # A: 4.8 mN m
    env = Environment(block_angle=0.3, stiffness=5.0)
    joint = robot_joints(get_scenario("free"))[0]
    robots = [MujocoRobot("yaw", 0.02, 40, environment=env), IntegratorRobot(ArmParameters(), joint, None, env),
              MujocoRobot("yaw", 0.02, 40, environment=Environment(block_angle=None))]
    theta, tau = np.zeros((300, 3)), np.zeros((300, 3))
    for k in range(300):
        for n, robot in enumerate(robots):
            robot.command(push)
            robot.hold(0.02)
            theta[k, n], tau[k, n] = robot.read()[0][0], robot.true_external_torque()[0]
    rest = slice(150, None)
    assert np.all(np.abs(theta[rest, 0] - 0.3) < 2e-3)
    assert abs(np.mean(tau[rest, 0]) - np.mean(tau[rest, 1])) < 0.05 * np.mean(tau[rest, 1])
    assert theta[-1, 2] > 1.0 and np.all(tau[:, 2] == 0.0)


def test_each_joint_has_its_own_phi() -> None:
    scenario = get_scenario("free").override({"robot.model": "yaw-pitch"})
    phis = joint_phis(scenario)
    assert len(phis) == 2 and phis[0].shape == (8, 11)
    assert not np.array_equal(phis[0], phis[1])  # J̄ differs per joint
    one = get_scenario("free").override({"robot.model": "yaw"})
    np.testing.assert_array_equal(joint_phis(one)[0], controller_matrix(one.controller))  # the paper's J̄, K̄


def test_two_joint_plaintext_loop_couples_both_joints_and_compensates_gravity() -> None:
    free, contact = (run_saving(get_scenario(name).override({"robot.model": "yaw-pitch", "duration": 8}))
                     for name in ("free", "contact"))
    for trace in free:
        assert math.sqrt(np.mean((trace["theta_l"] - trace["theta_f"]) ** 2)) < 0.01  # θ_l - θ_f -> 0
    pitch = free[1]
    # the weight of the link is in the plant side's model: the operator does not hold it up (0.45 rad of sag without)
    assert math.sqrt(np.mean((pitch["theta_l"] - pitch["theta_ref"]) ** 2)) < 0.15
    yaw = contact[0]
    assert np.max(yaw["theta_f"]) < 0.52 and np.max(yaw["tau_f"]) > 0.005  # the block at 0.5 rad stops the follower


def test_two_joint_record_scale_retime_replay(tmp_path: Path, sk128) -> None:
    """Per-joint archives end to end through the API: record, inspect, scale per joint, retime, replay."""
    rec = encmc.record(sk128, encmc.build_scenario("free", duration=3.0, seed=4, overrides={"robot.model": "yaw-pitch"}), out=tmp_path / "two.h5")
    assert set(rec.metrics["joints"]) == {"yaw", "pitch"} and set(rec.joint_traces) == {"yaw", "pitch"}
    with open_archive(tmp_path / "two.h5") as archive:
        assert archive.format_version == 4
        assert archive.session["robot"] == "yaw-pitch" and archive.session["joints"] == "yaw,pitch"
        assert {name: spec.joint for name, spec in archive.signals.items()} == {
            "theta.yaw": "yaw", "tau_ext.yaw": "yaw", "theta.pitch": "pitch", "tau_ext.pitch": "pitch"}
    encmc.scale(tmp_path / "two.h5", {"yaw": (2.0, 1.0)}, out=tmp_path / "x2.h5")
    replay = encmc.replay(tmp_path / "x2.h5", sk128)
    yaw, pitch = (replay.joint_traces[name] for name in ("yaw", "pitch"))
    count = 2 * math.pi / 51200  # the archive holds the encoder's reading of θ_l: within a count of the truth
    np.testing.assert_allclose(yaw["target_theta"], 2 * rec.joint_traces["yaw"]["theta_l"], atol=2 * count)
    np.testing.assert_allclose(pitch["target_theta"], rec.joint_traces["pitch"]["theta_l"], atol=count)
    for name, metrics in replay.metrics["joints"].items():  # the follower reproduces each joint's target
        assert metrics["rms_reproduction_error"] < 0.02 * max(metrics["target_range"], 0.1), name
    encmc.export(tmp_path / "x2.h5", sk128, tmp_path / "x2.csv")
    header = (tmp_path / "x2.csv").read_text().splitlines()[0]
    assert header == "t,theta.yaw,tau_ext.yaw,theta.pitch,tau_ext.pitch"
    encmc.cut(tmp_path / "x2.h5", 1.0, 2.0, out=tmp_path / "part.h5")
    encmc.concat([tmp_path / "part.h5", tmp_path / "part.h5"], out=tmp_path / "twice.h5")
    with open_archive(tmp_path / "twice.h5") as archive:
        assert archive.steps == 100 and len(archive.signals) == 4
    encmc.retime(tmp_path / "two.h5", 2.0, out=tmp_path / "slow.h5")
    slow = encmc.replay(tmp_path / "slow.h5", sk128)
    assert slow.metrics["steps"] == 2 * 150 - 1
    assert all(m["rms_reproduction_error"] < 0.02 for m in slow.metrics["joints"].values())


def test_two_joint_refusals(tmp_path: Path, sk128) -> None:
    encmc.record(sk128, encmc.build_scenario("free", duration=0.2, overrides={"robot.model": "yaw-pitch"}), out=tmp_path / "two.h5")
    from encmc_cli.crypto.keyfiles import save_key_pair
    save_key_pair(sk128, tmp_path / "k")
    text = run_encmc("replay", "two.h5", "--key", "k.key", cwd=tmp_path)  # every joint's lines in the summary
    assert text.returncode == 0 and "yaw: RMS |θf - αx θl|" in text.stdout and "pitch: RMS" in text.stdout
    assert_one_line_error(run_encmc("scale", "two.h5", "--alpha", "elbow=2,1", "--out", "x.h5", cwd=tmp_path),
                          "elbow")
    assert_one_line_error(run_encmc("replay", "two.h5", "--key", "k.key", "--set", "robot.model=yaw",
                                    cwd=tmp_path), "joints")
    # an archive of two joints on the built-in one-axis arm
    assert_one_line_error(run_encmc("replay", "two.h5", "--key", "k.key", "--set", "robot.model=builtin",
                                    "--json", cwd=tmp_path), "joints")
    assert not (tmp_path / "x.h5").exists()


def test_two_joint_contact_replay_is_judged_against_the_true_torques(tmp_path: Path, sk128) -> None:
    """The fidelity metrics per joint: the truth file holds every joint's true torques, and a replay of the
    contact archive scaled by α_y = 2 on yaw reproduces twice the true contact torque there (tau_env_ratio is
    the follower's torque over α_y times the saving run's)."""
    rec = encmc.record(sk128, encmc.build_scenario("arm2-contact", duration=7.0, seed=2), out=tmp_path / "c.h5", truth=tmp_path / "c-truth.npz")
    assert (tmp_path / "c-truth.npz").stat().st_mode & 0o777 == 0o600
    encmc.scale(tmp_path / "c.h5", {"yaw": (1.0, 2.0)}, out=tmp_path / "c2.h5")
    replay = encmc.replay(tmp_path / "c2.h5", sk128, truth=tmp_path / "c-truth.npz")
    yaw = replay.metrics["joints"]["yaw"]
    assert yaw["tau_env_reference"] != "leader's recorded estimate" and yaw["tau_env_steps"] > 20
    assert 0.85 < yaw["tau_env_ratio"] < 1.15, yaw
    from_traces = encmc.replay(tmp_path / "c2.h5", sk128, truth=rec.joint_traces)  # the API's own form
    assert from_traces.metrics["joints"]["yaw"]["tau_env_ratio"] == yaw["tau_env_ratio"]
    encmc.record(sk128, encmc.build_scenario("arm2-free", duration=0.2), out=tmp_path / "d.h5")  # another recording
    with pytest.raises(encmc.EncmcError, match="another recording"):
        encmc.replay(tmp_path / "d.h5", sk128, truth=tmp_path / "c-truth.npz")


class _Driver:
    """A robot that is not a simulation, as a driver wrapper is: only the interface's five calls (here in front
    of a MuJoCo arm standing in for the hardware, the process boundary of a real robot)."""

    def __init__(self, arm: MujocoRobot) -> None:
        self._arm, self.joints, self.calls, self.currents, self.angles = arm, arm.joints, [], [], []

    def read(self):
        self.calls.append("read")
        theta, omega = self._arm.read()
        self.angles.append(np.array(theta, dtype=float))
        return theta, omega

    def command(self, current):
        self.calls.append("command")
        self.currents.append(np.array(current, dtype=float))
        assert all(abs(i) <= j.current_limit for i, j in zip(current, self.joints))  # enforced before the robot
        self._arm.command(current)

    def hold(self, Ts):
        self.calls.append("hold")
        self._arm.hold(Ts)

    def stop(self):
        self.calls.append("stop")
        self._arm.stop()

    def close(self):
        self.calls.append("close")


def test_the_loops_run_against_any_robot(tmp_path: Path, sk128) -> None:
    """The saving loop on the wall clock (as on hardware) with robots that are only the interface."""
    from encmc_cli.loops.clock import RealtimeClock
    from encmc_cli.loops.saving import saving_steps
    from encmc_cli.loops.trace import collect
    scenario = get_scenario("free").override({"robot.model": "yaw-pitch", "duration": 1.0})
    leader = _Driver(MujocoRobot("yaw-pitch", scenario.Ts, scenario.arm.substeps, operator=Operator()))
    follower = _Driver(MujocoRobot("yaw-pitch", scenario.Ts, scenario.arm.substeps, environment=Environment()))
    clock = RealtimeClock(scenario.Ts)
    traces = collect(saving_steps(scenario, sk128, clock=clock, robots=(leader, follower)), scenario)
    assert len(clock.latencies) == scenario.steps
    assert len(traces) == 2 and all(np.isnan(t["tau_f"]).all() for t in traces)  # no truth from a real arm
    assert all(np.isfinite(t["tau_hat_f"]).all() for t in traces)
    assert follower.calls.count("hold") == scenario.steps and follower.calls[-2:] == ["stop", "close"]
    # recorded into an archive the same way (the arm's joints name its signals)
    from encmc_cli.loops.recording import record_session
    robots = tuple(_Driver(MujocoRobot("yaw-pitch", scenario.Ts, scenario.arm.substeps, **kind))
                   for kind in ({"operator": Operator()}, {"environment": Environment()}))
    recording = record_session(scenario, sk128, tmp_path / "arm.h5", robots=robots)
    assert recording.metrics["max_deviation_from_plaintext"] is None  # a real arm's run cannot be repeated
    with open_archive(tmp_path / "arm.h5") as archive:
        assert archive.session["joints"] == "yaw,pitch" and archive.steps == scenario.steps


def test_a_run_that_ends_early_still_stops_the_arms(sk128) -> None:
    """Whatever ends a run (here: the consumer stops reading after 3 periods, as Ctrl-C does), both arms get
    zero current and are released."""
    from encmc_cli.loops.saving import saving_steps
    scenario = get_scenario("free").override({"robot.model": "yaw-pitch", "duration": 1.0})
    robots = tuple(_Driver(MujocoRobot("yaw-pitch", scenario.Ts, scenario.arm.substeps, **kind))
                   for kind in ({"operator": Operator()}, {"environment": Environment()}))
    steps = saving_steps(scenario, sk128, robots=robots)
    for _ in range(3):
        next(steps)
    steps.close()
    for robot in robots:
        assert robot.calls[-2:] == ["stop", "close"] and robot.calls.count("hold") == 3  # a hold per period


def test_parameters_of_the_builtin_arm_are_refused_for_a_mujoco_model() -> None:
    with pytest.raises(encmc.EncmcError, match="arm.J is the built-in arm's"):
        get_scenario("arm2-free").override({"arm.J": 5e-5})
    assert get_scenario("free").override({"arm.J": 5e-5}).arm.J == 5e-5  # the built-in arm takes them


@pytest.mark.parametrize("damage, needle", [
    (lambda f: f["signals/theta.yaw"].attrs.create("joint", np.bytes_(b"pitch")), "does not carry its joint"),
    (lambda f: f["session"].attrs.create("joints", np.bytes_(b"elbow,wrist")), "does not match the signals"),
    (lambda f: f["signals/theta.pitch"].attrs.__setitem__("index", 7), "indices"),
    (lambda f: f["signals/theta.yaw"].attrs.__delitem__("joint"), "'joint' of /signals/theta.yaw is missing"),
], ids=["joint-swapped", "session-joints", "index-gap", "joint-missing"])
def test_a_per_joint_archive_whose_joints_disagree_is_refused(tmp_path: Path, sk128, damage, needle) -> None:
    """Scale per joint and replay find signals by name: an archive whose names, joints, indices and session do
    not agree could make them meet different signals, so it is damaged (before any digest is checked)."""
    import h5py

    encmc.record(sk128, encmc.build_scenario("arm2-free", duration=0.2), out=tmp_path / "two.h5")
    with h5py.File(tmp_path / "two.h5", "r+") as f:
        damage(f)
    with pytest.raises(encmc.ArchiveError, match=needle):
        open_archive(tmp_path / "two.h5")


_THREE_JOINTS = """<mujoco model="three">
  <option timestep="0.0005" integrator="Euler"/>
  <custom>
    <numeric name="friction_yaw" data="2.0e-3 1.5e-3 20.0 0.05 -7.5e-5"/>
    <numeric name="nominal_yaw" data="5.0e-5 0.5 0"/><numeric name="model_yaw" data="1.8e-3 1.35e-3 18 0.045 -6.75e-5"/>
    <numeric name="encoder_yaw" data="51200"/><numeric name="velocity_yaw" data="10"/>
    <numeric name="friction_tilt" data="0 1.2e-3 20.0 0 0"/>
    <numeric name="nominal_tilt" data="8.0e-5 0.5 0.0106"/><numeric name="model_tilt" data="0 1.08e-3 18 0 0"/>
    <numeric name="encoder_tilt" data="51200"/><numeric name="velocity_tilt" data="10"/>
    <numeric name="friction_twist" data="0 1.0e-3 20.0 0 0"/>
    <numeric name="nominal_twist" data="2.0e-5 0.5 0"/><numeric name="model_twist" data="0 0.9e-3 18 0 0"/>
    <numeric name="encoder_twist" data="51200"/><numeric name="velocity_twist" data="10"/>
  </custom>
  <worldbody>
    <body name="base"><joint name="yaw" type="hinge" axis="0 0 1"/>
      <inertial pos="0 0 0" mass="0.05" diaginertia="4.5e-5 4.5e-5 4.5e-5"/>
      <body name="link" pos="0 0 0.03"><joint name="tilt" type="hinge" axis="0 -1 0"/>
        <inertial pos="0.06 0 0" mass="0.02" diaginertia="1.0e-6 1.0e-5 1.0e-5"/>
        <body name="wrist" pos="0.1 0 0"><joint name="twist" type="hinge" axis="1 0 0"/>
          <inertial pos="0 0 0" mass="0.005" diaginertia="2.0e-5 1.2e-5 1.2e-5"/>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator><motor joint="yaw" gear="0.48" ctrlrange="-0.2 0.2"/><motor joint="tilt" gear="0.48" ctrlrange="-0.2 0.2"/>
    <motor joint="twist" gear="0.48" ctrlrange="-0.2 0.2"/></actuator>
</mujoco>
"""


def test_an_mjcf_file_of_ones_own_with_three_joints(tmp_path: Path, sk128) -> None:
    """robot.model=PATH.xml: a three-joint arm of one's own is recorded and replayed joint by joint; a model
    encmc cannot drive is refused with one line."""
    model = tmp_path / "three.xml"
    model.write_text(_THREE_JOINTS)
    rec = encmc.record(sk128, encmc.build_scenario("free", duration=2.0, seed=1, overrides={"robot.model": str(model)}), out=tmp_path / "three.h5")
    assert list(rec.metrics["joints"]) == ["yaw", "tilt", "twist"]
    assert all(m["rms_position_error"] < 0.01 for m in rec.metrics["joints"].values())
    replay = encmc.replay(tmp_path / "three.h5", sk128, overrides={"robot.model": str(model)})
    assert all(m["rms_reproduction_error"] < 0.02 for m in replay.metrics["joints"].values())
    # the archive names the file, but a model file is loaded only when the user names it
    with pytest.raises(encmc.ParameterError, match="loads only when you name it"):
        encmc.replay(tmp_path / "three.h5", sk128)
    keys = tmp_path / "k"
    from encmc_cli.crypto.keyfiles import save_key_pair
    save_key_pair(sk128, keys)
    for text, needle in ((_THREE_JOINTS.replace('<motor joint="twist" gear="0.48" ctrlrange="-0.2 0.2"/>', ""),
                          "one motor per joint"),
                         (_THREE_JOINTS.replace('<numeric name="model_tilt" data="0 1.08e-3 18 0 0"/>', ""),
                          "model_tilt"),
                         (_THREE_JOINTS.replace('type="hinge" axis="1 0 0"', 'type="slide" axis="1 0 0"'), "hinges"),
                         (_THREE_JOINTS[:200], "MuJoCo cannot load it")):
        model.write_text(text)
        assert_one_line_error(run_encmc("record", "--key", "k.key", "--set", f"robot.model={model}", "--duration",
                                        "0.2", "--out", "bad.h5", cwd=tmp_path), needle)
    assert_one_line_error(run_encmc("record", "--key", "k.key", "--set", "robot.model=gone.xml", "--out", "bad.h5",
                                    cwd=tmp_path), "does not exist")
    assert not (tmp_path / "bad.h5").exists()


def test_an_archive_cannot_make_the_plant_machine_load_a_model_file(tmp_path: Path, sk128) -> None:
    """An archive (anyone may have written it) whose session names a model file with an <include> of a system
    file: replay and the command line refuse it in one line, before MuJoCo sees the file."""
    import h5py

    from encmc_cli.memory import format as fmt
    hostile = tmp_path / "hostile.xml"
    hostile.write_text('<mujoco><include file="/etc/passwd"/></mujoco>')
    encmc.record(sk128, encmc.build_scenario("free", duration=0.2), out=tmp_path / "a.h5")
    with h5py.File(tmp_path / "a.h5", "r+") as f:
        fmt.set_attr(f["session"], "robot", str(hostile))
        fmt.set_attr(f, "content_digest", fmt.content_digest(f))  # unkeyed: anyone recomputes it
    hostile.chmod(0)  # were it opened, it could not be read (root aside): the refusal is by name, before any open
    with pytest.raises(encmc.ParameterError, match=f"recorded on the model file {hostile}, which encmc loads only"):
        encmc.replay(tmp_path / "a.h5", sk128)
    from encmc_cli.crypto.keyfiles import save_key_pair
    save_key_pair(sk128, tmp_path / "k")
    assert_one_line_error(run_encmc("replay", "a.h5", "--key", "k.key", cwd=tmp_path),
                          f"give --set robot.model={hostile}")


def test_a_safe_stop_names_its_arm_and_joint(tmp_path: Path, sk128) -> None:
    # the joints' sinusoids are faster than a declared |ω| of 0.2 rad/s: the current that would take one there is
    # refused, or (where the operator's push is what moves the leader past it) its measured ω is
    for seed in (1, 2, 3):
        with pytest.raises(SafeStop, match=r"(leader|follower) (yaw|pitch): (the current .* beyond its velocity "
                                           r"bound 0\.2 rad/s|signal 'omega' = .* exceeds its declared bound 0\.2)"):
            encmc.record(sk128, encmc.build_scenario("arm2-free", duration=1.0, seed=seed,
                                                     overrides={"bounds.omega": 0.2}), out=tmp_path / "x.h5")
    assert not (tmp_path / "x.h5").exists()


def test_a_model_file_is_tied_to_its_recordings(tmp_path: Path, sk128) -> None:
    """The archive stores a model file's absolute path and the SHA-256 of its text: a replay from another folder
    finds it, a replay on an edited file is refused; and archives of two robots do not concatenate."""
    model = tmp_path / "three.xml"
    model.write_text(_THREE_JOINTS)
    import os
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        encmc.record(sk128, encmc.build_scenario("free", duration=0.4, overrides={"robot.model": "three.xml"}), out="a.h5")
    finally:
        os.chdir(cwd)
    with open_archive(tmp_path / "a.h5") as archive:
        assert archive.session["robot"] == str(model.resolve()) and len(archive.session["robot_digest"]) == 64
    named = {"robot.model": str(model)}  # a model file is loaded only when the user names it
    assert set(encmc.replay(tmp_path / "a.h5", sk128, overrides=named).metrics["joints"]) == {"yaw", "tilt", "twist"}
    model.write_text(_THREE_JOINTS.replace('gear="0.48" ctrlrange="-0.2 0.2"/></actuator>',
                                           'gear="0.5" ctrlrange="-0.2 0.2"/></actuator>'))
    with pytest.raises(encmc.EncmcError, match="not the one .* was recorded with"):
        encmc.replay(tmp_path / "a.h5", sk128, overrides=named)
    encmc.record(sk128, encmc.build_scenario("arm2-free", duration=0.4), out=tmp_path / "b.h5")
    with pytest.raises(encmc.EncmcError, match="robot"):
        encmc.concat([tmp_path / "b.h5", tmp_path / "a.h5"], out=tmp_path / "ab.h5")


def test_figures_of_every_joint_are_checked_before_the_run(tmp_path: Path, sk128) -> None:
    (tmp_path / "figs").mkdir()
    (tmp_path / "figs" / "r-saving-pitch.png").write_bytes(b"mine")
    with pytest.raises(encmc.EncmcError, match="already exists"):
        encmc.record(sk128, encmc.build_scenario("arm2-free", duration=0.2), out=encmc.Outputs(path=tmp_path / "r.h5", plot=tmp_path / "figs"))
    assert not (tmp_path / "r.h5").exists() and (tmp_path / "figs" / "r-saving-pitch.png").read_bytes() == b"mine"


def test_a_replay_begins_where_the_motion_does(tmp_path: Path, sk128) -> None:
    """A cut archive begins mid-motion: the simulated follower starts at rest there, not at 0 (which made it
    overshoot toward the first target); a real follower standing elsewhere is refused before any current."""
    from encmc_cli.loops.loading import loading_steps
    from encmc_cli.memory.reader import open_archive as opened
    count = 2 * math.pi / 51200
    for scenario in ("free", "arm2-free"):
        rec = encmc.record(sk128, encmc.build_scenario(scenario, duration=4.0, seed=3), out=tmp_path / f"{scenario}.h5")
        t, theta = rec.trace["t"], np.abs(rec.trace["theta_l"])
        start = float(t[np.argmax(np.where((t > 1.0) & (t < 3.0), theta, 0.0))])  # where yaw is farthest out
        encmc.cut(tmp_path / f"{scenario}.h5", start, None, out=tmp_path / f"{scenario}-cut.h5")
        replay = encmc.replay(tmp_path / f"{scenario}-cut.h5", sk128)
        for trace in (replay.joint_traces or {"yaw": replay.trace}).values():
            assert abs(trace["theta_f"][0] - trace["target_theta"][0]) <= count
        yaw = (replay.joint_traces or {"yaw": replay.trace})["yaw"]
        assert abs(yaw["target_theta"][0]) > 0.1  # it does begin mid-motion
        assert replay.metrics["max_reproduction_error"] < 0.05
        # the start pose is a decoded value: checked against its declared bound before the follower is placed
        with pytest.raises(SafeStop, match="exceeds its declared bound"):
            encmc.replay(tmp_path / f"{scenario}-cut.h5", sk128, overrides={"bounds.theta": 0.05})
    scenario = get_scenario("arm2-free").override({"duration": 2.0})
    driver = _Driver(MujocoRobot("yaw-pitch", scenario.Ts, scenario.arm.substeps, environment=Environment()))
    with opened(tmp_path / "arm2-free-cut.h5") as archive:
        with pytest.raises(encmc.EncmcError, match="home the arm"):
            next(loading_steps(scenario.override({"duration": archive.steps * scenario.Ts}), sk128, archive,
                                     robot=driver))
    assert "command" not in driver.calls and driver.calls[-2:] == ["stop", "close"]


@pytest.mark.parametrize("loop", ["saving", "loading"])
def test_a_safe_stop_commands_zero_current_before_the_period_passes(tmp_path: Path, sk128, loop: str) -> None:
    """The safe stop's order on the robot: after the refused reading, never a ``hold`` with the loop's last
    current applied: the fallback's periods (read, its own current checked against the bounds, hold) until a value
    is beyond its bound (then ``stop`` at once) or its time is up, then the stop's ``stop`` and the period's
    ``hold``, then the end of the run's ``stop`` and ``close``."""
    from encmc_cli.loops.loading import loading_steps
    from encmc_cli.loops.saving import saving_steps
    scenario = get_scenario("free").override({"robot.model": "yaw-pitch", "duration": 1.0})
    # the pitch link's weight model is 1.3 % off: its observer reports a few 0.1 mN m, beyond a declared |τe| of
    # 0.02 mN m, within the first periods (the arms at rest: robots of one's own get no operator's reference)
    tight = scenario.override({"bounds.tau_ext": 2e-5})
    if loop == "saving":
        robots = tuple(_Driver(MujocoRobot("yaw-pitch", scenario.Ts, scenario.arm.substeps, **kind))
                       for kind in ({"operator": Operator()}, {"environment": Environment()}))
        with pytest.raises(SafeStop) as info:
            for _ in saving_steps(tight, sk128, robots=robots):
                pass
    else:
        encmc.record(sk128, encmc.build_scenario("arm2-free", duration=1.0), out=tmp_path / "a.h5")
        robots = (_Driver(MujocoRobot("yaw-pitch", scenario.Ts, scenario.arm.substeps, environment=Environment())),)
        with open_archive(tmp_path / "a.h5") as archive, pytest.raises(SafeStop) as info:
            for _ in loading_steps(tight, sk128, archive, robot=robots[0]):
                pass
    assert info.value.step is not None and info.value.step >= 1
    fallback_periods = []
    for robot in robots:
        holds = [n for n, call in enumerate(robot.calls) if call == "hold"]
        # the step's reading: the first after the hold of the period before it (one hold a period)
        refused = robot.calls.index("read", holds[info.value.step - 1])
        tail, held = robot.calls[refused + 1:], 0
        if tail[:2] == ["command", "hold"]:  # the fallback's first period: the refused period's own reading
            tail, held = tail[2:], 1
        while held and tail[:3] == ["read", "command", "hold"]:  # its next periods: its own, checked current
            tail, held = tail[3:], held + 1
        if held < 25:  # it ended early on a value beyond its bound: the arm stopped at once
            ended = ["stop"] if held == 0 else ["read", "stop"]  # (the first period reads nothing new)
            assert tail[:len(ended)] == ended, robot.calls[refused:]
            tail = tail[len(ended):]
        assert tail == ["stop", "hold", "stop", "close"], robot.calls[refused:]
        fallback_periods.append(held)
    # the fallback's own τ̂e leaves its bound as well, and that arm is stopped at once, before its time is up
    assert min(fallback_periods) < 25, fallback_periods


class _Unanswered:
    """A remote controller side that never answers in time (the far end of a link gone quiet: the process
    boundary the loops meet through ``controllers``), as the network client reports it: a miss per period."""

    def __init__(self, *parameters: object) -> None:
        pass

    def submit(self, *signals: object) -> None:
        pass

    def collect(self) -> None:
        raise ControllerMiss("no reply within the period")

    def close(self) -> None:
        pass


@pytest.mark.parametrize("loop", ["saving", "loading"])
def test_a_lost_controller_stops_the_robot_before_the_period_passes(tmp_path: Path, sk128, loop: str) -> None:
    """Too many periods without products (ControllerLost): the plant side's fallback holds each arm where it is
    for faults.fallback (0.5 s: 25 periods of command, hold, each after the first reading again, both arms
    period by period), then each arm
    gets ``stop`` (zero current) and the period's ``hold``, then the end of the run's ``stop`` and ``close``.
    Through the fallback the arms stay still: the pitch link does not fall, as it would with zero current."""
    from encmc_cli.loops.loading import loading_steps
    from encmc_cli.loops.saving import saving_steps
    scenario = get_scenario("free").override({"robot.model": "yaw-pitch", "duration": 1.0})
    options = LoopOptions(max_misses=3)
    if loop == "saving":
        robots = tuple(_Driver(MujocoRobot("yaw-pitch", scenario.Ts, scenario.arm.substeps, **kind))
                       for kind in ({"operator": Operator()}, {"environment": Environment()}))
        with pytest.raises(ControllerLost):
            for _ in saving_steps(scenario, sk128, options, controllers=_Unanswered, robots=robots):
                pass
    else:
        encmc.record(sk128, encmc.build_scenario("arm2-free", duration=1.0), out=tmp_path / "a.h5")
        robots = (_Driver(MujocoRobot("yaw-pitch", scenario.Ts, scenario.arm.substeps, environment=Environment())),)
        with open_archive(tmp_path / "a.h5") as archive, pytest.raises(ControllerLost):
            for _ in loading_steps(scenario, sk128, archive, options, controllers=_Unanswered,
                                         robot=robots[0]):
                pass
    for robot in robots:
        # periods 0 and 1 missed (the current held: none was ever given, so zero; the run goes on), the third
        # miss in a row ends it; then the fallback's 25 periods, then the stop
        # (the fallback's first period uses the period's own reading: the arm has not moved since)
        fallback = ["command", "hold"] + ["read", "command", "hold"] * 24
        start = ["read"] if loop == "loading" else []  # a replay reads a real follower's pose first (start_at)
        calls = robot.calls[len(start):]
        assert robot.calls[:len(start)] == start
        assert calls[:7] == ["read", "command", "hold", "read", "command", "hold", "read"], calls[:8]
        assert calls[7:] == fallback + ["stop", "hold", "stop", "close"], calls[-8:]
        assert all(np.all(current == 0.0) for current in robot.currents[:2]), robot.currents
        assert np.any(np.array(robot.currents[2:]) != 0.0)  # the fallback holds the arm against gravity
        # the pitch link fell for the three periods without a current; the fallback catches it and keeps it
        # still: over its last 10 periods each joint moves less than 3 mrad, within 60 mrad of where it began
        angles = np.array(robot.angles)
        assert np.all(np.ptp(angles[-10:], axis=0) < 0.003), angles[-10:]
        first = len(start) + 3  # the fallback's first reading
        assert np.all(np.abs(angles[-1] - angles[first]) < 0.06), (angles[first], angles[-1])


def test_the_simulated_network_delays_every_joint_of_a_two_joint_arm(tmp_path: Path, sk128) -> None:
    """network.* on the yaw-and-pitch arm: each reply is applied from its arrival, lost ones are counted, an
    ideal network changes nothing, and a delay beyond the loop's margin ends in the plant side's safe stop."""
    from encmc_cli.loops.saving import saving_steps
    from encmc_cli.loops.trace import collect
    base = get_scenario("arm2-free").override({"duration": 2.0})
    ideal = run_saving(base)
    delayed = base.override({"network.delay": 0.001, "network.jitter": 0.0005, "network.seed": 1})
    a, b = run_saving(delayed), run_saving(delayed)
    for j in range(2):  # every joint feels the network, reproducibly
        np.testing.assert_array_equal(a[j]["theta_f"], b[j]["theta_f"])
        assert not np.array_equal(a[j]["theta_f"], ideal[j]["theta_f"])
        assert math.sqrt(np.mean((a[j]["theta_l"] - a[j]["theta_f"]) ** 2)) < 0.02  # and still tracks
    zero = base.override({"network.delay": 0.0, "network.jitter": 0.0, "network.loss": 0.0, "network.seed": 9})
    np.testing.assert_array_equal(run_saving(zero)[1]["theta_f"], ideal[1]["theta_f"])
    misses = MissedPeriods(limit=50)
    lossy = delayed.override({"network.loss": 0.05, "network.seed": 4})  # a seed whose lost replies pitch survives
    collect(saving_steps(lossy, misses=misses), lossy)
    assert 2 < misses.report()["network_misses"] < 0.2 * 2 * lossy.steps  # of both arms' slots, one in twenty lost
    with pytest.raises(SafeStop, match="exceeds its declared bound|beyond its velocity bound"):
        run_saving(base.override({"network.delay": 0.03, "duration": 8.0}))
    # recorded and replayed through the network from the command line, on two joints
    from encmc_cli.crypto.keyfiles import save_key_pair
    save_key_pair(sk128, tmp_path / "k")
    record = run_encmc("record", "--key", "k.key", "--scenario", "arm2-free", "--set", "network.delay=0.001",
                       "--duration", "1", "--out", "two.h5", "--json", cwd=tmp_path)
    assert record.returncode == 0, record.stderr
    replay = run_encmc("replay", "two.h5", "--key", "k.key", "--set", "network.loss=0.1", "--set",
                       "network.seed=2", "--json", cwd=tmp_path)
    assert replay.returncode == 0, replay.stderr
    metrics = json.loads(replay.stdout)
    assert metrics["network_misses"] > 0 and set(metrics["joints"]) == {"yaw", "pitch"}


def test_the_simulated_network_is_refused_with_robots_of_ones_own(sk128) -> None:
    """A real arm has a real network: network.* with driver robots is one clear error, before any current."""
    from encmc_cli.loops.saving import saving_steps
    scenario = get_scenario("free").override({"robot.model": "yaw-pitch", "duration": 0.2, "network.delay": 0.002})
    robots = tuple(_Driver(MujocoRobot("yaw-pitch", scenario.Ts, scenario.arm.substeps, **kind))
                   for kind in ({"operator": Operator()}, {"environment": Environment()}))
    with pytest.raises(ParameterError, match="real arm has a real network"):
        next(saving_steps(scenario, sk128, robots=robots))
    assert robots[0].calls == [] and robots[1].calls == []  # refused before either arm was touched


@pytest.mark.parametrize("names, said", [(("yaw axis",), "joint name 'yaw axis' is not 1 to 64 letters"),
                                         (("a.b",), "joint name 'a.b'"), (("j" * 65,), "is not 1 to 64"),
                                         (("yaw", "yaw"), "names two joints alike (yaw, yaw)")])
def test_a_robot_whose_joints_the_archive_cannot_name_is_refused_before_anything_moves(sk128, names, said) -> None:
    """The archive names its signals after the joints, and the reader (format version 4) and the memory take
    letters, digits, _ and - only: a robot of one's own with other names, or two alike, is refused at set-up."""
    import re

    from encmc_cli.loops.saving import saving_steps

    scenario = get_scenario("free").override({"duration": 0.1})
    joints = [Joint(name, 4.1e-5, 0.5, 51200) for name in names]
    robots = tuple(_Driver(IntegratorRobot(ArmParameters(), joints[0])) for _ in range(2))
    for robot in robots:
        robot.joints = tuple(joints)
    with pytest.raises(encmc.EncmcError, match=re.escape(said)):
        next(iter(saving_steps(scenario, sk128, robots=robots)))
    assert all("hold" not in robot.calls and "command" not in robot.calls for robot in robots)


def test_the_readers_joint_rule_is_the_formats() -> None:
    from encmc_cli.memory import format as fmt, reader

    assert reader._JOINT.pattern == fmt.JOINT_NAME.pattern
