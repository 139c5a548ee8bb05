"""Arms with several joints, simulated by MuJoCo from the MJCF models shipped in ``robots/models``.

MuJoCo integrates the rigid-body dynamics (inertia that changes with the configuration, gravity, Coriolis
coupling) and solves the contact with the block; what MJCF cannot say is added here, each sub-step, as joint
torques (``qfrc_applied``): the paper's friction and cable model f = a1 θ + a2 atan(a3 ω + a4) + a5 per joint
(eq. (5)-(6), coefficients in the model's ``friction_<joint>`` numeric) and the operator's impedance on a
leader. The motors are the model's actuators, with the torque constant K as their gear, so ``ctrl`` is the
current in A. The time step is Ts / ``arm.substeps`` (MuJoCo's Euler integrator is semi-implicit, like encmc's
own), and the current is held over each period.

A model's ``nominal_<joint>`` numeric holds J̄, K̄ and Ḡ, the datasheet values its joint's controller is designed
with (Ḡ cos θ: the modelled gravity torque); ``model_<joint>`` the plant side's identified friction coefficients
â1 … â5 (the MuJoCo models' own: ``model.*`` and ``arm.*`` are the built-in arm's); ``encoder_<joint>`` the
encoder's counts per revolution. The block of a contact scenario is the model's ``block`` geom, turned to
``environment.block_angle`` about the first joint's axis; its stiffness and damping are MuJoCo's, from the geom's
``solref`` and ``solimp`` (``environment.stiffness`` and ``damping`` are the built-in spring-damper block's).
"""

from __future__ import annotations

import math
from functools import cache
from importlib import resources

import numpy as np

from encmc_cli.errors import EncmcError
from encmc_cli.robots import Joint, SimulatedRobot
from encmc_cli.sim.arm import Environment, Operator

#: The models shipped with encmc, by name (``robot.model``).
MODELS = {"yaw": "yaw.xml", "yaw-pitch": "yaw_pitch.xml"}


def _mujoco():  # noqa: ANN202 - the module; imported on first use (it takes ~0.1 s and is not needed otherwise)
    try:
        import mujoco
    except ImportError:  # pragma: no cover - a dependency of encmc, but an environment may lack it
        raise EncmcError("MuJoCo is not installed", "pip install mujoco (a dependency of encmc)") from None
    return mujoco


@cache
def model_xml(name: str) -> str:
    """The MJCF text of the shipped model ``name``."""
    if name not in MODELS:
        raise EncmcError(f"unknown robot model '{name}'", f"choose one of {', '.join(MODELS)}")
    return resources.files("encmc_cli.robots").joinpath("models", MODELS[name]).read_text("utf-8")


def model_joints(name: str) -> tuple[Joint, ...]:
    """The joints of the shipped model ``name`` with their nominal parameters (from its numerics)."""
    model = _mujoco().MjModel.from_xml_string(model_xml(name))
    return tuple(_joint(model, j) for j in range(model.njnt))


def _numeric(model, name: str) -> np.ndarray:  # noqa: ANN001
    try:
        return np.array(model.numeric(name).data, dtype=float)
    except KeyError:
        raise EncmcError(f"the robot model lacks its numeric '{name}'", "see encmc_cli/robots/mujoco.py") from None


def _joint(model, j: int) -> Joint:  # noqa: ANN001
    name = model.joint(j).name
    J_nom, K_nom, gravity = _numeric(model, f"nominal_{name}")
    friction = tuple(float(a) for a in _numeric(model, f"model_{name}"))
    if len(friction) != 5:
        raise EncmcError(f"the robot model's numeric 'model_{name}' has {len(friction)} values", "give â1 … â5")
    return Joint(name, float(J_nom), float(K_nom), int(_numeric(model, f"encoder_{name}")[0]), float(gravity),
                 friction)


class MujocoRobot(SimulatedRobot):
    """One arm of the model ``name``: a leader (``operator``) or a follower (``environment``: the block)."""

    def __init__(self, name: str, Ts: float, substeps: int, operator: Operator | None = None,
                 environment: Environment | None = None) -> None:
        mujoco = _mujoco()
        self._mj = mujoco
        self.model = mujoco.MjModel.from_xml_string(model_xml(name))
        self.model.opt.timestep = Ts / substeps
        self.Ts = Ts
        self.data = mujoco.MjData(self.model)
        self.substeps = substeps
        self.joints = tuple(_joint(self.model, j) for j in range(self.model.njnt))
        n = len(self.joints)
        self._friction = np.array([_numeric(self.model, f"friction_{j.name}") for j in self.joints]).reshape(n, 5)
        self._operator = operator
        self._theta_ref = np.zeros((substeps + 1, n))
        self._omega_ref = np.zeros((substeps + 1, n))
        self._place_block(environment)
        self._current = np.zeros(n)
        mujoco.mj_forward(self.model, self.data)
        self._tau = self._external(0)

    def _place_block(self, environment: Environment | None) -> None:
        """The ``block`` geom at the environment's angle, or out of the way (no contacts) where there is none."""
        try:
            block = self.model.geom("block")
        except KeyError:
            if environment is not None and environment.block_angle is not None:
                raise EncmcError("this robot model has no block", "choose a model with a 'block' geom") from None
            return
        if environment is None or environment.block_angle is None:
            block.contype[:] = block.conaffinity[:] = 0
            return
        a = environment.block_angle
        self.model.body("block").quat[:] = math.cos(a / 2), 0.0, 0.0, math.sin(a / 2)

    def _external(self, n: int) -> np.ndarray:
        """τe per joint at sub-step n: the operator's impedance torque, or minus the contact's joint torque."""
        if self._operator is not None:
            d = self.data
            return (self._operator.stiffness * (d.qpos - self._theta_ref[n])
                    + self._operator.damping * (d.qvel - self._omega_ref[n]))
        return -np.array(self.data.qfrc_constraint)

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        return np.array(self.data.qpos), np.array(self.data.qvel)

    def command(self, current: np.ndarray) -> None:
        self._current = np.asarray(current, dtype=float).copy()

    def hold(self, Ts: float) -> None:
        """Ts of simulated time with the commanded currents (the time step was set from Ts at construction)."""
        if abs(Ts - self.Ts) > 1e-12:
            raise EncmcError(f"this MuJoCo arm steps periods of {self.Ts} s, not {Ts} s",
                             "make the robot with the loop's sampling period")
        mujoco, model, d = self._mj, self.model, self.data
        a1, a2, a3, a4, a5 = self._friction.T
        d.ctrl[:] = self._current
        for n in range(self.substeps):
            theta, omega = d.qpos, d.qvel
            friction = a1 * theta + a2 * np.arctan(a3 * omega + a4) + a5
            applied = -friction
            if self._operator is not None:
                applied = applied - self._external(n)
            d.qfrc_applied[:] = applied
            mujoco.mj_step(model, d)
        mujoco.mj_forward(model, d)  # the contact forces at the period's end, for τe
        self._tau = self._external(self.substeps)

    def stop(self) -> None:
        self._current = np.zeros(len(self.joints))

    def set_reference(self, theta_ref: np.ndarray, omega_ref: np.ndarray) -> None:
        self._theta_ref, self._omega_ref = np.asarray(theta_ref, float), np.asarray(omega_ref, float)

    def true_external_torque(self) -> np.ndarray:
        return self._tau
