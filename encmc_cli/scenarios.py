"""The experiments of the paper's section 4 as data: every parameter visible, every one overridable.

A :class:`Scenario` bundles the controller design, the true arm, the operator and the intended trajectory, the
environment, the quantization gains and the declared signal bounds. ``scenario.override({"arm.J": 5e-5})``
returns a copy with dotted-path changes; ``to_dict`` / ``from_dict`` round-trip it (archives store it).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from encmc_cli.control.design import ControllerParameters
from encmc_cli.control.encrypted import SignalBounds
from encmc_cli.control.plant import ArmParameters, Environment, Operator
from encmc_cli.control.trajectory import Trajectory
from encmc_cli.errors import EncmcError

#: Longest recording a scenario accepts (a day); longer is almost certainly a typo.
MAX_DURATION = 86400.0


@dataclass(frozen=True)
class Gains:
    """Quantization gains γ_ξ (signals) and γ_Φ (parameters); the paper used 10^6 for both."""

    xi: float = 1e6
    phi: float = 1e6


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    duration: float  # s
    trajectory: Trajectory
    environment: Environment = field(default_factory=Environment)
    controller: ControllerParameters = field(default_factory=ControllerParameters)
    arm: ArmParameters = field(default_factory=ArmParameters)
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

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Scenario:
        parts = {f.name: f.type for f in dataclasses.fields(cls)}
        kinds = {"trajectory": Trajectory, "environment": Environment, "controller": ControllerParameters,
                 "arm": ArmParameters, "operator": Operator, "gains": Gains, "bounds": SignalBounds}
        try:
            values = {name: kinds[name](**data[name]) if name in kinds else data[name] for name in parts}
        except (KeyError, TypeError) as exc:
            raise EncmcError(f"scenario description is incomplete or has unknown fields ({exc})",
                             "the archive or scenario file is damaged") from None
        return cls(**values).validated()

    def override(self, changes: dict[str, Any]) -> Scenario:
        """A copy with dotted-path changes, e.g. {"duration": 5, "arm.J": 5e-5, "environment.block_angle": 0.4}."""
        scenario = self
        for path, value in changes.items():
            head, _, tail = path.partition(".")
            if not hasattr(scenario, head) or (tail and not hasattr(getattr(scenario, head), tail)):
                raise EncmcError(f"unknown scenario parameter '{path}'", "see 'encmc scenarios' for the names")
            if tail:
                part = getattr(scenario, head)
                scenario = dataclasses.replace(scenario, **{head: dataclasses.replace(part, **{tail: value})})
            else:
                scenario = dataclasses.replace(scenario, **{head: value})
        return scenario.validated()

    def validated(self) -> Scenario:
        if not (isinstance(self.duration, (int, float)) and math.isfinite(self.duration)):
            raise EncmcError(f"duration {self.duration!r} is not a number", "give seconds, e.g. --duration 15")
        if not (self.Ts <= self.duration <= MAX_DURATION):
            raise EncmcError(f"duration {self.duration:g} s is out of range",
                             f"choose between one period ({self.Ts:g} s) and {MAX_DURATION:g} s")
        if self.gains.xi <= 0 or self.gains.phi <= 0 or not math.isfinite(self.gains.xi * self.gains.phi):
            raise EncmcError("quantization gains must be positive and finite", "check gains.xi and gains.phi")
        if self.trajectory.kind not in ("sines", "press"):
            raise EncmcError(f"unknown trajectory kind '{self.trajectory.kind}'", "use 'sines' or 'press'")
        return self


def _contact(name: str, description: str, contact_time: float) -> Scenario:
    """Press toward a block at 0.5 rad so that the intended trajectory reaches it near ``contact_time``.

    The minimum-jerk move from 0 to 0.8 rad passes 0.5 rad (62.5 % of the way) at 56 % of its duration.
    """
    start = 0.5
    return Scenario(
        name=name,
        description=description,
        duration=15.0,
        trajectory=Trajectory(kind="press", target=0.8, start=start, move=(contact_time - start) / 0.56),
        environment=Environment(block_angle=0.5),
    )


SCENARIOS: dict[str, Scenario] = {
    s.name: s
    for s in (
        Scenario("free", "free motion, 15 s (paper sec. 4.1)", 15.0, Trajectory(kind="sines")),
        _contact("contact", "contact with an aluminium block from about 5 s (paper sec. 4.2)", 5.0),
        Scenario("scaling-free", "saving phase of the free-motion scaling case, alpha = (2, 1) (sec. 4.3)", 15.0,
                 Trajectory(kind="sines", amplitude=0.6, seed=3)),
        _contact("scaling-contact", "saving phase of the contact scaling case, alpha = (1, 2), contact from "
                 "about 2 s (sec. 4.3)", 2.0),
    )
}


def get_scenario(name: str) -> Scenario:
    try:
        return SCENARIOS[name]
    except KeyError:
        raise EncmcError(f"unknown scenario '{name}'", f"choose one of {', '.join(SCENARIOS)}") from None
