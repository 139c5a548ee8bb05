"""HDF5 output that older libraries read and that a full disk cannot crash.

Two things h5py does not do on its own:

* **Library-version bounds.** h5py's bundled HDF5 writes, with ``libver="latest"``, object versions that HDF5 1.10
  cannot read (its ``h5dump`` shows ``Dataset *ERROR*``). :data:`LIBVER` keeps HDF5 1.8's object headers
  (version 2, which carry checksums, so damaged metadata is an error rather than what a damaged header makes
  HDF5 do) and nothing newer than HDF5 1.10 knows.
* **A full disk.** When a write fails inside HDF5 (ENOSPC, EFBIG, EDQUOT), the file cannot be closed any more and
  the interpreter crashes at exit (a segmentation fault in HDF5's own teardown). :class:`WriteThrough` is the file
  HDF5 writes to (h5py's ``fileobj`` driver): it never reports a failed write to HDF5. It keeps the first error,
  and from then on holds what HDF5 writes in memory, so HDF5 can still finish and close cleanly; the writer calls
  :meth:`WriteThrough.check` after each block and at the end, which raises the kept error. The file is a
  temporary one (:mod:`encmc_cli.infra.atomic`) and is deleted, so the bytes in memory are never needed; they stay
  bounded by what HDF5 writes between two checks (one block and the closing metadata).

And one thing for speed, durability unchanged: :class:`WriteThrough` has the disk write the file back as it grows
(an ``fdatasync`` on a thread, which releases the GIL, every :data:`WRITEBACK_BYTES`), so that the publishing
fsync of :mod:`encmc_cli.infra.atomic`, which still runs, finds little left to wait for (at the end of ``scale`` of
10^5 steps at 2048 bits, 100 MB, it was a fifth of the command). Its errors are the writer's like a failed write's.
"""

from __future__ import annotations

import io
import os
import threading
from pathlib import Path
from typing import Any

#: Bytes written between two background syncs of the file (a few blocks of a 2048-bit archive).
WRITEBACK_BYTES = 8 << 20

#: Oldest and newest HDF5 object versions written: readable by HDF5 1.10 and newer (archives/README.md).
LIBVER = ("v108", "v110")


class WriteThrough(io.RawIOBase):
    """A seekable binary file for h5py's ``fileobj`` driver that absorbs write failures (see the module docstring)."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        super().__init__()
        self.path = Path(path)
        self._fd = os.open(self.path, os.O_RDWR)
        self._pos = 0
        self._size = os.fstat(self._fd).st_size
        #: The first failed write, raised by :meth:`check`.
        self.error: OSError | None = None
        self._held: list[tuple[int, bytes]] = []  # (offset, bytes) written after the failure, newest last
        self._unsynced = 0  # bytes written since the last background sync began
        self._syncer: threading.Thread | None = None

    # -- the file interface the driver uses -------------------------------------------------------------------
    def readable(self) -> bool:
        return True

    def writable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        base = {io.SEEK_SET: 0, io.SEEK_CUR: self._pos, io.SEEK_END: self._size}[whence]
        self._pos = base + offset
        return self._pos

    def tell(self) -> int:
        return self._pos

    def readinto(self, buffer: Any) -> int:
        view = memoryview(buffer).cast("B")
        n = len(view)  # the whole request, as HDF5's own driver reads: zeros beyond the end
        on_disk = max(0, min(n, self._size - self._pos))
        data = os.pread(self._fd, on_disk, self._pos) if on_disk else b""
        view[: len(data)] = data
        view[len(data) :] = bytes(n - len(data))  # beyond the bytes on disk: held or never written
        for offset, held in self._held:  # what was written after the failure overrides the disk
            lo, hi = max(offset, self._pos), min(offset + len(held), self._pos + n)
            if lo < hi:
                view[lo - self._pos : hi - self._pos] = held[lo - offset : hi - offset]
        self._pos += n
        return n

    def write(self, buffer: Any) -> int:
        if self.closed:  # a late write must not land on a descriptor number the process has reused
            raise ValueError("write to a closed WriteThrough")
        data = memoryview(buffer).cast("B")  # no copy: HDF5's buffer is written as it is
        done = 0
        while self.error is None and done < len(data):
            try:
                done += os.pwrite(self._fd, data[done:], self._pos + done)
            except OSError as exc:
                self.error = exc
        if done < len(data):
            self._held.append((self._pos + done, bytes(data[done:])))
        self._pos += len(data)
        self._size = max(self._size, self._pos)
        self._unsynced += done
        if self._unsynced >= WRITEBACK_BYTES and self.error is None and \
                (self._syncer is None or not self._syncer.is_alive()):
            self._unsynced = 0
            syncer = threading.Thread(target=self._sync, name="encmc-writeback", daemon=True)
            try:
                syncer.start()
                self._syncer = syncer
            except (RuntimeError, MemoryError):  # no thread now (or the interpreter is ending): the publishing
                pass                             # fsync makes the file durable all the same; HDF5 never hears of it
        return len(data)

    def _sync(self) -> None:
        try:
            os.fdatasync(self._fd)
        except OSError as exc:  # the error is the write's: a later fsync of another descriptor may not see it
            if self.error is None:
                self.error = exc

    def truncate(self, size: int | None = None) -> int:
        size = self._pos if size is None else size
        if self.error is None:
            try:
                os.ftruncate(self._fd, size)
            except OSError as exc:
                self.error = exc
        self._size = size
        # held bytes beyond the new end are gone, as they would be on disk
        self._held = [(offset, held[: max(0, size - offset)]) for offset, held in self._held if offset < size]
        return size

    def flush(self) -> None:
        """Nothing is buffered here; durability is :func:`encmc_cli.infra.atomic.atomic_output`'s fsync."""

    def close(self) -> None:
        if not self.closed:
            self._settle()  # never close the descriptor under a sync (its number could be another file's by then)
            os.close(self._fd)
            self._held.clear()
        super().close()

    # -- for the writer ---------------------------------------------------------------------------------------
    def check(self, settle: bool = False) -> None:
        """Raise the first failed write (or background sync), if there was one; with ``settle``, once the
        background sync running now has ended (the last check before the file is published)."""
        if settle:
            self._settle()
        if self.error is not None:
            raise self.error

    def _settle(self) -> None:
        if self._syncer is not None:
            self._syncer.join()
            self._syncer = None
