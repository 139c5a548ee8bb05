"""The paper's section 4 end to end: key, four experiments recorded, scaled without keys, and replayed; and four
beyond it: a replay in a changed world, a replay retimed without keys, an arm of two joints and one of six.

Experiments (saving scenario, α): free motion (1, 1), contact (1, 1), free motion (2, 1), contact (1, 2). Each
writes its archive, its scaled archive and one 8-panel figure, (a)-(d) saving and (e)-(h) loading. At α = (1, 1)
in the recorded environment a replay copies the saving run exactly (the simulation is deterministic), so
"contact-moved" replays the contact archive with the block 0.05 rad farther away: what motion-copying does when
the world differs. "free-retimed" replays the free-motion archive retimed by β = 2 without any key (beyond the
paper's Remark 1, see memory.retime). "arm2-contact" is the paper's arm with both its axes in MuJoCo (yaw presses
on the block while pitch moves against gravity), scaled by α = (1, 2) on yaw and (1, 1) on pitch: one row and
one figure per joint; "ur5e-contact" is a six-joint industrial arm modelled whole (robots/models/ur5e.xml), its
forearm pressing on the block by the shoulder's pan, scaled by α = (1, 2) on the pan alone. Every replay is
judged against the saving run's true contact torque (its trace), and is repeated with the follower's controller
unencrypted on the plant side (the paper's Remark 2), to show what encryption costs in replay.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from encmc_cli import api
from encmc_cli.errors import EncmcError
from encmc_cli.infra.atomic import check_writable
from encmc_cli.sim.scenarios import RATES, get_scenario


@dataclass(frozen=True)
class Experiment:
    name: str
    scenario: str
    alpha: tuple[float, float] | dict[str, tuple[float, float]]  # of every joint, or per joint
    quick_duration: float  # long enough to include the contact, in --quick
    replay_of: str | None = None  # replay this earlier experiment's scaled archive instead of recording
    world: tuple[tuple[str, float], ...] = ()  # changes of the follower's world for the replay
    note: str = ""
    retime: float | None = None  # replay the source's scaled archive retimed by this β (keyless, beyond the paper)


EXPERIMENTS = (
    Experiment("free", "free", (1.0, 1.0), 3.0),
    Experiment("contact", "contact", (1.0, 1.0), 6.5),
    Experiment("scaling-free", "scaling-free", (2.0, 1.0), 3.0),
    Experiment("scaling-contact", "scaling-contact", (1.0, 2.0), 3.5),
    Experiment("contact-moved", "contact", (1.0, 1.0), 6.5, replay_of="contact",
               world=(("environment.block_angle", 0.55),), note="block at 0.55 rad instead of 0.5"),
    Experiment("free-retimed", "free", (1.0, 1.0), 3.0, replay_of="free", retime=2.0,
               note="retimed by β = 2 without keys: twice as slow"),
    Experiment("arm2-contact", "arm2-contact", {"yaw": (1.0, 2.0), "pitch": (1.0, 1.0)}, 7.0,
               note="yaw-and-pitch arm in MuJoCo"),
    Experiment("ur5e-contact", "ur5e-contact", {"shoulder_pan": (1.0, 2.0), **{joint: (1.0, 1.0) for joint in (
        "shoulder_lift", "elbow", "wrist_1", "wrist_2", "wrist_3")}}, 12.0,
        note="six-joint UR5e in MuJoCo, modelled whole"),
)


def joints_of(e: Experiment) -> list[str | None]:
    """The joints an experiment reports one by one ([None]: the one-axis arm, reported as a whole)."""
    from encmc_cli.loops.arms import robot_joints

    joints = robot_joints(get_scenario(e.scenario))
    return [joint.name for joint in joints] if len(joints) > 1 else [None]


def _named(base: str, joint: str | None) -> str:
    return base if joint is None else f"{base}-{joint}"


def outputs(out_dir: Path, bits: int) -> list[Path]:
    """Every file the demo writes, so that all can be checked before any work starts."""
    files = [out_dir / "demo.pub", out_dir / "demo.key"]
    for e in EXPERIMENTS:
        if e.replay_of is None:
            files += [out_dir / f"{e.name}.h5", out_dir / f"{e.name}-scaled.h5"]
        if e.retime is not None:
            files.append(out_dir / f"{e.name}.h5")
        files += [out_dir / f"{_named(e.name, joint)}.png" for joint in joints_of(e)]
    return files


def scenario_of(e: Experiment, rate: int) -> str:
    """The scenario an experiment records: its own at the paper's 50 Hz, or the same at ``rate`` Hz with the
    paper's printed gains (:func:`encmc_cli.sim.scenarios.at_rate`, e.g. ``contact-1khz``)."""
    if rate == PAPER_RATE:
        return e.scenario
    suffix = {hz: name for name, hz in RATES.items()}.get(rate)
    if suffix is None:
        raise EncmcError(f"the demo runs at {PAPER_RATE} Hz (the paper's) or at "
                         f"{', '.join(f'{hz} Hz' for hz in sorted(RATES.values()))}, not {rate} Hz",
                         f"choose «rate» {PAPER_RATE}, {', '.join(str(hz) for hz in sorted(RATES.values()))}")
    return f"{e.scenario}-{suffix}"


#: The paper's sampling rate (Ts = 20 ms).
PAPER_RATE = 50


def run_demo(out_dir: Path, bits: int, quick: bool, force: bool,
             on_progress: Callable[[str, int, int], None] | None = None, rate: int = PAPER_RATE) -> dict[str, Any]:
    """Run the four experiments (and three beyond them) at ``rate`` Hz; returns the table rows and the paths
    written."""
    from encmc_cli.plots import panels as plots  # matplotlib only here

    api.check_bits(bits)
    for e in EXPERIMENTS:  # an unknown rate: before anything is written
        scenario_of(e, rate)
    if out_dir.exists() and not out_dir.is_dir():
        raise EncmcError(f"{out_dir} is a file, not a folder", "give «out» a folder (it is created if needed)")
    out_dir.mkdir(parents=True, exist_ok=True)
    for path in outputs(out_dir, bits):
        check_writable(path, force)
    secret = api.generate_key(bits)
    api.save_key(secret, out_dir / "demo", force=force)
    rows = []
    figures = []
    saved_runs: dict[str, Any] = {}
    for e in EXPERIMENTS:
        duration = e.quick_duration if quick else None
        report = (lambda phase: (lambda done, total: on_progress(f"{e.name}: {phase}", done, total))
                  ) if on_progress else (lambda phase: None)
        started = time.perf_counter()
        source = e.replay_of or e.name
        scaled_path = out_dir / f"{source}-scaled.h5"
        if e.replay_of is None:
            archive_path = out_dir / f"{e.name}.h5"
            # the paper's fixed seeds: the demo's archives can be re-simulated from their public metadata
            name = scenario_of(e, rate)
            session = api.build_scenario(name, duration, get_scenario(name).trajectory.seed)
            saved_runs[e.name] = api.record(secret, session, out=api.Outputs(archive_path, force),
                                            loop=api.Loop(on_step=report("record")))
            api.scale(archive_path, e.alpha, out=scaled_path, edit=api.EditOptions(force))  # the memory: public key only
        saved = saved_runs[source]
        truth = saved.joint_traces if len(saved.joint_traces) > 1 else saved.trace
        if e.retime is not None:  # the memory's work again: public key only
            api.retime(scaled_path, e.retime, out_dir / f"{e.name}.h5", edit=api.EditOptions(force))
            scaled_path, truth = out_dir / f"{e.name}.h5", None  # the saving run's truth has the old length
        loaded = api.replay(scaled_path, secret, overrides=dict(e.world), truth=truth,
                            loop=api.Loop(on_step=report("replay")))
        # Remark 2 beside it: the same archive, decrypted on the plant side, through the plaintext controller
        plain = api.replay(scaled_path, secret, overrides=dict(e.world), truth=truth,
                           loop=api.Loop(follower="plaintext"))
        seconds = time.perf_counter() - started
        for joint in joints_of(e):
            rows.append(_row(e, joint, saved, loaded, plain, seconds))
            panels = saved.panels(joint) + loaded.panels(joint)
            alpha = e.alpha[joint] if isinstance(e.alpha, dict) else e.alpha
            title = (f"{Path(loaded.archive).name}: {saved.trace.scenario.description}; replayed with α = "
                     f"({alpha[0]:g}, {alpha[1]:g})"
                     + (f", {e.note}" if e.note else "") + (f"; joint {joint}" if joint else "") + f"; {bits}-bit key")
            fig = plots.figure(panels, title)
            rows[-1]["figure_axes"] = len(fig.axes)
            figures += plots.save(fig, out_dir / f"{_named(e.name, joint)}.png", force=force)
    return {"bits": bits, "quick": quick, "rate": rate, "fixed_seeds": True, "out": str(out_dir),
            "key": str(out_dir / "demo.key"),
            "experiments": rows, "figures": [str(f) for f in figures]}


def _row(e: Experiment, joint: str | None, saved: Any, loaded: Any, plain: Any, seconds: float) -> dict[str, Any]:
    """One table row: the experiment, or one joint of it."""
    def of(result: Any) -> tuple[dict[str, Any], Any]:
        if joint is None:
            return result.metrics, result.trace
        return result.metrics["joints"][joint], result.joint_traces[joint]

    (s, tr), (m, loaded_trace), (p, plain_trace) = of(saved), of(loaded), of(plain)
    return {
        "experiment": _named(e.name, joint),
        "alpha": list(e.alpha[joint] if isinstance(e.alpha, dict) else e.alpha),
        "world": e.note or "as recorded",
        "steps": saved.metrics["steps"],
        "saving_max_position_error": s["max_position_error"],
        "saving_rms_position_error": s["rms_position_error"],
        "saving_rms_force_sum": s["rms_force_sum"],
        "replay_rms_reproduction_error": m["rms_reproduction_error"],
        "replay_max_reproduction_error": m["max_reproduction_error"],
        "replay_tau_env_rms_error": m["tau_env_rms_error"],
        "replay_tau_env_ratio": m["tau_env_ratio"],
        "replay_tau_env_reference_mean": m["tau_env_reference_mean"],
        "replay_observer_bias": m["observer_bias"],
        "plaintext_replay_rms_reproduction_error": p["rms_reproduction_error"],
        "plaintext_replay_tau_env_rms_error": p["tau_env_rms_error"],
        # what encryption costs in replay: the encrypted follower's largest distance from the plaintext one
        "plaintext_follower_max_deviation": float(np.max(np.abs(loaded_trace["theta_f"] - plain_trace["theta_f"]))),
        "angle_ratio": (float(np.ptp(loaded_trace["theta_f"]) / np.ptp(tr["theta_l"])) if np.ptp(tr["theta_l"])
                        else 0.0),
        "duration_ratio": loaded.metrics["steps"] / saved.metrics["steps"],
        "record_step_median_ms": s["step_median_ms"],
        "replay_step_median_ms": m["step_median_ms"],
        "seconds": seconds,
    }
