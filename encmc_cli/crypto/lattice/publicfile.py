"""Lattice public key files (``PREFIX.pub``): read and checked without anything of the secret key, so that the
controller side and the memory can load one (tests/roles/test_roles.py). The secret key file and writing both are
in :mod:`encmc_cli.crypto.lattice.keyfiles`, the plant side's."""

from __future__ import annotations

import base64
import binascii
import os
from pathlib import Path
from typing import Any

from encmc_cli.crypto.keyjson import read_key_json
from encmc_cli.crypto.lattice.ckks import SCHEME, LatticePublicKey
from encmc_cli.crypto.lattice.params import parameter_set
from encmc_cli.errors import KeyFileError

MATERIAL = ("public_key", "relin_keys", "galois_keys")


def key_scheme(path: str | os.PathLike[str]) -> str:
    """``"elgamal"`` or ``"ckks"``: the scheme of the key file at ``path`` (a secret one, ``.key``, read with a
    secret file's checks of owner and mode)."""
    path = Path(path)
    data = read_key_json(path, private=path.suffix != ".pub")
    scheme = data.get("scheme", "elgamal")
    if scheme not in ("elgamal", SCHEME):
        raise KeyFileError(f"{path}: unknown scheme {scheme!r}", "upgrade encmc or make a new key")
    return str(scheme)


def header(data: dict[str, Any], path: Path, kinds: tuple[str, ...]) -> tuple[Any, list[int]]:
    if data.get("scheme") != SCHEME:
        raise KeyFileError(f"{path} is not a lattice key", "pass a key made by 'encmc keygen --scheme lattice'")
    if data.get("kind") not in kinds:
        raise KeyFileError(f"{path}: field 'kind' must be {' or '.join(map(repr, kinds))}", "the file is corrupt")
    params = parameter_set(data.get("parameters"))
    primes = data.get("primes")
    try:
        primes = [int(p, 16) for p in primes] if isinstance(primes, list) and all(type(p) is str for p in primes) \
            else None
    except ValueError:
        primes = None
    if primes is None:
        raise KeyFileError(f"{path}: field 'primes' must be a list of hex integers", "the file is corrupt")
    return params, primes


def checked_fingerprint(pk: LatticePublicKey, data: dict[str, Any], path: Path) -> None:
    if data.get("fingerprint") != pk.fingerprint:
        raise KeyFileError(f"{path}: its key material does not match its fingerprint", "the file is corrupt")


def load_lattice_public_key(path: str | os.PathLike[str]) -> LatticePublicKey:
    """A lattice public key, its parameters checked against the standard and its material against its
    fingerprint; a secret key file gives its public key too."""
    path = Path(path)
    data = read_key_json(path)
    if data.get("kind") == "secret":
        raise KeyFileError(f"{path} is a secret key; a public key is read from PREFIX.pub",
                           "pass the .pub file (a secret key must not be handed where a public one goes)")
    params, primes = header(data, path, ("public",))
    material = []
    for name in MATERIAL:
        try:
            material.append(base64.b64decode(data[name], validate=True))
        except (KeyError, TypeError, binascii.Error):
            raise KeyFileError(f"{path}: field {name!r} must be base64", "the file is corrupt") from None
    pk = LatticePublicKey(params, primes, *material)
    checked_fingerprint(pk, data, path)
    return pk
