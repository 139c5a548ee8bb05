"""Archive arguments that name a memory service (``encmc://HOST:PORT/NAME``) rather than a file: recognizing
them, writing them as encmc does, and reaching the memory behind them (an authenticated client, or the archive
fetched into a private temporary folder)."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from encmc_cli.errors import EncmcError, ParameterError

__all__ = ["is_memory", "canonical", "memory_client", "local_copy", "named"]

PathLike = str | os.PathLike[str]


def is_memory(path: Any) -> bool:
    """Whether an archive argument is a memory address (encmc://...)."""
    return isinstance(path, (str, os.PathLike)) and str(path).startswith("encmc://")


def canonical(address: PathLike) -> str:
    """A memory address as encmc writes it (the archive's name with its .h5)."""
    from encmc_cli.net.memory_client import MemoryAddress

    return str(MemoryAddress.parse(address))


def memory_client(stack: contextlib.ExitStack, address: PathLike, memory_key: PathLike | None,
                  identity: PathLike | None, need_name: bool = True) -> tuple[Any, Any]:
    """(the parsed ``encmc://HOST:PORT/NAME``, an authenticated client of that memory, closed with ``stack``)."""
    from encmc_cli.net.memory_client import MemoryAddress, MemoryClient

    parsed = MemoryAddress.parse(address, need_name)
    return parsed, stack.enter_context(MemoryClient(parsed, memory_key, identity))


@contextlib.contextmanager
def local_copy(archive: PathLike, memory_key: PathLike | None, identity: PathLike | None) -> Iterator[Path]:
    """``archive`` as a local file: itself, or a memory's archive fetched into a private temporary folder (its
    errors then name the address, not the copy)."""
    if not is_memory(archive):
        if memory_key is not None:
            raise ParameterError("«memory_key» without a memory address", "give encmc://HOST:PORT/NAME")
        yield Path(archive)
        return
    from encmc_cli.net.memory_client import MemoryAddress, fetched

    with fetched(MemoryAddress.parse(archive), memory_key, identity) as path:
        try:
            yield path
        except EncmcError as exc:
            raise named(exc, path, archive)


def named(exc: EncmcError, local: Path, archive: PathLike) -> EncmcError:
    """``exc`` naming the archive as the user gave it (encmc://...), not its temporary copy, which is gone by the
    time the line is read."""
    if is_memory(archive) and str(local) in exc.what:
        exc.replace_text(str(local), canonical(archive))
    return exc
