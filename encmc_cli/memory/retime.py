"""Temporal scaling of a stored motion without decryption and without FHE (beyond the paper's Remark 1).

The paper's Remark 1 says that temporal scaling "involves addition and multiplication, so a fully homomorphic
encryption scheme is required". For linear interpolation it is not so.

**The edit.** Retiming by β (β = 2 plays the motion twice as slowly) gives output step j the source time
u_j = j / β, between source steps k_j = min(floor(u_j), N - 2) and k_j + 1, with weight λ_j = u_j - k_j in
[0, 1]. The interpolated value is

    x'_j = (1 - λ_j) x_{k_j} + λ_j x_{k_j + 1},

a sum of two products. The memory stores, for each output step and each signal, the two ciphertexts

    A_j = Enc(x_{k_j}) ⊗ Enc(1 - λ_j),    B_j = Enc(x_{k_j + 1}) ⊗ Enc(λ_j),

made with the archive's public key only (Enc of the weights, fresh randomness for every row, as ``scale`` does
with Enc(α)). Which rows feed step j is public index arithmetic; β and the weights are public (the result's
length reveals β anyway), and nothing is decrypted.

**Why Dec+ sums the pair.** In replay the follower's controller side multiplies both terms by the same Enc(Φ)
column: it computes Enc(Φ_ic) ⊗ A_j and Enc(Φ_ic) ⊗ B_j as two products of row i. Dec+ on the plant side
decodes every product of a row with its own gain and adds them (eq. (10)); the pair contributes

    Φ_ic ((1 - λ_j) x_{k_j} + λ_j x_{k_j + 1}) = Φ_ic x'_j,

exactly the product the controller would have made with an archive that held x'_j. No addition of ciphertexts
is needed: the one addition is the plant side's, after decryption, where it already happens. ``export`` sums the
two decrypted terms the same way.

**Gains and error.** The weights are encoded with γ_λ (``--gain``, default 10^6): each term's plaintext is
round(γ x) round(γ_λ w) up to the encoding's nearest-element shift (a few units), so the stored gain becomes
γ γ_λ and each term's magnitude bound grows by log2(γ_λ + 257) bits; the overflow guard checks that, with
Enc(Φ)'s bits on top, a term still fits the plaintext space (both terms are separate products, so their sum
is never formed inside the group). The decoded x'_j differs from the interpolation of the decoded source by
|x_k| |δw_0| + |x_{k+1}| |δw_1|, where |δw| <= 16.5/γ_λ is a weight's rounding plus its nearest-element shift,
plus a few units of 1/(γ γ_λ) from the product's own encoding (tests/memory/test_retime.py checks this bound).
It cannot shrink to the last few units: a weight is exact only if round(γ_λ w) is itself in the group, and a
weight of 0 (every other row at β = 2) never is, since 0 is not in the group (its nearest element is 1).

A retimed signal has two terms (archive format 3, archives/README.md). Retiming it again would need four and is
refused; ``scale`` multiplies both terms by Enc(α), ``cut`` and ``concat`` move both.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from encmc_cli import __version__
from encmc_cli.config import default
from encmc_cli.crypto.encoding import encode
from encmc_cli.crypto.fast.pool import Encryptor
from encmc_cli.errors import EncmcError, ParameterError
from encmc_cli.memory.edits import multiplied_specs
from encmc_cli.memory.format import HistoryEntry, Rows, SignalSpec, chunk_size, term_key, utc_now, width
from encmc_cli.memory.provenance import Signer
from encmc_cli.memory.reader import Archive
from encmc_cli.memory.splice import new_timeline
from encmc_cli.memory.writer import write_archive

#: γ_λ, the weights' quantization gain (the paper's γ for every other quantity).
DEFAULT_GAIN_WEIGHT = default("retime.gain_weight")
#: Largest β accepted: longer outputs than this many times the source are more likely a typo than a wish.
MAX_FACTOR = 1000.0
#: Smallest γ_λ accepted: the interpolation errs by up to 16.5/γ_λ of the values (1.6 % at 10^3).
MIN_GAIN_WEIGHT = 1e3


def output_steps(steps: int, factor: float) -> int:
    """M = floor((N - 1) β) + 1: the output steps of a retiming by β of N source steps."""
    return int(math.floor((steps - 1) * factor + 1e-9)) + 1


def schedule(steps: int, factor: float, first: int = 0, last: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(k_j, λ_j) for the output steps j in [first, last) (default: all) of a retiming by β = ``factor`` of
    ``steps`` source steps: output time j Ts shows source time j Ts / β, between steps k_j and k_j + 1 with
    weight λ_j on the later one."""
    if steps < 2:
        raise EncmcError(f"an archive of {steps} step(s) has nothing to interpolate", "retime a longer archive")
    u = np.arange(first, output_steps(steps, factor) if last is None else last) / factor
    k = np.minimum(np.floor(u + 1e-12).astype(np.int64), steps - 2)
    return k, np.clip(u - k, 0.0, 1.0)


def retime_plan(archive: Archive, factor: float, gain: float) -> dict[str, Any]:
    """Check β and γ_λ against the archive and the plaintext space; the new signal specs, before any work."""
    if not (math.isfinite(factor) and 0 < factor <= MAX_FACTOR):
        raise ParameterError(f"«factor» {factor!r} must be a positive number up to {MAX_FACTOR:g}",
                             "e.g. «factor» 2 (twice as slow) or 0.5 (twice as fast)")
    if not (math.isfinite(gain) and gain >= MIN_GAIN_WEIGHT):
        raise ParameterError(f"«gain» {gain!r} must be a finite number of at least {MIN_GAIN_WEIGHT:g} (the "
                             "interpolation errs by up to 16.5/γ_λ of the values)", "e.g. «gain» 1e6")
    if any(spec.terms != 1 for spec in archive.signals.values()):
        raise EncmcError(f"{archive.path} is already retimed (each step holds two terms)",
                         "retime the archive it was made from, with the product of the two factors")
    if archive.steps < 2:
        raise EncmcError(f"{archive.path} has {archive.steps} step(s): nothing to interpolate",
                         "retime a longer archive")
    if output_steps(archive.steps, factor) < 2:
        raise ParameterError(f"«factor» {factor:g} leaves {output_steps(archive.steps, factor)} step of "
                             f"{archive.steps}: nothing of the motion", "choose a larger factor")
    # the weights lie in [0, 1]: the bound stays, each term gains the weight's bits, and there are two terms
    specs, added = multiplied_specs(archive, "retiming", "weight", gain, 1.0, "lower «gain»", terms=2)
    return {"specs": specs, "steps": output_steps(archive.steps, factor), "added_bits": added}


class _Window:
    """Source rows from ``base`` on, read block by block from a verified stream as the output needs them (the
    indices k_j only grow), so memory stays bounded by a few blocks whatever the archive's length."""

    def __init__(self, blocks: Iterator[tuple[int, Rows]], names: list[str]) -> None:
        self.blocks, self.names = blocks, names
        self.base = 0
        self.rows: dict[str, np.ndarray] = {}

    def cover(self, lo: int, hi: int) -> None:
        """Hold at least source rows lo..hi (inclusive); drop those below lo."""
        while not self.rows or self.base + len(self.rows[self.names[0]]) <= hi:
            start, block = next(self.blocks)
            if not self.rows or self.base + len(self.rows[self.names[0]]) <= lo:  # nothing kept is needed
                self.base, self.rows = start, {n: block[n] for n in self.names}
            else:
                self.rows = {n: np.concatenate([self.rows[n], block[n]]) for n in self.names}
        if lo > self.base:
            self.rows = {n: r[lo - self.base:] for n, r in self.rows.items()}
            self.base = lo


def retime_archive(archive: Archive, factor: float, out: Path, gain: float = DEFAULT_GAIN_WEIGHT,
                   force: bool = False, sign: Signer | None = None,
                   on_block: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Write the retiming by β = ``factor`` of ``archive`` to ``out`` (atomically, in blocks; keyless)."""
    plan = retime_plan(archive, factor, gain)
    pk = archive.public_key
    field, w = pk.group.field, width(pk)
    names = list(archive.signals)
    total = plan["steps"]
    # output rows per block: a block spans about chunk_size() source rows whatever β (few for β << 1), so the
    # window of source rows and the schedule stay bounded
    chunk = chunk_size()
    per_block = max(1, min(chunk, int(chunk * factor)))

    def blocks() -> Iterator[Rows]:
        source = archive.blocks(raw=True)
        window = _Window(source, names)
        # fixed-base tables for the public key: the weights' encryptions are most of the work
        encryptor = Encryptor(pk)
        for j0 in range(0, total, per_block):
            kj, lj = schedule(archive.steps, factor, j0, min(j0 + per_block, total))
            window.cover(int(kj[0]), int(kj[-1]) + 1)
            # Enc(1 - λ_j) and Enc(λ_j), fresh for every row: the public key's work, as scale's Enc(α)
            c1, c2, _ = encryptor.encrypt_elements(encode(np.concatenate([1.0 - lj, lj]), gain, pk.group))
            w_mont = field.to_mont(np.stack([c1, c2], axis=1).reshape(-1, field.n))
            n = len(kj)
            out_block: Rows = {}
            for name in names:
                src = field.from_rows(window.rows[name].reshape(-1, w))  # components in row order: c1, c2, ...
                for term, offset, weight in ((0, 0, 0), (1, 1, n)):
                    rows_index = (kj - window.base + offset)[:, None] * 2 + np.array([0, 1])
                    weight_index = (np.arange(n) + weight)[:, None] * 2 + np.array([0, 1])
                    product = field.mul(src, w_mont, np.ascontiguousarray(rows_index.ravel(), np.int64),
                                        np.ascontiguousarray(weight_index.ravel(), np.int64))
                    out_block[term_key(name, term)] = field.rows(product, w).reshape(n, 2, w)
            if on_block:
                on_block(j0 + n, total)
            yield out_block
        for _ in source:  # an unverified source's content digest is checked once its last block is read
            pass

    history = [HistoryEntry(attrs, archive.history_ciphertexts(i)) for i, attrs in enumerate(archive.history)]
    entry: dict[str, Any] = {"operation": "retime", "utc": utc_now(), "encmc": __version__, "factor": float(factor),
                             "gain_weight": float(gain), "source_steps": archive.steps, "steps": total}
    for name, spec in plan["specs"].items():
        entry[f"gain_after_{name}"] = spec.gain
        entry[f"magnitude_bits_after_{name}"] = spec.magnitude_bits
    history.append(HistoryEntry(entry))
    session = new_timeline(archive.session)
    session["duration"] = total * float(archive.session["Ts"])
    specs: list[SignalSpec] = list(plan["specs"].values())
    result = write_archive(out, pk, session, specs, history, blocks(), force=force, sign=sign)
    return {**result, "source": str(archive.path), "factor": float(factor), "gain_weight": float(gain),
            "source_steps": archive.steps}
