"""The archive's format: its names and version, the row codec, the canonical bytes and the digests.

Specified in archives/README.md. Everything the writer, the reader and the provenance chain must agree on byte
for byte lives here, once: the fixed-width big-endian ciphertext rows, attributes as stored (fixed-length UTF-8)
and as canonical JSON, the SHA-256 of a dataset's rows and the content digest over the whole file.
"""

from __future__ import annotations

import re
import datetime as _dt
import hashlib
import json
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

import h5py
import numpy as np
from gmpy2 import mpz

from encmc_cli.config import tunable
from encmc_cli.crypto.public import PublicKey

FORMAT = "encmc-motion-archive"
#: The version this encmc writes; it reads every version from 1 on (archives/README.md, "Versions").
VERSION = 4
SCHEME = "elgamal-qr-safe-prime"


def chunk_size() -> int:
    """Archive rows per HDF5 chunk and per block read or written: the tunable ``memory.chunk_rows`` as it is now
    (a reader's block size need not be the file's chunk size)."""
    return tunable("memory.chunk_rows")

#: A joint's name: the archive names its signals after it (theta_yaw), so a name must survive in an HDF5 path and
#: in the memory's protocol alike; every robot's joints are held to it before anything moves (loops/arms.py), and
#: every archive's before it is written. The reader's rule for version 4 (reader._JOINT) is the same.
JOINT_NAME = re.compile(r"[A-Za-z0-9_-]{1,64}")

#: Rows per pinned block: what a verified pass remembers of the data (one SHA-256 each), and the granularity at
#: which later reads are checked against it (a divisor of both the chunk and the real-time block).
PIN_ROWS = 64
#: Root attributes the content digest leaves out: the digest itself and the mark written after it.
UNDIGESTED = ("content_digest", "complete")

#: A block of rows per signal: (c1, c2) component lists, or already-packed (n, 2, W) uint8 rows.
Rows = dict[str, "tuple[list[mpz], list[mpz]] | np.ndarray"]


@dataclass(frozen=True)
class SignalSpec:
    """A stored signal: its meaning, its encoding gain and the public bounds the overflow checks use."""

    name: str  # "theta" (θ_l) or "tau_ext" (τ̂e_l); of n > 1 joints, "theta.<joint>" and "tau_ext.<joint>"
    index: int  # column order: 0 for θ_l, 1 for τ̂e_l (then the next joint's, 2 and 3, and so on)
    unit: str
    description: str
    gain: float  # total gain of the stored plaintexts (γ_ξ, times γ_α for each scaling)
    bound: float  # declared physical bound on |value| in `unit` (times the α bound for each scaling)
    magnitude_bits: float  # log2 of the bound on the integer plaintext |k| (of each term)
    terms: int = 1  # ciphertexts per step whose decoded sum is the value (2 after a retiming; version 3 on)
    joint: str = "yaw"  # the joint the signal belongs to (version 4 on; before, the paper's yaw axis)

    @property
    def quantity(self) -> str:
        """What the signal is, whatever its joint: "theta" or "tau_ext"."""
        return self.name.split(".", 1)[0]

    def streams(self) -> list[tuple[str, str]]:
        """(block key, dataset name) of each term: the signal's own name for the first, NAME+1 for the second."""
        return [(self.name, "ciphertext"), *((term_key(self.name, t), f"ciphertext_{t}") for t in
                                             range(1, self.terms))]


def signal_name(quantity: str, joint: str, joints: int) -> str:
    """The stored name of a joint's signal: the quantity alone in an archive of one joint (every archive before
    version 4), "<quantity>.<joint>" in one of several."""
    return quantity if joints == 1 else f"{quantity}.{joint}"


def term_key(name: str, term: int) -> str:
    """The key of a signal's term in a block of rows (the first term's is the signal's name)."""
    return name if term == 0 else f"{name}+{term}"


def stream_keys(signals: Iterable[SignalSpec]) -> list[tuple[str, str, str]]:
    """(block key, signal, dataset path) of every stored term of ``signals``, in signal then term order: the
    order of the data digest."""
    return [(key, spec.name, f"signals/{spec.name}/{ds}") for spec in signals for key, ds in spec.streams()]


@dataclass(frozen=True)
class HistoryEntry:
    """One edit: attributes (operation, time, gains) and small ciphertext datasets (e.g. Enc(α))."""

    attrs: dict[str, Any]
    ciphertexts: Rows = field(default_factory=dict)


@dataclass(frozen=True)
class Check:
    name: str
    ok: bool
    detail: str


def utc_now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()


def width(public_key: PublicKey) -> int:
    """Bytes per ciphertext component: the byte length of p."""
    return (public_key.group.bits + 7) // 8


def to_rows(c1: list[mpz], c2: list[mpz], w: int) -> np.ndarray:
    """Ciphertexts to a (n, 2, w) uint8 array, big-endian fixed width."""
    raw = b"".join(int(a).to_bytes(w, "big") + int(b).to_bytes(w, "big") for a, b in zip(c1, c2))
    return np.frombuffer(raw, dtype=np.uint8).reshape(len(c1), 2, w)


def from_rows(rows: np.ndarray) -> tuple[list[mpz], list[mpz]]:
    """(n, 2, w) uint8 rows back to ciphertext components."""
    n, _, w = rows.shape
    raw = np.ascontiguousarray(rows).tobytes()
    from_bytes = mpz.from_bytes
    values = [from_bytes(raw[i : i + w], "big") for i in range(0, len(raw), w)]
    return values[0::2], values[1::2]


def plain(value: Any) -> Any:
    """An HDF5 attribute as canonical JSON-able Python (for the digests and for readers)."""
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    if isinstance(value, np.ndarray):
        return [plain(v) for v in value.tolist()]
    if isinstance(value, np.generic):
        return value.item()
    return value


def attrs_json(obj: h5py.HLObject, skip: tuple[str, ...] = ()) -> str:
    """An object's attributes as canonical JSON (sorted, ``skip`` left out)."""
    attrs = {name: plain(obj.attrs[name]) for name in sorted(obj.attrs) if name not in skip}
    return json.dumps(attrs, sort_keys=True, allow_nan=True)


def rows_digest(blocks: Iterable[np.ndarray]) -> str:
    """SHA-256 of row blocks in C order, as they come (hashlib reads each block's buffer: no copy)."""
    digest = hashlib.sha256()
    for block in blocks:
        digest.update(np.ascontiguousarray(block))
    return digest.hexdigest()


def dataset_blocks(ds: h5py.Dataset, chunk_rows: int | None = None) -> Iterator[np.ndarray]:
    """A dataset's rows, ``chunk_rows`` at a time (bounded memory whatever its length)."""
    chunk_rows = chunk_size() if chunk_rows is None else chunk_rows
    for start in range(0, ds.shape[0], chunk_rows):
        yield ds[start : start + chunk_rows]


def content_digest(f: h5py.File, known: dict[str, str] | None = None) -> str:
    """SHA-256 over every object in path order: its path, its attributes as canonical JSON, and for a dataset
    the SHA-256 of its bytes in C order (``known`` supplies those already computed while writing or reading)."""
    known = known or {}
    paths: list[str] = []
    f.visit(paths.append)
    version = plain(f.attrs.get("format_version", VERSION))  # the archive's own version: old archives still check
    digest = hashlib.sha256(f"{FORMAT}/{version}\n".encode())
    digest.update(b"/\n" + attrs_json(f, UNDIGESTED).encode() + b"\n\n")
    for path in sorted(paths):
        obj = f[path]
        data = ""
        if isinstance(obj, h5py.Dataset):
            data = known.get("/" + path) or rows_digest(dataset_blocks(obj))
        digest.update(f"/{path}\n".encode() + attrs_json(obj).encode() + f"\n{data}\n".encode())
    return digest.hexdigest()


def set_attr(obj: h5py.HLObject, name: str, value: Any) -> None:
    """Attributes as stored: strings as fixed-length UTF-8 bytes (inside the checksummed object header, not
    in HDF5's unchecksummed global heap, where variable-length strings would live)."""
    if isinstance(value, str):
        obj.attrs.create(name, np.bytes_(value.encode("utf-8")))
    else:
        obj.attrs[name] = value
