"""Keyless temporal editing: retime (interpolation folded into Dec+), cut and concat, and how they compose.

Beyond the paper's Remark 1: linear retiming needs no FHE. The memory stores Enc(x_k) ⊗ Enc(1 - λ) and
Enc(x_k+1) ⊗ Enc(λ) per output step; export and the follower's Dec+ sum the pair.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import assert_one_line_error, run_encmc

from encmc_cli import api
from encmc_cli.crypto import keyfiles, secret
from encmc_cli.errors import EncmcError, ParameterError
from encmc_cli.loops.recording import record_session
from encmc_cli.memory.provenance import history_failure
from encmc_cli.memory.reader import open_archive
from encmc_cli.memory.retime import schedule
from encmc_cli.sim.scenarios import get_scenario

SHIFT = 16.5  # rounding plus the encoding's nearest-element shift, in units of 1/γ


@pytest.fixture(scope="module")
def lab(tmp_path_factory, sk128):
    """A key, a 3-s free recording and a 3.5-s press into the block, both of one session's kind."""
    folder = tmp_path_factory.mktemp("retime")
    keyfiles.save_key_pair(sk128, folder / "k")
    runs = {}
    for name, scenario, duration in (("free", "free", 3.0), ("press", "scaling-contact", 3.5)):
        runs[name] = record_session(get_scenario(scenario).override({"duration": duration}), sk128,
                                    folder / f"{name}.h5")
    return folder, runs


def _export(folder: Path, archive: str, sk) -> np.ndarray:  # noqa: ANN001
    out = folder / f"{Path(archive).stem}-{np.random.default_rng().integers(1 << 30)}.npz"
    api.export(folder / archive, sk, out)
    with np.load(out) as data:
        return np.column_stack([data["t"], data["theta"], data["tau_ext"]])


@pytest.mark.parametrize("factor", [2.0, 0.5, 1.37])
def test_export_of_a_retimed_archive_is_the_interpolation(lab, sk128, factor: float, tmp_path: Path) -> None:
    folder, _ = lab
    out = tmp_path / "r.h5"
    assert run_encmc("retime", str(folder / "free.h5"), "--factor", str(factor), "--out", str(out)).returncode == 0
    source, retimed = _export(folder, "free.h5", sk128), _export(tmp_path, "r.h5", sk128)
    k, lam = schedule(len(source), factor)
    assert len(retimed) == len(k) == int(np.floor((len(source) - 1) * factor + 1e-9)) + 1
    assert np.allclose(retimed[:, 0], np.arange(len(k)) * 0.02)
    for column in (1, 2):
        reference = np.interp(retimed[:, 0] / factor, source[:, 0], source[:, column])
        # each weight is round(γ_λ w) up to the nearest-element shift: |δw| <= 16.5 / γ_λ, on each neighbour
        # (module docstring); the product's own shift adds a few units of 1/(γ_ξ γ_λ)
        neighbours = np.abs(source[k, column]) + np.abs(source[k + 1, column])
        bound = neighbours * SHIFT / 1e6 + 2 * SHIFT / 1e12
        assert np.all(np.abs(retimed[:, column] - reference) <= bound), column
    assert np.max(np.abs(retimed[:, 1] - np.interp(retimed[:, 0] / factor, source[:, 0], source[:, 1]))) < 2e-5


def test_replay_of_a_retimed_archive_follows_the_slow_motion(lab, sk128, tmp_path: Path) -> None:
    folder, runs = lab
    api.retime(folder / "free.h5", 2.0, out=tmp_path / "slow.h5")
    rep = api.replay(tmp_path / "slow.h5", sk128)
    m = rep.metrics
    assert m["steps"] == 2 * runs["free"].metrics["steps"] - 1
    # the follower tracks the retimed target as tightly as a plain replay tracks its own (0.5 % of the range)
    assert m["rms_reproduction_error"] < 0.005 * m["target_range"], m
    # and the target is θ_l(t/β) of the saving run (the encoder's reading of it: within a count or two)
    saved = runs["free"].trace
    slow = np.interp(rep.trace["t"] / 2.0, saved["t"], saved["theta_l"])
    count = 2 * np.pi / get_scenario("free").arm.encoder_counts
    assert np.max(np.abs(rep.trace["target_theta"] - slow)) < 2 * count
    assert np.sqrt(np.mean((rep.trace["theta_f"] - slow) ** 2)) < 0.005 * np.ptp(slow)
    # Dec+ really summed the pairs: the plaintext follower of the same archive moves the same way
    plain = api.replay(tmp_path / "slow.h5", sk128, loop=api.Loop(follower="plaintext"))
    assert np.max(np.abs(plain.trace["theta_f"] - rep.trace["theta_f"])) < 1e-3


def test_edits_compose_and_inspect_shows_the_chain(lab, sk128, tmp_path: Path) -> None:
    folder, _ = lab
    sign = tmp_path / "alice"
    assert run_encmc("signkey", "--out", str(sign)).returncode == 0
    steps = [
        ("concat", str(folder / "free.h5"), str(folder / "free.h5"), "--out", str(tmp_path / "a.h5")),
        ("cut", str(tmp_path / "a.h5"), "--start", "1", "--end", "5", "--out", str(tmp_path / "b.h5")),
        ("retime", str(tmp_path / "b.h5"), "--factor", "2", "--out", str(tmp_path / "c.h5")),
        ("scale", str(tmp_path / "c.h5"), "--alpha", "2,1", "--out", str(tmp_path / "d.h5")),
        ("cut", str(tmp_path / "d.h5"), "--start", "2", "--out", str(tmp_path / "e.h5"), "--sign-key",
         str(tmp_path / "alice.sign")),
    ]
    for args in steps:
        proc = run_encmc(*args)
        assert proc.returncode == 0, (args, proc.stderr)
    source = _export(folder, "free.h5", sk128)
    joined = np.r_[source[:, 1], source[:, 1]]
    part = joined[50:250]  # cut 1 s .. 5 s at 20 ms
    k, lam = schedule(len(part), 2.0)
    expected = 2 * ((1 - lam) * part[k] + lam * part[k + 1])[100:]  # scaled by 2, then cut from 2 s
    final = _export(tmp_path, "e.h5", sk128)
    assert len(final) == len(expected)
    assert np.max(np.abs(final[:, 1] - expected)) < 1e-4
    report = json.loads(run_encmc("inspect", str(tmp_path / "e.h5"), "--verify", "--trust",
                                  str(tmp_path / "alice.sign.pub"), "--json").stdout)
    assert [e["operation"] for e in report["history"]] == ["record", "concat", "cut", "retime", "scale", "cut"]
    text = run_encmc("inspect", str(tmp_path / "e.h5")).stdout
    assert "record free → concat" in text and "retime β=2" in text and "scale (α encrypted) → cut" in text


def test_refusals_are_one_line_and_write_nothing(lab, sk128, tmp_path: Path) -> None:
    """Each refusal through the API (what the commands call); two of them through the command line, for the
    one line and the exit code (every other EncmcError is printed the same way: tests/reliability)."""
    folder, _ = lab
    out = tmp_path / "x.h5"
    free = folder / "free.h5"
    api.retime(free, 2, out=tmp_path / "r.h5")
    other = secret.generate(128)
    record_session(get_scenario("free").override({"duration": 0.5}), other, tmp_path / "o.h5")
    record_session(get_scenario("free").override({"duration": 0.5, "controller.Ts": 0.01}), sk128, tmp_path / "t.h5")
    cases = [
        (lambda: api.retime(free, 0, out=out), "must be a positive number"),
        (lambda: api.retime(free, float("nan"), out=out), "must be a positive number"),
        (lambda: api.retime(free, 2.0, out=out, gain=10.0), "at least 1000"),
        (lambda: api.retime(free, 1e-300, out=out), "nothing of the motion"),
        (lambda: api.retime(tmp_path / "r.h5", 2, out=out), "already retimed"),
        (lambda: api.retime(free, 2, out=out, gain=1e30), "plaintext space"),
        (lambda: api.cut(free, 2, 1, out=out), "do not select a part"),
        (lambda: api.cut(free, 0.001, 0.002, out=out), "no whole step"),
        (lambda: api.concat([free, tmp_path / "r.h5"], out=out), "otherwise than"),
        (lambda: api.concat([free], out=out), "at least two"),
        (lambda: api.concat([free, tmp_path / "o.h5"], out=out), "another public key"),
        (lambda: api.concat([free, tmp_path / "t.h5"], out=out), "sampled at"),
    ]
    usage = {"must be a positive number", "at least 1000", "nothing of the motion", "do not select a part",
             "no whole step", "at least two"}  # option values (exit 2); the rest is what the archives hold (1)
    for call, message in cases:
        with pytest.raises(EncmcError, match=message) as caught:
            call()
        assert isinstance(caught.value, ParameterError) == (message in usage), (message, type(caught.value))
        assert not out.exists()
    proc = run_encmc("retime", str(free), "--factor", "0", "--out", str(out))
    assert_one_line_error(proc, "must be a positive number")
    assert proc.returncode == 2
    proc = run_encmc("concat", str(free), str(tmp_path / "o.h5"), "--out", str(out))
    assert_one_line_error(proc, "another public key")
    assert proc.returncode == 1
    assert not out.exists()


def test_cut_keeps_the_steps_whose_time_lies_in_the_interval(lab, tmp_path: Path) -> None:
    """Steps k with start <= k Ts < end, at 20 ms: [0.03, 0.05) holds step 2 alone, [0.05, 0.07) step 3."""
    folder, _ = lab
    for start, end, kept in (("0.03", "0.05", (2, 3)), ("0.05", "0.07", (3, 4)), ("0", "0.001", (0, 1))):
        m = json.loads(run_encmc("cut", str(folder / "free.h5"), "--start", start, "--end", end, "--out",
                                 str(tmp_path / f"c{start}.h5"), "--json").stdout)
        assert (m["start_step"], m["end_step"]) == kept


def test_an_edit_in_time_gets_a_new_recording_id(lab, tmp_path: Path) -> None:
    """A ground-truth file matches its recording step for step: after a cut, a concat or a retiming it no longer
    does, and the edited archive names another recording (scale keeps the timeline, and the id)."""
    folder, _ = lab
    with open_archive(folder / "free.h5") as archive:
        original = archive.session["recording_id"]
    api.cut(folder / "free.h5", 0.5, None, out=tmp_path / "c.h5")
    api.retime(folder / "free.h5", 2.0, out=tmp_path / "r.h5")
    api.concat([folder / "free.h5", folder / "free.h5"], out=tmp_path / "j.h5")
    api.scale(folder / "free.h5", (2, 1), out=tmp_path / "s.h5")
    ids = {}
    for name in ("c", "r", "j", "s"):
        with open_archive(tmp_path / f"{name}.h5") as archive:
            ids[name] = archive.session["recording_id"]
    assert ids["s"] == original and len({original, ids["c"], ids["r"], ids["j"]}) == 4


def test_retiming_stores_no_weight_in_the_clear_and_needs_no_key(lab, tmp_path: Path) -> None:
    folder, _ = lab
    memory = tmp_path / "memory"
    memory.mkdir()
    (memory / "p.h5").write_bytes((folder / "press.h5").read_bytes())
    proc = run_encmc("retime", "p.h5", "--factor", "1.5", "--out", "p2.h5", "--json", cwd=memory,
                     env={"HOME": str(memory)})
    assert proc.returncode == 0, proc.stderr
    with open_archive(memory / "p2.h5") as archive:
        assert {s.terms for s in archive.signals.values()} == {2}
        entry = archive.history[-1]
        assert entry["operation"] == "retime" and entry["factor"] == 1.5 and entry["gain_weight"] == 1e6
        assert archive.history_ciphertexts(len(archive.history) - 1) == {}


def test_a_retimed_archive_verifies_and_a_damaged_one_is_refused(lab, tmp_path: Path) -> None:
    import h5py

    from encmc_cli.errors import ArchiveError
    from encmc_cli.memory.retime import retime_archive

    folder, _ = lab
    api.retime(folder / "free.h5", 2.0, out=tmp_path / "r.h5")
    with open_archive(tmp_path / "r.h5", content=False) as archive:  # unpinned: provenance hashes every term
        entries = archive.provenance([])
        assert history_failure(archive.path, entries) is None and entries[-1].data is True
    # two rows swapped (checksums rewritten, digest stale): an unverified source is still refused by retime
    swapped = tmp_path / "swapped.h5"
    swapped.write_bytes((folder / "free.h5").read_bytes())
    with h5py.File(swapped, "r+") as f:
        ds = f["signals/theta/ciphertext"]
        first, second = ds[3].copy(), ds[4].copy()
        ds[3], ds[4] = second, first
    with open_archive(swapped, content=False) as archive, pytest.raises(ArchiveError, match="content digest"):
        retime_archive(archive, 2.0, tmp_path / "out.h5")
    assert not (tmp_path / "out.h5").exists()
    # format 3 requires `terms`, and a second term's dataset needs terms = 2
    for change, message in ((lambda g: g.attrs.__delitem__("terms"), "attribute 'terms'"),
                            (lambda g: g.__delitem__("ciphertext_1"), "ciphertext_1 is missing")):
        damaged = tmp_path / "damaged.h5"
        damaged.write_bytes((tmp_path / "r.h5").read_bytes())
        with h5py.File(damaged, "r+") as f:
            change(f["signals/theta"])
        with pytest.raises(ArchiveError, match=message):
            open_archive(damaged).close()


@pytest.mark.parametrize("dataset, named", [("ciphertext", "/signals/theta step 4"),
                                            ("ciphertext_1", "/signals/theta/ciphertext_1 step 4")])
def test_a_damaged_row_of_a_retimed_archive_is_named_by_its_term(lab, tmp_path, dataset: str, named: str) -> None:
    """The first term is the signal's, as in any archive; the second is named by its dataset."""
    import h5py

    folder, _ = lab
    api.retime(folder / "free.h5", 2.0, out=tmp_path / "r.h5")
    with open_archive(tmp_path / "r.h5", content=False) as archive:
        p = int(archive.public_key.group.p)
    with h5py.File(tmp_path / "r.h5", "r+") as f:
        ds = f[f"signals/theta/{dataset}"]
        row = ds[4].copy()
        row[0] = np.frombuffer((p - int.from_bytes(row[0].tobytes(), "big")).to_bytes(row.shape[1], "big"),
                               dtype=np.uint8)  # p - c1: outside the subgroup
        ds[4] = row
    with pytest.raises(EncmcError) as refused:
        open_archive(tmp_path / "r.h5").close()
    assert f"{named} is not a valid ciphertext" in refused.value.what, refused.value.what
