"""`encmc record`, `encmc inspect` and `encmc export` end to end on real files, as a user runs them."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import assert_one_line_error, run_encmc


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    work = tmp_path_factory.mktemp("cli")
    assert run_encmc("keygen", "--bits", "128", "--out", "k", cwd=work).returncode == 0
    assert run_encmc("keygen", "--bits", "128", "--out", "other", cwd=work).returncode == 0
    (work / "figs").mkdir()
    proc = run_encmc("record", "--key", "k.key", "--scenario", "contact", "--duration", "6", "--out", "c.h5",
                     "--plot", "figs", "--json", cwd=work)
    assert proc.returncode == 0, proc.stderr
    (work / "record.json").write_text(proc.stdout)
    return work


def test_record_summary_and_figure(workdir: Path) -> None:
    summary = json.loads((workdir / "record.json").read_text())
    assert summary["steps"] == 300 and summary["scenario"] == "contact" and summary["bits"] == 128
    for name in ("loop_seconds", "step_median_ms", "step_p99_ms", "max_position_error", "rms_position_error",
                 "rms_force_sum", "rms_observer_error", "max_deviation_from_plaintext"):
        assert np.isfinite(summary[name])
    assert summary["step_p99_ms"] >= summary["step_median_ms"] > 0
    assert 0 < summary["max_deviation_from_plaintext"] < 1e-3
    figure = Path(workdir / summary["figures"][0])
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    import matplotlib.image as mpimg
    image = mpimg.imread(figure)
    assert image.shape[0] > 200 and image.shape[1] > 4 * image.shape[0]  # one row of four panels


def test_record_default_name_goes_to_archives(tmp_path: Path, workdir: Path) -> None:
    shutil.copy(workdir / "k.key", tmp_path / "k.key")
    proc = run_encmc("record", "--key", "k", "--duration", "0.2", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    made = list((tmp_path / "archives").glob("free-*.h5"))
    assert len(made) == 1 and str(made[0].name) in proc.stdout


def test_inspect_needs_no_key(tmp_path: Path, workdir: Path) -> None:
    shutil.copy(workdir / "c.h5", tmp_path / "c.h5")  # a folder with no key in it
    proc = run_encmc("inspect", "c.h5", "--json", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    assert report["format_version"] == 4 and report["key"]["bits"] == 128
    assert report["session"]["steps"] == 300 and all(c["ok"] for c in report["checks"])
    assert {s["name"] for s in report["signals"]} == {"theta", "tau_ext"}
    assert all(s["headroom_after_controller_bits"] > 40 for s in report["signals"])
    text = run_encmc("inspect", "c.h5", cwd=tmp_path)
    assert text.returncode == 0 and "[rad]" in text.stdout and "content digest" in text.stdout


def test_inspect_fails_on_a_damaged_archive(tmp_path: Path, workdir: Path) -> None:
    target = tmp_path / "bad.h5"
    shutil.copy(workdir / "c.h5", target)
    with h5py.File(target, "r+") as f:
        f["session"].attrs["Ts"] = 0.01
    before = target.read_bytes()
    proc = run_encmc("inspect", str(target))
    assert_one_line_error(proc, "content digest does not match")
    assert "FAILED" in proc.stdout
    assert target.read_bytes() == before


def test_export_csv_and_npz(workdir: Path) -> None:
    proc = run_encmc("export", "c.h5", "--key", "k.key", "--out", "c.csv", cwd=workdir)
    assert proc.returncode == 0, proc.stderr
    assert "columns t [s], theta [rad], tau_ext [N m]" in proc.stdout  # units are text, not markup
    table = np.genfromtxt(workdir / "c.csv", delimiter=",", names=True)
    assert table.dtype.names == ("t", "theta", "tau_ext") and len(table) == 300
    assert 0.45 < table["theta"].max() < 0.55  # pressed against the block at 0.5 rad
    assert table["tau_ext"].min() < -0.005  # the operator's push, seen by the leader's RFOB
    proc = run_encmc("export", "c.h5", "--key", "k.key", "--out", "c.npz", "--json", cwd=workdir)
    assert proc.returncode == 0, proc.stderr
    data = np.load(workdir / "c.npz")
    assert np.allclose(data["theta"], table["theta"], atol=1e-8)


def test_export_refuses_the_wrong_key_and_bad_outputs(workdir: Path) -> None:
    assert_one_line_error(run_encmc("export", "c.h5", "--key", "other.key", "--out", "w.csv", cwd=workdir),
                          "is not the archive's")
    assert_one_line_error(run_encmc("export", "c.h5", "--key", "k.pub", "--out", "w.csv", cwd=workdir),
                          "is a public key")
    assert_one_line_error(run_encmc("export", "c.h5", "--key", "k.key", "--out", "w.txt", cwd=workdir),
                          ".csv, .npz or .mcap")
    assert not (workdir / "w.csv").exists() and not (workdir / "w.txt").exists()
    (workdir / "exists.csv").write_text("keep")
    assert_one_line_error(run_encmc("export", "c.h5", "--key", "k.key", "--out", "exists.csv", cwd=workdir),
                          "already exists")
    assert (workdir / "exists.csv").read_text() == "keep"


@pytest.mark.parametrize("content, message", [(b"", "not an HDF5 file"), (b"junk" * 100, "not an HDF5 file")])
def test_every_command_rejects_a_non_archive(workdir: Path, tmp_path: Path, content: bytes, message: str) -> None:
    bad = tmp_path / "bad.h5"
    bad.write_bytes(content)
    assert_one_line_error(run_encmc("inspect", str(bad)), message)
    assert_one_line_error(run_encmc("export", str(bad), "--key", str(workdir / "k.key"), "--out",
                                    str(tmp_path / "o.csv")), message)
    assert bad.read_bytes() == content and not (tmp_path / "o.csv").exists()


def test_record_bad_arguments(workdir: Path, tmp_path: Path) -> None:
    """What tests/reliability/test_bad_input.py does not run (it has an unknown scenario, every bad duration, a
    public key as --key and an existing --out)."""
    key = str(workdir / "k.key")
    assert_one_line_error(run_encmc("record", "--key", key, "--set", "arm.nothing=1", "--out",
                                    str(tmp_path / "a.h5")), "unknown scenario parameter")
    assert_one_line_error(run_encmc("record", "--key", key, "--duration", "0.1", "--out", str(tmp_path / "a.h5"),
                                    "--plot", str(tmp_path / "no" / "folder")),
                          f"plot folder {tmp_path / 'no' / 'folder'} cannot be made: {tmp_path / 'no'} does not exist")
    assert list(tmp_path.iterdir()) == []


def test_a_plot_folder_that_does_not_exist_is_made(workdir: Path, tmp_path: Path) -> None:
    """As mkdir would make it: one new folder inside one that exists (the README's quick start relies on it)."""
    proc = run_encmc("record", "--key", str(workdir / "k.key"), "--duration", "0.2", "--out", "a.h5",
                     "--plot", "figs", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in (tmp_path / "figs").iterdir()) == ["a-saving.png"]


def test_record_realtime_and_sparse_report_what_they_did(workdir: Path, tmp_path: Path) -> None:
    proc = run_encmc("record", "--key", str(workdir / "k.key"), "--duration", "0.6", "--realtime", "--sparse",
                     "--out", str(tmp_path / "rt.h5"), "--json")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["steps"] == 30 and summary["sparse"] is True
    assert summary["deadline_misses"] >= 0 and summary["latency_median_ms"] > 0
    assert summary["latency_p99_ms"] >= summary["latency_median_ms"]
    assert "zero pattern" in proc.stderr  # --sparse says what it reveals
    replay = run_encmc("replay", str(tmp_path / "rt.h5"), "--key", str(workdir / "k.key"), "--realtime", "--json")
    assert replay.returncode == 0, replay.stderr
    assert "deadline_misses" in json.loads(replay.stdout)


def test_decrypted_outputs_are_written_for_the_key_holder_only(tmp_path: Path, sk128) -> None:
    """export --out and replay --out write the decrypted motion: mode 0600, as --truth and the secret key are
    (a lab's umask of 022 would otherwise publish it to every user of the machine)."""
    import stat

    from encmc_cli.crypto import keyfiles
    from encmc_cli.loops.recording import record_session
    from encmc_cli.sim.scenarios import get_scenario

    keyfiles.save_key_pair(sk128, tmp_path / "k")
    record_session(get_scenario("free").override({"duration": 0.2}), sk128, tmp_path / "a.h5")
    for args, out in ((["export", "a.h5", "--key", "k.key", "--out", "m.csv"], "m.csv"),
                      (["export", "a.h5", "--key", "k.key", "--out", "m.npz"], "m.npz"),
                      (["replay", "a.h5", "--key", "k.key", "--out", "r.csv"], "r.csv")):
        proc = run_encmc(*args, cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr
        assert stat.S_IMODE((tmp_path / out).stat().st_mode) == 0o600, out
