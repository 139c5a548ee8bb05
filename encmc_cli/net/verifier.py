"""Fresh groups from a peer, verified off the thread that answers every other client (issue 35).

A key of a fresh group (a safe prime of no standard) is tested by Miller-Rabin before a service uses it: 45 ms at
1024 bits, seconds at the larger sizes a service may be started to accept (``--max-fresh-bits``). gmpy2 holds the
GIL while it tests, so a thread would stall the service (and ZeroMQ's authenticator, a thread of the same process)
as surely as its answering loop would: the test runs in a worker process of :mod:`multiprocessing`'s pool, and the
message that needs it waits, parked, while the service answers the others. The verdict goes into the process's
cache of fresh groups (:func:`encmc_cli.crypto.groups.remember_fresh_prime`); then the parked messages are answered
as if they had just arrived, and the key's check finds it there. What is written here is only that parking, its
limits, and the service loop's wake-up (a pipe the loop polls beside its socket).

Groups of at most ``INLINE_BITS`` bits (the paper's 128-bit keys) are tested where they arrive: well under a
millisecond, less than the rest of the message's handling costs.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
from collections.abc import Iterator
from typing import Any

from gmpy2 import mpz

from encmc_cli.crypto import groups
from encmc_cli.net.protocol import MAX_KEY_BITS, ProtocolError

#: Fresh groups this size or smaller are tested on the answering thread (0.8 ms at 256 bits, 8 ms at 512).
INLINE_BITS = 256

#: Different primes under test (or waiting for the worker) at once; one more is refused as busy.
MAX_PRIMES = 4

#: Messages waiting for one prime's verdict; one more is refused as busy.
MAX_WAITING = 16


def _quiet() -> None:
    """The worker ignores Ctrl-C (the service's own handler stops the service, which ends its worker)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _verdict(p: int) -> str | None:
    return groups.fresh_prime_problem(mpz(p))


class GroupVerifier:
    """Messages parked until the fresh group they carry is verified by a worker process, and those of the same
    client behind them (a client's messages are answered in the order they came: a controller's first STEP
    follows its OPEN at once)."""

    def __init__(self) -> None:
        self._read, self._write = os.pipe()
        os.set_blocking(self._read, False)
        self._pool: Any = None  # a multiprocessing Pool of one, started at the first fresh group it must test
        self._waiting: dict[int, list[tuple[bytes, Any]]] = {}  # p -> (route, message) waiting for its verdict
        self._results: dict[int, Any] = {}  # p -> its AsyncResult
        self._held: dict[bytes, list[int]] = {}  # route -> [messages parked, the prime its last one waits for]

    @property
    def fd(self) -> int:
        """A file descriptor that is readable when a verdict has come (for the service loop's poller)."""
        return self._read

    @staticmethod
    def prime_to_verify(meta: dict[str, Any], fresh_bits: int) -> int | None:
        """The p of the fresh group ``meta``'s key claims, where it needs a test no one has done yet: None for
        a named group, a malformed or out-of-bounds key (the message's own check refuses it), a small group
        or one already verified."""
        fields = meta.get("public_key")
        if not isinstance(fields, dict) or fields.get("group") != "fresh":
            return None
        text = fields.get("p")
        if not isinstance(text, str) or len(text) > MAX_KEY_BITS // 4 + 2:
            return None
        try:
            p = int(text, 16)
        except ValueError:
            return None
        if not INLINE_BITS < p.bit_length() <= fresh_bits or groups.knows_fresh_prime(mpz(p)):
            return None
        return p

    def holds(self, route: bytes) -> bool:
        """Whether a message of the client ``route`` is parked (then its next ones park behind it)."""
        return route in self._held

    def park(self, route: bytes, item: Any, p: int | None = None) -> None:
        """Keep ``item`` (a message of ``route``) until p's verdict, starting p's test unless it is under way;
        without p, behind the client's last parked message. ProtocolError('busy') when too many primes or
        messages wait already (a peer cannot queue unbounded work)."""
        if p is None:
            p = self._held[route][1]
        waiting = self._waiting.get(p)
        if waiting is None:
            if len(self._waiting) >= MAX_PRIMES:
                raise ProtocolError("busy", f"the service is verifying {MAX_PRIMES} other fresh groups",
                                    "try again in a few seconds, or use a named group (encmc keygen --bits 2048)")
            if self._pool is None:
                # spawn, not fork: the service has threads (ZeroMQ's, its uploads') that a fork would copy mid-step
                self._pool = multiprocessing.get_context("spawn").Pool(1, initializer=_quiet)
            waiting = self._waiting[p] = []
            self._results[p] = self._pool.apply_async(_verdict, (p,), callback=self._wake,
                                                      error_callback=self._wake)
        elif len(waiting) >= MAX_WAITING:
            raise ProtocolError("busy", f"{MAX_WAITING} messages already wait for a key's group to be verified",
                                "try again in a few seconds")
        waiting.append((route, item))
        held = self._held.setdefault(route, [0, p])
        held[0], held[1] = held[0] + 1, p

    def _release(self, route: bytes) -> None:
        held = self._held[route]
        held[0] -= 1
        if not held[0]:
            del self._held[route]

    def _wake(self, _result: object) -> None:  # on the pool's result thread: only the pipe is shared
        os.write(self._write, b"!")

    def finished(self) -> Iterator[tuple[Any, str | None]]:
        """The parked items whose verdict has come, in the order they came, each with None (the verdict is in
        the cache: answer it now) or why the service could not test the group. A client's message that must
        wait for another group's test parks again, and its next ones behind it."""
        try:
            while os.read(self._read, 4096):
                pass
        except BlockingIOError:
            pass
        for p in [p for p, result in self._results.items() if result.ready()]:
            result = self._results.pop(p)
            failure = None
            try:
                groups.remember_fresh_prime(mpz(p), result.get())
            except Exception as exc:  # noqa: BLE001 - the worker died or failed: its clients hear so
                failure = f"the service could not verify the key's group ({type(exc).__name__})"
            waiting = self._waiting.pop(p)
            for route, _item in waiting:  # all out before any is answered: none is held up behind another
                self._release(route)
            for _route, item in waiting:
                yield item, failure

    def abandon(self) -> Iterator[Any]:
        """Stop the worker (a test of a large prime may have seconds to go) and give back every parked item."""
        if self._pool is not None:
            self._pool.terminate()
            self._pool = None
        self._results.clear()
        self._held.clear()
        for waiting in self._waiting.values():
            yield from (item for _route, item in waiting)
        self._waiting.clear()

    def close(self) -> None:
        list(self.abandon())
        os.close(self._read)
        os.close(self._write)
