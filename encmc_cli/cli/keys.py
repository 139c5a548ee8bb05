"""``encmc keygen``, ``signkey``, ``selfcheck`` and ``randomness``: keys made, written and checked, and the
randomness made with a public key ahead of a session."""

from __future__ import annotations

import time
from enum import Enum
from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from encmc_cli.cli.deferred import api
from encmc_cli.cli import inputs
from encmc_cli.cli.app import app
from encmc_cli.cli.render import emit_json, err, fail, out, reports_errors
from encmc_cli.crypto.rfc7919 import NAMED_GROUPS
from encmc_cli.errors import ParameterError

GroupChoice = Enum("GroupChoice", {name: name for name in (*NAMED_GROUPS, "fresh")}, type=str)  # type: ignore[misc]


class SchemeChoice(str, Enum):
    elgamal = "elgamal"
    lattice = "lattice"


def _refuse_given(ctx: typer.Context, flags: dict[str, str], what: str) -> None:
    """A usage error for the first of ``flags`` given on the command line: it has no meaning for ``what``."""
    for name, flag in flags.items():
        if ctx.get_parameter_source(name).name in ("COMMANDLINE", "ENVIRONMENT"):
            raise ParameterError(f"{flag} has no meaning for {what}", f"leave out {flag}")


def _lattice_keys(out_prefix: str, force: bool, sealing: bool, passphrase_file: Optional[Path],
                  as_json: bool) -> None:
    started = time.perf_counter()
    with err.status("generating the lattice key…"):
        sk = api.generate_lattice_key()
    pub_path, key_path = api.save_key(sk, out_prefix, force=force,
                                      passphrase=inputs.passphrase(passphrase_file, confirm=True)
                                      if sealing else None)
    params = sk.public.params
    result = {"public_key": str(pub_path), "secret_key": str(key_path), "scheme": "ckks",
              "parameters": params.name, "poly_degree": params.poly_degree, "slots": params.slots,
              "modulus_bits": params.log_q, "levels": params.levels, "fingerprint": sk.public.fingerprint,
              "public_key_bytes": pub_path.stat().st_size, "passphrase_protected": sealing,
              "seconds": round(time.perf_counter() - started, 3)}
    if as_json:
        emit_json(result)
        return
    out.print(f"public key  {pub_path}  (with the evaluation keys: {result['public_key_bytes'] / 1e6:.1f} MB)")
    out.print(f"secret key  {key_path}  (mode 0600: keep it on the plant side)")
    out.print(f"scheme      CKKS {params.name} (N {params.poly_degree}, {params.log_q}-bit modulus, "
              f"{params.levels} products, 128-bit)")
    out.print(f"fingerprint {sk.public.fingerprint}")


@app.command(short_help="Make an ElGamal or lattice key pair (or a CURVE transport pair).")
@reports_errors
def keygen(
    ctx: typer.Context,
    bits: int = typer.Option(2048, "--bits", help="Bit length of the safe prime p (the paper used 128)."),
    out_prefix: str = typer.Option("encmc", "--out", help="Writes PREFIX.pub and PREFIX.key (0600)."),
    group: Optional[GroupChoice] = typer.Option(
        None, "--group", help="Named RFC 7919 group or a fresh safe prime [default: named for 2048/3072/4096]."
    ),
    full_exponents: bool = typer.Option(
        False, "--full-exponents", help="Use exponents as long as q instead of twice the security level."
    ),
    force: bool = typer.Option(False, "--force", help="Overwrite existing key files."),
    protect: bool = typer.Option(False, "--passphrase", help="Seal the secret key under a passphrase (scrypt + "
                                 "AES-GCM), asked twice on the terminal or read from --passphrase-file."),
    passphrase_file: Optional[Path] = inputs.PassphraseOption,
    transport: bool = typer.Option(False, "--transport", help="Write a CURVE transport key pair instead: "
                                   "PREFIX.zpub and PREFIX.zkey (0600), for 'encmc serve' and its clients."),
    scheme: SchemeChoice = typer.Option(SchemeChoice.elgamal, "--scheme", help="elgamal (the paper's) or lattice "
                                        "(CKKS over Microsoft SEAL, N = 8192: post-quantum, additive)."),
    as_json: bool = inputs.JsonOption,
) -> None:
    """Generate an ElGamal key pair over a safe-prime group (or, with --scheme lattice, a CKKS key pair; with
    --transport, a CURVE key pair)."""
    if scheme is SchemeChoice.lattice:
        _refuse_given(ctx, {"bits": "--bits", "group": "--group", "full_exponents": "--full-exponents",
                            "transport": "--transport"}, "a lattice key (--scheme lattice)")
        _lattice_keys(out_prefix, force, protect or passphrase_file is not None, passphrase_file, as_json)
        return
    if transport:
        # a CURVE key pair has no group, no exponents and no passphrase sealing: an option for the scheme's key
        # given with --transport would be silently dropped (a secret written in the clear where one was asked
        # to be sealed), so it is refused
        flags = {"bits": "--bits", "group": "--group", "full_exponents": "--full-exponents", "protect": "--passphrase"}
        given = [flag for name, flag in flags.items()
                 if ctx.get_parameter_source(name).name in ("COMMANDLINE", "ENVIRONMENT")]
        if passphrase_file is not None:
            given.append("--passphrase-file")
        if given:
            sealing = given[0].startswith("--passphrase")
            raise ParameterError(f"{given[0]} is for the scheme's key, not a transport key pair (--transport)",
                                 f"leave out {given[0]}" + (" (a .zkey is protected by its mode 0600; encmc does not "
                                                            "seal transport keys)" if sealing else ""))
        _transport_keys(out_prefix, force, as_json)
        return
    started = time.perf_counter()
    fresh = (group is None and bits not in (2048, 3072, 4096)) or (group is not None and group.value == "fresh")
    with err.status(f"searching a {bits}-bit safe prime…" if fresh else "generating the key…"):
        sk = api.generate_key(bits, group.value if group else None, full_exponents=full_exponents)
    sealing = protect or passphrase_file is not None
    # the passphrase is asked for only once both outputs are known to be free (save_key calls it then)
    pub_path, key_path = api.save_key(sk, out_prefix, force=force,
                                      passphrase=inputs.passphrase(passphrase_file, confirm=True)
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


@app.command(short_help="Make a session's encryption randomness ahead of it.")
@reports_errors
def randomness(
    key: Path = typer.Argument(..., metavar="KEY", help="Public key PREFIX.pub (or its secret key file) the "
                               "randomness is for."),
    seconds: float = typer.Option(..., "--seconds", help="Seconds of session it is for."),
    rate: float = typer.Option(50.0, "--rate", help="The session's sampling rate in Hz."),
    joints: int = typer.Option(1, "--joints", help="Joints of the arms (9 encryptions per joint, arm and step)."),
    out_file: Path = typer.Option(..., "--out", help="File to write (mode 0600: as secret as the secret key)."),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing file."),
    as_json: bool = inputs.JsonOption,
) -> None:
    """Make (g^r, h^r, h^-r) triples for a session ahead of it, for 'record --randomness' and 'replay
    --randomness': the loop then reads them instead of computing them. Whoever reads the file can unmask the
    ciphertexts made with it: keep it like the secret key. Each triple is used once, even across a crash."""
    with err.status("making the randomness…"):
        result = api.make_randomness(key, out_file, seconds, rate, joints, force)
    if as_json:
        emit_json(result)
        return
    out.print(f"randomness  {result['path']}  (mode 0600: keep it like the secret key)")
    out.print(f"triples     {result['triples']} ({seconds:g} s at {rate:g} Hz, {joints} joint"
              f"{'s' if joints != 1 else ''}), {result['bytes'] / 2**20:.1f} MiB, made in {result['seconds']:.1f} s")


def _transport_keys(prefix: str, force: bool, as_json: bool) -> None:
    from encmc_cli.net.transport import generate_transport_keys, load_public

    pub_path, key_path = generate_transport_keys(prefix, force)
    public = load_public(pub_path).decode()
    if as_json:
        emit_json({"public_key": str(pub_path), "secret_key": str(key_path), "curve_public": public})
        return
    out.print(f"transport public key  {pub_path}: {public}")
    out.print(f"transport secret key  {key_path}  (mode 0600)")


@app.command(short_help="Seal an existing secret key under a passphrase.")
@reports_errors
def seal(
    key: Path = typer.Argument(..., metavar="KEY", help="Secret key file PREFIX.key to seal (the same key: its "
                               ".pub and every archive stay valid)."),
    passphrase_file: Optional[Path] = typer.Option(None, "--passphrase-file", help="File holding the new "
                                                   f"passphrase [default: ${inputs.PASSPHRASE_ENV}, else a prompt, "
                                                   "asked twice]."),
    current_file: Optional[Path] = typer.Option(None, "--current-passphrase-file", help="File holding the "
                                                "passphrase it is sealed under now, to change it [default: a "
                                                "prompt]."),
    as_json: bool = inputs.JsonOption,
) -> None:
    """Seal an existing secret key under a passphrase (scrypt + AES-GCM), or change its passphrase."""
    current = inputs.passphrase(current_file, prompt="current passphrase: ", environment=False)
    path = api.seal_key(key, inputs.passphrase(passphrase_file, confirm=True, prompt="new passphrase: "), current)
    _resealed(path, True, as_json)


@app.command(short_help="Write a sealed secret key in the clear again.")
@reports_errors
def unseal(
    key: Path = typer.Argument(..., metavar="KEY", help="Sealed secret key file PREFIX.key."),
    passphrase_file: Optional[Path] = inputs.PassphraseOption,
    as_json: bool = inputs.JsonOption,
) -> None:
    """Write a sealed secret key in the clear again (still mode 0600)."""
    _resealed(api.unseal_key(key, inputs.passphrase(passphrase_file)), False, as_json)


def _resealed(path: Path, sealed: bool, as_json: bool) -> None:
    if as_json:
        emit_json({"secret_key": str(path), "passphrase_protected": sealed})
        return
    out.print(f"secret key  {path}  " + ("sealed under the passphrase" if sealed else
                                                      "in the clear (mode 0600: keep it on the plant side)"))


@app.command(short_help="Make an Ed25519 key for signing edits.")
@reports_errors
def signkey(
    out_prefix: str = typer.Option("encmc", "--out", help="Writes PREFIX.sign (0600) and PREFIX.sign.pub."),
    force: bool = typer.Option(False, "--force", help="Overwrite existing files."),
    as_json: bool = inputs.JsonOption,
) -> None:
    """Generate an Ed25519 key for signing archives: the --sign-key of record, scale, retime, cut and concat;
    --trust PREFIX.sign.pub checks their signatures (inspect --verify, replay, export and the four edits)."""
    from encmc_cli.memory.provenance import generate_signing_key  # cryptography: only for this command

    key_path, pub_path = generate_signing_key(out_prefix, force)
    public = pub_path.read_text().strip()
    if as_json:
        emit_json({"signing_key": str(key_path), "public_key": str(pub_path), "ed25519_public": public})
        return
    out.print(f"signing key {key_path} (mode 0600)")
    out.print(f"public key  {pub_path}: {public}")


@app.command(short_help="Check a key and this installation end to end.")
@reports_errors
def selfcheck(
    key: Path = typer.Option(..., "--key", help="Secret key file PREFIX.key to check."),
    trials: int = typer.Option(20, "--trials", min=1, max=10000, help="Random 8x11 products to try."),
    passphrase_file: Optional[Path] = inputs.PassphraseOption,
    as_json: bool = inputs.JsonOption,
) -> None:
    """Check a key end to end: Enc/Dec, ⊗, and Dec+(Enc(Φ) ⊗ Enc(ξ)) = Φξ on random data."""
    result = api.selfcheck(api.KeyFile(key, inputs.passphrase(passphrase_file)), trials)
    if as_json:
        emit_json(result)
    else:
        names = ("bits", "trials", "max_error", "tolerance", "ms_per_trial", "ok")
        table = Table(title=f"selfcheck of {key}")
        for name in names:
            table.add_column(name, overflow="fold")
        table.add_row(*(f"{result[n]:.3g}" if isinstance(result[n], float) else str(result[n]) for n in names))
        out.print(table)
        out.print(f"scale arithmetic: {result['scale_arithmetic']}, "
                  f"{'agrees' if result['scale_arithmetic_ok'] else 'DISAGREES'} with gmpy2", soft_wrap=False)
        out.print(f"loop arithmetic: {result['loop_arithmetic']}, "
                  f"{'agrees' if result['loop_arithmetic_ok'] else 'DISAGREES'} with the reference path",
                  soft_wrap=False)
    if not result["loop_arithmetic_ok"]:
        raise fail("the encrypted loop's fast path disagrees with the reference path for this key",
                   "reinstall encmc (its C part is broken), or record with the reference path")
    if not result["scale_arithmetic_ok"]:
        raise fail("the scale arithmetic disagrees with gmpy2 for this key's modulus",
                   "reinstall encmc (its C part is broken); do not scale archives with this installation")
    if not result["dec_plus_ok"]:
        raise fail(f"Dec+ erred by {result['max_error']:.3g} > {result['tolerance']:.3g}",
                   "the key or the installation is broken")
