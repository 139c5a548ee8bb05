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
import errno
import glob
import os
import socket
import stat
import tempfile
from collections.abc import Iterator
from pathlib import Path

from encmc_cli.errors import EncmcError, ParameterError
from encmc_cli.infra import interrupts


#: Longest final name written: the temporary name adds the host, the pid and a random part to it, and most file
#: systems stop at 255 bytes.
MAX_NAME_BYTES = 180
#: Names of key files (secret, public, signing, transport): no data output is ever written over one.
KEY_SUFFIXES = (".key", ".pub", ".sign", ".zkey", ".zpub")
#: How a key file begins, whatever its name (an ElGamal key, sealed or not, is JSON naming its format; a signing
#: key is PEM; a transport key is ZeroMQ's certificate): a key renamed to out.h5 is protected too.
KEY_MARKERS = (b'"format": "encmc-', b"-----BEGIN ", b"ZeroMQ CURVE certificate")


def _looks_like_a_key(path: Path) -> bool:
    if path.suffix in KEY_SUFFIXES or path.name.endswith(".sign.pub"):
        return True
    try:
        with open(path, "rb") as f:
            head = f.read(512)
    except OSError:  # unreadable: the checks below say why, if it matters
        return False
    return any(marker in head for marker in KEY_MARKERS)


def key_prefix(prefix: str | os.PathLike[str], example: str, error: type[EncmcError] = EncmcError) -> Path:
    """The PREFIX of a key command's files as a path, refused (as ``error``) where it names no file ('', '.', '..')
    or a folder (``keys/``, or an existing one: the files would otherwise be written beside it, as keys.key)."""
    given = os.fspath(prefix)
    path = Path(given)
    if path.name in ("", ".", ".."):
        raise error(f"the key prefix '{path}' names no file", f"give a name, e.g. «out» {example}")
    if given.endswith(("/", os.sep)) or path.is_dir():
        raise error(f"the key prefix '{given}' names a folder; key files are named PREFIX and a suffix",
                    f"give a prefix inside it, e.g. «out» {given.rstrip('/' + os.sep)}/{example}")
    return path


def check_writable(final: Path, force: bool, protect_keys: bool = False, inputs: tuple[Path, ...] = ()) -> None:
    """Fail early, before any work, when ``final`` cannot be written: a name too long, with control characters or
    (a new one) a space at an end, an existing file that is not a regular file (a device, a FIFO), one of the
    command's ``inputs``, with ``protect_keys`` an existing key file (never overwritten by data, not even with
    --force), and the checks of the folder."""
    final = Path(final)
    if final.name in ("", ".", ".."):  # what Path makes of '' and of a folder's own names
        raise ParameterError(f"the output name '{final}' is not a file name", "give a file name, e.g. out.h5")
    if any(ord(c) < 32 or ord(c) == 127 for c in str(final)):
        raise ParameterError(f"the output name {str(final)!r} contains a control character (a newline?)",
                             "choose a name of printable characters")
    if final.name != final.name.strip() and not final.exists():  # 'x.h5 ': a slip, and a file hard to name later
        raise ParameterError(f"the output name {final.name!r} begins or ends with a space",
                             f"name it {final.name.strip()!r}")
    for source in inputs:
        if final.exists() and Path(source).exists() and os.path.samefile(final, source):
            raise ParameterError(f"{final} is an input of this command", "choose another output name")
    if len(os.fsencode(final.name)) > MAX_NAME_BYTES:
        raise ParameterError(f"the file name '{final.name[:40]}…' is too long ({len(os.fsencode(final.name))} bytes)",
                             f"choose a name of at most {MAX_NAME_BYTES} bytes")
    if final.exists() and not final.is_dir() and not final.is_file():
        raise EncmcError(f"{final} is not a regular file (a device or a FIFO)", "choose another output name")
    if protect_keys and final.is_file() and _looks_like_a_key(final):
        raise EncmcError(f"{final} is a key file; encmc never writes data over a key, not even with «force»",
                         "choose another output name")
    if final.is_dir():
        raise EncmcError(f"{final} is a folder", "give a file name")
    if final.exists() and not force:
        raise EncmcError(f"{final} already exists", "use «force» to overwrite it or choose another output name")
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
        if (pid.isdigit() and int(pid) != os.getpid() and not _alive(int(pid))
                and path.is_file() and not path.is_symlink()):  # a folder or a link of that name is not ours
            found.append(path)
    return found


def sweep_leftovers(folder: Path) -> int:
    """Remove the temporary files in ``folder`` of writers on this host that no longer run (a crashed service's
    unfinished archives); returns how many. Nothing under a final name is touched."""
    removed = 0
    for path in Path(folder).glob(".*.tmp"):
        parts = path.name[1:].rsplit(".", 4)  # NAME . HOST . PID . RANDOM . tmp
        if len(parts) == 5 and parts[1] == _host():
            final = path.with_name(parts[0])
            if path in leftovers(final):
                with contextlib.suppress(FileNotFoundError):
                    path.unlink()
                    removed += 1
    return removed


def storage_error(final: Path, exc: OSError) -> EncmcError | None:
    """The one-line error for a failed write of ``final`` that is the storage's doing (full, too large, read-only,
    failing), or None for any other OSError."""
    reasons = {errno.ENOSPC: "the file system is full", errno.EDQUOT: "the disk quota is exhausted",
               errno.EFBIG: "the file is larger than this file system or a limit allows",
               errno.EROFS: "the file system is read-only", errno.EIO: "the device reported an I/O error"}
    if exc.errno not in reasons:
        return None
    return EncmcError(f"cannot write {final}: {reasons[exc.errno]} ({exc.strerror})",
                      "free some space or choose another folder; nothing was written under that name")


def _fsync_path(path: Path, flags: int = os.O_RDONLY) -> None:
    fd = os.open(path, flags)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _publish(tmp: Path, final: Path, force: bool) -> None:
    """Move a finished temporary file to ``final``: replacing it with ``force``, else only if it does not exist."""
    if force:
        os.replace(tmp, final)
        return
    try:
        os.link(tmp, final)
    except FileExistsError:
        raise EncmcError(f"{final} already exists", "use «force» to overwrite it") from None
    tmp.unlink()


def _temporary(final: Path, mode: int, like: os.stat_result | None) -> Path:
    """A new temporary file beside ``final`` (after sweeping dead writers' ones), with ``mode``, or the mode and
    owner of ``like``."""
    for stale in leftovers(final):
        with contextlib.suppress(FileNotFoundError):  # another writer may be sweeping too
            stale.unlink()
    fd, name = tempfile.mkstemp(dir=final.parent, prefix=f".{final.name}.{_host()}.{os.getpid()}.", suffix=".tmp")
    try:
        if like is not None:
            try:
                os.fchown(fd, like.st_uid, like.st_gid)
            except PermissionError:
                if like.st_uid != os.fstat(fd).st_uid:
                    raise EncmcError(f"{final} is owned by another user (uid {like.st_uid}); an edit in place "
                                     "would change its owner", "write the result with «out» instead") from None
                # the group cannot be kept (not one of ours): the owner is, and the mode says who may read
            mode = stat.S_IMODE(like.st_mode)
        os.fchmod(fd, mode)
    except BaseException:
        os.close(fd)
        os.unlink(name)
        raise
    os.close(fd)
    return Path(name)


def _restore(published: list[tuple[Path, Path | None, bool]]) -> None:
    """Undo publishing: each final back to what it replaced, or gone if it was new, newest first (a file that
    replaced one which could not be backed up stays: removing it would leave nothing)."""
    with interrupts.deferred():  # an interrupted restore would lose the old files
        for final, backup, existed in reversed(published):
            with contextlib.suppress(FileNotFoundError):
                if backup is not None:
                    os.replace(backup, final)
                elif not existed:
                    final.unlink()
                else:
                    continue
            interrupts.forget_written(final)


def _backup(final: Path) -> Path | None:
    """A second name for the file ``final`` is about to replace, so that it can be put back; None where the
    file system has no hard links (vfat, some SMB shares): the old file cannot be put back there."""
    backup = _temporary(final, 0o600, None)
    backup.unlink()
    try:
        os.link(final, backup)
    except OSError:
        return None
    return backup


def _still(final: Path, like: os.stat_result | None) -> None:
    """For an edit in place: refuse to replace ``final`` if it is no longer the file that was read (someone
    who takes no lock, such as ``record --force``, published another file under that name meanwhile)."""
    if like is None:
        return
    try:
        now = os.stat(final)
    except FileNotFoundError:
        now = None
    if now is None or (now.st_dev, now.st_ino) != (like.st_dev, like.st_ino):
        raise EncmcError(f"{final} was replaced by another program during the edit; that file is kept and this "
                         "edit was not applied", "run the edit again on the new file")


@contextlib.contextmanager
def atomic_outputs(finals: list[Path], force: bool = False, modes: list[int] | None = None,
                   like: os.stat_result | None = None) -> Iterator[list[Path]]:
    """Yield temporary paths beside each of ``finals``; when the block ends normally, move them into place, all
    of them or none: if a later one cannot be published, the ones before it are put back as they were. On any
    exception every temporary file is deleted. A failed write that is the storage's doing (a full disk) becomes
    one :class:`EncmcError` naming the file. ``like``: the file an edit in place replaces, whose mode and owner
    the output gets (and which must still be the file under that name when it is replaced)."""
    finals = [Path(f) for f in finals]
    modes = modes or [0o644] * len(finals)
    for final in finals:
        check_writable(final, force)
    temps: list[Path] = []
    published: list[tuple[Path, Path | None, bool]] = []  # (final, its backup, existed): put back if one fails
    done = False
    current: Path | str = finals[0] if len(finals) == 1 else ", ".join(str(f) for f in finals)
    try:
        for final, mode in zip(finals, modes):
            temps.append(_temporary(final, mode, like))
        yield temps
        # Deferred: a signal is raised (by the check below) once all of them are in place, never between two.
        with interrupts.deferred():
            for current, tmp in zip(finals, temps):
                _fsync_path(tmp, os.O_RDWR)
            for current, tmp in zip(finals, temps):
                existed = current.is_file()
                backup = _backup(current) if len(finals) > 1 and force and existed else None
                _still(current, like)
                _publish(tmp, current, force)
                published.append((current, backup, existed))
                interrupts.note_written(current)
            done = True
            for folder in {final.parent for final in finals}:
                # the files are in place: a folder that cannot be synced (a 0333 folder, EIO) must not undo that
                with contextlib.suppress(OSError):
                    _fsync_path(folder)
    except OSError as exc:
        if not done:
            _restore(published)
        error = storage_error(Path(current), exc)
        if error is None:
            raise
        raise error from None
    except BaseException:
        if not done:
            _restore(published)
        raise
    finally:
        with interrupts.deferred():  # the clean-up runs to the end whatever arrives
            for tmp in temps:
                with contextlib.suppress(FileNotFoundError):
                    tmp.unlink()
            for _, backup, _ in published:
                if backup is not None and done:  # a backup that was not put back is kept, never lost
                    with contextlib.suppress(FileNotFoundError):
                        backup.unlink()
    interrupts.check()  # a signal that arrived while publishing ends the command now, the files in place


@contextlib.contextmanager
def atomic_output(final: str | os.PathLike[str], force: bool = False, mode: int = 0o644,
                  like: os.stat_result | None = None) -> Iterator[Path]:
    """Yield a temporary path beside ``final``; on normal exit move it to ``final``, on any exception delete it
    (see :func:`atomic_outputs`)."""
    with atomic_outputs([Path(final)], force, [mode], like) as (tmp,):
        yield tmp
