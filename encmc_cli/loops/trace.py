"""What a loop leaves behind: each step as a :class:`Step`, and a whole run as a :class:`Trace` of time-major NumPy
arrays in SI units, one per named signal (``UNITS`` gives each name's unit)."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from encmc_cli.crypto.elgamal import CipherArray
from encmc_cli.errors import EncmcError
from encmc_cli.roles.layout import SHARED, XI_ORDER

if TYPE_CHECKING:
    from encmc_cli.sim.scenarios import Scenario

TRACE_FIELDS = ("t", "theta_l", "theta_f", "omega_l", "omega_f", "tau_hat_l", "tau_hat_f", "tau_l", "tau_f",
                "current_l", "current_f", "theta_ref", "wall")
#: The unit of every signal name a trace may hold (saving and loading runs).
UNITS = {"t": "s", "theta_l": "rad", "theta_f": "rad", "omega_l": "rad/s", "omega_f": "rad/s",
         "tau_hat_l": "N m", "tau_hat_f": "N m", "tau_l": "N m", "tau_f": "N m", "current_l": "A",
         "current_f": "A", "theta_ref": "rad", "wall": "s", "target_theta": "rad", "target_tau": "N m",
         "reference_tau": "N m"}


@dataclass
class Step:
    """One sampling period k: signals at t_k, the currents the controllers commanded at step k (applied over
    [t_k, t_k+1), or, through a simulated network, from the reply's arrival or not at all), and the step's
    cost."""

    k: int
    t: float
    theta_l: float
    theta_f: float
    omega_l: float
    omega_f: float
    tau_hat_l: float  # τ̂e computed at step k
    tau_hat_f: float
    tau_l: float  # true external torque at t_k
    tau_f: float
    current_l: float
    current_f: float
    theta_ref: float
    wall: float  # s spent in the controller step (encode/encrypt, ⊗, Dec+)
    own_l: np.ndarray | None = None  # plant side's [x, θ, ω, τ̂e(k-1), f] (plaintext; never archived)
    own_f: np.ndarray | None = None
    enc_theta_l: CipherArray | None = None  # Enc(θ_l,k) as it entered the leader's controller
    enc_tau_l: CipherArray | None = None  # Enc(τ̂e_l,k-1) likewise (the value the controller was given)
    psi_error: np.ndarray | None = None  # |Dec+ ψ - Φ ξ| of both arms' outputs (encrypted runs)


@dataclass
class Trace:
    """A whole run as named, time-major arrays in SI units (one entry per step), for metrics and plots.

    ``trace["theta_f"]`` is one signal, ``trace.units["theta_f"]`` its unit, ``trace.names`` the names in order
    and ``trace.to_array()`` all of them as one (steps, signals) array. A saving run's trace also keeps the
    largest |own signal| of both arms, the largest decoding error of each controller output (for the quantization
    bounds) and, when asked, the ciphertexts.
    """

    scenario: Scenario | None
    signals: dict[str, np.ndarray]
    enc_theta_l: list[CipherArray] = field(default_factory=list)
    enc_tau_l: list[CipherArray] = field(default_factory=list)
    own_abs_max: np.ndarray = field(default_factory=lambda: np.zeros(9))  # max |own| over both arms
    #: |Dec+ ψ - Φ ξ| per step and output, (steps, 16) as [leader (8), follower (8)] (empty for a plaintext run)
    psi_error: np.ndarray = field(default_factory=lambda: np.zeros((0, 16)))

    @property
    def psi_error_abs_max(self) -> np.ndarray:
        """max over the run of |Dec+ ψ - Φ ξ| per output (zero for a plaintext run)."""
        return self.psi_error.max(axis=0) if self.psi_error.size else np.zeros(16)

    @property
    def xi_abs_max(self) -> np.ndarray:
        """max |ξ_j| over the run and both arms, in ξ's order."""
        return np.concatenate([self.own_abs_max, self.own_abs_max[SHARED]])[XI_ORDER]

    def __getitem__(self, name: str) -> np.ndarray:
        return self.signals[name]

    @property
    def names(self) -> list[str]:
        return list(self.signals)

    @property
    def units(self) -> dict[str, str]:
        return {name: UNITS.get(name, "") for name in self.signals}

    def to_array(self, names: list[str] | None = None) -> np.ndarray:
        """The signals ``names`` (default: all) as one time-major (steps, len(names)) array."""
        return np.column_stack([self.signals[n] for n in (names or self.names)])


class TraceBuilder:
    """Accumulates steps into a :class:`Trace`: floats only, plus ciphertexts when asked (tests, small runs)."""

    def __init__(self, scenario: Scenario, keep_ciphertexts: bool = False) -> None:
        self.trace = Trace(scenario, {})
        self.keep_ciphertexts = keep_ciphertexts
        self._rows: dict[str, list[float]] = {name: [] for name in TRACE_FIELDS}
        self._errors: list[np.ndarray] = []

    def add(self, step: Step) -> None:
        for name in TRACE_FIELDS:
            self._rows[name].append(getattr(step, name))
        for own in (step.own_l, step.own_f):
            np.maximum(self.trace.own_abs_max, np.abs(own), out=self.trace.own_abs_max)
        if step.psi_error is not None:
            self._errors.append(step.psi_error)
        if self.keep_ciphertexts and step.enc_theta_l is not None:
            self.trace.enc_theta_l.append(step.enc_theta_l)
            self.trace.enc_tau_l.append(step.enc_tau_l)

    def finish(self) -> Trace:
        self.trace.signals = {name: np.asarray(values, dtype=float) for name, values in self._rows.items()}
        if self._errors:
            self.trace.psi_error = np.array(self._errors)
        return self.trace


def collect(periods: Iterator[list[Step]], scenario: Scenario, keep_ciphertexts: bool = False) -> list[Trace]:
    """A run of a loop to the end (per period, every joint's :class:`Step`), as one :class:`Trace` per joint."""
    builders: list[TraceBuilder] = []
    for period in periods:
        if not builders:
            builders = [TraceBuilder(scenario, keep_ciphertexts) for _ in period]
        for builder, step in zip(builders, period):
            builder.add(step)
    if not builders:
        raise EncmcError("the run has no steps", "record for at least one sampling period")
    return [builder.finish() for builder in builders]
