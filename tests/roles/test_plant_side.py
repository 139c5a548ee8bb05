"""The plant side's own bookkeeping, each part by what it does: who closes the randomness worker, the bounds ψ
is held to, which value a safe stop names, the hints of ciphertexts it did not make, and the paths it takes
without a fast path or without a key."""

from __future__ import annotations

import multiprocessing
import time
from pathlib import Path

import gmpy2
import numpy as np
import pytest
from conftest import whole_products

import encmc_cli as encmc
from encmc_cli.loops.arms import joint_bounds
from encmc_cli.crypto import secret
from encmc_cli.crypto.elgamal import CipherArray, SecondComponents, encrypt
from encmc_cli.crypto.fast.pool import Encryptor
from encmc_cli.errors import ArchiveError, SafeStop
from encmc_cli.memory import reader
from encmc_cli.roles.controller import ControllerSide
from encmc_cli.roles.plant import LoopOptions, PlantSide, psi_bounds, start_pose
from encmc_cli.sim import design
from encmc_cli.sim.scenarios import get_scenario

BOUNDS = joint_bounds(get_scenario("free"))


def _step(plant: PlantSide, own: object) -> tuple[SecondComponents, CipherArray, CipherArray]:
    """One step's products of Φ (made by ``plant``) times its own signals and an Enc of the other arm's two, as the
    controller side sends them (their second components), that Enc (what the plant side checks the products
    against) and the whole products."""
    ctrl = ControllerSide(*plant.parameters(design.controller_matrix(), 1e6))
    other = PlantSide(plant._secret_key, 1e6, BOUNDS, hints=plant.hints).send(np.zeros(9))[[5, 7]]
    mine = plant.send(own)
    return ctrl.products(mine, other), other, whole_products(ctrl, mine, other)


def _new_children(before: set, count: int) -> set:
    """The worker processes started since ``before``, once there are ``count`` of them (a terminated worker can
    take a moment to be gone, longer under a coverage run's signal handling): at most 20 s."""
    deadline = time.monotonic() + 20
    while True:
        new = set(multiprocessing.active_children()) - before
        if len(new) == count or time.monotonic() > deadline:
            return new
        time.sleep(0.05)


def test_a_plant_side_closes_the_randomness_worker_it_started_and_not_one_it_was_given(sk128) -> None:
    before = set(multiprocessing.active_children())
    shared = Encryptor(sk128.public, worker=True)
    given = PlantSide(sk128, 1e6, BOUNDS, LoopOptions(), encryptor=shared)
    own = PlantSide(sk128, 1e6, BOUNDS, LoopOptions(worker=True))
    workers = _new_children(before, 2)
    assert len(workers) == 2
    given.close()
    time.sleep(0.2)  # had it stopped the shared worker, that one would be gone by now
    assert _new_children(before, 2) == workers  # the shared worker still runs
    own.close()
    left = _new_children(before, 1)
    assert len(left) == 1 and left < workers
    shared.close()
    assert _new_children(before, 0) == set()


def test_without_a_key_or_a_fast_path_nothing_is_pooled_or_decrypted_in_full(sk128) -> None:
    plain = PlantSide(None, 1e6, BOUNDS)
    reference = PlantSide(sk128, 1e6, BOUNDS, LoopOptions(fast=False))
    fast = PlantSide(sk128, 1e6, BOUNDS, LoopOptions(worker=False))
    assert plain.top_up(8) == 0 and reference.top_up(8) == 0 and fast.top_up(8) == 4  # four a call at most
    assert plain.full_decryptions == 0 and reference.full_decryptions == 0
    fast.close()


def test_decrypt_products_without_hints_is_the_reference_decryption(sk128) -> None:
    reference = PlantSide(sk128, 1e6, BOUNDS, LoopOptions(fast=False))
    _, _, whole = _step(reference, np.zeros(9))
    assert reference.decrypt_products(whole) == sk128.decrypt_elements(whole.c1, whole.c2)


def test_own_signals_sent_as_a_list_still_leave_their_hints(sk128) -> None:
    """A list takes the general encryption, not the one-call C path; its hints must still reach the book, so
    that Dec+ decrypts none of the products in full."""
    plant = PlantSide(sk128, 1e6, BOUNDS, LoopOptions(worker=False))
    products, other, whole = _step(plant, [0.01] * 9)
    psi = plant.receive(products, other)
    assert plant.full_decryptions == 0
    elements = sk128.decrypt_elements(whole.c1, whole.c2)
    assert plant.decrypt_products(whole) == elements and np.all(np.isfinite(psi))
    plant.close()


def test_hints_prepared_for_an_archives_ciphertexts_are_their_inverse_powers(sk128) -> None:
    plant = PlantSide(sk128, 1e6, BOUNDS, LoopOptions(worker=False))
    ct = encrypt(sk128.public, np.array([0.5, -0.25]), 1e6)
    slot = plant.new_hint_slot()
    plant.prepare_hints(slot, ct.c1)
    field = sk128.public.group.field
    for c1, hint in zip(ct.c1, sk128.inverse_powers(ct.c1)):
        assert plant.hints.get(field.from_ints([c1]).tobytes()) == field.from_ints([hint]).tobytes()
    plant.prepare_hints(slot, [])  # nothing to prepare: nothing changes
    assert len(plant.hints.table) == 2
    plant.close()


def test_psi_is_held_to_the_state_bounds_three_times_omegas_the_external_torque_and_the_current() -> None:
    """ψ = [x_next (5), τ̂d, τ̂e, i] from the own bounds [x (5), θ, ω, τ̂e, f]: τ̂d within 3 w (the third own)."""
    own = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0])
    assert psi_bounds(own).tolist() == [1.0, 2.0, 3.0, 4.0, 5.0, 9.0, 8.0, 5.0]


def test_a_safe_stop_names_the_first_value_beyond_its_bound() -> None:
    plant = PlantSide(None, 1e6, BOUNDS)
    plant.parameters(design.controller_matrix(), 1e6)
    products = np.zeros(88)
    products[design.CURRENT_OUT * 11] = 92.0  # the current, ψ's last
    products[0] = 1e6  # and e, ψ's first
    with pytest.raises(SafeStop, match="signal 'e' = 1e\\+06 exceeds") as info:
        plant.receive(products, None)
    assert info.value.signal == "e"


def test_products_of_another_group_of_the_same_width_or_none_at_all_are_refused(sk128) -> None:
    plant = PlantSide(sk128, 1e6, BOUNDS, LoopOptions(fast=False))
    products, sent, _ = _step(plant, np.zeros(9))
    other = secret.generate(128)
    assert other.public.group.field.n == sk128.public.group.field.n and other.public.group.p != sk128.public.group.p
    foreign = SecondComponents(other.public.group, products.data, products.shape, products.gain,
                               products.magnitude_bits)
    empty = SecondComponents(products.group, products.data[:0], (0,), products.gain[:0], products.magnitude_bits[:0])
    for bad in (foreign, empty):
        with pytest.raises(SafeStop, match="not ciphertexts of this plant side's key"):
            plant.receive(bad, sent)


def _decoded(plant: PlantSide, sk, products: CipherArray) -> np.ndarray:
    """ψ as the decoder behind the exact check gives it (RowSums, with the limit receive works out)."""
    limit = (1 << int(np.ceil(products.magnitude_bits.max()))) * plant._n_cols
    return plant._row_sums(sk.decrypt_elements(products.c1, products.c2), products.gain, sk.public.group, limit)


def test_products_with_a_magnitude_bound_of_zero_bits_are_decoded(sk128) -> None:
    """0 bits (|k| <= 1) is a valid bound: products of 1 with bound 0 are ψ = (entries per row) / γ, as the
    decoder gives them; made outside the protocol, receive refuses them as a deviation first."""
    plant = PlantSide(sk128, 1e6, BOUNDS, LoopOptions(fast=False))
    products, other, _ = _step(plant, np.zeros(9))
    n = plant.rows.size
    c1, c2 = sk128.public.encrypt_elements([gmpy2.mpz(1)] * n)
    ones = CipherArray(sk128.public.group, c1, c2, (n,), 1e9, 0.0)
    assert _decoded(plant, sk128, ones).tolist() == (np.bincount(plant.rows, minlength=8) / 1e9).tolist()
    with pytest.raises(SafeStop, match="not Enc"):
        plant.receive(SecondComponents.of(ones), other)


def test_a_non_member_first_row_of_an_unverified_archive_is_refused_by_the_reader(tmp_path: Path, sk128) -> None:
    """The start pose reads the first block with the reader's membership check, which names the step."""
    import h5py

    from encmc_cli.memory import format as fmt

    encmc.record(sk128, encmc.build_scenario("free", duration=0.2, seed=1), out=tmp_path / "a.h5")
    with h5py.File(tmp_path / "a.h5", "r+") as f:
        ds = f["signals/theta/ciphertext"]
        c1, c2 = fmt.from_rows(ds[0:1])
        ds[0:1] = fmt.to_rows([sk128.public.group.p - c1[0]], c2, ds.shape[-1])  # -c1: a non-member
        f.attrs["content_digest"] = fmt.content_digest(f)
    with reader.open_archive(tmp_path / "a.h5", content=False) as archive:
        assert not archive.pinned
        with pytest.raises(ArchiveError, match="step 0 is not a valid ciphertext"):
            start_pose(archive, sk128, ["theta"], [0], 3.2)


@pytest.mark.parametrize("sparse", [False, True], ids=["full", "sparse"])
def test_a_retimed_replays_second_terms_meet_the_entries_of_their_own_columns(sparse: bool) -> None:
    """With ``paired``, the θ_other and τ̂e_other entries come again for the second terms (columns 11 and 12):
    Σ_e Φ_e ξ[col e] is Φ ξ with each of those two signals the sum of its terms (rows 0 and 1 of Φ have a
    θ_other entry and no τ̂e_other one, so a sparse Φ tells the two apart)."""
    phi = design.controller_matrix()
    plant = PlantSide(None, 1e6, BOUNDS, LoopOptions(sparse=sparse))
    values, cols = plant.parameters(phi, 1e6, paired=True)
    xi = np.random.default_rng(3).uniform(-1, 1, 13)
    combined = xi[:11].copy()
    combined[design.THETA_OTHER] += xi[11]
    combined[design.TAU_EXT_OTHER] += xi[12]
    assert np.allclose(np.bincount(plant.rows, weights=values * xi[cols], minlength=8), phi @ combined)


def test_values_exactly_at_their_bounds_pass() -> None:
    """A bound is inclusive: |value| <= bound passes, for the own signals sent and for ψ received."""
    plant = PlantSide(None, 1e6, BOUNDS)
    assert np.array_equal(plant.send(BOUNDS.copy()), BOUNDS) and np.array_equal(plant.send(-BOUNDS), -BOUNDS)
    plant.parameters(design.controller_matrix(), 1e6)
    products = np.zeros(88)
    products[design.CURRENT_OUT * 11] = plant.psi_bounds[-1]
    assert plant.receive(products, None)[-1] == plant.psi_bounds[-1]


def test_the_loop_runs_the_fast_paths_on_every_core_with_their_hints_shared_unless_asked(sk128) -> None:
    """LoopOptions' defaults: fast paths on, Φ dense (no zero pattern revealed), both arms' hints shared, the
    randomness worker where there is a second core."""
    options = LoopOptions()
    assert (options.fast, options.sparse, options.shared_plant, options.worker) == (True, False, True, None)
    plant = PlantSide(sk128, 1e6, BOUNDS, options)
    plant.parameters(design.controller_matrix(), 1e6)
    assert plant.dec_plus is not None  # Dec+ from hints: made on the fast path only
    plant.close()


def test_an_archive_of_no_steps_decrypts_to_empty_signals(tmp_path: Path, sk128) -> None:
    from encmc_cli.memory import format as fmt, writer
    from encmc_cli.roles.plant import decrypt_signals
    specs = [fmt.SignalSpec("theta", 0, "rad", "", 1e6, 1.0, 20.0),
             fmt.SignalSpec("tau_ext", 1, "N m", "", 1e6, 1.0, 20.0)]
    writer.write_archive(tmp_path / "zero.h5", sk128.public, {"scenario": "x", "Ts": 0.02}, specs, [], iter([]))
    with reader.open_archive(tmp_path / "zero.h5") as archive:
        signals = decrypt_signals(archive, sk128)
    assert sorted(signals) == ["t", "tau_ext", "theta"] and all(v.shape == (0,) for v in signals.values())


def test_products_of_another_group_are_refused_on_the_fast_path_too(sk128) -> None:
    plant = PlantSide(sk128, 1e6, BOUNDS, LoopOptions(worker=False))
    products, sent, _ = _step(plant, np.zeros(9))
    assert np.all(np.isfinite(plant.receive(products, sent)))  # the genuine ones pass (and set up the usual step)
    other = secret.generate(128)
    foreign = SecondComponents(other.public.group, products.data, products.shape, products.gain,
                               products.magnitude_bits)
    with pytest.raises(SafeStop, match="not ciphertexts of this plant side's key"):
        plant.receive(foreign, sent)
    plant.close()


def test_loop_options_are_frozen_values() -> None:
    import dataclasses
    options = LoopOptions(pool=8)
    with pytest.raises(dataclasses.FrozenInstanceError):
        options.fast = False  # type: ignore[misc]
    assert hash(options) == hash(LoopOptions(pool=8)) and {options: 1}[LoopOptions(pool=8)] == 1


@pytest.mark.parametrize("bits", [-0.5, -1.0, "log2q", float("nan")])
def test_a_magnitude_bound_outside_0_to_below_log2_q_is_invalid_metadata(sk128, bits) -> None:
    plant = PlantSide(sk128, 1e6, BOUNDS, LoopOptions(fast=False))
    products, other, _ = _step(plant, np.zeros(9))
    claimed = sk128.public.group.log2_q if bits == "log2q" else bits
    altered = SecondComponents(products.group, products.data, products.shape, products.gain,
                               np.full(products.shape, claimed))
    with pytest.raises(SafeStop, match="the products' gains or magnitude bounds are invalid"):
        plant.receive(altered, other)


@pytest.mark.parametrize("entry", [0, 40, 87])
def test_a_component_outside_1_to_p_minus_1_is_refused_at_any_entry(sk128, entry: int) -> None:
    plant = PlantSide(sk128, 1e6, BOUNDS, LoopOptions(fast=False))
    products, other, _ = _step(plant, np.zeros(9))
    data = products.data.copy()
    data[entry] = sk128.public.group.field.from_ints([sk128.public.group.p])[0]  # p itself: not a residue mod p
    altered = SecondComponents(products.group, data, products.shape, products.gain, products.magnitude_bits)
    with pytest.raises(SafeStop, match="outside 1..p-1"):
        plant.receive(altered, other)


def test_decrypted_signals_carry_their_sample_times(tmp_path: Path, sk128) -> None:
    from encmc_cli.roles.plant import decrypt_signals
    encmc.record(sk128, encmc.build_scenario("free", duration=0.2, seed=1), out=tmp_path / "a.h5")
    with reader.open_archive(tmp_path / "a.h5") as archive:
        ts, steps = float(archive.session["Ts"]), archive.steps
        assert np.array_equal(decrypt_signals(archive, sk128)["t"], np.arange(steps) * ts) and steps > 1


def test_an_unverified_archive_is_decrypted_with_the_readers_membership_check(tmp_path: Path, sk128) -> None:
    import h5py

    from encmc_cli.memory import format as fmt
    from encmc_cli.roles.plant import decrypt_signals

    encmc.record(sk128, encmc.build_scenario("free", duration=0.2, seed=1), out=tmp_path / "a.h5")
    with h5py.File(tmp_path / "a.h5", "r+") as f:
        ds = f["signals/tau_ext/ciphertext"]
        c1, c2 = fmt.from_rows(ds[3:4])
        ds[3:4] = fmt.to_rows(c1, [sk128.public.group.p - c2[0]], ds.shape[-1])  # -c2: a non-member
        f.attrs["content_digest"] = fmt.content_digest(f)
    with reader.open_archive(tmp_path / "a.h5", content=False) as archive:
        with pytest.raises(ArchiveError, match="step 3 is not a valid ciphertext"):
            decrypt_signals(archive, sk128)


@pytest.mark.parametrize("gain", [1.0, 0.5])
def test_products_with_a_gain_of_one_or_below_are_decoded(sk128, gain: float) -> None:
    """Any positive finite gain is valid metadata to the decoder: products of 1 with gain 1 (or 0.5) decode to
    ψ_e = 11 (or 22), eleven entries a row; receive refuses them first, as products no honest controller side
    makes (metadata other than the honest products' would rescale ψ)."""
    plant = PlantSide(sk128, 1e6, BOUNDS, LoopOptions(fast=False))
    _, other, _ = _step(plant, np.zeros(9))
    n = plant.rows.size
    c1, c2 = sk128.public.encrypt_elements([gmpy2.mpz(1)] * n)
    ones = CipherArray(sk128.public.group, c1, c2, (n,), gain, 0.0)
    assert _decoded(plant, sk128, ones)[0] == 11 / gain
    with pytest.raises(SafeStop, match="not Enc") as info:
        plant.receive(SecondComponents.of(ones), other)
    assert info.value.cause == "controller"
