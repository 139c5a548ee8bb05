"""Replay: an archive through the follower's encrypted loop, measured against the motion it holds."""

from __future__ import annotations

import contextlib
import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from encmc_cli.api.archives import open_trusted
from encmc_cli.api.keys import KeyLike, secret_key
from encmc_cli.api.options import Loop, Outputs, PathLike, Remote, Trust, trust_parts
from encmc_cli.api.running import controllers, driven_arms, loop_options, progress, robot_choice
from encmc_cli.config import scenario_parameter
from encmc_cli.crypto.secret import SecretKey
from encmc_cli.errors import ArchiveError, EncmcError, ParameterError
from encmc_cli.infra.atomic import check_writable
from encmc_cli.loops.clock import RealtimeClock
from encmc_cli.loops.loading import replay_archive
from encmc_cli.loops.recording import EXTERNAL_ROBOT
from encmc_cli.loops.trace import Trace
from encmc_cli.loops.truth import TRUTH_SIGNALS, read_truth, truth_column
from encmc_cli.memory.export import check_table_path, write_table
from encmc_cli.memory.reader import Archive
from encmc_cli.net.addresses import canonical, is_memory, local_copy
from encmc_cli.plots import figure_target, write_figures
from encmc_cli.results import Replay
from encmc_cli.robots.mujoco import MODELS
from encmc_cli.robots.registry import DRIVER_PREFIX
from encmc_cli.sim.scenarios import Scenario, get_scenario

__all__ = ["replay"]

#: The follower's modes: its controller encrypted on a controller side, or (Remark 2) in plaintext beside the
#: plant side.
FOLLOWERS = ("encrypted", "plaintext")


def replay(archive: PathLike, key: KeyLike, scenario: str | None = None, overrides: dict[str, Any] | None = None,
           out: PathLike | Outputs | None = None, loop: Loop = Loop(), remote: Remote = Remote(),
           trust: Trust | list[PathLike] | tuple[PathLike, ...] = (),
           truth: PathLike | Trace | dict[str, Trace] | None = None) -> Replay:
    """Replay an archive through the follower's encrypted loop and measure how well it reproduces the motion.

    The follower's controller side gets the archive's ciphertexts in place of the leader's live signals; the
    plant side (``key``) decrypts the archive only afterwards, to compare. The archive is verified in full (and
    with ``trust``, its signatures) before the first row is used, and every row the loop reads is checked
    against what was verified.

    Parameters
    ----------
    archive : str or path
        The archive file, or ``encmc://HOST:PORT/NAME`` on a memory service (fetched into a private temporary
        folder and checked there as a file would be).
    key : SecretKey, path or KeyFile
        The follower plant side's secret key.
    scenario : str, optional
        The environment and arm [default: the recorded scenario's].
    overrides : dict, optional
        Changes by dotted name (not ``duration``: a replay runs for the archive's length).
    out : str, path or Outputs, optional
        Write the follower's motion and the targets to a .csv or .npz table; an :class:`Outputs` also says
        ``force`` and ``plot``/``pdf`` (panels (e)-(h) into a folder).
    loop : Loop
        ``realtime``, ``sparse``, ``max_misses``, ``follower`` ("plaintext": the paper's Remark 2, the archive
        decrypted on the plant side and the follower's controller run there unencrypted), ``on_step``, and
        ``robot`` with ``robot_options``: the follower, a simulation or an installed driver by name (``encmc
        robots``) [default: the archive's simulation; an archive recorded on a driver needs it named].
    remote : Remote
        The follower's controller side on a service (``controller``, ``controller_key``), the memory's key for
        an ``encmc://`` archive (``memory_key``), and this client's ``identity``.
    trust : list of paths, or Trust
        Signers' public key files the history's signatures must be of; a :class:`Trust` can also pin the
        version (the digest ``inspect`` prints): another version, or another archive under its name, is refused
        before the first step, signed or not.
    truth : path, Trace or {joint: Trace}, optional
        The saving run's ground truth (the .npz ``record(truth=...)`` wrote, or the saving run's traces): the
        follower's true contact torque is judged against α_y times the saving run's (``tau_env_ratio``,
        ``tau_env_rms_error``); without it, against -α_y τ̂e_l, the leader's recorded estimate.

    Returns
    -------
    Replay
        ``.metrics`` (as ``encmc replay --json``), ``.trace``, ``.archive``, ``.plot()``.

    Examples
    --------
    >>> import encmc_cli as encmc, tempfile, pathlib
    >>> folder, key = pathlib.Path(tempfile.mkdtemp()), encmc.generate_key()
    >>> _ = encmc.record(key, encmc.build_scenario("free", duration=1.0), out=folder / "c.h5")
    >>> rep = encmc.replay(folder / "c.h5", key)
    >>> rep.metrics["rms_reproduction_error"] < 0.01, rep.trace["theta_f"].shape
    (True, (50,))
    """
    if loop.follower not in FOLLOWERS:
        raise ParameterError(f"«follower» {loop.follower!r} is not encrypted or plaintext", "choose one of the two")
    if loop.follower == "plaintext" and remote.controller is not None:
        raise ParameterError("a plaintext follower runs its controller on the plant side, not on a service",
                             "leave out «controller», or replay with «follower» encrypted")
    outputs = out if isinstance(out, Outputs) else Outputs(out)
    sk = secret_key(key, lattice=True)
    if outputs.path is not None:
        check_table_path(Path(outputs.path), "write the result to", "name it .csv or .npz")
        check_writable(Path(outputs.path), outputs.force, protect_keys=True,
                       inputs=() if is_memory(archive) else (Path(archive),))
    with local_copy(archive, remote.memory_key, remote.identity) as source:
        result = _replay(source, sk, scenario, overrides, outputs, loop, remote, trust, truth)
    if is_memory(archive):
        result.metrics["archive"] = canonical(archive)
    return result


def _replay(source: Path, sk: SecretKey, scenario: str | None, overrides: dict[str, Any] | None, outputs: Outputs,
            loop: Loop, remote: Remote, trust: Any, truth: Any) -> Replay:
    if "duration" in (overrides or {}):
        raise ParameterError("replay runs for the archive's whole length; 'duration' cannot be set",
                             "leave out «set:duration»=...")
    keys, pin = trust_parts(trust)
    with _opened(source, sk, keys, pin) as opened, contextlib.ExitStack() as stack:
        # checked before any work: the figures of an arm of several joints are one per joint
        figure_path = figure_target(outputs.plot, f"{source.stem}-loading", outputs.force, outputs.pdf,
                                    str(opened.session.get("joints", "yaw")).split(","))
        chosen, driver = _scenario(opened, source, scenario, overrides, loop)
        if driver is not None and truth is not None:
            raise ParameterError("«truth» judges a simulated follower's true contact torque, and a driver's arm "
                                 "has none to tell", "leave out «truth» with «robot» " + driver)
        reference = _truth(truth, opened, sk)
        options = loop_options(dataclasses.replace(loop, separate_plants=False), chosen.Ts)  # one plant side
        clock = RealtimeClock(chosen.Ts) if loop.realtime else None
        ctrls = controllers(stack, remote, sk, clock)
        # a driver's follower, opened once everything else is checked (and released however this ends)
        robot = driven_arms(stack, driver, ("follower",), loop)[0] if driver else None
        result = replay_archive(chosen, sk, opened, on_step=progress(loop.on_step, opened.steps), options=options,
                                clock=clock, controllers=ctrls, truth=reference,
                                plaintext=loop.follower == "plaintext", robot=robot)
    if outputs.path is not None:
        _write_result(result, Path(outputs.path), outputs.force)
    write_figures(result, figure_path, outputs.pdf, outputs.force)
    return result


def _opened(source: Path, sk: Any, keys: list[Any], pin: str | None) -> Any:
    """The archive, verified as ``trust`` and ``pin`` ask: ElGamal's; with a lattice key, a packed one."""
    if getattr(sk, "scheme", "elgamal") == "elgamal":
        return open_trusted(source, keys, pin=pin)
    from encmc_cli.api.lattice import open_packed

    return open_packed(source, keys, pin)


def _scenario(opened: Archive, source: Path, scenario: str | None, overrides: dict[str, Any] | None,
              loop: Loop) -> tuple[Scenario, str | None]:
    """(the replay's scenario, the driver's name or None): the recorded scenario (or ``scenario``) on the
    archive's arm (or ``loop.robot``), at its Ts, for its length, with ``overrides``."""
    if loop.robot is not None and (overrides or {}).get("robot.model", loop.robot) != loop.robot:
        raise ParameterError(f"«robot» {loop.robot} and «set:robot.model» {overrides['robot.model']} name two "
                             "robots", "give one of them")
    base, driver = robot_choice(get_scenario(scenario or str(opened.session["scenario"])), loop)
    stored = str(opened.session.get("robot", "builtin"))
    if driver is not None:  # the archive's joints must be the driver's (the loop checks them)
        timing = {} if "controller.Ts" in (overrides or {}) else {"controller.Ts": _archive_ts(opened)}
        chosen = base.override({**timing, **(overrides or {})})
        return chosen.override({"duration": opened.steps * chosen.Ts}), driver
    if loop.robot is not None:  # a simulation named: as «set:robot.model»
        overrides = {**(overrides or {}), "robot.model": loop.robot}
    if stored.startswith(DRIVER_PREFIX) and "robot.model" not in (overrides or {}):
        name = stored[len(DRIVER_PREFIX):]
        raise ParameterError(f"{source} was recorded on the driver {name[:60]}",
                             f"replay it on that driver: «robot» {name[:60]} (with its «robot_options»), or on a "
                             "simulation with «robot»")
    chosen = base
    # the arm the motion was recorded on (archives before version 4: the built-in one-axis arm)
    robot = {"robot.model": stored}
    if robot["robot.model"] == EXTERNAL_ROBOT and "robot.model" not in (overrides or {}):
        raise ParameterError(f"{source} was recorded on robots of one's own (record_session(robots=...))",
                             "replay it on such a robot with encmc_cli.loops.loading.loading_steps("
                             "robot=...), or give «set:robot.model»=...")
    named = robot["robot.model"]
    if "robot.model" not in (overrides or {}) and named not in ("builtin", *MODELS):
        # a model file is code-like input (MJCF includes other files, MuJoCo parses it): loaded only when the user
        # names it, never because an archive (which anyone may have written) does
        raise ParameterError(f"{source} was recorded on the model file {named[:200]}, which encmc loads only when "
                             "you name it", f"check the file, then give «set:robot.model»={named[:200]}")
    if scenario is not None and "robot.model" not in (overrides or {}) \
            and chosen.robot.model != robot["robot.model"]:  # the archive's arm would silently win
        raise ParameterError(f"«scenario» {scenario} is on the robot '{chosen.robot.model}', but {source} was "
                             f"recorded on '{robot['robot.model']}'",
                             "choose a scenario of that robot, or «set:robot.model»=... to replay on another")
    # the controller samples at the archive's Ts unless told otherwise (a different one is refused by the loop)
    timing = {} if "controller.Ts" in (overrides or {}) else {"controller.Ts": _archive_ts(opened)}
    chosen = chosen.override({**robot, **timing, **(overrides or {})})
    chosen = chosen.override({"duration": opened.steps * chosen.Ts})
    _check_robot(opened, chosen)
    return chosen, None


def _write_result(result: Replay, path: Path, force: bool) -> None:
    """The follower's motion and the targets as a table; an arm of several joints: every joint's columns, named
    COLUMN.JOINT as the archive names its signals."""
    columns = {"theta_f": "theta_f", "tau_ext_f": "tau_hat_f", "target_theta": "target_theta",
               "target_tau_ext": "target_tau"}  # file column -> trace signal
    traces = {f".{joint}": result.joint_traces[joint] for joint in result.joints} or {"": result.trace}
    table = {"t": result.trace["t"]}
    units = {"t": result.trace.units["t"]}
    for suffix, tr in traces.items():
        for column, name in columns.items():
            table[column + suffix], units[column + suffix] = tr[name], tr.units[name]
    write_table(path, table, units, force=force)
    result.metrics["result"] = str(path)


def _archive_ts(archive: Archive) -> float:
    """The sampling period an archive was recorded at, checked as ``--set controller.Ts`` would be."""
    try:
        return scenario_parameter("controller.Ts").parse(archive.session["Ts"])
    except ParameterError:
        raise ArchiveError(f"{archive.path} says it was sampled at Ts = {archive.session['Ts']!r} s, which is not "
                           "a valid sampling period", "the archive is damaged; replay another copy") from None


def _check_robot(archive: Archive, scenario: Scenario) -> None:
    """Refuse a replay on a MuJoCo model whose MJCF text is not the one the archive was recorded with."""
    stored = archive.session.get("robot_digest")
    if stored is None or scenario.robot.builtin or str(archive.session.get("robot")) != scenario.robot.model:
        return  # no digest (older archives, the built-in arm), or another robot chosen on purpose (--set)
    from encmc_cli.robots.mujoco import model_digest
    if model_digest(scenario.robot.model) != stored:
        raise EncmcError(f"the robot model {scenario.robot.model} is not the one {archive.path} was recorded with "
                         "(its MJCF text changed)", "replay on the model file the motion was recorded on")


def _truth(truth: PathLike | Trace | dict[str, Trace] | None, archive: Archive, sk: SecretKey
           ) -> dict[str, np.ndarray] | None:
    """The saving run's true signals for a replay of ``archive``: from a Trace (or every joint's, by name, as
    ``Recording.joint_traces``), or checked from a truth file; columns named as loops.truth.truth_column."""
    if truth is None:
        return None
    Ts, steps = float(archive.session["Ts"]), archive.steps
    joints = tuple(str(archive.session.get("joints", "yaw")).split(","))
    if isinstance(truth, (Trace, dict)):
        traces = truth if isinstance(truth, dict) else {"yaw": truth}
        if tuple(traces) != joints and len(joints) > 1:
            raise ParameterError(f"the saving run has the joints {', '.join(traces)}, the archive "
                                 f"{', '.join(joints)}", "give the traces of the recording this archive was made from")
        for trace in traces.values():
            if trace["t"].shape != (steps,):
                raise ParameterError(f"the saving run has {trace['t'].size} steps, the archive {steps}",
                                     "give the trace of the recording this archive was made from")
        return {truth_column(name, joint, len(traces)): trace[name]
                for joint, trace in traces.items() for name in TRUTH_SIGNALS}
    recording = archive.session.get("recording_id")
    return read_truth(Path(truth), sk.public.fingerprint, Ts, steps, None if recording is None else str(recording),
                      joints)
