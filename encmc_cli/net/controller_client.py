"""The plant side's end of a remote controller side: Enc(Φ) sent once, each step's ciphertexts sent and the
products received over an authenticated connection (:mod:`encmc_cli.net.transport`).

:class:`RemoteController` has the in-process controller side's ``submit``/``collect`` (both arms' requests
leave before either reply is awaited). A reply that does not come by the deadline, an ERROR, or a reply that
fails its checks is a :class:`ControllerMiss`: the loop commands zero current for that period and counts it
(:mod:`encmc_cli.loops.faults`). Late replies of earlier steps are recognised by their step counter and dropped.
After the service restarts (its answer: unknown session) the next step opens a new session first.

The products' gains and magnitude bounds are never taken from the wire: the plant side computes them from its own
Enc(Φ) and ξ (:meth:`Multiplier.product_metadata`), so a service cannot make Dec+ decode with other gains.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import zmq

from encmc_cli.config import default
from encmc_cli.crypto import elgamal
from encmc_cli.crypto.elgamal import CipherArray, SecondComponents
from encmc_cli.crypto.public import PublicKey, public_fields
from encmc_cli.errors import ControllerMiss, EncmcError
from encmc_cli.memory.format import width
from encmc_cli.net.controller_service import MAX_FRAME
from encmc_cli.net.protocol import Kind, Message, ProtocolError, decode, second_rows_of
from encmc_cli.net.transport import Client, Identity, TransportUsageError, load_identity, load_public


class ControllerLink:
    """One authenticated connection to a controller service, shared by the sessions of one plant computer."""

    def __init__(self, address: str, server_key: bytes, public_key: PublicKey, identity: Identity | None = None,
                 connect_timeout: float = default("net.connect_timeout")) -> None:
        self.public_key = public_key
        self.client = Client(address, server_key, identity, MAX_FRAME)
        self.client.wait_connected(connect_timeout, "«controller_key»")
        self.address = address
        self.inbox: dict[bytes, list[Message]] = {}  # replies not yet asked for, of the open sessions only

    #: Replies kept per session that nobody has asked for yet (late ones beyond these are dropped).
    INBOX = 64

    def register(self, session: bytes, previous: bytes = b"") -> None:
        """``session`` is open on this link (replacing ``previous``, whose late replies are of no use now)."""
        self.inbox.pop(previous, None)
        self.inbox[session] = []

    @property
    def closed(self) -> bool:
        return self.client.socket.closed

    def send(self, msg: Message) -> None:
        try:
            self.client.socket.send_multipart(msg.frames(), zmq.NOBLOCK, copy=False)
        except zmq.Again:  # no connection up (IMMEDIATE): the step's reply will be missed, and counted
            pass

    def receive(self, session: bytes, deadline: float) -> Message | None:
        """The next message of ``session`` before ``deadline`` (time.perf_counter), or None. Messages of sessions
        this link did not open are dropped unread (a service cannot fill the plant side's memory)."""
        while True:
            queued = self.inbox.get(session)
            if queued:
                return queued.pop(0)
            left = deadline - time.perf_counter()
            if left <= 0 or not self.client.socket.poll(max(0, int(left * 1000 + 0.999))):
                self.client.events()  # a refused key is one line, not a string of misses
                return None
            frames = self.client.socket.recv_multipart(copy=False)
            try:
                msg = decode(frames, MAX_FRAME)
            except ProtocolError:  # not a message: as if nothing came
                continue
            queue = self.inbox.get(msg.session)
            if queue is not None:
                queue.append(msg)
                del queue[: -self.INBOX]

    def controller(self, phi: CipherArray, cols: np.ndarray, timeout: float,
                   deadline: Callable[[], float] | None = None) -> RemoteController:
        """A remote controller side for one arm (a session of its own on this connection)."""
        return RemoteController(self, phi, cols, timeout, deadline)

    def close(self) -> None:
        self.client.close()


class _RemoteSession:
    """What both schemes' sessions on a controller service share: the session id, the step counter, the reply's
    deadline, the wait for it and the end of the session."""

    def __init__(self, link: ControllerLink, timeout: float, deadline: Callable[[], float] | None) -> None:
        self.link, self.timeout, self.deadline = link, timeout, deadline
        self.session = b""
        self.opened = False
        self.step = 0

    def _new_session(self) -> None:
        previous, self.session = self.session, secrets.token_bytes(16)
        self.link.register(self.session, previous)

    def _due(self) -> float:
        """When the next step's reply is due: the period's deadline on the wall clock (``deadline()``), else within
        ``timeout``."""
        return self.deadline() if self.deadline is not None else time.perf_counter() + self.timeout

    def _reply(self, step: int, deadline: float) -> Message:
        """The PRODUCTS message answering ``step``, or :class:`ControllerMiss`; an ERROR that ends the session
        makes the next step open a new one, and one refusing the session outright is an EncmcError."""
        while True:
            msg = self.link.receive(self.session, deadline)
            if msg is None:
                raise ControllerMiss("no reply from the controller side by the period's deadline")
            if msg.kind == Kind.OPENED:
                continue
            if msg.kind == Kind.ERROR:
                code, text = str(msg.meta.get("code", "")), str(msg.meta.get("message", ""))[:200]
                if code == "unknown-session" or msg.step == 0:
                    self.opened = False  # the service lost or refused the session: the next step opens a new one
                if code in ("refused", "busy", "version", "unexpected", "malformed") and msg.step == 0:
                    raise EncmcError(f"the controller service at {self.link.address} refused the session: {text}",
                                     "check that the address is a controller service's ('encmc serve controller'), "
                                     "the key size and gains, and the service's limits")
                if msg.step in (0, step):
                    raise ControllerMiss(f"the controller side refused the step ({code}: {text})")
                continue
            if msg.kind == Kind.PRODUCTS and msg.step == step:  # else a late reply of an earlier step (counted)
                return msg

    def close(self) -> None:
        """End the session on the service (best effort: an unanswered CLOSE expires there)."""
        if self.opened and not self.link.closed:
            self.link.send(Message(Kind.CLOSE, self.session, self.step + 1))
            self.opened = False


class RemoteController(_RemoteSession):
    """One arm's controller side on a service: the in-process ControllerSide's ``submit`` and ``collect``."""

    def __init__(self, link: ControllerLink, phi: CipherArray, cols: np.ndarray, timeout: float,
                 deadline: Callable[[], float] | None = None) -> None:
        from encmc_cli.roles.controller import ControllerSide

        super().__init__(link, timeout, deadline)
        self.phi = phi
        self.gather = ControllerSide(phi, cols, fast=False).gather
        self._metadata = elgamal.Multiplier(phi, self.gather, second_only=True)  # for the products' metadata
        self.w = width(link.public_key)
        self._expected: tuple[int, float, np.ndarray, np.ndarray] | None = None

    def _open(self, joined: CipherArray) -> None:
        self._new_session()
        pk_fields = public_fields(self.link.public_key)
        meta = {"public_key": pk_fields, "entries": self.phi.size, "xi_entries": joined.size,
                "phi_gain": self.phi.gain.ravel().tolist(), "phi_bits": self.phi.magnitude_bits.ravel().tolist(),
                "gather": self.gather.tolist(), "xi_gain": joined.gain.tolist(),
                "xi_bits": joined.magnitude_bits.tolist()}
        self.link.send(Message(Kind.OPEN, self.session, 0, meta, self.phi.rows(self.w).data))
        self.opened, self._xi_meta = True, (joined.gain.tobytes(), joined.magnitude_bits.tobytes())

    def submit(self, own: CipherArray, other: CipherArray) -> None:
        joined = elgamal.concatenate([own, other])
        if not self.opened or self._xi_meta != (joined.gain.tobytes(), joined.magnitude_bits.tobytes()):
            self._open(joined)
        gain, bits = self._metadata.product_metadata(joined)
        self.step += 1
        self._expected = (self.step, self._due(), gain, bits)
        self.link.send(Message(Kind.STEP, self.session, self.step, body=joined.rows(self.w).data))

    def collect(self) -> SecondComponents:
        """The products of the last submit (their second components), checked, or :class:`ControllerMiss`."""
        step, deadline, gain, bits = self._expected
        msg = self._reply(step, deadline)
        try:
            rows = second_rows_of(msg.body, self.phi.size, self.w)
        except ProtocolError as exc:
            raise ControllerMiss(f"the controller side's reply to step {step} is malformed: {exc.what}") from None
        return SecondComponents.from_rows(self.phi.group, rows, self.phi.shape, gain, bits)


class RemoteLatticeController(_RemoteSession):
    """The lattice scheme's controller side on a service, for every joint of the arms one plant side packs
    (roles/lattice_plant.py): Enc(Φ) and the relinearization keys sent at OPEN (the service gets no encryption
    key and no rotation key: a step's product needs neither); each step the serialized Enc(ξ) there and the
    serialized product back, which the plant side compares with its own, byte for byte, before decrypting."""

    #: The loop's exchange passes serializations (loops/lattice.LatticeExchange).
    takes_bytes = True

    def __init__(self, link: ControllerLink, plant: Any, timeout: float,
                 deadline: Callable[[], float] | None = None) -> None:
        super().__init__(link, timeout, deadline)
        self.plant = plant
        self._due_step: tuple[int, float] | None = None

    def _open(self) -> None:
        self._new_session()
        public = self.plant.public
        relin, phi = public.material["relin_keys"], public.ciphertext_bytes(self.plant.enc_phi)
        meta = {"scheme": "ckks", "parameters": public.params.name, "primes": [hex(p) for p in public.primes],
                "relin_bytes": len(relin), "phi_bytes": len(phi)}
        self.link.send(Message(Kind.OPEN, self.session, 0, meta, relin + phi))
        self.opened = True

    def submit(self, xi: bytes) -> None:
        if not self.opened:
            self._open()
        self.step += 1
        self._due_step = (self.step, self._due())
        self.link.send(Message(Kind.STEP, self.session, self.step, body=xi))

    def collect(self) -> bytes:
        """The serialized product of the last submit, or :class:`ControllerMiss` (its content is the plant side's
        to check)."""
        step, deadline = self._due_step
        body = self._reply(step, deadline).body
        if not 0 < len(body) <= MAX_LATTICE_REPLY:
            raise ControllerMiss(f"the controller side's reply to step {step} is {len(body)} bytes")
        return bytes(body)


#: The largest product a plant side reads back (a ckks-8192 product at level 0 is about 130 KB).
MAX_LATTICE_REPLY = 4 << 20


class RemoteFactory:
    """A loop's controller factory (:data:`encmc_cli.loops.faults.ControllerFactory`) whose controller sides are
    sessions on one link: called with Enc(Φ) and its columns, an ElGamal arm's; :meth:`lattice`, the lattice
    scheme's session for every joint of the arms a plant side packs."""

    def __init__(self, link: ControllerLink, timeout: float, deadline: Callable[[], float] | None) -> None:
        self.link, self.timeout, self.deadline = link, timeout, deadline

    def __call__(self, phi: CipherArray, cols: np.ndarray) -> RemoteController:
        return self.link.controller(phi, cols, self.timeout, self.deadline)

    def lattice(self, plant: Any) -> RemoteLatticeController:
        return RemoteLatticeController(self.link, plant, self.timeout, self.deadline)


@contextlib.contextmanager
def remote_controllers(address: str, server_key: str | os.PathLike[str] | None, public_key: PublicKey,
                       timeout: float, identity: str | os.PathLike[str] | None = None,
                       deadline: Callable[[], float] | None = None,
                       ) -> Iterator[RemoteFactory]:
    """A loop's controller factory (:data:`encmc_cli.loops.faults.ControllerFactory`) whose controller sides are
    sessions on the service at ``address``, over one connection that is authenticated before the loop starts;
    ``server_key`` is the service's .zpub, ``identity`` this client's .zkey (None: a key for this run only);
    ``deadline()``, where given, is when each step's reply is due (time.perf_counter), instead of ``timeout``."""
    if server_key is None:
        raise TransportUsageError("«controller» needs the service's public transport key",
                                  "give «controller_key» SERVICE.zpub (written by 'encmc keygen --transport')")
    link = ControllerLink(address, load_public(server_key), public_key,
                          load_identity(identity) if identity is not None else None)
    try:
        yield RemoteFactory(link, timeout, deadline)
    finally:
        link.close()
