"""The options that travel together through the API and the command line, as small frozen dataclasses: a key
file and its passphrase, the services a command talks to, what it writes, how its loop runs, how an edit is
made. The CLI builds them from its flags; an API caller builds them directly (every field has the CLI's
default)."""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from encmc_cli.memory.provenance import Signer

__all__ = ["PathLike", "Passphrase", "KeyFile", "Remote", "Outputs", "Loop", "Trust", "EditOptions", "trust_parts"]

PathLike = str | os.PathLike[str]
#: A passphrase, or a function that returns it (called only if the key file is sealed).
Passphrase = bytes | Callable[[], bytes] | None


@dataclass(frozen=True)
class KeyFile:
    """A secret key file (``PREFIX.key`` or ``PREFIX``) and the passphrase that unseals it, if it is sealed: read
    only once a command has checked everything else (so that a refused command never prompts)."""

    path: PathLike
    passphrase: Passphrase = None


@dataclass(frozen=True)
class Remote:
    """The services a command talks to, and how: ``controller`` (``tcp://HOST:PORT`` of ``encmc serve
    controller``: the controller sides run there) with its public transport key ``controller_key``
    (SERVICE.zpub); ``memory_key``, the public transport key of the memory an ``encmc://HOST:PORT/NAME``
    address names; ``identity``, this client's own transport key (.zkey) for both."""

    controller: str | None = None
    controller_key: PathLike | None = None
    memory_key: PathLike | None = None
    identity: PathLike | None = None


@dataclass(frozen=True)
class Outputs:
    """What a command writes: its result at ``path`` (an archive, or a table), overwritten only with ``force``;
    with ``plot``, its figures into that folder as PNG (and PDF with ``pdf``)."""

    path: PathLike | None = None
    force: bool = False
    plot: PathLike | None = None
    pdf: bool = False


@dataclass(frozen=True)
class Loop:
    """How a saving or loading loop runs: on the wall clock at Ts (``realtime``, reporting deadline misses);
    ``sparse``, skipping Φ's zero entries (faster; the controller side learns their pattern); for a recording,
    ``separate_plants`` (the two plant sides on separate computers, no shared decryption hints); with a remote
    controller, ``max_misses`` consecutive periods without its reply (zero current in each) end the run
    (default ``net.max_misses``); for a replay, ``follower`` "encrypted" or "plaintext" (the paper's Remark 2:
    the controller unencrypted on the plant side); ``on_step(done, total)`` after each step. ``robot``: the arms
    it drives, by the name ``encmc robots`` lists (a simulation, which is the scenario's ``robot.model``, or an
    installed driver, :mod:`encmc_cli.robots.registry`), with ``robot_options`` (KEY: VALUE strings) for a
    driver [default: the scenario's simulation]. ``randomness``: a file of encryption randomness made ahead for
    the key (:func:`encmc_cli.api.keys.make_randomness`), used first and consumed as it is used."""

    realtime: bool = False
    sparse: bool = False
    separate_plants: bool = False
    max_misses: int | None = None
    follower: str = "encrypted"
    on_step: Callable[[int, int], None] | None = None
    robot: str | None = None
    robot_options: Mapping[str, str] = field(default_factory=dict)
    randomness: PathLike | None = None


@dataclass(frozen=True)
class Trust:
    """What an archive must be before it is used: its newest edit signed by one of the signers' public key files
    ``keys`` (``encmc signkey``), and, with ``pin``, that version of it (the digest ``inspect`` prints as its
    version): a signature says who wrote a version, a pin which version it is. A plain list of key files is the
    same as ``Trust(keys)``."""

    keys: tuple[PathLike, ...] | list[PathLike] = ()
    pin: str | None = None


def trust_parts(trust: "Trust | tuple[PathLike, ...] | list[PathLike]") -> tuple[list[PathLike], str | None]:
    """(the signers' key files, the pinned version or None) of a ``trust`` argument."""
    if isinstance(trust, Trust):
        return list(trust.keys), trust.pin
    return list(trust), None


@dataclass(frozen=True)
class EditOptions:
    """How a keyless edit (scale, retime, cut, concat) writes its archive: over an existing one only with
    ``force``; signed with ``sign_key`` (an Ed25519 key file of ``encmc signkey``, or a Signer); its sources
    verified first against ``trust`` (the signers' public key files, or a :class:`Trust` that also pins the
    version); ``on_block(done, total)`` after each block."""

    force: bool = False
    sign_key: "Signer | PathLike | None" = None
    trust: "Trust | tuple[PathLike, ...] | list[PathLike]" = ()
    on_block: Callable[[int, int], None] | None = None
