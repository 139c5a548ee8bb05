"""What a consumer of an archive's rows needs of it, and nothing more: the plant side's decryption and the loading
loop read an archive through this protocol, not through the HDF5 reader (:class:`encmc_cli.memory.reader.Archive`
is its implementation; a memory service's archive, fetched, is one too)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

from encmc_cli.memory.format import Rows, SignalSpec

if TYPE_CHECKING:
    from encmc_cli.crypto.elgamal import CipherArray
    from encmc_cli.crypto.public import PublicKey

__all__ = ["RowSource"]


class RowSource(Protocol):
    """An archive as its rows' consumers see it: metadata, and the rows block by block, each checked before it is
    yielded (pinned to a verified pass where there was one)."""

    path: Path | str
    #: the session attributes (Ts, steps, scenario, joints, ...)
    session: dict[str, Any]
    #: the stored signals by name, with their gains and declared bounds
    signals: dict[str, SignalSpec]
    #: the edit history's entries (attributes), oldest first
    history: list[dict[str, Any]]

    @property
    def steps(self) -> int: ...

    @property
    def public_key(self) -> PublicKey: ...

    @property
    def streams(self) -> list[tuple[str, str, str]]:
        """(block key, signal name, dataset path) of every stored term, in order."""
        ...

    def blocks(self, chunk_rows: int | None = None, raw: bool = False) -> Iterator[tuple[int, Rows]]:
        """(first step, {block key: (c1, c2)}) per block of ``chunk_rows`` (None: the tunable memory.chunk_rows;
        the packed rows with ``raw``)."""
        ...

    def cipher_array(self, name: str, c1: Any, c2: Any) -> CipherArray:
        """The signal ``name``'s ciphertexts (c1, c2) with its gain and declared bound."""
        ...

    def history_ciphertexts(self, index: int) -> dict[str, tuple[Any, Any]]:
        """The ciphertexts the history entry ``index`` stores (a scaling's Enc(α))."""
        ...
