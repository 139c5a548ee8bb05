"""Recording: a simulated bilateral session through the encrypted saving loop into an archive (a file, or a
memory service)."""

from __future__ import annotations

import contextlib
import os
import time
from pathlib import Path

from encmc_cli.api.keys import KeyLike, secret_key, signer
from encmc_cli.api.options import Loop, Outputs, PathLike, Remote
from encmc_cli.api.running import (check_memory_output_name, check_new_archive, controllers, driven_arms, loop_options,
                                   progress, robot_choice)
from encmc_cli.api.scenarios import build_scenario
from encmc_cli.errors import EncmcError, ParameterError
from encmc_cli.infra.atomic import check_writable
from encmc_cli.loops.arms import robot_joints
from encmc_cli.loops.clock import RealtimeClock
from encmc_cli.loops.recording import record_session
from encmc_cli.loops.truth import check_truth_path, write_truth
from encmc_cli.memory.provenance import Signer
from encmc_cli.memory.writer import check_archive_name
from encmc_cli.net.addresses import is_memory, memory_client
from encmc_cli.plots import figure_target, write_figures
from encmc_cli.results import Recording
from encmc_cli.sim.scenarios import Scenario

__all__ = ["record", "default_archive_path"]


def record(key: KeyLike, scenario: str | Scenario = "free", out: PathLike | Outputs | None = None,
           loop: Loop = Loop(), remote: Remote = Remote(), sign_key: Signer | PathLike | None = None,
           truth: PathLike | None = None) -> Recording:
    """Record a bilateral session through the encrypted saving loop into an archive: simulated, or on the arms of
    a driver (``loop.robot``).

    The plant sides hold ``key``, the controller sides only Enc(Φ) and ciphertexts; Enc(θ_l) and Enc(τ̂e_l)
    stream into the archive with bounded memory.

    Parameters
    ----------
    key : SecretKey, path or KeyFile
        The plant sides' secret key (a :class:`KeyFile` also gives a sealed file's passphrase).
    scenario : str or Scenario
        One of the paper's scenarios by name (seeded from :mod:`secrets`), or one built with
        :func:`build_scenario` (duration, seed, changes by dotted name), used as it is, its seed included.
    out : str, path or Outputs, optional
        The archive: a file [default ``archives/NAME-TIME.h5``] or ``encmc://HOST:PORT/NAME`` on a memory
        service (the rows stream there as the loop runs; it publishes the archive only when complete). An
        :class:`Outputs` also says ``force`` (overwrite) and ``plot``/``pdf`` (panels (a)-(d) into a folder).
    loop : Loop
        ``realtime``, ``sparse``, ``separate_plants``, ``max_misses``, ``on_step(done, total)``, and ``robot``
        with ``robot_options``: a simulation or an installed driver by name (``encmc robots``); a driver makes
        the leader and the follower, and its joints' limits are the bounds the archive declares.
    remote : Remote
        The controller service that runs both controller sides (``controller``, ``controller_key``), the
        memory's key for an ``encmc://`` archive (``memory_key``), and this client's ``identity``.
    sign_key : Signer or path, optional
        An Ed25519 signing key file from ``encmc signkey`` (or a Signer) to sign the archive's history.
    truth : path, optional
        Also write the simulation's ground truth (true angles and torques of both arms) to this .npz, mode
        0600, for ``replay(truth=...)``: plaintext of the motion, kept apart from the archive (see
        :mod:`encmc_cli.loops.truth`).

    Returns
    -------
    Recording
        ``.metrics`` (as ``encmc record --json``; ``"seed"`` is the trajectory's, never stored in the archive),
        ``.trace``, ``.archive``, ``.plot()``.

    Examples
    --------
    >>> import encmc_cli as encmc, tempfile, pathlib
    >>> out = pathlib.Path(tempfile.mkdtemp()) / "c.h5"
    >>> rec = encmc.record(encmc.generate_key(), encmc.build_scenario("contact", duration=0.2), out=out)
    >>> rec.metrics["steps"], rec.trace["theta_l"].shape
    (10, (10,))
    """
    chosen = build_scenario(scenario) if isinstance(scenario, str) else scenario
    chosen, driver = robot_choice(chosen, loop)
    if driver is not None and truth is not None:
        raise ParameterError("«truth» is a simulation's ground truth, and a driver's arms have none",
                             "leave out «truth» with «robot» " + driver)
    outputs = out if isinstance(out, Outputs) else Outputs(out)
    to_memory = is_memory(outputs.path)
    if outputs.path is not None and not to_memory and not os.path.lexists(outputs.path):
        check_archive_name(Path(outputs.path))  # before the key and its passphrase's prompt (an existing one: below)
    if to_memory:
        check_memory_output_name(outputs.path)
    sk = secret_key(key, lattice=True)
    lattice = getattr(sk, "scheme", None) == "ckks"
    if to_memory and sign_key is not None and not lattice:  # before the memory is asked
        raise ParameterError("«sign_key» with a memory address is not supported on an ElGamal key (the signature "
                             "covers digests the memory computes)", "record to a file, or leave out «sign_key»")
    if truth is not None:
        check_truth_path(Path(truth))
        check_writable(Path(truth), outputs.force, protect_keys=True)
    options = loop_options(loop, chosen.Ts)
    sign = signer(sign_key)
    clock = RealtimeClock(chosen.Ts) if loop.realtime else None
    with contextlib.ExitStack() as stack:
        if to_memory:
            if outputs.plot is not None:
                raise ParameterError("«plot» with a memory address is not supported",
                                     "record to a file for the figure, or plot the replay")
            address, client = memory_client(stack, outputs.path, remote.memory_key, remote.identity)
            from encmc_cli.net.memory_client import remote_packed_writer, remote_writer

            # a lattice archive is written and sealed here, then stored whole; ElGamal's rows stream as they come
            target = Path(address.name)
            writer = (remote_packed_writer if lattice else remote_writer)(client, address.name)
        else:
            if remote.memory_key is not None:
                raise ParameterError("«memory_key» without a memory address", "give «out» encmc://HOST:PORT/NAME")
            target = Path(outputs.path) if outputs.path is not None else default_archive_path(chosen.name, stack)
            check_new_archive(target, outputs.force)
            writer = None  # the file, in the key's format
        # a driver's arms, opened once the outputs are checked (and released however this ends)
        robots = tuple(driven_arms(stack, driver, ("leader", "follower"), loop)) if driver else None
        joints = [joint.name for joint in (robots[0].joints if robots else robot_joints(chosen))]
        figure_path = None if to_memory else figure_target(outputs.plot, f"{target.stem}-saving", outputs.force,
                                                           outputs.pdf, joints)
        result = record_session(chosen, sk, target, force=outputs.force, on_step=progress(loop.on_step, chosen.steps),
                                options=options, clock=clock, sign=sign,
                                controllers=controllers(stack, remote, sk, clock), writer=writer, robots=robots)
    # shown to the user, never stored in the archive; a driver's leader has a real operator, and no seed
    result.metrics["seed"] = chosen.trajectory.seed if driver is None else None
    if truth is not None:
        write_truth(Path(truth), result.joint_traces, sk.public.fingerprint, result.metrics["recording_id"],
                    force=outputs.force)
        result.metrics["truth"] = str(truth)
    write_figures(result, figure_path, outputs.pdf, outputs.force)
    return result


def default_archive_path(scenario_name: str, stack: contextlib.ExitStack | None = None) -> Path:
    """Where ``record`` writes without ``out``: ``archives/NAME-TIME.h5`` (the folder is made if needed; with
    ``stack``, a folder made here is removed again when the stack closes with the folder still empty, so that a
    command refused after this point leaves nothing behind).

    Parameters
    ----------
    scenario_name : str
        The scenario's name, the file name's first part.
    stack : contextlib.ExitStack, optional
        Where the removal of a folder made here is registered.

    Returns
    -------
    Path
        The archive's path, unique to the microsecond.
    """
    folder = Path("archives")
    if folder.exists() and not folder.is_dir():
        raise EncmcError("archives is a file, not a folder", "move it away, or give «out»")
    if not folder.exists():
        folder.mkdir(exist_ok=True)
        if stack is not None:
            stack.callback(_remove_if_empty, folder)
    # microseconds: two records started in the same second do not collide (and the final link is exclusive)
    now = time.time()
    return folder / f"{scenario_name}-{time.strftime('%Y%m%d-%H%M%S', time.localtime(now))}-{int(now % 1 * 1e6):06d}.h5"


def _remove_if_empty(folder: Path) -> None:
    with contextlib.suppress(OSError):  # not empty (the archive is there), or already gone
        folder.rmdir()
