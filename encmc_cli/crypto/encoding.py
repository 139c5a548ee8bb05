"""Fixed-point encoding of real numbers onto G (the paper's eq. (1) and (2)).

Encoder: k = round(γ x); m = k mod p (negatives become p - |k|); then the nearest element of G, because only
subgroup elements may be encrypted. Decoder: m' = m if m <= q else m - p; x~ = m' / γ.

The nearest-element step moves k by a few units, so the round trip errs by a few units of 1/γ (not 1/(2γ)).
Products of encodings carry the product of the gains; they decode correctly only while |k_a k_b| < q, which is
why every encoded array is given a magnitude bound and :func:`headroom_bits` reports what is left.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import NamedTuple

import gmpy2
import numpy as np
from gmpy2 import mpz

from encmc_cli.crypto.groups import Group
from encmc_cli.errors import PlaintextOverflowError

#: How far the nearest-element search may walk from k. A run of this many consecutive non-residues has
#: probability about 2^-256, so reaching it means something is badly wrong (e.g. p is not prime).
MAX_SHIFT = 256


def _nearest_element(m: mpz, p: mpz) -> mpz:
    """The element of G closest to m (mod p), trying m, m+1, m-1, m+2, ... in that order."""
    jacobi = gmpy2.jacobi
    for d in range(MAX_SHIFT + 1):
        for cand in ((m + d) % p, (m - d) % p) if d else (m,):
            if jacobi(cand, p) == 1:
                return cand
    raise PlaintextOverflowError(f"no subgroup element within {MAX_SHIFT} of {m}", "the group is not a safe prime")


def integer_bound_bits(gain: np.ndarray, bound: np.ndarray) -> np.ndarray:
    """log2 of an upper bound on |k| for values |x| <= bound encoded with ``gain`` (rounding and search included)."""
    return np.log2(np.abs(gain) * np.abs(bound) + (MAX_SHIFT + 1))


def encode(values: np.ndarray, gain: np.ndarray, group: Group) -> list[mpz]:
    """Eq. (1): real values (any shape) to elements of G, flat in C order; ``gain`` broadcasts against values."""
    x = np.asarray(values, dtype=float)
    scaled = np.asarray(gain, dtype=float) * x
    if scaled.shape != x.shape:
        raise ValueError(f"gains of shape {np.shape(gain)} do not fit values of shape {x.shape}")
    largest = float(np.max(np.abs(scaled))) if scaled.size else 0.0  # NaN or inf if any value is
    if not math.isfinite(largest):
        raise PlaintextOverflowError("cannot encode a value that is NaN or infinite", "check the input signal")
    if int(largest) >= group.half:
        raise PlaintextOverflowError(
            f"a value times its gain ({largest:.3g}) does not fit in the plaintext space "
            f"(|k| < q/2 ~ 2^{group.log2_q - 1:.0f})",
            "lower the gain or use a larger key",
        )
    p, jacobi = group.p, gmpy2.jacobi
    out = []
    for k in np.rint(scaled).ravel().tolist():
        m = mpz(k) % p
        out.append(m if jacobi(m, p) == 1 else _nearest_element(m, p))  # half of all m are in G already
    return out


def centred(elements: Iterable[mpz], group: Group) -> list[mpz]:
    """Eq. (2)'s centring, in integers: m if m <= q else m - p for each element of Z_p."""
    p, q = group.p, group.q
    return [m if m <= q else m - p for m in elements]


def decode(elements: Iterable[mpz], gain: np.ndarray, group: Group, shape: tuple[int, ...],
           magnitude_bits: np.ndarray | float | None = None) -> np.ndarray:
    """Eq. (2): elements of Z_p back to reals, each divided by its own gain (``gain`` broadcasts to ``shape``).

    With ``magnitude_bits`` (log2 of the bound on |k|), a larger |k| is refused: it can only come from an
    altered ciphertext, and it could not be converted to a float anyway."""
    k = centred(elements, group)
    if magnitude_bits is not None and k:
        bits = float(np.max(magnitude_bits))
        if not (math.isfinite(bits) and 0 <= bits < group.log2_q):
            raise PlaintextOverflowError("the ciphertexts' magnitude bound is invalid", "the data is corrupt")
        limit = 1 << math.ceil(bits)
        if any(abs(m) > limit for m in k):
            raise PlaintextOverflowError("a decrypted value is beyond its declared magnitude bound",
                                         "the ciphertexts were altered")
    try:
        values = np.array([float(m) for m in k], dtype=float).reshape(shape)
    except OverflowError:
        raise PlaintextOverflowError("a decrypted value is too large to be a signal", "the ciphertexts were altered") \
            from None
    gain = np.asarray(gain, dtype=float)
    if gain.shape != shape:
        gain = np.broadcast_to(gain, shape)  # refuses a gain that does not fit the shape
    return values / gain


class RowPlan(NamedTuple):
    """How :class:`RowSums` groups the entries for one gain vector."""

    order: list[int]  # the entries, group by group
    ends: list[int]  # where each group ends in ``order``
    gains: list[float]  # each group's gain
    rows: np.ndarray | None  # each group's row (None: group i is row i, for every row)
    group_of: list[int]  # each entry's group
    in_order: bool  # ``order`` is 0, 1, 2, ...
    order_array: np.ndarray  # ``order`` and ``ends`` as int64 buffers, for the C Dec+
    ends_array: np.ndarray
    gains_array: np.ndarray  # ``gains`` (float64) and each group's row (int64, every group's), for the C end
    rows_array: np.ndarray


class RowSums:
    """Dec+'s decoding step (eq. (10) after eq. (2)): ψ_i = Σ_(e in row i) k_e / γ_e for decrypted elements.

    Entries of one row that share a gain are summed as integers and divided once: exact where summing
    decoded floats would round at every addition, and 11 conversions to float fewer per row. (Rows whose
    entries carry different gains, such as a replay's archive columns, get one division per gain.) The
    grouping is worked out once per distinct gain vector and reused.
    """

    def __init__(self, rows: np.ndarray, n_rows: int) -> None:
        self.rows = np.asarray(rows, dtype=int)
        self.n_rows = int(n_rows)
        self._plans: dict[bytes, RowPlan] = {}

    def plan(self, gain: np.ndarray) -> RowPlan:
        """The grouping for entries with gains ``gain`` (flat, one per entry, or one for all)."""
        if not (type(gain) is np.ndarray and gain.dtype == float and gain.shape == self.rows.shape):
            gain = np.asarray(gain, dtype=float)  # flat in C order like the elements, or one gain for all
            gain = gain.ravel() if gain.size == self.rows.size else np.broadcast_to(gain, self.rows.shape).ravel()
        key = gain.tobytes()
        plan = self._plans.get(key)
        if plan is None:
            if len(self._plans) >= 16:  # a new gain vector per call would otherwise grow this without end
                self._plans.clear()
            order = np.lexsort((gain, self.rows))  # by row, then by gain: each (row, gain) group is contiguous
            r, g = self.rows[order], gain[order]
            new_group = np.r_[True, (r[1:] != r[:-1]) | (g[1:] != g[:-1])] if r.size else np.zeros(0, bool)
            starts = np.flatnonzero(new_group)
            group_of = np.empty(r.size, dtype=int)
            group_of[order] = np.cumsum(new_group) - 1
            group_rows = r[starts]
            direct = np.array_equal(group_rows, np.arange(self.n_rows))  # one group per row, every row present
            plan = RowPlan(order.tolist(), np.r_[starts[1:], r.size].astype(int).tolist() if r.size else [],
                           g[starts].tolist(), None if direct else group_rows, group_of.tolist(),
                           bool(np.array_equal(order, np.arange(order.size))),
                           np.ascontiguousarray(order, dtype=np.int64),
                           np.ascontiguousarray(np.r_[starts[1:], r.size] if r.size else [], dtype=np.int64),
                           np.ascontiguousarray(g[starts], dtype=float),
                           np.ascontiguousarray(group_rows, dtype=np.int64))
            self._plans[key] = plan
        return plan

    def __call__(self, elements: list[mpz], gain: np.ndarray, group: Group, limit: int | None = None) -> np.ndarray:
        """ψ (``n_rows`` floats) from one element of Z_p per entry; ``gain`` is each entry's gain; a group's sum
        beyond ``limit`` is refused (see :meth:`finish`)."""
        if len(elements) != self.rows.size:
            raise ValueError(f"{len(elements)} elements for {self.rows.size} entries")
        plan = self.plan(gain)
        k = centred(elements, group)  # still in integers
        if not plan.in_order:
            k = [k[e] for e in plan.order]
        return self.finish([sum(k[a:b]) for a, b in zip([0, *plan.ends], plan.ends)], plan, limit)

    def finish(self, sums: list[int], plan: RowPlan, limit: int | None = None) -> np.ndarray:
        """ψ from each group's integer sum. With ``limit`` (the largest |sum| that entries within their magnitude
        bounds can give), a sum beyond it is refused: it can only come from an altered product, and it would
        otherwise be decoded as a wrong value (or not fit a float at all)."""
        if limit is not None and any(abs(s) > limit for s in sums):
            raise PlaintextOverflowError("a decoded magnitude is beyond the headroom of its products",
                                         "the products were altered")
        values = [float(s) / g for s, g in zip(sums, plan.gains)]
        if plan.rows is None:
            return np.array(values, dtype=float)
        return np.bincount(plan.rows, weights=values, minlength=self.n_rows)


def headroom_bits(group: Group, factors: Iterable[tuple[float, float]]) -> float:
    """Bits left in the plaintext space for a product of encodings, each factor given as (gain, bound).

    A product decodes correctly while |k_1 k_2 ...| < q; the result is log2(q) - Σ log2(bound on |k_i|).
    Negative means the product can overflow and must be refused.
    """
    used = sum(float(integer_bound_bits(np.float64(g), np.float64(b))) for g, b in factors)
    return group.log2_q - used
