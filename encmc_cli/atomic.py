"""Atomic output: every file encmc writes appears under its final name complete, or not at all.

Output goes to a temporary file in the target's own folder (same file system, so the final rename is atomic)
and is moved into place only after it has been written, flushed and synced. Without ``force`` the move refuses to
replace an existing file (a hard link, which fails if the name exists, then unlinking the temporary name), so no
existing file is ever lost to a race either.

A writer that is killed outright (SIGKILL, the OOM killer, a power cut) cannot delete its temporary file. The
name therefore carries the host and the writer's process id, ``.NAME.HOST.PID.XXXX.tmp``, and the next write of
NAME removes those of this host whose process is gone: never another writer's that is still at work, never a
file encmc did not name so.
"""

from __future__ import annotations

import contextlib
import glob
import os
import socket
import tempfile
from collections.abc import Iterator
from pathlib import Path

from encmc_cli.errors import EncmcError


#: Longest final name written: the temporary name adds the host, the pid and a random part to it, and most file
#: systems stop at 255 bytes.
MAX_NAME_BYTES = 180
#: Names of key files (secret, public, signing): no data output is ever written over one.
KEY_SUFFIXES = (".key", ".pub", ".sign")


def check_writable(final: Path, force: bool, protect_keys: bool = False) -> None:
    """Fail early, before any work, when ``final`` cannot be written: a name too long, an existing file that is
    not a regular file (a device, a FIFO), with ``protect_keys`` an existing key file (never overwritten by data,
    not even with --force), and the checks of the folder."""
    final = Path(final)
    if len(os.fsencode(final.name)) > MAX_NAME_BYTES:
        raise EncmcError(f"the file name '{final.name[:40]}…' is too long ({len(os.fsencode(final.name))} bytes)",
                         f"choose a name of at most {MAX_NAME_BYTES} bytes")
    if final.exists() and not final.is_dir() and not final.is_file():
        raise EncmcError(f"{final} is not a regular file (a device or a FIFO)", "choose another output name")
    if protect_keys and final.is_file() and (final.suffix in KEY_SUFFIXES or final.name.endswith(".sign.pub")):
        raise EncmcError(f"{final} is a key file; encmc never writes data over a key, not even with --force",
                         "choose another output name")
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


def _host() -> str:
    """This host's name as it may appear in a file name (no dots or separators)."""
    return "".join(c if c.isalnum() or c in "-_" else "-" for c in socket.gethostname()) or "host"


def _alive(pid: int) -> bool:
    """Whether process ``pid`` still runs (a zombie, killed but not yet reaped by its parent, does not)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process, but alive
        return True
    try:
        with open(f"/proc/{pid}/stat", "rb") as stat:
            return stat.read().rsplit(b")", 1)[-1].split()[0] != b"Z"
    except (OSError, IndexError):  # no /proc (not Linux): trust the signal test
        return True


def leftovers(final: Path) -> list[Path]:
    """Temporary files of ``final`` left by writers on this host that no longer run."""
    prefix = f".{final.name}.{_host()}."
    found = []
    for path in final.parent.glob(glob.escape(prefix) + "*.tmp"):
        pid = path.name[len(prefix):].split(".", 1)[0]
        if pid.isdigit() and int(pid) != os.getpid() and not _alive(int(pid)):
            found.append(path)
    return found


@contextlib.contextmanager
def atomic_output(final: str | os.PathLike[str], force: bool = False, mode: int = 0o644) -> Iterator[Path]:
    """Yield a temporary path beside ``final``; on normal exit move it to ``final``, on any exception delete it."""
    final = Path(final)
    check_writable(final, force)
    for stale in leftovers(final):
        with contextlib.suppress(FileNotFoundError):  # another writer may be sweeping too
            stale.unlink()
    fd, name = tempfile.mkstemp(dir=final.parent, prefix=f".{final.name}.{_host()}.{os.getpid()}.", suffix=".tmp")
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
