"""``encmc serve memory``: the secure motion memory (paper sec. 3, fig. 5) on a networked server, keyless.

It stores archives under one folder, in the format of files (archives/README.md), and answers (PROTOCOL.md):

- LIST: the archives (name, steps, Ts, size, complete), and the recordings still arriving (complete: false);
- PUT, ROWS..., COMMIT: a recording streamed block by block into :func:`~encmc_cli.memory.writer.write_archive`,
  which publishes it under its name only when complete. A recording whose client ABORTs or goes silent for the
  idle timeout, the service stopping, or a crash of the service, leaves nothing under the name (the temporary
  file of a crashed service is swept at the next start);
- GET: an archive's file, piece by piece at the client's pace (every check of a file then holds at the robot);
- SCALE: ``scale`` run here, keyless, from one stored archive to another (or in place).

Every ROWS block is checked before it is written: its size here, and every component in the subgroup (0 < c < p
and Jacobi symbol 1) by the upload's writer thread, so that the memory never stores what no encryption could
have produced. Work that takes time (checking and writing rows, scaling, finishing an archive) runs in a thread
per upload or job, so that the loop answering messages only reads headers and queues blocks. Stored archives are
regular files directly under the root: a symlink there is not served, listed or edited.
"""

from __future__ import annotations

import dataclasses
import math
import os
import queue
import re
import shutil
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from encmc_cli.config import default
from encmc_cli.crypto.elgamal import first_invalid
from encmc_cli.crypto.public import PublicKey
from encmc_cli.errors import EncmcError, ParameterError, api_name, rendered
from encmc_cli.infra.atomic import sweep_leftovers
from encmc_cli.memory.format import HistoryEntry, SignalSpec, from_rows, width
from encmc_cli.memory.writer import check_archive_name, write_archive
from encmc_cli.net.protocol import FRESH_BITS, Kind, Message, ProtocolError, finite, error, need, public_key, rows_of
from encmc_cli.net.owners import Owners
from encmc_cli.net.service import Service, stderr_log

#: Largest ROWS body (rows x signals x 2 x w bytes) and largest file piece a GET returns.
MAX_BLOCK_BYTES, MAX_PIECE = 16 << 20, 1 << 20
MAX_FRAME = MAX_BLOCK_BYTES + (1 << 20)
#: The largest lattice archive an upload announces (about 9 hours of one joint at 50 Hz).
MAX_PACKED_BYTES = 4 << 30
#: Blocks of one recording queued for its writer at most (the client waits for ACKs beyond this window).
WINDOW = 8
#: Recordings arriving and scalings running at once, at most (each holds a thread, an open file and a queue).
MAX_UPLOADS, MAX_JOBS = 16, 4
#: Recordings one client key may be sending at once: the rest of MAX_UPLOADS stays for the others.
MAX_UPLOADS_PER_CLIENT = 4
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,124}")  # 125 and ".h5": 128 characters


def archive_name(text: Any, new: bool = False) -> str:
    """A stored archive's name: letters, digits, '.', '_' and '-', no path, at most 128 characters with the
    '.h5' that is added if missing; a ``new`` one (to be written) not named like another format."""
    if not isinstance(text, str) or not _NAME.fullmatch(text.removesuffix(".h5")) or ".." in text:
        shown = repr(str(text) if len(str(text)) <= 60 else str(text)[:57] + "...")  # a newline stays on its line
        raise ProtocolError("refused", f"{shown} is not an archive name (letters, digits, '.', '_' and '-', not "
                            "starting with '.', no '..', at most 128 characters with the .h5)")
    if new:
        try:
            check_archive_name(text)  # 'x.PNG' would be stored as 'x.PNG.h5'
        except ParameterError as exc:
            raise ProtocolError("refused", exc.marked) from None
    return text if text.endswith(".h5") else text + ".h5"


def unrooted(exc: EncmcError, root: Path) -> str:
    """``exc`` as a client hears it: marked (:meth:`Service.said`), its files named as the client names them,
    without the memory's root (where the memory keeps its files is not the client's business)."""
    return exc.marked.replace(f"{root}{os.sep}", "")


_END, _ABORT = object(), object()


@dataclass
class Upload:
    """One recording arriving: its writer thread, the queue that feeds it, and how far it got."""

    owner: bytes
    route: bytes
    name: str
    key: PublicKey
    signals: list[str]
    w: int
    blocks: queue.Queue = field(default_factory=lambda: queue.Queue(maxsize=WINDOW + 1))
    thread: threading.Thread | None = None
    result: dict[str, Any] | None = None
    failure: str | None = None
    seq: int = 0
    rows: int = 0
    seen: float = 0.0
    commit: tuple[bytes, bytes, int] | None = None  # (route, session, step) of the COMMIT being finished
    replaces: bool = False  # an archive of that name was there (it keeps its owner)
    #: the recording's session, signals and history (a packed upload's are in its file)
    header: tuple[dict[str, Any], list[SignalSpec], list[HistoryEntry]] | None = None

    def arrivals(self) -> Iterator[Any]:
        """What :meth:`take` made of each ROWS message, in order, until the COMMIT (EncmcError on an ABORT)."""
        while True:
            item = self.blocks.get()
            if item is _END:
                return
            if item is _ABORT:
                raise EncmcError("the recording was abandoned")
            yield item

    def feed(self) -> Iterator[dict[str, np.ndarray]]:
        """The blocks for the writer, each checked for subgroup membership first (in this thread)."""
        for step, rows in self.arrivals():
            count = rows.shape[1]
            c1, c2 = from_rows(rows.reshape(-1, 2, self.w))
            bad = first_invalid(self.key.group, c1, c2)
            if bad is not None:
                raise EncmcError(f"row {bad % count} of signal '{self.signals[bad // count]}' in block {step} is "
                                 "not a ciphertext of the key's subgroup")
            yield {name: rows[n] for n, name in enumerate(self.signals)}

    #: what ``rows`` counts, and what a COMMIT names it
    UNIT: ClassVar[str] = "rows"

    def take(self, msg: Message) -> tuple[Any, int]:
        """A ROWS message's block as the writer takes it, and its rows; ProtocolError for a body of the wrong
        size."""
        count = need(msg.meta, "rows", int)
        nsig = len(self.signals)
        if not 0 < count or len(msg.body) != count * nsig * 2 * self.w:
            raise ProtocolError("malformed", f"a block of {count} rows of {nsig} signals takes "
                                f"{count * nsig * 2 * self.w} bytes, not {len(msg.body)}")
        return (msg.step, np.frombuffer(msg.body, dtype=np.uint8).reshape(nsig, count, 2, self.w)), count

    def store(self, final: Path, force: bool) -> dict[str, Any]:
        """Write the archive from the blocks as they come (the writer thread's work)."""
        session, specs, history = self.header
        return write_archive(final, self.key, session, specs, history, self.feed(), force=force)

    def write(self, final: Path, force: bool) -> None:
        """The writer thread's body: the archive, or a failure; never an exception out of the thread."""
        try:
            self.result = self.store(final, force)
        except EncmcError as exc:
            self.failure = unrooted(exc, final.parent)  # sent to the client, which names its parameters
        except BaseException as exc:  # noqa: BLE001 - a signal (the service stopping) or a bug: nothing stored
            self.failure = "the memory is stopping" if isinstance(exc, KeyboardInterrupt) else (
                f"{type(exc).__name__}: {exc}")


@dataclass
class PackedUpload(Upload):
    """A lattice archive arriving (format version 5): the client's own file, in pieces. The plant side writes
    and seals it (the memory computes nothing of it), so the memory stores it byte for byte, once the whole file
    passes every check a reader runs and SEAL loads each of its ciphertexts with the archive's parameters
    (:meth:`~encmc_cli.memory.packed.PackedArchive.check_ciphertexts`)."""

    size: int = 0
    UNIT: ClassVar[str] = "bytes"

    def take(self, msg: Message) -> tuple[Any, int]:
        offset = need(msg.meta, "offset", int)
        if offset != self.rows or not 0 < len(msg.body) <= MAX_PIECE or offset + len(msg.body) > self.size:
            raise ProtocolError("malformed", f"a piece of {len(msg.body)} bytes at offset {offset} is not the next "
                                f"piece of a {self.size}-byte file ({self.rows} bytes arrived, pieces of at most "
                                f"{MAX_PIECE})")
        return (msg.step, bytes(msg.body)), len(msg.body)

    def store(self, final: Path, force: bool) -> dict[str, Any]:
        from encmc_cli.infra.atomic import atomic_output
        from encmc_cli.memory.packed import open_packed_archive

        with atomic_output(final, force=force) as tmp:
            with open(tmp, "wb") as out:
                for _step, piece in self.arrivals():
                    out.write(piece)
            if os.path.getsize(tmp) != self.size:
                raise EncmcError(f"the file has {os.path.getsize(tmp)} bytes, not the {self.size} announced")
            try:
                with open_packed_archive(tmp) as archive:
                    archive.check_ciphertexts()
                    return {"steps": int(archive.session["steps"]), "content_digest": archive.digest}
            except EncmcError as exc:  # named as the client names it, not as the memory's temporary file
                exc.replace_text(str(tmp), final.name)
                raise


@dataclass
class Job:
    """A scale running on the memory for one client."""

    route: bytes
    names: tuple[str, ...]
    thread: threading.Thread | None = None
    reply: Message | None = None
    claim: tuple[str, bytes] | None = None  # (the new archive, its owner): recorded when the scaling succeeds


class MemoryService(Service):
    """The memory's state and its answer to one message at a time (the loop is :meth:`Service.serve`)."""

    MAX_FRAME = MAX_FRAME

    def __init__(self, server: Any, root: Path, idle_timeout: float = default("net.idle_timeout"),
                 log: Callable[[str], None] = stderr_log, fresh_bits: int = FRESH_BITS,
                 admins: list[bytes] | tuple[bytes, ...] = ()) -> None:
        super().__init__(server, log, fresh_bits)
        self.root, self.idle_timeout = Path(root), idle_timeout
        if not self.root.is_dir():
            raise EncmcError(f"«root» {root} is not a folder", "create it first")
        self.owners = Owners(self.root, admins)  # who may replace what (owners.py)
        self.owners.forget_missing({p.name for p in self.root.glob("*.h5")})
        swept = sweep_leftovers(self.root)
        if swept:
            self.log(f"removed {swept} unfinished file(s) of an earlier run (nothing under a final name)")
        self.uploads: dict[bytes, Upload] = {}
        self.jobs: list[Job] = []
        self._last_job_reply = -math.inf  # when housekeeping last answered a finished scaling (time.monotonic)

    def said(self, exc: EncmcError) -> str:
        return unrooted(exc, self.root)

    def housekeeping(self) -> None:
        for job in [j for j in self.jobs if not j.thread.is_alive()]:
            self.jobs.remove(job)
            if job.claim is not None and job.reply is not None and job.reply.kind == Kind.SCALED:
                self._claim(*job.claim)
            self.send(job.route, job.reply or error("failed", "the scaling stopped without a result"))
            self._last_job_reply = time.monotonic()
        now = time.monotonic()
        for sid, upload in list(self.uploads.items()):
            if upload.commit is not None and not upload.thread.is_alive():
                self._finish(sid, upload)
            elif upload.commit is None and now - upload.seen > self.idle_timeout:
                self._abort(sid, f"no block for {self.idle_timeout:g} s (client gone?)")

    def shutdown(self) -> None:
        told = False
        for sid, upload in list(self.uploads.items()):
            self._abort(sid, "service stopped")
            # the recording's client hears of it at once, not when its next block finds no one
            self.send(upload.route, error("failed", f"the memory is stopping: {upload.name} was not stored",
                                          sid, upload.seq))
            told = True
        for job in self.jobs:  # a scaling stops at its next block (the signal is pending), its output not published
            job.thread.join()
            # its client hears of it now: the loop that would answer has ended
            self.send(job.route, job.reply or error("failed", "the scaling stopped without a result"))
            told = True
        self.jobs.clear()
        # a client must read its reply before the connection drops (ZeroMQ discards what is unread then): also
        # the reply housekeeping sent just before the stop, to a scaling that the signal ended first
        if told or time.monotonic() - self._last_job_reply < 0.3:
            time.sleep(0.3)

    # --- messages ---------------------------------------------------------------------------------------------

    def answer(self, route: bytes, owner: bytes, msg: Message) -> Message | None:
        handlers = {Kind.LIST: self._list, Kind.PUT: self._put, Kind.ROWS: self._rows, Kind.COMMIT: self._commit,
                    Kind.ABORT: self._client_abort, Kind.GET: self._get, Kind.SCALE: self._scale,
                    Kind.DESCRIBE: self._describe}
        if msg.kind not in handlers:
            raise ProtocolError("unexpected", f"a memory service does not take {msg.kind.name} messages")
        return handlers[msg.kind](route, owner, msg)

    def _elgamal(self, name: str, what: str) -> Path:
        """The file of a stored ElGamal archive, for what only ElGamal's are edited with on a memory."""
        from encmc_cli.memory.packed import is_packed

        path = self._stored(name)
        if is_packed(path):
            raise ProtocolError("refused", f"{name} is a lattice archive, which the memory does not {what} (its "
                                "edits need the public key file's evaluation keys, which a memory does not hold)",
                                "to edit a lattice motion, record it to a file and edit that file with its public key file")
        return path

    def _stored(self, name: str) -> Path:
        """The file of a stored archive: a regular file directly under the root (a symlink there is not one)."""
        path = self.root / name
        if not os.path.isfile(path) or os.path.islink(path):  # neither raises: a path it cannot stat is not one
            raise ProtocolError("not-found", f"{name} is not stored on this memory", "see 'encmc list'")
        return path

    def _list(self, route: bytes, owner: bytes, msg: Message) -> Message:
        from encmc_cli.memory.packed import is_packed, open_packed_archive
        from encmc_cli.memory.reader import open_archive

        entries = []
        for path in sorted(self.root.glob("*.h5")):
            try:
                if path.is_symlink() or not path.is_file():
                    continue
                entry: dict[str, Any] = {"name": path.name, "size": path.lstat().st_size,
                                         "owner": self.owners.owner(path.name)}
            except OSError:  # gone meanwhile, or unreadable
                continue
            try:  # the metadata's checks only: a listing must not read every archive's content
                if is_packed(path):
                    with open_packed_archive(path, content=False) as packed:
                        entry.update(steps=int(packed.session["steps"]), Ts=float(packed.session["Ts"]),
                                     complete=True, scheme=packed.scheme)
                else:
                    with open_archive(path, verify=True, content=False) as archive:
                        entry.update(steps=archive.steps, Ts=float(archive.session["Ts"]), complete=archive.complete,
                                     scheme="elgamal")
            except (EncmcError, OSError, KeyError, ValueError, TypeError) as exc:
                entry.update(steps=None, Ts=None, complete=False, problem=str(exc)[:200])
            entries.append(entry)
        for upload in self.uploads.values():
            entries.append({"name": upload.name, "size": None, "complete": False, "Ts": None,
                            "steps": None if isinstance(upload, PackedUpload) else upload.rows,
                            "owner": upload.owner.decode(errors="replace")})
        return Message(Kind.LISTING, msg.session, msg.step, {"archives": entries})

    def _claim(self, name: str, client: bytes) -> None:
        problem = self.owners.claim(name, client)
        if problem is not None:  # the archive is stored all the same; its owner is not on disk
            self.log(f"{name}: the owner record could not be saved ({problem}); after a restart it is the admins'")

    def _may_change(self, name: str, client: bytes, exists: bool) -> None:
        """Refuse a client that would replace, or edit in place, an archive it does not own."""
        if not self.owners.may_change(name, client, exists):
            whose = "another client" if self.owners.owner(name) else "the memory's admins (it was not stored here)"
            raise ProtocolError("refused", f"{name} belongs to {whose}", "write a new name; only its owner or an "
                                "--admin key may replace it or scale it in place")

    def _busy(self, name: str) -> bool:
        return any(u.name == name for u in self.uploads.values()) or any(name in j.names for j in self.jobs)

    def _put(self, route: bytes, owner: bytes, msg: Message) -> Message:
        if msg.session in self.uploads:
            raise ProtocolError("exists", "an upload with this id is open")
        if len(self.uploads) >= MAX_UPLOADS:
            raise ProtocolError("busy", f"the memory is receiving {MAX_UPLOADS} recordings", "try again later")
        if sum(1 for u in self.uploads.values() if u.owner == owner) >= MAX_UPLOADS_PER_CLIENT:
            raise ProtocolError("busy", f"this client is already sending {MAX_UPLOADS_PER_CLIENT} recordings",
                                "finish one first")
        meta = msg.meta
        name = archive_name(meta.get("name"), new=True)
        force = need(meta, "force", bool)
        if self._busy(name):
            raise ProtocolError("busy", f"{name} is being written", "wait, or choose another name")
        exists = os.path.lexists(self.root / name)
        if exists and not force:
            raise ProtocolError("exists", f"{name} already exists on the memory", "use «force» or another name")
        self._may_change(name, owner, exists)
        if "scheme" in meta:
            upload = self._packed_upload(route, owner, name, meta, exists)
        else:
            key = public_key(meta, "the PUT message", self.fresh_bits)
            specs = [_spec(item) for item in need(meta, "signals", list)]
            if not 0 < len(specs) <= 16 or len({s.name for s in specs}) != len(specs):
                raise ProtocolError("malformed", "a recording has 1 to 16 signals of distinct names")
            session = _scalars(need(meta, "session", dict, "an object"), "session")
            history = [HistoryEntry(_scalars(item, "history")) for item in need(meta, "history", list)]
            upload = Upload(owner, route, name, key, [s.name for s in specs], width(key), seen=time.monotonic(),
                            replaces=exists, header=(session, specs, history))
        upload.thread = threading.Thread(target=upload.write, args=(self.root / name, force),
                                         name=f"put {name}", daemon=True)
        upload.thread.start()
        self.uploads[msg.session] = upload
        return Message(Kind.ACK, msg.session, 0, {"window": WINDOW})

    def _packed_upload(self, route: bytes, owner: bytes, name: str, meta: dict[str, Any], exists: bool
                       ) -> PackedUpload:
        """The upload of a lattice archive's file (PROTOCOL.md, "PUT of a lattice archive"): its scheme and size;
        the rest is in the file."""
        from encmc_cli.memory.packed import PACKED_SCHEME

        if meta.get("scheme") != PACKED_SCHEME:
            raise ProtocolError("malformed", f"a PUT's scheme is {PACKED_SCHEME!r} (a lattice archive's file) or not "
                                f"given (ElGamal rows), not {str(meta.get('scheme'))[:40]!r}")
        size = need(meta, "size", int)
        if not 0 < size <= MAX_PACKED_BYTES:
            raise ProtocolError("refused", f"a lattice archive of {size} bytes (this memory takes 1 byte to "
                                f"{MAX_PACKED_BYTES >> 20} MiB)")
        free = shutil.disk_usage(self.root).free
        if size > free:
            raise ProtocolError("refused", f"the memory has {free:,} bytes free, not the {size:,} of {name}",
                                "ask the memory's operator for space")
        return PackedUpload(owner, route, name, None, [], 0, seen=time.monotonic(), replaces=exists, size=size)

    def _upload(self, owner: bytes, msg: Message) -> Upload:
        upload = self.uploads.get(msg.session)
        if upload is None or upload.owner != owner or upload.commit is not None:
            raise ProtocolError("unknown-session", "no such upload (abandoned, finished, or the service restarted)")
        upload.seen = time.monotonic()
        return upload

    def _rows(self, route: bytes, owner: bytes, msg: Message) -> Message:
        upload = self._upload(owner, msg)
        try:
            if msg.step != upload.seq + 1:
                raise ProtocolError("replayed", f"block {msg.step} is not block {upload.seq + 1} (a block was lost, "
                                    "replayed or reordered)")
            item, count = upload.take(msg)
            if upload.failure is not None or not upload.thread.is_alive():
                raise ProtocolError("failed", f"the memory could not write {upload.name}: "
                                    f"{upload.failure or 'its writer stopped'}")
            try:
                upload.blocks.put_nowait(item)
            except queue.Full:
                raise ProtocolError("busy", f"more than {WINDOW} blocks were sent ahead of their ACKs") from None
        except ProtocolError as exc:
            self._abort(msg.session, exc.what)
            raise ProtocolError(exc.code, exc.template[0] + "; the upload is abandoned, nothing is stored") from None
        upload.seq, upload.rows = msg.step, upload.rows + count
        return Message(Kind.ACK, msg.session, msg.step)

    def _commit(self, route: bytes, owner: bytes, msg: Message) -> None:
        upload = self._upload(owner, msg)
        unit = upload.UNIT
        rows = msg.meta.get(unit)
        if rows != upload.rows or isinstance(rows, bool) or msg.step != upload.seq + 1:
            self._abort(msg.session, "a commit that does not match what arrived")
            raise ProtocolError("refused", f"the client says {rows!r} {unit} in {msg.step - 1} blocks; the memory got "
                                f"{upload.rows} in {upload.seq}: the upload is abandoned, nothing is stored")
        if isinstance(upload, PackedUpload) and upload.rows != upload.size:
            self._abort(msg.session, "a commit before the whole file")
            raise ProtocolError("refused", f"{upload.rows} bytes of the {upload.size} announced arrived: the upload "
                                "is abandoned, nothing is stored")
        upload.blocks.put(_END)  # room for it: the queue holds a window of blocks and one more
        upload.commit = (route, msg.session, msg.step)  # answered once the writer has published the archive
        return None

    def _finish(self, sid: bytes, upload: Upload) -> None:
        route, session, step = upload.commit
        del self.uploads[sid]
        if upload.failure is not None or upload.result is None:
            why = upload.failure or "its writer stopped"
            self.log(f"put {upload.name}: failed ({rendered(why, api_name)}); nothing stored")  # the client: marked
            self.send(route, error("failed", f"the memory could not write {upload.name}: {why}", session, step))
            return
        if not upload.replaces:  # a new name is its writer's; a replaced archive keeps its owner
            self._claim(upload.name, upload.owner)
        self.log(f"put {upload.name}: {upload.result['steps']} steps stored, client "
                 f"{upload.owner.decode(errors='replace')[:8]}…")
        self.send(route, Message(Kind.STORED, session, step, {"name": upload.name, "steps": upload.result["steps"],
                                                              "content_digest": upload.result["content_digest"]}))

    def _client_abort(self, route: bytes, owner: bytes, msg: Message) -> Message:
        self._upload(owner, msg)
        self._abort(msg.session, "abandoned by the client")
        return Message(Kind.ACK, msg.session, msg.step)

    def _abort(self, sid: bytes, why: str) -> None:
        upload = self.uploads.pop(sid)  # every caller has just found it
        while True:  # make room for the sentinel: what was queued is not going to be stored anyway
            try:
                upload.blocks.put_nowait(_ABORT)
                break
            except queue.Full:
                try:
                    upload.blocks.get_nowait()
                except queue.Empty:
                    pass
        upload.thread.join()
        self.log(f"put {upload.name}: {why} after {upload.rows} {upload.UNIT}; nothing stored")

    def _get(self, route: bytes, owner: bytes, msg: Message) -> Message:
        name = archive_name(msg.meta.get("name"))
        offset = need(msg.meta, "offset", int)
        path = self._stored(name)
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0))
        with os.fdopen(fd, "rb") as f:
            st = os.fstat(f.fileno())
            version = [st.st_ino, st.st_mtime_ns, st.st_size]  # tells one version of the file from another
            if "version" in msg.meta and msg.meta["version"] != version:
                raise ProtocolError("failed", f"{name} changed while it was being read", "run the command again")
            if not 0 <= offset <= st.st_size:
                raise ProtocolError("malformed", f"offset {offset} is outside the file ({st.st_size} bytes)")
            f.seek(offset)
            piece = f.read(MAX_PIECE)
        return Message(Kind.CHUNK, msg.session, msg.step, {"name": name, "offset": offset, "size": st.st_size,
                                                           "version": version}, piece)

    def _describe(self, route: bytes, owner: bytes, msg: Message) -> Message:
        """An archive's public key and signals: what a client encrypts α under and for (the metadata's checks
        only, as a listing's)."""
        from encmc_cli.crypto.public import public_fields
        from encmc_cli.memory.edits import stored_signals
        from encmc_cli.memory.reader import open_archive

        name = archive_name(msg.meta.get("name"))
        path = self._elgamal(name, "describe for a scaling")
        try:
            with open_archive(path, verify=True, content=False) as archive:
                signals = stored_signals(archive)
                meta = {"name": name, "public_key": public_fields(archive.public_key), "steps": archive.steps,
                        "signals": [{"name": n, "joint": j, "quantity": q} for n, (j, q) in signals.items()]}
        except EncmcError as exc:
            raise ProtocolError("failed", self.said(exc)) from None
        return Message(Kind.DESCRIPTION, msg.session, msg.step, meta)

    def _enc_alpha(self, path: Path, meta: dict[str, Any], body: bytes | memoryview):  # noqa: ANN202
        """The client's Enc(α) of a SCALE (fields ``factors``, ``fingerprint``, ``gain``, ``alpha_bound``; one row a
        signal in the body), checked against the archive at ``path``: its key, every component in G."""
        from encmc_cli.crypto.elgamal import CipherArray
        from encmc_cli.crypto.encoding import integer_bound_bits
        from encmc_cli.memory.edits import EncryptedAlpha
        from encmc_cli.memory.reader import open_archive

        if "alpha" in meta:  # a client of protocol version 1 in a version-2 frame: α must not travel
            raise ProtocolError("malformed", "a SCALE carries Enc(α) made by the client, not α",
                                "run the same encmc version on both ends")
        names = need(meta, "factors", list, "a list of signal names")
        fingerprint = need(meta, "fingerprint", str, "the archive key's fingerprint")
        gain, bound = need(meta, "gain", (int, float)), need(meta, "alpha_bound", (int, float))
        if not (names and all(isinstance(n, str) for n in names) and len(set(names)) == len(names) <= 16
                and gain > 0 and bound > 0):
            raise ProtocolError("malformed", "a SCALE names 1 to 16 distinct signals, with a positive gain and bound")
        try:
            with open_archive(path, verify=True, content=False) as archive:
                pk = archive.public_key
        except EncmcError as exc:
            raise ProtocolError("failed", self.said(exc)) from None
        if fingerprint != pk.fingerprint:
            raise ProtocolError("refused", f"α was encrypted under the key {fingerprint[:16]}…, not the archive's",
                                "describe the archive again and encrypt α under its key")
        rows = rows_of(body, len(names), width(pk))
        c1, c2 = from_rows(rows)
        bad = first_invalid(pk.group, c1, c2)
        if bad is not None:
            raise ProtocolError("refused", f"Enc(α) of {names[bad][:40]!r} is not a ciphertext of the archive's group")
        bits = integer_bound_bits(np.float64(gain), np.float64(bound))
        factors = {n: CipherArray(pk.group, [a], [b], (1,), float(gain), float(bits)) for n, a, b in zip(names, c1, c2)}
        return EncryptedAlpha(factors, float(gain), float(bound), pk)

    def _scale(self, route: bytes, owner: bytes, msg: Message) -> None:
        from encmc_cli.memory.edits import scale_file

        meta = msg.meta
        source = archive_name(meta.get("source"))
        in_place = need(meta, "in_place", bool)
        out = source if in_place else archive_name(meta.get("out"), new=True)
        force = need(meta, "force", bool)
        alpha = self._enc_alpha(self._elgamal(source, "scale"), meta, msg.body)
        if out == source and not in_place:
            raise ProtocolError("refused", "the output names the source archive", "scale it in place instead")
        exists = os.path.lexists(self.root / out)
        if not in_place and exists and not force:
            raise ProtocolError("exists", f"{out} already exists on the memory", "use «force» or another name")
        if len(self.jobs) >= MAX_JOBS:
            raise ProtocolError("busy", f"the memory is running {MAX_JOBS} scalings", "try again later")
        if self._busy(source) or self._busy(out):
            raise ProtocolError("busy", f"{source if self._busy(source) else out} is being written", "wait")
        self._may_change(out, owner, exists)
        job = Job(route, (source, out), claim=None if exists else (out, owner))
        before = _file_version(self.root / out)

        def run() -> None:
            try:
                metrics = scale_file(self.root / source, alpha, self.root / out, in_place, force=force)
                metrics.update(source=source, path=out)
                job.reply = Message(Kind.SCALED, msg.session, msg.step, _json_safe(metrics))
                self.log(f"scale {source} -> {out}: {metrics.get('steps')} steps, "
                         f"{metrics.get('ciphertexts_per_second') or 0:.0f} ciphertexts/s")
            except EncmcError as exc:
                job.reply = error("failed", self.said(exc), msg.session, msg.step)
            except BaseException as exc:  # noqa: BLE001 - the service stopping, or a bug: the client hears of it
                if not isinstance(exc, KeyboardInterrupt):
                    what = f"{type(exc).__name__}: {exc}"
                elif _file_version(self.root / out) != before:  # the signal came as the output was published
                    what = f"the memory stopped as the scaling ended: {out} was written; check it with 'encmc inspect'"
                else:
                    what = "the memory stopped during the scaling; nothing was written"
                job.reply = error("failed", what, msg.session, msg.step)
                self.log(f"scale {source} -> {out}: {what}")

        job.thread = threading.Thread(target=run, name=f"scale {source}", daemon=True)
        self.jobs.append(job)
        job.thread.start()
        return None


def _file_version(path: Path) -> tuple[int, int, int] | None:
    """(device, inode, modification time) of the file at ``path``, None where there is none: what tells whether a
    scaling published its output (a new file, or the archive replaced in place) before it was stopped."""
    try:
        st = os.stat(path)
    except OSError:
        return None
    return st.st_dev, st.st_ino, st.st_mtime_ns


def _spec(item: Any) -> SignalSpec:
    fields = {f.name for f in dataclasses.fields(SignalSpec)}
    # "terms" and "joint" are optional (clients of encmc 0.2 and 0.3 do not send them; "joint" then means the
    # yaw axis) and an upload is a recording: one term
    if not isinstance(item, dict) or not fields - {"terms", "joint"} <= set(item) <= fields:
        raise ProtocolError("malformed", "a signal is described by name, index, unit, description, gain, bound and "
                            "magnitude_bits")
    if item.get("terms", 1) != 1 or isinstance(item.get("terms"), bool):
        raise ProtocolError("malformed", "an upload is a recording: each signal has one term")
    spec = SignalSpec(**item)
    ok = (isinstance(spec.name, str) and _NAME.fullmatch(spec.name) and isinstance(spec.index, int)
          and not isinstance(spec.index, bool) and 0 <= spec.index < 16
          and isinstance(spec.unit, str) and len(spec.unit) < 64
          and isinstance(spec.description, str) and len(spec.description) < 4096
          and isinstance(spec.joint, str) and _NAME.fullmatch(spec.joint)
          and all(finite(v) and v > 0 for v in (spec.gain, spec.bound, spec.magnitude_bits)))
    if not ok:
        raise ProtocolError("malformed", f"signal {str(item.get('name'))[:40]!r} is not a valid description")
    return spec


def _scalars(item: Any, what: str) -> dict[str, Any]:
    """A JSON object of at most 64 text, number or boolean attributes (what an archive's group holds)."""
    if not isinstance(item, dict) or len(item) > 64 or not all(
            isinstance(k, str) and _NAME.fullmatch(k)
            and (isinstance(v, (str, bool)) or finite(v)) and len(str(v)) < 4096
            for k, v in item.items()):
        raise ProtocolError("malformed", f"the {what} attributes are not a small object of text and numbers")
    return dict(item)


def _json_safe(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, (np.floating, np.integer)):
        value = value.item()
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value
