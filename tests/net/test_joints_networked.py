"""An arm of several joints over the network: a controller session per joint and arm on a real `encmc serve
controller`, its per-joint archive on a real `encmc serve memory` (127.0.0.1, CURVE, real HDF5)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import run_encmc
import netkit
from netkit import zkey, zpub

from encmc_cli.crypto import keyfiles

#: the shared fixtures (pytest finds them by these names)
tkeys, services = netkit.tkeys, netkit.services


@pytest.fixture
def key128(tmp_path: Path, sk128) -> Path:  # noqa: ANN001
    keyfiles.save_key_pair(sk128, tmp_path / "k")
    return tmp_path / "k"


def _json(proc) -> dict:  # noqa: ANN001
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def test_two_joints_through_the_controller_and_the_memory_services(tmp_path, key128, tkeys, services):
    controller = services("controller", tkeys["controller"], "--allow", str(zpub(tkeys["robot"])))
    root = tmp_path / "store"
    root.mkdir()
    memory = services("memory", tkeys["memory"], "--root", str(root), "--allow", str(zpub(tkeys["robot"])))
    remote = ["--controller", controller.address, "--controller-key", str(zpub(tkeys["controller"])),
              "--identity", str(zkey(tkeys["robot"]))]
    mem = ["--memory-key", str(zpub(tkeys["memory"])), "--identity", str(zkey(tkeys["robot"]))]
    url = f"encmc://127.0.0.1:{memory.port}"
    common = ["--key", str(key128), "--scenario", "arm2-contact", "--duration", "1", "--seed", "5", "--json"]
    served = _json(run_encmc("record", *common, "--out", f"{url}/two", *remote, *mem[:2]))
    here = _json(run_encmc("record", *common, "--out", str(tmp_path / "two.h5")))
    # Dec+ is exact: whoever computed the products, every joint's decoded loop is the same
    for name, metrics in here["joints"].items():
        for key, value in metrics.items():
            if not key.startswith("step_"):  # timings differ, the decoded loop does not
                assert served["joints"][name][key] == value, (name, key)
    assert served["controller_misses"] == 0 and (root / "two.h5").is_file()
    # per-joint signals on the memory; scaled there (one pair for every joint, and a pair per joint: the client
    # encrypts each signal's α itself), replayed through the controller
    report = _json(run_encmc("inspect", f"{url}/two", "--json", *mem))
    assert [s["name"] for s in report["signals"]] == ["theta.yaw", "tau_ext.yaw", "theta.pitch", "tau_ext.pitch"]
    assert run_encmc("scale", f"{url}/two", "--alpha", "2,1", "--out", f"{url}/two2", *mem).returncode == 0
    per_joint = _json(run_encmc("scale", f"{url}/two", "--alpha", "yaw=2,1;pitch=1,3", "--out", f"{url}/x",
                                "--json", *mem))
    assert per_joint["alpha"] == {"yaw": [2.0, 1.0], "pitch": [1.0, 3.0]}
    applied = _json(run_encmc("replay", f"{url}/x", "--key", str(key128), "--json", *mem))
    # the α a replay applies is Enc(α)'s decryption: α within its encoding (the nearest element of G to α γ_α)
    assert {j: m["alpha"] for j, m in applied["joints"].items()} == {
        "yaw": pytest.approx([2.0, 1.0], abs=1e-5), "pitch": pytest.approx([1.0, 3.0], abs=1e-5)}
    replayed = _json(run_encmc("replay", f"{url}/two2", "--key", str(key128), "--json", *remote, *mem[:2]))
    assert set(replayed["joints"]) == {"yaw", "pitch"} and replayed["controller_misses"] == 0
    assert controller.stop() == 0
    log = controller.text()
    assert log.count("closed by the client") == 6  # 2 arms x 2 joints recording, 2 joints replaying
    assert "Traceback" not in log and "Traceback" not in memory.text()
