"""Running a loop on the wall clock at Ts, and what a real-time loop changes in how the loop is run."""

from __future__ import annotations

import dataclasses
import gc
import threading
import time
from collections.abc import Callable

import numpy as np

from encmc_cli.config import tunable
from encmc_cli.roles.plant import LoopOptions


def realtime_options(options: LoopOptions, Ts: float) -> LoopOptions:
    """``options`` for a loop on the wall clock at ``Ts``: from ``loops.realtime_worker_below`` on, unless the
    caller chose, the worker runs only where the idle part of a period cannot make the period's randomness
    (``period``: :func:`~encmc_cli.roles.plant.make_encryptor` decides); below it, it is left to the machine (a
    second core). Where idle time prepares the randomness a worker would only compete with the loop for the
    cores; at short periods, or with many joints, the idle part is too short (benchmarks/README.md,
    realtime_500hz and realtime_50hz_six_joints, measure both)."""
    if options.worker is None and Ts >= tunable("loops.realtime_worker_below"):
        return dataclasses.replace(options, period=Ts)
    return options


#: Allocations in the young generation after which a wait collects it (CPython's own first threshold).
_YOUNG = 700
#: The clocks that hold the collector off now, and whether it was on before the first of them did.
_HOLDERS: list[RealtimeClock] = []
_COLLECTOR_WAS = [True]
_COLLECTOR_LOCK = threading.Lock()

#: Rows a recording on the wall clock writes to its archive at a time (between one period's currents and the
#: next release): a few rows fit in a 500-Hz period, a whole chunk's write and checksum does not
#: (benchmarks/README.md, realtime_500hz).
REALTIME_WRITE_ROWS = 64


class RealtimeClock:
    """Runs a loop on the wall clock: step k is released at t0 + k Ts and must be done before the next release.

    While waiting for a release it spends the idle time on ``idle`` (preparing encryption randomness), then
    sleeps. It records each step's latency (release to done) and counts deadline misses (latency > Ts).

    Python's cyclic garbage collector is kept out of the periods from the first release until :meth:`stop`:
    left to itself it runs inside whichever period allocates its threshold, and a collection of the older
    generations walks every object the run has kept so far (about 12 ms after 25 000 periods of a recording,
    which at 1 kHz makes some 18 periods late in a row). So the set-up's garbage is collected once before the
    first release, automatic collection is off, and at the start of each wait, while half a period is left, the
    young generation is collected (tens of µs; it walks that generation alone, never the older ones, which only
    grow until the loop ends and automatic collection resumes). Several clocks of one process share that: the
    collector resumes when the last of them stops.
    """

    def __init__(self, Ts: float, idle: Callable[[], None] | None = None) -> None:
        self.Ts = Ts
        self.idle = idle
        self.t0: float | None = None
        self.release = 0.0
        self.latencies: list[float] = []
        self._holding = False  # whether this clock keeps the collector off now

    def wait(self, k: int) -> None:
        if self.t0 is None:
            self._hold_collector()
            self.t0 = time.perf_counter()  # after the collection: it is no period's
        self.release = self.t0 + k * self.Ts
        # before the idle work, which runs up to the margin: the young generation while half a period is left
        if self._holding and gc.get_count()[0] >= _YOUNG and time.perf_counter() < self.release - 0.5 * self.Ts:
            gc.collect(0)
        margin, spin = tunable("loops.idle_margin"), tunable("loops.realtime_spin")  # periods, s
        while self.idle is not None and time.perf_counter() < self.release - margin * self.Ts:
            self.idle()
        remaining = self.release - time.perf_counter() - spin
        if remaining > 0:
            time.sleep(remaining)
        while time.perf_counter() < self.release:  # spin the last moment: a sleeping core wakes up slow
            pass

    def done(self) -> None:
        self.latencies.append(time.perf_counter() - self.release)

    def _hold_collector(self) -> None:
        if not self._holding:
            self._holding = True
            with _COLLECTOR_LOCK:
                if not _HOLDERS:
                    _COLLECTOR_WAS[0] = gc.isenabled()
                    gc.disable()
                _HOLDERS.append(self)
            gc.collect()  # the set-up's garbage (a plant side left in a cycle, say, with its worker)

    def stop(self) -> None:
        """The loop has ended (however it ended): the collector as it was before the first clock held it, once no
        clock holds it any more."""
        if self._holding:
            self._holding = False
            with _COLLECTOR_LOCK:
                _HOLDERS.remove(self)
                if not _HOLDERS and _COLLECTOR_WAS[0]:
                    gc.enable()

    def report(self) -> dict[str, float]:
        lat = np.asarray(self.latencies)
        late = lat - self.Ts
        return {
            "deadline_misses": int(np.sum(late > 0)),
            "worst_lateness_ms": float(max(0.0, late.max()) * 1e3) if lat.size else 0.0,
            "latency_median_ms": float(np.median(lat) * 1e3) if lat.size else 0.0,
            "latency_p99_ms": float(np.percentile(lat, 99) * 1e3) if lat.size else 0.0,
        }
