"""A replay judged by the truth: the follower's true contact torque against α_y times the saving run's, read from
the ground-truth file ``record --truth`` writes (never the archive), in the recorded world and in changed ones."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import assert_one_line_error, run_encmc

from encmc_cli import api
from encmc_cli.crypto import keyfiles, secret
from encmc_cli.errors import EncmcError, WeakKeyWarning


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, sk128) -> Path:
    """A 3.5 s press into the block (contact from about 2 s), with its truth file, and a 0.5 s free recording."""
    folder = tmp_path_factory.mktemp("truth")
    keyfiles.save_key_pair(sk128, folder / "k")
    for name, scenario, duration in (("c", "scaling-contact", "3.5"), ("f", "free", "0.5")):
        proc = run_encmc("record", "--key", str(folder / "k.key"), "--scenario", scenario, "--duration", duration,
                         "--seed", "1", "--out", str(folder / f"{name}.h5"), "--truth", str(folder / f"{name}.npz"),
                         "--json")
        assert proc.returncode == 0, proc.stderr
        assert json.loads(proc.stdout)["truth"] == str(folder / f"{name}.npz")
    return folder


def _replay(folder: Path, archive: str, *args: str, cli: bool = False) -> dict:
    """`encmc replay ARCHIVE --key k.key ARGS --json`'s metrics: through the command line with ``cli``, else
    through the API it calls (the same metrics, without a new interpreter for every replay)."""
    if cli:
        proc = run_encmc("replay", str(folder / archive), "--key", str(folder / "k.key"), "--json", *args)
        assert proc.returncode == 0, proc.stderr
        return json.loads(proc.stdout)
    options: dict = {"overrides": {}}
    for flag, value in zip(args[::2], args[1::2]):
        if flag == "--set":
            name, _, setting = value.partition("=")
            options["overrides"][name] = setting
        elif flag == "--follower":
            options["loop"] = api.Loop(follower=value)
        else:
            options[flag.removeprefix("--")] = value
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", WeakKeyWarning)
        return api.replay(folder / archive, folder / "k.key", **options).metrics


def test_truth_file_is_private_and_outside_the_archive(recorded: Path) -> None:
    truth = recorded / "c.npz"
    assert truth.stat().st_mode & 0o777 == 0o600
    with np.load(truth) as data:
        tau_f = data["tau_f"]
    assert tau_f.max() > 0.005  # the saving run pressed on the block
    with h5py.File(recorded / "c.h5") as f:
        names: list[str] = []
        f.visit(names.append)
        assert not [n for n in names if "truth" in n or "tau_f" in n]
    raw = (recorded / "c.h5").read_bytes()
    pressing = tau_f[tau_f > 0][10:14]
    assert pressing.astype(">f8").tobytes() not in raw and pressing.astype("<f8").tobytes() not in raw


def test_a_replay_in_a_changed_world_is_judged_by_the_true_torque(recorded: Path) -> None:
    same = _replay(recorded, "c.h5", "--truth", str(recorded / "c.npz"), cli=True)
    assert same["tau_env_reference"] == "saving run's true torque"
    assert same["tau_env_ratio"] == pytest.approx(1.0, rel=1e-12) and same["tau_env_rms_error"] == 0.0  # a copy of the saving run
    closer = _replay(recorded, "c.h5", "--truth", str(recorded / "c.npz"), "--set", "environment.block_angle=0.45")
    farther = _replay(recorded, "c.h5", "--truth", str(recorded / "c.npz"), "--set", "environment.block_angle=0.55")
    stiffer = _replay(recorded, "c.h5", "--truth", str(recorded / "c.npz"), "--set", "environment.stiffness=20")
    assert closer["tau_env_ratio"] > 1.2 and farther["tau_env_ratio"] < 0.8, (closer, farther)
    for changed in (closer, farther):
        assert changed["tau_env_rms_error"] > 1e-3, changed
    # a stiffer block at the same place: the force channel still presses about as hard, no longer bit for bit
    assert stiffer["tau_env_ratio"] == pytest.approx(1.0, abs=0.25) and stiffer["tau_env_rms_error"] > 0, stiffer
    # the follower's observer is judged apart from the force it reproduced
    assert all(np.isfinite(r["observer_bias"]) for r in (same, closer, farther))
    # without the truth the reference is the leader's recorded estimate, and the report says so
    estimate = _replay(recorded, "c.h5")
    assert estimate["tau_env_reference"] == "leader's recorded estimate"
    assert estimate["tau_env_ratio"] == pytest.approx(1.0, abs=0.1)


def test_no_contact_means_no_force_metric(recorded: Path) -> None:
    m = _replay(recorded, "f.h5", "--truth", str(recorded / "f.npz"))
    assert m["tau_env_ratio"] is None and m["tau_env_rms_error"] is None and m["tau_env_steps"] == 0
    # a block in the way of a free-space recording: contact the reference never had; an error, no ratio
    world = ("--truth", str(recorded / "f.npz"), "--set", "environment.block_angle=0.0")
    m = _replay(recorded, "f.h5", *world)
    assert m["tau_env_ratio"] is None and m["tau_env_steps"] > 0 and m["tau_env_rms_error"] > 0
    text = run_encmc("replay", str(recorded / "f.h5"), "--key", str(recorded / "k.key"), *world)
    assert text.returncode == 0 and "where the reference has no contact" in text.stdout


def test_a_truth_file_of_something_else_is_refused(recorded: Path, tmp_path: Path) -> None:
    """Each refusal through the API the command calls; the first and the last through the command line."""
    key = str(recorded / "k.key")

    def replay(truth: Path):
        return run_encmc("replay", str(recorded / "c.h5"), "--key", key, "--truth", str(truth))

    def refused(truth: Path, message: str) -> None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", WeakKeyWarning)
            with pytest.raises(EncmcError, match=message):
                api.replay(recorded / "c.h5", key, truth=truth)

    assert_one_line_error(replay(recorded / "f.npz"), "the truth of another recording")
    np.save(tmp_path / "array.npy", np.zeros(3))
    (tmp_path / "array.npy").rename(tmp_path / "array.npz")
    refused(tmp_path / "array.npz", "a single NumPy array")
    refused(tmp_path / "missing.npz", "does not exist")
    (tmp_path / "junk.npz").write_bytes(b"PK\x03\x04 not a zip")
    refused(tmp_path / "junk.npz", "is not a readable .npz")
    np.savez(tmp_path / "other.npz", t=np.zeros(3))
    refused(tmp_path / "other.npz", "is not an encmc truth file")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", WeakKeyWarning)
        api.record(secret.generate(128), api.build_scenario("scaling-contact", duration=3.5), out=tmp_path / "o.h5", truth=tmp_path / "o.npz")
    refused(tmp_path / "o.npz", "belongs to another key")
    assert_one_line_error(run_encmc("record", "--key", key, "--duration", "0.1", "--out", str(tmp_path / "x.h5"),
                                    "--truth", str(tmp_path / "x.csv")), "name the truth file .npz")
    assert not (tmp_path / "x.h5").exists()


def test_remark_2_a_plaintext_follower_on_the_plant_side(recorded: Path) -> None:
    """The archive decrypted on the plant side and replayed through the plaintext controller: the same motion as
    the encrypted replay up to quantization (what encryption costs in replay), and refused on a service."""
    world = ("--truth", str(recorded / "c.npz"), "--set", "environment.block_angle=0.45")
    encrypted, plain = _replay(recorded, "c.h5", *world), _replay(recorded, "c.h5", *world, "--follower", "plaintext")
    assert encrypted["follower"] == "encrypted" and plain["follower"] == "plaintext"
    assert plain["rms_reproduction_error"] == pytest.approx(encrypted["rms_reproduction_error"], rel=0.02, abs=1e-4)
    assert plain["tau_env_ratio"] == pytest.approx(encrypted["tau_env_ratio"], rel=0.02)
    assert plain["rms_reproduction_error"] != encrypted["rms_reproduction_error"]  # really another loop
    key = str(recorded / "k.key")
    proc = run_encmc("replay", str(recorded / "c.h5"), "--key", key, "--follower", "plaintext", "--controller",
                     "tcp://127.0.0.1:9")
    assert_one_line_error(proc, "not on a service")
    assert_one_line_error(run_encmc("replay", str(recorded / "c.h5"), "--key", key, "--follower", "clear"),
                          "is not encrypted or plaintext")
