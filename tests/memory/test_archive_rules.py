"""Every rule of the archive reader (archives/README.md, "Validation") refuses the damage it is there for, with
its own message: each case below breaks one rule of a real archive (a fresh recording, or a reference archive of
the version the rule is about) and nothing else that is checked before it."""

from __future__ import annotations

import dataclasses
import os
import re
import shutil
import tempfile
from pathlib import Path

import h5py
import numpy as np
import pytest

from encmc_cli.memory import edits, format as fmt, reader
from encmc_cli.memory.provenance import history_failure
from encmc_cli.memory.report import archive_report, headroom_after_controller
from encmc_cli.errors import ArchiveError, EncmcError
from encmc_cli.loops.recording import record_session
from encmc_cli.sim.scenarios import get_scenario

DATA = Path(__file__).resolve().parents[1] / "data"


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, sk128) -> Path:
    path = tmp_path_factory.mktemp("rules") / "rec.h5"
    record_session(get_scenario("contact").override({"duration": 1.0}), sk128, path)
    return path


def _copy(source: Path, tmp_path: Path) -> Path:
    target = tmp_path / "copy.h5"
    shutil.copy(source, target)
    os.chmod(target, 0o644)
    return target


def _refused(path: Path, message: str) -> ArchiveError:
    with pytest.raises(ArchiveError) as info:
        reader.open_archive(path).close()
    assert message in info.value.what, info.value.what
    assert info.value.what.startswith(str(path)), info.value.what
    return info.value


def _rewrite(f: h5py.File, path: str, data: np.ndarray, **options) -> None:
    """Replace a dataset by ``data`` under the same name, keeping its attributes."""
    attrs = dict(f[path].attrs)
    del f[path]
    ds = f.create_dataset(path, data=data, **options)
    for name, value in attrs.items():
        ds.attrs[name] = value


CURRENT = {  # on a fresh recording (format version 4, one joint: theta and tau_ext)
    "format version missing": (lambda f: f.attrs.__delitem__("format_version"), "the format version is missing"),
    "format version 0": (lambda f: f.attrs.__setitem__("format_version", 0), "unknown archive format version 0"),
    "format version text": (lambda f: fmt.set_attr(f, "format_version", "4"), "the format version is missing"),
    "gain of the wrong type": (lambda f: fmt.set_attr(f["signals/theta"], "gain", "1e6"),
                               "/signals/theta has invalid attributes"),
    "bound zero": (lambda f: f["signals/theta"].attrs.__setitem__("bound", 0.0),
                   "/signals/theta has invalid attributes"),
    "gain zero": (lambda f: f["signals/theta"].attrs.__setitem__("gain", 0.0),
                  "/signals/theta has invalid attributes"),
    "index a boolean": (lambda f: f["signals/tau_ext"].attrs.__setitem__("index", np.bool_(True)),
                        "/signals/tau_ext has invalid attributes"),
    "index a float": (lambda f: f["signals/tau_ext"].attrs.__setitem__("index", 1.0),
                      "/signals/tau_ext has invalid attributes"),
    "bound infinite": (lambda f: f["signals/theta"].attrs.__setitem__("bound", np.inf),
                       "/signals/theta has invalid attributes"),
    "gain not finite": (lambda f: f["signals/theta"].attrs.__setitem__("gain", np.nan),
                        "/signals/theta has invalid attributes"),
    "terms 3": (lambda f: f["signals/theta"].attrs.__setitem__("terms", 3), "/signals/theta has invalid attributes"),
    "terms a float": (lambda f: f["signals/theta"].attrs.__setitem__("terms", 1.0),
                      "/signals/theta has invalid attributes"),
    "joint empty": (lambda f: fmt.set_attr(f["signals/theta"], "joint", ""), "/signals/theta has invalid attributes"),
    "name not its group's": (lambda f: fmt.set_attr(f["signals/theta"], "name", "tau_ext"),
                             "/signals/theta has invalid attributes"),
    "terms missing (version 3 on)": (lambda f: f["signals/theta"].attrs.__delitem__("terms"),
                                     "attribute 'terms' of /signals/theta is missing"),
    "joint missing (version 4 on)": (lambda f: f["signals/theta"].attrs.__delitem__("joint"),
                                     "attribute 'joint' of /signals/theta is missing"),
    "a second term's dataset with terms 1": (
        lambda f: f["signals/theta"].create_dataset("ciphertext_1", data=f["signals/theta/ciphertext"][()]),
        "/signals/theta has a second term's dataset but terms = 1"),
    "a second term declared, not stored": (lambda f: f["signals/theta"].attrs.__setitem__("terms", 2),
                                           "dataset /signals/theta/ciphertext_1 is missing"),
    "steps negative": (lambda f: f["session"].attrs.__setitem__("steps", -1), "'steps' or 'Ts' are invalid"),
    "steps text": (lambda f: fmt.set_attr(f["session"], "steps", "fifty"), "'steps' or 'Ts' are invalid"),
    "Ts zero": (lambda f: f["session"].attrs.__setitem__("Ts", 0.0), "'steps' or 'Ts' are invalid"),
    "Ts not a number": (lambda f: f["session"].attrs.__setitem__("Ts", np.nan), "'steps' or 'Ts' are invalid"),
    "an index repeated": (lambda f: f["signals/tau_ext"].attrs.__setitem__("index", 0),
                          "the signals' indices are not 0, 1, … without gaps or repeats"),
    "an index skipped": (lambda f: f["signals/tau_ext"].attrs.__setitem__("index", 2),
                         "the signals' indices are not 0, 1, … without gaps or repeats"),
    "a joint name with a dot": (lambda f: [fmt.set_attr(f[f"signals/{n}"], "joint", "y.aw")
                                           for n in ("theta", "tau_ext")],
                                "/signals/theta does not carry its joint 'y.aw' in its name"),
    "one joint renamed": (lambda f: fmt.set_attr(f["signals/tau_ext"], "joint", "pitch"),
                          "/signals/theta does not carry its joint 'yaw' in its name"),
    "session joints not the signals'": (lambda f: fmt.set_attr(f["session"], "joints", "yaw,pitch"),
                                        "session attribute 'joints' = 'yaw,pitch' does not match the signals"),
    "session robot not text": (lambda f: f["session"].attrs.__setitem__("robot", 7),
                               "session attribute 'robot' = '7' does not match the signals"),
    "phi bound negative": (lambda f: f["session"].attrs.__setitem__("phi_magnitude_bits", -1.0),
                           "/session: phi_magnitude_bits -1.0 is invalid"),
    "phi bound the whole plaintext space": (
        lambda f: f["session"].attrs.__setitem__("phi_magnitude_bits", 127.0),
        "/session: phi_magnitude_bits 127.0 is invalid"),
    "phi bound text": (lambda f: fmt.set_attr(f["session"], "phi_magnitude_bits", "3"),
                       "/session: phi_magnitude_bits '3' is invalid"),
    "magnitude bound the whole plaintext space": (
        lambda f: f["signals/theta"].attrs.__setitem__("magnitude_bits", 127.0),
        "/signals/theta: magnitude_bits 127.0 is not a valid bound"),
    "a dataset without its checksum": (
        lambda f: _rewrite(f, "signals/theta/ciphertext", f["signals/theta/ciphertext"][()], chunks=True),
        "/signals/theta/ciphertext has no fletcher32 checksum"),
    "a dataset a row short": (
        lambda f: _rewrite(f, "signals/theta/ciphertext", f["signals/theta/ciphertext"][1:], fletcher32=True),
        "/signals/theta/ciphertext has shape (49, 2, 16) and type uint8, expected (50, 2, 16) uint8"),
    "a dataset of rows a byte too wide": (
        lambda f: _rewrite(f, "signals/theta/ciphertext", np.pad(f["signals/theta/ciphertext"][()], ((0, 0), (0, 0),
                                                                                                  (0, 1))),
                           fletcher32=True),
        "/signals/theta/ciphertext has shape (50, 2, 17) and type uint8, expected (50, 2, 16) uint8"),
    "a dataset of another type": (
        lambda f: _rewrite(f, "signals/theta/ciphertext", f["signals/theta/ciphertext"][()].astype(np.int16),
                           fletcher32=True),
        "/signals/theta/ciphertext has shape (50, 2, 16) and type int16"),
    "a group for a dataset": (
        lambda f: (f["signals/theta"].__delitem__("ciphertext"), f["signals/theta"].create_group("ciphertext")),
        "dataset /signals/theta/ciphertext is missing"),
    "no history": (lambda f: f.__delitem__("history"), "group /history is missing"),
    "no signals": (lambda f: [f["signals"].__delitem__(n) for n in list(f["signals"])],
                   "group /signals is missing or empty"),
    "no key group": (lambda f: f.__delitem__("key"), "group /key is missing"),
}


@pytest.mark.parametrize("case", list(CURRENT))
def test_each_rule_of_a_current_archive_refuses_its_damage(recorded: Path, tmp_path: Path, case: str) -> None:
    edit, message = CURRENT[case]
    path = _copy(recorded, tmp_path)
    with h5py.File(path, "r+") as f:
        edit(f)
    _refused(path, message)


OLDER = {  # on the reference archives of the versions the rules are about
    "a joint in version 3": (3, lambda f: fmt.set_attr(f["signals/theta"], "joint", "yaw"),
                             "/signals/theta names a joint, which format version 3 does not have"),
    "a second term in version 2": (2, lambda f: f["signals/theta"].attrs.__setitem__("terms", 1),
                                   "/signals/theta holds a second term, which format version 2 does not have"),
    "a second term's dataset in version 2": (
        2, lambda f: f["signals/theta"].create_dataset("ciphertext_1", data=f["signals/theta/ciphertext"][()]),
        "/signals/theta holds a second term, which format version 2 does not have"),
    "a joint's signal renamed in version 4": (
        4, lambda f: fmt.set_attr(f["signals/theta.pitch"], "joint", "roll"),
        "/signals/theta.pitch does not carry its joint 'roll' in its name"),
    "the session's joints reordered in version 4": (
        4, lambda f: fmt.set_attr(f["session"], "joints", "pitch,yaw"),
        "session attribute 'joints' = 'pitch,yaw' does not match the signals"),
}


@pytest.mark.parametrize("case", list(OLDER))
def test_each_rule_of_an_older_version_refuses_its_damage(tmp_path: Path, case: str) -> None:
    version, edit, message = OLDER[case]
    path = _copy(DATA / f"reference-v{version}.h5", tmp_path)
    with h5py.File(path, "r+") as f:
        edit(f)
    _refused(path, message)


def test_a_version_3_archive_without_joints_is_not_asked_for_them(tmp_path: Path) -> None:
    """The joint rules start at version 4: a version 3 archive has neither ``joint`` nor ``joints``, and reads."""
    with reader.open_archive(DATA / "reference-v3.h5") as archive:
        assert {spec.joint for spec in archive.signals.values()} == {"yaw"}
        assert "joints" not in archive.session


def test_a_history_dataset_that_fails_its_checksum_is_named(recorded: Path, tmp_path: Path) -> None:
    """A flipped byte in the edit history's Enc(α) (a checksummed dataset like the signals'): the content check
    names the history, not a missing digest."""
    scaled = tmp_path / "scaled.h5"
    edits.scale_file(recorded, (2.0, 0.5), scaled, in_place=False)
    with h5py.File(scaled, "r") as f:
        names: list[str] = []
        f["history"].visititems(lambda n, obj: names.append(n) if isinstance(obj, h5py.Dataset) else None)
        ds = f["history"][names[0]]
        assert ds.fletcher32
        offset = ds.id.get_offset() if ds.chunks is None else ds.id.get_chunk_info(0).byte_offset
    data = bytearray(scaled.read_bytes())
    data[offset + 3] ^= 0x01
    scaled.write_bytes(bytes(data))
    _refused(scaled, "a history dataset fails its checksum")


def test_a_folder_is_not_an_archive(tmp_path: Path) -> None:
    error = _refused(tmp_path, "is a folder, not an archive")
    assert error.fix == "give the .h5 file"


def _what_open_archive_says(path: Path, as_user: int | None) -> str:
    """open_archive(path)'s error, from a forked child that first becomes ``as_user`` (its modules are already
    imported: nothing of the project needs to be readable by that user)."""
    read_end, write_end = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: report one line, never return into pytest
        os.close(read_end)
        try:
            if as_user is not None:
                os.setgid(as_user)
                os.setuid(as_user)
            reader.open_archive(path).close()
            line = "opened"
        except ArchiveError as exc:
            line = exc.what
        except BaseException as exc:  # noqa: BLE001 - reported to the parent, which fails the test
            line = f"{type(exc).__name__}: {exc}"
        os.write(write_end, line.encode())
        os._exit(0)
    os.close(write_end)
    with os.fdopen(read_end, "rb") as pipe:
        said = pipe.read().decode()
    os.waitpid(pid, 0)
    return said


def test_an_unreadable_archive_says_permissions(recorded: Path) -> None:
    """A file the user may not read: HDF5 cannot open it, and the message says why (not "not an HDF5 file"). As
    root every file is readable, so there the reader runs as the unprivileged user ``nobody``."""
    folder = Path(tempfile.mkdtemp(prefix="encmc-perm-"))
    try:
        os.chmod(folder, 0o755)
        path = folder / "secret.h5"
        shutil.copy(recorded, path)
        os.chmod(path, 0)
        said = _what_open_archive_says(path, 65534 if os.geteuid() == 0 else None)
        assert said == f"{path} cannot be read (permissions?)"
    finally:
        shutil.rmtree(folder)


def test_streaming_against_the_verified_pass_needs_that_pass(recorded: Path) -> None:
    with reader.open_archive(recorded, content=False) as archive:
        assert not archive.pinned
        with pytest.raises(ValueError, match="needs an archive opened with content=True"):
            next(archive.stream_verified())
    with reader.open_archive(recorded) as archive:
        assert archive.pinned
        with pytest.raises(ValueError, match=f"blocks of 96 rows are not whole pinned blocks of {reader.PIN_ROWS}"):
            next(archive.stream_verified(chunk_rows=96))
        assert sum(len(block["theta"][0]) for _, block in archive.stream_verified(chunk_rows=128)) == archive.steps


def test_trust_asked_of_an_archive_with_no_history_is_refused(recorded: Path) -> None:
    with reader.open_archive(recorded) as archive:
        failure = history_failure(archive.path, [], trusted_required=True)
        assert failure is not None
        assert failure.what == f"{recorded}: the archive has no history entry to verify"
        assert history_failure(archive.path, [], trusted_required=False) is None


def test_a_report_of_unreadable_metadata_says_so(recorded: Path, tmp_path: Path) -> None:
    """A report whose metadata cannot be read (here, the session group gone after the checks passed) keeps the
    path and the checks, and adds a failed check "report" saying why."""
    path = _copy(recorded, tmp_path)
    archive = reader.open_archive(path, content=False)
    archive.close()
    report = archive_report(archive)
    assert set(report) == {"path", "checks"} and report["path"] == str(path)
    assert report["checks"][-1] == {"name": "report", "ok": False, "detail": report["checks"][-1]["detail"]}
    assert report["checks"][-1]["detail"].startswith("unreadable metadata (")


def test_a_report_adds_its_own_failed_check_only_where_none_said_why(recorded: Path, tmp_path: Path) -> None:
    """Unreadable metadata after a failed check keeps that check as the last word; after passed checks, or none,
    the report says "unreadable metadata" itself."""
    from encmc_cli.memory.format import Check

    path = _copy(recorded, tmp_path)
    for checks, added in (([Check("format", True, "ok"), Check("complete", True, "ok"),
                            Check("structure", False, "group /session is missing")], False),
                          ([Check("format", True, "ok"), Check("complete", True, "ok")], True), ([], True)):
        archive = reader.open_archive(path, content=False)
        archive.close()
        archive.checks = list(checks)
        report = archive_report(archive)
        assert report["checks"][: len(checks)] == [dataclasses.asdict(c) for c in checks]
        assert len(report["checks"]) == len(checks) + added
        if added:
            assert report["checks"][-1]["name"] == "report" and not report["checks"][-1]["ok"]


def test_the_reports_headroom_is_the_plaintext_space_left(recorded: Path) -> None:
    """headroom_bits = log2 q - the signal's magnitude bound; after the controller, Φ's bound too (0 where an
    archive records none)."""
    with reader.open_archive(recorded) as archive:
        log2_q, phi_bits = archive.public_key.group.log2_q, float(archive.session["phi_magnitude_bits"])
        assert phi_bits > 1
        signals = archive_report(archive)["signals"]
        for spec, row in zip(archive.signals.values(), signals):
            assert row["headroom_bits"] == log2_q - spec.magnitude_bits
            assert row["headroom_after_controller_bits"] == log2_q - spec.magnitude_bits - phi_bits
        del archive.session["phi_magnitude_bits"]
        spec = next(iter(archive.signals.values()))
        assert headroom_after_controller(archive, spec) == log2_q - spec.magnitude_bits


def test_unknown_content_names_misnumbered_entries_and_groups_inside_an_entry(recorded: Path,
                                                                             tmp_path: Path) -> None:
    path = _copy(recorded, tmp_path)
    with h5py.File(path, "r+") as f:
        f["history"].move("0000", "0007")
        f["history/0007"].create_group("notes")
    with reader.open_archive(path, verify=False) as archive:
        assert archive.unknown_content() == ["/history/0007 (entries are named 0000, 0001, ...)",
                                             "/history/0007/notes"]


def test_unknown_content_names_what_a_signal_holds_beyond_the_format(recorded: Path, tmp_path: Path) -> None:
    """Each signal's unknown attributes, members and dataset attributes are named (an edit would drop them)."""
    path = _copy(recorded, tmp_path)
    with h5py.File(path, "r+") as f:
        f["signals/theta"].attrs["calibration"] = "lab 3"
        f["signals/tau_ext"].create_group("extra")
        f["signals/tau_ext/ciphertext"].attrs["note"] = 1
        f["signals/theta/ciphertext"].attrs["who"] = "me"
    with reader.open_archive(path, verify=False) as archive:
        assert archive.unknown_content() == ["/signals/tau_ext/extra",
                                             "attribute 'note' of /signals/tau_ext/ciphertext",
                                             "attribute 'calibration' of /signals/theta",
                                             "attribute 'who' of /signals/theta/ciphertext"]


def test_signals_are_checked_in_the_order_of_their_indices_damaged_ones_last(recorded: Path, tmp_path: Path) -> None:
    """The first thing wrong is what the one line names: signals are read by their index, and one whose index is
    not an integer (a boolean is not one) after every other."""
    path = _copy(recorded, tmp_path)
    with h5py.File(path, "r+") as f:
        f["signals/theta"].attrs["index"] = True
        f["signals/tau_ext"].attrs["index"] = 5
        f["signals/tau_ext"].attrs["gain"] = -1.0
    with pytest.raises(ArchiveError, match="/signals/tau_ext"):
        reader.open_archive(path, content=False).close()


def test_a_joints_attribute_that_does_not_match_is_quoted_to_60_characters(recorded: Path, tmp_path: Path) -> None:
    path = _copy(recorded, tmp_path)
    value = "j" * 59 + "xyz"
    with h5py.File(path, "r+") as f:
        if f.attrs.get("format_version", 0) < 4:
            pytest.skip("joints are named from format version 4")
        f["session"].attrs["joints"] = value
    with pytest.raises(ArchiveError, match=re.escape(f"session attribute 'joints' = {value[:60]!r} does not match")):
        reader.open_archive(path, content=False).close()


def test_the_version_rules_are_the_specifications_table() -> None:
    """archives/README.md, "Validation": versions 1 and 2 name no joint and store no second term, version 3
    requires terms and names no joint, version 4 requires both (memory/validation.py holds them as data)."""
    from encmc_cli.memory.validation import SIGNAL_RULES

    expected = {0: [], 1: ["names a joint", "holds a second term"], 2: ["names a joint", "holds a second term"],
                3: ["attribute 'terms'", "names a joint"], 4: ["attribute 'terms'", "attribute 'joint'"],
                5: ["attribute 'terms'", "attribute 'joint'"]}
    for version, rules in expected.items():
        applied = [rule.message for rule in SIGNAL_RULES if rule.applies(version)]
        assert len(applied) == len(rules) and all(r in m for r, m in zip(rules, applied)), (version, applied)
    assert not any(rule.applies(None) or rule.applies("4") for rule in SIGNAL_RULES)
    with pytest.raises(dataclasses.FrozenInstanceError):  # the table is data nobody changes by accident
        SIGNAL_RULES[0].since = 9


def test_damage_that_breaks_the_reader_itself_is_a_failed_check(recorded: Path, tmp_path: Path) -> None:
    """A signal that is a dataset where a group belongs makes h5py raise inside the structure check: the
    report lists that check as failed (not passed) with what was raised, and the error names the file."""
    path = _copy(recorded, tmp_path)
    with h5py.File(path, "r+") as f:
        attrs = dict(f["signals/theta"].attrs)
        del f["signals/theta"]
        dataset = f["signals"].create_dataset("theta", data=np.zeros(3))
        for name, value in attrs.items():  # every attribute the rules read first is there
            dataset.attrs[name] = value
    opened, checks, failure = reader.inspect_archive(path)
    try:
        assert failure is not None and failure.what == f"{path} is damaged: AttributeError while reading (structure)"
        last = checks[-1]
        assert (last.name, last.ok, last.detail) == ("structure", False, "unreadable (AttributeError)")
        assert all(check.ok for check in checks[:-1])
    finally:
        if opened is not None:
            opened.close()


def test_the_digest_check_names_the_digest_it_found(recorded: Path) -> None:
    """The content-digest check's detail is the first 16 hex digits of the archive's digest (what `encmc
    inspect` prints beside the fingerprint)."""
    with reader.open_archive(recorded) as archive:
        digest = fmt.plain(archive._f.attrs["content_digest"])  # noqa: SLF001 - the stored digest, as written
        check = next(c for c in archive.checks if c.name == "content digest")
    assert check.ok and check.detail == f"sha256 {digest[:16]}…" and len(digest) == 64


def test_a_verified_archive_holds_its_read_lock_so_no_edit_replaces_it(recorded: Path, tmp_path: Path) -> None:
    """open_trusted (what replay, export and the edits read through) keeps HDF5's shared lock by default: an
    edit in place of the same file is refused while the archive is open, and goes through once it is closed."""
    path = _copy(recorded, tmp_path)
    with reader.open_trusted(path):
        with pytest.raises(EncmcError, match="is in use"):
            edits.scale_file(path, (2.0, 1.0), path, True)
    edits.scale_file(path, (2.0, 1.0), path, True)


def test_a_report_after_a_failed_check_adds_no_second_reason(recorded: Path, tmp_path: Path) -> None:
    """Metadata that cannot be read after a check has already failed for it: the report keeps that failure as the
    last word (it adds a failed "report" check only where every check so far passed)."""
    path = _copy(recorded, tmp_path)
    with h5py.File(path, "r+") as f:
        attrs = dict(f["signals/theta"].attrs)
        del f["signals/theta"]
        dataset = f["signals"].create_dataset("theta", data=np.zeros(3))
        for name, value in attrs.items():
            dataset.attrs[name] = value
    opened, checks, failure = reader.inspect_archive(path)
    try:
        assert failure is not None and checks[0].ok and not checks[-1].ok
        names = [c["name"] for c in archive_report(opened)["checks"]]
        assert names[-1] == "structure" and "report" not in names
    finally:
        opened.close()


def test_an_archive_of_one_row_past_a_pinned_block_reads_pinned(tmp_path: Path, sk128) -> None:
    """65 steps: the verified pass pins two blocks, the second of one row; reading pinned checks that row against
    its own pin (not a slice that misses it)."""
    path = tmp_path / "65.h5"
    record_session(get_scenario("free").override({"duration": 1.3}), sk128, path)
    with reader.open_archive(path) as archive:
        assert archive.steps == 65 and archive.pinned
        starts = [start for start, _ in archive.stream_verified(64)]
        assert starts == [0, 64]
        assert sum(len(block["theta"][0]) for _, block in archive.stream_verified(64)) == 65


def test_the_report_names_the_format_and_the_key(recorded: Path) -> None:
    with reader.open_archive(recorded) as archive:
        report = archive_report(archive)
        assert (report["format"], report["format_version"]) == (fmt.FORMAT, fmt.VERSION)
        assert report["key"] == {"group": archive.public_key.group.name, "bits": archive.public_key.group.bits,
                                 "fingerprint": archive.public_key.fingerprint}


def test_the_newest_history_entry_is_the_last_one(recorded: Path, tmp_path: Path) -> None:
    """What a later edit chains to: the digest of the newest entry (after a scaling, the scaling's)."""
    from encmc_cli.memory.provenance import entry_digest

    scaled = tmp_path / "scaled.h5"
    edits.scale_file(recorded, (2.0, 1.0), scaled, False)
    with h5py.File(scaled, "r") as f:
        newest, first = entry_digest(f["history/0001"]), entry_digest(f["history/0000"])
    with reader.open_archive(scaled) as archive:
        assert len(archive.history) == 2 and archive.newest_entry_digest() == newest != first


def test_a_broken_history_says_how_to_recover_by_what_was_asked(recorded: Path, tmp_path: Path) -> None:
    """A history that fails verification: restore it; where a trusted signature was required and the history is
    intact, a copy signed by a trusted key (nothing signed it), or the signer's key trusted (a key one does not
    know signed it)."""
    from encmc_cli.memory.provenance import generate_signing_key, load_signer, load_trusted

    path = _copy(recorded, tmp_path)
    _, pub = generate_signing_key(tmp_path / "trusted", force=False)
    with reader.open_archive(path) as archive:
        trusted = [load_trusted(pub)]
        entries = archive.provenance(trusted)
        required = history_failure(archive.path, entries, trusted_required=True)  # unsigned: not by the trusted key
        assert required is not None and "not signed" in required.what
        assert required.fix == "use a copy whose newest edit was signed (--sign-key) by a key you trust"
    stranger, _ = generate_signing_key(tmp_path / "stranger", force=False)
    signed = tmp_path / "signed.h5"
    edits.scale_file(path, (2.0, 1.0), signed, False, sign=load_signer(stranger))
    with reader.open_archive(signed) as archive:
        required = history_failure(archive.path, archive.provenance(trusted), trusted_required=True)
        assert required is not None and "not a trusted key" in required.what
        assert required.fix.startswith("if you know the key that signed it as its editor's, trust it")
    scaled = tmp_path / "scaled.h5"
    edits.scale_file(path, (2.0, 1.0), scaled, False)
    with h5py.File(scaled, "r+") as f:
        f["history/0000"].attrs["utc"] = "2000-01-01T00:00:00Z"  # no longer the entry the next one chains to
    with reader.open_archive(scaled, content=False) as archive:
        entries = archive.provenance([])
        broken = history_failure(archive.path, entries)
        assert broken is not None and broken.fix == "restore the archive from a copy", broken



def test_open_trusted_verifies_the_content_unless_told_not_to(recorded: Path, tmp_path: Path) -> None:
    """What replay, export and the edits open with: the content digest is checked before anything is used."""
    path = _copy(recorded, tmp_path)
    with h5py.File(path, "r+") as f:
        fmt.set_attr(f, "content_digest", "0" * 64)
    with pytest.raises(ArchiveError, match="the content digest does not match"):
        reader.open_trusted(path).close()
    reader.open_trusted(path, content=False).close()  # asked not to: the data is checked as it is read


def test_an_archive_without_its_complete_mark_is_not_complete(recorded: Path, tmp_path: Path) -> None:
    path = _copy(recorded, tmp_path)
    with h5py.File(path, "r+") as f:
        del f.attrs["complete"]
    archive = reader.open_archive(path, verify=False)
    try:
        assert archive.complete is False
    finally:
        archive.close()
    with reader.open_archive(recorded) as archive:
        assert archive.complete is True


def test_a_version_3_archive_is_not_held_to_version_4s_joint_rules(tmp_path: Path) -> None:
    """A session attribute 'joints' means nothing before version 4: a version 3 archive that happens to carry
    one that would break version 4's rules still passes the structure checks."""
    path = _copy(DATA / "reference-v3.h5", tmp_path)
    with h5py.File(path, "r+") as f:
        fmt.set_attr(f["session"], "joints", "not,these")
    with reader.open_archive(path, content=False) as archive:  # the content digest covers the session: not read
        assert archive.format_version == 3 and archive.session["joints"] == "not,these"


def test_a_magnitude_bound_of_exactly_the_plaintext_space_is_refused(recorded: Path, tmp_path: Path) -> None:
    path = _copy(recorded, tmp_path)
    with reader.open_archive(recorded) as archive:
        log2_q = archive.public_key.group.log2_q
    with h5py.File(path, "r+") as f:
        f["signals/theta"].attrs["magnitude_bits"] = log2_q
    _refused(path, f"/signals/theta: magnitude_bits {log2_q!r} is not a valid bound")


def test_only_a_checked_pass_remembers_the_datas_digests(recorded: Path) -> None:
    """A verified open keeps each stream's digest (the history check uses them instead of reading the data
    again); an open that left the data unchecked keeps none."""
    with reader.open_archive(recorded) as archive:
        assert archive.data_hashes is not None and len(archive.data_hashes) == len(archive.streams)
        assert all(len(h) == 64 for h in archive.data_hashes)
    with reader.open_archive(recorded, content=False) as archive:
        assert archive.data_hashes is None
        for _ in archive.stream(check_members=False, raw=True):  # an unchecked pass speaks for nothing
            pass
        assert archive.data_hashes is None


def test_inspect_keeps_the_archive_and_every_check_before_the_failure(recorded: Path, tmp_path: Path) -> None:
    """inspect_archive opens without verifying, then runs the checks: a failure late in the order (the content
    digest) leaves the archive open and every earlier check listed as passed, for the report."""
    path = _copy(recorded, tmp_path)
    with h5py.File(path, "r+") as f:
        fmt.set_attr(f, "content_digest", "0" * 64)
    opened, checks, failure = reader.inspect_archive(path)
    try:
        assert opened is not None and failure is not None and "content digest does not match" in failure.what
        names = [c.name for c in checks]
        assert names[:4] == ["readable", "format", "complete", "structure"] and all(c.ok for c in checks[:-1])
        assert (checks[-1].name, checks[-1].ok) == ("content digest", False)
    finally:
        opened.close()


def test_the_key_check_names_the_fingerprint_it_found(recorded: Path) -> None:
    with reader.open_archive(recorded) as archive:
        check = next(c for c in archive.checks if c.name == "public key")
        fingerprint = archive.public_key.fingerprint
    assert check.ok and check.detail.endswith(f"fingerprint {fingerprint[:16]}…")


def test_a_signals_chunks_start_where_they_begin(tmp_path: Path, sk128) -> None:
    path = tmp_path / "65.h5"
    record_session(get_scenario("free").override({"duration": 1.3}), sk128, path)
    with reader.open_archive(path) as archive:
        chunks = [(start, len(c1)) for start, c1, _ in archive.chunks("theta", 64)]
    assert chunks == [(0, 64), (64, 1)] and all(type(start) is int for start, _ in chunks)


def test_the_history_check_reads_every_block_of_an_unverified_archive(tmp_path: Path, sk128) -> None:
    """Opened without its content verified, the history's data digests are computed from the file, all of it
    (here more than one chunk of rows), and a scaled archive's history verifies."""
    path, scaled = tmp_path / "long.h5", tmp_path / "scaled.h5"
    record_session(get_scenario("free").override({"duration": 21.0}), sk128, path)  # 1050 steps
    edits.scale_file(path, (2.0, 1.0), scaled, False)
    with reader.open_archive(scaled, content=False) as archive:
        assert archive.steps > fmt.chunk_size() and archive.data_hashes is None
        entries = archive.provenance([])
        assert history_failure(archive.path, entries) is None and entries[-1].data is True


def test_a_report_of_an_archive_whose_key_failed_keeps_what_was_read(recorded: Path, tmp_path: Path) -> None:
    """The key check failed (an unknown scheme): the report still has the session and the history, and no
    signals (their headroom needs the key)."""
    path = _copy(recorded, tmp_path)
    with h5py.File(path, "r+") as f:
        fmt.set_attr(f["key"], "scheme", "rsa")
    opened, checks, failure = reader.inspect_archive(path)
    try:
        assert failure is not None and "unknown scheme 'rsa'" in failure.what
        report = archive_report(opened)
        assert "session" in report and "history" in report and "signals" not in report and "key" not in report
    finally:
        opened.close()



def test_the_weak_key_warning_names_the_line_that_opened_the_archive(tmp_path: Path) -> None:
    """A reader of a paper-sized key's archive is told where in its own code it opened it (the warning's
    stacklevel points past encmc's frames), by every public way of opening one."""
    import warnings

    from conftest import write_long_archive

    from encmc_cli.errors import WeakKeyWarning

    write_long_archive(tmp_path, 4)
    for opener in (lambda p: reader.open_archive(p), lambda p: reader.open_trusted(p),
                   lambda p: reader.inspect_archive(p)[0]):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            opener(tmp_path / "source.h5").close()
        weak = [w for w in caught if issubclass(w.category, WeakKeyWarning)]
        assert len(weak) == 1 and "128-bit key" in str(weak[0].message)
        assert weak[0].filename == __file__, weak[0].filename


def test_a_regular_file_that_cannot_be_read_is_said_so(tmp_path: Path) -> None:
    """A regular file whose read fails (an I/O error, as an unreadable file's would) is one line that says it
    cannot be read, not an HDF5 complaint and never a traceback."""
    if not os.path.isfile("/proc/self/mem"):
        pytest.skip("needs Linux's /proc/self/mem (a regular file whose first byte cannot be read)")
    with pytest.raises(ArchiveError, match="cannot be read"):
        reader.open_archive("/proc/self/mem")


def test_a_bad_pin_is_shown_by_its_first_80_characters() -> None:
    from encmc_cli.errors import ParameterError
    from encmc_cli.memory.provenance import check_pin

    pin = "g" * 79 + "hi" + "j" * 100
    with pytest.raises(ParameterError) as caught:
        check_pin(pin)
    assert repr(pin[:80]) in str(caught.value) and "h" in pin[:80] and repr(pin[:81]) not in str(caught.value)
