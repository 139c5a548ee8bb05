"""The transport's own rules, each at its edge (net/transport.py): addresses and ports, what a name resolves to,
who the authenticator admits, and the transport key files' checks."""

from __future__ import annotations

import socket
import time
from pathlib import Path

import pytest
import zmq

from encmc_cli.cli.render import described
from encmc_cli.net.transport import (AddressError, Client, Identity, Server, TransportError, _Allowed,
                                     generate_transport_keys, load_identity, load_public, parse_endpoint, resolve,
                                     transport_key_paths)


@pytest.mark.parametrize("address, expected", [
    ("tcp://127.0.0.1:1", ("127.0.0.1", 1)), ("tcp://127.0.0.1:65535", ("127.0.0.1", 65535)),
    ("tcp://[::1]:7301", ("::1", 7301)), ("tcp://robot-1.lab:80", ("robot-1.lab", 80)),
    ("  tcp://127.0.0.1:7301 ", ("127.0.0.1", 7301)),
])
def test_an_address_is_tcp_host_port_with_a_port_of_1_to_65535(address: str, expected) -> None:
    assert parse_endpoint(address, "--memory") == expected


@pytest.mark.parametrize("address", ["tcp://127.0.0.1:0", "tcp://127.0.0.1:65536", "tcp://127.0.0.1:123456",
                                     "udp://127.0.0.1:7301", "127.0.0.1:7301", "tcp://127.0.0.1", "tcp://a b:1",
                                     "tcp://127.0.0.1:-1", "tcp://127.0.0.1:7301/x"])
def test_anything_else_is_refused_in_one_line_naming_the_option(address: str) -> None:
    with pytest.raises(AddressError, match=f"--memory '{address}' is not an address of the form tcp://HOST:PORT "
                                           "\\(port 1 to 65535\\)"):
        parse_endpoint(address, "--memory")


def test_a_listening_service_may_take_port_0_and_nothing_beyond_65535() -> None:
    assert parse_endpoint("tcp://127.0.0.1:0", "--listen", any_port=True) == ("127.0.0.1", 0)
    with pytest.raises(AddressError, match="\\(port 0 to 65535\\)"):
        parse_endpoint("tcp://127.0.0.1:65536", "--listen", any_port=True)


def test_a_name_resolves_to_its_literals_once_each_without_scope(monkeypatch) -> None:
    answers = [(socket.AF_INET6, 1, 6, "", ("fe80::1%eth0", 0, 0, 2)), (socket.AF_INET, 1, 6, "", ("127.0.0.1", 0)),
               (socket.AF_INET6, 1, 6, "", ("fe80::1%eth0", 0, 0, 2)), (socket.AF_INET, 1, 6, "", ("127.0.0.2", 0))]
    monkeypatch.setattr(socket, "getaddrinfo", lambda host, port, proto=0: answers)
    assert resolve("robot.test") == ["fe80::1", "127.0.0.1", "127.0.0.2"]


def test_a_name_that_does_not_resolve_is_one_line(monkeypatch) -> None:
    def fails(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        raise socket.gaierror("no such name")
    monkeypatch.setattr(socket, "getaddrinfo", fails)
    with pytest.raises(TransportError, match="cannot resolve 'nowhere.test'"):
        resolve("nowhere.test")


def test_the_authenticator_admits_the_allowed_keys_only_and_says_whom_it_refused() -> None:
    """pyzmq's authenticator asks with the client's key in Z85 (zmq/auth/base.py); a binary key is taken too."""
    public, _ = zmq.curve_keypair()
    other, _ = zmq.curve_keypair()
    said: list[str] = []
    gate = _Allowed({public}, said.append)
    assert gate.callback("*", public) is True and gate.callback("*", zmq.utils.z85.decode(public)) is True
    assert said == []
    assert gate.callback("*", other) is False
    assert said == [f"refused a client whose key is not allowed ({other.decode()[:8]}…)"]
    assert _Allowed(None, said.append).callback("*", other) is True and len(said) == 1


def test_a_transport_key_pair_loads_both_ways_and_each_file_is_refused_where_the_other_is_needed(tmp_path) -> None:
    pub, key = generate_transport_keys(tmp_path / "robot")
    assert (pub, key) == transport_key_paths(tmp_path / "robot")
    assert key.stat().st_mode & 0o777 == 0o600 and pub.stat().st_mode & 0o777 == 0o644
    identity = load_identity(key)
    assert isinstance(identity, Identity) and load_public(pub) == identity.public
    assert zmq.curve_public(identity.secret) == identity.public
    with pytest.raises(TransportError, match="is a public transport key; --identity needs the secret one"):
        load_identity(pub)
    with pytest.raises(TransportError, match="is a secret transport key; this needs the other party's public one"):
        load_public(key)


def test_a_public_key_renamed_to_a_secret_one_is_not_an_identity(tmp_path: Path) -> None:
    """A .zpub's content under a .zkey name (public half only, mode 0600): not a secret transport key."""
    pub, _ = generate_transport_keys(tmp_path / "a")
    renamed = tmp_path / "renamed.zkey"
    renamed.write_bytes(pub.read_bytes())
    renamed.chmod(0o600)
    with pytest.raises(TransportError, match="is not a secret transport key"):
        load_identity(renamed)


def test_a_secret_key_file_whose_halves_do_not_match_is_corrupt(tmp_path: Path) -> None:
    _, key = generate_transport_keys(tmp_path / "a")
    _, other = generate_transport_keys(tmp_path / "b")
    mine, theirs = key.read_text().splitlines(), other.read_text().splitlines()
    mixed = [line if "secret-key" not in line else next(t for t in theirs if "secret-key" in t) for line in mine]
    key.write_text("\n".join(mixed) + "\n")
    with pytest.raises(TransportError, match="its public key does not match its secret key"):
        load_identity(key)


@pytest.mark.parametrize("content", [b"", b"not a key\n", b'public-key = "short"\n',
                                     b'    public-key = "' + b"~" * 40 + b'"\n'])
def test_a_file_without_a_z85_public_key_is_not_a_transport_key(tmp_path: Path, content: bytes) -> None:
    path = tmp_path / "x.zpub"
    path.write_bytes(content)
    with pytest.raises(TransportError, match="is not a transport key file"):
        load_public(path)
    secret = tmp_path / "x.zkey"
    secret.write_bytes(content)
    secret.chmod(0o600)
    with pytest.raises(TransportError, match="is not a secret transport key"):
        load_identity(secret)


def test_a_public_key_with_a_bad_z85_character_is_refused(tmp_path: Path) -> None:
    pub, _ = generate_transport_keys(tmp_path / "a")
    text = pub.read_text()
    start = text.index('public-key = "') + len('public-key = "')
    pub.write_text(text[:start] + "0" * 39 + "~" + text[start + 40:])  # '~' is not a Z85 digit
    with pytest.raises(TransportError, match="is not a transport key file"):
        load_public(pub)


def test_a_key_of_z85_digits_whose_value_overflows_is_not_a_transport_key(tmp_path: Path) -> None:
    """'#' is a Z85 digit, but five of them exceed 2^32: pyzmq's decoder fails in struct (not with a
    ValueError), which reached the command line as an internal error."""
    path = tmp_path / "x.zpub"
    path.write_text('curve\n    public-key = "' + "#" * 40 + '"\n')
    with pytest.raises(TransportError, match="is not a transport key file"):
        load_public(path)


def test_a_transport_key_pair_is_not_overwritten_without_force(tmp_path: Path) -> None:
    pub, key = generate_transport_keys(tmp_path / "robot")
    before = pub.read_bytes(), key.read_bytes()
    with pytest.raises(Exception, match="already exists") as info:
        generate_transport_keys(tmp_path / "robot")
    assert info.value.parameters == ["force"] and "--force" in described(info.value)[1]
    assert (pub.read_bytes(), key.read_bytes()) == before
    generate_transport_keys(tmp_path / "robot", force=True)
    assert pub.read_bytes() != before[0] and load_identity(key).public == load_public(pub)
    assert key.stat().st_mode & 0o777 == 0o600


def test_a_log_only_when_there_is_one() -> None:
    """A service without a log (a test's, an embedding's) still refuses quietly."""
    public, _ = zmq.curve_keypair()
    other, _ = zmq.curve_keypair()
    assert _Allowed({public}, None).callback("*", other) is False


@pytest.fixture
def pair(tmp_path: Path):
    """A Server and a Client of it on 127.0.0.1, with real CURVE keys; closed at the end."""
    generate_transport_keys(tmp_path / "service")
    generate_transport_keys(tmp_path / "client")
    port = socket.socket()
    port.bind(("127.0.0.1", 0))
    address = f"tcp://127.0.0.1:{port.getsockname()[1]}"
    port.close()
    server = Server(address, load_identity(tmp_path / "service.zkey"), None, 1 << 20)
    client = Client(server.endpoint, load_public(tmp_path / "service.zpub"), load_identity(tmp_path / "client.zkey"),
                    1 << 16)
    yield server, client
    client.close()
    server.close()


def test_the_sockets_are_set_as_the_transport_promises(pair) -> None:
    """Each option is a rule of the transport (its comments say why): no linger on a vanished peer, a low
    high-water mark (what one admitted client can make the service buffer), the frame limit, nothing queued for
    a connection that is not up, a restarted service found again within 0.2 s."""
    server, client = pair
    s, c = server.socket, client.socket
    assert (s.getsockopt(zmq.LINGER), s.getsockopt(zmq.SNDHWM), s.getsockopt(zmq.RCVHWM)) == (0, 100, 100)
    assert (s.getsockopt(zmq.MAXMSGSIZE), s.getsockopt(zmq.IPV6), s.getsockopt(zmq.CURVE_SERVER)) == (1 << 20, 0, 1)
    assert (c.getsockopt(zmq.LINGER), c.getsockopt(zmq.MAXMSGSIZE), c.getsockopt(zmq.IPV6)) == (0, 1 << 16, 0)
    assert (c.getsockopt(zmq.IMMEDIATE), c.getsockopt(zmq.RECONNECT_IVL), c.getsockopt(zmq.RECONNECT_IVL_MAX)) == (
        1, 100, 200)


def test_the_client_watches_handshakes_and_disconnections_only(pair) -> None:
    """The monitor reports what wait_connected and the loss of a service turn on, and nothing else (no
    connect, connect-delayed or retried events to wade through)."""
    server, client = pair
    client.wait_connected(10, "--key")
    assert client.connected
    server.close()
    deadline = time.monotonic() + 10
    seen: list[int] = []
    while client.connected and time.monotonic() < deadline:
        client.monitor.poll(100)
        seen += client.events()
    assert not client.connected and zmq.EVENT_DISCONNECTED in seen
    time.sleep(0.5)  # reconnection attempts to the closed port: none of them is reported
    seen += client.events()
    watched = {zmq.EVENT_HANDSHAKE_SUCCEEDED, zmq.EVENT_HANDSHAKE_FAILED_AUTH, zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL,
               zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL, zmq.EVENT_DISCONNECTED}
    assert set(seen) <= watched, seen


def test_no_connection_within_the_timeout_is_one_line_naming_the_key_option(tmp_path: Path) -> None:
    generate_transport_keys(tmp_path / "service")
    port = socket.socket()
    port.bind(("127.0.0.1", 0))  # bound, not listening: nothing answers there
    client = Client(f"tcp://127.0.0.1:{port.getsockname()[1]}", load_public(tmp_path / "service.zpub"), None, 1 << 16)
    started = time.monotonic()
    with pytest.raises(TransportError) as info:
        client.wait_connected(0.5, "--memory-key")
    port.close()
    assert 0.5 <= time.monotonic() - started < 5
    assert info.value.what == f"no authenticated connection to {client.address} within 0.5 s"
    assert info.value.fix == "check that the service runs there and that --memory-key is its .zpub"
    assert client.socket.closed


def test_a_transport_key_pair_is_a_value() -> None:
    """An Identity cannot be changed once made (it is handed to sockets and kept by services)."""
    import dataclasses

    identity = Identity.ephemeral()
    with pytest.raises(dataclasses.FrozenInstanceError):
        identity.secret = b"x" * 40  # type: ignore[misc]


def test_each_transport_key_file_says_what_to_do_with_it(tmp_path: Path) -> None:
    """The comment heading each file tells a reader which one to keep and which one to give away."""
    pub, key = generate_transport_keys(tmp_path / "robot")
    assert "public: give it to the other party" in pub.read_text() and "secret" not in pub.read_text()
    assert "secret: keep it private (mode 0600)" in key.read_text()
