"""The services' transport: ZeroMQ sockets, every connection authenticated and encrypted with CURVE.

CURVE (RFC 26 of the ZeroMQ project, CurveZMQ) is Curve25519 key agreement with authenticated encryption of
every frame: a party without the service's public key cannot even complete a handshake, nobody on the path can
read, alter, replay or reorder a frame within a connection, and the service admits only the client keys it was
given (``--allow``), checked by a ZAP handler before any frame of the client reaches the service.

Transport keys are a pair of files: ``NAME.zpub`` (the public key) and ``NAME.zkey`` (the secret key, mode 0600,
read only if it is a regular file of this user's that nobody else can read), both in ZeroMQ's certificate
format (``zmq.auth.load_certificate`` and ``curve_keygen`` understand them).

Why by hand: pyzmq gives the sockets and the authenticator; what is here is the key files' checks, the address
rules (loopback only without an allow list) and the handshake's outcome as one clear line.
"""

from __future__ import annotations

import ipaddress
import os
import re
import socket
import struct
import time
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import zmq
import zmq.auth
from zmq.auth.thread import ThreadAuthenticator

from encmc_cli.errors import EncmcError, ParameterError
from encmc_cli.infra.atomic import atomic_outputs, key_prefix
from encmc_cli.infra.safefiles import read_checked


class TransportError(EncmcError):
    """A transport key, an address or a connection is wrong or failed."""


class AddressError(TransportError, ParameterError):
    """An address that is not of the form asked for: a usage error (exit 2)."""


class TransportUsageError(TransportError, ParameterError):
    """A transport option missing, or contradicting another: a usage error (exit 2)."""


PUBLIC_SUFFIX, SECRET_SUFFIX = ".zpub", ".zkey"
_KEY_LINE = re.compile(rb'^\s*(public|secret)-key\s*=\s*"([0-9A-Za-z.\-:+=^!/*?&<>()\[\]{}@%$#]{40})"\s*$', re.M)


def transport_key_paths(prefix: str | os.PathLike[str]) -> tuple[Path, Path]:
    """``PREFIX.zpub`` and ``PREFIX.zkey``."""
    prefix = key_prefix(prefix, "robot", TransportError)
    return prefix.with_name(prefix.name + PUBLIC_SUFFIX), prefix.with_name(prefix.name + SECRET_SUFFIX)


def _certificate(public: bytes, secret: bytes | None) -> bytes:
    lines = ["#   ZeroMQ CURVE certificate, written by encmc keygen --transport",
             "#   " + ("secret: keep it private (mode 0600)" if secret else "public: give it to the other party"),
             "metadata", "curve", f'    public-key = "{public.decode()}"']
    if secret is not None:
        lines.append(f'    secret-key = "{secret.decode()}"')
    return ("\n".join(lines) + "\n").encode()


def generate_transport_keys(prefix: str | os.PathLike[str], force: bool = False) -> tuple[Path, Path]:
    """Write a new Curve25519 pair: PREFIX.zpub and PREFIX.zkey (0600), both or neither."""
    pub_path, key_path = transport_key_paths(prefix)
    public, secret = zmq.curve_keypair()
    with atomic_outputs([pub_path, key_path], force=force, modes=[0o644, 0o600]) as (pub_tmp, key_tmp):
        pub_tmp.write_bytes(_certificate(public, None))
        key_tmp.write_bytes(_certificate(public, secret))
    return pub_path, key_path


def _keys_in(path: Path, private: bool) -> dict[str, bytes]:
    raw = read_checked(path, "transport key", private, TransportError, "create one with 'encmc keygen --transport'")
    keys = {m.group(1).decode(): m.group(2) for m in _KEY_LINE.finditer(raw)}
    try:
        for value in keys.values():
            zmq.utils.z85.decode(value)
    except (ValueError, struct.error):  # Z85 digits whose value overflows 32 bits fail in struct, not as ValueError
        keys = {}
    return keys


@dataclass(frozen=True)
class Identity:
    """A party's CURVE key pair (Z85 text, as ZeroMQ takes it)."""

    public: bytes
    secret: bytes

    @classmethod
    def ephemeral(cls) -> Identity:
        """A pair made for one run (a client without ``--identity``; only services without ``--allow`` take it)."""
        return cls(*zmq.curve_keypair())


def load_identity(path: str | os.PathLike[str]) -> Identity:
    """A secret transport key file (NAME.zkey), checked for type, owner and mode before it is read."""
    path = Path(path)
    if path.suffix == PUBLIC_SUFFIX:
        raise TransportError(f"{path} is a public transport key; --identity needs the secret one",
                             f"pass the {SECRET_SUFFIX} file")
    keys = _keys_in(path, private=True)
    if "secret" not in keys or "public" not in keys:
        raise TransportError(f"{path} is not a secret transport key", "create one with 'encmc keygen --transport'")
    if zmq.curve_public(keys["secret"]) != keys["public"]:
        raise TransportError(f"{path}: its public key does not match its secret key", "the file is corrupt")
    return Identity(keys["public"], keys["secret"])


def load_public(path: str | os.PathLike[str]) -> bytes:
    """A public transport key file (NAME.zpub). A secret one (.zkey) is refused: it belongs on its owner's
    machine only, never where the other party's key is asked for."""
    path = Path(path)
    keys = _keys_in(path, private=path.suffix == SECRET_SUFFIX)
    if "secret" in keys:
        raise TransportError(f"{path} is a secret transport key; this needs the other party's public one",
                             f"pass its {PUBLIC_SUFFIX} file (keep the {SECRET_SUFFIX} where it was made)")
    if "public" not in keys:
        raise TransportError(f"{path} is not a transport key file", "pass a .zpub written by 'encmc keygen --transport'")
    return keys["public"]


# --- addresses --------------------------------------------------------------------------------------------------

_TCP = re.compile(r"^tcp://(\[[0-9a-fA-F:.]+\]|[A-Za-z0-9.\-]+):([0-9]{1,5})$")


def parse_endpoint(address: str, what: str, any_port: bool = False) -> tuple[str, int]:
    """(host, port) of ``tcp://HOST:PORT``; anything else is refused with one line. ``any_port``: port 0 is
    taken too (a service listening on a port the system chooses, which it then names)."""
    m = _TCP.match(address.strip())
    port = int(m.group(2)) if m else -1
    lowest = 0 if any_port else 1
    if not m or not lowest <= port < 65536:
        raise AddressError(f"{what} '{address}' is not an address of the form tcp://HOST:PORT (port {lowest} to "
                           "65535)", "e.g. tcp://127.0.0.1:7301")
    return m.group(1).strip("[]"), port


def resolve(host: str) -> list[str]:
    """The addresses ``host`` stands for, as literals (a name resolved once: what is checked is what is bound)."""
    try:
        infos = socket.getaddrinfo(host, None, proto=socket.IPPROTO_TCP)
    except OSError:
        raise TransportError(f"cannot resolve '{host}'", "give an IP address such as 127.0.0.1") from None
    return list(dict.fromkeys(info[4][0].split("%")[0] for info in infos))


# --- sockets ----------------------------------------------------------------------------------------------------

class _Allowed:
    """ZAP's question "may this client key in?", answered from the allow list (None: any key that completes the
    CURVE handshake, i.e. any client that knows the service's public key)."""

    def __init__(self, allowed: set[bytes] | None, log: Callable[[str], None] | None = None) -> None:
        self.allowed, self.log = allowed, log

    def callback(self, domain: str, key: bytes) -> bool:
        ok = self.allowed is None or zmq.utils.z85.encode(key) in self.allowed or key in self.allowed
        if not ok and self.log is not None:
            self.log(f"refused a client whose key is not allowed ({key.decode(errors='replace')[:8]}…)")
        return ok


class Server:
    """A ROUTER socket bound to ``address``, CURVE server with ``identity``, admitting the ``allowed`` keys."""

    def __init__(self, address: str, identity: Identity, allowed: list[bytes] | None, max_message: int,
                 log: Callable[[str], None] | None = None) -> None:
        host, port = parse_endpoint(address, "«listen»", any_port=True)
        literals = resolve(host)  # resolved once: what is checked is what is bound (libzmq does not resolve again)
        if allowed is None and not all(ipaddress.ip_address(a).is_loopback for a in literals):
            raise TransportUsageError(f"refusing to listen on {host} without «allow»: any client knowing the service's "
                                      "public key could connect", "give «allow» CLIENT.zpub for each client, or listen "
                                      "on 127.0.0.1")
        host = literals[0]
        self.public_key = identity.public
        self.context = zmq.Context()
        self.auth = ThreadAuthenticator(self.context)
        self.auth.start()
        self.allowed = _Allowed(set(allowed) if allowed is not None else None, log)
        self.auth.configure_curve_callback("*", credentials_provider=self.allowed)
        self.socket = self.context.socket(zmq.ROUTER)
        self.socket.curve_server = True
        self.socket.curve_publickey, self.socket.curve_secretkey = identity.public, identity.secret
        self.socket.setsockopt(zmq.MAXMSGSIZE, max_message)  # a larger frame drops its connection, unread
        self.socket.ipv6 = ":" in host  # libzmq binds an IPv6 literal only when told (it cannot, by default)
        self.socket.setsockopt(zmq.ROUTER_MANDATORY, 0)  # a reply to a vanished client is dropped, not an error
        self.socket.linger = 0
        # messages queued per connection: ZeroMQ bounds a frame (MAXMSGSIZE), not the frames of a message, so a
        # low mark is what bounds what one admitted client can make the service buffer
        self.socket.sndhwm = self.socket.rcvhwm = 100
        try:
            # port 0: one the system chooses ('*' to libzmq), free at the moment of the bind, with no race
            self.socket.bind(f"tcp://{host if ':' not in host else '[' + host + ']'}:{port or '*'}")
        except zmq.ZMQError as exc:
            self.close()
            raise TransportError(f"cannot listen on {address}: {exc.strerror}",
                                 "choose a free port, or stop the service that holds it") from None
        #: the address bound, with the port the system chose for port 0
        self.endpoint: str = self.socket.getsockopt_string(zmq.LAST_ENDPOINT)

    def close(self, linger: float = 0.5) -> None:
        """Close; the last replies (a stopping memory's word to its uploading clients) get ``linger`` s to leave."""
        self.socket.close(linger=int(linger * 1000))
        self.auth.stop()
        self.context.term()


class Client:
    """A DEALER socket connected to a service at ``address``, which must prove it holds ``server_key``'s secret."""

    def __init__(self, address: str, server_key: bytes, identity: Identity | None, max_message: int) -> None:
        host, port = parse_endpoint(address, "address")
        self.address = address
        self.context = zmq.Context()
        self.socket = self.context.socket(zmq.DEALER)
        identity = identity or Identity.ephemeral()
        self.socket.curve_serverkey = server_key
        self.socket.curve_publickey, self.socket.curve_secretkey = identity.public, identity.secret
        self.socket.setsockopt(zmq.MAXMSGSIZE, max_message)
        self.socket.ipv6 = ":" in host  # the service's IPv6 literal, as for its bind
        self.socket.linger = 0
        self.socket.setsockopt(zmq.IMMEDIATE, 1)  # nothing queues for a connection that is not up
        self.socket.setsockopt(zmq.RECONNECT_IVL, 100)
        self.socket.setsockopt(zmq.RECONNECT_IVL_MAX, 200)  # a restarted service is found within 0.2 s
        self.monitor = self.socket.get_monitor_socket(
            zmq.EVENT_HANDSHAKE_SUCCEEDED | zmq.EVENT_HANDSHAKE_FAILED_AUTH | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL
            | zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL | zmq.EVENT_DISCONNECTED)
        self.connected = False
        self._unclosed = weakref.finalize(self, _close_client, self.socket, self.monitor, self.context, 0)
        self.socket.connect(f"tcp://{host if ':' not in host else '[' + host + ']'}:{port}")

    def events(self) -> list[int]:
        """The socket's connection events since the last call (handshakes, disconnections)."""
        from zmq.utils.monitor import recv_monitor_message

        seen = []
        while self.monitor.poll(0):
            event = recv_monitor_message(self.monitor)["event"]
            seen.append(event)
            if event == zmq.EVENT_HANDSHAKE_SUCCEEDED:
                self.connected = True
            elif event == zmq.EVENT_DISCONNECTED:
                self.connected = False
            elif event == zmq.EVENT_HANDSHAKE_FAILED_AUTH:
                self.close(linger=0)
                raise TransportError(f"the service at {self.address} refused this client's transport key",
                                     "ask its operator to «allow» your .zpub, or pass «identity» with an allowed key")
        return seen

    def wait_connected(self, timeout: float, key_option: str) -> None:
        """Until the CURVE handshake succeeded; a refusal or ``timeout`` seconds without one is one line."""
        deadline = time.monotonic() + timeout
        while not self.connected:
            self.events()
            if self.connected:
                break
            left = deadline - time.monotonic()
            if left <= 0:
                self.close(linger=0)
                raise TransportError(f"no authenticated connection to {self.address} within {timeout:g} s",
                                     f"check that the service runs there and that {key_option} is its .zpub")
            self.monitor.poll(min(left, 0.1) * 1000)

    def close(self, linger: float = 0.2) -> None:
        """Close the connection; what is queued (a CLOSE) gets ``linger`` seconds to leave."""
        if self._unclosed.detach() is not None:
            _close_client(self.socket, self.monitor, self.context, linger)


def _close_client(dealer: zmq.Socket, monitor: zmq.Socket, context: zmq.Context, linger: float) -> None:
    """A client's sockets closed, its monitor stopped first, then its context. A client left to the garbage
    collector is closed here too (a finalizer) rather than by pyzmq's own ``Context.__del__``, which closes the
    sockets without stopping the monitor: a test run once hung for good in that ``term()``, with an unclosed client
    collected (the cause inside libzmq was not pinned down)."""
    dealer.disable_monitor()
    monitor.close(linger=0)
    dealer.close(linger=int(linger * 1000))
    context.term()
