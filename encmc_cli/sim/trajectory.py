"""The operator's intended trajectories: smooth, seeded, sampled on any time grid (vectorized)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from encmc_cli.config import default


def _min_jerk(s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Minimum-jerk profile 10s^3 - 15s^4 + 6s^5 on s in [0, 1] and its derivative d/ds."""
    s = np.clip(s, 0.0, 1.0)
    return s**3 * (10 - 15 * s + 6 * s**2), 30 * s**2 * (1 - s) ** 2


@dataclass(frozen=True)
class Trajectory:
    """An intended angle θ*(t) and its rate.

    kinds:
    - ``sines``: a sum of ``components`` sinusoids of seeded frequency (around ``frequency``) and phase, total
      amplitude ``amplitude``, faded in over ``ramp`` seconds so that it starts at rest;
    - ``press``: a minimum-jerk move from 0 to ``target`` between ``start`` and ``start + move`` (so that a block
      in the way is reached on the way), then held with a slow seeded wobble of ``wobble`` rad.
    """

    kind: str = default("trajectory.kind")
    amplitude: float = default("trajectory.amplitude")
    frequency: float = default("trajectory.frequency")
    components: int = default("trajectory.components")
    ramp: float = default("trajectory.ramp")
    target: float = default("trajectory.target")
    start: float = default("trajectory.start")
    move: float = default("trajectory.move")
    wobble: float = default("trajectory.wobble")
    seed: int = default("trajectory.seed")

    def sample(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(θ*(t), ω*(t)) on the time grid t."""
        t = np.asarray(t, dtype=float)
        rng = np.random.default_rng(self.seed)
        if self.kind == "sines":
            freqs = self.frequency * rng.uniform(0.6, 1.6, self.components)
            phases = rng.uniform(0, 2 * np.pi, self.components)
            weights = rng.uniform(0.5, 1.0, self.components)
            weights *= self.amplitude / weights.sum()
            w = 2 * np.pi * freqs[:, None]
            wave = (weights[:, None] * np.sin(w * t + phases[:, None])).sum(0)
            wave_rate = (weights[:, None] * w * np.cos(w * t + phases[:, None])).sum(0)
            offset = (weights * np.sin(phases)).sum()  # start the wave from zero
            fade, fade_rate = _min_jerk(t / self.ramp)
            return fade * (wave - offset), fade_rate / self.ramp * (wave - offset) + fade * wave_rate
        if self.kind == "press":
            s, ds = _min_jerk((t - self.start) / self.move)
            freq = 0.2 * rng.uniform(0.8, 1.2)
            phase = rng.uniform(0, 2 * np.pi)
            hold, hold_rate = _min_jerk((t - self.start - self.move) / 1.0)
            w = 2 * np.pi * freq
            wobble = self.wobble * hold * np.sin(w * t + phase)
            wobble_rate = self.wobble * (hold_rate * np.sin(w * t + phase) + hold * w * np.cos(w * t + phase))
            return self.target * s + wobble, self.target * ds / self.move + wobble_rate
        raise ValueError(f"unknown trajectory kind '{self.kind}' (sines or press)")


def later_joints() -> Trajectory:
    """The intended motion of the joints after the first (``trajectory2.*``, see :mod:`encmc_cli.config`)."""
    return Trajectory(**{name: default(f"trajectory2.{name}") for name in Trajectory.__dataclass_fields__})


def joint_trajectory(first: Trajectory, later: Trajectory, joint: int) -> Trajectory:
    """Joint ``joint``'s intended motion: ``first`` for joint 0, ``later`` with its seed moved by the joint's
    index for the others (so that no two joints move alike)."""
    return first if joint == 0 else dataclasses.replace(later, seed=later.seed + joint - 1)
