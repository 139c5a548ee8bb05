"""A controller side that deviates from the protocol is caught at its first deviating step, whatever the data,
before any row of ψ is used, and the stop names the controller and tells it nothing.

The adversaries are admitted controller sides of their own (subclasses of :class:`ControllerSide` that follow
the protocol until a chosen step), as a compromised controller host would run them; each attack is one the
red-team pass mounted on main: a threshold test hidden in the ψ row that is decoded but never applied (τ̂d),
one large command, replies of earlier steps, re-randomized products, and a right guess of a product's plaintext
(which a check of decoded values would let through, and so answer the guess). Since protocol version 3 a controller
side sends the products' second components alone, so each attack is on c2: it can compute each product's c1 (it
holds Enc(Φ) and Enc(ξ)), but what it sends decrypts with the plant side's own.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import whole_products

import encmc_cli as encmc
from encmc_cli.loops.arms import joint_bounds
from encmc_cli.crypto import elgamal
from encmc_cli.crypto.elgamal import CipherArray, SecondComponents
from encmc_cli.crypto.secret import decrypt
from encmc_cli.errors import SafeStop
from encmc_cli.loops.loading import loading_steps
from encmc_cli.loops.saving import saving_steps
from encmc_cli.memory import reader
from encmc_cli.roles.controller import ControllerSide
from encmc_cli.roles.plant import DEVIATED, LoopOptions
from encmc_cli.sim import design
from encmc_cli.sim.scenarios import get_scenario

START = 12  # the first deviating step of every adversary below


class Deviating(ControllerSide):
    """Honest until step ``start``, then its products pass through ``attack(self, products, own, other, k)``."""

    def __init__(self, phi, cols, attack, start: int = START) -> None:  # noqa: ANN001
        super().__init__(phi, cols)
        self.attack, self.start, self.k, self.history = attack, start, 0, []

    def submit(self, own, other) -> None:  # noqa: ANN001
        products = self.products(own, other)
        self.history.append(products)
        if self.k >= self.start:
            products = self.attack(self, products, own, other, self.k)
        self.k += 1
        self._pending = products


def _replaced(products: SecondComponents, entries: np.ndarray, replacement: SecondComponents) -> SecondComponents:
    data = products.data.copy()
    data[entries] = replacement.data
    return SecondComponents(products.group, data, products.shape, products.gain, products.magnitude_bits)


def threshold_in_the_unused_row(ctrl: Deviating, products, own, other, k: int) -> SecondComponents:
    """The τ̂d row (decoded and bound-checked, never applied) replaced by Enc(Φ_e) ⊗ Enc(c_k) for a threshold
    c_k that drops step by step: on main, the step of the stop bracketed |Φ_e| (the red team's oracle)."""
    rows = np.flatnonzero(np.arange(products.size) // 11 == design.TAU_DIST_OUT)
    pk_group = products.group
    c = elgamal.encrypt(ctrl._public, np.full(rows.size, 50.0 - k), 1e6, bound=64.0)
    fake = elgamal.Multiplier(ctrl.phi.take(rows), second_only=True).times(c)
    assert fake.group.p == pk_group.p
    return _replaced(products, rows, fake)


def one_large_command(ctrl: Deviating, products, own, other, k: int) -> SecondComponents:
    """One entry of the current's row replaced so that the command is near the bound: 19.99 A for a period on
    main before the next step's check stopped it."""
    entry = np.array([design.CURRENT_OUT * 11])
    c = elgamal.encrypt(ctrl._public, np.array([19.99 / float(ctrl.phi_values[entry[0]])]), 1e6, bound=2.0**20)
    return _replaced(products, entry, elgamal.Multiplier(ctrl.phi.take(entry), second_only=True).times(c))


def twenty_steps_old(ctrl: Deviating, products, own, other, k: int) -> SecondComponents:
    """The reply of 20 steps earlier (on main undetected until θ reached -3.75 rad)."""
    return ctrl.history[k - 20]


def re_randomized(ctrl: Deviating, products, own, other, k: int) -> SecondComponents:
    """Every product's c2 of a product times a fresh Enc(1) (c2 h^t): what re-randomizing leaves to send."""
    ones = ctrl._public.encrypt_elements([1] * products.size)
    p = products.group.p
    c2 = [a * b % p for a, b in zip(products.c2, ones[1])]
    return SecondComponents(products.group, products.group.field.from_ints(c2), products.shape, products.gain,
                            products.magnitude_bits)


def a_right_guess(ctrl: Deviating, products, own, other, k: int) -> SecondComponents:
    """Entry 0's c2 replaced by that of a fresh encryption of exactly its plaintext (the adversary guessed right;
    the test gives it the answer, from the whole product the controller side can compute): a check of decoded
    values would pass a whole ciphertext of it, and so confirm the guess."""
    whole = whole_products(ctrl, own, other)
    plaintext = ctrl._oracle.decrypt_elements(whole.c1[:1], whole.c2[:1])
    _, c2 = ctrl._public.encrypt_elements(plaintext)
    return _replaced(products, np.array([0]), SecondComponents(products.group, products.group.field.from_ints(c2),
                                                               (1,), products.gain[:1], products.magnitude_bits[:1]))


ATTACKS = [threshold_in_the_unused_row, one_large_command, twenty_steps_old, re_randomized, a_right_guess]


def _factory(sk, attack, start: int = START):
    """Controller sides for a loop: the first one made (the leader's, or the follower's in a replay) deviates."""
    made: list[ControllerSide] = []

    def make(phi, cols):  # noqa: ANN001
        if made:
            made.append(ControllerSide(phi, cols))
            return made[-1]
        side = Deviating(phi, cols, attack, start)
        side._public = sk.public  # what every controller host has; the secret key only for a_right_guess's answer
        side._oracle = sk
        side.phi_values = decrypt(sk, phi) if isinstance(phi, CipherArray) else phi
        made.append(side)
        return side

    return make, made


def _record_until_stopped(sk, attack, scenario_name: str = "contact", seed: int = 1, start: int = START):
    scenario = encmc.build_scenario(scenario_name, duration=1.0, seed=seed)
    factory, _ = _factory(sk, attack, start)
    applied = []
    with pytest.raises(SafeStop) as info:
        for steps in saving_steps(scenario, sk, LoopOptions(worker=False), controllers=factory):
            applied.append([(s.current_l, s.current_f) for s in steps])
    return info.value, applied


@pytest.mark.parametrize("attack", ATTACKS, ids=[a.__name__ for a in ATTACKS])
def test_a_deviating_controller_is_stopped_at_its_first_deviating_step(sk128, attack) -> None:
    stop, applied = _record_until_stopped(sk128, attack)
    assert stop.step == START and len(applied) == START  # nothing of the deviating step was applied
    assert stop.cause == "controller" and stop.signal == "products" and DEVIATED in stop.detail
    report = stop.report()
    assert report["cause"] == "controller" and report["current_commanded"] == 0.0
    assert "controller side did not follow the protocol" in stop.fix
    honest = []
    for steps in saving_steps(encmc.build_scenario("contact", duration=1.0, seed=1), sk128,
                              LoopOptions(worker=False)):
        honest.append([(s.current_l, s.current_f) for s in steps])
        if len(honest) == START:
            break
    assert applied == honest  # until then, exactly the honest run's commands


@pytest.mark.parametrize("attack", [threshold_in_the_unused_row, a_right_guess],
                         ids=["threshold", "right-guess"])
def test_where_the_stop_comes_does_not_depend_on_the_data(sk128, attack) -> None:
    """Two sessions of different motions and seeds, and two first deviating steps: the stop is always at the
    first deviation, so its step tells the controller side nothing it did not choose."""
    for name, seed, start in (("free", 3, 5), ("contact", 7, 5), ("free", 3, 17)):
        stop, applied = _record_until_stopped(sk128, attack, name, seed, start)
        assert (stop.step, len(applied), stop.cause) == (start, start, "controller")


def test_the_fast_and_the_reference_path_stop_alike(sk128) -> None:
    """The check holds on every path: the one-call usual step, the reference Dec+ (no fast path), and plant
    sides on separate computers (no shared hints: the other arm's columns decrypted in full)."""
    scenario = get_scenario("free").override({"duration": 1.0})
    for options in (LoopOptions(worker=False), LoopOptions(fast=False), LoopOptions(shared_plant=False, worker=False)):
        factory, _ = _factory(sk128, twenty_steps_old, start=25)
        with pytest.raises(SafeStop) as info:
            for _ in saving_steps(scenario, sk128, options, controllers=factory):
                pass
        assert info.value.step == 25 and info.value.cause == "controller"


@pytest.fixture(scope="module")
def recording(tmp_path_factory, sk128) -> Path:
    path = tmp_path_factory.mktemp("malicious") / "free.h5"
    encmc.record(sk128, encmc.build_scenario("free", duration=1.0, seed=1), out=path)
    return path


@pytest.mark.parametrize("attack", [twenty_steps_old, re_randomized, threshold_in_the_unused_row],
                         ids=["stale", "re-randomized", "threshold"])
def test_a_deviating_controller_is_stopped_in_a_replay_too(sk128, recording: Path, attack) -> None:
    """In a replay the controller side meets the archive's rows: the plant side checks its products against the
    rows it sent, so an old reply (whose rows are an earlier step's) is refused as well."""
    scenario = get_scenario("free").override({"duration": 1.0})
    factory, _ = _factory(sk128, attack, start=START + 10)
    steps = []
    with reader.open_archive(recording) as archive, pytest.raises(SafeStop) as info:
        for k, _, _, psis in loading_steps(scenario, sk128, archive, LoopOptions(worker=False),
                                           controllers=factory):
            steps.append(k)
    assert info.value.step == START + 10 and steps == list(range(START + 10)) and info.value.cause == "controller"


def test_a_signal_beyond_its_bound_is_not_blamed_on_the_controller() -> None:
    stop = SafeStop("current", "signal 'current' = 30 exceeds its declared bound 20", 30.0, 20.0, 4)
    assert stop.cause == "signal" and stop.report()["cause"] == "signal" and "unstable" in stop.fix


def test_a_row_beyond_its_magnitude_with_honest_products_is_not_blamed_on_the_controller(sk128) -> None:
    """Products that pass the exact check are the honest ones: a failure after it comes from ξ (here the other
    arm's column holds Enc(2^70) under the declared bounds, as a tampered unsigned archive's row could), so the
    stop's cause is "signal", with the archive's advice, never the controller's."""
    from encmc_cli.roles.plant import PlantSide
    bounds = joint_bounds(get_scenario("free"))
    plant = PlantSide(sk128, 1e6, bounds, LoopOptions(worker=False))
    ctrl = ControllerSide(*plant.parameters(design.controller_matrix(), 1e6))
    honest = PlantSide(sk128, 1e6, bounds, hints=plant.hints).send(np.zeros(9))[[5, 7]]
    c1, c2 = sk128.public.encrypt_elements([2 ** 70, 2 ** 70])
    other = CipherArray(honest.group, c1, c2, honest.shape, honest.gain, honest.magnitude_bits)
    plant.prepare_hints(plant.new_hint_slot(), list(other.c1))
    products = ctrl.products(plant.send(np.zeros(9)), other)
    with pytest.raises(SafeStop) as info:
        plant.receive(products, other)
    assert info.value.cause == "signal" and "beyond the headroom" in info.value.detail
    assert "inspect --verify" in info.value.fix
