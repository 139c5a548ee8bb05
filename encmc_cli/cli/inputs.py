"""What the command line reads besides its options: passphrases, secret keys and ``--set`` changes."""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Optional

import typer

from encmc_cli.errors import EncmcError, ParameterError
from encmc_cli.infra.safefiles import read_checked

PASSPHRASE_ENV = "ENCMC_PASSPHRASE_FILE"
PASSPHRASE_HELP = f"File holding the key's passphrase [default: ${PASSPHRASE_ENV}, else a prompt]."
SIGN_HELP = "Sign this edit with an Ed25519 key from 'encmc signkey' (PREFIX.sign)."
SPARSE_HELP = "Skip Φ's zero entries (faster; reveals Φ's zero pattern to the controller side)."
SET_HELP = "Change a scenario parameter, e.g. arm.J=4.5e-5 (see 'encmc scenarios'; repeatable)."
RobotOption = typer.Option(None, "--robot", help="The arms: builtin, a MuJoCo model (name or .xml) or an installed "
                           "driver (see 'encmc robots') [default: the scenario's].")
RobotOptionsOption = typer.Option([], "--robot-option", metavar="KEY=VALUE", help="An option for the driver "
                                  "--robot names (repeatable).")

RandomnessOption = typer.Option(None, "--randomness", metavar="FILE", help="Encryption randomness made ahead "
                                "('encmc randomness'; mode 0600): used first, each triple once, zeroed as it is "
                                "taken.")

KeyOption = typer.Option(..., "--key", help="Secret key PREFIX.key (the plant side's).")
PassphraseOption = typer.Option(None, "--passphrase-file", help=PASSPHRASE_HELP)
JsonOption = typer.Option(False, "--json", help="Print the result as JSON on stdout.")
TrustOption = typer.Option([], "--trust", help="Require the archive to be signed by this PREFIX.sign.pub "
                           "(repeatable); checked before any work.")
PinOption = typer.Option(None, "--pin", metavar="VERSION", help="Require this version of the archive (the digest "
                         "'encmc inspect' prints): another version or archive, signed or not, is refused.")


MemoryKeyOption = typer.Option(None, "--memory-key", help="The memory service's public transport key SERVICE.zpub "
                               "(for encmc://HOST:PORT/NAME addresses).")
ClientIdentityOption = typer.Option(None, "--identity", help="This client's transport key pair NAME.zkey (from "
                                    "'encmc keygen --transport') [default: a pair for this run only, which only "
                                    "services without --allow admit].")
ARCHIVE_HELP = " A file, or encmc://HOST:PORT/NAME on a memory service."


def archive(text: str) -> Path | str:
    """An archive argument: a memory address stays text (a Path would fold its '//'), anything else is a path."""
    return text if text.startswith("encmc://") else Path(text)


def passphrase(file: Optional[Path], confirm: bool = False, prompt: str = "passphrase: ",
               environment: bool = True) -> Callable[[], bytes]:
    """A lazy passphrase source: --passphrase-file, else (with ``environment``) the file named by
    $ENCMC_PASSPHRASE_FILE, else ``prompt`` on the terminal. Never a command-line value (it would end up in the
    shell history and `ps`)."""

    def read() -> bytes:
        named = environment and os.environ.get(PASSPHRASE_ENV)
        source = file or (Path(os.environ[PASSPHRASE_ENV]) if named else None)
        if source is not None:  # a regular file (a FIFO would block), read as key files are
            if not source.exists():
                raise EncmcError(f"cannot read the passphrase file {source}: it does not exist", "check the path")
            return read_checked(source, "passphrase file", False, EncmcError).rstrip(b"\r\n")
        if not sys.stdin.isatty():
            raise EncmcError("a passphrase is needed and there is no terminal to ask on",
                             f"give --passphrase-file FILE or set {PASSPHRASE_ENV}")
        import getpass

        try:
            first = getpass.getpass(prompt).encode()
            if confirm and getpass.getpass("again: ").encode() != first:
                raise EncmcError("the passphrases differ", "run the command again")
        except EOFError:  # Ctrl-D at the prompt: no passphrase, not an interrupt
            raise EncmcError("no passphrase was given (end of input at the prompt)",
                             "run the command again and type it, or give --passphrase-file FILE") from None
        return first

    return read


def overrides(items: list[str]) -> dict[str, str]:
    """``--set NAME=VALUE`` items as {name: text}; the registry parses and checks each value."""
    return key_values(items, "--set", "arm.J=4.5e-5", "parameter")


def robot_options(items: list[str], robot: str | None = None, changes: dict[str, str] | None = None
                  ) -> dict[str, str]:
    """``--robot-option KEY=VALUE`` items as {key: text}, for the driver to parse; refused where ``--robot`` and
    ``--set robot.model`` (in ``changes``) both name the robot."""
    if robot is not None and "robot.model" in (changes or {}):
        raise ParameterError(f"--robot {robot} and --set robot.model={changes['robot.model']} both name the robot",
                             "give one of them")
    return key_values(items, "--robot-option", "port=/dev/ttyUSB0", "option")


def key_values(items: list[str], flag: str, example: str, what: str) -> dict[str, str]:
    """``flag NAME=VALUE`` items as {name: text}, each name once."""
    changes: dict[str, str] = {}
    for item in items:
        name, sep, text = item.partition("=")
        if not sep or not name.strip():
            raise ParameterError(f"{flag} {item!r} is not NAME=VALUE", f"e.g. {flag} {example}")
        if name.strip() in changes and changes[name.strip()] != text:
            raise ParameterError(f"{flag} {name.strip()} is given twice ({changes[name.strip()]!r} and {text!r})",
                                 f"give each {what} once")
        changes[name.strip()] = text
    return changes
