"""The checks of safefiles.read_checked at their edges: which modes a private file may have, who must own it,
what is not a regular file, and the size limit, each with its one line."""

from __future__ import annotations

import os
import threading
from pathlib import Path

import pytest

from encmc_cli.errors import EncmcError, KeyFileError
from encmc_cli.infra import safefiles


def _file(tmp_path: Path, mode: int, data: bytes = b"secret") -> Path:
    path = tmp_path / "k.key"
    path.write_bytes(data)
    os.chmod(path, mode)
    return path


@pytest.mark.parametrize("mode", [0o600, 0o400, 0o700])
def test_a_private_file_for_its_owner_only_is_read(tmp_path: Path, mode: int) -> None:
    assert safefiles.read_checked(_file(tmp_path, mode), "secret key", private=True) == b"secret"


@pytest.mark.parametrize("mode", [0o601, 0o602, 0o604, 0o610, 0o620, 0o640, 0o666])
def test_a_private_file_any_other_may_touch_is_refused(tmp_path: Path, mode: int) -> None:
    path = _file(tmp_path, mode)
    with pytest.raises(KeyFileError, match=f"is readable by others \\(mode {mode:04o}\\): a secret key must be "
                                           f"private; run: chmod 600 {path}"):
        safefiles.read_checked(path, "secret key", private=True, error=KeyFileError)
    assert safefiles.read_checked(path, "public key", private=False) == b"secret"  # a public one may be shared


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() != 0, reason="needs root to give a file away")
def test_a_private_file_of_another_user_is_refused_whatever_its_mode(tmp_path: Path) -> None:
    path = _file(tmp_path, 0o600)
    os.chown(path, 4242, 4242)
    with pytest.raises(EncmcError, match="is owned by another user \\(uid 4242\\): a secret key must be yours"):
        safefiles.read_checked(path, "secret key", private=True)
    assert safefiles.read_checked(path, "public key", private=False) == b"secret"


def test_the_size_limit_is_inclusive(tmp_path: Path) -> None:
    at = _file(tmp_path, 0o600, bytes(safefiles.MAX_BYTES))
    assert len(safefiles.read_checked(at, "secret key", private=True)) == safefiles.MAX_BYTES
    over = _file(tmp_path, 0o600, bytes(safefiles.MAX_BYTES + 1))
    with pytest.raises(EncmcError, match=f"is too large to be a secret key \\({safefiles.MAX_BYTES + 1} bytes\\)"):
        safefiles.read_checked(over, "secret key", private=True)


def test_a_folder_and_a_fifo_are_not_read_and_a_missing_file_says_how_to_make_one(tmp_path: Path) -> None:
    os.mkfifo(tmp_path / "fifo")
    for path in (tmp_path, tmp_path / "fifo"):
        with pytest.raises(EncmcError, match=f"cannot read passphrase {path}: not a regular file; pass the "
                                             "passphrase itself"):
            safefiles.read_checked(path, "passphrase", private=False)
    with pytest.raises(EncmcError, match="secret key .*nothing does not exist; check the path or run encmc keygen"):
        safefiles.read_checked(tmp_path / "nothing", "secret key", private=True, make="run encmc keygen")
    with pytest.raises(EncmcError, match="secret key .*nothing does not exist; check the path$"):
        safefiles.read_checked(tmp_path / "nothing", "secret key", private=True)


def test_a_file_that_cannot_be_opened_after_its_checks_is_one_line(tmp_path: Path, monkeypatch) -> None:
    """Between the checks and the open the file may go, or its permissions change (root reads any mode, so the
    open is made to fail here): one line naming the file and the reason."""
    path = _file(tmp_path, 0o600)

    def refused(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(safefiles.os, "open", refused)
    with pytest.raises(KeyFileError, match=f"cannot read secret key {path}: Permission denied; check the path and "
                                           "its permissions"):
        safefiles.read_checked(path, "secret key", private=True, error=KeyFileError)


def test_the_limit_is_one_mebibyte(tmp_path: Path) -> None:
    """Key and passphrase files are a few kilobytes: the limit is 1 MiB, not more of memory for a crafted one."""
    with pytest.raises(EncmcError, match=f"is too large to be a secret key \\({(1 << 20) + 1} bytes\\)"):
        safefiles.read_checked(_file(tmp_path, 0o600, bytes((1 << 20) + 1)), "secret key", private=True)
    assert len(safefiles.read_checked(_file(tmp_path, 0o600, bytes(1 << 20)), "secret key", private=True)) == 1 << 20


def test_a_file_swapped_for_a_fifo_after_its_check_is_not_waited_on(tmp_path: Path, monkeypatch) -> None:
    """The open does not block on a FIFO that took the file's place between the check and the open (the open is
    non-blocking; the check on the open descriptor then refuses it). The race is made by the stat the check sees,
    that of the regular file the name held a moment before."""
    regular = _file(tmp_path, 0o600)
    fifo = tmp_path / "swapped"
    os.mkfifo(fifo, 0o600)
    real_stat = os.stat
    monkeypatch.setattr(safefiles.os, "stat", lambda path, *a, **k: real_stat(regular if Path(path) == fifo else path,
                                                                               *a, **k))
    outcome: list[BaseException | bytes] = []
    reader = threading.Thread(target=lambda: outcome.append(_try(lambda: safefiles.read_checked(
        fifo, "secret key", private=True))), daemon=True)
    reader.start()
    reader.join(5)
    if reader.is_alive():  # blocked in open(): let it go before failing
        os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
        reader.join(5)
        pytest.fail("read_checked blocked on a FIFO that replaced the file")
    assert isinstance(outcome[0], EncmcError), outcome
    assert str(outcome[0]).startswith(f"secret key {fifo} changed while it was being opened"), outcome


def _try(call):  # noqa: ANN001, ANN202
    try:
        return call()
    except BaseException as exc:  # noqa: BLE001 - the test looks at it
        return exc


def test_a_path_that_cannot_be_looked_up_is_one_line(tmp_path: Path) -> None:
    """Not "does not exist": a path through a regular file (ENOTDIR) says what the system said."""
    path = _file(tmp_path, 0o600) / "inside"
    with pytest.raises(KeyFileError) as info:
        safefiles.read_checked(path, "secret key", private=True, error=KeyFileError)
    assert (info.value.what, info.value.fix) == (f"cannot read secret key {path}: Not a directory", "check the path")
