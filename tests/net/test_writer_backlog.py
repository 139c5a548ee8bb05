"""A recording's writer that falls behind: the memory holds one window of blocks for it, and no more.

The memory ACKs a block as soon as it has queued it for the upload's writer thread. A writer that stalls (a slow or
hung disk) is made here by holding the HDF5 library's lock in the test's thread: the writer cannot create its file,
so it takes no block. The memory is a real ``MemoryService`` on a real ROUTER socket with CURVE on 127.0.0.1, serving
in a thread of the test's process (the lock is a lock of this process), spoken to by a real client.
"""

from __future__ import annotations

import secrets
import threading
import time

import h5py
import netkit
import pytest
from netkit import LOOPBACK, free_port, kept, zkey, zpub

from encmc_cli.net.memory_service import WINDOW, MemoryService
from encmc_cli.net.protocol import Kind, Message, decode
from encmc_cli.net.transport import Client, Server, load_identity, load_public

from test_memory_service import _put, _rows

tkeys = netkit.tkeys


@pytest.fixture
def memory(tmp_path, tkeys):  # noqa: ANN001, ANN201
    """(the service, a client of it, its log lines), serving in a thread until the test ends."""
    root = tmp_path / "store"
    root.mkdir()
    server = Server(f"tcp://{LOOPBACK}:{free_port()}", load_identity(zkey(tkeys["memory"])), None, 1 << 22)
    lines: list[str] = []
    service = MemoryService(server, root, idle_timeout=60, log=lines.append)
    stop = threading.Event()
    thread = threading.Thread(target=service.serve, args=(stop.is_set,), daemon=True)
    thread.start()
    client = Client(server.endpoint, load_public(zpub(tkeys["memory"])), load_identity(zkey(tkeys["robot"])),
                    1 << 22)
    client.wait_connected(10, "--memory-key")
    yield service, client, lines
    client.close()
    stop.set()
    thread.join(10)
    server.close()
    assert not thread.is_alive(), "the service did not stop"


def _send(client: Client, msg: Message) -> None:
    client.socket.send_multipart(msg.frames())


def _reply(client: Client) -> Message:
    assert client.socket.poll(10000), "no reply"
    return decode(client.socket.recv_multipart(), 1 << 22)


def test_a_writer_a_window_behind_abandons_its_upload_and_the_memory_serves_on(sk128, memory) -> None:
    """With the writer stalled, the memory queues the window's blocks and one more (ACKing each), refuses the next
    as busy, abandons the upload (its queue full: what was queued is dropped to make room for the writer's stop)
    and stores nothing; once the disk moves again, the writer ends and the memory answers the next request."""
    service, client, lines = memory
    put = _put(sk128, "stalled")
    block = _rows(sk128, 4)
    lock = h5py._objects.phil  # what every h5py call takes first: the writer stops at its first one
    lock.acquire()
    try:
        _send(client, put)
        assert _reply(client).kind == Kind.ACK
        for step in range(1, WINDOW + 2):  # each block waits for its ACK: the client keeps within any window
            _send(client, Message(Kind.ROWS, put.session, step, {"rows": 4}, block))
            ack = _reply(client)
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
    listing = Message(Kind.LIST, secrets.token_bytes(16), 1, {})
    _send(client, listing)
    reply = _reply(client)
    assert reply.kind == Kind.LISTING and reply.meta["archives"] == [], reply.meta
