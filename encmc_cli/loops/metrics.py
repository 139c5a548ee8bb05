"""The numbers a run is judged by: coupling quality while saving (eq. (3)), reproduction while loading."""

from __future__ import annotations

from typing import Any

import numpy as np

from encmc_cli.loops.trace import Trace


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if x.size else 0.0


def _latency(wall: np.ndarray) -> dict[str, float]:
    return {"step_median_ms": float(np.median(wall) * 1e3) if wall.size else 0.0,
            "step_p99_ms": float(np.percentile(wall, 99) * 1e3) if wall.size else 0.0}


def tracking_metrics(trace: Trace) -> dict[str, float]:
    """Coupling quality (eq. (3)): position error, the force sum as the observers estimate it and as it truly
    was (τe_l + τe_f: the operator's torque plus the environment's; zero for ideal coupling), and the
    observers' error against the true τe."""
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
        "rms_true_force_sum": _rms(s["tau_l"] + s["tau_f"]),
        "rms_observer_error": _rms(observer),
        "motion_range": float(np.ptp(s["theta_l"])) if dtheta.size else 0.0,
        "max_contact_torque": float(np.max(s["tau_f"])) if dtheta.size else 0.0,
        **_latency(wall),
    }


def reproduction_metrics(trace: Trace, alpha_tau: float | None = None) -> dict[str, Any]:
    """How well a replay reproduced the (scaled) recorded motion (the paper's section 3.2 goals).

    - Position: RMS and max |θf - αx θl| against the archive's θl (the leader's measured angle).
    - Force, as it truly acted: the follower's true environment torque τe_f against the reference, α_y times the
      saving run's true contact torque where the trace has it (``reference_tau``, from a truth file; ``alpha_tau``
      is then the archive's α_y, decrypted by the plant side), else -α_y τ̂e_l, the leader's recorded estimate.
      Over the steps in contact (the follower's, and the saving run's where the truth is known; an estimate is
      never exactly zero, so it cannot mark contact): ``tau_env_ratio`` (mean follower torque over mean
      reference) and ``tau_env_rms_error``; both None without contact. ``tau_env_reference`` says which
      reference was used, ``tau_env_reference_mean`` its mean over those steps (a ratio of tiny torques is noise).
    - The follower's observer, separately: its bias and RMS error (τ̂e_f - τe_f) over the same steps.
    - ``rms_observer_force_sum``: RMS |τ̂e_f + α_y τ̂e_l| over the follower's contact, i.e. what the two
      estimates say, which is not the force reproduced.
    """
    s = trace.signals
    position = s["theta_f"] - s["target_theta"]
    # τ̂e_l at row k is the leader's estimate from step k-1: compare the follower's at step k-1.
    estimate_sum = s["tau_hat_f"][:-1] + s["target_tau"][1:]
    tau_f = s["tau_f"]
    if "reference_tau" in s:
        reference = (1.0 if alpha_tau is None else alpha_tau) * s["reference_tau"]
        kind, contact = "saving run's true torque", (tau_f > 0) | (reference != 0)
    else:
        reference = np.r_[-s["target_tau"][1:], 0.0]
        kind, contact = "leader's recorded estimate", tau_f > 0
        contact[-1:] = False  # the last step has no next row to take the estimate from
    follower_contact = tau_f[:-1] > 0
    mean_reference = float(np.mean(reference[contact])) if contact.any() else 0.0
    observer = (s["tau_hat_f"] - tau_f)[contact]
    return {
        "rms_reproduction_error": _rms(position),
        "max_reproduction_error": float(np.max(np.abs(position))) if position.size else 0.0,
        "target_range": float(np.ptp(s["target_theta"])) if position.size else 0.0,
        "tau_env_ratio": float(np.mean(tau_f[contact])) / mean_reference if mean_reference else None,
        "tau_env_rms_error": _rms(tau_f[contact] - reference[contact]) if contact.any() else None,
        "tau_env_reference": kind,
        "tau_env_steps": int(contact.sum()),
        "tau_env_reference_mean": mean_reference if contact.any() else None,
        "observer_bias": float(np.mean(observer)) if observer.size else None,
        "observer_rms_error": _rms(observer) if observer.size else None,
        "rms_observer_force_sum": _rms(estimate_sum[follower_contact]),
        "mean_contact_torque": float(np.mean(tau_f[:-1][follower_contact])) if follower_contact.any() else 0.0,
        "contact_steps": int(follower_contact.sum()),
        **_latency(s["wall"]),
    }
