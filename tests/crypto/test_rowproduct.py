"""The scale arithmetic: every split between this process and the worker gives exactly c * factor mod p."""

from __future__ import annotations

import os
import random

import numpy as np
import pytest
from gmpy2 import mpz
from hypothesis import given, settings
from hypothesis import strategies as st

from encmc_cli.crypto import secret
from encmc_cli.memory import format as fmt, reader, writer
from encmc_cli.crypto import elgamal
from encmc_cli.crypto.fast import limbs
from encmc_cli.crypto.fast.limbs import Field
from encmc_cli.crypto.fast.rowproduct import RowMultiplier, multiply_bytes, multiply_bytes_python
from encmc_cli.errors import EncmcError


def _residues(pk, n: int, seed: int) -> list[mpz]:
    rng = random.Random(seed)
    return [mpz(rng.randrange(1, int(pk.group.p))) for _ in range(n)]


def _packed(values: list[mpz], w: int) -> bytes:
    return b"".join(int(v).to_bytes(w, "big") for v in values)


def _expected(values: list[mpz], factor: mpz, p: mpz, w: int) -> bytes:
    return _packed([v * factor % p for v in values], w)


@given(seed=st.integers(0, 2**32 - 1), sizes=st.lists(st.integers(0, 40), min_size=1, max_size=5))
def test_multiply_bytes_is_the_modular_product(sk, seed: int, sizes: list[int]) -> None:
    pk = sk.public
    w = fmt.width(pk)
    values = _residues(pk, sum(sizes), seed)
    factor = _residues(pk, 1, seed + 1)[0]
    for multiply in (multiply_bytes, multiply_bytes_python):
        assert multiply(_packed(values, w), factor, pk.group.p, w) == _expected(values, factor, pk.group.p, w)


needs_native = pytest.mark.skipif(limbs.native is None, reason="the C part was not built here")


@needs_native
@settings(max_examples=300)
@given(data=st.data(), bits=st.sampled_from([61, 64, 127, 128, 129, 1000, 1024, 2047, 2048, 3072]))
def test_native_products_equal_python_for_every_width_and_modulus(data, bits: int) -> None:
    """The C rows (byte-swapped whole words, or byte by byte where the width is not whole words) give Python's
    bytes for every odd modulus, also for stored residues >= p."""
    p = data.draw(st.integers(2 ** (bits - 1), 2**bits - 1)) | 1
    w = (p.bit_length() + 7) // 8 + data.draw(st.sampled_from([0, 0, 1]))
    w = min(w, 8 * ((p.bit_length() + 63) // 64))  # rows never wider than p's words
    residues = data.draw(st.lists(st.one_of(st.integers(0, p - 1), st.integers(0, 2 ** (8 * w) - 1),
                                            st.sampled_from([0, 1, p - 1])), max_size=12))
    factor = data.draw(st.integers(0, p - 1))
    raw = b"".join(r.to_bytes(w, "big") for r in residues)
    assert multiply_bytes(raw, mpz(factor), mpz(p), w) == multiply_bytes_python(raw, mpz(factor), mpz(p), w)


@needs_native
def test_native_refuses_malformed_rows() -> None:
    field = Field(2**61 - 1)
    factor = field.to_mont(field.from_ints([3]))
    with pytest.raises(ValueError):
        limbs.native.scale_rows(b"\x01" * 15, factor, field.p, field.mod, 8)  # not whole rows
    with pytest.raises(ValueError):
        limbs.native.scale_rows(b"\x01" * 16, factor[:, :0], field.p, field.mod, 8)  # factor of another width
    with pytest.raises(ValueError):
        limbs.native.scale_rows(b"\x01" * 18, factor, field.p, field.mod, 9)  # rows wider than p's words
    with pytest.raises(ValueError):
        limbs.native.scale_rows(b"\x01" * 16, factor, field.p, (field.ninv + 2, field.kernel), 8)  # a wrong -1/p


@pytest.fixture(scope="module")
def worker_multiplier(sk2048):
    """One worker for the module's examples (starting a process per hypothesis example would dominate)."""
    pk = sk2048.public
    factors = _residues(pk, 4, 7)
    with RowMultiplier(factors, pk.group.p, fmt.width(pk), worker=True) as m:
        yield m


@settings(max_examples=40)
@given(seed=st.integers(0, 2**32 - 1), sizes=st.lists(st.integers(0, 300), min_size=1, max_size=4),
       share=st.floats(0.0, 1.0))
def test_worker_split_gives_the_serial_bytes(sk2048, worker_multiplier, seed: int, sizes: list[int],
                                             share: float) -> None:
    pk = sk2048.public
    w = fmt.width(pk)
    m = worker_multiplier
    assert m.parallel
    m.share = share  # any split, including all rows on one side; the rebalancing moves it again afterwards
    values = [_residues(pk, n, seed + k) for k, n in enumerate(sizes)]
    jobs = [(k % 4, _packed(v, w)) for k, v in enumerate(values)]
    got = m.multiply(jobs)
    assert got == [_expected(v, m.factors[k % 4], pk.group.p, w) for k, v in enumerate(values)]
    assert 0.0 <= m.share <= 1.0


def test_pipelined_blocks_and_blocks_larger_than_the_mapping(sk2048) -> None:
    """submit/collect in a pipeline; a block whose worker share does not fit the mapping is computed here."""
    pk = sk2048.public
    w = fmt.width(pk)
    factors = _residues(pk, 2, 3)
    with RowMultiplier(factors, pk.group.p, w, capacity=50 * w, worker=True) as m:
        for n in (10, 200, 30, 0, 75):  # 200 rows: the worker's share is over 50 rows, so no worker this time
            values = _residues(pk, n, n)
            m.submit([(0, _packed(values, w)), (1, _packed(values[::-1], w))])
            assert m.collect() == [_expected(values, factors[0], pk.group.p, w),
                                   _expected(values[::-1], factors[1], pk.group.p, w)]
        with pytest.raises(RuntimeError):
            m.collect()


def test_a_worker_that_dies_is_one_clear_error(sk128) -> None:
    pk = sk128.public
    w = fmt.width(pk)
    m = RowMultiplier([mpz(3)], pk.group.p, w, worker=True)
    os.kill(m._process.pid, 9)
    m._process.join(5)
    with pytest.raises(EncmcError, match="worker process stopped"):
        m.multiply([(0, _packed(_residues(pk, 20, 1), w))])
    m.close()  # closing again after the failure is harmless
    assert not m.parallel


def test_scaled_archive_is_the_same_with_and_without_the_worker(tmp_path, sk128) -> None:
    """End to end through scale_archive: the worker changes nothing in the stored ciphertexts."""
    from encmc_cli.memory.edits import scale_archive

    pk = sk128.public
    block = elgamal.encrypt(pk, np.linspace(-1, 1, 700), 1e6, bound=3.2)
    rows = fmt.to_rows(block.c1, block.c2, fmt.width(pk))
    specs = [fmt.SignalSpec("theta", 0, "rad", "", 1e6, 3.2, float(np.log2(3.2e6 + 257))),
             fmt.SignalSpec("tau_ext", 1, "N m", "", 1e6, 2, float(np.log2(2e6 + 257)))]
    n = 2500  # several blocks of 1024 and a short last one
    session = {"scenario": "free", "Ts": 0.02, "steps": n, "phi_magnitude_bits": 25.6, "gain_phi": 1e6}
    src = tmp_path / "src.h5"
    writer.write_archive(src, pk, session, specs, [],
                    ({"theta": rows[: min(700, n - i)], "tau_ext": rows[::-1][: min(700, n - i)]}
                     for i in range(0, n, 700)))
    stored = {}
    for worker in (False, True):
        out = tmp_path / f"scaled-{worker}.h5"
        with reader.open_archive(src) as a:
            scale_archive(a, (2.0, -0.5), out, worker=worker)
        with reader.open_archive(out) as a:
            stored[worker] = {name: a._f[f"signals/{name}/ciphertext"][()] for name in a.signals}
    for name in ("theta", "tau_ext"):
        assert stored[False][name].shape == (n, 2, fmt.width(pk))
        # the two runs draw different Enc(α), so compare what the ciphertexts decrypt to
        for worker in (False, True):
            c1, c2 = fmt.from_rows(stored[worker][name])
            # magnitude bound of the scaled rows: stored bits + α bits (|α| <= 10 at γ_α = 1e6)
            bits = float(np.log2(3.2e6 + 257) + np.log2(10e6 + 257))
            values = secret.decrypt(sk128, elgamal.CipherArray(pk.group, c1, c2, (n,), 1e12, bits))
            source = np.concatenate([np.linspace(-1, 1, 700)[:: 1 if name == "theta" else -1]] * 4)[:n]
            factor = 2.0 if name == "theta" else -0.5
            assert np.allclose(values, factor * source, atol=1e-4)
