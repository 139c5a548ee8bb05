"""``encmc serve controller``: the controller side (paper fig. 2) as a network service, with no key of any kind.

A plant side opens a session with Enc(Φ), its columns and the public gains and bounds of what it will send;
each step it sends [own; other] (its own 9 ciphertexts and the other arm's, or the archive's, 2) and gets back
Enc(Φ_e) ⊗ Enc(ξ_col(e)) for every entry e, computed by :class:`~encmc_cli.roles.controller.ControllerSide`
exactly as in one process. Sessions are independent (several robots, both arms of a bilateral pair), bound to
the transport key that opened them, bounded in number and size, and dropped when idle.

What the service checks (PROTOCOL.md, "Validation"): every frame's header, type and sizes; the public key's
group (a safe prime); Enc(Φ)'s components in 1..p-1 and in the subgroup; every step's components in 1..p-1 (the
products' arithmetic needs it); a step counter that only grows, so a replayed or reordered step is refused.
Subgroup membership of a step's ciphertexts is the plant side's check, on the products, before Dec+: a
non-member sent here can only corrupt the sender's own products, and a Jacobi symbol per component would cost
about a third of a millisecond per step at 2048 bits.

On the lattice scheme (an OPEN with ``scheme`` ckks) a session holds the parameters, the relinearization keys and
Enc(Φ) of every joint of the arms its plant side packs, each loaded by SEAL (which checks it against the
parameters); a step is one serialized Enc(ξ) and its reply the serialized product (PROTOCOL.md). The plant side
compares that reply with the product it computes itself, so the service's output is never trusted.
"""

from __future__ import annotations

import secrets
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from encmc_cli.config import default
from encmc_cli.crypto.elgamal import CipherArray, first_invalid
from encmc_cli.crypto.public import PublicKey
from encmc_cli.memory.format import width
from encmc_cli.net.protocol import (FRESH_BITS, MAX_KEY_BITS, Kind, Message, ProtocolError, need, numbers, public_key,
                                    rows_of)
from encmc_cli.net.service import Service, stderr_log
from encmc_cli.net.transport import Server
from encmc_cli.roles.controller import ControllerSide

#: Largest Enc(Φ) a session may hold (entries), and the largest ξ (entries): per-session memory is bounded by
#: them (4096 entries of 2 x 512 bytes at 2048 bits: 4 MiB).
MAX_ENTRIES, MAX_XI = 4096, 256
#: Largest frame the service reads (larger ones drop their connection unread): Enc(Φ) at the largest key.
MAX_FRAME = MAX_ENTRIES * 2 * (MAX_KEY_BITS // 8) + (1 << 20)


@dataclass(kw_only=True)
class _Counted:
    """What every session counts: its last step, steps answered and refused, when it was last seen."""

    last_step: int = 0
    steps: int = 0
    refused: int = 0
    seen: float = 0.0


@dataclass
class Session(_Counted):
    """One plant side's controller: its Enc(Φ), whose transport key opened it, and its step counter."""

    owner: bytes
    key: PublicKey
    controller: ControllerSide
    xi_entries: int
    xi_gain: np.ndarray
    xi_bits: np.ndarray
    w: int

    def describe(self) -> str:
        return f"{self.key.group.bits} bits, {self.controller.cols.size} entries"


@dataclass
class LatticeSession(_Counted):
    """One plant side's controller on the lattice scheme: the evaluator (parameters and relinearization keys
    only), its Enc(Φ) (every joint of the arms the plant side packs), whose transport key opened it, its step
    counter."""

    owner: bytes
    evaluator: Any
    phi: Any

    def describe(self) -> str:
        return f"CKKS {self.evaluator.params.name}"


#: The largest serialized relinearization keys, and the largest ciphertext, a lattice session takes (ckks-8192's
#: are about 630 KB and 130 to 400 KB).
MAX_RELIN_BYTES, MAX_LATTICE_CIPHERTEXT = 8 << 20, 4 << 20


class ControllerService(Service):
    """The service's state and its answer to one message at a time (the loop is :meth:`Service.serve`)."""

    MAX_FRAME = MAX_FRAME
    TICK = 0.2

    def __init__(self, server: Server, max_sessions: int = default("net.max_sessions"),
                 idle_timeout: float = default("net.idle_timeout"), log: Callable[[str], None] = stderr_log,
                 fresh_bits: int = FRESH_BITS) -> None:
        super().__init__(server, log, fresh_bits)
        self.max_sessions, self.idle_timeout = max_sessions, idle_timeout
        self.sessions: dict[bytes, Session] = {}

    def housekeeping(self) -> None:
        """Drop sessions idle for longer than ``idle_timeout``."""
        now = time.monotonic()
        for sid in [s for s, session in self.sessions.items() if now - session.seen > self.idle_timeout]:
            self._end(sid, f"expired after {self.idle_timeout:g} s idle")

    def shutdown(self) -> None:
        for sid in list(self.sessions):
            self._end(sid, "service stopped")

    # --- messages ---------------------------------------------------------------------------------------------

    def answer(self, route: bytes, owner: bytes, msg: Message) -> Message | None:
        if msg.kind == Kind.OPEN:
            return self._open_lattice(owner, msg) if msg.meta.get("scheme") == "ckks" else self._open(owner, msg)
        session = self.sessions.get(msg.session)
        if msg.kind not in (Kind.STEP, Kind.CLOSE):
            raise ProtocolError("unexpected", f"a controller service does not take {msg.kind.name} messages")
        if session is None or not secrets.compare_digest(session.owner, owner):
            # another client's session is as unknown as a session that never was
            raise ProtocolError("unknown-session", "no such session (expired, closed, or the service restarted)")
        session.seen = time.monotonic()
        if msg.step <= session.last_step:
            session.refused += 1
            raise ProtocolError("replayed", f"step {msg.step} is not after step {session.last_step} (replayed or "
                                "reordered)")
        if msg.kind == Kind.CLOSE:
            self._end(msg.session, "closed by the client")
            return Message(Kind.CLOSED, msg.session, msg.step)
        if isinstance(session, LatticeSession):
            return self._lattice_step(session, msg)
        try:
            xi = _ciphertexts(session.key, session.w, msg.body, session.xi_entries, session.xi_gain, session.xi_bits)
        except ProtocolError:
            session.refused += 1
            raise
        session.last_step, session.steps = msg.step, session.steps + 1
        products = session.controller.times(xi)
        return Message(Kind.PRODUCTS, msg.session, msg.step, body=products.rows(session.w).data)

    def _room_for(self, msg: Message) -> None:
        """A new session's id is not open, and the service holds fewer than its limit."""
        if msg.session in self.sessions:
            raise ProtocolError("exists", "a session with this id is open")
        if len(self.sessions) >= self.max_sessions:
            raise ProtocolError("busy", f"the service holds its {self.max_sessions} sessions",
                                "close a session or wait for one to expire")

    def _open(self, owner: bytes, msg: Message) -> Message:
        self._room_for(msg)
        meta = msg.meta
        key = public_key(meta, "the OPEN message", self.fresh_bits)
        entries = need(meta, "entries", int)
        xi_entries = need(meta, "xi_entries", int)
        if not (0 < entries <= MAX_ENTRIES and 0 < xi_entries <= MAX_XI):
            raise ProtocolError("refused", f"{entries} entries and {xi_entries} ξ entries (at most {MAX_ENTRIES} "
                                f"and {MAX_XI})")
        log2_q = key.group.log2_q
        phi_gain = numbers(meta, "phi_gain", entries, 0.0, 1e300)
        phi_bits = numbers(meta, "phi_bits", entries, 0.0, log2_q)
        gather = numbers(meta, "gather", entries, 0, xi_entries - 1, integer=True)
        xi_gain = numbers(meta, "xi_gain", xi_entries, 0.0, 1e300)
        xi_bits = numbers(meta, "xi_bits", xi_entries, 0.0, log2_q)
        if np.any(phi_gain <= 0) or np.any(xi_gain <= 0):
            raise ProtocolError("malformed", "a gain is not positive")
        w = width(key)
        phi = _ciphertexts(key, w, msg.body, entries, phi_gain, phi_bits)
        if first_invalid(key.group, phi.c1, phi.c2) is not None:
            raise ProtocolError("refused", "an entry of Enc(Φ) is not a ciphertext of the key's subgroup")
        # the products' headroom, checked once here: the step's ξ always has these gains and bounds
        if float(np.max(phi_bits + xi_bits[gather])) >= log2_q:
            raise ProtocolError("refused", "the products would not fit the plaintext space", "lower the gains")
        controller = ControllerSide.gathering(phi, gather)
        self.sessions[msg.session] = Session(owner, key, controller, xi_entries, xi_gain, xi_bits, w,
                                             seen=time.monotonic())
        return Message(Kind.OPENED, msg.session, 0, {"entries": entries})

    def _open_lattice(self, owner: bytes, msg: Message) -> Message:
        """A lattice session (PROTOCOL.md, "The lattice scheme"): the parameter set and its primes, checked against
        the Homomorphic Encryption Standard's bound and the set's chain as a key file's are; the relinearization
        keys and Enc(Φ), each loaded (and so checked) by SEAL in that context, Enc(Φ) with a product left."""
        from encmc_cli.crypto.lattice.ckks import LatticeEvaluator
        from encmc_cli.crypto.lattice.params import parameter_set
        from encmc_cli.errors import CiphertextError, KeyFileError

        self._room_for(msg)
        meta = msg.meta
        name, primes = need(meta, "parameters", str), need(meta, "primes", list)
        relin_bytes, phi_bytes = need(meta, "relin_bytes", int), need(meta, "phi_bytes", int)
        if not (0 < relin_bytes <= MAX_RELIN_BYTES and 0 < phi_bytes <= MAX_LATTICE_CIPHERTEXT
                and relin_bytes + phi_bytes == len(msg.body) and len(primes) <= 16
                and all(isinstance(q, str) and len(q) <= 20 for q in primes)):
            raise ProtocolError("malformed", "the lattice OPEN's sizes or primes are not as declared")
        body = bytes(msg.body)
        try:
            chain = [int(q, 16) for q in primes]
        except ValueError:
            raise ProtocolError("malformed", "a prime of the lattice OPEN is not hexadecimal") from None
        try:
            evaluator = LatticeEvaluator(parameter_set(name), chain, body[:relin_bytes])
            phi = evaluator.ciphertext_from_bytes(body[relin_bytes:])
        except (KeyFileError, CiphertextError) as exc:
            raise ProtocolError("refused", f"the lattice session's parameters, keys or Enc(Φ) are not valid "
                                f"({exc.what})") from None
        if evaluator.level(phi) < 1:
            raise ProtocolError("refused", "Enc(Φ) has no product left")
        self.sessions[msg.session] = LatticeSession(owner, evaluator, phi, seen=time.monotonic())
        return Message(Kind.OPENED, msg.session, 0, {"entries": evaluator.slots})

    def _lattice_step(self, session: LatticeSession, msg: Message) -> Message:
        """Enc(Φ ⊙ ξ) of the step's serialized Enc(ξ): one product, relinearized and rescaled."""
        from encmc_cli.errors import CiphertextError

        try:
            if not 0 < len(msg.body) <= MAX_LATTICE_CIPHERTEXT:
                raise ProtocolError("malformed", f"a {len(msg.body)}-byte step is not one ciphertext")
            try:
                xi = session.evaluator.ciphertext_from_bytes(bytes(msg.body))
            except CiphertextError as exc:
                raise ProtocolError("refused", f"the step is not a ciphertext of the session's parameters "
                                    f"({exc.what})") from None
            if session.evaluator.level(xi) != session.evaluator.level(session.phi):
                raise ProtocolError("refused", "the step's Enc(ξ) is not at Enc(Φ)'s level")
        except ProtocolError:
            session.refused += 1
            raise
        session.last_step, session.steps = msg.step, session.steps + 1
        product = session.evaluator.multiply(session.phi, xi)
        return Message(Kind.PRODUCTS, msg.session, msg.step, body=session.evaluator.ciphertext_bytes(product))

    def _end(self, sid: bytes, why: str) -> None:
        session = self.sessions.pop(sid)
        owner = session.owner.decode(errors="replace")[:8] or "anonymous"
        self.log(f"session {sid.hex()[:12]}: client {owner}…, {session.describe()}, {session.steps} steps, "
                 f"{session.refused} refused; {why}")


def _ciphertexts(key: PublicKey, w: int, body: bytes | memoryview, count: int, gain: np.ndarray,
                 bits: np.ndarray) -> CipherArray:
    """``count`` ciphertexts of ``key``'s group from a body of ``w``-byte rows, every component checked to be in
    1..p-1 (what the Montgomery products need)."""
    group = key.group
    array = CipherArray.from_rows(group, rows_of(body, count, w), gain, bits)  # rows_of checked the length
    bad = group.field.first_outside(array.data.reshape(-1, group.field.n))
    if bad >= 0:
        raise ProtocolError("malformed", f"ciphertext {bad // 2} has a component outside 1..p-1")
    return array
