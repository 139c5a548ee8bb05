"""``encmc demo``: the paper's four experiments end to end and three beyond them, as two tables and a figure per
row."""

from __future__ import annotations

from pathlib import Path

import typer
from rich.table import Table
from rich.text import Text

from encmc_cli.cli.app import app
from encmc_cli.cli.render import emit_json, numbers_table, out, progress, reports_errors


@app.command(short_help="Run the paper's experiments: table and figures.")
@reports_errors
def demo(
    out_dir: Path = typer.Option(Path("archives/demo"), "--out", help="Folder for the key, archives and figures."),
    bits: int = typer.Option(2048, "--bits", help="Key size (the paper used 128)."),
    quick: bool = typer.Option(False, "--quick", help="Short runs (a few seconds each), e.g. for tests."),
    force: bool = typer.Option(False, "--force", help="Overwrite the outputs of an earlier demo in --out."),
    as_json: bool = typer.Option(False, "--json", help="Print the table as JSON on stdout."),
    rate: int = typer.Option(50, "--rate", help="Sampling rate [Hz]: 50 (the paper's Ts = 20 ms and our gains), "
                             "or 200 or 1000 with the paper's printed gains (Kp = 5000, Kd = 300)."),
) -> None:
    """Run the paper's four experiments end to end (record, scale without keys, replay) and three beyond them (a
    replay in a changed world, one retimed without keys, the yaw-and-pitch arm: a row per joint); tables and
    figures."""
    from encmc_cli.experiments.demo import PAPER_RATE, RATES, run_demo

    if rate != PAPER_RATE and rate not in RATES.values():  # a usage error (exit 2), before anything runs
        raise typer.BadParameter(f"{rate} Hz is not a rate the demo runs; choose {PAPER_RATE} (the paper's), "
                                 f"{' or '.join(str(hz) for hz in sorted(RATES.values()))}", param_hint="--rate")

    with progress() as bar:
        task = bar.add_task("demo", total=1)

        def report(what: str, done: int, total: int) -> None:
            bar.update(task, description=what, completed=done, total=total)

        result = run_demo(out_dir, bits, quick, force, on_progress=report, rate=rate)
    if as_json:
        emit_json(result)
        return
    for table in tables(result):
        out.print(table)
    out.print(LEGEND + " At α = (1, 1) in the recorded world a replay is an exact copy of the saving run; the last "
              "rows change the world or the time ("
              + "; ".join(f"{r['experiment']}: {r['world']}" for r in result["experiments"]
                          if r["world"] != "as recorded") + ").",
              markup=False, soft_wrap=False)  # prose: wrapped at the terminal's width, by words
    out.print("The demo records with the scenarios' fixed seeds, so its archives can be re-simulated from their "
              "public metadata: they show the system, they protect nothing ('encmc record' draws a seed).",
              markup=False, soft_wrap=False)
    out.print(f"key: {result['key']} · archives and figures in {result['out']}/ · figures: "
              + ", ".join(Path(f).name for f in result["figures"]), markup=False, soft_wrap=False)


#: What the columns of the two tables say (printed under them).
LEGEND = ("Δθ: |θl - θf| while saving, |θf - αx θl| in replay [mrad], RMS and max; Στ: RMS |τ̂e_l + τ̂e_f| "
          "while saving [mN m]; vs plain: max |θf - θf'| [mrad], θf' the follower with its controller unencrypted "
          "on the plant side (Remark 2): what encryption costs in replay; Δτe: RMS of the follower's true contact "
          "torque minus αy times the saving run's [mN m]; θ ×: reproduced angle range over the recorded one; t ×: "
          "replay length over the recording's; τe ×: mean true contact torque over αy times the saving run's (– "
          "where there is no contact to stand on); ms/step: medians (--json has more: the observer's bias, the "
          "seconds of each row).")

#: Below this mean reference torque [N m] a joint is not in contact: a ratio would stand on noise (the block's
#: contact torques are tens of mN m; a joint that never touches it sees a few µN m of solver noise).
CONTACT_TORQUE = 1e-3


def tables(result: dict) -> list[Table]:
    """The demo's table as two, each within 80 columns: the saving runs, then the replays, the same statistic in
    the columns that are compared (RMS beside RMS, max beside max)."""
    def milli(value: float | None) -> str:
        return "–" if value is None else f"{1e3 * value:.2f}"

    bits, quick = result["bits"], " (quick)" if result["quick"] else ""
    rate = f", {result['rate']} Hz" if result.get("rate", 50) != 50 else ""
    saving = numbers_table(f"encmc demo, {bits}-bit key{quick}{rate}: saving", (
        "experiment", "α", "Δθ\nRMS", "Δθ\nmax", "Στ\nRMS", "ms/\nstep"))
    replay = numbers_table("replay", ("experiment", "Δθ\nRMS", "Δθ\nmax", "vs\nplain", "Δτe\nRMS", "θ ×", "t ×", "τe ×",
                              "ms/\nstep"))
    for r in result["experiments"]:
        ratio = r["replay_tau_env_ratio"]
        grounded = ratio is not None and abs(r.get("replay_tau_env_reference_mean") or 0.0) >= CONTACT_TORQUE
        saving.add_row(r["experiment"], Text(f"({r['alpha'][0]:g},{r['alpha'][1]:g})"),
                       milli(r["saving_rms_position_error"]), milli(r["saving_max_position_error"]),
                       milli(r["saving_rms_force_sum"]), f"{r['record_step_median_ms']:.2f}")
        replay.add_row(r["experiment"], milli(r["replay_rms_reproduction_error"]),
                       milli(r["replay_max_reproduction_error"]), milli(r["plaintext_follower_max_deviation"]),
                       milli(r["replay_tau_env_rms_error"]), f"{r['angle_ratio']:.2f}", f"{r['duration_ratio']:.2f}",
                       f"{ratio:.2f}" if grounded else "–", f"{r['replay_step_median_ms']:.2f}")
    return [saving, replay]
