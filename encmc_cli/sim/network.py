"""The network between a plant side and its controller side, in simulation: delay, jitter and loss.

Each period k the plant side samples at t_k and sends its request; in simulation the controller side answers at
once, and the reply reaches the plant side at a_k = t_k + ``network.delay`` + J_k, with J_k drawn uniformly from
[0, ``network.jitter``], or never (with probability ``network.loss``). ``delay`` is the whole round trip, and may
be a fraction of a period or several periods.

What the plant side does with the replies:

- Reply k governs the slot [t_k + delay, t_{k+1} + delay): its current is applied from its arrival (on the
  integrator's sub-step grid) to the end of its slot. Until it arrives the last current is held.
- A reply lost, or arriving after its slot has ended, is a missed slot: the plant side commands zero current
  for the slot (its safe command, DESIGN.md section 6). A late reply is dropped.
- Each request carries the controller state x (and τ̂e) of the newest reply that has arrived. Below one
  period of delay (and jitter) that is reply k-1's, and the loop is exactly the undelayed one with the current
  applied late. From one period on, the state itself is one period old or more: the encrypted controller's
  state makes the round trip through the plant side, so a longer round trip is not just a later current but a
  different, pipelined loop. The delay study (:mod:`encmc_cli.experiments.studies`) shows where that fails.

A scenario with no delay, jitter or loss uses no link at all, so its loop is bit for bit the one without this
module.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from encmc_cli.config import default


@dataclass(frozen=True)
class Network:
    """Round-trip delay [s], jitter [s] and loss [fraction] between the plant and controller sides."""

    delay: float = default("network.delay")
    jitter: float = default("network.jitter")
    loss: float = default("network.loss")
    seed: int = default("network.seed")

    @property
    def ideal(self) -> bool:
        return self.delay == 0 and self.jitter == 0 and self.loss == 0


@dataclass(frozen=True)
class Faults:
    """What the plant side commands in a period without a valid reply (a reply lost, late, refused or missed by
    the controller side): graceful, not abrupt. Zero current at once is safe in free space and wrong in contact,
    where it releases the energy stored in the contact (the follower springs back and hits again).

    - ``on_miss`` "hold": an isolated miss holds the current last applied from a reply; each further miss in a
      row takes it linearly toward zero, reaching zero ``ramp`` seconds after the first. "zero": zero current
      in every missed period (encmc 0.5's rule).
    - ``fallback``: after a safe stop (too many misses, a controller fault, a signal beyond its bound), how long
      the plant side holds the arm still with its own plaintext controller before zero current
      (:meth:`encmc_cli.loops.arms.RobotSide.fall_back`; 0: zero current at once).
    """

    on_miss: str = default("faults.on_miss")
    ramp: float = default("faults.ramp")
    fallback: float = default("faults.fallback")

    def current(self, replied: Any, run: int, Ts: float) -> Any:
        """The current of the ``run``-th missed period in a row (1: the first), after ``replied`` (a float or an
        array, one per joint) was the last current a reply gave."""
        if self.on_miss == "zero":
            return replied * 0.0
        if run <= 1:
            return replied
        left = 1.0 - (run - 1) * Ts / self.ramp if self.ramp > 0 else 0.0
        return replied * max(0.0, left)


class Link:
    """One arm's simulated network: when each reply arrives, which current holds at each sub-step, which state
    the next request carries. ``on_slot(served)`` is told, slot by slot, whether its reply came in time."""

    def __init__(self, network: Network, Ts: float, substeps: int, stream: int,
                 on_slot: Callable[[bool], None], faults: Faults = Faults()) -> None:
        self.network, self.faults = network, faults
        self.Ts, self.substeps = Ts, substeps
        self.on_slot = on_slot
        self._rng = np.random.default_rng([network.seed, stream])
        self._arrival: dict[int, float] = {}  # step -> arrival time (inf: lost)
        self._replies: dict[int, np.ndarray] = {}  # step -> ψ
        self._slot, self._served = -1, False
        self._unanswered: set[int] = set()  # steps the controller side itself did not answer
        self._state_from = -1  # the newest reply whose state the plant side took
        self.held = 0.0  # the current the actuator holds
        self._replied: Any = 0.0  # the current the last reply applied gave
        self._run = 0  # slots in a row without a reply in time

    def send(self, k: int, psi: np.ndarray | None) -> None:
        """Step k's reply ψ leaves the controller side at t_k (None: the controller side itself missed it,
        counted where it was detected; its slot gets the faults' command but is not the network's miss)."""
        net = self.network
        # the draws happen for every step, so that a controller's miss does not shift the network's randomness
        lost = net.loss > 0 and self._rng.random() < net.loss
        jitter = self._rng.uniform(0.0, net.jitter) if net.jitter > 0 else 0.0
        if psi is None:
            self._arrival[k] = math.inf
            self._unanswered.add(k)
            return
        self._arrival[k] = math.inf if lost else k * self.Ts + net.delay + jitter
        if not lost:
            self._replies[k] = psi

    def currents(self, k: int, current_of: Callable[[np.ndarray], float],
                 limit: Callable[[Any], Any] | None = None) -> list[float]:
        """The current at each sub-step of period k, reply by reply (``current_of`` reads it from ψ); ``limit``
        brings the faults' current of a missed slot within the plant side's bounds (JointSide.limit)."""
        out = []
        for n in range(self.substeps):
            t = (k + n / self.substeps) * self.Ts
            slot = math.floor((t - self.network.delay) / self.Ts + 1e-9)
            if slot >= 0:
                if slot != self._slot:  # a slot begins: is its reply in time for it?
                    self._slot = slot
                    self._served = self._in_time(slot)
                    if slot in self._unanswered:
                        self._unanswered.discard(slot)
                    else:
                        self.on_slot(self._served)
                    if not self._served:  # the faults' command, for the whole slot
                        self._run += 1
                        self.held = self.faults.current(self._replied, self._run, self.Ts)
                        if limit is not None:
                            self.held = limit(self.held)
                if self._served and self._arrival[slot] <= t + 1e-12:
                    self.held = self._replied = current_of(self._replies[slot])
                    self._run = 0
            out.append(self.held)
        return out

    def _in_time(self, slot: int) -> bool:
        """Whether ``slot``'s reply arrives by a sub-step of its slot (and so is applied at all)."""
        arrival = self._arrival.get(slot, math.inf)
        if math.isinf(arrival):
            return False
        dt = self.Ts / self.substeps
        first_applied = math.ceil(arrival / dt - 1e-9) * dt  # the sub-step at which it takes effect
        return first_applied < (slot + 1) * self.Ts + self.network.delay - 1e-12

    def newest(self, t: float) -> np.ndarray | None:
        """ψ of the newest reply arrived before t that is newer than the last one taken (else None): the state
        the request sent at t carries. A reply arriving at t itself is too late for it (the request leaves at
        t), so a delay of exactly one period is already pipelined."""
        arrived = [j for j, a in self._arrival.items() if a < t - 1e-12 and j > self._state_from]
        if not arrived:
            return None
        self._state_from = newest = max(arrived)
        psi = self._replies[newest]
        # what no slot and no state can use any more
        horizon = min(newest, self._slot)
        for old in [j for j in self._arrival if j < horizon]:
            del self._arrival[old]
            self._replies.pop(old, None)
            self._unanswered.discard(old)
        return psi
