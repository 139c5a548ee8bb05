"""ElGamal public keys: (G, g, h = g^s) and the exponent length of the encryption randomness.

A :class:`PublicKey` can encrypt and nothing more. The controller side and the memory are given public keys (or
nothing at all: ⊗ needs only p), and this module neither defines nor imports anything that holds s, so importing
it cannot bring a secret key within reach (tests/roles/test_roles.py holds that boundary).
"""

from __future__ import annotations

import hashlib
import secrets
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import gmpy2
import numpy as np
from gmpy2 import mpz

from encmc_cli.crypto.groups import Group, group_from_integers
from encmc_cli.errors import EncmcError, KeyFileError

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


#: RFC 7919 appendix A: the recommended exponent length (bits) for each ffdhe group, by modulus size.
_RFC7919_EXPONENTS = ((8192, 400), (6144, 375), (4096, 325), (3072, 275), (2048, 225))
#: NIST SP 800-56A rev. 3, appendix D: the security strength s of each ffdhe safe-prime group; its exponents
#: must have at least 2s bits.
_SP800_56A_STRENGTHS = ((8192, 200), (6144, 176), (4096, 152), (3072, 128), (2048, 112))


def _by_size(table: tuple[tuple[int, int], ...], bits: int) -> int:
    return next((value for size, value in table if bits >= size), 0)


def short_exponent_bits(group: Group) -> int:
    """Exponent length for s and r (short exponents in a safe-prime group; their security rests on DDH with
    short exponents): the larger of RFC 7919 appendix A's recommendation and twice the group's security strength
    (NIST SP 800-56A rev. 3), i.e. 225 bits for ffdhe2048, 275 for ffdhe3072, 325 for ffdhe4096; for a fresh
    prime, the values of the named group of the same size. Between 1024 and 2048 bits: twice the SP 800-57
    security level; below 1024 bits there is no security to speak of and the full length of q is used.
    """
    full = int(group.q.bit_length())
    if group.bits < 1024:
        return full
    wanted = max(_by_size(_RFC7919_EXPONENTS, group.bits), 2 * _by_size(_SP800_56A_STRENGTHS, group.bits),
                 2 * security_level(group.bits))
    return min(full, wanted)


def legacy_exponent_bits(group: Group) -> int:
    """The exponent length encmc 0.1 used (twice the SP 800-57 level: 224 bits for ffdhe2048, 256 above), so
    that key files written then still load; new keys use :func:`short_exponent_bits`."""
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

    @cached_property  # asked for with every encryption: computed once per key
    def randomness_bits(self) -> int:
        """Length of the encryption randomness r: the key's exponent length, but never below what
        :func:`short_exponent_bits` asks for today (a 0.1 key file, or an archive that claims a shorter length,
        does not shorten r)."""
        return max(self.exponent_bits, short_exponent_bits(self.group))

    @cached_property
    def _randomness_limit(self) -> int:
        bits = self.randomness_bits
        return int(self.group.q) if bits >= self.group.q.bit_length() else 1 << bits

    def random_exponent(self) -> mpz:
        """Fresh encryption randomness r, uniform in [1, 2^randomness_bits) (or [1, q) for full-length
        exponents), with no forced bit."""
        return mpz(secrets.randbelow(self._randomness_limit - 1) + 1)

    def random_exponents(self, count: int) -> list[int]:
        """``count`` independent :meth:`random_exponent` values (as ints, for the fixed-base tables)."""
        below, randbelow = self._randomness_limit - 1, secrets.randbelow
        return [randbelow(below) + 1 for _ in range(count)]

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



def hex_field(data: dict[str, Any], name: str, path: Path) -> mpz:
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
    p, q, g, h = (hex_field(data, n, path) for n in ("p", "q", "g", "h"))
    name = data.get("group")
    if not isinstance(name, str):
        raise KeyFileError(f"{path}: field 'group' is missing", "the file is corrupt")
    try:
        group = group_from_integers(name, p, g)
    except EncmcError as exc:  # say which file is wrong
        raise KeyFileError(f"{path}: {exc.template[0]}", exc.template[1]) from None
    if q != group.q:
        raise KeyFileError(f"{path}: q is not (p - 1) / 2", "the file is corrupt")
    if not group.contains(h) or h == 1:
        raise KeyFileError(f"{path}: h is not in the quadratic-residue subgroup", "the file is corrupt")
    exponent_bits = data.get("exponent_bits")
    if isinstance(exponent_bits, np.integer):
        exponent_bits = int(exponent_bits)
    if not isinstance(exponent_bits, int) or isinstance(exponent_bits, bool) or not (
        legacy_exponent_bits(group) <= exponent_bits <= q.bit_length()
    ):
        raise KeyFileError(f"{path}: field 'exponent_bits' is missing or out of range", "the file is corrupt")
    bits = data.get("bits", group.p.bit_length())
    if type(bits) not in (int, np.int64) or int(bits) != group.p.bit_length():
        raise KeyFileError(f"{path}: field 'bits' does not match p", "the file is corrupt")
    pk = PublicKey(group, h, int(exponent_bits))
    if data.get("fingerprint") != pk.fingerprint:
        raise KeyFileError(f"{path}: the fingerprint does not match the key", "the file is corrupt or was edited")
    return pk

