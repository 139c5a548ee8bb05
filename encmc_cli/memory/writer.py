"""Writing the secure motion memory D (paper eq. (11)): an archive streamed in chunks and published atomically.

Rows arrive in blocks of any length; they are buffered per signal up to whole HDF5 chunks, so memory stays
bounded by one chunk per signal whatever the archive's length. The file is written to a temporary name beside the
final one and renamed into place only when complete (:mod:`encmc_cli.infra.atomic`), with the content digest and then
the "complete" mark written last.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
from collections.abc import Iterable
from dataclasses import asdict
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from h5py import h5s

from encmc_cli import __version__
from encmc_cli.crypto.public import PublicKey, public_fields
from encmc_cli.errors import EncmcError, ParameterError
from encmc_cli.infra import interrupts
from encmc_cli.infra.atomic import KEY_SUFFIXES, atomic_output
from encmc_cli.memory.export import TABLE_SUFFIXES
from encmc_cli.memory.format import (FORMAT, JOINT_NAME, SCHEME, VERSION, HistoryEntry, Rows, SignalSpec,
                                     chunk_size, content_digest, set_attr, stream_keys, to_rows, width)
from encmc_cli.memory.hdf5io import LIBVER, WriteThrough
from encmc_cli.memory.provenance import Signer, seal_entry


#: Suffixes of the other files encmc reads or writes (tables, figures, reports, keys): an archive written under one
#: of them would be taken for that kind of file by every other program (and by encmc's own checks).
OTHER_FORMATS = (*TABLE_SUFFIXES, ".mcap", ".npy", ".png", ".pdf", ".svg", ".json", ".txt", *KEY_SUFFIXES)


def check_archive_name(final: str | Path) -> None:
    """Refuse, before any work, a new archive's name whose suffix is another format's (``motion.npz``); a name
    with no suffix, or any other, is taken as given (.h5 is the convention)."""
    path = Path(final)
    suffix = path.suffix.lower().strip()  # 'motion.csv ' is taken for a .csv file too
    if suffix in OTHER_FORMATS:
        stem = path.name[: -len(path.suffix)]
        raise ParameterError(f"'{path.name}' is named like a {suffix} file, but an archive is HDF5",
                             f"name it {stem if stem.lower().endswith(('.h5', '.hdf5')) else stem + '.h5'}")


class _SignalStreams:
    """The signals' ciphertext datasets of an open file, filled from blocks of any length, each hashed as it
    arrives (the content digest then needs no second pass over the data).

    Rows are written ``write_rows`` at a time (default: a whole chunk). A real-time recording writes a few
    at a time: the loop writes between one period's currents and the next release, and a whole chunk's write
    and checksum at once would run late several periods at 500 Hz (benchmarks/README.md, realtime_500hz). HDF5 keeps the
    chunk being filled in its chunk cache, so the file still gets whole checksummed chunks.
    """

    def __init__(self, f: h5py.File, signals: list[SignalSpec], w: int, chunk_rows: int,
                 write_rows: int | None = None) -> None:
        # one stream per stored term: a signal's own name, and NAME+1 for a retimed signal's second term
        self.names = [key for key, _, _ in stream_keys(signals)]
        self.paths = {key: "/" + path for key, _, path in stream_keys(signals)}
        self.w, self.chunk_rows = w, write_rows or chunk_rows
        self.datasets: dict[str, h5py.Dataset] = {}
        for spec in signals:
            group = f.create_group(f"signals/{spec.name}")
            for name, value in asdict(spec).items():
                set_attr(group, name, value)
            for key, dataset in spec.streams():
                self.datasets[key] = group.create_dataset(
                    dataset, shape=(0, 2, w), maxshape=(None, 2, w), dtype=np.uint8,
                    chunks=(chunk_rows, 2, w), fletcher32=True)
        self.hashers = {name: hashlib.sha256() for name in self.names}
        self.pending: dict[str, list[np.ndarray]] = {name: [] for name in self.names}
        self.received = {name: 0 for name in self.names}
        self.written = 0

    def add(self, block: Rows) -> None:
        """Buffer one block ({signal: (c1, c2) or packed rows}); write whatever fills whole chunks."""
        if set(block) != set(self.names):
            raise ValueError(f"row block has signals {sorted(block)}, expected {sorted(self.names)}")
        for name in self.names:
            rows = block[name]
            packed = rows if isinstance(rows, np.ndarray) else to_rows(*rows, self.w)
            self.hashers[name].update(np.ascontiguousarray(packed))
            self.pending[name].append(packed)
            self.received[name] += len(packed)
        if min(self.received.values()) - self.written >= self.chunk_rows:
            self._flush(whole_chunks=True)

    def finish(self) -> int:
        """Write what is left; returns the number of rows per signal."""
        if len(set(self.received.values())) != 1:
            raise ValueError(f"signals have different lengths: {self.received}")
        self._flush(whole_chunks=False)
        return self.written

    def _flush(self, whole_chunks: bool) -> None:
        size = min(sum(len(b) for b in self.pending[n]) for n in self.names)
        take = (size // self.chunk_rows) * self.chunk_rows if whole_chunks else size
        if take == 0:
            return
        for name in self.names:
            parts = self.pending[name]
            block = np.concatenate(parts) if len(parts) > 1 else parts[0]
            _append(self.datasets[name], self.written, np.ascontiguousarray(block[:take]))
            self.pending[name] = [block[take:]] if take < len(block) else []
        self.written += take

    def digests(self) -> dict[str, str]:
        """SHA-256 of each stream's rows, by dataset path, in signal then term order."""
        return {self.paths[name]: self.hashers[name].hexdigest() for name in self.names}


def _append(ds: h5py.Dataset, start: int, rows: np.ndarray) -> None:
    """Write ``rows`` at row ``start`` of ``ds``, which grows to end with them: through h5py's low-level calls,
    whose one extent and one hyperslab cost about a quarter of ``resize`` and a slice assignment (which build a
    selection in Python each time); a real-time recording writes a few rows between two periods."""
    ds.id.set_extent((start + len(rows),) + rows.shape[1:])
    space = ds.id.get_space()
    space.select_hyperslab((start,) + (0,) * (rows.ndim - 1), rows.shape)
    ds.id.write(h5s.create_simple(rows.shape), space, rows)


def _write_history_entry(group: h5py.Group, entry: HistoryEntry, w: int) -> None:
    for name, value in entry.attrs.items():
        set_attr(group, name, value)
    for name, (c1, c2) in entry.ciphertexts.items():
        group.create_dataset(name, data=to_rows(c1, c2, w), fletcher32=True, chunks=(len(c1), 2, w))


def write_archive(
    final: str | Path,
    public_key: PublicKey,
    session: dict[str, Any],
    signals: list[SignalSpec],
    history: list[HistoryEntry],
    rows: Iterable[Rows],
    force: bool = False,
    chunk_rows: int | None = None,
    sign: Signer | None = None,
    like: os.stat_result | None = None,
    write_rows: int | None = None,
) -> dict[str, Any]:
    """Write an archive from an iterator of row blocks ({signal: (c1, c2)}, any length each; a signal of two
    terms has its second under NAME+1, see :func:`~encmc_cli.memory.format.term_key`), atomically.

    Memory stays bounded by ``chunk_rows`` rows per signal whatever the archive's length. The newest history
    entry is chained to its predecessor and to the data, and signed with ``sign`` if given. ``like``: the file
    replaced by an edit in place, whose mode and owner the new one keeps. ``write_rows``: rows written at a
    time (default a chunk; a real-time recording writes a few, see _SignalStreams). Returns the summary
    (path, steps, digest). If anything fails, nothing appears under ``final``. ``rows`` is closed (if it can be)
    when the write ends.
    """
    chunk_rows = chunk_size() if chunk_rows is None else chunk_rows
    w = width(public_key)
    for spec in signals:  # what the reader requires of a joint (format.JOINT_NAME): never write what none reads
        if not isinstance(spec.joint, str) or not JOINT_NAME.fullmatch(spec.joint):
            raise EncmcError(f"signal {spec.name}: joint name {str(spec.joint)[:70]!r} is not 1 to 64 letters, "
                             "digits, _ or -", "name the robot's joints so (the archive names its signals after them)")
    # This function owns ``rows``: a generator (a scale's worker, a service's queue) is closed when the write ends,
    # however it ends. Left to the garbage collector, its clean-up ran at exit in any order with its objects' own
    # (a pipe closed twice: a traceback after the error line). Innermost: a signal cannot cut the clean-up short,
    # and a worker (which holds the temporary file) has ended before that file is removed.
    done = contextlib.closing(rows) if hasattr(rows, "close") else contextlib.nullcontext()
    # deferred: a signal is raised at the next interrupts.check(), never inside HDF5 (see interrupts.deferred)
    with atomic_output(final, force=force, like=like) as tmp, WriteThrough(tmp) as disk, interrupts.deferred(), \
            done:
        with h5py.File(disk, "w", libver=LIBVER) as f:
            for name, value in (("format", FORMAT), ("format_version", VERSION),
                                ("created_by", f"encmc {__version__}"), ("complete", False)):
                set_attr(f, name, value)
            key = f.create_group("key")
            set_attr(key, "scheme", SCHEME)
            for name, value in public_fields(public_key).items():
                set_attr(key, name, value)
            sess = f.create_group("session")
            for name, value in session.items():
                set_attr(sess, name, value)
            streams = _SignalStreams(f, signals, w, chunk_rows, write_rows)
            hist = f.create_group("history")
            for n, entry in enumerate(history):
                _write_history_entry(hist.create_group(f"{n:04d}"), entry, w)
            for block in rows:
                interrupts.check()
                disk.check()  # a full disk ends the write here, not after the whole recording
                streams.add(block)
            written = streams.finish()
            set_attr(sess, "steps", written)
            digests = streams.digests()
            if history:  # chain the newest edit to its predecessor and to the data; sign it if asked
                seal_entry(hist, f"{len(history) - 1:04d}", list(digests.values()), sign)
            digest = content_digest(f, digests)
            set_attr(f, "content_digest", digest)
            set_attr(f, "complete", True)  # last: an archive without it was never finished
        disk.check(settle=True)  # what HDF5 wrote while closing, and the background sync's outcome
        interrupts.check()  # a signal during the close: the temporary file goes, nothing is published
    return {"path": str(final), "steps": written, "content_digest": digest}
