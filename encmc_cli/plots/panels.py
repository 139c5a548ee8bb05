"""The paper's figures: panels (a)-(d) of the saving phase, (e)-(h) of the loading phase, as matplotlib Figures.

Figures are made with :class:`matplotlib.figure.Figure`, never through pyplot, so that nothing here chooses or
changes a backend (a notebook keeps its inline figures) and no figure lingers in pyplot's global state.
Ciphertext panels show the integer value of each ciphertext's second component c2 = m h^r over time, as the paper
does; above 1000 bits such integers do not fit a float and the panel shows c2 / p instead.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from encmc_cli.infra.atomic import atomic_outputs

LEADER, FOLLOWER = "tab:red", "tab:blue"


@dataclass(frozen=True)
class Series:
    t: np.ndarray
    y: np.ndarray
    label: str
    color: str
    style: str = "-"


@dataclass(frozen=True)
class Panel:
    letter: str
    title: str
    ylabel: str
    series: tuple[Series, ...]


def ciphertext_values(c2: list[int], p: int) -> tuple[np.ndarray, str]:
    """Plottable values of ciphertext components: the integers themselves, or c2 / p above 1000 bits."""
    if int(p).bit_length() <= 1000:
        return np.array([float(c) for c in c2]), "value"
    return np.array([c / int(p) for c in c2]), "value / p"


def figure(panels: list[Panel], title: str, columns: int = 4) -> Figure:
    """The panels on a grid of ``columns``, titled with their letters."""
    rows = (len(panels) + columns - 1) // columns
    fig = Figure(figsize=(4.2 * columns, 3.2 * rows))
    axes = fig.subplots(rows, columns, squeeze=False)
    for ax, panel in zip(axes.ravel(), panels):
        for s in panel.series:
            ax.plot(s.t, s.y, s.style, color=s.color, label=s.label, linewidth=1.2)
        ax.set_title(f"({panel.letter}) {panel.title}", fontsize=10)
        ax.set_xlabel("time [s]")
        ax.set_ylabel(panel.ylabel)
        ax.grid(alpha=0.3)
        if len(panel.series) > 1:
            ax.legend(fontsize=8)
    for ax in axes.ravel()[len(panels):]:
        ax.remove()
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def save(fig: Figure, path: Path, pdf: bool = False, force: bool = True) -> list[Path]:
    """Save as PNG (and PDF), both or neither (atomically); returns the paths written."""
    targets = [path.with_suffix(suffix) for suffix in ((".png", ".pdf") if pdf else (".png",))]
    with atomic_outputs(targets, force=force) as temps:
        for target, tmp in zip(targets, temps):
            fig.savefig(tmp, format=target.suffix[1:], dpi=110)
    return targets


def saving_panels(t: np.ndarray, theta_l: np.ndarray, theta_f: np.ndarray, tau_l: np.ndarray, tau_f: np.ndarray,
                  enc_theta: list[int], enc_tau: list[int], p: int) -> list[Panel]:
    """Panels (a)-(d): θ_l and θ_f, τ̂e_l and τ̂e_f, Enc(θ_l), Enc(τ̂e_l) (saving phase)."""
    enc_theta_y, unit = ciphertext_values(enc_theta, p)
    enc_tau_y, _ = ciphertext_values(enc_tau, p)
    return [
        Panel("a", "rotation angle", "angle [rad]",
              (Series(t, theta_l, "leader", LEADER), Series(t, theta_f, "follower", FOLLOWER, "--"))),
        Panel("b", "estimated reaction torque", "torque [N m]",
              (Series(t, tau_l, "leader", LEADER), Series(t, tau_f, "follower", FOLLOWER, "--"))),
        Panel("c", "encrypted angle Enc(θ_l)", f"c2 {unit}", (Series(t, enc_theta_y, "Enc(θ_l)", LEADER, "."),)),
        Panel("d", "encrypted torque Enc(τ̂e_l)", f"c2 {unit}", (Series(t, enc_tau_y, "Enc(τ̂e_l)", LEADER, "."),)),
    ]


def loading_panels(t: np.ndarray, theta_f: np.ndarray, target_theta: np.ndarray, tau_f: np.ndarray,
                   target_tau: np.ndarray, enc_theta: list[int], enc_tau: list[int], p: int) -> list[Panel]:
    """Panels (e)-(h): θ_f with the recorded (scaled) θ_l, τ̂e_f with the recorded τ̂e_l, and the loaded
    ciphertexts Enc(α_x θ_l), Enc(α_y τ̂e_l) (loading phase)."""
    enc_theta_y, unit = ciphertext_values(enc_theta, p)
    enc_tau_y, _ = ciphertext_values(enc_tau, p)
    return [
        Panel("e", "rotation angle", "angle [rad]",
              (Series(t, target_theta, "recorded leader (scaled)", LEADER),
               Series(t, theta_f, "follower", FOLLOWER, "--"))),
        Panel("f", "estimated reaction torque", "torque [N m]",
              (Series(t, target_tau, "recorded leader (scaled)", LEADER),
               Series(t, tau_f, "follower", FOLLOWER, "--"))),
        Panel("g", "loaded Enc(α_x θ_l)", f"c2 {unit}", (Series(t, enc_theta_y, "loaded", LEADER, "."),)),
        Panel("h", "loaded Enc(α_y τ̂e_l)", f"c2 {unit}", (Series(t, enc_tau_y, "loaded", LEADER, "."),)),
    ]


def stored_panels(Ts: float, enc_theta: list[int], enc_tau: list[int], p: int) -> list[Panel]:
    """What the memory holds: the stored Enc(θ_l) and Enc(τ̂e_l) over time (e.g. after a scaling)."""
    t = np.arange(len(enc_theta)) * Ts
    enc_theta_y, unit = ciphertext_values(enc_theta, p)
    enc_tau_y, _ = ciphertext_values(enc_tau, p)
    return [
        Panel("g", "stored Enc(α_x θ_l)", f"c2 {unit}", (Series(t, enc_theta_y, "stored", LEADER, "."),)),
        Panel("h", "stored Enc(α_y τ̂e_l)", f"c2 {unit}", (Series(t, enc_tau_y, "stored", LEADER, "."),)),
    ]
