"""What an archive's public metadata must not allow: re-simulating the motion, or reading max |Φ|."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
from conftest import run_encmc

import encmc_cli as encmc
from encmc_cli.crypto.encoding import integer_bound_bits
from encmc_cli.sim import design


def test_record_draws_its_seed_shows_it_and_never_stores_it(tmp_path: Path, sk128) -> None:
    runs = [encmc.record(sk128, encmc.build_scenario("free", duration=0.2), out=tmp_path / f"{n}.h5") for n in range(3)]
    seeds = [r.metrics["seed"] for r in runs]
    assert len(set(seeds)) == 3 and all(s != 0 for s in seeds)  # drawn, not the default 0
    for run in runs:
        with h5py.File(run.archive) as f:
            found = []
            f.visititems(lambda name, obj: found.extend(str(v) for v in obj.attrs.values()))
            found.extend(str(v) for v in f.attrs.values())
        assert str(run.metrics["seed"]) not in " ".join(found)
    given = encmc.record(sk128, encmc.build_scenario("free", duration=0.2, seed=7), out=tmp_path / "given.h5")
    assert given.metrics["seed"] == 7


def test_record_cli_reports_the_seed(tmp_path: Path) -> None:
    encmc.save_key(encmc.generate_key(), tmp_path / "k")
    out = json.loads(run_encmc("record", "--key", str(tmp_path / "k.key"), "--duration", "0.1", "--out",
                               str(tmp_path / "a.h5"), "--json").stdout)
    assert isinstance(out["seed"], int)
    text = run_encmc("record", "--key", str(tmp_path / "k.key"), "--duration", "0.1", "--seed", "5", "--out",
                     str(tmp_path / "b.h5")).stdout
    assert "seed" in text and "5 (of the operator's trajectory; not stored in the archive)" in text


def test_the_archive_declares_a_bound_on_phi_not_its_largest_entry(tmp_path: Path, sk128) -> None:
    rec = encmc.record(sk128, encmc.build_scenario("free", duration=0.1, seed=1), out=tmp_path / "a.h5")
    largest = float(np.max(np.abs(design.controller_matrix())))  # 1/Ts plus rounding: 50.000000000000036
    with h5py.File(rec.archive) as f:
        stored = float(f["session"].attrs["phi_magnitude_bits"])
    assert stored == float(integer_bound_bits(np.float64(1e6), np.float64(64.0)))  # next power of two: 64
    assert stored != float(integer_bound_bits(np.float64(1e6), np.float64(largest)))
    declared = encmc.record(sk128, encmc.build_scenario("free", duration=0.1, seed=1, overrides={"bounds.phi": 100}), out=tmp_path / "b.h5")
    with h5py.File(declared.archive) as f:
        assert float(f["session"].attrs["phi_magnitude_bits"]) == float(
            integer_bound_bits(np.float64(1e6), np.float64(100.0)))


def test_a_declared_phi_bound_below_phi_is_refused(tmp_path: Path, sk128) -> None:
    import pytest

    from encmc_cli.errors import ParameterError

    with pytest.raises(ParameterError, match="exceeds bounds.phi"):
        encmc.record(sk128, encmc.build_scenario("free", duration=0.1, overrides={"bounds.phi": 10}), out=tmp_path / "c.h5")
    assert not (tmp_path / "c.h5").exists()
