"""The bilateral step on the lattice scheme: the plant side packs ξ of every joint and arm into one ciphertext,
the controller side multiplies it by Enc(Φ) slot by slot, the plant side checks the reply against its own
product, decrypts and sums each row: ψ = Φ ξ (eq. (9)) within CKKS's error, and every deviation refused."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from encmc_cli.crypto.lattice.secret import generate
from encmc_cli.errors import SafeStop
from encmc_cli.loops.arms import joint_bounds
from encmc_cli.roles.lattice_controller import LatticeControllerSide
from encmc_cli.roles.lattice_plant import LatticePlantSide
from encmc_cli.roles.layout import XI_ORDER
from encmc_cli.roles.plant import psi_bounds
from encmc_cli.sim import design
from encmc_cli.sim.scenarios import get_scenario


@pytest.fixture(scope="module")
def lattice_sk():
    return generate()


def _phi() -> np.ndarray:
    return design.controller_matrix(get_scenario("contact").controller)


def _plant(sk, joints: int) -> LatticePlantSide:
    phi = _phi()
    bounds = psi_bounds(joint_bounds(get_scenario("contact")))
    return LatticePlantSide(sk, [phi * (1 + 0.1 * j) for j in range(joints)], [bounds] * joints)


def _xis(rng: np.random.Generator, joints: int) -> np.ndarray:
    """ξ of every joint and arm: small signals, as at rest (within every ψ bound through Φ)."""
    return rng.uniform(-1e-3, 1e-3, size=(joints, 2, len(XI_ORDER)))


@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), joints=st.sampled_from([1, 3, 6]))
def test_psi_is_phi_times_xi_for_every_joint_and_arm(lattice_sk, seed: int, joints: int) -> None:
    plant = _plant(lattice_sk, joints)
    controller = LatticeControllerSide(lattice_sk.public, plant.phi_for_controller())
    xis = _xis(np.random.default_rng(seed), joints)
    controller.submit(plant.send(xis))
    psi = plant.receive(controller.collect())
    expected = np.einsum("jrc,jac->jar", np.stack(plant.phis), xis)
    scale = 1 + np.abs(np.stack(plant.phis)).max() * np.abs(xis).max()
    assert psi.shape == (joints, 2, plant.rows)
    assert np.allclose(psi, expected, atol=1e-5 * scale)


def test_a_reply_that_is_not_this_steps_product_is_refused_before_any_decryption(lattice_sk) -> None:
    """Another Φ, a guess encrypted with the public key, a re-randomized product (plus Enc(0)), the product of an
    earlier step, and a second reply to one step: each is a SafeStop that names the deviation."""
    pk = lattice_sk.public
    plant = _plant(lattice_sk, 1)
    controller = LatticeControllerSide(pk, plant.phi_for_controller())
    rng = np.random.default_rng(1)
    first = plant.send(_xis(rng, 1))
    earlier = controller.times(first)
    plant.receive(earlier)
    other_phi = LatticeControllerSide(pk, pk.encrypt(np.ones(256)))
    for make_reply in (lambda xi: other_phi.times(xi),
                       lambda xi: pk.encrypt(np.zeros(256)),
                       lambda xi: pk.add(controller.times(xi), pk.multiply(pk.encrypt([0.0]), pk.encrypt([0.0]),
                                                                            relinearize=False)),
                       lambda xi: earlier):
        xi = plant.send(_xis(rng, 1))
        with pytest.raises(SafeStop, match="not Enc\\(Φ\\) ⊗ Enc\\(ξ\\) of this step"):
            plant.receive(make_reply(xi))
    xi = plant.send(_xis(rng, 1))
    reply = controller.times(xi)
    plant.receive(reply)
    with pytest.raises(SafeStop, match="Enc\\(ξ\\) is not known"):
        plant.receive(reply)  # replayed within the step


def test_a_psi_beyond_its_bound_stops_the_loop(lattice_sk) -> None:
    plant = _plant(lattice_sk, 1)
    controller = LatticeControllerSide(lattice_sk.public, plant.phi_for_controller())
    xis = np.full((1, 2, len(XI_ORDER)), 50.0)
    controller.submit(plant.send(xis))
    with pytest.raises(SafeStop, match="exceeds its declared bound"):
        plant.receive(controller.collect())


def test_a_controller_side_that_changes_what_it_was_given_is_refused(lattice_sk) -> None:
    """The controller side gets copies of Enc(Φ) and Enc(ξ): adding Enc(δ) to its Enc(ξ) in place, or to its
    Enc(Φ), and then computing the product honestly does not make the plant side's own product match."""
    pk = lattice_sk.public
    plant = _plant(lattice_sk, 1)
    phi = plant.phi_for_controller()
    delta = plant.pack(np.full((1, 2, len(XI_ORDER)), 1e-3))
    xi = plant.send(np.zeros((1, 2, len(XI_ORDER))))
    pk.evaluator.add_inplace(xi, pk.encrypt(delta, level=1))
    with pytest.raises(SafeStop, match="not Enc\\(Φ\\) ⊗ Enc\\(ξ\\) of this step"):
        plant.receive(pk.multiply(phi, xi))
    xi = plant.send(np.zeros((1, 2, len(XI_ORDER))))
    pk.evaluator.add_inplace(phi, pk.encrypt(np.ones(len(delta)), level=1))
    with pytest.raises(SafeStop, match="not Enc\\(Φ\\) ⊗ Enc\\(ξ\\) of this step"):
        plant.receive(pk.multiply(phi, xi))
