"""Tamper evidence: the chained, optionally signed edit history catches what the content digest cannot."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import h5py
import pytest
from conftest import assert_one_line_error, run_encmc
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec

from encmc_cli.errors import EncmcError
from encmc_cli.memory import format as fmt
from encmc_cli.memory.provenance import EntryReport, generate_signing_key, load_signer


@pytest.fixture(scope="module")
def signed(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("sig")
    for args in (["keygen", "--bits", "128", "--out", "k"], ["signkey", "--out", "lab"], ["signkey", "--out", "eve"],
                 ["record", "--key", "k.key", "--duration", "0.4", "--out", "rec.h5", "--sign-key", "lab.sign"],
                 ["scale", "rec.h5", "--alpha", "2,1", "--out", "scaled.h5", "--sign-key", "lab.sign"],
                 ["record", "--key", "k.key", "--duration", "0.2", "--out", "plain.h5"]):
        proc = run_encmc(*args, cwd=root)
        assert proc.returncode == 0, proc.stderr
    return root


def _verify(root: Path, name: str, *trust: str):
    args = ["inspect", name, "--verify", "--json"]
    for t in trust:
        args += ["--trust", t]
    return run_encmc(*args, cwd=root)


def _forge(path: Path, edit) -> None:
    """An attacker's edit that also recomputes the (unkeyed) content digest, as anyone can."""
    with h5py.File(path, "r+") as f:
        edit(f)
        f.attrs["content_digest"] = fmt.content_digest(f)


def test_signed_chain_verifies_and_names_its_signers(signed: Path) -> None:
    proc = _verify(signed, "scaled.h5", "lab.sign.pub")
    assert proc.returncode == 0, proc.stderr
    entries = json.loads(proc.stdout)["provenance"]
    assert [e["operation"] for e in entries] == ["record", "scale"]
    assert all(e["chained"] and e["signature"] == "valid" and e["trusted"] for e in entries)
    assert entries[-1]["data"] is True
    lab = (signed / "lab.sign.pub").read_text().strip()
    assert {e["signer"] for e in entries} == {lab}
    untrusted = json.loads(_verify(signed, "scaled.h5", "eve.sign.pub").stdout)["provenance"]
    assert not any(e["trusted"] for e in untrusted)


def test_unsigned_archives_stay_valid(signed: Path) -> None:
    proc = _verify(signed, "plain.h5")
    assert proc.returncode == 0, proc.stderr
    (entry,) = json.loads(proc.stdout)["provenance"]
    assert entry["signature"] == "unsigned" and entry["chained"] and entry["data"]


def test_altered_data_with_a_recomputed_digest_is_caught_by_the_chain(signed: Path, tmp_path: Path) -> None:
    target = tmp_path / "t.h5"
    shutil.copy(signed / "scaled.h5", target)

    def swap_rows(f):
        ds = f["signals/theta/ciphertext"]
        first, second = ds[0:1], ds[1:2]
        ds[0:1], ds[1:2] = second, first  # valid ciphertexts, wrong order: the motion is changed

    _forge(target, swap_rows)
    assert run_encmc("inspect", str(target)).returncode == 0  # malleable: the content digest alone is fooled
    assert_one_line_error(_verify(tmp_path, "t.h5", str(signed / "lab.sign.pub")), "data digest does not match")


def test_altered_history_is_caught(signed: Path, tmp_path: Path) -> None:
    target = tmp_path / "h.h5"
    shutil.copy(signed / "scaled.h5", target)
    _forge(target, lambda f: f["history/0001"].attrs.__setitem__("gain_alpha", 1e3))
    assert_one_line_error(_verify(tmp_path, "h.h5"), "signature is INVALID")
    target2 = tmp_path / "h2.h5"
    shutil.copy(signed / "scaled.h5", target2)
    _forge(target2, lambda f: f["history/0000"].attrs.__setitem__("scenario", "contact"))
    assert_one_line_error(_verify(tmp_path, "h2.h5"), "history entry 0")


def test_bad_signing_and_trust_keys(signed: Path) -> None:
    assert_one_line_error(run_encmc("scale", "rec.h5", "--alpha", "2,1", "--out", "x.h5", "--sign-key", "k.key",
                                    cwd=signed), "not an Ed25519 signing key")
    assert_one_line_error(run_encmc("inspect", "rec.h5", "--verify", "--trust", "k.pub", cwd=signed),
                          "not an Ed25519 public key")
    assert not (signed / "x.h5").exists()
    assert (signed / "lab.sign").stat().st_mode & 0o077 == 0


def _entry(**changes) -> EntryReport:  # noqa: ANN003
    sound = dict(index=1, operation="scale", chained=True, data=True, signature="valid", signer="ab" * 32,
                 trusted=True, metadata=True)
    return EntryReport(**{**sound, **changes})


@pytest.mark.parametrize("changes, newest, trusted_required, failure", [
    ({}, True, True, None),
    ({"signature": "INVALID", "data": False, "chained": False}, False, False, "its signature is INVALID"),
    ({"data": False, "chained": False, "metadata": False}, False, False, "its data digest does not match the data"),
    ({"data": None}, True, False, None),  # an older entry has no data digest to match
    ({"chained": False, "metadata": False}, False, False, "it is not chained to the entry before it"),
    ({"metadata": False}, True, False,
     "its manifest does not match the archive's metadata (gains, bounds, Ts or the key were altered)"),
    ({"signature": "unsigned", "trusted": False}, True, True, "it is not signed (a trusted signature is required)"),
    ({"signature": "unsigned", "trusted": False}, True, False, None),  # no trust asked: unsigned is intact
    ({"signature": "unsigned", "trusted": False}, False, True, None),  # trust is asked of the newest entry only
    ({"trusted": False}, True, True, f"it is signed by {'ab' * 8}…, which is not a trusted key"),
    ({"metadata": None}, True, True,
     "its signature does not cover the metadata (format version 1: metadata not signed)"),
    ({"metadata": None}, True, False, None),  # a version 1 archive is intact, only not trusted
])
def test_an_entrys_failure_is_the_first_broken_rule_in_order(changes, newest: bool, trusted_required: bool,
                                                              failure) -> None:  # noqa: ANN001
    assert _entry(**changes).failure(newest, trusted_required) == failure


def test_a_pem_key_of_another_algorithm_is_not_a_signing_key(tmp_path: Path) -> None:
    path = tmp_path / "ec.sign"
    path.write_bytes(ec.generate_private_key(ec.SECP256R1()).private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()))
    path.chmod(0o600)
    with pytest.raises(EncmcError) as info:
        load_signer(path)
    assert info.value.what == f"{path} is not an Ed25519 signing key"
    assert info.value.fix == "create one with 'encmc signkey'"


def test_a_history_entrys_enc_alpha_is_under_its_signature(signed: Path, tmp_path: Path) -> None:
    """The scale entry's datasets (Enc(α)) are part of what its signature covers, not only its attributes."""
    target = tmp_path / "a.h5"
    shutil.copy(signed / "scaled.h5", target)

    def flip(f):  # noqa: ANN001, ANN202
        names = [n for n in f["history/0001"] if isinstance(f["history/0001"][n], h5py.Dataset)]
        assert names, "a scale entry stores Enc(α)"
        ds = f["history/0001"][names[0]]
        ds[...] = ds[...][:, ::-1]  # c1 and c2 swapped: the same shape and type, other bytes

    _forge(target, flip)
    assert_one_line_error(_verify(tmp_path, "a.h5"), "history entry 1", "signature is INVALID")


def test_metadata_json_has_no_word_for_is_a_mismatch_not_a_crash(signed: Path, tmp_path: Path) -> None:
    """A session attribute set to NaN (and the content digest recomputed): the manifest the reader computes no
    longer matches the signed one, and that is what it says."""
    target = tmp_path / "n.h5"
    shutil.copy(signed / "rec.h5", target)
    _forge(target, lambda f: f["session"].attrs.__setitem__("duration", float("nan")))
    assert_one_line_error(_verify(tmp_path, "n.h5"), "history entry 0", "manifest does not match")


def test_signing_key_files_are_0600_and_0644_and_one_suffix_is_taken_off(tmp_path: Path) -> None:
    key, pub = generate_signing_key(tmp_path / "lab.sign.sign.pub", force=False)
    assert (key.name, pub.name) == ("lab.sign.sign", "lab.sign.sign.pub")  # one suffix off, never two
    assert (key.stat().st_mode & 0o777, pub.stat().st_mode & 0o777) == (0o600, 0o644)
    assert load_signer(key)(b"m")[0] == pub.read_text().strip()


def test_an_entry_report_cannot_be_altered_once_made() -> None:
    with pytest.raises(dataclasses.FrozenInstanceError):
        _entry().trusted = False
