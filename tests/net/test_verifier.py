"""The services' verifier of fresh groups (encmc_cli.net.verifier) on its own: which keys it tests off the
answering thread, its limits, the order it gives parked messages back in, and its worker process (real: a
multiprocessing pool of one, real Miller-Rabin)."""

from __future__ import annotations

import os
import re
import select
import signal
import time
from pathlib import Path

import pytest
from gmpy2 import mpz

import encmc_cli.net as net
from encmc_cli.crypto import groups
from encmc_cli.net.protocol import ProtocolError
from encmc_cli.net.verifier import (INLINE_BITS, MAX_PRIMES, MAX_PRIMES_PER_CLIENT, MAX_WAITING, GroupVerifier,
                                    _deadline)


def _meta(p: int, group: str = "fresh") -> dict:
    return {"public_key": {"group": group, "p": hex(p), "g": "0x4"}}


def _safe_prime(bits: int) -> int:
    return int(groups.fresh_group(bits).p)


def _verdicts(verifier: GroupVerifier, count: int, within: float = 60) -> list:
    """The next ``count`` items the verifier gives back, read as a service does: when its descriptors say so."""
    out, deadline = [], time.monotonic() + within
    while len(out) < count and time.monotonic() < deadline:
        if select.select(verifier.fds, [], [], max(0.0, deadline - time.monotonic()))[0]:
            out += list(verifier.finished())
    return out


@pytest.fixture(scope="module")
def safe() -> int:
    """A 600-bit safe prime: tested off the thread, in about 15 ms."""
    return _safe_prime(600)


@pytest.fixture
def verifier():
    v = GroupVerifier()
    yield v
    list(v.abandon())


def test_only_an_untested_fresh_group_above_the_inline_size_and_within_the_limit_is_tested_off_the_thread() -> None:
    small, large = _safe_prime(INLINE_BITS), _safe_prime(INLINE_BITS + 1)
    assert small.bit_length() == INLINE_BITS and large.bit_length() == INLINE_BITS + 1
    assert GroupVerifier.prime_to_verify(_meta(small), 16384) is None  # tested where it arrives: sub-millisecond
    assert GroupVerifier.prime_to_verify(_meta(large), 16384) == large
    assert GroupVerifier.prime_to_verify(_meta(large), INLINE_BITS + 1) == large  # the limit itself is allowed
    assert GroupVerifier.prime_to_verify(_meta(large), INLINE_BITS) is None  # beyond it: the key's check refuses
    assert GroupVerifier.prime_to_verify(_meta(large, "ffdhe2048"), 16384) is None  # a named group: by table
    for meta in ({}, {"public_key": "x"}, {"public_key": {"group": "fresh", "p": "zz"}},
                 {"public_key": {"group": "fresh", "p": 7}}, {"public_key": {"group": "fresh", "p": "f" * 4200}}):
        assert GroupVerifier.prime_to_verify(meta, 16384) is None, meta  # malformed: refused by the key's check
    # the text's length is the message's own limit ("0x" and 16384 / 4 digits), whatever its value: zeros in front
    # of a p that needs its test do not buy one for a text the key's check refuses
    digits = hex(large)[2:]
    at_limit, beyond = ({"public_key": {"group": "fresh", "p": "0x" + digits.rjust(n, "0"), "g": "0x4"}}
                        for n in (16384 // 4, 16384 // 4 + 1))
    assert GroupVerifier.prime_to_verify(at_limit, 16384) == large
    assert GroupVerifier.prime_to_verify(beyond, 16384) is None
    groups.remember_fresh_prime(mpz(large), None)
    assert GroupVerifier.prime_to_verify(_meta(large), 16384) is None  # verified once: from the cache


def test_the_verdict_comes_back_with_the_parked_messages_in_order_and_lands_in_the_cache(verifier, safe) -> None:
    p = safe
    verifier.park(b"a", "a1", p, b"A")
    verifier.park(b"b", "b1", p, b"B")  # another client, the same group: one test
    assert verifier.holds(b"a") and verifier.holds(b"b") and not verifier.holds(b"c")
    verifier.park(b"a", "a2")  # the client's next message waits behind its first
    assert _verdicts(verifier, 3) == [("a1", None), ("b1", None), ("a2", None)]
    assert not verifier.holds(b"a") and groups.knows_fresh_prime(mpz(p))
    composite = 3 * ((1 << 1022) + 1)
    verifier.park(b"a", "a3", composite, b"A")
    assert _verdicts(verifier, 1) == [("a3", None)]
    with pytest.raises(Exception, match="not a prime"):  # the key's own check now refuses it, from the cache
        groups.group_from_integers("fresh", composite, 4)


def test_a_peer_cannot_queue_more_than_the_limits(verifier) -> None:
    primes = [3 * ((1 << 2046) + 2 * k + 1) for k in range(MAX_PRIMES + 1)]
    verifier.park(b"x", "x0", (1 << 11213) - 1, b"X")  # seconds of testing: what follows waits in the worker
    with pytest.raises(ProtocolError, match="this client's key waits for another fresh group's test") as mine:
        verifier.park(b"x2", "x", primes[0], b"X")  # the same client key on another connection
    assert mine.value.code == "busy" and MAX_PRIMES_PER_CLIENT == 1
    for n, p in enumerate(primes[1:MAX_PRIMES]):
        verifier.park(b"y%d" % n, "y", p, b"Y%d" % n)
    with pytest.raises(ProtocolError, match=f"verifying {MAX_PRIMES} other fresh groups") as busy:
        verifier.park(b"z", "z", primes[MAX_PRIMES], b"Z")
    assert busy.value.code == "busy" and not verifier.holds(b"z")
    for n in range(MAX_WAITING - 1):
        verifier.park(b"w%d" % n, "w", primes[1], b"W")  # messages for a prime under test: no new test
    with pytest.raises(ProtocolError, match=f"{MAX_WAITING} messages already wait") as full:
        verifier.park(b"v", "v", primes[1], b"V")
    assert full.value.code == "busy"
    with pytest.raises(ProtocolError, match=f"{MAX_WAITING} messages already wait"):
        for _ in range(MAX_WAITING):
            verifier.park(b"x", "x+")  # behind its own first message: the same bound
    given_back = list(verifier.abandon())  # the worker stopped mid-test: every parked item back, none held
    assert given_back[0] == "x0" and len(given_back) == 1 + (MAX_PRIMES - 1) + (MAX_WAITING - 1) + MAX_WAITING - 1
    assert not verifier.holds(b"x") and not verifier.holds(b"y0") and verifier.fds == []


@pytest.mark.parametrize("when", ["testing", "idle"])
def test_a_worker_that_dies_fails_its_tests_at_once_and_the_next_prime_gets_a_new_one(verifier, safe,
                                                                                     when: str) -> None:
    """Killed outright (the OOM killer, kill -9) in the middle of a test, or while it waits for one: the
    messages waiting are answered as failed when it dies, not never, and the next prime starts a new worker."""
    verifier.start()
    first = verifier._worker.process.pid  # noqa: SLF001
    if when == "testing":
        verifier.park(b"a", "a1", (1 << 11213) - 1, b"A")
        time.sleep(0.5)
    os.kill(first, signal.SIGKILL)
    if when == "testing":
        ((item, failure),) = _verdicts(verifier, 1, 10)
        assert item == "a1" and "verifier process stopped" in failure and not verifier.holds(b"a")
    else:
        assert _verdicts(verifier, 1, 2) == []  # nothing was waiting; the death is noticed all the same
        assert verifier.fds == []
    verifier.park(b"b", "b1", safe, b"B")
    assert _verdicts(verifier, 1, 30) == [("b1", None)]
    assert verifier._worker.process.pid != first  # noqa: SLF001


def _worker_pids(parent: int) -> set[int]:
    out = set()
    for child in open(f"/proc/{parent}/task/{parent}/children").read().split():
        if "spawn_main" in open(f"/proc/{child}/cmdline").read():
            out.add(int(child))
    return out


@pytest.mark.skipif(not os.path.exists("/proc/self/task"), reason="finds the worker in /proc")
def test_a_ctrl_c_that_reaches_the_worker_neither_ends_it_nor_loses_the_test(verifier, safe) -> None:
    """A terminal's Ctrl-C goes to the whole process group: the service stops by its own handler; its worker
    goes on quietly (no traceback of its own) until the service ends it."""
    verifier.park(b"a", "a1", 3 * ((1 << 1022) + 1), b"A")  # a composite: refused at once, once the worker is up
    assert _verdicts(verifier, 1) == [("a1", None)]
    (worker,) = _worker_pids(os.getpid())
    os.kill(worker, signal.SIGINT)
    mersenne = (1 << 4423) - 1  # a prime, (p-1)/2 not: a tenth of a second of testing
    verifier.park(b"b", "b1", mersenne, b"B")
    verifier.park(b"c", "c1", safe, b"C")
    assert _verdicts(verifier, 2) == [("b1", None), ("c1", None)]
    assert _worker_pids(os.getpid()) == {worker}  # the same worker did all three
    assert groups._verdicts[mpz(safe)] is None and "not a safe prime" in groups._verdicts[mpz(mersenne)]


def test_the_limits_are_the_ones_the_protocol_documents() -> None:
    """PROTOCOL.md tells a client how many primes and messages may wait (so it knows when ``busy`` comes): the
    code's limits are those numbers."""
    text = " ".join((Path(net.__file__).parent / "PROTOCOL.md").read_text(encoding="utf-8").split())
    found = re.search(r"at most (\d+) different primes wait for a verdict at once, (\d+) per client key, and "
                         r"(\d+) messages for one prime", text)
    assert found, "PROTOCOL.md no longer states the verifier's limits"
    assert tuple(int(n) for n in found.groups()) == (MAX_PRIMES, MAX_PRIMES_PER_CLIENT, MAX_WAITING)


def test_a_primes_deadline_grows_with_the_cube_of_its_size_from_a_minute() -> None:
    """Miller-Rabin's cost grows with the cube of p's size: the worker gets 0.5 s per 1000 bits cubed, at least a
    minute (known answers: a 16384-bit p, the largest --max-fresh-bits takes, gets 0.5 * 16.384^3 s)."""
    assert _deadline(1 << 16383) == pytest.approx(0.5 * 16.384 ** 3, rel=1e-9)  # 2199 s
    assert _deadline(1 << 9999) == pytest.approx(500.0, rel=1e-9)
    assert _deadline(1 << 2047) == 60.0 and _deadline((1 << 4000) + 1) == 60.0  # 32 s of the rule: the minute


def test_the_log_names_the_client_by_its_keys_first_eight_characters(safe) -> None:
    """The service's log says which client's key started a test, by the key's first 8 characters (Z85: enough
    to tell clients apart, not the whole key)."""
    said: list[str] = []
    verifier = GroupVerifier(log=said.append)
    try:
        verifier.park(b"r", "item", safe, b"ABCDEFGHIJKLMNOP")
        assert said == [f"testing a fresh {safe.bit_length()}-bit group in the worker process, client ABCDEFGH…"]
    finally:
        list(verifier.abandon())


def test_the_worker_ends_quietly_when_its_pipe_closes() -> None:
    """A service that closes the worker's pipe (it stops, or replaces the worker) ends it without a traceback on
    the service's stderr: the worker returns (exit code 0), it does not die of the closed pipe (exit code 1)."""
    from encmc_cli.net.verifier import _Worker

    worker = _Worker()
    worker.conn.close()
    worker.process.join(30)
    assert worker.process.exitcode == 0
