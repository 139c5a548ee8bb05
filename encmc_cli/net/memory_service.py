"""``encmc serve memory``: the secure motion memory (paper sec. 3, fig. 5) on a networked server, keyless.

It stores archives under one folder, in the format of files (archives/README.md), and answers (PROTOCOL.md):

- LIST: the archives (name, steps, Ts, size, complete), and the recordings still arriving (complete: false);
- PUT, ROWS..., COMMIT: a recording streamed block by block into :func:`~encmc_cli.memory.writer.write_archive`,
  which publishes it under its name only when complete. A recording whose client ABORTs or goes silent for the
  idle timeout, or a crash of the service, leaves nothing under the name (the temporary file of a crashed
  service is swept at the next start);
- GET: an archive's file, piece by piece at the client's pace (every check of a file then holds at the robot);
- SCALE: ``scale`` run here, keyless, from one stored archive to another (or in place).

Every ROWS block is checked before it is written: its size, and every component in the subgroup (0 < c < p and
Jacobi symbol 1), so that the memory never stores what no encryption could have produced. Work that takes time
(writing, scaling) runs in a thread per job, so one slow client never holds up the others.
"""

from __future__ import annotations

import dataclasses
import queue
import re
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import zmq

from encmc_cli.atomic import sweep_leftovers
from encmc_cli.crypto.elgamal import first_invalid
from encmc_cli.crypto.public import PublicKey, public_key_from_fields
from encmc_cli.errors import EncmcError
from encmc_cli.memory.format import HistoryEntry, SignalSpec, from_rows, width
from encmc_cli.net.protocol import Kind, Message, ProtocolError, decode, error, need

#: Largest ROWS block (rows per signal) and largest file piece a GET returns.
MAX_BLOCK_ROWS, MAX_PIECE = 4096, 1 << 20
MAX_FRAME = MAX_BLOCK_ROWS * 2 * 2 * 2048 + (1 << 20)
#: Blocks of one recording queued for its writer at most (the client waits for ACKs beyond this window).
WINDOW = 8
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")


def archive_name(text: Any) -> str:
    """A stored archive's name: letters, digits, '.', '_' and '-', no path; '.h5' is added if missing."""
    if not isinstance(text, str) or not _NAME.match(text) or ".." in text:
        raise ProtocolError("refused", f"'{str(text)[:60]}' is not an archive name (letters, digits, . _ -)")
    return text if text.endswith(".h5") else text + ".h5"


_END, _ABORT = object(), object()


@dataclass
class Upload:
    """One recording arriving: its writer thread, the queue that feeds it, and how far it got."""

    owner: bytes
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

    def feed(self) -> Iterator[dict[str, np.ndarray]]:
        while True:
            item = self.blocks.get()
            if item is _END:
                return
            if item is _ABORT:
                raise EncmcError("the recording was abandoned")
            yield item


@dataclass
class Job:
    """A scale running on the memory for one client."""

    owner: bytes
    route: bytes
    session: bytes
    names: tuple[str, ...]
    thread: threading.Thread
    reply: Message | None = None


class MemoryService:
    """The memory's state and its handling of one message at a time (the loop is :meth:`serve`)."""

    def __init__(self, server: Any, root: Path, idle_timeout: float = 60.0,
                 log: Callable[[str], None] = lambda line: print(line, file=sys.stderr, flush=True)) -> None:
        self.server, self.root, self.idle_timeout, self.log = server, Path(root), idle_timeout, log
        if not self.root.is_dir():
            raise EncmcError(f"--root {root} is not a folder", "create it first")
        swept = sweep_leftovers(self.root)
        if swept:
            self.log(f"removed {swept} unfinished file(s) of an earlier run (nothing under a final name)")
        self.uploads: dict[bytes, Upload] = {}
        self.jobs: list[Job] = []

    # --- the loop ---------------------------------------------------------------------------------------------

    def serve(self, should_stop: Callable[[], bool] = lambda: False) -> None:
        sock = self.server.socket
        try:
            while not should_stop():
                if sock.poll(100):
                    while True:
                        try:
                            frames = sock.recv_multipart(zmq.NOBLOCK, copy=False)
                        except zmq.Again:
                            break
                        self.handle(frames)
                self._finish_jobs()
                self._expire()
        finally:
            for sid in list(self.uploads):
                self._abort(sid, "service stopped")
            for job in self.jobs:
                job.thread.join()

    def handle(self, frames: list) -> None:
        route = frames[0].bytes
        owner = (frames[-1].get("User-Id") or "").encode() if frames else b""
        msg = None
        try:
            msg = decode(frames[1:], MAX_FRAME)
            reply = self._answer(route, owner, msg)
        except ProtocolError as exc:
            reply = error(exc.code, exc.what, *((msg.session, msg.step) if msg is not None else ()))
        except EncmcError as exc:
            reply = error("refused", exc.what + (f"; {exc.fix}" if exc.fix else ""),
                          *((msg.session, msg.step) if msg is not None else ()))
        if reply is not None:
            self._send(route, reply)

    def _send(self, route: bytes, reply: Message) -> None:
        self.server.socket.send_multipart([route, *reply.frames()], copy=False)

    # --- messages ---------------------------------------------------------------------------------------------

    def _answer(self, route: bytes, owner: bytes, msg: Message) -> Message | None:
        handlers = {Kind.LIST: self._list, Kind.PUT: self._put, Kind.ROWS: self._rows, Kind.COMMIT: self._commit,
                    Kind.ABORT: self._client_abort, Kind.GET: self._get}
        if msg.kind == Kind.SCALE:
            return self._scale(route, owner, msg)
        if msg.kind not in handlers:
            raise ProtocolError("unexpected", f"a memory service does not take {msg.kind.name} messages")
        return handlers[msg.kind](owner, msg)

    def _list(self, owner: bytes, msg: Message) -> Message:
        from encmc_cli.memory.reader import open_archive

        entries = []
        for path in sorted(self.root.glob("*.h5")):
            entry: dict[str, Any] = {"name": path.name, "size": path.stat().st_size}
            try:  # the metadata's checks only: a listing must not read every archive's content
                with open_archive(path, verify=True, content=False) as archive:
                    entry.update(steps=archive.steps, Ts=float(archive.session["Ts"]), complete=archive.complete)
            except (EncmcError, OSError, KeyError, ValueError, TypeError) as exc:
                entry.update(steps=None, Ts=None, complete=False, problem=str(exc)[:200])
            entries.append(entry)
        for upload in self.uploads.values():
            entries.append({"name": upload.name, "size": None, "steps": upload.rows, "Ts": None, "complete": False})
        return Message(Kind.LISTING, msg.session, msg.step, {"archives": entries})

    def _busy(self, name: str) -> bool:
        return any(u.name == name for u in self.uploads.values()) or any(name in j.names for j in self.jobs)

    def _put(self, owner: bytes, msg: Message) -> Message:
        if msg.session in self.uploads:
            raise ProtocolError("exists", "an upload with this id is open")
        meta = msg.meta
        name = archive_name(meta.get("name"))
        force = need(meta, "force", bool)
        if self._busy(name):
            raise ProtocolError("busy", f"{name} is being written", "wait, or choose another name")
        if (self.root / name).exists() and not force:
            raise ProtocolError("exists", f"{name} already exists on the memory", "use --force or another name")
        key = public_key_from_fields(need(meta, "public_key", dict, "an object"), "the PUT message")
        specs = [_spec(item) for item in need(meta, "signals", list)]
        if not 0 < len(specs) <= 16 or len({s.name for s in specs}) != len(specs):
            raise ProtocolError("malformed", "a recording has 1 to 16 signals of distinct names")
        session = _scalars(need(meta, "session", dict, "an object"), "session")
        history = [HistoryEntry(_scalars(item, "history")) for item in need(meta, "history", list)]
        upload = Upload(owner, name, key, [s.name for s in specs], width(key), seen=time.monotonic())

        def write() -> None:
            from encmc_cli.memory.writer import write_archive

            try:
                upload.result = write_archive(self.root / name, key, session, specs, history, upload.feed(),
                                              force=force)
            except EncmcError as exc:
                upload.failure = exc.what
            except Exception as exc:  # noqa: BLE001 - reported to the client and logged, never a traceback
                upload.failure = f"{type(exc).__name__}: {exc}"

        upload.thread = threading.Thread(target=write, name=f"put {name}", daemon=True)
        upload.thread.start()
        self.uploads[msg.session] = upload
        return Message(Kind.ACK, msg.session, 0, {"window": WINDOW})

    def _upload(self, owner: bytes, msg: Message) -> Upload:
        upload = self.uploads.get(msg.session)
        if upload is None or upload.owner != owner:
            raise ProtocolError("unknown-session", "no such upload (abandoned, finished, or the service restarted)")
        upload.seen = time.monotonic()
        return upload

    def _rows(self, owner: bytes, msg: Message) -> Message:
        upload = self._upload(owner, msg)
        if msg.step != upload.seq + 1:
            self._abort(msg.session, f"block {msg.step} arrived after block {upload.seq}")
            raise ProtocolError("replayed", f"block {msg.step} is not block {upload.seq + 1}: the upload is "
                                "abandoned (a block was lost, replayed or reordered)")
        count = need(msg.meta, "rows", int)
        nsig = len(upload.signals)
        if not 0 < count <= MAX_BLOCK_ROWS or len(msg.body) != count * nsig * 2 * upload.w:
            self._abort(msg.session, "a malformed block")
            raise ProtocolError("malformed", f"a block of {count} rows of {nsig} signals takes "
                                f"{count * nsig * 2 * upload.w} bytes, not {len(msg.body)}; the upload is abandoned")
        rows = np.frombuffer(msg.body, dtype=np.uint8).reshape(nsig, count, 2, upload.w)
        c1, c2 = from_rows(rows.reshape(-1, 2, upload.w))
        bad = first_invalid(upload.key.group, c1, c2)
        if bad is not None:
            self._abort(msg.session, "a block with a non-ciphertext")
            raise ProtocolError("refused", f"row {bad % count} of signal '{upload.signals[bad // count]}' in block "
                                f"{msg.step} is not a ciphertext of the key's subgroup; the upload is abandoned")
        if upload.failure is not None or not upload.thread.is_alive():
            failure = upload.failure or "the writer stopped"
            self.uploads.pop(msg.session)
            raise ProtocolError("failed", f"the memory could not write {upload.name}: {failure}")
        upload.blocks.put({name: rows[n] for n, name in enumerate(upload.signals)})
        upload.seq, upload.rows = msg.step, upload.rows + count
        return Message(Kind.ACK, msg.session, msg.step)

    def _commit(self, owner: bytes, msg: Message) -> Message:
        upload = self._upload(owner, msg)
        rows = need(msg.meta, "rows", int)
        if rows != upload.rows or msg.step != upload.seq + 1:
            self._abort(msg.session, "a commit that does not match what arrived")
            raise ProtocolError("refused", f"the client sent {rows} rows in {msg.step - 1} blocks; the memory got "
                                f"{upload.rows} in {upload.seq}: the upload is abandoned")
        upload.blocks.put(_END)
        upload.thread.join()
        self.uploads.pop(msg.session)
        if upload.failure is not None:
            self.log(f"put {upload.name}: failed ({upload.failure}); nothing stored")
            raise ProtocolError("failed", f"the memory could not write {upload.name}: {upload.failure}")
        self.log(f"put {upload.name}: {upload.result['steps']} steps stored, client "
                 f"{owner.decode(errors='replace')[:8]}…")
        return Message(Kind.STORED, msg.session, msg.step, {"name": upload.name, "steps": upload.result["steps"],
                                                            "content_digest": upload.result["content_digest"]})

    def _client_abort(self, owner: bytes, msg: Message) -> Message:
        self._upload(owner, msg)
        self._abort(msg.session, "abandoned by the client")
        return Message(Kind.ACK, msg.session, msg.step)

    def _abort(self, sid: bytes, why: str) -> None:
        upload = self.uploads.pop(sid, None)
        if upload is None:
            return
        while True:  # make room for the sentinel: what was queued is not going to be stored anyway
            try:
                upload.blocks.put_nowait(_ABORT)
                break
            except queue.Full:
                upload.blocks.get_nowait()
        upload.thread.join()
        self.log(f"put {upload.name}: {why} after {upload.rows} rows; nothing stored")

    def _expire(self) -> None:
        now = time.monotonic()
        for sid in [s for s, u in self.uploads.items() if now - u.seen > self.idle_timeout]:
            self._abort(sid, f"no block for {self.idle_timeout:g} s (client gone?)")

    def _get(self, owner: bytes, msg: Message) -> Message:
        name = archive_name(msg.meta.get("name"))
        offset = need(msg.meta, "offset", int)
        path = self.root / name
        if not path.is_file() or path.is_symlink():
            raise ProtocolError("not-found", f"{name} is not stored on this memory", "see 'encmc list'")
        with open(path, "rb") as f:
            stat = _identity(f)
            if "version" in msg.meta and msg.meta["version"] != stat:
                raise ProtocolError("failed", f"{name} changed while it was being read", "run the command again")
            size = stat[2]
            if not 0 <= offset <= size:
                raise ProtocolError("malformed", f"offset {offset} is outside the file ({size} bytes)")
            f.seek(offset)
            piece = f.read(MAX_PIECE)
        return Message(Kind.CHUNK, msg.session, msg.step, {"name": name, "offset": offset, "size": size,
                                                           "version": stat}, piece)

    def _scale(self, route: bytes, owner: bytes, msg: Message) -> None:
        from encmc_cli.memory.edits import parse_alpha, scale_file

        meta = msg.meta
        source = archive_name(meta.get("source"))
        in_place = need(meta, "in_place", bool)
        out = source if in_place else archive_name(meta.get("out"))
        alpha = need(meta, "alpha", str, "text such as '1,2'")
        force = need(meta, "force", bool)
        options = {k: need(meta, k, (int, float)) for k in ("gain", "alpha_bound") if meta.get(k) is not None}
        if not in_place and (self.root / out).exists() and not force:
            raise ProtocolError("exists", f"{out} already exists on the memory", "use --force or another name")
        if not (self.root / source).is_file():
            raise ProtocolError("not-found", f"{source} is not stored on this memory", "see 'encmc list'")
        if self._busy(source) or self._busy(out):
            raise ProtocolError("busy", f"{source if self._busy(source) else out} is being written", "wait")

        job = Job(owner, route, msg.session, (source, out), threading.Thread())

        def run() -> None:
            try:
                factors = parse_alpha(alpha)
                metrics = scale_file(self.root / source, factors, self.root / out, in_place, force=force, **options)
                metrics.update(source=source, path=out)
                job.reply = Message(Kind.SCALED, msg.session, msg.step, _json_safe(metrics))
                self.log(f"scale {source} -> {out}: {metrics.get('steps')} steps, "
                         f"{metrics.get('ciphertexts_per_second') or 0:.0f} ciphertexts/s")
            except EncmcError as exc:
                job.reply = error("failed", exc.what + (f"; {exc.fix}" if exc.fix else ""), msg.session, msg.step)
            except Exception as exc:  # noqa: BLE001
                job.reply = error("failed", f"{type(exc).__name__}: {exc}", msg.session, msg.step)

        job.thread = threading.Thread(target=run, name=f"scale {source}", daemon=True)
        self.jobs.append(job)
        job.thread.start()
        return None

    def _finish_jobs(self) -> None:
        for job in [j for j in self.jobs if not j.thread.is_alive()]:
            self.jobs.remove(job)
            if job.reply is not None:
                self._send(job.route, job.reply)


def _identity(f) -> list[int]:  # noqa: ANN001
    """What tells one version of a file from another while it is read in pieces: inode, mtime, size."""
    import os

    st = os.fstat(f.fileno())
    return [st.st_ino, st.st_mtime_ns, st.st_size]


def _spec(item: Any) -> SignalSpec:
    if not isinstance(item, dict) or set(item) != {f.name for f in dataclasses.fields(SignalSpec)}:
        raise ProtocolError("malformed", "a signal is described by name, index, unit, description, gain, bound and "
                            "magnitude_bits")
    spec = SignalSpec(**item)
    ok = (isinstance(spec.name, str) and _NAME.match(spec.name) and isinstance(spec.index, int)
          and isinstance(spec.unit, str) and isinstance(spec.description, str)
          and all(isinstance(v, (int, float)) and not isinstance(v, bool) and np.isfinite(v) and v > 0
                  for v in (spec.gain, spec.bound, spec.magnitude_bits)))
    if not ok:
        raise ProtocolError("malformed", f"signal {str(item.get('name'))[:40]!r} is not a valid description")
    return spec


def _scalars(item: Any, what: str) -> dict[str, Any]:
    """A JSON object of at most 64 text, number or boolean attributes (what an archive's group holds)."""
    if not isinstance(item, dict) or len(item) > 64 or not all(
            isinstance(k, str) and _NAME.match(k) and isinstance(v, (str, int, float, bool)) and len(str(v)) < 4096
            for k, v in item.items()):
        raise ProtocolError("malformed", f"the {what} attributes are not a small object of text and numbers")
    return dict(item)


def _json_safe(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, float) and not np.isfinite(value):
        return None
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    return value
