"""Which module registers which command: the table the command line loads its commands by.

A command's module is imported only when that command runs (``encmc serve`` loads the services' module alone:
a service's process never loads the plant side's modules, tests/roles), and every module for the help, the
version and shell completion, which list them all. A module not in the table is never loaded: a test holds
the table to the commands the modules register.
"""

from __future__ import annotations

import importlib
import os

#: command -> the module of encmc_cli.cli that registers it, in the order of the workflow (the help's order:
#: cli/helpstyle.py).
COMMANDS = {
    "keygen": "keys", "seal": "keys", "unseal": "keys", "signkey": "keys", "selfcheck": "keys", "randomness": "keys",
    "record": "loops", "inspect": "archives", "scale": "archives", "retime": "archives", "cut": "archives",
    "concat": "archives", "blend": "archives", "smooth": "archives", "replay": "loops", "export": "archives",
    "serve": "serve", "list": "archives",
    "scenarios": "scenarios", "robots": "scenarios", "study": "study", "demo": "demo",
}

#: Set by the shell when it asks for completions (Typer's protocol for a program named encmc).
COMPLETION_VARIABLE = "_ENCMC_COMPLETE"


def register(argv: list[str]) -> list[str]:
    """Import the modules the command line ``argv`` (without the program's name) needs: the named command's, or
    all of them (no command yet, an unknown one, or completion). Returns the modules imported."""
    named = next((arg for arg in argv if not arg.startswith("-")), None)
    if named in COMMANDS and COMPLETION_VARIABLE not in os.environ:
        modules = [COMMANDS[named]]
    else:
        modules = list(dict.fromkeys(COMMANDS.values()))
    for module in modules:
        importlib.import_module(f"encmc_cli.cli.{module}")
    return modules
