"""The secure motion memory: writing, reading, validation, atomicity, bounded memory, and what it never holds."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tracemalloc
from pathlib import Path

import h5py
import numpy as np
import pytest

from encmc_cli.crypto import elgamal, public
from encmc_cli.errors import ArchiveError
from encmc_cli.loops.recording import record_session
from encmc_cli.memory import edits, format as fmt, reader, writer
from encmc_cli.roles.plant import decrypt_signals
from encmc_cli.sim.scenarios import get_scenario

DATA = Path(__file__).resolve().parents[1] / "data"
REFERENCE = DATA / "reference-v1.h5"
SHORT = get_scenario("contact").override({"duration": 1.0})
SPECS = [fmt.SignalSpec("theta", 0, "rad", "", 1e6, 1.0, 20.0), fmt.SignalSpec("tau_ext", 1, "N m", "", 1e6, 1.0, 20.0)]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, sk128):
    path = tmp_path_factory.mktemp("rec") / "contact.h5"
    result = record_session(SHORT, sk128, path)
    return path, result


@pytest.fixture
def copy(recorded, tmp_path: Path) -> Path:
    target = tmp_path / "copy.h5"
    shutil.copy(recorded[0], target)
    return target


def test_record_then_export_reproduces_the_leaders_signals(recorded, sk128) -> None:
    path, result = recorded
    with reader.open_archive(path) as archive:
        data = decrypt_signals(archive, sk128)
    trace = result.trace
    tol = 16.5 / SHORT.gains.xi  # rounding plus nearest-element shift
    half_count = np.pi / SHORT.arm.encoder_counts  # the archive holds the encoder's reading of θ_l
    assert np.all(np.abs(data["theta"] - trace["theta_l"]) <= tol + half_count)
    assert np.all(np.abs(data["tau_ext"][1:] - trace["tau_hat_l"][:-1]) <= tol)  # row k holds τ̂e_l,k-1
    assert np.allclose(data["t"], np.arange(SHORT.steps) * SHORT.Ts)


def test_archive_is_self_describing(recorded, sk128) -> None:
    path, result = recorded
    with reader.open_archive(path) as archive:
        assert archive.steps == SHORT.steps == result.metrics["steps"]
        assert archive.public_key == sk128.public
        assert archive.session["scenario"] == "contact" and archive.session["Ts"] == 0.02
        assert list(archive.signals) == ["theta", "tau_ext"]
        theta = archive.signals["theta"]
        assert theta.unit == "rad" and theta.gain == 1e6 and theta.bound == pytest.approx(np.pi)
        assert archive.signals["tau_ext"].unit == "N m"
        assert archive.history[0]["operation"] == "record"
        assert [c.name for c in archive.checks] == ["format", "complete", "structure", "public key",
                                                    "checksum filter", "storage", "ciphertexts", "content digest"]
        assert all(c.ok for c in archive.checks)
        counted = next(c for c in archive.checks if c.name == "ciphertexts")  # both signals, every step
        assert f"{2 * SHORT.steps} ciphertexts in the subgroup" in counted.detail, counted
    with h5py.File(path) as f:
        ds = f["signals/theta/ciphertext"]
        assert ds.dtype == np.uint8 and ds.shape == (SHORT.steps, 2, 16)
        assert ds.fletcher32 and ds.chunks == (fmt.chunk_size(), 2, 16) and ds.compression is None


def test_archive_holds_no_secret_no_randomness_no_plaintext(recorded, sk128) -> None:
    path, result = recorded
    raw = path.read_bytes()
    s = int(sk128.s)
    for encoding in (s.to_bytes(16, "big"), s.to_bytes(16, "little"), hex(s).encode(), hex(s)[2:].encode()):
        assert encoding not in raw
    floats = []
    with h5py.File(path) as f:
        f.visititems(lambda name, obj: floats.append(name) if isinstance(obj, h5py.Dataset)
                     and obj.dtype != np.uint8 else None)
        attrs = {k for _, obj in f.items() for k in obj.attrs} | set(f.attrs)
    assert floats == []  # only ciphertext rows
    assert not {"s", "seed", "trajectory", "block_angle", "alpha"} & attrs
    # the leader's angles as float64 bytes appear nowhere
    for value in result.trace["theta_l"][10:20]:
        assert np.float64(value).tobytes() not in raw


@pytest.mark.parametrize("version", [1, 2, 3, 4])
def test_reference_archive_of_every_version_still_reads(version: int) -> None:
    with reader.open_archive(DATA / f"reference-v{version}.h5") as archive:
        assert archive.format_version == version
        entries = archive.provenance([])
        assert all(e.failure(e is entries[-1], False) is None for e in entries)
        assert entries[-1].metadata is (None if version == 1 else True)  # version 1: "metadata not signed"
        # version 3's and 4's references are the 50-step recordings retimed by 2: 99 steps of two terms each
        assert archive.steps == (99 if version >= 3 else 50) and archive.public_key.group.bits == 128
        # version 4's is of the yaw-and-pitch arm: θ and τ̂e per joint
        joints = {spec.joint for spec in archive.signals.values()}
        assert joints == ({"yaw", "pitch"} if version == 4 else {"yaw"}) and len(archive.signals) == 2 * len(joints)
        assert [s.name for s in archive.signals.values()] == (
            ["theta.yaw", "tau_ext.yaw", "theta.pitch", "tau_ext.pitch"] if version == 4 else ["theta", "tau_ext"])
        assert {s.terms for s in archive.signals.values()} == {2 if version >= 3 else 1}
        assert [e["operation"] for e in archive.history] == (["record", "retime"] if version >= 3 else ["record"])
        blocks = list(archive.chunks(next(iter(archive.signals))))
        assert len(blocks[0][1]) == archive.steps


def _fails(path: Path, *needles: str) -> ArchiveError:
    with pytest.raises(ArchiveError) as info:
        reader.open_archive(path).close()
    for needle in needles:
        assert needle in str(info.value), str(info.value)
    assert str(path) in str(info.value)
    return info.value


def test_truncated_file(copy: Path) -> None:
    data = copy.read_bytes()
    copy.write_bytes(data[: len(data) // 2])
    _fails(copy, "truncated")


def test_not_hdf5(tmp_path: Path) -> None:
    path = tmp_path / "x.h5"
    path.write_text("hello")
    _fails(path, "not an HDF5 file")
    empty = tmp_path / "empty.h5"
    empty.write_bytes(b"")
    _fails(empty)
    _fails(tmp_path / "missing.h5", "does not exist")


def test_flipped_ciphertext_byte_fails_the_checksum(copy: Path) -> None:
    with h5py.File(copy) as f:
        offset = f["signals/theta/ciphertext"].id.get_chunk_info(0).byte_offset
    data = bytearray(copy.read_bytes())
    data[offset + 40] ^= 0x01
    copy.write_bytes(bytes(data))
    _fails(copy, "fletcher32", "corrupt")


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda f: f.attrs.__setitem__("format_version", 5), "version 5 is newer"),
        (lambda f: f.attrs.__setitem__("format", "other"), "not an encmc motion archive"),
        (lambda f: f.attrs.__setitem__("complete", False), "incomplete"),
        (lambda f: f.attrs.__delitem__("complete"), "incomplete"),  # no mark at all: not complete either
        (lambda f: f.__delitem__("signals/theta/ciphertext"), "dataset /signals/theta/ciphertext is missing"),
        (lambda f: f["signals/theta"].attrs.__delitem__("gain"), "attribute 'gain' of /signals/theta"),
        (lambda f: f["session"].attrs.__delitem__("Ts"), "attribute 'Ts' of /session"),
        (lambda f: f["signals/theta"].attrs.__setitem__("gain", 2e6), "is not a valid bound for its gain"),
        (lambda f: f["signals/theta"].attrs.__setitem__("gain", 5e5), "content digest does not match"),
        (lambda f: f["session"].attrs.__setitem__("scenario", "free"), "content digest does not match"),
        (lambda f: f["key"].attrs.__setitem__("fingerprint", "0" * 64), "fingerprint does not match"),
        (lambda f: f["key"].attrs.__setitem__("scheme", "rsa"), "unknown scheme"),
        (lambda f: f["signals/theta"].attrs.__setitem__("gain", -1.0), "invalid attributes"),
    ],
)
def test_damaged_metadata_is_named(copy: Path, edit, message: str) -> None:
    with h5py.File(copy, "r+") as f:
        edit(f)
    _fails(copy, message)


def test_a_magnitude_bound_may_fall_short_of_its_gains_by_rounding_only(copy: Path) -> None:
    """A signal's magnitude_bits is at least what its gain and bound imply (integer_bound_bits), less 1e-9 for a
    float's rounding in another writer; a bound below that is not a bound."""
    from encmc_cli.crypto.encoding import integer_bound_bits

    with h5py.File(copy, "r") as f:
        attrs = f["signals/theta"].attrs
        least = float(integer_bound_bits(np.float64(attrs["gain"]), np.float64(attrs["bound"])))
    _taken_then_refused(copy, "signals/theta", "magnitude_bits", least - 1e-9, least - 3e-9, "is not a valid bound")


def test_phis_magnitude_bound_must_lie_below_log2_q(copy: Path) -> None:
    """Φ's declared magnitude bound leaves room in the plaintext space: log2 q itself is refused, just below it
    is taken (the overflow checks rest on it)."""
    with reader.open_archive(copy) as archive:
        log2_q = float(archive.public_key.group.log2_q)
    _taken_then_refused(copy, "session", "phi_magnitude_bits", np.nextafter(log2_q, 0.0), log2_q, "is invalid")


def _taken_then_refused(copy: Path, group: str, attr: str, taken: float, refused: float, said: str) -> None:
    """``attr`` of ``group`` set to each value with the digest recomputed (what anyone can do to an unsigned
    archive): the first is read, the second refused with "ATTR VALUE SAID"."""
    for value, accepted in ((taken, True), (refused, False)):
        with h5py.File(copy, "r+") as f:
            f[group].attrs[attr] = value
        _redigest(copy)
        if accepted:
            reader.open_archive(copy).close()
        else:
            _fails(copy, f"{attr} {value!r} {said}")


def test_ciphertext_outside_the_subgroup_is_rejected(copy: Path, sk128) -> None:
    p = int(sk128.public.group.p)
    with h5py.File(copy, "r+") as f:
        ds = f["signals/tau_ext/ciphertext"]
        c1, c2 = fmt.from_rows(ds[3:4])
        ds[3:4] = fmt.to_rows([p - c1[0]], c2, 16)  # -c1: a non-residue, same checksum-valid write
    _fails(copy, "step 3 is not a valid ciphertext")
    with h5py.File(copy, "r+") as f:
        f["signals/tau_ext/ciphertext"][3:4] = fmt.to_rows([p + 1], c2, 16)  # c1 >= p
    _fails(copy, "step 3 is not a valid ciphertext")


def _redigest(path: Path) -> None:
    """What anyone can do to an unsigned archive: recompute its unkeyed content digest after an edit."""
    with h5py.File(path, "r+") as f:
        fmt.set_attr(f, "content_digest", fmt.content_digest(f))


@pytest.mark.parametrize("signal", ["theta", "tau_ext"])
def test_a_row_rewritten_with_p_minus_c2_is_refused_even_with_a_recomputed_digest(copy: Path, sk128,
                                                                                  signal: str) -> None:
    """p - c2 decrypts to -m (a flipped sign): only c2's subgroup check stands between it and the plant."""
    p = int(sk128.public.group.p)
    with h5py.File(copy, "r+") as f:
        ds = f[f"signals/{signal}/ciphertext"]
        c1, c2 = fmt.from_rows(ds[5:6])
        ds[5:6] = fmt.to_rows(c1, [p - c2[0]], 16)
    _redigest(copy)
    _fails(copy, f"/signals/{signal}", "step 5 is not a valid ciphertext")
    with h5py.File(copy, "r+") as f:
        ds = f[f"signals/{signal}/ciphertext"]
        ds[5:6] = fmt.to_rows(c1, [p + 1], 16)  # c2 >= p
    _redigest(copy)
    _fails(copy, "step 5 is not a valid ciphertext")


def test_blocks_of_an_archive_opened_without_its_content_pass_check_membership(copy: Path, sk128) -> None:
    """Opened without the verifying pass (``content=False``), :meth:`Archive.blocks` checks each block's
    subgroup membership as it reads it, raw rows excepted (their consumers check what they use): a p - c2 row,
    digest recomputed, is refused before its block reaches the caller."""
    p = int(sk128.public.group.p)
    with h5py.File(copy, "r+") as f:
        ds = f["signals/theta/ciphertext"]
        c1, c2 = fmt.from_rows(ds[5:6])
        ds[5:6] = fmt.to_rows(c1, [p - c2[0]], 16)
    _redigest(copy)
    with reader.open_archive(copy, content=False) as archive:
        assert not archive.pinned
        with pytest.raises(ArchiveError, match="/signals/theta step 5 is not a valid ciphertext"):
            next(archive.blocks())
    with reader.open_archive(copy, content=False) as archive:
        first, block = next(archive.blocks(raw=True))
        assert first == 0 and block["theta"].dtype == np.uint8  # raw: not checked here
    with reader.open_archive(copy, content=False) as archive:
        assert sum(len(b["theta"]) for _, b in archive.stream(raw=True)) == archive.steps  # digest intact
        assert not archive.pinned  # a pass that checked no membership pins nothing to stream against
        assert "ciphertexts" not in [c.name for c in archive.checks]  # nor says it checked any
        with pytest.raises(ArchiveError, match="/signals/theta step 5 is not a valid ciphertext"):
            list(archive.blocks())
    with reader.open_archive(copy, content=False) as archive:  # a plain stream checks membership unless told not to
        with pytest.raises(ArchiveError, match="/signals/theta step 5 is not a valid ciphertext"):
            list(archive.stream())


def test_an_altered_history_dataset_fails_the_digest_of_an_unsigned_archive(copy: Path, tmp_path: Path) -> None:
    """The digest covers every dataset's bytes, the edit history's Enc(α) included, not only the signals'."""
    scaled = tmp_path / "scaled.h5"
    edits.scale_file(copy, (2.0, 0.5), scaled, in_place=False)
    with h5py.File(scaled, "r+") as f:
        datasets: list[str] = []
        f["history"].visititems(lambda name, obj: datasets.append(name) if isinstance(obj, h5py.Dataset) else None)
        assert datasets, "a scaling stores Enc(α) in the history"
        for name in datasets:
            ds = f["history"][name]
            ds[...] = np.flip(ds[...])  # the same shape, dtype and checksum-valid write; other bytes
    _fails(scaled, "content digest does not match")


def test_an_archive_whose_writer_stopped_before_the_end_fails_the_complete_check(tmp_path: Path, sk128,
                                                                                monkeypatch) -> None:
    """The "complete" mark stays false until the very last write: the file as it stands once every row is
    written (flushed and copied just before the content digest, where the writer is stopped) is refused as
    incomplete, and nothing appears under the final name."""
    target, snapshot = tmp_path / "half.h5", tmp_path / "snapshot.h5"

    def stop_here(f: h5py.File, known=None) -> str:
        f.flush()
        (temporary,) = (p for p in tmp_path.iterdir() if p != snapshot)  # the writer's, under another name
        shutil.copy(temporary, snapshot)
        raise KeyboardInterrupt

    monkeypatch.setattr(writer, "content_digest", stop_here)
    with pytest.raises(KeyboardInterrupt):
        writer.write_archive(target, sk128.public, {"scenario": "x", "Ts": 0.02, "steps": 1000}, SPECS, [],
                             _rows(sk128.public, 1000))
    assert not target.exists()
    with h5py.File(snapshot, "r") as f:
        assert f.attrs["complete"] == False  # noqa: E712 (numpy's bool)
    _fails(snapshot, "incomplete")


def test_interrupted_record_leaves_nothing(tmp_path: Path, sk128) -> None:
    target = tmp_path / "never.h5"

    def boom(k: int) -> None:
        if k == 20:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        record_session(SHORT, sk128, target, on_step=boom)
    assert list(tmp_path.iterdir()) == []


def test_existing_archive_is_not_overwritten_without_force(recorded, sk128) -> None:
    path, _ = recorded
    before = path.read_bytes()
    with pytest.raises(Exception, match="already exists"):
        record_session(SHORT, sk128, path)
    assert path.read_bytes() == before


def _rows(pk: public.PublicKey, n: int):
    one = elgamal.encrypt(pk, np.array([0.5]), 1e6)
    block = {"theta": (one.c1 * 500, one.c2 * 500), "tau_ext": (one.c1 * 500, one.c2 * 500)}
    for _ in range(n // 500):
        yield block


def _peak_write(tmp_path: Path, sk, n: int) -> int:
    specs = SPECS
    tracemalloc.start()
    writer.write_archive(tmp_path / f"big{n}.h5", sk.public, {"scenario": "x", "Ts": 0.02, "steps": n}, specs,
                    [], _rows(sk.public, n))
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return peak


def test_writer_memory_does_not_grow_with_length(tmp_path: Path, sk128) -> None:
    small, large = _peak_write(tmp_path, sk128, 5_000), _peak_write(tmp_path, sk128, 100_000)
    assert large < 1.5 * small + 2**20, (small, large)
    with reader.open_archive(tmp_path / "big100000.h5") as archive:
        assert archive.steps == 100_000


@pytest.mark.parametrize("write_rows", [64, 7])
def test_writing_a_few_rows_at_a_time_gives_the_same_archive(tmp_path: Path, sk128, write_rows: int) -> None:
    """A real-time recording writes a few rows at a time: the rows, the digests and the HDF5 chunking (whole
    1024-row checksummed chunks) are those of the archive written a chunk at a time."""
    specs = SPECS
    session = {"scenario": "x", "Ts": 0.02, "steps": 2500}
    blocks = list(_rows(sk128.public, 2500))
    whole = writer.write_archive(tmp_path / "whole.h5", sk128.public, session, specs, [], iter(blocks))
    few = writer.write_archive(tmp_path / "few.h5", sk128.public, session, specs, [], iter(blocks),
                               write_rows=write_rows)
    assert few["content_digest"] == whole["content_digest"] and few["steps"] == 2500
    with h5py.File(tmp_path / "whole.h5") as a, h5py.File(tmp_path / "few.h5") as b:
        for name in ("theta", "tau_ext"):
            da, db = a[f"signals/{name}/ciphertext"], b[f"signals/{name}/ciphertext"]
            assert db.chunks == da.chunks == (fmt.chunk_size(), 2, da.shape[2]) and db.fletcher32
            assert np.array_equal(da[()], db[()])
    with reader.open_archive(tmp_path / "few.h5") as archive:
        archive.verify()


def test_the_next_write_removes_what_a_killed_writer_left_and_nothing_else(tmp_path: Path) -> None:
    """A writer killed outright leaves .NAME.HOST.PID.XXXX.tmp; the next write of NAME removes it once that
    process is gone, and leaves alone a live writer's file, another host's, another target's and any name it
    did not make."""
    from encmc_cli.infra import atomic

    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()  # its pid no longer runs
    host = atomic._host()
    stale = tmp_path / f".out.bin.{host}.{gone.pid}.k3j2.tmp"
    kept = [tmp_path / f".out.bin.{host}.{os.getppid()}.a1b2.tmp",  # a writer still at work
            tmp_path / f".out.bin.otherhost.{gone.pid}.c3d4.tmp",  # we cannot see that host's processes
            tmp_path / f".other.bin.{host}.{gone.pid}.e5f6.tmp",  # another target's
            tmp_path / ".out.bin.x7y8z9.tmp"]  # no host and pid: not ours to judge
    for path in (stale, *kept):
        path.write_bytes(b"half-written")
    assert atomic.leftovers(tmp_path / "out.bin") == [stale]
    with atomic.atomic_output(tmp_path / "out.bin") as tmp:
        assert tmp.name.startswith(f".out.bin.{host}.{os.getpid()}.")
        tmp.write_bytes(b"complete")
    assert (tmp_path / "out.bin").read_bytes() == b"complete"
    assert not stale.exists() and all(p.read_bytes() == b"half-written" for p in kept)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="zombies are told apart through /proc")
def test_a_killed_writer_not_yet_reaped_counts_as_gone() -> None:
    """A writer killed by SIGKILL stays a zombie until its parent reaps it; its temporary file is still stale."""
    import signal
    import time

    from encmc_cli.infra import atomic

    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        assert atomic._alive(child.pid)
        child.send_signal(signal.SIGKILL)
        deadline = time.monotonic() + 10
        while atomic._alive(child.pid) and time.monotonic() < deadline:  # not reaped: a zombie
            time.sleep(0.01)
        assert not atomic._alive(child.pid)
    finally:
        child.kill()
        child.wait()


def test_a_failed_write_closes_its_row_generator_before_it_returns(tmp_path: Path, sk128) -> None:
    """scale's rows come from a generator that owns a worker process: a write that fails must close it at once.
    Left to the garbage collector, its clean-up ran at exit after its pipe's own finalizer, and a full disk
    printed a traceback after the error line."""
    pk = sk128.public
    enc = elgamal.encrypt(pk, np.zeros(4), 1e3, bound=1.0)
    rows = fmt.to_rows(enc.c1, enc.c2, fmt.width(pk))
    spec = fmt.SignalSpec("theta", 0, "rad", "", 1e3, 1.0, 10.0)
    closed: list[str] = []

    def blocks():
        try:
            yield {"theta": rows}
            yield {"omega": rows}  # not a signal of the archive: the writer refuses it while this waits
            yield {"theta": rows}
        finally:
            closed.append("closed")

    source = blocks()  # still referenced: only the writer can have closed it
    with pytest.raises(ValueError, match="row block has signals"):
        writer.write_archive(tmp_path / "a.h5", pk, {"scenario": "free", "Ts": 0.02, "steps": 8}, [spec], [],
                             source)
    assert closed == ["closed"]
    assert source.gi_frame is None
    assert not (tmp_path / "a.h5").exists()
    assert list(tmp_path.iterdir()) == []


def _signal_row_swapped(f: h5py.File) -> None:
    ds = f["signals/theta/ciphertext"]
    first, second = ds[0:1].copy(), ds[1:2].copy()  # two valid ciphertexts, in the other order
    ds[0:1], ds[1:2] = second, first


@pytest.mark.parametrize(
    "edit",
    [
        lambda f: f.attrs.__setitem__("created_by", "someone else"),  # a root attribute
        lambda f: f["history/0000"].attrs.__setitem__("utc", "2020-01-01T00:00:00+00:00"),  # a group's
        lambda f: f["signals/theta/ciphertext"].attrs.__setitem__("note", "added"),  # a dataset's
        lambda f: f.create_group("extra"),  # an object that was not there
        _signal_row_swapped,  # the signals' bytes
        lambda f: f["signals/theta/ciphertext"].attrs.__setitem__("note", float("nan")),  # JSON has no word for
    ],
    ids=["root-attribute", "history-attribute", "dataset-attribute", "new-group", "signal-rows", "nan-attribute"],
)
def test_every_object_attribute_and_byte_is_under_the_content_digest(copy: Path, edit) -> None:
    """The digest covers the root's attributes (but the digest and the complete mark), every object's path and
    attributes, and every dataset's bytes: each edit, on an unsigned archive, fails it."""
    with h5py.File(copy, "r+") as f:
        edit(f)
    _fails(copy, "content digest does not match")


def test_signals_of_different_lengths_are_refused_and_nothing_is_published(tmp_path: Path, sk128) -> None:
    one = elgamal.encrypt(sk128.public, np.array([0.5]), 1e6)
    blocks = [{"theta": (one.c1 * 3, one.c2 * 3), "tau_ext": (one.c1 * 2, one.c2 * 2)}]
    with pytest.raises(ValueError, match="signals have different lengths: {'theta': 3, 'tau_ext': 2}"):
        writer.write_archive(tmp_path / "a.h5", sk128.public, {"scenario": "x", "Ts": 0.02}, SPECS, [],
                             iter(blocks))
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("name, suggestion", [
    ("motion.npz", "motion.h5"), ("motion.CSV", "motion.h5"), ("motion.csv ", "motion.h5"), ("m.h5.npz", "m.h5"),
    ("m.hdf5.png", "m.hdf5"), ("lab.key", "lab.h5"), ("lab.zpub", "lab.h5"), ("a.json", "a.h5"), ("a.txt", "a.h5"),
    ("a.npy", "a.h5"), ("a.pdf", "a.h5"), ("a.svg", "a.h5"), ("a.pub", "a.h5"), ("a.sign", "a.h5"),
    ("a.zkey", "a.h5"), ("motion.mcap", "motion.h5"),
])
def test_an_archive_named_like_another_format_is_refused_with_a_name_to_use(name: str, suggestion: str) -> None:
    from encmc_cli.errors import ParameterError
    with pytest.raises(ParameterError, match="is named like a .* file, but an archive is HDF5") as refused:
        writer.check_archive_name(Path("out") / name)
    assert str(refused.value).endswith(f"name it {suggestion}")


@pytest.mark.parametrize("name", ["motion", "motion.h5", "motion.hdf5", "motion.bin", "motion.csv.h5"])
def test_an_archive_name_of_no_other_format_is_taken_as_given(name: str) -> None:
    writer.check_archive_name(name)


def test_the_writer_keeps_an_existing_file_unless_forced(tmp_path: Path, sk128) -> None:
    target = tmp_path / "a.h5"
    target.write_bytes(b"precious")
    from encmc_cli.errors import EncmcError
    with pytest.raises(EncmcError, match="already exists"):
        writer.write_archive(target, sk128.public, {"scenario": "x", "Ts": 0.02}, SPECS, [],
                             iter(_rows(sk128.public, 500)))
    assert target.read_bytes() == b"precious" and sorted(p.name for p in tmp_path.iterdir()) == ["a.h5"]
    writer.write_archive(target, sk128.public, {"scenario": "x", "Ts": 0.02}, SPECS, [],
                         iter(_rows(sk128.public, 500)), force=True)
    with reader.open_archive(target) as archive:
        assert archive.steps == 500


def test_an_archive_of_no_steps_has_empty_datasets_and_verifies(tmp_path: Path, sk128) -> None:
    writer.write_archive(tmp_path / "zero.h5", sk128.public, {"scenario": "x", "Ts": 0.02}, SPECS, [], iter([]))
    with h5py.File(tmp_path / "zero.h5") as f:
        assert [f[f"signals/{s}/ciphertext"].shape[0] for s in ("theta", "tau_ext")] == [0, 0]
    with reader.open_archive(tmp_path / "zero.h5") as archive:
        assert archive.steps == 0
        archive.verify()


def test_times_in_an_archive_are_utc_to_the_second() -> None:
    """The archive's times (recorded_utc, each edit's utc) are ISO 8601 in UTC, whole seconds: no finer clock
    reading than a second leaves the plant side in the metadata."""
    import re

    assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\+00:00", fmt.utc_now())


def test_a_datasets_blocks_are_all_its_rows_in_order(tmp_path: Path) -> None:
    """The content digest reads a dataset in blocks: every row must be in one, however many blocks it takes
    (a digest of the first block only would let every later row be rewritten)."""
    import hashlib

    rows = np.arange(10 * 2 * 3, dtype=np.uint8).reshape(10, 2, 3)
    with h5py.File(tmp_path / "d.h5", "w") as f:
        ds = f.create_dataset("rows", data=rows)
        blocks = list(fmt.dataset_blocks(ds, chunk_rows=4))
        assert [len(b) for b in blocks] == [4, 4, 2]
        assert np.array_equal(np.concatenate(blocks), rows)
        assert fmt.rows_digest(fmt.dataset_blocks(ds, chunk_rows=4)) == hashlib.sha256(rows.tobytes()).hexdigest()


@pytest.mark.parametrize("bits, w", [(128, 16), (129, 17), (135, 17), (136, 17), (2048, 256), (2049, 257)])
def test_a_ciphertext_component_takes_the_byte_length_of_p(bits: int, w: int) -> None:
    """Rows are fixed-width big-endian: one byte short for a p of 8k + 1 bits would cut its top bit off."""
    from types import SimpleNamespace

    assert fmt.width(SimpleNamespace(group=SimpleNamespace(bits=bits))) == w


def test_the_formats_records_are_frozen_values() -> None:
    """A signal's spec, a history entry and a check's verdict are values: reassigning a field (a check's ok,
    say) after the fact must fail, not change what was decided."""
    import dataclasses

    for record, name in ((SPECS[0], "gain"), (fmt.HistoryEntry({"operation": "record"}), "attrs"),
                         (fmt.Check("digest", False, "does not match"), "ok")):
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(record, name, None)


def test_every_dataset_of_an_edited_archive_carries_the_checksum_filter(copy: Path, tmp_path: Path) -> None:
    """A flipped bit in storage is found by HDF5's Fletcher-32 on read: the edit history's Enc(α) as well as
    the signals'."""
    scaled = tmp_path / "scaled.h5"
    edits.scale_file(copy, (2.0, 0.5), scaled, in_place=False)
    with h5py.File(scaled) as f:
        datasets: dict[str, h5py.Dataset] = {}
        f.visititems(lambda name, obj: datasets.setdefault(name, obj) if isinstance(obj, h5py.Dataset) else None)
        assert any(name.startswith("history/") for name in datasets)
        assert [name for name, ds in datasets.items() if not ds.fletcher32] == []


def test_the_chunk_size_is_read_when_used(tmp_path, sk128) -> None:
    """memory.chunk_rows is a tunable like the others: tuned() changes the chunks of an archive written and the
    blocks read, in this process, without a reload."""
    from encmc_cli import config
    from encmc_cli.loops.recording import record_session
    from encmc_cli.memory.reader import open_archive
    from encmc_cli.sim.scenarios import get_scenario

    with config.tuned(memory__chunk_rows=64):
        record_session(get_scenario("free").override({"duration": 3.0}), sk128, tmp_path / "a.h5")
        with open_archive(tmp_path / "a.h5") as archive:
            firsts = [first for first, _ in archive.blocks()]
            assert firsts == list(range(0, archive.steps, 64)) and len(firsts) > 2
            paths = [path for _, _, path in archive.streams]
    with h5py.File(tmp_path / "a.h5", "r") as f:
        assert all(f[path].chunks[0] == 64 for path in paths)
    assert fmt.chunk_size() == config.default("memory.chunk_rows")


def test_an_archive_whose_joint_no_reader_takes_is_never_written(tmp_path: Path, sk128) -> None:
    """The writer holds every signal's joint to the reader's rule (format.JOINT_NAME): a memory's upload or an
    API caller with a joint named otherwise gets one error, and nothing appears under the name."""
    import dataclasses

    specs = [dataclasses.replace(s, joint="yaw axis") for s in SPECS]
    with pytest.raises(writer.EncmcError, match="joint name 'yaw axis' is not 1 to 64 letters"):
        writer.write_archive(tmp_path / "x.h5", sk128.public, {"scenario": "x", "Ts": 0.02, "steps": 0}, specs, [],
                             iter([]))
    assert list(tmp_path.iterdir()) == []
    # a long name is shown by its first 70 characters (the line stays readable), quoted as given
    long = [dataclasses.replace(s, joint="j" * 65 + "x" * 10) for s in SPECS]
    with pytest.raises(writer.EncmcError) as info:
        writer.write_archive(tmp_path / "x.h5", sk128.public, {"scenario": "x", "Ts": 0.02, "steps": 0}, long, [],
                             iter([]))
    assert f"joint name {'j' * 65 + 'x' * 5!r} is not 1 to 64 letters" in info.value.template[0], info.value.template


def test_a_small_keys_warning_points_at_the_code_that_opened_the_archive(recorded) -> None:
    """An API caller's warning names its own line (where it opened the archive), not encmc's internals."""
    import warnings

    from encmc_cli.errors import WeakKeyWarning

    path = recorded[0]
    for opening in (lambda: reader.open_archive(path), lambda: reader.open_trusted(path)):
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            opening().close()
        weak = [w for w in caught if issubclass(w.category, WeakKeyWarning)]
        assert len(weak) == 1 and weak[0].filename == __file__, [(w.filename, w.lineno) for w in weak]
