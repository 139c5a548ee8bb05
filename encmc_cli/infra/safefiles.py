"""Reading small files that carry keys or passphrases, as OpenSSH reads private keys.

The file's type is checked before it is opened for reading and again on the open descriptor: a FIFO (which
would block), a device or a folder is refused, not read. A private file (a secret or signing key) must also be
owned by this user and readable by nobody else. Nothing larger than :data:`MAX_BYTES` is read.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from encmc_cli.errors import EncmcError

#: Key and passphrase files are a few kilobytes; anything larger is not one (and is not read into memory).
MAX_BYTES = 1 << 20


def refuse_unsafe(path: Path, st: os.stat_result, what: str, private: bool, error: type[EncmcError]) -> None:
    """``error`` unless ``st`` (of ``path``, taken on its open descriptor where it is read) is a regular file, and,
    where ``private``, this user's own and readable by nobody else."""
    if not stat.S_ISREG(st.st_mode):
        raise error(f"cannot read {what} {path}: not a regular file", f"pass the {what} itself")
    if not private:
        return
    if hasattr(os, "geteuid") and st.st_uid != os.geteuid():
        raise error(f"{path} is owned by another user (uid {st.st_uid}): a {what} must be yours",
                    "copy it to a file of your own with mode 0600")
    if st.st_mode & 0o077:
        raise error(f"{path} is readable by others (mode {stat.S_IMODE(st.st_mode):04o}): a {what} must be private",
                    f"run: chmod 600 {path}")


def read_checked(path: Path, what: str, private: bool, error: type[EncmcError] = EncmcError,
                 make: str = "", max_bytes: int = MAX_BYTES) -> bytes:
    """The bytes of ``path`` after the checks above (``what`` names the file in the one-line errors, ``make``
    says how to create one); nothing larger than ``max_bytes`` is read."""
    try:
        before = os.stat(path)
    except FileNotFoundError:
        raise error(f"{what} {path} does not exist", f"check the path{' or ' + make if make else ''}") from None
    except OSError as exc:
        raise error(f"cannot read {what} {path}: {exc.strerror}", "check the path") from None
    refuse_unsafe(path, before, what, private, error)
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOCTTY", 0) | getattr(os, "O_NONBLOCK", 0))
    except OSError as exc:
        raise error(f"cannot read {what} {path}: {exc.strerror}", "check the path and its permissions") from None
    with os.fdopen(fd, "rb") as f:
        now = os.fstat(f.fileno())
        if (now.st_dev, now.st_ino) != (before.st_dev, before.st_ino):
            raise error(f"{what} {path} changed while it was being opened", "run the command again")
        refuse_unsafe(path, now, what, private, error)
        if now.st_size > max_bytes:
            raise error(f"{path} is too large to be a {what} ({now.st_size} bytes)", f"pass the {what} itself")
        return f.read(max_bytes + 1)
