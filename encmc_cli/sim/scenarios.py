"""The experiments of the paper's section 4 as data: every parameter visible, every one overridable.

A :class:`Scenario` bundles the controller design, the true arm, the operator and the intended trajectory, the
environment, the quantization gains and the declared signal bounds. ``scenario.override({"arm.J": 5e-5})``
returns a copy with dotted-name changes, each parsed and range-checked by the registry
(:mod:`encmc_cli.config`); the paper's scenarios themselves are written as such changes of the defaults.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from encmc_cli.config import SCENARIO_PARAMETERS, default, scenario_parameter
from encmc_cli.errors import ParameterError
from encmc_cli.sim.arm import ArmParameters, Environment, Operator
from encmc_cli.sim.bounds import Gains, SignalBounds
from encmc_cli.sim.design import ControllerParameters
from encmc_cli.sim.network import Faults, Network
from encmc_cli.sim.sensing import FrictionModel, Sensing
from encmc_cli.sim.trajectory import Trajectory, later_joints


@dataclass(frozen=True)
class RobotModel:
    """Which arm: ``builtin`` (the paper's yaw axis, integrated by encmc) or a MuJoCo model of
    :mod:`encmc_cli.robots.mujoco` (its joints, their nominal parameters and the block come from the model)."""

    model: str = default("robot.model")

    @property
    def builtin(self) -> bool:
        return self.model == "builtin"


@dataclass(frozen=True)
class Scenario:
    """One experiment: its name, duration and every part of the simulated system."""

    name: str
    description: str
    duration: float = default("duration")  # s
    trajectory: Trajectory = field(default_factory=Trajectory)
    trajectory2: Trajectory = field(default_factory=later_joints)  # the joints after the first
    robot: RobotModel = field(default_factory=RobotModel)
    environment: Environment = field(default_factory=Environment)
    controller: ControllerParameters = field(default_factory=ControllerParameters)
    arm: ArmParameters = field(default_factory=ArmParameters)
    model: FrictionModel = field(default_factory=FrictionModel)
    sensing: Sensing = field(default_factory=Sensing)
    network: Network = field(default_factory=Network)
    faults: Faults = field(default_factory=Faults)
    operator: Operator = field(default_factory=Operator)
    gains: Gains = field(default_factory=Gains)
    bounds: SignalBounds = field(default_factory=SignalBounds)

    @property
    def Ts(self) -> float:
        return self.controller.Ts

    @property
    def steps(self) -> int:
        """N: number of sampling periods."""
        return int(round(self.duration / self.Ts))

    def parameters(self) -> dict[str, Any]:
        """Every parameter of the registry with this scenario's value, by dotted name."""
        values = {}
        for entry in SCENARIO_PARAMETERS:
            head, _, tail = entry.name.partition(".")
            values[entry.name] = getattr(getattr(self, head), tail) if tail else getattr(self, head)
        return values

    def override(self, changes: dict[str, Any]) -> Scenario:
        """A copy with dotted-name changes, e.g. {"duration": 5, "arm.J": 5e-5, "environment.block_angle": 0.4};
        each value is parsed (text as from ``--set``, or a Python value) and checked against the registry."""
        scenario = self
        for name, value in changes.items():
            value = scenario_parameter(name).parse(value)
            head, _, tail = name.partition(".")
            if tail:
                part = dataclasses.replace(getattr(scenario, head), **{tail: value})
                scenario = dataclasses.replace(scenario, **{head: part})
            else:
                scenario = dataclasses.replace(scenario, **{head: value})
        return scenario.validated()

    def validated(self) -> Scenario:
        """Checks that involve more than one parameter (each one alone is checked by the registry)."""
        if self.duration < self.Ts:
            raise ParameterError(f"duration {self.duration:g} s is shorter than one sampling period ({self.Ts:g} s)",
                                 f"choose at least {self.Ts:g} s")
        if not (self.robot.builtin or self.robot.model in SHIPPED_MODELS
                or self.robot.model.lower().endswith(".xml")):
            raise ParameterError(f"unknown robot model '{self.robot.model}'",
                                 f"choose builtin, {', '.join(SHIPPED_MODELS)}, or give the path of an MJCF file "
                                 "(.xml)")
        if not self.robot.builtin:  # a MuJoCo model carries its own arm: refuse what would be silently ignored
            defaults = Scenario("", "")
            own = [f"{part}.{name}" for part, names in _BUILTIN_ARM.items() for name in names
                   if getattr(getattr(self, part), name) != getattr(getattr(defaults, part), name)]
            if own:
                raise ParameterError(f"{own[0]} is the built-in arm's; the robot '{self.robot.model}' takes its "
                                     "inertia, torque constant, friction, nominal parameters, friction model, "
                                     "encoder, limits and block contact from its MJCF model",
                                     f"leave out --set {own[0]}, or copy the model, change it and give --set "
                                     "robot.model=PATH.xml")
        return self


#: What the built-in arm takes from the scenario and a MuJoCo model from its MJCF (robots.mujoco).
_BUILTIN_ARM = {"arm": ("J", "K", "a1", "a2", "a3", "a4", "a5", "encoder_counts", "current_limit",
                        "velocity_limit"),
                "controller": ("J_nom", "K_nom"), "model": ("a1", "a2", "a3", "a4", "a5"),
                "environment": ("stiffness", "damping")}


#: The MuJoCo models shipped with encmc (robots.mujoco.MODELS, named here so that a scenario is checked without
#: importing MuJoCo; a test holds the two equal).
SHIPPED_MODELS = ("yaw", "yaw-pitch", "ur5e")

#: The six-joint arm's changes from the paper's defaults: its own model; position gains for an arm of inertias up
#: to 4 kg m^2 at its motors' rated torques (the paper's Kp = 2500 s^-2 asks 4500 N m/rad of the shoulder, 30 x
#: its rated torque per rad; Kp = 100, Kd = 20: ω_n = 10 rad/s, ζ = 1; the DOB's g = 10 rad/s, which rang at
#: 20 once the elbow folded); an operator who can move it (50 N m/rad)
#: and damps it (20 N m s/rad: ζ = 0.7 on the pan stretched out, 3.8 kg m^2; at 5 the operator and the arm swung
#: the pan past its 3.14 rad/s rating in 4 of 20 seeded free motions, which the plant side stops), and bounds on
#: the observers' inputs and the external torque in its units.
UR5E = {"robot.model": "ur5e", "controller.Kp": 100.0, "controller.Kd": 20.0, "controller.g": 10.0,
        "operator.stiffness": 50.0,
        "operator.damping": 20.0, "bounds.tau_ext": 200.0, "bounds.friction": 200.0}


def _contact(name: str, description: str, contact_time: float) -> Scenario:
    """Press toward a block at 0.5 rad so that the intended trajectory reaches it near ``contact_time``.

    The minimum-jerk move from 0 to 0.8 rad passes 0.5 rad (62.5 % of the way) at 56 % of its duration.
    """
    start = 0.5
    return Scenario(name, description).override({
        "trajectory.kind": "press", "trajectory.target": 0.8, "trajectory.start": start,
        "trajectory.move": (contact_time - start) / 0.56, "environment.block_angle": 0.5})


SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in (
        Scenario("free", "free motion (paper sec. 4.1)"),
        _contact("contact", "contact with an aluminium block from about 5 s (paper sec. 4.2)", 5.0),
        Scenario("scaling-free", "saving phase of the free-motion scaling case, alpha = (2, 1) (sec. 4.3)").override(
            {"trajectory.amplitude": 0.6, "trajectory.seed": 3}),
        _contact("scaling-contact", "saving phase of the contact scaling case, alpha = (1, 2), contact from "
                 "about 2 s (sec. 4.3)", 2.0),
        # the paper's arm with both its axes, in MuJoCo (beyond the paper's experiments, which move yaw only)
        Scenario("arm2-free", "yaw-and-pitch arm (MuJoCo), free motion of both joints").override(
            {"robot.model": "yaw-pitch"}),
        _contact("arm2-contact", "yaw-and-pitch arm (MuJoCo): yaw presses on the block from about 5 s while pitch "
                 "moves", 5.0).override({"robot.model": "yaw-pitch"}),
        Scenario("arm2-scaling", "yaw-and-pitch arm (MuJoCo), saving phase for scaling per joint, e.g. "
                 "alpha 'yaw=2,1;pitch=1,1'").override({"robot.model": "yaw-pitch", "trajectory.amplitude": 0.4,
                                                        "trajectory.seed": 3}),
        # a six-joint industrial arm modelled whole (MuJoCo's UR5e, robots/models/ur5e.xml)
        Scenario("ur5e-free", "six-joint UR5e arm (MuJoCo, modelled whole), free motion of every joint").override(
            UR5E),
        # the other joints move a little (0.05 rad) while the pan presses: the forearm stays at the block's height
        _contact("ur5e-contact", "six-joint UR5e arm (MuJoCo): the forearm presses on the block from about 5 s "
                 "(shoulder pan) while the other joints move a little", 5.0).override(
            {**UR5E, "trajectory2.amplitude": 0.05}),
    )
}


#: Sampling rates beyond the paper's 50 Hz, by the suffix of a scenario's name: ``contact-1khz`` is ``contact``
#: sampled at 1 kHz (:func:`at_rate`).
RATES = {"1khz": 1000, "200hz": 200}
#: The paper's printed gains (Kp, Kd: the -0.615 of its current row), unstable at its own 20 ms and stable from 5 ms
#: on (docs/guide/simulation.md); the rates above use them.
PAPER_GAINS = {"controller.Kp": 5000.0, "controller.Kd": 300.0}


def at_rate(scenario: Scenario, rate: int, name: str | None = None) -> Scenario:
    """``scenario`` sampled at ``rate`` Hz with the paper's printed gains (Kp = 5000, Kd = 300), the arm
    integrated on the same 0.5-ms sub-steps as at 20 ms (at least one per period); everything else as it was."""
    Ts = 1.0 / rate
    changes = {"controller.Ts": Ts, "arm.substeps": max(1, round(scenario.arm.substeps * Ts / scenario.Ts)),
               **PAPER_GAINS}
    rated = scenario.override(changes)
    return dataclasses.replace(rated, name=name or scenario.name,
                               description=f"{scenario.description}, at {rate:g} Hz with the paper's gains")


for _base in ("free", "contact"):  # the ones `encmc scenarios` lists; any other takes a suffix too (get_scenario)
    for _suffix, _rate in RATES.items():
        SCENARIOS[f"{_base}-{_suffix}"] = at_rate(SCENARIOS[_base], _rate, f"{_base}-{_suffix}")


def get_scenario(name: str) -> Scenario:
    """The paper's scenario ``name`` (see :data:`SCENARIOS`), or any of them at a rate of :data:`RATES`
    (``arm2-contact-1khz``); an unknown name is a one-line error."""
    if name in SCENARIOS:
        return SCENARIOS[name]
    base, _, suffix = name.rpartition("-")
    if suffix in RATES and base in SCENARIOS and not base.endswith(tuple(f"-{s}" for s in RATES)):
        return at_rate(SCENARIOS[base], RATES[suffix], name)
    raise ParameterError(f"unknown scenario '{name}'", f"choose one of {', '.join(SCENARIOS)} (any of them at "
                         f"another rate: NAME-{', NAME-'.join(RATES)})")
