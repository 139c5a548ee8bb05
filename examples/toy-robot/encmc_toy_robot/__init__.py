"""A toy arm driver for encmc, registered as the robot ``toy`` (``pyproject.toml``'s ``encmc.robots`` entry
point): the shape of a real driver, with a simulated device behind it.

encmc calls ``ToyArm(arm="leader" or "follower", **options)`` once per arm a command drives; the options are the
``--robot-option KEY=VALUE`` strings, which the driver parses (an option it does not take is a TypeError, which
encmc reports as such). What encmc then calls is the robot interface of ``encmc_cli.robots``: ``joints`` (each
joint's nominal J̄, K̄, encoder and limits: the limits are the bounds encmc's plant side enforces and the archive
declares), ``read()``, ``command(current)``, ``hold(Ts)``, ``stop()`` and ``close()``.

``ToyBus`` stands in for the vendor's SDK: a real driver would open a serial port or a fieldbus there. Here each
motor is J ω̇ = K i - b ω + τ, integrated on 20 sub-steps a period; the leader's τ is an operator's hand pulling it
toward a slow sine (a real leader has a real operator), the follower's is zero (free space).
"""

from __future__ import annotations

import math

import numpy as np

from encmc_cli.robots import Joint

#: The toy motors' true parameters, and the datasheet values the driver reports (J̄, K̄): a few percent apart, as
#: a real arm's are.
J_TRUE, K_TRUE, VISCOUS = 4.5e-5, 0.48, 2e-5
J_NOMINAL, K_NOMINAL = 4.1e-5, 0.5
#: The motors' ratings, which every joint declares: current [A], velocity [rad/s], range [rad].
CURRENT_LIMIT, VELOCITY_LIMIT, RANGE = 0.2, 10.0, (-2.5, 2.5)
ENCODER_COUNTS = 51200


class ToyBus:
    """The device: ``joints`` motors, read and driven as a vendor's SDK would (angles, velocities, currents)."""

    def __init__(self, joints: int, operated: bool) -> None:
        self.theta, self.omega = np.zeros(joints), np.zeros(joints)
        self.current = np.zeros(joints)
        self.operated, self.t = operated, 0.0
        self.connected = True

    def set_currents(self, current: np.ndarray) -> None:
        self.current = np.clip(np.asarray(current, dtype=float), -CURRENT_LIMIT, CURRENT_LIMIT)  # the amplifier

    def cycle(self, Ts: float, substeps: int = 20) -> None:
        dt = Ts / substeps
        phase = np.arange(len(self.theta)) * 0.7
        for _ in range(substeps):
            tau = np.zeros_like(self.theta)
            if self.operated:  # the operator's hand: an impedance toward 0.3 sin(2π 0.4 t + phase)
                ref = 0.3 * np.sin(2 * math.pi * 0.4 * self.t + phase)
                ref_dot = 0.3 * 2 * math.pi * 0.4 * np.cos(2 * math.pi * 0.4 * self.t + phase)
                tau = 0.05 * (ref - self.theta) + 0.002 * (ref_dot - self.omega)
            self.omega += dt * (K_TRUE * self.current - VISCOUS * self.omega + tau) / J_TRUE
            self.theta += dt * self.omega
            self.t += dt


class ToyArm:
    """One arm of the toy device, as encmc's robot interface (``encmc_cli.robots.Robot``)."""

    def __init__(self, arm: str, joints: str = "1", port: str = "sim") -> None:
        if arm not in ("leader", "follower"):
            raise ValueError(f"unknown arm {arm!r}")
        try:
            n = int(joints)
        except ValueError:
            raise ValueError(f"joints={joints!r} is not a whole number") from None
        if not 1 <= n <= 6:
            raise ValueError(f"joints={n}: the toy has 1 to 6")
        if port != "sim":  # a real driver would open the port here, and fail here if it cannot
            raise ConnectionError(f"no toy arm at {port!r} (the toy is simulated: port=sim)")
        self.joints = tuple(Joint(f"j{j + 1}", J_NOMINAL, K_NOMINAL, ENCODER_COUNTS, current_limit=CURRENT_LIMIT,
                                  velocity_limit=VELOCITY_LIMIT, position_limits=RANGE) for j in range(n))
        self.bus = ToyBus(n, operated=arm == "leader")

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        return self.bus.theta.copy(), self.bus.omega.copy()

    def command(self, current: np.ndarray) -> None:
        self.bus.set_currents(current)

    def hold(self, Ts: float) -> None:  # a real arm would wait for its next cycle here
        self.bus.cycle(Ts)

    def stop(self) -> None:
        self.bus.set_currents(np.zeros(len(self.joints)))

    def close(self) -> None:
        self.bus.connected = False
