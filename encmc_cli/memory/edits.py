"""Spatial scaling of a stored motion without decryption: D(α) of the paper's section 3.1.

Every Enc(θ_l,k) is multiplied by Enc(α_x) and every Enc(τ̂e_l,k) by Enc(α_y), using only the public key inside
the archive (this module cannot reach a secret key: it never loads one). Enc(α) is stored in the edit history;
α itself never is. The stored gain becomes γ_ξ γ_α and the declared bound grows by the declared bound on |α|
(public, and by default not α itself), so that every later product can be checked against the plaintext space,
including the follower controller's ⊗ Enc(Φ) in replay.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from encmc_cli import __version__
from encmc_cli.config import default, number_text
from encmc_cli.crypto import elgamal
from encmc_cli.crypto.encoding import integer_bound_bits
from encmc_cli.crypto.fast.rowproduct import RowMultiplier
from encmc_cli.crypto.public import PublicKey
from encmc_cli.errors import ArchiveError, EncmcError, ParameterError, PlaintextOverflowError
from encmc_cli.infra.inplace import locked_for_edit
from encmc_cli.memory.format import HistoryEntry, Rows, SignalSpec, utc_now, width
from encmc_cli.memory.provenance import Signer
from encmc_cli.memory.reader import Archive, open_trusted
from encmc_cli.memory.report import headroom_after_controller
from encmc_cli.memory.writer import write_archive

#: Default declared bound on |α|: scaling factors up to this need no option, and the archive does not reveal α.
DEFAULT_ALPHA_BOUND = default("scale.alpha_bound")
DEFAULT_GAIN_ALPHA = default("scale.gain_alpha")  # the paper's γ_α
#: Largest relative change of α that quantization with γ_α may make before the scaling is refused.
QUANTIZATION_TOLERANCE = 1e-3



def parse_alpha(text: str) -> tuple[float, float] | dict[str, tuple[float, float]]:
    """'AX,AY' to two non-zero finite floats (a single number scales both signals), for every joint; or
    'JOINT=AX,AY;JOINT=AX,AY' to such a pair per joint."""
    if "=" in text:
        pairs: dict[str, tuple[float, float]] = {}
        for item in (part.strip() for part in text.split(";")):
            if not item:
                raise ParameterError(f"«alpha» {text!r} has an empty entry (a ';' too many)",
                                     "e.g. «alpha» 'yaw=2,1;pitch=1,1'")
            if "=" not in item:
                raise ParameterError(f"«alpha» {text!r}: '{item}' names no joint; one pair for every joint and "
                                     "pairs per joint cannot be mixed",
                                     "e.g. «alpha» 'yaw=2,1;pitch=1,1', or «alpha» 2,1")
            joint, _, values = item.partition("=")
            if not joint.strip() or joint.strip() in pairs:
                raise ParameterError(f"«alpha» {text!r}: '{item}' names no joint, or one twice",
                                     "e.g. «alpha» 'yaw=2,1;pitch=1,1'")
            pairs[joint.strip()] = _alpha_pair(values, text)
        return pairs
    return _alpha_pair(text, text)


def _alpha_pair(part_text: str, text: str) -> tuple[float, float]:
    parts = [p.strip() for p in part_text.split(",")]
    if len(parts) == 1:
        parts = parts * 2
    if len(parts) != 2:
        raise ParameterError(f"«alpha» {text!r} is not AX,AY", "give two numbers, e.g. «alpha» 2,1")
    values = []
    for part in parts:
        try:
            value = float(part)  # Python's syntax, as every other number option: 1_000 is a thousand
        except ValueError:
            raise ParameterError(f"«alpha» {text!r}: '{part}' is not a number",
                                 "give two numbers, e.g. «alpha» 2,1") from None
        if not math.isfinite(value):
            raise ParameterError(f"«alpha» {text!r}: {part} is not finite", "give finite numbers")
        if value == 0.0:  # catches -0.0 as well
            raise ParameterError(f"«alpha» {text!r}: a scaling factor of zero erases the motion",
                                 "give non-zero factors")
        values.append(value)
    return values[0], values[1]


def signal_factors(signals: dict[str, tuple[str, str]], alpha: tuple[float, float] | dict[str, tuple[float, float]],
                   path: object) -> dict[str, float]:
    """α per stored signal: α_x for each joint's θ_l, α_y for its τ̂e_l (paper sec. 3.1, per joint); ``signals``
    maps each stored signal's name to its (joint, quantity), ``path`` names the archive in messages."""
    quantities = {"theta": 0, "tau_ext": 1}
    joints = list(dict.fromkeys(joint for joint, _ in signals.values()))  # in the archive's order
    if any(quantity not in quantities for _, quantity in signals.values()) or len(signals) != 2 * len(joints):
        raise EncmcError(f"{path} stores {sorted(signals)}, not theta and tau_ext of each joint",
                         "this encmc scales archives written by 'encmc record'")
    if isinstance(alpha, dict):
        unknown = [joint for joint in alpha if joint not in joints]
        if unknown:
            raise ParameterError(f"«alpha» names the joint '{unknown[0]}', which {path} does not have",
                                 f"its joints are {', '.join(joints)}")
        pair = lambda joint: alpha.get(joint, (1.0, 1.0))  # noqa: E731
    else:
        pair = lambda joint: alpha  # noqa: E731
    return {name: pair(joint)[quantities[quantity]] for name, (joint, quantity) in signals.items()}


def stored_signals(archive: Archive) -> dict[str, tuple[str, str]]:
    """Each stored signal's (joint, quantity): what a client needs to say α per signal."""
    return {name: (spec.joint, spec.quantity) for name, spec in archive.signals.items()}


@dataclasses.dataclass(frozen=True)
class EncryptedAlpha:
    """Enc(α) of every stored signal of one archive, made by the client under the archive's public key with fresh
    randomness, with that key, the public encoding gain γ_α and the declared bound on |α|: what a memory is
    given to scale with, so that it never learns α nor the randomness."""

    factors: dict[str, elgamal.CipherArray]
    gain: float
    alpha_bound: float
    public_key: PublicKey


def encrypt_alpha(public_key: PublicKey, signals: dict[str, tuple[str, str]],
                  alpha: tuple[float, float] | dict[str, tuple[float, float]], gain: float = DEFAULT_GAIN_ALPHA,
                  alpha_bound: float | None = None, path: object = "the archive") -> EncryptedAlpha:
    """Enc(α) for each of ``signals`` (:func:`stored_signals`): α checked against the bound and the gain
    (:func:`check_factors`), then encrypted under ``public_key`` with fresh randomness, on the client's side."""
    factors = signal_factors(signals, alpha, path)
    bound = check_factors(list(factors.values()), gain, alpha_bound)
    return EncryptedAlpha({name: elgamal.encrypt(public_key, np.array([value]), gain, bound=bound)
                           for name, value in factors.items()}, float(gain), bound, public_key)


def scale_plan(archive: Archive, alpha: EncryptedAlpha) -> dict[str, Any]:
    """Check Enc(α) against the archive (its key, its signals) and the headroom, and return the new signal specs;
    raises before anything is computed."""
    if alpha.public_key.fingerprint != archive.public_key.fingerprint:
        raise ParameterError(f"α was encrypted under the key {alpha.public_key.fingerprint[:16]}…, but "
                             f"{archive.path} is under {archive.public_key.fingerprint[:16]}…",
                             "encrypt α under the archive's key")
    if sorted(alpha.factors) != sorted(archive.signals):
        raise ParameterError(f"Enc(α) is given for {', '.join(sorted(alpha.factors))}, but {archive.path} stores "
                             f"{', '.join(sorted(archive.signals))}", "give Enc(α) for every stored signal")
    specs, added = multiplied_specs(archive, "scaling", "α", alpha.gain, alpha.alpha_bound,
                                    "lower «gain» or «alpha_bound»")
    return {"specs": specs, "alpha_bound": alpha.alpha_bound, "added_bits": added}


def _gain_for(value: float, gain: float) -> float:
    """A power of ten, above ``gain``, at which round(α γ_α) / γ_α is within the tolerance of α (what a refusal
    suggests: the default gain is no suggestion when it is the gain that was refused)."""
    need = 0.5 / (QUANTIZATION_TOLERANCE * abs(value))  # the rounding errs by at most 0.5 / γ_α
    return max(10.0 ** math.ceil(math.log10(need)), 10.0 ** (math.floor(math.log10(gain)) + 1))


def check_factors(values: list[float], gain: float, alpha_bound: float | None) -> float:
    """Check the factors α against the declared bound and the gain γ_α alone (no archive needed, so a client
    checks them before it asks a memory service); returns the bound."""
    if not (math.isfinite(gain) and gain > 0):
        raise ParameterError(f"«gain» {gain!r} must be a positive finite number", "e.g. «gain» 1e6")
    bound = DEFAULT_ALPHA_BOUND if alpha_bound is None else alpha_bound
    if not (math.isfinite(bound) and bound > 0):
        raise ParameterError(f"«alpha_bound» {bound!r} must be a positive finite number", "e.g. «alpha_bound» 10")
    largest = max(abs(v) for v in values)
    if largest > bound:
        raise ParameterError(f"|α| = {number_text(largest)} exceeds the declared α bound {number_text(bound)}",
                             f"pass «alpha_bound» {number_text(largest)} or more (the bound is stored in the "
                             "archive; α is not)")
    if not math.isfinite(largest * gain):  # round() of it would raise OverflowError
        raise ParameterError(f"α = {number_text(largest)} times the gain γ_α = {gain:g} is not a finite number",
                             "lower «gain» or α")
    if min(abs(v) for v in values) * gain < 0.5:
        smallest = min(values, key=abs)
        raise ParameterError(f"α = {number_text(smallest)} times the gain {gain:g} rounds to zero",
                             f"raise «gain» (e.g. «gain» {_gain_for(smallest, gain):g})")
    for value in values:  # Enc(α) holds round(α γ_α) / γ_α: refuse a gain too coarse to carry α
        stored = round(value * gain) / gain
        if abs(stored - value) > QUANTIZATION_TOLERANCE * abs(value):
            raise ParameterError(f"α = {number_text(value)} with the gain γ_α = {gain:g} would be stored as "
                                 f"{stored:g}", f"raise «gain» (e.g. «gain» {_gain_for(value, gain):g})")
    return bound


def multiplied_specs(archive: Archive, doing: str, factor: str, gain: float, bound: float, fix: str,
                     **changes: Any) -> tuple[dict[str, SignalSpec], float]:
    """The signal specs after every stored term is multiplied by Enc(c), c encoded with ``gain`` and |c| <= ``bound``
    (scale's α, retime's weights), and the bits that adds; refused where a term, times the controller's Enc(Φ)
    in replay, would overflow the plaintext space, or where a stored float would not be finite."""
    group = archive.public_key.group
    added = float(integer_bound_bits(np.float64(gain), np.float64(bound)))
    phi_bits = float(archive.session.get("phi_magnitude_bits", 0.0))
    specs = {}
    for name, spec in archive.signals.items():
        bits = spec.magnitude_bits + added
        if bits + phi_bits >= group.log2_q:
            raise PlaintextOverflowError(
                f"{doing} {name} would need {bits + phi_bits:.1f} bits in replay (stored {spec.magnitude_bits:.1f} "
                f"+ {factor} {added:.1f} + controller {phi_bits:.1f}) but the plaintext space has {group.log2_q:.1f}",
                f"{fix}, or record with a larger key")
        new_gain, new_bound = spec.gain * gain, spec.bound * bound
        if not all(math.isfinite(v) and v > 0 for v in (new_gain, new_bound, bits)):
            # a stored float that overflows would make the archive unreadable (with --in-place, the only copy)
            raise PlaintextOverflowError(
                f"{doing} {name} would store a gain of {new_gain:g} and a bound of {new_bound:g}: not finite", fix)
        specs[name] = dataclasses.replace(spec, gain=new_gain, bound=new_bound, magnitude_bits=bits, **changes)
    return specs, added


def _component_jobs(block: Rows, names: list[str]) -> list[tuple[int, bytes]]:
    """A block's packed (n, 2, W) rows as jobs for :class:`RowMultiplier`: c1 and c2 of each signal in turn,
    job 2i + c taking factor 2i + c (the c-th component of Enc(α) for signal i)."""
    return [(2 * i + c, np.ascontiguousarray(block[name][:, c, :]).tobytes())
            for i, name in enumerate(names) for c in (0, 1)]


def _rows_from_jobs(block: Rows, names: list[str], results: list[bytes]) -> Rows:
    out: Rows = {}
    for i, name in enumerate(names):
        rows = block[name]
        scaled = np.empty_like(rows)
        for c in (0, 1):
            scaled[:, c, :] = np.frombuffer(results[2 * i + c], dtype=np.uint8).reshape(len(rows), -1)
        out[name] = scaled
    return out


def scale_archive(
    archive: Archive,
    alpha: tuple[float, float] | dict[str, tuple[float, float]] | EncryptedAlpha,
    out: Path,
    gain: float = DEFAULT_GAIN_ALPHA,
    alpha_bound: float | None = None,
    force: bool = False,
    on_block: Callable[[int], None] | None = None,
    sign: Signer | None = None,
    worker: bool | None = None,
    like: os.stat_result | None = None,
) -> dict[str, Any]:
    """Write D(α) = {x_k ⊗ Enc(α_x)}, {y_k ⊗ Enc(α_y)} to ``out`` (atomically, streaming in chunks).

    ``alpha``: the factors (encrypted here, where the user gave them: a local scale is its own client), or
    :class:`EncryptedAlpha` made by a client (a memory service's scale; ``gain`` and ``alpha_bound`` are then
    its). ``worker``: share the arithmetic with a second process (default: when a second core is available).
    ``like``: for an edit in place, the replaced file (its mode and owner are kept).
    """
    pk = archive.public_key
    if not isinstance(alpha, EncryptedAlpha):
        alpha = encrypt_alpha(pk, stored_signals(archive), alpha, gain, alpha_bound, archive.path)
    plan = scale_plan(archive, alpha)
    gain, enc_alpha = alpha.gain, alpha.factors
    # every stored term of a signal is multiplied by that signal's Enc(α) (a retimed signal has two)
    streams = [(key, name) for key, name, _ in archive.streams]
    names = [key for key, _ in streams]
    multiplier_factors = [c for _, name in streams for c in (enc_alpha[name].c1[0], enc_alpha[name].c2[0])]

    def blocks() -> Iterator[Rows]:
        # Membership is not re-checked here: a product with Enc(α) ∈ G stays in G exactly when the stored
        # ciphertext was, so scaling cannot create an invalid ciphertext; inspect and replay check it.
        # Pipelined: the worker computes its share of block k while the writer stores block k-1.
        with RowMultiplier(multiplier_factors, pk.group.p, width(pk), worker=worker) as multiplier:
            # a source verified in full (scale --trust) is read pinned to what was verified
            stream = archive.blocks(raw=True)
            ready: Rows | None = None
            current = next(stream, None)
            if current is not None:
                multiplier.submit(_component_jobs(current[1], names))
            while current is not None:
                start, block = current
                upcoming = next(stream, None)  # read while the worker computes
                if ready is not None:
                    yield ready  # written while the worker computes
                ready = _rows_from_jobs(block, names, multiplier.collect())
                if on_block:
                    on_block(start + len(block[names[0]]))
                current = upcoming
                if current is not None:
                    multiplier.submit(_component_jobs(current[1], names))
            if ready is not None:
                yield ready

    history = [HistoryEntry(attrs, archive.history_ciphertexts(n)) for n, attrs in enumerate(archive.history)]
    entry_attrs: dict[str, Any] = {"operation": "scale", "utc": utc_now(), "encmc": __version__,
                                   "gain_alpha": gain, "alpha_bound": plan["alpha_bound"]}
    for name, spec in plan["specs"].items():
        entry_attrs[f"gain_after_{name}"] = spec.gain
        entry_attrs[f"magnitude_bits_after_{name}"] = spec.magnitude_bits
    history.append(HistoryEntry(entry_attrs, {f"alpha_{name}": (c.c1, c.c2) for name, c in enc_alpha.items()}))
    session = {k: v for k, v in archive.session.items() if k != "steps"}
    session["steps"] = archive.steps
    result = write_archive(out, pk, session, list(plan["specs"].values()), history, blocks(), force=force,
                           sign=sign, like=like)
    return {**result, "source": str(archive.path), "gain_alpha": gain, "alpha_bound": plan["alpha_bound"],
            "signals": {name: {"gain": s.gain, "magnitude_bits": s.magnitude_bits,
                               "headroom_after_controller_bits": headroom_after_controller(archive, s)}
                        for name, s in plan["specs"].items()}}


def scale_file(source: Path, alpha: tuple[float, float] | dict[str, tuple[float, float]] | EncryptedAlpha,
               target: Path, in_place: bool, gain: float = DEFAULT_GAIN_ALPHA,
               alpha_bound: float | None = None, force: bool = False, sign: Signer | None = None,
               trusted: list[str] = (), on_block: Callable[[int, int], None] | None = None,
               pin: str | None = None) -> dict[str, Any]:
    """``scale`` of the file ``source`` into ``target`` (or in place): the memory's whole edit, keyless.

    With ``trusted`` signers (or a ``pin``: the version required) the source's history is verified (a pass over
    the data) before anything is computed;
    an archive holding content encmc does not know is refused (the scaled one would drop it). An edit in place
    holds the file's lock throughout and keeps its mode and owner. Returns the metrics of :func:`scale_archive`
    with the sampling period, the seconds taken and the ciphertexts per second.
    """
    with contextlib.ExitStack() as stack:
        like = None
        if in_place:  # locked for the whole edit; a symlink's target is edited, keeping its mode and owner
            target, like = stack.enter_context(locked_for_edit(source))
        opened = stack.enter_context(open_trusted(target if in_place else source, trusted,
                                                  content=bool(trusted) or pin is not None, locking=not in_place,
                                                  pin=pin))
        unknown = opened.unknown_content()
        if unknown:
            raise ArchiveError(f"{source} holds content encmc does not know ({unknown[0]}"
                               + (f" and {len(unknown) - 1} more" if len(unknown) > 1 else "")
                               + "), which the scaled archive would not keep",
                               "remove it, or keep it in another file; nothing was written")
        total = opened.steps
        started = time.perf_counter()
        metrics = scale_archive(opened, alpha, target, gain=gain, alpha_bound=alpha_bound, force=force or in_place,
                                sign=sign, like=like, on_block=(lambda done: on_block(done, total)) if on_block else None)
        seconds = time.perf_counter() - started
        metrics["Ts"] = float(opened.session["Ts"])
    metrics["seconds"] = seconds
    metrics["ciphertexts_per_second"] = 2 * metrics["steps"] / seconds if seconds > 0 else None
    return metrics
