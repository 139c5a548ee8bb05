"""The lattice scheme's secret key: a 64-byte seed, from which SEAL's key generator (seeded with it) gives the
secret key, the public key and the evaluation keys; decryption, with noise flooding; symmetric encryption.
The plant side's only: the controller side and the memory never load this module (tests/roles/test_roles.py).
"""

from __future__ import annotations

import secrets
from typing import Any

import numpy as np

from encmc_cli.crypto.lattice.ckks import (ROTATIONS, SCHEME, SEED_BYTES, LatticePublicKey, encryption_parameters,
                                           galois_element, primes_for, seal_context, sealapi, to_bytes)
from encmc_cli.crypto.lattice.params import DEFAULT_SET, ParameterSet, check_primes, parameter_set
from encmc_cli.errors import KeyFileError


class LatticeSecretKey:
    """A CKKS secret key (its 64-byte seed) with its public key; ``decrypt`` floods (module docstring)."""

    scheme = SCHEME

    def __init__(self, public: LatticePublicKey, seed: bytes, secret_key: Any) -> None:
        sa = sealapi()
        self.public, self.seed = public, seed
        self._decryptor = sa.Decryptor(public.context, secret_key)
        self._symmetric = sa.Encryptor(public.context, secret_key)

    def __repr__(self) -> str:  # never the seed
        return f"LatticeSecretKey({self.public.params.name}, fingerprint {self.public.fingerprint})"

    def decrypt(self, ct: Any, count: int | None = None, flooding: float = 2.0 ** -30) -> np.ndarray:
        """The first ``count`` slots of Dec(ct) (all by default), each plus Gaussian noise of standard deviation
        ``flooding`` (absolute; 0 for none): what is observable of a decryption carries no usable trace of the
        ciphertext's own noise (module docstring)."""
        sa = sealapi()
        plain = sa.Plaintext()
        self._decryptor.decrypt(ct, plain)
        values = np.asarray(self.public.encoder.decode_double(plain), dtype=float)
        values = values[: count if count is not None else len(values)]
        if flooding > 0:
            values = values + np.random.default_rng(secrets.randbits(128)).normal(0.0, flooding, len(values))
        return values

    def encrypt_symmetric_bytes(self, values: np.ndarray, level: int | None = None) -> bytes:
        """Enc(values) under the secret key, serialized in SEAL's seeded form (half of the polynomials are given
        by a seed): what an archive stores; loaded, it is an ordinary ciphertext."""
        return to_bytes(self._symmetric.encrypt_symmetric(self.public.encode(values, level=level)))

    def encrypt_zero(self, level: int) -> Any:
        """Enc(0) under the secret key at ``level``, at the scale: a step's randomness made ahead (to it the step
        adds its plaintext, which is what :meth:`encrypt_symmetric` does inside SEAL)."""
        sa = sealapi()
        ct = sa.Ciphertext()
        self._symmetric.encrypt_zero_symmetric(self.public.parms_at(level), ct)
        ct.scale = self.public.scale
        return ct

    def encrypt_symmetric(self, values: np.ndarray, level: int | None = None) -> Any:
        """Enc(values) under the secret key at ``level`` (default: the top): the same ciphertext form as
        :meth:`LatticePublicKey.encrypt`; the plant side's own (a step's ξ, an archive's rows)."""
        sa = sealapi()
        ct = sa.Ciphertext()
        self._symmetric.encrypt_symmetric(self.public.encode(values, level=level), ct)
        return ct


def generate(parameters: str = DEFAULT_SET) -> LatticeSecretKey:
    """A new key pair of the named parameter set (:data:`~encmc_cli.crypto.lattice.params.PARAMETER_SETS`)."""
    return from_seed(parameter_set(parameters), secrets.token_bytes(SEED_BYTES))


def from_seed(params: ParameterSet, seed: bytes, primes: list[int] | None = None) -> LatticeSecretKey:
    """The key pair a seed gives: the same secret, public and evaluation keys every time."""
    if type(seed) is not bytes or len(seed) != SEED_BYTES:
        raise KeyFileError(f"a lattice secret key is a {SEED_BYTES}-byte seed", "the key file is corrupt")
    params.check()
    primes = primes_for(params) if primes is None else primes
    check_primes(params, primes)
    sa = sealapi()
    keygen = sa.KeyGenerator(seal_context(encryption_parameters(params, primes, seed)))
    public_key, relin, galois = sa.PublicKey(), sa.RelinKeys(), sa.GaloisKeys()
    keygen.create_public_key(public_key)
    keygen.create_relin_keys(relin)
    keygen.create_galois_keys([galois_element(step, params.poly_degree) for step in ROTATIONS], galois)
    public = LatticePublicKey(params, primes, to_bytes(public_key), to_bytes(relin), to_bytes(galois))
    return LatticeSecretKey(public, seed, keygen.secret_key())
