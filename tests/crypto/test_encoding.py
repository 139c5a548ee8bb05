"""The encoder and decoder of eq. (1)-(2), and the headroom arithmetic."""

from __future__ import annotations

import math

import gmpy2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from encmc_cli.crypto import encoding
from encmc_cli.crypto.encoding import RowSums, decode, encode, headroom_bits, integer_bound_bits
from encmc_cli.crypto.groups import Group, fresh_group, named_group
from encmc_cli.errors import PlaintextOverflowError

G128 = fresh_group(128)
G2048 = named_group("ffdhe2048")
GROUPS = st.sampled_from([G128, G2048])
REALS = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False)
GAINS = st.sampled_from([1.0, 10.0, 1e3, 1e6])


def _signed(m: int, group) -> int:
    return int(m) if m <= group.q else int(m - group.p)


@given(group=GROUPS, x=REALS, gain=GAINS)
def test_encoding_is_the_nearest_subgroup_element(group, x: float, gain: float) -> None:
    (m,) = encode(np.array([x]), gain, group)
    assert group.contains(m)
    k = int(np.rint(gain * x))
    shift = _signed(m, group) - k
    # No element of G is strictly closer to k than the one chosen.
    for d in range(-abs(shift) + 1, abs(shift)):
        assert gmpy2.jacobi((k + d) % group.p, group.p) != 1


@given(group=GROUPS, values=arrays(np.float64, st.integers(1, 20), elements=REALS), gain=GAINS)
def test_round_trip_within_a_few_units_signs_included(group, values: np.ndarray, gain: float) -> None:
    decoded = decode(encode(values, gain, group), gain, group, values.shape)
    # rounding (1/2) plus the nearest-element shift (a run of 2d non-residues has probability ~2^-2d)
    assert np.all(np.abs(decoded - values) <= 16.5 / gain)
    big = np.abs(values) * gain > 20
    assert np.all(np.sign(decoded[big]) == np.sign(values[big]))


def test_negatives_map_to_p_minus_k() -> None:
    (m,) = encode(np.array([-1000.0]), 1.0, G128)
    assert m > G128.q and abs(int(G128.p - m) - 1000) <= 16


def test_per_element_gains_broadcast() -> None:
    values = np.array([[1.5, -2.25], [3.0, 4.0]])
    gain = np.array([1e3, 1e6])
    decoded = decode(encode(values, gain, G2048), gain, G2048, values.shape)
    assert np.all(np.abs(decoded - values) <= 16.5 / gain)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_values_are_refused(bad: float) -> None:
    with pytest.raises(PlaintextOverflowError, match="NaN or infinite"):
        encode(np.array([1.0, bad]), 1e6, G128)


def test_values_that_do_not_fit_are_refused() -> None:
    with pytest.raises(PlaintextOverflowError, match="does not fit") as refused:
        encode(np.array([1e33]), 1e6, G128)  # 1e39 > q/2 ~ 2^126 ~ 8.5e37
    # the message names the plaintext space's limit q/2 as a power of two
    assert f"(|k| < q/2 ~ 2^{round(math.log2(int(G128.q) / 2))})" in str(refused.value)
    encode(np.array([1e30]), 1e6, G128)  # 1e36 fits


class _Jacobi:
    """gmpy2 as the encoder sees it, over a broken group whose only element is ``m + shift`` (a stand-in for a
    modulus that is not a safe prime: no real one has a run of 513 non-residues to test the search's limit)."""

    def __init__(self, element: int) -> None:
        self.element = element

    def jacobi(self, cand, p) -> int:  # noqa: ANN001
        return 1 if cand == self.element else -1


@pytest.mark.parametrize("shift", [256, -256, 1, -1])
def test_the_nearest_element_search_walks_max_shift_each_way(monkeypatch, shift: int) -> None:
    m = gmpy2.mpz(10**6)
    monkeypatch.setattr(encoding, "gmpy2", _Jacobi(int(m) + shift))
    assert encoding._nearest_element(m, G128.p) == m + shift


@pytest.mark.parametrize("shift", [257, -257])
def test_the_nearest_element_search_stops_after_max_shift(monkeypatch, shift: int) -> None:
    m = gmpy2.mpz(10**6)
    monkeypatch.setattr(encoding, "gmpy2", _Jacobi(int(m) + shift))
    with pytest.raises(PlaintextOverflowError, match="no subgroup element within 256 of 1000000"):
        encoding._nearest_element(m, G128.p)


def test_headroom_bits() -> None:
    log2q = math.log2(int(G128.q))
    assert headroom_bits(G128, []) == pytest.approx(log2q)
    # a value of 0 still moves by up to MAX_SHIFT = 256 in the search, so |k| <= 257
    assert float(integer_bound_bits(np.float64(1.0), np.float64(0.0))) == math.log2(257)
    one = float(integer_bound_bits(np.float64(1e6), np.float64(50.0)))
    assert one == pytest.approx(math.log2(5e7 + 257))
    assert headroom_bits(G128, [(1e6, 50.0), (1e6, 10.0)]) == pytest.approx(log2q - one - math.log2(1e7 + 257))
    # 1e24 * 1e9 = 2^109.6 fits below q ~ 2^127; one more factor of 1e9 (2^139.5) does not.
    assert headroom_bits(G128, [(1e12, 1e12), (1e6, 1e3)]) == pytest.approx(log2q - math.log2(1e24 * 1e9), abs=1e-6)
    assert headroom_bits(G128, [(1e12, 1e12), (1e6, 1e3), (1e6, 1e3)]) < 0
    assert headroom_bits(G2048, [(1e12, 1e12)] * 20) > 0


@given(group=GROUPS, data=st.data())
def test_row_sums_are_the_exact_sums_of_the_decoded_entries(group, data) -> None:
    """RowSums sums integers per (row, gain) and divides once: the result is the correctly rounded value of
    Σ k_e / γ_e where each gain's group is one division, whatever order, gaps or gain mixture the entries have."""
    n = data.draw(st.integers(0, 40))
    n_rows = data.draw(st.integers(1, 6))
    rows = np.array(data.draw(st.lists(st.integers(0, n_rows - 1), min_size=n, max_size=n)), dtype=int)
    gain = np.array(data.draw(st.lists(st.sampled_from([1e3, 1e6, 2.5e9]), min_size=n, max_size=n)))
    k = data.draw(st.lists(st.integers(-(2**100), 2**100), min_size=n, max_size=n))
    elements = [gmpy2.mpz(v) % group.p for v in k]
    psi = RowSums(rows, n_rows)(elements, gain, group)
    expected = np.zeros(n_rows)
    for i in range(n_rows):
        for g in sorted(set(gain[rows == i].tolist())):
            expected[i] += float(sum(v for v, r, h in zip(k, rows, gain) if r == i and h == g)) / g
    assert psi.shape == (n_rows,)
    assert np.array_equal(psi, expected)


def test_row_sums_center_each_entry_before_summing() -> None:
    """Two entries near ±q/2: their residues sum past p, their signed values cancel (a sum mod p would not)."""
    big = int(G128.q) // 2 - 5
    psi = RowSums(np.array([0, 0, 1]), 2)([gmpy2.mpz(big), G128.p - big, gmpy2.mpz(7)], np.ones(3), G128)
    assert psi.tolist() == [0.0, 7.0]


def test_row_sums_refuse_a_wrong_number_of_elements() -> None:
    with pytest.raises(ValueError, match="elements"):
        RowSums(np.array([0, 1]), 2)([gmpy2.mpz(1)], np.ones(2), G128)


def test_decoding_centres_at_q_exactly(group=G128) -> None:
    """Eq. (2)'s centring: q is the largest positive value, q + 1 the most negative (q + 1 - p = -q). (At 2048
    bits, q is beyond a float: a value that large is refused whichever side it is centred to.)"""
    q, p = int(group.q), int(group.p)
    values = decode([gmpy2.mpz(q), gmpy2.mpz(q + 1), gmpy2.mpz(q - 1), gmpy2.mpz(p - 1)], 1.0, group, (4,))
    assert values[0] == float(q) and values[1] == float(-q)
    assert values[2] == float(q - 1) and values[3] == -1.0


def test_row_sums_centre_at_q_exactly(group=G128) -> None:
    """Dec+'s integer centring has the same boundary as eq. (2): q stays q, q + 1 becomes -q."""
    q = int(group.q)
    rows = RowSums(np.array([0, 1, 2]), 3)
    psi = rows([gmpy2.mpz(q), gmpy2.mpz(q + 1), gmpy2.mpz(q - 1)], np.ones(3), group)
    assert psi.tolist() == [float(q), float(-q), float(q - 1)]


@pytest.mark.parametrize("group", [G128, G2048], ids=["128bit", "2048bit"])
def test_decoding_refuses_a_value_beyond_its_magnitude_bound_and_keeps_one_at_it(group) -> None:
    """``magnitude_bits`` = 3 allows |k| <= 2^3 exactly: 8 and -8 decode, 9 and -9 are refused."""
    p = group.p
    values = decode([gmpy2.mpz(8), p - 8, gmpy2.mpz(0)], 1.0, group, (3,), magnitude_bits=3.0)
    assert values.tolist() == [8.0, -8.0, 0.0]
    for beyond in (gmpy2.mpz(9), p - 9):
        with pytest.raises(PlaintextOverflowError, match="beyond its declared magnitude bound"):
            decode([gmpy2.mpz(1), beyond], 1.0, group, (2,), magnitude_bits=3.0)


@pytest.mark.parametrize("group", [G128, G2048], ids=["128bit", "2048bit"])
def test_a_magnitude_bound_is_valid_from_zero_to_below_log2_q(group) -> None:
    """0 bits (|k| <= 1) is a valid bound; a negative one, log2(q) itself, NaN and infinity are corrupt data."""
    assert decode([gmpy2.mpz(1), group.p - 1], 1.0, group, (2,), magnitude_bits=0.0).tolist() == [1.0, -1.0]
    assert decode([gmpy2.mpz(1)], 1.0, group, (1,), magnitude_bits=group.log2_q - 0.01).tolist() == [1.0]
    for bad in (-0.5, -1.0, group.log2_q, group.log2_q + 1, math.nan, math.inf):
        with pytest.raises(PlaintextOverflowError, match="magnitude bound is invalid"):
            decode([gmpy2.mpz(1)], 1.0, group, (1,), magnitude_bits=bad)


def test_decoding_refuses_a_gain_that_does_not_fit_the_shape() -> None:
    """A gain numpy would broadcast to a larger array ((2, 1) against (2,)) is refused, not silently used."""
    with pytest.raises(ValueError):
        decode([gmpy2.mpz(1), gmpy2.mpz(2)], np.array([[1.0], [2.0]]), G128, (2,))
    assert decode([gmpy2.mpz(4), gmpy2.mpz(6)], np.array([2.0, 3.0]), G128, (2,)).tolist() == [2.0, 2.0]


def _small_safe_prime_group(bits: int = 40) -> Group:
    """A real safe-prime group small enough that q // 2 and its neighbours are exact floats."""
    q = gmpy2.next_prime(gmpy2.mpz(1) << (bits - 1))
    while not gmpy2.is_prime(2 * q + 1):
        q = gmpy2.next_prime(q)
    return Group("small", 2 * q + 1, q, gmpy2.mpz(4))


def test_encoding_refuses_exactly_half_of_q_and_keeps_one_below() -> None:
    """|k| < q/2 (q // 2 itself does not fit: a product's centring needs the margin), of either sign."""
    group = _small_safe_prime_group()
    half = int(group.half)
    for bad in (half, -half, half + 1):
        with pytest.raises(PlaintextOverflowError, match="does not fit"):
            encode(np.array([float(bad)]), 1.0, group)
    (m,) = encode(np.array([float(half - 1000)]), 1.0, group)
    assert abs(_signed(m, group) - (half - 1000)) <= 256


def test_row_sums_accept_a_sum_at_the_limit_and_refuse_one_beyond() -> None:
    rows = RowSums(np.array([0, 0, 1]), 2)
    p = G128.p
    assert rows([gmpy2.mpz(60), gmpy2.mpz(40), p - 100], np.ones(3), G128, limit=100).tolist() == [100.0, -100.0]
    for beyond in ([gmpy2.mpz(61), gmpy2.mpz(40), gmpy2.mpz(1)], [gmpy2.mpz(1), gmpy2.mpz(1), p - 101]):
        with pytest.raises(PlaintextOverflowError, match="beyond the headroom of its products"):
            rows(beyond, np.ones(3), G128, limit=100)


def test_a_decrypted_value_beyond_a_float_is_refused_not_an_overflow() -> None:
    """At 2048 bits a value near q (an altered ciphertext, no magnitude bound given) cannot become a float."""
    with pytest.raises(PlaintextOverflowError, match="too large to be a signal"):
        decode([G2048.q - 5], 1.0, G2048, (1,))


def test_row_sums_take_a_gain_as_a_list_a_scalar_or_an_array_of_another_shape() -> None:
    elements = [gmpy2.mpz(v) for v in (10, 200, 3000, 40000)]
    expected = [10 / 1 + 200 / 10, 3000 / 100 + 40000 / 1000]
    for gain in (np.array([1.0, 10.0, 100.0, 1000.0]), [1.0, 10.0, 100.0, 1000.0],
                 np.array([[1.0, 10.0], [100.0, 1000.0]]), np.array([1, 10, 100, 1000])):
        rows = RowSums(np.array([0, 0, 1, 1]), 2)  # a new one each: its plans are cached by the gains' bytes
        assert rows(elements, gain, G128).tolist() == pytest.approx(expected)
    assert RowSums(np.array([0, 0, 1, 1]), 2)(elements, 10.0, G128).tolist() == pytest.approx([21.0, 4300.0])
