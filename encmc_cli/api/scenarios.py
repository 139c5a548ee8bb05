"""The paper's scenarios and their parameters: the registry, and a scenario built from a name and changes."""

from __future__ import annotations

import dataclasses
import secrets
from typing import Any

from encmc_cli.config import SCENARIO_PARAMETERS, TUNABLES, scenario_parameter
from encmc_cli.errors import ParameterError
from encmc_cli.robots.registry import catalog
from encmc_cli.sim.scenarios import SCENARIOS, Scenario, get_scenario

__all__ = ["scenarios", "build_scenario", "list_robots"]


def scenarios() -> dict[str, Any]:
    """The parameter registry and the paper's scenarios (what ``encmc scenarios --json`` prints).

    Returns
    -------
    dict
        ``"scenarios"`` maps each name to its description, duration and the parameters it sets differently
        from the defaults; ``"parameters"`` lists every scenario parameter (name, type, unit, default, range,
        help); ``"tunables"`` lists encmc's own.

    Examples
    --------
    >>> import encmc_cli as encmc
    >>> registry = encmc.scenarios()
    >>> sorted(n for n in registry["scenarios"] if not n.endswith(("-1khz", "-200hz")) and "-" in n)
    ['arm2-contact', 'arm2-free', 'arm2-scaling', 'scaling-contact', 'scaling-free', 'ur5e-contact', 'ur5e-free']
    >>> registry["scenarios"]["contact-1khz"]["steps"]  # free and contact listed at 1 and 0.2 kHz; any by name
    15000
    >>> [p["unit"] for p in registry["parameters"] if p["name"] == "arm.J"]
    ['kg m^2']
    """
    defaults = Scenario("", "").parameters()
    return {
        "scenarios": {name: {"description": s.description, "duration": s.duration, "steps": s.steps,
                             "parameters": {k: v for k, v in s.parameters().items() if v != defaults[k]}}
                      for name, s in SCENARIOS.items()},
        "parameters": [p.describe() for p in SCENARIO_PARAMETERS],
        "tunables": [p.describe() for p in TUNABLES],
    }


def build_scenario(name: str = "free", duration: float | None = None, seed: int | None = None,
                   overrides: dict[str, Any] | None = None) -> Scenario:
    """The paper's scenario ``name`` with changes by dotted name (checked against the registry), seeded.

    Without ``seed`` (or ``trajectory.seed`` in ``overrides``) the operator's intended trajectory is seeded from
    :mod:`secrets`: a fixed default would let anyone re-simulate a recording from its archive's public
    metadata. The other joints' trajectories (``trajectory2.seed``) follow from it unless given, so that one
    seed repeats a recording of every joint. :func:`record` reports the seed; no archive stores it.

    Parameters
    ----------
    name : str
        One of the paper's scenarios (see :func:`scenarios`).
    duration : float, optional
        Seconds [default: the scenario's].
    seed : int, optional
        The operator's trajectory's seed [default: drawn from secrets].
    overrides : dict, optional
        Parameters by dotted name (``{"arm.J": 4.6e-5}``), values as numbers or as text.

    Returns
    -------
    Scenario
        The scenario, validated.

    Examples
    --------
    >>> import encmc_cli as encmc
    >>> encmc.build_scenario("contact", duration=2.0, overrides={"arm.J": 4.6e-5}).arm.J
    4.6e-05
    >>> encmc.build_scenario("free", seed=7).trajectory.seed
    7
    """
    changes = dict(overrides or {})
    for option, value, parameter in (("duration", duration, "duration"), ("seed", seed, "trajectory.seed")):
        if value is None:
            continue
        if parameter in changes:  # one of them would be dropped silently
            raise ParameterError(f"«{option}» and «set:{parameter}» are both given", "give it once")
        # checked here, under the parameter's own name, so that a refusal does not answer in --set's syntax
        changes[parameter] = dataclasses.replace(scenario_parameter(parameter), flag=option).parse(value)
    if "trajectory.seed" not in changes:
        changes["trajectory.seed"] = secrets.randbelow(2**63)
    if "trajectory2.seed" not in changes:
        first = scenario_parameter("trajectory.seed").parse(changes["trajectory.seed"])
        changes["trajectory2.seed"] = (first + 1) % 2**128
    return get_scenario(name).override(changes)


def list_robots() -> list[dict[str, Any]]:
    """The robots ``record`` and ``replay`` can drive (``Loop(robot=NAME)``, ``--robot NAME``): encmc's
    simulations and the drivers installed packages register (:mod:`encmc_cli.robots.registry`), as ``encmc
    robots --json`` prints them.

    Returns
    -------
    list of dict
        Per robot: ``name``, ``kind`` ("simulation" or "driver"), ``joints`` (a simulation's joint names; None
        for a driver, whose joints are known once it is opened), ``about``; for a driver also ``package`` and
        ``hidden`` (a simulation of the same name wins).

    Examples
    --------
    >>> import encmc_cli as encmc
    >>> [(r["name"], r["joints"]) for r in encmc.list_robots() if r["kind"] == "simulation"][:2]
    [('builtin', ['yaw']), ('yaw', ['yaw'])]
    """
    return catalog()
