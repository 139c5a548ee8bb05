"""The secure motion memory D (paper eq. (11)): an HDF5 archive of ciphertexts, specified in archives/README.md.

What it holds: the format name and version, the public key and its fingerprint, the session's timing, per signal
its name, unit, gain, declared bound and ciphertexts (fixed-width big-endian uint8 rows, chunked, fletcher32),
an edit history, a content digest and a completeness mark written last. What it never holds: the secret key,
encryption randomness, or any plaintext of the motion.

Writing streams rows in chunks (bounded memory, whatever the length) into a temporary file that is renamed into
place only when complete (:mod:`encmc_cli.atomic`). Reading validates every property and names what is wrong.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import json
import math
from collections.abc import Iterable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from gmpy2 import mpz

from encmc_cli import __version__, interrupts
from encmc_cli.atomic import atomic_output
from encmc_cli.crypto.elgamal import CipherArray, first_invalid
from encmc_cli.crypto.keys import PublicKey, public_fields, public_key_from_fields
from encmc_cli.errors import ArchiveError, EncmcError
from encmc_cli.provenance import Signer, seal_entry, verify_history

FORMAT = "encmc-motion-archive"
VERSION = 1
SCHEME = "elgamal-qr-safe-prime"
CHUNK_ROWS = 1024
#: Root attributes the content digest leaves out: the digest itself and the mark written after it.
_UNDIGESTED = ("content_digest", "complete")

#: A block of rows per signal: (c1, c2) component lists, or already-packed (n, 2, W) uint8 rows.
Rows = dict[str, "tuple[list[mpz], list[mpz]] | np.ndarray"]


@dataclass(frozen=True)
class SignalSpec:
    """A stored signal: its meaning, its encoding gain and the public bounds the overflow checks use."""

    name: str  # "theta" (θ_l) or "tau_ext" (τ̂e_l)
    index: int  # column order: 0 for θ_l, 1 for τ̂e_l
    unit: str
    description: str
    gain: float  # total gain of the stored plaintexts (γ_ξ, times γ_α for each scaling)
    bound: float  # declared physical bound on |value| in `unit` (times the α bound for each scaling)
    magnitude_bits: float  # log2 of the bound on the integer plaintext |k|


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


def _plain(value: Any) -> Any:
    """An HDF5 attribute as canonical JSON-able Python (for the content digest)."""
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    if isinstance(value, np.ndarray):
        return [_plain(v) for v in value.tolist()]
    if isinstance(value, np.generic):
        return value.item()
    return value


def _attrs_json(obj: h5py.HLObject, skip: tuple[str, ...] = ()) -> str:
    attrs = {name: _plain(obj.attrs[name]) for name in sorted(obj.attrs) if name not in skip}
    return json.dumps(attrs, sort_keys=True, allow_nan=True)


def _dataset_digest(ds: h5py.Dataset, chunk_rows: int = CHUNK_ROWS) -> str:
    digest = hashlib.sha256()
    for start in range(0, ds.shape[0], chunk_rows):
        digest.update(np.ascontiguousarray(ds[start : start + chunk_rows]))  # hashlib reads the buffer: no copy
    return digest.hexdigest()


def content_digest(f: h5py.File, known: dict[str, str] | None = None) -> str:
    """SHA-256 over every object in path order: its path, its attributes as canonical JSON, and for a dataset
    the SHA-256 of its bytes in C order (``known`` supplies those already computed while writing)."""
    known = known or {}
    paths: list[str] = []
    f.visit(paths.append)
    digest = hashlib.sha256(f"{FORMAT}/{VERSION}\n".encode())
    digest.update(b"/\n" + _attrs_json(f, _UNDIGESTED).encode() + b"\n\n")
    for path in sorted(paths):
        obj = f[path]
        data = ""
        if isinstance(obj, h5py.Dataset):
            data = known.get("/" + path) or _dataset_digest(obj)
        digest.update(f"/{path}\n".encode() + _attrs_json(obj).encode() + f"\n{data}\n".encode())
    return digest.hexdigest()


def _set(obj: h5py.HLObject, name: str, value: Any) -> None:
    """Attributes as stored: strings as fixed-length UTF-8 bytes (inside the checksummed object header, not
    in HDF5's unchecksummed global heap, where variable-length strings would live)."""
    if isinstance(value, str):
        obj.attrs.create(name, np.bytes_(value.encode("utf-8")))
    else:
        obj.attrs[name] = value


def write_archive(
    final: str | Path,
    public_key: PublicKey,
    session: dict[str, Any],
    signals: list[SignalSpec],
    history: list[HistoryEntry],
    rows: Iterable[Rows],
    force: bool = False,
    chunk_rows: int = CHUNK_ROWS,
    sign: "Signer | None" = None,
) -> dict[str, Any]:
    """Write an archive from an iterator of row blocks ({signal: (c1, c2)}, any length each), atomically.

    Memory stays bounded by ``chunk_rows`` rows per signal whatever the archive's length. Returns the summary
    (path, steps, digest). If anything fails, nothing appears under ``final``.
    """
    w = width(public_key)
    names = [s.name for s in signals]
    with atomic_output(final, force=force) as tmp:
        # libver "latest": object headers and the superblock carry checksums, so damaged metadata is an
        # error instead of whatever a damaged header makes HDF5 do (tests/reliability/test_fuzz.py found hangs)
        with h5py.File(tmp, "w", libver="latest") as f:
            _set(f, "format", FORMAT)
            _set(f, "format_version", VERSION)
            _set(f, "created_by", f"encmc {__version__}")
            _set(f, "complete", False)
            key = f.create_group("key")
            _set(key, "scheme", SCHEME)
            for name, value in public_fields(public_key).items():
                _set(key, name, value)
            sess = f.create_group("session")
            for name, value in session.items():
                _set(sess, name, value)
            datasets: dict[str, h5py.Dataset] = {}
            hashers = {}
            for spec in signals:
                group = f.create_group(f"signals/{spec.name}")
                for name, value in asdict(spec).items():
                    _set(group, name, value)
                datasets[spec.name] = group.create_dataset(
                    "ciphertext", shape=(0, 2, w), maxshape=(None, 2, w), dtype=np.uint8,
                    chunks=(chunk_rows, 2, w), fletcher32=True,
                )
                hashers[spec.name] = hashlib.sha256()
            hist = f.create_group("history")
            for n, entry in enumerate(history):
                _write_history_entry(hist.create_group(f"{n:04d}"), entry, w)

            pending: dict[str, list[np.ndarray]] = {name: [] for name in names}
            counts = {name: 0 for name in names}
            written = 0

            def flush(force_all: bool) -> int:
                nonlocal written
                size = min(sum(len(b) for b in pending[n]) for n in names)
                take = size if force_all else (size // chunk_rows) * chunk_rows
                if take == 0:
                    return written
                for name in names:
                    block = np.concatenate(pending[name]) if len(pending[name]) > 1 else pending[name][0]
                    ds = datasets[name]
                    ds.resize(written + take, axis=0)
                    ds[written : written + take] = block[:take]
                    hashers[name].update(np.ascontiguousarray(block[:take]))
                    pending[name] = [block[take:]] if take < len(block) else []
                written += take
                return written

            for block in rows:
                interrupts.check()
                if set(block) != set(names):
                    raise ValueError(f"row block has signals {sorted(block)}, expected {sorted(names)}")
                for name in names:
                    rows_in = block[name]
                    packed = rows_in if isinstance(rows_in, np.ndarray) else to_rows(*rows_in, w)
                    pending[name].append(packed)
                    counts[name] += len(packed)
                if min(counts.values()) - written >= chunk_rows:
                    flush(False)
            if len(set(counts.values())) != 1:
                raise ValueError(f"signals have different lengths: {counts}")
            flush(True)
            _set(sess, "steps", written)
            known = {f"/signals/{name}/ciphertext": hashers[name].hexdigest() for name in names}
            if history:  # chain the newest edit to its predecessor and to the data; sign it if asked
                seal_entry(hist, f"{len(history) - 1:04d}", [hashers[name].hexdigest() for name in names], sign,
                           _set)
            digest = content_digest(f, known)
            _set(f, "content_digest", digest)
            _set(f, "complete", True)  # last: an archive without it was never finished
    return {"path": str(final), "steps": written, "content_digest": digest}


def _write_history_entry(group: h5py.Group, entry: HistoryEntry, w: int) -> None:
    for name, value in entry.attrs.items():
        _set(group, name, value)
    for name, (c1, c2) in entry.ciphertexts.items():
        group.create_dataset(name, data=to_rows(c1, c2, w), fletcher32=True, chunks=(len(c1), 2, w))


# ------------------------------------------------------------------------------------------------- reading

_REQUIRED_ROOT = ("format", "format_version", "created_by", "complete", "content_digest")
_REQUIRED_KEY = ("scheme", "group", "bits", "p", "q", "g", "h", "exponent_bits", "fingerprint")
_REQUIRED_SESSION = ("Ts", "steps", "scenario")
_REQUIRED_SIGNAL = tuple(SignalSpec.__dataclass_fields__)


#: What HDF5 (through h5py) raises on damaged files, besides the OSError of a failed checksum: reading a
#: corrupt object header or attribute can fail in any of these ways (found by tests/reliability/test_fuzz.py).
_DAMAGE = (OSError, RuntimeError, KeyError, ValueError, TypeError, IndexError, OverflowError, UnicodeError,
           AttributeError)


class Archive:
    """An open archive: metadata parsed and checked, ciphertexts read on demand in chunks.

    Use :func:`open_archive`; ``checks`` lists what was verified, in order.
    """

    def __init__(self, path: Path, f: h5py.File) -> None:
        self.path = path
        self._f = f
        self.checks: list[Check] = []
        self.public_key: PublicKey | None = None
        self.session: dict[str, Any] = {}
        self.signals: dict[str, SignalSpec] = {}
        self.history: list[dict[str, Any]] = []

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> Archive:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def steps(self) -> int:
        return int(self.session["steps"])

    def _fail(self, check: str, what: str, fix: str) -> None:
        self.checks.append(Check(check, False, what))
        raise ArchiveError(f"{self.path}: {what}", fix)

    def _pass(self, check: str, detail: str) -> None:
        self.checks.append(Check(check, True, detail))

    # -- the checks, in the order a reader must run them (archives/README.md, "Validation")

    def _check_format(self) -> None:
        f = self._f
        if _plain(f.attrs.get("format")) != FORMAT:
            self._fail("format", "not an encmc motion archive (no 'format' attribute)",
                       "pass a file written by 'encmc record' or 'encmc scale'")
        version = _plain(f.attrs.get("format_version"))
        if not isinstance(version, int):
            self._fail("format", "the format version is missing", "the file is damaged")
        if version > VERSION:
            self._fail("format", f"archive format version {version} is newer than this encmc reads ({VERSION})",
                       "upgrade encmc")
        if version < 1:
            self._fail("format", f"unknown archive format version {version}", "the file is damaged")
        self._pass("format", f"{FORMAT} version {version}")

    def _check_complete(self) -> None:
        if not bool(self._f.attrs.get("complete", False)):
            self._fail("complete", "the archive is incomplete (its writer never finished)",
                       "record it again; the original was never stored under this name by encmc")
        self._pass("complete", "complete mark present")

    def _check_structure(self) -> None:
        f = self._f
        needs = [("/", f, _REQUIRED_ROOT), ("/key", f.get("key"), _REQUIRED_KEY),
                 ("/session", f.get("session"), _REQUIRED_SESSION)]
        for where, obj, required in needs:
            if not isinstance(obj, h5py.Group):
                self._fail("structure", f"group {where} is missing", "the file is damaged")
            for name in required:
                if name not in obj.attrs:
                    self._fail("structure", f"attribute '{name}' of {where} is missing", "the file is damaged")
        signals = f.get("signals")
        if not isinstance(signals, h5py.Group) or not len(signals):
            self._fail("structure", "group /signals is missing or empty", "the file is damaged")
        if not isinstance(f.get("history"), h5py.Group):
            self._fail("structure", "group /history is missing", "the file is damaged")
        self.session = {name: _plain(value) for name, value in f["session"].attrs.items()}
        for name in sorted(signals, key=lambda n: str(_plain(signals[n].attrs.get("index", "")))):
            group = signals[name]
            for attr in _REQUIRED_SIGNAL:
                if attr not in group.attrs:
                    self._fail("structure", f"attribute '{attr}' of /signals/{name} is missing", "the file is damaged")
            ds = group.get("ciphertext")
            if not isinstance(ds, h5py.Dataset):
                self._fail("structure", f"dataset /signals/{name}/ciphertext is missing", "the file is damaged")
            try:
                spec = SignalSpec(**{a: _plain(group.attrs[a]) for a in _REQUIRED_SIGNAL})
                ok = (spec.name == name and math.isfinite(spec.gain) and spec.gain > 0
                      and math.isfinite(spec.bound) and spec.bound > 0)
            except TypeError:
                ok = False
            if not ok:
                self._fail("structure", f"/signals/{name} has invalid attributes", "the file is damaged")
            self.signals[name] = spec
        try:
            steps, ts = int(self.session["steps"]), float(self.session["Ts"])
        except (TypeError, ValueError):
            steps, ts = -1, math.nan
        if steps < 0 or not (ts > 0):
            self._fail("structure", "session attributes 'steps' or 'Ts' are invalid", "the file is damaged")
        self.history = [{n: _plain(v) for n, v in f["history"][k].attrs.items()} for k in sorted(f["history"])]
        self._pass("structure", f"{len(self.signals)} signals, {steps} steps, {len(self.history)} history entries")

    def _check_key(self) -> None:
        attrs = {name: _plain(value) for name, value in self._f["key"].attrs.items()}
        if attrs.get("scheme") != SCHEME:
            self._fail("public key", f"unknown scheme {attrs.get('scheme')!r}", "this encmc reads " + SCHEME)
        try:
            self.public_key = public_key_from_fields(attrs, f"{self.path} /key")
        except EncmcError as exc:
            self._fail("public key", exc.what.replace(f"{self.path} /key: ", ""), exc.fix)
        self._pass("public key", f"{self.public_key.group.name}, {self.public_key.group.bits} bits, "
                                 f"fingerprint {self.public_key.fingerprint[:16]}…")

    def _check_datasets(self) -> None:
        w = width(self.public_key)
        for name in self.signals:
            ds = self._f[f"signals/{name}/ciphertext"]
            if not ds.fletcher32:
                self._fail("checksum filter", f"/signals/{name}/ciphertext has no fletcher32 checksum",
                           "the file was not written by encmc")
            if ds.dtype != np.uint8 or ds.ndim != 3 or ds.shape[1:] != (2, w) or ds.shape[0] != self.steps:
                self._fail("structure", f"/signals/{name}/ciphertext has shape {ds.shape} and type {ds.dtype}, "
                           f"expected ({self.steps}, 2, {w}) uint8", "the file is damaged")
        self._pass("checksum filter", "fletcher32 on every ciphertext dataset")

    def _check_content(self) -> None:
        for _ in self.stream(check_members=True):
            pass

    def stream(self, chunk_rows: int = CHUNK_ROWS, check_members: bool = True,
               raw: bool = False) -> Iterator[tuple[int, Rows]]:
        with self._guard("content"):
            yield from self._stream(chunk_rows, check_members, raw)

    def _stream(self, chunk_rows: int, check_members: bool, raw: bool) -> Iterator[tuple[int, Rows]]:
        """All signals in lockstep, (first step, {signal: (c1, c2)}) per block, verified as they are read;
        with ``raw`` the blocks are the packed uint8 rows (and membership is not checked).

        fletcher32 is verified by HDF5 on every read, subgroup membership per block (``check_members``), and
        the content digest once the last block has been read: a consumer that writes its output atomically
        (scale) therefore never publishes anything derived from a damaged archive.
        """
        group = self.public_key.group
        hashers = {name: hashlib.sha256() for name in self.signals}
        datasets = {name: self._f[f"signals/{name}/ciphertext"] for name in self.signals}
        for start in range(0, self.steps, chunk_rows):
            block: Rows = {}
            for name, ds in datasets.items():
                rows = self._read(ds, start, start + chunk_rows, name)
                hashers[name].update(np.ascontiguousarray(rows))
                if raw:
                    block[name] = rows
                    continue
                c1, c2 = from_rows(rows)
                if check_members:
                    bad = first_invalid(group, c1, c2)
                    if bad is not None:
                        self._fail("ciphertexts", f"/signals/{name} step {start + bad} is not a valid ciphertext "
                                   "(outside 0 < c < p or the quadratic-residue subgroup)", "the file is damaged")
                block[name] = (c1, c2)
            yield start, block
        if check_members and not raw:
            self._pass("ciphertexts", f"{self.steps * len(self.signals)} ciphertexts in the subgroup")
        known = {f"/signals/{name}/ciphertext": h.hexdigest() for name, h in hashers.items()}
        try:
            actual = content_digest(self._f, known)
        except OSError:
            self._fail("content digest", "a history dataset fails its checksum", "the file is damaged")
        if actual != _plain(self._f.attrs["content_digest"]):
            self._fail("content digest", "the content digest does not match (the file was altered)",
                       "restore it from a copy")
        self._pass("content digest", f"sha256 {actual[:16]}…")

    def _read(self, ds: h5py.Dataset, start: int, stop: int, name: str) -> np.ndarray:
        try:
            return ds[start:stop]
        except OSError:
            self._fail("checksum filter", f"/signals/{name} fails its fletcher32 checksum near step {start} "
                       "(the data is corrupt)", "restore the archive from a copy")
            raise  # unreachable: _fail raises

    @contextlib.contextmanager
    def _guard(self, check: str) -> Iterator[None]:
        """Turn whatever a damaged file makes h5py raise into one ArchiveError naming the file."""
        try:
            yield
        except ArchiveError:
            raise
        except _DAMAGE as exc:
            self.checks.append(Check(check, False, f"unreadable ({type(exc).__name__})"))
            raise ArchiveError(f"{self.path} is damaged: {type(exc).__name__} while reading ({check})",
                               "restore the archive from a copy") from None

    def verify(self, content: bool = True) -> None:
        """Run every check in order; raise ArchiveError at the first that fails."""
        for name, step in (("format", self._check_format), ("complete", self._check_complete),
                           ("structure", self._check_structure), ("public key", self._check_key),
                           ("checksum filter", self._check_datasets),
                           *((("content", self._check_content),) if content else ())):
            with self._guard(name):
                step()

    # -- data

    def chunks(self, name: str, chunk_rows: int = CHUNK_ROWS) -> Iterator[tuple[int, list[mpz], list[mpz]]]:
        """(first step, c1, c2) blocks of signal ``name``, in order, ``chunk_rows`` at a time."""
        with self._guard("content"):
            ds = self._f[f"signals/{name}/ciphertext"]
            for start in range(0, self.steps, chunk_rows):
                c1, c2 = from_rows(self._read(ds, start, start + chunk_rows, name))
                yield start, c1, c2

    def cipher_array(self, name: str, c1: list[mpz], c2: list[mpz]) -> CipherArray:
        """Wrap a block of signal ``name`` with its gain and magnitude bound."""
        spec = self.signals[name]
        return CipherArray(self.public_key.group, c1, c2, (len(c1),), spec.gain, spec.magnitude_bits)

    def provenance(self, trusted: list[str]) -> list:
        """The edit history's chain and signatures (provenance.verify_history); reads the data once."""
        with self._guard("history"):
            hashes = []
            for name in self.signals:
                ds = self._f[f"signals/{name}/ciphertext"]
                digest = hashlib.sha256()
                for start in range(0, ds.shape[0], CHUNK_ROWS):
                    digest.update(np.ascontiguousarray(self._read(ds, start, start + CHUNK_ROWS, name)))
                hashes.append(digest.hexdigest())
            return verify_history(self._f["history"], hashes, trusted)

    def history_ciphertexts(self, index: int) -> dict[str, tuple[list[mpz], list[mpz]]]:
        with self._guard("history"):
            group = self._f["history"][sorted(self._f["history"])[index]]
            return {name: from_rows(group[name][()]) for name in group if isinstance(group[name], h5py.Dataset)}


def open_archive(path: str | Path, verify: bool = True, content: bool = True) -> Archive:
    """Open and validate an archive; every problem is an ArchiveError naming the file and what is wrong.

    ``verify=False`` opens it unchecked, for :func:`inspect_archive`, which runs and reports the checks itself.
    """
    path = Path(path)
    if not path.exists():
        raise ArchiveError(f"archive {path} does not exist", "check the path")
    if path.is_dir():
        raise ArchiveError(f"{path} is a folder, not an archive", "give the .h5 file")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        reason = "is truncated" if "truncated" in str(exc) else "is not an HDF5 file (or is damaged)"
        if not _readable(path):
            reason = "cannot be read (permissions?)"
        raise ArchiveError(f"{path} {reason}", "pass an archive written by 'encmc record' or 'encmc scale'") from None
    archive = Archive(path, f)
    if verify:
        try:
            archive.verify(content)
        except BaseException:
            archive.close()
            raise
    return archive


def _readable(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            f.read(1)
        return True
    except OSError:
        return False


def inspect_archive(path: str | Path) -> tuple[Archive | None, list[Check], ArchiveError | None]:
    """Run every check and report, without raising: (archive or None, checks so far, the failure if any)."""
    try:
        archive = open_archive(path, verify=False)
    except ArchiveError as exc:
        return None, [Check("readable", False, exc.what)], exc
    archive.checks.append(Check("readable", True, "HDF5 file opened"))
    try:
        archive.verify()
    except ArchiveError as exc:
        return archive, archive.checks, exc
    return archive, archive.checks, None
