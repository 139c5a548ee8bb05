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
    """A scenario parameter or option has the wrong type or is outside its valid range."""


class EncmcWarning(UserWarning):
    """Something the user should know that is not an error (the CLI prints it as one 'warning:' line)."""


class WeakKeyWarning(EncmcWarning):
    """A key below 2048 bits: breakable, for reproducing the paper only."""
