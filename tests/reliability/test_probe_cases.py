"""Cases an outside probe of issue 14 found after the first round of fixes, one test per class of problem."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import assert_one_line_error, run_encmc, write_long_archive

from encmc_cli.crypto import keyfiles
from encmc_cli.memory import reader


def _encmc() -> list[str]:
    exe = Path(sys.executable).with_name("encmc")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "encmc_cli"]


@pytest.fixture(scope="module")
def lab(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("probe")
    write_long_archive(root, 48 * 1024)  # scaling it takes a few tenths of a second: interrupted anywhere
    (root / "source.h5").rename(root / "long.h5")
    return root


def _valid(path: Path) -> bool:
    try:
        reader.open_archive(path).close()
        return True
    except Exception:
        return False


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_signal_anywhere_in_scale_is_one_honest_line(lab: Path, sig: signal.Signals) -> None:
    """encmc 0.2.x: SIGSEGV now and then (KeyboardInterrupt raised inside HDF5's write callback), and 'nothing
    was written' printed after the file had been published."""
    started = time.perf_counter()
    assert subprocess.run([*_encmc(), "scale", "long.h5", "--alpha", "2", "--out", "timing.h5", "--force"],
                          cwd=lab, capture_output=True).returncode == 0
    duration = time.perf_counter() - started
    rng = random.Random(int(sig))
    for _ in range(8):
        target = lab / "o.h5"
        target.unlink(missing_ok=True)
        proc = subprocess.Popen([*_encmc(), "scale", "long.h5", "--alpha", "2", "--out", "o.h5"], cwd=lab,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        time.sleep(rng.uniform(0.3 * duration, 1.1 * duration))
        proc.send_signal(sig)
        _, stderr = proc.communicate(timeout=120)
        assert proc.returncode in (0, 128 + sig), (proc.returncode, stderr)  # never -11
        assert "Traceback" not in stderr and "internal error" not in stderr, stderr
        if proc.returncode == 0:
            assert _valid(target)
        elif "had been written" in stderr:
            assert _valid(target), stderr
        else:
            assert "nothing was written" in stderr and not target.exists(), stderr
        assert not [p for p in lab.iterdir() if p.name.startswith(".o.h5.")]


def test_an_unwritable_stderr_does_not_stop_a_command(lab: Path, tmp_path: Path) -> None:
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full")
    proc = subprocess.run(["sh", "-c", " ".join(_encmc()) + " keygen --bits 128 --out w 2>/dev/full"],
                          cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and (tmp_path / "w.key").is_file() and (tmp_path / "w.pub").is_file()


@pytest.mark.parametrize("args, needle", [
    (["keygen", "--bits", "128", "--out", ""], "names no file"),
    (["signkey", "--out", ""], "names no file"),
    (["keygen", "--bits", "128", "--out", "alice.sign", "--force"], "ends in .sign"),
    (["demo", "--bits", "128", "--quick", "--out", "k.pub"], "is a file, not a folder"),
    (["record", "--key", "k.key", "--seed", "1", "--set", "trajectory.seed=2"], "both given"),
    (["record", "--key", "k.key", "--duration", "1", "--set", "duration=2"], "both given"),
    (["record", "--key", "k.key", "--set", "arm.J=1e-4", "--set", "arm.J=2e-4"], "given twice"),
    (["record", "--key", "k.key", "--duration", "0.2", "--set", "gains.xi=1e-3", "--out", "x.h5"], "safe stop"),
    (["replay", "long.h5", "--key", "k.key", "--set", "duration=1"], "cannot be set"),
    (["scale", "long.h5", "--alpha", "1.4", "--gain", "1", "--out", "x.h5"], "would be stored as 1"),
    (["scale", "long.h5", "--alpha", "2", "--out", "d" * 300 + "/x.h5"], "too long"),
    (["inspect", "d" * 300 + ".h5"], "too long"),
    (["scale", "loop.h5", "--alpha", "2", "--in-place"], ""),
    (["scale", "long.h5", "--alpha", "2", "--out", "x.h5", "--plot", "."], "No such option"),
])
def test_more_bad_input_is_one_line(lab: Path, args: list[str], needle: str) -> None:
    loop = lab / "loop.h5"
    if not loop.is_symlink():
        loop.symlink_to(lab / "loop.h5")
    proc = run_encmc(*args, cwd=lab)
    assert_one_line_error(proc, needle)
    assert "internal error" not in proc.stderr
    assert not (lab / "x.h5").exists()


def test_a_hostile_folder_named_like_a_stale_temporary_file_does_not_block_the_output(lab: Path,
                                                                                   tmp_path: Path) -> None:
    for name in ("k.key", "k.pub"):
        (tmp_path / name).write_bytes((lab / name).read_bytes())
    (tmp_path / "k.key").chmod(0o600)
    host = __import__("encmc_cli.infra.atomic", fromlist=["_host"])._host()
    (tmp_path / f".o.h5.{host}.999999.abcd.tmp").mkdir()  # a dead writer's pid, but a folder
    proc = run_encmc("record", "--key", "k.key", "--duration", "0.1", "--out", "o.h5", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / f".o.h5.{host}.999999.abcd.tmp").is_dir()  # not ours: left alone


def test_a_key_file_with_an_enormous_integer_is_one_line(tmp_path: Path) -> None:
    (tmp_path / "big.pub").write_text('{"format": "encmc-key", "bits": ' + "9" * 100000 + "}")
    (tmp_path / "v.pub").write_text('{"format": "encmc-key", "version": true}')
    for name in ("big.pub", "v.pub"):
        proc = run_encmc("inspect", "nothing.h5", "--verify", "--trust", name, cwd=tmp_path)
        assert proc.returncode != 0 and "internal error" not in proc.stderr, proc.stderr
    from encmc_cli.errors import KeyFileError
    for name in ("big.pub", "v.pub"):
        with pytest.raises(KeyFileError):
            keyfiles.load_public_key(tmp_path / name)


@pytest.mark.parametrize("args, code", [
    (["scale", "long.h5", "--alpha", "0", "--out", "x.h5", "--json"], 2),
    (["scenarios", "nosuch", "--json"], 2),  # an unknown name: a usage error
    (["inspect", "missing.h5", "--json"], 1),
    # Typer's own usage errors: a value its type refuses, an unknown option, a missing one
    (["scale", "long.h5", "--alpha", "2", "--gain", "abc", "--out", "x.h5", "--json"], 2),
    (["record", "--key", "k.key", "--bogus", "--json"], 2),
    (["scale", "long.h5", "--out", "x.h5", "--json"], 2),
])
def test_json_errors_are_objects_on_stdout(lab: Path, args: list[str], code: int) -> None:
    proc = run_encmc(*args, cwd=lab)
    assert proc.returncode == code, proc.stderr
    payload = json.loads(proc.stdout)
    assert isinstance(payload, dict) and payload["error"] and payload["fix"], proc.stdout
    assert_one_line_error(proc)


def test_json_after_a_double_dash_is_an_argument_not_the_option(lab: Path) -> None:
    proc = run_encmc("inspect", "--bogus", "--", "--json", cwd=lab)
    assert proc.returncode == 2 and proc.stdout == "", proc.stdout
    assert_one_line_error(proc, "--bogus")


#: Every class of bad number scale takes: α not a number, not finite, zero, not a pair, beyond its bound, per joint
#: malformed, rounding to zero or stored too coarsely; γ_α and the α bound not positive and finite.
_BAD_SCALE = [dict(alpha="nan"), dict(alpha="inf"), dict(alpha="abc"), dict(alpha="0"), dict(alpha="1,2,3"),
              dict(alpha="11"), dict(alpha="yaw=2;3"), dict(alpha="2", gain=float("nan")), dict(alpha="2", gain=-1.0),
              dict(alpha="2", alpha_bound=0.0), dict(alpha="2", alpha_bound=float("nan")), dict(alpha="1e-9"),
              dict(alpha="1.4", gain=1.0), dict(alpha="2", gain=1e308),
              dict(alpha="1e200", alpha_bound=1e200, gain=1e200)]


@pytest.mark.parametrize("bad", _BAD_SCALE, ids=lambda bad: ",".join(f"{k}={v}" for k, v in bad.items()))
def test_every_bad_number_given_to_scale_is_a_parameter_error(lab: Path, bad: dict) -> None:
    """A ParameterError, which the command line turns into exit 2, as for Typer's own checks of an option."""
    from encmc_cli import api
    from encmc_cli.errors import ParameterError

    with pytest.raises(ParameterError):
        api.scale(lab / "long.h5", out=lab / "x.h5", **bad)
    assert not (lab / "x.h5").exists()


@pytest.mark.parametrize("option", [["--alpha", "nan"], ["--alpha", "abc"], ["--alpha", "11"],
                                    ["--alpha", "2", "--gain", "-1"], ["--alpha", "2", "--alpha-bound", "0"],
                                    ["--alpha", "1.4", "--gain", "1"]])
def test_a_bad_number_given_to_scale_exits_2(lab: Path, option: list[str]) -> None:
    proc = run_encmc("scale", "long.h5", *option, "--out", "x.h5", cwd=lab)
    assert proc.returncode == 2, proc.stderr
    assert_one_line_error(proc)
    assert not (lab / "x.h5").exists()


def test_the_alpha_bound_a_refusal_suggests_is_one_that_is_accepted(lab: Path) -> None:
    proc = run_encmc("scale", "long.h5", "--alpha", "10.0000001", "--out", "x.h5", cwd=lab)
    assert_one_line_error(proc, "--alpha-bound 10.0000001 or more")
    proc = run_encmc("scale", "long.h5", "--alpha", "10.0000001", "--alpha-bound", "10.0000001", "--out",
                     "suggested.h5", "--json", cwd=lab)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["alpha_bound"] == 10.0000001


@pytest.mark.parametrize("args, name", [
    (["record", "--key", "k.key", "--duration", "0.1"], "x.npz"), (["scale", "long.h5", "--alpha", "2"], "x.csv"),
    (["cut", "long.h5", "--end", "1"], "x.PNG"), (["concat", "long.h5", "long.h5"], "x.json"),
    (["retime", "long.h5", "--factor", "2"], "x.pub")])
def test_an_archive_is_never_written_under_another_formats_name(lab: Path, args: list[str], name: str) -> None:
    proc = run_encmc(*args, "--out", name, cwd=lab)
    assert_one_line_error(proc, "an archive is HDF5", "x.h5")
    assert proc.returncode == 2
    assert not (lab / name).exists() and not (lab / "x.h5").exists()


@pytest.mark.parametrize("suffix", [".npz", ".csv", ".npy", ".PNG", ".pdf", ".svg", ".json", ".txt", ".key", ".pub",
                                    ".sign", ".zkey", ".zpub", ".csv "])
def test_every_other_formats_suffix_is_refused_for_an_archive(lab: Path, suffix: str) -> None:
    from encmc_cli import api
    from encmc_cli.errors import EncmcError

    with pytest.raises(EncmcError, match="an archive is HDF5; name it x.h5$"):
        api.scale(lab / "long.h5", 2, out=lab / f"x{suffix}")
    assert not (lab / f"x{suffix}").exists()
    with pytest.raises(EncmcError, match="name it x.h5$"):  # not x.h5.h5
        api.scale(lab / "long.h5", 2, out=lab / f"x.h5{suffix}")


def test_a_replay_samples_at_the_archives_period_unless_told_otherwise(lab: Path, tmp_path: Path) -> None:
    archive = tmp_path / "fast.h5"
    proc = run_encmc("record", "--key", str(lab / "k.key"), "--duration", "0.2", "--set", "controller.Ts=0.004",
                     "--out", str(archive))
    assert proc.returncode == 0, proc.stderr
    proc = run_encmc("replay", str(archive), "--key", str(lab / "k.key"), "--json")
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["steps"] == 50
    proc = run_encmc("replay", str(archive), "--key", str(lab / "k.key"), "--set", "controller.Ts=0.02")
    assert_one_line_error(proc, "sampled at Ts = 0.004 s")
    assert proc.returncode == 2  # the option does not fit the archive: a usage error


def test_a_pdf_that_exists_is_refused_before_any_work(lab: Path, tmp_path: Path) -> None:
    for name in ("k.key", "k.pub"):
        (tmp_path / name).write_bytes((lab / name).read_bytes())
    (tmp_path / "k.key").chmod(0o600)
    (tmp_path / "figs").mkdir()
    (tmp_path / "figs" / "r-saving.pdf").write_text("keep")
    proc = run_encmc("record", "--key", "k.key", "--duration", "0.2", "--out", "r.h5", "--plot", "figs", "--pdf",
                     cwd=tmp_path)
    assert_one_line_error(proc, "already exists")
    assert not (tmp_path / "r.h5").exists() and not (tmp_path / "figs" / "r-saving.png").exists()
    assert (tmp_path / "figs" / "r-saving.pdf").read_text() == "keep"


@pytest.mark.parametrize("make", ["fifo", "folder"])
def test_install_completion_refuses_what_would_hang_or_break(tmp_path: Path, make: str) -> None:
    home = tmp_path / "home"
    home.mkdir()
    if make == "fifo":
        os.mkfifo(home / ".bashrc")
    else:
        (home / ".bashrc").mkdir()
    proc = run_encmc("--install-completion", "bash", env={"HOME": str(home), "SHELL": "/bin/bash"}, timeout=60)
    assert_one_line_error(proc, "not a regular file")


@pytest.mark.parametrize("args", [["--set", "arm.J=-1"], ["--set", "controller.Ts=nan"], ["--set", "substeps=2.5"],
                                  ["--set", "arm.J=1e-4", "--set", "arm.J=2e-4"], ["--seed", "1", "--set",
                                                                                    "trajectory.seed=2"]])
def test_a_bad_parameter_is_a_usage_error(lab: Path, args: list[str]) -> None:
    proc = run_encmc("record", "--key", "k.key", "--out", "x.h5", *args, cwd=lab)
    assert proc.returncode == 2, proc.stderr
    assert_one_line_error(proc)
    assert not (lab / "x.h5").exists()


def test_an_edit_in_place_never_drops_a_file_published_meanwhile(lab: Path, tmp_path: Path) -> None:
    """`record --force` or `scale --out X --force` take no lock: a file they publish during an edit in place of X
    must survive the edit (the editor checks, before replacing, that X is still the file it read)."""
    for attempt in range(5):
        target = tmp_path / "x.h5"
        target.write_bytes((lab / "long.h5").read_bytes())
        replacement = tmp_path / "other.h5"
        replacement.write_bytes((lab / "long.h5").read_bytes())
        proc = subprocess.Popen([*_encmc(), "scale", "x.h5", "--alpha", "2", "--in-place"], cwd=tmp_path,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 30
        while proc.poll() is None and time.monotonic() < deadline and not list(tmp_path.glob(".x.h5.*.tmp")):
            time.sleep(0.01)  # until the editor writes its new version: it has locked and read the file
        if proc.poll() is not None:
            continue  # finished before the replacement: try again
        os.replace(replacement, target)  # what another writer's publish does
        marker = target.stat().st_ino
        _, stderr = proc.communicate(timeout=120)
        assert proc.returncode == 1, stderr
        assert_one_line_error(subprocess.CompletedProcess([], 1, "", stderr), "was replaced by another program")
        assert target.stat().st_ino == marker  # the other writer's file is the one there
        return
    pytest.skip("the edit was always faster than the replacement on this machine")


@pytest.mark.skipif(os.geteuid() == 0, reason="root syncs any folder")
def test_a_folder_that_cannot_be_synced_does_not_undo_a_replacement(lab: Path, tmp_path: Path) -> None:
    folder = tmp_path / "d"
    folder.mkdir()
    archive = folder / "a.h5"
    archive.write_bytes((lab / "long.h5").read_bytes())
    folder.chmod(0o333)  # writable and searchable, not readable: the folder's fsync cannot open it
    try:
        proc = run_encmc("scale", str(archive), "--alpha", "2", "--out", str(folder / "b.h5"), cwd=lab)
        assert proc.returncode == 0, proc.stderr
    finally:
        folder.chmod(0o755)
    assert _valid(folder / "b.h5") and _valid(archive)
