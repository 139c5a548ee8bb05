"""The lattice scheme's period, for both loops (:mod:`encmc_cli.loops.saving`, :mod:`encmc_cli.loops.loading`):
every joint of the arms in one ciphertext to the controller side (in this process, or a session on a service) and
its product back, checked and decrypted by the plant side (:mod:`encmc_cli.roles.lattice_plant`)."""

from __future__ import annotations

from typing import Any

import numpy as np

from encmc_cli.loops.faults import ControllerFactory, MissedPeriods, close_all
from encmc_cli.roles.layout import XI_OF_BOTH


def lattice_exchange(secret_key: Any, phis: list[np.ndarray], psi_bounds: list[np.ndarray], arms: int,
                     controllers: ControllerFactory | None, misses: MissedPeriods) -> LatticeExchange:
    """The lattice scheme's plant side of ``arms`` arms (2: a recording; 1: a replay) and its controller side: in
    this process, or a session on the service of ``controllers`` (its ``lattice`` factory)."""
    from encmc_cli.roles.lattice_controller import LatticeControllerSide
    from encmc_cli.roles.lattice_plant import LatticePlantSide

    plant = LatticePlantSide(secret_key, phis, psi_bounds, arms)
    controller = LatticeControllerSide(secret_key.public, plant.phi_for_controller()) if controllers is None \
        else controllers.lattice(plant)
    return LatticeExchange(plant, controller, misses)


class LatticeExchange:
    """A period's encrypted exchange on the lattice scheme: ξ of every joint of both arms from their own signals
    (each arm's, then the other's θ and τ̂e, in XI_ORDER), one ciphertext to the controller side and its product
    back, ψ checked and decrypted by :class:`~encmc_cli.roles.lattice_plant.LatticePlantSide` and admitted joint
    by joint (leader first) as on ElGamal. A controller side on a service (``takes_bytes``) gets the
    serialization, and the plant side computes the product it expects while the service computes its own; a
    period it misses is counted by ``misses`` and gives every joint the faults' current, as on ElGamal."""

    def __init__(self, plant: Any, controller: Any, misses: MissedPeriods | None = None) -> None:
        self.plant, self.controller, self.misses = plant, controller, misses

    def step(self, xis: np.ndarray, k: int = 0) -> np.ndarray | None:
        """ψ ((joints, arms, rows)) of ξ ((joints, arms, columns)): one ciphertext there and its product back;
        None for a period the controller side missed."""
        if getattr(self.controller, "takes_bytes", False):
            self.controller.submit(self.plant.send_bytes(xis))
            # while the service computes: the product expected back, then the next step's randomness (which in
            # a period's idle time would often not fit before the next release, the reply's wait being most of it)
            self.plant.expect()
            self.plant.prepare()
            reply = self.misses.collect("arm pair", self.controller, k) if self.misses is not None \
                else self.controller.collect()
            return None if reply is None else self.plant.receive_bytes(reply)
        self.controller.submit(self.plant.send(xis))
        return self.plant.receive(self.controller.collect())

    def exchange(self, plain_l: list[np.ndarray], plain_f: list[np.ndarray], admit_l: list, admit_f: list,
                 psi_l: list, psi_f: list, k: int = 0) -> None:
        """The saving loop's period: both arms' ξ, each ψ admitted (leader's first) into ``psi_l``, ``psi_f``."""
        psi = self.step(np.stack([np.stack([np.r_[own, other][XI_OF_BOTH], np.r_[other, own][XI_OF_BOTH]])
                                  for own, other in zip(plain_l, plain_f)]), k)
        for j in range(len(plain_l)):
            psi_l.append(None if psi is None else admit_l[j](psi[j, 0]))
            psi_f.append(None if psi is None else admit_f[j](psi[j, 1]))

    def close(self) -> None:
        close_all(self.controller)
