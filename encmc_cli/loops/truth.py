"""The simulation's ground truth of a saving run, kept apart from the archive, for a replay to be judged by.

An archive holds Enc(θ_l) and Enc(τ̂e_l) only: the leader's measured angle and its observer's estimate of the
operator's torque. What a motion-copying replay must reproduce in contact is the force the follower exerted on
its environment while saving, and that true torque exists only in the simulation. ``record --truth FILE.npz``
writes it (with the true angles and torques of both arms) to a plaintext file of the plant side's, mode 0600,
never into the archive; ``replay --truth FILE.npz`` compares the follower's true contact torque against α_y
times it. A truth file is plaintext of the motion: keep it with the secret key, not with the archive.
"""

from __future__ import annotations

import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from encmc_cli.errors import EncmcError, ParameterError
from encmc_cli.infra.atomic import atomic_output
from encmc_cli.loops.trace import Trace

#: The true signals of a saving run a truth file holds (SI units; see loops.trace.UNITS).
TRUTH_SIGNALS = ("t", "theta_l", "theta_f", "tau_l", "tau_f")
FORMAT = "encmc-truth"
VERSION = 1


def check_truth_path(path: Path) -> None:
    """Refuse, before any work, a truth file name that is not .npz."""
    if Path(path).suffix.lower() != ".npz":
        raise ParameterError(f"cannot write the ground truth to '{Path(path).name}'", "name the truth file .npz")


def truth_column(name: str, joint: str, joints: int) -> str:
    """A truth file's column of ``joint``: the signal's name for an arm of one joint, "<name>.<joint>" else (as
    the archive names its signals)."""
    return name if joints == 1 or name == "t" else f"{name}.{joint}"


def write_truth(path: Path, traces: Trace | dict[str, Trace], fingerprint: str, recording_id: str,
                force: bool = False) -> None:
    """The saving run's true signals to ``path`` (.npz, mode 0600), tied to its archive by the session's random
    ``recording_id`` (which every edit of the archive keeps), and to the key's fingerprint and Ts; ``traces``: the
    run's trace, or every joint's by name (an arm of several joints: a column per signal and joint)."""
    check_truth_path(path)
    traces = traces if isinstance(traces, dict) else {"yaw": traces}
    columns = {truth_column(name, joint, len(traces)): np.asarray(trace[name], dtype=float)
               for joint, trace in traces.items() for name in TRUTH_SIGNALS}
    trace = next(iter(traces.values()))
    meta = {"format": FORMAT, "version": VERSION, "fingerprint": fingerprint, "Ts": trace.scenario.Ts,
            "scenario": trace.scenario.name, "recording_id": recording_id, "joints": ",".join(traces)}
    with atomic_output(path, force=force, mode=0o600) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **columns, meta=np.array([f"{k}={v}" for k, v in meta.items()]))


def read_truth(path: Path, fingerprint: str, Ts: float, steps: int, recording_id: str | None,
               joints: tuple[str, ...] = ("yaw",)) -> dict[str, np.ndarray]:
    """The true signals of ``path``, refused with one line unless it is the truth file of the recording
    ``recording_id`` (the archive's; None for archives older than the id, which are matched by key, Ts and
    steps only), of the same key, Ts, number of steps and joints; columns named as :func:`truth_column`."""
    path = Path(path)

    def refuse(what: str, fix: str = "give the file 'encmc record --truth' wrote for this archive") -> EncmcError:
        return EncmcError(f"truth file {path}: {what}", fix)

    try:
        loaded = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise refuse("does not exist") from None
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise refuse(f"is not a readable .npz ({type(exc).__name__})") from None
    if not isinstance(loaded, np.lib.npyio.NpzFile):  # a bare .npy array under an .npz name
        raise refuse("is a single NumPy array, not an .npz archive of columns")
    try:
        with loaded as data:
            arrays = {name: data[name] for name in data.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise refuse(f"is not a readable .npz ({type(exc).__name__})") from None
    try:
        meta: dict[str, Any] = dict(str(item).split("=", 1) for item in arrays.get("meta", np.array([])))
    except ValueError:
        raise refuse("has a malformed 'meta' entry") from None
    if meta.get("format") != FORMAT or meta.get("version") != str(VERSION):
        raise refuse("is not an encmc truth file (version 1)")
    if meta.get("fingerprint") != fingerprint:
        raise refuse("belongs to another key than the archive's")
    if recording_id is not None and meta.get("recording_id") != recording_id:
        raise refuse("is the truth of another recording than the archive's (its recording_id differs)")
    try:
        recorded_Ts = float(meta.get("Ts", "nan"))
    except ValueError:
        recorded_Ts = float("nan")
    if not abs(recorded_Ts - Ts) <= 1e-12:
        raise refuse(f"was sampled at Ts = {meta.get('Ts')} s, the archive at {Ts:g} s")
    if meta.get("joints", "yaw") != ",".join(joints):
        raise refuse(f"holds the joints {meta.get('joints', 'yaw')}, the archive {','.join(joints)}")
    out = {}
    for name in {truth_column(name, joint, len(joints)) for joint in joints for name in TRUTH_SIGNALS}:
        column = arrays.get(name)
        if column is None or column.dtype.kind != "f" or column.shape != (steps,):
            raise refuse(f"column '{name}' is missing or does not have the archive's {steps} steps",
                         "the archive was edited in time, or the file is another recording's")
        if not np.all(np.isfinite(column)):
            raise refuse(f"column '{name}' holds a value that is not finite")
        out[name] = column
    return out
