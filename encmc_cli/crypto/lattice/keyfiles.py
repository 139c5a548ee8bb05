"""Lattice key files: ``PREFIX.key`` (0600) holds the parameters and the 64-byte seed (in hex, or sealed under a
passphrase as ElGamal's s is), ``PREFIX.pub`` the parameters and the public material (encryption key,
relinearization and rotation keys, base64) for the controller side and the memory.

Both are JSON of the same format and version as ElGamal's key files (``encmc-key`` 1), with ``"scheme":
"ckks"``. A secret key file is whole by itself: the seed gives back the public material, whose fingerprint must
be the one the file names (a seed altered or mistyped is refused, not used).
"""

from __future__ import annotations

import base64
import json
import os
from pathlib import Path
from typing import Any

from encmc_cli.crypto import keyseal
from encmc_cli.crypto.keyfiles import Passphrase, key_paths
from encmc_cli.crypto.keyjson import KEY_FORMAT, KEY_VERSION, read_key_json
from encmc_cli.crypto.lattice.ckks import SCHEME, SEED_BYTES, LatticePublicKey
from encmc_cli.crypto.lattice.secret import LatticeSecretKey, from_seed
from encmc_cli.crypto.lattice.publicfile import MATERIAL, checked_fingerprint, header
from encmc_cli.errors import EncmcError, KeyFileError
from encmc_cli.infra.atomic import atomic_outputs

def _fields(pk: LatticePublicKey, kind: str) -> dict[str, Any]:
    return {"format": KEY_FORMAT, "version": KEY_VERSION, "kind": kind, "scheme": SCHEME,
            "parameters": pk.params.name, "primes": [hex(p) for p in pk.primes], "fingerprint": pk.fingerprint}


def _secret_text(sk: LatticeSecretKey, passphrase: Passphrase) -> str:
    fields = _fields(sk.public, "secret")
    if passphrase is None:
        fields["seed"] = sk.seed.hex()
    else:
        phrase = passphrase() if callable(passphrase) else passphrase
        # a leading 1 keeps the seed's leading zero bytes through the integer keyseal seals
        fields["seed_sealed"] = keyseal.seal(int.from_bytes(b"\x01" + sk.seed, "big"), phrase,
                                             sk.public.fingerprint)
    return json.dumps(fields, indent=2) + "\n"


def _public_text(pk: LatticePublicKey) -> str:
    fields = _fields(pk, "public")
    for name in MATERIAL:
        fields[name] = base64.b64encode(pk.material[name]).decode("ascii")
    return json.dumps(fields) + "\n"


def save_lattice_key_pair(sk: LatticeSecretKey, prefix: str | os.PathLike[str], force: bool = False,
                          passphrase: Passphrase = None) -> tuple[Path, Path]:
    """Write ``PREFIX.pub`` (0644) and ``PREFIX.key`` (0600): both or neither, as ElGamal's pair."""
    pub_path, key_path = key_paths(prefix)
    try:
        with atomic_outputs([key_path, pub_path], force=force, modes=[0o600, 0o644]) as (key_tmp, pub_tmp):
            key_tmp.write_text(_secret_text(sk, passphrase), encoding="utf-8")
            pub_tmp.write_text(_public_text(sk.public), encoding="utf-8")
    except EncmcError as exc:
        raise KeyFileError(*exc.template) from None
    except OSError as exc:
        raise KeyFileError(f"cannot write key files at {prefix}: {exc.strerror}", "check the folder") from None
    return pub_path, key_path


def load_lattice_secret_key(path: str | os.PathLike[str], passphrase: Passphrase = None) -> LatticeSecretKey:
    """A lattice secret key (owner and mode checked before it is read, as ElGamal's): the key its seed gives,
    which must have the fingerprint the file names."""
    path = Path(path)
    if path.suffix == ".pub":
        raise KeyFileError(f"{path} is a public key; this needs the secret key", "pass the .key file")
    data = read_key_json(path, private=True)
    params, primes = header(data, path, ("secret",))
    if "seed_sealed" in data:
        if passphrase is None:
            raise KeyFileError(f"{path} is protected by a passphrase", "give its «passphrase»")
        phrase = passphrase() if callable(passphrase) else passphrase
        raw = keyseal.unseal(data["seed_sealed"], phrase, str(data.get("fingerprint")), str(path), "seed_sealed")
        seed = raw.to_bytes((raw.bit_length() + 7) // 8, "big")[1:]
    else:
        try:
            seed = bytes.fromhex(data["seed"])
        except (KeyError, TypeError, ValueError):
            raise KeyFileError(f"{path}: field 'seed' must be {SEED_BYTES} bytes in hex", "the file is corrupt") \
                from None
    if len(seed) != SEED_BYTES:
        raise KeyFileError(f"{path}: field 'seed' must be {SEED_BYTES} bytes in hex", "the file is corrupt")
    sk = from_seed(params, seed, primes)
    checked_fingerprint(sk.public, data, path)
    return sk
