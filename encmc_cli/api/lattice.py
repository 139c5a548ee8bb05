"""The lattice scheme's keyless edits of packed archives: blend and smooth (:mod:`encmc_cli.memory.packed_edits`),
with the public key file and its evaluation keys, never a secret key."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from encmc_cli.api.options import PathLike
from encmc_cli.infra.atomic import check_writable

__all__ = ["blend", "smooth"]


def _public(key: PathLike) -> Any:
    from encmc_cli.crypto.keyfiles import resolve_key_file
    from encmc_cli.crypto.lattice.publicfile import load_lattice_public_key

    return load_lattice_public_key(resolve_key_file(key, ".pub"))


def blend(first: PathLike, second: PathLike, weight: float, key: PathLike, out: PathLike,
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
    key : str or path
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
    public = _public(key)
    with open_packed_archive(first) as a, open_packed_archive(second) as b:
        return {**blend_archives(a, b, float(weight), public, target, force=force), "operation": "blend"}


def smooth(archive: PathLike, taps: list[float], key: PathLike, out: PathLike, force: bool = False) -> dict[str, Any]:
    """An FIR filter over time of a packed archive, keyless (one of its products): NumPy's
    ``np.convolve(x, taps, mode="same")`` of each signal.

    Parameters
    ----------
    archive : str or path
        The archive.
    taps : list of float
        An odd number of taps (at most 17), centred on the step.
    key : str or path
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
    public = _public(key)
    with open_packed_archive(archive) as opened:
        return {**smooth_archive(opened, list(taps), public, target, force=force), "operation": "smooth"}
