"""Atomic output: every file encmc writes appears under its final name complete, or not at all.

Output goes to a temporary file in the target's own folder (same file system, so the final rename is atomic)
and is moved into place only after it has been written, flushed and synced. Without ``force`` the move refuses to
replace an existing file (a hard link, which fails if the name exists, then unlinking the temporary name), so no
existing file is ever lost to a race either.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

from encmc_cli.errors import EncmcError


def check_writable(final: Path, force: bool) -> None:
    """Fail early, before any work, when ``final`` cannot be written."""
    if final.exists() and not force:
        raise EncmcError(f"{final} already exists", "use --force to overwrite it or choose another output name")
    if final.is_dir():
        raise EncmcError(f"{final} is a folder", "give a file name")
    if final.parent.exists() and not final.parent.is_dir():
        raise EncmcError(f"{final.parent} is a file, not a folder", "choose another output path")
    if not final.parent.is_dir():
        raise EncmcError(f"folder {final.parent} does not exist", "create it or choose another output path")
    if not os.access(final.parent, os.W_OK):
        raise EncmcError(f"folder {final.parent} is not writable", "choose another output path")


@contextlib.contextmanager
def atomic_output(final: str | os.PathLike[str], force: bool = False, mode: int = 0o644) -> Iterator[Path]:
    """Yield a temporary path beside ``final``; on normal exit move it to ``final``, on any exception delete it."""
    final = Path(final)
    check_writable(final, force)
    fd, name = tempfile.mkstemp(dir=final.parent, prefix=f".{final.name}.", suffix=".tmp")
    tmp = Path(name)
    try:
        os.fchmod(fd, mode)
        os.close(fd)
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        if force:
            os.replace(tmp, final)
        else:
            try:
                os.link(tmp, final)
            except FileExistsError:
                raise EncmcError(f"{final} already exists", "use --force to overwrite it") from None
            tmp.unlink()
        dir_fd = os.open(final.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
    finally:
        if tmp.exists():
            tmp.unlink()
