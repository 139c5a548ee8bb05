"""``encmc inspect``, ``export`` and ``scale``: the memory's commands (only ``export`` takes a key)."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Optional

import typer
from rich.text import Text

from encmc_cli.cli.deferred import api
from encmc_cli.cli import inputs
from encmc_cli.cli.app import app
from encmc_cli.cli.render import described, emit_json, fail, out, print_summary, progress, reports_errors, shown
from encmc_cli.config import default, number_text
from encmc_cli.errors import ParameterError


def _inspect_rows(file: Path, report: dict) -> list[tuple[str, str | Text]]:
    rows: list[tuple[str, str | Text]] = [("file", str(file))]
    if "format" in report:
        rows.append(("format", f"{report['format']} version {report['format_version']}"))
    if "key" in report:
        k = report["key"]
        rows.append(("key", f"CKKS {k['parameters']}, fingerprint {k['fingerprint']}" if k.get("scheme") == "ckks"
                     else f"{k['group']}, {k['bits']} bits, fingerprint {k['fingerprint']}"))
    if "session" in report:
        sess = report["session"]
        rows.append(("session", f"scenario {sess.get('scenario')}, Ts {sess.get('Ts')} s, {sess.get('steps')} steps"))
        if "robot" in sess or "joints" in sess:
            rows.append(("robot", f"{sess.get('robot', 'builtin')}, joints {sess.get('joints', 'yaw')}"))
        if "bounds_current" in sess and "bounds_omega" in sess:  # what each joint's plant side enforced
            rows.append(("bounds", f"|i| <= {sess['bounds_current']} A, |ω| <= {sess['bounds_omega']} rad/s, joint "
                                   "by joint"))
    for sig in report.get("signals", []):
        if "blocks" in sig:  # a packed (lattice) archive's: steps per ciphertext, not gains
            rows.append((f"signal {sig['name']}", f"[{sig['unit']}] bound {sig['bound']:.4g}, {sig['blocks']} "
                                                  f"ciphertext(s) of {sig['block_steps']} steps, {sig['bytes']:,} "
                                                  f"bytes, {sig['levels']} products left"))
            continue
        rows.append((f"signal {sig['name']}", f"[{sig['unit']}] gain {sig['gain']:.6g}, bound {sig['bound']:.4g}, "
                                              f"headroom {sig['headroom_after_controller_bits']:.1f} bits "
                                              "after the controller's ⊗"))
    history = report.get("history", [])
    if history:
        rows.append(("edits", " → ".join(_edit_label(entry) for entry in history)))
    if report.get("version"):  # what --pin takes: this version of this recording
        rows.append(("version", f"{report['version']} (--pin)"))
        rows.append(("recording", str(report["recording"])))
    for n, entry in enumerate(history):
        shown = {k: v for k, v in entry.items() if k != "manifest"}  # the manifest repeats the rows above
        rows.append((f"history {n}", ", ".join(f"{k}={v}" for k, v in shown.items())))
    entries = report.get("provenance", [])
    for e in entries:
        who = ("unsigned" if e["signature"] == "unsigned" else
               f"signature {e['signature']} by {e['signer'][:16]}… ({'trusted' if e['trusted'] else 'not trusted'})")
        metadata = ""
        if e is entries[-1]:
            metadata = {True: ", metadata ok", False: ", metadata ALTERED", None: ", metadata not signed"}[e["metadata"]]
        rows.append((f"edit {e['index']} {e['operation']}",
                     f"chain {'ok' if e['chained'] else 'BROKEN'}"
                     + ("" if e["data"] is None else f", data {'ok' if e['data'] else 'ALTERED'}") + metadata
                     + f"; {who}"))
    for c in report["checks"]:
        rows.append((f"check {c['name']}", Text.assemble(("ok " if c["ok"] else "FAILED ",
                                                          "green" if c["ok"] else "bold red"), c["detail"])))
    return rows


@app.command(short_help="Show an archive's metadata and checks; no key.")
@reports_errors
def inspect(
    file: str = typer.Argument(..., metavar="ARCHIVE",
                               help="Archive to inspect (no key needed)." + inputs.ARCHIVE_HELP),
    verify: bool = typer.Option(False, "--verify", help="Check the edit history's chain and signatures."),
    trust: list[Path] = typer.Option([], "--trust", help="A signer's PREFIX.sign.pub to trust (repeatable)."),
    memory_key: Optional[Path] = inputs.MemoryKeyOption,
    identity: Optional[Path] = inputs.ClientIdentityOption,
    as_json: bool = typer.Option(False, "--json", help="Print the report as JSON on stdout."),
) -> None:
    """Show an archive's metadata and run every integrity check, without any key."""
    report, failure = api.inspect(inputs.archive(file), verify=verify, trust=trust,
                                  remote=api.Remote(memory_key=memory_key, identity=identity))
    what, fix, _ = described(failure) if failure is not None else ("", "", 0)
    if as_json:  # a failed check also gives "error" and "fix", as every other command's failure does
        emit_json(report if failure is None else {**report, "error": what, "fix": fix})
    else:
        print_summary(f"archive {file}", _inspect_rows(file, report))
    if failure is not None:
        raise fail(what, fix)


#: The formats of ``encmc export --format``: memory.export.EXPORT_FORMATS, written out so that the command line's
#: start does not import NumPy (a test holds the two equal)
ExportFormat = Enum("ExportFormat", {name: name for name in ("csv", "npz", "mcap")}, type=str)  # type: ignore[misc]


@app.command(short_help="Decrypt an archive to CSV, NumPy or MCAP.")
@reports_errors
def export(
    file: str = typer.Argument(..., metavar="ARCHIVE", help="Archive to decrypt." + inputs.ARCHIVE_HELP),
    key: Path = typer.Option(..., "--key", help="Secret key PREFIX.key matching the archive."),
    passphrase_file: Optional[Path] = inputs.PassphraseOption,
    out_file: Path = typer.Option(..., "--out", help="OUT.csv, OUT.npz or OUT.mcap."),
    file_format: Optional[ExportFormat] = typer.Option(  # type: ignore[valid-type]
        None, "--format", help="csv, npz or mcap (ROS 2 JointState messages) [default: --out's suffix]."),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing output."),
    trust: list[Path] = inputs.TrustOption,
    pin: Optional[str] = inputs.PinOption,
    memory_key: Optional[Path] = inputs.MemoryKeyOption,
    identity: Optional[Path] = inputs.ClientIdentityOption,
    as_json: bool = inputs.JsonOption,
) -> None:
    """Decrypt an archive with the secret key to CSV or NumPy (t, theta, tau_ext in SI units), or to MCAP for the
    ROS 2 tools (one sensor_msgs/msg/JointState per step on /leader/joint_states: Foxglove, PlotJuggler)."""
    result = api.export(inputs.archive(file), api.KeyFile(key, inputs.passphrase(passphrase_file)),
                        api.Outputs(out_file, force), trust=api.Trust(trust, pin),
                        remote=api.Remote(memory_key=memory_key, identity=identity),
                        file_format=file_format.value if file_format is not None else None)
    if as_json:
        emit_json(result)
    elif result["format"] == "mcap":
        out.print(f"wrote {result['path']}: {result['messages']} JointState messages on {result['topic']}, "
                  f"joints {', '.join(result['joints'])} (position [rad], effort [N m])", markup=False)
    else:
        out.print(f"wrote {result['path']}: {result['steps']} steps, columns "  # units like [s] are not markup
                  + ", ".join(f"{c} [{result['units'][c]}]" for c in result["columns"]), markup=False)


@app.command(short_help="Scale an archive's motion by α; no key.")
@reports_errors
def scale(
    file: str = typer.Argument(..., metavar="ARCHIVE", help="Archive to scale (only its public key is used)."
                               + inputs.ARCHIVE_HELP + " On a memory, the memory does the work."),
    alpha: str = typer.Option(..., "--alpha", help="AX,AY: factors for θ_l and τ̂e_l (one number: both), of every joint; or per joint, "
                       "'yaw=2,1;pitch=1,1' (a joint not named keeps 1,1)."),
    gain: float = typer.Option(default("scale.gain_alpha"), "--gain", help="Quantization gain γ_α of α."),
    alpha_bound: Optional[float] = typer.Option(
        None, "--alpha-bound", help=f"Declared public bound on |α| [default: {default('scale.alpha_bound'):g}]."),
    out_file: Optional[str] = typer.Option(None, "--out", help="Write the scaled archive here (on ARCHIVE's memory "
                                           "if ARCHIVE is on one)."),
    in_place: bool = typer.Option(False, "--in-place", help="Replace ARCHIVE by its scaled version (atomically)."),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing --out."),
    sign_key: Optional[Path] = typer.Option(None, "--sign-key", help=inputs.SIGN_HELP),
    trust: list[Path] = inputs.TrustOption,
    pin: Optional[str] = inputs.PinOption,
    memory_key: Optional[Path] = inputs.MemoryKeyOption,
    identity: Optional[Path] = inputs.ClientIdentityOption,
    key: Optional[Path] = typer.Option(None, "--public-key", help="A lattice archive's public key PREFIX.pub (its "
                                       "evaluation keys); an ElGamal archive holds its own."),
    as_json: bool = inputs.JsonOption,
) -> None:
    """Scale an archive's motion homomorphically (Enc(θ)⊗Enc(α_x), Enc(τ̂e)⊗Enc(α_y)), without any secret key."""
    with progress("scaling") as bar:
        task = bar.add_task("scale", total=None)

        def advance(done: int, total: int) -> None:
            bar.update(task, completed=done, total=total)

        result = api.scale(inputs.archive(file), alpha, out=inputs.archive(out_file) if out_file else None,
                           in_place=in_place, gain=gain, alpha_bound=alpha_bound,
                           edit=api.EditOptions(force, sign_key, api.Trust(trust, pin), advance),
                           remote=api.Remote(memory_key=memory_key, identity=identity), public_key=key)
    m = result.metrics
    if as_json:
        emit_json(m)
        return
    if m.get("scheme") == "ckks":
        _lattice_edited(m, "scaled (Enc(α), one level)", False)
        return
    applied = m["alpha"]
    said = (", ".join(f"{joint} ({ax:g}, {ay:g})" for joint, (ax, ay) in applied.items()) + "; every other joint (1, 1)"
            if isinstance(applied, dict) else f"({applied[0]:g}, {applied[1]:g}) on every joint")
    rows = [("source", str(file)), ("steps", str(m["steps"])),
            ("α applied", f"{said}: θ_l × α_x, τ̂e_l × α_y"),
            ("γ_α, α bound", f"{gain:g}, {number_text(m['alpha_bound'])} (α itself is stored only encrypted)")]
    for name, info in m["signals"].items():
        rows.append((f"signal {name}", f"gain {info['gain']:.6g}, headroom {info['headroom_after_controller_bits']:.1f}"
                                       " bits after the controller's ⊗"))
    rows.append(("time", f"{m['seconds']:.2f} s"))
    print_summary(f"scaled into {m['path']}", rows)


def _edit_label(entry: dict) -> str:
    """One history entry as a short label: 'record free', 'scale (α encrypted)', 'retime β=2', 'cut 50:200'."""
    op = entry.get("operation", "?")
    if op == "record":
        return f"record {entry.get('scenario', '')}".strip()
    if op == "scale":
        return "scale (α encrypted)"
    if op == "retime":
        return f"retime β={entry.get('factor')}"
    if op == "cut":
        return f"cut steps {entry.get('start_step')}:{entry.get('end_step')}"
    if op == "concat":
        return f"concat ({entry.get('steps')} steps)"
    return str(op)


def _edited(title: str, m: dict, rows: list[tuple[str, str]], as_json: bool) -> None:
    if as_json:
        emit_json(m)
        return
    print_summary(title, [*rows, ("steps", str(m["steps"])), ("time", f"{m['seconds']:.2f} s")])


@app.command(short_help="Retime an archive's motion by β; no key, no FHE.")
@reports_errors
def retime(
    file: str = typer.Argument(..., metavar="ARCHIVE", help="Archive to retime (only its public key is used)."),
    factor: float = typer.Option(..., "--factor", help="β: 2 plays the motion twice as slowly, 0.5 twice as fast."),
    out_file: str = typer.Option(..., "--out", help="Write the retimed archive here."),
    gain: float = typer.Option(default("retime.gain_weight"), "--gain", help="Quantization gain γ_λ of the weights."),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing --out."),
    sign_key: Optional[Path] = typer.Option(None, "--sign-key", help=inputs.SIGN_HELP),
    trust: list[Path] = inputs.TrustOption,
    pin: Optional[str] = inputs.PinOption,
    key: Optional[Path] = typer.Option(None, "--public-key", help="A lattice archive's public key PREFIX.pub (its "
                                       "evaluation keys); an ElGamal archive holds its own."),
    as_json: bool = inputs.JsonOption,
) -> None:
    """Retime an archive's motion without any key and without FHE: each step stores Enc(x_k)⊗Enc(1-λ) and
    Enc(x_k+1)⊗Enc(λ), which Dec+ sums into the linear interpolation (beyond the paper's Remark 1)."""
    with progress("retiming") as bar:
        task = bar.add_task("retime", total=None)
        result = api.retime(file, factor, out_file, gain=gain, edit=api.EditOptions(
            force, sign_key, api.Trust(trust, pin), lambda done, total: bar.update(task, completed=done, total=total)),
            public_key=key)
    m = result.metrics
    how = ("one linear map over the slots, one level" if m.get("scheme") == "ckks"
           else f"γ_λ {gain:g} (each step holds two terms)")
    _edited(f"retimed into {m['path']}", m, [("source", str(file)), ("β", f"{factor:g} ({m['source_steps']} "
                                                                          f"steps → {m['steps']})"),
                                             ("how", how)], as_json)


def _lattice_edited(result: dict, what: str, as_json: bool) -> None:
    if as_json:
        emit_json(result)
    else:
        out.print(f"{what} into {result['path']}: {result['steps']} steps, content digest "
                  f"{result['content_digest'][:16]}…", markup=False)


@app.command(short_help="Blend two lattice archives, (1-w)A + wB; no secret key.")
@reports_errors
def blend(
    first: str = typer.Argument(..., metavar="A", help="Packed archive A (recorded with a lattice key)."),
    second: str = typer.Argument(..., metavar="B", help="Packed archive B, of the same key, Ts and length."),
    weight: float = typer.Option(..., "--weight", help="w: the result is (1 - w) A + w B, step by step."),
    key: Path = typer.Option(..., "--public-key", help="The archives' lattice public key PREFIX.pub (evaluation keys)."),
    out_file: str = typer.Option(..., "--out", help="Write the blended archive here."),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing --out."),
    sign_key: Optional[Path] = typer.Option(None, "--sign-key", help=inputs.SIGN_HELP),
    trust: list[Path] = inputs.TrustOption,
    as_json: bool = inputs.JsonOption,
) -> None:
    """Blend two motions of the lattice scheme without any secret key: one of the ciphertexts' products."""
    _lattice_edited(api.blend(first, second, weight, key, out_file, api.EditOptions(
        force, sign_key, api.Trust(trust, None))).metrics, "blended", as_json)


@app.command(short_help="Smooth a lattice archive over time (FIR); no secret key.")
@reports_errors
def smooth(
    file: str = typer.Argument(..., metavar="ARCHIVE", help="Packed archive (recorded with a lattice key)."),
    taps: str = typer.Option(..., "--taps", help="An odd number of filter taps, centred, e.g. 0.25,0.5,0.25 "
                             "(np.convolve(x, taps, mode='same'))."),
    key: Path = typer.Option(..., "--public-key", help="The archive's lattice public key PREFIX.pub (evaluation keys)."),
    out_file: str = typer.Option(..., "--out", help="Write the smoothed archive here."),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing --out."),
    sign_key: Optional[Path] = typer.Option(None, "--sign-key", help=inputs.SIGN_HELP),
    trust: list[Path] = inputs.TrustOption,
    pin: Optional[str] = inputs.PinOption,
    as_json: bool = inputs.JsonOption,
) -> None:
    """Filter a motion of the lattice scheme over time without any secret key: one of the ciphertexts' products."""
    try:
        values = [float(t) for t in taps.split(",")]
    except ValueError:
        raise ParameterError(f"--taps {taps!r} is not a list of numbers", "give e.g. 0.25,0.5,0.25") from None
    _lattice_edited(api.smooth(file, values, key, out_file, api.EditOptions(
        force, sign_key, api.Trust(trust, pin))).metrics, "smoothed", as_json)


@app.command(short_help="Keep a time window of an archive; no key.")
@reports_errors
def cut(
    file: str = typer.Argument(..., metavar="ARCHIVE", help="Archive to cut (no key is used)."),
    start: float = typer.Option(0.0, "--start", help="First second kept."),
    end: Optional[float] = typer.Option(None, "--end", help="Second at which the kept part ends [default: the end]."),
    out_file: str = typer.Option(..., "--out", help="Write the cut archive here."),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing --out."),
    sign_key: Optional[Path] = typer.Option(None, "--sign-key", help=inputs.SIGN_HELP),
    trust: list[Path] = inputs.TrustOption,
    pin: Optional[str] = inputs.PinOption,
    key: Optional[Path] = typer.Option(None, "--public-key", help="A lattice archive's public key PREFIX.pub (its "
                                       "evaluation keys); an ElGamal archive holds its own."),
    as_json: bool = inputs.JsonOption,
) -> None:
    """Keep the part [start, end) of an archive's motion: an index operation on the ciphertexts, keyless."""
    with progress("cutting") as bar:
        task = bar.add_task("cut", total=None)
        result = api.cut(file, start, end, out_file, edit=api.EditOptions(
            force, sign_key, api.Trust(trust, pin), lambda done, total: bar.update(task, completed=done, total=total)),
            public_key=key)
    m = result.metrics
    _edited(f"cut into {m['path']}", m, [("source", str(file)),
                                         ("steps kept", f"{m['start_step']} to {m['end_step']} (exclusive)")], as_json)


@app.command(short_help="Join archives one after the other; no key.")
@reports_errors
def concat(
    files: list[str] = typer.Argument(..., metavar="ARCHIVE...", help="Archives to join, in order (no key is used)."),
    out_file: str = typer.Option(..., "--out", help="Write the joined archive here."),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing --out."),
    sign_key: Optional[Path] = typer.Option(None, "--sign-key", help=inputs.SIGN_HELP),
    trust: list[Path] = inputs.TrustOption,
    key: Optional[Path] = typer.Option(None, "--public-key", help="A lattice archive's public key PREFIX.pub (its "
                                       "evaluation keys); an ElGamal archive holds its own."),
    as_json: bool = inputs.JsonOption,
) -> None:
    """Join archives of one key, one Ts and identical signal declarations one after another, keyless."""
    with progress("joining") as bar:
        task = bar.add_task("concat", total=None)
        result = api.concat(files, out_file, edit=api.EditOptions(
            force, sign_key, trust, lambda done, total: bar.update(task, completed=done, total=total)), public_key=key)
    m = result.metrics
    _edited(f"joined into {m['path']}", m, [("sources", ", ".join(str(f) for f in files))], as_json)


@app.command("list", short_help="List the archives on a memory service.")
@reports_errors
def list_archives(
    memory: str = typer.Argument(..., metavar="MEMORY", help="A memory service, encmc://HOST:PORT."),
    memory_key: Optional[Path] = inputs.MemoryKeyOption,
    identity: Optional[Path] = inputs.ClientIdentityOption,
    as_json: bool = inputs.JsonOption,
) -> None:
    """List the archives a memory service holds (name, scheme, steps, Ts, size, complete)."""
    entries = api.list_archives(memory, api.Remote(memory_key=memory_key, identity=identity))
    if as_json:
        emit_json({"memory": memory, "archives": entries})
        return
    from rich.table import Table

    table = Table(title=f"archives on {memory}")
    for column in ("name", "scheme", "steps", "Ts", "size", "complete", "owner"):
        table.add_column(column, overflow="fold")  # never cut with "…": names are copied from here
    for e in entries:  # a peer's data: shown escaped, numbers only where they are numbers
        ts, size = e.get("Ts"), e.get("size")
        number = lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)  # noqa: E731
        table.add_row(*(Text(shown(cell)) for cell in (
            str(e.get("name")), str(e.get("scheme") or "-"), str(e.get("steps")),
            f"{ts:g} s" if number(ts) and ts else "-",
            f"{size:,} B" if number(size) else "-",
            "yes" if e.get("complete") is True else "no (arriving)" if size is None else "NO",
            # the owner's transport key, its first 10 characters (the whole key: --json); none: the admins'
            str(e.get("owner") or "admins")[:10])))
    out.print(table)
