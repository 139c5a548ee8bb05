"""The motion-loading system (paper fig. 5(b)): the follower's encrypted loop driven by the archive.

The follower controller side receives the archive's ciphertexts Enc(α_x θ_l,k) and Enc(α_y τ̂e_l,k) in place
of the leader's live signals, next to the follower plant side's own fresh ciphertexts; the plant side decodes
every product with its own gain (γ_Φ γ_ξ for its own columns, γ_Φ γ_ξ γ_α for the archive's) and sums (Dec+).
Nothing of the motion is decrypted in the loop; the plant side decrypts the archive only afterwards, to report
how well the motion was reproduced.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import gmpy2
import numpy as np

from encmc_cli import interrupts
from encmc_cli.archive import CHUNK_ROWS, Archive
from encmc_cli.control import design as d
from encmc_cli.control.encrypted import ControllerSide, LoopOptions, PlantSide
from encmc_cli.control.plant import ExternalTorque
from encmc_cli.crypto import elgamal
from encmc_cli.crypto.fastpath import batch_invert
from encmc_cli.crypto.keys import SecretKey
from encmc_cli.errors import EncmcError
from encmc_cli.export import decrypt_signals, require_matching_key
from encmc_cli.scenarios import Scenario
from encmc_cli.session import ArmSide, RealtimeClock


#: Archive rows read at a time on the wall clock: reading and checking a block happens between two periods, and
#: 64 rows take ~4 ms at 2048 bits (1024 rows took ~60 ms: three periods late at 50 Hz, at every block).
REALTIME_BLOCK_ROWS = 64


@dataclass
class Replay:
    """The follower's reproduction next to the (scaled) recorded motion it was given."""

    t: np.ndarray
    theta_f: np.ndarray
    tau_hat_f: np.ndarray
    tau_f: np.ndarray  # true contact torque
    target_theta: np.ndarray  # α_x θ_l (decrypted from the archive after the loop)
    target_tau: np.ndarray  # α_y τ̂e_l
    wall: np.ndarray
    enc_theta_c2: list[int] = field(default_factory=list)
    enc_tau_c2: list[int] = field(default_factory=list)

    def metrics(self) -> dict[str, float]:
        rms = lambda x: float(np.sqrt(np.mean(np.square(x)))) if x.size else 0.0  # noqa: E731
        position = self.theta_f - self.target_theta
        # τ̂e_l at row k is the leader's estimate from step k-1: compare the follower's at step k-1.
        force = self.tau_hat_f[:-1] + self.target_tau[1:]
        contact = self.tau_f[:-1] > 0
        return {
            "rms_reproduction_error": rms(position),
            "max_reproduction_error": float(np.max(np.abs(position))) if position.size else 0.0,
            "target_range": float(np.ptp(self.target_theta)) if position.size else 0.0,
            "rms_force_reproduction_error": rms(force[contact]),
            "mean_contact_torque": float(np.mean(self.tau_f[:-1][contact])) if contact.any() else 0.0,
            "contact_steps": int(contact.sum()),
            "step_median_ms": float(np.median(self.wall) * 1e3) if self.wall.size else 0.0,
            "step_p99_ms": float(np.percentile(self.wall, 99) * 1e3) if self.wall.size else 0.0,
        }


def loading_steps(scenario: Scenario, secret_key: SecretKey, archive: Archive,
                  options: LoopOptions = LoopOptions(), clock: RealtimeClock | None = None) -> Iterator[tuple[int, float, ArmSide, np.ndarray, Any]]:
    """Run the follower's encrypted loop over the archive; per step yields (k, wall seconds, the follower, ψ_f,
    the loaded ciphertexts), before the follower is advanced (so its θ is the one measured at t_k)."""
    params = scenario.controller
    if abs(float(archive.session["Ts"]) - params.Ts) > 1e-12:
        raise EncmcError(f"the archive was sampled at Ts = {archive.session['Ts']} s but the scenario uses "
                         f"{params.Ts} s", "replay with the controller the motion was recorded with")
    plant = PlantSide(secret_key, scenario.gains.xi, scenario.bounds.own(params), options)
    follower = ArmSide(scenario, plant, ExternalTorque(environment=scenario.environment))
    archive_slot = plant.hints.new_slot()
    p, s = secret_key.public.group.p, secret_key.s
    pending: deque = deque()  # the current block's c1 still without their c1^-s, in step order

    def prepare_hints(limit: int | None = None) -> None:
        """c1^-s of the next ``limit`` (or all) pending archive ciphertexts: the plant side's privilege (it holds
        s), so that Dec+ needs no exponentiation in the step. Ahead of each block, counted in the total, not in
        the step; on the wall clock, two at a time in each period's idle time, because a whole block's at once
        (about 0.5 s per 1024 steps at 2048 bits) would stall the loop for many periods."""
        n = len(pending) if limit is None else min(limit, len(pending))
        if n:
            c1 = [pending.popleft() for _ in range(n)]
            plant.hints.add(archive_slot, c1, batch_invert([gmpy2.powmod(c, s, p) for c in c1], p))

    if clock is not None and plant.encrypted:
        def idle() -> None:
            plant.top_up(options.pool)
            prepare_hints(2)
        clock.idle = idle
    try:
        ctrl = ControllerSide(*plant.parameters(d.controller_matrix(params), scenario.gains.phi))
        rows = REALTIME_BLOCK_ROWS if clock is not None else CHUNK_ROWS
        for start, block in archive.stream(rows, check_members=True):
            loaded = [archive.cipher_array(name, *block[name]) for name in ("theta", "tau_ext")]
            if options.fast:
                plant.hints.clear(archive_slot)  # the last block's hints are of no further use
                pending.clear()
                pending.extend(c for pair in zip(loaded[0].c1, loaded[1].c1) for c in pair)
                if clock is None:
                    prepare_hints()
            for j in range(len(loaded[0].c1)):
                if clock is not None:
                    clock.wait(start + j)
                started = time.perf_counter()
                other = elgamal.concatenate([loaded[0][j : j + 1], loaded[1][j : j + 1]])
                own = plant.send(follower.own())
                psi = plant.receive(ctrl.products(own, other))
                wall = time.perf_counter() - started
                if clock is not None:
                    clock.done()
                yield start + j, wall, follower, psi, other
                follower.tau_true = follower.arm.advance(follower.apply(psi), params.Ts, follower.external)
    finally:
        plant.close()


def replay_archive(
    scenario: Scenario,
    secret_key: SecretKey,
    archive: Archive,
    on_step: Callable[[int], None] | None = None,
    keep_ciphertext_values: bool = False,
    options: LoopOptions = LoopOptions(),
    clock: RealtimeClock | None = None,
) -> Replay:
    """Reproduce the archive's motion on the follower of ``scenario`` and compare it with the target."""
    require_matching_key(archive, secret_key)
    n = archive.steps
    theta_f, tau_hat_f, tau_f, wall = (np.zeros(n) for _ in range(4))
    c2_theta: list[int] = []
    c2_tau: list[int] = []
    for k, seconds, follower, psi, other in loading_steps(scenario, secret_key, archive, options, clock):
        interrupts.check()
        theta_f[k], tau_f[k], wall[k] = follower.arm.theta, follower.tau_true, seconds
        tau_hat_f[k] = psi[d.TAU_EXT_OUT]
        if keep_ciphertext_values:
            c2_theta.append(int(other.c2[0]))
            c2_tau.append(int(other.c2[1]))
        if on_step:
            on_step(k)
    targets = decrypt_signals(archive, secret_key)
    return Replay(targets["t"], theta_f, tau_hat_f, tau_f, targets["theta"], targets["tau_ext"], wall,
                  c2_theta, c2_tau)
