"""The archive format's rules that depend on its version, as data (archives/README.md, "Validation"): what each
version of a signal's group must hold, and must not. The reader (:mod:`encmc_cli.memory.reader`) applies them in
this order, after the rules every version shares; a new format version adds rows here, not branches there."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import h5py

__all__ = ["SignalRule", "SIGNAL_RULES", "SIGNAL_ATTRIBUTES_SINCE", "broken_signal_rule"]

#: Attributes of a signal's group that a version introduced, and the version (terms: retiming's two terms;
#: joint: arms of several joints).
SIGNAL_ATTRIBUTES_SINCE = {"terms": 3, "joint": 4}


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
