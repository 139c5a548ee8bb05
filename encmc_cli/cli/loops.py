"""``encmc record`` and ``replay``: the two loops, parsed, run through the API and rendered."""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Optional

import typer

from encmc_cli.cli.deferred import api
from encmc_cli.cli import inputs
from encmc_cli.cli.app import app
from encmc_cli.cli.render import described, emit_json, progress, report, reports_errors
from encmc_cli.errors import SafeStop
from encmc_cli.sim.scenarios import SCENARIOS

REALTIME_HELP = "Run on the wall clock at Ts; report deadline misses."
ControllerOption = typer.Option(None, "--controller", help="Run the controller side on the service at "
                                "tcp://HOST:PORT ('encmc serve controller') [default: in this process].")
ControllerKeyOption = typer.Option(None, "--controller-key", help="The controller service's public transport "
                                   "key SERVICE.zpub.")
IdentityOption = inputs.ClientIdentityOption
MaxMissesOption = typer.Option(None, "--max-misses", min=1, help="Stop after this many consecutive periods "
                               "without the controller's reply (in each the current held, then ramped down: "
                               "faults.on_miss) [default: 10].")


@contextlib.contextmanager
def _safe_stop_reported(as_json: bool) -> Iterator[None]:
    """A safe stop is a failure (exit 1, one line); with --json its details also go to stdout."""
    try:
        yield
    except SafeStop as stop:
        if as_json:
            what, fix, _ = described(stop)
            emit_json({"error": what, "fix": fix, "safe_stop": stop.report()})
            stop.json_reported = True  # reports_errors prints the line, not a second object
        raise


@app.command(short_help="Record a bilateral session into an encrypted archive.")
@reports_errors
def record(
    key: Path = inputs.KeyOption,
    passphrase_file: Optional[Path] = inputs.PassphraseOption,
    scenario: str = typer.Option("free", "--scenario", help=f"One of: {', '.join(SCENARIOS)}; any of them at "
                                 "another rate with -1khz or -200hz (the paper's gains)."),
    duration: Optional[float] = typer.Option(None, "--duration", help="Seconds to record [default: scenario's]."),
    seed: Optional[int] = typer.Option(None, "--seed", help="Seed of the operator's intended trajectory "
                                       "[default: drawn from secrets, shown, never stored]."),
    overrides: list[str] = typer.Option([], "--set", help=inputs.SET_HELP),
    out_file: Optional[str] = typer.Option(None, "--out", help="Archive to write, a file or encmc://HOST:PORT/NAME "
                                           "[default: archives/NAME-TIME.h5]."),
    plot: Optional[Path] = typer.Option(None, "--plot", help="Write the saving-phase panels (a)-(d) into DIR."),
    pdf: bool = typer.Option(False, "--pdf", help="With --plot, also write PDF."),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing archive or figure."),
    realtime: bool = typer.Option(False, "--realtime", help=REALTIME_HELP),
    sparse: bool = typer.Option(False, "--sparse", help=inputs.SPARSE_HELP),
    separate_plants: bool = typer.Option(
        False, "--separate-plants", help="Leader and follower plant sides on separate computers (no shared hints)."),
    sign_key: Optional[Path] = typer.Option(None, "--sign-key", help=inputs.SIGN_HELP),
    controller: Optional[str] = ControllerOption,
    controller_key: Optional[Path] = ControllerKeyOption,
    identity: Optional[Path] = IdentityOption,
    max_misses: Optional[int] = MaxMissesOption,
    memory_key: Optional[Path] = inputs.MemoryKeyOption,
    truth: Optional[Path] = typer.Option(None, "--truth", metavar="FILE.npz", help=(
        "Also write the simulation's ground truth (true angles and torques; plaintext, mode 0600, never in the "
        "archive) for 'replay --truth'.")),
    robot: Optional[str] = inputs.RobotOption,
    robot_options: list[str] = inputs.RobotOptionsOption,
    randomness: Optional[Path] = inputs.RandomnessOption,
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON on stdout."),
) -> None:
    """Record a bilateral session (simulated, or on a driver's arms: --robot) into an encrypted HDF5 archive of
    Enc(θ_l) and Enc(τ̂e_l)."""
    with progress(f"recording {scenario}") as bar, _safe_stop_reported(as_json):
        task = bar.add_task("record", total=None)
        changes = inputs.overrides(overrides)
        options = inputs.robot_options(robot_options, robot, changes)
        session = api.build_scenario(scenario, duration, seed, changes)
        result = api.record(
            api.KeyFile(key, inputs.passphrase(passphrase_file)), session,
            out=api.Outputs(inputs.archive(out_file) if out_file else None, force, plot, pdf),
            loop=api.Loop(realtime, sparse, separate_plants, max_misses,
                          on_step=lambda done, total: bar.update(task, completed=done, total=total),
                          robot=robot, robot_options=options, randomness=randomness),
            remote=api.Remote(controller, controller_key, memory_key, identity), sign_key=sign_key, truth=truth)
    m = result.metrics
    chosen = result.trace.scenario
    report(m, as_json, f"recorded {m['archive']}", [
        ("scenario", f"{chosen.name}: {chosen.description}"),
        ("steps", f"{m['steps']} x {chosen.Ts * 1e3:g} ms ({m['steps'] * chosen.Ts:g} s)"),
        *([("seed", f"{m['seed']} (of the operator's trajectory; not stored in the archive)")]
          if m["seed"] is not None else []),
        ("key", (f"{m['bits']} bits" if "bits" in m else f"CKKS {m['parameters']}")
         + f", fingerprint {m['fingerprint'][:16]}…"),
        ("loop wall time", f"{m['loop_seconds']:.2f} s (real time {chosen.steps * chosen.Ts:.1f} s)"),
        ("step latency", f"median {m['step_median_ms']:.3f} ms, p99 {m['step_p99_ms']:.3f} ms"),
        *_missed(m),
        *_per_joint(m, _tracking_lines),
        *([("network (simulated)", f"{m['network_misses']} slots without a reply in time (current: faults.on_miss)")]
          if m.get("network_misses") else []),
    ])


@app.command(short_help="Replay an archive through the follower's encrypted loop.")
@reports_errors
def replay(
    file: str = typer.Argument(..., metavar="ARCHIVE", help="Archive (scaled or not) to reproduce."
                               + inputs.ARCHIVE_HELP),
    key: Path = typer.Option(..., "--key", help="Secret key PREFIX.key (the follower plant side's)."),
    passphrase_file: Optional[Path] = inputs.PassphraseOption,
    scenario: Optional[str] = typer.Option(None, "--scenario", help="Environment and arm [default: recorded]."),
    overrides: list[str] = typer.Option([], "--set", help=inputs.SET_HELP),
    plot: Optional[Path] = typer.Option(None, "--plot", help="Write the loading-phase panels (e)-(h) into DIR."),
    pdf: bool = typer.Option(False, "--pdf", help="With --plot, also write PDF."),
    out_file: Optional[Path] = typer.Option(None, "--out", help="Write the follower's motion to RESULT.csv|.npz."),
    force: bool = typer.Option(False, "--force", help="Overwrite existing outputs."),
    realtime: bool = typer.Option(False, "--realtime", help=REALTIME_HELP),
    sparse: bool = typer.Option(False, "--sparse", help=inputs.SPARSE_HELP),
    trust: list[Path] = inputs.TrustOption,
    pin: Optional[str] = inputs.PinOption,
    controller: Optional[str] = ControllerOption,
    controller_key: Optional[Path] = ControllerKeyOption,
    identity: Optional[Path] = IdentityOption,
    max_misses: Optional[int] = MaxMissesOption,
    memory_key: Optional[Path] = inputs.MemoryKeyOption,
    truth: Optional[Path] = typer.Option(None, "--truth", metavar="FILE.npz", help=(
        "The saving run's ground truth from 'record --truth': judge the follower's true contact torque against "
        "α_y times the saving run's [default: against -α_y τ̂e_l, the leader's recorded estimate].")),
    follower: str = typer.Option("encrypted", "--follower", metavar="encrypted|plaintext", help=(
        "plaintext: the paper's Remark 2, the archive decrypted on the plant side and the follower's controller "
        "run there unencrypted (to compare with the encrypted replay).")),
    robot: Optional[str] = inputs.RobotOption,
    robot_options: list[str] = inputs.RobotOptionsOption,
    randomness: Optional[Path] = inputs.RandomnessOption,
    as_json: bool = typer.Option(False, "--json", help="Print the metrics as JSON on stdout."),
) -> None:
    """Replay an archive through the follower's encrypted loop and report how well it reproduces the motion."""
    with progress("replaying") as bar, _safe_stop_reported(as_json):
        task = bar.add_task("replay", total=None)
        changes = inputs.overrides(overrides)
        options = inputs.robot_options(robot_options, robot, changes)
        result = api.replay(
            inputs.archive(file), api.KeyFile(key, inputs.passphrase(passphrase_file)), scenario,
            changes, out=api.Outputs(out_file, force, plot, pdf),
            loop=api.Loop(realtime, sparse, max_misses=max_misses, follower=follower,
                          on_step=lambda done, total: bar.update(task, completed=done, total=total),
                          robot=robot, robot_options=options, randomness=randomness),
            remote=api.Remote(controller, controller_key, memory_key, identity), trust=api.Trust(trust, pin),
            truth=truth)
    m = result.metrics
    chosen = result.trace.scenario
    report(m, as_json, f"replayed {file}", [
        ("scenario", f"{chosen.name}: {chosen.description}"),
        ("follower", "plaintext controller on the plant side (Remark 2)" if m["follower"] == "plaintext"
         else "encrypted controller"),
        ("steps", str(m["steps"])),
        *_per_joint(m, lambda joint: _reproduction_lines(joint, m["scalings"])),
        ("step latency", f"median {m['step_median_ms']:.3f} ms, p99 {m['step_p99_ms']:.3f} ms"),
        *_missed(m),
    ])


def _per_joint(m: dict, lines: Callable[[dict], list[tuple[str, str]]]) -> list[tuple[str, str]]:
    """``lines`` of the metrics, or of every joint's (``m["joints"]``), each label led by the joint's name."""
    if "joints" not in m:
        return lines(m)
    return [(f"{joint}: {label}", text) for joint, jm in m["joints"].items() for label, text in lines(jm)]


def _tracking_lines(m: dict) -> list[tuple[str, str]]:
    """How closely the saving run coupled the arms (eq. (3)), and what encryption changed."""
    plain = m["max_deviation_from_plaintext"]
    return [
        ("max |θl - θf|", f"{m['max_position_error']:.3g} rad"),
        ("RMS |θl - θf|", f"{m['rms_position_error']:.3g} rad"),
        ("RMS |τ̂e_l + τ̂e_f|", f"{m['rms_force_sum']:.3g} N m" + (
            f" (true torques: {m['rms_true_force_sum']:.3g})" if math.isfinite(m["rms_true_force_sum"])
            else " (real arms: no true torques to compare)")),
        *([("RMS observer error", f"{m['rms_observer_error']:.3g} N m")]
          if math.isfinite(m["rms_observer_error"]) else []),
        *([("vs plaintext run", f"max |Δθ| {plain:.3g} rad (quantization, and the encoder's counts once the runs "
                                "differ)")] if plain is not None else []),
    ]


def _reproduction_lines(m: dict, scalings: int) -> list[tuple[str, str]]:
    """The α the archive applies (decrypted on the plant side from its ``scalings`` scale entries) and how well
    the replay reproduced position and force."""
    ax, ay = m["alpha"]
    applied = (f"({ax:g}, {ay:g}): θ_l × {ax:g}, τ̂e_l × {ay:g} (decrypted here from the archive's Enc(α))"
               if scalings else "(1, 1): the archive is not scaled")
    return [("α applied", applied),
            ("RMS |θf - αx θl|", f"{m['rms_reproduction_error']:.3g} rad "
                                 f"(max {m['max_reproduction_error']:.3g}, range {m['target_range']:.3g})"),
            *_force_lines(m)]


def _force_lines(m: dict) -> list[tuple[str, str]]:
    """The force reproduction (true torques) and the observer's error, or that there was no contact."""
    if not m["tau_env_steps"]:
        return [("contact", "none (no force to reproduce)")]
    if m["tau_env_ratio"] is None:
        return [("true contact torque", f"the follower touched for {m['tau_env_steps']} steps (mean "
                                        f"{m['mean_contact_torque']:.3g} N m) where the reference has no contact; "
                                        f"RMS error {m['tau_env_rms_error']:.3g} N m")]
    return [
        ("true contact torque", f"{m['tau_env_ratio']:.3f} x the reference, RMS error {m['tau_env_rms_error']:.3g} "
                                f"N m over {m['tau_env_steps']} steps (reference: {m['tau_env_reference']})"),
        ("observer τ̂e_f - τe_f", f"bias {m['observer_bias']:.3g} N m, RMS {m['observer_rms_error']:.3g} N m"),
    ]


def _missed(m: dict) -> list[tuple[str, str]]:
    """A line for the periods a remote controller side missed, where there were some."""
    n = m.get("controller_misses", 0)
    if not n:
        return []
    return [("controller misses", f"{n} arm-periods without a valid reply in time (current: faults.on_miss)")]
