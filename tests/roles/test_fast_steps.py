"""A step's three operations in a few C calls each are shortcuts, never a second set of rules.

- The plant side's receive (``HintDecPlus.usual_psi``): whatever arrives from the controller side,
  :meth:`PlantSide.receive` must give what the reference sequence of checks and Dec+ gives: the same ψ bit for
  bit, or the same SafeStop. These tests tamper with one thing at a time (a component, a re-randomization, a
  gain, a magnitude bound, a missing hint, a bound on ψ) on a plant side that has the usual step ready, and
  compare the two.
- The plant side's send (bounds, eq. (1), Enc and the hints): the reference encoding, the hints HintBook.put
  keeps, the reference SafeStop.
- The controller side's ⊗ (``JoinedProducts.try_times``): the products and metadata of :meth:`Multiplier.times`
  on the joined operands, and its errors.

Each also checks that the shortcut is really taken where nothing is wrong (one that never ran would pass every
other test).
"""

from __future__ import annotations

import dataclasses

import gmpy2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from encmc_cli.loops.arms import joint_bounds
from encmc_cli.crypto import elgamal
from encmc_cli.crypto.elgamal import CipherArray, SecondComponents
from encmc_cli.crypto.encoding import encode
from encmc_cli.crypto.fast.decplus import HintBook
from encmc_cli.crypto.fast.steps import UsualDecPlus
from encmc_cli.errors import PlaintextOverflowError, SafeStop
from encmc_cli.roles.controller import ControllerSide
from encmc_cli.roles.plant import DEVIATED, LoopOptions, PlantSide
from encmc_cli.sim import design
from encmc_cli.sim.scenarios import get_scenario

BOUNDS = joint_bounds(get_scenario("free"))


def _loop_step(sk, seed: int = 0):
    """Both arms' plant sides sharing their hints (the default loop), the leader's controller side, and the
    products of one step after the leader's plant side decrypted an earlier step's (so that it keeps their plan)."""
    rng = np.random.default_rng(seed)
    leader = PlantSide(sk, 1e6, BOUNDS, LoopOptions(worker=False))
    follower = PlantSide(sk, 1e6, BOUNDS, LoopOptions(worker=False), hints=leader.hints)
    ctrl = ControllerSide(*leader.parameters(design.controller_matrix(), 1e6))

    def step():
        own = leader.send(rng.uniform(-0.1, 0.1, 9))
        other = follower.send(rng.uniform(-0.1, 0.1, 9))[[5, 7]]
        return ctrl.products(own, other), other

    leader.receive(*step())
    return (leader, follower, *step())


def _outcome(run):
    try:
        return "psi", run().tobytes()
    except SafeStop as stop:
        return "stop", str(stop)


def _reference(plant: PlantSide, products, other) -> tuple[str, object]:
    """What receive gives without the usual step: the reference sequence (the plan it keeps is put back)."""
    kept, plant.dec_plus._usual = plant.dec_plus._usual, None
    try:
        return _outcome(lambda: plant.receive(products, other))
    finally:
        plant.dec_plus._usual = kept


def _usual(plant: PlantSide, products, other):
    """The one-call Dec+ of ``products`` against the columns ``other`` completes (None: it declines, or the plant
    side declines before it: no columns)."""
    columns = plant._sent_columns(other)
    if columns is None:
        return None
    return plant.dec_plus.usual_psi(products, plant._secret_key.public.group.log2_q, plant.psi_bounds, columns)


def _same_as_reference(plant: PlantSide, products, other) -> tuple[str, object]:
    expected = _reference(plant, products, other)
    shortcut = _usual(plant, products, other)
    if shortcut is not None:  # the shortcut may decline anything; what it gives must be the reference's ψ
        assert expected == ("psi", shortcut.tobytes())
    assert _outcome(lambda: plant.receive(products, other)) == expected
    return expected


def _with_data(products: SecondComponents, data: np.ndarray, gain=None, bits=None) -> SecondComponents:
    return SecondComponents(products.group, data, products.shape, products.gain if gain is None else gain,
                            products.magnitude_bits if bits is None else bits)


@pytest.mark.parametrize("bits", [64, 128, 2048])
def test_the_usual_step_is_taken_and_gives_the_reference_psi(bits: int, sk128, sk2048) -> None:
    """At every size, the smallest too (one limb, q near 2^63: Φ_e ξ_j integers nearest to q)."""
    from encmc_cli.crypto import secret

    sk = {64: None, 128: sk128, 2048: sk2048}[bits] or secret.generate(64)
    plant, _, products, other = _loop_step(sk)
    psi = _usual(plant, products, other)
    assert psi is not None
    assert _reference(plant, products, other) == ("psi", psi.tobytes())
    before = plant.full_decryptions
    assert np.array_equal(plant.receive(products, other), psi) and plant.full_decryptions == before


def test_the_one_call_receive_takes_the_usual_products_and_declines_other_kinds(sk128, monkeypatch) -> None:
    """The plant side's receive of the usual step is the one C call; the strategy declines what is not a
    CipherArray of the plant side's own group object (the reference receive then decides about it)."""
    plant, _, products, other = _loop_step(sk128)
    strategy = UsualDecPlus(plant.dec_plus, products.group)
    columns = plant._sent_columns(other)
    psi = strategy.try_receive(products, plant.psi_bounds, columns)
    assert psi is not None and _reference(plant, products, other) == ("psi", psi.tobytes())
    stranger = dataclasses.replace(products.group)  # the same numbers, another object
    assert strategy.try_receive(SecondComponents(stranger, products.data, products.shape, products.gain,
                                                 products.magnitude_bits), plant.psi_bounds, columns) is None
    assert strategy.try_receive([products], plant.psi_bounds, columns) is None
    whole = plant._honest.times(elgamal.concatenate([plant._sent, other]))  # the whole products of this step
    assert strategy.try_receive(whole, plant.psi_bounds, columns) is None  # whole ciphertexts: not a reply
    plant, _, products, other = _loop_step(sk128, seed=1)
    calls = []
    usual = plant.dec_plus.usual_psi
    monkeypatch.setattr(plant.dec_plus, "usual_psi", lambda *args: calls.append(1) or usual(*args))
    plant.receive(products, other)
    assert calls == [1]  # the receive took its one-call step


@given(entry=st.integers(0, 87), limb=st.integers(0, 1),
       value=st.sampled_from([0, 1, 2, (1 << 64) - 1]) | st.integers(0, (1 << 64) - 1))
def test_an_altered_limb_gives_what_the_reference_gives(sk128, entry: int, limb: int, value: int) -> None:
    plant, _, products, other = _loop_step(sk128)
    data = products.data.copy()
    data[entry, limb] = value
    _same_as_reference(plant, _with_data(products, data), other)


@pytest.mark.parametrize("value", ["0", "p", "p+1", "R-1", "p-c"])
@pytest.mark.parametrize("entry", [0, 5, 87])
def test_a_component_outside_1_to_p_minus_1_or_outside_g_gives_the_reference_safe_stop(
        sk128, value: str, entry: int) -> None:
    plant, _, products, other = _loop_step(sk128)
    group = sk128.public.group
    c2 = list(products.c2)
    c2[entry] = {"0": 0, "p": group.p, "p+1": group.p + 1, "R-1": group.field.limit - 1,
                 "p-c": group.p - c2[entry]}[value]
    kind, text = _same_as_reference(plant, _with_data(products, group.field.from_ints(c2)), other)
    # p - c2 is a valid-looking component of -m: refused as a deviation from the honest product, whatever m is
    assert kind == "stop"
    assert ("outside 1..p-1" in text) if value in ("0", "p", "p+1", "R-1") else (DEVIATED in text)


@pytest.mark.parametrize("bits", [128, 2048])
@pytest.mark.parametrize("entry", [0, 5, 40, 87])
def test_a_re_randomized_product_is_refused_as_a_deviation(bits: int, entry: int, sk128, sk2048) -> None:
    """c2 h^t, what a re-randomization (c1 g^t, c2 h^t) leaves the controller side to send: with the plant side's
    own c1 it decrypts to another plaintext, and is refused as a deviation, so that a stop never depends on the
    plaintext (a controller side free to re-encrypt could send Enc(guess))."""
    sk = sk128 if bits == 128 else sk2048
    plant, _, products, other = _loop_step(sk)
    group, h = sk.public.group, sk.public.h
    c2 = list(products.c2)
    c2[entry] = c2[entry] * h % group.p
    altered = _with_data(products, group.field.from_ints(c2))
    assert _usual(plant, altered, other) is None
    assert _same_as_reference(plant, altered, other) == ("stop", str(SafeStop("products", DEVIATED)))
    assert plant.receive(products, other) is not None  # the honest products of the same step still pass


@given(entry=st.integers(0, 87), field=st.sampled_from(["gain", "bits"]),
       value=st.sampled_from([0.0, -1.0, 0.5, 2.0, 1e12, 1e300, float("nan"), float("inf"), -float("inf"),
                              127.0, 126.9, 200.0]))
def test_an_altered_gain_or_bound_gives_what_the_reference_gives(sk128, entry: int, field: str, value: float) -> None:
    plant, _, products, other = _loop_step(sk128)
    gain, bits = products.gain.copy(), products.magnitude_bits.copy()
    with np.errstate(over="ignore"):  # a gain times 1e300 is inf, which is one of the cases
        (gain if field == "gain" else bits)[entry] = value if field == "bits" or value in (0.0, -1.0) or value != value \
            else gain[entry] * value
    kind, text = _same_as_reference(plant, _with_data(products, products.data, gain, bits), other)
    assert kind == "stop"  # honest components with other metadata: a deviation too (it would rescale ψ)


@pytest.mark.parametrize("bits", [128, 2048])
def test_every_magnitude_bound_at_once_gives_what_the_reference_gives(bits: int, sk128, sk2048) -> None:
    """Every product claiming the same bound, from far too low to generous: none is the honest products' (whose
    bounds differ by column), so each is refused, by the shortcut and the reference alike, before any headroom
    limit is worked out from it; the honest bounds pass."""
    sk = sk128 if bits == 128 else sk2048
    plant, _, products, other = _loop_step(sk)
    kinds = set()
    for v in np.arange(30.0, 60.0, 0.05):
        kinds.add(_same_as_reference(plant, _with_data(products, products.data, None,
                                                       np.full(products.shape, v)), other))
    assert {kind for kind, _ in kinds} == {"stop"}
    assert _same_as_reference(plant, products, other)[0] == "psi"


def test_gains_the_plan_was_made_for_are_checked_again_in_c(sk128) -> None:
    """The plan's gains are ones the reference already accepted, so the C checks of gains (positive, finite, no
    NaN) are a second line: a plan kept for invalid gains must still make the shortcut decline."""
    plant, _, products, other = _loop_step(sk128)
    group = sk128.public.group
    _, bits, plan = plant.dec_plus._usual
    for value in (0.0, -1.0, float("inf"), float("nan")):
        gains = products.gain.copy()
        gains[7] = value
        plant.dec_plus._usual = gains.copy(), bits, plan
        assert plant.dec_plus.usual_psi(_with_data(products, products.data, gains), group.log2_q,
                                        plant.psi_bounds, plant._sent_columns(other)) is None


def test_bounds_on_psi_of_another_kind_give_what_the_reference_gives(sk128) -> None:
    plant, _, products, other = _loop_step(sk128)
    for bounds in (plant.psi_bounds.tolist(), plant.psi_bounds.astype(np.int64), plant.psi_bounds[:1],
                   plant.psi_bounds.astype(np.float32), np.repeat(plant.psi_bounds, 2)[::2]):
        plant.psi_bounds = bounds
        _same_as_reference(plant, products, other)


def test_gains_or_bounds_of_another_kind_give_what_the_reference_gives(sk128) -> None:
    plant, _, products, other = _loop_step(sk128)
    for gain, bits in ((products.gain.astype(np.float32), None), (None, products.magnitude_bits.astype(np.int64)),
                       (products.gain[::-1].copy()[::-1], None), (products.gain.reshape(8, 11), None),
                       (products.gain.astype(">f8"), None)):
        _same_as_reference(plant, _with_data(products, products.data, gain, bits), other)
    _same_as_reference(plant, _with_data(products, products.data.astype(np.float64)), other)
    _same_as_reference(plant, _with_data(products, np.asfortranarray(products.data)), other)


def test_a_missing_hint_gives_what_the_reference_gives(sk128) -> None:
    """The follower's slot cleared (as on a second plant computer): its columns are decrypted in full."""
    plant, follower, products, other = _loop_step(sk128)
    plant.hints.clear(follower._slot)
    group = sk128.public.group
    assert plant.dec_plus.usual_psi(products, group.log2_q, plant.psi_bounds, plant._sent_columns(other)) is None
    assert _same_as_reference(plant, products, other)[0] == "psi"


@pytest.mark.parametrize("row", range(8))
def test_a_psi_beyond_its_bound_gives_the_reference_safe_stop(sk128, row: int) -> None:
    plant, _, products, other = _loop_step(sk128)
    psi = plant.receive(products, other)
    plant.psi_bounds = plant.psi_bounds.copy()
    plant.psi_bounds[row] = abs(psi[row]) / 2
    kind, text = _same_as_reference(plant, products, other)
    assert kind == "stop" and "exceeds its declared bound" in text


def test_a_valid_ciphertext_of_a_huge_plaintext_gives_the_reference_safe_stop(sk128) -> None:
    plant, _, products, other = _loop_step(sk128)
    group = sk128.public.group
    big = sk128.public.encrypt_elements([gmpy2.powmod(group.g, 10**9 + 7, group.p)])
    c2 = list(products.c2)
    c2[12] = big[1][0]
    kind, text = _same_as_reference(plant, _with_data(products, group.field.from_ints(c2)), other)
    assert kind == "stop" and DEVIATED in text  # refused before it is decoded, so before any headroom check


# ---- the plant side's send: bounds, eq. (1), Enc and the hints in two C calls ----------------------------------

@pytest.mark.parametrize("bits", [128, 2048])
def test_send_in_c_encrypts_the_reference_encoding_and_keeps_exactly_the_hints_put_keeps(bits, sk128, sk2048) -> None:
    sk = sk128 if bits == 128 else sk2048
    plant = PlantSide(sk, 1e6, BOUNDS, LoopOptions(worker=False))
    values = np.random.default_rng(3).uniform(-0.1, 0.1, 9)
    taken = []
    original = plant._encryptor.encrypt_within
    plant._encryptor.encrypt_within = lambda *a: taken.append(original(*a)) or taken[-1]
    sent = plant.send(values)
    assert taken and taken[0] is not None  # the C send ran
    assert sk.decrypt_elements(sent.c1, sent.c2) == encode(values, plant._own_gains, sk.public.group)
    triples = taken[0][1]
    book = HintBook()
    book.put(book.new_slot(), sent.data[:, 0], triples[:, 2])
    assert plant.hints.table == book.table and len(plant.hints.table) == 9
    for c1, hint in zip(sent.c1, sk.inverse_powers(sent.c1)):  # each hint is c1^-s
        assert plant.hints.get(sent.group.field.from_ints([c1]).tobytes()) == sent.group.field.from_ints([hint]).tobytes()
    again = plant.send(values)  # the slot is replaced, not grown
    assert len(plant.hints.table) == 9 and plant.hints.get(sent.data[0, 0].tobytes()) is None
    assert plant.hints.get(again.data[0, 0].tobytes()) is not None


@pytest.mark.parametrize("entry", range(9))
@pytest.mark.parametrize("value", [1e9, -1e9, float("nan"), float("inf")])
def test_send_refuses_a_value_beyond_its_bound_as_the_reference_does(sk128, entry: int, value: float) -> None:
    plant = PlantSide(sk128, 1e6, BOUNDS, LoopOptions(worker=False))
    values = np.zeros(9)
    values[entry] = value
    with pytest.raises(SafeStop) as fast:
        plant.send(values)
    reference = PlantSide(sk128, 1e6, BOUNDS, LoopOptions(fast=False))
    with pytest.raises(SafeStop) as slow:
        reference.send(values)
    assert str(fast.value) == str(slow.value) and "exceeds its declared bound" in str(fast.value)
    assert plant.hints.table == {}  # nothing of a refused step is kept


def test_send_of_other_kinds_of_arrays_takes_the_reference_sequence(sk128) -> None:
    """A list, float32, a strided view: the same ciphertexts' plaintexts as the float64 array's."""
    plant = PlantSide(sk128, 1e6, BOUNDS, LoopOptions(worker=False))
    values = np.random.default_rng(4).uniform(-0.1, 0.1, 18)[::2]
    expected = encode(values, plant._own_gains, sk128.public.group)
    for form in (values, list(values), np.ascontiguousarray(values)):
        sent = plant.send(form)
        assert sk128.decrypt_elements(sent.c1, sent.c2) == expected and len(plant.hints.table) == 9


# ---- the controller side's ⊗ without joining [own; other] ----------------------------------------------------

def _operands(sk, seed: int = 0):
    rng = np.random.default_rng(seed)
    plant = PlantSide(sk, 1e6, BOUNDS, LoopOptions(worker=False))
    ctrl = ControllerSide(*plant.parameters(design.controller_matrix(), 1e6))
    return ctrl, plant.send(rng.uniform(-0.1, 0.1, 9)), plant.send(rng.uniform(-0.1, 0.1, 9))[[5, 7]]


def _same_products(a: CipherArray, b: CipherArray) -> None:
    assert a.group is b.group and a.shape == b.shape
    assert np.array_equal(a.data, b.data) and a.data.dtype == b.data.dtype
    assert a.gain.tobytes() == b.gain.tobytes() and a.magnitude_bits.tobytes() == b.magnitude_bits.tobytes()


@pytest.mark.parametrize("bits", [128, 2048])
def test_the_joined_products_are_those_of_the_joined_array(bits: int, sk128, sk2048) -> None:
    sk = sk128 if bits == 128 else sk2048
    ctrl, own, other = _operands(sk)
    multiplier = ctrl._multiplier
    expected = multiplier.times(elgamal.concatenate([own, other]))
    for _ in range(2):  # the second time from the metadata cache
        _same_products(ctrl.products(own, other), expected)
    assert len(ctrl._joined._known) == 1  # the one-call path ran (the joined one keeps no entry there)
    reference = ControllerSide(ctrl.phi, ctrl.cols, fast=False).products(own, other)  # gmpy2, one by one
    _same_products(reference, expected)


def test_operands_of_other_kinds_give_the_same_products(sk128) -> None:
    ctrl, own, other = _operands(sk128)
    expected = ctrl._multiplier.times(elgamal.concatenate([own, other]))
    strided = CipherArray.from_limbs(own.group, np.asfortranarray(own.data), own.shape, own.gain, own.magnitude_bits)
    broadcast = CipherArray(own.group, own.c1, own.c2, own.shape, float(own.gain[0]), own.magnitude_bits)
    for a in (strided, own):
        _same_products(ctrl.products(a, other), expected)
    _same_products(ctrl.products(broadcast, other),
                   ctrl._multiplier.times(elgamal.concatenate([broadcast, other])))
    metadata = CipherArray.from_limbs(other.group, other.data, other.shape, other.gain.astype(np.float32),
                                      other.magnitude_bits)
    _same_products(ctrl.products(own, metadata), ctrl._multiplier.times(elgamal.concatenate([own, metadata])))


def test_the_metadata_cache_tells_every_operand_apart(sk128) -> None:
    """Each half of the cache key matters: operands whose own or other gains and bounds differ get their own
    metadata, never the one cached for the first pair."""
    ctrl, own, other = _operands(sk128)
    ctrl.products(own, other)
    def like(a: CipherArray, gain: np.ndarray, bits: np.ndarray) -> CipherArray:
        return CipherArray.from_limbs(a.group, a.data, a.shape, gain, bits)

    for a, b in ((like(own, own.gain * 2, own.magnitude_bits), other),
                 (like(own, own.gain, own.magnitude_bits + 1), other),
                 (own, like(other, other.gain * 2, other.magnitude_bits)),
                 (own, like(other, other.gain, other.magnitude_bits + 1))):
        _same_products(ctrl.products(a, b), ctrl._multiplier.times(elgamal.concatenate([a, b])))
    assert len(ctrl._joined._known) == 5


def test_joined_products_refuse_what_times_refuses(sk128) -> None:
    ctrl, own, other = _operands(sk128)
    short = other[[0]]
    with pytest.raises(ValueError, match="cannot be gathered"):
        ctrl.products(own, short)
    wide = CipherArray.from_limbs(other.group, other.data, other.shape, other.gain, other.magnitude_bits + 200)
    with pytest.raises(PlaintextOverflowError) as joined:
        ctrl.products(own, wide)
    with pytest.raises(PlaintextOverflowError) as reference:
        ctrl._multiplier.times(elgamal.concatenate([own, wide]))
    assert str(joined.value) == str(reference.value)
    changed = CipherArray.from_limbs(other.group, other.data, other.shape, other.gain * 2, other.magnitude_bits)
    _same_products(ctrl.products(own, changed), ctrl._multiplier.times(elgamal.concatenate([own, changed])))


def test_the_fast_steps_follow_the_c_part_and_the_plant_sides_state_as_they_are_now(sk128, monkeypatch) -> None:
    """A fast step chosen when the role was made still asks, each call, for what it depends on: the C part
    switched off later (the field's), the plant side's current bounds, the Dec+ it has now."""
    ctrl, own, other = _operands(sk128)
    expected = ctrl.products(own, other)
    monkeypatch.setattr(own.group.field, "use_native", False)
    _same_products(ctrl.products(own, other), expected)  # the reference path, not an AttributeError
    monkeypatch.undo()
    plant, _, products, other = _loop_step(sk128)
    own_values = np.full(9, 0.01)
    plant.own_bounds = np.full(9, 0.001)  # tighter bounds set after the plant side was made: the send obeys them
    with pytest.raises(SafeStop, match="exceeds its declared bound"):
        plant.send(own_values)
    reference = plant._dec_plus_checked(products, other)
    plant.dec_plus = None  # no Dec+ from hints any more: the one-call receive is not used either
    assert np.array_equal(plant.receive(products, other), reference)


def _others(o: CipherArray) -> dict:
    """What may arrive as ``other`` besides this step's Enc(θ), Enc(τ̂e) of the other arm."""
    d = o.data
    wide = np.concatenate([d, np.zeros((*d.shape[:2], 1), d.dtype)], axis=2)
    return {
        "one ciphertext": CipherArray.from_limbs(o.group, d[:1].copy(), (1,), o.gain[:1], o.magnitude_bits[:1]),
        "two, as a 1x2 array": CipherArray.from_limbs(o.group, d.copy(), (1, 2), o.gain.reshape(1, 2),
                                                      o.magnitude_bits.reshape(1, 2)),
        "a limb too many": CipherArray.from_limbs(o.group, wide, o.shape, o.gain, o.magnitude_bits),
        "signed limbs": CipherArray.from_limbs(o.group, d.astype(np.int64), o.shape, o.gain, o.magnitude_bits),
        "floats": np.array([0.1, 0.2]),
        "nothing": None,
    }


@pytest.mark.parametrize("what", ["one ciphertext", "two, as a 1x2 array", "a limb too many", "signed limbs",
                                  "floats", "nothing"])
def test_an_other_that_is_not_the_usual_pair_is_a_safe_stop_as_the_reference_gives(sk128, what: str) -> None:
    """The shortcut declines every ``other`` but a 1-d pair of its own kind, and the reference stops the loop
    for each (its Enc(ξ) unknown, or not fitting Enc(Φ), or not what the products were made of): never an
    error of another kind, and never a ψ."""
    plant, _, products, other = _loop_step(sk128)
    bad = _others(other)[what]
    assert plant._sent_columns(bad) is None  # the shortcut declines, before the C call sees it
    kind, text = _reference(plant, products, bad)
    assert _outcome(lambda: plant.receive(products, bad)) == (kind, text)
    assert kind == "stop", what
    expected = {"signed limbs": DEVIATED, "floats": "is not known to the plant side",
                "nothing": "is not known to the plant side"}.get(what, "does not fit Enc(Φ)")
    assert expected in text, text
    assert plant.receive(products, other) is not None  # the step's own pair still passes


def test_entries_whose_codes_do_not_fit_int64_leave_the_step_to_the_reference(sk128) -> None:
    """Φ encoded with γ_Φ = 2e17: its largest entry's integer (|Φ| = 50) lies between 2^63 and 2^64, which the C
    check's int64 codes cannot hold; the plant side then keeps no plan for the shortcut (it declines) and receive
    gives the reference ψ, never an overflow."""
    leader = PlantSide(sk128, 1e6, BOUNDS, LoopOptions(worker=False))
    follower = PlantSide(sk128, 1e6, BOUNDS, LoopOptions(worker=False), hints=leader.hints)
    phi = design.controller_matrix()
    ctrl = ControllerSide(*leader.parameters(phi, 2e17))
    assert 1 << 63 < 2e17 * np.max(np.abs(phi)) < 1 << 64
    rng = np.random.default_rng(1)
    for _ in range(2):
        own = leader.send(rng.uniform(-0.1, 0.1, 9))
        other = follower.send(rng.uniform(-0.1, 0.1, 9))[[5, 7]]
        products = ctrl.products(own, other)
        psi = leader.receive(products, other)
        assert _usual(leader, products, other) is None
        assert _reference(leader, products, other) == ("psi", psi.tobytes())


def test_an_other_of_another_key_or_beyond_the_headroom_is_a_safe_stop(sk128) -> None:
    """Ciphertexts of another key (the shortcut's C check declines them) and a pair whose magnitude bounds leave
    no headroom (signed limbs: the shortcut declines before C) stop the loop as not fitting Enc(Φ)."""
    from encmc_cli.crypto import secret

    plant, _, products, other = _loop_step(sk128)
    foreign = elgamal.encrypt(secret.generate(128).public, np.array([0.1, 0.2]), 1e6)
    beyond = CipherArray.from_limbs(other.group, other.data.astype(np.int64), other.shape, other.gain,
                                    np.full(other.shape, 126.0))
    for bad in (foreign, beyond):
        kind, text = _reference(plant, products, bad)
        assert _outcome(lambda: plant.receive(products, bad)) == (kind, text)
        assert kind == "stop" and "does not fit Enc(Φ)" in text, text


def test_products_before_any_send_are_a_safe_stop(sk128) -> None:
    """A plant side that has sent nothing yet has no Enc(ξ) to check products against: a reply then is a safe
    stop, whatever ``other`` is."""
    plant, _, products, other = _loop_step(sk128)
    fresh = PlantSide(sk128, 1e6, BOUNDS, LoopOptions(worker=False))
    fresh.parameters(design.controller_matrix(), 1e6)
    kind, text = _outcome(lambda: fresh.receive(products, other))
    assert kind == "stop" and "is not known to the plant side" in text, text


@given(entry=st.integers(0, 1), field=st.sampled_from(["gain", "bits"]),
       value=st.sampled_from([0.5, 2.0, 1e3, 30.0, 40.0]))
def test_an_other_with_other_metadata_than_its_products_gives_what_the_reference_gives(
        sk128, entry: int, field: str, value: float) -> None:
    """The products made of ``other`` as it was, then ``other`` handed to the plant side with one gain or
    magnitude bound changed (its ciphertexts the same): the products are no longer Enc(Φ) ⊗ Enc(ξ) of that ξ,
    which the reference refuses; the shortcut, which compares ciphertexts, must not take them either because
    their gains are those of the plan it keeps."""
    plant, _, products, other = _loop_step(sk128)
    gain, bits = other.gain.copy(), other.magnitude_bits.copy()
    if field == "gain":
        gain[entry] *= value
    else:
        bits[entry] = value
    altered = CipherArray.from_limbs(other.group, other.data, other.shape, gain, bits)
    kind, text = _same_as_reference(plant, products, altered)
    # a deviation, or (a bound beyond the key's headroom) an other that does not fit Enc(Φ)
    assert kind == "stop" and (DEVIATED in text or "does not fit Enc(Φ)" in text), text
    assert plant.receive(products, other) is not None  # the step's own pair still passes


@pytest.mark.parametrize("what", ["list data", "0-d data", "no group", "text bounds", "an 8x11 shape",
                                  "a memoryview"])
def test_second_components_of_another_make_are_a_safe_stop_as_the_reference_gives(sk128, what: str) -> None:
    """Replies no service builds (it makes plain arrays from the wire) but an in-process controller side could:
    each is a safe stop or the reference's ψ, never another error, and the shortcut never takes one the reference
    refuses."""
    plant, _, products, other = _loop_step(sk128)
    p = products
    bad = {
        "list data": SecondComponents(p.group, p.data.tolist(), p.shape, p.gain, p.magnitude_bits),
        "0-d data": SecondComponents(p.group, np.array(1, dtype=np.uint64), p.shape, p.gain, p.magnitude_bits),
        "no group": SecondComponents(None, p.data, p.shape, p.gain, p.magnitude_bits),
        "text bounds": SecondComponents(p.group, p.data, p.shape, p.gain, p.magnitude_bits.astype(str)),
        "an 8x11 shape": SecondComponents(p.group, p.data, (8, 11), p.gain.reshape(8, 11),
                                          p.magnitude_bits.reshape(8, 11)),
        "a memoryview": SecondComponents(p.group, memoryview(p.data), p.shape, p.gain, p.magnitude_bits),
    }[what]
    kind, _ = _outcome(lambda: plant.receive(bad, other))
    assert kind == "stop", what
    assert plant.receive(products, other) is not None
