"""Arms with several joints, simulated by MuJoCo from the MJCF models shipped in ``robots/models`` (``robot.model``
``yaw``, ``yaw-pitch`` or ``ur5e``, a six-joint arm modelled whole) or from an MJCF file of one's own
(``robot.model=PATH.xml``: hinge joints, one motor per joint in the joints' order, and the numerics below for
every joint).

MuJoCo integrates the rigid-body dynamics (inertia that changes with the configuration, gravity, Coriolis
coupling) and solves the contact with the block; what MJCF cannot say is added here, each sub-step, as joint
torques (``qfrc_applied``): the paper's friction and cable model f = a1 θ + a2 atan(a3 ω + a4) + a5 per joint
(eq. (5)-(6), coefficients in the model's ``friction_<joint>`` numeric) and the operator's impedance on a
leader. The motors are the model's actuators, with the torque constant K as their gear, so ``ctrl`` is the
current in A. The time step is Ts / ``arm.substeps`` (MuJoCo's Euler integrator is semi-implicit, like encmc's
own), and the current is held over each period.

A model's ``nominal_<joint>`` numeric holds J̄, K̄ and Ḡ, the datasheet values its joint's controller is designed
with (Ḡ cos θ: the modelled gravity torque); ``model_<joint>`` the plant side's identified friction coefficients â1
… â5 (the MuJoCo models' own: ``model.*`` and ``arm.*`` are the built-in arm's); ``encoder_<joint>`` the encoder's
counts per revolution. A joint's limits, which its plant side enforces (:class:`~encmc_cli.robots.Joint`): its
motor's ``ctrlrange`` (current [A], with ``ctrllimited``, so that MuJoCo's motor saturates there too), its ``range``
(with ``limited``) and its ``velocity_<joint>`` numeric [rad/s]. The block of a contact scenario is the model's
``block`` geom, turned to ``environment.block_angle`` about the first joint's axis; its stiffness and damping are
MuJoCo's, from the geom's ``solref`` and ``solimp`` (``environment.stiffness`` and ``damping`` are the built-in
spring-damper block's).
The block is a geom of its own body, a child of the worldbody without joints, placed so that its face meets the
first link at angle 0: encmc turns that body about the first joint's axis, through its anchor.
"""

from __future__ import annotations

import hashlib
from functools import cache
from importlib import resources
from pathlib import Path

import numpy as np

from encmc_cli.errors import EncmcError, ParameterError
from encmc_cli.memory.format import JOINT_NAME
from encmc_cli.robots import Joint, SimulatedRobot
from encmc_cli.sim.arm import Environment, Operator

#: The models shipped with encmc, by name (``robot.model``; it also takes the path of an MJCF file of one's own).
MODELS = {"yaw": "yaw.xml", "yaw-pitch": "yaw_pitch.xml", "ur5e": "ur5e.xml"}
#: Contact torques below this [N m] are the solver's residue, not contact (see MujocoRobot._external).
CONTACT_RESIDUE = 1e-6
#: A joint's name: what the archive's signal names and the session's ``joints`` can carry.


def _mujoco():  # noqa: ANN202 - the module; imported on first use (it takes ~0.1 s and is not needed otherwise)
    try:
        import mujoco
    except ImportError:  # pragma: no cover - a dependency of encmc, but an environment may lack it
        raise EncmcError("MuJoCo is not installed", "pip install mujoco (a dependency of encmc)") from None
    return mujoco


@cache
def _shipped(name: str) -> str:
    return resources.files("encmc_cli.robots").joinpath("models", MODELS[name]).read_text("utf-8")


def model_xml(name: str) -> str:
    """The MJCF text of ``name``: a model shipped with encmc, or the path of an MJCF file of one's own (read each
    time: a replay checks it against the digest its recording stored)."""
    if name in MODELS:
        return _shipped(name)
    if not name.lower().endswith(".xml"):
        raise ParameterError(f"unknown robot model '{name}'",
                             f"choose one of {', '.join(MODELS)}, or give the path of an MJCF file (.xml)")
    try:
        return Path(name).read_text("utf-8")
    except FileNotFoundError:
        raise EncmcError(f"robot model {name} does not exist", "check the path of the MJCF file") from None
    except (OSError, UnicodeError) as exc:
        raise EncmcError(f"robot model {name} cannot be read ({type(exc).__name__})",
                         "give a readable MJCF file in UTF-8") from None


def model_digest(name: str) -> str:
    """SHA-256 of the model's MJCF text: what a recording stores, so that a replay on an edited file is refused."""
    return hashlib.sha256(model_xml(name).encode("utf-8")).hexdigest()


def model_name(name: str) -> str:
    """The name a recording stores: a shipped model's, or the absolute path of a file of one's own."""
    return name if name in MODELS else str(Path(name).resolve())


def load_model(name: str):  # noqa: ANN201 - a mujoco.MjModel
    """The compiled model ``name`` (see :func:`model_xml`), checked to be an arm encmc can drive: hinge joints,
    one motor per joint in joint order, and every joint's numerics (see the module docstring)."""
    mujoco = _mujoco()
    model_xml(name)  # a missing or unreadable file is told as such
    try:
        # MuJoCo resolves a file's includes and meshes from its folder
        model = (mujoco.MjModel.from_xml_string(model_xml(name)) if name in MODELS
                 else mujoco.MjModel.from_xml_path(str(Path(name))))
    except ValueError as exc:
        said = " ".join(str(exc).split())[:300] or type(exc).__name__  # MuJoCo's message, on one line
        raise EncmcError(f"robot model {name}: MuJoCo cannot load it ({said})", "fix the MJCF file") from None
    if model.njnt < 1 or any(model.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE for j in range(model.njnt)):
        raise EncmcError(f"robot model {name}: its joints must be hinges (one or more)",
                         "encmc drives rotary joints, one motor each")
    drives = [int(model.actuator_trnid[a, 0]) if model.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT else -1
              for a in range(model.nu)]
    if model.nu != model.njnt or drives != list(range(model.njnt)):
        names = ", ".join(model.joint(j).name if j >= 0 else "no joint" for j in drives)
        raise EncmcError(f"robot model {name}: it needs one motor per joint, in the joints' order "
                         f"({model.nu} actuators driving {names or 'nothing'}; joints "
                         f"{', '.join(model.joint(j).name for j in range(model.njnt))})",
                         "give each joint one <motor joint=...>, in the joints' order")
    for a in range(model.nu):  # a <motor>: torque = gear x ctrl, no activation dynamics, no bias (not <position>)
        if (model.actuator_dyntype[a] != mujoco.mjtDyn.mjDYN_NONE
                or model.actuator_biastype[a] != mujoco.mjtBias.mjBIAS_NONE
                or model.actuator_gaintype[a] != mujoco.mjtGain.mjGAIN_FIXED or model.actuator_gainprm[a, 0] != 1):
            raise EncmcError(f"robot model {name}: actuator {a} is not a <motor> (a servo or a filtered actuator "
                             "would close a loop of its own around the current)", "use <motor joint=... gear=K>")
    for j in range(model.njnt):
        joint = model.joint(j).name
        if not JOINT_NAME.fullmatch(joint):
            raise EncmcError(f"robot model {name}: joint name {joint!r} is not letters, digits, _ or -",
                             "name every joint so (the archive names its signals after them)")
        for numeric, size in (("nominal", 3), ("model", 5), ("friction", 5), ("encoder", 1)):
            values = _numeric(model, f"{numeric}_{joint}", name)
            if values.size != size or not np.all(np.isfinite(values)):
                raise EncmcError(f"robot model {name}: numeric '{numeric}_{joint}' needs {size} finite values",
                                 "see encmc_cli/robots/mujoco.py for the numerics of a joint")
    return model


def model_joints(name: str) -> tuple[Joint, ...]:
    """The joints of the model ``name`` with their nominal parameters (from its numerics)."""
    return _joints(load_model(name), name)


#: The numeric of a model the plant side models whole (``data="1"``; see :class:`MujocoArmModel`).
ARM_MODEL = "encmc_arm_model"


def modelled_whole(model) -> bool:  # noqa: ANN001
    """Whether the model declares that the plant side models the arm whole (the numeric :data:`ARM_MODEL`)."""
    try:
        return bool(np.array(model.numeric(ARM_MODEL).data, dtype=float)[0] == 1)
    except KeyError:
        return False


def start_inertias(model) -> np.ndarray:  # noqa: ANN001
    """Each joint's inertia at the model's start pose (qpos0): the diagonal of the joint-space mass matrix
    M(q0), the links beyond it and the motors' armature included."""
    mujoco = _mujoco()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    full = np.zeros((model.nv, model.nv))
    try:
        mujoco.mj_fullM(model, data, full)  # MuJoCo 3.3 on
    except TypeError:  # pragma: no cover - MuJoCo 3.2's signature
        mujoco.mj_fullM(model, full, data.qM)
    return np.diag(full).copy()


def _joints(model, source: str) -> tuple[Joint, ...]:  # noqa: ANN001
    inertias = start_inertias(model) if modelled_whole(model) else None
    return tuple(_joint(model, j, source, None if inertias is None else float(inertias[j]))
                 for j in range(model.njnt))


def _numeric(model, name: str, source: str = "") -> np.ndarray:  # noqa: ANN001
    try:
        return np.array(model.numeric(name).data, dtype=float)
    except KeyError:
        raise EncmcError(f"robot model {source}: it lacks the numeric '{name}'",
                         "see encmc_cli/robots/mujoco.py for the numerics of a joint") from None


def _joint(model, j: int, source: str, start_inertia: float | None = None) -> Joint:  # noqa: ANN001
    """Joint ``j`` from its numerics; of an arm the plant side models whole, J̄ is ``start_inertia`` (M(q0)'s) and
    the weight Ḡ the arm model's, so its numeric's J̄ and Ḡ must be 0."""
    name = model.joint(j).name
    J_nom, K_nom, gravity = _numeric(model, f"nominal_{name}", source)
    if start_inertia is not None:
        if J_nom != 0 or gravity != 0:
            raise EncmcError(f"robot model {source}: nominal_{name} gives J̄ and Ḡ, but the arm is modelled whole "
                             f"({ARM_MODEL}), which takes them from the model", "give them as 0: nominal_"
                             f"{name} data=\"0 K̄ 0\"")
        J_nom = start_inertia
    friction = tuple(float(a) for a in _numeric(model, f"model_{name}", source))
    counts = float(_numeric(model, f"encoder_{name}", source)[0])
    if not (J_nom > 0 and K_nom > 0):
        raise EncmcError(f"robot model {source}: joint {name}'s J̄ and K̄ (nominal_{name}) must be positive",
                         "fix its numerics")
    if not (counts >= 0 and counts == int(counts)):
        raise EncmcError(f"robot model {source}: encoder_{name} = {counts:g} is not a whole number of counts "
                         "(0: no quantization)", "fix its numerics")
    encoder = int(counts)
    return Joint(name, float(J_nom), float(K_nom), encoder, float(gravity), friction, *_limits(model, j, source))


#: A joint's (current, velocity, position) limits as robots.Joint takes them; None where there is none.
_Limits = tuple[float | None, float | None, tuple[float, float] | None]


def _limits(model, j: int, source: str) -> _Limits:  # noqa: ANN001
    """Joint ``j``'s current, velocity and position limits (robots.Joint): its motor's ``ctrlrange`` (the
    smaller end's magnitude: a symmetric bound within both), its ``velocity_<joint>`` numeric (MJCF has no
    velocity limits) and its ``range``; None where the model has none."""
    name = model.joint(j).name
    current = None
    if model.actuator_ctrllimited[j]:  # motor j drives joint j (load_model checks it)
        low, high = (float(v) for v in model.actuator_ctrlrange[j])
        if not low < 0 < high:  # MuJoCo would clamp zero current, and a stop, into it
            raise EncmcError(f"robot model {source}: motor {name}'s ctrlrange [{low:g}, {high:g}] does not contain "
                             "zero current", "give the motor a ctrlrange around 0, e.g. ctrlrange=\"-0.2 0.2\"")
        current = min(-low, high)
    velocity = None
    try:
        values = np.array(model.numeric(f"velocity_{name}").data, dtype=float)
    except KeyError:
        values = None
    if values is not None:
        if not (values.size == 1 and np.isfinite(values[0]) and values[0] > 0):
            raise EncmcError(f"robot model {source}: numeric 'velocity_{name}' needs one positive value (rad/s)",
                             "see encmc_cli/robots/mujoco.py for the numerics of a joint")
        velocity = float(values[0])
    position = tuple(float(v) for v in model.jnt_range[j]) if model.jnt_limited[j] else None
    return current, velocity, position


class MujocoArmModel:
    """The plant side's own model of the arm ``name`` (:class:`~encmc_cli.robots.ArmModel`): a copy of the MJCF
    model of its own, apart from the simulation's state, without contacts, whose inverse dynamics at a measured
    state give every joint's gravity and coupling torques: MuJoCo's bias force ``qfrc_bias`` (gravity, Coriolis
    and centrifugal, C(q, q̇) q̇ + g(q)) after its position and velocity stages."""

    def __init__(self, name: str) -> None:
        self._mj = _mujoco()
        self.model = load_model(name)
        self.model.opt.disableflags |= self._mj.mjtDisableBit.mjDSBL_CONTACT  # the arm, not the world
        self.data = self._mj.MjData(self.model)

    def torques(self, theta: np.ndarray, omega: np.ndarray) -> np.ndarray:
        d = self.data
        d.qpos[:], d.qvel[:] = theta, omega
        self._mj.mj_fwdPosition(self.model, d)
        self._mj.mj_fwdVelocity(self.model, d)
        return np.array(d.qfrc_bias)


class MujocoRobot(SimulatedRobot):
    """One arm of the model ``name``: a leader (``operator``) or a follower (``environment``: the block)."""

    def __init__(self, name: str, Ts: float, substeps: int, operator: Operator | None = None,
                 environment: Environment | None = None) -> None:
        mujoco = _mujoco()
        self._mj = mujoco
        self.model = load_model(name)
        self.model.opt.timestep = Ts / substeps
        self.Ts = Ts
        self.data = mujoco.MjData(self.model)
        self.substeps = substeps
        self.joints = _joints(self.model, name)
        # the plant side's own model of the arm, where the model says it is modelled whole (ARM_MODEL)
        self.arm_model = MujocoArmModel(name) if modelled_whole(self.model) else None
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
        """The ``block`` geom at the environment's angle (its body, fixed to the world, turned about the first
        joint's axis), or out of the way (no contacts) where there is none."""
        try:
            block = self.model.geom("block")
        except KeyError:
            if environment is not None and environment.block_angle is not None:
                raise EncmcError("this robot model has no block", "add a geom named 'block' in a body fixed to "
                                 "the world, or leave out environment.block_angle") from None
            return
        if environment is None or environment.block_angle is None:
            block.contype[:] = block.conaffinity[:] = 0
            return
        body = int(block.bodyid[0])
        if body == 0 or self.model.body_parentid[body] != 0 or self.model.body_weldid[body] != 0:
            raise EncmcError("the robot model's block must be a geom of its own body, a child of the worldbody "
                             "without joints", "put <geom name=\"block\"> in a <body> of the worldbody")
        # turn the block's body about the first joint's axis, through its anchor, by the block angle
        mujoco = self._mj
        mujoco.mj_forward(self.model, self.data)
        anchor, axis = np.array(self.data.xanchor[0]), np.array(self.data.xaxis[0])
        turn = np.zeros(4)
        mujoco.mju_axisAngle2Quat(turn, axis, environment.block_angle)
        frame = self.model.body(body)
        moved = np.zeros(3)
        mujoco.mju_rotVecQuat(moved, np.array(frame.pos) - anchor, turn)
        quat = np.zeros(4)
        mujoco.mju_mulQuat(quat, turn, np.array(frame.quat))
        frame.pos[:], frame.quat[:] = anchor + moved, quat

    def _external(self, n: int) -> np.ndarray:
        """τe per joint at sub-step n: the operator's impedance torque, or minus the contact's joint torque."""
        if self._operator is not None:
            d = self.data
            return (self._operator.stiffness * (d.qpos - self._theta_ref[n])
                    + self._operator.damping * (d.qvel - self._omega_ref[n]))
        tau = -np.array(self.data.qfrc_constraint)
        # MuJoCo's solver leaves torques of 1e-8 N m on a joint that a contact barely loads (seen: pitch while yaw
        # presses, 5e-8 N m); the metrics mark contact where the true torque is non-zero, as the built-in block's is
        # exactly zero out of contact, so such residue is reported as none
        tau[np.abs(tau) < CONTACT_RESIDUE] = 0.0
        return tau

    def read(self) -> tuple[np.ndarray, np.ndarray]:
        return np.array(self.data.qpos), np.array(self.data.qvel)

    def command(self, current: np.ndarray) -> None:
        self._current = np.asarray(current, dtype=float).copy()

    def command_substeps(self, currents: np.ndarray) -> None:
        self._current = np.asarray(currents, dtype=float).reshape(self.substeps, len(self.joints)).copy()

    def hold(self, Ts: float) -> None:
        """Ts of simulated time with the commanded currents (the time step was set from Ts at construction)."""
        if abs(Ts - self.Ts) > 1e-12:
            raise EncmcError(f"this MuJoCo arm steps periods of {self.Ts} s, not {Ts} s",
                             "make the robot with the loop's sampling period")
        mujoco, model, d = self._mj, self.model, self.data
        a1, a2, a3, a4, a5 = self._friction.T
        schedule = self._current if self._current.ndim == 2 else None  # one current per sub-step
        d.ctrl[:] = self._current if schedule is None else schedule[0]
        for n in range(self.substeps):
            if schedule is not None:
                d.ctrl[:] = schedule[n]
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

    def place(self, theta: np.ndarray) -> None:
        self.data.qpos[:], self.data.qvel[:] = np.asarray(theta, dtype=float), 0.0
        self._mj.mj_forward(self.model, self.data)
        self._tau = self._external(self.substeps)
