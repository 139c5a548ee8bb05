"""Fresh groups from a peer, verified off the thread that answers every other client (issue 35).

A key of a fresh group (a safe prime of no standard) is tested by Miller-Rabin before a service uses it: 45 ms at
1024 bits, seconds at the larger sizes a service may be started to accept (``--max-fresh-bits``). gmpy2 holds the
GIL while it tests, so a thread would stall the service (and ZeroMQ's authenticator, a thread of the same process)
as surely as its answering loop would: the test runs in a worker process, and the message that needs it waits,
parked, while the service answers the others. The verdict goes into the process's cache of fresh groups
(:func:`encmc_cli.crypto.groups.remember_fresh_prime`); then the parked messages are answered as if they had just
arrived, and the key's check finds it there.

The worker is one :class:`multiprocessing.Process` (spawn: the service has threads a fork would copy mid-step)
and a pipe, both of which the service loop polls beside its socket: a verdict wakes it at once, and so does the
worker's death (its sentinel), after which the primes it had are answered as failed and the next one starts a new
worker. Written here rather than on :class:`multiprocessing.pool.Pool` or :mod:`concurrent.futures`: a pool
worker killed while idle leaves the pool's queue lock held for good (its ``terminate`` then hangs, and so would a
service's stop), and a task of a worker that died is never answered; a bare process has neither problem.

Groups of at most ``INLINE_BITS`` bits (the paper's 128-bit keys) are tested where they arrive: well under a
millisecond, less than the rest of the message's handling costs.
"""

from __future__ import annotations

import multiprocessing
import re
import signal
import sys
import time
from collections.abc import Iterator
from typing import Any

from gmpy2 import mpz

from encmc_cli.crypto import groups
from encmc_cli.net.protocol import MAX_KEY_BITS, ProtocolError

#: Fresh groups this size or smaller are tested on the answering thread (0.8 ms at 256 bits, 8 ms at 512).
INLINE_BITS = groups.CACHED_ABOVE_BITS

#: Different primes under test (or waiting for the worker) at once, in all and per client key; one more is
#: refused as busy.
MAX_PRIMES, MAX_PRIMES_PER_CLIENT = 4, 1

#: Messages waiting for one prime's verdict; one more is refused as busy.
MAX_WAITING = 16

#: How long the worker may take over one prime, in seconds per 1000 bits cubed (Miller-Rabin's cost grows with
#: the cube of the size: about 1.5 s at 11213 bits here), at least a minute; a worker past it is stopped.
_DEADLINE_PER_KBIT3, _LEAST_DEADLINE = 0.5, 60.0

_HEX = re.compile(r"0x[0-9a-fA-F]+")


def _work(conn: Any) -> None:
    """The worker: a verdict for each prime it receives, until the pipe closes."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a terminal's Ctrl-C reaches the whole group: the service
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})  # stops by its own handler, and ends this
    if sys.platform.startswith("linux"):  # ends with the service, even one killed outright
        try:
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
    while True:
        try:
            p = conn.recv()
        except (EOFError, OSError):
            return
        conn.send((p, groups.fresh_prime_problem(mpz(p))))


class _Worker:
    """One worker process and its pipe; what it was sent and not yet answered."""

    def __init__(self) -> None:
        context = multiprocessing.get_context("spawn")
        self.conn, child = context.Pipe()
        self.process = context.Process(target=_work, args=(child,), name="encmc group verifier", daemon=True)
        # the worker starts with Ctrl-C blocked, until it ignores it (as multiprocessing's resource tracker does)
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        try:
            self.process.start()
        finally:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
        child.close()
        self.sent: dict[int, float] = {}  # p -> its deadline (the tests queued before it included)

    def send(self, p: int) -> None:
        self.conn.send(p)
        queued = sum(_deadline(q) for q in self.sent)  # the worker tests one prime after the other
        self.sent[p] = time.monotonic() + queued + _deadline(p)

    def stop(self) -> None:
        self.conn.close()
        if self.process.is_alive():
            self.process.kill()
        self.process.join(5)
        try:
            self.process.close()
        except ValueError:  # still running after SIGKILL and 5 s: the system reaps it
            pass


def _deadline(p: int) -> float:
    return max(_LEAST_DEADLINE, _DEADLINE_PER_KBIT3 * (p.bit_length() / 1000) ** 3)


class GroupVerifier:
    """Messages parked until the fresh group they carry is verified by the worker process, and those of the same
    client behind them (a client's messages are answered in the order they came: a controller's first STEP
    follows its OPEN at once). Only a refusal as ``busy`` comes at once, ahead of the client's messages that wait."""

    def __init__(self, log: Any = None) -> None:
        self._worker: _Worker | None = None
        self._waiting: dict[int, list[tuple[bytes, Any]]] = {}  # p -> (route, message) waiting for its verdict
        self._owners: dict[int, bytes] = {}  # p -> the client key whose message started its test
        self._held: dict[bytes, list[int]] = {}  # route -> [messages parked, the prime its last one waits for]
        self._log = log

    def start(self) -> None:
        """Start the worker now, not at the first fresh group (its start-up takes most of a second)."""
        if self._worker is None:
            self._worker = _Worker()

    @property
    def fds(self) -> list[int]:
        """File descriptors readable when a verdict has come or the worker has died (for the service's poller);
        they change when a worker is replaced."""
        worker = self._worker
        return [] if worker is None else [worker.conn.fileno(), worker.process.sentinel]

    @staticmethod
    def prime_to_verify(meta: dict[str, Any], fresh_bits: int) -> int | None:
        """The p of the fresh group ``meta``'s key claims, where it needs a test no one has done yet: None for
        a named group, a malformed or out-of-bounds key (the message's own check refuses it), a small group
        or one already verified."""
        fields = meta.get("public_key")
        if not isinstance(fields, dict) or fields.get("group") != "fresh":
            return None
        text = fields.get("p")
        if not isinstance(text, str) or len(text) > MAX_KEY_BITS // 4 + 2 or not _HEX.fullmatch(text):
            return None
        p = int(text, 16)
        if not INLINE_BITS < p.bit_length() <= fresh_bits or groups.knows_fresh_prime(mpz(p)):
            return None
        return p

    def holds(self, route: bytes) -> bool:
        """Whether a message of the client ``route`` is parked (then its next ones park behind it)."""
        return route in self._held

    def park(self, route: bytes, item: Any, p: int | None = None, owner: bytes = b"") -> None:
        """Keep ``item`` (a message of ``route``, from the client key ``owner``) until p's verdict, starting p's
        test unless it is under way; without p, behind the client's last parked message. ProtocolError('busy')
        when too many primes or messages wait already (a peer cannot queue unbounded work, nor hold every
        place)."""
        if p is None:
            p = self._held[route][1]
        waiting = self._waiting.get(p)
        if waiting is None:
            if len(self._waiting) >= MAX_PRIMES:
                raise ProtocolError("busy", f"the service is verifying {MAX_PRIMES} other fresh groups",
                                    "try again in a few seconds, or use a named group (encmc keygen --bits 2048)")
            if sum(who == owner for who in self._owners.values()) >= MAX_PRIMES_PER_CLIENT:
                raise ProtocolError("busy", "this client's key waits for another fresh group's test",
                                    "send this one when that one is answered")
            self.start()
            self._worker.send(p)
            waiting = self._waiting[p] = []
            self._owners[p] = owner
            if self._log is not None:
                self._log(f"testing a fresh {p.bit_length()}-bit group in the worker process, client "
                          f"{owner[:8].decode(errors='replace')}…")
        elif len(waiting) >= MAX_WAITING:
            raise ProtocolError("busy", f"{MAX_WAITING} messages already wait for a key's group to be verified",
                                "try again in a few seconds")
        waiting.append((route, item))
        held = self._held.setdefault(route, [0, p])
        held[0], held[1] = held[0] + 1, p

    def finished(self) -> Iterator[tuple[Any, str | None]]:
        """The parked items whose verdict has come, in the order they came, each with None (the verdict is in
        the cache: answer it now) or why the service could not test the group (its worker died or overran its
        deadline: the next prime starts a new one). A client's message that must wait for another group's test
        parks again, and its next ones behind it."""
        worker = self._worker
        if worker is None:
            return
        done: list[tuple[int, str | None]] = []
        try:
            while worker.conn.poll():
                p, problem = worker.conn.recv()
                worker.sent.pop(p, None)
                groups.remember_fresh_prime(mpz(p), problem)
                done.append((p, None))
        except (EOFError, OSError):  # the worker died: its sentinel says so below
            pass
        now = time.monotonic()
        if not worker.process.is_alive() or any(now > deadline for deadline in worker.sent.values()):
            why = ("the service's verifier process stopped" if not worker.process.is_alive()
                   else "the key's group took longer to verify than the service allows")
            done += [(p, f"{why}; try again") for p in worker.sent]
            worker.stop()
            self._worker = None
            if self._log is not None:
                self._log(f"group verifier: {why}; {len(worker.sent)} test(s) failed")
        for p, failure in done:
            waiting = self._waiting.pop(p, [])
            self._owners.pop(p, None)
            for route, _item in waiting:  # all out before any is answered: none is held up behind another
                self._release(route)
            for _route, item in waiting:
                yield item, failure

    def _release(self, route: bytes) -> None:
        held = self._held[route]
        held[0] -= 1
        if not held[0]:
            del self._held[route]

    def abandon(self) -> Iterator[Any]:
        """Stop the worker (a test of a large prime may have seconds to go) and give back every parked item."""
        if self._worker is not None:
            self._worker.stop()
            self._worker = None
        self._held.clear()
        self._owners.clear()
        for waiting in self._waiting.values():
            yield from (item for _route, item in waiting)
        self._waiting.clear()
