"""The motion-loading system (paper fig. 5(b)): the follower's encrypted loop driven by the archive, joint by
joint, through the robot interface (:mod:`encmc_cli.loops.arms`, :mod:`encmc_cli.robots`).

The follower controller side receives the archive's ciphertexts Enc(α_x θ_l,k) and Enc(α_y τ̂e_l,k) in place
of the leader's live signals, next to the follower plant side's own fresh ciphertexts; the plant side decodes
every product with its own gain (γ_Φ γ_ξ for its own columns, γ_Φ γ_ξ γ_α for the archive's) and sums (Dec+).
Nothing of the motion is decrypted in the loop; the plant side decrypts the archive only afterwards, to report
how well the motion was reproduced.

On the lattice scheme (a packed archive, memory/packed.py) the follower's plant side decrypts the archive before
the loop, and each step encrypts the recorded θ_l and τ̂e_l afresh inside its own Enc(ξ): the controller side and
the network still see nothing but fresh ciphertexts, and the plant side learns nothing it would not learn on
ElGamal (there it decrypts Φ_ij·θ_l with Φ known). Feeding the archive's ciphertexts themselves would need a step's
value moved out of its block into the loop's packing, a masked product: a level the controller's own product also
needs, which a twice-edited archive no longer has (docs/guide/security.md, the lattice scheme).
"""

from __future__ import annotations

import contextlib
import time
from collections import deque
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from encmc_cli.config import tunable
from encmc_cli.crypto import elgamal
from encmc_cli.crypto.elgamal import CipherArray
from encmc_cli.crypto.fast.decplus import HintBook
from encmc_cli.crypto.secret import SecretKey
from encmc_cli.errors import ControllerLost, EncmcError, ParameterError, SafeStop
from encmc_cli.infra import interrupts
from encmc_cli.loops.arms import (FOLLOWER, RobotSide, archive_joints, fall_back, make_arm, robot_joints, start_at,
                                  true_torque)
from encmc_cli.loops.clock import RealtimeClock
from encmc_cli.loops.faults import ControllerFactory, MissedPeriods, close_all, in_process
from encmc_cli.loops.lattice import lattice_exchange
from encmc_cli.loops.metrics import reproduction_metrics
from encmc_cli.loops.trace import Trace
from encmc_cli.loops.truth import truth_column
from encmc_cli.memory.format import chunk_size, signal_name, term_key
from encmc_cli.memory.reader import Archive
from encmc_cli.results import Replay
from encmc_cli.robots import Robot
from encmc_cli.robots.registry import robot_name
from encmc_cli.roles.layout import OWN_NAMES, SHARED, XI_OF_BOTH
from encmc_cli.roles.plant import (LoopOptions, PlantSide, decrypt_scalings, decrypt_signals, encoder_pose,
                                   make_encryptor, period_encryptions, randomness_ahead, require_matching_key,
                                   start_pose, worker_where_needed)
from encmc_cli.sim import design as d
from encmc_cli.sim.scenarios import Scenario




class ArchiveRows:
    """The archive's ciphertexts for the follower's controller sides, step by step and block by block, with the
    plant side's c1^-s of each block prepared ahead (so that Dec+ needs no exponentiation in the step).

    ``groups`` names the signals each controller side receives, e.g. [["theta", "tau_ext"]] for the one-axis arm
    or one pair per joint; each step yields one CipherArray per group, [Enc(α_x θ_l,k); Enc(α_y τ̂e_l,k)], or for
    a retimed archive the two terms of each, [θa, τ̂a, θb, τ̂b] (see roles.layout)."""

    def __init__(self, archive: Archive, plant: PlantSide, options: LoopOptions, clock: RealtimeClock | None,
                 groups: list[list[str]]) -> None:
        terms = {archive.signals[name].terms for group in groups for name in group}
        if len(terms) != 1:
            raise EncmcError(f"{archive.path} holds retimed and unretimed signals side by side",
                             "replay an archive that 'encmc retime' made, or its source")
        self.terms = terms.pop()
        self.archive, self.plant, self.options, self.clock = archive, plant, options, clock
        self.keys = [[(term_key(name, t), name) for t in range(self.terms) for name in group] for group in groups]
        self.slot = plant.new_hint_slot()
        self.pending: deque = deque()  # the current block's c1 still without their c1^-s, in step order

    def prepare_hints(self, limit: int | None = None) -> None:
        """The plant side's c1^-s of the next ``limit`` (or all) pending archive ciphertexts: ahead of each block,
        counted in the total, not in the step; on the wall clock, a few at a time (``loops.idle_hints``) in each
        period's idle time, because a whole block's at once (an exponentiation per ciphertext) would stall the
        loop for many periods."""
        n = len(self.pending) if limit is None else min(limit, len(self.pending))
        self.plant.prepare_hints(self.slot, [self.pending.popleft() for _ in range(n)])

    def __iter__(self) -> Iterator[tuple[int, list[CipherArray]]]:
        archive = self.archive
        # on the wall clock, reading and checking a block happens between two periods: a short block
        rows = tunable("loops.realtime_block_rows") if self.clock is not None else chunk_size()
        # an archive verified in full before the loop (replay's default) is read pinned to what was verified
        for start, block in archive.blocks(rows):
            loaded = [[archive.cipher_array(name, *block[key]) for key, name in keys] for keys in self.keys]
            if self.options.fast:
                self.plant.hints.clear(self.slot)  # the last block's hints are of no further use
                self.pending.clear()
                self.pending.extend(c for step in zip(*(part.c1 for group in loaded for part in group)) for c in step)
                if self.clock is None:
                    self.prepare_hints()
            for j in range(len(loaded[0][0].c1)):
                yield start + j, [elgamal.concatenate([part[j : j + 1] for part in group]) for group in loaded]


def check_timing(scenario: Scenario, archive: Archive) -> None:
    """Refuse a replay whose controller does not sample at the archive's Ts."""
    if abs(float(archive.session["Ts"]) - scenario.Ts) > 1e-12:
        raise ParameterError(f"the archive was sampled at Ts = {archive.session['Ts']} s but the scenario uses "
                             f"{scenario.Ts} s", "replay with the controller the motion was recorded with")


def loading_steps(scenario: Scenario, secret_key: SecretKey, archive: Archive,
                  options: LoopOptions = LoopOptions(), clock: RealtimeClock | None = None,
                  controllers: ControllerFactory | None = None, misses: MissedPeriods | None = None,
                  robot: Robot | None = None, plaintext: bool = False,
                  ) -> Iterator[tuple[int, float, RobotSide, list[np.ndarray | None]]]:
    """The follower's encrypted loop over the archive, joint by joint: per step (k, wall seconds, the follower,
    every joint's ψ_f or None where its controller side missed the period: that joint then gets zero current),
    before the follower is advanced (so its θ is the one measured at t_k). Each joint's controller side receives
    that joint's Enc(α_x θ_l,k) and Enc(α_y τ̂e_l,k) from the archive, next to its plant side's own fresh
    ciphertexts.

    ``robot``: the follower, any implementation of :class:`Robot` (default: the scenario's simulation).
    ``plaintext`` is the paper's Remark 2: the plant side decrypts the archive's rows and runs every joint's
    controller unencrypted, beside itself (the loop is the same code without a key; see roles.plant)."""
    check_timing(scenario, archive)
    lattice = getattr(secret_key, "scheme", "elgamal") != "elgamal"
    if lattice:  # the plant side opens the packed archive and encrypts it afresh, step by step (module docstring)
        from encmc_cli.roles.lattice_plant import decrypt_packed_signals

        _lattice_supports(options, controllers)
        targets = decrypt_packed_signals(archive, secret_key)
    elif plaintext:
        require_matching_key(archive, secret_key)
        targets = decrypt_signals(archive, secret_key)  # Remark 2: the plant side reads the motion itself
    key = None if plaintext or lattice else secret_key
    misses = misses or MissedPeriods(options.max_misses)
    hints, encryptor = HintBook(), make_encryptor(key, options)
    follower: RobotSide | None = None
    ctrls: list[Any] = []
    try:  # from here on the plant sides (and their randomness worker) are closed however this ends
        follower = make_arm(scenario, key, options, FOLLOWER, hints, encryptor, misses, robot)
        joints = archive_joints(archive, follower.robot.joints,
                                scenario.robot.model if robot is None else robot_name(robot))
        names = [[signal_name(q, joint.name, len(joints)) for q in ("theta", "tau_ext")] for joint in joints]
        # a simulated follower starts at rest where the motion begins (a cut one mid-motion too), as a real one
        # would after homing; a recording's own start is 0
        counts = [joint.encoder_counts for joint in joints]
        start_at(follower.robot, encoder_pose([targets[theta][0] for theta, _ in names], [t for t, _ in names],
                                              counts, scenario.bounds.theta) if lattice
                 else start_pose(archive, secret_key, [theta for theta, _ in names], counts, scenario.bounds.theta),
                 joints)
        worker_where_needed([side.plant for side in follower.joints], options)
        plant = follower.joints[0].plant  # the joints' plant sides share the hints: any of them prepares them
        rows: Any = None if lattice else ArchiveRows(archive, plant, options, clock, names)
        exchange = lattice_exchange(secret_key, [side.phi for side in follower.joints],
                                    [side.plant.psi_bounds for side in follower.joints], 1, controllers,
                                    misses) if lattice and not plaintext else None
        if exchange is not None:
            ctrls.append(exchange)  # closed with the others: a session on a service ends
            if clock is not None:
                clock.idle = exchange.plant.prepare  # the next step's randomness in this period's idle time
        if plaintext or lattice:
            rows = ((k, [np.array([targets[theta][k], targets[tau][k]]) for theta, tau in names])
                    for k in range(archive.steps))
        elif clock is not None:
            ready = max(options.pool, period_encryptions([side.plant for side in follower.joints]))  # a period's

            def idle() -> None:
                plant.top_up(ready)
                rows.prepare_hints(tunable("loops.idle_hints"))  # a few: each call stays short next to a period
            clock.idle = idle
        factory = controllers or in_process(options.fast)
        for side in follower.joints if exchange is None else ():  # each joint's Φ_j as make_arm gave it (the one
            ctrls.append(factory(*side.plant.parameters(side.phi, scenario.gains.phi,  # its fallback runs too)
                                                        scenario.bounds.phi_bound(side.phi),
                                                        paired=not plaintext and rows.terms == 2)))
        n = len(joints)
        # the joints' plant sides and the names messages give them, looked up once and not in every period
        plants, named = [side.plant for side in follower.joints], [follower.where(j) for j in range(n)]
        # off the wall clock there is no idle time: the randomness of a period is made before it, outside its timing
        ahead = randomness_ahead(plants) if clock is None else None
        for k, others in rows:
            if clock is not None:
                clock.wait(k)
            elif ahead is not None:
                ahead()
            started = time.perf_counter()
            where = [""]  # the joint a safe stop names
            try:
                if exchange is not None:  # every joint in one ciphertext (roles/lattice_plant.py)
                    psi = exchange.step(np.stack([np.r_[o, _as_own(other)][XI_OF_BOTH] for o, other in
                                                  zip(follower.own(follower.robot.read()), others)])[:, None], k)
                    psis = [None if psi is None else follower.joints[j].admit(psi[j, 0]) for j in range(n)]
                else:
                    psis = _exchange(follower, plants, ctrls, others, named, misses, k, where)
            except SafeStop as stop:
                fall_back([follower], scenario.Ts)
                follower.stop(scenario.Ts)
                stop = stop.at(k)
                raise (stop.of(where[0]) if n > 1 else stop) from None
            except ControllerLost:  # the last missed period, like the others; then the fallback, then zero current
                fall_back([follower], scenario.Ts)
                follower.stop(scenario.Ts)
                raise
            wall = time.perf_counter() - started
            if clock is not None:
                clock.done()
            yield k, wall, follower, psis
            follower.advance(k, psis, scenario.Ts)
    finally:
        if clock is not None:
            clock.stop()
        close_all(*ctrls)
        if follower is not None:
            follower.close()
        if encryptor is not None:
            encryptor.close()


def _exchange(follower: RobotSide, plants: list[PlantSide], ctrls: list[Any], others: list[CipherArray],
              named: list[str], misses: MissedPeriods, k: int, where: list[str]) -> list[np.ndarray | None]:
    """A period's exchange on ElGamal, joint by joint: each plant side's Enc(ξ) and the archive's row to its
    controller side, every request before any reply is awaited; ψ_f of each joint, or None where its controller
    side missed the period. ``where[0]`` is kept at the joint being worked on, for a safe stop to name."""
    own = []
    for j, o in enumerate(follower.own(follower.robot.read())):
        where[0] = named[j]
        own.append(plants[j].send(o))
    for ctrl, mine, other in zip(ctrls, own, others):
        ctrl.submit(mine, other)
    psis = []
    for j, ctrl in enumerate(ctrls):
        where[0] = named[j]
        products = misses.collect(where[0], ctrl, k)  # checked against the archive's row it was sent
        psis.append(follower.joints[j].admit(plants[j].receive(products, others[j])) if products is not None
                    else None)
    return psis


def _as_own(recorded: np.ndarray) -> np.ndarray:
    """The recorded [θ_l, τ̂e_l] of a step where the leader's own signals would hold them (XI_OF_BOTH's places)."""
    own = np.zeros(len(OWN_NAMES))
    own[SHARED] = recorded
    return own


def _lattice_supports(options: LoopOptions, controllers: ControllerFactory | None) -> None:
    """What the lattice scheme's replay does not do yet, refused in one line before anything starts."""
    if controllers is not None and not hasattr(controllers, "lattice"):
        raise ParameterError("this controller side takes ElGamal sessions only", "leave out «controller»")
    if options.sparse or options.randomness is not None:
        raise ParameterError("a lattice key's replay takes dense Φ and no randomness file",
                             "leave out «sparse» and «randomness»")


def replay_archive(
    scenario: Scenario,
    secret_key: SecretKey,
    archive: Archive,
    on_step: Callable[[int], None] | None = None,
    options: LoopOptions = LoopOptions(),
    clock: RealtimeClock | None = None,
    controllers: ControllerFactory | None = None,
    truth: dict[str, np.ndarray] | None = None,
    plaintext: bool = False,
    robot: Robot | None = None,
) -> Replay:
    """Reproduce the archive's motion on the follower of ``scenario`` and compare it with the target (the archive
    decrypted by the plant side after the loop) and, where ``truth`` holds the saving run's true signals
    (:mod:`encmc_cli.loops.truth`, columns as :func:`~encmc_cli.loops.truth.truth_column`), the follower's true
    contact torque with α_y times the saving run's. ``plaintext``: the follower's controller unencrypted on the
    plant side (Remark 2; see :func:`loading_steps`); ``robot``: the follower, any :class:`Robot` (default: the
    scenario's simulation). Returns the :class:`~encmc_cli.results.Replay`: the
    reproduction metrics of the first joint at the top and, for an arm of several joints, every joint's under
    ``joints``."""
    lattice = getattr(secret_key, "scheme", "elgamal") != "elgamal"
    if lattice:
        from encmc_cli.roles.lattice_plant import decrypt_packed_scalings, decrypt_packed_signals
    else:
        require_matching_key(archive, secret_key)
    on_robot = scenario.robot.model if robot is None else robot_name(robot)
    joints = archive_joints(archive, robot_joints(scenario) if robot is None else tuple(robot.joints), on_robot)
    n, names = archive.steps, [joint.name for joint in joints]
    theta_f, tau_hat_f, tau_f = (np.zeros((n, len(joints))) for _ in range(3))
    wall = np.zeros(n)
    misses = MissedPeriods(options.max_misses)
    # closed when the loop ends, however it ends: it owns the plant sides' worker, the sessions and the robot
    with contextlib.closing(loading_steps(scenario, secret_key, archive, options, clock, controllers, misses,
                                          robot=robot, plaintext=plaintext)) as steps:
        for k, seconds, follower, psis in steps:
            interrupts.check()
            theta_f[k] = follower.robot.read()[0]
            tau_f[k] = true_torque(follower.robot, len(joints))
            tau_hat_f[k] = [psi[d.TAU_EXT_OUT] if psi is not None else side.tau_hat
                            for side, psi in zip(follower.joints, psis)]
            wall[k] = seconds
            if on_step:
                on_step(k)
    # the plant side may read α; it is the user's own input
    targets = (decrypt_packed_signals if lattice else decrypt_signals)(archive, secret_key)
    alphas = (decrypt_packed_scalings if lattice else decrypt_scalings)(archive, secret_key)
    traces, per_joint = {}, {}
    for j, name in enumerate(names):
        signals = {"t": targets["t"], "theta_f": theta_f[:, j], "tau_hat_f": tau_hat_f[:, j], "tau_f": tau_f[:, j],
                   "target_theta": targets[signal_name("theta", name, len(names))],
                   "target_tau": targets[signal_name("tau_ext", name, len(names))], "wall": wall}
        alpha_tau = None
        if truth is not None:
            signals["reference_tau"] = truth[truth_column("tau_f", name, len(names))]
            alpha_tau = alphas[signal_name("tau_ext", name, len(names))]
        traces[name] = Trace(scenario, signals)
        per_joint[name] = {**reproduction_metrics(traces[name], alpha_tau),
                           "alpha": [alphas[signal_name("theta", name, len(names))],
                                     alphas[signal_name("tau_ext", name, len(names))]]}
    scalings = sum(1 for entry in archive.history if entry.get("operation") == "scale")  # whose Enc(α) it applies
    metrics = {"archive": str(archive.path), "scenario": scenario.name, "robot": on_robot,
               "steps": n, "follower": "plaintext" if plaintext else "encrypted", "scalings": scalings,
               **({"scheme": "ckks"} if lattice else {}),
               **per_joint[names[0]],
               **({"joints": per_joint} if len(names) > 1 else {}),
               **misses.report(), **(clock.report() if clock is not None else {})}
    on = scenario.name if robot is None and scenario.robot.builtin else f"{scenario.name} ({on_robot})"
    ax, ay = per_joint[names[0]]["alpha"]
    scaled = f", α = ({ax:g}, {ay:g})" if len(names) == 1 else ""  # a figure per joint names its own (plots)
    return Replay(metrics, Path(archive.path), traces[names[0]],
                  f"loading phase: {Path(archive.path).name} on {on}{scaled}", joint_traces=traces)
