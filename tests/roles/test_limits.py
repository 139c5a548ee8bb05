"""The declared bounds come from the robot, and the plant side keeps the arm within them before it gets there
(DESIGN.md section 6; issue 36).

Each robot declares its joints' current, velocity and (where it has one) position limits: the built-in arm from
``arm.current_limit`` and ``arm.velocity_limit``, a MuJoCo model from its motors' ``ctrlrange``, its joints'
``range`` and its ``velocity_<joint>`` numerics, a driver from its :class:`~encmc_cli.robots.Joint`. The plant
side refuses a current that its model says would take a joint past its velocity bound within a period, or out of
its range within two, so that neither a forged archive nor a malicious controller moves the simulated arm past
them: each attack below runs against a follower whose every period is watched.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from conftest import assert_one_line_error, run_encmc
from test_malicious_controller import ATTACKS, _factory

import encmc_cli as encmc
from encmc_cli.crypto import elgamal
from encmc_cli.errors import ControllerLost, EncmcError, ParameterError, SafeStop
from encmc_cli.loops.arms import FOLLOWER, JointSide, make_robot, robot_joints
from encmc_cli.loops.loading import loading_steps
from encmc_cli.memory import reader, writer
from encmc_cli.memory.format import HistoryEntry, to_rows, width
from encmc_cli.robots import Joint
from encmc_cli.robots.mujoco import model_joints, model_xml
from encmc_cli.roles.plant import LoopOptions, PlantSide, decrypt_signals
from encmc_cli.sim import design as d
from encmc_cli.sim.bounds import SignalBounds
from encmc_cli.sim.scenarios import get_scenario


def test_every_robot_declares_its_limits(tmp_path: Path) -> None:
    builtin = robot_joints(get_scenario("free"))[0]
    assert (builtin.current_limit, builtin.velocity_limit, builtin.position_limits) == (0.2, 10.0, None)
    tuned = robot_joints(get_scenario("free").override({"arm.current_limit": 0.1, "arm.velocity_limit": 4}))[0]
    assert (tuned.current_limit, tuned.velocity_limit) == (0.1, 4.0)
    for joint in model_joints("yaw-pitch"):  # the motors' ctrlrange and the velocity_<joint> numerics
        assert (joint.current_limit, joint.velocity_limit, joint.position_limits) == (0.2, 10.0, None)
    ranged = tmp_path / "ranged.xml"  # a range, an asymmetric ctrlrange (the smaller end), no velocity numeric
    ranged.write_text(model_xml("yaw").replace('<joint name="yaw" type="hinge" axis="0 0 1"/>',
                                               '<joint name="yaw" type="hinge" axis="0 0 1" range="-0.5 0.7"/>')
                      .replace('ctrlrange="-0.2 0.2"', 'ctrlrange="-0.3 0.15"')
                      .replace('<numeric name="velocity_yaw" data="10"/>', ""))
    (joint,) = model_joints(str(ranged))
    assert (joint.current_limit, joint.velocity_limit, joint.position_limits) == (0.15, None, (-0.5, 0.7))
    shifted = tmp_path / "shifted.xml"  # a ctrlrange without zero: MuJoCo would clamp a stop's zero current into it
    shifted.write_text(model_xml("yaw").replace('ctrlrange="-0.2 0.2"', 'ctrlrange="0.05 0.3"'))
    with pytest.raises(EncmcError, match=r"motor yaw's ctrlrange \[0.05, 0.3\] does not contain zero current"):
        model_joints(str(shifted))
    with pytest.raises(ParameterError, match="robot.model"):  # the built-in arm's limits are not a model's
        get_scenario("arm2-free").override({"arm.velocity_limit": 5})


def test_the_declared_bounds_default_to_the_robots_and_the_tighter_one_applies() -> None:
    joint = Joint("yaw", 4.1e-5, 0.5, 51200, current_limit=0.2, velocity_limit=10.0, position_limits=(-1.0, 2.0))
    own = SignalBounds().for_joint(joint)
    assert (own.current, own.omega, own.theta) == (0.2, 10.0, 2.0)
    assert dataclasses.astuple(SignalBounds(current=0.05, omega=50.0).for_joint(joint))[:5] == (2.0, 10.0, 2.0, 0.5,
                                                                                                0.05)
    bare = Joint("yaw", 4.1e-5, 0.5, 51200)  # a driver's joint that declares nothing: the bounds must be set
    with pytest.raises(ParameterError, match="joint yaw declares no current and no velocity limit, and "
                                             "bounds.current and bounds.omega are not set"):
        SignalBounds().for_joint(bare)  # both named at once
    with pytest.raises(ParameterError, match="declares no velocity limit, and bounds.omega is not set; "
                                             "--set bounds.omega=RAD_S"):
        SignalBounds(current=1.0).for_joint(bare)
    assert SignalBounds(current=1.0, omega=3.0).for_joint(bare).omega == 3.0
    with pytest.raises(ParameterError, match="velocity limit|omega limit"):
        SignalBounds().for_joint(dataclasses.replace(joint, velocity_limit=math.nan))
    for ends in ((1.0, -1.0), (0.0, 0.0), (-math.inf, 1.0), (math.nan, 1.0)):  # a driver's range must be one
        with pytest.raises(ParameterError, match="joint yaw declares a range of"):
            SignalBounds().for_joint(dataclasses.replace(joint, position_limits=ends))
    # each joint's plant side checks its own: the follower's bounds are the joint's, not 20 A and 50 rad/s
    scenario = get_scenario("free")
    plant = PlantSide(None, 1e6, scenario.bounds.for_joint(robot_joints(scenario)[0]).own(scenario.controller))
    assert plant.own_bounds[4] == 0.2 and plant.own_bounds[6] == 10.0 and plant.psi_bounds[-1] == 0.2


def test_a_model_without_limits_needs_declared_bounds(tmp_path: Path, sk128) -> None:
    bare = tmp_path / "bare.xml"
    bare.write_text(model_xml("yaw").replace(' ctrllimited="true" ctrlrange="-0.2 0.2"', "")
                    .replace('<numeric name="velocity_yaw" data="10"/>', ""))
    encmc.save_key(sk128, tmp_path / "k")
    proc = run_encmc("record", "--key", "k.key", "--set", f"robot.model={bare}", "--duration", "0.2", "--out",
                     "a.h5", cwd=tmp_path)
    assert_one_line_error(proc, "joint yaw declares no current and no velocity limit, and bounds.current and "
                                "bounds.omega are not set", "--set bounds.current=A --set bounds.omega=RAD_S",
                          "ctrlrange")
    assert not (tmp_path / "a.h5").exists()
    proc = run_encmc("record", "--key", "k.key", "--set", f"robot.model={bare}", "--set", "bounds.current=0.2",
                     "--set", "bounds.omega=10", "--duration", "0.2", "--out", "a.h5", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr


def _joint_side(changes: dict | None = None) -> JointSide:
    scenario = get_scenario("free").override(changes or {})
    joint = robot_joints(scenario)[0]
    plant = PlantSide(None, 1e6, scenario.bounds.for_joint(joint).own(scenario.controller))
    return JointSide(scenario, joint, plant, 1)


def _psi(current: float, tau_dist: float = 0.0) -> np.ndarray:
    psi = np.zeros(8)
    psi[d.CURRENT_OUT] = psi[d.I_PREV] = current
    psi[d.TAU_DIST_OUT] = tau_dist
    return psi


def test_a_current_that_would_pass_the_velocity_bound_within_a_period_is_refused() -> None:
    """The nominal model's ω_k+1 = ω_k + Ts (K̄ i - τ̂d) / J̄: at rest, 10 rad/s within 20 ms takes
    K̄ i - τ̂d = 10 J̄ / Ts = 20.5 mN m, i.e. 41 mA, well below the current's own bound of 0.2 A."""
    side = _joint_side()
    side.own(0.0, 0.0)
    limit = 10.0 * 4.1e-5 / 0.02 / 0.5
    assert side.admit(_psi(0.99 * limit)) is not None
    with pytest.raises(SafeStop, match="would take the joint to 10.1 rad/s within one period, beyond its velocity "
                                       "bound 10 rad/s") as info:
        side.admit(_psi(1.01 * limit))
    assert info.value.signal == "current" and info.value.cause == "signal" and info.value.bound == 10.0
    side.admit(_psi(1.01 * limit, tau_dist=0.02 * 0.5 * limit))  # the DOB's estimate of what opposes it counts
    with pytest.raises(SafeStop):
        side.admit(_psi(-1.01 * limit))
    with pytest.raises(SafeStop):
        side.admit(_psi(math.nan))
    # ω_k from the last two angles and the last period's modelled ω̇, not the lagging estimate: moving at
    # 9 rad/s, a current that adds 1.5 rad/s is refused
    side.apply(_psi(0.0))
    side.own(9.0 * 0.02, 9.0)
    with pytest.raises(SafeStop):
        side.admit(_psi(0.15 * limit))


def test_the_range_is_kept_two_periods_ahead() -> None:
    """Near the end of the range (bounds.theta here) a current that would leave it within two periods is refused
    (the stop a refusal in the next period commands acts a period later)."""
    side = _joint_side({"bounds.theta": 0.5})
    side.own(0.45, 0.0)
    side.own(0.45, 0.0)
    side.apply(_psi(0.0))
    assert side.admit(_psi(0.0)) is not None
    # 0.05 rad in two periods: ω_k+1 = 1.25 rad/s, so K̄ i = 1.25 J̄ / Ts
    with pytest.raises(SafeStop, match=r"outside its range \[-0.5, 0.5\] rad"):
        side.admit(_psi(1.3 * 4.1e-5 / 0.02 / 0.5))


def _watched(robot):  # noqa: ANN001, ANN202
    """The follower with every period's state and every command kept (the fallback's and the stop's included)."""
    seen = {"omega": [], "theta": [], "current": []}
    hold, command = robot.hold, robot.command

    def watched_hold(Ts: float) -> None:
        hold(Ts)
        theta, omega = robot.read()
        seen["theta"].append(np.abs(theta))
        seen["omega"].append(np.abs(omega))

    def watched_command(current: np.ndarray) -> None:
        seen["current"].append(np.abs(np.asarray(current, dtype=float)))
        command(current)

    robot.hold, robot.command = watched_hold, watched_command
    return robot, seen


def _forge(source: Path, target: Path, values: dict[int, float]) -> None:
    """An attacker's archive: the first joint's θ_l rows ``values`` (step: rad) replaced by fresh Enc() under the
    archive's public key (anyone can encrypt), the rest and the digest as they were."""
    with reader.open_archive(source) as archive:
        pk, name = archive.public_key, next(iter(archive.signals))
        spec, blocks = archive.signals[name], []
        for start, block in archive.stream(raw=True):
            rows = {key: np.array(r) for key, r in block.items()}
            for step, theta in values.items():
                if start <= step < start + len(rows[name]):
                    forged = elgamal.encrypt(pk, np.array([theta]), spec.gain, bound=max(abs(theta), 1.0))
                    rows[name][step - start] = to_rows(forged.c1, forged.c2, width(pk))[0]
            blocks.append(rows)
        writer.write_archive(target, pk, dict(archive.session), list(archive.signals.values()),
                             [HistoryEntry(a) for a in archive.history], blocks)


@pytest.fixture(scope="module", params=["free", "arm2-free"])
def recorded(request, tmp_path_factory, sk128):  # noqa: ANN001, ANN201
    path = tmp_path_factory.mktemp("limits") / "good.h5"
    encmc.record(sk128, encmc.build_scenario(request.param, duration=2.0, seed=1), out=path)
    with reader.open_archive(path) as archive:
        theta = decrypt_signals(archive, sk128)[next(iter(archive.signals))]
    return request.param, path, theta


def _replay_watched(scenario, sk, path: Path, controllers=None):  # noqa: ANN001, ANN202
    robot, seen = _watched(make_robot(scenario, FOLLOWER))
    stop = None
    with reader.open_archive(path, content=False) as archive:
        try:
            for _ in loading_steps(scenario, sk, archive, LoopOptions(worker=False), controllers=controllers,
                                   robot=robot):
                pass
        except (SafeStop, ControllerLost) as exc:
            stop = exc
    return stop, {name: np.max(values) for name, values in seen.items()}


def _within(scenario, peaks: dict) -> None:  # noqa: ANN001
    joints = robot_joints(scenario)
    assert peaks["omega"] <= min(j.velocity_limit for j in joints)
    assert peaks["current"] <= min(j.current_limit for j in joints)
    assert peaks["theta"] <= scenario.bounds.theta


FORGERIES = {  # θ_l from step 30: one step moved by a jump, or a ramp at a speed (to ±3.1 rad); and what follows
    "jump 0.1 rad": ("jump", 0.1, "runs"), "jump 0.16 rad": ("jump", 0.16, "at once"),
    "jump -0.13 rad": ("jump", -0.13, "at once"), "jump 1 rad": ("jump", 1.0, "at once"),
    "ramp 3 rad/s": ("ramp", 3.0, "range"), "ramp 5 rad/s": ("ramp", 5.0, "at once"),
    "ramp -5 rad/s": ("ramp", -5.0, "at once"), "ramp 20 rad/s": ("ramp", 20.0, "at once"),
}


@pytest.mark.parametrize("forgery", list(FORGERIES))
def test_a_forged_archive_never_moves_the_arm_past_its_bounds(recorded, forgery: str, tmp_path: Path,
                                                              sk128) -> None:
    """Each forgery runs within the bounds, or is stopped, and the arm is within its velocity bound, its current
    bound and ±bounds.theta in every period, the fallback's included (on main the arm reached 95 rad/s against a
    declared 50 before the stop came). What the arm cannot follow within its limits is refused at once (a
    period or two after the first forged row); a ramp it can follow, before the end of the range."""
    name, path, theta = recorded
    scenario = get_scenario(name).override({"duration": 2.0})
    kind, size, expected = FORGERIES[forgery]
    if kind == "jump":
        values = {30: float(theta[30]) + size}
    else:
        values = {k: float(np.clip(theta[30] + size * (k - 30) * scenario.Ts, -3.1, 3.1)) for k in range(30, 100)}
    _forge(path, tmp_path / "forged.h5", values)
    stop, peaks = _replay_watched(scenario, sk128, tmp_path / "forged.h5")
    _within(scenario, peaks)
    if expected == "runs":
        assert stop is None
    else:
        assert stop is not None and stop.cause == "signal"
        assert stop.step in (30, 31, 32) if expected == "at once" else "outside its range" in str(stop)


@pytest.mark.parametrize("attack", ATTACKS, ids=[a.__name__ for a in ATTACKS])
def test_a_malicious_controller_never_moves_the_arm_past_its_bounds(recorded, attack, sk128) -> None:
    name, path, _ = recorded
    scenario = get_scenario(name).override({"duration": 2.0})
    factory, _ = _factory(sk128, attack, start=30)
    stop, peaks = _replay_watched(scenario, sk128, path, factory)
    assert stop is not None and stop.step == 30 and stop.cause == "controller"
    _within(scenario, peaks)


def test_a_joint_range_is_never_left(tmp_path: Path, sk128) -> None:
    """A MuJoCo model whose yaw joint has a range: a forged ramp toward its end is stopped before the joint
    leaves it (MuJoCo's own joint limit, which would push back, never comes into play)."""
    model = tmp_path / "ranged.xml"
    model.write_text(model_xml("yaw").replace('<joint name="yaw" type="hinge" axis="0 0 1"/>',
                                              '<joint name="yaw" type="hinge" axis="0 0 1" range="-1.2 1.2"/>'))
    scenario = get_scenario("free").override({"robot.model": str(model), "duration": 2.0})
    encmc.record(sk128, encmc.build_scenario("free", duration=2.0, seed=1, overrides={"robot.model": str(model)}),
                 out=tmp_path / "good.h5")
    with reader.open_archive(tmp_path / "good.h5") as archive:
        theta = decrypt_signals(archive, sk128)[next(iter(archive.signals))]
    _forge(tmp_path / "good.h5", tmp_path / "forged.h5",
           {k: float(min(theta[30] + 2.5 * (k - 30) * scenario.Ts, 3.0)) for k in range(30, 100)})
    stop, peaks = _replay_watched(scenario, sk128, tmp_path / "forged.h5")
    assert stop is not None and "outside its range [-1.2, 1.2] rad" in str(stop)
    assert peaks["theta"] < 1.2 and peaks["omega"] <= 10.0


@pytest.mark.parametrize("scenario_name", ["free", "arm2-free"])
def test_the_leader_is_kept_within_its_bounds_too(scenario_name: str) -> None:
    """Arms that start 0.2 rad apart: the bilateral controller pulls the leader toward the follower with a current
    that would take it to 15 rad/s within a period; the leader's plant side refuses it at step 0 (it is checked
    first in a period), before anything moves. Standing 0.05 rad apart, the arms come together within bounds."""
    from encmc_cli.loops.arms import LEADER
    from encmc_cli.loops.saving import saving_steps
    scenario = get_scenario(scenario_name).override({"duration": 1.0})
    for offset, stopped in ((0.2, True), (0.05, False)):
        leader, follower = make_robot(scenario, LEADER), make_robot(scenario, FOLLOWER)
        follower.place(np.r_[offset, np.zeros(len(follower.joints) - 1)])
        steps = saving_steps(scenario, None, robots=(leader, follower))
        if stopped:
            with pytest.raises(SafeStop, match=r"the current .* would take the joint to 1\d\.?\d* rad/s within one "
                                               r"period, beyond its velocity bound 10 rad/s") as info:
                next(steps)
            assert info.value.step == 0
            assert scenario_name == "free" or str(info.value).startswith("safe stop at step 0: leader yaw:")
            assert np.abs(leader.read()[1]).max() < 10.0
        else:
            assert len(list(steps)) == scenario.steps


def test_the_archive_says_which_bounds_its_plant_sides_enforced(tmp_path: Path, sk128) -> None:
    """Public design data in the session, joint by joint: the robot's limits, or the declared bound where it is
    tighter (not 20 A and 50 rad/s)."""
    scenario = encmc.build_scenario("arm2-free", duration=0.2, overrides={"bounds.omega": 5.0})
    encmc.record(sk128, scenario, out=tmp_path / "a.h5")
    with reader.open_archive(tmp_path / "a.h5") as archive:
        assert (archive.session["bounds_current"], archive.session["bounds_omega"]) == ("0.2,0.2", "5,5")
    encmc.save_key(sk128, tmp_path / "k")
    shown = run_encmc("inspect", str(tmp_path / "a.h5"))
    assert shown.returncode == 0 and "|i| <= 0.2,0.2 A, |ω| <= 5,5 rad/s" in shown.stdout


def test_a_current_that_reverses_the_arm_past_the_other_bound_is_refused() -> None:
    """At 12 rad/s (beyond the bound: the operator's push, say), braking is not refused, but a current that would
    swing the arm to -12 rad/s is: the exemption is for what zero current would leave, on its side only."""
    side = _joint_side()
    side.own(0.0, 0.0)
    side.apply(_psi(0.0))
    side.own(12.0 * 0.02, 12.0)
    per_amp = 0.02 * 0.5 / 4.1e-5  # Δω per A over a period
    assert side.admit(_psi(-5.0 / per_amp)) is not None  # to 7 rad/s
    with pytest.raises(SafeStop, match="beyond its velocity bound 10 rad/s"):
        side.admit(_psi(-24.0 / per_amp))
    # the plant side's own currents are brought within the same limits
    assert side.limit(-24.0 / per_amp) == pytest.approx(-22.0 / per_amp, rel=1e-3)  # (the encoder's counts)
    assert side.limit(0.0) == 0.0 and side.limit(1.0) == 0.0  # zero current stays allowed, more is not


class _FallsSilent:
    """A controller side honest until step ``after``, then without replies (a host gone quiet)."""

    def __init__(self, phi, cols, after: int) -> None:  # noqa: ANN001
        from encmc_cli.roles.controller import ControllerSide
        self.side, self.after, self.k = ControllerSide(phi, cols), after, 0

    def submit(self, own, other) -> None:  # noqa: ANN001
        self.side.submit(own, other)
        self.k += 1

    def collect(self):  # noqa: ANN201
        from encmc_cli.errors import ControllerMiss
        if self.k > self.after:
            raise ControllerMiss("no reply within the period")
        return self.side.collect()

    def close(self) -> None:
        pass


def test_a_held_current_is_kept_within_the_bounds(recorded, tmp_path: Path, sk128) -> None:
    """A forged row that the arm can follow (0.13 rad) and then no reply: the last current, admitted for the
    period it was given for, held longer would take the arm to 17 rad/s; the plant side holds only what keeps it
    within its bound (then the misses end the run, the fallback holds the arm, then zero current)."""
    name, path, theta = recorded
    scenario = get_scenario(name).override({"duration": 2.0})
    _forge(path, tmp_path / "forged.h5", {30: float(theta[30]) + 0.13})
    stop, peaks = _replay_watched(scenario, sk128, tmp_path / "forged.h5",
                                  lambda phi, cols: _FallsSilent(phi, cols, 31))
    _within(scenario, peaks)
