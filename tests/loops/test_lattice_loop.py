"""The bilateral saving loop on the lattice scheme: every joint of both arms in one CKKS ciphertext a period, the
controller side's product checked and decrypted on the plant side; the motion as the plaintext loop's, within
what ElGamal's quantization leaves too."""

from __future__ import annotations

import numpy as np
import pytest

from encmc_cli.crypto.lattice.secret import generate
from encmc_cli.errors import ParameterError
from encmc_cli.loops.saving import run_saving, saving_steps
from encmc_cli.roles.plant import LoopOptions
from encmc_cli.sim.scenarios import get_scenario


@pytest.fixture(scope="module")
def lattice_sk():
    return generate()


@pytest.mark.parametrize("name, overrides", [("free", {}), ("contact", {}),
                                             ("free", {"robot.model": "yaw-pitch"})],
                         ids=["free", "contact", "two-joints"])
def test_the_lattice_loop_follows_the_plaintext_one(lattice_sk, sk128, name: str, overrides: dict) -> None:
    """Each joint's angles and torques within 1 mrad and 5 mN m of the plaintext twin over 2 s, as close as the
    128-bit ElGamal loop's (whose error is its quantization)."""
    scenario = get_scenario(name).override({"duration": 2.0, **overrides})
    lattice, plain, elgamal = run_saving(scenario, lattice_sk), run_saving(scenario), run_saving(scenario, sk128)
    assert len(lattice) == len(plain) == len(elgamal) == (2 if overrides else 1)
    for mine, twin, theirs in zip(lattice, plain, elgamal):
        for signal, tolerance in (("theta_l", 1e-3), ("theta_f", 1e-3), ("tau_hat_l", 5e-3), ("current_f", 1e-3)):
            deviation = float(np.max(np.abs(mine[signal] - twin[signal])))
            assert deviation < tolerance, (signal, deviation)
            assert deviation < 3 * float(np.max(np.abs(theirs[signal] - twin[signal]))) + 1e-6, signal


def test_what_the_lattice_loop_does_not_do_yet_is_refused_in_one_line(lattice_sk) -> None:
    scenario = get_scenario("free").override({"duration": 0.1})
    for options, refusal in ((LoopOptions(sparse=True), "dense Φ"), (LoopOptions(shared_plant=False), "one plant"),
                             (LoopOptions(randomness="r.rnd"), "no randomness file")):
        with pytest.raises(ParameterError, match=refusal):
            next(saving_steps(scenario, lattice_sk, options))
    with pytest.raises(ParameterError, match="controller side in this process only"):
        next(saving_steps(scenario, lattice_sk, controllers=lambda *a: None))
