"""Durability of a published file: the temporary file reaches the disk before it gets its final name, and the
folder (which holds the name) after. Observed at the process boundary: the system calls are wrapped, passed on
to the kernel unchanged, and their order recorded."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from encmc_cli.infra import atomic


@pytest.fixture
def calls(monkeypatch) -> list[tuple[str, str]]:
    """Every fsync (with the path of its descriptor), link and replace, in order."""
    seen: list[tuple[str, str]] = []
    real = {name: getattr(os, name) for name in ("fsync", "link", "replace", "unlink")}

    def fsync(fd: int) -> None:
        seen.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
        real["fsync"](fd)

    def moved(name: str):
        def call(src, dst, *args, **kwargs):
            seen.append((name, f"{src} -> {dst}"))
            return real[name](src, dst, *args, **kwargs)
        return call

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "link", moved("link"))
    monkeypatch.setattr(os, "replace", moved("replace"))
    return seen


@pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="descriptors are named through /proc")
@pytest.mark.parametrize("force", [False, True], ids=["new", "forced"])
@pytest.mark.parametrize("count", [1, 2])
def test_each_temporary_file_is_synced_before_its_rename_and_the_folder_after(tmp_path: Path, calls, force: bool,
                                                                               count: int) -> None:
    finals = [tmp_path / f"out{n}.h5" for n in range(count)]
    if force:
        for final in finals:
            final.write_text("old")
    with atomic.atomic_outputs(finals, force=force) as temps:
        for tmp in temps:
            tmp.write_text("new")
        calls.clear()  # what publishing does, from here
    assert all(final.read_text() == "new" for final in finals)
    verb = "replace" if force else "link"
    for final, tmp in zip(finals, temps):
        synced = calls.index(("fsync", str(tmp)))
        published = next(i for i, (name, what) in enumerate(calls) if name == verb and what.endswith(f"-> {final}")
                         and what.startswith(f"{tmp} "))
        assert synced < published, calls
    last_publish = max(i for i, (name, _) in enumerate(calls) if name == verb and str(tmp_path) in _)
    folder_syncs = [i for i, call in enumerate(calls) if call == ("fsync", str(tmp_path))]
    assert folder_syncs and folder_syncs[-1] > last_publish, calls
    assert sorted(p.name for p in tmp_path.iterdir()) == [f.name for f in finals]  # no temporary file, no backup


def test_nothing_is_published_or_synced_when_the_block_fails(tmp_path: Path, calls) -> None:
    final = tmp_path / "out.h5"
    with pytest.raises(RuntimeError):
        with atomic.atomic_output(final) as tmp:
            tmp.write_text("half")
            raise RuntimeError("the writer failed")
    assert not final.exists() and list(tmp_path.iterdir()) == []
    assert not [c for c in calls if c[0] in ("link", "replace")]
