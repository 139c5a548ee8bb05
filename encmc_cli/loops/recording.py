"""Recording: the encrypted saving loop streamed into the secure motion memory (paper sec. 3.2, eq. (11)).

The archive receives Enc(θ_l) and Enc(τ̂e_l) exactly as they entered the leader's controller, step by step;
nothing else of the motion. Memory stays bounded whatever the duration: ciphertexts go to disk in chunks and only
floats for the summary (and, on request, the plot) are kept.
"""

from __future__ import annotations

import contextlib
import secrets
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from encmc_cli import __version__
from encmc_cli.crypto.encoding import integer_bound_bits
from encmc_cli.crypto.secret import SecretKey
from encmc_cli.loops.clock import REALTIME_WRITE_ROWS, RealtimeClock
from encmc_cli.loops.faults import ControllerFactory, MissedPeriods
from encmc_cli.loops.arms import robot_joints
from encmc_cli.loops.metrics import tracking_metrics
from encmc_cli.loops.saving import run_saving, saving_steps
from encmc_cli.loops.trace import Step, TraceBuilder
from encmc_cli.memory.format import HistoryEntry, Rows, SignalSpec, signal_name, utc_now, width
from encmc_cli.memory.provenance import Signer
from encmc_cli.memory.writer import write_archive
from encmc_cli.results import Recording
from encmc_cli.robots import Joint, Robot
from encmc_cli.robots.registry import Opened, robot_name
from encmc_cli.roles.layout import OWN_TAU_EXT, OWN_THETA
from encmc_cli.roles.plant import LoopOptions
from encmc_cli.sim.design import controller_matrix
from encmc_cli.sim.scenarios import Scenario

#: The two stored signals and how they are described in the archive.
STORED = (
    ("theta", "rad", "leader angle θ_l as it entered the leader's controller"),
    ("tau_ext", "N m", "leader reaction-force estimate τ̂e_l as it entered the leader's controller"),
)


#: The session's ``robot`` of a recording made with robots of one's own (``record_session(robots=...)``).
EXTERNAL_ROBOT = "external"


def signal_specs(scenario: Scenario, joints: tuple[Joint, ...] | None = None) -> list[SignalSpec]:
    """The stored signals with their gain γ_ξ and declared bounds (public design data): θ_l and τ̂e_l of every
    joint (default: of the scenario's robot), in joint order; θ's bound is the one its plant side enforces,
    ``bounds.theta`` within the joint's range (SignalBounds.for_joint: the robot's limits are the declared ones)."""
    gain = scenario.gains.xi
    joints = joints or robot_joints(scenario)
    specs = []
    for j, joint in enumerate(joints):
        bounds = {"theta": scenario.bounds.for_joint(joint).theta, "tau_ext": scenario.bounds.tau_ext}
        specs += [SignalSpec(signal_name(name, joint.name, len(joints)), len(STORED) * j + n, unit,
                             text if len(joints) == 1 else f"{text}, joint {joint.name}", gain, bounds[name],
                             float(integer_bound_bits(np.float64(gain), np.float64(bounds[name]))), joint=joint.name)
                  for n, (name, unit, text) in enumerate(STORED)]
    return specs


def robot_identity(scenario: Scenario) -> dict[str, str]:
    """A MuJoCo model's name as stored (a file's absolute path) and the SHA-256 of its MJCF text, which a replay
    checks; nothing for the built-in arm."""
    if scenario.robot.builtin:
        return {}
    from encmc_cli.robots.mujoco import model_digest, model_name
    return {"robot": model_name(scenario.robot.model), "robot_digest": model_digest(scenario.robot.model)}


def session_attributes(scenario: Scenario, joints: tuple[Joint, ...] | None = None) -> dict[str, Any]:
    """What the archive says about the session: timing and public design data, nothing that reveals the motion
    (no trajectory, seed or environment geometry: those would let anyone re-simulate it)."""
    phi = controller_matrix(scenario.controller)
    joints = joints or robot_joints(scenario)
    return {
        "scenario": scenario.name,
        "Ts": scenario.Ts,
        "duration": scenario.steps * scenario.Ts,
        "steps": scenario.steps,
        "gain_phi": scenario.gains.phi,
        # from the declared bound on |Φ| (bounds.phi), never from max |Φ| itself
        "phi_magnitude_bits": float(integer_bound_bits(np.float64(scenario.gains.phi),
                                                       np.float64(scenario.bounds.phi_bound(phi)))),
        "recorded_utc": utc_now(),
        # random, public: ties the simulation's ground truth (loops.truth) to this recording, and nothing else
        "recording_id": secrets.token_hex(16),
        # which arm, and its joints in the signals' order (public: the robot, not its motion)
        "robot": scenario.robot.model,
        "joints": ",".join(joint.name for joint in joints),
        # the bounds each joint's plant side enforced (SignalBounds.for_joint: the robot's limits, or the
        # declared bounds.* where tighter): public design data, in the joints' order
        "bounds_current": ",".join(f"{scenario.bounds.for_joint(joint).current:g}" for joint in joints),
        "bounds_omega": ",".join(f"{scenario.bounds.for_joint(joint).omega:g}" for joint in joints),
        **robot_identity(scenario),
    }


def _write_packed(out: Path, secret_key: Any, session: dict[str, Any], signals: list[SignalSpec],
                  history: list[HistoryEntry], builders: list[TraceBuilder], loop: Iterator[list[Step]],
                  on_step: Callable[[int], None] | None, force: bool, sign: Signer | None,
                  writer: Callable[..., dict[str, Any]]) -> dict[str, Any]:
    """The lattice scheme's archive (memory/packed.py): the loop run to its end, each joint's θ̃_l and τ̂e_l kept
    here (the plant side's own values, in this process's memory only), then encrypted BLOCK_STEPS steps to a
    ciphertext and stored by ``writer`` (:func:`~encmc_cli.memory.packed.write_packed_archive`'s signature).
    ``signals``: ElGamal's specs of the same signals (names, units, declared bounds)."""
    from encmc_cli.memory.packed import BLOCK_STEPS, PackedSignal

    values: list[list[tuple[float, float]]] = [[] for _ in builders]
    for period in loop:
        for builder, kept, step in zip(builders, values, period):
            builder.add(step)
            kept.append((float(step.own_l[OWN_THETA]), float(step.own_l[OWN_TAU_EXT])))
        if on_step:
            on_step(period[0].k)
    specs, blocks = [], {}
    for spec in signals:  # θ then τ̂e of each joint, in the joints' order
        series = np.array(values[spec.index // len(STORED)])[:, spec.index % len(STORED)]
        specs.append(PackedSignal(spec.name, spec.index, spec.unit, spec.description, spec.bound, spec.joint,
                                  BLOCK_STEPS, secret_key.public.params.levels))
        blocks[spec.name] = [secret_key.encrypt_symmetric_bytes(series[start:start + BLOCK_STEPS])
                             for start in range(0, len(series), BLOCK_STEPS)]
    return writer(out, secret_key.public, {**session, "steps": len(values[0])}, specs, history, blocks, force=force,
                  sign=sign)


def record_session(
    scenario: Scenario,
    secret_key: SecretKey,
    out: Path,
    force: bool = False,
    on_step: Callable[[int], None] | None = None,
    options: LoopOptions = LoopOptions(),
    clock: RealtimeClock | None = None,
    sign: Signer | None = None,
    controllers: ControllerFactory | None = None,
    writer: Callable[..., dict[str, Any]] | None = None,
    robots: tuple[Robot, Robot] | None = None,
) -> Recording:
    """Run the encrypted saving loop of ``scenario`` and write its archive to ``out`` (atomically).

    ``on_step(k)`` is called after each step; ``clock`` runs the loop on the wall clock; ``sign`` signs the
    archive's history entry; ``controllers`` makes the arms' controller sides (default: in this process);
    ``writer`` stores the archive (default: the file ``out`` in the key's format; a memory service's are
    :func:`encmc_cli.net.memory_client.remote_writer` and, for a lattice key,
    :func:`~encmc_cli.net.memory_client.remote_packed_writer`); ``robots``: the (leader, follower) arms, any
    :class:`~encmc_cli.robots.Robot` (default: the scenario's simulation). Returns the
    :class:`~encmc_cli.results.Recording`
    (metrics, trace, archive).
    """
    joints = tuple(robots[0].joints) if robots else robot_joints(scenario)
    builders = [TraceBuilder(scenario) for _ in joints]
    misses = MissedPeriods(options.max_misses)
    packed = getattr(secret_key, "scheme", "elgamal") != "elgamal"
    w = 0 if packed else width(secret_key.public)
    loop = saving_steps(scenario, secret_key, options, clock, controllers, misses, robots)

    def blocks() -> Iterator[Rows]:
        for period in loop:
            rows: Rows = {}
            for builder, joint, step in zip(builders, joints, period):
                builder.add(step)
                # the archive's rows are the ciphertexts' own buffer, byte-swapped: no integer objects on the way
                rows[signal_name("theta", joint.name, len(joints))] = step.enc_theta_l.rows(w)
                rows[signal_name("tau_ext", joint.name, len(joints))] = step.enc_tau_l.rows(w)
            if on_step:
                on_step(period[0].k)
            yield rows

    history = [HistoryEntry({"operation": "record", "utc": utc_now(), "encmc": __version__,
                             "scenario": scenario.name})]
    session = session_attributes(scenario, joints)
    if robots is not None:  # arms of one's own: no model a replay could rebuild them from
        # a named driver's (robots.registry) is stored as driver:NAME, so that a replay can say which to name
        session["robot"] = robot_name(robots[0]) if isinstance(robots[0], Opened) else EXTERNAL_ROBOT
        session.pop("robot_digest", None)
    # the loop owns a randomness worker, controller sessions and the robots: released when the write ends, however
    # it ends (a full disk, Ctrl-C, a memory service gone), not whenever the traceback that holds it is collected
    with contextlib.closing(loop):
        if packed:
            from encmc_cli.memory.packed import write_packed_archive

            written = _write_packed(out, secret_key, session, signal_specs(scenario, joints), history, builders,
                                    loop, on_step, force, sign, writer or write_packed_archive)
        else:
            written = (writer or write_archive)(out, secret_key.public, session, signal_specs(scenario, joints),
                                                history, blocks(), force=force, sign=sign,
                                                write_rows=REALTIME_WRITE_ROWS if clock is not None else None)
    traces = [builder.finish() for builder in builders]
    # The same session in plaintext (cheap: no crypto) shows what quantization and encryption changed.
    # (not for robots of one's own: a real arm's run cannot be repeated)
    plains = [None] * len(joints) if robots else run_saving(scenario)
    per_joint = {}
    for joint, trace, plain in zip(joints, traces, plains):
        per_joint[joint.name] = {**tracking_metrics(trace), "max_deviation_from_plaintext": None if plain is None
                                 else float(max(np.max(np.abs(trace[name] - plain[name]))
                                                for name in ("theta_l", "theta_f")))}
    trace = traces[0]
    metrics = dict(per_joint[joints[0].name])  # the first joint's at the top, every joint's under "joints"
    summary = {
        "archive": written["path"],
        "scenario": scenario.name,
        "steps": written["steps"],
        "Ts": scenario.Ts,
        **({"scheme": "ckks", "parameters": secret_key.public.params.name} if packed
           else {"bits": secret_key.public.group.bits}),
        "fingerprint": secret_key.public.fingerprint,
        "content_digest": written["content_digest"],
        "recording_id": session["recording_id"],
        "loop_seconds": float(np.sum(trace["wall"])),
        "sparse": options.sparse,
        **metrics,
        **({"joints": per_joint} if len(joints) > 1 else {}),
        **misses.report(),
        **(clock.report() if clock is not None else {}),
    }
    return Recording(summary, Path(written["path"]), trace, f"saving phase: {scenario.description}",
                     joint_traces=dict(zip((joint.name for joint in joints), traces)))
