"""What a loop does when its controller side does not answer: the plant side's safe command, counted.

A remote controller side (:mod:`encmc_cli.net.controller_client`) can miss a period: the reply comes after the
deadline, the connection is lost, or the service refuses the step. That period the arm keeps its controller
state and gets the faults' current (:class:`~encmc_cli.sim.network.Faults`: by default the last current held,
ramped to zero over further misses; graceful, not abrupt, DESIGN.md section 6); after ``limit`` consecutive
misses of one arm the run stops with :class:`~encmc_cli.errors.ControllerLost` (zero current), and a recording
then publishes nothing.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

from encmc_cli.errors import ControllerLost, ControllerMiss
from encmc_cli.roles.controller import ControllerSide, Payload

#: How a loop gets an arm's controller side from the plant side's Enc(Φ) and columns: in this process by
#: default, or a session on a controller service (:meth:`ControllerLink.controller`).
ControllerFactory = Callable[[Payload, np.ndarray], Any]


def in_process(fast: bool) -> ControllerFactory:
    """Controller sides in this process (``fast``: the C ⊗, else the reference one)."""
    return lambda phi, cols: ControllerSide(phi, cols, fast=fast)


class MissedPeriods:
    """Counts, per arm, the periods without a valid reply; raises ControllerLost at ``limit`` in a row."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.total = 0
        self.consecutive: dict[str, int] = {}
        self.network_total = 0
        self.network_consecutive: dict[str, int] = {}

    def collect(self, arm: str, controller: Any, k: int) -> Payload | None:
        """The products of ``controller``'s last submit, or None for a missed period (the faults' current)."""
        try:
            products = controller.collect()
        except ControllerMiss as miss:
            self.total += 1
            run = self.consecutive[arm] = self.consecutive.get(arm, 0) + 1
            if run >= self.limit:
                raise ControllerLost(
                    f"the {arm}'s controller side missed {run} consecutive periods, the last at step {k} "
                    f"({miss.what}); the faults' current was commanded in each (faults.on_miss), then zero "
                    "current, and the run stopped",
                    "check the controller service and the network (or raise «max_misses»); nothing was stored "
                    "under the requested name") from None
            return None
        self.consecutive[arm] = 0
        return products

    def slot(self, arm: str, served: bool, k: int) -> None:
        """One slot of the simulated network (:mod:`encmc_cli.sim.network`): its reply came in time (``served``)
        or the arm got the faults' current for it; ControllerLost at ``limit`` missed slots in a row."""
        if served:
            self.network_consecutive[arm] = 0
            return
        self.network_total += 1
        run = self.network_consecutive[arm] = self.network_consecutive.get(arm, 0) + 1
        if run >= self.limit:
            raise ControllerLost(
                f"the simulated network lost or delayed past their slots {run} consecutive replies of the {arm}'s "
                f"controller side, the last in period {k}; the faults' current was commanded in each "
                "(faults.on_miss), then zero current, and the run stopped",
                "lower network.loss or network.jitter (or raise «max_misses»); nothing was stored under the "
                "requested name")

    def report(self) -> dict[str, Any]:
        """``controller_misses``: arm-periods without a valid reply (a bilateral period both arms missed is 2);
        ``network_misses``: slots the simulated network left without a reply in time (the faults' current in each)."""
        return {"controller_misses": self.total, "network_misses": self.network_total}


def close_all(*controllers: Any) -> None:
    """End the controller sides' sessions where they have one (remote ones)."""
    for controller in controllers:
        close = getattr(controller, "close", None)
        if close is not None:
            close()
