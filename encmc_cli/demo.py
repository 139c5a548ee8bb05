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

from encmc_cli.archive import open_archive
from encmc_cli.atomic import check_writable
from encmc_cli.crypto import keys
from encmc_cli.editing import scale_archive
from encmc_cli.recording import record_session
from encmc_cli.replay import replay_archive
from encmc_cli.scenarios import get_scenario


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

    for path in outputs(out_dir, bits):
        check_writable(path, force)
    secret = keys.generate(bits)
    keys.save_key_pair(secret, out_dir / "demo", force=force)
    rows = []
    figures = []
    for e in EXPERIMENTS:
        scenario = get_scenario(e.scenario)
        if quick:
            scenario = scenario.override({"duration": e.quick_duration})
        report = (lambda phase: (lambda k: on_progress(f"{e.name}: {phase}", k + 1, scenario.steps))
                  ) if on_progress else (lambda phase: None)
        started = time.perf_counter()
        archive_path, scaled_path = out_dir / f"{e.name}.h5", out_dir / f"{e.name}-scaled.h5"
        saved = record_session(scenario, secret, archive_path, force=force, keep_ciphertext_values=True,
                               on_step=report("record"))
        with open_archive(archive_path, content=False) as archive:  # the memory: public key only
            scale_archive(archive, e.alpha, scaled_path, force=force)
        with open_archive(scaled_path, content=False) as archive:
            loaded = replay_archive(scenario, secret, archive, keep_ciphertext_values=True,
                                    on_step=report("replay"))
        seconds = time.perf_counter() - started
        s, m = saved.summary, loaded.metrics()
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
            "angle_ratio": float(np.ptp(loaded.theta_f) / np.ptp(tr["theta_l"])) if np.ptp(tr["theta_l"]) else 0.0,
            "contact_torque_ratio": m["mean_contact_torque"] / saving_contact if saving_contact else None,
            "record_step_median_ms": s["step_median_ms"],
            "replay_step_median_ms": m["step_median_ms"],
            "seconds": seconds,
        })
        p = int(secret.public.group.p)
        panels = plots.saving_panels(tr["t"], tr["theta_l"], tr["theta_f"], tr["tau_hat_l"], tr["tau_hat_f"],
                                     saved.enc_theta_c2, saved.enc_tau_c2, p)
        panels += plots.loading_panels(loaded.t, loaded.theta_f, loaded.target_theta, loaded.tau_hat_f,
                                       loaded.target_tau, loaded.enc_theta_c2, loaded.enc_tau_c2, p)
        title = f"{scenario.description}; replayed with alpha = {e.alpha}; {bits}-bit key"
        fig = plots.figure(panels, title)
        rows[-1]["figure_axes"] = len(fig.axes)
        figures += plots.save(fig, out_dir / f"{e.name}.png", force=force)
    return {"bits": bits, "quick": quick, "out": str(out_dir), "key": str(out_dir / "demo.key"),
            "experiments": rows, "figures": [str(f) for f in figures]}
