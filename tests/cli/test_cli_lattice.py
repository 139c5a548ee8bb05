"""The lattice scheme end to end, as a user runs it: keygen, record (a packed archive, format version 5), inspect,
export, the keyless edits, replay, signatures and --trust; the archive smaller than ElGamal's of the same session;
alterations and what the scheme does not do yet refused in one line."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import assert_one_line_error, run_encmc


@pytest.fixture(scope="module")
def lattice_run(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("lattice")
    assert run_encmc("keygen", "--scheme", "lattice", "--out", str(folder / "lat")).returncode == 0
    assert run_encmc("keygen", "--scheme", "lattice", "--out", str(folder / "other")).returncode == 0
    proc = run_encmc("record", "--key", str(folder / "lat.key"), "--scenario", "contact", "--duration", "3",
                     "--seed", "7", "--out", str(folder / "c.h5"), "--json", "--truth", str(folder / "t.npz"))
    assert proc.returncode == 0, proc.stderr
    (folder / "record.json").write_text(proc.stdout)
    return folder


def test_record_writes_a_packed_archive_that_inspect_checks_and_export_decrypts(lattice_run: Path) -> None:
    folder = lattice_run
    rec = json.loads((folder / "record.json").read_text())
    assert rec["scheme"] == "ckks" and rec["steps"] == 150 and rec["max_deviation_from_plaintext"] < 2e-3
    proc = run_encmc("inspect", str(folder / "c.h5"), "--json")
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    assert report["format_version"] == 5 and report["key"]["scheme"] == "ckks"
    assert report["key"]["fingerprint"] == rec["fingerprint"] and all(c["ok"] for c in report["checks"])
    assert [s["name"] for s in report["signals"]] == ["theta", "tau_ext"] and report["signals"][0]["blocks"] == 1
    with h5py.File(folder / "c.h5") as f:  # nothing of the motion in plaintext: only ciphertexts and metadata
        assert set(f["signals/theta"]) == {"ciphertexts", "offsets"}
    proc = run_encmc("export", str(folder / "c.h5"), "--key", str(folder / "lat.key"), "--out",
                     str(folder / "c.npz"), "--json")
    assert proc.returncode == 0, proc.stderr
    data, truth = np.load(folder / "c.npz"), np.load(folder / "t.npz")
    assert data["theta"].shape == (150,)
    # the leader's angle as its encoder read it (the truth's within its resolution) and τ̂e as estimated
    assert np.max(np.abs(data["theta"] - truth["theta_l"])) < 2e-3
    assert np.max(np.abs(data["tau_ext"])) < 3.0


def test_the_packed_archive_is_smaller_than_elgamals(lattice_run: Path, tmp_path: Path) -> None:
    """15 s at 50 Hz is one ciphertext per signal (about 160 KB each, seeded); ElGamal's 2048-bit rows are 512
    bytes a step per signal, with chunk padding."""
    assert run_encmc("keygen", "--out", str(tmp_path / "eg")).returncode == 0
    for name, key in (("eg.h5", tmp_path / "eg.key"), ("lat.h5", lattice_run / "lat.key")):
        proc = run_encmc("record", "--key", str(key), "--scenario", "free", "--out", str(tmp_path / name))
        assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "lat.h5").stat().st_size < (tmp_path / "eg.h5").stat().st_size


def test_an_altered_packed_archive_is_refused(lattice_run: Path, tmp_path: Path) -> None:
    altered = tmp_path / "altered.h5"
    altered.write_bytes((lattice_run / "c.h5").read_bytes())
    with h5py.File(altered, "r+") as f:
        data = f["signals/theta/ciphertexts"]
        data[1000] = (int(data[1000]) + 1) % 256  # rewritten through HDF5: its checksum is right, the digest not
    for command in (["inspect", str(altered)], ["export", str(altered), "--key", str(lattice_run / "lat.key"),
                                                "--out", str(tmp_path / "x.csv")]):
        assert_one_line_error(run_encmc(*command), "content digest does not match")
    assert not (tmp_path / "x.csv").exists()


def test_the_wrong_key_and_the_commands_that_take_no_packed_archive_are_refused(lattice_run: Path,
                                                                                  tmp_path: Path) -> None:
    archive, out = str(lattice_run / "c.h5"), str(tmp_path / "x.h5")
    assert_one_line_error(run_encmc("export", archive, "--key", str(lattice_run / "other.key"), "--out",
                                    str(tmp_path / "x.csv")), "is not the archive's")
    for command in (["scale", archive, "--alpha", "2,1", "--out", out], ["retime", archive, "--factor", "2", "--out",
                                                                        out]):
        assert_one_line_error(run_encmc(*command), "needs the public key file with its evaluation keys")
    assert_one_line_error(run_encmc("record", "--key", str(lattice_run / "lat.key"), "--controller",
                                    "tcp://127.0.0.1:9", "--out", out), "needs the service's public transport key")
    assert_one_line_error(run_encmc("record", "--key", str(lattice_run / "lat.key"), "--out",
                                    "encmc://127.0.0.1:9/x.h5"), "needs the memory service's public transport key")
    assert not Path(out).exists()


def test_blend_and_smooth_from_the_command_line_match_numpy_on_the_decrypted_motions(lattice_run: Path,
                                                                                      tmp_path: Path) -> None:
    """No secret key for the edits (the public key file only); export of each result equals NumPy's operation on
    the exports of the sources; a third product is refused, and nothing is written."""
    folder, key, pub = lattice_run, str(lattice_run / "lat.key"), str(lattice_run / "lat.pub")
    second = tmp_path / "d.h5"
    assert run_encmc("record", "--key", key, "--scenario", "free", "--duration", "3", "--out", str(second)).returncode \
        == 0
    blended, smoothed = tmp_path / "b.h5", tmp_path / "s.h5"
    for command in (["blend", str(folder / "c.h5"), str(second), "--weight", "0.3", "--public-key", pub, "--out",
                     str(blended)],
                    ["smooth", str(blended), "--taps", "0.25,0.5,0.25", "--public-key", pub, "--out", str(smoothed)]):
        proc = run_encmc(*command, "--json")
        assert proc.returncode == 0, proc.stderr
    plain = {}
    for name in ("c", "d", "b", "s"):
        path = folder / "c.h5" if name == "c" else tmp_path / f"{name}.h5"
        assert run_encmc("export", str(path), "--key", key, "--out", str(tmp_path / f"{name}.npz")).returncode == 0
        plain[name] = np.load(tmp_path / f"{name}.npz")
    for signal in ("theta", "tau_ext"):
        mix = 0.7 * plain["c"][signal] + 0.3 * plain["d"][signal]
        assert np.allclose(plain["b"][signal], mix, atol=1e-5)
        assert np.allclose(plain["s"][signal], np.convolve(mix, [0.25, 0.5, 0.25], mode="same"), atol=1e-5)
    report = json.loads(run_encmc("inspect", str(smoothed), "--json").stdout)
    assert [e["operation"] for e in report["history"]] == ["record", "blend", "smooth"]
    assert_one_line_error(run_encmc("smooth", str(smoothed), "--taps", "1", "--public-key", pub, "--out",
                                    str(tmp_path / "x.h5")), "none left")
    assert_one_line_error(run_encmc("smooth", str(blended), "--taps", "1,2", "--public-key", pub, "--out",
                                    str(tmp_path / "x.h5")), "odd number of finite taps")
    assert not (tmp_path / "x.h5").exists()


@pytest.mark.parametrize("damage", ["truncated", "overwritten"])
def test_a_damaged_packed_archive_is_one_line(lattice_run: Path, tmp_path: Path, damage: str) -> None:
    raw = bytearray((lattice_run / "c.h5").read_bytes())
    if damage == "truncated":
        raw = raw[: len(raw) // 2]
    else:  # the first kilobytes past the superblock: object headers, B-trees
        raw[512:8192] = bytes(len(raw[512:8192]))
    damaged = tmp_path / "d.h5"
    damaged.write_bytes(bytes(raw))
    for command in (["inspect", str(damaged)], ["export", str(damaged), "--key", str(lattice_run / "lat.key"), "--out",
                                                str(tmp_path / "x.csv")]):
        proc = run_encmc(*command)
        assert_one_line_error(proc)
        assert "internal error" not in proc.stderr
    assert not (tmp_path / "x.csv").exists()


def test_retime_twice_then_replay_with_figures_and_the_other_edits_in_time(lattice_run: Path, tmp_path: Path) -> None:
    """As a user: retime by 2 then by 0.5 (back to the source's length), the export equal to NumPy's interpolation
    of the source's; replay of the result with its figure; scale by α (kept encrypted), cut and concat, each
    checked against NumPy on the exports; a retime with no level left refused in one line."""
    from encmc_cli.memory.retime import schedule

    folder, key, pub = lattice_run, str(lattice_run / "lat.key"), str(lattice_run / "lat.pub")
    source = str(folder / "c.h5")
    once, twice = tmp_path / "r1.h5", tmp_path / "r2.h5"
    for command in (["retime", source, "--factor", "2", "--public-key", pub, "--out", str(once)],
                    ["retime", str(once), "--factor", "0.5", "--public-key", pub, "--out", str(twice)],
                    ["scale", source, "--alpha", "1.5,0.5", "--public-key", pub, "--out", str(tmp_path / "s.h5")],
                    ["cut", source, "--start", "1", "--end", "2.5", "--public-key", pub, "--out", str(tmp_path / "k.h5")],
                    ["concat", source, str(tmp_path / "k.h5"), "--public-key", pub, "--out", str(tmp_path / "j.h5")]):
        proc = run_encmc(*command, "--json")
        assert proc.returncode == 0, proc.stderr
    plain = {}
    for name, path in (("c", source), ("r2", twice), ("s", tmp_path / "s.h5"), ("k", tmp_path / "k.h5"),
                       ("j", tmp_path / "j.h5")):
        assert run_encmc("export", str(path), "--key", key, "--out", str(tmp_path / f"{name}.npz")).returncode == 0
        plain[name] = np.load(tmp_path / f"{name}.npz")

    def interpolated(x: np.ndarray, factor: float) -> np.ndarray:
        k, lam = schedule(len(x), factor)
        return (1 - lam) * x[k] + lam * x[k + 1]

    for signal, alpha in (("theta", 1.5), ("tau_ext", 0.5)):
        x = plain["c"][signal]
        assert np.allclose(plain["r2"][signal], interpolated(interpolated(x, 2.0), 0.5), atol=1e-5)
        assert np.allclose(plain["s"][signal], alpha * x, atol=1e-5)
        assert np.allclose(plain["k"][signal], x[50:125], atol=1e-5)
        assert np.allclose(plain["j"][signal], np.r_[x, x[50:125]], atol=1e-5)
    replayed = run_encmc("replay", str(twice), "--key", key, "--plot", str(tmp_path / "figs"), "--json")
    assert replayed.returncode == 0, replayed.stderr
    metrics = json.loads(replayed.stdout)
    assert metrics["scheme"] == "ckks" and metrics["steps"] == len(plain["r2"]["theta"])
    assert metrics["rms_reproduction_error"] < 0.01
    assert (tmp_path / "figs" / "r2-loading.png").stat().st_size > 10_000
    scaled = json.loads(run_encmc("replay", str(tmp_path / "s.h5"), "--key", key, "--json").stdout)
    assert np.allclose(scaled["alpha"], [1.5, 0.5], atol=1e-5)  # Enc(α) decrypted by the plant side
    assert_one_line_error(run_encmc("retime", str(twice), "--factor", "2", "--public-key", pub, "--out",
                                    str(tmp_path / "x.h5")), "none left")
    assert not (tmp_path / "x.h5").exists()


def test_signatures_trust_and_pins_on_lattice_archives(lattice_run: Path, tmp_path: Path) -> None:
    """A signed recording and a signed edit are trusted; an unsigned edit, one by another signer, a pin of another
    version and a signed archive whose metadata was altered (its content digest recomputed) are refused in one
    line, by replay, export and the edits alike, before anything is decrypted or written."""
    from encmc_cli.memory.format import content_digest, set_attr

    key, pub = str(lattice_run / "lat.key"), str(lattice_run / "lat.pub")
    for who in ("alice", "mallory"):
        assert run_encmc("signkey", "--out", str(tmp_path / who)).returncode == 0
    alice, alice_pub = str(tmp_path / "alice.sign"), str(tmp_path / "alice.sign.pub")
    signed, edited = tmp_path / "a.h5", tmp_path / "r.h5"
    proc = run_encmc("record", "--key", key, "--duration", "1", "--sign-key", alice, "--out", str(signed))
    assert proc.returncode == 0, proc.stderr
    proc = run_encmc("retime", str(signed), "--factor", "2", "--public-key", pub, "--trust", alice_pub, "--sign-key",
                     alice, "--out", str(edited))
    assert proc.returncode == 0, proc.stderr
    report = json.loads(run_encmc("inspect", str(edited), "--verify", "--trust", alice_pub, "--json").stdout)
    assert [e["signature"] for e in report["provenance"]] == ["valid", "valid"] and report["provenance"][-1]["trusted"]
    version = report["version"]
    for command in (["replay", str(edited), "--key", key, "--trust", alice_pub, "--pin", version],
                    ["export", str(edited), "--key", key, "--trust", alice_pub, "--out", str(tmp_path / "r.csv")]):
        proc = run_encmc(*command)
        assert proc.returncode == 0, proc.stderr
    unsigned, foreign = tmp_path / "u.h5", tmp_path / "m.h5"
    assert run_encmc("smooth", str(edited), "--taps", "0.5,0.5,0", "--public-key", pub, "--out",
                     str(unsigned)).returncode == 0
    assert run_encmc("cut", str(signed), "--end", "0.5", "--public-key", pub, "--sign-key",
                     str(tmp_path / "mallory.sign"), "--out", str(foreign)).returncode == 0
    out = str(tmp_path / "x.csv")
    assert_one_line_error(run_encmc("export", str(unsigned), "--key", key, "--trust", alice_pub, "--out", out),
                          "not signed")
    assert_one_line_error(run_encmc("replay", str(foreign), "--key", key, "--trust", alice_pub), "not a trusted key")
    assert_one_line_error(run_encmc("blend", str(foreign), str(foreign), "--weight", "0.5", "--public-key", pub,
                                    "--trust", alice_pub, "--out", str(tmp_path / "x.h5")), "not a trusted key")
    assert_one_line_error(run_encmc("replay", str(signed), "--key", key, "--pin", version), "not the pinned")
    altered = tmp_path / "altered.h5"
    altered.write_bytes(edited.read_bytes())
    with h5py.File(altered, "r+") as f:  # a larger declared bound, and the unkeyed digest recomputed to match
        set_attr(f["signals/theta"], "bound", 1e4)
        set_attr(f, "content_digest", content_digest(f))
    for command in (["export", str(altered), "--key", key, "--out", out], ["inspect", str(altered)],
                    ["retime", str(altered), "--factor", "2", "--public-key", pub, "--out", str(tmp_path / "x.h5")]):
        assert_one_line_error(run_encmc(*command), "manifest does not match")
    assert not Path(out).exists() and not (tmp_path / "x.h5").exists()


def test_scale_in_place_replaces_a_lattice_archive_whole_or_not_at_all(lattice_run: Path, tmp_path: Path) -> None:
    """``scale --in-place`` on a lattice archive: the same name holds the scaled motion (its export is α times
    the original's, θ by α_x and τ̂e by α_y), its history the scaling, its version is new; a scaling that fails (the
    wrong public key file, an α beyond the bound) leaves the file as it was, byte for byte, and no file beside it."""
    import shutil

    key, pub = str(lattice_run / "lat.key"), str(lattice_run / "lat.pub")
    archive = tmp_path / "c.h5"
    shutil.copy(lattice_run / "c.h5", archive)
    before = archive.read_bytes()
    assert run_encmc("export", str(archive), "--key", key, "--out", str(tmp_path / "before.csv")).returncode == 0
    for bad, needle in ((["--alpha", "2,0.5", "--public-key", str(lattice_run / "other.pub")], "not the archive's"),
                        (["--alpha", "50,1", "--public-key", pub], "bound")):
        assert_one_line_error(run_encmc("scale", str(archive), *bad, "--in-place"), needle)
        assert archive.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == ["before.csv",
                                                                                                   "c.h5"]
    proc = run_encmc("scale", str(archive), "--alpha", "2,0.5", "--public-key", pub, "--in-place", "--json")
    assert proc.returncode == 0, proc.stderr
    assert archive.read_bytes() != before and sorted(p.name for p in tmp_path.iterdir()) == ["before.csv", "c.h5"]
    assert run_encmc("export", str(archive), "--key", key, "--out", str(tmp_path / "after.csv")).returncode == 0
    old = np.genfromtxt(tmp_path / "before.csv", delimiter=",", names=True)
    new = np.genfromtxt(tmp_path / "after.csv", delimiter=",", names=True)
    thetas = [n for n in old.dtype.names if n.startswith("theta")]
    taus = [n for n in old.dtype.names if n.startswith("tau")]
    assert thetas and taus
    for name in thetas:
        np.testing.assert_allclose(new[name], 2 * old[name], atol=1e-4)
    for name in taus:
        np.testing.assert_allclose(new[name], 0.5 * old[name], atol=1e-4)
    info = json.loads(run_encmc("inspect", str(archive), "--json").stdout)
    assert [entry["operation"] for entry in info["history"]][-1] == "scale"


def test_scale_in_place_of_a_lattice_archive_follows_the_rules_of_an_edit_in_place(lattice_run: Path,
                                                                                     tmp_path: Path) -> None:
    """As ElGamal's (infra/inplace.py): through a symlink the target is edited and the link stays a link, the
    file's mode is kept, a file with another hard link is refused (the link would keep the old version), and one
    whose lock another program holds is refused as in use; a refusal changes nothing."""
    import fcntl
    import os
    import shutil

    pub = str(lattice_run / "lat.pub")
    real = tmp_path / "real.h5"
    shutil.copy(lattice_run / "c.h5", real)
    os.chmod(real, 0o640)
    link = tmp_path / "link.h5"
    link.symlink_to(real)
    before = real.read_bytes()
    proc = run_encmc("scale", str(link), "--alpha", "2,1", "--public-key", pub, "--in-place")
    assert proc.returncode == 0, proc.stderr
    assert link.is_symlink() and real.read_bytes() != before and (real.stat().st_mode & 0o777) == 0o640
    scaled = real.read_bytes()
    os.link(real, tmp_path / "other.h5")
    assert_one_line_error(run_encmc("scale", str(real), "--alpha", "2,1", "--public-key", pub, "--in-place"),
                          "other hard link")
    os.unlink(tmp_path / "other.h5")
    with open(real, "rb") as held:
        fcntl.flock(held, fcntl.LOCK_EX)
        assert_one_line_error(run_encmc("scale", str(real), "--alpha", "2,1", "--public-key", pub, "--in-place"),
                              "is in use")
    assert real.read_bytes() == scaled and sorted(p.name for p in tmp_path.iterdir()) == ["link.h5", "real.h5"]
