"""The motion-saving loop (paper fig. 5(a)): leader and follower arms under the four-channel bilateral controller,
joint by joint, through the robot interface (:mod:`encmc_cli.loops.arms`, :mod:`encmc_cli.robots`).

One step function, :func:`saving_steps`, runs in both modes; the mode is decided only by whether the plant
sides hold a key (see :mod:`encmc_cli.roles.plant`). Each period yields one :class:`~encmc_cli.loops.trace.Step`
per joint with what the archive and the plots need, including Enc(θ_l) and Enc(τ̂e_l) exactly as they entered
the leader's controller (eq. (11)); a joint's run is a :class:`~encmc_cli.loops.trace.Trace`, whatever the arm.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import numpy as np

from encmc_cli.crypto.fast.decplus import HintBook
from encmc_cli.crypto.secret import SecretKey
from encmc_cli.errors import ControllerLost, EncmcError, ParameterError, SafeStop
from encmc_cli.infra import interrupts
from encmc_cli.loops.arms import FOLLOWER, LEADER, RobotSide, fall_back, make_arm, true_torque
from encmc_cli.loops.clock import RealtimeClock
from encmc_cli.loops.faults import ControllerFactory, MissedPeriods, close_all, in_process
from encmc_cli.loops.lattice import LatticeExchange, lattice_exchange
from encmc_cli.loops.trace import Step, Trace, collect
from encmc_cli.robots import Robot, SimulatedRobot
from encmc_cli.roles.controller import shared
from encmc_cli.roles.layout import OWN_NAMES, OWN_TAU_EXT, OWN_THETA, XI_OF_BOTH
from encmc_cli.roles.plant import (LoopOptions, make_encryptor, period_encryptions, randomness_ahead,
                                  worker_where_needed)
from encmc_cli.sim import design as d
from encmc_cli.sim.scenarios import Scenario
from encmc_cli.sim.trajectory import joint_trajectory


def saving_steps(scenario: Scenario, secret_key: SecretKey | None = None,
                 options: LoopOptions = LoopOptions(), clock: RealtimeClock | None = None,
                 controllers: ControllerFactory | None = None,
                 misses: MissedPeriods | None = None,
                 robots: tuple[Robot, Robot] | None = None) -> Iterator[list[Step]]:
    """The bilateral saving loop of ``scenario``'s robot, joint by joint (encrypted when a key is given: the plant
    sides hold it); per period the list of every joint's :class:`Step`, with Enc(θ_l,j) and Enc(τ̂e_l,j) as they
    entered the leader's controllers.

    ``clock`` runs the loop on the wall clock; ``controllers`` makes each joint's controller side (default: in
    this process); ``misses`` counts the periods a remote one missed (default: a counter of
    ``options.max_misses``); ``robots``: the (leader, follower) arms, any implementation of :class:`Robot`
    (default: the scenario's simulation); where they are not simulations the true torques are NaN."""
    misses = misses or MissedPeriods(options.max_misses)
    lattice_key = secret_key if getattr(secret_key, "scheme", "elgamal") != "elgamal" else None
    if lattice_key is not None:
        _lattice_supports(options, controllers)
        secret_key = None  # the arms' plant sides run in plaintext; the exchange holds the lattice key
    # One plant computer for both arms shares its hints and its randomness; two computers share nothing.
    hints = HintBook() if options.shared_plant else None
    encryptor = make_encryptor(secret_key, options) if options.shared_plant else None
    arms: list[RobotSide] = []
    ctrls: list[Any] = []
    try:
        for arm in (LEADER, FOLLOWER):
            arms.append(make_arm(scenario, secret_key, options, arm, hints, encryptor, misses,
                                 robots[arm] if robots else None))
        leader, follower = ([side.joint.name for side in a.joints] for a in arms)
        if leader != follower:
            raise EncmcError(f"the leader's joints ({', '.join(leader)}) are not the follower's "
                             f"({', '.join(follower)})", "copy motion between arms with the same joints")
        worker_where_needed([joint.plant for side in arms for joint in side.joints], options)
        if clock is not None and encryptor is not None:
            # a period's encryptions, every joint's of both arms (108 for six joints), or the pool's size if larger
            ready = max(options.pool, period_encryptions([joint.plant for side in arms for joint in side.joints]))
            clock.idle = lambda: encryptor.top_up(ready)
        phis = [joint.phi for joint in arms[0].joints]  # Φ_j as make_arm gave each joint (its fallback's too)
        if lattice_key is not None:
            exchange = lattice_exchange(lattice_key, phis, [joint.plant.psi_bounds for joint in arms[0].joints], 2,
                                        controllers, misses)
            ctrls.append(exchange)  # closed with the others: a session on a service ends
            if clock is not None:
                clock.idle = exchange.plant.prepare  # the next step's randomness in this period's idle time
            yield from _saving_periods(scenario, arms, [], clock, misses, phis, exchange)
            return
        factory = controllers or in_process(options.fast)
        for side in arms:  # each joint's controller side receives its Enc(Φ_j) at set-up, and never a key
            for joint, phi in zip(side.joints, phis):
                ctrls.append(factory(*joint.plant.parameters(phi, scenario.gains.phi, scenario.bounds.phi_bound(phi))))
        yield from _saving_periods(scenario, arms, ctrls, clock, misses, phis)
    finally:
        if clock is not None:
            clock.stop()
        close_all(*ctrls)
        for side in arms:
            side.close()
        if encryptor is not None:
            encryptor.close()


def _references(scenario: Scenario, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The operator's intended (θ*, ω*) of every joint on the whole sub-step grid: (steps·substeps + 1, n)."""
    grid = np.arange(scenario.steps * scenario.arm.substeps + 1) * (scenario.Ts / scenario.arm.substeps)
    pairs = [joint_trajectory(scenario.trajectory, scenario.trajectory2, j).sample(grid) for j in range(n)]
    return np.column_stack([p[0] for p in pairs]), np.column_stack([p[1] for p in pairs])


def _saving_periods(scenario: Scenario, arms: list[RobotSide], ctrls: list[Any], clock: RealtimeClock | None,
                    misses: MissedPeriods, phis: list[np.ndarray],
                    lattice: LatticeExchange | None = None) -> Iterator[list[Step]]:
    leader, follower = arms
    n = len(leader.joints)
    ctrl_l, ctrl_f = ctrls[:n], ctrls[n:]
    Ts, substeps = scenario.Ts, scenario.arm.substeps
    # the mode is the plant side's: whether it holds a key (the lattice scheme's is the exchange's)
    encrypted = leader.joints[0].plant.encrypted or lattice is not None
    theta_ref, omega_ref = _references(scenario, n)
    # each arm's plant sides' send and receive and the names messages give its joints, looked up once and not in
    # every period (the step is timed, and at small keys Python's look-ups are a visible part of it)
    (send_l, send_f), (receive_l, receive_f) = ([[getattr(joint.plant, call) for joint in side.joints] for side in arms]
                                                for call in ("send", "receive"))
    admit_l, admit_f = ([joint.admit for joint in side.joints] for side in arms)
    names = names_l, names_f = [[side.where(j) for j in range(n)] for side in arms]
    # off the wall clock there is no idle time: the randomness of a period is made before it, outside its timing
    ahead = randomness_ahead([joint.plant for side in arms for joint in side.joints]) if clock is None else None
    for k in range(scenario.steps):
        interrupts.check()
        if clock is not None:
            clock.wait(k)
        elif ahead is not None:
            ahead()
        # the operator's reference over this period, before anything can stop it: a safe stop advances the arms
        window = slice(k * substeps, (k + 1) * substeps + 1)
        if isinstance(leader.robot, SimulatedRobot):  # a real leader has a real operator
            leader.robot.set_reference(theta_ref[window], omega_ref[window])
        tau_l, tau_f = true_torque(leader.robot, n), true_torque(follower.robot, n)
        started = time.perf_counter()
        true_l, true_f = leader.robot.read(), follower.robot.read()  # once a period: a driver's bus transaction
        plain_l, plain_f = leader.own(true_l), follower.own(true_f)
        own_l: list = []
        own_f: list = []
        psi_l: list = []
        psi_f: list = []
        try:
            if lattice is not None:  # every joint of both arms in one ciphertext (roles/lattice_plant.py)
                lattice.exchange(plain_l, plain_f, admit_l, admit_f, psi_l, psi_f, k)
            else:
                for send, plain in zip(send_l, plain_l):
                    own_l.append(send(plain))
                for send, plain in zip(send_f, plain_f):
                    own_f.append(send(plain))
                # what each controller side receives besides its arm's own: the other arm's θ and τ̂e (its plant
                # side checks the products against both)
                other_l, other_f = [shared(o) for o in own_f], [shared(o) for o in own_l]
                for j in range(n):  # every request leaves before any reply is awaited
                    ctrl_l[j].submit(own_l[j], other_l[j])
                    ctrl_f[j].submit(own_f[j], other_f[j])
                for j in range(n):  # joint by joint, the leader's reply first (as _stopped_at counts them)
                    products = misses.collect(names_l[j], ctrl_l[j], k)
                    psi_l.append(admit_l[j](receive_l[j](products, other_l[j])) if products is not None else None)
                    products = misses.collect(names_f[j], ctrl_f[j], k)
                    psi_f.append(admit_f[j](receive_f[j](products, other_f[j])) if products is not None else None)
        except SafeStop as stop:
            fall_back(arms, Ts)
            for side in arms:
                side.stop(Ts)
            stop = stop.at(k)
            raise (stop.of(_stopped_at(names, own_l, own_f, psi_l, psi_f)) if n > 1 and lattice is None else stop) \
                from None
        except ControllerLost:  # the last missed period, like the others; then the fallback, then zero current
            fall_back(arms, Ts)
            for side in arms:
                side.stop(Ts)
            raise
        wall = time.perf_counter() - started
        if clock is not None:
            clock.done()  # the currents are ready: this is what the hardware waits for
        steps = []
        for j in range(n):
            lj, fj = leader.joints[j], follower.joints[j]
            steps.append(Step(
                k=k, t=k * Ts,
                psi_error=decoding_error(phis[j], plain_l[j], plain_f[j], psi_l[j], psi_f[j]) if encrypted else None,
                theta_l=float(true_l[0][j]), theta_f=float(true_f[0][j]),
                omega_l=float(true_l[1][j]), omega_f=float(true_f[1][j]),
                tau_hat_l=output_or(psi_l[j], d.TAU_EXT_OUT, lj.tau_hat),
                tau_hat_f=output_or(psi_f[j], d.TAU_EXT_OUT, fj.tau_hat),
                tau_l=float(tau_l[j]), tau_f=float(tau_f[j]),
                current_l=output_or(psi_l[j], d.CURRENT_OUT, 0.0), current_f=output_or(psi_f[j], d.CURRENT_OUT, 0.0),
                theta_ref=float(theta_ref[k * substeps, j]), wall=wall, own_l=plain_l[j], own_f=plain_f[j],
                enc_theta_l=own_l[j][OWN_THETA] if encrypted and lattice is None else None,
                enc_tau_l=own_l[j][OWN_TAU_EXT] if encrypted and lattice is None else None))
        leader.advance(k, psi_l, Ts)
        follower.advance(k, psi_f, Ts)
        yield steps


def _lattice_supports(options: LoopOptions, controllers: ControllerFactory | None) -> None:
    """What the lattice scheme's loop does not do yet, refused in one line before anything starts."""
    if controllers is not None and not hasattr(controllers, "lattice"):
        raise ParameterError("this controller side takes ElGamal sessions only", "leave out «controller», or "
                             "record with an ElGamal key")
    if not options.shared_plant or options.sparse or options.randomness is not None:
        raise ParameterError("a lattice key's loop takes one plant computer for both arms, dense Φ and no "
                             "randomness file", "leave out «separate_plants», «sparse» and «randomness»")


def _stopped_at(names: list[list[str]], own_l: list, own_f: list, psi_l: list, psi_f: list) -> str:
    """The arm and joint whose send or receive raised a safe stop: the first one of the period's order (every
    send, leader's then follower's, then each joint's two receives) whose result is missing."""
    (names_l, names_f), n = names, len(names[0])
    if len(own_l) < n:
        return names_l[len(own_l)]
    if len(own_f) < n:
        return names_f[len(own_f)]
    return names_l[len(psi_l)] if len(psi_l) == len(psi_f) else names_f[len(psi_f)]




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
               options: LoopOptions = LoopOptions()) -> list[Trace]:
    """The saving loop of ``scenario`` run to the end, one :class:`Trace` per joint (encrypted when a key is
    given; ``keep_ciphertexts``: with the leader's ciphertexts)."""
    return collect(saving_steps(scenario, secret_key, options), scenario, keep_ciphertexts)
