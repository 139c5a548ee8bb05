"""The services' limits and ownership: what one peer can make the other read, and what one client can touch.

A frame beyond a socket's limit is dropped with its connection by ZeroMQ (MAXMSGSIZE), unread, on the service's
side and on the client's; the protocol's own bounds refuse a body or a JSON part beyond theirs; an upload to the
memory belongs to the client key that opened it; a service without an allow list listens on loopback only,
whatever a name resolves to.
"""

from __future__ import annotations

import socket

import netkit
import pytest
from netkit import LOOPBACK, free_port, kept, raw_client, zkey, zpub

from encmc_cli.cli.render import described
from encmc_cli.net import controller_service, memory_service
from encmc_cli.net.protocol import HEADER, MAGIC, MAX_META, VERSION, Kind, Message, ProtocolError, decode
from encmc_cli.net.transport import Client, Server, TransportUsageError, load_identity, load_public

from test_memory_service import _ask, _put, _rows

tkeys, services = netkit.tkeys, netkit.services


def _frames(meta: bytes, body: bytes) -> list[bytes]:
    return [HEADER.pack(MAGIC, VERSION, Kind.STEP, 0, bytes(16), 1), meta, body]


def test_decode_refuses_a_body_or_a_json_part_beyond_its_bound() -> None:
    assert len(decode(_frames(b"{}", bytes(100)), 100).body) == 100  # at the bound: taken
    with pytest.raises(ProtocolError, match="the body has 101 bytes \\(at most 100 here\\)") as info:
        decode(_frames(b"{}", bytes(101)), 100)
    assert info.value.code == "malformed"
    meta = b'{"a": "' + b"x" * (MAX_META - 9) + b'"}'
    assert len(meta) == MAX_META and decode(_frames(meta, b""), 0).meta == {"a": "x" * (MAX_META - 9)}
    with pytest.raises(ProtocolError, match=f"the JSON part has {MAX_META + 1} bytes") as info:
        decode(_frames(meta + b" ", b""), 0)
    assert info.value.code == "malformed"


@pytest.mark.parametrize("kind, limit", [("controller", controller_service.MAX_FRAME),
                                         ("memory", memory_service.MAX_FRAME)])
def test_a_frame_beyond_the_limit_is_dropped_unread_and_the_service_keeps_serving(kind, limit, tkeys, services,
                                                                                   tmp_path) -> None:
    args = ("--root", str(tmp_path)) if kind == "memory" else ()
    service = services(kind, tkeys[kind], *args)
    client = raw_client(service.address, tkeys[kind], tkeys["robot"])
    client.wait_connected(10, "--key")
    client.socket.send_multipart(_frames(b"{}", bytes(limit + 1)))
    assert not client.socket.poll(3000), "a frame beyond MAXMSGSIZE was read and answered"
    client.close()
    again = raw_client(service.address, tkeys[kind], tkeys["robot"])  # the service still serves
    again.wait_connected(10, "--key")
    again.socket.send_multipart(_frames(b"{}", b""))
    assert again.socket.poll(10000), "no reply after the oversized frame"
    reply = decode(again.socket.recv_multipart(), 1 << 26)
    assert reply.kind == Kind.ERROR  # a STEP of no session: answered, not fatal
    again.close()
    assert service.proc.poll() is None and "Traceback" not in service.text()


def test_a_reply_beyond_the_clients_limit_is_dropped_unread(tkeys) -> None:
    """A client is protected from a hostile service the same way: its socket reads no frame above its limit."""
    server = Server(f"tcp://{LOOPBACK}:{free_port()}", load_identity(zkey(tkeys["controller"])), None, 1 << 20)
    try:
        def clients_limit(max_message: int, reply_bytes: int) -> bool:
            client = Client(server.endpoint, load_public(zpub(tkeys["controller"])),
                            load_identity(zkey(tkeys["robot"])), max_message)
            try:
                client.wait_connected(10, "--key")
                client.socket.send_multipart(_frames(b"{}", b""))
                assert server.socket.poll(10000)
                route, *_ = server.socket.recv_multipart()
                server.socket.send_multipart([route, *_frames(b"{}", bytes(reply_bytes))])
                return bool(client.socket.poll(2000))
            finally:
                client.close()

        assert clients_limit(1 << 16, (1 << 16) - 64)  # within its limit (CURVE's framing counts): read
        assert not clients_limit(1 << 16, (1 << 16) + 1)  # beyond: dropped
    finally:
        server.close()


def test_a_second_client_key_cannot_touch_the_first_ones_upload(sk128, tkeys, services, tmp_path) -> None:
    root = tmp_path / "root"
    root.mkdir()
    memory = services("memory", tkeys["memory"], "--root", str(root), "--allow", str(zpub(tkeys["robot"])),
                      "--allow", str(zpub(tkeys["stranger"])))
    owner = raw_client(memory.address, tkeys["memory"], tkeys["robot"])
    other = raw_client(memory.address, tkeys["memory"], tkeys["stranger"])  # admitted, but another key
    owner.wait_connected(10, "--memory-key"), other.wait_connected(10, "--memory-key")
    put = _put(sk128, "mine")
    assert _ask(owner, put).kind == Kind.ACK
    for attempt in (Message(Kind.ROWS, put.session, 1, {"rows": 4}, _rows(sk128, 4)),
                    Message(Kind.COMMIT, put.session, 1, {"rows": 0}),
                    Message(Kind.ABORT, put.session, 1)):
        reply = _ask(other, attempt)
        assert reply.kind == Kind.ERROR and reply.meta["code"] == "unknown-session", (attempt.kind, reply.meta)
    # the owner's upload is untouched by all that: its first block is still block 1, and it is stored
    assert _ask(owner, Message(Kind.ROWS, put.session, 1, {"rows": 4}, _rows(sk128, 4))).kind == Kind.ACK
    stored = _ask(owner, Message(Kind.COMMIT, put.session, 2, {"rows": 4}))
    assert stored.kind == Kind.STORED and stored.meta["steps"] == 4, stored.meta
    assert kept(root) == ["mine.h5"]
    owner.close(), other.close()


@pytest.fixture
def resolver(monkeypatch):
    """Names that resolve as a test says (the system's resolver is the process boundary); others as usual."""
    names: dict[str, list[str]] = {}
    real = socket.getaddrinfo

    def getaddrinfo(host, *args, **kwargs):
        if host in names:
            return [(socket.AF_INET6 if ":" in a else socket.AF_INET, socket.SOCK_STREAM, socket.IPPROTO_TCP, "",
                     (a, 0)) for a in names[host]]
        return real(host, *args, **kwargs)

    monkeypatch.setattr(socket, "getaddrinfo", getaddrinfo)
    return names


@pytest.mark.parametrize("addresses", [[LOOPBACK, "192.0.2.7"], ["::1", "2001:db8::7"], ["192.0.2.7", LOOPBACK]],
                         ids=["v4", "v6", "public-first"])
def test_a_name_that_resolves_to_loopback_and_a_public_address_is_refused_without_allow(resolver, tkeys,
                                                                                      addresses) -> None:
    """Refused before any socket is bound (192.0.2.0/24 and 2001:db8::/32 are documentation ranges: never bound)."""
    resolver["both.test"] = addresses
    with pytest.raises(TransportUsageError, match="refusing to listen on both.test without allow") as refused:
        Server(f"tcp://both.test:{free_port()}", load_identity(zkey(tkeys["controller"])), None, 1 << 20)
    assert "without --allow" in described(refused.value)[0]  # the command line names its flag
    resolver["loop.test"] = [LOOPBACK]
    server = Server(f"tcp://loop.test:{free_port()}", load_identity(zkey(tkeys["controller"])), None, 1 << 20)
    assert server.endpoint.startswith(f"tcp://{LOOPBACK}:")
    server.close()


def test_a_name_of_several_loopback_addresses_listens_on_the_first_it_resolves_to(resolver, tkeys) -> None:
    """The address checked is the address bound: the first of the name's (as the system's resolver orders them)."""
    resolver["both.loop.test"] = [LOOPBACK, "127.0.0.2"]
    server = Server(f"tcp://both.loop.test:{free_port()}", load_identity(zkey(tkeys["controller"])), None, 1 << 20)
    assert server.endpoint.startswith(f"tcp://{LOOPBACK}:")
    server.close()


def _has_ipv6_loopback() -> bool:
    try:
        with socket.socket(socket.AF_INET6) as probe:
            probe.bind(("::1", 0))
        return True
    except OSError:
        return False


@pytest.mark.skipif(not _has_ipv6_loopback(), reason="this machine has no IPv6 loopback")
def test_a_service_listens_on_the_ipv6_loopback_and_a_client_reaches_it(tkeys) -> None:
    """``tcp://[::1]:PORT`` passes the loopback rule, so it must also bind and connect (libzmq needs its IPv6
    option for an IPv6 literal, both sides), and a message crosses both ways."""
    server = Server(f"tcp://[::1]:{free_port()}", load_identity(zkey(tkeys["controller"])), None, 1 << 20)
    try:
        assert server.endpoint.startswith("tcp://[::1]:")
        client = Client(server.endpoint, load_public(zpub(tkeys["controller"])), load_identity(zkey(tkeys["robot"])),
                        1 << 20)
        try:
            client.wait_connected(10, "--key")
            client.socket.send_multipart(_frames(b"{}", b"ping"))
            assert server.socket.poll(10000)
            route, *frames = server.socket.recv_multipart()
            assert decode(frames, 1 << 10).body == b"ping"
            server.socket.send_multipart([route, *_frames(b"{}", b"pong")])
            assert client.socket.poll(10000)
            assert decode(client.socket.recv_multipart(), 1 << 10).body == b"pong"
        finally:
            client.close()
    finally:
        server.close()


def test_closing_gives_the_last_messages_the_linger_asked_in_seconds(tkeys, monkeypatch) -> None:
    """close(linger=s) hands libzmq s * 1000 ms to send what is queued (a client's CLOSE, a stopping memory's
    word to its uploaders): a unit slip would drop them (s / 1000) or hold a stopping process (s * 10^6)."""
    import zmq

    closed: dict[int, int | None] = {}
    original = zmq.Socket.close

    def close(self, linger=None):  # noqa: ANN001, ANN202
        closed.setdefault(id(self), linger)
        return original(self, linger=linger)

    server = Server(f"tcp://{LOOPBACK}:{free_port()}", load_identity(zkey(tkeys["controller"])), None, 1 << 20)
    client = Client(server.endpoint, load_public(zpub(tkeys["controller"])), load_identity(zkey(tkeys["robot"])),
                    1 << 20)
    client.wait_connected(10, "--key")
    monkeypatch.setattr(zmq.Socket, "close", close)
    sockets = id(client.socket), id(client.monitor), id(server.socket)
    client.close(linger=0.25)
    server.close(linger=0.5)
    assert [closed[s] for s in sockets] == [250, 0, 500]  # the monitor only receives: nothing to linger for
