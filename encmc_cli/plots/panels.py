"""The paper's figures: panels (a)-(d) of the saving phase, (e)-(h) of the loading phase, as matplotlib Figures.

Figures are made with :class:`matplotlib.figure.Figure`, never through pyplot, so that nothing here chooses or
changes a backend (a notebook keeps its inline figures) and no figure lingers in pyplot's global state.
Ciphertext panels show both components of each ciphertext, c1 = g^r and c2 = m h^r, divided by p, over time, as
small dots: what an observer of the memory or the network sees is their distribution, which should look uniform
on (0, 1) whatever the motion (the paper plots c2's integer value; above 1000 bits that does not fit a float).
Torques are drawn in mN m, as the command line's tables give them; legends sit under their panels, off the data.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from encmc_cli.infra.atomic import atomic_outputs

LEADER, FOLLOWER = "tab:red", "tab:blue"


C1 = "tab:gray"


@dataclass(frozen=True)
class Series:
    t: np.ndarray
    y: np.ndarray
    label: str
    color: str
    style: str = "-"
    size: float = 1.0  # a marker's size in points (dots of a ciphertext panel)


@dataclass(frozen=True)
class Panel:
    letter: str
    title: str
    ylabel: str
    series: tuple[Series, ...]


def over_p(components: list[int], p: int) -> np.ndarray:
    """Ciphertext components as fractions of p (Python's integer division is exact and correctly rounded for
    integers beyond a float's range)."""
    p = int(p)
    return np.array([int(c) / p for c in components])


#: The two components of a stored ciphertext as the legend names them: ElGamal's; a packed (lattice) archive's
#: are CKKS_LABELS.
ELGAMAL_LABELS = ("c1 = g^r", "c2 = m h^r")
#: A CKKS ciphertext's two polynomials, a coefficient per step, modulo the first prime q (crypto/lattice/ckks.py).
CKKS_LABELS = ("c0 coefficients / q", "c1 coefficients / q")


def ciphertext_series(t: np.ndarray, c1: list[int], c2: list[int], p: int,
                      labels: tuple[str, str] = ELGAMAL_LABELS) -> tuple[Series, Series]:
    """c1 / p and c2 / p over time as small dots."""
    return (Series(t, over_p(c1, p), labels[0], C1, ".", 1.5),
            Series(t, over_p(c2, p), labels[1], LEADER, ".", 1.5))


def plain_log_ticks(ax: object) -> None:
    """Log axes labelled with plain numbers at the decades (0.1, 1, 10; 1e+06 beyond), no label between them
    (matplotlib's default writes minor ticks as 6×10⁰)."""
    from matplotlib import ticker

    for axis in (ax.xaxis, ax.yaxis):  # type: ignore[attr-defined]
        if axis.get_scale() == "log":
            axis.set_major_formatter(ticker.FuncFormatter(lambda value, _: f"{value:g}"))
            axis.set_minor_formatter(ticker.NullFormatter())


def figure(panels: list[Panel], title: str, columns: int = 4) -> Figure:
    """The panels on a grid of ``columns``, titled with their letters."""
    rows = (len(panels) + columns - 1) // columns
    fig = Figure(figsize=(4.2 * columns, 3.2 * rows))
    axes = fig.subplots(rows, columns, squeeze=False)
    for ax, panel in zip(axes.ravel(), panels):
        for s in panel.series:
            ax.plot(s.t, s.y, s.style, color=s.color, label=s.label, linewidth=1.2, markersize=s.size)
        ax.set_title(f"({panel.letter}) {panel.title}", fontsize=10)
        ax.set_xlabel("time [s]")
        ax.set_ylabel(panel.ylabel)
        ax.grid(alpha=0.3)
        if len(panel.series) > 1:  # under the panel, off the data
            ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=2, frameon=False,
                      markerscale=4)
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


#: A ciphertext panel's y-axis: both components as fractions of p.
CIPHERTEXT_AXIS = "component / p"

#: Torques are drawn in mN m (the tables' unit); the traces hold N m.
MILLI = 1e3


def saving_panels(t: np.ndarray, theta_l: np.ndarray, theta_f: np.ndarray, tau_l: np.ndarray, tau_f: np.ndarray,
                  enc_theta: tuple[list[int], list[int]], enc_tau: tuple[list[int], list[int]],
                  p: int, labels: tuple[str, str] = ELGAMAL_LABELS) -> list[Panel]:
    """Panels (a)-(d): θ_l and θ_f, τ̂e_l and τ̂e_f, Enc(θ_l), Enc(τ̂e_l) (saving phase; ciphertexts as (c1, c2))."""
    return [
        Panel("a", "rotation angle", "angle [rad]",
              (Series(t, theta_l, "leader", LEADER), Series(t, theta_f, "follower", FOLLOWER, "--"))),
        Panel("b", "estimated reaction torque", "torque [mN m]",
              (Series(t, MILLI * tau_l, "leader", LEADER), Series(t, MILLI * tau_f, "follower", FOLLOWER, "--"))),
        Panel("c", "encrypted angle Enc(θ_l)", CIPHERTEXT_AXIS, ciphertext_series(t, *enc_theta, p, labels)),
        Panel("d", "encrypted torque Enc(τ̂e_l)", CIPHERTEXT_AXIS, ciphertext_series(t, *enc_tau, p, labels)),
    ]


def loading_panels(t: np.ndarray, theta_f: np.ndarray, target_theta: np.ndarray, tau_f: np.ndarray,
                   target_tau: np.ndarray, enc_theta: tuple[list[int], list[int]],
                   enc_tau: tuple[list[int], list[int]], p: int,
                   labels: tuple[str, str] = ELGAMAL_LABELS) -> list[Panel]:
    """Panels (e)-(h): θ_f with the recorded (scaled) θ_l, τ̂e_f with the recorded τ̂e_l, and the loaded
    ciphertexts Enc(α_x θ_l), Enc(α_y τ̂e_l) as (c1, c2) (loading phase)."""
    return [
        Panel("e", "rotation angle", "angle [rad]",
              (Series(t, target_theta, "recorded leader (scaled)", LEADER),
               Series(t, theta_f, "follower", FOLLOWER, "--"))),
        Panel("f", "estimated reaction torque", "torque [mN m]",
              (Series(t, MILLI * target_tau, "recorded leader (scaled)", LEADER),
               Series(t, MILLI * tau_f, "follower", FOLLOWER, "--"))),
        Panel("g", "loaded Enc(α_x θ_l)", CIPHERTEXT_AXIS, ciphertext_series(t, *enc_theta, p, labels)),
        Panel("h", "loaded Enc(α_y τ̂e_l)", CIPHERTEXT_AXIS, ciphertext_series(t, *enc_tau, p, labels)),
    ]


def stored_panels(Ts: float, enc_theta: tuple[list[int], list[int]], enc_tau: tuple[list[int], list[int]],
                  p: int, labels: tuple[str, str] = ELGAMAL_LABELS) -> list[Panel]:
    """What the memory holds: the stored Enc(θ_l) and Enc(τ̂e_l) as (c1, c2) over time (e.g. after a scaling)."""
    t = np.arange(len(enc_theta[0])) * Ts
    return [
        Panel("g", "stored Enc(α_x θ_l)", CIPHERTEXT_AXIS, ciphertext_series(t, *enc_theta, p, labels)),
        Panel("h", "stored Enc(α_y τ̂e_l)", CIPHERTEXT_AXIS, ciphertext_series(t, *enc_tau, p, labels)),
    ]
