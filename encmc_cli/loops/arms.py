"""The arms of the loops, as the plant side sees them: a :class:`~encmc_cli.robots.Robot` and one plant side per
joint, with the controller state each joint's loop carries through the plant side.

Each joint has its own four-channel bilateral controller, as in the motion-copying literature: Φ_j is built from
the joint's own nominal J̄_j and K̄_j (the paper's design, :func:`encmc_cli.sim.design.controller_matrix`), and
its DOB absorbs what the one-axis model leaves out (gravity, the inertia the other joints add, their coupling).
Every joint of every arm has its own plant side (encoding, encryption, Dec+, the declared bounds) and its own
controller side (Enc(Φ_j) ⊗ Enc(ξ_j), eq. (9)), so the controller side's work grows linearly with the joints.
The plant side sees its arm only through :class:`~encmc_cli.robots.Robot`: ``read``, ``command``, ``hold`` and
``stop``; the simulations' truth (``true_external_torque``) goes to the metrics only. The built-in one-axis arm
is :class:`~encmc_cli.robots.simulated.IntegratorRobot` through the same code.

Between a plant side and its controller sides there may be a simulated network (:mod:`encmc_cli.sim.network`):
an arm's replies then arrive late, or never, and each is applied from its arrival on the simulation's sub-step
grid (:meth:`SimulatedRobot.command_substeps`). It needs a simulated arm: a real one has a real network.
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING

import numpy as np

from encmc_cli.crypto.fast.decplus import HintBook
from encmc_cli.crypto.secret import SecretKey
from encmc_cli.errors import EncmcError, ParameterError, SafeStop
from encmc_cli.loops.faults import MissedPeriods
from encmc_cli.memory.format import JOINT_NAME
from encmc_cli.robots import ArmModel, Joint, Robot, SimulatedRobot
from encmc_cli.roles.plant import LoopOptions, PlantSide
from encmc_cli.sim import design as d
from encmc_cli.sim.network import Faults, Link
from encmc_cli.sim.scenarios import Scenario
from encmc_cli.sim.sensing import FrictionModel, Sensor

if TYPE_CHECKING:
    from encmc_cli.memory.reader import Archive

#: The arms, as indices (each joint's random streams are 2 j + arm) and as named in messages.
LEADER, FOLLOWER = 0, 1
ARM_NAMES = ("leader", "follower")

#: How far [rad] a real follower may stand from where the replayed motion begins (it is not moved there).
START_TOLERANCE = 0.05


def robot_joints(scenario: Scenario) -> tuple[Joint, ...]:
    """The joints of the scenario's robot, with their nominal parameters."""
    if scenario.robot.builtin:
        c = scenario.controller
        return (Joint("yaw", c.J_nom, c.K_nom, scenario.arm.encoder_counts,
                      current_limit=scenario.arm.current_limit, velocity_limit=scenario.arm.velocity_limit),)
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


def joint_controller(scenario: Scenario, joint: Joint, modelled: bool = False) -> d.ControllerParameters:
    """The controller design of ``joint``: the scenario's gains with the joint's own nominal J̄ and K̄. A joint of
    an arm the plant side models whole (``modelled``, :attr:`RobotSide.arm_model`) takes its modelled torques as
    feedforward (ControllerParameters.feedforward), and its force gain keeps the scenario's force-channel loop
    gain Kf J̄ (Kf times ``controller.J_nom``): such an arm's inertias span decades (a UR5e's 0.04 to 3.8 kg m²),
    and one Kf for all would give its wrist a force channel a hundred times weaker than its shoulder's."""
    if not modelled:
        return dataclasses.replace(scenario.controller, J_nom=joint.J_nom, K_nom=joint.K_nom)
    c = scenario.controller
    return dataclasses.replace(c, J_nom=joint.J_nom, K_nom=joint.K_nom, Kf=c.Kf * c.J_nom / joint.J_nom,
                               feedforward=True)


def joint_bounds(scenario: Scenario, joint: Joint | None = None, modelled: bool = False) -> np.ndarray:
    """The bounds ``joint``'s plant side checks its own signals against (default: the scenario's robot's first
    joint): the declared ones within the joint's limits (SignalBounds.for_joint, DESIGN.md section 6), with the
    joint's own J̄ and K̄."""
    joint = joint or robot_joints(scenario)[0]
    return scenario.bounds.for_joint(joint).own(joint_controller(scenario, joint, modelled))


def joint_phis(scenario: Scenario, joints: tuple[Joint, ...] | None = None,
               modelled: bool = False) -> list[np.ndarray]:
    """Φ_j of every joint (8x11 each, eq. (7)) of ``joints`` (default: the scenario's robot's), each from the
    joint's own nominal J̄ and K̄ and the scenario's gains (with feedforward where the arm is ``modelled``)."""
    return [d.controller_matrix(joint_controller(scenario, joint, modelled))
            for joint in joints or robot_joints(scenario)]


class JointSide:
    """One joint of one arm on the plant side: its sensor, its friction model, its controller state x and τ̂e,
    and its :class:`PlantSide`."""

    def __init__(self, scenario: Scenario, joint: Joint, plant: PlantSide, stream: int,
                 modelled: bool = False) -> None:
        self.joint = joint
        self.modelled = modelled  # own() is given the arm model's torques, which enter as feedforward
        self.plant = plant
        # what admit() keeps the joint within: its velocity bound and range (SignalBounds.for_joint)
        self.omega_bound = float(plant.own_bounds[d.N_STATE + 1])
        self.current_bound = float(plant.psi_bounds[d.CURRENT_OUT])
        theta_bound = float(plant.own_bounds[d.N_STATE])
        low, high = joint.position_limits or (-theta_bound, theta_bound)
        self.range = max(low, -theta_bound), min(high, theta_bound)
        self.theta: float | None = None  # θ̃ of this period and of the one before (own())
        self.previous: float | None = None
        self.omega_hat = 0.0  # ω̂ of this period
        self.signals = [0.0, 0.0, 0.0, 0.0]  # θ̃, ω̂, τ̂e(k-1), f̂ of this period (own())
        self.acceleration = 0.0  # the nominal model's ω̇ over the last period, under the current applied (apply())
        self.tau_dist = 0.0  # τ̂d of the last reply
        self.sensor = Sensor(scenario.sensing, joint.encoder_counts, scenario.Ts, stream)
        # the joint's own identified friction model where its robot has one, else the scenario's (model.*)
        self.model = FrictionModel(*joint.friction_model) if joint.friction_model else scenario.model
        self.x = np.zeros(d.N_STATE)
        self.tau_hat = 0.0
        self.faults, self.Ts = scenario.faults, scenario.Ts
        # admit()'s model of a period: Δω per A of current and per N m of other torque, Ts K̄ / J̄ and Ts / J̄
        self._per_current, self._per_torque = scenario.Ts * joint.K_nom / joint.J_nom, scenario.Ts / joint.J_nom
        self.controller = joint_controller(scenario, joint, modelled)
        self.phi: np.ndarray | None = None  # Φ_j in plaintext, for the local fallback (RobotSide.fall_back)
        self.replied = 0.0  # the current the last reply gave
        self.missed = 0  # periods in a row without a reply

    def own(self, theta: float, omega: float, arm_torque: float | None = None) -> np.ndarray:
        """[x (5), θ̃, ω̂, τ̂e(k-1), f̂] of this joint: measured, estimated and modelled on the plant side (once a
        period). f̂ is the friction model at (θ̃, ω̂) plus the link's weight Ḡ cos θ̃, or, for a joint of an arm
        modelled whole, plus ``arm_torque``: the arm model's gravity and coupling on this joint."""
        theta, omega = self.sensor.measure(theta, omega)
        if self.theta is None and (self.joint.gravity or arm_torque is not None):
            self.settle(theta, arm_torque)
        self.previous, self.theta = self.theta, theta
        self.omega_hat = omega
        model = self.model.friction(theta, omega)
        if arm_torque is not None:
            model += arm_torque
        elif self.joint.gravity:  # the modelled weight of the link (robots.Joint)
            model += self.joint.gravity * math.cos(theta)
        self.signals = [theta, omega, self.tau_hat, model]
        return np.array(self.x.tolist() + self.signals)  # tolist: twice as fast as *

    def again(self) -> np.ndarray:
        """This period's own signals once more, with the state as it is now (the fallback's first period: the arm
        has not moved since own() measured it, and measuring again at the same instant would tell ω̂ it is at rest)."""
        return np.array(self.x.tolist() + self.signals)

    def settle(self, theta: float, arm_torque: float | None = None) -> None:
        """Start the controller state where the joint, at rest at ``theta``, holds its modelled weight Ḡ cos θ:
        the observers' low-pass states at their steady state under a constant input w (DESIGN.md section 3's
        filters, b w / (1 - a)), the DOB's w = K̄ i_prev = Ḡ cos θ and the RFOB's w = K̄ i_prev - f̂(θ, 0) - Ḡ cos θ,
        and i_prev = Ḡ cos θ / K̄. The first period's τ̂d is then the weight, its current holds the link from the
        first period on (the feedforward of its weight) and its τ̂e is minus the friction model's torque at rest (zero
        for the pitch joints shipped); from zero, the link sags until the DOB has learnt its weight (0.14 rad in
        0.1 s, pitch). It does not make up for a wrong weight: Ḡ must be identified to about 1 % (the shipped
        model's is 1.3 % low; 10 % low, the sag over 0.2 s is 69 mrad again and the force channel's bias
        1.6 mN m, the phantom force the operator feels).

        A joint of an arm modelled whole (``arm_torque``: the model's gravity at rest) starts with its current
        holding the modelled torque f̂ at rest, the feedforward, and both observers at zero: with feedforward
        their inputs, K̄ i_prev - f̂, are zero at rest."""
        if arm_torque is not None:
            held = self.model.friction(theta, 0.0) + arm_torque
            self.x = np.zeros(d.N_STATE)
            self.x[d.I_PREV] = held / self.joint.K_nom
            self.tau_dist, self.acceleration = held, 0.0
            return
        weight = self.joint.gravity * math.cos(theta)
        a, b, _, _ = d.observer_filter(self.controller.g, self.Ts)
        self.x = np.zeros(d.N_STATE)
        self.x[d.Q] = b * weight / (1.0 - a)  # the DOB's input K̄ i_prev + J̄ g ω at rest: the weight
        # the RFOB's: that minus f̂ at rest, the friction model's (cable) torque and the modelled weight
        self.x[d.Z] = -b * self.model.friction(theta, 0.0) / (1.0 - a)
        self.x[d.I_PREV] = weight / self.joint.K_nom
        self.tau_dist, self.acceleration = weight, 0.0

    def others(self, tau_dist: float) -> float:
        """Every torque on the joint but its current, as the nominal model J̄ ω̇ = K̄ i - τ̂d takes it, from the DOB's
        τ̂d: τ̂d itself, or with feedforward (an arm modelled whole) τ̂d plus the modelled f̂ the DOB leaves out."""
        return tau_dist + self.signals[3] if self.modelled else tau_dist

    def _coasting(self, tau_dist: float) -> tuple[float, float]:
        """(θ̃_k, ω_k+1 with zero current) by the plant side's nominal model of the joint, J̄ ω̇ = K̄ i - τ̂d, with
        τ̂d the DOB's estimate of every other torque on it (friction, weight, contact, the operator), the current
        held over each period: ω at t_k from the last two angles, (θ̃_k - θ̃_k-1) / Ts + (Ts / 2) ω̇_k-1 (exact
        for a constant ω̇, and without the velocity estimate's lag), then ω_k+1 = ω_k + Ts ω̇_k."""
        theta, previous, Ts = self.theta, self.previous, self.Ts
        omega = self.omega_hat if previous is None else (theta - previous) / Ts + 0.5 * Ts * self.acceleration
        return theta, omega - self._per_torque * tau_dist

    def _allowed(self, theta: float, coasting: float) -> tuple[float, float, float, float]:
        """The velocities and angles a current may lead to: (ω low, ω high, θ low, θ high). Within the bound and
        the range, or between them and where zero current leads (a current that brakes an arm already beyond is
        not what takes it there; one that reverses it beyond the other side is)."""
        bound, (low, high) = self.omega_bound, self.range
        theta_coasting = theta + 2 * self.Ts * coasting
        return (min(-bound, coasting), max(bound, coasting), min(low, theta_coasting), max(high, theta_coasting))

    def admit(self, psi: np.ndarray) -> np.ndarray:
        """ψ, unless its current would take the joint past its velocity bound within the coming period or out of
        its range within two: then SafeStop, before anything is applied (DESIGN.md section 6; the prediction:
        :meth:`_coasting`, the limits: :meth:`_allowed`). The range (the joint's, within ±bounds.theta) must hold
        a period later at the predicted velocity too, θ̃_k + 2 Ts ω_k+1: a refusal in the next period stops the
        arm only in the period after. The current's own bound is Dec+'s check (:meth:`PlantSide.receive`); a
        current the plant side commands itself goes through :meth:`limit` instead."""
        # this runs every period for every joint of both arms: plain floats and constants made once (__init__)
        tau_dist = psi.item(d.TAU_DIST_OUT)
        if self.modelled:  # others(), inline: this is the hot path
            tau_dist += self.signals[3]
        theta, coasting = self._coasting(tau_dist)
        current = psi.item(d.CURRENT_OUT)
        omega_next = coasting + self._per_current * current
        bound, (low, high) = self.omega_bound, self.range
        theta_next = theta + 2 * self.Ts * omega_next
        if -bound <= omega_next <= bound and low <= theta_next <= high:  # the usual case
            return psi
        omega_low, omega_high, theta_low, theta_high = self._allowed(theta, coasting)
        if not omega_low <= omega_next <= omega_high:  # NaN too
            raise SafeStop("current", f"the current {current:.4g} A would take the joint to {omega_next:.4g} rad/s "
                           f"within one period, beyond its velocity bound {bound:.4g} rad/s", omega_next, bound)
        if not theta_low <= theta_next <= theta_high:
            raise SafeStop("current", f"the current {current:.4g} A would take the joint to {theta_next:.4g} rad "
                           f"within two periods, outside its range [{low:.4g}, {high:.4g}] rad",
                           theta_next, high if theta_next > high else low)
        return psi

    def limit(self, current: float, tau_dist: float | None = None) -> float:
        """``current`` brought within what :meth:`admit` allows (and the current's bound): for a current the
        plant side commands itself, a missed period's held or ramped one (the faults') or its fallback's, which
        it must keep within the bounds as it does the controller's, but with no reply to refuse. ``tau_dist``:
        the DOB's estimate to predict with (default: the last reply's)."""
        if self.theta is None:  # nothing measured yet: nothing to predict from, only the current's bound
            return min(max(current, -self.current_bound), self.current_bound)
        theta, coasting = self._coasting(self.tau_dist if tau_dist is None else tau_dist)
        omega_low, omega_high, theta_low, theta_high = self._allowed(theta, coasting)
        gain, span = self._per_current, 2 * self.Ts * self._per_current  # Δω and Δθ (two periods) per A
        low = max((omega_low - coasting) / gain, (theta_low - theta - 2 * self.Ts * coasting) / span,
                  -self.current_bound)
        high = min((omega_high - coasting) / gain, (theta_high - theta - 2 * self.Ts * coasting) / span,
                   self.current_bound)
        return min(max(current, low), high) if low <= high else 0.0

    def apply(self, psi: np.ndarray | None) -> float:
        """Take ψ = [x_next; τ̂d, τ̂e, i]: keep the state and τ̂e and return the current. In a missed period (ψ
        None) the state is kept and the current is the faults' (:class:`~encmc_cli.sim.network.Faults`: the last
        one held, ramped down over further misses, or zero), which the state's i then is: the observers
        (K̄ i_prev) see the current actually applied."""
        if psi is None:
            self.missed += 1
            # held or ramped, and within the bounds: a held current that was admitted for the last period can take
            # the joint past them in this one
            current = self.limit(float(self.faults.current(self.replied, self.missed, self.Ts)))
            if self.x[d.I_PREV] != current:
                self.x = self.x.copy()  # a view of the last ψ, which the trace may keep
                self.x[d.I_PREV] = current
        else:
            self.missed = 0
            self.x = psi[: d.N_STATE]
            self.tau_hat = float(psi[d.TAU_EXT_OUT])
            self.tau_dist = self.others(float(psi[d.TAU_DIST_OUT]))
            current = self.replied = float(psi[d.CURRENT_OUT])
        self.acceleration = (self.joint.K_nom * current - self.tau_dist) / self.joint.J_nom
        return current


class RobotSide:
    """One arm: its robot, its joints' plant sides, and the simulated network to its controller sides (``link``,
    None where the network is ideal: such a loop is then bit for bit the one without a network)."""

    def __init__(self, robot: Robot, joints: list[JointSide], name: str, link: Link | None = None,
                 faults: Faults = Faults(), arm_model: ArmModel | None = None) -> None:
        self.robot, self.faults = robot, faults
        self.arm_model = arm_model  # the plant side's own model of the whole arm, or None (robots.ArmModel)
        self.joints = joints
        self.name = name
        self.link = link
        self.period = 0  # the period being advanced: the one a missed slot of the network is counted in
        self._hold: list[float] = []  # each joint's angle the fallback holds (hold_still)

    def where(self, j: int) -> str:
        """How messages name joint ``j`` of this arm: the arm, and the joint where the arm has several."""
        return self.name if len(self.joints) == 1 else f"{self.name} {self.joints[j].joint.name}"

    def own(self, reading: tuple[np.ndarray, np.ndarray]) -> list[np.ndarray]:
        """Every joint's own signals from one ``robot.read()`` (θ, ω per joint)."""
        theta, omega = reading
        if not len(theta) == len(omega) == len(self.joints):
            raise EncmcError(f"the {self.name} robot read {len(theta)} angles and {len(omega)} velocities for its "
                             f"{len(self.joints)} joints", "fix the robot's read() to give one of each per joint")
        if self.arm_model is None:
            return [side.own(float(t), float(w)) for side, t, w in zip(self.joints, theta, omega)]
        # gravity and the links' coupling at the state read, from the plant side's own model of the arm
        torques = self.arm_model.torques(np.asarray(theta, dtype=float), np.asarray(omega, dtype=float))
        return [side.own(float(t), float(w), float(q)) for side, t, w, q in zip(self.joints, theta, omega, torques)]

    def advance(self, k: int, psis: list[np.ndarray | None], Ts: float) -> None:
        """Period k with every joint's ψ (None: its controller side missed the period: the faults' current, the
        state kept), at once or through the simulated network."""
        self.period = k
        if self.link is None:
            self.robot.command(np.array([side.apply(psi) for side, psi in zip(self.joints, psis)]))
            self.robot.hold(Ts)
            return
        link, robot = self.link, self.robot
        assert isinstance(robot, SimulatedRobot)  # checked where the link is made (make_arm)
        # one reply per arm and period, all its joints' ψ together: answered unless every joint was missed
        link.send(k, None if all(psi is None for psi in psis) else psis)
        schedule = np.zeros((link.substeps, len(self.joints)))
        # at each sub-step every joint's current: a reply's, or the faults' of a missed slot (within the bounds)
        for n, held in enumerate(link.currents(k, self._currents, self._limit)):
            schedule[n] = held
        robot.command_substeps(schedule)
        robot.hold(Ts)
        newest = link.newest((k + 1) * Ts)
        if newest is not None:
            for side, psi in zip(self.joints, newest):
                side.apply(psi)
        for side, currents in zip(self.joints, schedule.T):  # what the period applied, sub-step by sub-step
            side.acceleration = float(np.mean(side.joint.K_nom * currents - side.tau_dist)) / side.joint.J_nom

    def _limit(self, held: np.ndarray) -> np.ndarray:
        """The faults' currents of a missed slot, each within its joint's bounds (JointSide.limit)."""
        return np.array([side.limit(float(i)) for side, i in zip(self.joints, np.broadcast_to(held, len(self.joints)))])

    def _currents(self, reply: list[np.ndarray | None]) -> np.ndarray:
        """Every joint's current of one reply through the network (for a joint its controller missed, the current
        it holds: the reply came, so the miss is that joint's alone and isolated)."""
        return np.array([float(psi[d.CURRENT_OUT]) if psi is not None else side.replied
                         for side, psi in zip(self.joints, reply)])

    def stop(self, Ts: float) -> None:
        """The safe stop: zero current, and the period passes (after :func:`fall_back`, where the loop runs it)."""
        self.robot.stop()
        self.robot.hold(Ts)

    def hold_still(self, Ts: float, start: bool) -> bool:
        """One period of the local fallback (:func:`fall_back`): each joint's controller in plaintext, holding the
        angle it had at the fallback's ``start``, its current brought within the joint's current bound and what
        keeps it within its velocity bound and range (:meth:`JointSide.limit`). False, with nothing commanded,
        where a measured or computed value is beyond its declared bound: the arm is then stopped at once."""
        if start:  # in the period whose reply was refused: what was measured in it, not a second reading
            for side in self.joints:
                side.x = side.x.copy()  # a view of the last ψ, which the trace may keep
                # the position error's memory as if the held angle had been the reference a period ago too,
                # θ̃_k - θ̃_k-1: ė then damps the motion from the first period on (e = 0 would leave the first
                # period undamped), and no stale e of the encrypted loop kicks it
                side.x[d.E] = side.theta - side.previous if side.previous is not None else 0.0
            own = [side.again() for side in self.joints]
            self._hold = [float(o[d.N_STATE]) for o in own]  # each joint's measured θ
        else:
            own = self.own(self.robot.read())
        currents = []
        for side, o, angle in zip(self.joints, own, self._hold):
            theta, omega, tau_hat, model = o[d.N_STATE:]  # own(): [x, θ̃, ω̂, τ̂e(k-1), f̂]
            xi = np.concatenate((o[: d.N_STATE], [angle, theta, omega, -tau_hat, tau_hat, model]))
            psi = side.phi @ xi
            if np.any(np.abs(o) > side.plant.own_bounds):
                return False
            # the fallback is the plant side's own servo: its current saturates at the bound and at what keeps the
            # joint within its velocity bound and range (JointSide.limit: braking an arm that a refused command
            # left moving fast may take all of it), and the state's i is the current applied
            psi[d.CURRENT_OUT] = psi[d.I_PREV] = side.limit(psi.item(d.CURRENT_OUT),
                                                            side.others(psi.item(d.TAU_DIST_OUT)))
            if not np.all(np.abs(psi) <= side.plant.psi_bounds):
                return False
            currents.append(side.apply(psi))
        self.robot.command(np.array(currents))
        self.robot.hold(Ts)
        return True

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


def fall_back(arms: list[RobotSide], Ts: float) -> int:
    """DESIGN.md section 6: after a safe stop (too many misses, a controller fault, a signal beyond its bound) the
    plant side keeps every arm still itself, for ``faults.fallback`` seconds, before it lets go. Each joint's
    controller runs on the plant side in plaintext (the paper's Remark 2: ψ = Φ_j ξ with its own Φ_j) as a
    position hold at the angle the joint had when the fallback began: θ_other is that angle and τ̂e_other =
    -τ̂e_self cancels the force channel, so the position loop and the observers remain, their states going on
    from the encrypted loop's (gravity and contact included). All arms period by period together; an arm with a
    value beyond its declared bound leaves at once. Returns the periods run."""
    active = [side for side in arms if side.faults.fallback > 0 and all(j.phi is not None for j in side.joints)]
    periods = int(round(max((side.faults.fallback for side in active), default=0.0) / Ts))
    for n in range(periods):
        still = []
        for side in active:
            if side.hold_still(Ts, n == 0):
                still.append(side)
            else:
                side.robot.stop()  # at once, not after the other arms' fallback
        active = still
        if not active:
            return n
    return periods


def make_arm(scenario: Scenario, secret_key: SecretKey | None, options: LoopOptions, arm: int,
             hints: HintBook | None, encryptor: object, misses: MissedPeriods,
             robot: Robot | None = None) -> RobotSide:
    """Arm ``arm`` of ``scenario`` (its robot: ``robot``, or the scenario's simulation), a plant side per joint
    (sharing ``hints`` and ``encryptor`` where they are given: one plant computer), and the scenario's simulated
    network, whose missed slots ``misses`` counts."""
    robot = robot if robot is not None else make_robot(scenario, arm)
    if not scenario.network.ideal and not isinstance(robot, SimulatedRobot):  # before anything is commanded
        raise ParameterError("the simulated network (network.*) delays the replies to a simulated arm; a real arm "
                             "has a real network", "leave out the network.* parameters with robots of one's own")
    if not robot.joints:
        raise EncmcError(f"the {ARM_NAMES[arm]} robot has no joints", "give a robot with at least one joint")
    names = [joint.name for joint in robot.joints]
    for name in names:  # the archive names its signals after the joints: refused before anything moves
        if not isinstance(name, str) or not JOINT_NAME.fullmatch(name):
            raise EncmcError(f"the {ARM_NAMES[arm]} robot's joint name {name!r} is not 1 to 64 letters, digits, _ "
                             "or -", "name every joint so (the archive names its signals after them)")
    if len(set(names)) != len(names):
        raise EncmcError(f"the {ARM_NAMES[arm]} robot names two joints alike ({', '.join(names)})",
                         "give every joint a name of its own")
    # each joint's plant side checks its own bounds: the declared ones within the joint's limits (DESIGN.md 6)
    arm_model = getattr(robot, "arm_model", None)  # an arm the plant side models whole (robots.ArmModel)
    modelled = arm_model is not None
    bounds = [joint_bounds(scenario, joint, modelled) for joint in robot.joints]
    # streams 2 j + arm: joint 0's are the one-axis arm's leader (0) and follower (1) streams
    joints = [JointSide(scenario, joint, PlantSide(secret_key, scenario.gains.xi, own, options, hints, encryptor),
                        2 * j + arm, modelled) for j, (joint, own) in enumerate(zip(robot.joints, bounds))]
    for side, phi in zip(joints, joint_phis(scenario, tuple(robot.joints), modelled)):
        side.phi = phi
    side = RobotSide(robot, joints, ARM_NAMES[arm], faults=scenario.faults, arm_model=arm_model)
    if not scenario.network.ideal:
        side.link = Link(scenario.network, scenario.Ts, scenario.arm.substeps, arm,
                         lambda served: misses.slot(side.name, served, side.period), scenario.faults)
    return side


def true_torque(robot: Robot, n: int) -> np.ndarray:
    """The true external torque per joint where the robot is a simulation; NaN for a real one."""
    return robot.true_external_torque() if isinstance(robot, SimulatedRobot) else np.full(n, np.nan)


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
                             "replay on the robot the motion was recorded on («robot», or «set:robot.model»)")
    return joints
