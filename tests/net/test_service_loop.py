"""The loop both services share (net/service.py): one reply for every message, whatever goes wrong in answering it.

A service whose answers fail in each of the ways a real one can (a refused key or file, a full disk under the
memory's root, a bug) runs on a real ROUTER socket with CURVE on 127.0.0.1 and is spoken to by a real client:
each failure is one ERROR naming the session and step it answers, storage errors and bugs are logged, and the
service answers the next message as if nothing had happened. ``Service`` is the abstract base of both services;
the subclass here only decides how ``answer`` fails.
"""

from __future__ import annotations

import errno
import os
import secrets
import threading
import time
from pathlib import Path

import netkit
import pytest
from netkit import LOOPBACK, free_port, zkey, zpub

from encmc_cli.errors import EncmcError
from encmc_cli.net.protocol import Kind, Message, ProtocolError, decode
from encmc_cli.net.service import Service, stderr_log
from encmc_cli.net.transport import Client, Server, load_identity, load_public
from encmc_cli.net.verifier import INLINE_BITS

tkeys, services = netkit.tkeys, netkit.services


class Failing(Service):
    """Answers LIST; fails every other kind of message in its own way."""

    def answer(self, route: bytes, owner: bytes, msg: Message) -> Message | None:
        if msg.kind == Kind.LIST:
            return Message(Kind.LISTING, msg.session, msg.step, {"archives": [], "owner": owner.decode()})
        if msg.kind == Kind.PUT:
            raise EncmcError("the key is not the archive's", "pass the archive's key")
        if msg.kind == Kind.GET:
            raise OSError(errno.ENOSPC, "No space left on device")
        if msg.kind == Kind.SCALE:
            raise OSError("a storage error without an errno")
        if msg.kind == Kind.ROWS:
            raise ProtocolError("busy", "too much at once", "try again later")
        if msg.kind == Kind.ABORT:
            return None  # answered later, or never: no reply now
        raise KeyError("a bug")


@pytest.fixture
def running(tkeys):  # noqa: ANN001, ANN201
    """(a client, the service's log lines), with a Failing service serving in a thread until the test ends."""
    def start(kind: type[Service] = Failing):  # noqa: ANN202
        # the socket's limit above the service's: what is tested is the loop's own bound (Service.MAX_FRAME)
        server = Server(f"tcp://{LOOPBACK}:{free_port()}", load_identity(zkey(tkeys["memory"])), None, 1 << 22)
        lines: list[str] = []
        service = kind(server, log=lines.append)
        stop = threading.Event()
        thread = threading.Thread(target=service.serve, args=(stop.is_set,), daemon=True)
        thread.start()
        client = Client(server.endpoint, load_public(zpub(tkeys["memory"])), load_identity(zkey(tkeys["robot"])),
                        1 << 22)
        client.wait_connected(10, "--memory-key")
        started.append((client, server, stop, thread))
        return client, lines

    started: list = []
    yield start
    for client, server, stop, thread in started:
        client.close()
        asked = time.monotonic()
        stop.set()
        thread.join(10)
        assert not thread.is_alive(), "the service did not stop"
        # an idle loop sees the stop at its next tick (0.1 s): a tick ten times longer would be missed here
        assert time.monotonic() - asked < 0.6, f"the service took {time.monotonic() - asked:.2f} s to stop"
        server.close()


def _ask(client: Client, msg: Message) -> Message:
    client.socket.send_multipart(msg.frames())
    assert client.socket.poll(10000), "no reply"
    return decode(client.socket.recv_multipart(), 1 << 20)


def _error(reply: Message, code: str, message: str, msg: Message) -> None:
    assert reply.kind == Kind.ERROR, reply.meta
    assert (reply.meta["code"], reply.meta["message"]) == (code, message)
    assert (reply.session, reply.step) == (msg.session, msg.step)


def _msg(kind: Kind, step: int = 7) -> Message:
    return Message(kind, secrets.token_bytes(16), step, {})


def test_each_failure_is_one_error_for_its_message_and_the_service_serves_on(running) -> None:  # noqa: ANN001
    client, log = running()
    for kind, code, message in (
            (Kind.PUT, "refused", "the key is not the archive's; pass the archive's key"),
            (Kind.ROWS, "busy", "too much at once; try again later"),
            (Kind.GET, "failed", "the service could not read or write its files (No space left on device)"),
            (Kind.SCALE, "failed", "the service could not read or write its files (a storage error without an "
                                   "errno)"),
            (Kind.COMMIT, "failed", "internal error (KeyError)")):
        msg = _msg(kind)
        _error(_ask(client, msg), code, message, msg)
        listing = _msg(Kind.LIST, 9)
        reply = _ask(client, listing)  # the next message is answered as ever
        assert reply.kind == Kind.LISTING and (reply.session, reply.step) == (listing.session, 9)
    # storage errors and bugs are logged, with the message's type; refusals are the client's business only
    assert log == ["storage error: [Errno 28] No space left on device",
                   "storage error: a storage error without an errno",
                   "internal error on a COMMIT message: KeyError: 'a bug'"]


def test_the_owner_is_the_clients_transport_key(running, tkeys) -> None:  # noqa: ANN001
    """``answer`` gets the key ZeroMQ authenticated (its Z85 text, the User-Id the authenticator sets)."""
    client, _ = running()
    reply = _ask(client, _msg(Kind.LIST))
    assert reply.meta["owner"] == load_public(zpub(tkeys["robot"])).decode()
    assert reply.meta["owner"] != load_public(zpub(tkeys["memory"])).decode()


def test_no_reply_when_the_answer_is_later(running) -> None:  # noqa: ANN001
    client, _ = running()
    client.socket.send_multipart(_msg(Kind.ABORT).frames())
    assert not client.socket.poll(500), "a reply for an answer that comes later"
    assert _ask(client, _msg(Kind.LIST)).kind == Kind.LISTING


def test_a_malformed_message_is_answered_with_the_session_its_header_names(running) -> None:  # noqa: ANN001
    client, log = running()
    msg = _msg(Kind.LIST, 5)
    header, _, body = msg.frames()
    client.socket.send_multipart([header, b"{", body])
    reply = decode(client.socket.recv_multipart(), 1 << 20) if client.socket.poll(10000) else None
    assert reply is not None
    _error(reply, "malformed", "the JSON part is not valid JSON", msg)
    assert log == []


def test_the_abstract_service_answers_every_message_with_an_internal_error(running) -> None:  # noqa: ANN001
    client, log = running(Service)
    msg = _msg(Kind.LIST)
    _error(_ask(client, msg), "failed", "internal error (NotImplementedError)", msg)
    assert log == ["internal error on a LIST message: NotImplementedError: "]


def test_the_default_log_is_a_line_on_stderr(capsys) -> None:  # noqa: ANN001
    stderr_log("listening on tcp://127.0.0.1:5555")
    assert capsys.readouterr() == ("", "listening on tcp://127.0.0.1:5555\n")


def test_a_body_up_to_the_services_frame_limit_is_taken_and_one_byte_more_refused(running) -> None:  # noqa: ANN001
    client, _ = running()
    assert Service.MAX_FRAME == 1 << 20
    at = Message(Kind.LIST, secrets.token_bytes(16), 3, {}, bytes(Service.MAX_FRAME))
    assert _ask(client, at).kind == Kind.LISTING
    over = Message(Kind.LIST, secrets.token_bytes(16), 4, {}, bytes(Service.MAX_FRAME + 1))
    _error(_ask(client, over), "malformed", f"the body has {Service.MAX_FRAME + 1} bytes (at most {Service.MAX_FRAME} "
           "here)", over)


def _cpu_seconds(pid: int) -> float:
    """User and system CPU time of a process so far (/proc/PID/stat, fields 14 and 15, in clock ticks)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


@pytest.mark.parametrize("kind", ["controller", "memory"])
def test_an_idle_service_sleeps_in_its_poll(kind: str, tkeys, services, tmp_path) -> None:  # noqa: ANN001
    """Between messages a service waits in poll for a tick at a time, not in a loop that polls without waiting:
    two seconds idle cost it a small fraction of a core (a loop that spins costs one whole)."""
    args = ("--root", str(tmp_path)) if kind == "memory" else ()
    service = services(kind, tkeys[kind], *args)
    before = _cpu_seconds(service.proc.pid)
    time.sleep(2.0)
    used = _cpu_seconds(service.proc.pid) - before
    assert used < 0.5, f"{used:.2f} s of CPU in 2 s idle"


class _Ended(Exception):
    """How the test ends a loop that was given no stop condition."""


class _Unstopped(Failing):
    def __init__(self, *args, **kwargs) -> None:  # noqa: ANN002, ANN003
        super().__init__(*args, **kwargs)
        self.ended = threading.Event()

    def housekeeping(self) -> None:
        if self.ended.is_set():
            raise _Ended


def test_without_a_stop_condition_the_loop_serves_until_something_ends_it(tkeys) -> None:  # noqa: ANN001
    """serve()'s default never asks it to stop (an embedding ends it by other means: here its housekeeping)."""
    server = Server(f"tcp://{LOOPBACK}:{free_port()}", load_identity(zkey(tkeys["memory"])), None, 1 << 20)
    service = _Unstopped(server, log=[].append)
    outcome: list[str] = []

    def run() -> None:
        try:
            service.serve()
            outcome.append("returned")
        except _Ended:
            outcome.append("ended")

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    client = Client(server.endpoint, load_public(zpub(tkeys["memory"])), load_identity(zkey(tkeys["robot"])), 1 << 20)
    try:
        client.wait_connected(10, "--memory-key")
        time.sleep(0.3)  # several ticks with no stop condition: still serving
        assert thread.is_alive() and _ask(client, _msg(Kind.LIST)).kind == Kind.LISTING
        service.ended.set()
        thread.join(10)
        assert outcome == ["ended"]
    finally:
        client.close()
        server.close()


@pytest.mark.parametrize("fresh_bits", [INLINE_BITS, INLINE_BITS + 1], ids=["inline only", "above inline"])
def test_the_verifiers_worker_starts_with_the_service_only_where_a_fresh_group_needs_it(tkeys, fresh_bits) -> None:  # noqa: ANN001
    """A service that verifies fresh groups above the inline size starts its worker process before its first
    message (its start-up takes most of a second); one that tests every group it takes inline starts none."""
    server = Server(f"tcp://{LOOPBACK}:{free_port()}", load_identity(zkey(tkeys["memory"])), None, 1 << 20)
    service = Failing(server, log=lambda line: None, fresh_bits=fresh_bits)
    seen: list[bool] = []

    def first_check() -> bool:  # the loop's first question, after its start: is a worker there?
        seen.append(bool(service.verifier.fds))
        return True

    try:
        service.serve(first_check)
    finally:
        server.close()
    assert seen == [fresh_bits > INLINE_BITS]
    assert service.verifier.fds == []  # and stopped with the service
