"""Key files: writing a key pair, reading and validating public and secret key files.

Key files are JSON (format ``encmc-key``, version 1); integers are hex strings "0x...". The secret file is
written with mode 0600 and never contains anything the public file lacks except ``s``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

from gmpy2 import mpz

from encmc_cli.crypto import keyseal
from encmc_cli.crypto.public import PublicKey, hex_field, public_fields, public_key_from_fields
from encmc_cli.crypto.secret import SecretKey
from encmc_cli.errors import EncmcError, KeyFileError
from encmc_cli.infra.atomic import atomic_outputs, key_prefix
from encmc_cli.crypto.keyjson import KEY_FORMAT, KEY_VERSION, read_key_json



def key_paths(prefix: str | os.PathLike[str]) -> tuple[Path, Path]:
    """``PREFIX.pub`` and ``PREFIX.key``; a prefix given with either suffix is accepted."""
    prefix = key_prefix(prefix, "lab", KeyFileError)
    if prefix.suffix in (".pub", ".key"):
        prefix = prefix.with_suffix("")
    if prefix.suffix == ".sign":  # PREFIX.pub would be the signing key's PREFIX.sign.pub (a trust anchor)
        raise KeyFileError(f"the key prefix '{prefix}' ends in .sign, the suffix of signing keys",
                           "choose another name")
    return prefix.with_name(prefix.name + ".pub"), prefix.with_name(prefix.name + ".key")


def resolve_key_file(path: str | os.PathLike[str], suffix: str) -> Path:
    """A key file as the user named it: the path itself if it exists, else ``PATH + suffix`` (a PREFIX)."""
    path = Path(path)
    with_suffix = path.with_name(path.name + suffix)
    return with_suffix if not path.exists() and with_suffix.exists() else path



def _key_file_fields(pk: PublicKey, kind: str) -> dict[str, Any]:
    return {"format": KEY_FORMAT, "version": KEY_VERSION, "kind": kind, **public_fields(pk)}


#: A passphrase, or a function that gives it (asked only once the outputs are known to be free).
Passphrase = bytes | Callable[[], bytes] | None


def _secret_text(sk: SecretKey, passphrase: Passphrase) -> str:
    """The secret key file's JSON: s in hex, or sealed under the passphrase (``passphrase()`` called here)."""
    fields = _key_file_fields(sk.public, "secret")
    if passphrase is None:
        fields["s"] = hex(sk.s)
    else:
        phrase = passphrase() if callable(passphrase) else passphrase
        fields["s_sealed"] = keyseal.seal(int(sk.s), phrase, sk.public.fingerprint)
    return json.dumps(fields, indent=2) + "\n"


def save_key_pair(sk: SecretKey, prefix: str | os.PathLike[str], force: bool = False,
                  passphrase: Passphrase = None) -> tuple[Path, Path]:
    """Write ``PREFIX.pub`` (0644) and ``PREFIX.key`` (0600, s sealed under ``passphrase`` if one is given).
    Refuses to overwrite unless ``force``: both names are checked (by atomic_outputs, as the block opens)
    before the passphrase is asked for (a callable) and s sealed, which takes a while, and before either file is
    written."""
    pub_path, key_path = key_paths(prefix)
    try:
        with atomic_outputs([key_path, pub_path], force=force, modes=[0o600, 0o644]) as (key_tmp, pub_tmp):
            # a pair or nothing: neither appears unless both are written
            key_tmp.write_text(_secret_text(sk, passphrase), encoding="utf-8")
            pub_tmp.write_text(json.dumps(_key_file_fields(sk.public, "public"), indent=2) + "\n", encoding="utf-8")
    except EncmcError as exc:
        raise KeyFileError(*exc.template) from None  # as written: the caller names its parameters
    except OSError as exc:
        raise KeyFileError(f"cannot write key files at {prefix}: {exc.strerror}", "check the folder") from None
    return pub_path, key_path


def reseal_secret_key(path: str | os.PathLike[str], passphrase: Passphrase,
                      old_passphrase: Passphrase = None) -> SecretKey:
    """Rewrite the secret key file ``path`` with the same key, s sealed under ``passphrase`` (None: in the
    clear); ``old_passphrase`` opens it if it is sealed. The file is replaced atomically and keeps mode 0600;
    the key is never changed, so its public file and every archive stay valid. Returns the key."""
    path = Path(path)
    sk = load_secret_key(path, old_passphrase)
    try:
        with atomic_outputs([path], force=True, modes=[0o600]) as (tmp,):
            tmp.write_text(_secret_text(sk, passphrase), encoding="utf-8")
    except EncmcError as exc:
        raise KeyFileError(*exc.template) from None
    except OSError as exc:
        raise KeyFileError(f"cannot write {path}: {exc.strerror}", "check the folder") from None
    return sk


def _elgamal_only(data: dict[str, Any], path: Path) -> None:
    """A lattice key where this ElGamal loader was asked: one line naming the key's scheme."""
    scheme = data.get("scheme", "elgamal")
    if scheme != "elgamal":
        raise KeyFileError(f"{path} is a lattice ({scheme}) key; this takes an ElGamal key",
                           "pass an ElGamal key ('encmc keygen'), or a command that takes lattice keys")


def load_public_key(path: str | os.PathLike[str]) -> PublicKey:
    """Read and validate a public key; a secret key file is accepted too (its public part is used)."""
    path = Path(path)
    data = read_key_json(path)
    _elgamal_only(data, path)
    if data.get("kind") not in ("public", "secret"):
        raise KeyFileError(f"{path}: field 'kind' must be 'public' or 'secret'", "the file is corrupt")
    return public_key_from_fields(data, path)


def load_secret_key(path: str | os.PathLike[str], passphrase: Passphrase = None) -> SecretKey:
    """Read and validate a secret key: a regular file owned by this user with a private mode (checked before it
    is read), its public part as in :func:`load_public_key`, and h = g^s. A sealed s is opened with
    ``passphrase`` (a function that gives it is called only when the file needs one)."""
    path = Path(path)
    if path.suffix == ".pub":
        raise KeyFileError(f"{path} is a public key; this needs the secret key", "pass the .key file")
    data = read_key_json(path, private=True)
    _elgamal_only(data, path)
    if data.get("kind") == "public":
        raise KeyFileError(f"{path} is a public key; this needs the secret key", "pass the .key file")
    if data.get("kind") != "secret":
        raise KeyFileError(f"{path}: field 'kind' must be 'secret'", "the file is corrupt")
    pk = public_key_from_fields(data, path)
    if "s_sealed" in data:
        if passphrase is None:
            raise KeyFileError(f"{path} is protected by a passphrase",
                               "give its «passphrase»")
        phrase = passphrase() if callable(passphrase) else passphrase
        s = mpz(keyseal.unseal(data["s_sealed"], phrase, pk.fingerprint, str(path)))
    else:
        s = hex_field(data, "s", path)
    return SecretKey.from_exponent(pk, s, str(path))
