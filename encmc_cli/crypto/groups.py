"""Safe-prime groups: the RFC 7919 named groups and fresh safe primes.

All arithmetic happens in G, the subgroup of quadratic residues modulo a safe prime p = 2q + 1 (order q, prime).
Restricting plaintexts and ciphertexts to G is what makes ElGamal semantically secure here: an element outside G
would leak its Legendre symbol.

Fresh safe primes are searched with a sieve on q and 2q + 1 together (both must be free of small factors), then
confirmed with gmpy2's Miller-Rabin tests; this makes a fresh 1024-bit prime a matter of seconds. No existing
package offers this for the QR-subgroup setting with validation, which is why it is written here.
"""

from __future__ import annotations

import math
import secrets
import threading
from dataclasses import dataclass
from collections import OrderedDict
from functools import cached_property

import gmpy2
import numpy as np
from gmpy2 import mpz

from encmc_cli.crypto.fast.limbs import Field
from encmc_cli.crypto.rfc7919 import NAMED_GROUPS, PRIMES_HEX as _RFC7919_HEX
from encmc_cli.errors import EncmcError, ParameterError


#: Miller-Rabin rounds for accepting a prime we did not take from a standard.
_MR_ROUNDS = 40

#: Primes below this bound are sieved out of q and 2q + 1 before any Miller-Rabin test.
_SIEVE_BOUND = 1 << 16

#: Smallest modulus we generate; below this the plaintext space cannot hold a useful product.
MIN_FRESH_BITS = 64


@dataclass(frozen=True)
class Group:
    """The QR subgroup G of Z_p^* for a safe prime p = 2q + 1, with generator g of G."""

    name: str
    p: mpz
    q: mpz
    g: mpz

    @property
    def bits(self) -> int:
        """Bit length of p (the "key size")."""
        return int(self.p.bit_length())

    @cached_property  # every ⊗ asks for it: the conversion of q costs more than the question
    def log2_q(self) -> float:
        """log2(q): the plaintext space's size in bits, for headroom arithmetic (exact for big q, unlike float)."""
        return math.log2(int(self.q))

    @cached_property
    def half(self) -> mpz:
        """q // 2: encodings must stay below it in magnitude."""
        return self.q // 2

    @cached_property
    def field(self) -> Field:
        """Arithmetic mod p on fixed-width limb buffers (the representation of every ciphertext array)."""
        return Field(self.p, self.q)

    def contains(self, x: int) -> bool:
        """Membership in G: 0 < x < p and Legendre symbol (x/p) = 1 (a Jacobi symbol, not an exponentiation)."""
        return 0 < x < self.p and gmpy2.jacobi(x, self.p) == 1


def _named_prime(name: str) -> mpz:
    return mpz("".join(_RFC7919_HEX[name]), 16)


def named_group(name: str) -> Group:
    """The RFC 7919 group ``name`` (ffdhe2048, ffdhe3072, ffdhe4096) with g = 2.

    These primes are = 7 (mod 8), so 2 is a quadratic residue and generates G (q is prime).
    """
    if name not in _RFC7919_HEX:
        raise ParameterError(f"unknown group '{name}'", f"use one of {', '.join(NAMED_GROUPS)} or 'fresh'")
    p = _named_prime(name)
    return Group(name=name, p=p, q=(p - 1) // 2, g=mpz(2))


def _small_primes(bound: int) -> np.ndarray:
    sieve = np.ones(bound, dtype=bool)
    sieve[:2] = False
    for i in range(2, int(bound**0.5) + 1):
        if sieve[i]:
            sieve[i * i :: i] = False
    return np.flatnonzero(sieve)[1:]  # odd primes only: q is odd by construction


_SMALL_PRIMES = _small_primes(_SIEVE_BOUND)


def _sieve_window(q0: int, width: int) -> np.ndarray:
    """Offsets i in [0, width) for which neither q0 + 2i nor 2(q0 + 2i) + 1 has an odd prime factor < bound.

    q0 + 2i = 0 (mod r)  <=>  i = -q0 / 2 (mod r);  2(q0 + 2i) + 1 = 0 (mod r)  <=>  i = -(2 q0 + 1) / 4 (mod r).
    """
    alive = np.ones(width, dtype=bool)
    for r in _SMALL_PRIMES.tolist():
        q_mod = q0 % r
        inv2 = (r + 1) // 2
        inv4 = inv2 * inv2 % r
        alive[(-q_mod * inv2) % r :: r] = False
        alive[(-(2 * q_mod + 1) * inv4) % r :: r] = False
    return np.flatnonzero(alive)


def fresh_group(bits: int) -> Group:
    """A new safe prime p of exactly ``bits`` bits and its QR subgroup, generator g = 4 (a square, != 1)."""
    if bits < MIN_FRESH_BITS:
        raise ParameterError(f"a fresh group needs at least {MIN_FRESH_BITS} bits, got {bits}", "use «bits» 64 or more")
    width = 1 << 16
    while True:
        # q has bits-1 bits with its top bit set, so p = 2q + 1 has exactly `bits` bits; q odd.
        q0 = secrets.randbits(bits - 1) | (1 << (bits - 2)) | 1
        for i in _sieve_window(q0, width).tolist():
            q = mpz(q0 + 2 * i)
            if q.bit_length() != bits - 1:
                break
            p = 2 * q + 1
            # One cheap round on each first; the expensive confirmation only on the rare survivor.
            if gmpy2.is_prime(q, 1) and gmpy2.is_prime(p, 1):
                if gmpy2.is_prime(q, _MR_ROUNDS) and gmpy2.is_prime(p, _MR_ROUNDS):
                    return Group(name="fresh", p=p, q=q, g=mpz(4))


#: The largest fresh group this process tests by Miller-Rabin wherever a key comes from (a key file, an archive,
#: a peer): the largest key encmc makes; a service lowers it to its --max-fresh-bits (:func:`limit_fresh_bits`),
#: so that a hand-placed or fetched archive cannot cost it more than a peer's message may.
_fresh_limit = [16384]


def limit_fresh_bits(bits: int) -> None:
    """Test fresh groups of at most ``bits`` bits in this process from now on (a larger p is refused untested)."""
    _fresh_limit[0] = int(bits)


#: Verdicts on fresh primes, newest last: p -> why it is not a safe prime of at least MIN_FRESH_BITS bits (None:
#: it is one). A key is tested once per process however often it is opened or sent (Miller-Rabin on a large p
#: takes a long time); a service's worker process tests a peer's and the service keeps its verdict here
#: (encmc_cli.net.verifier). Bounded, oldest out first, so that a peer's stream of primes cannot fill memory.
_verdicts: OrderedDict[mpz, str | None] = OrderedDict()
_VERDICTS = 256
#: Only verdicts on primes larger than this are kept: a smaller one is tested in well under a millisecond, and
#: a stream of them (a peer's keys) must not push the large ones out.
CACHED_ABOVE_BITS = 256
_verdicts_lock = threading.Lock()  # a service's upload and scaling threads open keys too


def fresh_prime_problem(p: mpz) -> str | None:
    """Why ``p`` is not a safe prime of at least MIN_FRESH_BITS bits, or None (tested now, not cached)."""
    if p.bit_length() < MIN_FRESH_BITS or not gmpy2.is_prime(p, _MR_ROUNDS):
        return "p is not a prime of at least 64 bits"
    if not gmpy2.is_prime((p - 1) // 2, _MR_ROUNDS):
        return "p is not a safe prime ((p-1)/2 is not prime)"
    return None


def knows_fresh_prime(p: mpz) -> bool:
    """Whether this process has a verdict on ``p`` already."""
    with _verdicts_lock:
        return p in _verdicts


def remember_fresh_prime(p: mpz, problem: str | None) -> None:
    """Keep the verdict ``problem`` (of :func:`fresh_prime_problem`) on ``p`` (if p is large enough to keep)."""
    if p.bit_length() <= CACHED_ABOVE_BITS:
        return
    with _verdicts_lock:
        _verdicts[p] = problem
        _verdicts.move_to_end(p)
        while len(_verdicts) > _VERDICTS:
            _verdicts.popitem(last=False)


def _fresh_prime_verdict(p: mpz) -> str | None:
    with _verdicts_lock:
        if p in _verdicts:
            _verdicts.move_to_end(p)
            return _verdicts[p]
    problem = fresh_prime_problem(p)
    remember_fresh_prime(p, problem)
    return problem


def group_from_integers(name: str, p: int, g: int) -> Group:
    """Validate (name, p, g) as they come from a file: p a safe prime (by table for named groups), g in G."""
    p = mpz(p)
    if name in _RFC7919_HEX:
        if p != _named_prime(name):
            raise EncmcError(f"p is not the prime of group {name}", "the file was altered or names the wrong group")
    elif name == "fresh":
        if p.bit_length() > _fresh_limit[0]:  # before any test: Miller-Rabin on a huge p takes minutes
            raise EncmcError(f"p is a fresh group of {p.bit_length()} bits, more than this process verifies "
                             f"({_fresh_limit[0]})", "use a named group (encmc keygen --bits 2048 or more)")
        problem = _fresh_prime_verdict(p)
        if problem is not None:
            raise EncmcError(problem, "regenerate the key with 'encmc keygen'")
    else:
        raise EncmcError(f"unknown group '{name}'", f"expected one of {', '.join(NAMED_GROUPS)} or 'fresh'")
    group = Group(name=name, p=p, q=(p - 1) // 2, g=mpz(g))
    if not group.contains(group.g) or group.g == 1:
        raise EncmcError("g is not a generator of the quadratic-residue subgroup", "the file is corrupt")
    return group
