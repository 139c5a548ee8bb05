"""Reading the secure motion memory: an archive opened, validated in the order archives/README.md gives, and read
in chunks.

Every property the format promises is checked, and every failure names the file and what is wrong
(:class:`~encmc_cli.errors.ArchiveError`); whatever a damaged file makes HDF5 raise becomes such an error too.
The memory needs no key to do any of this: it holds the public key only.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import math
import re
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from gmpy2 import mpz

from encmc_cli.crypto.elgamal import CipherArray, first_invalid
from encmc_cli.crypto.encoding import integer_bound_bits
from encmc_cli.crypto.public import SECURE_BITS, PublicKey, public_key_from_fields
from encmc_cli.errors import ArchiveError, EncmcError, WeakKeyWarning
from encmc_cli.memory.format import (FORMAT, PIN_ROWS, SCHEME, VERSION, Check, Rows, SignalSpec, chunk_size,
                                     content_digest, from_rows, plain, rows_digest, signal_name, stream_keys, width)
from encmc_cli.memory.opened import OpenedArchive
from encmc_cli.memory.provenance import (EntryReport, check_pin, check_provenance, entry_digest, history_failure,
                                         newest_entry_report, verify_history)
from encmc_cli.memory.validation import (MAX_HISTORY_ROWS, REQUIRED, REQUIRED_SIGNAL, broken_history_entry,
                                         broken_signal_rule, invalid_signal_values, storage_problem,
                                         unknown_content)
#: A joint's name: no "." (it separates quantity and joint in a signal's name) and no "," (session ``joints``).
_JOINT = re.compile(r"[A-Za-z0-9_-]{1,64}")


#: What HDF5 (through h5py) raises on damaged files, besides the OSError of a failed checksum: reading a
#: corrupt object header or attribute can fail in any of these ways (found by tests/reliability/test_fuzz.py).
DAMAGE = (OSError, RuntimeError, KeyError, ValueError, TypeError, IndexError, OverflowError, UnicodeError,
           AttributeError)



def _pin_digests(rows: np.ndarray) -> list[bytes]:
    """SHA-256 of each PIN_ROWS-row block of ``rows`` (the last one may be shorter)."""
    return [hashlib.sha256(np.ascontiguousarray(rows[i : i + PIN_ROWS])).digest()
            for i in range(0, len(rows), PIN_ROWS)]


class Archive(OpenedArchive):
    """An open archive: metadata parsed and checked, ciphertexts read on demand in chunks.

    Use :func:`open_archive`; ``checks`` lists what was verified, in order.
    """

    def __init__(self, path: Path, f: h5py.File) -> None:
        super().__init__(path, f)
        self.public_key: PublicKey | None = None
        self.signals: dict[str, SignalSpec] = {}
        self.history: list[dict[str, Any]] = []
        #: After a verified pass over the content: SHA-256 of each signal's data (in signal order), and of each
        #: PIN_ROWS-row block of it, so that later reads can be checked against what was verified.
        self.data_hashes: list[str] | None = None
        self._pins: dict[str, list[bytes]] = {}

    # -- the checks, in the order a reader must run them (archives/README.md, "Validation")

    def _check_format(self) -> None:
        f = self._f
        if plain(f.attrs.get("format")) != FORMAT:
            self._fail("format", "not an encmc motion archive (no 'format' attribute)",
                       "pass a file written by 'encmc record' or 'encmc scale'")
        version = plain(f.attrs.get("format_version"))
        if not isinstance(version, int):
            self._fail("format", "the format version is missing", "the file is damaged")
        key = f.get("key")
        if version == 5 and isinstance(key, h5py.Group) and plain(key.attrs.get("scheme")) == "ckks":
            # memory/packed.py's: the lattice scheme's
            self._fail("format", "a lattice (CKKS) archive (format version 5): this takes an ElGamal archive",
                       "use a command that takes lattice archives (inspect, export)")
        if version > VERSION:
            self._fail("format", f"archive format version {version} is newer than this encmc reads ({VERSION})",
                       "upgrade encmc")
        if version < 1:
            self._fail("format", f"unknown archive format version {version}", "the file is damaged")
        self._pass("format", f"{FORMAT} version {version}")

    @property
    def complete(self) -> bool:
        """Whether the writer finished (the "complete" mark), unchecked otherwise."""
        return bool(self._f.attrs.get("complete", False))

    def _check_complete(self) -> None:
        if not bool(self._f.attrs.get("complete", False)):
            self._fail("complete", "the archive is incomplete (its writer never finished)",
                       "record it again; the original was never stored under this name by encmc")
        self._pass("complete", "complete mark present")

    def _check_structure(self) -> None:
        f = self._f
        for where, required in REQUIRED.items():
            obj = f if where == "/" else f.get(where[1:])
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
        self.session = {name: plain(value) for name, value in f["session"].attrs.items()}
        def order(n: str) -> tuple[int, str]:  # by the integer index (as written), damaged ones last
            index = plain(signals[n].attrs.get("index"))
            return (index, n) if isinstance(index, int) and not isinstance(index, bool) else (1 << 62, n)

        for name in sorted(signals, key=order):
            group = signals[name]
            for attr in REQUIRED_SIGNAL:
                if attr not in group.attrs:
                    self._fail("structure", f"attribute '{attr}' of /signals/{name} is missing", "the file is damaged")
            ds = group.get("ciphertext")
            if not isinstance(ds, h5py.Dataset):
                self._fail("structure", f"dataset /signals/{name}/ciphertext is missing", "the file is damaged")
            spec = SignalSpec(**{a: plain(group.attrs[a]) for a in REQUIRED_SIGNAL},
                              terms=plain(group.attrs.get("terms", 1)), joint=plain(group.attrs.get("joint", "yaw")))
            if invalid_signal_values(spec, name):  # memory/validation.py: what each attribute must be
                self._fail("structure", f"/signals/{name} has invalid attributes", "the file is damaged")
            # what the file's format version requires of a signal, and forbids (memory/validation.py)
            broken = broken_signal_rule(group, name, plain(f.attrs.get("format_version")))
            if broken is not None:
                self._fail("structure", broken, "the file is damaged")
            if spec.terms == 1 and "ciphertext_1" in group:
                self._fail("structure", f"/signals/{name} has a second term's dataset but terms = 1",
                           "the file is damaged")
            for _, dataset in spec.streams()[1:]:
                if not isinstance(group.get(dataset), h5py.Dataset):
                    self._fail("structure", f"dataset /signals/{name}/{dataset} is missing", "the file is damaged")
            self.signals[name] = spec
        self._check_joints(plain(f.attrs.get("format_version")))
        try:
            steps, ts = int(self.session["steps"]), float(self.session["Ts"])
        except (TypeError, ValueError):
            steps, ts = -1, math.nan
        if steps < 0 or not (ts > 0):
            self._fail("structure", "session attributes 'steps' or 'Ts' are invalid", "the file is damaged")
        self.history = [{n: plain(v) for n, v in f["history"][k].attrs.items()} for k in sorted(f["history"])]
        self._pass("structure", f"{len(self.signals)} signals, {steps} steps, {len(self.history)} history entries")

    def _check_joints(self, version: Any) -> None:
        """Signals and joints agree (version 4 on): indices 0 … n-1, each joint's signals named after it, and the
        session's ``joints`` (and ``robot``) what the signals say; so that an edit per joint and a replay, which
        find signals by name, meet the same ones."""
        specs = list(self.signals.values())
        if sorted(spec.index for spec in specs) != list(range(len(specs))):
            self._fail("structure", "the signals' indices are not 0, 1, … without gaps or repeats",
                       "the file is damaged")
        if not (isinstance(version, int) and version >= 4):
            return
        joints = list(dict.fromkeys(spec.joint for spec in specs))  # in index order
        for spec in specs:
            if not _JOINT.fullmatch(spec.joint) or spec.name != signal_name(spec.quantity, spec.joint, len(joints)):
                self._fail("structure", f"/signals/{spec.name} does not carry its joint '{spec.joint}' in its name",
                           "the file is damaged")
        for attr, expected in (("joints", ",".join(joints)), ("robot", None)):
            value = self.session.get(attr)
            if value is not None and (not isinstance(value, str) or (expected is not None and value != expected)):
                self._fail("structure", f"session attribute '{attr}' = {str(value)[:60]!r} does not match the "
                           "signals", "the file is damaged")

    def _check_key(self) -> None:
        attrs = {name: plain(value) for name, value in self._f["key"].attrs.items()}
        if attrs.get("scheme") != SCHEME:
            self._fail("public key", f"unknown scheme {attrs.get('scheme')!r}", "this encmc reads " + SCHEME)
        try:
            self.public_key = public_key_from_fields(attrs, f"{self.path} /key")
        except EncmcError as exc:
            self._fail("public key", exc.what.replace(f"{self.path} /key: ", ""), exc.fix)
        self._pass("public key", f"{self.public_key.group.name}, {self.public_key.group.bits} bits, "
                                 f"fingerprint {self.public_key.fingerprint[:16]}…")
        log2_q = self.public_key.group.log2_q
        phi_bits = self.session.get("phi_magnitude_bits", 0.0)
        for spec in self.signals.values():
            # the overflow checks and the decoder's refusals rest on these: a bound below what the gain and the
            # declared physical bound imply, or beyond the plaintext space, is not a bound
            least = float(integer_bound_bits(np.float64(spec.gain), np.float64(spec.bound)))
            bits = spec.magnitude_bits
            if not (isinstance(bits, (int, float)) and math.isfinite(bits) and least - 1e-9 <= bits < log2_q):
                self._fail("structure", f"/signals/{spec.name}: magnitude_bits {bits!r} is not a valid bound for its "
                           "gain and bound", "the file is damaged")
        if not (isinstance(phi_bits, (int, float)) and math.isfinite(phi_bits) and 0 <= phi_bits < log2_q):
            self._fail("structure", f"/session: phi_magnitude_bits {phi_bits!r} is invalid", "the file is damaged")

    @property
    def streams(self) -> list[tuple[str, str, str]]:
        """(block key, signal, dataset path) of every stored term, in the data digest's order."""
        return stream_keys(self.signals.values())

    def _check_datasets(self) -> None:
        w = width(self.public_key)
        for _, _, path in self.streams:
            ds = self._f[path]
            if not ds.fletcher32:
                self._fail("checksum filter", f"/{path} has no fletcher32 checksum",
                           "the file was not written by encmc")
            if ds.dtype != np.uint8 or ds.ndim != 3 or ds.shape[1:] != (2, w) or ds.shape[0] != self.steps:
                self._fail("structure", f"/{path} has shape {ds.shape} and type {ds.dtype}, "
                           f"expected ({self.steps}, 2, {w}) uint8", "the file is damaged")
        self._pass("checksum filter", "fletcher32 on every ciphertext dataset")
        self._check_storage(w)

    def _check_storage(self, w: int) -> None:
        """Every dataset in the file, before a byte of any is read: a signal's term (shape checked above), a
        history entry's small ciphertext rows, or nothing the format declares; none kept outside the file or
        declaring more than it stores (:func:`~encmc_cli.memory.validation.storage_problem`), so that no crafted
        file can make a reader hang or run out of memory."""
        f = self._f
        streams = {path for _, _, path in self.streams}
        found: list[tuple[str, h5py.Dataset]] = []
        f.visititems(lambda path, obj: found.append((path, obj)) if isinstance(obj, h5py.Dataset) else None)
        size = f.id.get_filesize()
        for path in sorted(streams):  # a link could lead a read into another file
            if not isinstance(f.get(path, getlink=True), h5py.HardLink):
                self._fail("storage", f"/{path} is a link, not a dataset of the archive", "the file was not "
                           "written by encmc")
        for path, ds in found:
            parts = path.split("/")
            if path not in streams and not (len(parts) == 3 and parts[0] == "history"):
                self._fail("storage", f"/{path} is a dataset the archive format does not declare",
                           "remove it (encmc reads no content it does not know), or restore the file from a copy")
            if path not in streams and not (ds.dtype == np.uint8 and ds.ndim == 3 and ds.shape[1:] == (2, w)
                                            and ds.shape[0] <= MAX_HISTORY_ROWS):
                self._fail("storage", f"/{path} has shape {ds.shape} and type {ds.dtype}, expected at most "
                           f"{MAX_HISTORY_ROWS} ciphertext rows ({w}-byte components)", "the file is damaged")
            problem = storage_problem(ds, size)
            if problem is not None:
                self._fail("storage", f"/{path} {problem}", "the file was not written by encmc")
        names = sorted(self.signals)
        for name in sorted(f["history"]):
            entry = f["history"][name]
            problem = (broken_history_entry(name, entry, names, w) if isinstance(entry, h5py.Group)
                       else f"/history/{name} is not an entry")
            if problem is not None:
                self._fail("storage", problem, "the file is damaged")
        self._pass("storage", "every dataset declared, stored in the file, within its size")

    def _check_content(self) -> None:
        for _ in self.stream(check_members=True):
            pass

    def stream(self, chunk_rows: int | None = None, check_members: bool = True,
               raw: bool = False) -> Iterator[tuple[int, Rows]]:
        chunk_rows = chunk_size() if chunk_rows is None else chunk_rows
        with self._guard("content"):
            yield from self._stream(chunk_rows, check_members, raw)

    @property
    def pinned(self) -> bool:
        """Whether the content was verified in full and every later read is checked against it."""
        return bool(self._pins)

    def blocks(self, chunk_rows: int | None = None, raw: bool = False) -> Iterator[tuple[int, Rows]]:
        """The archive's rows, block by block ((first step, {stream: (c1, c2)}), or the packed uint8 rows with
        ``raw``): pinned to the verified pass where the archive had one (:meth:`stream_verified`: what replay,
        export and the edits read), else checked as they are read (:meth:`stream`; subgroup membership unless
        ``raw``, whose consumers check what they use). What every reader of rows calls (:mod:`encmc_cli.memory.rows`)."""
        if self.pinned:  # each of the two reads the chunk size where it is None
            return self.stream_verified(chunk_rows, raw=raw)
        return self.stream(chunk_rows, check_members=not raw, raw=raw)

    def stream_verified(self, chunk_rows: int | None = None, raw: bool = False) -> Iterator[tuple[int, Rows]]:
        """The blocks of an archive opened with its content verified (:func:`open_archive`), each checked against
        the verified bytes before it is yielded: a row is used only after it was verified, even if the file is
        changed while it is read. Membership was checked in the verifying pass, so it is not checked again.
        With ``raw`` the blocks are the packed uint8 rows."""
        chunk_rows = chunk_size() if chunk_rows is None else chunk_rows
        if not self.pinned:
            raise ValueError("stream_verified needs an archive opened with content=True")
        if chunk_rows % PIN_ROWS:
            raise ValueError(f"blocks of {chunk_rows} rows are not whole pinned blocks of {PIN_ROWS}")
        with self._guard("content"):
            datasets = {key: self._f[path] for key, _, path in self.streams}
            where = {key: _where(key, path) for key, _, path in self.streams}
            for start in range(0, self.steps, chunk_rows):
                block: Rows = {}
                for name, ds in datasets.items():
                    rows = self._read(ds, start, start + chunk_rows, where[name])
                    expected = self._pins[name][start // PIN_ROWS : (start + len(rows) + PIN_ROWS - 1) // PIN_ROWS]
                    if _pin_digests(rows) != expected:
                        self._fail("content", f"/signals/{where[name]} changed near step {start} after it was "
                                   "verified",
                                   "make sure nothing writes the archive while it is read")
                    block[name] = rows if raw else from_rows(rows)
                yield start, block

    def _stream(self, chunk_rows: int, check_members: bool, raw: bool) -> Iterator[tuple[int, Rows]]:
        """All signals in lockstep, (first step, {signal: (c1, c2)}) per block, verified as they are read;
        with ``raw`` the blocks are the packed uint8 rows (and membership is not checked).

        fletcher32 is verified by HDF5 on every read, subgroup membership per block (``check_members``), and
        the content digest once the last block has been read: a consumer that writes its output atomically
        (scale) therefore never publishes anything derived from a damaged archive. A full checked pass (the one
        :meth:`verify` makes) also pins the data for :meth:`stream_verified`.
        """
        group = self.public_key.group
        streams = self.streams
        hashers = {key: hashlib.sha256() for key, _, _ in streams}
        pins: dict[str, list[bytes]] = {key: [] for key, _, _ in streams}
        pinning = check_members and not raw and chunk_rows % PIN_ROWS == 0
        datasets = {key: self._f[path] for key, _, path in streams}
        where = {key: _where(key, path) for key, _, path in streams}  # what a message names
        for start in range(0, self.steps, chunk_rows):
            block: Rows = {}
            for name, ds in datasets.items():
                rows = self._read(ds, start, start + chunk_rows, where[name])
                hashers[name].update(np.ascontiguousarray(rows))
                if pinning:
                    pins[name].extend(_pin_digests(rows))
                if raw:
                    block[name] = rows
                    continue
                c1, c2 = from_rows(rows)
                if check_members:
                    bad = first_invalid(group, c1, c2)
                    if bad is not None:
                        self._fail("ciphertexts", f"/signals/{where[name]} step {start + bad} is not a valid ciphertext "
                                   "(outside 0 < c < p or the quadratic-residue subgroup)", "the file is damaged")
                block[name] = (c1, c2)
            yield start, block
        if check_members and not raw:
            self._pass("ciphertexts", f"{self.steps * len(streams)} ciphertexts in the subgroup")
        known = {"/" + path: hashers[key].hexdigest() for key, _, path in streams}
        try:
            actual = content_digest(self._f, known)
        except OSError:
            self._fail("content digest", "a history dataset fails its checksum", "the file is damaged")
        if actual != plain(self._f.attrs["content_digest"]):
            self._fail("content digest", "the content digest does not match (the file was altered)",
                       "restore it from a copy")
        self._pass("content digest", f"sha256 {actual[:16]}…")
        if check_members and not raw:  # only a checked pass speaks for the data
            self.data_hashes = [hashers[key].hexdigest() for key, _, _ in streams]
        if pinning:
            self._pins = pins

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
        except EncmcError:  # said already (a usage error is a ValueError too: not h5py's damage)
            raise
        except DAMAGE as exc:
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

    def chunks(self, name: str, chunk_rows: int | None = None) -> Iterator[tuple[int, list[mpz], list[mpz]]]:
        """(first step, c1, c2) blocks of signal ``name``, in order, ``chunk_rows`` at a time."""
        chunk_rows = chunk_size() if chunk_rows is None else chunk_rows
        with self._guard("content"):
            for n, rows in enumerate(self._blocks(name, chunk_rows)):
                c1, c2 = from_rows(rows)
                yield n * chunk_rows, c1, c2

    def _blocks(self, name: str, chunk_rows: int | None = None) -> Iterator[np.ndarray]:
        """The raw (n, 2, W) rows of signal ``name`` (its first term), ``chunk_rows`` at a time, each checked by
        fletcher32."""
        return self._path_blocks(f"signals/{name}/ciphertext", chunk_rows)

    def _path_blocks(self, path: str, chunk_rows: int | None = None) -> Iterator[np.ndarray]:
        chunk_rows = chunk_size() if chunk_rows is None else chunk_rows
        ds = self._f[path]
        for start in range(0, ds.shape[0], chunk_rows):
            yield self._read(ds, start, start + chunk_rows, path.removeprefix("signals/"))

    def cipher_array(self, name: str, c1: list[mpz], c2: list[mpz]) -> CipherArray:
        """Wrap a block of signal ``name`` with its gain and magnitude bound."""
        spec = self.signals[name]
        return CipherArray(self.public_key.group, c1, c2, (len(c1),), spec.gain, spec.magnitude_bits)

    @property
    def signed(self) -> bool:
        """Whether any entry of the edit history carries a signature (which every reader then verifies)."""
        with self._guard("history"):
            return any("signature" in self._f["history"][name].attrs for name in self._f["history"])

    @property
    def version(self) -> str | None:
        """The newest history entry's digest (SHA-256 of its attributes and datasets): it chains to every entry
        before it and names the data's digest and the manifest of the metadata, so it names this version of this
        recording; what ``inspect`` prints and ``--pin`` takes. None without a history entry."""
        return self._entry_digest(-1)

    @property
    def recording(self) -> str | None:
        """The first history entry's digest: which recording this archive was edited from (its every edit keeps
        it)."""
        return self._entry_digest(0)

    def _entry_digest(self, index: int) -> str | None:
        with self._guard("history"):
            names = sorted(self._f["history"])
            return entry_digest(self._f["history"][names[index]]) if names else None

    def verify_content(self) -> None:
        """The content's checks (checksums, membership, digest): what ``verify(content=True)`` adds, run later."""
        with self._guard("content"):
            self._check_content()

    def newest_entry_failure(self, trusted: list[str]) -> ArchiveError | None:
        """The newest history entry's signature and manifest, checked before a byte of signal data is read
        (:func:`~encmc_cli.memory.provenance.newest_entry_report`), as the error to report, or None."""
        with self._guard("history"):
            report = newest_entry_report(self._f["history"], trusted)
        return None if report is None else history_failure(self.path, [report], trusted_required=bool(trusted))

    def provenance(self, trusted: list[str]) -> list[EntryReport]:
        """The edit history's chain and signatures (provenance.verify_history); reads the data once."""
        with self._guard("history"):
            hashes = self.data_hashes or [rows_digest(self._path_blocks(path)) for _, _, path in self.streams]
            return verify_history(self._f["history"], hashes, trusted)

    @property
    def format(self) -> Any:
        """The root's ``format`` attribute as stored (None where it is missing)."""
        return plain(self._f.attrs.get("format"))

    @property
    def format_version(self) -> Any:
        return plain(self._f.attrs.get("format_version"))

    def unknown_content(self) -> list[str]:
        """What this archive holds that encmc does not write (:func:`encmc_cli.memory.validation.unknown_content`):
        what an edit would drop."""
        with self._guard("structure"):
            return unknown_content(self._f, self.signals)

    @property
    def content_digest(self) -> str:
        """The stored content digest (checked by :meth:`verify`)."""
        return str(plain(self._f.attrs["content_digest"]))

    def newest_entry_digest(self) -> str:
        """The digest of the newest history entry's canonical bytes (what a later edit chains to)."""
        with self._guard("history"):
            group = self._f["history"]
            return entry_digest(group[sorted(group)[-1]])

    def history_ciphertexts(self, index: int) -> dict[str, tuple[list[mpz], list[mpz]]]:
        with self._guard("history"):
            group = self._f["history"][sorted(self._f["history"])[index]]
            return {name: from_rows(group[name][()]) for name in group if isinstance(group[name], h5py.Dataset)}


def _where(key: str, path: str) -> str:
    """How a message names a stored term: the signal for its first term, SIGNAL/ciphertext_1 for the second."""
    return key if path.endswith("/ciphertext") else path.removeprefix("signals/")


def open_archive(path: str | Path, verify: bool = True, content: bool = True, locking: bool = True) -> Archive:
    """Open and validate an archive; every problem is an ArchiveError naming the file and what is wrong.

    ``verify=False`` opens it unchecked, for :func:`inspect_archive`, which runs and reports the checks itself.
    ``locking=False``: without HDF5's shared lock, for an editor that holds the exclusive one
    (:mod:`encmc_cli.infra.inplace`).
    """
    archive = _opened(path, verify, content, locking)
    if verify:
        warn_if_weak(archive)
    return archive


def _opened(path: str | Path, verify: bool, content: bool, locking: bool) -> Archive:
    """:func:`open_archive` without its warning (whoever calls this warns, naming its own caller's line)."""
    path = Path(path)
    if not path.exists():
        raise ArchiveError(f"archive {path} does not exist", "check the path")
    if path.is_dir():
        raise ArchiveError(f"{path} is a folder, not an archive", "give the .h5 file")
    if not path.is_file():  # a FIFO would block HDF5's open forever, a device would be read as data
        raise ArchiveError(f"{path} is not a regular file (a FIFO or a device)", "pass the archive itself")
    try:
        f = h5py.File(path, "r", locking=locking)
    except OSError as exc:
        if exc.errno == errno.EAGAIN or "unable to lock file" in str(exc):
            raise ArchiveError(f"{path} is in use: another program is writing or editing it (it holds the file's "
                               "lock)", "wait until it has finished and run the command again") from None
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


def warn_if_weak(archive: Archive) -> None:
    """A :class:`~encmc_cli.errors.WeakKeyWarning` for an archive under a key below 2048 bits: every command and
    service that reads one says so. Called by the public opening functions only: the warning names the line
    that called them."""
    bits = archive.public_key.group.bits if archive.public_key is not None else SECURE_BITS
    if bits < SECURE_BITS:
        warnings.warn(f"{archive.path.name} is encrypted under a {bits}-bit key, which is breakable: for "
                      f"reproducing the paper only (use keys of {SECURE_BITS} bits or more for anything real)",
                      WeakKeyWarning, stacklevel=3)


def open_trusted(path: str | Path, trusted: list[str] = (), content: bool = True, locking: bool = True,
                 pin: str | None = None) -> Archive:
    """Open and verify an archive before any work: every check (the content too, unless ``content=False``), and
    with ``trusted`` (signers' public keys, hex) the edit history against them
    (:func:`~encmc_cli.memory.provenance.history_failure`); raises the one-line ArchiveError of the first failure.
    Without ``trusted``, a history that carries a signature is verified all the same (an invalid signature, or a
    signed manifest that no longer matches, is refused whether or not trust was asked for); only an absent
    signature is allowed. With ``pin`` (a version's digest, :attr:`Archive.version`), the whole history is
    verified and the newest entry must be that version: a signature alone does not say which of its signer's
    versions or archives this is (rollback, substitution)."""
    pin = check_pin(pin)
    # the data is read only after the newest entry's signature and manifest (which binds every shape and gain)
    # have been checked: a forged file is refused on what it claims, before anything it claims is read
    opened = _opened(path, verify=True, content=False, locking=locking)
    warn_if_weak(opened)
    try:
        check_provenance(opened, list(trusted), pin, opened.verify_content if content else None)
    except BaseException:
        opened.close()
        raise
    return opened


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
    warn_if_weak(archive)
    return archive, archive.checks, None
