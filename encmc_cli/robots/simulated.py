"""The built-in integrator behind the robot interface: the one-joint yaw arm of the paper's scenarios.

It is :class:`encmc_cli.sim.arm.Arm` (semi-implicit Euler on ``arm.substeps`` sub-steps, the paper's friction
model, the operator's impedance or the spring-damper block) seen through :class:`encmc_cli.robots.Robot`, so that
the loops run the paper's arm and a MuJoCo model with the same code.
"""

from __future__ import annotations

import numpy as np

from encmc_cli.robots import Joint, SimulatedRobot
from encmc_cli.sim.arm import Arm, ArmParameters, Environment, ExternalTorque, Operator


class IntegratorRobot(SimulatedRobot):
    """One yaw joint integrated by encmc itself; ``operator`` for a leader, ``environment`` for a follower."""

    def __init__(self, arm: ArmParameters, joint: Joint, operator: Operator | None = None,
                 environment: Environment | None = None) -> None:
        self.joints = (joint,)
        self._arm = Arm(arm)
        self._external = ExternalTorque(operator, environment)
        self._current: float | list[float] = 0.0  # held over the period, or one per sub-step
        self._tau = 0.0
        self._sample()

    def _sample(self) -> None:
        # read()'s arrays are made when the state changes (hold, place), not in read(): a read is inside the
        # loop's timed step, as a driver's bus transaction is; read-only, since every read of a period shares them
        self._reading = (np.array([self._arm.theta]), np.array([self._arm.omega]))
        for values in self._reading:
            values.flags.writeable = False

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        return self._reading

    def command(self, current: np.ndarray) -> None:
        self._current = float(np.asarray(current, dtype=float)[0])

    def command_substeps(self, currents: np.ndarray) -> None:
        self._current = [float(c) for c in np.asarray(currents, dtype=float)[:, 0]]

    def hold(self, Ts: float) -> None:
        self._tau = self._arm.advance(self._current, Ts, self._external)
        self._sample()

    def stop(self) -> None:
        self._current = 0.0

    def set_reference(self, theta_ref: np.ndarray, omega_ref: np.ndarray) -> None:
        self._external.set_reference(np.asarray(theta_ref)[:, 0], np.asarray(omega_ref)[:, 0])

    def true_external_torque(self) -> np.ndarray:
        return np.array([self._tau])

    def place(self, theta: np.ndarray) -> None:
        self._arm.theta, self._arm.omega = float(np.asarray(theta, dtype=float)[0]), 0.0
        self._tau = self._external(0, self._arm.theta, 0.0)
        self._sample()
