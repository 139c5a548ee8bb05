"""The help's house style: commands in the order of the workflow, and one kind of metavar for every value.

Typer 0.29 labels a value by its Python type (``--trust <list[Path]>``, ``--trials <int range>``) and marks a
required argument with braces (``{FILE}``); encmc's help names what a value is instead (``--trust KEY.sign.pub``,
``--trials N``, ``FILE``), the way its documentation writes it. :class:`Commands` is the app's group class: it
lists the commands in :data:`encmc_cli.cli.commands.COMMANDS`' order, and gives each parameter of a command it
hands out a metavar (its own, one by name from :data:`BY_NAME`, else one by type).
"""

from __future__ import annotations

import enum
from pathlib import Path
from typing import Any

import typer.core

#: A parameter's metavar by its name, where the name says more than its type.
BY_NAME = {
    "key": "KEY", "alpha": "AX,AY", "trust": "KEY.sign.pub", "sign_key": "KEY.sign", "memory_key": "KEY.zpub",
    "controller_key": "KEY.zpub", "allow": "KEY.zpub", "identity": "KEY.zkey", "controller": "tcp://HOST:PORT",
    "listen": "tcp://HOST:PORT", "plot": "DIR", "root": "DIR", "out_dir": "DIR", "overrides": "NAME=VALUE",
    "scenario": "NAME", "out_prefix": "PREFIX", "passphrase_file": "FILE", "current_file": "FILE",
    "duration": "SECONDS", "start": "SECONDS", "end": "SECONDS", "factor": "β", "gain": "γ",
}


def _by_type(param: Any) -> str | None:
    """FILE, N, X or TEXT from the parameter's Python type; a choice's values, A|B|C."""
    annotation = getattr(getattr(param, "type_descriptor", None), "annotation", None)
    for arg in getattr(annotation, "__args__", ()) or ():  # Optional[...], list[...]
        if arg is not type(None):
            annotation = arg
    if isinstance(annotation, type) and issubclass(annotation, enum.Enum):
        return "|".join(str(member.value) for member in annotation)
    if isinstance(annotation, type) and issubclass(annotation, Path):
        return "FILE"
    return {int: "N", float: "X", str: "TEXT"}.get(annotation, "VALUE")


def _styled(command: Any) -> Any:
    for param in getattr(command, "params", ()):
        if isinstance(param, typer.core.TyperOption) and not param.is_flag and param.metavar is None:
            if param.name == "out_file":  # an archive (a file or encmc://...) where it is text, else a table file
                param.metavar = "ARCHIVE" if _by_type(param) == "TEXT" else "FILE"
            else:
                param.metavar = BY_NAME.get(param.name) or _by_type(param)
        elif isinstance(param, typer.core.TyperArgument):
            name = param.metavar or BY_NAME.get(param.name) or param.name.upper()
            # the name alone: no type label beside it, no braces around a required one in the usage line
            param.display_type_rich = lambda ctx: None
            param._usage_display_name = (lambda shown=(name if param.required else f"[{name}]"): shown)
            param.metavar = name
    for sub in getattr(command, "commands", {}).values():  # serve and study
        _styled(sub)
    return command


class Commands(typer.core.TyperGroup):
    """The app's group: commands in the workflow's order, each with the house style's metavars."""

    def list_commands(self, ctx: Any) -> list[str]:
        from encmc_cli.cli.commands import COMMANDS

        known = [name for name in COMMANDS if name in self.commands]
        return known + sorted(set(self.commands) - set(known))

    def get_command(self, ctx: Any, name: str) -> Any:
        return _styled(super().get_command(ctx, name))
