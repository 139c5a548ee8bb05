"""``encmc scenarios``: the paper's scenarios and every parameter of the registry, with units and ranges."""

from __future__ import annotations

from typing import Optional

import typer
from rich.table import Table
from rich.text import Text

from encmc_cli.cli.deferred import api
from encmc_cli.cli.app import app
from encmc_cli.cli.render import emit_json, out, reports_errors
from encmc_cli.config import number_text
from encmc_cli.sim.scenarios import get_scenario


def _parameter_table(title: str, entries: list[dict], values: dict | None = None) -> Table:
    table = Table(title=title, title_justify="left")
    for column in ("name", "value" if values is not None else "default", "unit", "range", "description"):
        # folded, never cut off with '…': a range or a value is copied from here into --set
        table.add_column(Text(column), overflow="fold")
    for p in entries:
        value = values[p["name"]] if values is not None else p["default"]
        table.add_row(Text(p["name"]), Text(number_text(value) if isinstance(value, (int, float)) else str(value)),
                      Text(p["unit"]), Text(p["range"]), Text(p["help"]))
    return table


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
        out.print(_parameter_table(f"scenario {name}: {chosen.description}", registry["parameters"], values))
        return
    if as_json:
        emit_json(registry)
        return
    table = Table(title="scenarios (record --scenario NAME)", title_justify="left")
    for column in ("name", "description", "duration [s]", "changes from the defaults"):
        table.add_column(Text(column), overflow="fold")
    for key, s in registry["scenarios"].items():
        table.add_row(Text(key), Text(s["description"]), Text(f"{s['duration']:g}"),
                      Text(", ".join(f"{k}={number_text(v)}" if isinstance(v, float) else f"{k}={v}"
                                     for k, v in s["parameters"].items()) or "-"))
    out.print(table)
    out.print(_parameter_table("parameters (--set NAME=VALUE)", registry["parameters"]))
    out.print(_parameter_table("tunables (fixed per installation; listed for reference)", registry["tunables"]))
