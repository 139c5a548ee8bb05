"""``encmc scenarios`` and ``encmc robots``: the paper's scenarios and every parameter of the registry, with units
and ranges; the robots there are to drive."""

from __future__ import annotations

from typing import Any, Optional

import typer
from rich.console import Group
from rich.padding import Padding
from rich.text import Text

from encmc_cli.cli.deferred import api
from encmc_cli.cli.app import app
from encmc_cli.cli.render import emit_json, out, reports_errors
from encmc_cli.config import number_text
from encmc_cli.sim.scenarios import get_scenario


def _parameter_list(title: str, entries: list[dict], values: dict | None = None) -> Group:
    """Each parameter as a line (its name, value or default with the unit, range) and its description indented
    below: a name is typed into --set and a value or range copied from here, so neither is ever broken or cut,
    and five columns do not fit 80 (a description squeezed to a word a line)."""
    said = "=" if values is not None else "default"
    lines: list[Any] = [Text(title, style="bold")]
    for p in entries:
        value = values[p["name"]] if values is not None else p["default"]
        shown = number_text(value) if isinstance(value, (int, float)) else str(value)
        lines.append(Text.assemble((p["name"], "bold"), f" {said} {shown}" + (f" {p['unit']}" if p["unit"] else ""),
                                   f"   range {p['range']}", overflow="fold"))
        lines.append(Padding(Text(p["help"]), (0, 0, 0, 4), expand=False))
    return Group(*lines)


@app.command(short_help="List the scenarios and every parameter for --set.")
@reports_errors
def scenarios(
    name: Optional[str] = typer.Argument(None, metavar="NAME", help="One scenario: its every parameter's value."),
    as_json: bool = typer.Option(False, "--json", help="Print the registry as JSON on stdout."),
) -> None:
    """List the paper's scenarios and every parameter ('--set NAME=VALUE') with its unit, range and default."""
    registry = api.scenarios()
    if name is not None:
        chosen = get_scenario(name)
        values = chosen.parameters()
        if as_json:
            emit_json({"name": name, "description": chosen.description, "steps": chosen.steps,
                       "parameters": [{**p, "value": values[p["name"]]} for p in registry["parameters"]]})
            return
        out.print(_parameter_list(f"scenario {name}: {chosen.description}", registry["parameters"], values),
                  soft_wrap=False)
        return
    if as_json:
        emit_json(registry)
        return
    lines: list[Any] = [Text("scenarios (record --scenario NAME)", style="bold")]
    for key, sc in registry["scenarios"].items():
        lines.append(Text.assemble((key, "bold"), f" ({sc['duration']:g} s)"))
        lines.append(Padding(Text(sc["description"]), (0, 0, 0, 4), expand=False))
        # NAME=VALUE, one a line, as --set takes it
        changes = [f"{k}={number_text(v)}" if isinstance(v, float) else f"{k}={v}" for k, v in sc["parameters"].items()]
        lines += [Padding(Text(change, no_wrap=True), (0, 0, 0, 6), expand=False)
                  for change in changes or ["(no changes from the defaults)"]]
    out.print(Group(*lines), soft_wrap=False)
    out.print(_parameter_list("parameters (--set NAME=VALUE)", registry["parameters"]), soft_wrap=False)
    out.print(_parameter_list("tunables (fixed per installation; listed for reference)", registry["tunables"]),
              soft_wrap=False)


@app.command(short_help="List the robots --robot can name.")
@reports_errors
def robots(as_json: bool = typer.Option(False, "--json", help="Print the list as JSON on stdout.")) -> None:
    """List the robots record and replay can drive (--robot NAME): encmc's simulations, and the drivers installed
    packages register under the entry-point group encmc.robots (with --robot-option KEY=VALUE for them)."""
    found = api.list_robots()
    if as_json:
        emit_json(found)
        return
    lines: list[Any] = [Text("robots (record/replay --robot NAME)", style="bold")]
    for r in found:
        joints = ", ".join(r["joints"]) if r["joints"] else "its own (known once opened)"
        lines.append(Text.assemble((r["name"], "bold"), f"  {r['kind']}: {joints}", overflow="fold"))
        about = r["about"] + (f" ({r['package']})" if r["kind"] == "driver" else "")
        if r.get("hidden"):
            about += "; hidden by the simulation of the same name"
        lines.append(Padding(Text(about, overflow="fold"), (0, 0, 0, 4), expand=False))
    if not any(r["kind"] == "driver" for r in found):
        lines.append(Text("no drivers installed (a package registers one under the entry-point group "
                          "encmc.robots)"))
    out.print(Group(*lines), soft_wrap=False)
