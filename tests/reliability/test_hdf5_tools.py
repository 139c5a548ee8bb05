"""Archives are readable by other HDF5 software, down to HDF5 1.10 (archives/README.md names it the oldest).

encmc 0.2 wrote with ``libver="latest"``, and Debian's HDF5 1.10 ``h5dump`` showed ``Dataset *ERROR*`` for every
archive. These tests run the installed HDF5 tools (``.ci/run`` installs Debian's ``hdf5-tools`` where ``apt-get``
is available) and are skipped where there are none.
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest
from conftest import run_encmc

DATA = Path(__file__).resolve().parents[1] / "data"
needs_h5dump = pytest.mark.skipif(shutil.which("h5dump") is None or shutil.which("h5ls") is None,
                                  reason="HDF5's command-line tools are not installed (apt-get install hdf5-tools)")


@pytest.fixture(scope="module")
def archives(tmp_path_factory) -> list[Path]:
    root = tmp_path_factory.mktemp("tools")
    assert run_encmc("keygen", "--bits", "128", "--out", "k", cwd=root).returncode == 0
    assert run_encmc("record", "--key", "k.key", "--duration", "0.3", "--out", "a.h5", cwd=root).returncode == 0
    assert run_encmc("scale", "a.h5", "--alpha", "2", "--out", "s.h5", cwd=root).returncode == 0
    return [root / "a.h5", root / "s.h5", DATA / "reference-v1.h5", DATA / "reference-v2.h5",
            DATA / "reference-v3.h5", DATA / "reference-v4.h5"]


def _tool(*args: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(a) for a in args], capture_output=True, text=True, timeout=120)


@needs_h5dump
def test_h5dump_reads_every_archive_whole(archives: list[Path]) -> None:
    version = _tool("h5dump", "--version").stdout
    for archive in archives:
        proc = _tool("h5dump", archive)
        assert proc.returncode == 0, f"{version}: {archive.name}: {proc.stderr[-300:]}"
        assert "ERROR" not in proc.stdout and "error" not in proc.stderr.lower(), archive.name
        assert 'DATASET "ciphertext"' in proc.stdout and 'ATTRIBUTE "content_digest"' in proc.stdout


@needs_h5dump
def test_h5dump_shows_the_stored_bytes(archives: list[Path]) -> None:
    """The rows h5dump prints are the rows h5py reads: the same file, whatever library reads it."""
    import h5py
    archive = archives[0]
    proc = _tool("h5dump", "-d", "/signals/theta/ciphertext", "-y", "-w", "0", archive)
    assert proc.returncode == 0, proc.stderr
    body = proc.stdout.split("DATA {", 1)[1].split("}", 1)[0]
    dumped = [int(v) for v in re.findall(r"\d+", body)]
    with h5py.File(archive, "r") as f:
        assert dumped == f["signals/theta/ciphertext"][()].reshape(-1).tolist()


@needs_h5dump
def test_h5ls_lists_every_object(archives: list[Path]) -> None:
    for archive in archives:
        proc = _tool("h5ls", "-r", archive)
        assert proc.returncode == 0 and "*ERROR*" not in proc.stdout, proc.stdout + proc.stderr
        assert re.search(r"/signals/theta(\.yaw)?/ciphertext\s+Dataset", proc.stdout), proc.stdout
