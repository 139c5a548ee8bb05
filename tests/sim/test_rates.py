"""Real rates (issue 36): every scenario at 1 kHz and 200 Hz with the paper's printed gains (Kp = 5000, Kd = 300,
unstable at its own 20 ms), named NAME-1khz and NAME-200hz, recorded, scaled and replayed end to end; and the
demo at those rates."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import assert_one_line_error, run_encmc

from encmc_cli.errors import EncmcError, ParameterError
from encmc_cli.experiments.demo import run_demo
from encmc_cli.loops.saving import run_saving
from encmc_cli.sim import stability
from encmc_cli.sim.scenarios import SCENARIOS, get_scenario


@pytest.mark.parametrize("name, Ts, substeps", [("free-1khz", 1e-3, 2), ("contact-200hz", 5e-3, 10),
                                                ("arm2-contact-1khz", 1e-3, 2)])
def test_a_scenario_at_a_real_rate_takes_the_papers_gains(name: str, Ts: float, substeps: int) -> None:
    scenario = get_scenario(name)
    base = get_scenario(name.rsplit("-", 1)[0])
    assert (scenario.Ts, scenario.controller.Kp, scenario.controller.Kd, scenario.arm.substeps) == (Ts, 5000.0,
                                                                                                   300.0, substeps)
    assert scenario.name == name and scenario.duration == base.duration == 15.0
    assert scenario.trajectory == base.trajectory and scenario.environment == base.environment
    # stable on the nominal plant (at 20 ms the same gains give ρ = 1.64)
    assert max(stability.spectral_radii(scenario, nominal_plant=True).values()) < 1.0
    assert max(stability.spectral_radii(get_scenario("free").override(
        {"controller.Kp": 5000, "controller.Kd": 300}), nominal_plant=True).values()) > 1.5
    assert {"free-1khz", "contact-1khz", "free-200hz", "contact-200hz"} <= set(SCENARIOS)
    with pytest.raises(ParameterError, match="unknown scenario 'free-3khz'"):
        get_scenario("free-3khz")
    with pytest.raises(ParameterError):
        get_scenario("free-1khz-1khz")


def test_the_papers_gains_at_1_khz_track_better_than_ours_at_20_ms() -> None:
    for name in ("free", "contact"):
        fast, paper = run_saving(get_scenario(f"{name}-1khz"))[0], run_saving(get_scenario(name))[0]

        def error(trace) -> float:  # noqa: ANN001
            return float(np.max(np.abs(trace["theta_l"] - trace["theta_f"])))

        assert error(fast) < 0.5 * error(paper), name


def test_record_scale_replay_at_1_khz_in_real_time(tmp_path: Path, sk128) -> None:
    """At 1 kHz on the wall clock at 128 bits, end to end from the command line; late periods are reported (how
    many there are is a measurement: benchmarks/run.sh, not a test)."""
    from encmc_cli.crypto.keyfiles import save_key_pair
    save_key_pair(sk128, tmp_path / "k")
    record = run_encmc("record", "--key", "k.key", "--scenario", "contact-1khz", "--duration", "1", "--realtime",
                       "--out", "c.h5", "--json", cwd=tmp_path)
    assert record.returncode == 0, record.stderr
    recorded = json.loads(record.stdout)
    assert recorded["steps"] == 1000 and recorded["Ts"] == 0.001 and "deadline_misses" in recorded
    scale = run_encmc("scale", "c.h5", "--alpha", "1,2", "--out", "s.h5", cwd=tmp_path)
    assert scale.returncode == 0, scale.stderr
    replay = run_encmc("replay", "s.h5", "--key", "k.key", "--realtime", "--json", cwd=tmp_path)
    assert replay.returncode == 0, replay.stderr
    replayed = json.loads(replay.stdout)
    assert replayed["steps"] == 1000 and replayed["scenario"] == "contact-1khz" and "deadline_misses" in replayed
    assert replayed["max_reproduction_error"] < 0.01


def test_the_demo_refuses_a_rate_it_does_not_run_before_writing_anything(tmp_path: Path) -> None:
    with pytest.raises(EncmcError, match="not 500 Hz"):
        run_demo(tmp_path / "demo", 128, True, False, rate=500)
    assert not (tmp_path / "demo").exists()
    assert_one_line_error(run_encmc("demo", "--rate", "500", "--bits", "128", "--out", str(tmp_path / "d")),
                          "500 Hz is not a rate the demo runs")
