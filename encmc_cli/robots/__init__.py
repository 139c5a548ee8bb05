"""The robot interface: what the plant side needs of an arm, and nothing more.

A plant side talks to its arm through five calls, whatever is behind them (the built-in integrator, MuJoCo, or a
real robot's driver):

- ``joints``: the arm's joints, in order, each with the nominal parameters its controller is designed with
  (:class:`Joint`: J̄, K̄, encoder resolution); they are the datasheet values, not the truth;
- ``read()``: the joint angles [rad] and velocities [rad/s] now. The plant side's
  :class:`~encmc_cli.sim.sensing.Sensor` then treats them as a simulation's: it rounds the angles to the joint's
  encoder counts (idempotent for a driver's readings of that resolution), adds ``sensing.noise`` (0 by default:
  keep it so on hardware) and, with ``sensing.velocity=difference`` (the default), estimates ω from the angles;
  ``sensing.velocity=exact`` uses the driver's velocities;
- ``command(current)``: motor currents [A] per joint, held until the next command (the plant side has already
  limited them to their declared bounds, see :mod:`encmc_cli.roles.plant`);
- ``hold(Ts)``: the clock: return when the next sampling period begins (a simulation integrates the held
  currents over Ts; a driver sleeps until its next deadline, or lets :class:`~encmc_cli.loops.clock.RealtimeClock`
  do it and returns at once);
- ``stop()``: the safe stop: zero current now (and the brakes, where the arm has them); after it the loop lets
  the period pass (``hold``) and calls ``close()``. Every run ends with ``stop()`` then ``close()``, whatever
  ends it (the last step, a safe stop, Ctrl-C, an error).

The loops (:mod:`encmc_cli.loops.saving`, :mod:`encmc_cli.loops.loading`) use nothing else, so they run against any implementation:
:class:`~encmc_cli.robots.simulated.IntegratorRobot` (the one-joint arm of encmc's paper scenarios) and
:class:`~encmc_cli.robots.mujoco.MujocoRobot` (n joints from an MJCF model). A simulation also tells the truth the
plant side cannot measure (``true_external_torque()``): the metrics use it, the controller never does. README.md,
"Robots", shows how a real driver is wrapped.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np


@dataclass(frozen=True)
class Joint:
    """One joint as its controller is designed for it: name, nominal inertia J̄ [kg m²], nominal torque constant
    K̄ [N m/A], the encoder's counts per joint revolution, and the modelled gravity torque Ḡ cos θ [N m] (Ḡ = 0
    on a vertical axis), which the plant side adds to its friction model f̂ so that the reaction-force observer
    reports contact, not the link's weight (a model of one's own angle only, zero at the horizontal: right for a
    joint whose link alone hangs on it, as the paper's pitch; a shoulder carrying an elbow needs the arm's full
    gravity model). ``friction_model``: the plant side's identified f̂ coefficients â1 … â5 of this joint (None:
    the scenario's ``model.*``).

    The joint's own limits, which its plant side enforces (:meth:`encmc_cli.sim.bounds.SignalBounds.for_joint`):
    ``current_limit`` [A], the largest |i| its motor takes (its rating, or the amplifier's setting);
    ``velocity_limit`` [rad/s], the largest |ω| it may reach; ``position_limits`` [rad], its range (lower,
    upper), where it has one. None: the joint declares none, and the scenario's ``bounds.current`` or
    ``bounds.omega`` must then be set."""

    name: str
    J_nom: float
    K_nom: float
    encoder_counts: int
    gravity: float = 0.0
    friction_model: tuple[float, float, float, float, float] | None = None
    current_limit: float | None = None
    velocity_limit: float | None = None
    position_limits: tuple[float, float] | None = None


@runtime_checkable
class Robot(Protocol):
    """What the plant side calls (see the module docstring); arrays have one entry per joint, in ``joints``'
    order, in SI units."""

    joints: tuple[Joint, ...]

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        """(θ [rad], ω [rad/s]) of every joint now."""
        ...

    def command(self, current: np.ndarray) -> None:
        """Hold ``current`` [A] on every joint's motor from now until the next command."""
        ...

    def hold(self, Ts: float) -> None:
        """Return when the next sampling period begins (``Ts`` [s] after this one)."""
        ...

    def stop(self) -> None:
        """Zero current on every joint now (the safe stop)."""
        ...

    def close(self) -> None:
        """Release the arm (after a stop, or at the end of a run)."""
        ...


@runtime_checkable
class ArmModel(Protocol):
    """The plant side's own model of a whole arm (optional: a robot offers one as its ``arm_model``): every
    torque on each joint at a measured state but its motor's, its friction and the external one, that is gravity
    and the links' coupling (Coriolis and centrifugal), from the arm's inverse dynamics. Its joints then take
    those torques as feedforward and their J̄ from the model (:func:`encmc_cli.loops.arms.joint_controller`), in
    place of a per-joint Ḡ cos θ."""

    def torques(self, theta: np.ndarray, omega: np.ndarray) -> np.ndarray:
        """The modelled torque [N m] on every joint at the angles ``theta`` [rad] and velocities ``omega``
        [rad/s] (one entry per joint, in ``joints``' order)."""
        ...


class SimulatedRobot:
    """What the simulations share beyond the interface: the operator's intended motion for the sub-steps of the
    coming period (a leader's), and the true external torque per joint (the metrics' ground truth)."""

    joints: tuple[Joint, ...]

    def set_reference(self, theta_ref: np.ndarray, omega_ref: np.ndarray) -> None:
        """The operator's intended (θ*, ω*) on this period's sub-step grid: arrays (substeps + 1, joints)."""
        raise NotImplementedError

    def true_external_torque(self) -> np.ndarray:
        """τe [N m] per joint at the start of the period (operator's or environment's), as the arm feels it."""
        raise NotImplementedError

    def command_substeps(self, currents: np.ndarray) -> None:
        """Currents [A] for each sub-step of the coming period, (substeps, joints), in place of one held current:
        what the simulated network (:mod:`encmc_cli.sim.network`) makes of replies that arrive within a period.
        The next :meth:`command` or :meth:`stop` holds one current again."""
        raise NotImplementedError

    def place(self, theta: np.ndarray) -> None:
        """Put the arm at rest at the angles ``theta`` [rad] (a simulation's start pose: where a real arm is
        brought by homing it before a replay)."""
        raise NotImplementedError

    def close(self) -> None:
        """Nothing to release in a simulation."""
