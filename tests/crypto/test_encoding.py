"""The encoder and decoder of eq. (1)-(2), and the headroom arithmetic."""

from __future__ import annotations

import math

import gmpy2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from encmc_cli.crypto.encoding import RowSums, decode, encode, headroom_bits, integer_bound_bits
from encmc_cli.crypto.groups import fresh_group, named_group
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
    with pytest.raises(PlaintextOverflowError, match="does not fit"):
        encode(np.array([1e33]), 1e6, G128)  # 1e39 > q/2 ~ 2^126 ~ 8.5e37
    encode(np.array([1e30]), 1e6, G128)  # 1e36 fits


def test_headroom_bits() -> None:
    log2q = math.log2(int(G128.q))
    assert headroom_bits(G128, []) == pytest.approx(log2q)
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


@pytest.mark.parametrize("group", [G128, G2048], ids=["128bit", "2048bit"])
def test_decoding_centres_at_q_exactly(group) -> None:
    """Eq. (2)'s centring: q is the largest positive value, q + 1 the most negative (q + 1 - p = -q)."""
    q, p = int(group.q), int(group.p)
    values = decode([gmpy2.mpz(q), gmpy2.mpz(q + 1), gmpy2.mpz(q - 1), gmpy2.mpz(p - 1)], 1.0, group, (4,))
    assert values[0] == float(q) and values[1] == float(-q)
    assert values[2] == float(q - 1) and values[3] == -1.0


@pytest.mark.parametrize("group", [G128, G2048], ids=["128bit", "2048bit"])
def test_row_sums_centre_at_q_exactly(group) -> None:
    """Dec+'s integer centring has the same boundary as eq. (2): q stays q, q + 1 becomes -q."""
    q = int(group.q)
    rows = RowSums(np.array([0, 1, 2]), 3)
    psi = rows([gmpy2.mpz(q), gmpy2.mpz(q + 1), gmpy2.mpz(q - 1)], np.ones(3), group)
    assert psi.tolist() == [float(q), float(-q), float(q - 1)]
