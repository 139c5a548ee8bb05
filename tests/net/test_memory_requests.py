"""Each refusal of the memory service, by its error code and what it says, and the service serving on after it.

The requests are spoken by hand (PROTOCOL.md) to a real ``encmc serve memory`` on 127.0.0.1: a second upload
under an open upload's id or name, a block after the writer failed, a GET of another version of a file or past
its end, SCALE requests that name their source as output, an existing name, a name being written, more jobs than
the memory runs, an α the memory cannot read; a LIST with a damaged file in the store. And what is just inside a rule is
taken (a PUT at each signal rule's edge, a scaling by 0.5), and every ACK names the step it answers.
"""

from __future__ import annotations

import json
import re
import secrets
import shutil
import signal
import time
from pathlib import Path

import netkit
import numpy as np
import pytest
from conftest import assert_one_line_error, run_encmc
from netkit import kept, raw_client, zkey, zpub

from encmc_cli.loops.recording import record_session
from encmc_cli.memory.edits import encrypt_alpha, stored_signals
from encmc_cli.memory.format import width
from encmc_cli.memory.reader import open_archive
from encmc_cli.net.memory_client import scale_message
from encmc_cli.net.memory_service import MAX_JOBS, MAX_PIECE, _file_version, _json_safe, archive_name
from encmc_cli.net.owners import RECORD
from encmc_cli.net.protocol import Kind, Message, ProtocolError, decode
from encmc_cli.net.transport import load_public
from encmc_cli.roles.plant import decrypt_scalings
from encmc_cli.sim.scenarios import get_scenario

from test_memory_service import _ask, _memory, _put, _rows

tkeys, services = netkit.tkeys, netkit.services


@pytest.fixture
def memory(tmp_path, tkeys, services):  # noqa: ANN001, ANN201
    return _memory(tmp_path, tkeys, services, 20)


@pytest.fixture
def client(memory, tkeys):  # noqa: ANN001, ANN201
    raw = raw_client(memory.address, tkeys["memory"], tkeys["robot"])
    raw.wait_connected(10, "--memory-key")
    yield raw
    raw.close()


@pytest.fixture(scope="module")
def stored(tmp_path_factory, sk128):  # noqa: ANN001, ANN201
    """A recording long enough that a scaling of it on the memory takes a while (half a second here), against the
    microseconds a request takes to arrive."""
    path = tmp_path_factory.mktemp("stored") / "long.h5"
    record_session(get_scenario("contact").override({"duration": 150.0}), sk128, path)
    return path


def _refused(reply: Message, code: str, message: str) -> None:
    assert reply.kind == Kind.ERROR, reply.meta
    assert reply.meta["code"] == code and message in reply.meta["message"], reply.meta


@pytest.fixture(scope="module")
def alpha(stored):  # noqa: ANN001, ANN201
    """Enc(2, 2) under the stored recording's key, as a client makes it."""
    with open_archive(stored, content=False) as archive:
        return encrypt_alpha(archive.public_key, stored_signals(archive), (2.0, 2.0))


def _scale(alpha, source: str, out: str | None = None, force: bool = False) -> Message:  # noqa: ANN001
    return scale_message(source, alpha, out, False, force)


def test_an_upload_id_or_name_already_open_is_refused_and_the_first_upload_goes_on(sk128, memory, client,
                                                                                   tkeys) -> None:
    put = _put(sk128, "first")
    assert _ask(client, put).kind == Kind.ACK
    _refused(_ask(client, put), "exists", "an upload with this id is open")
    _refused(_ask(client, _put(sk128, "first")), "busy", "first.h5 is being written")
    _refused(_ask(client, _put(sk128, "picture.PNG")), "refused", "picture.PNG")  # named like another format
    assert _ask(client, Message(Kind.ROWS, put.session, 1, {"rows": 4}, _rows(sk128, 4))).kind == Kind.ACK
    stored = _ask(client, Message(Kind.COMMIT, put.session, 2, {"rows": 4}))
    assert stored.kind == Kind.STORED and stored.meta["name"] == "first.h5" and stored.meta["steps"] == 4
    assert kept(memory.root) == ["first.h5"]
    # the log names the client by the first 8 characters of its public key (enough to tell clients apart; the
    # key itself is in the client's .zpub)
    stored_line = f"put first.h5: 4 steps stored, client {load_public(zpub(tkeys['robot']))[:8].decode()}…\n"
    assert stored_line in memory.text(), memory.text()


def test_a_block_after_the_writer_refused_one_says_why_and_abandons_the_upload(sk128, memory, client) -> None:
    """A block of non-members passes the loop (which reads headers only) and fails in the writer thread: the
    next block hears why, and the upload is gone."""
    p, w = int(sk128.public.group.p), width(sk128.public)
    put = _put(sk128, "poisoned")
    assert _ask(client, put).kind == Kind.ACK
    good = _rows(sk128, 4)
    at = (1 * 4 + 2) * 2 * w  # signal 1 (tau_ext), row 2 of the block's 4: its c1 replaced by p - c1 (not in G)
    poisoned = good[:at] + (p - int.from_bytes(good[at:at + w], "big")).to_bytes(w, "big") + good[at + w:]
    assert _ask(client, Message(Kind.ROWS, put.session, 1, {"rows": 4}, poisoned)).kind == Kind.ACK
    for step in range(2, 40):  # the writer checks the block in its own thread: the blocks after are taken
        reply = _ask(client, Message(Kind.ROWS, put.session, step, {"rows": 4}, good))  # until it has
        if reply.kind == Kind.ERROR:
            break
        time.sleep(0.25)
    _refused(reply, "failed", "the memory could not write poisoned.h5: row 2 of signal 'tau_ext' in block 1 is not "
             "a ciphertext of the key's subgroup; the upload is abandoned, nothing is stored")
    _refused(_ask(client, Message(Kind.COMMIT, put.session, step + 1, {"rows": 4 * step})), "unknown-session",
             "no such upload")
    assert list(memory.root.iterdir()) == []


def test_a_name_taken_during_an_upload_fails_its_commit_and_keeps_what_took_it(sk128, memory, client) -> None:
    """A file put under the upload's name meanwhile (by anything but the memory) is not overwritten: the commit
    fails with the writer's error, its parameter marked for the client to name (PROTOCOL.md), and the memory's
    own log says it as the API does."""
    put = _put(sk128, "late")
    assert _ask(client, put).kind == Kind.ACK
    assert _ask(client, Message(Kind.ROWS, put.session, 1, {"rows": 4}, _rows(sk128, 4))).kind == Kind.ACK
    (memory.root / "late.h5").write_bytes(b"someone else's")
    reply = _ask(client, Message(Kind.COMMIT, put.session, 2, {"rows": 4}))
    _refused(reply, "failed", "the memory could not write late.h5: late.h5 already exists; use «force» to overwrite")
    assert str(memory.root) not in reply.meta["message"]  # where the memory keeps its files is its own business
    assert (memory.root / "late.h5").read_bytes() == b"someone else's"
    deadline = time.monotonic() + 10
    while "put late.h5: failed" not in memory.text() and time.monotonic() < deadline:
        time.sleep(0.05)
    line = next(line for line in memory.text().splitlines() if "put late.h5: failed" in line)
    assert "already exists" in line and "force" in line and "«" not in line, line


def test_a_commit_must_follow_the_last_block_and_count_every_row(sk128, memory, client) -> None:
    """COMMIT is the step after the last block and names every row that arrived; a commit that skips a step (a
    block the client thinks it sent), or that counts other rows, abandons the upload and stores nothing."""
    for step, rows in ((3, 4), (2, 8)):
        put = _put(sk128, "counted")
        assert _ask(client, put).kind == Kind.ACK
        assert _ask(client, Message(Kind.ROWS, put.session, 1, {"rows": 4}, _rows(sk128, 4))).kind == Kind.ACK
        _refused(_ask(client, Message(Kind.COMMIT, put.session, step, {"rows": rows})), "refused",
                 f"the client says {rows} rows in {step - 1} blocks; the memory got 4 in 1: the upload is abandoned")
    assert list(memory.root.iterdir()) == []


def test_a_signal_bound_below_one_is_a_bound(sk128, memory, client) -> None:
    """Gains, bounds and magnitude bounds must be positive, not above 1: θ bounded by 0.5 rad is a signal."""
    put = _put(sk128, "small")
    put.meta["signals"][0]["bound"] = 0.5
    assert _ask(client, put).kind == Kind.ACK
    assert _ask(client, Message(Kind.ROWS, put.session, 1, {"rows": 4}, _rows(sk128, 4))).kind == Kind.ACK
    stored = _ask(client, Message(Kind.COMMIT, put.session, 2, {"rows": 4}))
    assert stored.kind == Kind.STORED, stored.meta
    with open_archive(memory.root / "small.h5") as archive:
        assert archive.signals["theta"].bound == 0.5


def test_get_refuses_another_version_of_the_file_and_an_offset_past_its_end(memory, client, stored) -> None:
    shutil.copy(stored, memory.root / "a.h5")
    size = (memory.root / "a.h5").stat().st_size
    first = _ask(client, Message(Kind.GET, secrets.token_bytes(16), 1, {"name": "a", "offset": 0}))
    assert first.kind == Kind.CHUNK and first.meta["size"] == size and len(first.body) == min(size, MAX_PIECE)
    assert first.body == stored.read_bytes()[:MAX_PIECE]
    version = first.meta["version"]
    last = _ask(client, Message(Kind.GET, secrets.token_bytes(16), 2, {"name": "a", "offset": size,
                                                                        "version": version}))
    assert last.kind == Kind.CHUNK and last.body == b""  # the end itself: an empty piece, no error
    _refused(_ask(client, Message(Kind.GET, secrets.token_bytes(16), 3, {"name": "a", "offset": size + 1})),
             "malformed", f"offset {size + 1} is outside the file ({size} bytes)")
    _refused(_ask(client, Message(Kind.GET, secrets.token_bytes(16), 4, {"name": "a", "offset": -1})),
             "malformed", f"offset -1 is outside the file ({size} bytes)")
    shutil.copy(stored, memory.root / "b.h5")
    (memory.root / "b.h5").replace(memory.root / "a.h5")  # another file under the name between two pieces
    _refused(_ask(client, Message(Kind.GET, secrets.token_bytes(16), 5, {"name": "a", "offset": MAX_PIECE,
                                                                          "version": version})),
             "failed", "a.h5 changed while it was being read")


def test_scale_requests_that_would_lose_or_clash_are_refused(memory, client, stored, alpha) -> None:
    shutil.copy(stored, memory.root / "a.h5")
    shutil.copy(stored, memory.root / "b.h5")
    before = {name: (memory.root / name).read_bytes() for name in kept(memory.root)}
    _refused(_ask(client, _scale(alpha, "a", out="a")), "refused", "the output names the source archive")
    _refused(_ask(client, _scale(alpha, "a", out="b")), "exists", "b.h5 already exists on the memory")
    _refused(_ask(client, _scale(alpha, "missing", out="c")), "not-found", "missing.h5 is not stored on this memory")
    assert {name: (memory.root / name).read_bytes() for name in kept(memory.root)} == before


def test_a_scaling_with_an_enc_alpha_the_memory_cannot_use_is_refused(memory, client, stored, alpha,
                                                                      sk128, sk2048) -> None:
    """α itself (a version-1 field), Enc(α) under another key, a row that is not a ciphertext of the archive's
    group, Enc(α) for other signals than the archive's, or no gain: each refused before any work, nothing
    written, and the memory serves on."""
    import dataclasses

    from encmc_cli.crypto.elgamal import CipherArray
    shutil.copy(stored, memory.root / "a.h5")
    with_alpha = _scale(alpha, "a", out="c")
    with_alpha.meta["alpha"] = "2,2"
    _refused(_ask(client, with_alpha), "malformed", "a SCALE carries Enc(α) made by the client, not α")
    with open_archive(stored, content=False) as archive:
        signals = stored_signals(archive)
    other_key = encrypt_alpha(sk2048.public, signals, (2.0, 2.0))
    _refused(_ask(client, _scale(other_key, "a", out="c")), "refused",  # the key named by its first 16 digits
             f"α was encrypted under the key {sk2048.public.fingerprint[:16]}…, not the archive's")
    name, first = next(iter(alpha.factors.items()))
    group = first.group
    outside = CipherArray(group, [group.p - 1], [2], (1,), first.gain, first.magnitude_bits)  # p - 1 ∉ G
    forged = dataclasses.replace(alpha, factors={**alpha.factors, name: outside})
    _refused(_ask(client, _scale(forged, "a", out="c")), "refused", "is not a ciphertext of the archive's group")
    long = dataclasses.replace(alpha, factors={"n" * 50: outside})  # a name is shown by its first 40 characters
    _refused(_ask(client, _scale(long, "a", out="c")), "refused", f"Enc(α) of {'n' * 40!r} is not a ciphertext")
    # at most 16 signals (an archive's most): 16 names are judged against the archive, 17 refused as malformed
    sixteen = _ask(client, _scale(dataclasses.replace(alpha, factors={f"s{i}": first for i in range(16)}), "a",
                                  out="c"))
    assert sixteen.kind == Kind.ERROR and "give Enc(α) for every stored signal" in sixteen.meta["message"], \
        sixteen.meta
    _refused(_ask(client, _scale(dataclasses.replace(alpha, factors={f"s{i}": first for i in range(17)}), "a",
                                 out="c")), "malformed", "a SCALE names 1 to 16 distinct signals")
    fewer = dataclasses.replace(alpha, factors=dict(list(alpha.factors.items())[:1]))
    reply = _ask(client, _scale(fewer, "a", out="c"))
    assert reply.kind == Kind.ERROR and "give Enc(α) for every stored signal" in reply.meta["message"], reply.meta
    no_gain = _scale(alpha, "a", out="c")
    del no_gain.meta["gain"]
    _refused(_ask(client, no_gain), "malformed", "field 'gain' is missing")
    for field, value in (("gain", 0.0), ("gain", -1e6), ("alpha_bound", 0.0)):
        nonpositive = _scale(alpha, "a", out="c")
        nonpositive.meta[field] = value
        _refused(_ask(client, nonpositive), "malformed", "with a positive gain and bound")
    assert kept(memory.root) == ["a.h5"]
    assert _ask(client, _scale(alpha, "a", out="c")).kind == Kind.SCALED
    # any positive gain is the client's choice: 1 (α an integer) and below
    for n, gain in enumerate((1.0, 0.5)):
        assert _ask(client, _scale(encrypt_alpha(sk128.public, signals, (2.0, 2.0), gain=gain), "a",
                                   out=f"g{n}")).kind == Kind.SCALED, gain


def _burst(client, messages: list[Message], timeout: float = 300) -> dict[bytes, Message]:  # noqa: ANN001
    """Send all of ``messages`` before reading any reply (a scaling takes a good part of a second, a request
    microseconds), then one reply per message, by session."""
    for msg in messages:
        client.socket.send_multipart(msg.frames())
    replies: dict[bytes, Message] = {}
    deadline = time.monotonic() + timeout
    while len(replies) < len(messages) and time.monotonic() < deadline:
        if client.socket.poll(1000):
            reply = decode(client.socket.recv_multipart(), 1 << 26)
            replies[reply.session] = reply
    assert len(replies) == len(messages), [r.meta for r in replies.values()]
    return replies


def test_scalings_at_once_are_bounded(memory, client, stored, alpha) -> None:
    for n in range(MAX_JOBS + 1):
        shutil.copy(stored, memory.root / f"a{n}.h5")
    jobs = [_scale(alpha, f"a{n}", out=f"out{n}") for n in range(MAX_JOBS + 1)]
    replies = _burst(client, jobs)
    _refused(replies[jobs[-1].session], "busy", f"the memory is running {MAX_JOBS} scalings")
    assert [replies[job.session].kind for job in jobs[:MAX_JOBS]] == [Kind.SCALED] * MAX_JOBS
    assert kept(memory.root) == sorted(
        [*(f"a{n}.h5" for n in range(MAX_JOBS + 1)), *(f"out{n}.h5" for n in range(MAX_JOBS))])


def test_a_scaling_into_a_name_being_written_or_out_of_a_source_being_scaled_is_busy(sk128, memory, client,
                                                                                      stored, alpha) -> None:
    shutil.copy(stored, memory.root / "a.h5")
    shutil.copy(stored, memory.root / "b.h5")
    put = _put(sk128, "arriving")
    running = _scale(alpha, "a", out="out")
    into_upload = _scale(alpha, "b", out="arriving", force=True)
    out_of_running = _scale(alpha, "a", out="other")
    into_running = _scale(alpha, "b", out="out", force=True)
    replies = _burst(client, [put, running, into_upload, out_of_running, into_running])
    assert replies[put.session].kind == Kind.ACK and replies[running.session].kind == Kind.SCALED
    _refused(replies[into_upload.session], "busy", "arriving.h5 is being written")
    _refused(replies[out_of_running.session], "busy", "a.h5 is being written")
    _refused(replies[into_running.session], "busy", "out.h5 is being written")
    assert _ask(client, Message(Kind.ABORT, put.session, 1)).kind == Kind.ACK
    assert kept(memory.root) == ["a.h5", "b.h5", "out.h5"]


def test_a_reply_to_a_client_that_has_gone_is_dropped_and_the_memory_serves_on(memory, client, stored, alpha,
                                                                                tkeys) -> None:
    """A client that asks for a scaling and disconnects before the answer: the answer has nowhere to go and is
    dropped (ROUTER_MANDATORY off), and the memory goes on serving the next client."""
    shutil.copy(stored, memory.root / "a.h5")
    gone = raw_client(memory.address, tkeys["memory"], tkeys["robot"])
    gone.wait_connected(10, "--memory-key")
    gone.socket.send_multipart(_scale(alpha, "a", out="out").frames())
    gone.close()
    deadline = time.monotonic() + 60
    while not (memory.root / "out.h5").exists():  # the scaling finishes and its answer is sent to no one
        assert time.monotonic() < deadline, memory.text()
        time.sleep(0.05)
    time.sleep(0.5)
    listing = _ask(client, Message(Kind.LIST, secrets.token_bytes(16), 1, {}))
    assert sorted(e["name"] for e in listing.meta["archives"]) == ["a.h5", "out.h5"]
    assert memory.proc.poll() is None and "Traceback" not in memory.text()


def test_a_listing_names_a_damaged_file_and_lists_the_good_ones(memory, client, stored, tkeys) -> None:
    shutil.copy(stored, memory.root / "good.h5")
    (memory.root / "bad.h5").write_bytes(b"not an archive")
    listing = _ask(client, Message(Kind.LIST, secrets.token_bytes(16), 1, {}))
    entries = {e["name"]: e for e in listing.meta["archives"]}
    with open_archive(stored, content=False) as archive:
        steps = archive.steps
    assert entries["good.h5"]["complete"] is True and entries["good.h5"]["steps"] == steps
    bad = entries["bad.h5"]
    assert (bad["steps"], bad["Ts"], bad["complete"]) == (None, None, False)
    assert "is not an HDF5 file" in bad["problem"] and bad["size"] == len(b"not an archive")


def test_a_root_that_is_a_file_is_one_line(tkeys, tmp_path) -> None:  # noqa: ANN001
    (tmp_path / "file").write_text("x")
    proc = run_encmc("serve", "memory", "--listen", "tcp://127.0.0.1:0", "--identity",
                     str(zkey(tkeys["memory"])), "--root", str(tmp_path / "file"),
                     "--allow", str(zpub(tkeys["robot"])))
    assert_one_line_error(proc, f"--root {tmp_path / 'file'} is not a folder")


def test_replies_carry_only_what_json_can_say() -> None:
    assert _json_safe({"a": (np.float64(1.5), [np.int64(2)]), 3: float("nan"), "b": np.float32("inf")}) == {
        "a": [1.5, [2]], "3": None, "b": None}
    assert type(_json_safe(np.int64(7))) is int and _json_safe("x") == "x"


def test_a_stored_name_is_a_plain_file_name() -> None:
    assert archive_name("motion") == "motion.h5" and archive_name("motion.h5") == "motion.h5"
    for bad in ("../x", ".hidden", "a/b", "", "x" * 126, 5, None, "a..b"):
        with pytest.raises(ProtocolError) as info:
            archive_name(bad)
        assert info.value.code == "refused" and "is not an archive name" in info.value.what
    assert archive_name("x" * 125) == "x" * 125 + ".h5"  # with the .h5, the 128 characters PROTOCOL.md allows
    # a stored archive is looked up by its name as given ('take.csv' is 'take.csv.h5'); only a name to be written
    # is refused for looking like another format
    assert archive_name("take.csv") == "take.csv.h5"
    with pytest.raises(ProtocolError, match="named like a .csv file"):
        archive_name("take.csv", new=True)


def test_a_memory_stopped_mid_scaling_tells_its_client_and_publishes_nothing(memory, client, stored, alpha) -> None:
    shutil.copy(stored, memory.root / "a.h5")
    job = _scale(alpha, "a", out="out")
    client.socket.send_multipart(job.frames())
    deadline = time.monotonic() + 30
    while not any(p.name.endswith(".tmp") for p in memory.root.iterdir()):  # the scaling has begun its output
        assert time.monotonic() < deadline, f"the scaling never began: {memory.text()}"
        time.sleep(0.005)
    memory.proc.send_signal(signal.SIGTERM)  # it stops at the scaling's next block: a second, or more under load
    # read while the memory stops: ZeroMQ discards what is unread once the connection drops (the memory waits
    # for the block, tells the client, and only then closes; a loaded machine has made that take over 5 s)
    assert client.socket.poll(30000), f"the client of the interrupted scaling heard nothing: {memory.text()}"
    _refused(decode(client.socket.recv_multipart(), 1 << 26), "failed",
             "the memory stopped during the scaling; nothing was written")
    assert memory.proc.wait(30) == 0
    assert kept(memory.root) == ["a.h5"]  # no output, no temporary file
    assert "Traceback" not in memory.text()


_NAME_RULE = "is not an archive name (letters, digits, '.', '_' and '-', not starting with '.', no '..', at most 128"
_SIGNAL = "signal 'theta' is not a valid description"
_SESSION = "the session attributes are not a small object of text and numbers"


def _put_refusals(base: Message) -> list[tuple[str, dict, str, str]]:
    """(what, the PUT's changed fields, the ERROR's code, how its message begins)."""
    s0, s1 = base.meta["signals"]
    return [
        ("name traversal", {"name": "../x"}, "refused", f"'../x' {_NAME_RULE}"),
        ("name absolute", {"name": "/etc/x"}, "refused", f"'/etc/x' {_NAME_RULE}"),
        ("name with a newline", {"name": "abc\n"}, "refused", f"'abc\\n' {_NAME_RULE}"),  # shown escaped
        ("name a list", {"name": ["a"]}, "refused", f"\"['a']\" {_NAME_RULE}"),
        ("name .h5 only", {"name": ".h5"}, "refused", f"'.h5' {_NAME_RULE}"),
        ("name too long", {"name": "x" * 126}, "refused", f"'{'x' * 57}...' {_NAME_RULE}"),
        ("name of another format", {"name": "x.PNG"}, "refused",
         "'x.PNG' is named like a .png file, but an archive is HDF5; name it x.h5"),
        ("no force", {"force": None}, "malformed", "field 'force' is missing or not bool"),
        ("bad key", {"public_key": {"group": "fresh", "p": "0x17"}}, "refused",
         "the PUT message: field 'q' is missing or not a hex string"),
        ("huge p", {"public_key": {**base.meta["public_key"], "group": "fresh", "p": "0x" + "f" * 5000}}, "refused",
         "the key's p is missing or longer than 16384 bits"),
        ("a signal of one field", {"signals": [{"name": "x"}]}, "malformed",
         "a signal is described by name, index, unit, description, gain, bound and magnitude_bits"),
        ("a signal with an unknown field", {"signals": [dict(s0, colour="red"), s1]}, "malformed",
         "a signal is described by name, index, unit, description, gain, bound and magnitude_bits"),
        ("two terms", {"signals": [dict(s0, terms=2), s1]}, "malformed",
         "an upload is a recording: each signal has one term"),
        ("terms a bool", {"signals": [dict(s0, terms=True), s1]}, "malformed",
         "an upload is a recording: each signal has one term"),
        ("no signals", {"signals": []}, "malformed", "a recording has 1 to 16 signals of distinct names"),
        ("17 signals", {"signals": [dict(s0, name=f"s{n}", index=n % 16) for n in range(17)]}, "malformed",
         "a recording has 1 to 16 signals of distinct names"),
        ("two signals of one name", {"signals": [s0, dict(s1, name="theta")]}, "malformed",
         "a recording has 1 to 16 signals of distinct names"),
        ("gain beyond a float", {"signals": [dict(s0, gain=10**400), s1]}, "malformed", _SIGNAL),
        ("index a bool", {"signals": [dict(s0, index=True), s1]}, "malformed", _SIGNAL),
        ("index 16", {"signals": [dict(s0, index=16), s1]}, "malformed", _SIGNAL),
        ("index -1", {"signals": [dict(s0, index=-1), s1]}, "malformed", _SIGNAL),
        ("a unit of 64 characters", {"signals": [dict(s0, unit="u" * 64), s1]}, "malformed", _SIGNAL),
        ("a description of 4096", {"signals": [dict(s0, description="d" * 4096), s1]}, "malformed", _SIGNAL),
        ("a joint with a space", {"signals": [dict(s0, joint="a b"), s1]}, "malformed", _SIGNAL),
        ("a bound of 0", {"signals": [dict(s0, bound=0.0), s1]}, "malformed", _SIGNAL),
        ("a magnitude bound of text", {"signals": [dict(s0, magnitude_bits="nan"), s1]}, "malformed", _SIGNAL),
        ("a name of text no file takes", {"signals": [dict(s0, name="a/b"), s1]}, "malformed",
         "signal 'a/b' is not a valid description"),
        ("session nested", {"session": {"a": {"b": 1}}}, "malformed", _SESSION),
        ("session value a list", {"session": {"Ts": [1]}}, "malformed", _SESSION),
        ("session int beyond a float", {"session": {"x": 10**400}}, "malformed", _SESSION),
        ("session of 65 attributes", {"session": {f"k{n}": 1 for n in range(65)}}, "malformed", _SESSION),
        ("session value of 4096 characters", {"session": {"k": "v" * 4096}}, "malformed", _SESSION),
        ("session name with a space", {"session": {"a b": 1}}, "malformed", _SESSION),
        ("history not a list", {"history": "record"}, "malformed", "field 'history' is missing or not list"),
        ("history entry not an object", {"history": ["record"]}, "malformed",
         "the history attributes are not a small object of text and numbers"),
    ]


def test_each_malformed_put_is_refused_by_its_rule_and_nothing_is_stored(sk128, memory, client) -> None:
    base = _put(sk128)
    for what, change, code, message in _put_refusals(base):
        reply = _ask(client, Message(Kind.PUT, secrets.token_bytes(16), 0, {**base.meta, **change}))
        assert reply.kind == Kind.ERROR, what
        assert reply.meta["code"] == code and reply.meta["message"].startswith(message), (what, reply.meta)
    # at the edges of the rules: taken
    for change in ({"session": {f"k{n}": 1 for n in range(64)}}, {"session": {"k": "v" * 4095}},
                   {"signals": [dict(base.meta["signals"][0], index=15), base.meta["signals"][1]]},
                   {"signals": [dict(base.meta["signals"][n % 2], name=f"s{n}", index=n) for n in range(16)]},
                   {"signals": [dict(base.meta["signals"][0], unit="u" * 63), base.meta["signals"][1]]},
                   {"name": "x" * 125}):  # 125 and ".h5": the 128 characters PROTOCOL.md allows
        put = Message(Kind.PUT, secrets.token_bytes(16), 0, {**base.meta, **change, "name": change.get("name", "edge")})
        assert _ask(client, put).kind == Kind.ACK, change
        assert _ask(client, Message(Kind.ABORT, put.session, 1)).kind == Kind.ACK
    assert list(memory.root.iterdir()) == []


def test_a_block_of_no_rows_is_refused_with_the_size_it_would_take(sk128, memory, client) -> None:
    """ROWS carries at least one row, and its body is rows x signals x 2 x w bytes (PROTOCOL.md): the refusal says
    how many bytes the block's rows take."""
    w = width(sk128.public)
    for rows, body in ((0, b""), (2, _rows(sk128, 4))):
        put = _put(sk128, f"rows{rows}")
        assert _ask(client, put).kind == Kind.ACK
        _refused(_ask(client, Message(Kind.ROWS, put.session, 1, {"rows": rows}, body)), "malformed",
                 f"a block of {rows} rows of 2 signals takes {rows * 2 * 2 * w} bytes, not {len(body)}")
    assert list(memory.root.iterdir()) == []


def test_a_malformed_signal_is_named_by_the_first_40_characters_of_its_name(sk128, client) -> None:
    base = _put(sk128)
    long_name = "n" * 39 + "xyz" + "!"  # not a valid name; the message quotes 40 characters of it
    put = Message(Kind.PUT, secrets.token_bytes(16), 0, {**base.meta, "signals": [
        dict(base.meta["signals"][0], name=long_name), base.meta["signals"][1]]})
    _refused(_ask(client, put), "malformed", f"signal {long_name[:40]!r} is not a valid description")


def test_the_limits_are_the_specifications() -> None:
    """PROTOCOL.md's numbers, as written there: a CHUNK of up to 1 MiB, a ROWS body of at most 16 MiB."""
    from encmc_cli.net.memory_service import MAX_BLOCK_BYTES, MAX_UPLOADS

    spec = (Path(__file__).resolve().parents[2] / "encmc_cli" / "net" / "PROTOCOL.md").read_text(encoding="utf-8")
    assert "up to 1 MiB of the file from `offset`" in spec and MAX_PIECE == 1 << 20
    assert "the body at most 16 MiB" in spec and MAX_BLOCK_BYTES == 16 << 20
    assert "most 16 recordings and runs at most 4 scalings at once" in spec and (MAX_UPLOADS, MAX_JOBS) == (16, 4)


def test_what_tells_a_published_output_is_the_files_identity(tmp_path) -> None:  # noqa: ANN001
    """The stop-as-it-ends reply rests on this: no file, a new file, and the same name replaced (as an edit in
    place publishes) each read differently; an untouched file reads the same."""
    path = tmp_path / "a.h5"
    assert _file_version(path) is None
    path.write_bytes(b"one")
    first = _file_version(path)
    assert first is not None and _file_version(path) == first
    (tmp_path / "b.h5").write_bytes(b"two")
    (tmp_path / "b.h5").replace(path)
    assert _file_version(path) != first


def test_a_listing_passes_over_what_is_not_a_file_and_lists_what_comes_after(memory, client, stored) -> None:
    """Names sorted before an archive that are a folder or a link are left out, and the listing goes on."""
    import os

    (memory.root / "a-folder.h5").mkdir()
    os.symlink(stored, memory.root / "b-link.h5")
    shutil.copy(stored, memory.root / "c.h5")
    listing = _ask(client, Message(Kind.LIST, secrets.token_bytes(16), 1, {}))
    assert [e["name"] for e in listing.meta["archives"]] == ["c.h5"]


def test_a_block_out_of_order_names_the_block_expected(sk128, memory, client) -> None:
    put = _put(sk128, "ordered")
    assert _ask(client, put).kind == Kind.ACK
    assert _ask(client, Message(Kind.ROWS, put.session, 1, {"rows": 4}, _rows(sk128, 4))).kind == Kind.ACK
    _refused(_ask(client, Message(Kind.ROWS, put.session, 3, {"rows": 4}, _rows(sk128, 4))), "replayed",
             "block 3 is not block 2 (a block was lost, replayed or reordered)")


def test_a_refused_name_is_shown_whole_up_to_60_characters_and_cut_beyond() -> None:
    """A peer's name that is not an archive name comes back in the error as text: whole up to 60 characters (a
    name one can still read and fix), beyond that its first 57 and '...' (a frame may carry a megabyte)."""
    for text, shown in (("a/" + "b" * 58, "a/" + "b" * 58), ("a/" + "b" * 59, "a/" + "b" * 55 + "...")):
        with pytest.raises(ProtocolError) as refused:
            archive_name(text)
        assert refused.value.code == "refused"
        assert refused.value.what.startswith(f"{shown!r} is not an archive name"), refused.value.what


def test_a_put_just_inside_each_signal_rule_is_taken(sk128, memory, client) -> None:
    """One signal (a recording has 1 to 16), a description of 4095 characters (under 4096), and descriptions
    without the optional "terms" and "joint" (what clients of encmc 0.2 and 0.3 send)."""
    base = _put(sk128)
    s0, s1 = base.meta["signals"]
    older = [{k: v for k, v in s.items() if k not in ("terms", "joint")} for s in (s0, s1)]
    for what, signals in (("one signal", [s0]), ("a description of 4095", [dict(s0, description="d" * 4095), s1]),
                          ("no terms, no joint", older)):
        put = Message(Kind.PUT, secrets.token_bytes(16), 0, {**base.meta, "name": "edge", "signals": signals})
        reply = _ask(client, put)
        assert reply.kind == Kind.ACK, (what, reply.meta)
        assert _ask(client, Message(Kind.ABORT, put.session, 1)).kind == Kind.ACK
    assert list(memory.root.iterdir()) == []


def test_every_ack_names_the_step_it_answers(sk128, memory, client) -> None:
    """PUT is step 0 of an upload, each ROWS the next (DESIGN.md section 6: a step counter in every message)."""
    put = _put(sk128, "steps")
    ack = _ask(client, put)
    assert (ack.kind, ack.step) == (Kind.ACK, 0)
    ack = _ask(client, Message(Kind.ROWS, put.session, 1, {"rows": 4}, _rows(sk128, 4)))
    assert (ack.kind, ack.step) == (Kind.ACK, 1)
    assert _ask(client, Message(Kind.COMMIT, put.session, 2, {"rows": 4})).kind == Kind.STORED


def test_a_scaling_by_a_factor_below_one_is_a_scaling(sk128, memory, client, stored) -> None:
    """Enc(α) with α = 0.5 and a declared bound of 0.5 (below 1: positive is the rule) scales on the memory."""
    shutil.copy(stored, memory.root / "half.h5")
    with open_archive(stored, content=False) as archive:
        alpha = encrypt_alpha(archive.public_key, stored_signals(archive), (0.5, 0.5), alpha_bound=0.5)
    reply = _ask(client, scale_message("half", alpha, "halved", False, False))
    assert reply.kind == Kind.SCALED, reply.meta
    with open_archive(memory.root / "halved.h5") as archive:
        # α as the plant side decodes it: within a few units of 1/γ_α (the encoding moves it to the nearest element
        # of the group)
        assert decrypt_scalings(archive, sk128) == pytest.approx({name: 0.5 for name in archive.signals}, abs=1e-5)


def test_a_scaling_into_a_name_of_another_format_is_refused(memory, client, stored, alpha) -> None:
    """An output named like another format ('x.png' would be stored as 'x.png.h5') is refused, as encmc refuses it
    for a file of one's own; nothing is written."""
    shutil.copy(stored, memory.root / "a.h5")
    _refused(_ask(client, _scale(alpha, "a", out="x.png")), "refused", "x.png")
    assert kept(memory.root) == ["a.h5"]


def test_a_listing_says_at_most_200_characters_of_a_files_problem(memory, client) -> None:
    """A damaged file whose name makes its problem long: the listing carries the problem's first 200 characters."""
    name = "d" * 150 + ".h5"
    (memory.root / name).write_bytes(b"not an archive")
    listing = _ask(client, Message(Kind.LIST, secrets.token_bytes(16), 1, {}))
    problem = {e["name"]: e for e in listing.meta["archives"]}[name]["problem"]
    assert len(problem) == 200 and name[:100] in problem


def test_a_description_of_a_damaged_file_says_why_and_the_memory_serves_on(memory, client, stored) -> None:
    """DESCRIBE (what a client encrypts α under) of a file that is not an archive: the reader's own words, code
    failed; the next request is answered."""
    (memory.root / "bad.h5").write_bytes(b"not an archive")
    _refused(_ask(client, Message(Kind.DESCRIBE, secrets.token_bytes(16), 1, {"name": "bad"})), "failed",
             "bad.h5 is not an HDF5 file")
    shutil.copy(stored, memory.root / "good.h5")
    reply = _ask(client, Message(Kind.DESCRIBE, secrets.token_bytes(16), 1, {"name": "good"}))
    assert reply.kind == Kind.DESCRIPTION and reply.meta["name"] == "good.h5", reply.meta


def _swapped(memory, stored: Path) -> Path:  # noqa: ANN001
    """A copy of ``stored`` on the memory with its first two θ rows swapped: valid ciphertexts, the content digest
    no longer theirs."""
    import h5py

    damaged = memory.root / "swapped.h5"
    shutil.copy(stored, damaged)
    with h5py.File(damaged, "r+") as f:
        rows = f["signals/theta/ciphertext"]
        first, second = rows[0], rows[1]
        rows[0], rows[1] = second, first
    return damaged


def test_a_listing_and_a_description_do_not_read_the_data(memory, client, stored) -> None:
    """LIST and DESCRIBE check each archive's metadata, not its data (a listing must not read every archive): an
    archive whose rows were swapped (valid ciphertexts, its content digest no longer theirs) is listed complete
    and described; the reader that fetches it refuses it (the memory is not trusted to have checked)."""
    damaged = _swapped(memory, stored)
    entry = {e["name"]: e for e in _ask(client, Message(Kind.LIST, secrets.token_bytes(16), 1, {})).meta["archives"]}
    assert entry["swapped.h5"]["complete"] is True and "problem" not in entry["swapped.h5"]
    reply = _ask(client, Message(Kind.DESCRIBE, secrets.token_bytes(16), 1, {"name": "swapped"}))
    assert reply.kind == Kind.DESCRIPTION, reply.meta
    from encmc_cli.errors import ArchiveError
    with pytest.raises(ArchiveError, match="the content digest does not match"):
        with open_archive(damaged) as archive:
            archive.steps


def test_a_block_of_one_row_is_a_block(sk128, memory, client) -> None:
    """One row is the least a ROWS carries (PROTOCOL.md): taken, and stored as a one-step archive."""
    put = _put(sk128, "one")
    assert _ask(client, put).kind == Kind.ACK
    assert _ask(client, Message(Kind.ROWS, put.session, 1, {"rows": 1}, _rows(sk128, 1))).kind == Kind.ACK
    stored = _ask(client, Message(Kind.COMMIT, put.session, 2, {"rows": 1}))
    assert stored.kind == Kind.STORED and stored.meta["steps"] == 1, stored.meta


def _logged(memory, text: str, timeout: float = 10) -> str:  # noqa: ANN001
    """The memory's first log line holding ``text``, once it has been written."""
    deadline = time.monotonic() + timeout
    while text not in memory.text():
        assert time.monotonic() < deadline, memory.text()
        time.sleep(0.05)
    return next(line for line in memory.text().splitlines() if text in line)


def test_an_owner_record_that_cannot_be_saved_is_logged_and_the_archive_is_stored(sk128, memory, client) -> None:
    """A new archive's owner is recorded in the memory's owner record; when that record cannot be written (here a
    folder stands in its place, as a full disk would fail it), the archive is stored all the same and the log says
    that after a restart it is the admins'. A record that is saved is not reported."""
    record = memory.root / RECORD
    for name in ("saved", "unsaved"):
        if name == "unsaved":
            record.unlink()
            record.mkdir()
        put = _put(sk128, name)
        assert _ask(client, put).kind == Kind.ACK
        assert _ask(client, Message(Kind.ROWS, put.session, 1, {"rows": 4}, _rows(sk128, 4))).kind == Kind.ACK
        assert _ask(client, Message(Kind.COMMIT, put.session, 2, {"rows": 4})).kind == Kind.STORED
        _logged(memory, f"put {name}.h5: 4 steps stored")
        if name == "saved":
            assert "could not be saved" not in memory.text()
            assert list(json.loads(record.read_text())) == ["saved.h5"]
    line = _logged(memory, "unsaved.h5: the owner record could not be saved")
    assert "after a restart it is the admins'" in line, line
    assert sorted(p.name for p in memory.root.glob("*.h5")) == ["saved.h5", "unsaved.h5"]


def test_a_scaling_is_logged_with_its_steps_and_rate(memory, client, stored, alpha) -> None:
    shutil.copy(stored, memory.root / "a.h5")
    reply = _ask(client, _scale(alpha, "a", out="b"))
    assert reply.kind == Kind.SCALED, reply.meta
    logged = re.search(r"scale a\.h5 -> b\.h5: (\d+) steps, (\d+) ciphertexts/s", _logged(memory, "scale a.h5"))
    assert logged and int(logged[1]) == reply.meta["steps"] and int(logged[2]) > 0, memory.text()


def test_a_scaling_of_a_damaged_source_is_refused_with_the_readers_words(memory, client, stored, alpha) -> None:
    """A source that is not an archive: refused when Enc(α) is checked against it (code failed, as a DESCRIBE of
    it), before any job; nothing written."""
    (memory.root / "bad.h5").write_bytes(b"not an archive")
    _refused(_ask(client, _scale(alpha, "bad", out="c")), "failed", "bad.h5 is not an HDF5 file")
    assert kept(memory.root) == ["bad.h5"]


def test_a_scalings_data_are_checked_in_its_job_not_while_the_others_wait(memory, client, stored, alpha) -> None:
    """A SCALE's checks before its job read the metadata only (the thread that answers every client must not read
    a whole archive): a listing asked after a scaling of an archive with swapped rows is answered first, and the
    scaling fails in its job when its pass over the data meets the content digest."""
    _swapped(memory, stored)
    job, listing = _scale(alpha, "swapped", out="out"), Message(Kind.LIST, secrets.token_bytes(16), 1, {})
    replies = _burst(client, [job, listing])
    assert list(replies) == [listing.session, job.session], [r.meta for r in replies.values()]
    _refused(replies[job.session], "failed", "the content digest does not match")
    assert kept(memory.root) == ["swapped.h5"]
