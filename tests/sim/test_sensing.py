"""What the plant side sees: an encoder, a pseudo-differentiated velocity, noise from a seed, its own friction model."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from encmc_cli.errors import ParameterError
from encmc_cli.loops.saving import run_saving
from encmc_cli.sim.scenarios import SCENARIOS
from encmc_cli.sim.sensing import FrictionModel, Sensing, Sensor


@given(st.floats(-6.0, 6.0), st.sampled_from([1000, 4096, 51200]))
def test_the_encoder_reads_whole_counts_within_half_a_count(theta: float, counts: int) -> None:
    reading = Sensor(Sensing(velocity="exact"), counts, 0.02, 0).angle(theta)
    step = 2 * math.pi / counts
    assert abs(reading / step - round(reading / step)) < 1e-6
    assert abs(reading - theta) <= step / 2 + 1e-12


def test_a_high_cutoff_is_the_backward_difference_and_a_ramp_is_estimated() -> None:
    Ts, v = 0.02, 0.7
    theta = v * Ts * np.arange(200) + 0.3 * np.sin(np.arange(200))  # a ramp with wiggles
    sensor = Sensor(Sensing(velocity_cutoff=1e7), 0, Ts, 0)
    omega = [sensor.measure(x, 99.0)[1] for x in theta]
    assert omega[0] == 0.0  # no earlier reading: no motion yet
    assert np.allclose(omega[1:], np.diff(theta) / Ts, rtol=1e-12, atol=1e-12)
    slow = Sensor(Sensing(velocity_cutoff=20.0), 0, Ts, 0)
    ramp = [slow.measure(v * Ts * k, 0.0)[1] for k in range(400)]
    assert ramp[-1] == pytest.approx(v, rel=1e-6)  # unit gain at DC
    assert ramp[5] < 0.9 * v  # and a lag: a low cutoff filters and delays
    exact = Sensor(Sensing(velocity="exact"), 0, Ts, 0)
    assert exact.measure(0.1, 1.25) == (0.1, 1.25)


@given(st.floats(1.0, 1e5), st.floats(1e-4, 1.0))
def test_the_estimate_never_rings(cutoff: float, Ts: float) -> None:
    """A ramp's estimate rises to its slope without overshoot or sign changes, whatever g_v Ts (a Tustin
    pseudo-differentiator rings once g_v > 2/Ts)."""
    sensor = Sensor(Sensing(velocity_cutoff=cutoff), 0, Ts, 0)
    omega = np.array([sensor.measure(0.2 * Ts * k, 0.0)[1] for k in range(60)])
    assert np.all(np.diff(omega) >= -1e-12) and np.all(omega <= 0.2 * (1 + 1e-9))


def test_noise_is_seeded_and_independent_per_arm() -> None:
    sensing = Sensing(velocity="exact", noise=1e-3, seed=5)
    draws = lambda stream: [Sensor(sensing, 0, 0.02, stream).angle(0.0) for _ in range(1)]  # noqa: E731
    a = Sensor(sensing, 0, 0.02, 0)
    b = Sensor(sensing, 0, 0.02, 0)
    c = Sensor(sensing, 0, 0.02, 1)
    first = [a.angle(0.0) for _ in range(500)]
    assert first == [b.angle(0.0) for _ in range(500)]
    assert first != [c.angle(0.0) for _ in range(500)]
    assert np.std(first) == pytest.approx(1e-3, rel=0.15)
    assert draws(0) != draws(1)


def test_noise_and_the_model_change_the_run_and_the_seed_reproduces_it() -> None:
    base = SCENARIOS["free"].override({"duration": 2.0})
    noisy = base.override({"sensing.noise": 2e-4, "sensing.seed": 3})
    a, b = run_saving(noisy)[0], run_saving(noisy)[0]
    assert np.array_equal(a["theta_f"], b["theta_f"])
    assert not np.array_equal(a["theta_f"], run_saving(noisy.override({"sensing.seed": 4}))[0]["theta_f"])
    assert not np.array_equal(a["theta_f"], run_saving(base)[0]["theta_f"])
    # a friction model far from the arm makes the follower's observer see a force where there is none
    wrong = run_saving(base.override({"model.a2": 0.0}))[0]
    assert np.max(np.abs(wrong["tau_hat_f"])) > 2 * np.max(np.abs(run_saving(base)[0]["tau_hat_f"]))


def test_defaults_are_stated_and_checked() -> None:
    model, arm = FrictionModel(), SCENARIOS["free"].arm
    for n in range(1, 6):  # identified 10 % low
        assert getattr(model, f"a{n}") == pytest.approx(0.9 * getattr(arm, f"a{n}"))
    assert arm.encoder_counts == 51200 and Sensing().velocity == "difference"
    with pytest.raises(ParameterError, match="sensing.velocity"):
        SCENARIOS["free"].override({"sensing.velocity": "psychic"})
    with pytest.raises(ParameterError, match="sensing.noise"):
        SCENARIOS["free"].override({"sensing.noise": -1})
