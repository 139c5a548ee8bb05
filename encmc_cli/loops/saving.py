"""The motion-saving loop (paper fig. 5(a)): leader and follower arms under the four-channel bilateral controller.

One step function, :func:`saving_steps`, runs in both modes; the mode is decided only by whether the plant
sides hold a key (see :mod:`encmc_cli.roles.plant`). Each step yields what the archive and the plots need,
including Enc(θ_l) and Enc(τ̂e_l) exactly as they entered the leader's controller (eq. (11)).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import numpy as np

from encmc_cli import interrupts
from encmc_cli.crypto.fast.decplus import HintBook
from encmc_cli.crypto.secret import SecretKey
from encmc_cli.errors import ControllerLost, SafeStop
from encmc_cli.loops.clock import RealtimeClock
from encmc_cli.loops.trace import Step, Trace, collect
from encmc_cli.loops.faults import ControllerFactory, MissedPeriods, close_all, in_process
from encmc_cli.roles.controller import shared
from encmc_cli.roles.layout import OWN_NAMES, OWN_TAU_EXT, OWN_THETA, SHARED, XI_ORDER
from encmc_cli.roles.plant import LoopOptions, PlantSide, make_encryptor
from encmc_cli.sim import design as d
from encmc_cli.sim.arm import Arm, ExternalTorque
from encmc_cli.sim.scenarios import Scenario
from encmc_cli.sim.network import Link
from encmc_cli.sim.sensing import Sensor

#: The arms' random streams (one seed each for noise and network, independent per arm), and their names.
LEADER, FOLLOWER = 0, 1
ARM_NAMES = ("leader", "follower")


class ArmSide:
    """One arm with its plant side: true arm, its sensor, its controller state x, and the last τ̂e."""

    def __init__(self, scenario: Scenario, plant: PlantSide, external: ExternalTorque, stream: int,
                 misses: MissedPeriods | None = None) -> None:
        self.arm = Arm(scenario.arm)
        self.name = ARM_NAMES[stream]
        self.k = 0  # the period the arm is in
        # the simulated network (none where it is ideal, so that such a loop is bit for bit the undelayed one)
        self.link = None
        if not scenario.network.ideal:
            record = misses.slot if misses is not None else (lambda arm, served, k: None)
            self.link = Link(scenario.network, scenario.Ts, scenario.arm.substeps, stream,
                             lambda served: record(self.name, served, self.k))
        self.sensor = Sensor(scenario.sensing, scenario.arm.encoder_counts, scenario.Ts, stream)
        self.model = scenario.model
        self.plant = plant
        self.external = external
        self.x = np.zeros(d.N_STATE)
        self.tau_hat = 0.0
        self.tau_true = 0.0

    def own(self) -> np.ndarray:
        """[x (5), θ̃, ω̂, τ̂e(k-1), f̂(θ̃, ω̂)]: measured, estimated and modelled on the plant side (once a
        period)."""
        theta, omega = self.sensor.measure(self.arm.theta, self.arm.omega)
        return np.array(self.x.tolist() + [theta, omega, self.tau_hat, self.model.friction(theta, omega)])  # tolist: twice as fast as *

    def stop(self, Ts: float) -> None:
        """A safe stop: zero current over this period (the arm coasts against its friction and load)."""
        self.tau_true = self.arm.advance(0.0, Ts, self.external)
        self.k += 1

    def apply(self, psi: np.ndarray) -> float:
        """Take ψ = [x_next; τ̂d, τ̂e, i]: keep the state and τ̂e, return the current to apply."""
        self.x = psi[: d.N_STATE]
        self.tau_hat = float(psi[d.TAU_EXT_OUT])
        return float(psi[d.CURRENT_OUT])

    def advance(self, psi: np.ndarray | None, Ts: float) -> None:
        """One period with ψ's current, or with zero current and the state kept where the controller side missed
        the period (ψ None); through the simulated network where there is one (:mod:`encmc_cli.sim.network`)."""
        if self.link is None:
            current = self.apply(psi) if psi is not None else 0.0
            self.tau_true = self.arm.advance(current, Ts, self.external)
        else:
            self.link.send(self.k, psi)
            currents = self.link.currents(self.k, lambda reply: float(reply[d.CURRENT_OUT]))
            self.tau_true = self.arm.advance(currents, Ts, self.external)
            newest = self.link.newest((self.k + 1) * Ts)
            if newest is not None:
                self.apply(newest)
        self.k += 1


def saving_steps(scenario: Scenario, secret_key: SecretKey | None = None,
                 options: LoopOptions = LoopOptions(), clock: RealtimeClock | None = None,
                 controllers: ControllerFactory | None = None,
                 misses: MissedPeriods | None = None) -> Iterator[Step]:
    """Run the saving loop of ``scenario``; encrypted when a secret key is given (the plant sides hold it).

    ``controllers`` makes each arm's controller side (default: in this process); ``misses`` counts the periods
    a remote one missed (default: a counter of ``options.max_misses``)."""
    params = scenario.controller
    bounds = scenario.bounds.own(params)
    misses = misses or MissedPeriods(options.max_misses)
    # One plant computer for both arms shares its hints and its randomness; two computers share nothing.
    hints = HintBook() if options.shared_plant else None
    encryptor = make_encryptor(secret_key, options) if options.shared_plant else None
    leader = ArmSide(scenario, PlantSide(secret_key, scenario.gains.xi, bounds, options, hints, encryptor),
                     ExternalTorque(scenario.operator), LEADER, misses)
    follower = ArmSide(scenario, PlantSide(secret_key, scenario.gains.xi, bounds, options, hints, encryptor),
                       ExternalTorque(environment=scenario.environment), FOLLOWER, misses)
    if clock is not None and encryptor is not None:
        clock.idle = lambda: encryptor.top_up(options.pool)
    try:
        yield from _saving_loop(scenario, leader, follower, clock, controllers or in_process(options.fast), misses)
    finally:
        for side in (leader, follower):
            side.plant.close()
        if encryptor is not None:
            encryptor.close()


def _saving_loop(scenario: Scenario, leader: ArmSide, follower: ArmSide, clock: RealtimeClock | None,
                 controllers: ControllerFactory, misses: MissedPeriods) -> Iterator[Step]:
    params = scenario.controller
    phi = d.controller_matrix(params)
    # Each controller side receives Enc(Φ) from its plant side at set-up; afterwards it never sees a key.
    bound = scenario.bounds.phi_bound(phi)
    ctrl_l = controllers(*leader.plant.parameters(phi, scenario.gains.phi, bound))
    ctrl_f = controllers(*follower.plant.parameters(phi, scenario.gains.phi, bound))
    try:
        yield from _saving_periods(scenario, leader, follower, clock, ctrl_l, ctrl_f, misses, phi)
    finally:
        close_all(ctrl_l, ctrl_f)


def _saving_periods(scenario: Scenario, leader: ArmSide, follower: ArmSide, clock: RealtimeClock | None,
                    ctrl_l: Any, ctrl_f: Any, misses: MissedPeriods, phi: np.ndarray) -> Iterator[Step]:
    Ts, substeps = scenario.Ts, scenario.arm.substeps
    encrypted = leader.plant.encrypted  # the mode is the plant side's: whether it holds a key
    grid = np.arange(scenario.steps * substeps + 1) * (Ts / substeps)
    theta_ref, omega_ref = scenario.trajectory.sample(grid)
    for k in range(scenario.steps):
        interrupts.check()
        if clock is not None:
            clock.wait(k)
        # the operator's reference over this period, before anything can stop it: a safe stop advances the arms
        window = slice(k * substeps, (k + 1) * substeps + 1)
        leader.external.set_reference(theta_ref[window], omega_ref[window])
        started = time.perf_counter()
        plain_l, plain_f = leader.own(), follower.own()
        try:
            own_l, own_f = leader.plant.send(plain_l), follower.plant.send(plain_f)
            # both requests leave before either reply is awaited (a remote controller side answers both at once)
            ctrl_l.submit(own_l, shared(own_f))
            ctrl_f.submit(own_f, shared(own_l))
            products_l, products_f = misses.collect("leader", ctrl_l, k), misses.collect("follower", ctrl_f, k)
            psi_l = leader.plant.receive(products_l) if products_l is not None else None
            psi_f = follower.plant.receive(products_f) if products_f is not None else None
        except SafeStop as stop:
            for side in (leader, follower):
                side.stop(Ts)
            raise stop.at(k) from None
        except ControllerLost:  # the last missed period, like the others: zero current
            for side in (leader, follower):
                side.stop(Ts)
            raise
        wall = time.perf_counter() - started
        if clock is not None:
            clock.done()  # the currents are ready: this is what the hardware waits for

        step = Step(
            k=k, t=k * Ts,
            psi_error=decoding_error(phi, plain_l, plain_f, psi_l, psi_f) if encrypted else None,
            theta_l=leader.arm.theta, theta_f=follower.arm.theta,
            omega_l=leader.arm.omega, omega_f=follower.arm.omega,
            tau_hat_l=output_or(psi_l, d.TAU_EXT_OUT, leader.tau_hat),
            tau_hat_f=output_or(psi_f, d.TAU_EXT_OUT, follower.tau_hat),
            tau_l=leader.tau_true, tau_f=follower.tau_true,
            current_l=output_or(psi_l, d.CURRENT_OUT, 0.0), current_f=output_or(psi_f, d.CURRENT_OUT, 0.0),
            theta_ref=float(theta_ref[k * substeps]), wall=wall, own_l=plain_l, own_f=plain_f,
            enc_theta_l=own_l[OWN_THETA] if encrypted else None, enc_tau_l=own_l[OWN_TAU_EXT] if encrypted else None,
        )
        leader.advance(psi_l, Ts)
        follower.advance(psi_f, Ts)
        yield step


#: Each entry of ξ (XI_ORDER of [own; other's θ, τ̂e]) as an index into [own; other], both whole: ξ in one gather
XI_OF_BOTH = np.array([i if i < len(OWN_NAMES) else len(OWN_NAMES) + int(SHARED[i - len(OWN_NAMES)])
                       for i in XI_ORDER])


def decoding_error(phi: np.ndarray, own_l: np.ndarray, own_f: np.ndarray, psi_l: np.ndarray | None,
                    psi_f: np.ndarray | None) -> np.ndarray:
    """|ψ from Dec+ - Φ ξ| of both arms (16 values; zero where a period was missed): what quantization and the
    encoding changed in this step's controller outputs, computed where the plaintext is, on the plant side."""
    out = np.zeros(2 * d.N_STATE + 2 * d.N_OUTPUT)
    both = np.concatenate((own_l, own_f, own_l))  # [l; f] for the leader's ξ, [f; l] (from 9 on) for the follower's
    if psi_l is not None:
        out[:8] = np.abs(psi_l - phi @ both[XI_OF_BOTH])
    if psi_f is not None:
        out[8:] = np.abs(psi_f - phi @ both[XI_OF_BOTH + len(OWN_NAMES)])
    return out


def output_or(psi: np.ndarray | None, index: int, missed: float) -> float:
    """Entry ``index`` of ψ, or ``missed`` in a period the controller side missed."""
    return float(psi[index]) if psi is not None else missed


def run_saving(scenario: Scenario, secret_key: SecretKey | None = None, keep_ciphertexts: bool = False,
               options: LoopOptions = LoopOptions()) -> Trace:
    """The saving loop of ``scenario`` run to the end, as a :class:`Trace` (encrypted when a key is given)."""
    return collect(saving_steps(scenario, secret_key, options), scenario, keep_ciphertexts)
