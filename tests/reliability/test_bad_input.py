"""Bad input, command by command: one clear line, a non-zero exit, no output, inputs byte-identical.

Every case runs in a folder of real files, the installed `encmc` or (for the matrix of every command against
every bad archive, and the bad factors) the public API it calls; afterwards the folder must hold exactly the
files it held before, byte for byte (so nothing was written under any name, and nothing stored was lost).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import warnings
from pathlib import Path

import h5py
import pytest

from encmc_cli import api
from encmc_cli.errors import EncmcError, ParameterError, WeakKeyWarning
from encmc_cli.memory import format as fmt
from encmc_cli.crypto import keyfiles, secret
from encmc_cli.loops.recording import record_session
from encmc_cli.sim.scenarios import get_scenario

from conftest import assert_one_line_error, run_encmc

@pytest.fixture(scope="module")
def lab(tmp_path_factory, sk128) -> Path:
    """good.h5 (recorded), k.key/k.pub (its key), other.key (another key), and every kind of bad archive."""
    root = tmp_path_factory.mktemp("lab")
    keyfiles.save_key_pair(sk128, root / "k")
    keyfiles.save_key_pair(secret.generate(128), root / "other")
    record_session(get_scenario("contact").override({"duration": 0.5}), sk128, root / "good.h5")
    good = (root / "good.h5").read_bytes()
    (root / "empty.h5").write_bytes(b"")
    (root / "truncated.h5").write_bytes(good[: len(good) // 3])
    (root / "text.h5").write_text("not an archive\n")
    with h5py.File(root / "good.h5") as f:
        offset = f["signals/theta/ciphertext"].id.get_chunk_info(0).byte_offset
    flipped = bytearray(good)
    flipped[offset + 5] ^= 0x20
    (root / "flipped.h5").write_bytes(bytes(flipped))
    damaged = bytearray(good)
    damaged[200] ^= 0x10  # in the root group's checksummed metadata: HDF5 cannot open "/" (inspect crashed here)
    (root / "metadata.h5").write_bytes(bytes(damaged))
    p = int(sk128.public.group.p)
    edits = {
        "newer.h5": lambda f: f.attrs.__setitem__("format_version", 7),
        "foreign.h5": lambda f: f.attrs.__setitem__("format", "somebody-else"),
        "nodata.h5": lambda f: f.__delitem__("signals/tau_ext/ciphertext"),
        "noattr.h5": lambda f: f["signals/theta"].attrs.__delitem__("unit"),
        "toolarge.h5": lambda f: f["signals/theta/ciphertext"].__setitem__(
            slice(2, 3), fmt.to_rows([p + 3], [5], 16)),
        "nonmember.h5": lambda f: f["signals/theta/ciphertext"].__setitem__(
            slice(2, 3), fmt.to_rows([p - fmt.from_rows(f["signals/theta/ciphertext"][2:3])[0][0]], [4], 16)),
    }
    for name, edit in edits.items():
        shutil.copy(root / "good.h5", root / name)
        with h5py.File(root / name, "r+") as f:
            edit(f)
    (root / "garbage.key").write_text("{not json")
    (root / "garbage.key").chmod(0o600)  # private, so that its content is what gets refused
    (root / "open.key").write_bytes((root / "k.key").read_bytes())
    (root / "open.key").chmod(0o644)
    os.mkfifo(root / "fifo.key", 0o600)  # reading it would block until a writer came: it must be refused unread
    (root / "keydir.key").mkdir()
    (root / "existing.csv").write_text("keep me\n")
    (root / "existing.h5").write_bytes(good)
    return root


def _snapshot(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def _bad(lab: Path, args: list[str], *needles: str) -> None:
    before = _snapshot(lab)
    proc = run_encmc(*args, cwd=lab)
    assert_one_line_error(proc, *needles)
    assert _snapshot(lab) == before, "a file was written, changed or removed"


BAD_ARCHIVES = {
    "missing.h5": "does not exist",
    "empty.h5": "not an HDF5 file",
    "truncated.h5": "",
    "text.h5": "not an HDF5 file",
    "flipped.h5": "fletcher32",
    "metadata.h5": "is damaged",
    "newer.h5": "version 7 is newer",
    "foreign.h5": "not an encmc motion archive",
    "nodata.h5": "dataset /signals/tau_ext/ciphertext is missing",
    "noattr.h5": "attribute 'unit' of /signals/theta is missing",
    "toolarge.h5": "step 2 is not a valid ciphertext",
    "nonmember.h5": "step 2 is not a valid ciphertext",
}
COMMANDS = {
    "inspect": lambda f: ["inspect", f],
    "export": lambda f: ["export", f, "--key", "k.key", "--out", "out.csv"],
    "scale": lambda f: ["scale", f, "--alpha", "2,1", "--out", "out.h5"],
    "scale-in-place": lambda f: ["scale", f, "--alpha", "2,1", "--in-place"],
    "replay": lambda f: ["replay", f, "--key", "k.key", "--out", "out.csv"],
}


def _inspect(path: Path) -> None:
    _, failure = api.inspect(path)
    if failure is not None:
        raise failure


#: The same commands through the public API (what the command line calls), in this process.
API_COMMANDS = {
    "inspect": _inspect,
    "export": lambda f: api.export(f, f.parent / "k.key", f.parent / "out.csv"),
    "scale": lambda f: api.scale(f, (2, 1), out=f.parent / "out.h5"),
    "scale-in-place": lambda f: api.scale(f, (2, 1), in_place=True),
    "replay": lambda f: api.replay(f, f.parent / "k.key", out=f.parent / "out.csv"),
}


def _needle(command: str, archive: str) -> str:
    if command.startswith("scale") and archive in ("toolarge.h5", "nonmember.h5"):
        # scale does not test subgroup membership (⊗ with Enc(α) preserves it: archives/README.md); the
        # edit is still caught, by the content digest, before anything is published
        return "content digest does not match"
    return BAD_ARCHIVES[archive]


@pytest.mark.parametrize("command", list(COMMANDS))
@pytest.mark.parametrize("archive", list(BAD_ARCHIVES))
def test_every_command_refuses_every_bad_archive(lab: Path, command: str, archive: str) -> None:
    """Through the API, every pair: an EncmcError (the command line's one line; anything else would be its
    'internal error'), saying what is wrong, with every file as it was."""
    before = _snapshot(lab)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", WeakKeyWarning)
        with pytest.raises(EncmcError) as caught:
            API_COMMANDS[command](lab / archive)
    assert _needle(command, archive) in str(caught.value), caught.value
    assert not isinstance(caught.value, ParameterError), "what a file holds is a failure (exit 1), not usage"
    assert _snapshot(lab) == before, "a file was written, changed or removed"


@pytest.mark.parametrize("archive", list(BAD_ARCHIVES))
def test_every_bad_archive_is_one_line_on_the_command_line(lab: Path, archive: str) -> None:
    """Each bad archive through the installed command: `inspect`, whose table once crashed on a damaged root
    group, and `inspect --json`, whose report names the error; exit 1 (a failure, not a usage error)."""
    before = _snapshot(lab)
    table = run_encmc("inspect", archive, cwd=lab)
    assert_one_line_error(table, BAD_ARCHIVES[archive])
    assert table.returncode == 1
    report = run_encmc("inspect", archive, "--json", cwd=lab)
    assert report.returncode == 1 and "Traceback" not in report.stderr
    payload = json.loads(report.stdout)
    assert BAD_ARCHIVES[archive] in payload["error"] and payload["fix"], payload
    assert _snapshot(lab) == before, "a file was written, changed or removed"


@pytest.mark.parametrize("args, needle", [
    (["export", "good.h5", "--key", "other.key", "--out", "out.csv"], "is not the archive's"),
    (["replay", "good.h5", "--key", "other.key"], "is not the archive's"),
    (["export", "good.h5", "--key", "k.pub", "--out", "out.csv"], "is a public key"),
    (["replay", "good.h5", "--key", "k.pub"], "is a public key"),
    (["record", "--key", "k.pub", "--out", "out.h5"], "is a public key"),
    (["selfcheck", "--key", "k.pub"], "is a public key"),
    (["record", "--key", "garbage.key", "--out", "out.h5"], "not a JSON key file"),
    (["export", "good.h5", "--key", "garbage.key", "--out", "out.csv"], "not a JSON key file"),
    (["replay", "good.h5", "--key", "garbage.key"], "not a JSON key file"),
    (["record", "--key", "keydir.key", "--out", "out.h5"], "cannot read key file"),
    (["record", "--key", "nokey.key", "--out", "out.h5"], "does not exist"),
    (["record", "--key", "fifo.key", "--out", "out.h5"], "not a regular file"),
    (["export", "good.h5", "--key", "fifo.key", "--out", "out.csv"], "not a regular file"),
    (["record", "--key", "open.key", "--out", "out.h5"], "readable by others"),
    (["record", "--key", "/dev/zero", "--out", "out.h5"], "not a regular file"),
])
def test_keys_wrong_malformed_or_unreadable(lab: Path, args: list[str], needle: str) -> None:
    _bad(lab, args, needle)


@pytest.mark.parametrize("args, needle", [
    (["record", "--key", "k.key", "--out", "existing.h5", "--duration", "0.1"], "already exists"),
    (["export", "good.h5", "--key", "k.key", "--out", "existing.csv"], "already exists"),
    (["scale", "good.h5", "--alpha", "2,1", "--out", "existing.h5"], "already exists"),
    (["replay", "good.h5", "--key", "k.key", "--out", "existing.csv"], "already exists"),
    (["keygen", "--bits", "128", "--out", "k"], "already exists"),
    (["record", "--key", "k.key", "--out", "nofolder/out.h5", "--duration", "0.1"], "does not exist"),
    (["record", "--key", "k.key", "--out", "existing.csv/out.h5", "--duration", "0.1"], "is a file, not a folder"),
    (["export", "good.h5", "--key", "k.key", "--out", "nofolder/out.csv"], "does not exist"),
    (["scale", "good.h5", "--alpha", "2,1", "--out", "keydir.key"], "is a folder"),
])
def test_outputs_that_exist_or_cannot_be_written(lab: Path, args: list[str], needle: str) -> None:
    _bad(lab, args, needle)


@pytest.mark.parametrize("alpha, needle", [
    ("0,1", "zero"), ("1,-0", "zero"), ("-0.0,-0.0", "zero"), ("nan,1", "not finite"), ("1,inf", "not finite"),
    ("1e300,1", "exceeds the declared"), ("two,1", "not a number"), ("", "not a number"), ("1,2,3", "not AX,AY"),
    ("1,-inf", "not finite"), ("20,1", "exceeds the declared"),
])
def test_bad_alpha(lab: Path, alpha: str, needle: str) -> None:
    """Through the API (tests/reliability/test_usage_errors.py runs such refusals through the command line)."""
    before = _snapshot(lab)
    with pytest.raises(ParameterError, match=needle):
        api.scale(lab / "good.h5", alpha, out=lab / "out.h5")
    assert _snapshot(lab) == before, "a file was written, changed or removed"


@pytest.mark.parametrize("args, needle", [
    (["scale", "good.h5", "--alpha", "2,1", "--gain", "1e30", "--out", "out.h5"], "plaintext space"),
    (["scale", "good.h5", "--alpha", "2,1", "--gain", "0", "--out", "out.h5"], "--gain"),
    (["scale", "good.h5", "--alpha", "2,1", "--gain", "nan", "--out", "out.h5"], "--gain"),
    (["record", "--key", "k.key", "--out", "out.h5", "--duration", "0.1", "--set", "gains.xi=1e30"],
     "plaintext space"),
    (["record", "--key", "k.key", "--out", "out.h5", "--duration", "0.1", "--set", "gains.phi=-1"], "gains"),
    (["record", "--key", "k.key", "--out", "out.h5", "--scenario", "mars"], "unknown scenario 'mars'"),
    (["replay", "good.h5", "--key", "k.key", "--scenario", "mars"], "unknown scenario 'mars'"),
    (["record", "--key", "k.key", "--out", "out.h5", "--duration", "0"], "duration"),
    (["record", "--key", "k.key", "--out", "out.h5", "--duration", "-5"], "duration"),
    (["record", "--key", "k.key", "--out", "out.h5", "--duration", "1e9"], "duration"),
    (["record", "--key", "k.key", "--out", "out.h5", "--duration", "inf"], "duration"),
    (["record", "--key", "k.key", "--out", "out.h5", "--duration", "soon"], "--duration"),
    (["record", "--key", "k.key", "--out", "out.h5", "--set", "arm.J"], "NAME=VALUE"),
    # within the range, but the simulated arm diverges to NaN at once ("internal error: cannot convert float NaN")
    (["record", "--key", "k.key", "--out", "out.h5", "--duration", "0.3", "--set", "arm.J=1e-100"], "safe stop"),
    (["replay", "good.h5", "--key", "k.key", "--set", "arm.J=1e-300"], "safe stop"),
    (["keygen", "--bits", "12", "--out", "new"], "--bits 12"),
    # a folder as the prefix: the files were written beside it, as somewhere.key and somewhere.pub
    (["keygen", "--bits", "128", "--out", "somewhere/"], "names a folder"),
    (["signkey", "--out", "keydir.key"], "names a folder"),
    (["demo", "--bits", "99999", "--out", "d"], "--bits 99999"),
])
def test_bad_numbers_and_names(lab: Path, args: list[str], needle: str) -> None:
    _bad(lab, args, needle)


def _parameter_sets(test) -> int:
    count = 1
    for mark in getattr(test, "pytestmark", []):
        if mark.name == "parametrize":
            count *= len(mark.args[1])
    return count


def test_case_count() -> None:
    """The closing note quotes this number: the bad-input cases this module defines."""
    tests = (test_every_command_refuses_every_bad_archive, test_every_bad_archive_is_one_line_on_the_command_line,
             test_keys_wrong_malformed_or_unreadable, test_outputs_that_exist_or_cannot_be_written, test_bad_alpha,
             test_bad_numbers_and_names)
    assert sum(_parameter_sets(t) for t in tests) == 126
