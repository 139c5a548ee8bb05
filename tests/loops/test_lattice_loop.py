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
    with pytest.raises(ParameterError, match="takes ElGamal sessions only"):  # a factory without lattice sessions
        next(saving_steps(scenario, lattice_sk, controllers=lambda *a: None))


def test_a_lattice_replay_reproduces_the_motion_as_elgamals_does(lattice_sk, sk128, tmp_path) -> None:
    """Record 9 s of contact with each scheme and replay it: the follower's angle and contact torque follow the
    recorded leader as closely on the lattice scheme as on 128-bit ElGamal, and the follower moves as a replay
    of the decrypted targets through the plaintext controller does (the lattice scheme's only difference is
    CKKS's error)."""
    from encmc_cli.loops.loading import replay_archive
    from encmc_cli.loops.recording import record_session
    from encmc_cli.memory.packed import open_packed_archive
    from encmc_cli.memory.reader import open_archive

    scenario = get_scenario("contact").override({"duration": 9.0})
    record_session(scenario, lattice_sk, tmp_path / "l.h5")
    record_session(scenario, sk128, tmp_path / "e.h5")
    with open_packed_archive(tmp_path / "l.h5") as archive:
        mine = replay_archive(scenario, lattice_sk, archive)
        mine_remark2 = replay_archive(scenario, lattice_sk, archive, plaintext=True)
    with open_archive(tmp_path / "e.h5") as archive:
        theirs = replay_archive(scenario, sk128, archive)
        remark2 = replay_archive(scenario, sk128, archive, plaintext=True)
    assert mine.metrics["scheme"] == "ckks" and mine.metrics["steps"] == scenario.steps
    assert mine.metrics["contact_steps"] > 50 and theirs.metrics["contact_steps"] > 50  # the block was reached
    # measured: 2.64 and 2.64 mrad, 0.70 and 0.69 mN m, force ratios 0.963 and 0.963
    assert mine.metrics["rms_reproduction_error"] < 1.05 * theirs.metrics["rms_reproduction_error"] + 1e-5
    assert mine.metrics["tau_env_rms_error"] < 1.1 * theirs.metrics["tau_env_rms_error"] + 1e-5
    assert abs(mine.metrics["tau_env_ratio"] - theirs.metrics["tau_env_ratio"]) < 0.01
    # the lattice follower against the plaintext controller's on the ElGamal archive's targets: both copy one
    # motion, so they differ by the two recordings' quantization (measured 0.21 mrad)
    assert float(np.max(np.abs(mine.trace["theta_f"] - remark2.trace["theta_f"]))) < 1e-3
    # Remark 2 on the lattice scheme: the same archive through the plaintext controller; what is left between the
    # two is the loop's CKKS error (the flooding the controller's state integrates)
    assert mine_remark2.metrics["follower"] == "plaintext"
    assert float(np.max(np.abs(mine.trace["theta_f"] - mine_remark2.trace["theta_f"]))) < 1e-3


def test_a_lattice_replay_refuses_what_it_does_not_do_yet(lattice_sk, tmp_path) -> None:
    from encmc_cli.loops.loading import loading_steps
    from encmc_cli.loops.recording import record_session
    from encmc_cli.memory.packed import open_packed_archive

    scenario = get_scenario("free").override({"duration": 0.2})
    record_session(scenario, lattice_sk, tmp_path / "l.h5")
    with open_packed_archive(tmp_path / "l.h5") as archive:
        for kwargs, refusal in (({"options": LoopOptions(sparse=True)}, "dense Φ"),
                                ({"controllers": lambda *a: None}, "takes ElGamal sessions only")):
            with pytest.raises(ParameterError, match=refusal):
                next(loading_steps(scenario, lattice_sk, archive, **kwargs))
