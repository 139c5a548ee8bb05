"""Edits in time of packed (lattice) archives, keyless: retime, cut and concatenation, each a linear map over the
steps made with the public key's rotation keys.

On ElGamal these are index operations on rows (cut, concat) or two stored terms a step (retime, which is why it
cannot be applied twice: memory/retime.py). On a packed archive each ciphertext holds
:data:`~encmc_cli.memory.packed.BLOCK_STEPS` steps in its slots, so every edit in time is one map
y_t = Σ_s M_ts x_s from the source's steps (of one archive, or of several one after another) to the output's,
with public weights M:

- retime by β: output step j takes (1 − λ_j) x_(k_j) + λ_j x_(k_j + 1), the schedule of memory/retime.py, so a
  packed archive retimes to the same interpolation as an ElGamal one, and a retimed archive retimes again;
- cut [first, last): y_t = x_(first + t);
- concatenation: the parts' steps one after another.

**How a map is made without the key** (the diagonal method of Halevi and Shoup, "Algorithms in HElib", 2014):
for an output block and an input block, the entries M_ts with t in the one and s in the other are grouped by
their offset d = s − t; then y = Σ_d rot(x, d) ⊙ w_d, where rot(x, d) moves slot t + d to slot t and w_d holds
the weights of offset d (zero elsewhere, so that nothing else of x reaches y, in particular none of the steps a
cut leaves out). With many offsets (a retime by β has about |1 − β| × 2048 a block) the rotations are shared
baby-step giant-step: rot(x, d0 + gB + b) ⊙ w = rot(rot(x, d0 + b) ⊙ rot(w, −gB), gB), B baby rotations by one
slot and one giant rotation per g, instead of one rotation per offset. Every product of a block pair is summed
before its one rescale (the weights encoded at the scale of the prime the rescale drops, so the sum comes back at
the source's scale exactly): an edit in time costs one level, whatever the map, like scale, blend and smooth.

Each output block's slots beyond its steps are zero, as a recording's are (memory/packed_edits.py's filters
rely on it). The error is CKKS's: a few parts in 10^7 of the values' size (tests/memory/test_packed_maps.py).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from encmc_cli.errors import ArchiveError, EncmcError, ParameterError
from encmc_cli.memory.packed import BLOCK_STEPS, PackedArchive, extended_history, write_packed_archive
from encmc_cli.memory.packed_edits import check_key, levels_left
from encmc_cli.memory.provenance import Signer
from encmc_cli.memory.retime import MAX_FACTOR, output_steps, schedule
from encmc_cli.memory.splice import new_timeline


@dataclasses.dataclass(frozen=True)
class TimeMap:
    """y_t = Σ M_ts x_s: entries (``rows`` t, ``cols`` s, ``weights`` M_ts) of an output of ``steps`` steps, where
    the input's step s of block b is s = b · block + (its place in the block)."""

    rows: np.ndarray
    cols: np.ndarray
    weights: np.ndarray
    steps: int


def apply_map(public: Any, blocks: list[Any], block: int, plan: TimeMap) -> list[Any]:
    """The output's ciphertexts, one per ``block`` steps, of the map ``plan`` applied to the input ``blocks``
    (each ``block`` steps, the upper slots zero): one level below the input's."""
    out_blocks = []
    ob_of, ib_of = plan.rows // block, plan.cols // block
    for ob in range((plan.steps + block - 1) // block):
        mine = ob_of == ob
        total = None
        for ib in np.unique(ib_of[mine]):
            pair = mine & (ib_of == ib)
            t, s = plan.rows[pair] - ob * block, plan.cols[pair] - ib * block
            part = _pair_product(public, blocks[int(ib)], t, s, plan.weights[pair])
            if part is not None:
                total = part if total is None else public.add(total, part)
        if total is None:  # no weight reached this block (all of them zero): its steps are zero
            total = public.multiply_scalar(blocks[0], 0.0)
        out_blocks.append(total)
    return out_blocks


def _pair_product(public: Any, x: Any, t: np.ndarray, s: np.ndarray, weights: np.ndarray) -> Any:
    """Σ_d rot(x, d) ⊙ w_d over the offsets d = s − t of one block pair, baby-step giant-step, rescaled once."""
    slots = public.slots
    offsets = s - t
    diagonals: dict[int, np.ndarray] = defaultdict(lambda: np.zeros(slots))
    for d in np.unique(offsets):
        sel = offsets == d
        np.add.at(diagonals[int(d)], t[sel], weights[sel])
    low, high = min(diagonals), max(diagonals)
    span = high - low + 1
    baby = 1 << max(0, math.ceil(math.log2(math.sqrt(span)))) if len(diagonals) > 2 else span
    babies = [public.rotate(x, low) if low else x]
    total = None
    for g in range(0, span, baby):
        inner = None
        for b in range(min(baby, span - g)):
            w = diagonals.get(low + g + b)
            if w is None:
                continue
            while len(babies) <= b:  # rot(x, low + b), one slot further each
                babies.append(public.rotate(babies[-1], 1))
            term = public.multiply_plain_unrescaled(babies[b], np.roll(w, g) if g else w)
            if term is not None:
                inner = term if inner is None else public.add(inner, term)
        if inner is not None:
            moved = public.rotate(inner, g) if g else inner
            total = moved if total is None else public.add(total, moved)
    return None if total is None else public.rescale(total, x.scale)


# --- the edits ----------------------------------------------------------------------------------------------


def _require_rotations(public: Any) -> None:
    if not public.rotates_any():
        raise EncmcError("this lattice key's rotation keys are too few for edits in time (it was made before "
                         "they existed)", "make a new key with 'encmc keygen --scheme lattice' and record again")


def _write(sources: list[PackedArchive], public: Any, plan: TimeMap, session: dict[str, Any],
           attrs: dict[str, Any], out: Path, force: bool, sign: Signer | None) -> dict[str, Any]:
    """Apply ``plan`` to every signal of ``sources`` (their blocks one after another) and write the result."""
    started = time.perf_counter()
    head = sources[0]
    blocks: dict[str, list[bytes]] = {}
    specs = []
    for name, spec in sorted(head.signals.items(), key=lambda item: item[1].index):
        inputs = [public.ciphertext_from_bytes(data) for src in sources for data in src.block_bytes(name)]
        result = apply_map(public, inputs, spec.block_steps, plan)
        # a step's output is a combination of at most a few input steps with weights of magnitude ≤ 1
        bound = max(src.signals[name].bound for src in sources) * _row_reach(plan)
        level = min(public.level(ct) for ct in result)  # blocks from parts of different levels: the lowest
        result = [public.at_level(ct, level) for ct in result]
        specs.append(dataclasses.replace(spec, bound=bound, levels=level))
        blocks[name] = [public.ciphertext_bytes(ct) for ct in result]
    written = write_packed_archive(out, public, {**session, "steps": plan.steps,
                                                 "duration": plan.steps * float(head.session["Ts"])},
                                   specs, extended_history(head, attrs), blocks, force=force, sign=sign)
    return {**written, "seconds": time.perf_counter() - started, "Ts": float(head.session["Ts"])}


def _row_reach(plan: TimeMap) -> float:
    """The largest Σ_s |M_ts| of an output step: how far the map can take a value beyond its bound (1 for the
    interpolation, a cut and a concatenation)."""
    sums = np.zeros(plan.steps)
    np.add.at(sums, plan.rows, np.abs(plan.weights))
    return max(1.0, float(np.max(sums)))


def _check(archive: PackedArchive, public: Any, what: str) -> None:
    check_key(archive, public)
    levels_left(archive, what)
    _require_rotations(public)


def retime_packed(archive: PackedArchive, factor: float, public: Any, out: Path,
                  force: bool = False, sign: Signer | None = None) -> dict[str, Any]:
    """The retiming by β = ``factor`` (memory/retime.py's schedule: linear interpolation), as often as the
    ciphertexts have levels."""
    if not (isinstance(factor, (int, float)) and math.isfinite(factor) and 0 < factor <= MAX_FACTOR):
        raise ParameterError(f"«factor» {factor!r} must be a positive number up to {MAX_FACTOR:g}",
                             "e.g. «factor» 2 (twice as slow) or 0.5 (twice as fast)")
    _check(archive, public, "retiming")
    steps = output_steps(archive.steps, factor)
    if archive.steps < 2 or steps < 2:
        raise ParameterError(f"a retiming by {factor:g} of {archive.steps} step(s) leaves {steps}: nothing of "
                             "the motion", "retime a longer archive, or choose a larger factor")
    k, lam = schedule(archive.steps, factor)
    j = np.arange(steps)
    plan = TimeMap(np.r_[j, j], np.r_[k, k + 1], np.r_[1.0 - lam, lam], steps)
    result = _write([archive], public, plan, new_timeline(archive.session),
                    {"operation": "retime", "factor": float(factor), "source_steps": archive.steps}, out, force,
                    sign)
    return {**result, "source": str(archive.path), "source_steps": archive.steps, "factor": float(factor)}


def cut_packed(archive: PackedArchive, first: int, last: int, public: Any, out: Path,
               force: bool = False, sign: Signer | None = None) -> dict[str, Any]:
    """Steps [first, last) (memory/splice.cut_steps's): nothing of the others stays, even encrypted."""
    _check(archive, public, "cutting")
    t = np.arange(last - first)
    plan = TimeMap(t, first + t, np.ones(len(t)), len(t))
    result = _write([archive], public, plan, new_timeline(archive.session),
                    {"operation": "cut", "start_step": first, "end_step": last, "source_steps": archive.steps},
                    out, force, sign)
    return {**result, "source": str(archive.path), "start_step": first, "end_step": last}


def concat_packed(parts: list[PackedArchive], public: Any, out: Path, force: bool = False,
                  sign: Signer | None = None) -> dict[str, Any]:
    """``parts`` one after another, of one key, one Ts, one robot and the same signals."""
    if len(parts) < 2:
        raise ParameterError("concat needs at least two archives", "give two or more archives")
    head = parts[0]
    for part in parts:
        _check(part, public, "concatenation")
    for other in parts[1:]:
        if float(other.session["Ts"]) != float(head.session["Ts"]):
            raise ArchiveError(f"{other.path} was sampled at Ts = {other.session['Ts']} s, {head.path} at "
                               f"{head.session['Ts']} s", "concatenate archives of one sampling period")
        for name, default in (("robot", "builtin"), ("joints", "yaw")):
            if str(other.session.get(name, default)) != str(head.session.get(name, default)):
                raise ArchiveError(f"{other.path} was recorded on another robot or joints than {head.path}",
                                   "concatenate archives of one robot")
        mine = {n: (s.unit, s.joint, s.index) for n, s in head.signals.items()}
        if {n: (s.unit, s.joint, s.index) for n, s in other.signals.items()} != mine:
            raise ArchiveError(f"{other.path} stores other signals than {head.path}",
                               "concatenate archives of one robot's recordings")
    rows, cols, offset, first_block = [], [], 0, 0
    for part in parts:
        t = np.arange(part.steps)
        rows.append(offset + t)
        cols.append(first_block * BLOCK_STEPS + t)  # each part from a block of its own
        offset += part.steps
        first_block += -(-part.steps // BLOCK_STEPS)
    plan = TimeMap(np.concatenate(rows), np.concatenate(cols), np.ones(offset), offset)
    pinned = [{"path": Path(p.path).name, "steps": p.steps, "scenario": p.session.get("scenario"),
               "content_digest": p.digest, "newest_entry_digest": p.version} for p in parts]
    return _write(parts, public, plan, new_timeline(head.session),
                  {"operation": "concat", "parts": json.dumps(pinned, sort_keys=True), "steps": offset}, out, force,
                  sign)


__all__ = ["TimeMap", "apply_map", "concat_packed", "cut_packed", "retime_packed"]
