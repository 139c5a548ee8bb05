"""Every fast path decrypts exactly what the reference path decrypts, including every fallback."""

from __future__ import annotations

import gmpy2
import numpy as np
import pytest
from gmpy2 import mpz
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import whole_products

from encmc_cli.sim import design
from encmc_cli.crypto.fast.decplus import HintBook
from encmc_cli.roles.controller import ControllerSide
from encmc_cli.roles.plant import LoopOptions, PlantSide

from encmc_cli.crypto.fast import limbs
from encmc_cli.crypto.fast.limbs import Field
from encmc_cli.crypto.elgamal import CipherArray, SecondComponents
from encmc_cli.crypto.encoding import RowSums, encode
from encmc_cli.crypto.fast.pool import Encryptor
from encmc_cli.errors import PlaintextOverflowError, SafeStop
from encmc_cli.crypto.fast.tables import FixedBaseTable, batch_invert
from encmc_cli.sim.scenarios import get_scenario
from encmc_cli.loops.saving import run_saving

# bounds of the crypto checks' tests: wide, so that the random signals below decode within them (the robot's
# own limits, 0.2 A and 10 rad/s, are the subject of tests/roles/test_limits.py)
BOUNDS = get_scenario("free").override({"bounds.current": 20.0, "bounds.omega": 50.0}).bounds.own(
    design.ControllerParameters())
needs_c = pytest.mark.skipif(limbs.native is None, reason="the C part was not built here")


@given(e=st.integers(min_value=0, max_value=2**224 - 1), window=st.sampled_from([1, 5, 8, 10]))
def test_fixed_base_power_is_powmod(sk2048, e: int, window: int) -> None:
    pk = sk2048.public
    table = FixedBaseTable(pk.h, pk.group.p, 224, window)
    assert table.pow(e) == gmpy2.powmod(pk.h, e, pk.group.p)


def test_fixed_base_refuses_long_exponents(sk128) -> None:
    table = FixedBaseTable(sk128.public.group.g, sk128.public.group.p, 16, 4)
    with pytest.raises(ValueError, match="longer"):
        table.pow(1 << 16)
    with pytest.raises(ValueError, match="longer"):
        table.powers([3, 1 << 16])


_TABLES: dict = {}


def _table_pair(sk, window: int) -> tuple[FixedBaseTable, FixedBaseTable]:
    """The same table in C and in Python (built once per key and window: hypothesis asks many times)."""
    key = (sk.public.group.p, window)
    if key not in _TABLES:
        pk = sk.public
        c_table = FixedBaseTable(pk.h, pk.group.p, pk.exponent_bits, window)
        py_table = FixedBaseTable(pk.h, pk.group.p, pk.exponent_bits, window, Field(pk.group.p, use_native=False))
        assert np.array_equal(c_table.table, py_table.table)  # the same Montgomery-form table, entry by entry
        _TABLES[key] = (c_table, py_table)
    return _TABLES[key]


@needs_c
@given(data=st.data(), window=st.sampled_from([1, 3, 8, 10]), inverses=st.booleans())
def test_native_powers_equal_the_python_table_and_powmod(sk, data, window: int, inverses: bool) -> None:
    """The C table (Montgomery form, batch inverses) gives the Python table's powers and gmpy2's powmod,
    for exponents 0, 1, the largest the table takes, and anything between."""
    pk = sk.public
    c_table, py_table = _table_pair(sk, window)
    assert c_table.field.native is not None and py_table.field.native is None
    top = 2**pk.exponent_bits - 1
    exponents = data.draw(st.lists(st.one_of(st.integers(0, top), st.sampled_from([0, 1, top])), max_size=12))
    got = c_table.powers(exponents, inverses)
    assert got == py_table.powers(exponents, inverses)
    p = pk.group.p
    assert got[:: 2 if inverses else 1] == [gmpy2.powmod(pk.h, e, p) for e in exponents]
    if inverses:
        assert all(x * y % p == 1 for x, y in zip(got[0::2], got[1::2]))


@given(values=st.lists(st.integers(min_value=1, max_value=2**127), min_size=0, max_size=20))
def test_batch_invert(sk128, values: list[int]) -> None:
    p = sk128.public.group.p
    xs = [mpz(v) % (p - 1) + 1 for v in values]
    assert batch_invert(xs, p) == [gmpy2.invert(x, p) for x in xs]


@pytest.mark.parametrize("worker", [False, True])
def test_encryptor_ciphertexts_and_hints(sk, worker: bool) -> None:
    enc = Encryptor(sk.public, worker=worker)
    try:
        p = sk.public.group.p
        elements = [gmpy2.powmod(mpz(3 + n), 2, p) for n in range(40)]
        if worker:
            enc.refill(0)  # drain what the worker made so far
        field = sk.public.group.field
        c1, c2, hints = (field.to_ints(x) for x in enc.encrypt_elements(elements))
        assert sk.decrypt_elements(c1, c2) == elements
        assert hints == [gmpy2.invert(gmpy2.powmod(c, sk.s, p), p) for c in c1]
        assert len(set(c1)) == len(c1)  # every triple used once
        assert enc.refill(10) >= 10
    finally:
        enc.close()
    assert enc._process is None


@pytest.fixture(scope="module")
def encryptors(sk128, sk2048):
    made = {bits: Encryptor(key.public) for bits, key in ((128, sk128), (2048, sk2048))}
    yield made
    for enc in made.values():
        enc.close()


_SIGNAL = st.one_of(st.floats(-1e3, 1e3, allow_nan=False), st.sampled_from([0.0, -0.0, 1e-9, -1e-9, 0.5e-6]),
                    st.floats(-4.7e12, 4.7e12, allow_nan=False))  # the last: |γ x| across 2^62 at γ = 1e6


@settings(max_examples=60, deadline=None)
@given(bits=st.sampled_from([128, 2048]), values=st.lists(_SIGNAL, min_size=1, max_size=20),
       gain=st.sampled_from([1.0, 1e3, 1e6, 1e9]))
def test_encrypt_values_is_encode_then_encrypt_exactly(encryptors, sk128, sk2048, bits: int, values: list[float],
                                                      gain: float) -> None:
    """The plant side's C encoder (with its own Jacobi symbols) gives the reference encoder's elements, bit for bit,
    ties of rint and negative values included; what it does not take (|γ x| >= 2^62) goes to the reference."""
    sk = sk128 if bits == 128 else sk2048
    enc, group = encryptors[bits], sk.public.group
    x = np.array(values)
    data, hints = enc.encrypt_values(x, np.full(x.shape, gain))
    c1, c2 = group.field.to_ints(data[:, 0]), group.field.to_ints(data[:, 1])
    assert sk.decrypt_elements(c1, c2) == encode(x, np.full(x.shape, gain), group)
    assert group.field.to_ints(hints) == [gmpy2.invert(gmpy2.powmod(c, sk.s, group.p), group.p) for c in c1]


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, 1e300])
def test_encrypt_values_refuses_what_encode_refuses(encryptors, bad: float) -> None:
    with pytest.raises(PlaintextOverflowError):
        encryptors[128].encrypt_values(np.array([1.0, bad]), np.array([1e6, 1e6]))


def test_the_c_encoder_searches_past_non_residues_in_the_reference_order(sk128, encryptors) -> None:
    """k, k+1, k-1, k+2, ...: found values whose neighbours are non-residues on either side, and 0 (not in G)."""
    group = sk128.public.group
    p = group.p
    ks = [k for k in range(-3000, 3000) if gmpy2.jacobi(k % p, p) != 1
          and gmpy2.jacobi((k + 1) % p, p) != 1][:10]
    assert len(ks) >= 5
    x = np.array([0.0, *map(float, ks)])
    data, _ = encryptors[128].encrypt_values(x, np.ones(x.shape))
    decrypted = sk128.decrypt_elements(group.field.to_ints(data[:, 0]), group.field.to_ints(data[:, 1]))
    assert decrypted == encode(x, np.ones(x.shape), group)


def test_top_up_adds_a_few_triples_at_a_time_up_to_its_target(sk128) -> None:
    """Idle-time work must stay short: four triples a call at most, never beyond the target."""
    enc = Encryptor(sk128.public, worker=False)
    assert [enc.top_up(6) for _ in range(3)] == [4, 6, 6]


def test_a_period_prepared_ahead_makes_no_randomness_in_its_step(sk128, monkeypatch) -> None:
    """Off the wall clock the loop prepares each period's triples before it (randomness_ahead): both arms' plant
    sides on one encryptor need 18 together, and their sends then make none; a second period needs 18 more."""
    from encmc_cli.crypto.fast import pool
    from encmc_cli.roles.plant import randomness_ahead

    enc = Encryptor(sk128.public, worker=False)
    plants = [PlantSide(sk128, 1e6, BOUNDS, LoopOptions(worker=False), encryptor=enc) for _ in range(2)]
    made: list[int] = []
    real = pool.fresh_triples
    monkeypatch.setattr(pool, "fresh_triples", lambda pk, tables, n: made.append(n) or real(pk, tables, n))
    ahead = randomness_ahead(plants)
    rng = np.random.default_rng(0)
    for _ in range(2):
        ahead()
        assert enc._pooled >= 18 and sum(made) >= 18
        before = list(made)
        for plant in plants:
            plant.send(rng.uniform(-0.1, 0.1, 9))
        assert made == before  # the period's encryptions took what was prepared
    assert randomness_ahead([PlantSide(None, 1e6, BOUNDS)]) is None  # the plaintext loop has nothing to prepare
    enc.close()


def _loop_pair(sk, options: LoopOptions, hints: HintBook | None = None):
    plant = PlantSide(sk, 1e6, BOUNDS, options, hints)
    ctrl = ControllerSide(*plant.parameters(design.controller_matrix(), 1e6))
    return plant, ctrl


def _reference(sk, products: CipherArray, plant: PlantSide) -> np.ndarray:
    """ψ by the reference decryption; asserts first that the plant side's Dec gave exactly its elements."""
    elements = sk.decrypt_elements(products.c1, products.c2)
    counted = plant.full_decryptions  # the tests count the fallbacks of the receive() under test, not of this
    assert plant.decrypt_products(products) == elements
    plant.dec_plus.full_decryptions = counted
    return RowSums(plant.rows, 8)(elements, products.gain, products.group)


def _rerandomize(sk, products: CipherArray, entries: list[int]) -> CipherArray:
    """Multiply the chosen entries by a fresh Enc(1): same plaintext, different c1 (what a re-randomizing
    controller side would send)."""
    p = sk.public.group.p
    c1, c2 = list(products.c1), list(products.c2)
    ones = sk.public.encrypt_elements([mpz(1)] * len(entries))
    for n, e in enumerate(entries):
        c1[e] = c1[e] * ones[0][n] % p
        c2[e] = c2[e] * ones[1][n] % p
    return CipherArray(products.group, c1, c2, products.shape, products.gain, products.magnitude_bits)


#: examples of the property tests whose every example decrypts 88 products by the reference path (about 0.17 s at
#: 2048 bits): 40 keep the suite in its budget; the 128-bit runs cover the same code paths in more of them
HEAVY = settings(max_examples=40)


@HEAVY
@given(seed=st.integers(0, 2**32 - 1), tampered=st.lists(st.integers(0, 87), max_size=12, unique=True))
def test_fast_dec_plus_equals_reference_even_when_c1_differs(sk, seed: int, tampered: list[int]) -> None:
    rng = np.random.default_rng(seed)
    plant, ctrl = _loop_pair(sk, LoopOptions())
    own = plant.send(rng.uniform(-0.5, 0.5, 9) * np.minimum(BOUNDS, 1))
    other = PlantSide(sk, 1e6, BOUNDS).send(rng.uniform(-0.5, 0.5, 9))[[5, 7]]  # no shared hints
    honest = whole_products(ctrl, own, other)
    assert np.array_equal(ctrl.products(own, other).data, honest.data[:, 1])  # what the controller side sends
    products = _rerandomize(sk, honest, tampered)
    before = plant.full_decryptions
    # Dec+ from hints (behind the plant side's exact check of the products) is exact whatever it is given
    assert np.array_equal(plant.dec_plus(products), _reference(sk, products, plant))
    # the other arm's two columns have no hints; each tampered entry outside a column's first is decrypted alone
    assert plant.full_decryptions > before
    if tampered:  # receive refuses re-randomized products as a deviation; the honest ones give the same ψ
        with pytest.raises(SafeStop, match="not Enc"):  # c2 h^t: a deviation
            plant.receive(SecondComponents.of(products), other)
    assert np.array_equal(plant.receive(SecondComponents.of(honest), other), _reference(sk, honest, plant))


@needs_c
@HEAVY
@given(seed=st.integers(0, 2**32 - 1), tampered=st.lists(st.integers(0, 87), max_size=12, unique=True),
       scaled=st.booleans())
def test_native_dec_plus_equals_the_python_path(sk, seed: int, tampered: list[int], scaled: bool,
                                                monkeypatch) -> None:
    """The C Dec+ and the Python one give the same ψ, bit for bit: tampered entries (also a column's first,
    which moves the whole column to full decryptions), foreign columns, and columns of another gain (a
    scaled archive's) that split a row into two groups."""
    rng = np.random.default_rng(seed)
    plant, ctrl = _loop_pair(sk, LoopOptions())
    own = plant.send(rng.uniform(-0.5, 0.5, 9) * np.minimum(BOUNDS, 1))
    other = PlantSide(sk, 1e9 if scaled else 1e6, BOUNDS).send(rng.uniform(-0.5, 0.5, 9))[[5, 7]]
    products = _rerandomize(sk, whole_products(ctrl, own, other), tampered)
    fast = plant.dec_plus(products)
    counted = plant.full_decryptions
    with monkeypatch.context() as m:
        m.setattr(limbs, "native", None)
        assert np.array_equal(plant.dec_plus(products), fast)
    assert plant.full_decryptions == 2 * counted
    assert np.array_equal(fast, _reference(sk, products, plant))


def test_hints_are_shared_on_one_plant_and_not_across_plants(sk128) -> None:
    rng = np.random.default_rng(0)
    book = HintBook()
    leader, ctrl = _loop_pair(sk128, LoopOptions(), book)
    follower = PlantSide(sk128, 1e6, BOUNDS, LoopOptions(), book)
    own, other = leader.send(rng.uniform(-0.1, 0.1, 9)), follower.send(rng.uniform(-0.1, 0.1, 9))[[5, 7]]
    products = ctrl.products(own, other)
    assert np.array_equal(leader.receive(products, other),
                          _reference(sk128, whole_products(ctrl, own, other), leader))
    assert leader.full_decryptions == 0  # every column had a hint
    stranger, ctrl2 = _loop_pair(sk128, LoopOptions())
    mine = stranger.send(np.zeros(9))
    products = ctrl2.products(mine, other)
    assert np.array_equal(stranger.receive(products, other),
                          _reference(sk128, whole_products(ctrl2, mine, other), stranger))
    assert stranger.full_decryptions == 2  # one exponentiation per foreign column


def test_an_old_ciphertext_finds_no_hint_and_an_old_reply_is_refused(sk128) -> None:
    plant, ctrl = _loop_pair(sk128, LoopOptions())
    first = plant.send(np.full(9, 0.01))
    plant.send(np.full(9, 0.02))  # the next step replaces this side's hints
    products = ctrl.products(first, first[[5, 7]])
    with pytest.raises(SafeStop, match="not Enc"):  # the last step's reply, for this step: refused
        plant.receive(products, first[[5, 7]])
    assert plant.full_decryptions == 0  # refused before anything was decrypted
    whole = whole_products(ctrl, first, first[[5, 7]])
    assert np.array_equal(plant.dec_plus(whole), _reference(sk128, whole, plant))
    assert plant.full_decryptions == 11  # Dec+ from hints finds none for them: every column in full


def test_sparse_multiplies_only_nonzero_entries(sk128) -> None:
    phi = design.controller_matrix()
    plant, ctrl = _loop_pair(sk128, LoopOptions(sparse=True))
    assert ctrl.phi.size == int(np.count_nonzero(phi)) == 35
    xi_own = np.array([0.01, 0.2, 0.03, 0.01, 0.2, 0.4, 1.0, 0.005, 0.001])
    other = np.array([0.41, -0.004])
    sent = PlantSide(sk128, 1e6, BOUNDS).send(np.concatenate([np.zeros(5), [other[0], 0, other[1], 0]]))[[5, 7]]
    psi = plant.receive(ctrl.products(plant.send(xi_own), sent), sent)
    xi = np.concatenate([xi_own, other])[[0, 1, 2, 3, 4, 9, 5, 6, 10, 7, 8]]
    assert np.allclose(psi, phi @ xi, atol=1e-3)


def test_fast_loop_is_bitwise_the_reference_loop(sk128) -> None:
    scenario = get_scenario("contact").override({"duration": 6.0})
    fast = run_saving(scenario, sk128)[0]
    reference = run_saving(scenario, sk128, options=LoopOptions(fast=False))[0]
    separate = run_saving(scenario, sk128, options=LoopOptions(shared_plant=False, worker=True))[0]
    for name in ("theta_l", "theta_f", "tau_hat_l", "tau_hat_f", "current_l"):
        assert np.array_equal(fast[name], reference[name]) and np.array_equal(separate[name], reference[name])
