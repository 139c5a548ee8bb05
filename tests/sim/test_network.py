"""The simulated network between the plant and controller sides: delay, jitter, loss, and the safe command."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import run_encmc

from encmc_cli.errors import ControllerLost, SafeStop
from encmc_cli.experiments import studies
from encmc_cli.loops.faults import MissedPeriods
from encmc_cli.loops.saving import run_saving
from encmc_cli.sim.network import Faults, Link, Network
from encmc_cli.sim.scenarios import SCENARIOS

TS, SUB = 0.02, 4


def _link(network: Network, slots: list[bool] | None = None, faults: Faults = Faults()) -> Link:
    return Link(network, TS, SUB, 0, (slots.append if slots is not None else lambda served: None), faults)


def _psi(k: int) -> np.ndarray:
    """A reply whose current (its last entry) is k + 1, so each reply's current is recognizable."""
    return np.r_[np.full(7, float(k)), k + 1.0]


def _run(link: Link, periods: int, lost: set[int] = frozenset()) -> list[list[float]]:
    out = []
    for k in range(periods):
        link.send(k, None if k in lost else _psi(k))
        out.append(link.currents(k, lambda psi: float(psi[-1])))
        link.newest((k + 1) * TS)
    return out


def test_a_fractional_delay_applies_each_current_late_and_keeps_the_state_exact() -> None:
    link = _link(Network(delay=0.5 * TS))
    currents = _run(link, 3)
    # sub-steps at 0, 5, 10, 15 ms: reply k arrives at t_k + 10 ms, the last current holds until then
    assert currents == [[0, 0, 1, 1], [1, 1, 2, 2], [2, 2, 3, 3]]
    link2 = _link(Network(delay=0.5 * TS))
    taken = []
    for k in range(3):
        link2.send(k, _psi(k))
        link2.currents(k, lambda psi: float(psi[-1]))
        taken.append(link2.newest((k + 1) * TS)[0])
    assert taken == [0, 1, 2]  # below a period, each request carries the previous reply's state


def test_a_delay_of_one_period_is_already_pipelined() -> None:
    """A reply arriving at the very instant of the next request is too late for its state."""
    link = _link(Network(delay=TS))
    taken = []
    for k in range(4):
        link.send(k, _psi(k))
        link.currents(k, lambda psi: float(psi[-1]))
        newest = link.newest((k + 1) * TS)
        taken.append(None if newest is None else int(newest[0]))
    assert taken == [None, 0, 1, 2]


def test_a_reply_after_the_last_sub_step_of_its_slot_is_a_miss() -> None:
    slots: list[bool] = []
    link = _link(Network(jitter=TS, seed=0), slots)
    link._rng = np.random.default_rng(0)  # noqa: SLF001
    link.send(0, _psi(0))
    link._arrival[0] = 0.99 * TS  # noqa: SLF001 (after the sub-step at 0.75 Ts, before the slot ends)
    assert link.currents(0, lambda psi: float(psi[-1])) == [0, 0, 0, 0] and slots == [False]


def test_beyond_a_period_the_loop_is_pipelined() -> None:
    link = _link(Network(delay=1.5 * TS))
    taken = []
    for k in range(5):
        link.send(k, _psi(k))
        currents = link.currents(k, lambda psi: float(psi[-1]))
        newest = link.newest((k + 1) * TS)
        taken.append(None if newest is None else int(newest[0]))
    assert currents == [3, 3, 4, 4]  # period 4: reply 2 until 10 ms, then reply 3 (its slot starts at 4.5 Ts)
    assert taken == [None, 0, 1, 2, 3]  # at t_{k+1} the newest state is reply k-1's: one period old


def test_a_lost_reply_holds_the_last_current_for_its_slot_or_zero_and_is_counted() -> None:
    slots: list[bool] = []
    link = _link(Network(delay=0.25 * TS), slots)
    # step 1's reply never came (the controller side missed it: counted where that was seen, not here): the
    # current of reply 0 holds through its slot (faults.on_miss=hold, the default), until reply 2 comes
    currents = _run(link, 4, lost={1})
    assert currents == [[0, 1, 1, 1], [1, 1, 1, 1], [1, 3, 3, 3], [3, 4, 4, 4]]
    assert slots == [True, True, True]
    zero = _run(_link(Network(delay=0.25 * TS), faults=Faults(on_miss="zero")), 4, lost={1})
    assert zero == [[0, 1, 1, 1], [1, 0, 0, 0], [0, 3, 3, 3], [3, 4, 4, 4]]  # encmc 0.5's rule
    # the network loses step 1's reply: the same command, and the network's miss
    slots = []
    link = _link(Network(delay=0.25 * TS, loss=0.5, seed=0), slots)
    for k in range(40):
        link.send(k, _psi(k))
        link.currents(k, lambda psi: float(psi[-1]))
        link.newest((k + 1) * TS)
    assert len(slots) == 40 and 5 < slots.count(False) < 35
    misses = MissedPeriods(limit=3)
    link = Link(Network(loss=1.0), TS, SUB, 0, lambda served: misses.slot("follower", served, 0))
    with pytest.raises(ControllerLost, match="3 consecutive replies of the follower"):
        _run(link, 5)
    assert misses.report()["network_misses"] == 3


def test_missed_slots_in_a_row_ramp_the_held_current_to_zero_over_the_ramp_time() -> None:
    """faults.ramp = 3 periods: the first missed slot holds reply 1's current (2), the next ones take it down
    linearly (2/3 of it, 1/3), then zero until a reply comes; a reply in time resets the ramp."""
    link = _link(Network(), faults=Faults(on_miss="hold", ramp=3 * TS))
    currents = _run(link, 9, lost={2, 3, 4, 5, 6})
    held = [c[0] for c in currents]
    assert held[:2] == [1, 2] and held[7:] == [8, 9]
    assert held[2:7] == pytest.approx([2, 2 * 2 / 3, 2 / 3, 0, 0])
    assert Faults(ramp=0.0).current(np.array([1.0, -2.0]), 2, TS).tolist() == [0, 0]  # no ramp: hold once, then 0
    assert Faults(ramp=0.0).current(np.array([1.0, -2.0]), 1, TS).tolist() == [1, -2]


def test_jitter_past_the_slot_is_a_miss_and_within_it_a_late_current() -> None:
    slots: list[bool] = []
    link = _link(Network(jitter=3 * TS, seed=1), slots)
    currents = _run(link, 200)
    arrivals = link._arrival  # noqa: SLF001 (white-box: the draws the currents must follow)
    assert any(not s for s in slots) and any(slots)
    for k in range(150, 199):
        jitter = arrivals.get(k, np.inf) - k * TS if k in arrivals else None
        if jitter is not None and jitter < TS:  # in time: the reply's current from its first sub-step after
            first = int(np.ceil(jitter / (TS / SUB) - 1e-9))
            assert currents[k][first:] == [k + 1] * (SUB - first)


def test_the_network_is_seeded_and_an_ideal_one_changes_nothing() -> None:
    base = SCENARIOS["free"].override({"duration": 3.0})
    plain = run_saving(base)[0]
    assert Network().ideal and not Network(delay=1e-3).ideal
    # jitter within the free loop's delay margin (about 5 ms): 10 ms of it, at 20 % loss, drives the loop
    # unstable with the current held through the lost slots (and to 147 mrad of error with zero current)
    lossy = base.override({"network.loss": 0.2, "network.jitter": 0.003, "network.seed": 4})
    a, b = run_saving(lossy)[0], run_saving(lossy)[0]
    assert np.array_equal(a["theta_f"], b["theta_f"])
    assert not np.array_equal(a["theta_f"], run_saving(lossy.override({"network.seed": 5}))[0]["theta_f"])
    assert not np.array_equal(a["theta_f"], plain["theta_f"])
    # a delay too long for the free-space loop ends in the plant side's safe stop, not in a diverged run
    with pytest.raises(SafeStop, match="exceeds its declared bound|beyond its velocity bound"):
        run_saving(base.override({"network.delay": 0.015}))


def test_the_delay_study_finds_the_margin() -> None:
    result = studies.delay_study(delays=[0.0, 0.0025, 0.01, 0.02, 0.03], overrides={"duration": 8.0},
                                 scenarios=("free", "contact"))
    free, contact = result["margins"]["free"], result["margins"]["contact"]
    assert free["margin"] == 0.0025 and free["first_unstable"] == 0.01
    assert contact["margin"] == 0.01 and contact["first_unstable"] == 0.02  # contact damps: a longer margin
    ran = {(r["scenario"], r["delay"]): r for r in result["rows"] if r["outcome"] == "ran"}
    assert ran[("free", 0.0025)]["rms_position_error"] > ran[("free", 0.0)]["rms_position_error"]
    assert all(r["why"].startswith("safe stop") for r in result["rows"] if r["outcome"] != "ran")


def test_record_reports_the_simulated_network(tmp_path, sk128) -> None:
    from encmc_cli.crypto import keyfiles

    keyfiles.save_key_pair(sk128, tmp_path / "k")
    proc = run_encmc("record", "--key", str(tmp_path / "k.key"), "--duration", "2", "--out", str(tmp_path / "a.h5"),
                     "--set", "network.delay=0.002", "--set", "network.loss=0.05", "--set", "network.seed=2", "--json")
    assert proc.returncode == 0, proc.stderr
    m = json.loads(proc.stdout)
    assert 0 < m["network_misses"] < 0.15 * 2 * m["steps"] and m["controller_misses"] == 0
    stop = run_encmc("record", "--key", str(tmp_path / "k.key"), "--duration", "2", "--out", str(tmp_path / "b.h5"),
                     "--set", "network.loss=1")
    assert stop.returncode == 1 and "simulated network" in stop.stderr and "Traceback" not in stop.stderr
    assert not (tmp_path / "b.h5").exists()
