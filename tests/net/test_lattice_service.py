"""The lattice scheme's loop over a real `encmc serve controller` process on 127.0.0.1 (CURVE): record and replay
through the service as close to the plaintext twin as in process; a lattice session's OPEN and steps checked by
the service (sizes, parameters, primes, keys, levels, replays), each refusal an ERROR and the service carrying on;
a service that deviates is refused by the plant side before anything is decrypted."""

from __future__ import annotations

import json
import secrets
from pathlib import Path

import numpy as np
import pytest
from conftest import run_encmc
import netkit
from netkit import zkey, zpub
from test_controller_service import Raw

from encmc_cli.crypto.lattice.keyfiles import save_lattice_key_pair
from encmc_cli.crypto.lattice.secret import generate
from encmc_cli.errors import SafeStop
from encmc_cli.loops.arms import joint_bounds
from encmc_cli.net.protocol import Kind, Message
from encmc_cli.roles.layout import XI_ORDER
from encmc_cli.roles.lattice_plant import LatticePlantSide
from encmc_cli.roles.plant import psi_bounds
from encmc_cli.sim.design import controller_matrix
from encmc_cli.sim.scenarios import get_scenario

tkeys, services = netkit.tkeys, netkit.services


@pytest.fixture(scope="module")
def lattice_sk():
    return generate()


def _remote(service, keys: dict) -> list[str]:  # noqa: ANN001
    return ["--controller", service.address, "--controller-key", str(zpub(keys["controller"])), "--identity",
            str(zkey(keys["robot"]))]


def test_record_and_replay_over_the_service(lattice_sk, tkeys, services, tmp_path: Path) -> None:
    service = services("controller", tkeys["controller"], "--allow", str(zpub(tkeys["robot"])))
    save_lattice_key_pair(lattice_sk, tmp_path / "lat")
    key = str(tmp_path / "lat.key")
    proc = run_encmc("record", "--key", key, "--scenario", "contact", "--duration", "2", "--json", "--out",
                     str(tmp_path / "c.h5"), *_remote(service, tkeys))
    assert proc.returncode == 0, proc.stderr
    recorded = json.loads(proc.stdout)
    assert recorded["controller_misses"] == 0 and recorded["steps"] == 100 and recorded["scheme"] == "ckks"
    assert recorded["max_deviation_from_plaintext"] < 1e-3  # as in process: CKKS's error, not the network's
    proc = run_encmc("replay", str(tmp_path / "c.h5"), "--key", key, "--json", *_remote(service, tkeys))
    assert proc.returncode == 0, proc.stderr
    remote = json.loads(proc.stdout)
    here = json.loads(run_encmc("replay", str(tmp_path / "c.h5"), "--key", key, "--json").stdout)
    assert remote["controller_misses"] == 0
    assert abs(remote["rms_reproduction_error"] - here["rms_reproduction_error"]) < 1e-4
    assert service.stop() == 0
    log = service.text()
    assert log.count("CKKS ckks-8192") == 2 and log.count("closed by the client") == 2 and "Traceback" not in log


def _plant(sk) -> LatticePlantSide:  # noqa: ANN001
    scenario = get_scenario("free")
    return LatticePlantSide(sk, [controller_matrix(scenario.controller)], [psi_bounds(joint_bounds(scenario))])


def _opening(plant: LatticePlantSide, sid: bytes, **changes) -> Message:  # noqa: ANN003
    public = plant.public
    relin, phi = public.material["relin_keys"], public.ciphertext_bytes(plant.enc_phi)
    meta = {"scheme": "ckks", "parameters": public.params.name, "primes": [hex(p) for p in public.primes],
            "relin_bytes": len(relin), "phi_bytes": len(phi)}
    body = changes.pop("body", relin + phi)
    meta.update(changes)
    return Message(Kind.OPEN, sid, 0, meta, body)


def test_a_lattice_session_is_checked_and_a_deviating_reply_refused(lattice_sk, tkeys, services) -> None:
    service = services("controller", tkeys["controller"])
    robot = Raw(service, tkeys)
    plant = _plant(lattice_sk)
    public = plant.public
    relin = public.material["relin_keys"]
    phi_top = public.ciphertext_bytes(public.multiply_scalar(public.encrypt(np.ones(4)), 1.0))  # level 1, another Φ
    spent = public.ciphertext_bytes(public.multiply_scalar(public.multiply_scalar(public.encrypt(np.ones(4)), 1.0),
                                                           1.0))  # level 0: no product left
    refusals = [
        ({"relin_bytes": len(relin) + 1}, "malformed"),
        ({"primes": ["0xzz"]}, "malformed"),
        ({"primes": [hex(p + 2) for p in public.primes]}, "refused"),
        ({"parameters": "ckks-1024"}, "refused"),
        ({"body": b"\x00" * len(relin) + public.ciphertext_bytes(plant.enc_phi)}, "refused"),
        ({"body": relin + spent, "phi_bytes": len(spent)}, "refused"),
    ]
    for changes, code in refusals:
        reply = robot.ask(_opening(plant, secrets.token_bytes(16), **changes), timeout=20)
        assert reply.kind == Kind.ERROR and reply.meta["code"] == code, (changes.keys(), reply.meta)
    sid = secrets.token_bytes(16)
    assert robot.ask(_opening(plant, sid), timeout=20).kind == Kind.OPENED
    xis = np.random.default_rng(0).uniform(-1e-3, 1e-3, (1, 2, len(XI_ORDER)))
    data = plant.send_bytes(xis)
    reply = robot.ask(Message(Kind.STEP, sid, 1, body=data), timeout=20)
    assert reply.kind == Kind.PRODUCTS
    psi = plant.receive_bytes(reply.body)  # the service's product is the one the plant side computes
    phi = controller_matrix(get_scenario("free").controller)
    assert np.allclose(psi[0], xis[0] @ phi.T, atol=1e-4)
    for body, code in ((data, "replayed"), (b"junk", "refused"), (spent, "refused")):
        step = 1 if code == "replayed" else 2
        reply = robot.ask(Message(Kind.STEP, sid, step, body=body), timeout=20)
        assert reply.kind == Kind.ERROR and reply.meta["code"] == code, (code, reply.meta)
    # a service that answers with another product (here: a product of another Φ) is refused before decrypting
    plant.send_bytes(xis)
    other = public.multiply(public.ciphertext_from_bytes(phi_top), plant._sent)
    with pytest.raises(SafeStop, match="deviated|products"):
        plant.receive_bytes(public.ciphertext_bytes(other))
    assert robot.ask(Message(Kind.STEP, sid, 3, body=plant.send_bytes(xis)), timeout=20).kind == Kind.PRODUCTS
    robot.close()
    assert service.stop() == 0 and "Traceback" not in service.text()
