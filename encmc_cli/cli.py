"""The ``encmc`` command line: parse, call, render. No math here."""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from enum import Enum
from pathlib import Path
from typing import Optional

import numpy as np
import typer
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table
from rich.text import Text

from encmc_cli import __version__
from encmc_cli.archive import inspect_archive, open_archive
from encmc_cli.atomic import check_writable
from encmc_cli.console import emit_json, err, fail, out, reports_errors, warn
from encmc_cli.crypto import elgamal, keys
from encmc_cli.crypto.groups import NAMED_GROUPS
from encmc_cli.errors import EncmcError
from encmc_cli.export import export_archive
from encmc_cli.recording import record_session
from encmc_cli.scenarios import SCENARIOS, get_scenario

app = typer.Typer(
    name="encmc",
    help="Encrypted motion-copying: record, scale and replay robot motion as ElGamal ciphertexts.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)

GroupChoice = Enum("GroupChoice", {name: name for name in (*NAMED_GROUPS, "fresh")}, type=str)  # type: ignore[misc]


def _version(value: bool) -> None:
    if value:
        out.print(f"encmc {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Show the version."),
) -> None:
    """Encrypted motion-copying (Takanashi, Teranishi, Kogiso: Secure Motion-Copying via Homomorphic Encryption)."""


def _warn_if_weak(bits: int) -> None:
    if bits < keys.SECURE_BITS:
        warn(
            f"a {bits}-bit key is breakable and is for reproducing the paper only; "
            f"use --bits {keys.SECURE_BITS} or more for anything real"
        )


@app.command()
@reports_errors
def keygen(
    bits: int = typer.Option(2048, "--bits", help="Bit length of the safe prime p (the paper used 128)."),
    out_prefix: Path = typer.Option(Path("encmc"), "--out", help="Writes PREFIX.pub and PREFIX.key (0600)."),
    group: Optional[GroupChoice] = typer.Option(
        None, "--group", help="Named RFC 7919 group or a fresh safe prime [default: named for 2048/3072/4096]."
    ),
    full_exponents: bool = typer.Option(
        False, "--full-exponents", help="Use exponents as long as q instead of twice the security level."
    ),
    force: bool = typer.Option(False, "--force", help="Overwrite existing key files."),
    as_json: bool = typer.Option(False, "--json", help="Print the result as JSON on stdout."),
) -> None:
    """Generate an ElGamal key pair over a safe-prime group."""
    if bits < 64 or bits > 16384:
        raise fail(f"--bits {bits} is out of range", "choose 64 to 16384 (2048 or more for real use)")
    _warn_if_weak(bits)
    started = time.perf_counter()
    with err.status(f"searching a {bits}-bit safe prime…" if (group is None and bits not in (2048, 3072, 4096))
                    or (group is not None and group.value == "fresh") else "generating the key…"):
        sk = keys.generate(bits, group.value if group else None, short_exponents=not full_exponents)
    pub_path, key_path = keys.save_key_pair(sk, out_prefix, force=force)
    pk = sk.public
    result = {
        "public_key": str(pub_path),
        "secret_key": str(key_path),
        "group": pk.group.name,
        "bits": pk.group.bits,
        "exponent_bits": pk.exponent_bits,
        "fingerprint": pk.fingerprint,
        "seconds": round(time.perf_counter() - started, 3),
    }
    if as_json:
        emit_json(result)
        return
    out.print(f"public key  {pub_path}")
    out.print(f"secret key  {key_path}  (mode 0600: keep it on the plant side)")
    out.print(f"group       {pk.group.name}, {pk.group.bits} bits, exponents of {pk.exponent_bits} bits")
    out.print(f"fingerprint {pk.fingerprint}")


@app.command()
@reports_errors
def selfcheck(
    key: Path = typer.Option(..., "--key", help="Secret key file PREFIX.key to check."),
    trials: int = typer.Option(20, "--trials", min=1, max=10000, help="Random 8x11 products to try."),
    as_json: bool = typer.Option(False, "--json", help="Print the result as JSON on stdout."),
) -> None:
    """Check a key end to end: Enc/Dec, ⊗, and Dec+(Enc(Φ) ⊗ Enc(ξ)) = Φξ on random data."""
    sk = keys.load_secret_key(keys.resolve_key_file(key, ".key"))
    _warn_if_weak(sk.public.group.bits)
    rng = np.random.default_rng()
    gain = 1e6
    worst = 0.0
    started = time.perf_counter()
    for _ in range(trials):
        phi = rng.uniform(-50, 50, size=(8, 11))
        xi = rng.uniform(-10, 10, size=11)
        enc_phi = elgamal.encrypt(sk.public, phi, gain, bound=50.0)
        enc_xi = elgamal.encrypt(sk.public, xi, gain, bound=10.0)
        worst = max(worst, float(np.max(np.abs(elgamal.dec_plus(sk, enc_phi * enc_xi) - phi @ xi))))
    seconds = time.perf_counter() - started
    # Each product errs by at most (0.5 + shift) units of 1/γ in each factor; 11 terms of |Φ|<=50, |ξ|<=10.
    tolerance = 11 * (50 + 10) * (0.5 + 256) / gain
    ok = worst <= tolerance
    result = {"fingerprint": sk.public.fingerprint, "bits": sk.public.group.bits, "trials": trials,
              "max_error": worst, "tolerance": tolerance, "ok": ok,
              "ms_per_trial": round(1e3 * seconds / trials, 2)}
    if as_json:
        emit_json(result)
    else:
        table = Table(title=f"selfcheck of {key}")
        for name in ("bits", "trials", "max_error", "tolerance", "ms_per_trial", "ok"):
            table.add_column(name)
        table.add_row(*(f"{result[n]:.3g}" if isinstance(result[n], float) else str(result[n])
                        for n in ("bits", "trials", "max_error", "tolerance", "ms_per_trial", "ok")))
        out.print(table)
    if not ok:
        raise fail(f"Dec+ erred by {worst:.3g} > {tolerance:.3g}", "the key or the installation is broken")


def _load_secret(key: Path):
    sk = keys.load_secret_key(keys.resolve_key_file(key, ".key"))
    _warn_if_weak(sk.public.group.bits)
    return sk


def _parse_overrides(items: list[str]) -> dict[str, object]:
    changes: dict[str, object] = {}
    for item in items:
        name, sep, text = item.partition("=")
        if not sep or not name:
            raise EncmcError(f"--set {item!r} is not NAME=VALUE", "e.g. --set arm.J=4.5e-5")
        try:
            changes[name] = json.loads(text)
        except json.JSONDecodeError:
            changes[name] = text
    return changes


def _scenario(name: str, duration: Optional[float], seed: Optional[int], overrides: list[str]):
    changes = _parse_overrides(overrides)
    if duration is not None:
        changes["duration"] = duration
    if seed is not None:
        changes["trajectory.seed"] = seed
    return get_scenario(name).override(changes)


def _progress(total: int, description: str) -> Progress:
    return Progress(TextColumn(description), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                    console=err, transient=True, disable=not err.is_terminal)


def _print_summary(title: str, rows: list[tuple[str, str | Text]]) -> None:
    """A two-column table; plain strings are shown literally (units like [rad] are not markup)."""
    table = Table(title=escape(title), show_header=False, title_justify="left")
    table.add_column("what", style="bold")
    table.add_column("value")
    for name, value in rows:
        table.add_row(Text(name), Text(value) if isinstance(value, str) else value)
    out.print(table)


def _default_archive(scenario: str) -> Path:
    folder = Path("archives")
    folder.mkdir(exist_ok=True)
    return folder / f"{scenario}-{time.strftime('%Y%m%d-%H%M%S')}.h5"


@app.command()
@reports_errors
def record(
    key: Path = typer.Option(..., "--key", help="Secret key PREFIX.key (the plant side's)."),
    scenario: str = typer.Option("free", "--scenario", help=f"One of: {', '.join(SCENARIOS)}."),
    duration: Optional[float] = typer.Option(None, "--duration", help="Seconds to record [default: scenario's]."),
    seed: Optional[int] = typer.Option(None, "--seed", help="Seed of the operator's intended trajectory."),
    overrides: list[str] = typer.Option([], "--set", help="Override a scenario parameter, e.g. arm.J=4.5e-5."),
    out_file: Optional[Path] = typer.Option(None, "--out", help="Archive to write [default: archives/NAME-TIME.h5]."),
    plot: Optional[Path] = typer.Option(None, "--plot", help="Write the saving-phase panels (a)-(d) into DIR."),
    pdf: bool = typer.Option(False, "--pdf", help="With --plot, also write PDF."),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing archive or figure."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON on stdout."),
) -> None:
    """Record a simulated bilateral session into an encrypted HDF5 archive of Enc(θ_l) and Enc(τ̂e_l)."""
    chosen = _scenario(scenario, duration, seed, overrides)
    sk = _load_secret(key)
    target = out_file or _default_archive(chosen.name)
    check_writable(target, force)
    figure_path = None
    if plot is not None:
        if not plot.is_dir():
            raise EncmcError(f"plot folder {plot} does not exist", "create it first")
        figure_path = plot / f"{target.stem}-saving.png"
        check_writable(figure_path, force)
    with _progress(chosen.steps, f"recording {chosen.name}") as progress:
        task = progress.add_task("record", total=chosen.steps)
        result = record_session(chosen, sk, target, force=force, keep_ciphertext_values=plot is not None,
                                on_step=lambda k: progress.update(task, completed=k + 1))
    summary = dict(result.summary)
    if figure_path is not None:
        from encmc_cli import plots  # matplotlib: imported only when figures are asked for

        tr = result.trace
        panels = plots.saving_panels(tr["t"], tr["theta_l"], tr["theta_f"], tr["tau_hat_l"], tr["tau_hat_f"],
                               result.enc_theta_c2, result.enc_tau_c2, int(sk.public.group.p))
        fig = plots.figure(panels, f"saving phase: {chosen.description}")
        summary["figures"] = [str(p) for p in plots.save(fig, figure_path, pdf=pdf, force=force)]
    if as_json:
        emit_json(summary)
        return
    _print_summary(f"recorded {summary['archive']}", [
        ("scenario", f"{chosen.name}: {chosen.description}"),
        ("steps", f"{summary['steps']} x {chosen.Ts * 1e3:g} ms"),
        ("key", f"{summary['bits']} bits, fingerprint {summary['fingerprint'][:16]}…"),
        ("loop wall time", f"{summary['loop_seconds']:.2f} s (real time {chosen.steps * chosen.Ts:.1f} s)"),
        ("step latency", f"median {summary['step_median_ms']:.3f} ms, p99 {summary['step_p99_ms']:.3f} ms"),
        ("max |θl - θf|", f"{summary['max_position_error']:.3g} rad"),
        ("RMS |θl - θf|", f"{summary['rms_position_error']:.3g} rad"),
        ("RMS |τ̂e_l + τ̂e_f|", f"{summary['rms_force_sum']:.3g} N m"),
        ("RMS observer error", f"{summary['rms_observer_error']:.3g} N m"),
        *([("figures", ", ".join(summary["figures"]))] if "figures" in summary else []),
    ])


def _archive_report(archive, checks) -> dict[str, object]:
    report: dict[str, object] = {"path": str(archive.path) if archive else None,
                                 "checks": [{"name": c.name, "ok": c.ok, "detail": c.detail} for c in checks]}
    if archive is None:
        return report
    report["format"] = archive._f.attrs.get("format")
    report["format_version"] = archive._f.attrs.get("format_version")
    if archive.public_key is not None:
        pk = archive.public_key
        report["key"] = {"group": pk.group.name, "bits": pk.group.bits, "fingerprint": pk.fingerprint}
    if archive.session:
        report["session"] = archive.session
    if archive.signals and archive.public_key is not None:
        phi_bits = float(archive.session.get("phi_magnitude_bits", 0.0))
        report["signals"] = [
            {**dataclasses.asdict(spec),
             "headroom_bits": archive.public_key.group.log2_q - spec.magnitude_bits,
             "headroom_after_controller_bits": archive.public_key.group.log2_q - spec.magnitude_bits - phi_bits}
            for spec in archive.signals.values()]
    report["history"] = archive.history
    return report


@app.command()
@reports_errors
def inspect(
    file: Path = typer.Argument(..., help="Archive to inspect (no key needed)."),
    as_json: bool = typer.Option(False, "--json", help="Print the report as JSON on stdout."),
) -> None:
    """Show an archive's metadata and run every integrity check, without any key."""
    archive, checks, failure = inspect_archive(file)
    try:
        report = _archive_report(archive, checks)
    finally:
        if archive is not None:
            archive.close()
    if as_json:
        emit_json(report)
    else:
        rows = [("file", str(file))]
        if "format" in report:
            rows.append(("format", f"{report['format']} version {report['format_version']}"))
        if "key" in report:
            k = report["key"]
            rows.append(("key", f"{k['group']}, {k['bits']} bits, fingerprint {k['fingerprint']}"))
        if "session" in report:
            sess = report["session"]
            rows.append(("session", f"scenario {sess.get('scenario')}, Ts {sess.get('Ts')} s, "
                                    f"{sess.get('steps')} steps"))
        for sig in report.get("signals", []):
            rows.append((f"signal {sig['name']}", f"[{sig['unit']}] gain {sig['gain']:.6g}, bound {sig['bound']:.4g}, "
                                                  f"headroom {sig['headroom_after_controller_bits']:.1f} bits "
                                                  "after the controller's ⊗"))
        for n, entry in enumerate(report.get("history", [])):
            rows.append((f"history {n}", ", ".join(f"{k}={v}" for k, v in entry.items())))
        for c in checks:
            rows.append((f"check {c.name}", Text.assemble(("ok " if c.ok else "FAILED ", "green" if c.ok else
                                                            "bold red"), c.detail)))
        _print_summary(f"archive {file}", rows)
    if failure is not None:
        raise fail(failure.what, failure.fix)


@app.command()
@reports_errors
def export(
    file: Path = typer.Argument(..., help="Archive to decrypt."),
    key: Path = typer.Option(..., "--key", help="Secret key PREFIX.key matching the archive."),
    out_file: Path = typer.Option(..., "--out", help="OUT.csv or OUT.npz."),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing output."),
    as_json: bool = typer.Option(False, "--json", help="Print the result as JSON on stdout."),
) -> None:
    """Decrypt an archive with the secret key to CSV or NumPy (t, theta, tau_ext in SI units)."""
    if out_file.suffix.lower() not in (".csv", ".npz"):
        raise EncmcError(f"cannot export to '{out_file.name}'", "name the output .csv or .npz")
    check_writable(out_file, force)
    sk = _load_secret(key)
    with open_archive(file) as archive:
        result = export_archive(archive, sk, out_file, force=force)
    if as_json:
        emit_json(result)
    else:
        out.print(f"wrote {result['path']}: {result['steps']} steps, columns "
                  + ", ".join(f"{c} [{result['units'][c]}]" for c in result["columns"]))


def main() -> None:
    """Console entry point: Typer handles usage errors (exit 2); anything unexpected is one line, exit 1."""
    try:
        app()
    except KeyboardInterrupt:
        err.print("interrupted")
        sys.exit(130)
    except Exception as exc:  # a bug: still no traceback for the user, unless asked for
        if os.environ.get("ENCMC_DEBUG"):
            raise
        err.print(f"[bold red]internal error:[/] {escape(type(exc).__name__)}: {escape(str(exc))}; set "
                  "ENCMC_DEBUG=1 for a traceback and please report it")
        sys.exit(1)
