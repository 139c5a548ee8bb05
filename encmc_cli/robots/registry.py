"""The robots encmc can drive, by the name ``--robot`` takes: its built-in simulations, and the drivers that
installed packages register.

- ``builtin``: the paper's one-axis arm, integrated by encmc (:class:`~encmc_cli.robots.simulated.IntegratorRobot`);
- a MuJoCo model shipped with encmc (:data:`encmc_cli.robots.mujoco.MODELS`), or the path of an MJCF file
  (``*.xml``): simulated by MuJoCo (:class:`~encmc_cli.robots.mujoco.MujocoRobot`). A simulation is the
  scenario's ``robot.model``: ``--robot yaw-pitch`` is ``--set robot.model=yaw-pitch``;
- a driver: any callable an installed package registers under the entry-point group :data:`GROUP`, in its
  ``pyproject.toml``::

      [project.entry-points."encmc.robots"]
      myarm = "mypackage.driver:MyArm"

  It is called once per arm a command drives, ``MyArm(arm="leader" or "follower", **options)``, with the
  ``--robot-option KEY=VALUE`` pairs as string keyword arguments, and must return a
  :class:`~encmc_cli.robots.Robot` (its ``joints`` say each joint's nominal J̄, K̄, encoder and limits; the
  limits are the bounds its plant side enforces and the archive declares). ``examples/toy-robot`` is a complete
  one. Drivers are found with :func:`importlib.metadata.entry_points`, the standard library's plugin mechanism;
  nothing is imported until a driver is chosen.

A built-in name wins over a driver of the same name (``encmc robots`` marks such a driver as hidden).
"""

from __future__ import annotations

import importlib.metadata
import inspect
import warnings
from collections.abc import Mapping
from typing import Any

from encmc_cli.errors import EncmcError, EncmcWarning, ParameterError
from encmc_cli.robots import Joint, Robot

#: The entry-point group drivers are registered under.
GROUP = "encmc.robots"
#: The name of the built-in one-axis arm.
BUILTIN = "builtin"
#: What an archive's session calls the robot of a recording on a driver: this prefix and the driver's name.
DRIVER_PREFIX = "driver:"


def drivers() -> dict[str, importlib.metadata.EntryPoint]:
    """The installed drivers by name (the first of a name, where two packages register the same)."""
    found: dict[str, importlib.metadata.EntryPoint] = {}
    for entry in importlib.metadata.entry_points(group=GROUP):
        found.setdefault(entry.name, entry)
    return found


def is_simulation(name: str) -> bool:
    """Whether ``name`` is one of encmc's simulations (the built-in arm, a shipped MuJoCo model, an MJCF file)."""
    from encmc_cli.robots.mujoco import MODELS

    return name == BUILTIN or name in MODELS or name.lower().endswith(".xml")


def check_choice(name: str, options: Mapping[str, str]) -> str:
    """``name``, checked to be a robot encmc can drive: a simulation (which takes no options: its parameters are
    the scenario's, ``--set``) or an installed driver. Returns "simulation" or "driver"."""
    if is_simulation(name):
        if options:
            raise ParameterError(f"«robot_options» are for a driver, and '{name}' is one of encmc's simulations",
                                 "leave them out (a simulation's parameters are the scenario's: «set:robot.model»"
                                 " and the other --set names)")
        return "simulation"
    installed = drivers()
    if name not in installed:
        listed = ", ".join(installed) or "none installed"
        raise ParameterError(f"«robot» '{name[:60]}' is neither a simulation nor an installed driver (drivers: "
                             f"{listed})", "see 'encmc robots' for what there is, or install the driver's package")
    return "driver"


def open_driver(name: str, arm: str, options: Mapping[str, str]) -> Robot:
    """The driver ``name``'s robot for ``arm`` ("leader" or "follower"), made with ``options``, checked to be a
    :class:`~encmc_cli.robots.Robot` with at least one :class:`~encmc_cli.robots.Joint`. Whatever goes wrong in
    the driver's package (it cannot be imported, it refuses an option, its arm does not answer) is one
    :class:`EncmcError` naming the driver."""
    entry = drivers().get(name)
    if entry is None:  # a simulation's name, or none installed under it: check_choice says which
        check_choice(name, options)
        raise ParameterError(f"«robot» '{name[:60]}' is one of encmc's simulations, not a driver",
                             "give it as the scenario's robot (--robot does so), not to a driver's opening")
    try:
        factory = entry.load()
    except Exception as exc:  # noqa: BLE001 - the package's own code: whatever it raises is told in one line
        raise EncmcError(f"the driver {name} ({entry.value}) cannot be loaded: {_said(exc)}",
                         f"check its package ({_distribution(entry)})") from None
    try:  # the options the factory takes, judged by its signature (a TypeError from inside it is its own)
        inspect.signature(factory).bind(arm=arm, **dict(options))
    except TypeError as exc:
        raise ParameterError(f"the driver {name} does not take these options for the {arm}: {_said(exc)}",
                             "give the «robot_options» its documentation lists (KEY=VALUE)") from None
    except ValueError:  # no signature to read (a builtin): the call below says
        pass
    try:
        robot = factory(arm=arm, **dict(options))
    except Exception as exc:  # noqa: BLE001 - as above: a driver that cannot reach its arm, say
        raise EncmcError(f"the driver {name} could not open the {arm}: {_said(exc)}",
                         "check the arm, its connection and the «robot_options»") from None
    missing = [call for call in ("read", "command", "hold", "stop", "close")
               if not callable(getattr(robot, call, None))]
    joints = getattr(robot, "joints", None)
    if missing or not (isinstance(joints, (tuple, list)) and joints and all(isinstance(j, Joint) for j in joints)):
        _close_quietly(robot)
        lacks = (f"no {', '.join(m + '()' for m in missing)}" if missing
                 else "no joints (a non-empty tuple or list of encmc_cli.robots.Joint)")
        raise EncmcError(f"the driver {name} made the {arm} of type {type(robot).__name__}, with {lacks}",
                         "its factory must return a robot of encmc_cli.robots.Robot: joints, read(), command(), "
                         "hold(), stop() and close()")
    return robot


class Opened:
    """A driver's robot as a command holds it: every call passed on, and :meth:`release` at the command's end,
    which stops and closes the arm unless the loop has closed it already (a command refused after the driver
    was opened, before its loop began, releases the arm all the same; a driver's ``close`` runs once)."""

    def __init__(self, robot: Robot, name: str, arm: str = "arm") -> None:
        self.robot, self.name, self.arm = robot, name, arm
        self.joints: tuple[Joint, ...] = tuple(robot.joints)
        self.closed = False

    def _failed(self, call: str, exc: Exception) -> EncmcError:
        return EncmcError(f"the driver {self.name} failed in the {self.arm}'s {call}(): {_said(exc)}",
                          "check the arm and its connection (the run stopped: zero current was commanded, and "
                          "nothing was stored under the requested name)")

    def read(self) -> Any:
        try:
            return self.robot.read()
        except Exception as exc:  # noqa: BLE001 - the driver's own errors (a bus timeout is an OSError too)
            raise self._failed("read", exc) from None

    def command(self, current: Any) -> None:
        try:
            self.robot.command(current)
        except Exception as exc:  # noqa: BLE001
            raise self._failed("command", exc) from None

    def hold(self, Ts: float) -> None:
        try:
            self.robot.hold(Ts)
        except Exception as exc:  # noqa: BLE001
            raise self._failed("hold", exc) from None

    def stop(self) -> None:
        """Zero current; a driver that fails to is told as a warning, not an error: the run is over either way
        (a complete archive is kept), and only the arm's own safety can act on it now."""
        try:
            self.robot.stop()
        except Exception as exc:  # noqa: BLE001
            warnings.warn(EncmcWarning(f"the driver {self.name} failed to stop the {self.arm} ({_said(exc)}): "
                                       "check that its current is zero"), stacklevel=2)

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            try:
                self.robot.close()
            except Exception as exc:  # noqa: BLE001 - as stop(): told, and the archive kept
                warnings.warn(EncmcWarning(f"the driver {self.name} failed to release the {self.arm} "
                                           f"({_said(exc)})"), stacklevel=2)

    def release(self) -> None:
        """Zero current and release the arm, unless that was done."""
        if not self.closed:
            try:
                self.stop()
            finally:
                self.close()


def open_arms(name: str, arms: tuple[str, ...], options: Mapping[str, str]) -> list[Opened]:
    """The driver ``name``'s robots for ``arms`` (("leader", "follower"), or ("follower",)), in that order; those
    opened already are released again if a later one cannot be."""
    opened: list[Opened] = []
    try:
        for arm in arms:
            opened.append(Opened(open_driver(name, arm, options), name, arm))
    except BaseException:
        for robot in opened:
            robot.release()
        raise
    return opened


def catalog() -> list[dict[str, Any]]:
    """Every robot there is, as ``encmc robots`` lists it: name, kind (simulation or driver), joints (a
    simulation's; a driver's are known only once it is opened), what it is, and for a driver where it comes
    from and whether a built-in name hides it."""
    from encmc_cli.robots.mujoco import MODELS, model_joints

    rows: list[dict[str, Any]] = [{"name": BUILTIN, "kind": "simulation", "joints": ["yaw"],
                                   "about": "the paper's one-axis arm, integrated by encmc"}]
    for model in MODELS:
        rows.append({"name": model, "kind": "simulation", "joints": [j.name for j in model_joints(model)],
                     "about": f"MuJoCo model {MODELS[model]} shipped with encmc"})
    for name, entry in drivers().items():
        rows.append({"name": name, "kind": "driver", "joints": None, "about": entry.value,
                     "package": _distribution(entry), "hidden": is_simulation(name)})
    return rows


def robot_name(robot: object) -> str:
    """How messages and an archive's session name a robot given to a loop: ``driver:NAME`` for a driver's
    (:class:`Opened`), else its type's name."""
    return DRIVER_PREFIX + robot.name if isinstance(robot, Opened) else type(robot).__name__


def _distribution(entry: importlib.metadata.EntryPoint) -> str:
    dist = getattr(entry, "dist", None)
    return f"{dist.name} {dist.version}" if dist is not None else entry.value.split(":")[0]


def _said(exc: BaseException) -> str:
    text = " ".join(str(exc).split())[:200]
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def _close_quietly(robot: object) -> None:
    close = getattr(robot, "close", None)
    if callable(close):
        try:
            close()
        except Exception:  # noqa: BLE001 - releasing what could not be used; the error above is the one to tell
            pass
