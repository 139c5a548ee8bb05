"""The ``encmc`` command line: parse, call, render. No math here."""

from __future__ import annotations

import dataclasses
import json
import os
import secrets
import signal
import sys
import time
from collections.abc import Callable
from enum import Enum
from types import ModuleType
from pathlib import Path
from typing import Optional

import numpy as np
import typer
from gmpy2 import mpz
from rich.markup import escape
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table
from rich.text import Text

from encmc_cli import __version__, interrupts
from encmc_cli.archive import _plain, inspect_archive, open_archive
from encmc_cli.archive import width as archive_width
from encmc_cli.atomic import check_writable
from encmc_cli.console import emit_json, err, fail, out, reports_errors, warn
from encmc_cli.crypto import elgamal, keys, native, rowproduct
from encmc_cli.crypto.groups import NAMED_GROUPS
from encmc_cli.errors import ArchiveError, EncmcError
from encmc_cli.provenance import generate_signing_key, load_signer, load_trusted
from encmc_cli.editing import DEFAULT_ALPHA_BOUND, DEFAULT_GAIN_ALPHA, parse_alpha, scale_archive
from encmc_cli.export import export_archive, write_table
from encmc_cli.replay import replay_archive
from encmc_cli.control.encrypted import LoopOptions
from encmc_cli.recording import record_session
from encmc_cli.session import RealtimeClock, run_saving
from encmc_cli.scenarios import SCENARIOS, get_scenario

app = typer.Typer(
    name="encmc",
    help="Encrypted motion-copying: record, scale and replay robot motion as ElGamal ciphertexts.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)

SIGN_HELP = "Sign this edit with an Ed25519 key from 'encmc signkey' (PREFIX.sign)."
PASSPHRASE_ENV = "ENCMC_PASSPHRASE_FILE"
PASSPHRASE_HELP = f"File holding the key's passphrase [default: ${PASSPHRASE_ENV}, else a prompt]."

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


def _check_bits(bits: int) -> None:
    """A key size a user asked for: in range, and loudly marked when it is for reproduction only."""
    if bits < 64 or bits > 16384:
        raise fail(f"--bits {bits} is out of range", "choose 64 to 16384 (2048 or more for real use)")
    _warn_if_weak(bits)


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
    protect: bool = typer.Option(False, "--passphrase", help="Seal the secret key under a passphrase (scrypt + "
                                 "AES-GCM), asked twice on the terminal or read from --passphrase-file."),
    passphrase_file: Optional[Path] = typer.Option(None, "--passphrase-file", help=PASSPHRASE_HELP),
    as_json: bool = typer.Option(False, "--json", help="Print the result as JSON on stdout."),
) -> None:
    """Generate an ElGamal key pair over a safe-prime group."""
    _check_bits(bits)
    started = time.perf_counter()
    with err.status(f"searching a {bits}-bit safe prime…" if (group is None and bits not in (2048, 3072, 4096))
                    or (group is not None and group.value == "fresh") else "generating the key…"):
        sk = keys.generate(bits, group.value if group else None, short_exponents=not full_exponents)
    sealing = protect or passphrase_file is not None
    pub_path, key_path = keys.save_key_pair(sk, out_prefix, force=force,
                                            passphrase=_passphrase(passphrase_file, confirm=True)()
                                            if sealing else None)
    pk = sk.public
    result = {
        "public_key": str(pub_path),
        "secret_key": str(key_path),
        "group": pk.group.name,
        "bits": pk.group.bits,
        "exponent_bits": pk.exponent_bits,
        "fingerprint": pk.fingerprint,
        "passphrase_protected": sealing,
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
    passphrase_file: Optional[Path] = typer.Option(None, "--passphrase-file", help=PASSPHRASE_HELP),
    as_json: bool = typer.Option(False, "--json", help="Print the result as JSON on stdout."),
) -> None:
    """Check a key end to end: Enc/Dec, ⊗, and Dec+(Enc(Φ) ⊗ Enc(ξ)) = Φξ on random data."""
    sk = _load_secret(key, passphrase_file)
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
    scale_ok = _scale_arithmetic_agrees(sk.public, trials)
    loop_ok = _loop_arithmetic_agrees(sk)
    ok = worst <= tolerance and scale_ok and loop_ok
    result = {"fingerprint": sk.public.fingerprint, "bits": sk.public.group.bits, "trials": trials,
              "max_error": worst, "tolerance": tolerance, "ok": ok,
              "ms_per_trial": round(1e3 * seconds / trials, 2),
              "scale_arithmetic": rowproduct.arithmetic(), "scale_arithmetic_ok": scale_ok,
              "loop_arithmetic": native.loop_arithmetic(), "loop_arithmetic_ok": loop_ok}
    if as_json:
        emit_json(result)
    else:
        table = Table(title=f"selfcheck of {key}")
        for name in ("bits", "trials", "max_error", "tolerance", "ms_per_trial", "ok"):
            table.add_column(name)
        table.add_row(*(f"{result[n]:.3g}" if isinstance(result[n], float) else str(result[n])
                        for n in ("bits", "trials", "max_error", "tolerance", "ms_per_trial", "ok")))
        out.print(table)
        out.print(f"scale arithmetic: {result['scale_arithmetic']}, {'agrees' if scale_ok else 'DISAGREES'} with gmpy2")
        out.print(f"loop arithmetic: {result['loop_arithmetic']}, "
                  f"{'agrees' if loop_ok else 'DISAGREES'} with the reference path")
    if not loop_ok:
        raise fail("the encrypted loop's fast path disagrees with the reference path for this key",
                   "reinstall encmc (the C extension is broken), or record with the reference path")
    if not scale_ok:
        raise fail("the scale arithmetic disagrees with gmpy2 for this key's modulus",
                   "reinstall encmc (the C extension is broken); do not scale archives with this installation")
    if not ok:
        raise fail(f"Dec+ erred by {worst:.3g} > {tolerance:.3g}", "the key or the installation is broken")


def _loop_arithmetic_agrees(sk: keys.SecretKey) -> bool:
    """A few steps of the contact session, fast path (C where built) against the reference path: bit for bit."""
    scenario = get_scenario("contact")
    scenario = scenario.override({"duration": 8 * scenario.Ts})
    fast = run_saving(scenario, sk, options=LoopOptions(worker=False))
    reference = run_saving(scenario, sk, options=LoopOptions(fast=False))
    return all(np.array_equal(fast[name], reference[name])
               for name in ("theta_l", "theta_f", "tau_hat_l", "tau_hat_f", "current_l", "current_f"))


def _scale_arithmetic_agrees(pk: keys.PublicKey, trials: int) -> bool:
    """The products ``scale`` computes (C extension or Python) against gmpy2's, on random residues mod p."""
    p, w = pk.group.p, archive_width(pk)
    values = [mpz(secrets.randbelow(int(p))) for _ in range(8 * trials)]
    factor = mpz(secrets.randbelow(int(p)))
    raw = b"".join(int(v).to_bytes(w, "big") for v in values)
    return rowproduct.multiply_bytes(raw, factor, p, w) == b"".join(
        int(v * factor % p).to_bytes(w, "big") for v in values)


def _passphrase(file: Optional[Path], confirm: bool = False):
    """A lazy passphrase source: --passphrase-file, else the file named by $ENCMC_PASSPHRASE_FILE, else a prompt
    on the terminal. Never a command-line value (it would end up in the shell history and `ps`)."""

    def read() -> bytes:
        source = file or (Path(os.environ[PASSPHRASE_ENV]) if os.environ.get(PASSPHRASE_ENV) else None)
        if source is not None:
            try:
                return source.read_bytes().rstrip(b"\r\n")
            except OSError as exc:
                raise EncmcError(f"cannot read the passphrase file {source}: {exc.strerror}", "check the path")
        if not sys.stdin.isatty():
            raise EncmcError("a passphrase is needed and there is no terminal to ask on",
                             f"give --passphrase-file FILE or set {PASSPHRASE_ENV}")
        import getpass

        first = getpass.getpass("passphrase: ").encode()
        if confirm and getpass.getpass("again: ").encode() != first:
            raise EncmcError("the passphrases differ", "run the command again")
        return first

    return read


def _load_secret(key: Path, passphrase_file: Optional[Path] = None):
    sk = keys.load_secret_key(keys.resolve_key_file(key, ".key"), passphrase=_passphrase(passphrase_file))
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


def _progress(description: str = "{task.description}") -> Progress:
    """A progress bar on stderr, shown only on a terminal (pipes and CI logs stay clean)."""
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


def _report(result: dict, as_json: bool, title: str, rows: list[tuple[str, str | Text]]) -> None:
    """A loop command's result: JSON on stdout, or the table, ending with the rows the loop commands share
    (real-time figures, the result file, the figures) where the result has them."""
    if as_json:
        emit_json(result)
        return
    _print_summary(title, [
        *rows,
        *_realtime_rows(result),
        *([("result", result["result"])] if "result" in result else []),
        *([("figures", ", ".join(result["figures"]))] if "figures" in result else []),
    ])


def _figure_target(plot: Optional[Path], stem: str, force: bool) -> Optional[Path]:
    """Where --plot DIR puts a figure, checked before any work starts."""
    if plot is None:
        return None
    if not plot.is_dir():
        raise EncmcError(f"plot folder {plot} does not exist", "create it first")
    path = plot / f"{stem}.png"
    check_writable(path, force)
    return path


def _write_figure(panels: Callable[[ModuleType], list], title: str, path: Path, pdf: bool, force: bool) -> list[str]:
    """Build the panels (given the plots module, imported only now: matplotlib is slow) and save them."""
    from encmc_cli import plots

    fig = plots.figure(panels(plots), title)
    return [str(p) for p in plots.save(fig, path, pdf=pdf, force=force)]


SPARSE_HELP = "Skip Φ's zero entries (2.5x faster; reveals Φ's zero pattern to the controller side)."


#: Below this sampling period a real-time loop keeps the randomness worker. Above it the idle part of each period
#: prepares the randomness and a worker would only compete with the loop for the cores (2048 bits, 50 Hz: no
#: deadline missed without it, 1 period late in 3 runs with it); at 500 Hz every period ran late without it.
REALTIME_WORKER_BELOW = 0.010


def _loop_options(sparse: bool, shared_plant: bool, realtime: bool, Ts: float) -> LoopOptions:
    if sparse:
        warn("--sparse: the controller side learns the zero pattern of Φ (which entries are 0: the controller's structure)")
    worker = False if realtime and Ts >= REALTIME_WORKER_BELOW else None
    return LoopOptions(sparse=sparse, shared_plant=shared_plant, worker=worker)


def _realtime_rows(result: dict) -> list[tuple[str, str]]:
    if "deadline_misses" not in result:
        return []
    return [("real time", f"{result['deadline_misses']} deadline misses (worst lateness "
                          f"{result['worst_lateness_ms']:.2f} ms); latency median {result['latency_median_ms']:.3f}"
                          f" ms, p99 {result['latency_p99_ms']:.3f} ms")]


def _default_archive(scenario: str) -> Path:
    folder = Path("archives")
    folder.mkdir(exist_ok=True)
    return folder / f"{scenario}-{time.strftime('%Y%m%d-%H%M%S')}.h5"


@app.command()
@reports_errors
def record(
    key: Path = typer.Option(..., "--key", help="Secret key PREFIX.key (the plant side's)."),
    passphrase_file: Optional[Path] = typer.Option(None, "--passphrase-file", help=PASSPHRASE_HELP),
    scenario: str = typer.Option("free", "--scenario", help=f"One of: {', '.join(SCENARIOS)}."),
    duration: Optional[float] = typer.Option(None, "--duration", help="Seconds to record [default: scenario's]."),
    seed: Optional[int] = typer.Option(None, "--seed", help="Seed of the operator's intended trajectory."),
    overrides: list[str] = typer.Option([], "--set", help="Override a scenario parameter, e.g. arm.J=4.5e-5."),
    out_file: Optional[Path] = typer.Option(None, "--out", help="Archive to write [default: archives/NAME-TIME.h5]."),
    plot: Optional[Path] = typer.Option(None, "--plot", help="Write the saving-phase panels (a)-(d) into DIR."),
    pdf: bool = typer.Option(False, "--pdf", help="With --plot, also write PDF."),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing archive or figure."),
    realtime: bool = typer.Option(False, "--realtime", help="Run on the wall clock at Ts; report deadline misses."),
    sparse: bool = typer.Option(False, "--sparse", help=SPARSE_HELP),
    separate_plants: bool = typer.Option(
        False, "--separate-plants", help="Leader and follower plant sides on separate computers (no shared hints)."),
    sign_key: Optional[Path] = typer.Option(None, "--sign-key", help=SIGN_HELP),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON on stdout."),
) -> None:
    """Record a simulated bilateral session into an encrypted HDF5 archive of Enc(θ_l) and Enc(τ̂e_l)."""
    chosen = _scenario(scenario, duration, seed, overrides)
    sk = _load_secret(key, passphrase_file)
    options = _loop_options(sparse, not separate_plants, realtime, chosen.Ts)
    signer = load_signer(sign_key) if sign_key is not None else None
    target = out_file or _default_archive(chosen.name)
    check_writable(target, force)
    figure_path = _figure_target(plot, f"{target.stem}-saving", force)
    with _progress(f"recording {chosen.name}") as progress:
        task = progress.add_task("record", total=chosen.steps)
        result = record_session(chosen, sk, target, force=force, keep_ciphertext_values=plot is not None,
                                on_step=lambda k: progress.update(task, completed=k + 1), options=options,
                                clock=RealtimeClock(chosen.Ts) if realtime else None, sign=signer)
    summary = dict(result.summary)
    if figure_path is not None:
        tr = result.trace
        summary["figures"] = _write_figure(
            lambda plots: plots.saving_panels(tr["t"], tr["theta_l"], tr["theta_f"], tr["tau_hat_l"], tr["tau_hat_f"],
                                              result.enc_theta_c2, result.enc_tau_c2, int(sk.public.group.p)),
            f"saving phase: {chosen.description}", figure_path, pdf, force)
    _report(summary, as_json, f"recorded {summary['archive']}", [
        ("scenario", f"{chosen.name}: {chosen.description}"),
        ("steps", f"{summary['steps']} x {chosen.Ts * 1e3:g} ms"),
        ("key", f"{summary['bits']} bits, fingerprint {summary['fingerprint'][:16]}…"),
        ("loop wall time", f"{summary['loop_seconds']:.2f} s (real time {chosen.steps * chosen.Ts:.1f} s)"),
        ("step latency", f"median {summary['step_median_ms']:.3f} ms, p99 {summary['step_p99_ms']:.3f} ms"),
        ("max |θl - θf|", f"{summary['max_position_error']:.3g} rad"),
        ("RMS |θl - θf|", f"{summary['rms_position_error']:.3g} rad"),
        ("RMS |τ̂e_l + τ̂e_f|", f"{summary['rms_force_sum']:.3g} N m"),
        ("RMS observer error", f"{summary['rms_observer_error']:.3g} N m"),
        ("vs plaintext run", f"max |Δθ| {summary['max_deviation_from_plaintext']:.3g} rad (quantization)"),
    ])


def _archive_report(archive, checks) -> dict[str, object]:
    report: dict[str, object] = {"path": str(archive.path) if archive else None,
                                 "checks": [{"name": c.name, "ok": c.ok, "detail": c.detail} for c in checks]}
    if archive is None:
        return report
    report["format"] = _plain(archive._f.attrs.get("format"))
    report["format_version"] = _plain(archive._f.attrs.get("format_version"))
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
    verify: bool = typer.Option(False, "--verify", help="Check the edit history's chain and signatures."),
    trust: list[Path] = typer.Option([], "--trust", help="A signer's PREFIX.sign.pub to trust (repeatable)."),
    as_json: bool = typer.Option(False, "--json", help="Print the report as JSON on stdout."),
) -> None:
    """Show an archive's metadata and run every integrity check, without any key."""
    trusted = [load_trusted(path) for path in trust]
    archive, checks, failure = inspect_archive(file)
    try:
        report = _archive_report(archive, checks)
        if verify and failure is None:
            entries = archive.provenance(trusted)
            report["provenance"] = [dataclasses.asdict(e) for e in entries]
            broken = [e for e in entries if not e.chained or e.data is False or e.signature == "INVALID"]
            if broken:
                e = broken[0]
                what = ("its signature is INVALID" if e.signature == "INVALID" else
                        "its data digest does not match the data" if e.data is False else
                        "it is not chained to the entry before it")
                failure = ArchiveError(f"{file}: history entry {e.index} ({e.operation}): {what} (the archive "
                                       "was altered after that edit)", "restore it from a copy")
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
        for e in report.get("provenance", []):
            who = ("unsigned" if e["signature"] == "unsigned" else
                   f"signature {e['signature']} by {e['signer'][:16]}… ({'trusted' if e['trusted'] else 'not trusted'})")
            rows.append((f"edit {e['index']} {e['operation']}",
                         f"chain {'ok' if e['chained'] else 'BROKEN'}"
                         + ("" if e["data"] is None else f", data {'ok' if e['data'] else 'ALTERED'}") + f"; {who}"))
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
    passphrase_file: Optional[Path] = typer.Option(None, "--passphrase-file", help=PASSPHRASE_HELP),
    out_file: Path = typer.Option(..., "--out", help="OUT.csv or OUT.npz."),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing output."),
    as_json: bool = typer.Option(False, "--json", help="Print the result as JSON on stdout."),
) -> None:
    """Decrypt an archive with the secret key to CSV or NumPy (t, theta, tau_ext in SI units)."""
    if out_file.suffix.lower() not in (".csv", ".npz"):
        raise EncmcError(f"cannot export to '{out_file.name}'", "name the output .csv or .npz")
    check_writable(out_file, force)
    sk = _load_secret(key, passphrase_file)
    with open_archive(file) as archive:
        result = export_archive(archive, sk, out_file, force=force)
    if as_json:
        emit_json(result)
    else:
        out.print(f"wrote {result['path']}: {result['steps']} steps, columns "
                  + ", ".join(f"{c} [{result['units'][c]}]" for c in result["columns"]))


@app.command()
@reports_errors
def scale(
    file: Path = typer.Argument(..., help="Archive to scale (only its public key is used)."),
    alpha: str = typer.Option(..., "--alpha", help="AX,AY: factors for θ_l and τ̂e_l (one number: both)."),
    gain: float = typer.Option(DEFAULT_GAIN_ALPHA, "--gain", help="Quantization gain γ_α of α."),
    alpha_bound: Optional[float] = typer.Option(
        None, "--alpha-bound", help=f"Declared public bound on |α| [default: {DEFAULT_ALPHA_BOUND:g}]."),
    out_file: Optional[Path] = typer.Option(None, "--out", help="Write the scaled archive here."),
    in_place: bool = typer.Option(False, "--in-place", help="Replace FILE by its scaled version (atomically)."),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing --out."),
    sign_key: Optional[Path] = typer.Option(None, "--sign-key", help=SIGN_HELP),
    as_json: bool = typer.Option(False, "--json", help="Print the result as JSON on stdout."),
) -> None:
    """Scale an archive's motion homomorphically (Enc(θ)⊗Enc(α_x), Enc(τ̂e)⊗Enc(α_y)), without any secret key."""
    factors = parse_alpha(alpha)
    if in_place == (out_file is not None):
        raise EncmcError("give exactly one of --out FILE and --in-place", "e.g. --out scaled.h5")
    target = file if in_place else out_file
    signer = load_signer(sign_key) if sign_key is not None else None
    if not in_place:
        if target.resolve() == file.resolve():
            raise EncmcError("--out names the source archive", "use --in-place to replace it")
        check_writable(target, force)
    with open_archive(file, content=False) as archive:
        plan_total = archive.steps
        with _progress("scaling") as progress:
            task = progress.add_task("scale", total=plan_total)
            started = time.perf_counter()
            result = scale_archive(archive, factors, target, gain=gain, alpha_bound=alpha_bound,
                                   force=force or in_place,
                                   on_block=lambda n: progress.update(task, completed=n), sign=signer)
            seconds = time.perf_counter() - started
    result["seconds"] = seconds
    result["ciphertexts_per_second"] = 2 * result["steps"] / seconds if seconds > 0 else None
    if as_json:
        emit_json(result)
        return
    rows = [("source", str(file)), ("steps", str(result["steps"])),
            ("γ_α, α bound", f"{gain:g}, {result['alpha_bound']:g} (α itself is stored only encrypted)")]
    for name, info in result["signals"].items():
        rows.append((f"signal {name}", f"gain {info['gain']:.6g}, headroom {info['headroom_after_controller_bits']:.1f}"
                                       " bits after the controller's ⊗"))
    rows.append(("time", f"{seconds:.2f} s"))
    _print_summary(f"scaled into {result['path']}", rows)


@app.command()
@reports_errors
def replay(
    file: Path = typer.Argument(..., help="Archive (scaled or not) to reproduce."),
    key: Path = typer.Option(..., "--key", help="Secret key PREFIX.key (the follower plant side's)."),
    passphrase_file: Optional[Path] = typer.Option(None, "--passphrase-file", help=PASSPHRASE_HELP),
    scenario: Optional[str] = typer.Option(None, "--scenario", help="Environment and arm [default: recorded]."),
    overrides: list[str] = typer.Option([], "--set", help="Override a scenario parameter, e.g. arm.J=4.5e-5."),
    plot: Optional[Path] = typer.Option(None, "--plot", help="Write the loading-phase panels (e)-(h) into DIR."),
    pdf: bool = typer.Option(False, "--pdf", help="With --plot, also write PDF."),
    out_file: Optional[Path] = typer.Option(None, "--out", help="Write the follower's motion to RESULT.csv|.npz."),
    force: bool = typer.Option(False, "--force", help="Overwrite existing outputs."),
    realtime: bool = typer.Option(False, "--realtime", help="Run on the wall clock at Ts; report deadline misses."),
    sparse: bool = typer.Option(False, "--sparse", help=SPARSE_HELP),
    as_json: bool = typer.Option(False, "--json", help="Print the metrics as JSON on stdout."),
) -> None:
    """Replay an archive through the follower's encrypted loop and report how well it reproduces the motion."""
    sk = _load_secret(key, passphrase_file)
    if out_file is not None:
        if out_file.suffix.lower() not in (".csv", ".npz"):
            raise EncmcError(f"cannot write the result to '{out_file.name}'", "name it .csv or .npz")
        check_writable(out_file, force)
    figure_path = _figure_target(plot, f"{file.stem}-loading", force)
    with open_archive(file, content=False) as archive:
        chosen = get_scenario(scenario or str(archive.session["scenario"]))
        chosen = chosen.override({"duration": archive.steps * chosen.Ts, **_parse_overrides(overrides)})
        options = _loop_options(sparse, True, realtime, chosen.Ts)
        with _progress("replaying") as progress:
            task = progress.add_task("replay", total=archive.steps)
            clock = RealtimeClock(chosen.Ts) if realtime else None
            result = replay_archive(chosen, sk, archive, keep_ciphertext_values=plot is not None,
                                    on_step=lambda k: progress.update(task, completed=k + 1), options=options,
                                    clock=clock)
    metrics = {"archive": str(file), "scenario": chosen.name, "steps": len(result.t), **result.metrics(),
               **(clock.report() if clock is not None else {})}
    if out_file is not None:
        columns = {"t": result.t, "theta_f": result.theta_f, "tau_ext_f": result.tau_hat_f,
                   "target_theta": result.target_theta, "target_tau_ext": result.target_tau}
        write_table(out_file, columns, force=force)
        metrics["result"] = str(out_file)
    if figure_path is not None:
        metrics["figures"] = _write_figure(
            lambda plots: plots.loading_panels(result.t, result.theta_f, result.target_theta, result.tau_hat_f,
                                               result.target_tau, result.enc_theta_c2, result.enc_tau_c2,
                                               int(sk.public.group.p)),
            f"loading phase: {file.name} on {chosen.name}", figure_path, pdf, force)
    _report(metrics, as_json, f"replayed {file}", [
        ("scenario", f"{chosen.name}: {chosen.description}"),
        ("steps", str(metrics["steps"])),
        ("RMS |θf - αx θl|", f"{metrics['rms_reproduction_error']:.3g} rad "
                              f"(max {metrics['max_reproduction_error']:.3g}, range {metrics['target_range']:.3g})"),
        ("RMS |τ̂e_f + αy τ̂e_l|", f"{metrics['rms_force_reproduction_error']:.3g} N m in contact "
                                    f"({metrics['contact_steps']} steps, mean contact {metrics['mean_contact_torque']:.3g} N m)"),
        ("step latency", f"median {metrics['step_median_ms']:.3f} ms, p99 {metrics['step_p99_ms']:.3f} ms"),
    ])


@app.command()
@reports_errors
def signkey(
    out_prefix: Path = typer.Option(Path("encmc"), "--out", help="Writes PREFIX.sign (0600) and PREFIX.sign.pub."),
    force: bool = typer.Option(False, "--force", help="Overwrite existing files."),
) -> None:
    """Generate an Ed25519 key for signing edits (record, scale --sign-key; inspect --verify --trust)."""
    key_path, pub_path = generate_signing_key(out_prefix, force)
    out.print(f"signing key {key_path} (mode 0600)")
    out.print(f"public key  {pub_path}: {pub_path.read_text().strip()}")


@app.command()
@reports_errors
def demo(
    out_dir: Path = typer.Option(Path("archives/demo"), "--out", help="Folder for the key, archives and figures."),
    bits: int = typer.Option(2048, "--bits", help="Key size (the paper used 128)."),
    quick: bool = typer.Option(False, "--quick", help="Short runs (a few seconds each), e.g. for tests."),
    force: bool = typer.Option(False, "--force", help="Overwrite the outputs of an earlier demo in --out."),
    as_json: bool = typer.Option(False, "--json", help="Print the table as JSON on stdout."),
) -> None:
    """Run the paper's four experiments end to end: record, scale without keys, replay; table and figures."""
    from encmc_cli.demo import run_demo

    _check_bits(bits)
    out_dir.mkdir(parents=True, exist_ok=True)
    with _progress() as progress:
        task = progress.add_task("demo", total=1)

        def report(what: str, done: int, total: int) -> None:
            progress.update(task, description=what, completed=done, total=total)

        result = run_demo(out_dir, bits, quick, force, on_progress=report)
    if as_json:
        emit_json(result)
        return
    table = Table(title=f"encmc demo: the paper's experiments with a {bits}-bit key"
                        + (" (quick)" if quick else ""), title_justify="left")
    for column in ("experiment", "α", "save Δθ", "save Στ", "replay Δθ", "replay Δτ", "θ ×", "τ ×",
                   "ms/step", "s"):
        table.add_column(Text(column), justify="right", no_wrap=True)
    for r in result["experiments"]:
        ratio = r["contact_torque_ratio"]
        table.add_row(r["experiment"], Text(f"({r['alpha'][0]:g},{r['alpha'][1]:g})"),
                      f"{1e3 * r['saving_max_position_error']:.2f}", f"{1e3 * r['saving_rms_force_sum']:.2f}",
                      f"{1e3 * r['replay_rms_reproduction_error']:.2f}", f"{1e3 * r['replay_rms_force_error']:.2f}",
                      f"{r['angle_ratio']:.2f}", "-" if ratio is None else f"{ratio:.2f}",
                      f"{r['record_step_median_ms']:.2f}/{r['replay_step_median_ms']:.2f}", f"{r['seconds']:.1f}")
    out.print(table)
    out.print("save Δθ: max |θl - θf| while saving [mrad]; save Στ: RMS |τ̂e_l + τ̂e_f| [mN m]; replay Δθ: RMS "
              "|θf - αx θl| [mrad]; replay Δτ: RMS |τ̂e_f + αy τ̂e_l| in contact [mN m]; θ ×, τ ×: reproduced "
              "angle range and contact torque over the recorded ones; ms/step: record / replay medians; s: wall.",
              markup=False)
    out.print(f"key: {result['key']} · archives and figures in {result['out']}/ · figures: "
              + ", ".join(Path(f).name for f in result["figures"]))


#: Exit code of an interrupted command (128 + SIGINT, as shells report it).
INTERRUPTED = 130


def main() -> None:
    """Console entry point: every failure is one line on stderr (usage errors exit 2, others 1), never a
    traceback; ENCMC_DEBUG=1 shows the traceback of an internal error."""
    interrupts.install()
    try:
        code = app(standalone_mode=False)  # without standalone mode an Exit inside a command is returned
        if code == INTERRUPTED:  # Typer turns Ctrl-C (and EOF at a prompt) into a silent 130
            raise KeyboardInterrupt
        # The work is done and published: a Ctrl-C during the interpreter's teardown must not turn a success
        # into death by signal (it would, with no message, once the handlers below are gone).
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        sys.exit(code if isinstance(code, int) else 0)
    except typer.Exit as exc:
        sys.exit(exc.exit_code)
    except (typer.Abort, KeyboardInterrupt):
        err.print("[bold red]error:[/] interrupted; nothing was written under the requested name")
        sys.exit(INTERRUPTED)
    except typer.TyperException as exc:  # Typer's usage errors (exit code 2) and its other failures
        if type(exc).__name__ == "NoArgsIsHelpError":  # bare `encmc` or a bare group: show the help
            err.print(exc.format_message(), markup=False, highlight=False)
            sys.exit(2)
        ctx = getattr(exc, "ctx", None)
        where = f"; see '{ctx.command_path} --help'" if ctx is not None else ""
        err.print(f"[bold red]error:[/] {escape(exc.format_message().rstrip('.'))}{escape(where)}")
        sys.exit(getattr(exc, "exit_code", 1))
    except Exception as exc:  # a bug: still no traceback for the user, unless asked for
        if os.environ.get("ENCMC_DEBUG"):
            raise
        err.print(f"[bold red]internal error:[/] {escape(type(exc).__name__)}: {escape(str(exc))}; set "
                  "ENCMC_DEBUG=1 for a traceback and please report it")
        sys.exit(1)
