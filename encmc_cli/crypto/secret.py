"""The secret key: the exponent s, and every operation that uses it (Dec, Dec+, the inverse powers c1^-s).

It is the one place where arithmetic with s happens. The plant side (:mod:`encmc_cli.roles.plant`), the key
files (:mod:`encmc_cli.crypto.keyfiles`) and what runs the plant side (the loops, the API, the command line)
import it; the controller side and the memory never do (tests/roles/test_roles.py walks sys.modules after
importing them).
"""

from __future__ import annotations

import math
import secrets
from dataclasses import dataclass, field

import gmpy2
import numpy as np
from gmpy2 import mpz

from encmc_cli.crypto.elgamal import CipherArray, check_ciphertexts
from encmc_cli.crypto.encoding import RowSums, decode
from encmc_cli.crypto.fast.tables import batch_invert
from encmc_cli.crypto.groups import fresh_group, named_group
from encmc_cli.crypto.public import PublicKey, short_exponent_bits
from encmc_cli.errors import CiphertextError, KeyFileError, ParameterError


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

    @classmethod
    def from_exponent(cls, public: PublicKey, s: mpz, source: str) -> SecretKey:
        """The key (public, s) after checking s: in range for the key's exponent length, and h = g^s;
        ``source`` names where s came from in the one-line error."""
        if not (1 < s < public.group.q) or s.bit_length() > public.exponent_bits:
            raise KeyFileError(f"{source}: s is out of range", "the file is corrupt")
        if gmpy2.powmod(public.group.g, s, public.group.p) != public.h:
            raise KeyFileError(f"{source}: s does not match h (h != g^s)", "the file is corrupt or mixes two keys")
        return cls(public, s)

    def decrypt_elements(self, c1: list[mpz], c2: list[mpz]) -> list[mpz]:
        """Dec(c1, c2) = c2 · c1^(-s) mod p for each pair; returns group elements (not yet decoded)."""
        p, s = self.public.group.p, self.s
        powmod, invert = gmpy2.powmod, gmpy2.invert
        # c1^(-s) = (c1^s)^(-1): with a short s this costs far less than c1^(q - s).
        return [b * invert(powmod(a, s, p), p) % p for a, b in zip(c1, c2)]

    def inverse_powers(self, c1: list[mpz]) -> list[mpz]:
        """c1^(-s) mod p for each c1, with one modular inversion for all (Montgomery's trick): the hints with
        which Dec(c1, c2) = c2 · c1^(-s) is one multiplication later (the plant side prepares them ahead)."""
        p, s, powmod = self.public.group.p, self.s, gmpy2.powmod
        return batch_invert([powmod(c, s, p) for c in c1], p)


def generate(bits: int, group_name: str | None = None, short_exponents: bool = True) -> SecretKey:
    """Gen(λ): a key pair over ``group_name`` (default: named group for >= 2048 bits, fresh below)."""
    if group_name is None:
        group_name = f"ffdhe{bits}" if bits in (2048, 3072, 4096) else "fresh"
    group = fresh_group(bits) if group_name == "fresh" else named_group(group_name)
    if group.bits != bits:
        raise ParameterError(f"group {group_name} has {group.bits} bits, not {bits}", "drop «bits» or «group»")
    exponent_bits = short_exponent_bits(group) if short_exponents else int(group.q.bit_length())
    while True:
        s = mpz(secrets.randbits(exponent_bits))
        if 1 < s < group.q:
            break
    h = gmpy2.powmod(group.g, s, group.p)
    return SecretKey(PublicKey(group, h, exponent_bits), s)


def require_secret(sk: object) -> SecretKey:
    if not isinstance(sk, SecretKey):
        raise TypeError("decryption needs a SecretKey; a public key cannot decrypt")
    return sk


def _elements(sk: SecretKey, ct: CipherArray) -> list:
    """Dec of every element of ``ct`` (not yet decoded), after checking the key fits and that every ciphertext
    is one of G: a non-member is never raised to s (its Dec would depend on s's parity)."""
    key = require_secret(sk)
    if ct.group.p != key.public.group.p:
        raise CiphertextError("the ciphertexts belong to another key's group", "use the matching secret key")
    check_ciphertexts(key.public.group, ct.c1, ct.c2)
    return key.decrypt_elements(ct.c1, ct.c2)


def decrypt(sk: SecretKey, ct: CipherArray) -> np.ndarray:
    """Dec then decode (eq. (2)), each element with its own gain; returns floats of ``ct.shape``."""
    return decode(_elements(sk, ct), ct.gain, sk.public.group, ct.shape, ct.magnitude_bits)


def dec_plus(sk: SecretKey, products: CipherArray) -> np.ndarray:
    """Dec+ = f+ ∘ Dec (the paper's eq. (10)): decrypt every product, decode it with its own gain and sum each
    row (the last axis). For Enc(Φ) ⊗ Enc(ξ) this is Φ ξ, whatever gains the columns of ξ carry."""
    if not products.shape:
        raise ValueError("Dec+ sums rows: give it an array of at least one dimension")
    *lead, n = products.shape
    rows = np.repeat(np.arange(math.prod(lead)), n)
    psi = RowSums(rows, math.prod(lead))(_elements(sk, products), products.gain, products.group)
    return psi.reshape(lead)
