"""What both services share: the receive loop, and one reply for every message whatever goes wrong in it."""

from __future__ import annotations

import sys
from collections.abc import Callable

import zmq

from encmc_cli.errors import EncmcError
from encmc_cli.net.protocol import FRESH_BITS, Message, ProtocolError, decode, error
from encmc_cli.net.transport import Server


def stderr_log(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


class Service:
    """A ROUTER service: :meth:`serve` receives messages and :meth:`handle` answers each one, never raising.

    Subclasses give ``MAX_FRAME`` and implement :meth:`answer` (the reply, or None where the reply comes later)
    and :meth:`housekeeping` (run at least every ``TICK`` seconds) and :meth:`shutdown`."""

    MAX_FRAME = 1 << 20
    TICK = 0.1

    def __init__(self, server: Server, log: Callable[[str], None] = stderr_log, fresh_bits: int = FRESH_BITS) -> None:
        self.server, self.log = server, log
        self.fresh_bits = fresh_bits  # the largest fresh group it verifies from a peer (protocol.public_key)

    def serve(self, should_stop: Callable[[], bool] = lambda: False) -> None:
        """Answer messages until ``should_stop()`` (checked every TICK seconds)."""
        sock = self.server.socket
        try:
            while not should_stop():
                if sock.poll(int(self.TICK * 1000)):
                    for _ in range(1000):  # then housekeeping, even under a flood
                        try:
                            frames = sock.recv_multipart(zmq.NOBLOCK, copy=False)
                        except zmq.Again:
                            break
                        self.handle(frames)
                self.housekeeping()
        finally:
            self.shutdown()

    def handle(self, frames: list) -> None:
        """[routing id, header, fields, body] -> at most one reply. An ERROR names the session and step of the
        message it answers, where its header could be read; a bug is logged and answered, never fatal."""
        route = frames[0].bytes
        owner = (frames[-1].get("User-Id") or "").encode() if len(frames) > 1 else b""
        msg = None
        where: tuple[bytes, int] | tuple[()] = ()
        try:
            msg = decode(frames[1:], self.MAX_FRAME)
            where = (msg.session, msg.step)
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
