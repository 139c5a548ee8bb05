"""The file HDF5 writes archives through: it must behave as a file, and absorb failed writes so HDF5 can close.

/dev/full is a real device whose every write fails with ENOSPC: the failure path needs no fake.
"""

from __future__ import annotations

import errno
import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from encmc_cli.memory.hdf5io import LIBVER, WriteThrough

needs_dev_full = pytest.mark.skipif(not os.path.exists("/dev/full"), reason="no /dev/full")

ops = st.lists(st.one_of(
    st.tuples(st.just("write"), st.integers(0, 3000), st.binary(min_size=1, max_size=700)),
    st.tuples(st.just("read"), st.integers(0, 3500), st.integers(1, 700)),
    st.tuples(st.just("truncate"), st.integers(0, 3000), st.just(0)),
), max_size=40)


def _apply(disk: WriteThrough, model: bytearray, operations: list) -> None:
    for op, offset, arg in operations:
        disk.seek(offset)
        if op == "write":
            assert disk.write(arg) == len(arg)  # HDF5 is always told the write succeeded
            model[len(model):offset] = bytes(max(0, offset - len(model)))
            model[offset : offset + len(arg)] = arg
        elif op == "read":
            expected = bytes(model[offset : offset + arg]).ljust(arg, b"\0")  # zeros past the end, as sec2 reads
            assert disk.read(arg) == expected
        else:
            disk.truncate(offset)  # shortens, or lengthens with zeros
            model[:] = bytes(model[:offset]).ljust(offset, b"\0")
        disk.seek(0, os.SEEK_END)
        assert disk.tell() == len(model)


@given(operations=ops)
def test_it_reads_back_what_was_written(tmp_path_factory, operations) -> None:
    path = tmp_path_factory.mktemp("wt") / "f"
    path.write_bytes(b"")
    model = bytearray()
    with WriteThrough(path) as disk:
        _apply(disk, model, operations)
        disk.check()  # nothing failed
    assert path.read_bytes() == bytes(model)


@needs_dev_full
@given(operations=ops)
def test_after_a_failed_write_it_still_reads_back_what_hdf5_wrote(operations) -> None:
    model = bytearray()
    operations = [o for o in operations if o[0] != "truncate"]  # a device cannot be truncated (EINVAL)
    with WriteThrough("/dev/full") as disk:
        _apply(disk, model, operations)
        if any(op == "write" for op, _, _ in operations):
            with pytest.raises(OSError) as info:
                disk.check()
            assert info.value.errno == errno.ENOSPC


@needs_dev_full
def test_hdf5_closes_cleanly_after_the_disk_fills_and_the_process_exits_normally() -> None:
    """Without WriteThrough, h5py's close fails and the interpreter dies with SIGSEGV at exit."""
    script = f"""
import errno, h5py, numpy as np
from encmc_cli.memory.hdf5io import WriteThrough
disk = WriteThrough("/dev/full")
with h5py.File(disk, "w", libver={LIBVER!r}) as f:
    ds = f.create_dataset("d", shape=(0, 64), maxshape=(None, 64), dtype=np.uint8, chunks=(64, 64), fletcher32=True)
    for i in range(20):
        ds.resize((i + 1) * 64, axis=0)
        ds[i * 64:] = i
    f.attrs["done"] = True
try:
    disk.check()
except OSError as exc:
    assert exc.errno == errno.ENOSPC
    print("refused")
disk.close()
"""
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip() == "refused", (proc.returncode, proc.stderr)


def test_the_background_sync_writes_the_file_back_and_its_failure_is_the_writes(tmp_path: Path) -> None:
    """Past WRITEBACK_BYTES the file is synced on a thread as it grows; a sync that fails (/dev/null cannot be
    synced: EINVAL, a real device, no fake) is raised by the last check, as a failed write is, never lost to a
    thread; closing waits for a sync still running."""
    from encmc_cli.memory import hdf5io

    block = os.urandom(1 << 20)
    (tmp_path / "f").touch()
    with WriteThrough(tmp_path / "f") as disk:
        for _ in range(hdf5io.WRITEBACK_BYTES // len(block) + 1):
            disk.write(block)
        assert disk._syncer is not None  # a sync was started
        disk.check(settle=True)
    assert (tmp_path / "f").stat().st_size == (hdf5io.WRITEBACK_BYTES // len(block) + 1) * len(block)
    with WriteThrough("/dev/null") as disk:
        for _ in range(hdf5io.WRITEBACK_BYTES // len(block) + 1):
            disk.write(block)
        with pytest.raises(OSError) as failed:
            disk.check(settle=True)
        assert failed.value.errno == errno.EINVAL


def test_an_archive_uses_hdf5_1_8_objects_with_checksums(tmp_path: Path) -> None:
    """Superblock version 2 (HDF5 1.8): checksummed, and readable by HDF5 1.10."""
    path = tmp_path / "x.h5"
    with WriteThrough(path.touch() or path) as disk, h5py.File(disk, "w", libver=LIBVER) as f:
        f.create_dataset("d", data=np.arange(10, dtype=np.uint8), chunks=(5,), fletcher32=True)
    with h5py.File(path, "r") as f:
        assert f.id.get_create_plist().get_version()[0] == 2
        assert list(f["d"][()]) == list(range(10))
