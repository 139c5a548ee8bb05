"""The command line loads its commands by an explicit table (cli/commands.py), not by what importing a module
happens to register: the table names every command the modules register, and a command loads its own module."""

from __future__ import annotations

import subprocess
import sys

import typer.main

from encmc_cli.cli import app
from encmc_cli.cli.commands import COMMANDS, register


def test_the_table_names_every_command_and_the_help_lists_them_all() -> None:
    register([])  # what --help loads: every module
    group = typer.main.get_command(app)
    assert sorted(group.commands) == sorted(COMMANDS)


def test_a_command_loads_its_own_module_and_the_help_all_of_them() -> None:
    probe = ("import sys; from encmc_cli.cli.commands import register; print(register(sys.argv[1:])); "
             "print(sorted(m for m in sys.modules if m.startswith('encmc_cli.cli.') and m.count('.') == 2))")
    for argv, loaded in ((["serve", "memory", "--help"], ["serve"]), (["record", "--key", "k"], ["loops"]),
                         (["--help"], ["archives", "demo", "keys", "loops", "scenarios", "serve", "study"]),
                         (["--version"], ["archives", "demo", "keys", "loops", "scenarios", "serve", "study"]),
                         (["nosuchcommand"], ["archives", "demo", "keys", "loops", "scenarios", "serve", "study"])):
        out = subprocess.run([sys.executable, "-c", probe, *argv], capture_output=True, text=True, check=True)
        first, modules = out.stdout.splitlines()
        assert sorted(eval(first)) == loaded, (argv, first)  # noqa: S307 - our own probe's list
        assert {f"encmc_cli.cli.{m}" for m in loaded} <= set(eval(modules)), (argv, modules)  # noqa: S307
        if argv[0] == "serve":
            assert "encmc_cli.cli.loops" not in modules and "encmc_cli.cli.keys" not in modules
