"""The motion-loading system (paper fig. 5(b)): the follower's encrypted loop driven by the archive.

The follower controller side receives the archive's ciphertexts Enc(α_x θ_l,k) and Enc(α_y τ̂e_l,k) in place
of the leader's live signals, next to the follower plant side's own fresh ciphertexts; the plant side decodes
every product with its own gain (γ_Φ γ_ξ for its own columns, γ_Φ γ_ξ γ_α for the archive's) and sums (Dec+).
Nothing of the motion is decrypted in the loop; the plant side decrypts the archive only afterwards, to report
how well the motion was reproduced.
"""

from __future__ import annotations

import contextlib
import time
from collections import deque
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np

from encmc_cli import interrupts
from encmc_cli.config import default
from encmc_cli.crypto import elgamal
from encmc_cli.crypto.elgamal import CipherArray
from encmc_cli.crypto.secret import SecretKey
from encmc_cli.errors import ControllerLost, EncmcError, ParameterError, SafeStop
from encmc_cli.loops.clock import RealtimeClock
from encmc_cli.loops.faults import ControllerFactory, MissedPeriods, close_all, in_process
from encmc_cli.loops.metrics import reproduction_metrics
from encmc_cli.loops.saving import FOLLOWER, ArmSide
from encmc_cli.loops.trace import Trace
from encmc_cli.memory.format import CHUNK_ROWS, term_key
from encmc_cli.memory.reader import Archive
from encmc_cli.results import Replay
from encmc_cli.roles.plant import (LoopOptions, PlantSide, decrypt_scalings, decrypt_signals, require_matching_key,
                                   start_pose)
from encmc_cli.sim import design as d
from encmc_cli.sim.arm import ExternalTorque
from encmc_cli.sim.scenarios import Scenario


#: Archive rows read at a time on the wall clock: reading and checking a block happens between two periods, and
#: 64 rows take ~4 ms at 2048 bits (1024 rows took ~60 ms: three periods late at 50 Hz, at every block).
REALTIME_BLOCK_ROWS = default("loops.realtime_block_rows")
#: Archive c1^-s prepared per idle-time call: a few, so that each call stays short next to a period.
IDLE_HINTS = default("loops.idle_hints")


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
        counted in the total, not in the step; on the wall clock, a few at a time (IDLE_HINTS) in each period's
        idle time, because a whole block's at once (about 0.5 s per 1024 steps at 2048 bits) would stall the
        loop for many periods."""
        n = len(self.pending) if limit is None else min(limit, len(self.pending))
        self.plant.prepare_hints(self.slot, [self.pending.popleft() for _ in range(n)])

    def __iter__(self) -> Iterator[tuple[int, list[CipherArray]]]:
        archive = self.archive
        rows = REALTIME_BLOCK_ROWS if self.clock is not None else CHUNK_ROWS
        # an archive verified in full before the loop (replay's default) is read pinned to what was verified
        blocks = archive.stream_verified(rows) if archive.pinned else archive.stream(rows, check_members=True)
        for start, block in blocks:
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
                  plaintext: bool = False,
                  ) -> Iterator[tuple[int, float, ArmSide, np.ndarray | None, CipherArray | np.ndarray]]:
    """Run the follower's encrypted loop over the archive; per step yields (k, wall seconds, the follower, ψ_f,
    the loaded ciphertexts), before the follower is advanced (so its θ is the one measured at t_k). ψ_f is None
    in a period the (remote) controller side missed: the follower then gets zero current.

    ``plaintext`` is the paper's Remark 2: the plant side decrypts the archive's rows and runs the follower's
    controller unencrypted, beside itself (the loop is the same code without a key; see roles.plant)."""
    params = scenario.controller
    check_timing(scenario, archive)
    from encmc_cli.loops.joints import archive_joints, robot_joints  # it imports this module
    archive_joints(archive, robot_joints(scenario), scenario.robot.model)  # the one-axis arm's archives only
    if plaintext:
        require_matching_key(archive, secret_key)
        targets = decrypt_signals(archive, secret_key)  # Remark 2: the plant side reads the motion itself
    plant = PlantSide(None if plaintext else secret_key, scenario.gains.xi, scenario.bounds.own(params), options)
    ctrl = None
    try:  # from here on the plant side (and its randomness worker) is closed however this ends
        misses = misses or MissedPeriods(options.max_misses)
        follower = ArmSide(scenario, plant, ExternalTorque(environment=scenario.environment), FOLLOWER, misses)
        # the simulated follower starts at rest where the motion begins (a cut one mid-motion too), as a real one
        # would after homing; a recording's own start is 0
        follower.arm.theta = float(start_pose(archive, secret_key, ["theta"], [scenario.arm.encoder_counts],
                                              scenario.bounds.theta)[0])
        rows = ArchiveRows(archive, plant, options, clock, [["theta", "tau_ext"]])

        def encrypted_rows() -> Iterator[tuple[int, CipherArray]]:
            for k, (other,) in rows:
                yield k, other

        def plaintext_rows() -> Iterator[tuple[int, np.ndarray]]:
            for k in range(archive.steps):
                yield k, np.array([targets["theta"][k], targets["tau_ext"][k]])

        if clock is not None and plant.encrypted:
            def idle() -> None:
                plant.top_up(options.pool)
                rows.prepare_hints(IDLE_HINTS)
            clock.idle = idle
        phi = d.controller_matrix(params)
        ctrl = (controllers or in_process(options.fast))(
            *plant.parameters(phi, scenario.gains.phi, scenario.bounds.phi_bound(phi),
                              paired=rows.terms == 2 and not plaintext))
        for k, other in (plaintext_rows() if plaintext else encrypted_rows()):
            if clock is not None:
                clock.wait(k)
            started = time.perf_counter()
            try:
                own = plant.send(follower.own())
                ctrl.submit(own, other)
                products = misses.collect("follower", ctrl, k)
                psi = plant.receive(products) if products is not None else None
            except SafeStop as stop:
                follower.stop(params.Ts)
                raise stop.at(k) from None
            except ControllerLost:  # the last missed period, like the others: zero current
                follower.stop(params.Ts)
                raise
            wall = time.perf_counter() - started
            if clock is not None:
                clock.done()
            yield k, wall, follower, psi, other
            follower.advance(psi, params.Ts)
    finally:
        close_all(ctrl)
        plant.close()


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
) -> Replay:
    """Reproduce the archive's motion on the follower of ``scenario`` and compare it with the target (the archive
    decrypted by the plant side after the loop) and, where ``truth`` holds the saving run's true signals
    (:mod:`encmc_cli.loops.truth`), the follower's true contact torque with α_y times the saving run's.
    ``plaintext``: the follower's controller unencrypted on the plant side (Remark 2; see :func:`loading_steps`).
    Returns the :class:`~encmc_cli.results.Replay`. An arm of several joints (``robot.model``) is replayed by
    :func:`encmc_cli.loops.joints.replay_joints`."""
    if not scenario.robot.builtin:
        from encmc_cli.loops.joints import replay_joints  # it imports this module
        return replay_joints(scenario, secret_key, archive, on_step, options, clock, controllers, truth, plaintext)
    require_matching_key(archive, secret_key)
    n = archive.steps
    theta_f, tau_hat_f, tau_f, wall = (np.zeros(n) for _ in range(4))
    misses = MissedPeriods(options.max_misses)
    # closed when the loop ends, however it ends: it owns the plant side's worker and the controller session
    with contextlib.closing(loading_steps(scenario, secret_key, archive, options, clock, controllers, misses,
                                          plaintext)) as steps:
        for k, seconds, follower, psi, _ in steps:
            interrupts.check()
            theta_f[k], tau_f[k], wall[k] = follower.arm.theta, follower.tau_true, seconds
            tau_hat_f[k] = psi[d.TAU_EXT_OUT] if psi is not None else follower.tau_hat
            if on_step:
                on_step(k)
    targets = decrypt_signals(archive, secret_key)
    signals = {"t": targets["t"], "theta_f": theta_f, "tau_hat_f": tau_hat_f, "tau_f": tau_f,
               "target_theta": targets["theta"], "target_tau": targets["tau_ext"], "wall": wall}
    alpha_tau = None
    if truth is not None:
        signals["reference_tau"] = truth["tau_f"]
        alpha_tau = decrypt_scalings(archive, secret_key)["tau_ext"]
    trace = Trace(scenario, signals)
    metrics = {"archive": str(archive.path), "scenario": scenario.name, "steps": n,
               "follower": "plaintext" if plaintext else "encrypted",
               **reproduction_metrics(trace, alpha_tau),
               **misses.report(), **(clock.report() if clock is not None else {})}
    return Replay(metrics, Path(archive.path), trace, f"loading phase: {Path(archive.path).name} on {scenario.name}")
