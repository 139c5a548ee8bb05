"""The archive format's structure rules as data (archives/README.md, "Validation"): the attributes each group
must have, what a signal's attributes must be, what each format version of a signal's group must hold and must
not, and what an archive holds beyond what encmc writes. The reader (:mod:`encmc_cli.memory.reader`) applies them
in the specified order; a new format version adds rows here, not branches there."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import h5py
import numpy as np

from encmc_cli.memory.format import SignalSpec, plain

__all__ = ["REQUIRED", "SIGNAL_VALUES", "SignalRule", "SIGNAL_RULES", "SIGNAL_ATTRIBUTES_SINCE", "REQUIRED_SIGNAL",
           "HISTORY_NUMBERS", "HISTORY_DATASETS", "MAX_HISTORY_ROWS", "broken_signal_rule", "broken_history_entry",
           "invalid_signal_values", "storage_problem", "unknown_content"]

#: The attributes every archive's root, /key and /session must have (any version).
REQUIRED = {"/": ("format", "format_version", "created_by", "complete", "content_digest"),
            "/key": ("scheme", "group", "bits", "p", "q", "g", "h", "exponent_bits", "fingerprint"),
            "/session": ("Ts", "steps", "scenario")}

#: Attributes of a signal's group that a version introduced, and the version (terms: retiming's two terms;
#: joint: arms of several joints).
SIGNAL_ATTRIBUTES_SINCE = {"terms": 3, "joint": 4}

#: The attributes a signal's group has in every version.
REQUIRED_SIGNAL = tuple(f for f in SignalSpec.__dataclass_fields__ if f not in SIGNAL_ATTRIBUTES_SINCE)


def _positive(value: Any) -> bool:
    return math.isfinite(value) and value > 0


#: What each of a signal's attributes must be, given the signal's name in the file (every version; the attributes
#: that a version introduced have their defaults before it: one term, joint "yaw").
SIGNAL_VALUES: dict[str, Callable[[SignalSpec, str], bool]] = {
    "name": lambda spec, name: spec.name == name,
    "index": lambda spec, _: type(spec.index) is int,  # not a bool: True would pass for 1
    "gain": lambda spec, _: _positive(spec.gain),
    "bound": lambda spec, _: _positive(spec.bound),
    "terms": lambda spec, _: type(spec.terms) is int and spec.terms in (1, 2),
    "joint": lambda spec, _: isinstance(spec.joint, str) and spec.joint != "",
}


def invalid_signal_values(spec: SignalSpec, name: str) -> list[str]:
    """The attributes of signal ``name`` that :data:`SIGNAL_VALUES` refuses (of another type than their rule
    compares: refused too)."""
    broken = []
    for attr, holds in SIGNAL_VALUES.items():
        try:
            ok = holds(spec, name)
        except TypeError:
            ok = False
        if not ok:
            broken.append(attr)
    return broken


@dataclass(frozen=True)
class SignalRule:
    """A rule on a signal's group, for format versions ``since`` to ``until`` (inclusive; None: no end): ``holds``
    says whether the group keeps it; ``message`` says what is wrong when it does not ({name}: the signal,
    {version}: the file's format version)."""

    since: int
    until: int | None
    holds: Callable[[h5py.Group], bool]
    message: str

    def applies(self, version: Any) -> bool:
        return isinstance(version, int) and version >= self.since and (self.until is None or version <= self.until)


SIGNAL_RULES = (
    # from the version that introduced it, each of these attributes is required
    *(SignalRule(since, None, lambda group, attr=attr: attr in group.attrs,
                 f"attribute '{attr}' of /signals/{{name}} is missing")
      for attr, since in SIGNAL_ATTRIBUTES_SINCE.items()),
    # and before it, a joint is not named, nor is a second term stored
    SignalRule(1, SIGNAL_ATTRIBUTES_SINCE["joint"] - 1, lambda group: "joint" not in group.attrs,
               "/signals/{name} names a joint, which format version {version} does not have"),
    SignalRule(1, SIGNAL_ATTRIBUTES_SINCE["terms"] - 1,
               lambda group: "terms" not in group.attrs and "ciphertext_1" not in group,
               "/signals/{name} holds a second term, which format version {version} does not have"),
)


def broken_signal_rule(group: h5py.Group, name: str, version: Any) -> str | None:
    """The message of the first version rule the signal ``name``'s ``group`` breaks, or None."""
    for rule in SIGNAL_RULES:
        if rule.applies(version) and not rule.holds(group):
            return rule.message.format(name=name, version=version)
    return None


#: The positive numbers each kind of history entry must hold (archives/README.md, "Operation-specific history
#: attributes"): what replay decodes a scaling's Enc(α) with, and what a retiming was made with.
HISTORY_NUMBERS = {"scale": ("gain_alpha", "alpha_bound"), "retime": ("factor", "gain_weight")}
#: The datasets each kind of history entry must hold for every stored signal S: a scaling's Enc(α_S).
HISTORY_DATASETS = {"scale": ("alpha_{signal}",)}
#: The most rows a history entry's dataset may hold (a scaling's Enc(α) is one; the format has no bigger one).
MAX_HISTORY_ROWS = 64


def broken_history_entry(name: str, entry: h5py.Group, signals: list[str], w: int) -> str | None:
    """What history entry ``name`` lacks that a reader will use (the numbers and datasets of its operation, see
    :data:`HISTORY_NUMBERS`, :data:`HISTORY_DATASETS`; ``w``: the archive's row width), or None. Checked when the
    archive is opened, so that a forged entry stops a replay before its loop, not after it."""
    operation = plain(entry.attrs.get("operation"))
    if not isinstance(operation, str):
        return f"/history/{name} has no operation"
    for attr in HISTORY_NUMBERS.get(operation, ()):
        value = plain(entry.attrs.get(attr))
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not _positive(value):
            return f"attribute '{attr}' of /history/{name} ({operation}) is missing or not a positive number"
    for pattern in HISTORY_DATASETS.get(operation, ()):
        for signal in signals:
            dataset = pattern.format(signal=signal)
            ds = entry.get(dataset)
            if not isinstance(ds, h5py.Dataset) or ds.dtype != np.uint8 or ds.shape != (1, 2, w):
                return f"/history/{name} ({operation}) has no ciphertext row {dataset}"
    return None


def storage_problem(ds: h5py.Dataset, file_size: int) -> str | None:
    """Why reading all of ``ds`` could hang a reader or exhaust its memory, or None; checked before a byte of it is
    read: data kept outside the file (a virtual dataset's sources; external storage, which may be a FIFO or
    /dev/zero), storage that does not hold what the shape declares (unallocated chunks, which a read fills with
    zeros for as long as the shape says), or more data than the file has bytes."""
    if ds.is_virtual:
        return "is a virtual dataset (its data is in other files)"
    if ds.external:
        return "keeps its data outside the file (external storage)"
    if ds.nbytes > file_size:
        return f"declares {ds.nbytes:,} bytes of data, more than the file's {file_size:,}"
    if ds.id.get_storage_size() < ds.nbytes:
        return "declares more data than it stores (unallocated chunks)"
    return None


def unknown_content(f: h5py.File, signals: dict[str, SignalSpec]) -> list[str]:
    """What the archive ``f`` (its ``signals`` as read) holds that encmc does not write, so that an edit (which
    writes a new archive from what it knows) would drop it: extra groups, datasets and attributes, by path.
    Session and history attributes and history datasets are copied whole, so any of those is known."""
    found: list[str] = []

    def attrs(obj: h5py.HLObject, where: str, known: set[str]) -> None:
        found.extend(f"attribute '{name}' of {where}" for name in obj.attrs if name not in known)

    def members(group: h5py.Group, where: str, known: set[str]) -> None:
        found.extend(f"{where.rstrip('/')}/{name}" for name in group if name not in known)

    attrs(f, "/", set(REQUIRED["/"]))
    members(f, "/", {"key", "session", "signals", "history"})
    attrs(f["key"], "/key", set(REQUIRED["/key"]))
    members(f["key"], "/key", set())
    members(f["session"], "/session", set())
    for name in f["signals"]:
        group = f["signals"][name]
        attrs(group, f"/signals/{name}", {*REQUIRED_SIGNAL, *SIGNAL_ATTRIBUTES_SINCE})
        datasets = {"ciphertext", "ciphertext_1"} if name in signals and signals[name].terms == 2 else {"ciphertext"}
        members(group, f"/signals/{name}", datasets)
        for dataset in sorted(datasets):
            if isinstance(group.get(dataset), h5py.Dataset):
                attrs(group[dataset], f"/signals/{name}/{dataset}", set())
    entries = sorted(f["history"])
    for n, name in enumerate(entries):
        where = f"/history/{name}"
        if name != f"{n:04d}":  # an edit numbers its entries afresh
            found.append(f"{where} (entries are named 0000, 0001, ...)")
        for member in f["history"][name]:
            obj = f["history"][name][member]
            if isinstance(obj, h5py.Dataset):
                attrs(obj, f"{where}/{member}", set())
            else:
                found.append(f"{where}/{member}")
    return found
