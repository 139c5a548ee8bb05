"""What the API's commands share: the loop's options from :class:`~encmc_cli.api.options.Loop`, the controller
sides (in this process, or on a service), the progress callback, and the checks of a new archive's name."""

from __future__ import annotations

import contextlib
import os
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

from encmc_cli.api.options import Loop, PathLike, Remote
from encmc_cli.config import default
from encmc_cli.crypto.secret import SecretKey
from encmc_cli.errors import EncmcWarning, ParameterError
from encmc_cli.infra.atomic import check_writable
from encmc_cli.loops.clock import RealtimeClock, realtime_options
from encmc_cli.memory.writer import check_archive_name
from encmc_cli.robots.registry import Opened, check_choice, open_arms
from encmc_cli.roles.plant import LoopOptions
from encmc_cli.sim.scenarios import Scenario

__all__ = ["REPLY_SHARE", "loop_options", "controllers", "progress", "check_new_archive", "check_memory_output_name",
           "robot_choice", "driven_arms"]

#: On the wall clock, the share of a period by whose end a remote controller side's reply must have come.
REPLY_SHARE = 0.9


def loop_options(loop: Loop, Ts: float) -> LoopOptions:
    """The plant sides' options of ``loop`` at the sampling period ``Ts`` (checked; ``sparse`` warns)."""
    if loop.sparse:
        warnings.warn("«sparse»: the controller side learns the zero pattern of Φ (which entries are 0: the "
                      "controller's structure)", EncmcWarning, stacklevel=3)
    max_misses = loop.max_misses
    if max_misses is not None and (isinstance(max_misses, bool) or not isinstance(max_misses, int)
                                   or max_misses < 1):
        raise ParameterError(f"«max_misses» {max_misses} is out of range", "give 1 or more")
    options = LoopOptions(sparse=loop.sparse, shared_plant=not loop.separate_plants,
                          randomness=str(loop.randomness) if loop.randomness is not None else None,
                          **({"max_misses": max_misses} if max_misses is not None else {}))
    return realtime_options(options, Ts) if loop.realtime else options


def controllers(stack: contextlib.ExitStack, remote: Remote, sk: SecretKey, clock: RealtimeClock | None) -> Any:
    """The loop's controller factory: None (in this process) or sessions on the service ``remote.controller``.
    On the wall clock a reply is due before the end of its period, less the tenth of it that Dec+ and the
    currents take (:data:`REPLY_SHARE`); otherwise within ``net.timeout``."""
    if remote.controller is None:
        if remote.controller_key is not None:
            raise ParameterError("«controller_key» without «controller»", "give the service's address too")
        return None
    from encmc_cli.net.controller_client import remote_controllers

    deadline = (lambda: clock.release + REPLY_SHARE * clock.Ts) if clock is not None else None
    return stack.enter_context(remote_controllers(remote.controller, remote.controller_key, sk.public,
                                                  default("net.timeout"), remote.identity, deadline))


def progress(on_step: Callable[[int, int], None] | None, total: int) -> Callable[[int], None] | None:
    """A loop's per-step callback (step k) as the API's ``on_step(steps done, steps in all)``."""
    return (lambda k: on_step(k + 1, total)) if on_step is not None else None


def check_new_archive(target: Path, force: bool) -> None:
    """An output archive's name and place, before any work. A name not yet taken is checked for another
    format's suffix first (a usage error, with or without --force); an existing one for what it is first (a
    folder named x.key is a folder, a key file a key file)."""
    if os.path.lexists(target):
        check_writable(target, force, protect_keys=True)
        check_archive_name(target)
    else:
        check_archive_name(target)
        check_writable(target, force, protect_keys=True)


def check_memory_output_name(out: PathLike) -> None:
    """A new archive on a memory named like another format is refused here, as the memory would (the name as
    given: the address's parser has already added '.h5')."""
    check_archive_name(Path(str(out).rsplit("/", 1)[-1]))


def robot_choice(scenario: Scenario, loop: Loop) -> tuple[Scenario, str | None]:
    """(the scenario, the driver's name or None) of ``loop.robot``: a simulation becomes the scenario's
    ``robot.model`` (in place of the one it names), a driver is named for :func:`driven_arms` (its arms replace
    the scenario's simulation); no ``robot``: the scenario's own simulation. Checked before any work."""
    if loop.robot is None:
        if loop.robot_options:
            raise ParameterError("«robot_options» without «robot»", "name the driver they are for")
        return scenario, None
    if not isinstance(loop.robot, str):
        raise ParameterError(f"«robot» must be a name, not {type(loop.robot).__name__}", "see 'encmc robots'")
    options = dict(loop.robot_options)
    if not all(isinstance(k, str) and isinstance(v, str) for k, v in options.items()):
        raise ParameterError("«robot_options» must map names to strings", "give them as KEY=VALUE")
    if check_choice(loop.robot, options) == "driver":
        return scenario, loop.robot
    return scenario.override({"robot.model": loop.robot}), None


def driven_arms(stack: contextlib.ExitStack, driver: str, arms: tuple[str, ...], loop: Loop) -> list[Opened]:
    """The driver's robots for ``arms``, each released (zero current, closed) when ``stack`` closes unless the
    loop has released it."""
    opened = open_arms(driver, arms, dict(loop.robot_options))
    for robot in opened:
        stack.callback(robot.release)
    return opened
