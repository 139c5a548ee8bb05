"""The memory's keyless edits: spatial scaling by Enc(α) (paper sec. 3.1, on a file or on a memory service),
retiming, cutting and concatenation."""

from __future__ import annotations

import contextlib
import os
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

from encmc_cli.api.keys import signer
from encmc_cli.api.options import EditOptions, PathLike, Remote, trust_parts
from encmc_cli.api.running import check_memory_output_name, check_new_archive
from encmc_cli.errors import ArchiveError, EncmcError, EncmcWarning, ParameterError
from encmc_cli.memory import edits
from encmc_cli.memory.provenance import Signer, load_trusted
from encmc_cli.memory.reader import Archive, open_trusted
from encmc_cli.memory.retime import DEFAULT_GAIN_WEIGHT, retime_archive
from encmc_cli.memory.splice import concat_archives, cut_archive, cut_steps
from encmc_cli.net.addresses import is_memory, memory_client
from encmc_cli.net.protocol import VERSION
from encmc_cli.results import Edit, Scaling

__all__ = ["Alpha", "scale", "retime", "cut", "concat"]

#: α as the API takes it: one factor for both signals, (α_x, α_y), "AX,AY", per joint {joint: (α_x, α_y)}, or
#: "JOINT=AX,AY;JOINT=AX,AY".
Alpha = tuple[float, float] | float | str | dict[str, tuple[float, float]]


def scale(archive: PathLike, alpha: Alpha, out: PathLike | None = None, in_place: bool = False,
          gain: float = edits.DEFAULT_GAIN_ALPHA, alpha_bound: float | None = None,
          edit: EditOptions = EditOptions(), remote: Remote = Remote(), public_key: PathLike | None = None) -> Scaling:
    """Scale an archive's motion without any key: Enc(θ_l) ⊗ Enc(α_x), Enc(τ̂e_l) ⊗ Enc(α_y) (paper sec. 3.1).

    Only the public key inside the archive is used; Enc(α) is stored in the edit history, never α. Refused:
    α = 0, non-finite α, an α whose magnitude exceeds the declared ``alpha_bound`` (default 10, stored instead
    of α), and any gain that would overflow the plaintext space once replay multiplies in Enc(Φ).

    Parameters
    ----------
    archive : str or path
        The archive file, or ``encmc://HOST:PORT/NAME`` on a memory service (which then scales it itself).
    alpha : (float, float), float, "AX,AY", {joint: (float, float)} or "JOINT=AX,AY;JOINT=AX,AY"
        Factors for θ_l and τ̂e_l (one number scales both), of every joint; or per joint of an arm of several
        (a joint not named keeps α = 1, 1).
    out : str or path, optional
        The scaled archive (on a memory: ``encmc://`` on the same one); exactly one of ``out`` and ``in_place``.
    in_place : bool
        Replace ``archive`` atomically.
    gain : float
        γ_α, the encoding gain of α.
    alpha_bound : float, optional
        The declared bound on the magnitude of α [default 10].
    edit : EditOptions
        ``force``, ``sign_key``, ``trust`` and ``on_block(done, total)``.
    remote : Remote
        With a memory address: the memory's public transport key and this client's identity.
    public_key : str or path, optional
        A packed (lattice) archive's public key file ``PREFIX.pub``, with its evaluation keys (an ElGamal
        archive holds its own public key).

    Returns
    -------
    Scaling
        ``.metrics`` (as ``encmc scale --json``), ``.archive`` (the scaled one), ``.plot()``; no trace.

    Examples
    --------
    >>> import encmc_cli as encmc, tempfile, pathlib
    >>> folder = pathlib.Path(tempfile.mkdtemp())
    >>> _ = encmc.record(encmc.generate_key(), encmc.build_scenario("free", duration=0.1), out=folder / "c.h5")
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
        raise ParameterError("give exactly one of «out» FILE and «in_place»", "e.g. «out» scaled.h5")
    if is_memory(archive) or is_memory(out):
        return _scale_on_memory(archive, factors, out, in_place, gain, alpha_bound, edit, remote)
    if _packed([archive]):
        return _scale_packed(archive, factors, out, in_place, alpha_bound, edit, public_key)
    _no_key(public_key)
    source = Path(archive)
    target = source if in_place else Path(out)
    sign = signer(edit.sign_key)
    keys, pin = trust_parts(edit.trust)
    if sign is not None and not keys:
        warnings.warn("«sign_key» without «trust»: the edit is signed, but the source it was made from was not "
                      "verified against a trusted key", EncmcWarning, stacklevel=2)
    if not in_place:
        if target.resolve() == source.resolve():
            raise ParameterError("«out» names the source archive", "use «in_place» to replace it")
        check_new_archive(target, edit.force)
    metrics = edits.scale_file(source, factors, target, in_place, gain=gain, alpha_bound=alpha_bound,
                               force=edit.force, sign=sign, trusted=[load_trusted(Path(t)) for t in keys],
                               on_block=edit.on_block, pin=pin)
    metrics["alpha"] = _applied(factors)
    return Scaling(_with_archive(metrics), target, None, f"scaled {source.name} by α = {factors}")


def _applied(factors: tuple[float, float] | dict[str, tuple[float, float]]) -> list[float] | dict[str, list[float]]:
    """The α an edit applied, as its result says it to the user who gave it (never stored: the archive holds
    Enc(α) only): one [α_x, α_y] for every joint, or one per joint named (the others keep [1, 1])."""
    if isinstance(factors, dict):
        return {joint: [float(ax), float(ay)] for joint, (ax, ay) in factors.items()}
    return [float(factors[0]), float(factors[1])]


def _packed(sources: list[PathLike]) -> bool:
    """Whether an edit's sources are packed (lattice) archives: the first one decides, and a mix is refused by the
    packed reader in its own words."""
    from encmc_cli.memory.packed import is_packed

    return not any(is_memory(p) for p in sources) and is_packed(sources[0])


def _no_key(public_key: PathLike | None) -> None:
    if public_key is not None:
        raise ParameterError("«public_key» is for lattice archives: an ElGamal archive holds its own public key",
                             "leave out «public_key»")


def _scale_packed(archive: PathLike, factors: tuple[float, float] | dict[str, tuple[float, float]],
                  out: PathLike | None, in_place: bool, alpha_bound: float | None, edit: EditOptions,
                  public_key: PathLike | None) -> Scaling:
    """``scale`` of a packed archive: α_x on every θ_l, α_y on every τ̂e_l (or per joint), one level."""
    from encmc_cli.api.lattice import packed_edit
    from encmc_cli.memory.packed_edits import scale_packed

    pairs = list(factors.values()) if isinstance(factors, dict) else [factors]
    bound = edits.check_factors([a for pair in pairs for a in pair], edits.DEFAULT_GAIN_ALPHA, alpha_bound)

    def run(opened: list[Any], public: Any, target: Path, sign: Signer | None,
            like: os.stat_result | None) -> dict[str, Any]:
        joints = list(dict.fromkeys(spec.joint for spec in opened[0].signals.values()))
        per_joint = factors if isinstance(factors, dict) else {joint: factors for joint in joints}
        started = time.perf_counter()
        result = scale_packed(opened[0], public, per_joint, bound, target, force=edit.force or in_place, sign=sign,
                              like=like)
        return {**result, "seconds": time.perf_counter() - started, "Ts": float(opened[0].session["Ts"]),
                "source": str(archive), "alpha": _applied(factors), "alpha_bound": bound, "scheme": "ckks"}

    done = packed_edit([archive], None if in_place else out, public_key, edit, "scaling", run)
    return Scaling(done.metrics, done.archive, None, f"scaled {Path(archive).name} by α = {factors}")


def _scale_on_memory(archive: PathLike, factors: tuple[float, float] | dict[str, tuple[float, float]],
                     out: PathLike | None, in_place: bool, gain: float, alpha_bound: float | None, edit: EditOptions,
                     remote: Remote) -> Scaling:
    """``scale`` run by the memory service that holds ``archive`` (the result stays there too). α stays here: this
    client asks for the archive's public key and signals, encrypts α under that key with fresh randomness, and
    sends only Enc(α)."""
    from encmc_cli.net.memory_client import MemoryAddress
    from encmc_cli.net.transport import resolve

    if not is_memory(archive) or (out is not None and not is_memory(out)):
        raise ParameterError("scale reads and writes on one side: both files, or both on one memory",
                             "give «out» encmc://HOST:PORT/NAME on the source's memory (a memory's archive is scaled "
                             "there; encmc has no command that copies archives between a memory and files)")
    source = MemoryAddress.parse(archive)
    target = MemoryAddress.parse(out) if out is not None else source
    if target.port != source.port or (target.host != source.host
                                      and not set(resolve(target.host)) & set(resolve(source.host))):
        raise ParameterError("«out» names another memory than the source's", "scale on the memory that holds it")
    if edit.sign_key is not None or any(trust_parts(edit.trust)):
        raise ParameterError("«sign_key», «trust» and «pin» are not supported by a scale on a memory service yet",
                             "scale a local file for a signed edit")
    if target.name == source.name and not in_place:
        raise ParameterError("«out» names the source archive", "use «in_place» to replace it")
    if out is not None:
        check_memory_output_name(out)
    # α's own checks before any connection: a usage error is ours, whatever the memory holds
    pairs = list(factors.values()) if isinstance(factors, dict) else [factors]
    edits.check_factors([a for pair in pairs for a in pair], gain, alpha_bound)
    with contextlib.ExitStack() as stack:
        _, client = memory_client(stack, archive, remote.memory_key, remote.identity)
        public_key, signals = client.describe(source.name)
        encrypted = edits.encrypt_alpha(public_key, signals, factors, gain, alpha_bound, archive)
        metrics = client.scale(source.name, encrypted, None if in_place else target.name, in_place, edit.force)
    signals = metrics.get("signals")
    if not (isinstance(metrics.get("steps"), int) and isinstance(signals, dict) and all(
            isinstance(v, dict) and {"gain", "headroom_after_controller_bits"} <= set(v) for v in signals.values())
            and all(isinstance(metrics.get(k), (int, float)) for k in ("alpha_bound", "seconds"))):
        raise EncmcError("the memory's report of the scaling is malformed", "check the service's version")
    metrics["path"] = str(target)
    metrics["source"] = str(source)
    metrics["alpha"] = _applied(factors)  # said by the client that gave it: the memory's reply does not carry α
    return Scaling(_with_archive(metrics), Path(target.name), None,
                   f"scaled {source.name} by α = {factors} on {source.host}")


def _edit(sources: list[PathLike], out: PathLike, edit: EditOptions, what: str,
          run: Callable[[list[Archive], Path, Signer | None], dict[str, Any]]) -> Edit:
    """The common frame of the keyless edits in time: files only, sources opened (and with ``trust`` verified),
    the output checked before any work, the edit signed where asked."""
    if any(is_memory(p) for p in [*sources, out]):
        raise ParameterError(f"{what} on a memory service is not supported by protocol version {VERSION}",
                             "run the edit on the archive's file where the memory keeps it (encmc has no command "
                             "that copies an archive off a memory)")
    paths = [Path(p) for p in sources]
    target = Path(out)
    sign = signer(edit.sign_key)
    keys, pin = trust_parts(edit.trust)
    if sign is not None and not keys:
        warnings.warn("«sign_key» without «trust»: the edit is signed, but the source it was made from was not "
                      "verified against a trusted key", EncmcWarning, stacklevel=3)
    for path in paths:
        if target.exists() and path.exists() and os.path.samefile(target, path):
            raise ParameterError("«out» names a source archive", "write the edit to a new file")
    check_new_archive(target, edit.force)
    trusted = [load_trusted(Path(t)) for t in keys]
    if pin is not None and len(paths) > 1:
        raise ParameterError("«pin» names one archive's version, and this edit reads several",
                             "check each source's version with encmc inspect, or pin them one at a time")
    with contextlib.ExitStack() as stack:
        opened = [stack.enter_context(open_trusted(p, trusted, content=True, pin=pin)) for p in paths]
        for archive in opened:
            unknown = archive.unknown_content()
            if unknown:
                raise ArchiveError(f"{archive.path} holds content encmc does not know ({unknown[0]}), which the "
                                   f"{what} would not keep", "remove it, or keep it in another file; nothing was "
                                   "written")
        started = time.perf_counter()
        metrics = run(opened, target, sign)
        metrics["Ts"] = float(opened[0].session["Ts"])
    metrics["seconds"] = time.perf_counter() - started
    return Edit(_with_archive(metrics), target, None, f"{what} of {', '.join(p.name for p in paths)}")


def _with_archive(metrics: dict[str, Any]) -> dict[str, Any]:
    """An edit's result names its output ``archive``, as record's does; ``path``, its name before 0.5, stays
    beside it for one version."""
    metrics["archive"] = metrics["path"]
    return metrics


def retime(archive: PathLike, factor: float, out: PathLike, gain: float = DEFAULT_GAIN_WEIGHT,
           edit: EditOptions = EditOptions(), public_key: PathLike | None = None) -> Edit:
    """Retime an archive's motion by β = ``factor`` without any key and without FHE (beyond the paper's Remark 1).

    β = 2 plays it twice as slowly, 0.5 twice as fast. Each output step stores, per signal, Enc(x_k) ⊗ Enc(1 -
    λ) and Enc(x_k+1) ⊗ Enc(λ); Dec+ on the plant side sums the pair into the linear interpolation (derivation
    in :mod:`encmc_cli.memory.retime`).

    Parameters
    ----------
    archive : str or path
        The archive file.
    factor : float
        β, the new duration over the old.
    out : str or path
        The retimed archive.
    gain : float
        γ_λ, the encoding gain of the weights.
    edit : EditOptions
        ``force``, ``sign_key``, ``trust`` and ``on_block(done, total)``.
    public_key : str or path, optional
        A packed (lattice) archive's public key file ``PREFIX.pub``: its retiming is one linear map over its slots
        (:mod:`encmc_cli.memory.packed_maps`), one level, and retimes again as long as levels are left.

    Returns
    -------
    Edit
        ``.metrics`` (as ``encmc retime --json``) and ``.archive``.

    Examples
    --------
    >>> import encmc_cli as encmc, tempfile, pathlib
    >>> folder = pathlib.Path(tempfile.mkdtemp())
    >>> _ = encmc.record(encmc.generate_key(), encmc.build_scenario("free", duration=0.2), out=folder / "c.h5")
    >>> encmc.retime(folder / "c.h5", 2, out=folder / "slow.h5").metrics["steps"]
    19
    """
    if _packed([archive]):
        from encmc_cli.api.lattice import packed_edit
        from encmc_cli.memory.packed_maps import retime_packed

        return packed_edit([archive], out, public_key, edit, "retiming",
                           lambda opened, public, target, sign, _like: retime_packed(
                               opened[0], float(factor), public, target, force=edit.force, sign=sign))
    _no_key(public_key)
    return _edit([archive], out, edit, "retiming",
                 lambda opened, target, sign: retime_archive(opened[0], float(factor), target, gain=gain,
                                                             force=edit.force, sign=sign, on_block=edit.on_block))


def cut(archive: PathLike, start: float, end: float | None, out: PathLike, edit: EditOptions = EditOptions(),
        public_key: PathLike | None = None) -> Edit:
    """The part [start, end) seconds of an archive, keyless: an index operation.

    Parameters
    ----------
    archive : str or path
        The archive file.
    start : float
        The first second kept.
    end : float or None
        The second the part ends before (None: the archive's end).
    out : str or path
        The part's archive.
    edit : EditOptions
        ``force``, ``sign_key``, ``trust`` and ``on_block(done, total)``.
    public_key : str or path, optional
        A packed (lattice) archive's public key file ``PREFIX.pub``: its cut moves slots and masks the rest
        (:mod:`encmc_cli.memory.packed_maps`), one level.

    Returns
    -------
    Edit
        ``.metrics`` (as ``encmc cut --json``) and ``.archive``.
    """
    if _packed([archive]):
        from encmc_cli.api.lattice import packed_edit
        from encmc_cli.memory.packed_maps import cut_packed

        def run(opened: list[Any], public: Any, target: Path, sign: Signer | None, _like: None) -> dict[str, Any]:
            first, last = cut_steps(opened[0], float(start), None if end is None else float(end))
            return cut_packed(opened[0], first, last, public, target, force=edit.force, sign=sign)
        return packed_edit([archive], out, public_key, edit, "cut", run)
    _no_key(public_key)
    return _edit([archive], out, edit, "cut",
                 lambda opened, target, sign: cut_archive(opened[0], float(start), None if end is None
                                                          else float(end), target, force=edit.force, sign=sign,
                                                          on_block=edit.on_block))


def concat(archives: list[PathLike], out: PathLike, edit: EditOptions = EditOptions(),
           public_key: PathLike | None = None) -> Edit:
    """Archives of one key, one Ts and identical signal declarations one after another, keyless: an index
    operation; refused with one line otherwise.

    Parameters
    ----------
    archives : list of paths
        The archive files, in order.
    out : str or path
        The joined archive.
    edit : EditOptions
        ``force``, ``sign_key``, ``trust`` and ``on_block(done, total)``.
    public_key : str or path, optional
        Packed (lattice) archives' public key file ``PREFIX.pub``: their concatenation moves slots
        (:mod:`encmc_cli.memory.packed_maps`), one level.

    Returns
    -------
    Edit
        ``.metrics`` (as ``encmc concat --json``) and ``.archive``.
    """
    if archives and _packed(list(archives)):
        from encmc_cli.api.lattice import packed_edit
        from encmc_cli.memory.packed_maps import concat_packed

        return packed_edit(list(archives), out, public_key, edit, "concatenation",
                           lambda opened, public, target, sign, _like: concat_packed(
                               opened, public, target, force=edit.force, sign=sign))
    _no_key(public_key)
    return _edit(list(archives), out, edit, "concatenation",
                 lambda opened, target, sign: concat_archives(opened, target, force=edit.force, sign=sign,
                                                              on_block=edit.on_block))
