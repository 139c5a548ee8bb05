"""Lattice (version-5) archives on a real `encmc serve memory` process on 127.0.0.1 (CURVE): a recording stored
byte for byte as the plant side wrote and signed it, listed with its scheme, replayed, inspected and exported from
the memory as from its file; edits the memory cannot run refused in one line; and every crafted upload (not a
file of the format, a ciphertext SEAL does not load, a block at another level, an altered byte, an ElGamal file,
pieces out of order, a size that does not match) refused with nothing stored and the service carrying on."""

from __future__ import annotations

import json
import secrets
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import assert_one_line_error, run_encmc
import netkit
from netkit import kept, raw_client, zkey, zpub

from encmc_cli.crypto.lattice.keyfiles import save_lattice_key_pair
from encmc_cli.crypto.lattice.secret import generate
from encmc_cli.memory.format import HistoryEntry
from encmc_cli.memory.packed import BLOCK_STEPS, PackedSignal, write_packed_archive
from encmc_cli.net.memory_service import MAX_PIECE
from encmc_cli.net.protocol import Kind, Message, decode

tkeys, services = netkit.tkeys, netkit.services


@pytest.fixture(scope="module")
def lattice_sk():
    return generate()


@pytest.fixture
def memory(tmp_path: Path, tkeys, services):  # noqa: ANN001
    root = tmp_path / "store"
    root.mkdir()
    service = services("memory", tkeys["memory"], "--root", str(root), "--allow", str(zpub(tkeys["robot"])),
                       "--idle-timeout", "20")
    service.root = root
    return service


def _mem(tkeys) -> list[str]:  # noqa: ANN001
    return ["--memory-key", str(zpub(tkeys["memory"])), "--identity", str(zkey(tkeys["robot"]))]


def _url(service, name: str = "") -> str:  # noqa: ANN001
    return f"encmc://127.0.0.1:{service.port}/{name}"


def _ok(proc) -> str:  # noqa: ANN001
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


def test_a_lattice_recording_through_the_memory(lattice_sk, tkeys, memory, tmp_path: Path) -> None:
    save_lattice_key_pair(lattice_sk, tmp_path / "lat")
    key = str(tmp_path / "lat.key")
    _ok(run_encmc("signkey", "--out", str(tmp_path / "alice"), cwd=tmp_path))
    m = _mem(tkeys)
    rec = json.loads(_ok(run_encmc("record", "--key", key, "--scenario", "contact", "--duration", "1", "--json",
                                   "--sign-key", str(tmp_path / "alice.sign"), "--out", _url(memory, "lat"), *m)))
    assert rec["archive"] == _url(memory, "lat.h5") and rec["scheme"] == "ckks" and rec["steps"] == 50
    stored = memory.root / "lat.h5"
    assert kept(memory.root) == ["lat.h5"] and not list(Path("/tmp").glob("encmc-put-*"))
    listing = json.loads(_ok(run_encmc("list", _url(memory).rstrip("/"), "--json", *m)))["archives"]
    assert [(e["name"], e["steps"], e["Ts"], e["complete"], e["scheme"]) for e in listing] == [
        ("lat.h5", 50, 0.02, True, "ckks")]
    # what the memory holds is the plant side's file: its signature verifies against the signer's key
    report = json.loads(_ok(run_encmc("inspect", _url(memory, "lat"), "--trust", str(tmp_path / "alice.sign.pub"),
                                      "--json", *m)))
    assert report["key"]["scheme"] == "ckks" and [e["operation"] for e in report["history"]] == ["record"]
    _ok(run_encmc("signkey", "--out", str(tmp_path / "mallory"), cwd=tmp_path))
    proc = run_encmc("inspect", _url(memory, "lat"), "--trust", str(tmp_path / "mallory.sign.pub"), *m)
    assert proc.returncode != 0 and "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    here = tmp_path / "here.h5"
    here.write_bytes(stored.read_bytes())
    remote = json.loads(_ok(run_encmc("replay", _url(memory, "lat"), "--key", key, "--json", *m)))
    local = json.loads(_ok(run_encmc("replay", str(here), "--key", key, "--json")))
    assert remote["archive"] == _url(memory, "lat.h5")
    assert abs(remote["rms_reproduction_error"] - local["rms_reproduction_error"]) < 1e-4  # flooding: not 0
    _ok(run_encmc("export", _url(memory, "lat"), "--key", key, "--out", str(tmp_path / "m.csv"), *m))
    _ok(run_encmc("export", str(here), "--key", key, "--out", str(tmp_path / "h.csv")))
    exported = [np.loadtxt(tmp_path / f, delimiter=",", skiprows=1) for f in ("m.csv", "h.csv")]
    assert exported[0].shape == exported[1].shape and np.allclose(exported[0], exported[1], atol=1e-5)
    # the memory holds no evaluation keys: it scales ElGamal's archives only, and says so in one line
    proc = run_encmc("scale", _url(memory, "lat"), "--alpha", "2", "--out", _url(memory, "lat2"), *m)
    assert_one_line_error(proc, "lat.h5 is a lattice archive", "evaluation keys")
    assert kept(memory.root) == ["lat.h5"]
    # stored again under its name only with --force, and by its owner
    proc = run_encmc("record", "--key", key, "--scenario", "free", "--duration", "0.2", "--out",
                     _url(memory, "lat"), *m)
    assert_one_line_error(proc, "already exists")
    assert stored.read_bytes() == here.read_bytes()
    _ok(run_encmc("record", "--key", key, "--scenario", "free", "--duration", "0.2", "--out", _url(memory, "lat"),
                  "--force", *m))
    assert json.loads(_ok(run_encmc("list", _url(memory).rstrip("/"), "--json", *m)))["archives"][0]["steps"] == 10
    assert memory.proc.poll() is None and "Traceback" not in memory.text()


def _ask(client, msg: Message) -> Message:  # noqa: ANN001
    client.socket.send_multipart(msg.frames())
    assert client.socket.poll(30000), "no reply"
    return decode(client.socket.recv_multipart(), 1 << 26)


def _upload(client, name: str, data: bytes, size: int | None = None, pieces: list[tuple[int, bytes]] | None = None,
            **meta) -> Message:  # noqa: ANN001, ANN003
    """A lattice PUT of ``data`` as the client would send it (or ``pieces`` as given); the last reply."""
    sid = secrets.token_bytes(16)
    reply = _ask(client, Message(Kind.PUT, sid, 0, {"name": name, "force": False, "scheme": "ckks",
                                                    "size": len(data) if size is None else size, **meta}))
    if reply.kind != Kind.ACK:
        return reply
    if pieces is None:
        pieces = [(o, data[o:o + MAX_PIECE]) for o in range(0, len(data), MAX_PIECE)]
    for n, (offset, piece) in enumerate(pieces, 1):
        reply = _ask(client, Message(Kind.ROWS, sid, n, {"offset": offset}, piece))
        if reply.kind != Kind.ACK:
            return reply
    return _ask(client, Message(Kind.COMMIT, sid, len(pieces) + 1, {"bytes": sum(len(p) for _, p in pieces)}))


def _packed(sk, path: Path, blocks: dict[str, list[bytes]] | None = None, levels: int = 2) -> bytes:  # noqa: ANN001
    steps = 30
    series = {"theta": np.linspace(-0.5, 0.5, steps), "tau": np.linspace(0.2, -0.1, steps)}
    specs = [PackedSignal(name, n, "rad", name, 10.0, "yaw", BLOCK_STEPS, levels) for n, name in enumerate(series)]
    blocks = blocks or {name: [sk.encrypt_symmetric_bytes(x)] for name, x in series.items()}
    write_packed_archive(path, sk.public, {"steps": steps, "Ts": 0.02, "scenario": "test"}, specs,
                         [HistoryEntry({"operation": "record"})], blocks)
    return path.read_bytes()


def test_crafted_lattice_uploads_are_refused_and_store_nothing(lattice_sk, sk128, tkeys, memory,
                                                               tmp_path: Path) -> None:
    client = raw_client(memory.address, tkeys["memory"], tkeys["robot"])
    client.wait_connected(10, "--memory-key")
    good = _packed(lattice_sk, tmp_path / "good.h5")
    real = lattice_sk.encrypt_symmetric_bytes(np.zeros(30))
    garbage = _packed(lattice_sk, tmp_path / "garbage.h5",
                      {"theta": [secrets.token_bytes(len(real))], "tau": [real]})
    low = lattice_sk.public.ciphertext_bytes(lattice_sk.public.encrypt(np.zeros(30), level=1))
    lower = _packed(lattice_sk, tmp_path / "low.h5", {"theta": [low], "tau": [real]})
    import h5py
    with h5py.File(tmp_path / "good.h5", "r") as f:  # a byte of θ's ciphertexts (checksummed, and in the digest)
        inside = f["signals/theta/ciphertexts"].id.get_chunk_info(0).byte_offset + 100
    altered = bytearray(good)
    altered[inside] ^= 0x40
    from encmc_cli.loops.recording import record_session  # an ElGamal archive, sent as a lattice one
    from encmc_cli.sim.scenarios import get_scenario
    elgamal = tmp_path / "eg.h5"
    record_session(get_scenario("free").override({"duration": 0.2}), sk128, elgamal)
    cases = {
        "not HDF5": (secrets.token_bytes(5000), {}, "not an HDF5 file"),
        "a block SEAL does not load": (garbage, {}, "signal 'theta' block 0 is not a ciphertext of ckks-8192"),
        "a block at another level": (lower, {}, "signal 'theta' block 0 has 2 polynomials at level 1"),
        "an altered byte": (bytes(altered), {}, "damaged"),
        "an ElGamal archive": (elgamal.read_bytes(), {}, "not a packed (lattice) archive"),
        "a piece out of order": (good, {"pieces": [(MAX_PIECE, good[:10])]}, "is not the next piece"),
        "fewer bytes than announced": (good, {"size": len(good) + 1}, f"of the {len(good) + 1} announced"),
        "more bytes than announced": (good, {"size": 100}, "is not the next piece"),
        "an empty piece": (good, {"pieces": [(0, b"")]}, "is not the next piece"),
        "an absurd size": (good, {"size": 1 << 50}, "this memory takes"),
        "an unknown scheme": (good, {"scheme": "bfv"}, "a PUT's scheme"),
    }
    for what, (data, options, refusal) in cases.items():
        reply = _upload(client, f"crafted-{len(what)}", data, **options)
        assert reply.kind == Kind.ERROR and refusal in reply.meta["message"], (what, reply.meta)
        assert "Traceback" not in reply.meta["message"] and str(memory.root) not in reply.meta["message"], what
    time.sleep(0.3)
    assert kept(memory.root) == [] and not [p for p in memory.root.iterdir() if not p.name.startswith(".")]
    # the service carries on, and stores the honest file byte for byte
    stored = _upload(client, "good", good)
    assert stored.kind == Kind.STORED and stored.meta["steps"] == 30
    assert (memory.root / "good.h5").read_bytes() == good
    client.close()
    assert memory.proc.poll() is None and "Traceback" not in memory.text()
