"""The one error type a user sees: what is wrong and what to do, printed as one line by the CLI."""

from __future__ import annotations


class EncmcError(Exception):
    """A failure caused by input, files or keys, never by a bug.

    ``what`` says what is wrong, ``fix`` what the user can do about it. The CLI prints both on one line and
    exits 1; library callers can catch the subclasses below.
    """

    def __init__(self, what: str, fix: str = "") -> None:
        self.what = what
        self.fix = fix
        super().__init__(f"{what}; {fix}" if fix else what)


class KeyFileError(EncmcError):
    """A key file is missing, malformed or inconsistent."""


class CiphertextError(EncmcError):
    """A ciphertext is out of range or outside the quadratic-residue subgroup."""


class PlaintextOverflowError(EncmcError):
    """A value, or a product of encoded values, would not fit in the plaintext space."""


class ArchiveError(EncmcError):
    """An archive is missing, corrupt, incomplete or of an unknown format."""


class ParameterError(EncmcError):
    """A usage error, so the command line exits with 2, as for Typer's own checks of an option: a scenario
    parameter or an option of the wrong type or outside its valid range, options that contradict each other,
    one that does not fit the archive named (a joint it lacks, another Ts), an output named like another
    format. What the files hold or the system does (a corrupt archive, a full disk) is a failure: exit 1."""

    exit_code = 2


class EncmcWarning(UserWarning):
    """Something the user should know that is not an error (the CLI prints it as one 'warning:' line)."""


class WeakKeyWarning(EncmcWarning):
    """A key below 2048 bits: breakable, for reproducing the paper only."""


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
        super().__init__(f"safe stop{where}: {detail}; zero current was commanded",
                         "the loop went unstable, or its inputs were altered (check the archive with 'encmc "
                         "inspect --verify'); nothing was stored under the requested name")

    def at(self, step: int) -> SafeStop:
        """The same stop, placed at ``step``."""
        return SafeStop(self.signal, self.detail, self.value, self.bound, step)

    def of(self, where: str) -> SafeStop:
        """The same stop, saying where it happened (an arm's joint, e.g. "follower pitch")."""
        return SafeStop(self.signal, f"{where}: {self.detail}", self.value, self.bound, self.step)

    def report(self) -> dict:
        return {"signal": self.signal, "step": self.step, "value": self.value, "bound": self.bound,
                "detail": self.detail, "current_commanded": 0.0}


class ControllerMiss(EncmcError):
    """No valid reply of a remote controller side for one period (late, lost, refused or malformed): the plant
    side commands zero current for that period (see :mod:`encmc_cli.loops.faults`)."""


class ControllerLost(EncmcError):
    """A remote controller side missed too many consecutive periods: the loop stopped (zero current in each)."""
