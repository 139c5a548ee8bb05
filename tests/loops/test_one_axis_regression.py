"""The built-in one-axis arm through the loops over ``robots.Robot``, held to what the one-axis loops computed
before they were folded into them (tests/data/one-axis-loops.npz, written by
tests/data/make_one_axis_loops.py): plaintext, encrypted, through the simulated network, replayed, replayed
unencrypted (Remark 2) and replayed from a cut archive.

The arrays were equal bit for bit on the machine that wrote them; on another CPU numpy's vectorised functions
(the reference's sine among them) may round in the last place, so each array is held to 1e-12 of its own range:
any change to the loops (a gain, a step, a sign, a missed slot) moves values by many orders more."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).resolve().parents[1] / "data"


def _maker():  # noqa: ANN202 - the generator module (tests/data is not a package)
    spec = importlib.util.spec_from_file_location("make_one_axis_loops", DATA / "make_one_axis_loops.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def computed() -> dict[str, np.ndarray]:
    maker = _maker()
    return maker.arrays(maker.fixed_key())


def test_the_builtin_arm_computes_what_the_one_axis_loops_did(computed: dict[str, np.ndarray]) -> None:
    recorded = np.load(DATA / "one-axis-loops.npz")
    assert sorted(computed) == sorted(recorded.files)
    for name in recorded.files:
        expected, got = recorded[name], computed[name]
        if name == "loading-cut/tau_f":
            # the one improvement: the old loop reported no contact torque at the first step of a replay that
            # starts on the block; the follower placed there now tells its true torque from the start
            assert expected[0] == 0.0 and got[0] > 0.0
            expected, got = expected[1:], got[1:]
        scale = max(1.0, float(np.max(np.abs(expected)))) if expected.size else 1.0
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12 * scale, err_msg=name)


def test_the_cases_exercise_what_they_are_named_for(computed: dict[str, np.ndarray]) -> None:
    """Contact, the network's misses and the cut's start pose are really in the recorded cases."""
    assert computed["saving-encrypted/tau_f"].max() > 0.01  # the block is met
    assert computed["loading-network/network_misses"] > 0
    assert computed["saving-network-plain/theta_f"].max() > 0.5
    assert computed["loading-cut/theta_f"][0] > 0.5  # the follower starts on the block
    assert computed["saving-encrypted/psi_error"].max() > 0  # quantization shows: the run was encrypted
    assert not np.array_equal(computed["saving-plain/theta_f"], computed["saving-encrypted/theta_f"])
