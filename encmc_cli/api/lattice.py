"""The lattice scheme's keyless edits of packed archives, with the public key file and its evaluation keys, never a
secret key: blend and smooth (:mod:`encmc_cli.memory.packed_edits`), and what ``scale``, ``retime``, ``cut`` and
``concat`` do when their archive is packed (:mod:`encmc_cli.memory.packed_maps`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import os
from collections.abc import Callable

from encmc_cli.api.options import EditOptions, PathLike, trust_parts
from encmc_cli.errors import ParameterError
from encmc_cli.infra.atomic import check_writable
from encmc_cli.results import Edit

__all__ = ["blend", "smooth"]


def _public(key: PathLike) -> Any:
    from encmc_cli.crypto.keyfiles import resolve_key_file
    from encmc_cli.crypto.lattice.publicfile import load_lattice_public_key

    return load_lattice_public_key(resolve_key_file(key, ".pub"))


def blend(first: PathLike, second: PathLike, weight: float, public_key: PathLike, out: PathLike,
          force: bool = False) -> dict[str, Any]:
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
    force : bool
        Overwrite an existing ``out``.

    Returns
    -------
    dict
        ``path``, ``steps``, ``content_digest`` (as ``encmc blend --json``).
    """
    from encmc_cli.memory.packed import open_packed_archive
    from encmc_cli.memory.packed_edits import blend as blend_archives

    target = Path(out)
    check_writable(target, force, protect_keys=True, inputs=(Path(first), Path(second)))
    public = _public(public_key)
    with open_packed_archive(first) as a, open_packed_archive(second) as b:
        return {**blend_archives(a, b, float(weight), public, target, force=force), "operation": "blend"}


def smooth(archive: PathLike, taps: list[float], public_key: PathLike, out: PathLike,
           force: bool = False) -> dict[str, Any]:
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
    force : bool
        Overwrite an existing ``out``.

    Returns
    -------
    dict
        ``path``, ``steps``, ``content_digest`` (as ``encmc smooth --json``).
    """
    from encmc_cli.memory.packed import open_packed_archive
    from encmc_cli.memory.packed_edits import smooth as smooth_archive

    target = Path(out)
    check_writable(target, force, protect_keys=True, inputs=(Path(archive),))
    public = _public(public_key)
    with open_packed_archive(archive) as opened:
        return {**smooth_archive(opened, list(taps), public, target, force=force), "operation": "smooth"}


def packed_edit(sources: list[PathLike], out: PathLike, public_key: PathLike | None, edit: EditOptions, what: str,
                run: Callable[[list[Any], Any, Path], dict[str, Any]]) -> Edit:
    """The frame of ``scale``, ``retime``, ``cut`` and ``concat`` on packed archives: the public key file named
    (the archive holds its fingerprint, not its megabytes of evaluation keys), no signatures yet, the output checked
    before any work, the sources opened and verified."""
    import contextlib

    from encmc_cli.api.running import check_new_archive
    from encmc_cli.memory.packed import open_packed_archive

    if public_key is None:
        raise ParameterError(f"{Path(sources[0])} is a lattice archive, whose {what} needs the public key file "
                             "with its evaluation keys", "give «public_key» PREFIX.pub (the key it was recorded with)")
    if edit.sign_key is not None or any(trust_parts(edit.trust)):
        raise ParameterError("«sign_key», «trust» and «pin» are not yet on the lattice scheme's archives",
                             "leave them out (the archive's content digest still catches damage)")
    target = Path(out)
    for path in sources:
        if target.exists() and Path(path).exists() and os.path.samefile(target, path):
            raise ParameterError("«out» names a source archive", "write the edit to a new file")
    check_new_archive(target, edit.force)
    public = _public(public_key)
    with contextlib.ExitStack() as stack:
        opened = [stack.enter_context(open_packed_archive(p)) for p in sources]
        metrics = run(opened, public, target)
    metrics["archive"], metrics["scheme"] = metrics["path"], "ckks"
    return Edit(metrics, target, None, f"{what} of {', '.join(Path(p).name for p in sources)}")
