"""What both services share: the receive loop, and one reply for every message whatever goes wrong in it."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable

import zmq

from encmc_cli.errors import EncmcError
from encmc_cli.net.protocol import FRESH_BITS, Kind, Message, ProtocolError, decode, error
from encmc_cli.net.transport import Server
from encmc_cli.net.verifier import INLINE_BITS, GroupVerifier


def stderr_log(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


class Service:
    """A ROUTER service: :meth:`serve` receives messages and :meth:`handle` answers each one, never raising.

    Subclasses give ``MAX_FRAME`` and implement :meth:`answer` (the reply, or None where the reply comes later)
    and :meth:`housekeeping` (run at least every ``TICK`` seconds) and :meth:`shutdown`."""

    MAX_FRAME = 1 << 20
    TICK = 0.1
    #: the messages that carry a client's public key, whose group is tested before they are answered
    KEYED: tuple[Kind, ...] = (Kind.OPEN, Kind.PUT)

    def __init__(self, server: Server, log: Callable[[str], None] = stderr_log, fresh_bits: int = FRESH_BITS) -> None:
        self.server, self.log = server, log
        self.fresh_bits = fresh_bits  # the largest fresh group it verifies from a peer (protocol.public_key)
        self.verifier = GroupVerifier(log)

    def serve(self, should_stop: Callable[[], bool] = lambda: False) -> None:
        """Answer messages until ``should_stop()`` (checked every TICK seconds)."""
        sock = self.server.socket
        poller = zmq.Poller()
        poller.register(sock, zmq.POLLIN)
        watched: list[int] = []  # the verifier's: a fresh group's verdict has come, or its worker has died
        if self.fresh_bits > INLINE_BITS:
            self.verifier.start()  # now, not at the first such key (a worker's start-up takes most of a second)
        try:
            while not should_stop():
                if self.verifier.fds != watched:
                    for fd in watched:
                        poller.unregister(fd)
                    watched = self.verifier.fds
                    for fd in watched:
                        poller.register(fd, zmq.POLLIN)
                if sock in dict(poller.poll(int(self.TICK * 1000))):
                    for _ in range(1000):  # then housekeeping, even under a flood
                        try:
                            frames = sock.recv_multipart(zmq.NOBLOCK, copy=False)
                        except zmq.Again:
                            break
                        self.handle(frames)
                for (route, owner, msg), failure in self.verifier.finished():
                    if failure is None:
                        self.respond(route, owner, msg)
                    else:
                        self.send(route, error("failed", failure, msg.session, msg.step))
                self.housekeeping()
        finally:
            told = False
            for route, _owner, msg in self.verifier.abandon():
                self.send(route, error("failed", "the service is stopping", msg.session, msg.step))
                told = True
            self.shutdown()
            if told:  # a client must read its reply before the connection drops (ZeroMQ discards what is unread)
                time.sleep(0.3)

    def handle(self, frames: list) -> None:
        """[routing id, header, fields, body] -> at most one reply, now or (a key of a fresh group that must be
        verified first: :mod:`encmc_cli.net.verifier`) once its group is verified."""
        route = frames[0].bytes
        owner = (frames[-1].get("User-Id") or "").encode() if len(frames) > 1 else b""
        self.respond(route, owner, frames=frames[1:])

    def respond(self, route: bytes, owner: bytes, msg: Message | None = None, frames: list | None = None) -> None:
        """Answer ``msg``, or the message in ``frames`` once decoded, never raising. An ERROR names the session
        and step of the message it answers, where its header could be read; a bug is logged and answered,
        never fatal."""
        where: tuple[bytes, int] | tuple[()] = ()
        try:
            if msg is None:
                msg = decode(frames, self.MAX_FRAME)
            where = (msg.session, msg.step)
            if self.verifier.holds(route):  # behind the client's message that waits for its group's test
                self.verifier.park(route, (route, owner, msg))
                return
            p = self.verifier.prime_to_verify(msg.meta, self.fresh_bits) if msg.kind in self.KEYED else None
            if p is not None:
                self.verifier.park(route, (route, owner, msg), p, owner)  # answered when the verdict comes
                return
            reply = self.answer(route, owner, msg)
        except ProtocolError as exc:
            reply = error(exc.code, self.said(exc), *(where or (exc.session, exc.step)))
        except EncmcError as exc:  # a key, a ciphertext or a file refused
            reply = error("refused", self.said(exc), *where)
        except OSError as exc:  # the service's own storage
            self.log(f"storage error: {exc}")
            reply = error("failed", f"the service could not read or write its files ({exc.strerror or exc})", *where)
        except Exception as exc:  # noqa: BLE001 - a bug must not take every client's service down with it
            self.log(f"internal error on a {msg.kind.name if msg else 'malformed'} message: "
                     f"{type(exc).__name__}: {exc}")
            reply = error("failed", f"internal error ({type(exc).__name__})", *where)
        if reply is not None:
            self.send(route, reply)

    def said(self, exc: EncmcError) -> str:
        """What a client hears of ``exc``: its message with the parameters still marked (the client names them)."""
        return exc.marked

    def send(self, route: bytes, reply: Message) -> None:
        self.server.socket.send_multipart([route, *reply.frames()], copy=False)

    def answer(self, route: bytes, owner: bytes, msg: Message) -> Message | None:
        raise NotImplementedError

    def housekeeping(self) -> None:
        """Periodic work: expiring idle sessions, replying for finished jobs."""

    def shutdown(self) -> None:
        """What stopping the service ends (sessions, uploads, jobs)."""
