"""What every archive reader shares (ElGamal's :class:`~encmc_cli.memory.reader.Archive`, the lattice scheme's
:class:`~encmc_cli.memory.packed.PackedArchive`): the open file, the checks run so far, and a failed check as an
ArchiveError naming the file."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import h5py

from encmc_cli.errors import ArchiveError
from encmc_cli.memory.format import Check


class OpenedArchive:
    """An open archive file; ``checks`` lists what was verified, in order."""

    def __init__(self, path: Path, f: h5py.File) -> None:
        self.path = path
        self._f = f
        self.checks: list[Check] = []
        self.session: dict[str, Any] = {}

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> Any:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def steps(self) -> int:
        return int(self.session["steps"])

    def _fail(self, check: str, what: str, fix: str) -> None:
        self.checks.append(Check(check, False, what))
        raise ArchiveError(f"{self.path}: {what}", fix)

    def _pass(self, check: str, detail: str) -> None:
        self.checks.append(Check(check, True, detail))
