"""The memory as a network service: real `encmc serve memory` processes on 127.0.0.1, real CURVE, real HDF5.

A recording streamed to the memory is the archive a file recording is (its decryption is the same to the last
bit); scale runs on the memory; replay, inspect and export read from it; nothing half-written ever appears
under a name (a client that vanishes, a service killed mid-recording), nothing stored is lost, and malformed or
hostile messages are refused one by one while the service carries on.
"""

from __future__ import annotations

import json
import secrets
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import assert_one_line_error, run_encmc
import netkit
from netkit import LOOPBACK, kept, raw_client, zkey, zpub

from encmc_cli.crypto import elgamal, keyfiles
from encmc_cli.crypto.public import public_fields
from encmc_cli.memory.format import SignalSpec, width
from encmc_cli.net.protocol import VERSION, Kind, Message, decode
from encmc_cli.net.transport import load_public


#: the shared fixtures (pytest finds them by these names)
tkeys, services = netkit.tkeys, netkit.services


@pytest.fixture
def key128(tmp_path: Path, sk128) -> Path:  # noqa: ANN001
    keyfiles.save_key_pair(sk128, tmp_path / "k")
    return tmp_path / "k"


def _memory(tmp_path: Path, tkeys, services, idle: float):  # noqa: ANN001, ANN202
    root = tmp_path / "store"
    root.mkdir()
    service = services("memory", tkeys["memory"], "--root", str(root), "--allow", str(zpub(tkeys["robot"])),
                       "--idle-timeout", f"{idle:g}")
    service.root = root
    return service


@pytest.fixture
def memory(tmp_path: Path, tkeys, services):  # noqa: ANN001
    """A memory that drops an upload after 2 s without a block (so that a vanished client is seen quickly)."""
    return _memory(tmp_path, tkeys, services, 2)


@pytest.fixture
def patient_memory(tmp_path: Path, tkeys, services):  # noqa: ANN001
    """A memory that waits 20 s for an upload's first block: for recordings whose set-up (a remote controller
    side's sessions, on a loaded machine) can take longer than the 2 s of ``memory`` before their first 64 rows
    (1.3 s at 50 Hz); seen in two full CI runs, where the upload was dropped before it began."""
    return _memory(tmp_path, tkeys, services, 20)


def _mem(service, tkeys, who: str = "robot") -> list[str]:  # noqa: ANN001
    return ["--memory-key", str(zpub(tkeys["memory"])), "--identity", str(zkey(tkeys[who]))]


def _url(service, name: str = "") -> str:  # noqa: ANN001
    return f"encmc://127.0.0.1:{service.port}/{name}"


def _ok(proc) -> str:  # noqa: ANN001
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


def test_record_scale_replay_inspect_export_through_the_memory(tmp_path, key128, tkeys, memory):
    m = _mem(memory, tkeys)
    common = ["--key", str(key128), "--scenario", "contact", "--duration", "2", "--seed", "3"]
    rec = json.loads(_ok(run_encmc("record", *common, "--out", _url(memory, "lab"), "--json", *m)))
    assert rec["archive"] == _url(memory, "lab.h5") and (memory.root / "lab.h5").is_file()
    _ok(run_encmc("record", *common, "--out", str(tmp_path / "here.h5")))
    listing = json.loads(_ok(run_encmc("list", _url(memory).rstrip("/"), "--json", *m)))["archives"]
    assert [(e["name"], e["steps"], e["Ts"], e["complete"]) for e in listing] == [("lab.h5", 100, 0.02, True)]
    table = run_encmc("list", _url(memory).rstrip("/"), *m, env={"COLUMNS": "80"}).stdout  # whole at 80 columns
    assert "lab.h5" in table and "…" not in table and max(len(line) for line in table.splitlines()) <= 80
    # scale on the memory (keyless) and here: the same decrypted motion
    scaled = json.loads(_ok(run_encmc("scale", _url(memory, "lab"), "--alpha", "1,2", "--out",
                                      _url(memory, "lab2"), "--json", *m)))
    assert scaled["steps"] == 100 and scaled["archive"] == scaled["path"] == _url(memory, "lab2.h5")
    _ok(run_encmc("scale", str(tmp_path / "here.h5"), "--alpha", "1,2", "--out", str(tmp_path / "here2.h5")))
    _ok(run_encmc("export", _url(memory, "lab2"), "--key", str(key128), "--out", str(tmp_path / "m.csv"), *m))
    _ok(run_encmc("export", str(tmp_path / "here2.h5"), "--key", str(key128), "--out", str(tmp_path / "h.csv")))
    assert (tmp_path / "m.csv").read_text() == (tmp_path / "h.csv").read_text()
    remote = json.loads(_ok(run_encmc("replay", _url(memory, "lab2"), "--key", str(key128), "--json", *m)))
    local = json.loads(_ok(run_encmc("replay", str(tmp_path / "here2.h5"), "--key", str(key128), "--json")))
    assert remote["rms_reproduction_error"] == local["rms_reproduction_error"]
    assert remote["archive"] == _url(memory, "lab2.h5")
    report = json.loads(_ok(run_encmc("inspect", _url(memory, "lab2"), "--verify", "--json", *m)))
    assert [e["operation"] for e in report["provenance"]] == ["record", "scale"]
    # in place, on the memory
    _ok(run_encmc("scale", _url(memory, "lab2"), "--alpha", "0.5", "--in-place", *m))
    assert json.loads(_ok(run_encmc("inspect", _url(memory, "lab2"), "--json", *m)))["history"][-1][
        "operation"] == "scale"
    assert "Traceback" not in memory.text()


def test_nothing_stored_is_lost_and_names_stay_inside_the_root(tmp_path, key128, tkeys, memory):
    m = _mem(memory, tkeys)
    _ok(run_encmc("record", "--key", str(key128), "--duration", "0.4", "--out", _url(memory, "keep"), *m))
    before = (memory.root / "keep.h5").read_bytes()
    proc = run_encmc("record", "--key", str(key128), "--duration", "0.4", "--out", _url(memory, "keep"), *m)
    assert_one_line_error(proc, "already exists")
    assert "use --force or another name" in proc.stderr  # the memory marks the client's parameter, the CLI names it
    assert "«" not in memory.text()  # its own log names parameters as the API does, never as marked
    proc = run_encmc("scale", _url(memory, "keep"), "--alpha", "2", "--out", _url(memory, "keep"), *m)
    assert_one_line_error(proc, "source")
    for bad in ("../escape", ".hidden", "a/b", "", "x" * 200):
        proc = run_encmc("record", "--key", str(key128), "--duration", "0.2", "--out", _url(memory, bad), *m)
        assert_one_line_error(proc)
    proc = run_encmc("replay", _url(memory, "missing"), "--key", str(key128), *m)
    assert_one_line_error(proc, "not stored")
    proc = run_encmc("scale", _url(memory, "keep"), "--alpha", "2", "--out", str(tmp_path / "local.h5"), *m)
    assert_one_line_error(proc, "one side")
    assert (memory.root / "keep.h5").read_bytes() == before
    assert kept(memory.root) == ["keep.h5"]
    assert not (tmp_path / "escape.h5").exists() and not (tmp_path / "local.h5").exists()


def test_a_client_not_allowed_or_a_wrong_memory_key_is_one_line(tmp_path, key128, tkeys, memory):
    proc = run_encmc("record", "--key", str(key128), "--duration", "0.2", "--out", _url(memory, "x"),
                     *_mem(memory, tkeys, who="stranger"))
    assert_one_line_error(proc, "refused this client's transport key")
    proc = run_encmc("list", _url(memory).rstrip("/"), "--memory-key", str(zpub(tkeys["controller"])),
                     "--identity", str(zkey(tkeys["robot"])))
    assert_one_line_error(proc, "no authenticated connection", "--memory-key")
    proc = run_encmc("list", _url(memory).rstrip("/"))
    assert_one_line_error(proc, "--memory-key")
    assert not list(memory.root.iterdir())


def _recording(args: list[str]) -> subprocess.Popen:
    exe = Path(sys.executable).with_name("encmc")
    return subprocess.Popen([str(exe), "record", *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_rows(service, tkeys, timeout: float = 60, proc: subprocess.Popen | None = None) -> None:  # noqa: ANN001
    """Until the memory lists an upload with rows in it (so that a kill hits a half-written archive); a recording
    ``proc`` that ended before is a failure with what it said."""
    deadline = time.monotonic() + timeout
    while True:
        listing = json.loads(_ok(run_encmc("list", _url(service).rstrip("/"), "--json", *_mem(service, tkeys))))
        if any(not e["complete"] and e["steps"] for e in listing["archives"]):
            return
        if proc is not None and proc.poll() is not None:
            out, err = proc.communicate()
            raise AssertionError(f"the recording ended (rc {proc.returncode}) before any upload: {err[-2000:]}")
        assert time.monotonic() < deadline, f"no upload began; the memory said: {service.text()[-2000:]}"
        time.sleep(0.2)


def test_a_client_that_vanishes_mid_recording_leaves_nothing(tmp_path, key128, tkeys, memory):
    proc = _recording(["--key", str(key128), "--duration", "60", "--realtime", "--out", _url(memory, "gone"),
                       *_mem(memory, tkeys)])
    _wait_for_rows(memory, tkeys)
    proc.kill()
    proc.wait()
    deadline = time.monotonic() + 20
    while "nothing stored" not in memory.text():
        assert time.monotonic() < deadline, memory.text()
        time.sleep(0.1)
    assert not list(memory.root.iterdir())  # no archive, and no temporary file either
    assert memory.proc.poll() is None


def test_a_memory_killed_mid_recording_publishes_nothing_and_sweeps_at_restart(tmp_path, key128, tkeys, memory):
    proc = _recording(["--key", str(key128), "--duration", "60", "--realtime", "--out", _url(memory, "cut"),
                       "--max-misses", "3", *_mem(memory, tkeys)])
    _wait_for_rows(memory, tkeys)
    memory.stop(signal.SIGKILL)
    assert not (memory.root / "cut.h5").exists() and list(memory.root.glob(".*.tmp"))
    out, err = proc.communicate(timeout=120)
    done = type("P", (), {"returncode": proc.returncode, "stdout": out, "stderr": err})
    assert_one_line_error(done, "memory")
    memory.start()
    assert "removed 1 unfinished" in memory.text()
    assert not list(memory.root.iterdir())


def test_a_memory_stopped_mid_recording_tells_its_client_at_once(tmp_path, key128, tkeys, memory):
    proc = _recording(["--key", str(key128), "--duration", "60", "--realtime", "--out", _url(memory, "told"),
                       *_mem(memory, tkeys)])
    _wait_for_rows(memory, tkeys)
    assert memory.stop(signal.SIGTERM) == 0
    stopped = time.monotonic()
    out, err = proc.communicate(timeout=60)
    done = type("P", (), {"returncode": proc.returncode, "stdout": out, "stderr": err})
    assert_one_line_error(done, "stopping", "not stored")
    assert time.monotonic() - stopped < 3  # not the connection timeout: the memory said so
    assert not list(memory.root.iterdir())


def test_a_stopped_memory_stops_cleanly(tkeys, memory):
    assert memory.stop(signal.SIGTERM) == 0
    assert memory.text().rstrip().endswith("stopped (SIGTERM)") and "Traceback" not in memory.text()


# --- the protocol, spoken by hand ---------------------------------------------------------------------------

def _put(sk, name: str = "raw") -> Message:  # noqa: ANN001
    specs = [SignalSpec("theta", 0, "rad", "", 1e6, 3.2, 21.7), SignalSpec("tau_ext", 1, "N m", "", 1e6, 2.0, 21.0)]
    import dataclasses

    return Message(Kind.PUT, secrets.token_bytes(16), 0, {
        "name": name, "force": False, "public_key": public_fields(sk.public),
        "session": {"scenario": "free", "Ts": 0.02, "gain_phi": 1e6, "phi_magnitude_bits": 25.6},
        "signals": [dataclasses.asdict(s) for s in specs], "history": [{"operation": "record"}]})


def _rows(sk, count: int) -> bytes:  # noqa: ANN001
    enc = elgamal.encrypt(sk.public, np.linspace(-1, 1, 2 * count), 1e6, bound=3.2)
    return enc.rows(width(sk.public)).tobytes()


def _ask(client, msg: Message | list[bytes]) -> Message:  # noqa: ANN001
    client.socket.send_multipart(msg.frames() if isinstance(msg, Message) else msg)
    assert client.socket.poll(10000), "no reply"
    return decode(client.socket.recv_multipart(), 1 << 26)


def test_hostile_uploads_are_refused_and_store_nothing(sk128, tkeys, memory):
    client = raw_client(memory.address, tkeys["memory"], tkeys["robot"])
    client.wait_connected(10, "--memory-key")
    w = width(sk128.public)
    p = int(sk128.public.group.p)
    base = _put(sk128)
    variants = {
        "name traversal": {"name": "../x"}, "name absolute": {"name": "/etc/x"}, "no force": {"force": None},
        "bad key": {"public_key": {"group": "fresh", "p": "0x17"}}, "signals": {"signals": [{"name": "x"}]},
        "session nested": {"session": {"a": {"b": 1}}}, "history": {"history": "record"},
        "too many signals": {"signals": [dict(base.meta["signals"][0], name=f"s{n}") for n in range(20)]},
        "gain beyond a float": {"signals": [dict(base.meta["signals"][0], gain=10**400), base.meta["signals"][1]]},
        "index a bool": {"signals": [dict(base.meta["signals"][0], index=True), base.meta["signals"][1]]},
        "huge p": {"public_key": {**base.meta["public_key"], "group": "fresh", "p": "0x" + "f" * 5000}},
        "name with a newline": {"name": "abc\n"}, "name a list": {"name": ["a"]},
        "session value a list": {"session": {"Ts": [1]}}, "session int beyond a float": {"session": {"x": 10**400}},
    }
    for what, change in variants.items():
        reply = _ask(client, Message(Kind.PUT, secrets.token_bytes(16), 0, {**base.meta, **change}))
        assert reply.kind == Kind.ERROR, what
    # a good PUT, then blocks that break the rules: each abandons the upload
    for what, frames in (
        ("wrong size", lambda sid: Message(Kind.ROWS, sid, 1, {"rows": 4}, _rows(sk128, 4)[:-1])),
        ("out of order", lambda sid: Message(Kind.ROWS, sid, 2, {"rows": 4}, _rows(sk128, 4))),
        ("rows missing", lambda sid: Message(Kind.ROWS, sid, 1, {}, _rows(sk128, 4))),
        ("rows a bool", lambda sid: Message(Kind.ROWS, sid, 1, {"rows": True}, _rows(sk128, 1))),
        ("commit short", lambda sid: Message(Kind.COMMIT, sid, 1, {"rows": 5})),
    ):
        put = _put(sk128, "victim")
        assert _ask(client, put).kind == Kind.ACK, what
        assert _ask(client, frames(put.session)).kind == Kind.ERROR, what
        # the upload is gone: nothing more can be added to it
        assert _ask(client, Message(Kind.COMMIT, put.session, 2, {"rows": 0})).meta["code"] == "unknown-session"
    # blocks whose ciphertexts are not of the subgroup: the writer's check refuses them, and the COMMIT says so
    for what, body in (
        ("non-member", (p - int.from_bytes(_rows(sk128, 4)[:w], "big")).to_bytes(w, "big") + _rows(sk128, 4)[w:]),
        ("component p", p.to_bytes(w, "big") + _rows(sk128, 4)[w:]),
        ("component 0", bytes(w) + _rows(sk128, 4)[w:]),
    ):
        put = _put(sk128, "victim")
        assert _ask(client, put).kind == Kind.ACK, what
        assert _ask(client, Message(Kind.ROWS, put.session, 1, {"rows": 4}, body)).kind == Kind.ACK, what
        reply = _ask(client, Message(Kind.COMMIT, put.session, 2, {"rows": 4}))
        assert reply.kind == Kind.ERROR and "subgroup" in reply.meta["message"], (what, reply.meta)
    # another client cannot write into someone's upload
    put = _put(sk128, "mine")
    assert _ask(client, put).kind == Kind.ACK
    other = raw_client(memory.address, tkeys["memory"], tkeys["robot"])  # a new connection, the same key
    other.wait_connected(10, "--memory-key")
    assert _ask(other, Message(Kind.ROWS, put.session, 1, {"rows": 4}, _rows(sk128, 4))).kind == Kind.ACK
    assert _ask(client, Message(Kind.ABORT, put.session, 2)).kind == Kind.ACK
    rng = np.random.default_rng(2)
    for _ in range(200):
        frames = [rng.bytes(int(rng.integers(0, 48))) for _ in range(int(rng.integers(1, 5)))]
        assert _ask(client, frames).kind == Kind.ERROR
    client.close(), other.close()
    time.sleep(0.5)
    assert not list(memory.root.iterdir())
    assert memory.proc.poll() is None and "Traceback" not in memory.text()


def test_symlinks_in_the_root_are_not_archives(sk128, tkeys, memory, tmp_path, key128):
    m = _mem(memory, tkeys)
    outside = tmp_path / "outside.h5"
    _ok(run_encmc("record", "--key", str(key128), "--duration", "0.2", "--out", str(outside)))
    before = outside.read_bytes()
    (memory.root / "link.h5").symlink_to(outside)
    (memory.root / "dangling.h5").symlink_to(tmp_path / "nothing.h5")
    listing = json.loads(_ok(run_encmc("list", _url(memory).rstrip("/"), "--json", *m)))["archives"]
    assert listing == []
    for args in (["scale", _url(memory, "link"), "--alpha", "2", "--in-place"],
                 ["scale", _url(memory, "link"), "--alpha", "2", "--out", _url(memory, "copy")],
                 ["inspect", _url(memory, "link")]):
        assert_one_line_error(run_encmc(*args, *m), "not stored")
    assert outside.read_bytes() == before and not (memory.root / "copy.h5").exists()
    assert memory.proc.poll() is None


def test_uploads_at_once_are_bounded(sk128, tmp_path, tkeys, services):
    """Five client keys open four uploads each: the memory takes 16 at once, and says it is busy to the rest."""
    from encmc_cli.net.memory_service import MAX_UPLOADS, MAX_UPLOADS_PER_CLIENT
    from encmc_cli.net.transport import generate_transport_keys

    keys = []
    for n in range(5):
        generate_transport_keys(tmp_path / f"client{n}")
        keys.append(tmp_path / f"client{n}")
    root = tmp_path / "store"
    root.mkdir()
    memory = services("memory", tkeys["memory"], "--root", str(root),
                      *[a for key in keys for a in ("--allow", str(zpub(key)))])
    replies = []
    for n, key in enumerate(keys):
        client = raw_client(memory.address, tkeys["memory"], key)
        client.wait_connected(10, "--memory-key")
        replies += [_ask(client, _put(sk128, f"many{n}-{k}")) for k in range(MAX_UPLOADS_PER_CLIENT)]
    assert [r.kind for r in replies[:MAX_UPLOADS]] == [Kind.ACK] * MAX_UPLOADS
    assert all(r.kind == Kind.ERROR and r.meta["code"] == "busy" and f"receiving {MAX_UPLOADS} recordings"
               in r.meta["message"] for r in replies[MAX_UPLOADS:])


def test_sigterm_during_an_upload_stops_the_memory_and_stores_nothing(sk128, tkeys, memory):
    client = raw_client(memory.address, tkeys["memory"], tkeys["robot"])
    client.wait_connected(10, "--memory-key")
    put = _put(sk128, "midway")
    assert _ask(client, put).kind == Kind.ACK
    assert _ask(client, Message(Kind.ROWS, put.session, 1, {"rows": 4}, _rows(sk128, 4))).kind == Kind.ACK
    started = time.monotonic()
    assert memory.stop(signal.SIGTERM) == 0
    assert time.monotonic() - started < 10
    client.close()
    assert "stopped (SIGTERM)" in memory.text() and "nothing stored" in memory.text()
    assert "Traceback" not in memory.text()
    assert not list(memory.root.iterdir())


def test_a_complete_upload_by_hand_is_a_valid_archive(sk128, tkeys, memory, tmp_path):
    client = raw_client(memory.address, tkeys["memory"], tkeys["robot"])
    client.wait_connected(10, "--memory-key")
    put = _put(sk128, "byhand")
    assert _ask(client, put).kind == Kind.ACK
    body = _rows(sk128, 8)  # (2 signals x 8 rows) in signal order
    assert _ask(client, Message(Kind.ROWS, put.session, 1, {"rows": 8}, body)).kind == Kind.ACK
    stored = _ask(client, Message(Kind.COMMIT, put.session, 2, {"rows": 8}))
    assert stored.kind == Kind.STORED and stored.meta["steps"] == 8
    client.close()
    assert run_encmc("inspect", str(memory.root / "byhand.h5")).returncode == 0


def test_a_recording_to_the_memory_that_loses_its_controller_stores_nothing(tmp_path, key128, tkeys,
                                                                           patient_memory, services):
    memory = patient_memory
    controller = services("controller", tkeys["controller"])
    proc = _recording(["--key", str(key128), "--duration", "60", "--realtime", "--out", _url(memory, "both"),
                       "--max-misses", "25", "--controller", controller.address, "--controller-key",
                       str(zpub(tkeys["controller"])), *_mem(memory, tkeys)])
    _wait_for_rows(memory, tkeys, proc=proc)
    controller.stop(signal.SIGKILL)
    out, err = proc.communicate(timeout=120)
    done = type("P", (), {"returncode": proc.returncode, "stdout": out, "stderr": err})
    assert_one_line_error(done, "missed 25 consecutive periods")
    deadline = time.monotonic() + 10
    while "abandoned by the client" not in memory.text():
        assert time.monotonic() < deadline, memory.text()
        time.sleep(0.1)
    assert not list(memory.root.iterdir())


def test_ctrl_c_during_a_recording_to_the_memory_stores_nothing(tmp_path, key128, tkeys, memory):
    proc = _recording(["--key", str(key128), "--duration", "60", "--realtime", "--out", _url(memory, "stopped"),
                       *_mem(memory, tkeys)])
    _wait_for_rows(memory, tkeys)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "Traceback" not in err, err
    deadline = time.monotonic() + 10
    while "abandoned by the client" not in memory.text():
        assert time.monotonic() < deadline, memory.text()
        time.sleep(0.1)
    assert not list(memory.root.iterdir())


def test_an_upload_describes_one_term_and_older_clients_need_not_say_so() -> None:
    import dataclasses

    from encmc_cli.net.memory_service import _spec
    from encmc_cli.net.protocol import ProtocolError

    spec = SignalSpec("theta", 0, "rad", "", 1e6, 3.2, 21.7)
    described = dataclasses.asdict(spec)
    assert _spec(described) == spec
    older = {k: v for k, v in described.items() if k != "terms"}  # an encmc 0.2 client's PUT
    assert _spec(older) == spec
    for terms in (2, 0, True, "1"):
        with pytest.raises(ProtocolError, match="one term"):
            _spec({**described, "terms": terms})


def test_edits_in_time_on_a_memory_address_are_refused_by_name(tmp_path) -> None:
    """retime, cut and concat of an encmc:// address said "archive encmc:/HOST... does not exist" (the command
    line had made a file path of it, with one slash less); the protocol has no message for these edits."""
    address = f"encmc://{LOOPBACK}:9/a"
    for args in (["retime", address, "--factor", "2", "--out", "r.h5"], ["cut", address, "--out", "c.h5"],
                 ["concat", address, address, "--out", "j.h5"], ["cut", "a.h5", "--out", address]):
        proc = run_encmc(*args, cwd=tmp_path)
        assert_one_line_error(proc, f"on a memory service is not supported by protocol version {VERSION}")
    assert not list(tmp_path.iterdir())


def test_a_refusal_of_a_fetched_archive_names_its_address_not_the_temporary_copy(tmp_path, key128, tkeys, memory):
    """A probe: `inspect` and `replay` of encmc://.../m2 with --trust named /tmp/encmc-fetch-XXXX/m2.h5, a folder
    that is gone when the user reads the line."""
    import warnings

    from encmc_cli import api
    from encmc_cli.errors import EncmcError, WeakKeyWarning
    from encmc_cli.memory.provenance import generate_signing_key

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", WeakKeyWarning)
        api.record(key128.with_suffix(".key"), api.build_scenario('free', duration=0.2), out=memory.root / "m2.h5")  # stored, never signed
        _, pub = generate_signing_key(tmp_path / "alice", force=False)
        remote = api.Remote(memory_key=zpub(tkeys["memory"]), identity=zkey(tkeys["robot"]))
        _, failure = api.inspect(_url(memory, "m2"), trust=[pub], remote=remote)
        with pytest.raises(EncmcError) as caught:
            api.replay(_url(memory, "m2"), key128.with_suffix(".key"), trust=[pub], remote=remote)
    for what in (failure.what, caught.value.what):
        assert _url(memory, "m2.h5") in what and "encmc-fetch" not in what, what


def test_a_listing_shows_a_peers_text_escaped_never_raw_nor_as_markup(tmp_path, tkeys, memory):
    """File names in the memory's folder (which no encmc client could have stored) carrying an escape sequence,
    a bell and rich markup: `list` shows them as text, escaped; the terminal never receives them raw."""
    (memory.root / "evil\x1b]0;PWNED\x07.h5").write_bytes(b"not an archive")
    (memory.root / "[bold green]verified.h5").write_bytes(b"not an archive")
    proc = run_encmc("list", _url(memory).rstrip("/"), *_mem(memory, tkeys), env={"COLUMNS": "300"})
    assert proc.returncode == 0, proc.stderr
    assert "\x1b" not in proc.stdout and "\x07" not in proc.stdout, repr(proc.stdout)
    assert "evil\\x1b]0;PWNED\\x07.h5" in proc.stdout and "[bold green]verified.h5" in proc.stdout, proc.stdout


def _hostile_key(sk, p: int) -> dict:  # noqa: ANN001
    """``sk``'s public key fields claiming a fresh group of prime ``p`` (the fingerprint is never reached)."""
    return {**public_fields(sk.public), "group": "fresh", "p": hex(p), "q": hex((p - 1) // 2),
            "bits": p.bit_length()}


def test_a_hostile_prime_is_refused_at_once_and_other_clients_are_answered_meanwhile(sk128, tkeys, memory):
    """PUTs carrying p = 2^11213 - 1 (a Mersenne prime: 4.8 s of Miller-Rabin a message in encmc 0.4) and a
    1024-bit composite arrive in a stream; another client's LISTs are each answered well within their deadline."""
    import threading

    hostile = raw_client(memory.address, tkeys["memory"], tkeys["robot"])
    hostile.wait_connected(10, "--memory-key")
    honest = raw_client(memory.address, tkeys["memory"], tkeys["robot"])
    honest.wait_connected(10, "--memory-key")
    mersenne = (1 << 11213) - 1
    composite = 3 * ((1 << 1022) + 1)  # odd, 1024 bits
    assert composite.bit_length() == 1024
    replies: list[Message] = []

    def flood() -> None:
        for n in range(12):
            put = _put(sk128, f"h{n}")
            put.meta["public_key"] = _hostile_key(sk128, mersenne if n % 2 == 0 else composite)
            replies.append(_ask(hostile, put))

    thread = threading.Thread(target=flood)
    started = time.monotonic()
    thread.start()
    waits = []
    while thread.is_alive() and time.monotonic() - started < 30:
        asked = time.monotonic()
        assert _ask(honest, Message(Kind.LIST, secrets.token_bytes(16))).kind == Kind.LISTING
        waits.append(time.monotonic() - asked)
    thread.join(30)
    assert len(replies) == 12 and all(r.kind == Kind.ERROR and r.meta["code"] == "refused" for r in replies)
    assert "fresh 11213-bit group" in replies[0].meta["message"] and "--max-fresh-bits" in replies[0].meta["message"]
    assert "not a prime" in replies[1].meta["message"]
    assert waits and max(waits) < 1.0, waits  # net.memory_timeout is 5 s
    assert time.monotonic() - started < 10
    assert not list(memory.root.glob("h*.h5"))


def _replies(client, count: int, within: float) -> list[tuple[Message, float]]:  # noqa: ANN001
    """The next ``count`` replies on ``client``'s socket, each with the seconds it took from now."""
    out, started = [], time.monotonic()
    while len(out) < count and client.socket.poll(max(1, int((started + within - time.monotonic()) * 1000))):
        out.append((decode(client.socket.recv_multipart(), 1 << 26), time.monotonic() - started))
    return out


def test_a_large_fresh_prime_is_tested_off_the_answering_thread_while_other_clients_are_answered(
        tmp_path, sk128, tkeys, services):
    """A memory started to accept fresh groups of up to 16384 bits: PUTs carrying p = 2^11213 - 1 (seconds of
    Miller-Rabin; prime, but (p-1)/2 is not) and 2048-bit composites wait for their verdict while another
    client's LISTs are each answered at once; a fifth prime under test is refused as busy, at once; the verdicts
    come, and the next PUT with the same p is refused from the cache, at once."""
    root = tmp_path / "store"
    root.mkdir()
    memory = services("memory", tkeys["memory"], "--root", str(root), "--max-fresh-bits", "16384")
    hostile = [raw_client(memory.address, tkeys["memory"], None) for _ in range(5)]  # 5 client keys (one prime each)
    honest = raw_client(memory.address, tkeys["memory"], tkeys["robot"])
    for client in (*hostile, honest):
        client.wait_connected(10, "--memory-key")
    mersenne = (1 << 11213) - 1
    composites = [3 * ((1 << 2046) + 2 * k + 1) for k in range(4)]  # odd, 2048 bits, each its own p
    assert all(c.bit_length() == 2048 for c in composites)

    def put(client, p: int, n: int) -> None:  # noqa: ANN001
        msg = _put(sk128, f"h{n}")
        msg.meta["public_key"] = _hostile_key(sk128, p)
        client.socket.send_multipart(msg.frames())

    for n in range(3):
        put(hostile[0], mersenne, n)  # one connection's three PUTs wait for one test
    for n, p in enumerate(composites[:3]):
        put(hostile[1 + n], p, 3 + n)  # queued behind it in the worker
    parked = time.monotonic() + 10  # the four parked (the service logs each prime it starts), then the fifth
    while memory.text().count("testing a fresh") < 4 and time.monotonic() < parked:
        time.sleep(0.05)
    put(hostile[4], composites[3], 6)  # a fifth prime while four are under test or queued for it
    busy = _replies(hostile[4], 1, 2.0)
    assert busy and busy[0][0].meta["code"] == "busy" and "verifying 4 other fresh groups" in \
        busy[0][0].meta["message"], busy
    waits = []
    started = time.monotonic()
    while not hostile[0].socket.poll(0) and time.monotonic() - started < 30:
        asked = time.monotonic()
        assert _ask(honest, Message(Kind.LIST, secrets.token_bytes(16))).kind == Kind.LISTING
        waits.append(time.monotonic() - asked)
    assert len(waits) > 10 and max(waits) < 1.0, waits  # while the test ran: net.memory_timeout is 5 s
    verdicts = _replies(hostile[0], 3, 30) + [r for client in hostile[1:4] for r in _replies(client, 1, 30)]
    assert len(verdicts) == 6, verdicts
    assert all(reply.meta["code"] == "refused" for reply, _ in verdicts)
    assert all("not a safe prime" in reply.meta["message"] for reply, _ in verdicts[:3])
    assert all("not a prime" in reply.meta["message"] for reply, _ in verdicts[3:])
    put(hostile[4], mersenne, 7)
    again = _replies(hostile[4], 1, 5)
    assert again and "not a safe prime" in again[0][0].meta["message"] and again[0][1] < 0.5, again
    assert memory.text().count("testing a fresh 11213-bit group in the worker process") == 1  # once, then cached
    assert not list(root.glob("h*.h5"))


def test_an_archive_belongs_to_the_key_that_stored_it(tmp_path, key128, tkeys, services):
    """Two client keys and an admin: neither client may replace or scale in place the other's archive (nor one
    the memory did not store); each may read it and scale it into a new name, which is then theirs; the admin
    may replace any. The listing says whose each is; the record survives a restart."""
    root = tmp_path / "store"
    root.mkdir()
    allow = [a for who in ("robot", "stranger", "controller") for a in ("--allow", str(zpub(tkeys[who])))]
    memory = services("memory", tkeys["memory"], "--root", str(root), *allow, "--admin", str(zpub(tkeys["controller"])))
    alice, bob, admin = (_mem(memory, tkeys, who) for who in ("robot", "stranger", "controller"))
    record = ["record", "--key", str(key128), "--duration", "0.2"]
    _ok(run_encmc(*record, "--out", _url(memory, "alices"), *alice))
    shutil.copy(root / "alices.h5", root / "by-hand.h5")  # put there by the operator: the admins'
    for name in ("alices", "by-hand"):
        assert_one_line_error(run_encmc("scale", _url(memory, name), "--alpha", "2", "--in-place", *bob),
                              f"{name}.h5 belongs to", "only its owner or an --admin key")
        assert_one_line_error(run_encmc(*record, "--out", _url(memory, name), "--force", *bob), f"{name}.h5 belongs to")
    assert_one_line_error(run_encmc("scale", _url(memory, "alices"), "--alpha", "2", "--out", _url(memory, "by-hand"),
                                    "--force", *alice), "by-hand.h5 belongs to the memory's admins")
    _ok(run_encmc("export", _url(memory, "alices"), "--key", str(key128), "--out", str(tmp_path / "m.csv"), *bob))
    _ok(run_encmc("scale", _url(memory, "alices"), "--alpha", "2", "--out", _url(memory, "bobs"), *bob))
    _ok(run_encmc("scale", _url(memory, "bobs"), "--alpha", "0.5", "--in-place", *bob))
    _ok(run_encmc("scale", _url(memory, "alices"), "--alpha", "2", "--in-place", *alice))
    _ok(run_encmc("scale", _url(memory, "by-hand"), "--alpha", "2", "--in-place", *admin))
    _ok(run_encmc(*record, "--out", _url(memory, "bobs"), "--force", *admin))
    listing = {e["name"]: e["owner"] for e in json.loads(_ok(run_encmc("list", _url(memory).rstrip("/"), "--json",
                                                                        *alice)))["archives"]}
    key_of = {who: load_public(zpub(tkeys[who])).decode() for who in ("robot", "stranger")}
    assert listing == {"alices.h5": key_of["robot"], "bobs.h5": key_of["stranger"], "by-hand.h5": ""}
    table = run_encmc("list", _url(memory).rstrip("/"), *alice, env={"COLUMNS": "80"}).stdout
    assert key_of["stranger"][:10] in table and "admins" in table
    assert memory.stop() == 0
    again = services("memory", tkeys["memory"], "--root", str(root), *allow)
    assert_one_line_error(run_encmc("scale", _url(again, "alices"), "--alpha", "2", "--in-place",
                                    *_mem(again, tkeys, "stranger")), "alices.h5 belongs to another client")


def test_one_client_cannot_hold_every_upload(sk128, tkeys, memory):
    """A client that opens uploads and sends nothing holds at most MAX_UPLOADS_PER_CLIENT of them (of the memory's
    MAX_UPLOADS: the rest stay for the other clients' recordings)."""
    from encmc_cli.net.memory_service import MAX_UPLOADS_PER_CLIENT

    idle = raw_client(memory.address, tkeys["memory"], tkeys["robot"])
    idle.wait_connected(10, "--memory-key")
    replies = [_ask(idle, _put(sk128, f"idle{n}")) for n in range(MAX_UPLOADS_PER_CLIENT + 1)]
    assert [r.kind for r in replies[:-1]] == [Kind.ACK] * MAX_UPLOADS_PER_CLIENT == [Kind.ACK] * 4  # PROTOCOL.md
    assert all(r.meta["window"] == 8 for r in replies[:-1])  # the blocks a client may send ahead (PROTOCOL.md)
    assert replies[-1].kind == Kind.ERROR and replies[-1].meta["code"] == "busy"
    assert "this client is already sending 4 recordings" in replies[-1].meta["message"]
    assert f"already sending {MAX_UPLOADS_PER_CLIENT} recordings" in replies[-1].meta["message"]
