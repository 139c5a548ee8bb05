"""Rollback and substitution (issue 35): a signature says who wrote a version, not which version or which archive
this is. An older version its signer also signed, or another archive of theirs, under the expected name passes
``--trust``; ``--pin VERSION`` (the digest ``inspect`` prints) refuses both, before any work, on every command
that reads an archive to use it."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import pytest
from conftest import assert_one_line_error, run_encmc

import encmc_cli as encmc
from encmc_cli.api import open_trusted
from encmc_cli.errors import ArchiveError, ParameterError
from encmc_cli.memory import format as fmt


@pytest.fixture(scope="module")
def lab(tmp_path_factory) -> Path:
    """Alice's recording, her signed scale of it (v1), her signed scale of v1 (v2), and another recording of hers."""
    root = tmp_path_factory.mktemp("pins")
    for args in (["keygen", "--bits", "128", "--out", "k"], ["signkey", "--out", "alice"],
                 ["record", "--key", "k.key", "--duration", "0.4", "--seed", "4", "--out", "rec.h5",
                  "--sign-key", "alice.sign"],
                 ["record", "--key", "k.key", "--duration", "0.4", "--seed", "5", "--out", "other.h5",
                  "--sign-key", "alice.sign"],
                 ["scale", "rec.h5", "--alpha", "2", "--out", "v1.h5", "--sign-key", "alice.sign",
                  "--trust", "alice.sign.pub"],
                 ["scale", "v1.h5", "--alpha", "1.5", "--out", "v2.h5", "--sign-key", "alice.sign",
                  "--trust", "alice.sign.pub"]):
        proc = run_encmc(*args, cwd=root)
        assert proc.returncode == 0, proc.stderr
    return root


def _version(path: Path) -> str:
    proc = run_encmc("inspect", str(path), "--json")
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)["version"]


def _served(lab: Path, tmp_path: Path, stored: str) -> Path:
    """What the memory serves under the name motion.h5: ``stored``, with the keys beside it."""
    for name in ("k.key", "k.pub", "alice.sign.pub"):
        shutil.copy(lab / name, tmp_path / name)
    (tmp_path / "k.key").chmod(0o600)
    shutil.copy(lab / stored, tmp_path / "motion.h5")
    return tmp_path / "motion.h5"


def test_inspect_prints_the_version_and_the_recording_it_was_edited_from(lab: Path) -> None:
    report = json.loads(run_encmc("inspect", str(lab / "v2.h5"), "--json").stdout)
    first = json.loads(run_encmc("inspect", str(lab / "rec.h5"), "--json").stdout)
    assert len(report["version"]) == 64 and report["version"] != first["version"]
    assert report["recording"] == first["recording"] == first["version"]  # every edit keeps its recording
    assert json.loads(run_encmc("inspect", str(lab / "other.h5"), "--json").stdout)["recording"] != first["recording"]
    text = run_encmc("inspect", str(lab / "v2.h5"), env={"COLUMNS": "200"}).stdout
    assert f"{report['version']} (--pin)" in text


@pytest.mark.parametrize("stored", ["v1.h5", "other.h5"], ids=["rollback", "substitution"])
def test_trust_alone_accepts_a_signed_rollback_or_substitution_and_a_pin_refuses_it(lab: Path, tmp_path: Path,
                                                                                   stored: str) -> None:
    expected, found = _version(lab / "v2.h5"), _version(lab / stored)
    served = _served(lab, tmp_path, stored)
    trust = ["--trust", "alice.sign.pub"]
    # what --trust alone protects: who signed it, not which of their versions or archives it is
    assert run_encmc("replay", served.name, "--key", "k.key", *trust, cwd=tmp_path).returncode == 0
    for args in (["replay", served.name, "--key", "k.key"],
                 ["export", served.name, "--key", "k.key", "--out", "m.csv"],
                 ["scale", served.name, "--alpha", "2", "--out", "s.h5"],
                 ["retime", served.name, "--factor", "2", "--out", "r.h5"],
                 ["cut", served.name, "--end", "0.2", "--out", "c.h5"]):
        proc = run_encmc(*args, *trust, "--pin", expected, cwd=tmp_path)
        # both versions by their first 16 hex digits: enough to tell them apart, short enough for one line
        assert_one_line_error(proc, f"motion.h5 is the version {found[:16]}…, not the pinned {expected[:16]}…")
        assert not any((tmp_path / name).exists() for name in ("m.csv", "s.h5", "r.h5", "c.h5")), args


def test_the_pinned_version_is_accepted_by_every_command(lab: Path, tmp_path: Path) -> None:
    served = _served(lab, tmp_path, "v2.h5")
    pin = ["--pin", _version(lab / "v2.h5").upper()]  # as copied, in either case
    for args in (["replay", served.name, "--key", "k.key"],
                 ["export", served.name, "--key", "k.key", "--out", "m.csv"],
                 ["scale", served.name, "--alpha", "2", "--out", "s.h5"],
                 ["retime", served.name, "--factor", "2", "--out", "r.h5"],
                 ["cut", served.name, "--end", "0.2", "--out", "c.h5"]):
        proc = run_encmc(*args, *pin, cwd=tmp_path)
        assert proc.returncode == 0, (args, proc.stderr)


def test_a_pin_holds_without_signatures_and_the_data_and_metadata_are_bound(lab: Path, tmp_path: Path) -> None:
    """Unsigned, the pinned digest still names the data and the metadata: an altered copy, its content digest
    recomputed as anyone can, is refused."""
    served = _served(lab, tmp_path, "rec.h5")
    with h5py.File(served, "r+") as f:  # unsigned: strip the signature, which changes the version
        for name in ("signature", "signer"):
            del f["history/0000"].attrs[name]
        f.attrs["content_digest"] = fmt.content_digest(f)
    pinned = _version(served)
    key = encmc.load_key(tmp_path / "k.key")
    encmc.export(served, key, tmp_path / "ok.csv", trust=encmc.Trust(pin=pinned))  # accepted as it is
    for alter in (lambda f: f["session"].attrs.__setitem__("Ts", 0.01),
                  lambda f: f["signals/theta"].attrs.__setitem__("gain", 5e5)):
        copy = tmp_path / "altered.h5"
        shutil.copy(served, copy)
        with h5py.File(copy, "r+") as f:
            alter(f)
            f.attrs["content_digest"] = fmt.content_digest(f)
        with pytest.raises(ArchiveError, match="manifest does not match"):
            open_trusted(copy, pin=pinned)


def test_a_pin_that_is_not_a_digest_is_a_usage_error(lab: Path, tmp_path: Path) -> None:
    served = _served(lab, tmp_path, "v2.h5")
    for bad in ("e28c0f3b", "z" * 64, ""):
        proc = run_encmc("replay", served.name, "--key", "k.key", "--pin", bad, cwd=tmp_path)
        assert_one_line_error(proc, "--pin", "is not a version digest")
    with pytest.raises(ParameterError, match="one archive's version"):
        encmc.concat([lab / "rec.h5", lab / "other.h5"], tmp_path / "j.h5",
                     edit=encmc.EditOptions(trust=encmc.Trust(pin=_version(lab / "rec.h5"))))


def test_another_version_is_refused_on_what_it_is_before_its_data_is_read(lab: Path, tmp_path: Path) -> None:
    """v1 under the name, its first chunk of data broken: --pin V2 names the version, not the checksum."""
    served = _served(lab, tmp_path, "v1.h5")
    with h5py.File(served, "r") as f:
        offset = f["signals/theta/ciphertext"].id.get_chunk_info(0).byte_offset
    with open(served, "r+b") as raw:
        raw.seek(offset + 3)
        byte = raw.read(1)
        raw.seek(offset + 3)
        raw.write(bytes([byte[0] ^ 0xFF]))
    proc = run_encmc("replay", served.name, "--key", "k.key", "--pin", _version(lab / "v2.h5"), cwd=tmp_path)
    assert_one_line_error(proc, "motion.h5 is the version", "not the pinned")
    assert "fletcher32" not in proc.stderr


def test_an_archive_whose_newest_entry_binds_no_metadata_cannot_be_pinned() -> None:
    """A format-1 archive (its history entries carry no manifest of the metadata) pinned by its own version: the
    version matches, but a pin would not hold its metadata, so it is refused, saying how to get a pinnable one."""
    reference = Path(__file__).resolve().parents[1] / "data" / "reference-v1.h5"
    with encmc.open_archive(reference) as archive:
        version = archive.version
    with pytest.raises(ArchiveError, match="cannot be pinned: its newest entry has no manifest of the metadata"):
        open_trusted(reference, pin=version)


def test_a_long_pin_is_shown_cut_to_80_characters() -> None:
    from encmc_cli.memory.reader import check_pin

    bad = "0123456789" * 10  # 100 characters, not hex-only at 64
    with pytest.raises(ParameterError) as refused:
        check_pin(bad)
    assert repr(bad[:80]) in refused.value.what and repr(bad[:81]) not in refused.value.what
