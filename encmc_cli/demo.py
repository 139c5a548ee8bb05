"""The paper's section 4 end to end: key, four experiments recorded, scaled without keys, and replayed.

Experiments (saving scenario, α): free motion (1, 1), contact (1, 1), free motion (2, 1), contact (1, 2).
Each writes its archive, its scaled archive and one 8-panel figure, (a)-(d) saving and (e)-(h) loading.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from encmc_cli import api
from encmc_cli.atomic import check_writable
from encmc_cli.errors import EncmcError


@dataclass(frozen=True)
class Experiment:
    name: str
    scenario: str
    alpha: tuple[float, float]
    quick_duration: float  # long enough to include the contact, in --quick


EXPERIMENTS = (
    Experiment("free", "free", (1.0, 1.0), 3.0),
    Experiment("contact", "contact", (1.0, 1.0), 6.5),
    Experiment("scaling-free", "scaling-free", (2.0, 1.0), 3.0),
    Experiment("scaling-contact", "scaling-contact", (1.0, 2.0), 3.5),
)


def outputs(out_dir: Path, bits: int) -> list[Path]:
    """Every file the demo writes, so that all can be checked before any work starts."""
    files = [out_dir / "demo.pub", out_dir / "demo.key"]
    for e in EXPERIMENTS:
        files += [out_dir / f"{e.name}.h5", out_dir / f"{e.name}-scaled.h5", out_dir / f"{e.name}.png"]
    return files


def run_demo(out_dir: Path, bits: int, quick: bool, force: bool,
             on_progress: Callable[[str, int, int], None] | None = None) -> dict[str, Any]:
    """Run the four experiments; returns the table rows and the paths written."""
    from encmc_cli import plots  # matplotlib only here

    api.check_bits(bits)
    if out_dir.exists() and not out_dir.is_dir():
        raise EncmcError(f"{out_dir} is a file, not a folder", "give --out a folder (it is created if needed)")
    out_dir.mkdir(parents=True, exist_ok=True)
    for path in outputs(out_dir, bits):
        check_writable(path, force)
    secret = api.generate_key(bits)
    api.save_key(secret, out_dir / "demo", force=force)
    rows = []
    figures = []
    for e in EXPERIMENTS:
        duration = e.quick_duration if quick else None
        report = (lambda phase: (lambda done, total: on_progress(f"{e.name}: {phase}", done, total))
                  ) if on_progress else (lambda phase: None)
        started = time.perf_counter()
        archive_path, scaled_path = out_dir / f"{e.name}.h5", out_dir / f"{e.name}-scaled.h5"
        # the paper's fixed seeds: the demo's archives can be re-simulated from their public metadata
        saved = api.record(secret, e.scenario, duration=duration, out=archive_path, force=force,
                           seed=api.build_scenario(e.scenario).trajectory.seed, on_step=report("record"))
        api.scale(archive_path, e.alpha, out=scaled_path, force=force)  # the memory: public key only
        loaded = api.replay(scaled_path, secret, on_step=report("replay"))
        seconds = time.perf_counter() - started
        s, m = saved.metrics, loaded.metrics
        tr = saved.trace
        contact = tr["tau_f"] > 0
        saving_contact = float(np.mean(tr["tau_f"][contact])) if contact.any() else 0.0
        rows.append({
            "experiment": e.name,
            "alpha": list(e.alpha),
            "steps": s["steps"],
            "saving_max_position_error": s["max_position_error"],
            "saving_rms_force_sum": s["rms_force_sum"],
            "replay_rms_reproduction_error": m["rms_reproduction_error"],
            "replay_rms_force_error": m["rms_force_reproduction_error"],
            "angle_ratio": float(np.ptp(loaded.trace["theta_f"]) / np.ptp(tr["theta_l"])) if np.ptp(tr["theta_l"]) else 0.0,
            "contact_torque_ratio": m["mean_contact_torque"] / saving_contact if saving_contact else None,
            "record_step_median_ms": s["step_median_ms"],
            "replay_step_median_ms": m["step_median_ms"],
            "seconds": seconds,
        })
        panels = saved.panels() + loaded.panels()
        title = f"{saved.trace.scenario.description}; replayed with alpha = {e.alpha}; {bits}-bit key"
        fig = plots.figure(panels, title)
        rows[-1]["figure_axes"] = len(fig.axes)
        figures += plots.save(fig, out_dir / f"{e.name}.png", force=force)
    return {"bits": bits, "quick": quick, "fixed_seeds": True, "out": str(out_dir), "key": str(out_dir / "demo.key"),
            "experiments": rows, "figures": [str(f) for f in figures]}
