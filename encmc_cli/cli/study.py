"""``encmc study delay`` and ``encmc study quantization``: the sensitivity studies, as tables (and figures)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from encmc_cli.cli.deferred import api
from encmc_cli.cli import inputs
from encmc_cli.cli.app import app
from encmc_cli.cli.render import emit_json, numbers_table, out, progress, reports_errors

study_app = typer.Typer(help="Sensitivity studies of the simulated loop: the delay margin, quantization.",
                        no_args_is_help=True)
app.add_typer(study_app, name="study", short_help="Study the loop: the delay margin, quantization.")

ScenarioOption = typer.Option(["free", "contact"], "--scenario", help="Scenario to study (repeatable).")
PlotOption = typer.Option(None, "--plot", help="Write the study's figure (PNG) into DIR.")
PdfOption = typer.Option(False, "--pdf", help="With --plot, also write PDF.")
ForceOption = typer.Option(False, "--force", help="Overwrite an existing figure.")
JsonOption = typer.Option(False, "--json", help="Print the study as JSON on stdout.")


def _milli(value: float | None) -> str:
    return "-" if value is None else f"{1e3 * value:.3g}"


@study_app.command("delay", short_help="Errors against the plant-controller delay.")
@reports_errors
def delay(
    scenario: list[str] = ScenarioOption,
    max_delay: float = typer.Option(0.04, "--max-delay", help="Largest round-trip delay [s]."),
    step: float = typer.Option(0.0025, "--step", help="Delay step [s]."),
    jitter: float = typer.Option(0.0, "--jitter", min=0.0, help="Jitter of every run [s] (network.jitter)."),
    loss: float = typer.Option(0.0, "--loss", min=0.0, max=1.0, help="Loss of every run (network.loss)."),
    overrides: list[str] = typer.Option([], "--set", help=inputs.SET_HELP),
    plot: Optional[Path] = PlotOption,
    pdf: bool = PdfOption,
    force: bool = ForceOption,
    as_json: bool = JsonOption,
) -> None:
    """RMS tracking and force errors against the delay between plant and controller sides, to the margin."""
    with progress() as bar:
        task = bar.add_task("delay study", total=None)
        result = api.study_delay(scenario, max_delay, step, {"jitter": jitter, "loss": loss},
                                 inputs.overrides(overrides), api.Outputs(None, force, plot, pdf),
                                 on_run=lambda done, total: bar.update(task, completed=done, total=total))
    if as_json:
        emit_json(result)
        return
    table = numbers_table("delay study: round trip between the plant and controller sides", (
        "scenario", "delay\n[ms]", "delay\n[Ts]", "outcome", "RMS Δθ\n[mrad]", "max Δθ\n[mrad]", "RMS Στe\n[mN m]",
        "RMS Στ̂e\n[mN m]"))
    for r in result["rows"]:
        table.add_row(r["scenario"], f"{1e3 * r['delay']:.2f}", f"{r['delay_periods']:.3g}", r["outcome"],
                      _milli(r.get("rms_position_error")), _milli(r.get("max_position_error")),
                      _milli(r.get("rms_true_force_sum")), _milli(r.get("rms_force_sum")))
    out.print(table, soft_wrap=False)  # a title longer than the table wraps
    out.print("Στe: the true torques τe_l + τe_f (zero for ideal coupling); Στ̂e: the observers' estimates; "
              "unstable: the run ended in the plant side's safe stop; lost: too many replies in a row missed.",
              markup=False, soft_wrap=False)  # prose: wrapped at the terminal's width
    for name, m in result["margins"].items():
        stopped = [r["outcome"] for r in result["rows"]
                   if r["scenario"] == name and r["delay"] == m["first_unstable"]]
        first = "none up to the largest delay" if m["first_unstable"] is None else \
            f"{stopped[0] if stopped else 'stopped'} from {1e3 * m['first_unstable']:g} ms"
        margin = "none" if m["margin"] is None else f"{1e3 * m['margin']:g} ms ({m['margin'] / m['Ts']:.3g} periods)"
        if m["margin"] is not None and m["first_unstable"] is None:
            margin = f"at least {margin}"  # the largest delay studied: the margin may be larger
        out.print(f"{name}: delay margin {margin}; {first}", markup=False)
        linear = m["linearized"]

        def up_to(entry: dict) -> str:
            if entry["first_unstable"] is None:
                return "stable over the grid"
            return "unstable at 0 ms" if entry["margin"] is None else f"{1e3 * entry['margin']:g} ms"
        out.print(f"    linearized: {up_to(linear['at_rest'])} about rest (friction's slope damps it), "
                  f"{up_to(linear['no_friction'])} without friction (a moving arm's)", markup=False,
                  soft_wrap=False)  # prose: wrapped at the terminal's width
    for figure in result.get("figures", []):
        out.print(f"figure: {figure}", markup=False)


@study_app.command("quantization", short_help="The gains γ_ξ, γ_Φ over decades, with the estimate.")
@reports_errors
def quantization(
    bits: list[int] = typer.Option([128, 2048], "--bits", help="Key size (repeatable)."),
    scenario: list[str] = ScenarioOption,
    exponent: list[int] = typer.Option([2, 3, 4, 5, 6, 7, 8, 10, 12, 16, 20, 24, 30], "--exponent",
                                       help="Gains 10^EXPONENT to sweep (repeatable)."),
    duration: Optional[float] = typer.Option(None, "--duration", help="Shorter runs [s] [default: the scenario's]."),
    plot: Optional[Path] = PlotOption,
    pdf: bool = PdfOption,
    force: bool = ForceOption,
    as_json: bool = JsonOption,
) -> None:
    """γ_ξ and γ_Φ each over decades: deviation from the plaintext run, its estimate, stability and refusal."""
    with progress() as bar:
        task = bar.add_task("quantization study", total=None)
        result = api.study_quantization(bits, scenario, exponent, duration, api.Outputs(None, force, plot, pdf),
                                        on_run=lambda done, total: bar.update(task, completed=done, total=total))
    if as_json:
        emit_json(result)
        return
    table = numbers_table(
        f"quantization study ({result['sensing']}; the other gain at {result['reference_gain']:g})",
        ("scenario", "bits", "γ_ξ", "γ_Φ", "outcome", "max |Δθ|\n[rad]", "estimate\n[rad]", "est.\n×",
         "a priori\n[rad]"))
    for r in result["rows"]:
        measured = "max_deviation" in r
        table.add_row(r["scenario"], str(r["bits"]), f"{r['gain_xi']:.0e}", f"{r['gain_phi']:.0e}", r["outcome"],
                      f"{r['max_deviation']:.2e}" if measured else "-", f"{r['estimate']:.2e}" if measured else "-",
                      f"{r['estimate'] / r['max_deviation']:.1f}" if measured and r["max_deviation"] else "-",
                      f"{r['a_priori_estimate']:.2e}" if measured else "-")
    out.print(table, soft_wrap=False)  # a title longer than the table wraps
    for r in result["rows"]:
        if r["outcome"] != "ran":
            out.print(f"{r['scenario']}, {r['bits']} bits, γ_ξ {r['gain_xi']:g}, γ_Φ {r['gain_phi']:g}: "
                      f"{r['outcome']}: {r['why']}", markup=False, soft_wrap=False)
    for figure in result.get("figures", []):
        out.print(f"figure: {figure}", markup=False)
