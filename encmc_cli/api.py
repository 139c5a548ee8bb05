"""encmc's public Python API: what ``import encmc_cli as encmc`` offers, and what the command line calls.

Five lines from a key to a replay::

    import encmc_cli as encmc
    key = encmc.generate_key(bits=2048)
    rec = encmc.record(key, scenario="contact", duration=5.0, seed=1, out="c.h5")
    encmc.scale("c.h5", alpha=(1, 2), out="c2.h5")
    rep = encmc.replay("c2.h5", key)

``record``, ``scale`` and ``replay`` return results of one shape (:mod:`encmc_cli.results`): ``.metrics``
(the keys of the command's ``--json``), ``.trace`` (named, time-major arrays in SI units) and ``.plot()`` (a
matplotlib Figure). They take the options of the commands of the same name, and fail with the one-line error
types the command line prints (:class:`~encmc_cli.errors.EncmcError` and its subclasses). Keys below 2048 bits
and ``sparse=True`` warn with :class:`~encmc_cli.errors.EncmcWarning`.

Which role runs where: ``record`` and ``replay`` run the plant sides (they need the secret key), and the
controller sides in this process or, with ``controller=``, on a controller service (``encmc serve
controller``); ``open_archive`` and ``scale`` are the memory's work and take no key at all.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import secrets
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from encmc_cli.atomic import check_writable
from encmc_cli.config import SCENARIO_PARAMETERS, TUNABLES, default, scenario_parameter
from encmc_cli.crypto import keyfiles
from encmc_cli.crypto.public import SECURE_BITS, PublicKey
from encmc_cli.crypto.secret import SecretKey
from encmc_cli.errors import ArchiveError, EncmcError, EncmcWarning, ParameterError, WeakKeyWarning
from encmc_cli.loops.clock import RealtimeClock, realtime_options
from encmc_cli.loops.arms import robot_joints
from encmc_cli.loops.loading import replay_archive
from encmc_cli.loops.recording import EXTERNAL_ROBOT, record_session
from encmc_cli.loops.trace import Trace
from encmc_cli.loops.truth import TRUTH_SIGNALS, check_truth_path, read_truth, truth_column, write_truth
from encmc_cli.memory import edits
from encmc_cli.memory.export import check_table_path, write_table
from encmc_cli.memory.provenance import Signer, load_signer, load_trusted
from encmc_cli.memory.reader import Archive, inspect_archive, open_trusted
from encmc_cli.memory.reader import open_archive as _open_archive
from encmc_cli.memory.writer import check_archive_name, write_archive
from encmc_cli.memory.retime import DEFAULT_GAIN_WEIGHT, retime_archive
from encmc_cli.memory.splice import concat_archives, cut_archive
from encmc_cli.results import Edit, Recording, Replay, Result, Scaling
from encmc_cli.roles.plant import LoopOptions, decrypt_signals
from encmc_cli.sim.scenarios import SCENARIOS, Scenario, get_scenario

PathLike = str | os.PathLike[str]
#: A secret key, or the path of its file (``PREFIX.key`` or ``PREFIX``).
KeyLike = SecretKey | PathLike
#: A passphrase, or a function that returns it (called only if the key file is sealed).
Passphrase = bytes | Callable[[], bytes] | None

#: Key sizes :func:`generate_key` accepts (bits of p).
MIN_BITS, MAX_BITS = 64, 16384


def _warn_if_weak(bits: int) -> None:
    if bits < SECURE_BITS:
        warnings.warn(f"a {bits}-bit key is breakable and is for reproducing the paper only; use --bits "
                      f"{SECURE_BITS} or more for anything real", WeakKeyWarning, stacklevel=3)


def check_bits(bits: int) -> None:
    """Refuse a key size outside [MIN_BITS, MAX_BITS] before any work."""
    if isinstance(bits, bool) or not isinstance(bits, int) or not MIN_BITS <= bits <= MAX_BITS:
        raise ParameterError(f"--bits {bits} is out of range", f"choose {MIN_BITS} to {MAX_BITS} (2048 or more "
                             "for real use)")


def generate_key(bits: int = 2048, group: str | None = None, full_exponents: bool = False) -> SecretKey:
    """Generate an ElGamal key pair over a safe-prime group (nothing is written; see :func:`save_key`).

    Parameters
    ----------
    bits : int
        Bit length of the safe prime p; 2048, 3072 and 4096 use the RFC 7919 groups (instant), other sizes a
        fresh safe prime. Below 2048 bits the key is breakable and a :class:`WeakKeyWarning` says so.
    group : str, optional
        ``"ffdhe2048"``, ``"ffdhe3072"``, ``"ffdhe4096"`` or ``"fresh"`` (default: named where one exists).
    full_exponents : bool
        Exponents as long as q instead of twice the security level.

    Examples
    --------
    >>> import encmc_cli as encmc
    >>> key = encmc.generate_key(bits=2048)
    >>> key.public.group.name
    'ffdhe2048'
    """
    check_bits(bits)
    _warn_if_weak(bits)
    from encmc_cli.crypto.secret import generate

    return generate(bits, group, short_exponents=not full_exponents)


def save_key(key: SecretKey, prefix: PathLike, force: bool = False,
             passphrase: bytes | None = None) -> tuple[Path, Path]:
    """Write ``PREFIX.pub`` and ``PREFIX.key`` (mode 0600; s sealed under ``passphrase`` if given).

    Examples
    --------
    >>> import encmc_cli as encmc, tempfile, pathlib
    >>> folder = pathlib.Path(tempfile.mkdtemp())
    >>> pub, sec = encmc.save_key(encmc.generate_key(), folder / "lab")
    >>> oct(sec.stat().st_mode & 0o777)
    '0o600'
    """
    return keyfiles.save_key_pair(key, prefix, force=force, passphrase=passphrase)


def load_key(path: PathLike, passphrase: Passphrase = None) -> SecretKey:
    """Read and validate a secret key file (``PREFIX.key``, or ``PREFIX``); refused if others can read it.

    Examples
    --------
    >>> import encmc_cli as encmc, tempfile, pathlib
    >>> folder = pathlib.Path(tempfile.mkdtemp())
    >>> _ = encmc.save_key(encmc.generate_key(), folder / "lab")
    >>> encmc.load_key(folder / "lab").public.group.bits
    2048
    """
    source = (lambda: passphrase) if isinstance(passphrase, bytes) else passphrase
    key = keyfiles.load_secret_key(keyfiles.resolve_key_file(path, ".key"), passphrase=source)
    _warn_if_weak(key.public.group.bits)
    return key


def load_public_key(path: PathLike) -> PublicKey:
    """Read and validate a public key file (``PREFIX.pub``; a secret key file gives its public part).

    Examples
    --------
    >>> import encmc_cli as encmc, tempfile, pathlib
    >>> folder = pathlib.Path(tempfile.mkdtemp())
    >>> key = encmc.generate_key()
    >>> _ = encmc.save_key(key, folder / "lab")
    >>> encmc.load_public_key(folder / "lab.pub").fingerprint == key.public.fingerprint
    True
    """
    return keyfiles.load_public_key(keyfiles.resolve_key_file(path, ".pub"))


def _secret(key: KeyLike, passphrase: Passphrase = None) -> SecretKey:
    return key if isinstance(key, SecretKey) else load_key(key, passphrase)


def _signer(sign_key: Signer | PathLike | None) -> Signer | None:
    if sign_key is None or callable(sign_key):
        return sign_key
    return load_signer(Path(sign_key))


def scenarios() -> dict[str, Any]:
    """The parameter registry and the paper's scenarios (what ``encmc scenarios --json`` prints).

    ``"scenarios"`` maps each name to its description, duration and the parameters it sets differently from
    the defaults; ``"parameters"`` lists every scenario parameter (name, type, unit, default, range, help);
    ``"tunables"`` lists encmc's own.

    Examples
    --------
    >>> import encmc_cli as encmc
    >>> registry = encmc.scenarios()
    >>> sorted(registry["scenarios"])
    ['arm2-contact', 'arm2-free', 'arm2-scaling', 'contact', 'free', 'scaling-contact', 'scaling-free']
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
    """The paper's scenario ``name`` with changes by dotted name (checked against the registry).

    Examples
    --------
    >>> import encmc_cli as encmc
    >>> encmc.build_scenario("contact", duration=2.0, overrides={"arm.J": 4.6e-5}).arm.J
    4.6e-05
    """
    changes = dict(overrides or {})
    for option, value, parameter in (("--duration", duration, "duration"), ("--seed", seed, "trajectory.seed")):
        if value is None:
            continue
        if parameter in changes:  # one of them would be dropped silently
            raise ParameterError(f"{option} and --set {parameter} are both given", "give it once")
        # checked here, under the option's own name, so that a refusal does not answer in --set's syntax
        changes[parameter] = dataclasses.replace(scenario_parameter(parameter), flag=option).parse(value)
    return get_scenario(name).override(changes)


def open_archive(path: PathLike, verify: bool = True, content: bool = True) -> Archive:
    """Open an archive, keyless, and run its checks (``content=False`` leaves the data to be checked as it is
    read); an :class:`~encmc_cli.errors.ArchiveError` names the file and what is wrong. Use it as a context
    manager, or call ``close()``.

    Examples
    --------
    >>> import encmc_cli as encmc, tempfile, pathlib
    >>> out = pathlib.Path(tempfile.mkdtemp()) / "c.h5"
    >>> _ = encmc.record(encmc.generate_key(), scenario="free", duration=0.1, out=out)
    >>> with encmc.open_archive(out) as archive:
    ...     archive.steps, archive.checks[-1].name
    (5, 'content digest')
    """
    return _open_archive(path, verify=verify, content=content)


def _open_trusted(path: PathLike, trust: list[PathLike] = (), content: bool = True, locking: bool = True) -> Archive:
    """Open and verify an archive before any work (see :func:`encmc_cli.memory.reader.open_trusted`), trusting
    the signers' key files ``trust``."""
    return open_trusted(path, [load_trusted(Path(t)) for t in trust], content, locking)


def _loop_options(sparse: bool, separate_plants: bool, realtime: bool, Ts: float,
                  max_misses: int | None = None) -> LoopOptions:
    if sparse:
        warnings.warn("--sparse: the controller side learns the zero pattern of Φ (which entries are 0: the "
                      "controller's structure)", EncmcWarning, stacklevel=3)
    if max_misses is not None and (isinstance(max_misses, bool) or not isinstance(max_misses, int)
                                   or max_misses < 1):
        raise ParameterError(f"--max-misses {max_misses} is out of range", "give 1 or more")
    options = LoopOptions(sparse=sparse, shared_plant=not separate_plants,
                          **({"max_misses": max_misses} if max_misses is not None else {}))
    return realtime_options(options, Ts) if realtime else options


def _is_memory(path: Any) -> bool:
    return isinstance(path, (str, os.PathLike)) and str(path).startswith("encmc://")


def _canonical(address: PathLike) -> str:
    """A memory address as encmc writes it (the archive's name with its .h5)."""
    from encmc_cli.net.memory_client import MemoryAddress

    return str(MemoryAddress.parse(address))


def _memory(stack: contextlib.ExitStack, address: PathLike, memory_key: PathLike | None,
            identity: PathLike | None, need_name: bool = True) -> tuple[Any, Any]:
    """(the parsed ``encmc://HOST:PORT/NAME``, an authenticated client of that memory, closed with ``stack``)."""
    from encmc_cli.net.memory_client import MemoryAddress, MemoryClient

    parsed = MemoryAddress.parse(address, need_name)
    return parsed, stack.enter_context(MemoryClient(parsed, memory_key, identity))


@contextlib.contextmanager
def _local(archive: PathLike, memory_key: PathLike | None, identity: PathLike | None):  # noqa: ANN202
    """``archive`` as a local file: itself, or a memory's archive fetched into a private temporary folder."""
    if not _is_memory(archive):
        if memory_key is not None:
            raise ParameterError("--memory-key without a memory address", "give encmc://HOST:PORT/NAME")
        yield Path(archive)
        return
    from encmc_cli.net.memory_client import MemoryAddress, fetched

    with fetched(MemoryAddress.parse(archive), memory_key, identity) as path:
        try:
            yield path
        except EncmcError as exc:
            raise _named(exc, path, archive)


def _named(exc: EncmcError, local: Path, archive: PathLike) -> EncmcError:
    """``exc`` naming the archive as the user gave it (encmc://...), not its temporary copy, which is gone by the
    time the line is read."""
    if _is_memory(archive) and str(local) in exc.what:
        exc.what = exc.what.replace(str(local), _canonical(archive))
        exc.args = (f"{exc.what}; {exc.fix}" if exc.fix else exc.what,)
    return exc


def list_archives(memory: str, memory_key: PathLike | None, identity: PathLike | None = None) -> list[dict[str, Any]]:
    """What a memory service holds: name, steps, Ts, size and complete for each archive (``encmc list``)."""
    with contextlib.ExitStack() as stack:
        _, client = _memory(stack, memory, memory_key, identity, need_name=False)
        return client.list()


def _controllers(stack: contextlib.ExitStack, controller: str | None, controller_key: PathLike | None,
                 identity: PathLike | None, sk: SecretKey, clock: RealtimeClock | None) -> Any:
    """The loop's controller factory: None (in this process) or sessions on the service at ``controller``. On the
    wall clock a reply is due before the end of its period, less the tenth of it that Dec+ and the currents take
    (:data:`REPLY_SHARE`); otherwise within ``net.timeout``."""
    if controller is None:
        if controller_key is not None:
            raise ParameterError("--controller-key without --controller", "give the service's address too")
        return None
    from encmc_cli.net.controller_client import remote_controllers

    deadline = (lambda: clock.release + REPLY_SHARE * clock.Ts) if clock is not None else None
    return stack.enter_context(remote_controllers(controller, controller_key, sk.public, default("net.timeout"),
                                                  identity, deadline))


#: On the wall clock, the share of a period by whose end a remote controller side's reply must have come.
REPLY_SHARE = 0.9

#: The most delays one delay study runs per scenario (each is a whole run of the loop).
MAX_STUDY_DELAYS = 1000


def _progress(on_step: Callable[[int, int], None] | None, total: int) -> Callable[[int], None] | None:
    """A loop's per-step callback (step k) as the API's ``on_step(steps done, steps in all)``."""
    return (lambda k: on_step(k + 1, total)) if on_step is not None else None


def _figure_target(plot: PathLike | None, stem: str, force: bool, pdf: bool = False,
                   joints: list[str] | tuple[str, ...] = ()) -> Path | None:
    """Where ``plot=DIR`` puts a figure (PNG, and PDF with ``pdf``), checked before any work starts; for an arm of
    several ``joints``, each joint's (see :func:`_joint_figure`)."""
    if plot is None:
        return None
    folder = Path(plot)
    if folder.exists() and not folder.is_dir():
        raise EncmcError(f"plot folder {folder} is a file", "give --plot a folder")
    if not folder.is_dir():
        raise EncmcError(f"plot folder {folder} does not exist", "create it first")
    path = folder / f"{stem}.png"
    for target in [_joint_figure(path, joint) for joint in joints] if len(joints) > 1 else [path]:
        for suffix in (".png", ".pdf") if pdf else (".png",):
            check_writable(target.with_suffix(suffix), force, protect_keys=True)
    return path


def _joint_figure(path: Path, joint: str) -> Path:
    """The figure of one joint of an arm of several: NAME-JOINT.png beside NAME.png."""
    return path.with_name(f"{path.stem}-{joint}{path.suffix}")


def _write_figures(result: Result, path: Path | None, pdf: bool, force: bool) -> None:
    if path is not None:
        from encmc_cli import plots

        try:
            if result.joints:  # an arm of several joints: one figure per joint, NAME-JOINT.png
                result.metrics["figures"] = [
                    str(p) for joint in result.joints
                    for p in plots.save(result.plot(joint), _joint_figure(path, joint), pdf=pdf, force=force)]
            else:
                result.metrics["figures"] = [str(p) for p in plots.save(result.plot(), path, pdf=pdf, force=force)]
        except EncmcError as exc:  # the result itself is complete and in place: say so
            # what the command wrote (a replay's "archive" is what it read)
            done = result.metrics.get("result") if isinstance(result, Replay) else (
                result.metrics.get("archive") or result.metrics.get("result"))
            raise EncmcError(exc.what + (f" (the figure only: {done} was written and is complete)" if done else ""),
                             exc.fix) from None


def default_archive_path(scenario_name: str, stack: contextlib.ExitStack | None = None) -> Path:
    """Where ``record`` writes without ``out``: ``archives/NAME-TIME.h5`` (the folder is made if needed; with
    ``stack``, a folder made here is removed again when the stack closes with the folder still empty, so that a
    command refused after this point leaves nothing behind)."""
    folder = Path("archives")
    if folder.exists() and not folder.is_dir():
        raise EncmcError("archives is a file, not a folder", "move it away, or give --out")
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


def record(key: KeyLike, scenario: str = "free", duration: float | None = None, seed: int | None = None,
           out: PathLike | None = None, overrides: dict[str, Any] | None = None, force: bool = False,
           realtime: bool = False, sparse: bool = False, separate_plants: bool = False,
           sign_key: Signer | PathLike | None = None, plot: PathLike | None = None, pdf: bool = False,
           passphrase: Passphrase = None, on_step: Callable[[int, int], None] | None = None,
           controller: str | None = None, controller_key: PathLike | None = None, identity: PathLike | None = None,
           max_misses: int | None = None, memory_key: PathLike | None = None,
           truth: PathLike | None = None) -> Recording:
    """Record a simulated bilateral session through the encrypted saving loop into an archive.

    The plant sides hold ``key`` (a SecretKey or its file), the controller sides only Enc(Φ) and ciphertexts;
    Enc(θ_l) and Enc(τ̂e_l) stream into ``out`` (default ``archives/NAME-TIME.h5``) with bounded memory.
    Without ``seed`` (or ``trajectory.seed`` in ``overrides``) the operator's trajectory is seeded from
    ``secrets``; the seed is reported in ``metrics["seed"]`` and never stored in the archive.

    Parameters
    ----------
    scenario, duration, seed, overrides
        The paper's scenario and changes by dotted name (see :func:`scenarios`).
    realtime : bool
        Run on the wall clock at Ts and report deadline misses.
    sparse : bool
        Skip Φ's zero entries (faster; reveals Φ's zero pattern to the controller side).
    separate_plants : bool
        Leader and follower plant sides on separate computers (no shared decryption hints).
    sign_key
        An Ed25519 signing key file from ``encmc signkey`` (or a Signer) to sign the archive's history.
    plot, pdf
        Write panels (a)-(d) as PNG (and PDF) into the folder ``plot``.
    on_step : callable, optional
        Called as ``on_step(steps done, steps in all)`` after each step.
    controller, controller_key, identity
        Run both controller sides on the service at ``controller`` (``tcp://HOST:PORT``, see ``encmc serve
        controller``), whose public transport key is ``controller_key``; ``identity`` is this client's .zkey.
    max_misses : int, optional
        Consecutive periods without a valid reply of a remote controller side (zero current in each) after
        which the recording stops and nothing is stored (default ``net.max_misses``).
    memory_key
        With ``out="encmc://HOST:PORT/NAME"``: the memory service's public transport key; the rows stream to the
        memory as the loop runs, and it publishes the archive under NAME only when complete.
    truth
        Also write the simulation's ground truth (true angles and torques of both arms) to this .npz, mode 0600,
        for ``replay(truth=...)``: plaintext of the motion, kept apart from the archive (see
        :mod:`encmc_cli.loops.truth`).

    Returns
    -------
    Recording
        ``.metrics`` (as ``encmc record --json``), ``.trace``, ``.archive``, ``.plot()``.

    Examples
    --------
    >>> import encmc_cli as encmc, tempfile, pathlib
    >>> out = pathlib.Path(tempfile.mkdtemp()) / "c.h5"
    >>> rec = encmc.record(encmc.generate_key(), scenario="contact", duration=0.2, out=out)
    >>> rec.metrics["steps"], rec.trace["theta_l"].shape
    (10, (10,))
    """
    if seed is None and "trajectory.seed" not in (overrides or {}):
        # A fixed default seed would let anyone re-simulate the motion from the archive's public metadata.
        seed = secrets.randbelow(2**63)
    if "trajectory2.seed" not in (overrides or {}):
        # the other joints' motion likewise: from the seed, so that --seed repeats a recording of every joint
        first = seed if seed is not None else scenario_parameter("trajectory.seed").parse(
            (overrides or {})["trajectory.seed"])
        overrides = {**(overrides or {}), "trajectory2.seed": (first + 1) % 2**128}
    chosen = build_scenario(scenario, duration, seed, overrides)
    if out is not None and not _is_memory(out) and not os.path.lexists(out):
        check_archive_name(Path(out))  # before the key and its passphrase's prompt (an existing key: see below)
    if _is_memory(out):
        _check_memory_output_name(out)
    if _is_memory(out) and sign_key is not None:  # before the key, and before the memory is asked
        raise ParameterError("--sign-key with a memory address is not supported (the signature covers digests the "
                             "memory computes)", "record to a file, or leave out --sign-key")
    sk = _secret(key, passphrase)
    if truth is not None:
        check_truth_path(Path(truth))
        check_writable(Path(truth), force, protect_keys=True)
    options = _loop_options(sparse, separate_plants, realtime, chosen.Ts, max_misses)
    signer = _signer(sign_key)
    clock = RealtimeClock(chosen.Ts) if realtime else None
    with contextlib.ExitStack() as stack:
        if _is_memory(out):
            if plot is not None:
                raise ParameterError("--plot with a memory address is not supported",
                                     "record to a file for the figure, or plot the replay")
            address, client = _memory(stack, out, memory_key, identity)
            from encmc_cli.net.memory_client import remote_writer

            target, writer, figure_path = Path(address.name), remote_writer(client, address.name), None
        else:
            if memory_key is not None:
                raise ParameterError("--memory-key without a memory address", "give --out encmc://HOST:PORT/NAME")
            target = Path(out) if out is not None else default_archive_path(chosen.name, stack)
            _check_new_archive(target, force)
            joints = [joint.name for joint in robot_joints(chosen)]
            writer, figure_path = write_archive, _figure_target(plot, f"{target.stem}-saving", force, pdf, joints)
        controllers = _controllers(stack, controller, controller_key, identity, sk, clock)
        result = record_session(chosen, sk, target, force=force, on_step=_progress(on_step, chosen.steps),
                                options=options, clock=clock, sign=signer, controllers=controllers, writer=writer)
    result.metrics["seed"] = chosen.trajectory.seed  # shown to the user, never stored in the archive
    if truth is not None:
        write_truth(Path(truth), result.joint_traces, sk.public.fingerprint, result.metrics["recording_id"],
                    force=force)
        result.metrics["truth"] = str(truth)
    _write_figures(result, figure_path, pdf, force)
    return result


def scale(archive: PathLike, alpha: tuple[float, float] | float | str | dict[str, tuple[float, float]],
          out: PathLike | None = None, in_place: bool = False, gain: float = edits.DEFAULT_GAIN_ALPHA,
          alpha_bound: float | None = None, force: bool = False, sign_key: Signer | PathLike | None = None,
          trust: list[PathLike] = (),
          on_block: Callable[[int, int], None] | None = None, memory_key: PathLike | None = None,
          identity: PathLike | None = None) -> Scaling:
    """Scale an archive's motion without any key: Enc(θ_l) ⊗ Enc(α_x), Enc(τ̂e_l) ⊗ Enc(α_y) (paper sec. 3.1).

    Only the public key inside the archive is used; Enc(α) is stored in the edit history, never α. Refused:
    α = 0, non-finite α, |α| above the declared ``alpha_bound`` (default 10, stored instead of α), and any gain
    that would overflow the plaintext space once replay multiplies in Enc(Φ).

    Parameters
    ----------
    alpha : (float, float), float, "AX,AY", {joint: (float, float)} or "JOINT=AX,AY;JOINT=AX,AY"
        Factors for θ_l and τ̂e_l (one number scales both), of every joint; or per joint of an arm of several
        (a joint not named keeps α = 1, 1).
    out, in_place
        Exactly one: the scaled archive's path, or replace ``archive`` atomically.
    memory_key, identity
        With ``archive="encmc://HOST:PORT/NAME"`` (and ``out`` on the same memory): the memory scales it itself,
        keyless; these are its public transport key and this client's.

    Returns
    -------
    Scaling
        ``.metrics`` (as ``encmc scale --json``), ``.archive`` (the scaled one), ``.plot()``; no trace.

    Examples
    --------
    >>> import encmc_cli as encmc, tempfile, pathlib
    >>> folder = pathlib.Path(tempfile.mkdtemp())
    >>> _ = encmc.record(encmc.generate_key(), scenario="free", duration=0.1, out=folder / "c.h5")
    >>> encmc.scale(folder / "c.h5", alpha=(1, 2), out=folder / "c2.h5").metrics["steps"]
    5
    """
    if isinstance(alpha, dict):
        factors = edits.parse_alpha(";".join(f"{joint}={','.join(str(a) for a in pair)}"
                                             for joint, pair in alpha.items()))
    else:
        factors = edits.parse_alpha(alpha if isinstance(alpha, str) else ",".join(
            str(a) for a in (alpha if isinstance(alpha, (tuple, list)) else [alpha])))
    if in_place == (out is not None):
        raise ParameterError("give exactly one of --out FILE and --in-place", "e.g. --out scaled.h5")
    if _is_memory(archive) or _is_memory(out):
        if isinstance(factors, dict):
            raise ParameterError("α per joint on a memory service is not supported by protocol version 1",
                                 "give one pair for every joint (--alpha AX,AY), or scale the file where it is")
        return _scale_on_memory(archive, factors, out, in_place, gain, alpha_bound, force, sign_key, trust,
                                memory_key, identity)
    source = Path(archive)
    target = source if in_place else Path(out)
    signer = _signer(sign_key)
    if signer is not None and not trust:
        warnings.warn("--sign-key without --trust: the edit is signed, but the source it was made from was not "
                      "verified against a trusted key", EncmcWarning, stacklevel=2)
    if not in_place:
        if target.resolve() == source.resolve():
            raise ParameterError("--out names the source archive", "use --in-place to replace it")
        _check_new_archive(target, force)
    metrics = edits.scale_file(source, factors, target, in_place, gain=gain, alpha_bound=alpha_bound, force=force,
                               sign=signer, trusted=[load_trusted(Path(t)) for t in trust], on_block=on_block)
    return Scaling(metrics, target, None, f"scaled {source.name} by α = {factors}")


def _edit(sources: list[PathLike], out: PathLike, force: bool, sign_key: Signer | PathLike | None,
          trust: list[PathLike], what: str, run: Callable[[list[Archive], Path, Signer | None], dict[str, Any]]
          ) -> Edit:
    """The common frame of the keyless edits in time: files only, sources opened (and with ``trust`` verified),
    the output checked before any work, the edit signed where asked."""
    if any(_is_memory(p) for p in [*sources, out]):
        raise ParameterError(f"{what} on a memory service is not supported by protocol version 1",
                             "run the edit on the archive's file where the memory keeps it (encmc has no command "
                             "that copies an archive off a memory)")
    paths = [Path(p) for p in sources]
    target = Path(out)
    signer = _signer(sign_key)
    if signer is not None and not trust:
        warnings.warn("--sign-key without --trust: the edit is signed, but the source it was made from was not "
                      "verified against a trusted key", EncmcWarning, stacklevel=3)
    for path in paths:
        if target.exists() and path.exists() and os.path.samefile(target, path):
            raise ParameterError("--out names a source archive", "write the edit to a new file")
    _check_new_archive(target, force)
    trusted = [load_trusted(Path(t)) for t in trust]
    with contextlib.ExitStack() as stack:
        opened = [stack.enter_context(open_trusted(p, trusted, content=True)) for p in paths]
        for archive in opened:
            unknown = archive.unknown_content()
            if unknown:
                raise ArchiveError(f"{archive.path} holds content encmc does not know ({unknown[0]}), which the "
                                   f"{what} would not keep", "remove it, or keep it in another file; nothing was "
                                   "written")
        started = time.perf_counter()
        metrics = run(opened, target, signer)
        metrics["Ts"] = float(opened[0].session["Ts"])
    metrics["seconds"] = time.perf_counter() - started
    return Edit(metrics, target, None, f"{what} of {', '.join(p.name for p in paths)}")


def retime(archive: PathLike, factor: float, out: PathLike, gain: float = DEFAULT_GAIN_WEIGHT, force: bool = False,
           sign_key: Signer | PathLike | None = None, trust: list[PathLike] = (),
           on_block: Callable[[int, int], None] | None = None) -> Edit:
    """Retime an archive's motion by β = ``factor`` without any key and without FHE (beyond the paper's Remark 1):
    β = 2 plays it twice as slowly, 0.5 twice as fast. Each output step stores, per signal, Enc(x_k) ⊗ Enc(1 - λ)
    and Enc(x_k+1) ⊗ Enc(λ); Dec+ on the plant side sums the pair into the linear interpolation (derivation in
    :mod:`encmc_cli.memory.retime`). ``gain`` is the weights' γ_λ.

    Examples
    --------
    >>> import encmc_cli as encmc, tempfile, pathlib
    >>> folder = pathlib.Path(tempfile.mkdtemp())
    >>> _ = encmc.record(encmc.generate_key(), scenario="free", duration=0.2, out=folder / "c.h5")
    >>> encmc.retime(folder / "c.h5", 2, out=folder / "slow.h5").metrics["steps"]
    19
    """
    return _edit([archive], out, force, sign_key, trust, "retiming",
                 lambda opened, target, signer: retime_archive(opened[0], float(factor), target, gain=gain,
                                                               force=force, sign=signer, on_block=on_block))


def cut(archive: PathLike, start: float, end: float | None, out: PathLike, force: bool = False,
        sign_key: Signer | PathLike | None = None, trust: list[PathLike] = (),
        on_block: Callable[[int, int], None] | None = None) -> Edit:
    """The part [start, end) seconds of an archive (end None: to its end), keyless: an index operation."""
    return _edit([archive], out, force, sign_key, trust, "cut",
                 lambda opened, target, signer: cut_archive(opened[0], float(start), None if end is None
                                                            else float(end), target, force=force, sign=signer,
                                                            on_block=on_block))


def concat(archives: list[PathLike], out: PathLike, force: bool = False, sign_key: Signer | PathLike | None = None,
           trust: list[PathLike] = (), on_block: Callable[[int, int], None] | None = None) -> Edit:
    """Archives of one key, one Ts and identical signal declarations one after another, keyless: an index
    operation; refused with one line otherwise."""
    return _edit(list(archives), out, force, sign_key, trust, "concatenation",
                 lambda opened, target, signer: concat_archives(opened, target, force=force, sign=signer,
                                                                on_block=on_block))


def _check_new_archive(target: Path, force: bool) -> None:
    """An output archive's name and place, before any work. A name not yet taken is checked for another
    format's suffix first (a usage error, with or without --force); an existing one for what it is first (a
    folder named x.key is a folder, a key file a key file)."""
    if os.path.lexists(target):
        check_writable(target, force, protect_keys=True)
        check_archive_name(target)
    else:
        check_archive_name(target)
        check_writable(target, force, protect_keys=True)


def _check_memory_output_name(out: PathLike) -> None:
    """A new archive on a memory named like another format is refused here, as the memory would (the name as
    given: the address's parser has already added '.h5')."""
    check_archive_name(Path(str(out).rsplit("/", 1)[-1]))


def _scale_on_memory(archive: PathLike, factors: tuple[float, float], out: PathLike | None, in_place: bool,
                     gain: float, alpha_bound: float | None, force: bool, sign_key: Any, trust: Any,
                     memory_key: PathLike | None, identity: PathLike | None) -> Scaling:
    """``scale`` run by the memory service that holds ``archive`` (the result stays there too)."""
    from encmc_cli.net.memory_client import MemoryAddress
    from encmc_cli.net.transport import resolve

    if not _is_memory(archive) or (out is not None and not _is_memory(out)):
        raise ParameterError("scale reads and writes on one side: both files, or both on one memory",
                             "give --out encmc://HOST:PORT/NAME on the source's memory (a memory's archive is scaled "
                             "there; encmc has no command that copies archives between a memory and files)")
    source = MemoryAddress.parse(archive)
    target = MemoryAddress.parse(out) if out is not None else source
    if target.port != source.port or (target.host != source.host
                                      and not set(resolve(target.host)) & set(resolve(source.host))):
        raise ParameterError("--out names another memory than the source's", "scale on the memory that holds it")
    if sign_key is not None or trust:
        raise ParameterError("--sign-key and --trust are not supported on a memory service yet",
                             "scale a local file for a signed edit")
    if target.name == source.name and not in_place:
        raise ParameterError("--out names the source archive", "use --in-place to replace it")
    if out is not None:
        _check_memory_output_name(out)
    edits.check_factors(list(factors), gain, alpha_bound)  # the memory checks again; a usage error is ours
    with contextlib.ExitStack() as stack:
        _, client = _memory(stack, archive, memory_key, identity)
        metrics = client.scale(source.name, f"{factors[0]!r},{factors[1]!r}", None if in_place else target.name,
                               in_place, force, gain, alpha_bound)
    signals = metrics.get("signals")
    if not (isinstance(metrics.get("steps"), int) and isinstance(signals, dict) and all(
            isinstance(v, dict) and {"gain", "headroom_after_controller_bits"} <= set(v) for v in signals.values())
            and all(isinstance(metrics.get(k), (int, float)) for k in ("alpha_bound", "seconds"))):
        raise EncmcError("the memory's report of the scaling is malformed", "check the service's version")
    metrics["path"] = str(target)
    metrics["source"] = str(source)
    return Scaling(metrics, Path(target.name), None, f"scaled {source.name} by α = {factors} on {source.host}")


def replay(archive: PathLike, key: KeyLike, scenario: str | None = None, overrides: dict[str, Any] | None = None,
           out: PathLike | None = None, force: bool = False, realtime: bool = False, sparse: bool = False,
           plot: PathLike | None = None, pdf: bool = False, passphrase: Passphrase = None,
           trust: list[PathLike] = (), on_step: Callable[[int, int], None] | None = None,
           controller: str | None = None, controller_key: PathLike | None = None, identity: PathLike | None = None,
           max_misses: int | None = None, memory_key: PathLike | None = None,
           truth: PathLike | Trace | None = None, follower: str = "encrypted") -> Replay:
    """Replay an archive through the follower's encrypted loop and measure how well it reproduces the motion.

    The follower's controller side gets the archive's ciphertexts in place of the leader's live signals; the
    plant side (``key``) decrypts the archive only afterwards, to compare. The environment is the recorded
    scenario's unless ``scenario`` says otherwise. The archive is verified in full (and with ``trust``, its
    signatures) before the first row is used, and every row the loop reads is checked against what was
    verified.

    Parameters
    ----------
    out : path, optional
        Write the follower's motion and the targets to a .csv or .npz table.
    plot, pdf
        Write panels (e)-(h) as PNG (and PDF) into the folder ``plot``.
    on_step : callable, optional
        Called as ``on_step(steps done, steps in all)`` after each step.
    controller, controller_key, identity, max_misses
        The follower's controller side on a service, as in :func:`record`.
    memory_key
        With ``archive="encmc://HOST:PORT/NAME"``: the memory's public transport key. The archive is fetched
        into a private temporary folder and checked there as a file would be.
    truth
        The saving run's ground truth (the .npz ``record(truth=...)`` wrote, or the saving run's Trace): the
        follower's true contact torque is then judged against α_y times the saving run's (``tau_env_ratio``,
        ``tau_env_rms_error``); without it, against -α_y τ̂e_l, the leader's recorded estimate.
    follower : "encrypted" or "plaintext"
        "plaintext" is the paper's Remark 2: the plant side decrypts the archive's rows and runs the follower's
        controller unencrypted beside itself (no controller side, no ``controller=``), to show what
        encryption costs in replay.

    Returns
    -------
    Replay
        ``.metrics`` (as ``encmc replay --json``), ``.trace``, ``.archive``, ``.plot()``.

    Examples
    --------
    >>> import encmc_cli as encmc, tempfile, pathlib
    >>> folder, key = pathlib.Path(tempfile.mkdtemp()), encmc.generate_key()
    >>> _ = encmc.record(key, scenario="free", duration=1.0, out=folder / "c.h5")
    >>> rep = encmc.replay(folder / "c.h5", key)
    >>> rep.metrics["rms_reproduction_error"] < 0.01, rep.trace["theta_f"].shape
    (True, (50,))
    """
    if follower not in ("encrypted", "plaintext"):
        raise ParameterError(f"--follower {follower!r} is not encrypted or plaintext", "choose one of the two")
    if follower == "plaintext" and controller is not None:
        raise ParameterError("a plaintext follower runs its controller on the plant side, not on a service",
                             "leave out --controller, or replay with --follower encrypted")
    sk = _secret(key, passphrase)
    if out is not None:
        check_table_path(Path(out), "write the result to", "name it .csv or .npz")
        check_writable(Path(out), force, protect_keys=True, inputs=() if _is_memory(archive) else (Path(archive),))
    with _local(archive, memory_key, identity) as source:
        result = _replay(source, sk, scenario, overrides, out, force, realtime, sparse, plot, pdf, trust, on_step,
                         controller, controller_key, identity, max_misses, truth, follower == "plaintext")
    if _is_memory(archive):
        result.metrics["archive"] = _canonical(archive)
    return result


def _replay(source: Path, sk: SecretKey, scenario: str | None, overrides: dict[str, Any] | None,
            out: PathLike | None, force: bool, realtime: bool, sparse: bool, plot: PathLike | None, pdf: bool,
            trust: list[PathLike], on_step: Callable[[int, int], None] | None, controller: str | None,
            controller_key: PathLike | None, identity: PathLike | None, max_misses: int | None,
            truth: PathLike | Trace | None, plaintext: bool) -> Replay:
    if "duration" in (overrides or {}):
        raise ParameterError("replay runs for the archive's whole length; 'duration' cannot be set",
                             "leave out --set duration=...")
    with _open_trusted(source, trust) as opened, contextlib.ExitStack() as stack:
        # checked before any work: the figures of an arm of several joints are one per joint
        figure_path = _figure_target(plot, f"{source.stem}-loading", force, pdf,
                                     str(opened.session.get("joints", "yaw")).split(","))
        chosen = get_scenario(scenario or str(opened.session["scenario"]))
        # the arm the motion was recorded on (archives before version 4: the built-in one-axis arm)
        robot = {"robot.model": str(opened.session.get("robot", "builtin"))}
        if robot["robot.model"] == EXTERNAL_ROBOT and "robot.model" not in (overrides or {}):
            raise ParameterError(f"{source} was recorded on robots of one's own (record_session(robots=...))",
                                 "replay it on such a robot with encmc_cli.loops.loading.loading_steps("
                                 "robot=...), or give --set robot.model=...")
        if scenario is not None and "robot.model" not in (overrides or {}) \
                and chosen.robot.model != robot["robot.model"]:  # the archive's arm would silently win
            raise ParameterError(f"--scenario {scenario} is on the robot '{chosen.robot.model}', but {source} was "
                                 f"recorded on '{robot['robot.model']}'",
                                 "choose a scenario of that robot, or --set robot.model=... to replay on another")
        # the controller samples at the archive's Ts unless told otherwise (a different one is refused below)
        timing = {} if "controller.Ts" in (overrides or {}) else {"controller.Ts": _archive_ts(opened)}
        chosen = chosen.override({**robot, **timing, **(overrides or {})})
        chosen = chosen.override({"duration": opened.steps * chosen.Ts})
        _check_robot(opened, chosen)
        reference = _truth(truth, opened, sk)
        options = _loop_options(sparse, False, realtime, chosen.Ts, max_misses)
        clock = RealtimeClock(chosen.Ts) if realtime else None
        controllers = _controllers(stack, controller, controller_key, identity, sk, clock)
        result = replay_archive(chosen, sk, opened, on_step=_progress(on_step, opened.steps), options=options,
                                clock=clock, controllers=controllers, truth=reference, plaintext=plaintext)
    if out is not None:
        columns = {"theta_f": "theta_f", "tau_ext_f": "tau_hat_f", "target_theta": "target_theta",
                   "target_tau_ext": "target_tau"}  # file column -> trace signal
        # an arm of several joints: every joint's columns, named COLUMN.JOINT as the archive names its signals
        traces = {f".{joint}": result.joint_traces[joint] for joint in result.joints} or {"": result.trace}
        table = {"t": result.trace["t"]}
        units = {"t": result.trace.units["t"]}
        for suffix, tr in traces.items():
            for column, name in columns.items():
                table[column + suffix], units[column + suffix] = tr[name], tr.units[name]
        write_table(Path(out), table, units, force=force)
        result.metrics["result"] = str(out)
    _write_figures(result, figure_path, pdf, force)
    return result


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


def study_delay(scenarios: list[str] | tuple[str, ...] = ("free", "contact"), max_delay: float = 0.04,
                step: float = 0.0025, jitter: float = 0.0, loss: float = 0.0,
                overrides: dict[str, Any] | None = None, plot: PathLike | None = None, pdf: bool = False,
                force: bool = False, on_run: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """The delay study (:func:`encmc_cli.studies.delay_study`): tracking and force errors against the round-trip
    delay between the plant and controller sides, from 0 to ``max_delay`` in ``step``, and the delay margin per
    scenario; with ``plot``, the figure ``delay-study.png`` in that folder."""
    from encmc_cli import studies

    if not (0 < step <= max_delay <= 10.0):
        raise ParameterError(f"--step {step:g} and --max-delay {max_delay:g} s must satisfy 0 < step <= max-delay "
                             "<= 10", "e.g. --max-delay 0.04 --step 0.0025")
    if max_delay / step > MAX_STUDY_DELAYS:  # each delay is a whole run per scenario
        raise ParameterError(f"--max-delay {max_delay:g} s in steps of {step:g} s is {max_delay / step:.3g} delays, "
                             f"more than {MAX_STUDY_DELAYS}",
                             f"raise --step to {max_delay / MAX_STUDY_DELAYS:g} s or more")
    for name in scenarios:
        get_scenario(name)
    figure = _figure_target(plot, "delay-study", force, pdf)
    delays = np.round(np.arange(0.0, max_delay + step / 2, step), 9)
    result = studies.delay_study(scenarios, delays, jitter, loss, overrides, on_run=on_run)
    if figure is not None:
        from encmc_cli import plots

        result["figures"] = [str(p) for p in plots.save(studies.delay_figure(result), figure, pdf, force)]
    return result


def study_quantization(bits: list[int] | tuple[int, ...] = (128, 2048),
                       scenarios: list[str] | tuple[str, ...] = ("free", "contact"),
                       exponents: list[int] | tuple[int, ...] = (2, 3, 4, 5, 6, 7, 8, 10, 12, 16, 20, 24, 30),
                       duration: float | None = None, plot: PathLike | None = None, pdf: bool = False,
                       force: bool = False, on_run: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """The quantization study (:func:`encmc_cli.studies.quantization_study`): γ_ξ and γ_Φ each over 10^exponents
    at each key size (keys made for the study and discarded), the deviation from the plaintext run, its bound,
    stability and refusal; with ``plot``, the figure ``quantization-study.png`` in that folder."""
    from encmc_cli import studies

    for b in bits:
        check_bits(b)
    for name in scenarios:
        get_scenario(name)
    gains = scenario_parameter("gains.xi")
    for e in exponents:  # 10.0**400 would overflow; 10^e must be a gain the scenario takes
        if not (isinstance(e, int) and -300 <= e <= 300 and gains.low < 10.0**e <= gains.high):
            raise ParameterError(f"--exponent {e}: the gain 10^{e} is outside {gains.range_text()}",
                                 f"choose exponents up to {math.floor(math.log10(gains.high))}")
    figure = _figure_target(plot, "quantization-study", force, pdf)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", WeakKeyWarning)  # a study's 128-bit key protects nothing and is thrown away
        keys = {b: generate_key(b) for b in bits}
    result = studies.quantization_study(keys, scenarios, exponents, duration=duration, on_run=on_run)
    if figure is not None:
        from encmc_cli import plots

        result["figures"] = [str(p) for p in plots.save(studies.quantization_figure(result), figure, pdf, force)]
    return result


def export(archive: PathLike, key: KeyLike, out: PathLike, force: bool = False,
           passphrase: Passphrase = None, trust: list[PathLike] = (), memory_key: PathLike | None = None,
           identity: PathLike | None = None) -> dict[str, Any]:
    """Decrypt an archive with the secret key to .csv or .npz (t, theta, tau_ext in SI units); the plant side's
    privilege. The archive is verified (content, and with ``trust`` its signatures) before a row is decrypted.
    Returns what was written (path, steps, columns, units).

    Examples
    --------
    >>> import encmc_cli as encmc, tempfile, pathlib
    >>> folder, key = pathlib.Path(tempfile.mkdtemp()), encmc.generate_key()
    >>> _ = encmc.record(key, scenario="free", duration=0.1, out=folder / "c.h5")
    >>> encmc.export(folder / "c.h5", key, folder / "c.csv")["columns"]
    ['t', 'theta', 'tau_ext']
    """
    out = Path(out)
    check_table_path(out, "export to", "name the output .csv or .npz")
    check_writable(out, force, protect_keys=True, inputs=() if _is_memory(archive) else (Path(archive),))
    sk = _secret(key, passphrase)
    with _local(archive, memory_key, identity) as local, _open_trusted(local, trust) as opened:
        data = decrypt_signals(opened, sk)
        units = {"t": "s", **{name: spec.unit for name, spec in opened.signals.items()}}
        write_table(out, data, units, force)
        return {"path": str(out), "steps": opened.steps, "columns": list(data), "units": units}


def inspect(archive: PathLike, verify: bool = False, trust: list[PathLike] = (), memory_key: PathLike | None = None,
            identity: PathLike | None = None) -> tuple[dict[str, Any], EncmcError | None]:
    """Every check of an archive, keyless, without raising: (the report ``encmc inspect --json`` prints, the
    first failure or None). ``verify`` checks the edit history's chain and signatures against ``trust``.

    Examples
    --------
    >>> import encmc_cli as encmc, tempfile, pathlib
    >>> out = pathlib.Path(tempfile.mkdtemp()) / "c.h5"
    >>> _ = encmc.record(encmc.generate_key(), scenario="free", duration=0.1, out=out)
    >>> report, failure = encmc.inspect(out, verify=True)
    >>> failure is None, report["provenance"][0]["operation"]
    (True, 'record')
    """
    trusted = [load_trusted(Path(path)) for path in trust]
    verify = verify or bool(trusted)  # a trusted key is only asked for to be checked
    with _local(archive, memory_key, identity) as local:
        report, failure = _inspect(local, verify, trusted)
        if failure is not None:
            failure = _named(failure, local, archive)
    if _is_memory(archive) and report.get("path") is not None:
        report["path"] = _canonical(archive)
    return report, failure


def _inspect(archive: Path, verify: bool, trusted: list[str]) -> tuple[dict[str, Any], EncmcError | None]:
    opened, checks, failure = inspect_archive(archive)
    if opened is None:
        return {"path": None, "checks": [{"name": c.name, "ok": c.ok, "detail": c.detail} for c in checks]}, failure
    try:
        report = opened.report()
        if failure is None and not all(check["ok"] for check in report["checks"]):
            raise ArchiveError(f"{archive} is damaged: its metadata cannot be read", "restore the archive from a copy")
        if verify and failure is None:
            entries = opened.provenance(trusted)
            report["provenance"] = [dataclasses.asdict(e) for e in entries]
            failure = opened.history_failure(entries, trusted_required=bool(trusted))
        return report, failure
    finally:
        opened.close()


def selfcheck(key: KeyLike, trials: int = 20, passphrase: Passphrase = None) -> dict[str, Any]:
    """Check a key and this installation end to end (Enc/Dec, ⊗, Dec+ on random data; the C arithmetic against
    the reference path); ``"ok"`` says whether all agreed.

    Examples
    --------
    >>> import encmc_cli as encmc
    >>> encmc.selfcheck(encmc.generate_key(), trials=2)["ok"]
    True
    """
    from encmc_cli.checks import run_selfcheck

    if isinstance(trials, bool) or not isinstance(trials, int) or not 1 <= trials <= 10000:
        raise ParameterError(f"--trials {trials} is out of range", "choose 1 to 10000")
    return run_selfcheck(_secret(key, passphrase), trials)
