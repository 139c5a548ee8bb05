"""The services' messages: what is sent, and the checks every frame passes before anything uses it.

Specified in PROTOCOL.md (beside this module); this module is its one implementation. A message is three
ZeroMQ frames: a fixed 32-byte header (magic, version, type, session id, step counter), a JSON object of named
fields (possibly empty) and a binary body (possibly empty: ciphertexts as the archive's big-endian rows, or a
piece of a file). Every decoding failure is a :class:`ProtocolError` with a code from :data:`ERROR_CODES`, so a
service answers a bad frame with an ERROR message and carries on, and a client reports it in one line.
"""

from __future__ import annotations

import json
import math
import struct
import warnings
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any

import numpy as np

from encmc_cli.config import default
from encmc_cli.errors import EncmcError, WeakKeyWarning

MAGIC = b"EMCP"
#: Version 2: SCALE carries Enc(α) made by the client, never α; version 3: PRODUCTS carries the products' second
#: components alone (PROTOCOL.md, "Versions").
VERSION = 3
#: magic (4), version (1), type (1), reserved (2, zero), session id (16), step counter (8), big-endian.
HEADER = struct.Struct(">4sBBH16sQ")
SESSION_BYTES = 16
NO_SESSION = bytes(SESSION_BYTES)
#: Largest JSON part of a message (a key's public fields and a history are a few kB).
MAX_META = 1 << 20


class Kind(IntEnum):
    """Message types (PROTOCOL.md, "Messages")."""

    OPEN = 1          # plant side -> controller: Enc(Φ) and its columns
    OPENED = 2
    STEP = 3          # plant side -> controller: the step's [own; other] ciphertexts
    PRODUCTS = 4      # controller -> plant side: Enc(Φ_e) ⊗ Enc(ξ_col(e))
    CLOSE = 5
    CLOSED = 6
    LIST = 16         # client -> memory
    LISTING = 17
    PUT = 18          # client -> memory: an archive's header, rows to follow
    ROWS = 19         # client -> memory: a block of rows of a PUT
    COMMIT = 20       # client -> memory: the PUT is complete
    STORED = 21
    ABORT = 22
    GET = 23          # client -> memory: an archive, as its file
    CHUNK = 24        # memory -> client: a piece of the file
    SCALE = 25        # client -> memory: scale an archive, keyless, on the memory
    SCALED = 26
    ACK = 27          # memory -> client: a ROWS block was written (flow control)
    DESCRIBE = 28     # client -> memory: an archive's public key and signals (to encrypt α under)
    DESCRIPTION = 29
    ERROR = 31


#: ERROR codes: what went wrong, for the peer to say in one line.
ERROR_CODES = ("malformed", "version", "unexpected", "unknown-session", "replayed", "refused", "busy", "not-found",
               "exists", "failed")


class ProtocolError(EncmcError):
    """A frame that is not a valid message (``code`` one of :data:`ERROR_CODES`); ``session`` and ``step`` are
    the message's, where its header could be read (an ERROR answering it names them)."""

    def __init__(self, code: str, what: str, fix: str = "", session: bytes = NO_SESSION, step: int = 0) -> None:
        self.code, self.session, self.step = code, session, step
        super().__init__(what, fix)


@dataclass
class Message:
    kind: Kind
    session: bytes = NO_SESSION
    step: int = 0
    meta: dict[str, Any] = field(default_factory=dict)
    body: bytes | memoryview = b""

    def frames(self) -> list[bytes | memoryview]:
        """The message as ZeroMQ frames."""
        meta = json.dumps(self.meta, separators=(",", ":"), allow_nan=False).encode() if self.meta else b""
        return [HEADER.pack(MAGIC, VERSION, int(self.kind), 0, self.session, self.step), meta, self.body]


def error(code: str, text: str, session: bytes = NO_SESSION, step: int = 0) -> Message:
    """An ERROR message."""
    return Message(Kind.ERROR, session, step, {"code": code, "message": text[:500]})


def decode(frames: list, max_body: int) -> Message:
    """A message from its frames, checked: three frames, magic, version, a known type, the reserved bits zero,
    the JSON part an object of at most MAX_META bytes, the body at most ``max_body`` bytes."""
    if len(frames) != 3:
        raise ProtocolError("malformed", f"a message has 3 frames, this one {len(frames)}")
    head, meta, body = (f.buffer if hasattr(f, "buffer") else f for f in frames)
    if len(head) != HEADER.size:
        raise ProtocolError("malformed", f"a header has {HEADER.size} bytes, this one {len(head)}")
    magic, version, kind, reserved, session, step = HEADER.unpack(head)
    if magic != MAGIC:
        raise ProtocolError("malformed", "not an encmc message (bad magic)")

    def refuse(code: str, what: str, fix: str = "") -> ProtocolError:
        return ProtocolError(code, what, fix, session, step)

    if version != VERSION:
        raise refuse("version", f"protocol version {version}; this encmc speaks version {VERSION}",
                     "run the same encmc version on both ends")
    try:
        kind = Kind(kind)
    except ValueError:
        raise refuse("malformed", f"unknown message type {kind}") from None
    if reserved:
        raise refuse("malformed", "reserved header bits are set")
    if len(meta) > MAX_META:
        raise refuse("malformed", f"the JSON part has {len(meta)} bytes (at most {MAX_META})")
    if len(body) > max_body:
        raise refuse("malformed", f"the body has {len(body)} bytes (at most {max_body} here)")
    fields: Any = {}
    if len(meta):
        try:
            fields = json.loads(bytes(meta).decode("utf-8"), parse_constant=_no_constant)
        except (ValueError, UnicodeDecodeError, RecursionError):
            raise refuse("malformed", "the JSON part is not valid JSON") from None
        if not isinstance(fields, dict):
            raise refuse("malformed", "the JSON part is not an object")
    return Message(kind, session, step, fields, body)


def _no_constant(name: str) -> None:
    raise ValueError(name)  # NaN and Infinity are not JSON


def finite(value: Any) -> bool:
    """A JSON number that a float holds (a bool is not a number here; 10**400 does not fit)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    try:
        return math.isfinite(float(value))
    except OverflowError:
        return False


def need(meta: dict[str, Any], name: str, kind: type | tuple[type, ...], what: str = "") -> Any:
    """Field ``name`` of a message's JSON part, of type ``kind`` (a bool is never a number here, a number is
    finite and fits a float, an int fits 64 bits)."""
    value = meta.get(name)
    kinds = kind if isinstance(kind, tuple) else (kind,)
    ok = isinstance(value, kinds) and not (isinstance(value, bool) and bool not in kinds)
    if ok and isinstance(value, (int, float)) and not isinstance(value, bool):
        ok = finite(value) and (not isinstance(value, int) or -(1 << 63) <= value < (1 << 63))
    if not ok:
        raise ProtocolError("malformed", f"field '{name}' is missing or not {what or getattr(kind, '__name__', kind)}")
    return value


def numbers(meta: dict[str, Any], name: str, count: int, low: float = -math.inf, high: float = math.inf,
            integer: bool = False) -> np.ndarray:
    """Field ``name``: a list of ``count`` finite numbers in [low, high] (integers with ``integer``), checked on
    the JSON values before any conversion."""
    value = need(meta, name, list, f"a list of {count} numbers")
    ok = len(value) == count and all(finite(v) and (not integer or isinstance(v, int)) and low <= v <= high
                                     for v in value)
    if not ok:
        raise ProtocolError("malformed", f"field '{name}' is not a list of {count} numbers in [{low:g}, {high:g}]")
    return np.asarray(value, dtype=np.int64 if integer else float)


#: Largest key a service takes (bits of p): the command line's own limit. Checked before any primality test,
#: which on a p of millions of bits would hold a service's one thread for hours.
MAX_KEY_BITS = 16384


#: The largest fresh group (a safe prime of no standard, verified by Miller-Rabin) a peer may send by default:
#: at 1024 bits its verification takes milliseconds; 2048 bits and more are RFC 7919's named groups, checked by
#: table. A service started with --max-fresh-bits accepts larger ones (each verified once, then cached).
FRESH_BITS: int = default("net.max_fresh_bits")


def public_key(meta: dict[str, Any], where: str, fresh_bits: int = FRESH_BITS):  # noqa: ANN201 - a PublicKey
    """The public key in field ``public_key``, its size checked before it is validated: a named group's p by
    table, a fresh group's by Miller-Rabin only up to ``fresh_bits`` (a peer cannot make a service spend
    seconds per message on a large p)."""
    from encmc_cli.crypto.public import SECURE_BITS, public_key_from_fields

    fields = need(meta, "public_key", dict, "an object")
    p = fields.get("p")
    if not isinstance(p, str) or len(p) > MAX_KEY_BITS // 4 + 2:
        raise ProtocolError("refused", f"the key's p is missing or longer than {MAX_KEY_BITS} bits")
    if fields.get("group") == "fresh":
        try:
            bits = int(p, 16).bit_length()
        except ValueError:
            raise ProtocolError("malformed", "the key's p is not a hexadecimal number") from None
        if bits > fresh_bits:
            raise ProtocolError("refused", f"the key is of a fresh {bits}-bit group; this side verifies fresh groups "
                                f"up to {fresh_bits} bits", "use a named group (encmc keygen --bits 2048 or more), or "
                                "start the service with a larger --max-fresh-bits")
    key = public_key_from_fields(fields, where)
    if key.group.bits < SECURE_BITS:  # a service serving such a key says so (once: see cli.app)
        warnings.warn(f"{where} carries a {key.group.bits}-bit key, which is breakable: for reproducing the paper "
                      "only", WeakKeyWarning, stacklevel=2)
    return key


def rows_of(body: bytes | memoryview, count: int, w: int) -> np.ndarray:
    """The body as exactly ``count`` ciphertext rows of ``w``-byte big-endian components: (count, 2, w) uint8."""
    if len(body) != count * 2 * w:
        raise ProtocolError("malformed", f"the body has {len(body)} bytes; {count} ciphertexts of {w}-byte "
                            f"components take {count * 2 * w}")
    return np.frombuffer(body, dtype=np.uint8).reshape(count, 2, w)


def second_rows_of(body: bytes | memoryview, count: int, w: int) -> np.ndarray:
    """A PRODUCTS body as exactly ``count`` second components of ``w`` bytes each, big-endian: (count, w) uint8."""
    if len(body) != count * w:
        raise ProtocolError("malformed", f"the body has {len(body)} bytes; the second components of {count} "
                            f"products, {w} bytes each, take {count * w}")
    return np.frombuffer(body, dtype=np.uint8).reshape(count, w)
