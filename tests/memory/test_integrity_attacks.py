"""Attacks on the memory's integrity by someone who can write to an archive (and knows its public key).

Each passed encmc 0.1's checks (or ran the follower first and complained afterwards); each must now be refused,
with one line naming the entry and why, before any row is used.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import assert_one_line_error, beside_weak_key_warnings, run_encmc

import encmc_cli as encmc
from encmc_cli.errors import ArchiveError
from encmc_cli.memory import format as fmt


@pytest.fixture(scope="module")
def lab(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("lab")
    for args in (["keygen", "--bits", "128", "--out", "k"], ["signkey", "--out", "alice"],
                 ["signkey", "--out", "mallory"],
                 ["record", "--key", "k.key", "--duration", "0.6", "--seed", "4", "--out", "rec.h5",
                  "--sign-key", "alice.sign"]):
        proc = run_encmc(*args, cwd=root)
        assert proc.returncode == 0, proc.stderr
    return root


def _copy(lab: Path, tmp_path: Path, name: str = "rec.h5") -> Path:
    target = tmp_path / name
    shutil.copy(lab / "rec.h5", target)
    for key in ("k.key", "k.pub", "alice.sign.pub", "mallory.sign", "mallory.sign.pub"):
        shutil.copy(lab / key, tmp_path / key)
    (tmp_path / "k.key").chmod(0o600)
    return target


def _forge(path: Path, edit) -> None:
    """The attacker's edit, and the unkeyed content digest recomputed, as anyone can."""
    with h5py.File(path, "r+") as f:
        edit(f)
        f.attrs["content_digest"] = fmt.content_digest(f)


def _trusted(path: Path, *extra: str):
    return run_encmc("inspect", path.name, "--verify", "--trust", "alice.sign.pub", *extra, cwd=path.parent)


def test_the_honest_archive_passes_with_trust(lab: Path, tmp_path: Path) -> None:
    path = _copy(lab, tmp_path)
    proc = _trusted(path, "--json")
    assert proc.returncode == 0, proc.stderr
    (entry,) = json.loads(proc.stdout)["provenance"]
    assert entry["trusted"] and entry["metadata"] is True and entry["signature"] == "valid"


def test_a_stripped_signature_fails_trust(lab: Path, tmp_path: Path) -> None:
    path = _copy(lab, tmp_path)

    def strip(f: h5py.File) -> None:
        for name in ("signature", "signer"):
            del f["history/0000"].attrs[name]

    _forge(path, strip)
    assert_one_line_error(_trusted(path), "history entry 0 (record)", "not signed")
    assert run_encmc("inspect", path.name, "--verify", cwd=tmp_path).returncode == 0  # unsigned, but intact


def test_an_appended_unsigned_edit_fails_trust(lab: Path, tmp_path: Path) -> None:
    path = _copy(lab, tmp_path)
    assert run_encmc("scale", path.name, "--alpha", "3", "--in-place", cwd=tmp_path).returncode == 0
    assert_one_line_error(_trusted(path), "history entry 1 (scale)", "not signed")


def test_an_edit_signed_by_the_attackers_own_key_fails_trust(lab: Path, tmp_path: Path) -> None:
    path = _copy(lab, tmp_path)
    proc = run_encmc("scale", path.name, "--alpha", "3", "--in-place", "--sign-key", "mallory.sign", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert_one_line_error(_trusted(path), "history entry 1 (scale)", "not a trusted key")


@pytest.mark.parametrize("edit, needle", [
    (lambda f: f["signals/theta"].attrs.__setitem__("gain", f["signals/theta"].attrs["gain"] / 3),
     "manifest does not match"),
    (lambda f: fmt.set_attr(f["session"], "scenario", "contact"), "manifest does not match"),
    (lambda f: f["session"].attrs.__setitem__("Ts", 0.01), "manifest does not match"),
    (lambda f: f["signals/tau_ext"].attrs.__setitem__("bound", 1.0), "manifest does not match"),
    # a larger bound no longer fits the stored magnitude bits: refused by the reader before the history is read
    (lambda f: f["signals/tau_ext"].attrs.__setitem__("bound", 200.0), "is not a valid bound for its gain"),
], ids=["gain", "scenario", "Ts", "bound", "bound-beyond-bits"])
def test_metadata_that_decoding_uses_is_covered_by_the_signature(lab: Path, tmp_path: Path, edit, needle) -> None:
    """Dividing θ's gain by 3 (export and replay would then give 3θ) passed '--verify --trust' in encmc 0.1."""
    path = _copy(lab, tmp_path)
    _forge(path, edit)
    assert_one_line_error(_trusted(path), needle)
    assert_one_line_error(run_encmc("inspect", path.name, "--verify", cwd=tmp_path), needle)


@pytest.mark.parametrize("command", [
    ["replay", "rec.h5", "--key", "k.key", "--trust", "alice.sign.pub", "--out", "out.csv"],
    ["export", "rec.h5", "--key", "k.key", "--trust", "alice.sign.pub", "--out", "out.csv"],
    ["scale", "rec.h5", "--alpha", "2", "--trust", "alice.sign.pub", "--out", "out.h5"],
], ids=["replay", "export", "scale"])
def test_commands_with_trust_refuse_before_any_work(lab: Path, tmp_path: Path, command: list[str]) -> None:
    path = _copy(lab, tmp_path)
    assert run_encmc(*command, cwd=tmp_path).returncode == 0  # the honest archive passes
    for out in tmp_path.glob("out.*"):
        out.unlink()
    _forge(path, lambda f: f["signals/theta"].attrs.__setitem__("gain", f["signals/theta"].attrs["gain"] / 3))
    before = path.read_bytes()
    assert_one_line_error(run_encmc(*command, cwd=tmp_path), "manifest does not match")
    assert not list(tmp_path.glob("out.*")) and path.read_bytes() == before
    unsigned = _copy(lab, tmp_path, "other.h5")
    _forge(unsigned, lambda f: [f["history/0000"].attrs.__delitem__(n) for n in ("signature", "signer")])
    shutil.copy(unsigned, path)
    assert_one_line_error(run_encmc(*command, cwd=tmp_path), "not signed")


@pytest.mark.parametrize("command", [
    ["replay", "rec.h5", "--key", "k.key", "--out", "out.csv"],
    ["export", "rec.h5", "--key", "k.key", "--out", "out.csv"],
    ["scale", "rec.h5", "--alpha", "2", "--out", "out.h5"],
    ["retime", "rec.h5", "--factor", "2", "--out", "out.h5"],
], ids=["replay", "export", "scale", "retime"])
def test_a_signature_present_is_verified_without_trust_too(lab: Path, tmp_path: Path, command: list[str]) -> None:
    """Without --trust an absent signature is allowed, but one that is there is checked: an INVALID signature or
    a signed manifest that no longer matches is refused by every command, before any work (encmc 0.4 accepted
    both in silence, while 'inspect --verify' exited 1 on them)."""
    path = _copy(lab, tmp_path)
    _forge(path, lambda f: f["signals/theta"].attrs.__setitem__("gain", f["signals/theta"].attrs["gain"] / 3))
    assert_one_line_error(run_encmc(*command, cwd=tmp_path), "manifest does not match")
    path = _copy(lab, tmp_path)
    with h5py.File(path, "r") as f:
        signature = str(fmt.plain(f["history/0000"].attrs["signature"]))
    flipped = ("0" if signature[0] != "0" else "1") + signature[1:]
    _forge(path, lambda f: fmt.set_attr(f["history/0000"], "signature", flipped))
    assert_one_line_error(run_encmc(*command, cwd=tmp_path), "signature is INVALID")
    assert not list(tmp_path.glob("out.*"))
    unsigned = _copy(lab, tmp_path)  # no signature at all: allowed without --trust
    _forge(unsigned, lambda f: [f["history/0000"].attrs.__delitem__(n) for n in ("signature", "signer")])
    proc = run_encmc(*command, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr


def test_replay_verifies_the_content_before_the_first_step(lab: Path, tmp_path: Path) -> None:
    """An archive multiplied by Enc(2) with a stale digest: encmc 0.1 ran its steps before the digest failed."""
    path = _copy(lab, tmp_path)
    key = encmc.load_key(tmp_path / "k.key")
    doubled = encmc.scale(path, 2, out=tmp_path / "doubled.h5")
    with h5py.File(doubled.archive, "r+") as f, h5py.File(path) as g:
        f.attrs["content_digest"] = g.attrs["content_digest"]  # stale: the original's
    steps = []
    with pytest.raises(ArchiveError, match="content digest does not match"):
        encmc.replay(doubled.archive, key, loop=encmc.Loop(on_step=lambda done, total: steps.append(done)))
    assert steps == []


def test_rows_read_in_the_loop_are_checked_against_the_verified_pass(lab: Path, tmp_path: Path) -> None:
    """The loop reads rows again after the verifying pass; each block must match what was verified (here the
    remembered digest of one block is made to differ, as a file changed between the passes would)."""
    from encmc_cli.loops.loading import loading_steps
    from encmc_cli.memory.reader import open_archive

    path = _copy(lab, tmp_path)
    key = encmc.load_key(tmp_path / "k.key")
    scenario = encmc.build_scenario("free", duration=0.6)
    with open_archive(path) as archive:  # verified in full: pinned
        assert archive.pinned
        assert len(list(loading_steps(scenario, key, archive))) == 30  # the honest bytes pass
        archive._pins["theta"][0] = bytes(32)
        used = []
        with pytest.raises(ArchiveError, match="changed near step 0 after it was verified"):
            for k, *_ in loading_steps(scenario, key, archive):
                used.append(k)
        assert used == []


def test_version_1_archives_read_and_say_their_metadata_is_not_signed() -> None:
    reference = Path(__file__).resolve().parents[1] / "data" / "reference-v1.h5"
    proc = run_encmc("inspect", str(reference), "--verify")
    assert proc.returncode == 0, proc.stderr
    assert "metadata not signed" in proc.stdout
    report = json.loads(run_encmc("inspect", str(reference), "--verify", "--json").stdout)
    assert report["provenance"][-1]["metadata"] is None
    assert np.isfinite(report["signals"][0]["gain"])


def test_trust_on_inspect_implies_verify(lab: Path, tmp_path: Path) -> None:
    """`inspect --trust K` without --verify exited 0 on a tampered archive; asking for trust now verifies."""
    path = _copy(lab, tmp_path)
    _forge(path, lambda f: [f["history/0000"].attrs.__delitem__(n) for n in ("signature", "signer")])
    assert_one_line_error(run_encmc("inspect", path.name, "--trust", "alice.sign.pub", cwd=tmp_path), "not signed")


def test_signing_an_unverified_source_warns(lab: Path, tmp_path: Path) -> None:
    path = _copy(lab, tmp_path)
    shutil.copy(lab / "alice.sign", tmp_path / "alice.sign")
    (tmp_path / "alice.sign").chmod(0o600)
    proc = run_encmc("scale", path.name, "--alpha", "2", "--out", "s.h5", "--sign-key", "alice.sign", cwd=tmp_path)
    assert proc.returncode == 0 and "warning: --sign-key without --trust" in proc.stderr
    proc = run_encmc("scale", path.name, "--alpha", "2", "--out", "t.h5", "--sign-key", "alice.sign", "--trust",
                     "alice.sign.pub", cwd=tmp_path)
    assert proc.returncode == 0 and beside_weak_key_warnings(proc.stderr) == [], proc.stderr


def test_the_targets_a_replay_decrypts_are_the_verified_rows(lab: Path, tmp_path: Path) -> None:
    """After the loop the plant side decrypts the archive to compare; those reads are pinned too."""
    from encmc_cli.memory.reader import open_archive
    from encmc_cli.roles.plant import decrypt_signals

    path = _copy(lab, tmp_path)
    key = encmc.load_key(tmp_path / "k.key")
    with open_archive(path) as archive:
        assert decrypt_signals(archive, key)["theta"].shape == (30,)
        archive._pins["tau_ext"][0] = bytes(32)
        with pytest.raises(ArchiveError, match="after it was verified"):
            decrypt_signals(archive, key)


@pytest.mark.parametrize("trust", [True, False], ids=["with-trust", "signed-without-trust"])
def test_the_signed_manifest_is_checked_before_a_byte_of_data_is_read(lab: Path, tmp_path: Path, trust: bool) -> None:
    """θ's gain altered and the data behind it broken: the refusal is the manifest's (what the file claims is
    checked first), not the checksum's (which would mean the data was read before its claims were)."""
    path = _copy(lab, tmp_path)
    with h5py.File(path, "r+") as f:
        ds = f["signals/theta/ciphertext"]
        offset = ds.id.get_chunk_info(0).byte_offset
        f["signals/theta"].attrs["gain"] = 5e5  # decoded values doubled
    with open(path, "r+b") as raw:  # and the first chunk of data broken (fletcher32 would fail on it)
        raw.seek(offset + 3)
        byte = raw.read(1)
        raw.seek(offset + 3)
        raw.write(bytes([byte[0] ^ 0xFF]))
    args = ["--trust", "alice.sign.pub"] if trust else []
    for command in (["replay", path.name, "--key", "k.key"], ["export", path.name, "--key", "k.key", "--out", "m.csv"]):
        proc = run_encmc(*command, *args, cwd=tmp_path)
        assert_one_line_error(proc, "history entry 0 (record)", "manifest does not match the archive's metadata")
        assert "fletcher32" not in proc.stderr
