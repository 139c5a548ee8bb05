"""The lattice scheme's keyless edits of packed archives, with the public key file and its evaluation keys, never a
secret key: blend and smooth (:mod:`encmc_cli.memory.packed_edits`), and what ``scale``, ``retime``, ``cut`` and
``concat`` do when their archive is packed (:mod:`encmc_cli.memory.packed_maps`); every one signed and its sources
verified as ElGamal's edits are (:class:`~encmc_cli.api.options.EditOptions`)."""

from __future__ import annotations

import contextlib
import os
import time
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import Any

from encmc_cli.api.keys import signer
from encmc_cli.api.options import EditOptions, PathLike, trust_parts
from encmc_cli.errors import EncmcWarning, ParameterError
from encmc_cli.infra.inplace import locked_for_edit
from encmc_cli.results import Edit

__all__ = ["blend", "smooth"]


def _public(key: PathLike) -> Any:
    from encmc_cli.crypto.keyfiles import resolve_key_file
    from encmc_cli.crypto.lattice.publicfile import load_lattice_public_key

    return load_lattice_public_key(resolve_key_file(key, ".pub"))


def blend(first: PathLike, second: PathLike, weight: float, public_key: PathLike, out: PathLike,
          edit: EditOptions = EditOptions()) -> Edit:
    """(1 − w)·A + w·B of two packed archives of one key, Ts and length, keyless (one of their products).

    Parameters
    ----------
    first : str or path
        Archive A.
    second : str or path
        Archive B.
    weight : float
        w, public.
    public_key : str or path
        The lattice public key file (``PREFIX.pub``, with its evaluation keys), the archives' own.
    out : str or path
        The blended archive.
    edit : EditOptions
        ``force``, ``sign_key`` and ``trust`` (each source verified against it).

    Returns
    -------
    Edit
        ``.metrics`` (as ``encmc blend --json``: ``path``, ``steps``, ``content_digest``, ...) and ``.archive``.
    """
    from encmc_cli.memory.packed_edits import blend as blend_archives

    return packed_edit([first, second], out, public_key, edit, "blend",
                       lambda opened, public, target, sign, _like: blend_archives(
                           opened[0], opened[1], float(weight), public, target, force=edit.force, sign=sign))


def smooth(archive: PathLike, taps: list[float], public_key: PathLike, out: PathLike,
           edit: EditOptions = EditOptions()) -> Edit:
    """An FIR filter over time of a packed archive, keyless (one of its products): NumPy's
    ``np.convolve(x, taps, mode="same")`` of each signal.

    Parameters
    ----------
    archive : str or path
        The archive.
    taps : list of float
        An odd number of taps (at most 17), centred on the step.
    public_key : str or path
        The lattice public key file (``PREFIX.pub``, with its evaluation keys), the archive's own.
    out : str or path
        The smoothed archive.
    edit : EditOptions
        ``force``, ``sign_key`` and ``trust`` (the source verified against it).

    Returns
    -------
    Edit
        ``.metrics`` (as ``encmc smooth --json``: ``path``, ``steps``, ``content_digest``, ...) and ``.archive``.
    """
    from encmc_cli.memory.packed_edits import smooth as smooth_archive

    return packed_edit([archive], out, public_key, edit, "smoothing",
                       lambda opened, public, target, sign, _like: smooth_archive(
                           opened[0], list(taps), public, target, force=edit.force, sign=sign))


def open_packed(path: PathLike, trust: list[PathLike], pin: str | None = None, locking: bool = True) -> Any:
    """A packed archive opened and verified, with ``trust`` (signers' public key files) and ``pin`` as ElGamal's
    :func:`~encmc_cli.api.archives.open_trusted` takes them (``locking=False``: under an edit in place's own
    lock)."""
    from encmc_cli.memory.packed import open_packed_archive
    from encmc_cli.memory.provenance import load_trusted

    return open_packed_archive(path, [load_trusted(Path(t)) for t in trust], pin, locking=locking)


def packed_edit(sources: list[PathLike], out: PathLike | None, public_key: PathLike | None, edit: EditOptions,
                what: str, run: Callable[..., dict[str, Any]]) -> Edit:
    """The frame of every keyless edit of packed archives: the public key file named (the archive holds its
    fingerprint, not its megabytes of evaluation keys), the output checked before any work, the sources opened
    and verified (with ``edit.trust``, their newest edits' signatures too), the result signed with
    ``edit.sign_key`` where given; ``run(opened, public, target, sign, like)`` computes and writes it.

    ``out`` None: the one source replaced by its edit, as ElGamal's edits in place
    (:func:`~encmc_cli.infra.inplace.locked_for_edit`: the file locked throughout, a symlink's target edited,
    its mode and owner kept through ``like``; written beside it and renamed over it, so that a reader sees the
    old file or the new, whole)."""
    from encmc_cli.api.running import check_new_archive

    if public_key is None:
        raise ParameterError(f"{Path(sources[0])} is a lattice archive, whose {what} needs the public key file "
                             "with its evaluation keys", "give «public_key» PREFIX.pub (the key it was recorded with)")
    if out is not None:
        target = Path(out)
        for path in sources:
            if target.exists() and Path(path).exists() and os.path.samefile(target, path):
                raise ParameterError("«out» names a source archive", "write the edit to a new file")
        check_new_archive(target, edit.force)
    sign = signer(edit.sign_key)
    keys, pin = trust_parts(edit.trust)
    if sign is not None and not keys:
        warnings.warn("«sign_key» without «trust»: the edit is signed, but the source it was made from was not "
                      "verified against a trusted key", EncmcWarning, stacklevel=3)
    if pin is not None and len(sources) > 1:
        raise ParameterError("«pin» names one archive's version, and this edit reads several",
                             "check each source's version with encmc inspect, or pin them one at a time")
    public = _public(public_key)
    with contextlib.ExitStack() as stack:
        like = None
        if out is None:  # the lock held from before the source is read until its replacement is published
            target, like = stack.enter_context(locked_for_edit(sources[0]))
        opened = [stack.enter_context(open_packed(p, keys, pin, locking=out is not None)) for p in sources]
        started = time.perf_counter()
        metrics = run(opened, public, target, sign, like)
    metrics.setdefault("seconds", time.perf_counter() - started)
    metrics.setdefault("Ts", float(opened[0].session["Ts"]))
    metrics["archive"], metrics["scheme"], metrics["operation"] = metrics["path"], "ckks", what
    return Edit(metrics, target, None, f"{what} of {', '.join(Path(p).name for p in sources)}")
