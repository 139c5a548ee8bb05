"""The numbers a run is judged by: coupling quality while saving (eq. (3)), reproduction while loading."""

from __future__ import annotations

import numpy as np

from encmc_cli.loops.trace import Trace


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if x.size else 0.0


def _latency(wall: np.ndarray) -> dict[str, float]:
    return {"step_median_ms": float(np.median(wall) * 1e3) if wall.size else 0.0,
            "step_p99_ms": float(np.percentile(wall, 99) * 1e3) if wall.size else 0.0}


def tracking_metrics(trace: Trace) -> dict[str, float]:
    """Coupling quality (eq. (3)): position error, force sum, and the observers' error against the true τe."""
    s = trace.signals
    dtheta = s["theta_l"] - s["theta_f"]
    force_sum = s["tau_hat_l"] + s["tau_hat_f"]
    # τ̂e at step k estimates τe up to t_k, filtered; compare with the true torque at t_k.
    observer = np.concatenate([s["tau_hat_l"] - s["tau_l"], s["tau_hat_f"] - s["tau_f"]])
    wall = s["wall"]
    return {
        "max_position_error": float(np.max(np.abs(dtheta))) if dtheta.size else 0.0,
        "rms_position_error": _rms(dtheta),
        "rms_force_sum": _rms(force_sum),
        "rms_observer_error": _rms(observer),
        "motion_range": float(np.ptp(s["theta_l"])) if dtheta.size else 0.0,
        "max_contact_torque": float(np.max(s["tau_f"])) if dtheta.size else 0.0,
        **_latency(wall),
    }


def reproduction_metrics(trace: Trace) -> dict[str, float]:
    """How well a replay reproduced the (scaled) recorded motion: RMS and max |θf - αx θl|, and in contact RMS
    |τ̂e_f + αy τ̂e_l| (the follower's force against the recorded one: the paper's section 3.2 goals)."""
    s = trace.signals
    position = s["theta_f"] - s["target_theta"]
    # τ̂e_l at row k is the leader's estimate from step k-1: compare the follower's at step k-1.
    force = s["tau_hat_f"][:-1] + s["target_tau"][1:]
    contact = s["tau_f"][:-1] > 0
    return {
        "rms_reproduction_error": _rms(position),
        "max_reproduction_error": float(np.max(np.abs(position))) if position.size else 0.0,
        "target_range": float(np.ptp(s["target_theta"])) if position.size else 0.0,
        "rms_force_reproduction_error": _rms(force[contact]),
        "mean_contact_torque": float(np.mean(s["tau_f"][:-1][contact])) if contact.any() else 0.0,
        "contact_steps": int(contact.sum()),
        **_latency(s["wall"]),
    }
