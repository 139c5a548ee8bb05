"""``encmc export --format mcap``: the decrypted motion as ROS 2 JointState messages, read back by the MCAP
libraries' own reader and compared value by value with the CSV export of the same archive, on a recording, a
retimed and a cut archive, and one of two joints."""

from __future__ import annotations

import json
import stat
from pathlib import Path

import numpy as np
import pytest
from conftest import assert_one_line_error, run_encmc
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

import encmc_cli as encmc
from encmc_cli.cli.archives import ExportFormat
from encmc_cli.crypto import keyfiles
from encmc_cli.memory.export import EXPORT_FORMATS
from encmc_cli.memory.joint_states import DATATYPE, TOPIC, stamp


@pytest.fixture(scope="module")
def lab(tmp_path_factory, sk128) -> Path:  # noqa: ANN001
    """A key, and four archives of it: a recording of one joint, it retimed by 1.5 and cut to 0.2-0.7 s, and a
    recording of the two-joint MuJoCo arm."""
    folder = tmp_path_factory.mktemp("mcap")
    keyfiles.save_key_pair(sk128, folder / "k")
    encmc.record(sk128, encmc.build_scenario("free", duration=1.0), out=folder / "one.h5")
    encmc.retime(folder / "one.h5", 1.5, folder / "retimed.h5")
    encmc.cut(folder / "one.h5", 0.2, 0.7, folder / "cut.h5")
    encmc.record(sk128, encmc.build_scenario("free", duration=0.6, overrides={"robot.model": "yaw-pitch"}),
                 out=folder / "two.h5")
    return folder


def _messages(path: Path) -> tuple[object, list]:
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        return (reader.get_header(), summary, list(reader.iter_metadata()),
                [(channel, message, decoded) for _, channel, message, decoded in reader.iter_decoded_messages()])


@pytest.mark.parametrize("archive, joints", [("one", ["yaw"]), ("retimed", ["yaw"]), ("cut", ["yaw"]),
                                             ("two", ["yaw", "pitch"])])
def test_the_mcap_export_holds_the_csv_exports_values_as_joint_states(lab: Path, tmp_path: Path, archive: str,
                                                                       joints: list[str]) -> None:
    source, key = lab / f"{archive}.h5", lab / "k.key"
    csv, bag = tmp_path / "motion.csv", tmp_path / "motion.mcap"
    for out in (csv, bag):
        proc = run_encmc("export", str(source), "--key", str(key), "--out", str(out), "--json", cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr
    written = json.loads(proc.stdout)
    assert written["format"] == "mcap" and written["topic"] == TOPIC and written["joints"] == joints
    assert stat.S_IMODE(bag.stat().st_mode) == 0o600  # decrypted motion, as the CSV
    with open(csv) as f:
        header = f.readline().strip().split(",")
    table = np.loadtxt(csv, delimiter=",", skiprows=1, ndmin=2)
    columns = {name: table[:, i] for i, name in enumerate(header)}
    header_record, summary, metadata, messages = _messages(bag)
    assert header_record.profile == "ros2"
    assert [s.name for s in summary.schemas.values()] == [DATATYPE]
    assert [(c.topic, c.message_encoding) for c in summary.channels.values()] == [(TOPIC, "cdr")]
    assert len(messages) == len(table) == written["messages"] > 0
    about = {m.name: m.metadata for m in metadata}["encmc"]
    assert about["source"] == source.name and about["joints"] == ",".join(joints)
    assert float(about["Ts"]) == pytest.approx(columns["t"][1] - columns["t"][0])
    suffix = (lambda j: "") if len(joints) == 1 else (lambda j: "." + j)
    for k, (channel, message, state) in enumerate(messages):
        assert channel.topic == TOPIC and message.sequence == k
        t = columns["t"][k]
        assert (state.header.stamp.sec, state.header.stamp.nanosec) == stamp(t)
        assert message.log_time == message.publish_time == round(t * 1e9)
        assert list(state.name) == joints and list(state.velocity) == []
        # the CSV's 9 significant digits: every value agrees to them
        np.testing.assert_allclose(state.position, [columns["theta" + suffix(j)][k] for j in joints],
                                   rtol=1e-8, atol=1e-15)
        np.testing.assert_allclose(state.effort, [columns["tau_ext" + suffix(j)][k] for j in joints],
                                   rtol=1e-8, atol=1e-15)
    if archive == "cut":  # the cut archive's time axis starts again at 0
        assert messages[0][1].log_time == 0


def test_stamps_are_exact_in_nanoseconds() -> None:
    assert stamp(0.0) == (0, 0)
    assert stamp(0.02 * 3) == (0, 60_000_000)  # 0.06000000000000000(5): rounded, not truncated
    assert stamp(12.999_999_999_6) == (13, 0)
    assert stamp(1.5) == (1, 500_000_000)


def test_the_command_lines_formats_are_the_exports() -> None:
    assert tuple(f.value for f in ExportFormat) == EXPORT_FORMATS


@pytest.mark.parametrize("args, needle", [
    (["--format", "mcap", "--out", "m.csv"], "--out 'm.csv' does not name a .mcap file"),
    (["--out", "m.bag"], "cannot export to 'm.bag'"),
    (["--format", "bag", "--out", "m.bag"], "'bag'"),
])
def test_an_export_whose_name_and_format_disagree_is_refused_before_any_work(lab: Path, tmp_path: Path,
                                                                             args: list[str], needle: str) -> None:
    proc = run_encmc("export", str(lab / "one.h5"), "--key", str(lab / "k.key"), *args, cwd=tmp_path)
    assert proc.returncode == 2
    if "bag'" in needle and "--format" in args:  # typer's own refusal of a choice it does not offer
        assert "bag" in proc.stderr and "Traceback" not in proc.stderr
    else:
        assert_one_line_error(proc, needle)
    assert list(tmp_path.iterdir()) == []


def test_an_mcap_export_keeps_what_is_there_without_force(lab: Path, tmp_path: Path) -> None:
    bag = tmp_path / "m.mcap"
    bag.write_bytes(b"mine")
    proc = run_encmc("export", str(lab / "one.h5"), "--key", str(lab / "k.key"), "--out", str(bag), cwd=tmp_path)
    assert proc.returncode != 0 and bag.read_bytes() == b"mine"
    proc = run_encmc("export", str(lab / "one.h5"), "--key", str(lab / "k.key"), "--out", str(bag), "--force",
                     cwd=tmp_path)
    assert proc.returncode == 0 and bag.read_bytes()[:8] == b"\x89MCAP0\r\n"  # the format's magic
