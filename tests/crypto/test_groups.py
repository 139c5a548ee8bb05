"""The safe-prime groups: RFC 7919 constants re-derived from their formula, and fresh safe primes."""

from __future__ import annotations

import gmpy2
import pytest
from gmpy2 import mpz

from encmc_cli.crypto.groups import NAMED_GROUPS, fresh_group, group_from_integers, named_group
from encmc_cli.errors import EncmcError

# RFC 7919 section 5.1 / appendix A: p = 2^b - 2^(b-64) + (floor(2^(b-130) e) + X) 2^64 - 1.
RFC7919_X = {"ffdhe2048": 560316, "ffdhe3072": 2625351, "ffdhe4096": 5736041}


@pytest.mark.parametrize("name", NAMED_GROUPS)
def test_named_group_matches_rfc7919_formula_and_is_safe(name: str) -> None:
    group = named_group(name)
    b = int(name.removeprefix("ffdhe"))
    with gmpy2.context(precision=b + 256):
        floor_e = int(gmpy2.floor(gmpy2.mpfr(2) ** (b - 130) * gmpy2.exp(1)))
    assert group.p == 2**b - 2 ** (b - 64) + (floor_e + RFC7919_X[name]) * 2**64 - 1
    assert group.bits == b
    assert group.q == (group.p - 1) // 2
    assert gmpy2.is_prime(group.p, 25) and gmpy2.is_prime(group.q, 25)
    assert group.p % 8 == 7 and group.contains(group.g) and group.g == 2
    assert gmpy2.powmod(group.g, group.q, group.p) == 1  # order q: g generates G


@pytest.mark.parametrize("bits", [64, 65, 100, 128, 255, 512])
def test_fresh_group_is_a_safe_prime_of_exact_size(bits: int) -> None:
    group = fresh_group(bits)
    assert group.p.bit_length() == bits
    assert gmpy2.is_prime(group.p, 30) and gmpy2.is_prime(group.q, 30)
    assert group.contains(group.g) and group.g != 1
    assert gmpy2.powmod(group.g, group.q, group.p) == 1


def test_fresh_groups_differ() -> None:
    assert fresh_group(128).p != fresh_group(128).p


def test_fresh_group_refuses_tiny_sizes() -> None:
    with pytest.raises(EncmcError, match="at least 64 bits"):
        fresh_group(32)


def test_membership_rejects_non_residues_and_range() -> None:
    group = named_group("ffdhe2048")
    assert not group.contains(0) and not group.contains(group.p) and not group.contains(group.p + 4)
    assert not group.contains(group.p - 1)  # -1 is a non-residue for p = 3 (mod 4)
    assert group.contains(4) and group.contains(mpz(9))


def test_group_from_integers_validates() -> None:
    good = fresh_group(128)
    assert group_from_integers("fresh", good.p, good.g).p == good.p
    with pytest.raises(EncmcError, match="not a prime"):  # (p + 2 is itself prime now and then: a twin)
        group_from_integers("fresh", good.p * 3, good.g)
    non_safe = mpz(2**127 - 1)  # a Mersenne prime, (p-1)/2 is not prime
    with pytest.raises(EncmcError, match="safe prime"):
        group_from_integers("fresh", non_safe, 4)
    with pytest.raises(EncmcError, match="generator"):
        group_from_integers("fresh", good.p, good.p - 1)
    named = named_group("ffdhe2048")
    with pytest.raises(EncmcError, match="not the prime of group"):
        group_from_integers("ffdhe2048", named.p - 2, 2)
    with pytest.raises(EncmcError, match="unknown group"):
        group_from_integers("ffdhe9999", named.p, 2)
