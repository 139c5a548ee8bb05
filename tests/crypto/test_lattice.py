"""The lattice scheme (CKKS over SEAL): parameters against the Homomorphic Encryption Standard, keys from a seed,
packed encryption and the evaluations against NumPy, flooding, and the key files' refusals."""

from __future__ import annotations

import base64
import json
import os
import stat
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from encmc_cli.crypto import keyfiles
from encmc_cli.crypto.lattice import ckks
from encmc_cli.crypto.lattice.keyfiles import load_lattice_secret_key, save_lattice_key_pair
from encmc_cli.crypto.lattice.publicfile import key_scheme, load_lattice_public_key
from encmc_cli.crypto.lattice.params import HES_MAX_LOG_Q, PARAMETER_SETS, check_primes, parameter_set
from encmc_cli.crypto.lattice.secret import from_seed, generate
from encmc_cli.errors import CiphertextError, KeyFileError

#: After one product at scale 2^40 the error is a few parts in 10^7 of the operands' size (measured: 1.2e-7).
TOL = 1e-5


@pytest.fixture(scope="module")
def sk():
    return generate()


def test_the_standards_table_is_seals_own_and_every_set_is_within_it() -> None:
    """The 128-bit bounds are the Homomorphic Encryption Standard's (SEAL's MaxBitCount gives the same); every
    parameter set is within its degree's bound, and one bit more is refused."""
    sa = ckks.sealapi()
    for degree, bits in HES_MAX_LOG_Q.items():
        assert sa.CoeffModulus.MaxBitCount(degree, sa.SEC_LEVEL_TYPE.TC128) == bits
    for params in PARAMETER_SETS.values():
        params.check()
        assert params.log_q <= HES_MAX_LOG_Q[params.poly_degree]
    wide = replace(PARAMETER_SETS["ckks-8192"], coeff_bits=(60, 40, 40, 40, 40))  # 220 bits > 218
    with pytest.raises(KeyFileError, match="below 128-bit security"):
        wide.check()
    with pytest.raises(KeyFileError, match="ring degree 3000"):
        replace(wide, poly_degree=3000).check()


def test_a_keys_primes_must_be_the_chain_it_names(sk) -> None:
    params, primes = sk.public.params, sk.public.primes
    check_primes(params, primes)
    for bad in (primes[:-1], [primes[0] + 2 * params.poly_degree, *primes[1:]], [primes[1], *primes[1:]],
                [primes[0] + 2, *primes[1:]]):
        with pytest.raises(KeyFileError, match="not a ckks-8192 chain"):
            check_primes(params, bad)


def test_a_seed_gives_the_same_key_and_another_seed_another(sk) -> None:
    again = from_seed(sk.public.params, sk.seed)
    assert again.public.fingerprint == sk.public.fingerprint
    assert again.public.material == sk.public.material
    other = from_seed(sk.public.params, bytes(64))
    assert other.public.fingerprint != sk.public.fingerprint
    ct = other.public.encrypt([1.0, 2.0])
    assert np.allclose(other.decrypt(ct, 2), [1.0, 2.0], atol=TOL)
    assert not np.allclose(sk.decrypt(ct, 2), [1.0, 2.0], atol=1.0)  # another key's ciphertext is noise here
    with pytest.raises(KeyFileError, match="64-byte seed"):
        from_seed(sk.public.params, bytes(63))


values = st.lists(st.floats(-1000, 1000, allow_nan=False), min_size=1, max_size=32)


@settings(max_examples=20, deadline=None)
@given(x=values, y=values)
def test_evaluations_match_numpy(sk, x: list[float], y: list[float]) -> None:
    """Enc and Dec, the sum, the product of ciphertexts, the product with public weights, rotations and block
    sums decrypt to NumPy's result within the stated error (relative to the operands' size)."""
    pk = sk.public
    n = min(len(x), len(y))
    a, b = np.array(x[:n]), np.array(y[:n])
    ea, eb = pk.encrypt(a), pk.encrypt(b)
    size = 1 + float(np.max(np.abs(np.concatenate([a, b]))))
    assert np.allclose(sk.decrypt(ea, n), a, atol=TOL * size)
    assert np.allclose(sk.decrypt(pk.add(ea, eb), n), a + b, atol=TOL * size)
    assert np.allclose(sk.decrypt(pk.multiply(ea, eb), n), a * b, atol=TOL * size ** 2)
    assert np.allclose(sk.decrypt(pk.multiply_plain(ea, b), n), a * b, atol=TOL * size ** 2)
    padded = np.zeros(pk.slots)
    padded[:n] = a
    for step in (1, 3, -1, -5):
        assert np.allclose(sk.decrypt(pk.rotate(ea, step), 40), np.roll(padded, -step)[:40], atol=TOL * size)
    sums = sk.decrypt(pk.block_sums(ea, 8), 32)
    assert np.allclose(sums[::8], padded[:32].reshape(4, 8).sum(axis=1), atol=TOL * size * 8)
    # a product's sum with a fresh ciphertext: levels and scales aligned
    assert np.allclose(sk.decrypt(pk.add(pk.multiply(ea, eb), ea), n), a * b + a, atol=TOL * size ** 2)


def test_levels_run_out_and_then_a_product_is_refused(sk) -> None:
    pk = sk.public
    ct = pk.encrypt([2.0])
    assert pk.level(ct) == pk.params.levels == 2
    once = pk.multiply(ct, ct)
    twice = pk.multiply_plain(once, [0.5])
    assert pk.level(twice) == 0 and abs(sk.decrypt(twice, 1)[0] - 2.0) < TOL
    with pytest.raises(CiphertextError, match="no product left"):
        pk.multiply(twice, ct)
    with pytest.raises(CiphertextError, match="no product left"):
        pk.multiply_plain(twice, [1.0])


def test_values_beyond_the_bound_or_the_slots_are_refused(sk) -> None:
    pk = sk.public
    with pytest.raises(ValueError, match="does not fit the scheme's bound"):
        pk.encrypt([pk.params.magnitude_bound])
    with pytest.raises(ValueError, match="slots"):
        pk.encrypt(np.zeros(pk.slots + 1))
    with pytest.raises(ValueError, match="not finite"):
        pk.encrypt([float("nan")])


def test_decryption_floods(sk) -> None:
    """Two decryptions of one ciphertext differ by the flooding noise, and without flooding they are equal."""
    pk = sk.public
    ct = pk.encrypt(np.full(1000, 3.0))
    first, second = sk.decrypt(ct, 1000, flooding=1e-6), sk.decrypt(ct, 1000, flooding=1e-6)
    assert not np.array_equal(first, second)
    assert 0.5e-6 < float(np.std(first - second)) / np.sqrt(2) < 2e-6
    assert np.array_equal(sk.decrypt(ct, 10, flooding=0), sk.decrypt(ct, 10, flooding=0))


def test_ciphertext_bytes_round_trip_and_garbage_is_refused(sk) -> None:
    pk = sk.public
    ct = pk.encrypt([1.0, -1.0])
    data = pk.ciphertext_bytes(ct)
    assert np.allclose(sk.decrypt(pk.ciphertext_from_bytes(data), 2), [1.0, -1.0], atol=TOL)
    for bad in (b"", data[:100], b"x" * 1000, data[:-10]):
        with pytest.raises(CiphertextError):
            pk.ciphertext_from_bytes(bad)
    other = from_seed(parameter_set("ckks-8192"), bytes(range(64)))
    assert other.public.fingerprint != pk.fingerprint


def test_key_files_round_trip_and_keep_the_secret_private(sk, tmp_path) -> None:
    pub, key = save_lattice_key_pair(sk, tmp_path / "lab")
    assert stat.S_IMODE(os.stat(key).st_mode) == 0o600
    data = json.loads(key.read_text())
    assert data["scheme"] == "ckks" and bytes.fromhex(data["seed"]) == sk.seed and len(key.read_bytes()) < 2000
    assert "seed" not in json.loads(pub.read_text())  # the public file has no secret
    assert key_scheme(pub) == key_scheme(key) == "ckks"
    assert load_lattice_secret_key(key).public.fingerprint == sk.public.fingerprint
    assert load_lattice_public_key(pub).fingerprint == sk.public.fingerprint
    with pytest.raises(KeyFileError, match="a secret key; a public key is read from PREFIX.pub"):
        load_lattice_public_key(key)
    with pytest.raises(KeyFileError, match="is a public key; this needs the secret key"):
        load_lattice_secret_key(pub)
    # ElGamal's loaders name the scheme instead of failing on a missing field
    for load, path in ((keyfiles.load_public_key, pub), (keyfiles.load_secret_key, key)):
        with pytest.raises(KeyFileError, match=r"is a lattice \(ckks\) key; this takes an ElGamal key"):
            load(path)
    with pytest.raises(KeyFileError, match="already exists|exists"):
        save_lattice_key_pair(sk, tmp_path / "lab")


def test_an_altered_key_file_is_refused(sk, tmp_path) -> None:
    pub, key = save_lattice_key_pair(sk, tmp_path / "lab")
    other = from_seed(sk.public.params, bytes(64)).public
    seed = json.loads(key.read_text())["seed"]
    cases = [(key, load_lattice_secret_key, {"seed": ("00" if seed[:2] != "00" else "01") + seed[2:]},
              "does not match its fingerprint"),
             (key, load_lattice_secret_key, {"seed": "ab"}, "64 bytes in hex"),
             (pub, load_lattice_public_key, {"public_key": base64.b64encode(other.material["public_key"]).decode()},
              "does not match its fingerprint"),
             (pub, load_lattice_public_key, {"galois_keys": "not base64!"}, "must be base64"),
             (pub, load_lattice_public_key, {"galois_keys": base64.b64encode(other.material["galois_keys"]).decode()},
              "does not match its fingerprint"),  # another key's evaluation keys: another key
             (pub, load_lattice_public_key, {"relin_keys": base64.b64encode(other.material["relin_keys"]).decode()},
              "does not match its fingerprint"),
             (pub, load_lattice_public_key, {"parameters": "ckks-9999"}, "unknown lattice parameter set 'ckks-9999'"),
             (pub, load_lattice_public_key, {"primes": ["0x11"]}, "not a ckks-8192 chain")]
    for path, load, change, refusal in cases:
        original = path.read_text()
        path.write_text(json.dumps({**json.loads(original), **change}))
        with pytest.raises(KeyFileError, match=refusal):
            load(path)
        path.write_text(original)
    os.chmod(key, 0o644)
    with pytest.raises(KeyFileError, match="readable by others"):
        load_lattice_secret_key(key)


def test_a_sealed_seed_needs_its_passphrase(sk, tmp_path) -> None:
    _, key = save_lattice_key_pair(sk, tmp_path / "lab", passphrase=b"correct horse")
    assert "seed" not in json.loads(key.read_text())
    with pytest.raises(KeyFileError, match="protected by a passphrase"):
        load_lattice_secret_key(key)
    with pytest.raises(KeyFileError):
        load_lattice_secret_key(key, b"wrong")
    assert load_lattice_secret_key(key, b"correct horse").seed == sk.seed
    data = json.loads(key.read_text())
    key.write_text(json.dumps({**data, "seed_sealed": {"kdf": "scrypt", "cipher": "aes-256-gcm"}}))
    with pytest.raises(KeyFileError, match="field 'seed_sealed' is malformed"):
        load_lattice_secret_key(key, b"correct horse")
    zero_led = from_seed(sk.public.params, bytes(8) + sk.seed[8:])  # leading zero bytes survive the sealing
    _, key2 = save_lattice_key_pair(zero_led, tmp_path / "zero", passphrase=b"pw")
    assert load_lattice_secret_key(key2, b"pw").seed == zero_led.seed


def test_same_compares_every_coefficient(sk) -> None:
    pk = sk.public
    a = pk.encrypt([1.0, 2.0])
    assert pk.same(a, pk.ciphertext_from_bytes(pk.ciphertext_bytes(a)))
    assert not pk.same(a, pk.encrypt([1.0, 2.0]))  # fresh randomness
    assert not pk.same(a, pk.multiply_plain(a, [1.0]))  # another level
    product = pk.multiply(a, a, relinearize=False)
    assert pk.same(product, pk.multiply(a, a, relinearize=False))  # deterministic evaluation
    assert not pk.same(product, pk.multiply(a, a))  # three polynomials against two
    assert not pk.same(a, None) and not pk.same(a, b"bytes")


@settings(max_examples=5, deadline=None)
@given(x=st.lists(st.floats(-3, 3), min_size=1, max_size=64), zero=st.booleans())
def test_a_product_finished_from_randomness_made_ahead_is_the_products_every_coefficient(sk, x: list[float],
                                                                                            zero: bool) -> None:
    """Enc(0) made ahead, its product with Enc(Φ) relinearized ahead; then Enc(0) + m and the product finished
    with m: the same ciphertext, byte for byte, as the controller side's product of Enc(Φ) and Enc(0) + m (what
    the plant side compares the reply with), m = 0 included (SEAL refuses an all-zero term itself)."""
    pk = sk.public
    phi = sk.encrypt_symmetric(np.linspace(-1, 1, 64), level=1)
    zero_ct = sk.encrypt_zero(1)
    plain = pk.encode(np.zeros(1) if zero else np.asarray(x), like=zero_ct)
    xi = pk.plus_plain(zero_ct, plain)
    finished = pk.finish_product(pk.tensor_relinearized(phi, zero_ct), phi, plain)
    assert pk.ciphertext_bytes(finished) == pk.ciphertext_bytes(pk.multiply(phi, xi))
    values = np.zeros(64) if zero else np.r_[x, np.zeros(64 - len(x))]
    assert np.allclose(sk.decrypt(finished, 64, flooding=0), values * np.linspace(-1, 1, 64), atol=1e-5)
