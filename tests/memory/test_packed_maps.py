"""Edits in time of packed (lattice) archives against NumPy on the decrypted motions: retime (the schedule of the
ElGamal retime, applied twice), cut and concatenation across blocks, scaling by Enc(α) with α nowhere in the file;
levels spent and refused once used up; a key without the rotations refused."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from encmc_cli.crypto.lattice import secret as lattice_secret
from encmc_cli.crypto.lattice.secret import generate
from encmc_cli.errors import ArchiveError, EncmcError
from encmc_cli.memory.packed import open_packed_archive
from encmc_cli.memory.packed_edits import scale_packed
from encmc_cli.memory.packed_maps import concat_packed, cut_packed, retime_packed
from encmc_cli.memory.retime import output_steps, schedule

from test_packed_edits import _archive, _decrypted

#: CKKS's error after one product, relative to the values' size (measured: about 1e-6 after a retime)
TOL = 1e-5


@pytest.fixture(scope="module")
def lattice_sk():
    return generate()


def _interpolated(x: np.ndarray, factor: float) -> np.ndarray:
    k, lam = schedule(len(x), factor)
    return (1 - lam) * x[k] + lam * x[k + 1]


@settings(max_examples=4, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), first=st.floats(0.3, 3.0), second=st.floats(0.3, 3.0),
       steps=st.integers(2, 900))
def test_retime_twice_is_the_interpolation_of_the_interpolation(lattice_sk, tmp_path_factory, seed: int,
                                                                 first: float, second: float, steps: int) -> None:
    folder = tmp_path_factory.mktemp("retime")
    x = np.random.default_rng(seed).uniform(-2, 2, steps)
    source = _archive(lattice_sk, folder / "a.h5", {"theta": x, "tau_ext": -x})
    if output_steps(steps, first) < 2 or output_steps(output_steps(steps, first), second) < 2:
        return  # refused by the ElGamal retime too: nothing of the motion left
    with open_packed_archive(source) as archive:
        retime_packed(archive, first, lattice_sk.public, folder / "r1.h5")
    with open_packed_archive(folder / "r1.h5") as once:
        assert once.signals["theta"].levels == 1 and once.history[-1]["operation"] == "retime"
        retime_packed(once, second, lattice_sk.public, folder / "r2.h5")
    want = _interpolated(_interpolated(x, first), second)
    got = _decrypted(lattice_sk, folder / "r2.h5")
    assert got["theta"].shape == want.shape
    assert np.allclose(got["theta"], want, atol=TOL * 2) and np.allclose(got["tau_ext"], -want, atol=TOL * 2)
    with open_packed_archive(folder / "r2.h5") as twice, pytest.raises(ArchiveError, match="none left"):
        retime_packed(twice, 2.0, lattice_sk.public, folder / "r3.h5")


def test_a_long_retime_across_blocks(lattice_sk, tmp_path: Path) -> None:
    """4500 steps slowed by 1.7 (three input blocks into four): the map's pairs of blocks and its baby-step
    giant-step sums, against NumPy; then sped up by 0.37."""
    x = np.cumsum(np.random.default_rng(7).normal(0, 0.05, 4500))
    source = _archive(lattice_sk, tmp_path / "a.h5", {"theta": x})
    with open_packed_archive(source) as archive:
        retime_packed(archive, 1.7, lattice_sk.public, tmp_path / "slow.h5")
    assert np.allclose(_decrypted(lattice_sk, tmp_path / "slow.h5")["theta"], _interpolated(x, 1.7),
                       atol=TOL * (1 + np.max(np.abs(x))))
    with open_packed_archive(source) as archive:
        retime_packed(archive, 0.37, lattice_sk.public, tmp_path / "fast.h5")
    assert np.allclose(_decrypted(lattice_sk, tmp_path / "fast.h5")["theta"], _interpolated(x, 0.37),
                       atol=TOL * (1 + np.max(np.abs(x))))


@settings(max_examples=4, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), steps=st.integers(2, 5000), data=st.data())
def test_cut_keeps_exactly_the_window(lattice_sk, tmp_path_factory, seed: int, steps: int, data) -> None:
    folder = tmp_path_factory.mktemp("cut")
    first = data.draw(st.integers(0, steps - 1))
    last = data.draw(st.integers(first + 1, steps))
    x = np.random.default_rng(seed).uniform(-1, 1, steps)
    source = _archive(lattice_sk, folder / "a.h5", {"theta": x})
    with open_packed_archive(source) as archive:
        cut_packed(archive, first, last, lattice_sk.public, folder / "c.h5")
    got = _decrypted(lattice_sk, folder / "c.h5")["theta"]
    assert np.allclose(got, x[first:last], atol=TOL)
    # what the cut left out is not in the file, even encrypted: every slot beyond the window decrypts to zero
    with open_packed_archive(folder / "c.h5") as cut:
        blocks = cut.block_bytes("theta")
    for data_ in blocks:
        values = lattice_sk.decrypt(lattice_sk.public.ciphertext_from_bytes(data_), flooding=0)
        assert np.max(np.abs(values[2048:])) < TOL
    assert np.max(np.abs(lattice_sk.decrypt(lattice_sk.public.ciphertext_from_bytes(blocks[-1]),
                                            flooding=0)[(last - first - 1) % 2048 + 1:])) < TOL


def test_concat_joins_archives_of_any_length_and_level(lattice_sk, tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    xs = [rng.uniform(-1, 1, n) for n in (100, 2048, 2500)]
    paths = [_archive(lattice_sk, tmp_path / f"p{n}.h5", {"theta": x}) for n, x in enumerate(xs)]
    with open_packed_archive(paths[0]) as archive:  # one part a level lower than the others
        scale_packed(archive, lattice_sk.public, {"yaw": (3.0, 1.0)}, 10.0, tmp_path / "p0x3.h5")
    parts = [tmp_path / "p0x3.h5", paths[1], paths[2], paths[0]]
    opened = [open_packed_archive(p) for p in parts]
    try:
        concat_packed(opened, lattice_sk.public, tmp_path / "all.h5")
    finally:
        for archive in opened:
            archive.close()
    want = np.r_[3 * xs[0], xs[1], xs[2], xs[0]]
    got = _decrypted(lattice_sk, tmp_path / "all.h5")["theta"]
    assert np.allclose(got, want, atol=TOL * 3)
    with open_packed_archive(tmp_path / "all.h5") as joined:
        assert joined.signals["theta"].levels == 0 and joined.steps == len(want)


def test_scaling_stores_enc_alpha_and_never_alpha(lattice_sk, tmp_path: Path) -> None:
    """α = (1.2345678, -0.4321) per joint of two: the result is α times the source, and no attribute or dataset
    of the file holds α's value (Enc(α) is a ciphertext; the history keeps the declared bound)."""
    rng = np.random.default_rng(11)
    series = {f"{q}.{j}": rng.uniform(-1, 1, 300) for j in ("a", "b") for q in ("theta", "tau_ext")}
    from encmc_cli.memory.format import HistoryEntry
    from encmc_cli.memory.packed import BLOCK_STEPS, PackedSignal, write_packed_archive
    specs = [PackedSignal(name, n, "rad", name, 10.0, name.split(".")[1]) for n, name in enumerate(series)]
    blocks = {name: [lattice_sk.encrypt_symmetric_bytes(x[:BLOCK_STEPS])] for name, x in series.items()}
    write_packed_archive(tmp_path / "j.h5", lattice_sk.public, {"steps": 300, "Ts": 0.02}, specs,
                         [HistoryEntry({"operation": "record"})], blocks)
    alpha = {"a": (1.2345678, -0.4321)}
    with open_packed_archive(tmp_path / "j.h5") as archive:
        scale_packed(archive, lattice_sk.public, alpha, 5.0, tmp_path / "s.h5")
    got = _decrypted(lattice_sk, tmp_path / "s.h5")
    assert np.allclose(got["theta.a"], 1.2345678 * series["theta.a"], atol=TOL)
    assert np.allclose(got["tau_ext.a"], -0.4321 * series["tau_ext.a"], atol=TOL)
    assert np.allclose(got["theta.b"], series["theta.b"], atol=TOL)
    found = []
    with h5py.File(tmp_path / "s.h5", "r") as f:
        f.visititems(lambda path, obj: found.extend(f"{path}@{k}={v}" for k, v in obj.attrs.items()))
        assert sorted(f["history/0001"]) == ["enc_alpha_a", "enc_alpha_b"]
    assert not any("1.234" in text or "0.432" in text for text in found)
    with open_packed_archive(tmp_path / "s.h5") as scaled:
        assert scaled.signals["theta.a"].bound == 50.0 and scaled.history[-1]["alpha_bound"] == 5.0
        # an edit after it keeps the history's Enc(α)
        cut_packed(scaled, 10, 200, lattice_sk.public, tmp_path / "sc.h5")
    with h5py.File(tmp_path / "sc.h5", "r") as f:
        assert sorted(f["history/0001"]) == ["enc_alpha_a", "enc_alpha_b"]


def test_a_key_without_the_rotations_and_another_key_are_refused(lattice_sk, tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    x = np.linspace(-1, 1, 100)
    monkeypatch.setattr(lattice_secret, "ROTATIONS", (1, 2, 4, 8, -1, -2, -4, -8, 2048, -2048))  # the first keys'
    old = generate()
    monkeypatch.undo()
    assert not old.public.rotates_any() and lattice_sk.public.rotates_any()
    source = _archive(old, tmp_path / "a.h5", {"theta": x})
    with open_packed_archive(source) as archive, pytest.raises(EncmcError, match="rotation keys are too few"):
        retime_packed(archive, 2.0, old.public, tmp_path / "no.h5")
    with open_packed_archive(source) as archive, pytest.raises(ArchiveError, match="is not the archive's"):
        cut_packed(archive, 0, 50, lattice_sk.public, tmp_path / "no.h5")
    assert not (tmp_path / "no.h5").exists()


def test_the_reference_packed_archive_still_reads() -> None:
    """tests/data/reference-v5.h5 (tests/data/make_reference_archive.py --lattice): a 1-s recording retimed by 2,
    read and verified by this encmc, its history chained and bound to its data and metadata."""
    from encmc_cli.memory.packed import PACKED_VERSION

    reference = Path(__file__).resolve().parents[1] / "data" / f"reference-v{PACKED_VERSION}.h5"
    with open_packed_archive(reference) as archive:
        assert archive.steps == 99 and archive.parameters == "ckks-8192" and not archive.signed
        assert [e["operation"] for e in archive.history] == ["record", "retime"]
        assert {name: spec.levels for name, spec in archive.signals.items()} == {"theta": 1, "tau_ext": 1}
        entries = archive.provenance([])
        assert all(e.chained for e in entries) and entries[-1].data and entries[-1].metadata
        assert len(archive.block_bytes("theta")) == 1
