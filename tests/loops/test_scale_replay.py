"""Homomorphic scaling without keys, replay through the follower's encrypted loop, and the demo."""

from __future__ import annotations

import io
import json
import shutil
import struct
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import assert_one_line_error, run_encmc

from encmc_cli.memory.reader import open_archive
from encmc_cli.crypto import elgamal, keyfiles, secret
from encmc_cli.roles.plant import decrypt_signals
from encmc_cli.loops.recording import record_session
from encmc_cli.loops.loading import replay_archive
from encmc_cli.loops.truth import TRUTH_SIGNALS
from encmc_cli.sim.scenarios import get_scenario

SHIFT = 16.5  # rounding plus nearest-element shift, units of 1/γ


@pytest.fixture(scope="module")
def lab(tmp_path_factory, sk128):
    """A plant-side folder with the key and four recorded archives; the memory folder gets copies only."""
    plant = tmp_path_factory.mktemp("plant")
    keyfiles.save_key_pair(sk128, plant / "k")
    records = {}
    for name in ("free", "contact", "scaling-free", "scaling-contact"):
        records[name] = record_session(get_scenario(name), sk128, plant / f"{name}.h5")
    return plant, records


@pytest.fixture
def memory(tmp_path: Path, lab) -> Path:
    """A folder on 'the memory server': archives, and no key of any kind."""
    plant, _ = lab
    for archive in plant.glob("*.h5"):
        shutil.copy(archive, tmp_path / archive.name)
    return tmp_path


def _scale(memory: Path, *args: str):
    proc = run_encmc("scale", *args, "--json", cwd=memory, env={"HOME": str(memory)})
    assert not list(memory.glob("*.key")) and not list(memory.glob("*.pub"))
    return proc


def test_scale_has_no_secret_key_option() -> None:
    help_text = run_encmc("scale", "--help").stdout
    assert "--key" not in help_text and "secret" not in help_text.lower().replace("without any secret key", "")


def test_decrypt_of_scaled_is_alpha_times_decrypt(memory: Path, sk128) -> None:
    proc = _scale(memory, "free.h5", "--alpha", "2,-0.5", "--out", "free2.h5")
    assert proc.returncode == 0, proc.stderr
    with open_archive(memory / "free.h5") as a, open_archive(memory / "free2.h5") as b:
        before, after = decrypt_signals(a, sk128), decrypt_signals(b, sk128)
        assert b.signals["theta"].gain == 1e12 and b.history[-1]["operation"] == "scale"
    for name, alpha in (("theta", 2.0), ("tau_ext", -0.5)):
        bound = abs(alpha) * SHIFT / 1e6 + np.abs(before[name]) * SHIFT / 1e6 + SHIFT**2 / 1e12
        assert np.all(np.abs(after[name] - alpha * before[name]) <= bound + SHIFT / 1e6 * abs(alpha))


def test_history_holds_encrypted_alpha_never_alpha(memory: Path, sk128) -> None:
    assert _scale(memory, "free.h5", "--alpha", "2.75,1.25", "--out", "s.h5").returncode == 0
    numbers = []
    with h5py.File(memory / "s.h5") as f:
        f.visititems(lambda name, obj: numbers.extend(v for v in obj.attrs.values() if isinstance(v, (float,
                                                                                                      np.floating))))
        numbers.extend(v for v in f.attrs.values() if isinstance(v, (float, np.floating)))
        entry = f["history/0001"]
        assert set(entry) == {"alpha_theta", "alpha_tau_ext"}
        assert entry.attrs["gain_alpha"] == 1e6 and entry.attrs["alpha_bound"] == 10.0
    assert 2.75 not in numbers and 1.25 not in numbers
    raw = (memory / "s.h5").read_bytes()
    for value in (2.75, 1.25):
        assert struct.pack("<d", value) not in raw and struct.pack(">d", value) not in raw
    with open_archive(memory / "s.h5") as archive:
        stored = archive.history_ciphertexts(1)
        group = archive.public_key.group
        for name, alpha in (("alpha_theta", 2.75), ("alpha_tau_ext", 1.25)):
            c1, c2 = stored[name]
            value = secret.decrypt(sk128, elgamal.CipherArray(group, c1, c2, (1,), 1e6, 30.0))[0]
            assert abs(value - alpha) <= SHIFT / 1e6


def test_every_command_that_applies_alpha_says_which(memory: Path, lab) -> None:
    """One number means both factors, and the scaling says so; the replay says the α it decrypted (the user's own
    input, on the user's terminal: it never enters the archive, see above)."""
    plant, _ = lab
    proc = _scale(memory, "free.h5", "--alpha", "2", "--out", "s.h5")
    assert proc.returncode == 0 and json.loads(proc.stdout)["alpha"] == [2.0, 2.0]
    text = run_encmc("scale", "free.h5", "--alpha", "1.5,0.5", "--out", "t.h5", cwd=memory).stdout
    assert "(1.5, 0.5) on every joint" in text
    shutil.copy(memory / "t.h5", plant / "t.h5")
    replayed = run_encmc("replay", "t.h5", "--key", "k.key", "--json", cwd=plant)
    assert json.loads(replayed.stdout)["alpha"] == pytest.approx([1.5, 0.5], abs=1e-5)
    assert "α applied" in run_encmc("replay", "t.h5", "--key", "k.key", cwd=plant).stdout


def test_scaling_twice_composes_and_in_place_is_atomic(memory: Path, sk128) -> None:
    original = (memory / "contact.h5").read_bytes()
    assert _scale(memory, "contact.h5", "--alpha", "2,1", "--out", "c.h5").returncode == 0
    assert _scale(memory, "c.h5", "--alpha", "1.5,3", "--in-place").returncode == 0
    assert not [p for p in memory.iterdir() if p.name.startswith(".")]
    assert (memory / "contact.h5").read_bytes() == original  # the source of the first scaling is untouched
    with open_archive(memory / "contact.h5") as a, open_archive(memory / "c.h5") as b:
        before, after = decrypt_signals(a, sk128), decrypt_signals(b, sk128)
        assert b.signals["theta"].gain == pytest.approx(1e18) and len(b.history) == 3
    assert np.allclose(after["theta"], 3.0 * before["theta"], atol=1e-4)
    assert np.allclose(after["tau_ext"], 3.0 * before["tau_ext"], atol=1e-4)


# bad --alpha values: tests/reliability/test_bad_input.py::test_bad_alpha (through the API, every file kept
# byte for byte) and tests/reliability/test_probe_cases.py (through the command line, exit 2)


def test_overflow_is_refused_including_the_controllers_factor(memory: Path) -> None:
    # 128-bit key: stored 2^21.6, controller 2^25.6; a gain of 1e20 with bound 10 adds 2^69.8 -> 117 < 127 would fit
    # alone, but 1e24 (2^83) does not.
    assert_one_line_error(_scale(memory, "free.h5", "--alpha", "2,1", "--gain", "1e24", "--out", "x.h5"),
                          "plaintext space", "lower --gain")
    assert_one_line_error(_scale(memory, "free.h5", "--alpha", "2,1", "--alpha-bound", "1e30", "--out", "x.h5"),
                          "plaintext space")
    assert not (memory / "x.h5").exists()
    # Repeated scaling runs out of headroom and then says so: θ needs 21.6 + n 23.3 + 25.6 bits in replay, which
    # fits 127 bits for n = 3 and not for n = 4.
    for n in range(1, 6):
        proc = _scale(memory, "free.h5", "--alpha", "2,1", "--in-place")
        if proc.returncode != 0:
            assert_one_line_error(proc, "plaintext space")
            break
    assert n == 4


def test_scale_argument_errors(memory: Path) -> None:
    assert_one_line_error(_scale(memory, "free.h5", "--alpha", "2,1"), "exactly one of --out")
    assert_one_line_error(_scale(memory, "free.h5", "--alpha", "2,1", "--out", "free.h5"), "--in-place")
    assert_one_line_error(_scale(memory, "contact.h5", "--alpha", "2,1", "--out", "free.h5"), "already exists")
    assert_one_line_error(_scale(memory, "none.h5", "--alpha", "2,1", "--out", "y.h5"), "does not exist")


@pytest.fixture(scope="module")
def replays(lab, sk128, tmp_path_factory):
    plant, records = lab
    memory = tmp_path_factory.mktemp("memory")
    results = {}
    for name, alpha in (("free", "1,1"), ("contact", "1,1"), ("scaling-free", "2,1"), ("scaling-contact", "1,2")):
        shutil.copy(plant / f"{name}.h5", memory / f"{name}.h5")
        assert run_encmc("scale", f"{name}.h5", "--alpha", alpha, "--out", f"{name}-s.h5", cwd=memory).returncode == 0
        truth = {signal: records[name].trace[signal] for signal in TRUTH_SIGNALS}
        with open_archive(memory / f"{name}-s.h5") as archive:
            results[name] = replay_archive(get_scenario(name), sk128, archive, truth=truth)
    return records, results


def test_replay_reproduces_free_motion_position(replays) -> None:
    records, results = replays
    m = results["free"].metrics
    # as tight as the coupling while saving (0.5 % of the range, tests/loops/test_saving.py): the follower gets the
    # very signals it got then
    assert m["rms_reproduction_error"] < 0.005 * m["target_range"], m
    assert m["max_reproduction_error"] < 0.02 * m["target_range"], m


def test_replay_reproduces_contact_force(replays) -> None:
    records, results = replays
    m = results["contact"].metrics
    assert m["contact_steps"] > 400  # in contact from about 5 s to the end
    assert m["rms_observer_force_sum"] < 0.05 * m["mean_contact_torque"], m
    saving = records["contact"].trace
    assert m["mean_contact_torque"] == pytest.approx(np.mean(saving["tau_f"][saving["tau_f"] > 0]), rel=0.05)
    # α = (1, 1) in the recorded world: the deterministic loop gets the very signals it got while saving, so
    # the follower's true torque is the saving run's to the last bit (an informative replay needs a changed world)
    assert m["tau_env_reference"] == "saving run's true torque"
    assert m["tau_env_ratio"] == pytest.approx(1.0, rel=1e-12) and m["tau_env_rms_error"] < 1e-12
    assert 0 < m["observer_bias"] < 0.1 * m["mean_contact_torque"]


def test_free_motion_has_no_force_to_reproduce(replays) -> None:
    _, results = replays
    m = results["free"].metrics
    assert m["tau_env_ratio"] is None and m["tau_env_rms_error"] is None and m["observer_bias"] is None


def test_alpha_x_two_doubles_the_angle(replays) -> None:
    records, results = replays
    replay, saved = results["scaling-free"], records["scaling-free"].trace
    ratio = np.ptp(replay.trace["theta_f"]) / np.ptp(saved["theta_l"])
    assert ratio == pytest.approx(2.0, abs=0.05)
    # pointwise: the follower tracks 2 θ_l within 1 % of the doubled range RMS
    assert np.sqrt(np.mean((replay.trace["theta_f"] - 2 * saved["theta_l"]) ** 2)) < 0.01 * np.ptp(2 * saved["theta_l"])


def test_alpha_y_two_doubles_the_contact_force(replays) -> None:
    records, results = replays
    replay, saved = results["scaling-contact"], records["scaling-contact"].trace
    pressing = saved["t"] > 4.0  # settled: contact from about 2 s
    ratio = np.mean(replay.trace["tau_f"][pressing]) / np.mean(saved["tau_f"][pressing])
    # The position channel still holds the follower near the recorded angle, which is at the block; it takes
    # (Kp / Kf) e of the force command, a few per cent at most here.
    assert ratio == pytest.approx(2.0, rel=0.05)
    assert np.max(np.abs(replay.trace["theta_f"][pressing] - 0.5)) < 0.02  # still at the block, pressing harder
    # the metric decrypts α_y = 2 from the history and judges the true torque against twice the saving run's;
    # contact starts earlier when pressing harder, so the whole run's ratio is a little lower than the settled one
    m = replay.metrics
    assert m["tau_env_ratio"] == pytest.approx(1.0, abs=0.15), m
    assert m["tau_env_rms_error"] < 0.25 * np.mean(2 * saved["tau_f"][pressing]), m


def test_replay_cli_metrics_plot_and_errors(lab, memory: Path, tmp_path: Path) -> None:
    plant, _ = lab
    key = str(plant / "k.key")
    figs = tmp_path / "figs"
    figs.mkdir()
    proc = run_encmc("replay", str(memory / "contact.h5"), "--key", key, "--plot", str(figs), "--out",
                     str(tmp_path / "r.npz"), "--json")
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert result["scenario"] == "contact" and result["steps"] == 750
    for name in ("rms_reproduction_error", "max_reproduction_error", "rms_observer_force_sum", "tau_env_ratio",
                 "step_median_ms", "step_p99_ms"):
        assert np.isfinite(result[name])
    assert (figs / "contact-loading.png").read_bytes()[:4] == b"\x89PNG"
    assert set(np.load(tmp_path / "r.npz").files) >= {"t", "theta_f", "tau_ext_f", "target_theta"}
    other = secret.generate(128)
    keyfiles.save_key_pair(other, tmp_path / "other")
    assert_one_line_error(run_encmc("replay", str(memory / "contact.h5"), "--key", str(tmp_path / "other.key")),
                          "is not the archive's")
    assert_one_line_error(run_encmc("replay", str(memory / "contact.h5"), "--key", key, "--scenario", "nope"),
                          "unknown scenario")
    assert_one_line_error(run_encmc("replay", str(memory / "contact.h5"), "--key", key, "--out",
                                    str(tmp_path / "r.npz")), "already exists")


def test_replay_rejects_a_ciphertext_outside_the_subgroup(lab, memory: Path, sk128) -> None:
    from encmc_cli.memory import format as fmt

    p = int(sk128.public.group.p)
    with h5py.File(memory / "free.h5", "r+") as f:
        ds = f["signals/theta/ciphertext"]
        c1, c2 = fmt.from_rows(ds[7:8])
        ds[7:8] = fmt.to_rows([p - c1[0]], c2, 16)
    with open_archive(memory / "free.h5", content=False) as archive:
        with pytest.raises(Exception, match="step 7 is not a valid ciphertext"):
            replay_archive(get_scenario("free"), sk128, archive)


def _fits_80_columns(result: dict) -> None:
    """The demo's tables rendered 80 columns wide: every line within them, no cell cut (rich's '…'), every
    experiment's name whole, a ratio without contact shown as '–'."""
    from rich.console import Console

    from encmc_cli.cli.demo import tables

    console = Console(width=80, record=True, file=io.StringIO())
    for table in tables(result):
        console.print(table)
    text = console.export_text()
    assert "…" not in text and max(len(line) for line in text.splitlines()) <= 80, text
    for r in result["experiments"]:
        assert f" {r['experiment']} " in text or text.count(r["experiment"]) >= 2
    pitch = next(line for line in text.splitlines()[::-1] if line.lstrip().startswith("arm2-contact-pitch"))
    assert "–" in pitch  # the pitch joint never touches the block


def test_demo_quick_writes_every_figure(tmp_path: Path) -> None:
    proc = run_encmc("demo", "--quick", "--bits", "128", "--out", str(tmp_path / "d"), "--json")
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert [r["experiment"] for r in result["experiments"]] == [
        "free", "contact", "scaling-free", "scaling-contact", "contact-moved", "free-retimed", "arm2-contact-yaw",
        "arm2-contact-pitch", *(f"ur5e-contact-{j}" for j in ("shoulder_pan", "shoulder_lift", "elbow", "wrist_1",
                                                               "wrist_2", "wrist_3"))]
    assert all(r["figure_axes"] == 8 for r in result["experiments"])
    assert len(result["figures"]) == 14
    for figure in result["figures"]:
        header = Path(figure).read_bytes()[:24]
        assert header[:8] == b"\x89PNG\r\n\x1a\n"
        w, h = struct.unpack(">II", header[16:24])
        assert (w, h) == (1848, 704)  # 4 x 2 panels at 110 dpi
    rows = {r["experiment"]: r for r in result["experiments"]}
    _fits_80_columns(result)
    assert rows["scaling-free"]["angle_ratio"] == pytest.approx(2.0, abs=0.1)
    # the block moved away: the follower presses less than the saving run did, and the table says so
    assert rows["contact"]["replay_tau_env_ratio"] == pytest.approx(1.0, rel=1e-12)
    assert rows["contact-moved"]["replay_tau_env_ratio"] < 0.8
    assert rows["contact-moved"]["replay_tau_env_rms_error"] > 1e-3
    # retimed by 2 without keys: twice as long, the same angles, tracked as closely as the original replay
    retimed = rows["free-retimed"]
    assert retimed["duration_ratio"] == pytest.approx(2.0, abs=0.01)
    assert retimed["angle_ratio"] == pytest.approx(1, abs=0.05)
    assert retimed["replay_rms_reproduction_error"] < 2 * rows["free"]["replay_rms_reproduction_error"]
    # the yaw-and-pitch arm in MuJoCo, α_y = 2: the yaw follower presses with twice the saving run's true torque,
    # and both joints reproduce their targets
    yaw, pitch = rows["arm2-contact-yaw"], rows["arm2-contact-pitch"]
    assert yaw["replay_tau_env_ratio"] == pytest.approx(1.0, abs=0.15)
    assert yaw["replay_rms_reproduction_error"] < 0.01 and pitch["replay_rms_reproduction_error"] < 0.01
    assert yaw["plaintext_follower_max_deviation"] < 2e-3 and pitch["plaintext_follower_max_deviation"] < 2e-3
    # the six-joint arm, α_y = 2 on the shoulder's pan: its follower presses twice as hard, every joint copies
    assert rows["ur5e-contact-shoulder_pan"]["replay_tau_env_ratio"] == pytest.approx(1.0, abs=0.15)
    assert all(r["replay_rms_reproduction_error"] < 0.05 for name, r in rows.items() if name.startswith("ur5e"))
    assert (tmp_path / "d" / "demo.key").stat().st_mode & 0o077 == 0
    again = run_encmc("demo", "--quick", "--bits", "128", "--out", str(tmp_path / "d"))
    assert_one_line_error(again, "already exists", "--force")


def test_realtime_replay_of_several_blocks_equals_the_batch_replay(tmp_path: Path, sk128) -> None:
    """On the wall clock the archive's hints are prepared two at a time in idle time, block after block (at
    once they stalled the loop at every block boundary); the follower's motion is still bit for bit the batch
    replay's, which prepares each block's hints ahead."""
    from encmc_cli.loops.clock import RealtimeClock

    scenario = get_scenario("free").override({"controller.Ts": 0.002, "duration": 2.2})  # 1100 steps: 2 blocks
    record_session(scenario, sk128, tmp_path / "m.h5")
    with open_archive(tmp_path / "m.h5") as archive:
        assert archive.steps == 1100
        batch = replay_archive(scenario, sk128, archive)
        clock = RealtimeClock(scenario.Ts)
        realtime = replay_archive(scenario, sk128, archive, clock=clock)
    assert len(clock.latencies) == 1100
    for name in ("theta_f", "tau_hat_f"):
        assert np.array_equal(realtime.trace[name], batch.trace[name])
