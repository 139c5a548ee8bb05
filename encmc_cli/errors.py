"""The one error type a user sees: what is wrong and what to do, printed as one line by the CLI.

An error carries data, not a rendering: a parameter it names is written «name» in its text (the API's keyword,
e.g. «max_misses»; «set:NAME» for a scenario parameter given by name). ``what`` and ``fix`` read it as the API
caller wrote it (``max_misses``, ``overrides["NAME"]``); the command line renders the same error with its flags
(``--max-misses``, ``--set NAME``) and its exit code (:mod:`encmc_cli.cli.render`).
"""

from __future__ import annotations

import re
from collections.abc import Callable

#: A parameter named in an error's text: «name», or «set:NAME» for a scenario parameter.
_NAMED = re.compile(r"«([A-Za-z_][\w.:-]*)»")


def api_name(name: str) -> str:
    """How the Python API names parameter ``name`` in a message: its keyword, or ``overrides["NAME"]``."""
    kind, _, rest = name.partition(":")
    return f'overrides["{rest}"]' if kind == "set" and rest else name


def rendered(text: str, name_of: Callable[[str], str]) -> str:
    """``text`` with each «parameter» written by ``name_of``."""
    return _NAMED.sub(lambda m: name_of(m.group(1)), text)


class EncmcError(Exception):
    """A failure caused by input, files or keys, never by a bug.

    ``what`` says what is wrong, ``fix`` what the user can do about it (with the parameters they name as the API
    calls them); :meth:`render` gives both with other names for the parameters (the CLI's flags). The CLI
    prints them on one line and exits 1 (2 for a :class:`ParameterError`); library callers can catch the
    subclasses below.
    """

    def __init__(self, what: str, fix: str = "") -> None:
        self.template = (what, fix)  # as written, parameters marked «name»
        self.what = rendered(what, api_name)
        self.fix = rendered(fix, api_name)
        super().__init__(f"{self.what}; {self.fix}" if self.fix else self.what)

    @property
    def marked(self) -> str:
        """The message as written, "what; fix" with its parameters still «marked»: what a service sends, so that
        the client names them as its caller does (an API keyword, a command-line flag)."""
        what, fix = self.template
        return f"{what}; {fix}" if fix else what

    @property
    def parameters(self) -> list[str]:
        """The parameters the error names, in order (e.g. ["max_misses"], ["set:duration"])."""
        return _NAMED.findall(" ".join(self.template))

    def render(self, name_of: Callable[[str], str]) -> tuple[str, str]:
        """(what, fix) with each parameter named by ``name_of`` (the CLI: its flag)."""
        return rendered(self.template[0], name_of), rendered(self.template[1], name_of)

    def replace_text(self, old: str, new: str) -> None:
        """Write ``new`` for ``old`` in the message (e.g. a temporary copy's path for the address the user gave)."""
        self.template = (self.template[0].replace(old, new), self.template[1].replace(old, new))
        self.what, self.fix = self.what.replace(old, new), self.fix.replace(old, new)
        self.args = (f"{self.what}; {self.fix}" if self.fix else self.what,)


class KeyFileError(EncmcError):
    """A key file is missing, malformed or inconsistent."""


class CiphertextError(EncmcError):
    """A ciphertext is out of range or outside the quadratic-residue subgroup."""


class PlaintextOverflowError(EncmcError):
    """A value, or a product of encoded values, would not fit in the plaintext space."""


class ArchiveError(EncmcError):
    """An archive is missing, corrupt, incomplete or of an unknown format."""


class ParameterError(EncmcError, ValueError):
    """A usage error (a value the caller chose is wrong: a ValueError too): a scenario parameter or an option of
    the wrong type or outside its valid range, options that contradict each other, one that does not fit the
    archive named (a joint it lacks, another Ts), an output named like another format. The command line exits
    with 2 for it, as for Typer's own checks of an option; what the files hold or the system does (a corrupt
    archive, a full disk) is a failure: exit 1."""


class EncmcWarning(UserWarning):
    """Something the user should know that is not an error (the CLI prints it as one 'warning:' line, with the
    parameters it names «marked» as flags, as an error's)."""

    def __init__(self, text: str = "") -> None:
        self.template = text  # as written, parameters marked «name»
        super().__init__(rendered(text, api_name))

    def render(self, name_of: Callable[[str], str]) -> str:
        """The text with each parameter named by ``name_of`` (the CLI: its flag)."""
        return rendered(self.template, name_of)


class WeakKeyWarning(EncmcWarning):
    """A key below 2048 bits: breakable, for reproducing the paper only."""


#: What to do after a safe stop, by its cause (SafeStop.cause).
_FIXES = {
    "controller": "the controller side did not follow the protocol (or an old reply was replayed to this plant "
                  "side): check the controller's host before running again; nothing was stored under the "
                  "requested name",
    "signal": "the loop went unstable, or its inputs were altered (check the archive with 'encmc inspect "
              "--verify'); nothing was stored under the requested name",
}


class SafeStop(PlaintextOverflowError):
    """The plant side refused a value before using it and commanded zero current; the loop stopped there.

    Raised for a signal outside its declared bound (measured, or decoded from the controller side's products)
    and for products that are not valid ciphertexts or decode beyond the headroom. ``signal`` names what was
    refused, ``step`` the sampling period (set by the loop), ``value`` and ``bound`` the numbers where there are
    some; :meth:`report` gives them as JSON-able data.
    """

    def __init__(self, signal: str, detail: str, value: float | None = None, bound: float | None = None,
                 step: int | None = None) -> None:
        self.signal, self.detail, self.value, self.bound, self.step = signal, detail, value, bound, step
        where = f" at step {step}" if step is not None else ""
        super().__init__(f"safe stop{where}: {detail}; zero current was commanded", _FIXES[self.cause])

    @property
    def cause(self) -> str:
        """"controller": the controller side's reply was refused (signal "products"); "signal": anything else, a
        measured or decoded value beyond its declared bound or a ξ that cannot be decoded (signal "xi": the loop
        itself, or what the archive holds)."""
        return "controller" if self.signal == "products" else "signal"

    def at(self, step: int) -> SafeStop:
        """The same stop, placed at ``step``."""
        return SafeStop(self.signal, self.detail, self.value, self.bound, step)

    def of(self, where: str) -> SafeStop:
        """The same stop, saying where it happened (an arm's joint, e.g. "follower pitch")."""
        return SafeStop(self.signal, f"{where}: {self.detail}", self.value, self.bound, self.step)

    def report(self) -> dict:
        return {"cause": self.cause, "signal": self.signal, "step": self.step, "value": self.value,
                "bound": self.bound, "detail": self.detail, "current_commanded": 0.0}


class ControllerMiss(EncmcError):
    """No valid reply of a remote controller side for one period (late, lost, refused or malformed): the plant
    side commands zero current for that period (see :mod:`encmc_cli.loops.faults`)."""


class ControllerLost(EncmcError):
    """A remote controller side missed too many consecutive periods: the loop stopped (zero current in each)."""
