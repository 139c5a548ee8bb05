"""ElGamal over the QR subgroup: Enc/Dec, ⊗, Dec+, ciphertext checks, and overflow refusal."""

from __future__ import annotations

import gmpy2
import numpy as np
import pytest
from gmpy2 import mpz
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from encmc_cli.crypto import secret
from encmc_cli.crypto import elgamal
from encmc_cli.crypto.elgamal import CipherArray, check_ciphertexts, concatenate, encrypt
from encmc_cli.crypto.secret import dec_plus, decrypt
from encmc_cli.errors import CiphertextError, PlaintextOverflowError

SHIFT = 16.5  # rounding plus nearest-element shift, in units of 1/γ (see test_encoding)


def _element(sk, x: int) -> mpz:
    p = sk.public.group.p
    return gmpy2.powmod(mpz(x) % (p - 2) + 2, 2, p)  # a square: in G


@given(x=st.integers(min_value=0, max_value=2**4000))
def test_dec_enc_is_identity_on_subgroup_elements(sk, x: int) -> None:
    m = _element(sk, x)
    c1, c2 = sk.public.encrypt_elements([m])
    assert sk.decrypt_elements(c1, c2) == [m]


@given(x=st.integers(min_value=0, max_value=2**4000), y=st.integers(min_value=0, max_value=2**4000))
def test_product_of_ciphertexts_decrypts_to_product(sk, x: int, y: int) -> None:
    p = sk.public.group.p
    a, b = _element(sk, x), _element(sk, y)
    ca, cb = sk.public.encrypt_elements([a]), sk.public.encrypt_elements([b])
    c1, c2 = [ca[0][0] * cb[0][0] % p], [ca[1][0] * cb[1][0] % p]
    assert sk.decrypt_elements(c1, c2) == [a * b % p]


@given(values=arrays(np.float64, st.tuples(st.integers(1, 4), st.integers(1, 5)),
                     elements=st.floats(-1e3, 1e3)))
def test_decrypt_encrypt_round_trip_for_matrices(sk, values: np.ndarray) -> None:
    ct = encrypt(sk.public, values, 1e6)
    assert ct.shape == values.shape
    assert np.all(np.abs(decrypt(sk, ct) - values) <= SHIFT / 1e6)
    check_ciphertexts(ct.group, ct.c1, ct.c2)  # every component in G


def test_scalar_vector_matrix_share_one_api(sk128) -> None:
    for values in (np.float64(2.5), np.array([1.0, -2.0]), np.ones((2, 3, 2))):
        ct = encrypt(sk128.public, values, 1e3)
        assert ct.shape == np.shape(values)
        assert np.allclose(decrypt(sk128, ct), values, atol=SHIFT / 1e3)


def _decplus_bound(phi: np.ndarray, xi: np.ndarray, g_phi: float, g_xi) -> np.ndarray:
    """|Φ̃ ξ̃ - Φ ξ| per row, from |δΦ| <= SHIFT/γΦ and |δξ| <= SHIFT/γξ (each product, then summed)."""
    d_phi, d_xi = SHIFT / g_phi, SHIFT / np.asarray(g_xi)
    return (np.abs(phi) * d_xi + np.abs(xi) * d_phi + d_phi * d_xi).sum(axis=-1)


@settings(max_examples=40)  # every example: 99 reference encryptions and 88 decryptions (0.17 s at 2048 bits)
@given(seed=st.integers(0, 2**32 - 1))
def test_dec_plus_of_phi_times_xi_is_phi_xi(sk, seed: int) -> None:
    rng = np.random.default_rng(seed)
    phi = rng.uniform(-60, 60, size=(8, 11)) * (rng.random((8, 11)) < 0.6)
    xi = rng.uniform(-5, 5, size=11)
    products = encrypt(sk.public, phi, 1e6, bound=60.0) * encrypt(sk.public, xi, 1e6, bound=5.0)
    assert products.shape == (8, 11)
    assert np.all(products.gain == 1e12)
    psi = dec_plus(sk, products)
    assert psi.shape == (8,)
    assert np.all(np.abs(psi - phi @ xi) <= _decplus_bound(phi, xi, 1e6, 1e6))


def test_dec_plus_mixes_columns_with_different_gains(sk128) -> None:
    rng = np.random.default_rng(1)
    phi = rng.uniform(-50, 50, size=(8, 11))
    xi = rng.uniform(-3, 3, size=11)
    gains = np.array([1e6] * 6 + [1e9] * 5)  # e.g. five columns that came from a scaled archive
    enc_xi = concatenate([encrypt(sk128.public, xi[:6], 1e6), encrypt(sk128.public, xi[6:], 1e9)])
    assert np.array_equal(enc_xi.gain, gains)
    psi = dec_plus(sk128, encrypt(sk128.public, phi, 1e6) * enc_xi)
    assert np.all(np.abs(psi - phi @ xi) <= _decplus_bound(phi, xi, 1e6, gains))


def test_two_encryptions_of_one_value_differ(sk) -> None:
    a, b = encrypt(sk.public, np.array([1.0, 1.0]), 1e6), encrypt(sk.public, np.array([1.0]), 1e6)
    assert len({a.c1[0], a.c1[1], b.c1[0]}) == 3 and len({a.c2[0], a.c2[1], b.c2[0]}) == 3


def test_product_that_could_overflow_is_refused(sk128) -> None:
    big = encrypt(sk128.public, np.array([1e3]), 1e15)  # |k| <= 2^59.8
    with pytest.raises(PlaintextOverflowError, match="plaintext space"):
        big * big * big  # 2^179 > q ~ 2^127
    assert (big * big).headroom_bits > 0


def test_declared_bounds_are_enforced_and_used(sk128) -> None:
    with pytest.raises(PlaintextOverflowError, match="declared bound"):
        encrypt(sk128.public, np.array([2.0]), 1e6, bound=1.0)
    ct = encrypt(sk128.public, np.array([0.5]), 1e6, bound=100.0)
    assert ct.magnitude_bits[0] == pytest.approx(np.log2(1e8 + 257))


def test_bad_gains_are_refused(sk128) -> None:
    for gain in (0.0, -1.0, np.nan, np.inf):
        with pytest.raises(PlaintextOverflowError, match="gain"):
            encrypt(sk128.public, np.array([1.0]), gain)


def test_check_ciphertexts_rejects_out_of_range_and_non_members(sk128) -> None:
    group = sk128.public.group
    ct = encrypt(sk128.public, np.array([1.0, 2.0]), 1e6)
    check_ciphertexts(group, ct.c1, ct.c2)
    for c1 in ([ct.c1[0], mpz(0)], [ct.c1[0], group.p], [ct.c1[0], group.p + ct.c1[1]]):
        with pytest.raises(CiphertextError, match="ciphertext 1 is out of range"):
            check_ciphertexts(group, c1, ct.c2)
    with pytest.raises(CiphertextError, match="ciphertext 0 is not in the quadratic-residue subgroup"):
        check_ciphertexts(group, [group.p - ct.c1[0]], ct.c2[:1])  # -c1 is a non-residue


def test_a_public_key_cannot_decrypt(sk128) -> None:
    ct = encrypt(sk128.public, np.array([1.0]), 1e6)
    assert not hasattr(sk128.public, "decrypt_elements") and not hasattr(sk128.public, "s")
    with pytest.raises(TypeError, match="SecretKey"):
        decrypt(sk128.public, ct)  # type: ignore[arg-type]
    assert "s=" not in repr(sk128) and hex(sk128.s)[2:] not in repr(sk128)


def test_mixing_groups_is_refused(sk128, sk2048) -> None:
    a = encrypt(sk128.public, np.array([1.0]), 1e3)
    b = encrypt(sk2048.public, np.array([1.0]), 1e3)
    with pytest.raises(CiphertextError, match="different groups"):
        a * b
    with pytest.raises(CiphertextError, match="another key"):
        decrypt(sk2048, a)


def test_indexing_and_concatenation_keep_gains(sk128) -> None:
    ct = encrypt(sk128.public, np.arange(12.0).reshape(3, 4), np.array([1.0, 10.0, 100.0, 1000.0]))
    col = ct[:, 2]
    assert isinstance(col, CipherArray) and col.shape == (3,) and np.all(col.gain == 100.0)
    assert np.allclose(decrypt(sk128, col), [2.0, 6.0, 10.0], atol=SHIFT / 100)
    joined = concatenate([ct[0], ct[2]])
    assert joined.shape == (8,)
    assert np.allclose(decrypt(sk128, joined), [0, 1, 2, 3, 8, 9, 10, 11], atol=SHIFT)
    with pytest.raises(ValueError, match="broadcast"):
        elgamal.multiply(ct, ct[:, :3])


def test_take_and_single_entries_agree_with_general_indexing(sk128) -> None:
    """The hot-path gathers (take, one int) give what the general NumPy-style indexing gives."""
    x = np.linspace(-3, 3, 11)
    gains = np.linspace(1e5, 2e6, 11)
    enc = elgamal.encrypt(sk128.public, x, gains, bound=5.0)
    index = [10, 0, 3, 3, -1, 7]
    singles = [(enc[k], enc[np.int64(k)]) for k in [*range(11), -1, -11]]  # int: the loop's own shortcut
    for got, want in ((enc.take(index), enc[np.array(index)]), *singles):
        assert got.shape == want.shape and got.c1 == want.c1 and got.c2 == want.c2
        assert np.array_equal(got.data, want.data) and got.data.shape == want.data.shape
        assert got.gain.shape == want.gain.shape and got.gain.dtype == want.gain.dtype
        assert np.array_equal(got.gain, want.gain) and np.array_equal(got.magnitude_bits, want.magnitude_bits)
    for outside in (11, -12):
        with pytest.raises(IndexError):
            enc[outside]
    assert np.allclose(secret.decrypt(sk128, enc.take(index)), x[index], atol=1e-3)
    assert enc[4].shape == () and np.isclose(float(secret.decrypt(sk128, enc[4])), x[4], atol=1e-3)
    with pytest.raises(ValueError):
        elgamal.encrypt(sk128.public, np.ones((2, 2)), 1e6).take([0])
    entry = enc[4]
    kept = entry.data.copy()
    enc.data[4] = enc.data[5]  # an entry is a copy, as the general indexing's is
    assert np.array_equal(entry.data, kept)


def test_rows_are_the_buffer_byte_swapped_both_ways(sk) -> None:
    """The archive's and the network's layout: big-endian rows of p's byte width, read back bit for bit."""
    from encmc_cli.memory import format as fmt

    ct = elgamal.encrypt(sk.public, np.linspace(-1, 1, 7), 1e6, bound=1.0)
    w = fmt.width(sk.public)
    rows = ct.rows(w)
    assert np.array_equal(rows, fmt.to_rows(ct.c1, ct.c2, w))
    back = elgamal.CipherArray.from_rows(sk.public.group, rows, ct.gain, ct.magnitude_bits)
    assert back.c1 == ct.c1 and back.c2 == ct.c2 and np.array_equal(back.data, ct.data)


def test_component_lists_must_fill_the_shape_both(sk128) -> None:
    group = sk128.public.group
    ct = encrypt(sk128.public, np.array([1.0, 2.0]), 1e6)
    for c1, c2 in ((ct.c1, ct.c2[:1]), (ct.c1[:1], ct.c2), (ct.c1 + ct.c1[:1], ct.c2 + ct.c2[:1])):
        with pytest.raises(ValueError, match="do not fill shape"):
            CipherArray(group, c1, c2, (2,), 1e6, 20.0)
    assert CipherArray(group, ct.c1, ct.c2, (2,), 1e6, 20.0).c2 == ct.c2


def test_concatenation_of_one_array_and_of_an_empty_one(sk128) -> None:
    ct = encrypt(sk128.public, np.array([1.0, -2.0]), np.array([1e3, 1e6]))
    empty = encrypt(sk128.public, np.zeros(0), 1e6)
    assert empty.data.shape == (0, 2, sk128.public.group.field.n) and empty.shape == (0,)
    for joined in (concatenate([ct]), concatenate([empty, ct]), concatenate([ct, empty])):
        assert joined.shape == (2,) and joined.c1 == ct.c1 and joined.c2 == ct.c2
        assert joined.gain.tolist() == [1e3, 1e6] and np.array_equal(joined.magnitude_bits, ct.magnitude_bits)
        assert np.allclose(decrypt(sk128, joined), [1.0, -2.0], atol=SHIFT / 1e3)


def test_a_product_whose_bound_reaches_log2_q_is_refused_and_one_just_below_is_not(sk128) -> None:
    """The product's magnitude bound must stay strictly below log2(q): at log2(q) decoding could wrap."""
    group = sk128.public.group
    ct = encrypt(sk128.public, np.array([1.0]), 1.0)
    one = CipherArray(group, ct.c1, ct.c2, (1,), 1.0, 0.0)
    at_limit = CipherArray(group, ct.c1, ct.c2, (1,), 1.0, group.log2_q)
    below = CipherArray(group, ct.c1, ct.c2, (1,), 1.0, float(np.nextafter(group.log2_q, 0.0)))
    with pytest.raises(PlaintextOverflowError, match="plaintext space"):
        elgamal.multiply(at_limit, one)
    assert elgamal.multiply(below, one).magnitude_bits[0] < group.log2_q


def test_check_ciphertexts_names_a_subgroup_failure_next_to_a_valid_c1_of_one(sk128) -> None:
    """c1 = 1 is an element of G (g^0): a pair (1, non-member) is "not in the subgroup", not "out of range"."""
    group = sk128.public.group
    ct = encrypt(sk128.public, np.array([1.0]), 1e6)
    with pytest.raises(CiphertextError, match="ciphertext 0 is not in the quadratic-residue subgroup"):
        check_ciphertexts(group, [mpz(1)], [group.p - ct.c2[0]])
    with pytest.raises(CiphertextError, match="ciphertext 0 is out of range"):
        check_ciphertexts(group, [mpz(1)], [group.p])


def test_a_multiplier_of_no_factors_takes_an_empty_operand(sk128) -> None:
    empty = encrypt(sk128.public, np.zeros(0), 1e6)
    product = elgamal.Multiplier(empty).times(empty)
    assert product.shape == (0,) and product.data.shape == (0, 2, sk128.public.group.field.n)


def test_a_c2_of_zero_is_out_of_range_not_a_non_member(sk128) -> None:
    group = sk128.public.group
    ct = encrypt(sk128.public, np.array([1.0]), 1e6)
    with pytest.raises(CiphertextError, match="ciphertext 0 is out of range"):
        check_ciphertexts(group, ct.c1, [mpz(0)])


def test_headroom_is_log2_q_less_the_largest_bound(sk128) -> None:
    group = sk128.public.group
    ct = encrypt(sk128.public, np.array([1.0, -3.0]), 1e6, bound=np.array([2.0, 4.0]))
    assert ct.headroom_bits == pytest.approx(group.log2_q - float(ct.magnitude_bits.max()))
    assert 0 < ct.headroom_bits < group.log2_q
    assert encrypt(sk128.public, np.zeros(0), 1e6).headroom_bits == group.log2_q


def test_concatenate_refuses_no_arrays_an_array_not_1d_and_two_groups(sk128, sk2048) -> None:
    message = "concatenate takes a non-empty list of 1-d CipherArrays of one group"
    one = encrypt(sk128.public, np.array([1.0, 2.0]), 1e3)
    for parts in ([], [one, encrypt(sk128.public, np.ones((2, 2)), 1e3)], [encrypt(sk128.public, 1.0, 1e3)],
                  [one, encrypt(sk2048.public, np.array([1.0]), 1e3)]):
        with pytest.raises(ValueError, match=message):
            concatenate(parts)


def test_one_entry_past_the_end_is_an_index_error_as_in_numpy(sk128) -> None:
    ct = encrypt(sk128.public, np.array([1.0, 2.0]), 1e3)
    for key in (2, 3, -3):
        with pytest.raises(IndexError):
            ct[key]
    assert np.allclose(decrypt(sk128, ct[-1]), 2.0, atol=SHIFT / 1e3)


def test_a_products_gains_and_bounds_are_read_only(sk128) -> None:
    """The product's metadata is cached and shared by every later product with the same operands: writing
    into one array's must fail, not change the others'."""
    phi = encrypt(sk128.public, np.array([1.0, 2.0]), 1e3)
    xi = encrypt(sk128.public, np.array([3.0, 4.0]), 1e3)
    multiplier = elgamal.Multiplier(phi)
    first, second = multiplier.times(xi), multiplier.times(xi)
    for array in (first.gain, first.magnitude_bits):
        with pytest.raises(ValueError, match="read-only"):
            array[0] = 0.0
    assert np.all(second.gain == 1e6)


def test_a_pair_of_ones_is_a_ciphertext(sk128) -> None:
    """1 is an element of G (g^0): (1, 1) is the encryption of 1 with r = 0, and is taken in either place."""
    group = sk128.public.group
    ct = encrypt(sk128.public, np.array([1.0]), 1e6)
    for c1, c2 in (([mpz(1)], [mpz(1)]), (ct.c1, [mpz(1)]), ([mpz(1)], ct.c2)):
        check_ciphertexts(group, c1, c2)
        assert elgamal.first_invalid(group, c1, c2) is None


def test_a_non_member_c1_beside_a_c2_of_one_is_named_a_subgroup_failure(sk128) -> None:
    group = sk128.public.group
    ct = encrypt(sk128.public, np.array([1.0]), 1e6)
    with pytest.raises(CiphertextError, match="ciphertext 0 is not in the quadratic-residue subgroup"):
        check_ciphertexts(group, [group.p - ct.c1[0]], [mpz(1)])
