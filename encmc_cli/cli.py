"""The ``encmc`` command line: parse, call, render. No math here."""

from __future__ import annotations

import os
import sys
import time
from enum import Enum
from pathlib import Path
from typing import Optional

import numpy as np
import typer
from rich.markup import escape
from rich.table import Table

from encmc_cli import __version__
from encmc_cli.console import emit_json, err, fail, out, reports_errors, warn
from encmc_cli.crypto import elgamal, keys
from encmc_cli.crypto.groups import NAMED_GROUPS
from encmc_cli.errors import EncmcError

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
