"""A user in a hurry: signals other than Ctrl-C, outputs that must never be written, strict JSON."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import pytest
from conftest import assert_one_line_error, record_lab, run_encmc

from encmc_cli import api
from encmc_cli.errors import EncmcError
from encmc_cli.memory import format as fmt


@pytest.fixture(scope="module")
def lab(tmp_path_factory) -> Path:
    return record_lab(tmp_path_factory.mktemp("outputs"))


def _encmc() -> list[str]:
    exe = Path(sys.executable).with_name("encmc")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "encmc_cli"]


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP], ids=["SIGTERM", "SIGHUP"])
def test_a_terminated_record_leaves_no_temporary_file(lab: Path, tmp_path: Path, sig: signal.Signals) -> None:
    """SIGTERM and SIGHUP left `.NAME.*.tmp` behind in encmc 0.1 (only SIGINT was handled)."""
    for name in ("lab.key", "lab.pub"):
        (tmp_path / name).write_bytes((lab / name).read_bytes())
    (tmp_path / "lab.key").chmod(0o600)
    proc = subprocess.Popen([*_encmc(), "record", "--key", "lab.key", "--duration", "600", "--out", "long.h5"],
                            cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not list(tmp_path.glob(".long.h5.*.tmp")) and time.monotonic() < deadline:
        time.sleep(0.05)  # the archive is being written
    assert list(tmp_path.glob(".long.h5.*.tmp")), "the record did not start"
    proc.send_signal(sig)
    _, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 128 + sig, stderr
    assert "Traceback" not in stderr and stderr.count("error:") == 1 and "interrupted" in stderr
    assert not list(tmp_path.glob(".long.h5.*")) and not (tmp_path / "long.h5").exists()


def test_an_interrupted_command_with_json_prints_the_error_object(lab: Path, tmp_path: Path) -> None:
    """--json promises {"error", "fix"} on stdout for every failure: Ctrl-C too (the one line on stderr stays)."""
    for name in ("lab.key", "lab.pub"):
        (tmp_path / name).write_bytes((lab / name).read_bytes())
    (tmp_path / "lab.key").chmod(0o600)
    proc = subprocess.Popen([*_encmc(), "record", "--key", "lab.key", "--duration", "600", "--out", "long.h5",
                             "--json"], cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not list(tmp_path.glob(".long.h5.*.tmp")) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert list(tmp_path.glob(".long.h5.*.tmp")), "the record did not start"
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stderr
    assert json.loads(stdout) == {"error": "interrupted; nothing was written under the requested name",
                                  "fix": "run the command again"}
    assert "Traceback" not in stderr and stderr.count("error:") == 1


def test_data_is_never_written_over_a_key_file(lab: Path) -> None:
    """`record --out lab.key --force` overwrote the secret key in encmc 0.1."""
    before = (lab / "lab.key").read_bytes()
    for out in ("lab.key", "lab.pub"):
        proc = run_encmc("record", "--key", "lab.key", "--duration", "0.1", "--out", out, "--force", cwd=lab)
        assert_one_line_error(proc, "is a key file")
    proc = run_encmc("export", "a.h5", "--key", "lab.key", "--out", "lab.key", "--force", cwd=lab)
    assert proc.returncode != 0
    assert (lab / "lab.key").read_bytes() == before


def test_no_key_of_any_kind_is_overwritten_by_data(lab: Path, tmp_path: Path) -> None:
    """Transport keys (.zkey, .zpub) were overwritten by record, scale and cut with --force, and so was any key
    under another name: a key is recognized by its content as well as by its name."""
    assert run_encmc("keygen", "--transport", "--out", "z", cwd=tmp_path).returncode == 0
    shutil.copy(lab / "lab.key", tmp_path / "renamed.h5")
    assert run_encmc("signkey", "--out", "signer", cwd=tmp_path).returncode == 0
    shutil.copy(tmp_path / "signer.sign", tmp_path / "signer.csv")
    keys = {name: (tmp_path / name).read_bytes() for name in ("z.zkey", "z.zpub", "renamed.h5", "signer.csv")}
    archive, key = lab / "a.h5", lab / "lab.key"
    assert_one_line_error(run_encmc("record", "--key", str(key), "--duration", "0.1", "--out", "z.zkey", "--force",
                                    cwd=tmp_path), "is a key file")
    for call in (lambda: api.scale(archive, 2, out=tmp_path / "z.zpub", edit=api.EditOptions(force=True)),  # the rest through the API
                 lambda: api.cut(archive, 0.1, None, out=tmp_path / "z.zkey", edit=api.EditOptions(force=True)),
                 lambda: api.scale(archive, 2, out=tmp_path / "renamed.h5", edit=api.EditOptions(force=True)),
                 lambda: api.export(archive, key, api.Outputs(tmp_path / "signer.csv", force=True))):
        with pytest.raises(EncmcError, match="is a key file"):
            call()
    assert {name: (tmp_path / name).read_bytes() for name in keys} == keys


def test_a_device_is_never_replaced_by_an_output(lab: Path, tmp_path: Path) -> None:
    """`--out` naming a device node replaced it with a regular file in encmc 0.1."""
    for name in ("pipe.h5", "pipe.csv"):
        os.mkfifo(tmp_path / name)
    assert_one_line_error(run_encmc("record", "--key", str(lab / "lab.key"), "--duration", "0.1", "--out",
                                    str(tmp_path / "pipe.h5"), "--force"), "not a regular file")
    assert_one_line_error(run_encmc("export", str(lab / "a.h5"), "--key", str(lab / "lab.key"), "--out",
                                    str(tmp_path / "pipe.csv"), "--force"), "not a regular file")
    assert (tmp_path / "pipe.h5").is_fifo() and (tmp_path / "pipe.csv").is_fifo()


def test_a_name_too_long_is_one_line(lab: Path) -> None:
    """Names of about 220 characters gave 'internal error: ENAMETOOLONG'."""
    name = "x" * 230 + ".h5"
    assert_one_line_error(run_encmc("record", "--key", "lab.key", "--duration", "0.1", "--out", name, cwd=lab),
                          "is too long")
    assert_one_line_error(run_encmc("scale", "a.h5", "--alpha", "2", "--out", name, cwd=lab), "is too long")


def test_default_archive_names_do_not_collide() -> None:
    from encmc_cli.api import default_archive_path

    names = {default_archive_path("free").name for _ in range(50)}
    assert len(names) > 1  # sub-second parts differ


def test_archives_that_is_a_file_is_one_line(lab: Path, tmp_path: Path) -> None:
    (tmp_path / "archives").write_text("not a folder")
    proc = run_encmc("record", "--key", str(lab / "lab.key"), "--duration", "0.1", cwd=tmp_path)
    assert_one_line_error(proc, "archives is a file, not a folder")


def _strict_json(text: str) -> dict:
    def refuse(constant: str) -> None:
        raise AssertionError(f"{constant} is not JSON")

    return json.loads(text, parse_constant=refuse)


def test_json_output_is_strict_even_with_nan_in_the_archive(lab: Path, tmp_path: Path) -> None:
    """`inspect --json` printed a bare NaN (invalid JSON) for a NaN attribute."""
    target = tmp_path / "nan.h5"
    target.write_bytes((lab / "a.h5").read_bytes())
    with h5py.File(target, "r+") as f:
        f["session"].attrs["duration"] = float("nan")
        f.attrs["content_digest"] = fmt.content_digest(f)
    proc = run_encmc("inspect", str(target), "--json")
    report = _strict_json(proc.stdout)
    assert report["session"]["duration"] is None


def test_help_shows_every_default_as_text() -> None:
    """Rich markup ate every "[default: …]" of the help texts in encmc 0.1."""
    proc = run_encmc("record", "--help", env={"COLUMNS": "200"})
    assert proc.returncode == 0
    text = " ".join(proc.stdout.split())
    assert "[default: scenario's]" in text and "[default: archives/NAME-TIME.h5]" in text
    assert "[default: free]" in text


@pytest.mark.parametrize("args", [["--gain", "1e303"], ["--alpha-bound", "1e308", "--gain", "1"]],
                         ids=["gain", "alpha-bound"])
def test_a_scaling_that_would_store_an_infinite_float_is_refused(tmp_path: Path, args) -> None:
    """encmc 0.1 wrote such an archive (and then called it damaged); with --in-place the only copy was lost.
    At 2048 bits the plaintext space has room for the bits, so only the float overflow stops it."""
    import encmc_cli as encmc

    target = tmp_path / "a.h5"
    encmc.record(encmc.generate_key(), encmc.build_scenario("free", duration=0.1, seed=1), out=target)
    before = target.read_bytes()
    proc = run_encmc("scale", str(target), "--alpha", "2", "--in-place", *args)
    assert_one_line_error(proc, "not finite")
    assert target.read_bytes() == before
    assert run_encmc("inspect", str(target)).returncode == 0
