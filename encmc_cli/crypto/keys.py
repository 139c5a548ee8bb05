"""ElGamal key pairs and their files.

A :class:`PublicKey` can encrypt and nothing more; only a :class:`SecretKey` can decrypt. The controller and
memory sides of encmc are given public keys (or nothing at all: ⊗ needs only p), so they cannot reach s.

Key files are JSON (format ``encmc-key``, version 1); integers are hex strings "0x...". The secret file is
written with mode 0600 and never contains anything the public file lacks except ``s``.
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
import stat
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gmpy2
import numpy as np
from gmpy2 import mpz

from encmc_cli.atomic import atomic_output, check_writable
from encmc_cli.crypto import keyseal
from encmc_cli.crypto.groups import Group, fresh_group, group_from_integers, named_group
from encmc_cli.errors import EncmcError, KeyFileError

KEY_FORMAT = "encmc-key"
KEY_VERSION = 1
#: Below this modulus size a key is for reproducing the paper only (NIST SP 800-57: 2048 bits = 112-bit security).
SECURE_BITS = 2048

#: NIST SP 800-57 part 1, table 2: finite-field modulus size -> security level in bits.
_SECURITY_LEVELS = ((15360, 256), (7680, 192), (3072, 128), (2048, 112), (1024, 80))


def security_level(bits: int) -> int:
    """Security level (bits) of a safe-prime group of modulus size ``bits``; 0 below 1024 bits."""
    for size, level in _SECURITY_LEVELS:
        if bits >= size:
            return level
    return 0


def short_exponent_bits(group: Group) -> int:
    """Exponent length for s and r: twice the security level (NIST SP 800-56A rev. 3, safe-prime groups).

    Below 1024 bits there is no security level to speak of and the full length of q is used.
    """
    level = security_level(group.bits)
    full = int(group.q.bit_length())
    return min(full, 2 * level) if level else full


@dataclass(frozen=True)
class PublicKey:
    """(G, g, h = g^s) and the exponent length used for the encryption randomness r."""

    group: Group
    h: mpz
    exponent_bits: int

    @property
    def fingerprint(self) -> str:
        """SHA-256 over the canonical encoding of (p, g, h), hex: what archives and secret keys are matched by."""
        digest = hashlib.sha256(b"encmc-public-key-v1")
        for x in (self.group.p, self.group.g, self.h):
            raw = int(x).to_bytes((int(x).bit_length() + 7) // 8, "big")
            digest.update(len(raw).to_bytes(4, "big") + raw)
        return digest.hexdigest()

    def random_exponent(self) -> mpz:
        """Fresh encryption randomness r in [1, 2^exponent_bits) (or [1, q) for full-length exponents)."""
        if self.exponent_bits >= self.group.q.bit_length():
            return mpz(secrets.randbelow(int(self.group.q) - 1) + 1)
        return mpz(secrets.randbits(self.exponent_bits) | 1)

    def encrypt_elements(self, elements: list[mpz]) -> tuple[list[mpz], list[mpz]]:
        """Enc(m; r) = (g^r, m h^r) for each element m of G, each with fresh randomness r."""
        p, g, h = self.group.p, self.group.g, self.h
        powmod = gmpy2.powmod
        c1: list[mpz] = []
        c2: list[mpz] = []
        for m in elements:
            r = self.random_exponent()
            c1.append(powmod(g, r, p))
            c2.append(m * powmod(h, r, p) % p)
        return c1, c2


@dataclass(frozen=True)
class SecretKey:
    """The secret exponent s with its public key. Only this type has :meth:`decrypt_elements`."""

    public: PublicKey
    s: mpz = field(repr=False)

    def __repr__(self) -> str:  # never print s, not even by accident in a log
        return f"SecretKey(fingerprint={self.public.fingerprint[:16]}…)"

    def _repr_pretty_(self, printer: object, cycle: bool) -> None:
        """IPython's and hypothesis's pretty printers walk a dataclass's fields unless told otherwise."""
        printer.text(repr(self))

    def decrypt_elements(self, c1: list[mpz], c2: list[mpz]) -> list[mpz]:
        """Dec(c1, c2) = c2 · c1^(-s) mod p for each pair; returns group elements (not yet decoded)."""
        p, s = self.public.group.p, self.s
        powmod, invert = gmpy2.powmod, gmpy2.invert
        # c1^(-s) = (c1^s)^(-1): with a short s this costs far less than c1^(q - s).
        return [b * invert(powmod(a, s, p), p) % p for a, b in zip(c1, c2)]


def generate(bits: int, group_name: str | None = None, short_exponents: bool = True) -> SecretKey:
    """Gen(λ): a key pair over ``group_name`` (default: named group for >= 2048 bits, fresh below)."""
    if group_name is None:
        group_name = f"ffdhe{bits}" if bits in (2048, 3072, 4096) else "fresh"
    group = fresh_group(bits) if group_name == "fresh" else named_group(group_name)
    if group.bits != bits:
        raise KeyFileError(f"group {group_name} has {group.bits} bits, not {bits}", "drop --bits or --group")
    exponent_bits = short_exponent_bits(group) if short_exponents else int(group.q.bit_length())
    while True:
        s = mpz(secrets.randbits(exponent_bits))
        if 1 < s < group.q:
            break
    h = gmpy2.powmod(group.g, s, group.p)
    return SecretKey(PublicKey(group, h, exponent_bits), s)


# ---------------------------------------------------------------------------------------------- key files


def key_paths(prefix: str | os.PathLike[str]) -> tuple[Path, Path]:
    """``PREFIX.pub`` and ``PREFIX.key``; a prefix given with either suffix is accepted."""
    prefix = Path(prefix)
    if prefix.suffix in (".pub", ".key"):
        prefix = prefix.with_suffix("")
    return prefix.with_name(prefix.name + ".pub"), prefix.with_name(prefix.name + ".key")


def resolve_key_file(path: str | os.PathLike[str], suffix: str) -> Path:
    """A key file as the user named it: the path itself if it exists, else ``PATH + suffix`` (a PREFIX)."""
    path = Path(path)
    with_suffix = path.with_name(path.name + suffix)
    return with_suffix if not path.exists() and with_suffix.exists() else path


def public_fields(pk: PublicKey) -> dict[str, Any]:
    """The public key as the fields :func:`public_key_from_fields` reads (integers as hex strings)."""
    g = pk.group
    return {
        "group": g.name,
        "bits": g.bits,
        "p": hex(g.p),
        "q": hex(g.q),
        "g": hex(g.g),
        "h": hex(pk.h),
        "exponent_bits": pk.exponent_bits,
        "fingerprint": pk.fingerprint,
    }


def _key_file_fields(pk: PublicKey, kind: str) -> dict[str, Any]:
    return {"format": KEY_FORMAT, "version": KEY_VERSION, "kind": kind, **public_fields(pk)}


def _write_text(path: Path, text: str, mode: int, force: bool) -> None:
    with atomic_output(path, force=force, mode=mode) as tmp:
        tmp.write_text(text, encoding="utf-8")


def save_key_pair(sk: SecretKey, prefix: str | os.PathLike[str], force: bool = False,
                  passphrase: bytes | None = None) -> tuple[Path, Path]:
    """Write ``PREFIX.pub`` (0644) and ``PREFIX.key`` (0600, s sealed under ``passphrase`` if one is given).
    Refuses to overwrite unless ``force``."""
    pub_path, key_path = key_paths(prefix)
    for path in (pub_path, key_path):  # both checked before either is written
        try:
            check_writable(path, force)
        except EncmcError as exc:
            raise KeyFileError(exc.what, exc.fix) from None
    secret_fields = _key_file_fields(sk.public, "secret")
    if passphrase is None:
        secret_fields["s"] = hex(sk.s)
    else:
        secret_fields["s_sealed"] = keyseal.seal(int(sk.s), passphrase, sk.public.fingerprint)
    try:
        _write_text(key_path, json.dumps(secret_fields, indent=2) + "\n", 0o600, force)
        _write_text(pub_path, json.dumps(_key_file_fields(sk.public, "public"), indent=2) + "\n", 0o644, force)
    except OSError as exc:
        raise KeyFileError(f"cannot write key files at {prefix}: {exc.strerror}", "check the folder") from None
    return pub_path, key_path


def _read_json(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise KeyFileError(f"key file {path} does not exist", "check the path or run 'encmc keygen'") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise KeyFileError(f"cannot read key file {path}: {exc}", "check the path and its permissions") from None
    try:
        data = json.loads(text)
    except (json.JSONDecodeError, RecursionError):
        raise KeyFileError(f"{path} is not a JSON key file", "pass a file written by 'encmc keygen'") from None
    if not isinstance(data, dict) or data.get("format") != KEY_FORMAT:
        raise KeyFileError(f"{path} is not an encmc key file", "pass a file written by 'encmc keygen'")
    if data.get("version") != KEY_VERSION:
        raise KeyFileError(
            f"{path} has key format version {data.get('version')!r}; this encmc reads version {KEY_VERSION}",
            "upgrade encmc or regenerate the key",
        )
    return data


def _hex_field(data: dict[str, Any], name: str, path: Path) -> mpz:
    value = data.get(name)
    if not isinstance(value, str) or not value.startswith("0x"):
        raise KeyFileError(f"{path}: field '{name}' is missing or not a hex string \"0x...\"", "the file is corrupt")
    try:
        return mpz(value[2:], 16)
    except ValueError:
        raise KeyFileError(f"{path}: field '{name}' is not valid hex", "the file is corrupt") from None


def public_key_from_fields(data: dict[str, Any], path: Path | str) -> PublicKey:
    """Validate and build a public key from its fields (p, q, g, h as \"0x...\", group, exponent_bits,
    fingerprint), as found in a key file or an archive; ``path`` names the source in error messages."""
    p, q, g, h = (_hex_field(data, n, path) for n in ("p", "q", "g", "h"))
    name = data.get("group")
    if not isinstance(name, str):
        raise KeyFileError(f"{path}: field 'group' is missing", "the file is corrupt")
    try:
        group = group_from_integers(name, p, g)
    except EncmcError as exc:  # say which file is wrong
        raise KeyFileError(f"{path}: {exc.what}", exc.fix) from None
    if q != group.q:
        raise KeyFileError(f"{path}: q is not (p - 1) / 2", "the file is corrupt")
    if not group.contains(h) or h == 1:
        raise KeyFileError(f"{path}: h is not in the quadratic-residue subgroup", "the file is corrupt")
    exponent_bits = data.get("exponent_bits")
    if isinstance(exponent_bits, np.integer):
        exponent_bits = int(exponent_bits)
    if not isinstance(exponent_bits, int) or isinstance(exponent_bits, bool) or not (
        short_exponent_bits(group) <= exponent_bits <= q.bit_length()
    ):
        raise KeyFileError(f"{path}: field 'exponent_bits' is missing or out of range", "the file is corrupt")
    pk = PublicKey(group, h, int(exponent_bits))
    if data.get("fingerprint") != pk.fingerprint:
        raise KeyFileError(f"{path}: the fingerprint does not match the key", "the file is corrupt or was edited")
    return pk


def load_public_key(path: str | os.PathLike[str]) -> PublicKey:
    """Read and validate a public key; a secret key file is accepted too (its public part is used)."""
    path = Path(path)
    data = _read_json(path)
    if data.get("kind") not in ("public", "secret"):
        raise KeyFileError(f"{path}: field 'kind' must be 'public' or 'secret'", "the file is corrupt")
    return public_key_from_fields(data, path)


def _check_private(path: Path) -> None:
    """Refuse a secret key file that others can read, as ssh does."""
    try:
        mode = path.stat().st_mode
    except FileNotFoundError:
        raise KeyFileError(f"key file {path} does not exist", "check the path or run 'encmc keygen'") from None
    except OSError as exc:
        raise KeyFileError(f"cannot read key file {path}: {exc.strerror}", "check the path") from None
    if not stat.S_ISREG(mode):
        raise KeyFileError(f"cannot read key file {path}: not a regular file", "pass the .key file")
    if mode & 0o077:
        raise KeyFileError(f"{path} is readable by others (mode {stat.S_IMODE(mode):04o}): a secret key must be "
                           "private", f"run: chmod 600 {path}")


def load_secret_key(path: str | os.PathLike[str],
                    passphrase: Callable[[], bytes] | None = None) -> SecretKey:
    """Read and validate a secret key: private file mode, its public part as in :func:`load_public_key`, and
    h = g^s. A sealed s is opened with ``passphrase()``, called only when the file needs one."""
    path = Path(path)
    data = _read_json(path)
    if data.get("kind") == "public":
        raise KeyFileError(f"{path} is a public key; this needs the secret key", "pass the .key file")
    _check_private(path)
    if data.get("kind") != "secret":
        raise KeyFileError(f"{path}: field 'kind' must be 'secret'", "the file is corrupt")
    pk = public_key_from_fields(data, path)
    if "s_sealed" in data:
        if passphrase is None:
            raise KeyFileError(f"{path} is protected by a passphrase",
                               "give --passphrase-file FILE, set ENCMC_PASSPHRASE_FILE, or run in a terminal")
        s = mpz(keyseal.unseal(data["s_sealed"], passphrase(), pk.fingerprint, str(path)))
    else:
        s = _hex_field(data, "s", path)
    if not (1 < s < pk.group.q) or s.bit_length() > pk.exponent_bits:
        raise KeyFileError(f"{path}: s is out of range", "the file is corrupt")
    if gmpy2.powmod(pk.group.g, s, pk.group.p) != pk.h:
        raise KeyFileError(f"{path}: s does not match h (h != g^s)", "the file is corrupt or mixes two keys")
    return SecretKey(pk, s)
