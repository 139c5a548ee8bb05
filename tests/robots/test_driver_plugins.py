"""Drivers as plugins: the example package examples/toy-robot, installed with pip (into a folder of its own, put
on PYTHONPATH: the suite's environment is left as it is), is one more robot of ``--robot``; a package's driver
that fails is one line naming it, and an arm opened before the failure is released."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from conftest import assert_one_line_error, run_encmc

from encmc_cli.crypto import keyfiles
from encmc_cli.errors import EncmcError, EncmcWarning, ParameterError
from encmc_cli.memory.reader import open_archive
from encmc_cli.robots.registry import GROUP, open_arms

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "examples" / "toy-robot"


@pytest.fixture(scope="module")
def toy(tmp_path_factory, sk128) -> dict:  # noqa: ANN001
    """The example package installed by pip into a folder, the environment that puts it on the path, a key."""
    folder = tmp_path_factory.mktemp("toy")
    site = folder / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--target", str(site),
                    str(EXAMPLE)], check=True, capture_output=True, timeout=600)
    keyfiles.save_key_pair(sk128, folder / "k")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")])}
    return {"folder": folder, "env": env, "key": str(folder / "k.key")}


def _encmc(toy: dict, *args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return run_encmc(*args, cwd=cwd, env=toy["env"])


def test_the_installed_driver_is_listed_with_its_package(toy: dict, tmp_path: Path) -> None:
    listed = json.loads(_encmc(toy, "robots", "--json", cwd=tmp_path).stdout)
    (entry,) = [r for r in listed if r["name"] == "toy"]
    assert entry == {"name": "toy", "kind": "driver", "joints": None, "about": "encmc_toy_robot:ToyArm",
                     "package": "encmc-toy-robot 0.1.0", "hidden": False}
    assert [r["name"] for r in listed if r["kind"] == "simulation"][:3] == ["builtin", "yaw", "yaw-pitch"]
    text = _encmc(toy, "robots", cwd=tmp_path).stdout
    assert "toy  driver" in text and "encmc-toy-robot 0.1.0" in text
    # without the package on the path: no driver, and the listing says so
    assert "no drivers installed" in run_encmc("robots", cwd=tmp_path).stdout


def test_a_recording_on_the_driver_declares_its_limits_and_replays_on_it(toy: dict, tmp_path: Path) -> None:
    proc = _encmc(toy, "record", "--key", toy["key"], "--robot", "toy", "--robot-option", "joints=2",
                  "--duration", "4", "--out", "toy.h5", "--json", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    recorded = json.loads(proc.stdout)
    assert recorded["seed"] is None and set(recorded["joints"]) == {"j1", "j2"}  # a real operator: no seed
    with open_archive(tmp_path / "toy.h5") as archive:
        session = archive.session
        assert session["robot"] == "driver:toy" and session["joints"] == "j1,j2"
        # the driver's joints' limits are the declared bounds: 0.2 A, 10 rad/s, and its range ±2.5 rad for θ
        assert session["bounds_current"] == "0.2,0.2" and session["bounds_omega"] == "10,10"
        assert [archive.signals[f"theta.{j}"].bound for j in ("j1", "j2")] == [2.5, 2.5]
    proc = _encmc(toy, "replay", "toy.h5", "--key", toy["key"], "--robot", "toy", "--robot-option", "joints=2",
                  "--json", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    replayed = json.loads(proc.stdout)
    assert replayed["robot"] == "driver:toy"
    for joint in ("j1", "j2"):  # the follower copies the leader's motion (0.3 rad sines) to within 0.02 rad RMS
        assert replayed["joints"][joint]["rms_reproduction_error"] < 0.02, replayed["joints"][joint]
        assert replayed["joints"][joint]["target_range"] > 0.4
    # without the driver named, the replay says which one to name
    assert_one_line_error(_encmc(toy, "replay", "toy.h5", "--key", toy["key"], cwd=tmp_path),
                          "toy.h5 was recorded on the driver toy", "--robot toy")
    # on the driver with another number of joints: refused before anything moves
    assert_one_line_error(_encmc(toy, "replay", "toy.h5", "--key", toy["key"], "--robot", "toy", cwd=tmp_path),
                          "holds the joints j1, j2, but the robot 'driver:toy' has j1")


@pytest.mark.parametrize("option, code, needle", [
    ("speed=3", 2, "the driver toy does not take these options for the leader: TypeError"),
    ("joints=9", 1, "the driver toy could not open the leader: ValueError: joints=9: the toy has 1 to 6"),
    ("port=/dev/ttyUSB0", 1, "could not open the leader: ConnectionError: no toy arm at '/dev/ttyUSB0'"),
])
def test_a_driver_that_refuses_is_one_line_and_nothing_is_written(toy: dict, tmp_path: Path, option: str,
                                                                  code: int, needle: str) -> None:
    proc = _encmc(toy, "record", "--key", toy["key"], "--robot", "toy", "--robot-option", option, "--out", "t.h5",
                  cwd=tmp_path)
    assert proc.returncode == code
    assert_one_line_error(proc, needle)
    assert not (tmp_path / "t.h5").exists()


@pytest.mark.parametrize("args, needle", [
    (["--robot", "nosuch"], "--robot 'nosuch' is neither a simulation nor an installed driver (drivers: toy)"),
    (["--robot", "yaw", "--robot-option", "a=b"], "--robot-option are for a driver, and 'yaw' is one of encmc's"),
    (["--robot-option", "a=b"], "--robot-option without --robot"),
    (["--robot", "yaw", "--set", "robot.model=yaw-pitch"], "--robot yaw and --set robot.model=yaw-pitch both name"),
    (["--robot", "toy", "--robot-option", "joints"], "--robot-option 'joints' is not NAME=VALUE"),
    (["--robot", "toy", "--truth", "t.npz"], "--truth is a simulation's ground truth, and a driver's arms have none"),
])
def test_robot_choices_that_cannot_be_are_usage_errors(toy: dict, tmp_path: Path, args: list[str],
                                                       needle: str) -> None:
    proc = _encmc(toy, "record", "--key", toy["key"], *args, "--out", "t.h5", cwd=tmp_path)
    assert proc.returncode == 2
    assert_one_line_error(proc, needle)
    assert list(tmp_path.iterdir()) == []


def test_a_simulation_named_by_robot_is_the_scenarios_model(toy: dict, tmp_path: Path) -> None:
    proc = _encmc(toy, "record", "--key", toy["key"], "--robot", "yaw-pitch", "--duration", "0.2", "--out", "m.h5",
                  "--json", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    with open_archive(tmp_path / "m.h5") as archive:
        assert archive.session["robot"] == "yaw-pitch" and archive.session["joints"] == "yaw,pitch"
    proc = _encmc(toy, "replay", "m.h5", "--key", toy["key"], "--robot", "yaw-pitch", "--json", cwd=tmp_path)
    assert proc.returncode == 0 and json.loads(proc.stdout)["robot"] == "yaw-pitch", proc.stderr


# --- a driver package made here: the registry's own handling of what a package does wrong ---------------------

_DRIVER = '''
import json, os
from encmc_cli.robots import Joint

def _log(what):  # the log of the test that runs (the module stays imported from one test to the next)
    with open(os.environ["ENCMC_TEST_DRIVER_LOG"], "a") as f:
        f.write(json.dumps(what) + "\\n")


class Arm:
    def __init__(self, arm, fail="", read_fails_after="", close_fails="", inside=""):
        if fail == arm:
            raise OSError(f"the {arm} does not answer")
        if inside:
            len(5)  # a bug of the driver's own: a TypeError that is not about its options
        self.arm, self.reads = arm, 0
        self.read_fails_after = int(read_fails_after) if read_fails_after else None
        self.close_fails = close_fails == arm
        self.joints = [Joint("j1", 4.1e-5, 0.5, 0, current_limit=0.2, velocity_limit=10.0)]  # a list will do
        _log([arm, "open"])

    def read(self):
        self.reads += 1
        if self.read_fails_after is not None and self.reads > self.read_fails_after:
            raise TimeoutError("bus timeout")
        return [0.0], [0.0]

    def command(self, current):
        pass

    def hold(self, Ts):
        pass

    def stop(self):
        _log([self.arm, "stop"])

    def close(self):
        _log([self.arm, "close"])
        if self.close_fails:
            raise RuntimeError("close blew up")


def not_a_robot(arm):
    return object()
'''


@pytest.fixture()
def made_driver(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A package on sys.path with a dist-info that registers three drivers, as pip would install it."""
    site = tmp_path / "site"
    (site / "made_driver").mkdir(parents=True)
    (site / "made_driver" / "__init__.py").write_text(textwrap.dedent(_DRIVER))
    info = site / "made_driver-1.0.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: made-driver\nVersion: 1.0\n")
    (info / "entry_points.txt").write_text(f"[{GROUP}]\nmade = made_driver:Arm\nodd = made_driver:not_a_robot\n"
                                           f"gone = made_driver_missing:Arm\n")
    log = tmp_path / "calls.jsonl"
    monkeypatch.syspath_prepend(str(site))
    monkeypatch.setenv("ENCMC_TEST_DRIVER_LOG", str(log))
    return log


def _calls(log: Path) -> list[list[str]]:
    return [json.loads(line) for line in log.read_text().splitlines()] if log.exists() else []


def test_a_leader_opened_before_the_follower_fails_is_stopped_and_closed(made_driver: Path) -> None:
    with pytest.raises(EncmcError, match="the driver made could not open the follower: OSError: the follower does "
                                         "not answer"):
        open_arms("made", ("leader", "follower"), {"fail": "follower"})
    assert _calls(made_driver) == [["leader", "open"], ["leader", "stop"], ["leader", "close"]]


def test_a_driver_is_released_once_however_often_it_is_asked(made_driver: Path) -> None:
    (leader, follower) = open_arms("made", ("leader", "follower"), {})
    follower.stop()
    follower.close()  # the loop's own release
    for robot in (leader, follower):
        robot.release()
        robot.release()
    assert _calls(made_driver) == [["leader", "open"], ["follower", "open"], ["follower", "stop"],
                                   ["follower", "close"], ["leader", "stop"], ["leader", "close"]]


def test_what_is_not_a_robot_or_cannot_be_loaded_is_refused_by_name(made_driver: Path) -> None:
    with pytest.raises(EncmcError, match=r"the driver odd made the leader of type object, with no read\(\), "):
        open_arms("odd", ("leader",), {})
    with pytest.raises(EncmcError, match=r"the driver gone \(made_driver_missing:Arm\) cannot be loaded: "
                                         "ModuleNotFoundError"):
        open_arms("gone", ("leader",), {})
    with pytest.raises(ParameterError, match="does not take these options for the leader: TypeError"):
        open_arms("made", ("leader",), {"colour": "red"})


def _record_on(driver: str, sk, folder: Path, **options: str):  # noqa: ANN001
    import encmc_cli as encmc

    scenario = encmc.build_scenario("free", duration=0.4, seed=1)
    return encmc.record(sk, scenario, out=folder / "d.h5", loop=encmc.Loop(robot=driver, robot_options=options))


def test_a_driver_that_fails_mid_run_is_named_its_arm_released_and_nothing_stored(made_driver: Path, sk128,
                                                                                  tmp_path: Path) -> None:
    """A bus timeout is an OSError, which must not read as a file error: the driver's failure is told as its own,
    and both arms are stopped and closed."""
    with pytest.raises(EncmcError, match=r"the driver made failed in the leader's read\(\): TimeoutError: bus "
                                         "timeout"):
        _record_on("made", sk128, tmp_path, read_fails_after="5")
    assert not (tmp_path / "d.h5").exists()
    calls = _calls(made_driver)
    for arm in ("leader", "follower"):
        assert calls.count([arm, "close"]) == 1 and [arm, "stop"] in calls


def test_a_driver_that_fails_to_close_after_a_complete_run_keeps_the_archive(made_driver: Path, sk128,
                                                                             tmp_path: Path) -> None:
    with pytest.warns(EncmcWarning, match=r"the driver made failed to release the follower \(RuntimeError: close "
                                          "blew up\)"):
        rec = _record_on("made", sk128, tmp_path, close_fails="follower")
    assert rec.metrics["steps"] == 20 and (tmp_path / "d.h5").exists()
    assert _calls(made_driver).count(["follower", "close"]) == 1


def test_a_type_error_inside_the_factory_is_the_drivers_not_a_usage_error(made_driver: Path) -> None:
    with pytest.raises(EncmcError, match="the driver made could not open the leader: TypeError") as raised:
        open_arms("made", ("leader",), {"inside": "yes"})
    assert not isinstance(raised.value, ParameterError)
