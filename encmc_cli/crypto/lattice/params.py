"""The lattice scheme's parameter sets, and their check against the Homomorphic Encryption Standard.

A parameter set names the ring degree N, the chain of coefficient-modulus primes (bit sizes; the primes
themselves are recorded in every key, so that a change of the library's prime choice cannot change a key
silently) and the scale 2^scale_bits at which values are encoded. Its security comes from the ring degree and
the total modulus: at most :data:`HES_MAX_LOG_Q` bits for a degree, the Homomorphic Encryption Standard's table
for 128-bit classical security with a ternary secret (Albrecht et al., "Homomorphic Encryption Standard",
2018/2021, Table 1; Microsoft SEAL's ``CoeffModulus::MaxBitCount`` gives the same figures, which a test
checks). A key whose parameters exceed that bound, or whose primes are not what they must be, is refused at
load (:func:`check_primes`).
"""

from __future__ import annotations

from dataclasses import dataclass

import gmpy2

from encmc_cli.errors import KeyFileError

#: Largest total coefficient modulus (bits) for 128-bit classical security, ternary secret, by ring degree N.
HES_MAX_LOG_Q: dict[int, int] = {1024: 27, 2048: 54, 4096: 109, 8192: 218, 16384: 438, 32768: 881}


@dataclass(frozen=True)
class ParameterSet:
    """CKKS parameters: ring degree ``poly_degree`` (N; N/2 slots), the modulus chain's prime sizes
    ``coeff_bits`` (the first prime holds a result's integer part, the last one is the key-switching prime, those
    between are consumed one per product, each about the scale), and the scale 2^``scale_bits``."""

    name: str
    poly_degree: int
    coeff_bits: tuple[int, ...]
    scale_bits: int

    @property
    def slots(self) -> int:
        """Values one ciphertext packs (N/2)."""
        return self.poly_degree // 2

    @property
    def levels(self) -> int:
        """Products (each followed by a rescale) a fresh ciphertext allows: the primes between the first and the
        key-switching one."""
        return len(self.coeff_bits) - 2

    @property
    def log_q(self) -> int:
        """The total coefficient modulus in bits, the figure the standard bounds."""
        return sum(self.coeff_bits)

    @property
    def magnitude_bound(self) -> float:
        """The largest |value| a ciphertext at its last level holds: half the first prime over the scale."""
        return 2.0 ** (self.coeff_bits[0] - self.scale_bits - 1)

    def check(self) -> None:
        """KeyFileError unless the set is within the standard's 128-bit bound and internally consistent."""
        bound = HES_MAX_LOG_Q.get(self.poly_degree)
        if bound is None:
            raise KeyFileError(f"lattice parameters {self.name}: ring degree {self.poly_degree} is not one the "
                               f"Homomorphic Encryption Standard tabulates ({', '.join(map(str, HES_MAX_LOG_Q))})",
                               "make a new key with 'encmc keygen --scheme lattice'")
        if self.log_q > bound:
            raise KeyFileError(f"lattice parameters {self.name}: a {self.log_q}-bit modulus at degree "
                               f"{self.poly_degree} is below 128-bit security (at most {bound} bits by the "
                               "Homomorphic Encryption Standard)", "make a new key with 'encmc keygen --scheme "
                               "lattice'")
        if self.levels < 1 or not all(20 <= b <= 60 for b in self.coeff_bits) or \
                not all(b == self.scale_bits for b in self.coeff_bits[1:-1]) or self.coeff_bits[0] <= self.scale_bits:
            raise KeyFileError(f"lattice parameters {self.name}: the modulus chain {list(self.coeff_bits)} does "
                               f"not fit the scale 2^{self.scale_bits}", "make a new key with 'encmc keygen "
                               "--scheme lattice'")


#: The parameter sets a key can name. ``ckks-8192``: N = 8192 (4096 slots), 200 bits of modulus (the standard
#: allows 218), scale 2^40, two products: one for the controller's Enc(Φ)·Enc(ξ), one for a keyless edit.
PARAMETER_SETS: dict[str, ParameterSet] = {
    "ckks-8192": ParameterSet("ckks-8192", 8192, (60, 40, 40, 60), 40),
}

DEFAULT_SET = "ckks-8192"


def parameter_set(name: str) -> ParameterSet:
    """The set named ``name`` (KeyFileError for one this encmc does not know)."""
    try:
        return PARAMETER_SETS[name]
    except KeyError:
        raise KeyFileError(f"unknown lattice parameter set {name!r} (this encmc knows "
                           f"{', '.join(PARAMETER_SETS)})", "upgrade encmc or make a new key") from None


def check_primes(params: ParameterSet, primes: list[int]) -> None:
    """KeyFileError unless ``primes`` are the chain ``params`` names: one prime of each size, distinct, each
    ≡ 1 (mod 2N) (what the number-theoretic transform of the ring needs)."""
    two_n = 2 * params.poly_degree
    ok = (isinstance(primes, list) and len(primes) == len(params.coeff_bits) and len(set(primes)) == len(primes)
          and all(type(p) is int and p.bit_length() == bits and p % two_n == 1 and gmpy2.is_prime(p, 40)
                  for p, bits in zip(primes, params.coeff_bits)))
    if not ok:
        raise KeyFileError(f"the key's modulus primes are not a {params.name} chain", "the key file is corrupt; "
                           "make a new key with 'encmc keygen --scheme lattice'")
