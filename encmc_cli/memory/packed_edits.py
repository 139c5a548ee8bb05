"""Keyless edits that only a scheme that adds can make: on packed (lattice) archives, with the public key and its
evaluation keys, never a secret one.

- :func:`blend`: (1 − w)·A + w·B of two archives of the same key, Ts and length, signal by signal (``w`` public).
- :func:`smooth`: an FIR filter over time, NumPy's ``np.convolve(x, taps, mode="same")`` (the signal taken as
  zero beyond its ends), across the archive's blocks.
- :func:`scale_packed`: Enc(α)·x per joint's θ_l and τ̂e_l (α encrypted, never stored: paper sec. 3.1).

Each costs one of the ciphertexts' levels (a product by public weights, then a rescale); an archive with none left
is refused in one line. Each decrypts to the same operation on the plaintext within CKKS's error (a few parts in
10^7 of the values' size; tests/memory/test_packed_edits.py), and leaves a history entry.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import numpy as np

from encmc_cli.errors import ArchiveError, ParameterError
from encmc_cli.memory.packed import PackedArchive, extended_history, write_packed_archive
from encmc_cli.memory.provenance import Signer

#: The widest filter :func:`smooth` takes: its reach (half its taps) stays within the rotations the evaluation
#: keys hold (±1 to ±8, composed).
MAX_TAPS = 17


def check_key(archive: PackedArchive, public: Any) -> None:
    if public.fingerprint != archive.fingerprint:
        raise ArchiveError(f"{archive.path}: the public key (fingerprint {public.fingerprint[:16]}…) is not the "
                           f"archive's ({archive.fingerprint[:16]}…)", "give the archive's PREFIX.pub")


def levels_left(archive: PackedArchive, operation: str) -> None:
    spent = [name for name, spec in archive.signals.items() if spec.levels < 1]
    if spent:
        raise ArchiveError(f"{archive.path}: {operation} needs a product, and signal {spent[0]}'s ciphertexts "
                           "have none left (their modulus chain is used up)",
                           "export and record again, or edit an earlier version of the archive")


def _write(archive: PackedArchive, public: Any, blocks: dict[str, list[Any]], bounds: dict[str, float],
           attrs: dict[str, Any], out: Path, force: bool, sign: Signer | None,
           kept: dict[str, bytes] | None = None, like: os.stat_result | None = None) -> dict[str, Any]:
    specs = []
    for name, spec in sorted(archive.signals.items(), key=lambda item: item[1].index):
        if not bounds[name] < public.params.magnitude_bound:
            raise ParameterError(f"the edit would take signal {name}'s bound to {bounds[name]:.4g}, beyond what a "
                                 f"ciphertext holds ({public.params.magnitude_bound:g})", "use smaller factors")
        level = min(public.level(ct) for ct in blocks[name])  # the deeper operand's, where two were combined
        specs.append(dataclasses.replace(spec, bound=bounds[name], levels=level))
    serialized = {name: [public.ciphertext_bytes(ct) for ct in cts] for name, cts in blocks.items()}
    return write_packed_archive(out, public, archive.session, specs, extended_history(archive, attrs, kept),
                                serialized, force=force, sign=sign, like=like)


def _ciphertexts(archive: PackedArchive, public: Any, name: str) -> list[Any]:
    return [public.ciphertext_from_bytes(data) for data in archive.block_bytes(name)]


def scale_packed(archive: PackedArchive, public: Any, alpha: dict[str, tuple[float, float]], alpha_bound: float,
                 out: Path, force: bool = False, sign: Signer | None = None,
                 like: os.stat_result | None = None) -> dict[str, Any]:
    """Enc(θ_l) · Enc(α_x) and Enc(τ̂e_l) · Enc(α_y) of each joint (paper sec. 3.1 on the lattice scheme):
    ``alpha`` by joint (a joint not named keeps (1, 1), which still spends its level, so that every signal stays
    at one level). α is encrypted here under the public key, one ciphertext a joint, [α_x] in the block's slots
    and [α_y] in the upper half (a rotation by a block brings it down for τ̂e); the history keeps Enc(α) and the
    declared bound ``alpha_bound``, never α: the archive's new bounds are its bounds times ``alpha_bound``."""
    check_key(archive, public)
    levels_left(archive, "scaling")
    joints = {spec.joint: [] for spec in archive.signals.values()}
    unknown = sorted(set(alpha) - set(joints))
    if unknown:
        raise ParameterError(f"«alpha» names the joint {unknown[0]!r}, which the archive does not store",
                             f"name one of {', '.join(joints)}")
    half = public.slots // 2
    blocks, bounds, kept = {}, {}, {}
    for joint in joints:
        ax, ay = alpha.get(joint, (1.0, 1.0))
        level = min(spec.levels for spec in archive.signals.values() if spec.joint == joint)
        enc_alpha = public.encrypt(np.r_[np.full(half, float(ax)), np.full(half, float(ay))], level=level)
        kept[f"enc_alpha_{joint}"] = public.ciphertext_bytes(enc_alpha)
        factor = {"theta": enc_alpha, "tau_ext": public.rotate(enc_alpha, half)}
        for name, spec in archive.signals.items():
            if spec.joint == joint:
                blocks[name] = [public.multiply(ct, factor[name.split(".")[0]]) for ct in _ciphertexts(archive, public, name)]
                bounds[name] = spec.bound * alpha_bound
    return _write(archive, public, blocks, bounds, {"operation": "scale", "alpha_bound": float(alpha_bound),
                                                    "joints": ",".join(joints)}, out, force, sign, kept, like)


def blend(a: PackedArchive, b: PackedArchive, weight: float, public: Any, out: Path,
          force: bool = False, sign: Signer | None = None) -> dict[str, Any]:
    """(1 − w)·A + w·B, signal by signal and step by step: the two archives of one key, one Ts, one length and the
    same signals."""
    if not (isinstance(weight, (int, float)) and np.isfinite(weight)):
        raise ParameterError(f"«weight» {weight!r} is not a number", "give w, e.g. 0.5")
    for archive in (a, b):
        check_key(archive, public)
        levels_left(archive, "blending")
    if float(a.session["Ts"]) != float(b.session["Ts"]) or a.steps != b.steps or set(a.signals) != set(b.signals):
        raise ArchiveError(f"{b.path} is not {a.path}'s kind: blending takes archives of one Ts, one length and the "
                           f"same signals ({a.steps} and {b.steps} steps, Ts {a.session['Ts']} and "
                           f"{b.session['Ts']} s)", "cut or retime one of them first")
    blocks, bounds = {}, {}
    for name, spec in a.signals.items():
        blocks[name] = [public.add(public.multiply_scalar(x, 1.0 - weight), public.multiply_scalar(y, weight))
                        for x, y in zip(_ciphertexts(a, public, name), _ciphertexts(b, public, name))]
        bounds[name] = abs(1.0 - weight) * spec.bound + abs(weight) * b.signals[name].bound
    return _write(a, public, blocks, bounds, {"operation": "blend", "weight": float(weight), "with": b.digest}, out,
                  force, sign)


def smooth(archive: PackedArchive, taps: list[float], public: Any, out: Path, force: bool = False,
           sign: Signer | None = None) -> dict[str, Any]:
    """y = np.convolve(x, taps, mode="same") per signal: y_t = Σ_k taps_k · x_(t + m − k), m = len(taps) // 2,
    the signal zero beyond its ends. A block's slots beyond its steps are zero, so a shift within the block brings
    zeros in; the steps a shift needs from a neighbouring block come from that block, shifted by a block's length
    and masked to them."""
    taps = [float(t) for t in taps]
    if not 1 <= len(taps) <= MAX_TAPS or len(taps) % 2 == 0 or not all(np.isfinite(taps)):
        raise ParameterError(f"«taps»: {len(taps)} values; a filter takes an odd number of finite taps, at most "
                             f"{MAX_TAPS}", "give e.g. 0.25,0.5,0.25")
    check_key(archive, public)
    levels_left(archive, "smoothing")
    m = len(taps) // 2
    blocks, bounds = {}, {}
    for name, spec in archive.signals.items():
        cts = _ciphertexts(archive, public, name)
        size = spec.block_steps
        counts = [min(size, archive.steps - b * size) for b in range(len(cts))]
        out_blocks = []
        for b, ct in enumerate(cts):
            terms = []
            for k, h in enumerate(taps):
                shift = m - k  # y_t takes x_(t + shift)
                if h == 0.0:
                    continue
                terms.append(public.multiply_plain(public.rotate(ct, shift) if shift else ct,
                                                   _window(public.slots, 0, counts[b], h, shift, counts[b])))
                if shift > 0 and b + 1 < len(cts):  # the first steps of the next block, at the end of this one
                    terms.append(public.multiply_plain(public.rotate(cts[b + 1], shift - size),
                                                       _window(public.slots, counts[b] - shift, counts[b], h)))
                if shift < 0 and b > 0:  # the last steps of the previous block, at the start of this one
                    terms.append(public.multiply_plain(public.rotate(cts[b - 1], shift + size),
                                                       _window(public.slots, 0, -shift, h)))
            total = terms[0] if terms else public.multiply_scalar(ct, 0.0)
            for term in terms[1:]:
                total = public.add(total, term)
            out_blocks.append(total)
        blocks[name] = out_blocks
        bounds[name] = spec.bound * float(np.sum(np.abs(taps)))
    return _write(archive, public, blocks, bounds, {"operation": "smooth", "taps": ",".join(map(repr, taps))},
                  out, force, sign)


def _window(slots: int, start: int, stop: int, weight: float, shift: int = 0, count: int | None = None) -> np.ndarray:
    """Weights ``weight`` on slots [start, stop), zero elsewhere; with ``shift`` (the block's own shifted copy),
    also zero where the shift brought a step from beyond the block's ``count`` (those come from its neighbour)."""
    w = np.zeros(slots)
    w[max(start, 0):max(stop, 0)] = weight
    if count is not None and shift > 0:
        w[max(count - shift, 0):count] = 0.0
    return w
