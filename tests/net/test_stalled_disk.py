"""The memory's file work stalled (a slow or hung disk): a recording's writer a window behind, a scaling that
outlives the service's loop.

A stalled disk is made here by holding the HDF5 library's lock in the test's thread: every h5py call of the memory's
writer and scaling threads waits for it. The memory is a real ``MemoryService`` on a real ROUTER socket with CURVE on
127.0.0.1, serving in a thread of the test's process (the lock is a lock of this process), spoken to by a real
client.
"""

from __future__ import annotations

import secrets
import shutil
import threading
import time

import h5py
import netkit
import pytest
from netkit import LOOPBACK, free_port, kept, zkey, zpub

from encmc_cli.loops.recording import record_session
from encmc_cli.memory.edits import encrypt_alpha, stored_signals
from encmc_cli.memory.reader import open_archive
from encmc_cli.net.memory_client import scale_message
from encmc_cli.net.memory_service import WINDOW, MemoryService
from encmc_cli.net.protocol import Kind, Message, decode
from encmc_cli.net.transport import Client, Server, load_identity, load_public
from encmc_cli.sim.scenarios import get_scenario

from test_memory_service import _ask, _put, _rows

tkeys = netkit.tkeys


@pytest.fixture
def memory(tmp_path, tkeys):  # noqa: ANN001, ANN201
    """(the service, a client of it, its log lines, the event that stops its loop, the event the loop has seen
    it), serving in a thread until the test ends."""
    root = tmp_path / "store"
    root.mkdir()
    server = Server(f"tcp://{LOOPBACK}:{free_port()}", load_identity(zkey(tkeys["memory"])), None, 1 << 22)
    lines: list[str] = []
    service = MemoryService(server, root, idle_timeout=60, log=lines.append)
    stop, stopping = threading.Event(), threading.Event()

    def should_stop() -> bool:
        if stop.is_set():
            stopping.set()  # the loop ends now: its housekeeping runs no more, the service's shutdown follows
        return stop.is_set()

    thread = threading.Thread(target=service.serve, args=(should_stop,), daemon=True)
    thread.start()
    client = Client(server.endpoint, load_public(zpub(tkeys["memory"])), load_identity(zkey(tkeys["robot"])),
                    1 << 22)
    client.wait_connected(10, "--memory-key")
    yield service, client, lines, stop, stopping
    client.close()
    stop.set()
    thread.join(10)
    server.close()
    assert not thread.is_alive(), "the service did not stop"


def _send(client: Client, msg: Message) -> None:
    """Send without waiting (the reply is read later, or comes only once the disk moves again)."""
    client.socket.send_multipart(msg.frames())


def _reply(client: Client) -> Message:
    assert client.socket.poll(10000), "no reply"
    return decode(client.socket.recv_multipart(), 1 << 22)


def test_a_writer_a_window_behind_abandons_its_upload_and_the_memory_serves_on(sk128, memory) -> None:
    """With the writer stalled, the memory queues the window's blocks and one more (ACKing each), refuses the next
    as busy, abandons the upload (its queue full: what was queued is dropped to make room for the writer's stop)
    and stores nothing; once the disk moves again, the writer ends and the memory answers the next request."""
    service, client, lines, _, _ = memory
    put = _put(sk128, "stalled")
    block = _rows(sk128, 4)
    lock = h5py._objects.phil  # what every h5py call takes first: the writer stops at its first one
    lock.acquire()
    try:
        assert _ask(client, put).kind == Kind.ACK
        for step in range(1, WINDOW + 2):  # each block waits for its ACK: the client keeps within any window
            ack = _ask(client, Message(Kind.ROWS, put.session, step, {"rows": 4}, block))
            assert (ack.kind, ack.step) == (Kind.ACK, step), ack.meta
        _send(client, Message(Kind.ROWS, put.session, WINDOW + 2, {"rows": 4}, block))
        deadline = time.monotonic() + 20  # the memory drops the upload at once, then waits for its writer
        while service.uploads:
            assert time.monotonic() < deadline, f"the upload was not abandoned: {lines}"
            time.sleep(0.01)
    finally:
        lock.release()
    refused = _reply(client)
    assert (refused.kind, refused.step) == (Kind.ERROR, WINDOW + 2), refused.meta
    assert refused.meta["code"] == "busy", refused.meta
    assert refused.meta["message"].startswith(f"more than {WINDOW} blocks were sent ahead of their ACKs; the upload "
                                              "is abandoned, nothing is stored"), refused.meta
    assert kept(service.root) == [] and not list(service.root.glob("*.h5"))
    assert f"put stalled.h5: more than {WINDOW} blocks were sent ahead of their ACKs after {4 * (WINDOW + 1)} rows; " \
           "nothing stored" in lines, lines
    reply = _ask(client, Message(Kind.LIST, secrets.token_bytes(16), 1, {}))
    assert reply.kind == Kind.LISTING and reply.meta["archives"] == [], reply.meta


@pytest.fixture(scope="module")
def stored(tmp_path_factory, sk128):  # noqa: ANN001, ANN201
    """A recording whose scaling takes a good part of a second (150 s of contact at 50 Hz)."""
    path = tmp_path_factory.mktemp("stored") / "long.h5"
    record_session(get_scenario("contact").override({"duration": 150.0}), sk128, path)
    return path


def test_a_scaling_that_outlives_the_loop_is_answered_when_the_service_stops(memory, stored) -> None:
    """The loop ends (a stop asked) while a scaling is held up by the disk: the scaling is no longer seen by the
    loop's housekeeping, so the service's shutdown waits for it and sends its own reply (here its result: nothing
    interrupted it), not a generic failure."""
    service, client, lines, stop, stopping = memory
    shutil.copy(stored, service.root / "a.h5")
    with open_archive(stored, content=False) as archive:
        alpha = encrypt_alpha(archive.public_key, stored_signals(archive), (2.0, 2.0))
    _send(client, scale_message("a", alpha, "out", False, False))
    deadline = time.monotonic() + 20
    while not service.jobs:  # its checks done on the loop's thread (which reads the archive's metadata with h5py)
        assert time.monotonic() < deadline, f"the scaling never began: {lines}"
        time.sleep(0.001)
    lock = h5py._objects.phil
    lock.acquire()  # the scaling stops at its next h5py call
    try:
        assert service.jobs[0].reply is None, "the scaling ended before the disk stalled"  # (or has not started)
        stop.set()
        assert stopping.wait(10), "the loop did not see the stop"
    finally:
        lock.release()
    reply = _reply(client)
    assert reply.kind == Kind.SCALED and reply.meta["path"] == "out.h5", reply.meta
    with open_archive(service.root / "out.h5") as archive:
        assert archive.complete and archive.steps == reply.meta["steps"]
