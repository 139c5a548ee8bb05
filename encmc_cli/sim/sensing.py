"""What the plant side knows of its arm: measured angles, estimated velocities and its own friction model.

The true arm (:mod:`encmc_cli.sim.arm`) is not what the plant side sees. It reads an encoder (``arm.encoder_counts``
per revolution, optionally with Gaussian angle noise ``sensing.noise`` drawn from ``sensing.seed``), estimates ω
from the readings, and compensates friction with a model it identified, whose coefficients (``model.a1`` …
``model.a5``) differ from the true arm's.

Velocity (``sensing.velocity``): ``difference`` is the pseudo-differentiator of DOB-based motion control,
ω̂ = g_v s / (s + g_v) applied to the encoder reading: the backward difference of the readings through a
first-order low-pass whose pole is matched (a = exp(-g_v Ts), unit gain at DC),

    ω̂_k = a ω̂_{k-1} + (1 - a) (θ̃_k - θ̃_{k-1}) / Ts,

which never rings, whatever g_v Ts (a Tustin discretization does once g_v > 2/Ts). Its time constant is
1/g_v whatever Ts: 10 ms at the default 100 rad/s (a = 0.14 at the paper's 20 ms, nearly the plain backward
difference; a = 0.82 at 2 ms). ``exact`` hands the plant side the true ω (as encmc 0.1 did).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from encmc_cli.config import default
from encmc_cli.sim.arm import FrictionLaw


@dataclass(frozen=True)
class FrictionModel(FrictionLaw):
    """The plant side's friction model f̂(θ, ω) = â1 θ + â2 atan(â3 ω + â4) + â5 (eq. (5)-(6) with identified
    coefficients; by default each 10 % below the true arm's); its f̂ is the f_self entry of ξ."""

    a1: float = default("model.a1")
    a2: float = default("model.a2")
    a3: float = default("model.a3")
    a4: float = default("model.a4")
    a5: float = default("model.a5")


@dataclass(frozen=True)
class Sensing:
    """How the plant side measures θ and estimates ω (see the module docstring)."""

    velocity: str = default("sensing.velocity")
    velocity_cutoff: float = default("sensing.velocity_cutoff")
    noise: float = default("sensing.noise")
    seed: int = default("sensing.seed")


class Sensor:
    """One arm's encoder and velocity estimate, sampled once per period at t_k."""

    def __init__(self, sensing: Sensing, encoder_counts: int, Ts: float, stream: int) -> None:
        self.sensing = sensing
        self.step = 2.0 * math.pi / encoder_counts if encoder_counts > 0 else 0.0
        self.Ts = Ts
        # one stream per arm from the one seed, so that leader and follower get independent noise
        self._rng = np.random.default_rng([sensing.seed, stream]) if sensing.noise > 0 else None
        self._previous: float | None = None
        self._omega = 0.0
        # the frozen settings' consequences, once and not every period (measure is inside the loop's timed step)
        self._exact = sensing.velocity == "exact"
        self._pole = velocity_pole(sensing.velocity_cutoff, Ts)

    def angle(self, theta: float) -> float:
        """The encoder's reading of θ (with noise, then quantized to a count)."""
        if self._rng is not None:
            theta += float(self._rng.normal(0.0, self.sensing.noise))
        if not self.step or not math.isfinite(theta):  # a diverged simulation: the plant side's bound check stops
            return theta                                 # the loop on it, with one line
        return round(theta / self.step) * self.step

    def measure(self, theta: float, omega: float) -> tuple[float, float]:
        """(θ̃_k, ω̂_k) from the true (θ, ω) at t_k; call once per period."""
        reading = self.angle(theta)
        if self._exact:
            return reading, omega
        previous = reading if self._previous is None else self._previous
        a = self._pole
        self._omega = a * self._omega + (1.0 - a) * (reading - previous) / self.Ts
        self._previous = reading
        return reading, self._omega


def velocity_pole(cutoff: float, Ts: float) -> float:
    """The pseudo-differentiator's pole a = exp(-g_v Ts) (see the module docstring)."""
    return math.exp(-cutoff * Ts)
