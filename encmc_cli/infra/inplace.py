"""Editing a file in place without losing it or anyone's other edit.

An edit in place writes the new version beside the file and renames it over the old one
(:mod:`encmc_cli.infra.atomic`), so the old version is whole until the new one is. What else can go wrong, and what is
done about it:

* **Two editors at once** would each read the old version and the second rename would drop the first edit. The
  editor takes an exclusive ``flock`` on the file for the whole edit, the same lock HDF5 itself takes (shared for
  a reader, exclusive for a writer), so a second encmc, or any HDF5 program that has the file open, makes the
  edit refuse with one line instead of racing. After the lock is taken the name is checked to still lead to the
  locked file: an editor that opened the old version just before another's rename notices.
* **A symbolic link** is followed: the edit goes to its target, and the link stays a link.
* **Hard links** would keep the old version under their other names: refused.
* **Mode and owner** are those of the file replaced (an owner that cannot be kept is refused).
* **A read-only file** is refused: its mode says it is not to be changed, even where root could.

A forked worker (:mod:`encmc_cli.infra.workers`) would inherit the locked descriptor, and an flock lasts until the
last copy is closed: a worker still winding down after its parent was killed would keep the file locked. The
child therefore closes its copies at once after the fork (the parent's lock is unaffected).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import stat
from collections.abc import Iterator
from pathlib import Path

from encmc_cli.errors import EncmcError


#: Descriptors holding an edit lock in this process.
_held: set[int] = set()


def _close_in_child() -> None:
    for fd in _held:
        with contextlib.suppress(OSError):
            os.close(fd)
    _held.clear()


os.register_at_fork(after_in_child=_close_in_child)


def _refuse(given: Path, real: Path, st: os.stat_result) -> None:
    if not stat.S_ISREG(st.st_mode):
        raise EncmcError(f"{given} is not a regular file", "pass the archive itself")
    if st.st_nlink > 1:
        raise EncmcError(f"{given} has {st.st_nlink - 1} other hard link(s), which an edit in place would leave "
                         "holding the old version", "write the result with «out» instead")
    with contextlib.suppress(OSError, AttributeError):
        if os.statvfs(real.parent).f_flag & os.ST_RDONLY:
            raise EncmcError(f"{given} is on a read-only file system", "write the result with «out» elsewhere")
    if not st.st_mode & 0o222 or not os.access(real, os.W_OK):
        raise EncmcError(f"{given} is read-only (mode {stat.S_IMODE(st.st_mode):04o})",
                         f"make it writable (chmod u+w {given}) or write the result with «out»")
    if not os.access(real.parent, os.W_OK):
        raise EncmcError(f"folder {real.parent} is not writable, so {given} cannot be replaced",
                         "write the result with «out» elsewhere")


@contextlib.contextmanager
def locked_for_edit(path: str | os.PathLike[str]) -> Iterator[tuple[Path, os.stat_result]]:
    """Lock ``path`` for an edit in place and yield (the file to replace, its status); see the module docstring.

    The caller reads the file without HDF5's own lock (this one is held) and replaces it before the block ends.
    """
    given = Path(path)
    real = Path(os.path.realpath(given))
    try:
        st = os.stat(real)
    except FileNotFoundError:
        raise EncmcError(f"archive {given} does not exist", "check the path") from None
    _refuse(given, real, st)
    try:
        # read-write: on NFS an exclusive flock is a POSIX write lock, which a read-only descriptor cannot take
        fd = os.open(real, os.O_RDWR | os.O_NONBLOCK | getattr(os, "O_NOCTTY", 0))
    except OSError as exc:
        raise EncmcError(f"cannot open {given}: {exc.strerror}", "check the path and its permissions") from None
    _held.add(fd)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise EncmcError(f"{given} is in use: another program has it open (an edit, a recording or a reader "
                             "holds its lock)", "wait until it has finished and run the command again") from None
        locked = os.fstat(fd)
        try:
            now = os.stat(real)
        except FileNotFoundError:
            now = None
        if now is None or (now.st_dev, now.st_ino) != (locked.st_dev, locked.st_ino):
            raise EncmcError(f"{given} was replaced while it was being opened (another edit finished)",
                             "run the command again")
        _refuse(given, real, locked)
        yield real, locked
    finally:
        _held.discard(fd)
        os.close(fd)
