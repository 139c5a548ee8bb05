"""Crafted archives cannot hang a reader: every dataset's shape, type, storage class and allocation is checked
against what the format allows before a byte of it is read, and a history entry is checked complete before any
loop runs. Each file here is small (kilobytes) and declares a great deal; each is refused in one line, fast,
by the reader every command opens archives with (and by ``encmc inspect``, ``replay`` and ``export`` whole)."""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import assert_one_line_error, run_encmc

from encmc_cli.crypto import keyfiles
from encmc_cli.errors import ArchiveError
from encmc_cli.loops.recording import record_session
from encmc_cli.memory import format as fmt
from encmc_cli.memory.reader import open_archive, open_trusted
from encmc_cli.memory.validation import MAX_HISTORY_ROWS
from encmc_cli.sim.scenarios import get_scenario


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, sk128) -> Path:  # noqa: ANN001
    """A recording, scaled once (so that its history has a scaling's Enc(α))."""
    from encmc_cli.memory.edits import scale_file

    folder = tmp_path_factory.mktemp("crafted")
    record_session(get_scenario("free").override({"duration": 0.4}), sk128, folder / "rec.h5")
    scale_file(folder / "rec.h5", (2.0, 1.0), folder / "scaled.h5", False)
    return folder / "scaled.h5"


def _huge_history_dataset(f: h5py.File) -> None:  # a 99 KB file whose entry declares a terabyte
    f["history/0000"].create_dataset("notes", shape=(2**40,), dtype="u1", chunks=(1024,))


def _external_on(target: str) -> Callable[[h5py.File], None]:
    def craft(f: h5py.File) -> None:  # a row of the archive's own width: only its storage is wrong
        w = f["signals/theta/ciphertext"].shape[2]
        f["history/0000"].create_dataset("alpha_extra", shape=(1, 2, w), dtype="u1", external=[(target, 0, 2 * w)])
    return craft


def _wide_row(f: h5py.File) -> None:  # shape (1, 2^36): a MemoryError once read whole
    del f["history/0001/alpha_theta"]
    f["history/0001"].create_dataset("alpha_theta", shape=(1, 2**36), dtype="u1", chunks=(1, 1024))


def _huge_fresh_prime(f: h5py.File) -> None:  # Miller-Rabin on p = 2^86243 - 1 would take hours
    p = (1 << 86243) - 1
    for name, value in (("group", "fresh"), ("p", hex(p)), ("q", hex((p - 1) // 2)), ("bits", p.bit_length())):
        f["key"].attrs[name] = value


def _virtual(f: h5py.File) -> None:
    layout = h5py.VirtualLayout(shape=(1, 2, f["signals/theta/ciphertext"].shape[2]), dtype="u1")
    layout[0] = h5py.VirtualSource("/dev/zero", "x", shape=layout.shape[1:])
    del f["history/0001/alpha_theta"]
    f["history/0001"].create_virtual_dataset("alpha_theta", layout)


def _sparse_signal(f: h5py.File) -> None:  # a signal declaring 2^30 steps it never stored (zeros when read)
    w = f["signals/theta/ciphertext"].shape[2]
    for name in ("theta", "tau_ext"):
        attrs = dict(f[f"signals/{name}/ciphertext"].attrs)
        del f[f"signals/{name}/ciphertext"]
        ds = f[f"signals/{name}"].create_dataset("ciphertext", shape=(2**30, 2, w), dtype="u1",
                                                 chunks=(1024, 2, w), fletcher32=True)
        for key, value in attrs.items():
            ds.attrs[key] = value
    f["session"].attrs["steps"] = 2**30


def _soft_link(f: h5py.File) -> None:  # θ's rows read through a link to τ̂e's: same shape, another signal
    del f["signals/theta/ciphertext"]
    f["signals/theta/ciphertext"] = h5py.SoftLink("/signals/tau_ext/ciphertext")


def _external_link(f: h5py.File) -> None:  # θ's rows read from another file, here an exact copy of this one
    copy = Path(f.filename).with_name("elsewhere.h5")
    shutil.copy(f.filename, copy)
    del f["signals/theta/ciphertext"]
    f["signals/theta/ciphertext"] = h5py.ExternalLink(str(copy), "/signals/theta/ciphertext")


def _undeclared(f: h5py.File) -> None:
    f.create_dataset("extra", data=np.zeros(8, np.uint8))


def _scale_without_alpha(f: h5py.File) -> None:
    del f["history/0001/alpha_tau_ext"]


def _long_history_row(f: h5py.File) -> None:  # a scaling's Enc(α) of 65 ciphertexts: more than any entry has
    w = f["history/0001/alpha_theta"].shape[2]
    del f["history/0001/alpha_theta"]
    f["history/0001"].create_dataset("alpha_theta", data=np.ones((MAX_HISTORY_ROWS + 1, 2, w), dtype="u1"))


def _scale_with_bad_gain(f: h5py.File) -> None:
    fmt.set_attr(f["history/0001"], "gain_alpha", "abc")


CRAFTED = {
    "a history dataset of 2^40 bytes": (_huge_history_dataset, "/history/0000/notes has shape (1099511627776,)"),
    "external storage on /dev/zero": (_external_on("/dev/zero"), "keeps its data outside the file"),
    "external storage on a FIFO": (None, "keeps its data outside the file"),
    "a row of 2^36 bytes": (_wide_row, "/history/0001/alpha_theta has shape (1, 68719476736)"),
    "a virtual dataset": (_virtual, "is a virtual dataset"),
    "a history row of 65 ciphertexts": (_long_history_row, f"/history/0001/alpha_theta has shape "
                                                           f"({MAX_HISTORY_ROWS + 1}, 2, "),
    "a fresh group of 86243 bits": (_huge_fresh_prime, "p is a fresh group of 86243 bits, more than this process "
                                                       "verifies"),
    "a signal of 2^30 steps never stored": (_sparse_signal, "/ciphertext declares 34,359,738,368 bytes of data, more "
                                                           "than the file's"),
    "a signal's rows a link within the file": (_soft_link, "/signals/theta/ciphertext is a link, not a dataset"),
    "a signal's rows a link to another file": (_external_link, "/signals/theta/ciphertext is a link, not a dataset"),
    "a dataset the format does not declare": (_undeclared, "/extra is a dataset the archive format does not declare"),
    "a scaling without its Enc(α)": (_scale_without_alpha, "/history/0001 (scale) has no ciphertext row alpha_tau_ext"),
    "a scaling whose gain is text": (_scale_with_bad_gain, "attribute 'gain_alpha' of /history/0001 (scale) is missing "
                                                           "or not a positive number"),
}


def _crafted(recorded: Path, tmp_path: Path, what: str) -> Path:
    path = tmp_path / "crafted.h5"
    shutil.copy(recorded, path)
    craft, _ = CRAFTED[what]
    if craft is None:  # a FIFO as the external file: a read would block on it forever
        fifo = tmp_path / "fifo"
        os.mkfifo(fifo)
        craft = _external_on(str(fifo))
    with h5py.File(path, "r+") as f:
        craft(f)
    return path


@pytest.mark.parametrize("what", list(CRAFTED))
def test_a_crafted_archive_is_refused_before_anything_is_read(recorded: Path, tmp_path: Path, what: str) -> None:
    path = _crafted(recorded, tmp_path, what)
    assert path.stat().st_size < 1 << 20  # small files, every one
    for opening in (lambda: open_archive(path), lambda: open_archive(path, content=False),
                    lambda: open_trusted(path, ["00" * 32])):
        started = time.monotonic()
        with pytest.raises(ArchiveError, match="^" + str(path).replace(".", r"\.")) as refused:
            opening().close()
        assert time.monotonic() - started < 1.0, what
        assert CRAFTED[what][1] in refused.value.what, refused.value.what


@pytest.mark.parametrize("what", ["a history dataset of 2^40 bytes", "external storage on a FIFO",
                                  "a signal of 2^30 steps never stored", "a scaling whose gain is text"])
def test_inspect_replay_and_export_refuse_a_crafted_archive_in_one_line(recorded: Path, tmp_path: Path, sk128,
                                                                         what: str) -> None:
    path = _crafted(recorded, tmp_path, what)
    keyfiles.save_key_pair(sk128, tmp_path / "k")
    for args in (["inspect", str(path)], ["replay", str(path), "--key", str(tmp_path / "k.key")],
                 ["export", str(path), "--key", str(tmp_path / "k.key"), "--out", str(tmp_path / "m.csv")]):
        started = time.monotonic()
        proc = run_encmc(*args, cwd=tmp_path, timeout=60)
        assert time.monotonic() - started < 30, args  # an interpreter's start-up, not a terabyte's read
        if args[0] == "inspect":  # the report says which check failed, and the command fails
            assert proc.returncode == 1 and CRAFTED[what][1] in proc.stdout + proc.stderr, proc.stdout + proc.stderr
        else:
            assert_one_line_error(proc, CRAFTED[what][1])
    assert not (tmp_path / "m.csv").exists()


@pytest.mark.skipif(not Path("/proc/sys/vm/drop_caches").is_file(), reason="a regular file no one can read: Linux's")
def test_a_file_that_cannot_be_read_is_told_as_such_not_as_damaged() -> None:
    """/proc/sys/vm/drop_caches is a regular file that even root cannot read (EINVAL): the reader says it cannot
    be read, where a file HDF5 reads and does not understand is 'not an HDF5 file'."""
    with pytest.raises(ArchiveError, match="drop_caches cannot be read"):
        open_archive("/proc/sys/vm/drop_caches")
