"""The controller side as a network service: real `encmc serve controller` processes on 127.0.0.1, real CURVE.

End to end through the command line (a remote controller side computes what the in-process one does, so the
decoded loop is the same to the last bit), authentication refused with one line, a protocol that refuses
replayed, reordered, cross-session and malformed messages and survives them, and the plant side's safe command
when the service goes away.
"""

from __future__ import annotations

import json
import os
import secrets
import signal
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import assert_one_line_error, run_encmc
import netkit
from netkit import LOOPBACK, free_port, raw_client, zkey, zpub

from encmc_cli.loops.arms import joint_bounds
from encmc_cli.crypto import keyfiles
from encmc_cli.crypto.public import public_fields
from encmc_cli.memory.format import width
from encmc_cli.net.protocol import HEADER, MAGIC, VERSION, Kind, Message, decode
from encmc_cli.net.transport import load_public
from encmc_cli.net.verifier import INLINE_BITS
from encmc_cli.roles.plant import LoopOptions, PlantSide
from encmc_cli.sim.design import controller_matrix
from encmc_cli.sim.scenarios import get_scenario


#: the shared fixtures (pytest finds them by these names)
tkeys, services = netkit.tkeys, netkit.services


@pytest.fixture
def key128(tmp_path: Path, sk128) -> Path:  # noqa: ANN001
    keyfiles.save_key_pair(sk128, tmp_path / "k")
    return tmp_path / "k"


def _remote(service, keys: dict, who: str = "robot") -> list[str]:  # noqa: ANN001
    return ["--controller", service.address, "--controller-key", str(zpub(keys["controller"])),
            "--identity", str(zkey(keys[who]))]


def _json(proc) -> dict:  # noqa: ANN001
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def test_record_and_replay_through_the_service_equal_the_in_process_loop(tmp_path, key128, tkeys, services):
    service = services("controller", tkeys["controller"], "--allow", str(zpub(tkeys["robot"])))
    common = ["--key", str(key128), "--scenario", "contact", "--duration", "1", "--seed", "7", "--json"]
    remote = _json(run_encmc("record", *common, "--out", str(tmp_path / "r.h5"), *_remote(service, tkeys)))
    local = _json(run_encmc("record", *common, "--out", str(tmp_path / "l.h5")))
    # Dec+ is exact: the same seed gives the same decoded loop whoever computed the products
    for name in ("max_position_error", "rms_position_error", "rms_force_sum", "max_deviation_from_plaintext"):
        assert remote[name] == local[name], name
    assert remote["controller_misses"] == 0 and remote["steps"] == 50
    replayed = _json(run_encmc("replay", str(tmp_path / "r.h5"), "--key", str(key128), "--json",
                               *_remote(service, tkeys)))
    replayed_here = _json(run_encmc("replay", str(tmp_path / "r.h5"), "--key", str(key128), "--json"))
    assert replayed["rms_reproduction_error"] == replayed_here["rms_reproduction_error"]
    assert replayed["controller_misses"] == 0
    # a retimed archive: four ciphertexts per step from the memory, Φ's other-arm columns met twice, on the service
    retimed = run_encmc("retime", str(tmp_path / "r.h5"), "--factor", "1.5", "--out", str(tmp_path / "rt.h5"))
    assert retimed.returncode == 0, retimed.stderr
    slow = _json(run_encmc("replay", str(tmp_path / "rt.h5"), "--key", str(key128), "--json",
                           *_remote(service, tkeys)))
    slow_here = _json(run_encmc("replay", str(tmp_path / "rt.h5"), "--key", str(key128), "--json"))
    assert slow["steps"] == 74 and slow["rms_reproduction_error"] == slow_here["rms_reproduction_error"]
    # the simulated network sits between the plant sides and whatever controller side they have: on top of the
    # service it loses and delays replies exactly as in process (same seed, same decoded loop)
    lossy = ["--set", "network.loss=0.1", "--set", "network.delay=0.004", "--set", "network.seed=3"]
    remote_lossy = _json(run_encmc("record", *common, *lossy, "--out", str(tmp_path / "rn.h5"),
                                   *_remote(service, tkeys)))
    local_lossy = _json(run_encmc("record", *common, *lossy, "--out", str(tmp_path / "ln.h5")))
    assert remote_lossy["network_misses"] == local_lossy["network_misses"] > 0
    assert remote_lossy["rms_position_error"] == local_lossy["rms_position_error"] != remote["rms_position_error"]
    assert remote_lossy["controller_misses"] == 0
    assert service.stop() == 0
    log = service.text()
    assert log.count("closed by the client") == 6  # the arms' two, the replays' two, the lossy recording's two
    assert "stopped" in log and "Traceback" not in log


def test_a_client_whose_key_is_not_allowed_is_refused_with_one_line(tmp_path, key128, tkeys, services):
    service = services("controller", tkeys["controller"], "--allow", str(zpub(tkeys["robot"])))
    proc = run_encmc("record", "--key", str(key128), "--duration", "0.2", "--out", str(tmp_path / "x.h5"),
                     *_remote(service, tkeys, who="stranger"))
    assert_one_line_error(proc, "refused this client's transport key")
    assert not (tmp_path / "x.h5").exists()
    # no identity at all: a key for this run only, which the allow list does not hold either
    proc = run_encmc("record", "--key", str(key128), "--duration", "0.2", "--out", str(tmp_path / "x.h5"),
                     "--controller", service.address, "--controller-key", str(zpub(tkeys["controller"])))
    assert_one_line_error(proc, "refused")


def test_a_wrong_service_key_or_no_service_is_one_line(tmp_path, key128, tkeys, services):
    service = services("controller", tkeys["controller"])
    wrong = ["--controller", service.address, "--controller-key", str(zpub(tkeys["memory"]))]
    proc = run_encmc("record", "--key", str(key128), "--duration", "0.2", "--out", str(tmp_path / "x.h5"), *wrong)
    assert_one_line_error(proc, "no authenticated connection", "--controller-key")
    nobody = ["--controller", f"tcp://{LOOPBACK}:{free_port()}", "--controller-key", str(zpub(tkeys["controller"]))]
    proc = run_encmc("record", "--key", str(key128), "--duration", "0.2", "--out", str(tmp_path / "x.h5"), *nobody)
    assert_one_line_error(proc, "no authenticated connection")
    # without --out (refused before the default archives/ folder is made: in tmp_path, were it made anyway)
    proc = run_encmc("record", "--key", str(key128), "--duration", "0.2", "--controller", service.address,
                     cwd=tmp_path)
    assert_one_line_error(proc, "--controller-key")
    proc = run_encmc("record", "--key", str(key128), "--duration", "0.2", "--controller", service.address,
                     "--controller-key", str(zkey(tkeys["controller"])), cwd=tmp_path)  # the service's secret key
    assert_one_line_error(proc, "secret transport key", ".zpub")
    assert proc.returncode == 1
    proc = run_encmc("record", "--key", str(key128), "--duration", "0.2", "--controller", "udp://x:1",
                     "--controller-key", str(zpub(tkeys["controller"])), cwd=tmp_path)
    assert_one_line_error(proc, "tcp://HOST:PORT")
    assert proc.returncode == 2  # a usage error
    assert not (tmp_path / "x.h5").exists() and not (tmp_path / "archives").exists()


def test_the_service_refuses_to_listen_beyond_loopback_without_an_allow_list(tkeys, tmp_path):
    # refused before any socket is bound: nothing listens on another address, ever
    proc = run_encmc("serve", "controller", "--listen", f"tcp://0.0.0.0:{free_port()}", "--identity",
                     str(zkey(tkeys["controller"])), timeout=60)
    assert_one_line_error(proc, "without --allow")
    proc = run_encmc("serve", "controller", "--identity", str(zpub(tkeys["controller"])), timeout=60)
    assert_one_line_error(proc, "public transport key")
    os.chmod(zkey(tkeys["stranger"]), 0o644)
    try:
        proc = run_encmc("serve", "controller", "--identity", str(zkey(tkeys["stranger"])), timeout=60)
        assert_one_line_error(proc)
    finally:
        os.chmod(zkey(tkeys["stranger"]), 0o600)


def test_a_port_in_use_or_a_missing_root_is_one_line(tkeys, services, tmp_path):
    running = services("controller", tkeys["controller"])
    proc = run_encmc("serve", "controller", "--listen", running.address, "--identity", str(zkey(tkeys["controller"])),
                     timeout=60)
    assert_one_line_error(proc, "cannot listen")
    proc = run_encmc("serve", "memory", "--listen", f"tcp://{LOOPBACK}:{free_port()}", "--root",
                     str(tmp_path / "nowhere"), "--identity", str(zkey(tkeys["memory"])), timeout=60)
    assert_one_line_error(proc, "not a folder")
    assert running.proc.poll() is None


def test_the_service_has_no_key_option_of_the_scheme():
    text = run_encmc("serve", "controller", "--help").stdout
    assert "--identity" in text and "--key " not in text and "--passphrase" not in text


# --- the protocol, spoken by hand -------------------------------------------------------------------------------

class Raw:
    """A CURVE client that sends whatever frames a test wants and reads the replies."""

    def __init__(self, service, tkeys: dict, who: str = "robot") -> None:  # noqa: ANN001
        self.client = raw_client(service.address, tkeys["controller"], tkeys[who])
        self.client.wait_connected(10, "--controller-key")

    def send(self, frames: list[bytes]) -> None:
        self.client.socket.send_multipart(frames)

    def ask(self, msg: Message | list[bytes], timeout: float = 5.0) -> Message:
        self.send(msg.frames() if isinstance(msg, Message) else msg)
        assert self.client.socket.poll(int(timeout * 1000)), "no reply"
        return decode(self.client.socket.recv_multipart(), 1 << 26)

    def close(self) -> None:
        self.client.close()


def _open_message(sk, session: bytes, sparse: bool = False) -> tuple[Message, PlantSide, np.ndarray]:  # noqa: ANN001
    scenario = get_scenario("free")
    plant = PlantSide(sk, scenario.gains.xi, joint_bounds(scenario), LoopOptions(sparse=sparse))
    phi = controller_matrix(scenario.controller)
    enc, cols = plant.parameters(phi, scenario.gains.phi, scenario.bounds.phi_bound(phi))
    from encmc_cli.roles.controller import ControllerSide

    gather = ControllerSide(enc, cols).gather
    own = plant.send(np.zeros(9))
    xi = own.take(list(range(9)) + [5, 7])
    meta = {"public_key": public_fields(sk.public), "entries": enc.size, "xi_entries": 11,
            "phi_gain": enc.gain.ravel().tolist(), "phi_bits": enc.magnitude_bits.ravel().tolist(),
            "gather": gather.tolist(), "xi_gain": xi.gain.tolist(), "xi_bits": xi.magnitude_bits.tolist()}
    return Message(Kind.OPEN, session, 0, meta, enc.rows(width(sk.public)).tobytes()), plant, xi.rows(
        width(sk.public)).tobytes()


def test_replayed_reordered_and_cross_session_steps_are_refused(sk128, tkeys, services):
    service = services("controller", tkeys["controller"])
    robot, stranger = Raw(service, tkeys), Raw(service, tkeys, "stranger")
    sid = secrets.token_bytes(16)
    opening, _, xi = _open_message(sk128, sid)
    assert robot.ask(opening).kind == Kind.OPENED
    assert robot.ask(opening).meta["code"] == "exists"
    first = robot.ask(Message(Kind.STEP, sid, 5, body=xi))
    assert first.kind == Kind.PRODUCTS and first.step == 5 and first.session == sid
    assert len(first.body) == 88 * width(sk128.public)  # the products' second components alone (version 3)
    for step in (5, 4, 0):  # replayed, reordered
        reply = robot.ask(Message(Kind.STEP, sid, step, body=xi))
        assert reply.kind == Kind.ERROR and reply.meta["code"] == "replayed"
    assert robot.ask(Message(Kind.STEP, sid, 9, body=xi)).kind == Kind.PRODUCTS  # a lost step is no error
    # another transport key cannot use (or even see) the session
    assert stranger.ask(Message(Kind.STEP, sid, 10, body=xi)).meta["code"] == "unknown-session"
    assert stranger.ask(Message(Kind.CLOSE, sid, 10)).meta["code"] == "unknown-session"
    assert robot.ask(Message(Kind.STEP, sid, 10, body=xi)).kind == Kind.PRODUCTS
    assert robot.ask(Message(Kind.CLOSE, sid, 11)).kind == Kind.CLOSED
    assert robot.ask(Message(Kind.STEP, sid, 12, body=xi)).meta["code"] == "unknown-session"
    robot.close(), stranger.close()


def _mutations(opening: Message, sid: bytes, xi: bytes, p: int, w: int) -> list[tuple[str, list[bytes], str, str]]:
    """(what, frames, the ERROR's code, what its message says) for each malformed or refused message."""
    head = HEADER.pack(MAGIC, VERSION, Kind.STEP, 0, sid, 99)
    wide = (p + 1).to_bytes(w, "big")
    bad_meta = dict(opening.meta)
    outside = "ciphertext 0 has a component outside 1..p-1"
    out = [
        ("two frames", [head, b""], "malformed", "a message has 3 frames, this one 2"),
        ("short header", [head[:-1], b"", xi], "malformed", "a header has 32 bytes, this one 31"),
        ("bad magic", [b"XXXX" + head[4:], b"", xi], "malformed", "not an encmc message (bad magic)"),
        ("version", [head[:4] + bytes([VERSION + 1]) + head[5:], b"", xi], "version",
         f"protocol version {VERSION + 1}; this encmc speaks version {VERSION}"),
        ("unknown type", [head[:5] + bytes([99]) + head[6:], b"", xi], "malformed", "unknown message type 99"),
        ("reserved bits", [head[:6] + b"\x00\x01" + head[8:], b"", xi], "malformed", "reserved header bits are set"),
        ("short body", [head, b"", xi[:-1]], "malformed",
         f"the body has {len(xi) - 1} bytes; 11 ciphertexts of {w}-byte components take {len(xi)}"),
        ("long body", [head, b"", xi + b"\x00"], "malformed", f"the body has {len(xi) + 1} bytes"),
        ("component = p", [head, b"", p.to_bytes(w, "big") + xi[w:]], "malformed", outside),
        ("component > p", [head, b"", wide + xi[w:]], "malformed", outside),
        ("component 0", [head, b"", bytes(w) + xi[w:]], "malformed", outside),
        # the second ciphertext's c1 (component 2 of the body): the message names the ciphertext, not the component
        ("component = p later", [head, b"", xi[:2 * w] + p.to_bytes(w, "big") + xi[3 * w:]], "malformed",
         "ciphertext 1 has a component outside 1..p-1"),
        ("component = p last", [head, b"", xi[:-w] + p.to_bytes(w, "big")], "malformed",
         "ciphertext 10 has a component outside 1..p-1"),
        ("not JSON", [head, b"{", xi], "malformed", "the JSON part is not valid JSON"),
        ("JSON list", [head, b"[]", xi], "malformed", "the JSON part is not an object"),
        ("NaN", [head[:5] + bytes([Kind.OPEN]) + head[6:], b'{"entries": NaN}', b""], "malformed",
         "the JSON part is not valid JSON"),
        ("a reply type", [head[:5] + bytes([Kind.PRODUCTS]) + head[6:], b"", xi], "unexpected",
         "a controller service does not take PRODUCTS messages"),
    ]
    entries = bad_meta["entries"]
    for name, value, code, message in (
            ("entries", 10**9, "refused", "1000000000 entries and 11 ξ entries (at most 4096 and 256)"),
            ("entries", True, "malformed", "field 'entries' is missing or not int"),
            ("gather", [11] * entries, "malformed", f"field 'gather' is not a list of {entries} numbers in [0, 10]"),
            ("phi_bits", [1e9] * entries, "malformed", f"field 'phi_bits' is not a list of {entries} numbers in [0, "),
            ("public_key", {"p": "0x17"}, "refused", "field 'q' is missing or not a hex string"),
            ("xi_gain", [0.0] * 11, "malformed", "a gain is not positive"),
            ("phi_gain", [0.0] * entries, "malformed", "a gain is not positive"),
            ("phi_gain", ["1"] * entries, "malformed", f"field 'phi_gain' is not a list of {entries} numbers"),
            ("gather", [2**70] * entries, "malformed", f"field 'gather' is not a list of {entries} numbers"),
            ("phi_gain", [10**400] * entries, "malformed", f"field 'phi_gain' is not a list of {entries} numbers"),
            ("entries", 2**70, "malformed", "field 'entries' is missing or not int"),
            ("public_key", {**bad_meta["public_key"], "group": "fresh", "p": "0x" + "f" * 5000}, "refused",
             "the key's p is missing or longer than 16384 bits"),
            ("public_key", [], "malformed", "field 'public_key' is missing or not an object"),
            ("xi_bits", None, "malformed", "field 'xi_bits' is missing or not a list of 11 numbers"),
            # a negative magnitude bound would lower the headroom check below the products' true size
            ("xi_bits", [-0.5] * 11, "malformed", "field 'xi_bits' is not a list of 11 numbers in [0, "),
            ("phi_bits", [-0.5] * entries, "malformed", f"field 'phi_bits' is not a list of {entries} numbers in [0, "),
            ("xi_gain", [-1.0] * 11, "malformed", "field 'xi_gain' is not a list of 11 numbers in [0, 1e+300]"),
            ("gather", [-1] * entries, "malformed", f"field 'gather' is not a list of {entries} numbers in [0, 10]"),
            # Φ's bound and ξ's together reach the plaintext space: the products could wrap around
            ("phi_bits", [120.0] * entries, "refused", "the products would not fit the plaintext space")):
        changed = {**bad_meta, name: value}
        out.append((f"OPEN {name}", Message(Kind.OPEN, secrets.token_bytes(16), 0, changed, opening.body).frames(),
                    code, message))
    out.append(("OPEN body short", Message(Kind.OPEN, secrets.token_bytes(16), 0, opening.meta,
                                           opening.body[:-1]).frames(), "malformed",
                f"the body has {len(opening.body) - 1} bytes; {entries} ciphertexts of {w}-byte components take"))
    return out


def test_an_error_names_the_session_and_step_it_answers(sk128, tkeys, services):
    service = services("controller", tkeys["controller"])
    robot = Raw(service, tkeys)
    sid = secrets.token_bytes(16)
    for frames in ([HEADER.pack(MAGIC, VERSION, Kind.STEP, 0, sid, 7), b"{", b""],
                   [HEADER.pack(MAGIC, VERSION + 1, Kind.STEP, 0, sid, 7), b"", b""],
                   [HEADER.pack(MAGIC, VERSION, Kind.STEP, 0, sid, 7), b"[]", b""]):
        reply = robot.ask(frames)
        assert reply.kind == Kind.ERROR and (reply.session, reply.step) == (sid, 7), reply.meta
    robot.close()


def _resized(opening: Message, entries: int, w: int) -> Message:
    """The OPEN message with Enc(Φ) of ``entries`` ciphertexts (its own entries repeated), gains, bounds and
    gather to match."""
    meta, n = dict(opening.meta), opening.meta["entries"]
    def cycle(values):  # noqa: ANN001, ANN202
        return [values[i % n] for i in range(entries)]
    rows = np.frombuffer(opening.body, np.uint8).reshape(n, 2 * w)
    body = rows[[i % n for i in range(entries)]].tobytes()
    meta.update(entries=entries, phi_gain=cycle(meta["phi_gain"]), phi_bits=cycle(meta["phi_bits"]),
                gather=cycle(meta["gather"]))
    return Message(Kind.OPEN, secrets.token_bytes(16), 0, meta, body)


def _hostile_open(p: int) -> Message:
    """An OPEN whose key claims a fresh group of prime ``p`` (its test is what the service spends time on)."""
    from encmc_cli.crypto import secret

    forged, _, _ = _open_message(secret.generate(128), secrets.token_bytes(16))
    forged.meta["public_key"] = {**forged.meta["public_key"], "group": "fresh", "p": hex(p), "q": hex(p >> 1),
                                 "bits": p.bit_length()}
    return forged


def test_a_robots_steps_are_answered_while_a_hostile_open_waits_for_its_groups_test(sk128, tkeys, services):
    """A controller service started to accept fresh groups of up to 16384 bits: another client's OPEN carrying
    p = 2^11213 - 1 (seconds of Miller-Rabin) is tested in the service's worker process while a robot's session
    steps, each step answered at once (not after the test); the OPEN is refused when its verdict comes."""
    service = services("controller", tkeys["controller"], "--max-fresh-bits", "16384")
    robot, hostile = Raw(service, tkeys), Raw(service, tkeys, "stranger")
    sid = secrets.token_bytes(16)
    opening, _, xi = _open_message(sk128, sid)
    assert robot.ask(opening).kind == Kind.OPENED
    forged = _hostile_open((1 << 11213) - 1)
    hostile.send(forged.frames())
    waits, step = [], 1
    started = time.monotonic()
    while not hostile.client.socket.poll(0) and time.monotonic() - started < 30:
        asked = time.monotonic()
        reply = robot.ask(Message(Kind.STEP, sid, step, body=xi))
        assert reply.kind == Kind.PRODUCTS and reply.step == step
        waits.append(time.monotonic() - asked)
        step += 1
    assert hostile.client.socket.poll(1000), "the hostile OPEN was never answered"
    refusal = decode(hostile.client.socket.recv_multipart(), 1 << 26)
    assert refusal.meta["code"] == "refused" and "not a safe prime" in refusal.meta["message"], refusal.meta
    # the test ran for seconds, the robot's steps each took milliseconds (the old answering thread: seconds)
    assert time.monotonic() - started > 1.0 and len(waits) > 50 and max(waits) < 1.0, (len(waits), max(waits))
    robot.close(), hostile.close()


def _children(pid: int) -> set[int]:
    return {int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()}


def _group_workers(pid: int) -> set[int]:
    return {child for child in _children(pid) if b"spawn_main" in Path(f"/proc/{child}/cmdline").read_bytes()}


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="reads a process's children from /proc")
@pytest.mark.parametrize("max_fresh_bits, workers", [(str(INLINE_BITS + 1), 1), (str(INLINE_BITS), 0)])
def test_the_group_worker_starts_with_a_service_whose_groups_may_need_it_and_only_then(tkeys, services,
                                                                                       max_fresh_bits, workers):
    """A service that may be sent a fresh group above the inline tests' size starts its worker process with
    itself, before any client (its start-up takes most of a second, which the first such key must not wait for);
    one whose largest fresh group is tested inline never starts one."""
    service = services("controller", tkeys["controller"], "--max-fresh-bits", max_fresh_bits)
    deadline = time.monotonic() + (10 if workers else 2)  # the absent worker: given the time the present one takes
    while len(_group_workers(service.proc.pid)) < workers and time.monotonic() < deadline:
        time.sleep(0.05)
    if not workers:
        time.sleep(2)
    assert len(_group_workers(service.proc.pid)) == workers and service.proc.poll() is None


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="reads a process's children from /proc")
def test_a_service_stopped_while_it_tests_a_group_stops_at_once_and_tells_the_waiting_client(tkeys, services):
    """SIGTERM while the worker process has seconds of Miller-Rabin to go: the service ends its worker, answers
    the OPEN that waited with 'the service is stopping' and exits within a second; no worker is left behind."""
    service = services("controller", tkeys["controller"], "--max-fresh-bits", "16384")
    hostile = Raw(service, tkeys, "stranger")
    p = (1 << 11213) - 1
    forged = _hostile_open(p)
    hostile.send(forged.frames())
    deadline = time.monotonic() + 10
    while "testing a fresh 11213-bit group" not in service.text() and time.monotonic() < deadline:
        time.sleep(0.05)
    workers = _group_workers(service.proc.pid)
    assert len(workers) == 1, "no worker process tests the group"
    time.sleep(0.5)  # the test under way (it takes seconds)
    asked = time.monotonic()
    service.proc.send_signal(signal.SIGTERM)
    assert hostile.client.socket.poll(1500), "the waiting OPEN was not answered"
    reply = decode(hostile.client.socket.recv_multipart(), 1 << 26)
    assert reply.meta["code"] == "failed" and "stopping" in reply.meta["message"], reply.meta
    assert service.proc.wait(timeout=10) == 0
    # without waiting for the test it stopped (M11213's takes 2.4 s and more, half a second of it done)
    assert time.monotonic() - asked < 3.0
    def running(pid: int) -> bool:
        try:
            return Path(f"/proc/{pid}/stat").read_text().split()[2] != "Z"
        except OSError:
            return False

    deadline = time.monotonic() + 2  # the worker is killed; multiprocessing's resource tracker sees its pipe close
    while any(running(pid) for pid in workers) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(running(pid) for pid in workers), [Path(f"/proc/{pid}/cmdline").read_bytes() for pid in workers]
    hostile.close()


def test_a_clients_steps_behind_an_open_that_waits_for_its_groups_test_are_answered_after_it(tkeys, services):
    """A 512-bit key of a fresh group (tested in the worker process, not where it arrives): the plant side's first
    STEPs, sent right behind the OPEN, wait with it and are answered after it, in order (not refused as steps of
    a session that does not exist yet); the next session with the same group is opened at once (cached)."""
    from encmc_cli.crypto import secret

    sk = secret.generate(512)
    service = services("controller", tkeys["controller"])
    robot = Raw(service, tkeys)
    for attempt in range(2):
        sid = secrets.token_bytes(16)
        opening, _, xi = _open_message(sk, sid)
        robot.send(opening.frames())
        for step in (1, 2, 3):
            robot.send(Message(Kind.STEP, sid, step, body=xi).frames())
        replies = []
        for _ in range(4):
            assert robot.client.socket.poll(10000), "no reply"
            replies.append(decode(robot.client.socket.recv_multipart(), 1 << 26))
        assert [r.kind for r in replies] == [Kind.OPENED] + [Kind.PRODUCTS] * 3, [r.meta for r in replies]
        assert [r.step for r in replies[1:]] == [1, 2, 3]
    # the OPEN did wait for the worker (a 512-bit group is not tested where it arrives), once
    assert service.text().count("testing a fresh 512-bit group in the worker process") == 1, service.text()
    robot.close()


def test_open_takes_each_limit_at_its_edge_and_refuses_beyond_it(sk128, tkeys, services):
    """The largest Φ and ξ a session may have are taken; one more entry is refused; products whose bound reaches
    the plaintext space exactly (log2 q) are refused, a hair below it taken."""
    from encmc_cli.net.controller_service import MAX_ENTRIES, MAX_XI

    service = services("controller", tkeys["controller"])
    robot = Raw(service, tkeys)
    opening, _, _ = _open_message(sk128, secrets.token_bytes(16))
    w = width(sk128.public)
    largest = robot.ask(_resized(opening, MAX_ENTRIES, w))
    assert largest.kind == Kind.OPENED and largest.meta["entries"] == MAX_ENTRIES
    assert largest.step == 0  # the OPEN's own step: a session's steps start after it
    smallest = robot.ask(_resized(opening, 1, w))  # a Φ of one entry is a Φ
    assert smallest.kind == Kind.OPENED and smallest.meta["entries"] == 1
    beyond = robot.ask(_resized(opening, MAX_ENTRIES + 1, w))
    assert beyond.meta["code"] == "refused" and f"{MAX_ENTRIES + 1} entries" in beyond.meta["message"]
    meta = dict(opening.meta)
    widest = {**meta, "xi_entries": MAX_XI, "xi_gain": meta["xi_gain"] + [1.0] * (MAX_XI - 11),
              "xi_bits": meta["xi_bits"] + [0.0] * (MAX_XI - 11)}
    assert robot.ask(Message(Kind.OPEN, secrets.token_bytes(16), 0, widest, opening.body)).kind == Kind.OPENED
    wider = {**widest, "xi_entries": MAX_XI + 1, "xi_gain": widest["xi_gain"] + [1.0],
             "xi_bits": widest["xi_bits"] + [0.0]}
    reply = robot.ask(Message(Kind.OPEN, secrets.token_bytes(16), 0, wider, opening.body))
    assert reply.meta["code"] == "refused" and f"{MAX_XI + 1} ξ entries" in reply.meta["message"]
    log2_q = sk128.public.group.log2_q
    for phi_bits, opened in ((log2_q, False), (float(np.nextafter(log2_q, 0.0)), True)):
        edge = {**meta, "xi_bits": [0.0] * 11, "phi_bits": [phi_bits] * meta["entries"]}
        reply = robot.ask(Message(Kind.OPEN, secrets.token_bytes(16), 0, edge, opening.body))
        assert (reply.kind == Kind.OPENED) == opened, (phi_bits, reply.meta)
        if not opened:
            assert reply.meta["message"].startswith("the products would not fit the plaintext space")
    robot.close()


def test_a_service_made_in_python_has_the_command_lines_defaults():
    """ControllerService(server) and MemoryService(server, root) hold sessions as `encmc serve` does."""
    import inspect

    from encmc_cli.config import default
    from encmc_cli.net.controller_service import ControllerService
    from encmc_cli.net.memory_service import MemoryService

    for service in (ControllerService, MemoryService):
        assert inspect.signature(service).parameters["idle_timeout"].default == default("net.idle_timeout")
    cli = run_encmc("serve", "controller", "--help").stdout
    assert inspect.signature(ControllerService).parameters["max_sessions"].default == 64 and "64" in cli


def test_malformed_frames_get_an_error_and_the_service_carries_on(sk128, tkeys, services):
    service = services("controller", tkeys["controller"])
    robot = Raw(service, tkeys)
    sid = secrets.token_bytes(16)
    opening, _, xi = _open_message(sk128, sid)
    assert robot.ask(opening).kind == Kind.OPENED
    w = width(sk128.public)
    for name, frames, code, message in _mutations(opening, sid, xi, int(sk128.public.group.p), w):
        reply = robot.ask(frames)
        assert reply.kind == Kind.ERROR, name
        assert reply.meta["code"] == code and message in reply.meta["message"], (name, reply.meta)
    # random frames, by the thousand: every one answered with an ERROR, the session still works
    rng = np.random.default_rng(1)
    for _ in range(300):
        frames = [rng.bytes(int(rng.integers(0, 64))) for _ in range(int(rng.integers(1, 5)))]
        if rng.random() < 0.5 and len(frames) == 3:
            frames[0] = HEADER.pack(MAGIC, VERSION, int(rng.integers(0, 32)), 0, sid, int(rng.integers(0, 2**63)))
        assert robot.ask(frames).kind == Kind.ERROR
    assert robot.ask(Message(Kind.STEP, sid, 2**62, body=xi)).kind == Kind.PRODUCTS
    robot.close()
    assert service.proc.poll() is None and "Traceback" not in service.text()


def test_a_non_member_enc_phi_is_refused(sk128, tkeys, services):
    service = services("controller", tkeys["controller"])
    robot = Raw(service, tkeys)
    opening, _, _ = _open_message(sk128, secrets.token_bytes(16))
    p, w = int(sk128.public.group.p), width(sk128.public)
    c1 = int.from_bytes(opening.body[:w], "big")
    body = (p - c1).to_bytes(w, "big") + opening.body[w:]  # -c1: Legendre symbol -1 (p = 3 mod 4)
    reply = robot.ask(Message(Kind.OPEN, opening.session, 0, opening.meta, body))
    assert reply.kind == Kind.ERROR and reply.meta["code"] == "refused" and "subgroup" in reply.meta["message"]
    robot.close()


def test_sessions_are_bounded_and_expire(sk128, tkeys, services):
    service = services("controller", tkeys["controller"], "--max-sessions", "2", "--idle-timeout", "0.5")
    robot = Raw(service, tkeys)
    ids = [secrets.token_bytes(16) for _ in range(3)]
    openings = [_open_message(sk128, sid) for sid in ids]
    assert robot.ask(openings[0][0]).kind == Kind.OPENED
    assert robot.ask(openings[1][0]).kind == Kind.OPENED
    assert robot.ask(openings[2][0]).meta["code"] == "busy"
    time.sleep(1.5)
    assert robot.ask(Message(Kind.STEP, ids[0], 1, body=openings[0][2])).meta["code"] == "unknown-session"
    assert robot.ask(openings[2][0]).kind == Kind.OPENED  # room again
    assert service.text().count("expired") == 2
    robot.close()


def test_a_client_that_vanishes_mid_session_costs_the_service_nothing(sk128, tkeys, services, tmp_path, key128):
    service = services("controller", tkeys["controller"], "--idle-timeout", "0.5")
    robot = Raw(service, tkeys)
    sid = secrets.token_bytes(16)
    opening, _, xi = _open_message(sk128, sid)
    assert robot.ask(opening).kind == Kind.OPENED
    for step in range(1, 50):  # a slow client: asks, never reads the replies
        robot.send(Message(Kind.STEP, sid, step, body=xi).frames())
    robot.close()
    time.sleep(1.5)
    assert "expired" in service.text()
    proc = run_encmc("record", "--key", str(key128), "--duration", "0.2", "--out", str(tmp_path / "ok.h5"),
                     *_remote(service, tkeys))
    assert proc.returncode == 0, proc.stderr


# --- faults ---------------------------------------------------------------------------------------------------

def test_a_service_that_dies_stops_the_run_after_the_misses_and_stores_nothing(tmp_path, key128, tkeys, services):
    service = services("controller", tkeys["controller"])
    out = tmp_path / "gone.h5"
    import subprocess
    import sys

    exe = Path(sys.executable).with_name("encmc")
    proc = subprocess.Popen([str(exe), "record", "--key", str(key128), "--duration", "20", "--realtime",
                             "--out", str(out), "--max-misses", "25", *_remote(service, tkeys)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(3)
    service.stop(signal.SIGKILL)
    stdout, stderr = proc.communicate(timeout=60)
    done = type("P", (), {"returncode": proc.returncode, "stdout": stdout, "stderr": stderr})
    assert_one_line_error(done, "missed 25 consecutive periods", "zero current")
    assert not out.exists() and not list(tmp_path.glob("*.h5*"))


def test_the_run_survives_a_restart_of_the_service(tmp_path, key128, tkeys, services):
    service = services("controller", tkeys["controller"])  # restarted below on the port it was given
    out = tmp_path / "survived.h5"
    import subprocess
    import sys

    exe = Path(sys.executable).with_name("encmc")
    # a gentle motion: with zero current through the outage the leader swings freely on the operator's spring,
    # and a vigorous one leaves its declared bounds (a safe stop, by design; seen at 0.8 rad). Zero current, not
    # the default hold: an outage of a second or more is far past --max-misses' default, and a held current
    # then ramped down moves the arm further from the state the controller resumes with (its ė kicks: a safe
    # stop at |ω| > 50 rad/s was seen); a local fallback and a state taken up again after an outage are due
    proc = subprocess.Popen([str(exe), "record", "--key", str(key128), "--duration", "6", "--realtime", "--seed", "1",
                             "--set", "trajectory.amplitude=0.1", "--set", "faults.on_miss=zero", "--out", str(out),
                             "--max-misses", "1000", "--json",
                             *_remote(service, tkeys)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(2)
    service.restart()  # SIGTERM, then the same identity on the same port
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 0, stderr
    summary = json.loads(stdout)
    assert 0 < summary["controller_misses"] < 2 * summary["steps"] - 200  # both arms, and ~100 steps before
    assert summary["steps"] == 300
    assert run_encmc("inspect", str(out)).returncode == 0
    assert service.text().count("listening on") == 2
    assert service.text().count("closed by the client") == 2  # the sessions opened again after the restart


def test_each_session_ends_with_one_log_line_of_what_it_did(sk128, tkeys, services):
    """The operator's record of a session, written as it ends (closed, expired, or the service stopping): its
    id, the client's key, the key size, Enc(Φ)'s entries, the steps answered and the steps refused, and why."""
    service = services("controller", tkeys["controller"], "--max-sessions", "2", "--idle-timeout", "1")
    robot = Raw(service, tkeys)
    closed, expired, stopped = (secrets.token_bytes(16) for _ in range(3))
    opening, _, xi = _open_message(sk128, closed)
    assert robot.ask(opening).kind == Kind.OPENED
    assert robot.ask(Message(Kind.STEP, closed, 1, body=xi)).kind == Kind.PRODUCTS
    assert robot.ask(Message(Kind.STEP, closed, 2, body=xi)).kind == Kind.PRODUCTS
    assert robot.ask(Message(Kind.STEP, closed, 2, body=xi)).meta["code"] == "replayed"
    assert robot.ask(Message(Kind.STEP, closed, 3, body=xi[:-1])).meta["code"] == "malformed"
    assert robot.ask(Message(Kind.CLOSE, closed, 4)).kind == Kind.CLOSED
    assert robot.ask(_open_message(sk128, expired)[0]).kind == Kind.OPENED
    time.sleep(2.0)
    assert robot.ask(_open_message(sk128, stopped)[0]).kind == Kind.OPENED
    robot.close()
    assert service.stop() == 0
    client = load_public(zpub(tkeys["robot"])).decode()[:8]
    entries = opening.meta["entries"]
    lines = [line.removeprefix("encmc: ") for line in service.text().splitlines() if "session " in line]
    assert lines == [
        f"session {closed.hex()[:12]}: client {client}…, 128 bits, {entries} entries, 2 steps, 2 refused; closed by "
        "the client",
        f"session {expired.hex()[:12]}: client {client}…, 128 bits, {entries} entries, 0 steps, 0 refused; expired "
        "after 1 s idle",
        f"session {stopped.hex()[:12]}: client {client}…, 128 bits, {entries} entries, 0 steps, 0 refused; service "
        "stopped"], service.text()


def test_the_edges_of_an_open_and_of_the_first_step(sk128, tkeys, services):
    """What OPEN takes at its edges (one ξ entry; gains of 1, or of a millionth), what it refuses just past them
    (no entries; a negative gain), and a new session's first step: step 0 is not after the OPEN's step 0."""
    service = services("controller", tkeys["controller"])
    robot = Raw(service, tkeys)
    opening, _, xi = _open_message(sk128, secrets.token_bytes(16))
    meta, entries = opening.meta, opening.meta["entries"]
    one_xi = {**meta, "xi_entries": 1, "gather": [0] * entries, "xi_gain": meta["xi_gain"][:1],
              "xi_bits": meta["xi_bits"][:1]}
    taken = {"one ξ entry": one_xi, "gains of 1": {**meta, "phi_gain": [1.0] * entries, "xi_gain": [1.0] * 11},
             "gains of a millionth": {**meta, "phi_gain": [1e-6] * entries}}
    for what, changed in taken.items():
        reply = robot.ask(Message(Kind.OPEN, secrets.token_bytes(16), 0, changed, opening.body))
        assert reply.kind == Kind.OPENED, (what, reply.meta)
    for changed, code, message in (
            ({**meta, "entries": 0}, "refused", "0 entries and 11 ξ entries (at most 4096 and 256)"),
            ({**meta, "xi_entries": 0}, "refused", f"{entries} entries and 0 ξ entries"),
            ({**meta, "phi_gain": [-1.0] * entries}, "malformed",
             f"field 'phi_gain' is not a list of {entries} numbers in [0, 1e+300]")):
        reply = robot.ask(Message(Kind.OPEN, secrets.token_bytes(16), 0, changed, opening.body))
        assert reply.kind == Kind.ERROR and reply.meta["code"] == code and message in reply.meta["message"], (
            changed, reply.meta)
    sid = secrets.token_bytes(16)
    assert robot.ask(Message(Kind.OPEN, sid, 0, meta, opening.body)).kind == Kind.OPENED
    reply = robot.ask(Message(Kind.STEP, sid, 0, body=xi))
    assert reply.meta["code"] == "replayed" and "step 0 is not after step 0" in reply.meta["message"], reply.meta
    assert robot.ask(Message(Kind.STEP, sid, 1, body=xi)).kind == Kind.PRODUCTS
    robot.close()


#: An adversary's controller service: encmc's own, honest for its first steps and then replying to each step
#: with the products of six steps earlier (what a compromised host, or one replaying recorded traffic, sends).
STALE_SERVICE = """
import sys
from encmc_cli.roles import controller
honest = controller.ControllerSide.times
def times(self, joined):
    kept = self.__dict__.setdefault("kept", [])
    kept.append(honest(self, joined))
    return kept[-7] if len(kept) > 20 else kept[-1]
controller.ControllerSide.times = times
from encmc_cli.entry import main
sys.argv = ["encmc", *sys.argv[1:]]
main()
"""


def test_a_controller_service_that_replays_old_replies_is_named_in_the_safe_stop(tmp_path, key128, tkeys,
                                                                                 services):
    """Over real sockets: the plant side stops at the first stale reply, with one line that names the controller
    side as the cause (and --json says so), and nothing is stored."""
    launcher = tmp_path / "stale_service.py"
    launcher.write_text(STALE_SERVICE)
    service = services("controller", tkeys["controller"], "--allow", str(zpub(tkeys["robot"])),
                       command=[sys.executable, str(launcher)])
    common = ["--key", str(key128), "--scenario", "free", "--duration", "1", "--seed", "7"]
    proc = run_encmc("record", *common, "--out", str(tmp_path / "r.h5"), *_remote(service, tkeys))
    assert_one_line_error(proc, "safe stop at step 20", "not Enc(Φ) ⊗ Enc(ξ) of this step",
                          "controller side did not follow the protocol")
    assert not (tmp_path / "r.h5").exists()
    proc = run_encmc("record", *common, "--out", str(tmp_path / "r.h5"), "--json", *_remote(service, tkeys))
    stop = json.loads(proc.stdout)["safe_stop"]
    assert proc.returncode == 1 and stop["cause"] == "controller" and stop["step"] == 20
    assert not (tmp_path / "r.h5").exists()
