"""The clients' end of a memory service: ``encmc://HOST:PORT/NAME`` wherever an archive path is accepted.

- a recording streams its rows to the memory as it runs (:func:`remote_writer`: the same contract as
  :func:`~encmc_cli.memory.writer.write_archive`, so the loop does not know where its archive goes);
- replay, inspect and export fetch the archive's file into a private temporary folder first
  (:func:`fetched`), and then check and read it exactly as a local file: the archive's digests, pins and
  signatures, not the transport, are what vouch for its content;
- scale asks the memory to do the work (:meth:`MemoryClient.scale`), and ``encmc list`` asks what it holds.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import queue
import re
import secrets
import shutil
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import zmq

from encmc_cli.config import default
from encmc_cli.crypto.public import PublicKey, public_fields
from encmc_cli.errors import EncmcError, ParameterError
from encmc_cli.infra import interrupts
from encmc_cli.memory.format import HistoryEntry, Rows, SignalSpec, plain, to_rows, width
from encmc_cli.net.memory_service import MAX_FRAME, archive_name
from encmc_cli.net.protocol import Kind, Message, ProtocolError, decode
from encmc_cli.net.protocol import public_key as described_key
from encmc_cli.net.transport import (AddressError, Client, Identity, TransportError, TransportUsageError,
                                     load_identity, load_public)

if TYPE_CHECKING:
    from encmc_cli.memory.edits import EncryptedAlpha

SCHEME = "encmc://"
#: A recording's rows leave for the memory at least this often (and in blocks of at most 256 rows).
FLUSH_SECONDS = 0.25
_ADDRESS = re.compile(r"^encmc://([^/\s]+):([0-9]{1,5})(?:/(.*))?$")


@dataclasses.dataclass(frozen=True)
class MemoryAddress:
    """``encmc://HOST:PORT/NAME`` (NAME empty for the memory itself)."""

    host: str
    port: int
    name: str

    @classmethod
    def parse(cls, text: str | os.PathLike[str], need_name: bool = True) -> MemoryAddress:
        """``encmc://HOST:PORT/NAME`` (``need_name``) or ``encmc://HOST:PORT`` (a memory itself)."""
        form = "encmc://HOST:PORT/NAME" if need_name else "encmc://HOST:PORT"
        m = _ADDRESS.match(str(text))
        if not m:
            raise AddressError(f"'{text}' is not a memory address", f"write {form}")
        if not 0 < int(m.group(2)) < 65536:
            raise AddressError(f"'{text}': port {m.group(2)} is out of range", "choose a port from 1 to 65535")
        name = m.group(3) or ""
        if need_name:
            try:
                name = archive_name(name)
            except ProtocolError as exc:
                raise AddressError(f"'{text}': {exc.template[0]}", f"write {form}") from None
        elif name:
            raise AddressError(f"'{text}' names an archive; this takes a memory", f"write {form}")
        return cls(m.group(1), int(m.group(2)), name)

    @property
    def endpoint(self) -> str:
        return f"tcp://{self.host}:{self.port}"

    def __str__(self) -> str:
        return f"{SCHEME}{self.host}:{self.port}/{self.name}"


class MemoryClient:
    """One authenticated connection to a memory service; every call is a request and its reply(ies)."""

    def __init__(self, address: MemoryAddress, server_key: str | os.PathLike[str] | None,
                 identity: str | os.PathLike[str] | Identity | None = None,
                 timeout: float = default("net.memory_timeout")) -> None:
        if server_key is None:
            raise TransportUsageError(f"{address} needs the memory service's public transport key",
                                      "give «memory_key» SERVICE.zpub (written by 'encmc keygen --transport')")
        me = load_identity(identity) if isinstance(identity, (str, os.PathLike)) else identity
        self.address, self.timeout = address, timeout
        self.client = Client(address.endpoint, load_public(server_key), me, MAX_FRAME)
        self.client.wait_connected(default("net.connect_timeout"), "«memory_key»")

    def __enter__(self) -> MemoryClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.client.close()

    def send(self, msg: Message, while_waiting: Callable[[], None] | None = None) -> None:
        """Send, waiting at most ``timeout`` for a connection to take the message (the memory may be restarting);
        ``while_waiting()`` is called every 0.1 s meanwhile (to read what the memory said before it went)."""
        deadline = time.monotonic() + self.timeout
        while not self.client.socket.poll(100, zmq.POLLOUT):
            if while_waiting is not None:
                while_waiting()
            if time.monotonic() >= deadline:
                self.client.events()
                raise TransportError(f"lost the connection to the memory at {self.address.endpoint} (nothing for "
                                     f"{self.timeout:g} s)", "check that the service is running; what it had not "
                                     "stored is not stored")
        self.client.socket.send_multipart(msg.frames(), copy=False)

    def socket_send_now(self, msg: Message) -> None:
        """Send if the connection takes it at once (an ABORT on the way out), else drop it."""
        self.client.socket.send_multipart(msg.frames(), zmq.NOBLOCK, copy=False)

    def reply(self, session: bytes, timeout: float | None = None, waiting: bool = True) -> Message | None:
        """The next reply for ``session``; an ERROR becomes one line, silence beyond ``timeout`` too, and so does
        a lost connection that stays lost for the client's own timeout (a long SCALE waits while it is up).
        ``waiting=False``: None at once where no reply is there."""
        limit = timeout or self.timeout
        deadline = time.monotonic() + limit
        lost_since: float | None = None
        while True:
            interrupts.check()
            now = time.monotonic()
            if not waiting:  # only what is there already: no deadline to miss
                if not self.client.socket.poll(0):
                    return None
            elif now >= deadline:
                raise TransportError(f"the memory at {self.address.endpoint} did not answer within {limit:g} s",
                                     "check that the service is running")
            if not self.client.socket.poll(int(min(deadline - now, 0.25) * 1000) + 1):
                self.client.events()
                lost_since = None if self.client.connected else (lost_since or now)
                if lost_since is not None and now - lost_since > self.timeout:
                    raise TransportError(f"lost the connection to the memory at {self.address.endpoint}",
                                         "check that the service is running, then run the command again")
                continue
            try:
                msg = decode(self.client.socket.recv_multipart(copy=False), MAX_FRAME)
            except ProtocolError:
                continue
            if msg.session != session:
                continue  # a late reply to an earlier request
            if msg.kind == Kind.ERROR:  # the memory's message says what is wrong and, after a ';', what to do
                what, _, fix = str(msg.meta.get("message", "no reason given"))[:400].partition("; ")
                raise EncmcError(f"the memory at {self.address.endpoint}: {what}", fix)
            return msg

    def request(self, msg: Message, timeout: float | None = None) -> Message:
        self.send(msg)
        return self.reply(msg.session, timeout)

    # --- operations -------------------------------------------------------------------------------------------

    def list(self) -> list[dict[str, Any]]:
        msg = self.request(Message(Kind.LIST, secrets.token_bytes(16)))
        entries = msg.meta.get("archives")
        if not isinstance(entries, list):
            raise EncmcError("the memory's listing is malformed", "check the service's version")
        return entries

    def fetch(self, name: str, target: Path) -> int:
        """The archive ``name``'s file, written to ``target``; returns its size. Pieces are requested a few at a
        time, so that neither side holds more than a few MiB; a size beyond the free space here, a piece that was
        not asked for or that would overrun the file, or a file replaced meanwhile is an error."""
        from encmc_cli.net.memory_service import MAX_PIECE

        session, window = secrets.token_bytes(16), 4
        first = self.request(Message(Kind.GET, session, 0, {"name": name, "offset": 0}))
        size, version = first.meta.get("size"), first.meta.get("version")
        if (isinstance(size, bool) or not isinstance(size, int) or size < 0 or not isinstance(version, list)
                or first.meta.get("offset") != 0 or len(first.body) > min(size, MAX_PIECE)):
            raise EncmcError("the memory's reply is malformed", "check the service's version")
        free = shutil.disk_usage(target.parent).free
        if size > free:
            raise EncmcError(f"{name} has {size:,} bytes; the temporary folder {target.parent} has {free:,} free",
                             "free some space (or set TMPDIR to a larger folder)")
        pending: dict[int, int] = {}  # step -> offset
        step, received, next_offset = 0, len(first.body), len(first.body)
        with open(target, "wb") as out:
            out.write(first.body)
            while received < size:
                while len(pending) < window and next_offset < size:
                    step += 1
                    pending[step] = next_offset
                    self.send(Message(Kind.GET, session, step, {"name": name, "offset": next_offset,
                                                                "version": version}))
                    next_offset += MAX_PIECE
                msg = self.reply(session)
                offset = pending.pop(msg.step, None)
                if (msg.kind != Kind.CHUNK or offset is None or msg.meta.get("offset") != offset
                        or not msg.body or offset + len(msg.body) > size
                        or len(msg.body) != min(MAX_PIECE, size - offset)):
                    raise EncmcError(f"the memory sent a piece of {name} that was not asked for (or got shorter)",
                                     "run the command again")
                out.seek(offset)
                out.write(msg.body)
                received += len(msg.body)
            out.flush()
            os.fsync(out.fileno())
        return size

    def put_file(self, name: str, path: Path, force: bool) -> dict[str, Any]:
        """Store the lattice archive at ``path`` on the memory as ``name``, byte for byte (PROTOCOL.md, "PUT of a
        lattice archive"): pieces a window ahead of their ACKs, then COMMIT, answered once the memory has checked
        the whole file (every reader's check, each ciphertext loaded by SEAL) and published it. Returns STORED's
        fields."""
        from encmc_cli.memory.packed import PACKED_SCHEME
        from encmc_cli.net.memory_service import MAX_PIECE

        sid, size = secrets.token_bytes(16), path.stat().st_size
        window = self.request(Message(Kind.PUT, sid, 0, {"name": name, "force": force, "scheme": PACKED_SCHEME,
                                                         "size": size})).meta.get("window")
        if isinstance(window, bool) or not isinstance(window, int) or not 1 <= window <= 1024:
            raise EncmcError("the memory's reply to the upload is malformed", "check the service's version")
        seq = acked = offset = 0
        try:
            with open(path, "rb") as f:
                while offset < size:
                    piece = f.read(MAX_PIECE)
                    if not piece:
                        raise EncmcError(f"{path} got shorter while it was being sent", "send it again")
                    seq += 1
                    self.send(Message(Kind.ROWS, sid, seq, {"offset": offset}, piece))
                    offset += len(piece)
                    while seq - acked >= window:
                        acked = self.reply(sid).step
            while acked < seq:
                acked = self.reply(sid).step
            stored = self.request(Message(Kind.COMMIT, sid, seq + 1, {"bytes": offset}), timeout=600).meta
        except BaseException:
            with contextlib.suppress(Exception):
                self.socket_send_now(Message(Kind.ABORT, sid, seq + 1))
            raise
        if not (isinstance(stored.get("steps"), int) and isinstance(stored.get("content_digest"), str)):
            raise EncmcError("the memory's reply to the upload is malformed", "check the service's version")
        return stored

    def describe(self, name: str) -> tuple[PublicKey, dict[str, tuple[str, str]]]:
        """The archive ``name``'s public key (validated here, as a key file's) and its signals' (joint, quantity):
        what this client encrypts α under and for."""
        msg = self.request(Message(Kind.DESCRIBE, secrets.token_bytes(16), 0, {"name": name}))
        signals = msg.meta.get("signals")
        if msg.kind != Kind.DESCRIPTION or not isinstance(signals, list) or not 0 < len(signals) <= 16 or not all(
                isinstance(s, dict) and all(isinstance(s.get(k), str) for k in ("name", "joint", "quantity"))
                for s in signals):
            raise EncmcError("the memory's description of the archive is malformed", "check the service's version")
        try:
            key = described_key(msg.meta, f"the memory's description of {name}")
        except ProtocolError as exc:
            raise EncmcError(f"the memory's description of {name}: {exc.what}", "check the service") from None
        return key, {s["name"]: (s["joint"], s["quantity"]) for s in signals}

    def scale(self, source: str, alpha: EncryptedAlpha, out: str | None, in_place: bool,
              force: bool) -> dict[str, Any]:
        """Scale ``source`` on the memory by ``alpha``, Enc(α) made here: the message carries ciphertexts, the
        public gain and bound and the key's fingerprint, never α (:func:`scale_message`)."""
        return self.request(scale_message(source, alpha, out, in_place, force), timeout=24 * 3600).meta


def scale_message(source: str, alpha: EncryptedAlpha, out: str | None, in_place: bool, force: bool) -> Message:
    """The SCALE request (PROTOCOL.md): Enc(α) of each signal as one archive row in the body, in the order of
    ``factors``."""
    names = list(alpha.factors)
    w = width(alpha.public_key)
    body = b"".join(to_rows(c.c1, c.c2, w).tobytes() for c in alpha.factors.values())
    meta = {"source": source, "out": out, "in_place": in_place, "force": force, "factors": names,
            "fingerprint": alpha.public_key.fingerprint, "gain": alpha.gain, "alpha_bound": alpha.alpha_bound}
    return Message(Kind.SCALE, secrets.token_bytes(16), 0, meta, body)


#: Row blocks a recording may have waiting for the memory before it stops (a memory that cannot keep up):
#: at 64 rows a block and 500 Hz, about 8 s of motion.
BACKLOG = 64


def remote_writer(client: MemoryClient, name: str):  # noqa: ANN201 - write_archive's signature
    """A :func:`~encmc_cli.memory.writer.write_archive` that streams the rows to the memory as ``name``.

    The loop only queues its rows: a thread of their own sends them (the socket is used by that thread alone once
    the PUT is answered), waits for the memory's ACKs and COMMITs at the end, so that a slow memory never holds up
    a period. If the memory falls :data:`BACKLOG` blocks behind, refuses a block or goes away, the recording stops
    with one line at its next step, and the memory stores nothing."""

    def write(final: Any, public_key: PublicKey, session: dict[str, Any], signals: list[SignalSpec],
              history: list[HistoryEntry], rows: Iterable[Rows], force: bool = False, sign: Any = None,
              write_rows: int | None = None, **_: Any) -> dict[str, Any]:
        if sign is not None:
            raise ParameterError("«sign_key» with a memory address is not supported (the signature covers digests "
                                 "the memory computes)", "record to a file, or leave out «sign_key»")
        w = width(public_key)
        names = [s.name for s in signals]
        sid = secrets.token_bytes(16)
        meta = {"name": name, "force": force, "public_key": public_fields(public_key),
                "session": {k: plain(v) for k, v in session.items()},
                "signals": [{k: plain(v) for k, v in dataclasses.asdict(s).items()} for s in signals],
                "history": [{k: plain(v) for k, v in e.attrs.items()} for e in history]}
        window = client.request(Message(Kind.PUT, sid, 0, meta)).meta.get("window")
        if isinstance(window, bool) or not isinstance(window, int) or not 1 <= window <= 1024:
            raise EncmcError("the memory's reply to the recording is malformed", "check the service's version")
        sender = _Sender(client, sid, window)
        sender.start()
        block_rows = write_rows or 256
        last_flush = time.monotonic()
        buffered: dict[str, list[np.ndarray]] = {n: [] for n in names}
        try:
            for block in rows:
                sender.check()
                for n in names:
                    part = block[n]
                    buffered[n].append(part if isinstance(part, np.ndarray) else to_rows(*part, w))
                # whole blocks, and at least every FLUSH_SECONDS: the memory sees the recording as it happens
                if (sum(len(b) for b in buffered[names[0]]) >= block_rows
                        or time.monotonic() - last_flush >= FLUSH_SECONDS):
                    sender.put(buffered, names)
                    last_flush = time.monotonic()
            sender.put(buffered, names)
            stored = sender.finish()
        except BaseException:
            sender.abandon()
            raise
        name_stored, steps, digest = (stored.get(k) for k in ("name", "steps", "content_digest"))
        if not (isinstance(name_stored, str) and isinstance(steps, int) and isinstance(digest, str)):
            raise EncmcError("the memory's reply to the recording is malformed", "check the service's version")
        return {"path": str(MemoryAddress(client.address.host, client.address.port, name_stored)), "steps": steps,
                "content_digest": digest}

    return write


def remote_packed_writer(client: MemoryClient, name: str):  # noqa: ANN201 - write_packed_archive's signature
    """A :func:`~encmc_cli.memory.packed.write_packed_archive` that stores the lattice archive on the memory as
    ``name``: written here to a private temporary folder (0700), sealed and signed here as a file's is, then sent
    whole (:meth:`MemoryClient.put_file`); the memory stores it byte for byte, so its digest must be this one."""

    def write(final: Any, public: Any, session: dict[str, Any], signals: list[Any], history: list[HistoryEntry],
              blocks: dict[str, list[bytes]], force: bool = False, sign: Any = None) -> dict[str, Any]:
        from encmc_cli.memory.packed import write_packed_archive

        folder = Path(tempfile.mkdtemp(prefix="encmc-put-"))
        try:
            local = folder / archive_name(name)
            written = write_packed_archive(local, public, session, signals, history, blocks, sign=sign)
            stored = client.put_file(name, local, force)
        finally:
            shutil.rmtree(folder, ignore_errors=True)
        if stored.get("content_digest") != written["content_digest"] or stored.get("steps") != written["steps"]:
            raise EncmcError(f"the memory stored {name} with another digest than the file sent",
                             "check the memory service; record again")
        return {"path": str(MemoryAddress(client.address.host, client.address.port, stored.get("name", name))),
                "steps": written["steps"], "content_digest": written["content_digest"]}

    return write


class _Sender(threading.Thread):
    """Sends a recording's blocks to the memory, a window ahead of its ACKs; COMMIT at the end, or ABORT."""

    def __init__(self, client: MemoryClient, sid: bytes, window: int) -> None:
        super().__init__(name="encmc memory sender", daemon=True)
        self.client, self.sid, self.window = client, sid, window
        self.blocks: queue.Queue = queue.Queue(maxsize=BACKLOG)
        self.failure: BaseException | None = None
        self.stored: dict[str, Any] | None = None
        self.acked = 0

    def put(self, buffered: dict[str, list[np.ndarray]], names: list[str]) -> None:
        """Queue what is buffered (and empty the buffers); the loop never waits here."""
        count = sum(len(b) for b in buffered[names[0]])
        if not count:
            return
        body = np.concatenate([np.concatenate(buffered[n]) for n in names]).tobytes()
        for n in names:
            buffered[n] = []
        try:
            self.blocks.put_nowait((count, body))
        except queue.Full:
            raise TransportError(f"the memory at {self.client.address.endpoint} fell {BACKLOG} blocks behind the "
                                 "recording", "check the memory service and the network; nothing was stored") from None

    def check(self) -> None:
        """Raise what went wrong in the sender, in the loop's thread."""
        if self.failure is not None:
            raise self.failure

    def run(self) -> None:
        seq = total = 0
        try:
            while True:
                try:
                    item = self.blocks.get(timeout=0.05)
                except queue.Empty:  # read what came meanwhile: a connection that drops discards what is unread
                    self._acks()
                    continue
                if item is None:  # the end: every ACK, then COMMIT
                    while self.acked < seq:
                        self.acked = self.client.reply(self.sid).step
                    self.stored = self.client.request(Message(Kind.COMMIT, self.sid, seq + 1, {"rows": total}),
                                                      timeout=600).meta
                    return
                if item is _ABANDON:
                    with contextlib.suppress(Exception):
                        self.client.socket_send_now(Message(Kind.ABORT, self.sid, seq + 1))
                    return
                count, body = item
                self._acks()  # first: an ERROR that came (the memory stopping) ends the recording
                seq += 1
                self.client.send(Message(Kind.ROWS, self.sid, seq, {"rows": count}, body), while_waiting=self._acks)
                total += count
                while seq - self.acked >= self.window:  # flow control: at most `window` blocks unacknowledged
                    self.acked = self.client.reply(self.sid).step
                self._acks()
        except BaseException as exc:  # noqa: BLE001 - handed to the loop's thread by check() and finish()
            self.failure = exc
            with contextlib.suppress(Exception):
                self.client.socket_send_now(Message(Kind.ABORT, self.sid, seq + 1))

    def _acks(self) -> None:
        """The ACKs that have come, without waiting (an ERROR among them is raised)."""
        while True:
            ready = self.client.reply(self.sid, waiting=False)
            if ready is None:
                return
            self.acked = ready.step

    def finish(self) -> dict[str, Any]:
        """Wait until the memory has stored the recording (what it says: STORED's fields)."""
        while True:  # the queue may be full; a sender that fails meanwhile would never make room
            self.check()
            try:
                self.blocks.put(None, timeout=0.1)
                break
            except queue.Full:
                pass
        self.join()
        self.check()
        return self.stored

    def abandon(self) -> None:
        """The recording failed or was interrupted: tell the memory, and wait for the sender to end."""
        if self.is_alive():
            while True:  # what is queued is not going to be stored: make room for the order
                try:
                    self.blocks.put_nowait(_ABANDON)
                    break
                except queue.Full:
                    with contextlib.suppress(queue.Empty):
                        self.blocks.get_nowait()
            self.join(timeout=self.client.timeout + 1)


_ABANDON = object()


@contextlib.contextmanager
def fetched(address: MemoryAddress, server_key: Any, identity: Any = None) -> Iterator[Path]:
    """The archive at ``address`` as a file in a private temporary folder (0700), removed afterwards."""
    folder = Path(tempfile.mkdtemp(prefix="encmc-fetch-"))
    try:
        path = folder / address.name
        with MemoryClient(address, server_key, identity) as client:
            client.fetch(address.name, path)
        yield path
    finally:
        shutil.rmtree(folder, ignore_errors=True)

