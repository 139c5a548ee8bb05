"""The figures: where they go (this module: names and checks, without matplotlib) and what they show
(:mod:`encmc_cli.plots.panels`, the paper's panels, imported only when a figure is drawn)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

from encmc_cli.errors import EncmcError
from encmc_cli.infra.atomic import check_writable

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from encmc_cli.results import Result

__all__ = ["figure_target", "joint_figure", "write_figures", "save_figure"]


def figure_target(plot: str | os.PathLike[str] | None, stem: str, force: bool, pdf: bool = False,
                  joints: list[str] | tuple[str, ...] = ()) -> Path | None:
    """Where a command's figure goes in the folder ``plot`` (``stem``.png, and .pdf with ``pdf``; the folder is made
    if its parent exists), checked before any work starts; for an arm of several ``joints``, each joint's
    (:func:`joint_figure`). None without a folder."""
    if plot is None:
        return None
    folder = Path(plot)
    if folder.exists() and not folder.is_dir():
        raise EncmcError(f"plot folder {folder} is a file", "give «plot» a folder")
    if not folder.is_dir():
        if not folder.parent.is_dir():  # one new folder, as mkdir makes it: a typo in a path is not a tree
            raise EncmcError(f"plot folder {folder} cannot be made: {folder.parent} does not exist",
                             "create it first, or give «plot» another folder")
        folder.mkdir(exist_ok=True)  # exist_ok: a second command making it at the same moment
    path = folder / f"{stem}.png"
    for target in [joint_figure(path, joint) for joint in joints] if len(joints) > 1 else [path]:
        for suffix in (".png", ".pdf") if pdf else (".png",):
            check_writable(target.with_suffix(suffix), force, protect_keys=True)
    return path


def joint_figure(path: Path, joint: str) -> Path:
    """The figure of one joint of an arm of several: NAME-JOINT.png beside NAME.png."""
    return path.with_name(f"{path.stem}-{joint}{path.suffix}")


def save_figure(fig: Figure, path: Path, pdf: bool, force: bool) -> list[str]:
    """Write ``fig`` to ``path`` (and its PDF), atomically; the paths written."""
    from encmc_cli.plots import panels

    return [str(p) for p in panels.save(fig, path, pdf=pdf, force=force)]


def write_figures(result: Result, path: Path | None, pdf: bool, force: bool) -> None:
    """A loop's or an edit's figure(s) at ``path`` (one per joint of an arm of several, NAME-JOINT.png), listed in
    ``result.metrics["figures"]``; a figure that cannot be written says that the result itself is complete."""
    if path is None:
        return
    try:
        if result.joints:
            result.metrics["figures"] = [p for joint in result.joints
                                         for p in save_figure(result.plot(joint), joint_figure(path, joint), pdf,
                                                              force)]
        else:
            result.metrics["figures"] = save_figure(result.plot(), path, pdf, force)
    except EncmcError as exc:  # the result itself is complete and in place: say so
        from encmc_cli.results import Replay

        # what the command wrote (a replay's "archive" is what it read)
        done: Any = result.metrics.get("result") if isinstance(result, Replay) else (
            result.metrics.get("archive") or result.metrics.get("result"))
        what, fix = exc.template  # the parameters still marked, for the command line to name
        raise EncmcError(what + (f" (the figure only: {done} was written and is complete)" if done else ""),
                         fix) from None
