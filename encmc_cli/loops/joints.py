"""The saving and loading loops of arms with several joints, through the robot interface (:mod:`encmc_cli.robots`).

Each joint has its own four-channel bilateral controller, as in the motion-copying literature: Φ_j is built from
the joint's own nominal J̄_j and K̄_j (the paper's design, :func:`encmc_cli.sim.design.controller_matrix`), and
its DOB absorbs what the one-axis model leaves out (gravity, the inertia the other joints add, their coupling).
Every joint of every arm has its own plant side (encoding, encryption, Dec+, the declared bounds) and its own
controller side (Enc(Φ_j) ⊗ Enc(ξ_j), eq. (9)), so the controller side's work grows linearly with the joints.
The plant side sees its arm only through :class:`~encmc_cli.robots.Robot`: its ``read``, ``command``, ``hold``
and ``stop``; the simulations' truth (``true_external_torque``) goes to the metrics only.

Each period yields one :class:`~encmc_cli.loops.trace.Step` per joint, so that a joint's run is a
:class:`~encmc_cli.loops.trace.Trace` like the one-axis loop's, and its metrics and plots are the same. With the
built-in robot (one yaw joint) this loop computes exactly what :mod:`encmc_cli.loops.saving` computes (a test
holds it); the simulated network (:mod:`encmc_cli.sim.network`) is the one-axis loop's alone.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from encmc_cli import interrupts
from encmc_cli.crypto.fast.decplus import HintBook
from encmc_cli.crypto.secret import SecretKey
from encmc_cli.errors import ControllerLost, EncmcError, ParameterError, SafeStop
from encmc_cli.loops.clock import RealtimeClock
from encmc_cli.loops.faults import ControllerFactory, MissedPeriods, close_all, in_process
from encmc_cli.loops.loading import IDLE_HINTS, ArchiveRows, check_timing
from encmc_cli.loops.metrics import reproduction_metrics
from encmc_cli.loops.saving import ARM_NAMES, FOLLOWER, LEADER, decoding_error, output_or
from encmc_cli.loops.trace import Step, Trace, TraceBuilder
from encmc_cli.roles.controller import shared
from encmc_cli.roles.layout import OWN_TAU_EXT, OWN_THETA
from encmc_cli.memory.format import signal_name
from encmc_cli.memory.reader import Archive
from encmc_cli.results import Replay
from encmc_cli.loops.truth import truth_column
from encmc_cli.roles.plant import (LoopOptions, PlantSide, decrypt_scalings, decrypt_signals, make_encryptor,
                                   require_matching_key, start_pose)
from encmc_cli.robots import Joint, Robot, SimulatedRobot
from encmc_cli.sim import design as d
from encmc_cli.sim.scenarios import Scenario
from encmc_cli.sim.sensing import FrictionModel, Sensor
from encmc_cli.sim.trajectory import joint_trajectory


def robot_joints(scenario: Scenario) -> tuple[Joint, ...]:
    """The joints of the scenario's robot, with their nominal parameters."""
    if scenario.robot.builtin:
        c = scenario.controller
        return (Joint("yaw", c.J_nom, c.K_nom, scenario.arm.encoder_counts),)
    from encmc_cli.robots.mujoco import model_joints
    return model_joints(scenario.robot.model)


def make_robot(scenario: Scenario, arm: int) -> SimulatedRobot:
    """The scenario's simulated arm ``arm`` (LEADER: driven by the operator; FOLLOWER: meeting the environment)."""
    operator = scenario.operator if arm == LEADER else None
    environment = scenario.environment if arm == FOLLOWER else None
    if scenario.robot.builtin:
        from encmc_cli.robots.simulated import IntegratorRobot
        return IntegratorRobot(scenario.arm, robot_joints(scenario)[0], operator, environment)
    from encmc_cli.robots.mujoco import MujocoRobot
    return MujocoRobot(scenario.robot.model, scenario.Ts, scenario.arm.substeps, operator, environment)


def require_ideal_network(scenario: Scenario) -> None:
    """The simulated network (sim.network) sits in the one-axis loop only: refuse it here rather than ignore it."""
    if not scenario.network.ideal:
        raise ParameterError("the simulated network (network.*) is for the built-in one-axis arm so far",
                             "leave out --set network.... for an arm of several joints")


def joint_controller(scenario: Scenario, joint: Joint) -> d.ControllerParameters:
    """The controller design of ``joint``: the scenario's gains with the joint's own nominal J̄ and K̄."""
    return dataclasses.replace(scenario.controller, J_nom=joint.J_nom, K_nom=joint.K_nom)


def joint_phis(scenario: Scenario, joints: tuple[Joint, ...] | None = None) -> list[np.ndarray]:
    """Φ_j of every joint (8x11 each, eq. (7)) of ``joints`` (default: the scenario's robot's), each from the
    joint's own nominal J̄ and K̄ and the scenario's gains."""
    return [d.controller_matrix(joint_controller(scenario, joint)) for joint in joints or robot_joints(scenario)]


class JointSide:
    """One joint of one arm on the plant side: its sensor, its friction model, its controller state x and τ̂e,
    and its :class:`PlantSide`."""

    def __init__(self, scenario: Scenario, joint: Joint, plant: PlantSide, stream: int) -> None:
        self.joint = joint
        self.plant = plant
        # streams 0 and 1 are the one-axis loop's leader and follower: joint 0 is that loop bit for bit
        self.sensor = Sensor(scenario.sensing, joint.encoder_counts, scenario.Ts, stream)
        # the joint's own identified friction model where its robot has one, else the scenario's (model.*)
        self.model = FrictionModel(*joint.friction_model) if joint.friction_model else scenario.model
        self.x = np.zeros(d.N_STATE)
        self.tau_hat = 0.0

    def own(self, theta: float, omega: float) -> np.ndarray:
        """[x (5), θ̃, ω̂, τ̂e(k-1), f̂(θ̃, ω̂)] of this joint (as in the one-axis loop, ArmSide.own)."""
        theta, omega = self.sensor.measure(theta, omega)
        model = self.model.friction(theta, omega)
        if self.joint.gravity:  # the modelled weight of the link (robots.Joint)
            model += self.joint.gravity * math.cos(theta)
        return np.array(self.x.tolist() + [theta, omega, self.tau_hat, model])  # tolist: twice as fast as *

    def apply(self, psi: np.ndarray | None) -> float:
        """Keep ψ's state and τ̂e and return its current; zero current, the state kept, in a missed period."""
        if psi is None:
            return 0.0
        self.x = psi[: d.N_STATE]
        self.tau_hat = float(psi[d.TAU_EXT_OUT])
        return float(psi[d.CURRENT_OUT])


class RobotSide:
    """One arm: its robot and its joints' plant sides."""

    def __init__(self, robot: Robot, joints: list[JointSide], name: str) -> None:
        self.robot = robot
        self.joints = joints
        self.name = name

    def own(self, reading: tuple[np.ndarray, np.ndarray]) -> list[np.ndarray]:
        """Every joint's own signals from one ``robot.read()`` (θ, ω per joint)."""
        theta, omega = reading
        return [side.own(float(theta[j]), float(omega[j])) for j, side in enumerate(self.joints)]

    def advance(self, psis: list[np.ndarray | None], Ts: float) -> None:
        self.robot.command(np.array([side.apply(psi) for side, psi in zip(self.joints, psis)]))
        self.robot.hold(Ts)

    def stop(self, Ts: float) -> None:
        """The safe stop: zero current, and the period passes."""
        self.robot.stop()
        self.robot.hold(Ts)

    def close(self) -> None:
        """Zero current, then release the arm and the plant sides: at the end of every run, however it ends."""
        try:
            self.robot.stop()
        finally:
            try:
                self.robot.close()
            finally:
                for side in self.joints:
                    side.plant.close()


def _arm(scenario: Scenario, secret_key: SecretKey | None, options: LoopOptions, arm: int,
         hints: HintBook | None, encryptor: Any, robot: Robot | None = None) -> RobotSide:
    robot = robot if robot is not None else make_robot(scenario, arm)
    if not robot.joints:
        raise EncmcError(f"the {ARM_NAMES[arm]} robot has no joints", "give a robot with at least one joint")
    bounds = scenario.bounds.own(scenario.controller)
    joints = [JointSide(scenario, joint, PlantSide(secret_key, scenario.gains.xi, bounds, options, hints, encryptor),
                        2 * j + arm) for j, joint in enumerate(robot.joints)]
    return RobotSide(robot, joints, ARM_NAMES[arm])


def joint_saving_steps(scenario: Scenario, secret_key: SecretKey | None = None,
                       options: LoopOptions = LoopOptions(), clock: RealtimeClock | None = None,
                       controllers: ControllerFactory | None = None,
                       misses: MissedPeriods | None = None,
                       robots: tuple[Robot, Robot] | None = None) -> Iterator[list[Step]]:
    """The bilateral saving loop of ``scenario``'s robot, joint by joint (encrypted when a key is given); per
    period the list of every joint's :class:`Step`, with Enc(θ_l,j) and Enc(τ̂e_l,j) as they entered the leader's
    controllers. ``robots``: the (leader, follower) arms, any implementation of :class:`Robot` (default: the
    scenario's simulation); where they are not simulations the true torques are NaN."""
    require_ideal_network(scenario)
    misses = misses or MissedPeriods(options.max_misses)
    hints = HintBook() if options.shared_plant else None
    encryptor = make_encryptor(secret_key, options) if options.shared_plant else None
    arms: list[RobotSide] = []
    ctrls: list[Any] = []
    try:
        for arm in (LEADER, FOLLOWER):
            arms.append(_arm(scenario, secret_key, options, arm, hints, encryptor, robots[arm] if robots else None))
        leader, follower = ([side.joint.name for side in a.joints] for a in arms)
        if leader != follower:
            raise EncmcError(f"the leader's joints ({', '.join(leader)}) are not the follower's "
                             f"({', '.join(follower)})", "copy motion between arms with the same joints")
        if clock is not None and encryptor is not None:
            clock.idle = lambda: encryptor.top_up(options.pool)
        phis = joint_phis(scenario, arms[0].robot.joints)
        factory = controllers or in_process(options.fast)
        for side in arms:  # each joint's controller side receives its Enc(Φ_j) at set-up, and never a key
            for joint, phi in zip(side.joints, phis):
                ctrls.append(factory(*joint.plant.parameters(phi, scenario.gains.phi, scenario.bounds.phi_bound(phi))))
        yield from _saving_periods(scenario, arms, ctrls, clock, misses, phis)
    finally:
        close_all(*ctrls)
        for side in arms:
            side.close()
        if encryptor is not None:
            encryptor.close()


def _references(scenario: Scenario, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The operator's intended (θ*, ω*) of every joint on the whole sub-step grid: (steps·substeps + 1, n)."""
    grid = np.arange(scenario.steps * scenario.arm.substeps + 1) * (scenario.Ts / scenario.arm.substeps)
    pairs = [joint_trajectory(scenario.trajectory, scenario.trajectory2, j).sample(grid) for j in range(n)]
    return np.column_stack([p[0] for p in pairs]), np.column_stack([p[1] for p in pairs])


def _saving_periods(scenario: Scenario, arms: list[RobotSide], ctrls: list[Any], clock: RealtimeClock | None,
                    misses: MissedPeriods, phis: list[np.ndarray]) -> Iterator[list[Step]]:
    leader, follower = arms
    n = len(leader.joints)
    ctrl_l, ctrl_f = ctrls[:n], ctrls[n:]
    Ts, substeps = scenario.Ts, scenario.arm.substeps
    encrypted = leader.joints[0].plant.encrypted
    theta_ref, omega_ref = _references(scenario, n)
    for k in range(scenario.steps):
        interrupts.check()
        if clock is not None:
            clock.wait(k)
        window = slice(k * substeps, (k + 1) * substeps + 1)
        if isinstance(leader.robot, SimulatedRobot):  # a real leader has a real operator
            leader.robot.set_reference(theta_ref[window], omega_ref[window])
        tau_l, tau_f = _true_torque(leader.robot, n), _true_torque(follower.robot, n)
        started = time.perf_counter()
        true_l, true_f = leader.robot.read(), follower.robot.read()  # once a period: a driver's bus transaction
        plain_l, plain_f = leader.own(true_l), follower.own(true_f)
        where = ""  # the arm and joint a safe stop names
        try:
            own_l, own_f = [], []
            for side, plain, out in ((leader, plain_l, own_l), (follower, plain_f, own_f)):
                for joint, own in zip(side.joints, plain):
                    where = f"{side.name} {joint.joint.name}"
                    out.append(joint.plant.send(own))
            for j in range(n):  # every request leaves before any reply is awaited
                ctrl_l[j].submit(own_l[j], shared(own_f[j]))
                ctrl_f[j].submit(own_f[j], shared(own_l[j]))
            psi_l, psi_f = [], []
            for j in range(n):
                for side, ctrl, out in ((leader, ctrl_l[j], psi_l), (follower, ctrl_f[j], psi_f)):
                    where = f"{side.name} {side.joints[j].joint.name}"
                    products = misses.collect(where, ctrl, k)
                    out.append(side.joints[j].plant.receive(products) if products is not None else None)
        except SafeStop as stop:
            for side in arms:
                side.stop(Ts)
            raise stop.at(k).of(where) from None
        except ControllerLost:
            for side in arms:
                side.stop(Ts)
            raise
        wall = time.perf_counter() - started
        if clock is not None:
            clock.done()
        steps = []
        for j in range(n):
            lj, fj = leader.joints[j], follower.joints[j]
            steps.append(Step(
                k=k, t=k * Ts,
                psi_error=decoding_error(phis[j], plain_l[j], plain_f[j], psi_l[j], psi_f[j]) if encrypted else None,
                theta_l=float(true_l[0][j]), theta_f=float(true_f[0][j]),
                omega_l=float(true_l[1][j]), omega_f=float(true_f[1][j]),
                tau_hat_l=output_or(psi_l[j], d.TAU_EXT_OUT, lj.tau_hat),
                tau_hat_f=output_or(psi_f[j], d.TAU_EXT_OUT, fj.tau_hat),
                tau_l=float(tau_l[j]), tau_f=float(tau_f[j]),
                current_l=output_or(psi_l[j], d.CURRENT_OUT, 0.0), current_f=output_or(psi_f[j], d.CURRENT_OUT, 0.0),
                theta_ref=float(theta_ref[k * substeps, j]), wall=wall, own_l=plain_l[j], own_f=plain_f[j],
                enc_theta_l=own_l[j][OWN_THETA] if encrypted else None,
                enc_tau_l=own_l[j][OWN_TAU_EXT] if encrypted else None))
        leader.advance(psi_l, Ts)
        follower.advance(psi_f, Ts)
        yield steps


def _true_torque(robot: Robot, n: int) -> np.ndarray:
    """The true external torque per joint where the robot is a simulation; NaN for a real one."""
    return robot.true_external_torque() if isinstance(robot, SimulatedRobot) else np.full(n, np.nan)


def collect_joints(steps: Iterator[list[Step]], scenario: Scenario) -> list[Trace]:
    """A run of :func:`joint_saving_steps` to the end, as one :class:`Trace` per joint."""
    builders: list[TraceBuilder] = []
    for period in steps:
        if not builders:
            builders = [TraceBuilder(scenario) for _ in period]
        for builder, step in zip(builders, period):
            builder.add(step)
    if not builders:
        raise EncmcError("the run has no steps", "record for at least one sampling period")
    return [builder.finish() for builder in builders]


def run_joint_saving(scenario: Scenario, secret_key: SecretKey | None = None,
                     options: LoopOptions = LoopOptions()) -> list[Trace]:
    """The saving loop of ``scenario``'s robot run to the end, one :class:`Trace` per joint."""
    return collect_joints(joint_saving_steps(scenario, secret_key, options), scenario)


#: How far [rad] a real follower may stand from where the replayed motion begins (it is not moved there).
START_TOLERANCE = 0.05


def start_at(robot: Robot, pose: np.ndarray, joints: tuple[Joint, ...]) -> None:
    """A simulated follower starts at rest at ``pose``, where the replayed motion begins (a cut archive's
    mid-motion too; a recording's own start is 0); a real one must already stand there (homed by its driver):
    a joint farther than START_TOLERANCE away is refused before any current is commanded."""
    if isinstance(robot, SimulatedRobot):
        robot.place(pose)
        return
    theta, _ = robot.read()
    far = np.flatnonzero(np.abs(np.asarray(theta, dtype=float) - pose) > START_TOLERANCE)
    if far.size:
        j = int(far[0])
        raise EncmcError(f"the follower's joint {joints[j].name} is at {float(theta[j]):.3f} rad, but the motion "
                         f"begins at {pose[j]:.3f} rad", "home the arm to the archive's start pose first")


def archive_joints(archive: Archive, joints: tuple[Joint, ...], robot: str) -> tuple[Joint, ...]:
    """``joints`` (the follower robot's), refused unless they are the archive's (same names, same order)."""
    stored = str(archive.session.get("joints", "yaw")).split(",")
    if stored != [joint.name for joint in joints]:
        raise ParameterError(f"{archive.path} holds the joints {', '.join(stored)}, but the robot "
                             f"'{robot}' has {', '.join(j.name for j in joints)}",
                             "replay on the robot the motion was recorded on (--set robot.model=...)")
    return joints


def joint_loading_steps(scenario: Scenario, secret_key: SecretKey, archive: Archive,
                        options: LoopOptions = LoopOptions(), clock: RealtimeClock | None = None,
                        controllers: ControllerFactory | None = None, misses: MissedPeriods | None = None,
                        robot: Robot | None = None, plaintext: bool = False,
                        ) -> Iterator[tuple[int, float, RobotSide, list[np.ndarray | None]]]:
    """The follower's encrypted loop over the archive, joint by joint: per step (k, wall seconds, the follower,
    every joint's ψ_f or None where its controller side missed the period), before the follower is advanced.
    Each joint's controller side receives that joint's Enc(α_x θ_l,k) and Enc(α_y τ̂e_l,k) from the archive.
    ``robot``: the follower, any implementation of :class:`Robot` (default: the scenario's simulation).
    ``plaintext``: the paper's Remark 2, as in :func:`~encmc_cli.loops.loading.loading_steps`: the plant side
    decrypts the archive and runs every joint's controller unencrypted, beside itself."""
    check_timing(scenario, archive)
    require_ideal_network(scenario)
    if plaintext:
        require_matching_key(archive, secret_key)
        targets = decrypt_signals(archive, secret_key)  # Remark 2: the plant side reads the motion itself
    key = None if plaintext else secret_key
    misses = misses or MissedPeriods(options.max_misses)
    hints, encryptor = HintBook(), make_encryptor(key, options)
    follower: RobotSide | None = None
    ctrls: list[Any] = []
    try:
        follower = _arm(scenario, key, options, FOLLOWER, hints, encryptor, robot)
        joints = archive_joints(archive, follower.robot.joints,
                                scenario.robot.model if robot is None else type(robot).__name__)
        names = [[signal_name(q, joint.name, len(joints)) for q in ("theta", "tau_ext")] for joint in joints]
        start_at(follower.robot, start_pose(archive, secret_key, [theta for theta, _ in names],
                                            [joint.encoder_counts for joint in joints], scenario.bounds.theta),
                 joints)
        plant = follower.joints[0].plant  # the joints' plant sides share the hints: any of them prepares them
        rows: Any = ArchiveRows(archive, plant, options, clock, names)
        if plaintext:
            rows = ((k, [np.array([targets[theta][k], targets[tau][k]]) for theta, tau in names])
                    for k in range(archive.steps))
        elif clock is not None:
            def idle() -> None:
                plant.top_up(options.pool)
                rows.prepare_hints(IDLE_HINTS)
            clock.idle = idle
        factory = controllers or in_process(options.fast)
        for side, phi in zip(follower.joints, joint_phis(scenario, joints)):
            ctrls.append(factory(*side.plant.parameters(phi, scenario.gains.phi, scenario.bounds.phi_bound(phi),
                                                        paired=not plaintext and rows.terms == 2)))
        for k, others in rows:
            if clock is not None:
                clock.wait(k)
            started = time.perf_counter()
            where = ""  # the joint a safe stop names
            try:
                own = []
                for side, o in zip(follower.joints, follower.own(follower.robot.read())):
                    where = f"follower {side.joint.name}"
                    own.append(side.plant.send(o))
                for ctrl, mine, other in zip(ctrls, own, others):
                    ctrl.submit(mine, other)
                psis = []
                for side, ctrl in zip(follower.joints, ctrls):
                    where = f"follower {side.joint.name}"
                    products = misses.collect(where, ctrl, k)
                    psis.append(side.plant.receive(products) if products is not None else None)
            except SafeStop as stop:
                follower.stop(scenario.Ts)
                raise stop.at(k).of(where) from None
            except ControllerLost:
                follower.stop(scenario.Ts)
                raise
            wall = time.perf_counter() - started
            if clock is not None:
                clock.done()
            yield k, wall, follower, psis
            follower.advance(psis, scenario.Ts)
    finally:
        close_all(*ctrls)
        if follower is not None:
            follower.close()
        if encryptor is not None:
            encryptor.close()


def replay_joints(scenario: Scenario, secret_key: SecretKey, archive: Archive,
                  on_step: Callable[[int], None] | None = None, options: LoopOptions = LoopOptions(),
                  clock: RealtimeClock | None = None, controllers: ControllerFactory | None = None,
                  truth: dict[str, np.ndarray] | None = None, plaintext: bool = False) -> Replay:
    """Reproduce an archive of several joints on the scenario's robot (see
    :func:`~encmc_cli.loops.loading.replay_archive`): the reproduction metrics of every joint under ``joints``
    (judged against the saving run's true torques where ``truth`` has them, columns as
    :func:`~encmc_cli.loops.truth.truth_column`), the first joint's also at the top."""
    require_matching_key(archive, secret_key)
    joints = archive_joints(archive, robot_joints(scenario), scenario.robot.model)
    n, names = archive.steps, [joint.name for joint in joints]
    theta_f, tau_hat_f, tau_f = (np.zeros((n, len(joints))) for _ in range(3))
    wall = np.zeros(n)
    misses = MissedPeriods(options.max_misses)
    # closed when the loop ends, however it ends: it owns the plant sides' worker, the sessions and the robot
    with contextlib.closing(joint_loading_steps(scenario, secret_key, archive, options, clock, controllers, misses,
                                                plaintext=plaintext)) as steps:
        for k, seconds, follower, psis in steps:
            interrupts.check()
            theta_f[k] = follower.robot.read()[0]
            tau_f[k] = _true_torque(follower.robot, len(joints))
            tau_hat_f[k] = [psi[d.TAU_EXT_OUT] if psi is not None else side.tau_hat
                            for side, psi in zip(follower.joints, psis)]
            wall[k] = seconds
            if on_step:
                on_step(k)
    targets = decrypt_signals(archive, secret_key)
    alphas = decrypt_scalings(archive, secret_key) if truth is not None else {}
    traces, per_joint = {}, {}
    for j, name in enumerate(names):
        signals = {"t": targets["t"], "theta_f": theta_f[:, j], "tau_hat_f": tau_hat_f[:, j], "tau_f": tau_f[:, j],
                   "target_theta": targets[signal_name("theta", name, len(names))],
                   "target_tau": targets[signal_name("tau_ext", name, len(names))], "wall": wall}
        alpha_tau = None
        if truth is not None:
            signals["reference_tau"] = truth[truth_column("tau_f", name, len(names))]
            alpha_tau = alphas[signal_name("tau_ext", name, len(names))]
        traces[name] = Trace(scenario, signals)
        per_joint[name] = reproduction_metrics(traces[name], alpha_tau)
    metrics = {"archive": str(archive.path), "scenario": scenario.name, "robot": scenario.robot.model,
               "steps": n, "follower": "plaintext" if plaintext else "encrypted", **per_joint[names[0]],
               **({"joints": per_joint} if len(names) > 1 else {}),
               **misses.report(), **(clock.report() if clock is not None else {})}
    return Replay(metrics, Path(archive.path), traces[names[0]],
                  f"loading phase: {Path(archive.path).name} on {scenario.name} ({scenario.robot.model})",
                  joint_traces=traces)
