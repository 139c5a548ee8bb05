"""Cutting and concatenating stored motions: index operations on the ciphertext rows, no homomorphic operation.

``cut`` keeps the rows of steps [start, end) of an archive; ``concat`` appends archives of one public key,
one sampling period and identical signal declarations (units, gains, bounds, terms) one after another. Both
copy ciphertexts as they are, keyless; each adds an entry to the history (chained and optionally signed like
every edit), so ``inspect`` shows what was done. A concatenation records each part's content digest and its
newest history entry's digest: the parts' own histories stay with the parts, pinned by digest.
"""

from __future__ import annotations

import json
import math
import secrets
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

from encmc_cli import __version__
from encmc_cli.errors import EncmcError, ParameterError
from encmc_cli.memory.format import HistoryEntry, Rows, utc_now
from encmc_cli.memory.provenance import Signer
from encmc_cli.memory.reader import Archive
from encmc_cli.memory.writer import write_archive


def _history(archive: Archive) -> list[HistoryEntry]:
    return [HistoryEntry(attrs, archive.history_ciphertexts(i)) for i, attrs in enumerate(archive.history)]


def _rows(archive: Archive) -> Iterator[tuple[int, Rows]]:
    """The archive's packed rows block by block, checked against what was verified where it was (an unverified
    source's content digest is checked once its last block has been read: read it to the end)."""
    return archive.blocks(raw=True)


def new_timeline(session: dict[str, Any]) -> dict[str, Any]:
    """The session of an edit in time: a new ``recording_id`` (the old one's ground truth no longer matches step
    for step: loops.truth refuses it), no ``steps`` (the writer sets it)."""
    out = {key: value for key, value in session.items() if key != "steps"}
    out["recording_id"] = secrets.token_hex(16)
    return out


def cut_steps(archive: Archive, start: float, end: float | None) -> tuple[int, int]:
    """Steps [first, last) for the times [start, end) in seconds (end None: the archive's end)."""
    Ts, steps = float(archive.session["Ts"]), archive.steps
    duration = steps * Ts
    if not math.isfinite(start) or (end is not None and not math.isfinite(end)):
        raise ParameterError("«start» and «end» must be finite numbers of seconds", "e.g. «start» 2 «end» 6.5")
    stop = duration if end is None else end
    if not 0 <= start < stop <= duration + 1e-9:
        raise ParameterError(f"«start» {start:g} s and «end» {stop:g} s do not select a part of the archive's "
                             f"0 to {duration:g} s", "choose 0 <= start < end <= the archive's duration")
    # the steps k with start <= k Ts < end
    first, last = math.ceil(start / Ts - 1e-9), min(math.ceil(stop / Ts - 1e-9), steps)
    if last <= first:
        raise ParameterError(f"«start» {start:g} s and «end» {stop:g} s select no whole step of {Ts:g} s",
                             "widen the interval")
    return first, last


def cut_archive(archive: Archive, start: float, end: float | None, out: Path, force: bool = False,
                sign: Signer | None = None, on_block: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """The rows of steps [start / Ts, end / Ts) of ``archive`` into ``out`` (atomically; keyless, no ⊗)."""
    first, last = cut_steps(archive, start, end)
    keys = [key for key, _, _ in archive.streams]

    def blocks() -> Iterator[Rows]:
        for at, block in _rows(archive):
            n = len(block[keys[0]])
            lo, hi = max(first, at), min(last, at + n)
            if lo < hi:
                yield {key: block[key][lo - at : hi - at] for key in keys}
                if on_block:
                    on_block(hi - first, last - first)
            # read on to the end even past ``last``: an unverified source's digest is checked there

    history = _history(archive)
    history.append(HistoryEntry({"operation": "cut", "utc": utc_now(), "encmc": __version__, "start_step": first,
                                 "end_step": last, "source_steps": archive.steps}))
    session = new_timeline(archive.session)
    session["duration"] = (last - first) * float(archive.session["Ts"])
    result = write_archive(out, archive.public_key, session, list(archive.signals.values()), history, blocks(),
                           force=force, sign=sign)
    return {**result, "source": str(archive.path), "start_step": first, "end_step": last}


def check_joinable(parts: list[Archive]) -> None:
    """One line for the first part that cannot follow the first: another key, Ts or signal declaration."""
    head = parts[0]
    for other in parts[1:]:
        if other.public_key.fingerprint != head.public_key.fingerprint:
            raise EncmcError(f"{other.path} is encrypted under another public key than {head.path}",
                             "concatenate archives recorded with one key")
        if abs(float(other.session["Ts"]) - float(head.session["Ts"])) > 1e-12:
            raise EncmcError(f"{other.path} was sampled at Ts = {other.session['Ts']} s, {head.path} at "
                             f"{head.session['Ts']} s", "concatenate archives of one sampling period")
        for name, default in (("robot", "builtin"), ("joints", "yaw")):  # one arm's motion after another's
            if str(other.session.get(name, default)) != str(head.session.get(name, default)):
                raise EncmcError(f"{other.path} was recorded on the robot {other.session.get('robot', 'builtin')} "
                                 f"(joints {other.session.get('joints', 'yaw')}), {head.path} on "
                                 f"{head.session.get('robot', 'builtin')} (joints {head.session.get('joints', 'yaw')})",
                                 "concatenate archives of one robot")
        for name in ("gain_phi", "phi_magnitude_bits"):  # what replay's overflow checks rest on
            if other.session.get(name) != head.session.get(name):
                raise EncmcError(f"{other.path} declares {name} = {other.session.get(name)}, {head.path} "
                                 f"{head.session.get(name)}", "concatenate archives recorded with one controller")
        if other.signals != head.signals:
            name = next(n for n in head.signals if other.signals.get(n) != head.signals[n])
            raise EncmcError(f"{other.path} declares its signal {name} otherwise than {head.path} (unit, gain, "
                             "bound or terms)", "scale or retime both the same way first (the gains must match)")


def concat_archives(parts: list[Archive], out: Path, force: bool = False, sign: Signer | None = None,
                    on_block: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """``parts`` one after another into ``out`` (atomically; keyless, no ⊗)."""
    if len(parts) < 2:
        raise ParameterError("concat needs at least two archives", "give two or more archives")
    check_joinable(parts)
    head = parts[0]
    keys = [key for key, _, _ in head.streams]
    total = sum(p.steps for p in parts)

    def blocks() -> Iterator[Rows]:
        done = 0
        for part in parts:
            for _, block in _rows(part):
                yield {key: block[key] for key in keys}
                done += len(block[keys[0]])
                if on_block:
                    on_block(done, total)

    history = _history(head)
    # the parts' own histories stay with them, pinned by digest
    pinned = [{"path": Path(part.path).name, "steps": part.steps, "scenario": part.session.get("scenario"),
               "content_digest": part.content_digest, "newest_entry_digest": part.newest_entry_digest()}
              for part in parts]
    history.append(HistoryEntry({"operation": "concat", "utc": utc_now(), "encmc": __version__,
                                 "parts": json.dumps(pinned, sort_keys=True), "steps": total}))
    session = new_timeline(head.session)  # the scenario is the first part's; each part's is in the entry
    session["duration"] = total * float(head.session["Ts"])
    result = write_archive(out, head.public_key, session, list(head.signals.values()), history, blocks(),
                           force=force, sign=sign)
    return {**result, "sources": [str(p.path) for p in parts], "parts": pinned}


