"""Φ from physical parameters reproduces the paper's printed matrices; the default loop is stable."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from encmc_cli.sim import design, stability
from encmc_cli.sim.design import ControllerParameters, controller_matrix, split
from encmc_cli.sim.scenarios import SCENARIOS

# The paper's section 4 matrices, legible rows only (None: the entry is not legible or inconsistent).
PAPER_A = [[0, 0, 0, 0, 0], [-50, 0, 0, 0, 0], [0, 0, 0.333333, 0, 0.333333], [0, 0, 0, 0.333333, 0.333333]]
PAPER_B = [[1, -1, 0, 0, 0, 0], [50, -50, 0, 0, 0, 0], [0, 0, 0.0013667, 0, 0, 0],
           [0, 0, 0.0013667, 0, 0, -0.666667]]
PAPER_C = [[0, 0, 0.666667, 0, 0.1666667], [0, 0, 0, 0.666667, 0.1666667]]
PAPER_D = [[0, 0, -0.001367, 0, 0, 0], [0, 0, -0.001367, 0, 0, -0.333333]]


def _printed_digits(value: float) -> float:
    """Half a unit in the last printed digit of the paper's number (exact zeros and integers: 1e-9)."""
    text = repr(value)
    return 0.5 * 10.0 ** -len(text.split(".")[1]) if "." in text and value != int(value) else 1e-9


@pytest.mark.parametrize("kd", [100.0, 300.0])  # the printed rows do not depend on the gains
def test_paper_entries_come_out_to_the_printed_digits(kd: float) -> None:
    A, B, C, D = split(controller_matrix(ControllerParameters(Kd=kd)))
    for ours, paper in ((A, PAPER_A), (B, PAPER_B), (C, PAPER_C), (D, PAPER_D)):
        for r, row in enumerate(paper):
            for c, value in enumerate(row):
                assert abs(ours[r, c] - value) <= _printed_digits(value), (r, c, ours[r, c], value)
    # current row: q and i_prev entries as printed, in both A_c row 5 and C_c row 3
    for row in (A[4], C[2]):
        assert abs(row[design.Q] - 1.333333) <= 5e-7 and abs(row[design.I_PREV] - 0.333333) <= 5e-7
        assert row[design.E_DOT] == 0 and row[design.Z] == 0


def test_paper_current_row_first_entry_means_kd_300() -> None:
    A, _, C, _ = split(controller_matrix(ControllerParameters(Kd=300.0)))
    assert A[4, 0] == pytest.approx(-0.615, abs=5e-4) and C[2, 0] == pytest.approx(-0.615, abs=5e-4)


def test_phi_shape_and_identical_state_and_output_current_rows() -> None:
    phi = controller_matrix()
    assert phi.shape == (8, 11)
    assert np.array_equal(phi[design.I_PREV], phi[design.CURRENT_OUT])


def test_phi_follows_its_parameters() -> None:
    base = controller_matrix()
    slower = controller_matrix(ControllerParameters(Ts=0.01))
    assert slower[design.E_DOT, design.E] == pytest.approx(-100.0)
    assert not np.allclose(base, slower)
    stiffer = controller_matrix(ControllerParameters(Kp=5000.0))
    assert stiffer[design.CURRENT_OUT, design.THETA_OTHER] > base[design.CURRENT_OUT, design.THETA_OTHER]


@pytest.mark.parametrize("g, Ts", [(50.0, 0.02), (120.0, 0.001), (5.0, 0.1)])
def test_bilinear_matches_scipy(g: float, Ts: float) -> None:
    from scipy.signal import cont2discrete

    rng = np.random.default_rng(int(g))
    a = rng.normal(size=(3, 3)) - g * np.eye(3)
    b, c, d = rng.normal(size=(3, 2)), rng.normal(size=(1, 3)), rng.normal(size=(1, 2))
    ours = design.bilinear(a, b, c, d, Ts)
    theirs = cont2discrete((a, b, c, d), Ts, method="bilinear")[:4]
    for x, y in zip(ours, theirs):
        assert np.allclose(x, y, rtol=1e-12, atol=1e-12)


def test_observer_discretization_is_tustin() -> None:
    a, b, c, dd = design.observer_filter(50.0, 0.02)
    assert (a, b, c, dd) == pytest.approx((1 / 3, 2 / 3, 2 / 3, 1 / 3))
    # DC gain 1: c b / (1 - a) + d
    assert c * b / (1 - a) + dd == pytest.approx(1.0)


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_default_gains_are_stable(name: str) -> None:
    for nominal in (False, True):
        radii = stability.spectral_radii(SCENARIOS[name], nominal_plant=nominal)
        assert radii["free"] < 1 and radii["contact"] < 1, radii


def test_the_papers_implied_gains_are_unstable_at_20ms() -> None:
    paper = dataclasses.replace(SCENARIOS["free"], controller=ControllerParameters(Kp=5000.0, Kd=300.0))
    assert stability.spectral_radii(paper, nominal_plant=True)["free"] > 1


def test_without_force_feedback_the_common_mode_is_marginal() -> None:
    # The DOB cancels the operator's spring, so only Kf holds the arms' common mode: a check that the linear
    # model really contains the force channel.
    no_force = dataclasses.replace(SCENARIOS["free"], controller=ControllerParameters(Kf=0.0))
    assert stability.spectral_radii(no_force)["free"] == pytest.approx(1.0, abs=1e-6)
