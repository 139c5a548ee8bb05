"""Archives as the memory holds them: opened and checked without a key, inspected, listed on a memory
service, and exported (decrypted: the plant side's privilege)."""

from __future__ import annotations

import contextlib
import dataclasses
from pathlib import Path
from typing import Any

from encmc_cli.api.keys import KeyLike, secret_key
from encmc_cli.api.options import Outputs, PathLike, Remote, Trust, trust_parts
from encmc_cli.errors import ArchiveError, EncmcError
from encmc_cli.infra.atomic import check_writable
from encmc_cli.memory.export import export_format, write_table
from encmc_cli.memory.joint_states import TOPIC, write_joint_states
from encmc_cli.memory.provenance import history_failure, load_trusted
from encmc_cli.memory.reader import Archive, inspect_archive
from encmc_cli.memory.reader import open_archive as _open_archive
from encmc_cli.memory.reader import open_trusted as _open_trusted
from encmc_cli.memory.report import archive_report
from encmc_cli.net.addresses import canonical, is_memory, local_copy, memory_client, named
from encmc_cli.roles.plant import decrypt_signals

__all__ = ["open_archive", "open_trusted", "inspect", "export", "list_archives"]


def open_archive(path: PathLike, verify: bool = True, content: bool = True) -> Archive:
    """Open an archive, keyless, and run its checks; use it as a context manager, or call ``close()``.

    Parameters
    ----------
    path : str or path
        The archive file.
    verify : bool
        Run the checks (an :class:`~encmc_cli.errors.ArchiveError` names the file and what is wrong).
    content : bool
        Check the data too (False: each block is checked as it is read).

    Returns
    -------
    Archive
        Its metadata, checks and history; its rows as they are read.

    Examples
    --------
    >>> import encmc_cli as encmc, tempfile, pathlib
    >>> out = pathlib.Path(tempfile.mkdtemp()) / "c.h5"
    >>> _ = encmc.record(encmc.generate_key(), encmc.build_scenario("free", duration=0.1), out=out)
    >>> with encmc.open_archive(out) as archive:
    ...     archive.steps, archive.checks[-1].name
    (5, 'content digest')
    """
    return _open_archive(path, verify=verify, content=content)


def open_trusted(path: PathLike, trust: list[PathLike] | tuple[PathLike, ...] = (), content: bool = True,
                 locking: bool = True, pin: str | None = None) -> Archive:
    """Open and verify an archive before any work (see :func:`encmc_cli.memory.reader.open_trusted`), trusting
    the signers' key files ``trust``.

    Parameters
    ----------
    path : str or path
        The archive file.
    trust : list of paths
        Signers' public key files (``encmc signkey``): the history's signatures must be theirs.
    content : bool
        Verify the data too.
    locking : bool
        Hold a shared lock on the file while it is open.
    pin : str, optional
        The version required (:attr:`Archive.version`, which ``inspect`` prints): any other version, or another
        archive, is refused, signed or not.

    Returns
    -------
    Archive
        The verified archive, its rows read pinned to what was verified.
    """
    return _open_trusted(path, [load_trusted(Path(t)) for t in trust], content, locking, pin)


def inspect(archive: PathLike, verify: bool = False, trust: list[PathLike] | tuple[PathLike, ...] = (),
            remote: Remote = Remote()) -> tuple[dict[str, Any], EncmcError | None]:
    """Every check of an archive, keyless, without raising.

    Parameters
    ----------
    archive : str or path
        The archive file, or ``encmc://HOST:PORT/NAME`` on a memory service.
    verify : bool
        Also check the edit history's chain and signatures.
    trust : list of paths
        Signers' public key files the signatures must be of (implies ``verify``).
    remote : Remote
        With a memory address: the memory's key and this client's identity.

    Returns
    -------
    (dict, EncmcError or None)
        The report ``encmc inspect --json`` prints, and the first failure or None.

    Examples
    --------
    >>> import encmc_cli as encmc, tempfile, pathlib
    >>> out = pathlib.Path(tempfile.mkdtemp()) / "c.h5"
    >>> _ = encmc.record(encmc.generate_key(), encmc.build_scenario("free", duration=0.1), out=out)
    >>> report, failure = encmc.inspect(out, verify=True)
    >>> failure is None, report["provenance"][0]["operation"]
    (True, 'record')
    """
    trusted = [load_trusted(Path(path)) for path in trust]
    verify = verify or bool(trusted)  # a trusted key is only asked for to be checked
    with local_copy(archive, remote.memory_key, remote.identity) as local:
        report, failure = _inspect(local, verify, trusted)
        if failure is not None:
            failure = named(failure, local, archive)
    if is_memory(archive) and report.get("path") is not None:
        report["path"] = canonical(archive)
    return report, failure


def _inspect(archive: Path, verify: bool, trusted: list[str]) -> tuple[dict[str, Any], EncmcError | None]:
    from encmc_cli.memory.packed import is_packed, open_packed_archive, packed_report

    if is_packed(archive):  # the lattice scheme's (memory/packed.py): its own checks and report
        try:
            with open_packed_archive(archive) as packed:
                report, failure = packed_report(packed), None
                if verify:
                    entries = packed.provenance(trusted)
                    report["provenance"] = [dataclasses.asdict(e) for e in entries]
                    failure = history_failure(packed.path, entries, trusted_required=bool(trusted))
                return report, failure
        except ArchiveError as exc:
            return {"path": str(archive), "checks": [{"name": "packed", "ok": False, "detail": exc.what}]}, exc
    opened, checks, failure = inspect_archive(archive)
    if opened is None:
        return {"path": None, "checks": [{"name": c.name, "ok": c.ok, "detail": c.detail} for c in checks]}, failure
    try:
        report = archive_report(opened)
        if failure is None and not all(check["ok"] for check in report["checks"]):
            raise ArchiveError(f"{archive} is damaged: its metadata cannot be read", "restore the archive from a copy")
        if failure is None:  # the history's bytes are read only once the storage check has passed
            report["version"], report["recording"] = opened.version, opened.recording
        if verify and failure is None:
            entries = opened.provenance(trusted)
            report["provenance"] = [dataclasses.asdict(e) for e in entries]
            failure = history_failure(opened.path, entries, trusted_required=bool(trusted))
        return report, failure
    finally:
        opened.close()


def export(archive: PathLike, key: KeyLike, out: PathLike | Outputs,
           trust: Trust | list[PathLike] | tuple[PathLike, ...] = (), remote: Remote = Remote(),
           file_format: str | None = None) -> dict[str, Any]:
    """Decrypt an archive with the secret key to a table (.csv or .npz: t, theta, tau_ext in SI units) or to ROS 2
    joint states (.mcap: one ``sensor_msgs/msg/JointState`` per step, :mod:`encmc_cli.memory.joint_states`); the
    plant side's privilege. The archive is verified (content, and with ``trust`` its signatures) before a row is
    decrypted; the output is written atomically, mode 0600.

    Parameters
    ----------
    archive : str or path
        The archive file, or ``encmc://HOST:PORT/NAME`` on a memory service.
    key : SecretKey, path or KeyFile
        The secret key of the archive's public key.
    out : str, path or Outputs
        The file to write (.csv, .npz or .mcap); an :class:`Outputs` with ``force`` overwrites one.
    trust : list of paths, or Trust
        Signers' public key files the history's signatures must be of; a :class:`Trust` can also pin the
        version (the digest ``inspect`` prints), refusing any other.
    remote : Remote
        With a memory address: the memory's key and this client's identity.
    file_format : str, optional
        ``"csv"``, ``"npz"`` or ``"mcap"``; ``out``'s suffix must name the same (default: the one it names).

    Returns
    -------
    dict
        What was written: path, format, steps, columns, units (and for .mcap: topic, messages, joints).

    Examples
    --------
    >>> import encmc_cli as encmc, tempfile, pathlib
    >>> folder, key = pathlib.Path(tempfile.mkdtemp()), encmc.generate_key()
    >>> _ = encmc.record(key, encmc.build_scenario("free", duration=0.1), out=folder / "c.h5")
    >>> encmc.export(folder / "c.h5", key, folder / "c.csv")["columns"]
    ['t', 'theta', 'tau_ext']
    """
    outputs = out if isinstance(out, Outputs) else Outputs(out)
    target = Path(outputs.path)
    kind = export_format(target, file_format)
    check_writable(target, outputs.force, protect_keys=True, inputs=() if is_memory(archive) else (Path(archive),))
    sk = secret_key(key, lattice=True)
    keys, pin = trust_parts(trust)
    with local_copy(archive, remote.memory_key, remote.identity) as local, _opened_for_export(local, sk, keys, pin) \
            as opened:
        data = decrypt_signals(opened, sk) if getattr(sk, "scheme", None) != "ckks" else \
            _decrypt_packed(opened, sk)
        units = {"t": "s", **{name: spec.unit for name, spec in opened.signals.items()}}
        result = {"path": str(target), "format": kind, "steps": opened.steps, "columns": list(data), "units": units}
        if kind != "mcap":
            write_table(target, data, units, outputs.force)
            return result
        joints = list(dict.fromkeys(spec.joint for spec in sorted(opened.signals.values(), key=lambda s: s.index)))
        about = {"source": Path(str(archive)).name, "format_version": str(opened.format_version),
                 "Ts": repr(float(opened.session["Ts"])), "steps": str(opened.steps), "joints": ",".join(joints),
                 "units": "position rad, effort N m (the leader's θ and τ̂e, after the archive's edits)"}
        messages = write_joint_states(target, data, joints, about, outputs.force)
        return {**result, "topic": TOPIC, "messages": messages, "joints": joints}


def _opened_for_export(local: Path, sk: Any, keys: list[str], pin: str | None) -> Any:
    """The archive to decrypt, trusted as ``keys`` and ``pin`` ask: ElGamal's; or, with a lattice key, a packed
    one."""
    if getattr(sk, "scheme", None) != "ckks":
        return open_trusted(local, keys, pin=pin)
    from encmc_cli.api.lattice import open_packed

    return open_packed(local, keys, pin)


def _decrypt_packed(opened: Any, sk: Any) -> dict[str, Any]:
    from encmc_cli.roles.lattice_plant import decrypt_packed_signals

    return decrypt_packed_signals(opened, sk)


def list_archives(memory: str, remote: Remote = Remote()) -> list[dict[str, Any]]:
    """What a memory service holds (``encmc list``).

    Parameters
    ----------
    memory : str
        The memory's address, ``encmc://HOST:PORT``.
    remote : Remote
        The memory's public transport key and this client's identity.

    Returns
    -------
    list of dict
        Name, scheme ("elgamal" or "ckks"), steps, Ts, size, complete and owner for each archive.
    """
    with contextlib.ExitStack() as stack:
        _, client = memory_client(stack, memory, remote.memory_key, remote.identity, need_name=False)
        return client.list()
