"""Keyless edits of packed (lattice) archives against NumPy on the decrypted motions: blend, smooth across blocks,
scale; levels spent and refused once used up; the wrong key and mismatched archives refused."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from encmc_cli.crypto.lattice.secret import generate
from encmc_cli.errors import ArchiveError, ParameterError
from encmc_cli.memory.format import HistoryEntry
from encmc_cli.memory.packed import BLOCK_STEPS, PackedSignal, open_packed_archive, write_packed_archive
from encmc_cli.memory.packed_edits import blend, scale_packed, smooth
from encmc_cli.roles.lattice_plant import decrypt_packed_signals

#: CKKS's error after one product, relative to the values' size (measured: about 1e-7).
TOL = 1e-5


@pytest.fixture(scope="module")
def lattice_sk():
    return generate()


def _archive(sk, path: Path, series: dict[str, np.ndarray], Ts: float = 0.02) -> Path:
    steps = len(next(iter(series.values())))
    specs = [PackedSignal(name, n, "rad" if name == "theta" else "N m", name, 10.0, "yaw")
             for n, name in enumerate(series)]
    blocks = {name: [sk.encrypt_symmetric_bytes(x[s:s + BLOCK_STEPS]) for s in range(0, steps, BLOCK_STEPS)]
              for name, x in series.items()}
    write_packed_archive(path, sk.public, {"steps": steps, "Ts": Ts, "scenario": "test"}, specs,
                         [HistoryEntry({"operation": "record"})], blocks)
    return path


def _decrypted(sk, path: Path) -> dict[str, np.ndarray]:
    with open_packed_archive(path) as archive:
        return decrypt_packed_signals(archive, sk)


@settings(max_examples=4, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), taps=st.one_of(
    st.lists(st.floats(-1, 1), min_size=1, max_size=17).map(lambda t: t if len(t) % 2 else t + [0.3]),
    st.just([0.1 * k for k in range(17)])))  # asymmetric: a correlation in place of the convolution would fail
def test_smooth_is_numpys_convolution_across_blocks(lattice_sk, tmp_path_factory, seed: int, taps: list) -> None:
    """Two blocks and a short one (4500 steps): the filter reaches into the neighbouring block at each boundary."""
    folder = tmp_path_factory.mktemp("smooth")
    x = np.random.default_rng(seed).uniform(-2, 2, 4500)  # three blocks, two boundaries, a short last block
    source = _archive(lattice_sk, folder / "a.h5", {"theta": x})
    with open_packed_archive(source) as archive:
        smooth(archive, taps, lattice_sk.public, folder / "s.h5")
    got = _decrypted(lattice_sk, folder / "s.h5")["theta"]
    assert np.allclose(got, np.convolve(x, taps, mode="same"), atol=TOL * 2 * (1 + np.sum(np.abs(taps))))
    with open_packed_archive(folder / "s.h5") as smoothed:
        assert smoothed.signals["theta"].levels == 1 and smoothed.history[-1]["operation"] == "smooth"


@settings(max_examples=4, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), weight=st.floats(-1, 2))
def test_blend_is_the_weighted_sum(lattice_sk, tmp_path_factory, seed: int, weight: float) -> None:
    folder = tmp_path_factory.mktemp("blend")
    rng = np.random.default_rng(seed)
    xa, xb = rng.uniform(-3, 3, (2, 2, 300))
    a = _archive(lattice_sk, folder / "a.h5", {"theta": xa[0], "tau_ext": xa[1]})
    b = _archive(lattice_sk, folder / "b.h5", {"theta": xb[0], "tau_ext": xb[1]})
    with open_packed_archive(a) as first, open_packed_archive(b) as second:
        blend(first, second, weight, lattice_sk.public, folder / "c.h5")
    got = _decrypted(lattice_sk, folder / "c.h5")
    for n, name in enumerate(("theta", "tau_ext")):
        assert np.allclose(got[name], (1 - weight) * xa[n] + weight * xb[n], atol=TOL * 3 * (1 + abs(weight)))


def test_levels_run_out_and_mismatches_are_refused(lattice_sk, tmp_path: Path) -> None:
    x = np.linspace(-1, 1, 100)
    a = _archive(lattice_sk, tmp_path / "a.h5", {"theta": x})
    with open_packed_archive(a) as archive:
        scale_packed(archive, lattice_sk.public, {"yaw": (2.0, 1.0)}, 10.0, tmp_path / "x2.h5")
    with open_packed_archive(tmp_path / "x2.h5") as once:
        smooth(once, [0.25, 0.5, 0.25], lattice_sk.public, tmp_path / "x2s.h5")
    assert np.allclose(_decrypted(lattice_sk, tmp_path / "x2s.h5")["theta"],
                       np.convolve(2 * x, [0.25, 0.5, 0.25], mode="same"), atol=1e-4)
    with open_packed_archive(tmp_path / "x2s.h5") as twice, pytest.raises(ArchiveError, match="none left"):
        scale_packed(twice, lattice_sk.public, {"yaw": (2.0, 1.0)}, 10.0, tmp_path / "no.h5")
    other = generate()
    with open_packed_archive(a) as archive, pytest.raises(ArchiveError, match="is not the archive's"):
        smooth(archive, [1.0], other.public, tmp_path / "no.h5")
    short = _archive(lattice_sk, tmp_path / "short.h5", {"theta": x[:50]})
    with open_packed_archive(a) as first, open_packed_archive(short) as second, \
            pytest.raises(ArchiveError, match="one length"):
        blend(first, second, 0.5, lattice_sk.public, tmp_path / "no.h5")
    with open_packed_archive(a) as archive:
        for taps in ([0.5, 0.5], [], [1.0] * 19, [float("nan")]):
            with pytest.raises(ParameterError, match="odd number of finite taps"):
                smooth(archive, taps, lattice_sk.public, tmp_path / "no.h5")
        with pytest.raises(ParameterError, match="does not store"):
            scale_packed(archive, lattice_sk.public, {"omega": (2.0, 1.0)}, 10.0, tmp_path / "no.h5")
    assert not (tmp_path / "no.h5").exists()


def test_a_crafted_packed_archive_cannot_make_the_reader_hang(lattice_sk, tmp_path: Path) -> None:
    """A dataset that declares more than it stores (unallocated chunks: a read would fill zeros for as long as the
    shape says), one the format does not declare, and an absurd block size: each refused before it is read."""
    import h5py

    from encmc_cli.memory.format import set_attr

    def crafted(change) -> Path:
        path = _archive(lattice_sk, tmp_path / f"{change.__name__}.h5", {"theta": np.zeros(10)})
        with h5py.File(path, "r+") as f:
            change(f)
        return path

    def sparse_offsets(f) -> None:
        del f["signals/theta/offsets"]
        f["signals/theta"].create_dataset("offsets", shape=(1 << 40,), dtype=np.int64, chunks=(1 << 16,))

    def extra(f) -> None:
        f["signals/theta"].create_dataset("plain", data=np.arange(10.0))

    def block_size(f) -> None:
        set_attr(f["signals/theta"], "block_steps", 0)

    def steps(f) -> None:
        f["session"].attrs["steps"] = 1 << 40

    for change, refusal in ((sparse_offsets, "declares"), (extra, "not a dataset the packed format declares"),
                            (block_size, "steps a block"), (steps, "not 536870912 blocks")):
        with pytest.raises(ArchiveError, match=refusal):
            open_packed_archive(crafted(change))


def test_export_refuses_an_archive_that_decodes_beyond_its_bound(lattice_sk, tmp_path: Path) -> None:
    """A block whose values exceed the signal's declared bound was not made by encmc's recording: its decryption
    is not given out."""
    path = _archive(lattice_sk, tmp_path / "big.h5", {"theta": np.full(10, 50.0)})  # the bound is 10
    with open_packed_archive(path) as archive, pytest.raises(ArchiveError, match="decodes beyond its declared"):
        decrypt_packed_signals(archive, lattice_sk)
