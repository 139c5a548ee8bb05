"""Archives on the lattice scheme (format version 5): each signal stored packed, many steps per ciphertext.

A CKKS ciphertext holds 4096 values, so an archive stores each signal (θ_l, τ̂e_l of every joint) as blocks of
:data:`BLOCK_STEPS` consecutive steps, one ciphertext each, the upper half of its slots zero (room for filters
and shifts over time that do not wrap a block's end onto its start). A 15-s session at 50 Hz is one ciphertext
per signal. Layout (archives/README.md, "Version 5"):

- root attributes as every version's (``format``, ``format_version`` = 5, ``created_by``, ``complete``,
  ``content_digest``);
- ``key``: ``scheme`` = "ckks", ``parameters``, ``primes`` (hex, comma-separated) and ``fingerprint``; not the
  evaluation keys (megabytes): a keyless edit takes the public key file;
- ``session``: as every version's;
- ``signals/NAME``: the signal's attributes (``unit``, ``description``, ``bound``, ``joint``, ``index``,
  ``block_steps``, ``levels``: the products its ciphertexts still allow) and two datasets, ``ciphertexts`` (the
  blocks' serializations, one after the other, uint8) and ``offsets`` (int64, blocks + 1), both checksummed;
- ``history/NNNN``: each edit's attributes, and the ciphertexts it keeps (a scaling's Enc(α) per joint,
  ``enc_alpha_JOINT``: uint8, checksummed; never α itself).

The guarantees are those of every version: published under its name only when whole (``atomic_output``, the
``complete`` mark last), the content digest over every object (:func:`~encmc_cli.memory.format.content_digest`),
nothing of the motion in plaintext. Written by :func:`write_packed_archive`, read by :class:`PackedArchive`.
"""

from __future__ import annotations

import errno
import hashlib
import os
import re
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from encmc_cli import __version__
from encmc_cli.crypto.lattice.params import check_primes, parameter_set
from encmc_cli.errors import ArchiveError, KeyFileError
from encmc_cli.infra import interrupts
from encmc_cli.infra.atomic import atomic_output
from encmc_cli.memory.format import FORMAT, JOINT_NAME, HistoryEntry, content_digest, plain, set_attr, utc_now
from encmc_cli.memory.hdf5io import LIBVER, WriteThrough
from encmc_cli.memory.opened import OpenedArchive
from encmc_cli.memory.provenance import (EntryReport, Signer, check_pin, check_provenance, entry_digest,
                                         history_failure, newest_entry_report, seal_entry, verify_history)
from encmc_cli.memory.validation import storage_problem

PACKED_VERSION = 5
PACKED_SCHEME = "ckks"
#: Steps per ciphertext: half of ckks-8192's 4096 slots (the other half zero).
BLOCK_STEPS = 2048
#: The largest block a reader takes (a ckks-8192 ciphertext at its top level is about 400 KB).
MAX_BLOCK_BYTES = 4 << 20
#: The datasets a history entry may hold: a scaling's Enc(α) of a joint.
HISTORY_DATA = re.compile(r"enc_alpha_[A-Za-z0-9_-]{1,64}")


@dataclass(frozen=True)
class PackedSignal:
    """A stored signal of a packed archive."""

    name: str
    index: int
    unit: str
    description: str
    bound: float
    joint: str
    block_steps: int = BLOCK_STEPS
    levels: int = 2


def write_packed_archive(final: str | Path, public: Any, session: dict[str, Any], signals: list[PackedSignal],
                         history: list[HistoryEntry], blocks: dict[str, list[bytes]], force: bool = False,
                         sign: Signer | None = None, like: os.stat_result | None = None) -> dict[str, Any]:
    """Write a packed archive atomically: ``blocks[name]`` are the serialized ciphertexts of signal ``name``, in
    time order, each :attr:`PackedSignal.block_steps` steps (the last one fewer). The newest history entry is
    chained to the one before it, names the data's digest and the manifest of the metadata, and is signed with
    ``sign`` where given (memory/provenance.py, as on ElGamal). Returns (path, steps, digest). If anything fails,
    nothing appears under ``final``. ``like``: the file an edit in place replaces (its mode and owner are kept,
    :func:`~encmc_cli.infra.atomic.atomic_outputs`)."""
    steps = int(session["steps"])
    for spec in signals:
        if not JOINT_NAME.fullmatch(spec.joint):
            raise ArchiveError(f"signal {spec.name}: joint name {spec.joint[:70]!r} is not 1 to 64 letters, digits, _ "
                               "or -", "name the robot's joints so")
        if len(blocks[spec.name]) != -(-steps // spec.block_steps):
            raise ArchiveError(f"signal {spec.name}: {len(blocks[spec.name])} blocks for {steps} steps",
                               "a bug: the blocks do not cover the session")
    with atomic_output(final, force=force, like=like) as tmp, WriteThrough(tmp) as disk, interrupts.deferred():
        with h5py.File(disk, "w", libver=LIBVER) as f:
            for name, value in (("format", FORMAT), ("format_version", PACKED_VERSION),
                                ("created_by", f"encmc {__version__}"), ("complete", False)):
                set_attr(f, name, value)
            key = f.create_group("key")
            for name, value in (("scheme", PACKED_SCHEME), ("parameters", public.params.name),
                                ("primes", ",".join(hex(p) for p in public.primes)),
                                ("fingerprint", public.fingerprint)):
                set_attr(key, name, value)
            sess = f.create_group("session")
            for name, value in session.items():
                set_attr(sess, name, value)
            group = f.create_group("signals")
            for spec in signals:
                interrupts.check()
                disk.check()
                g = group.create_group(spec.name)
                for name in ("unit", "description", "bound", "joint", "index", "block_steps", "levels"):
                    set_attr(g, name, getattr(spec, name))
                data = b"".join(blocks[spec.name])
                offsets = np.cumsum([0] + [len(b) for b in blocks[spec.name]], dtype=np.int64)
                g.create_dataset("ciphertexts", data=np.frombuffer(data, dtype=np.uint8), fletcher32=True,
                                 chunks=(min(len(data), 1 << 20),))
                g.create_dataset("offsets", data=offsets, fletcher32=True)
            hist = f.create_group("history")
            for n, entry in enumerate(history):
                h = hist.create_group(f"{n:04d}")
                for name, value in entry.attrs.items():
                    set_attr(h, name, value)
                for name, data in entry.ciphertexts.items():
                    if not HISTORY_DATA.fullmatch(name):
                        raise ArchiveError(f"a history entry's dataset {name[:70]!r} is not one the format declares",
                                           "a bug: name it enc_alpha_JOINT")
                    h.create_dataset(name, data=np.frombuffer(bytes(data), dtype=np.uint8), fletcher32=True)
            if history:
                seal_entry(hist, f"{len(history) - 1:04d}", signal_hashes(f), sign)
            digest = content_digest(f)
            set_attr(f, "content_digest", digest)
            set_attr(f, "complete", True)  # last: an archive without it was never finished
        disk.check(settle=True)
        interrupts.check()
    return {"path": str(final), "steps": steps, "content_digest": digest}


def signal_hashes(f: h5py.File) -> list[str]:
    """Each signal's SHA-256 over its offsets and its ciphertexts' bytes, in name order: what a history entry's
    data digest covers (memory/provenance.py)."""
    out = []
    for name in sorted(f["signals"]):
        g = f["signals"][name]
        digest = hashlib.sha256(np.ascontiguousarray(g["offsets"][()]).tobytes())
        digest.update(np.ascontiguousarray(g["ciphertexts"][()]).tobytes())
        out.append(digest.hexdigest())
    return out


def extended_history(archive: "PackedArchive", attrs: dict[str, Any],
                     ciphertexts: dict[str, bytes] | None = None) -> list[HistoryEntry]:
    """``archive``'s history with one entry more (``attrs``, the time and encmc's version added): what an edit
    writes."""
    entry = HistoryEntry({"operation": attrs["operation"], "utc": utc_now(), "encmc": __version__,
                          **{k: v for k, v in attrs.items() if k != "operation"}},
                         {name: np.frombuffer(data, dtype=np.uint8) for name, data in (ciphertexts or {}).items()})
    return [*archive.history_entries, entry]


def is_packed(path: str | Path) -> bool:
    """Whether ``path`` is an HDF5 archive of format version 5 (the lattice scheme's); False for anything else,
    which the ElGamal reader then refuses in its own words: a FIFO or a device is never opened (HDF5 would block
    on it), and a file HDF5 cannot read, or whose root attributes are damaged, is not packed. Read without HDF5's
    lock: a file another program holds is still told by its format, and the reader that opens it then says it is
    in use (not the other scheme's words)."""
    try:
        if not stat.S_ISREG(os.stat(path).st_mode):
            return False
        with h5py.File(path, "r", locking=False) as f:
            return plain(f.attrs.get("format_version")) == PACKED_VERSION
    except (OSError, ValueError, KeyError, RuntimeError, TypeError):
        return False


class PackedArchive(OpenedArchive):
    """An open packed archive, checked (:func:`open_packed_archive`): ``session``, ``signals``, ``fingerprint``,
    ``parameters`` and each signal's ciphertext blocks (:meth:`block_bytes`)."""

    def __init__(self, path: Path, f: h5py.File) -> None:
        super().__init__(path, f)
        self.signals: dict[str, PackedSignal] = {}
        self.history: list[dict[str, Any]] = []
        #: the history as an edit carries it on: every entry's attributes and ciphertexts
        self.history_entries: list[HistoryEntry] = []
        self.scheme = PACKED_SCHEME
        self.primes: list[int] = []

    def verify(self, content: bool = True) -> None:
        """Every check, in order: format, complete mark, structure, key, signals, content digest (``content=False``:
        all but the digest, which reads every byte: what a memory's listing runs)."""
        f = self._f
        if plain(f.attrs.get("format")) != FORMAT or plain(f.attrs.get("format_version")) != PACKED_VERSION:
            self._fail("format", "not a packed (lattice) archive", "pass a file recorded with a lattice key")
        self._pass("format", f"{FORMAT} version {PACKED_VERSION}")
        if not bool(f.attrs.get("complete", False)):
            self._fail("complete", "the archive is incomplete (its writer never finished)",
                       "record it again; the original was never stored under this name by encmc")
        self._pass("complete", "complete mark present")
        for group in ("key", "session", "signals", "history"):
            if not isinstance(f.get(group), h5py.Group):
                self._fail("structure", f"group '{group}' is missing", "the file is damaged or not encmc's")
        key = {name: plain(f["key"].attrs[name]) for name in f["key"].attrs}
        if key.get("scheme") != PACKED_SCHEME or not all(isinstance(key.get(n), str) for n in
                                                           ("parameters", "primes", "fingerprint")):
            self._fail("key", "the key group does not name a CKKS key", "the file is damaged")
        self.parameters, self.fingerprint = key["parameters"], key["fingerprint"]
        try:
            params = parameter_set(self.parameters)
            self.levels = params.levels
        except KeyFileError:
            self._fail("key", f"unknown lattice parameter set {self.parameters!r}", "upgrade encmc")
        try:
            self.primes = [int(p, 16) for p in key["primes"].split(",")]
            check_primes(params, self.primes)
        except (ValueError, KeyFileError):
            self._fail("key", "the key group's primes are not the parameter set's", "the file is damaged")
        self.session = {name: plain(f["session"].attrs[name]) for name in f["session"].attrs}
        steps, Ts = self.session.get("steps"), self.session.get("Ts")
        if type(steps) is not int or steps < 1 or not isinstance(Ts, float) or not 0 < Ts < 3600:
            self._fail("structure", "the session's step count or Ts is missing or invalid", "the file is damaged")
        self._pass("key", f"CKKS {self.parameters}, fingerprint {self.fingerprint}")
        self._check_storage()
        for name in sorted(f["signals"]):
            g = f["signals"][name]
            if not isinstance(g, h5py.Group):
                self._fail("signals", f"signals/{name} is not a signal's group", "the file is damaged")
            attrs = {n: plain(g.attrs[n]) for n in g.attrs}
            try:
                spec = PackedSignal(name, int(attrs["index"]), str(attrs["unit"]), str(attrs["description"]),
                                    float(attrs["bound"]), str(attrs["joint"]), int(attrs["block_steps"]),
                                    int(attrs["levels"]))
            except (KeyError, TypeError, ValueError):
                self._fail("signals", f"signal '{name}' lacks its attributes", "the file is damaged")
            if spec.block_steps != BLOCK_STEPS or not 0 <= spec.levels <= self.levels or \
                    not (np.isfinite(spec.bound) and spec.bound >= 0):
                self._fail("signals", f"signal '{name}': {spec.block_steps} steps a block, {spec.levels} levels and "
                           f"bound {spec.bound:g} (a block is {BLOCK_STEPS} steps, at most {self.levels} levels, "
                           "a bound of 0 or more)", "the file is damaged")
            data, offsets = g.get("ciphertexts"), g.get("offsets")
            blocks = -(-steps // spec.block_steps)
            if not (isinstance(data, h5py.Dataset) and isinstance(offsets, h5py.Dataset) and data.ndim == 1
                    and data.dtype == np.uint8 and offsets.shape == (blocks + 1,) and offsets.dtype == np.int64):
                self._fail("signals", f"signal '{name}': its datasets are not {blocks} blocks of ciphertexts",
                           "the file is damaged")
            cuts = offsets[()]
            if not (cuts[0] == 0 and cuts[-1] == data.shape[0] and np.all(np.diff(cuts) > 0)
                    and np.all(np.diff(cuts) <= MAX_BLOCK_BYTES)):
                self._fail("signals", f"signal '{name}': its block offsets are inconsistent", "the file is damaged")
            self.signals[name] = spec
        if not self.signals:
            self._fail("signals", "the archive stores no signal", "the file is damaged")
        self._pass("signals", f"{len(self.signals)} signals of {steps} steps, "
                              f"{-(-steps // BLOCK_STEPS)} ciphertext(s) each")
        self.history = [{n: plain(f["history"][e].attrs[n]) for n in f["history"][e].attrs}
                        for e in sorted(f["history"])]
        if not content:
            return
        self.history_entries = [HistoryEntry(attrs, {name: f["history"][e][name][()] for name in f["history"][e]})
                                for e, attrs in zip(sorted(f["history"]), self.history)]
        stored = plain(f.attrs.get("content_digest"))
        try:
            actual = content_digest(f)
        except OSError:  # a checksum (fletcher32) failed while reading
            self._fail("content", "a dataset fails its checksum (the file is damaged)", "restore it from a copy")
        if stored != actual:
            self._fail("content", "the content digest does not match (the archive was altered or damaged)",
                       "restore it from a copy, or record it again")
        self._pass("content", f"content digest {actual[:16]}… matches")

    def _check_storage(self) -> None:
        """Every dataset, before a byte of any is read: a signal's two and nothing else, each stored in the file
        and no larger than it (validation.storage_problem), so that no crafted file can make a reader hang or run
        out of memory."""
        f = self._f
        size = f.id.get_filesize()
        found: list[tuple[str, h5py.Dataset]] = []
        f.visititems(lambda path, obj: found.append((path, obj)) if isinstance(obj, h5py.Dataset) else None)
        for path, ds in found:
            parts = path.split("/")
            declared = len(parts) == 3 and (parts[0] == "signals" and parts[2] in ("ciphertexts", "offsets")
                                            or parts[0] == "history" and HISTORY_DATA.fullmatch(parts[2]) is not None)
            if not declared or not isinstance(f.get(path, getlink=True), h5py.HardLink):
                self._fail("storage", f"/{path} is not a dataset the packed format declares", "the file was not "
                           "written by encmc")
            problem = storage_problem(ds, size)
            if problem is None and parts[0] == "history" and not (ds.ndim == 1 and ds.dtype == np.uint8
                                                                  and 0 < ds.shape[0] <= MAX_BLOCK_BYTES):
                problem = "is not one ciphertext's bytes"
            if problem is not None:
                self._fail("storage", f"/{path} {problem}", "the file was not written by encmc")
        self._pass("storage", f"{len(found)} datasets, all stored in the file")

    def check_ciphertexts(self) -> None:
        """Every stored ciphertext loaded by SEAL with the archive's parameters alone (no key): each block two
        polynomials at the level its signal declares, each Enc(α) of the history two at a level the set has, every
        coefficient below its prime (SEAL's own check at load). What a memory runs on an upload, so that it stores
        nothing that is not a ciphertext of these parameters (:mod:`encmc_cli.net.memory_service`)."""
        from encmc_cli.crypto.lattice.ckks import ciphertext_shape, keyless_context
        from encmc_cli.errors import CiphertextError

        context = keyless_context(parameter_set(self.parameters), self.primes)
        stored = [(f"signal '{name}' block {n}", data, spec.levels) for name, spec in sorted(self.signals.items())
                  for n, data in enumerate(self.block_bytes(name))]
        stored += [(f"history entry {n} {name}", bytes(data), None) for n, entry in enumerate(self.history_entries)
                   for name, data in entry.ciphertexts.items()]
        for where, data, level in stored:
            interrupts.check()
            try:
                size, found = ciphertext_shape(context, data)
            except CiphertextError as exc:
                self._fail("ciphertexts", f"{where} is not a ciphertext of {self.parameters} ({exc.what})",
                           "the file was not written by encmc")
            if size != 2 or (found != level if level is not None else not 0 <= found <= self.levels):
                self._fail("ciphertexts", f"{where} has {size} polynomials at level {found} (expected 2 at "
                           f"{'level ' + str(level) if level is not None else 'a level of the set'})",
                           "the file was not written by encmc")
        self._pass("ciphertexts", f"{len(stored)} ciphertexts of {self.parameters}, each at its level")

    def block_bytes(self, name: str) -> list[bytes]:
        """Signal ``name``'s ciphertext blocks, serialized, in time order."""
        g = self._f["signals"][name]
        data, cuts = g["ciphertexts"], g["offsets"][()]
        return [data[int(a):int(b)].tobytes() for a, b in zip(cuts[:-1], cuts[1:])]

    @property
    def digest(self) -> str:
        return str(plain(self._f.attrs.get("content_digest")))

    # --- provenance: the same chain and signatures as ElGamal's archives (memory/provenance.py) -------------

    @property
    def signed(self) -> bool:
        """Whether any history entry carries a signature (which every reader then verifies)."""
        return any("signature" in self._f["history"][name].attrs for name in self._f["history"])

    @property
    def version(self) -> str | None:
        """The newest history entry's digest: what ``inspect`` prints and ``--pin`` takes."""
        names = sorted(self._f["history"])
        return entry_digest(self._f["history"][names[-1]]) if names else None

    @property
    def recording(self) -> str | None:
        """The first history entry's digest: which recording this archive was edited from."""
        names = sorted(self._f["history"])
        return entry_digest(self._f["history"][names[0]]) if names else None

    def newest_entry_failure(self, trusted: list[str]) -> ArchiveError | None:
        report = newest_entry_report(self._f["history"], trusted)
        return None if report is None else history_failure(self.path, [report], trusted_required=bool(trusted))

    def provenance(self, trusted: list[str]) -> list[EntryReport]:
        return verify_history(self._f["history"], signal_hashes(self._f), trusted)


def packed_report(archive: PackedArchive) -> dict[str, Any]:
    """What ``encmc inspect`` shows of a packed archive (its JSON), after its checks."""
    signals = []
    for name, spec in sorted(archive.signals.items(), key=lambda item: item[1].index):
        g = archive._f["signals"][name]
        signals.append({"name": name, "unit": spec.unit, "description": spec.description, "bound": spec.bound,
                        "joint": spec.joint, "block_steps": spec.block_steps, "levels": spec.levels,
                        "blocks": int(g["offsets"].shape[0] - 1), "bytes": int(g["ciphertexts"].shape[0])})
    return {"path": str(archive.path), "format": FORMAT, "format_version": PACKED_VERSION,
            "key": {"scheme": PACKED_SCHEME, "parameters": archive.parameters, "fingerprint": archive.fingerprint},
            "session": archive.session, "signals": signals, "history": archive.history,
            "version": archive.version, "recording": archive.recording,
            "size_bytes": archive.path.stat().st_size,
            "checks": [{"name": c.name, "ok": c.ok, "detail": c.detail} for c in archive.checks]}


def open_packed_archive(path: str | Path, trusted: list[str] = (), pin: str | None = None,
                        content: bool = True, locking: bool = True) -> PackedArchive:
    """Open and verify a packed archive; every problem is an ArchiveError naming the file and what is wrong. With
    ``trusted`` (signers' public keys, hex) the newest edit must be signed by one of them, with ``pin`` the
    archive must be that version, and a history that carries a signature is verified in any case
    (:func:`~encmc_cli.memory.provenance.check_provenance`). ``content=False``: the metadata's checks only (no
    digest, no provenance), for a listing. ``locking=False``: without HDF5's own lock, for an edit in place
    that holds the file's lock (:func:`~encmc_cli.infra.inplace.locked_for_edit`)."""
    pin = check_pin(pin)
    path = Path(path)
    if not path.is_file():
        raise ArchiveError(f"archive {path} does not exist or is not a regular file", "check the path")
    try:
        f = h5py.File(path, "r", locking=locking)
    except OSError as exc:
        if exc.errno == errno.EAGAIN:
            raise ArchiveError(f"{path} is in use", "wait until it has finished") from None
        raise ArchiveError(f"{path} is not an HDF5 file (or is damaged)",
                           "pass an archive recorded with a lattice key") from None
    archive = PackedArchive(path, f)
    try:
        archive.verify(content)
        if content:
            check_provenance(archive, list(trusted), pin)
    except (KeyError, RuntimeError, OSError, ValueError, TypeError) as exc:  # HDF5 could not read a part of it
        archive.close()
        raise ArchiveError(f"{path} is damaged: HDF5 cannot read part of it ({str(exc)[:80]})",
                           "restore it from a copy") from None
    except BaseException:
        archive.close()
        raise
    return archive


__all__ = ["BLOCK_STEPS", "PACKED_VERSION", "PackedArchive", "PackedSignal", "extended_history", "is_packed",
           "open_packed_archive", "packed_report", "write_packed_archive"]
