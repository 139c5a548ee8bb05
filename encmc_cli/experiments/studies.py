"""Sensitivity studies of the simulated loop: the delay margin and the quantization study (``encmc study``).

Both sweep one thing and run the saving loop to the end or to its safe stop, which is how this loop goes
unstable: the plant side stops the moment a decoded value leaves its declared bound, or a current would take the
arm past its velocity bound (10 rad/s on the built-in arm) or its range.

- :func:`delay_study`: the round trip between the plant and controller sides (:mod:`encmc_cli.sim.network`)
  from 0 up past the first delay at which the loop stops; the delay margin is the largest delay that ran. It
  runs the plaintext loop by default: the loop code is the same with a key (roles.plant), and the encrypted
  run differs from it only by quantization, which the second study measures.
- :func:`quantization_study`: γ_ξ and γ_Φ each over decades at given key sizes: the largest deviation of the
  encrypted run from the plaintext one, the estimate from the outputs' measured decoding errors
  (:func:`encmc_cli.sim.stability.deviation_estimate`; an estimate, not a bound: see its docstring), the
  a-priori estimate from the gains alone, and the outcome
  (ran, unstable, or refused because the encoded values would overflow the group). Angle sensing is continuous
  (``arm.encoder_counts`` = 0) so that the deviation is the encryption's alone; with the default encoder the
  deviation does not fall below a count or two whatever γ (tests/loops/test_saving.py).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

from encmc_cli.crypto.secret import SecretKey
from encmc_cli.errors import ControllerLost, EncmcError, SafeStop
from encmc_cli.loops.metrics import tracking_metrics
from encmc_cli.loops.saving import run_saving
from encmc_cli.sim import stability
from encmc_cli.sim.scenarios import Scenario, get_scenario

#: The metrics a study row keeps of a run that ended.
KEPT = ("rms_position_error", "max_position_error", "rms_force_sum", "rms_true_force_sum", "rms_observer_error",
        "max_contact_torque")


def _run(scenario: Scenario, key: SecretKey | None = None) -> tuple[dict[str, Any], Any]:
    """(outcome and metrics, trace or None) of one saving run that may stop."""
    try:
        trace = run_saving(scenario, key)[0]
    except SafeStop as stop:
        return {"outcome": "unstable", "why": stop.what}, None
    except ControllerLost as lost:
        return {"outcome": "lost", "why": lost.what}, None
    m = tracking_metrics(trace)
    return {"outcome": "ran", "why": "", **{name: m[name] for name in KEPT}}, trace


def delay_study(scenarios: Iterable[str] = ("free", "contact"), delays: Iterable[float] | None = None,
                jitter: float = 0.0, loss: float = 0.0, overrides: dict[str, Any] | None = None,
                key: SecretKey | None = None, on_run: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """RMS tracking and force errors against the round-trip delay; per scenario, the delay margin (the largest
    delay that ran to the end), the first delay at which the loop stopped (None if none did), and the linearized
    loop's margins on a 0.25-ms grid (``linearized``: about rest, and without friction; the scenario's contact
    linearization where it has a block, its free one otherwise)."""
    delays = [float(x) for x in (np.arange(0.0, 0.0405, 0.0025) if delays is None else delays)]
    names = list(scenarios)
    rows, margins = [], {}
    total, done = len(names) * len(delays), 0
    for name in names:
        base = get_scenario(name).override({"network.jitter": jitter, "network.loss": loss, **(overrides or {})})
        margin, first_stop = None, None
        for delay in sorted(delays):
            scenario = base.override({"network.delay": delay})
            result, _ = _run(scenario, key)
            rows.append({"scenario": name, "delay": delay, "delay_periods": delay / scenario.Ts, **result})
            if result["outcome"] == "ran" and first_stop is None:
                margin = delay
            elif result["outcome"] != "ran" and first_stop is None:
                first_stop = delay
            done += 1
            if on_run:
                on_run(done, total)
        # the linearized loop's margins beside the simulated one (stability.delay_margins): about rest, where
        # friction's slope damps it, and without friction (its slope when the arm moves is near zero)
        load = "contact" if base.environment.block_angle is not None else "free"
        linearized = {kind: stability.delay_margins(base, longest=max(delays, default=0.0),
                                                    nominal_plant=nominal)[load]
                      for kind, nominal in (("at_rest", False), ("no_friction", True))}
        margins[name] = {"margin": margin, "first_unstable": first_stop, "Ts": base.Ts, "linearized": linearized}
    return {"study": "delay", "jitter": jitter, "loss": loss, "encrypted": key is not None, "rows": rows,
            "margins": margins}


def quantization_study(keys: dict[int, SecretKey], scenarios: Iterable[str] = ("free", "contact"),
                       exponents: Iterable[int] = range(2, 9), reference: float = 1e6,
                       duration: float | None = None,
                       on_run: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """γ_ξ and γ_Φ each over 10^exponents (the other at ``reference``), at each key size of ``keys``."""
    gains = [10.0**e for e in exponents]
    pairs = sorted({(g, reference) for g in gains} | {(reference, g) for g in gains})
    names = list(scenarios)
    rows = []
    total, done = len(names) * len(pairs) * len(keys), 0
    for name in names:
        for xi, phi in pairs:
            changes = {"gains.xi": xi, "gains.phi": phi, "arm.encoder_counts": 0}
            if duration is not None:
                changes["duration"] = duration
            scenario = get_scenario(name).override(changes)
            plain_result, plain = _run(scenario)
            for bits, key in sorted(keys.items()):
                row = {"scenario": name, "bits": bits, "gain_xi": xi, "gain_phi": phi}
                try:
                    result, enc = _run(scenario, key)
                except EncmcError as refused:  # before the loop ran: the encoded values would overflow the group
                    result, enc = {"outcome": "refused", "why": refused.what}, None
                row.update(result)
                if enc is not None and plain is not None:
                    deviation = max(float(np.max(np.abs(enc[n] - plain[n]))) for n in ("theta_l", "theta_f"))
                    estimate = stability.deviation_estimate(scenario, enc.psi_error)
                    row.update(max_deviation=deviation, estimate=estimate,
                               a_priori_estimate=stability.quantization_deviation_estimate(scenario, plain.xi_abs_max,
                                                                                     16.5))
                elif plain is None:
                    row["why"] = (row["why"] + "; " if row["why"] else "") + "the plaintext run stopped too"
                rows.append(row)
                done += 1
                if on_run:
                    on_run(done, total)
    return {"study": "quantization", "reference_gain": reference, "rows": rows,
            "sensing": "continuous angle (arm.encoder_counts = 0)"}


def delay_figure(result: dict[str, Any]) -> Any:
    """RMS position error and true force sum (τe_l + τe_f) against delay, per scenario, with the margin
    marked."""
    from matplotlib.figure import Figure

    from encmc_cli.plots.panels import plain_log_ticks

    fig = Figure(figsize=(9.0, 3.4))
    axes = fig.subplots(1, 2)
    for name, margin in result["margins"].items():
        rows = [r for r in result["rows"] if r["scenario"] == name and r["outcome"] == "ran"]
        delays = [1e3 * r["delay"] for r in rows]
        for ax, metric, scale in ((axes[0], "rms_position_error", 1e3), (axes[1], "rms_true_force_sum", 1e3)):
            line, = ax.semilogy(delays, [scale * r[metric] for r in rows], "o-", label=name, markersize=3)
            if margin["first_unstable"] is not None:
                ax.axvline(1e3 * margin["first_unstable"], color=line.get_color(), linestyle=":", linewidth=1)
    axes[0].set_ylabel("RMS |θl - θf| [mrad]")
    axes[1].set_ylabel("RMS |τe_l + τe_f| (true) [mN m]")
    for ax in axes:
        ax.set_xlabel("round-trip delay [ms] (dotted: first run that stopped)")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
        plain_log_ticks(ax)
    fig.suptitle("delay between the plant and controller sides: errors up to the delay margin")
    fig.tight_layout()
    return fig


def quantization_figure(result: dict[str, Any]) -> Any:
    """Largest deviation from the plaintext run (and its estimate) against γ_ξ and γ_Φ, per key size."""
    from matplotlib.figure import Figure

    from encmc_cli.plots.panels import plain_log_ticks

    reference = result["reference_gain"]
    fig = Figure(figsize=(9.0, 3.4))
    axes = fig.subplots(1, 2)
    for ax, swept, fixed in ((axes[0], "gain_xi", "gain_phi"), (axes[1], "gain_phi", "gain_xi")):
        keys = sorted({(r["scenario"], r["bits"]) for r in result["rows"]})
        for name, bits in keys:
            rows = sorted((r for r in result["rows"] if r["scenario"] == name and r["bits"] == bits
                           and r[fixed] == reference and "max_deviation" in r), key=lambda r: r[swept])
            if not rows:
                continue
            x = [r[swept] for r in rows]
            line, = ax.loglog(x, [r["max_deviation"] for r in rows], "o-", markersize=3, label=f"{name}, {bits} bits")
            ax.loglog(x, [r["estimate"] for r in rows], "--", color=line.get_color(), linewidth=1)
        ax.set_xlabel(f"γ_{'ξ' if swept == 'gain_xi' else 'Φ'} (γ_{'Φ' if swept == 'gain_xi' else 'ξ'} = {reference:g})")
        ax.set_ylabel("max |Δθ| [rad] (dashed: estimate)")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7)
        plain_log_ticks(ax)
    fig.suptitle("quantization: deviation of the encrypted loop from the plaintext one")
    fig.tight_layout()
    return fig
