"""Two versions of encmc side by side, taking turns: the figures a change must not make slower.

    python benchmarks/turns.py OTHER_TREE [--rounds 4] [--out turns.json]

OTHER_TREE is another checkout of encmc (e.g. ``git worktree add ../before COMMIT``). Each tree is measured with
its own ``benchmarks/bench.py`` in its own environment (``TREE/benchmarks/.venv``, made as ``benchmarks/run.sh``
makes it), in rounds that alternate which tree goes first (A B, B A, ...), so that a slow phase of a noisy machine
falls on both. Measured each turn: the bilateral step at 128 and 2048 bits (dense and sparse, median and p99,
from ``bench_bilateral``), ``encmc record`` of the 15-s free session at 2048 bits (the whole command's wall time),
and ``scale`` of a 10^5-step archive (ciphertexts per second). Printed: each figure's median over the rounds for
each tree, its spread (the rounds' lowest and highest), and the ratio of the medians; with ``--out``, every
round's figures as JSON.

How to read it: a ratio inside both trees' spreads is noise on this machine; only a ratio beyond them, in the
same direction in every round, is a change.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: One turn: the figures of one tree, printed as JSON by that tree's own benchmark functions.
_TURN = """
import json, sys, tempfile
from pathlib import Path
sys.path.insert(0, sys.argv[1])
import bench
with tempfile.TemporaryDirectory() as tmp:
    work = Path(tmp)
    b128, b2048 = bench.bench_bilateral(128, 15.0, 1), bench.bench_bilateral(2048, 5.0, 1)
    record = bench.bench_record_and_replay(2048, work)
    scale = bench.bench_scale(2048, [100_000], work)[0]
steps = {f"step_{b['bits']}_{config}_{figure}": b[config][figure + "_ms"]
         for b in (b128, b2048) for config in ("dense", "sparse") for figure in ("median", "p99")}
print(json.dumps({**steps, "record_2048_command_s": record["record_command_seconds"],
                  "scale_ciphertexts_per_s": scale["ciphertexts_per_second"]}))
"""


def environment(tree: Path) -> Path:
    """The tree's benchmark environment (its package installed editable, its C part built), made if missing."""
    venv = tree / "benchmarks" / ".venv"
    python = venv / "bin" / "python"
    if not python.exists():
        subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True)
    subprocess.run([str(python), "-m", "pip", "install", "-q", "-e", str(tree)], check=True)
    return python


def turn(tree: Path, python: Path) -> dict[str, float]:
    out = subprocess.run([str(python), "-c", _TURN, str(tree / "benchmarks")], cwd=tree, check=True,
                         capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("other", type=Path, help="another checkout of encmc")
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    trees = {"this": ROOT, "other": args.other.resolve()}
    pythons = {name: environment(tree) for name, tree in trees.items()}
    rounds: dict[str, list[dict[str, float]]] = {name: [] for name in trees}
    for n in range(args.rounds):
        for name in (("this", "other") if n % 2 == 0 else ("other", "this")):
            rounds[name].append(turn(trees[name], pythons[name]))
            print(f"round {n + 1} {name}: {json.dumps(rounds[name][-1])}", flush=True)
    print(f"\n{'figure':<26} {'this (spread)':>26} {'other (spread)':>26} {'this/other':>10}")
    for figure in rounds["this"][0]:
        cells = []
        for name in trees:
            values = [r[figure] for r in rounds[name]]
            cells.append(f"{statistics.median(values):.4g} ({min(values):.4g}-{max(values):.4g})")
        ratio = statistics.median(r[figure] for r in rounds["this"]) / statistics.median(
            r[figure] for r in rounds["other"])
        print(f"{figure:<26} {cells[0]:>26} {cells[1]:>26} {ratio:>10.3f}")
    if args.out:
        commits = {name: subprocess.run(["git", "-C", str(tree), "rev-parse", "--short", "HEAD"], capture_output=True,
                                        text=True).stdout.strip() for name, tree in trees.items()}
        args.out.write_text(json.dumps({"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                                        "trees": {k: str(v) for k, v in trees.items()}, "commits": commits,
                                        "rounds": rounds}, indent=1) + "\n")


if __name__ == "__main__":
    main()
