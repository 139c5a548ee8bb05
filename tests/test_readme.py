"""README.md is a way in: its quick start runs verbatim, in order, in an empty folder, and its links lead
somewhere (issue: first contact)."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"


def quick_start() -> list[str]:
    """The command lines of the README's quick start block, as a user would paste them."""
    text = README.read_text(encoding="utf-8")
    block = text.split("<!-- quick start: begin", 1)[1].split("<!-- quick start: end -->", 1)[0]
    body = block.split("```sh\n", 1)[1].split("```", 1)[0]
    return [line for line in body.splitlines() if line.strip()]


def test_the_quick_start_runs_verbatim_in_an_empty_folder(tmp_path: Path) -> None:
    """Each line through a shell, as typed with the virtual environment active (its bin/ first on PATH)."""
    commands = quick_start()
    assert 6 <= len(commands) <= 10
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}",
           "COLUMNS": "80"}
    for command in commands:
        proc = subprocess.run(["bash", "-c", command], cwd=tmp_path, env=env, capture_output=True, text=True,
                              timeout=600)
        assert proc.returncode == 0, (command, proc.stdout[-2000:], proc.stderr[-2000:])
        assert "warning" not in proc.stderr.lower(), (command, proc.stderr)  # a new user's first hour is clean
    made = {str(p.relative_to(tmp_path)) for p in tmp_path.rglob("*")}
    assert {"lab.key", "lab.pub", "contact.h5", "contact-x2.h5", "slow.h5", "slow.csv",
            "figs/contact-saving.png", "figs/contact-x2-loading.png"} <= made, sorted(made)
    assert (tmp_path / "lab.key").stat().st_mode & 0o777 == 0o600


def test_the_readme_is_short_and_its_links_lead_somewhere() -> None:
    text = README.read_text(encoding="utf-8")
    assert len(text.splitlines()) <= 250
    targets = re.findall(r"\]\(([^)#]+)\)", text)
    assert targets, "the README links into the documentation"
    missing = [t for t in targets if not t.startswith("http") and not (ROOT / t).exists()]
    assert missing == []
    assert "this machine" not in text and not re.search(r"\b20\d\d-\d\d-\d\d\b", text)  # no work log


def test_the_readmes_command_list_is_the_programs() -> None:
    """Every command of the command line, in the help's order, and nothing else."""
    from encmc_cli.cli.commands import COMMANDS

    text = README.read_text(encoding="utf-8")
    block = text.split("<!-- commands: begin", 1)[1].split("<!-- commands: end -->", 1)[0]
    listed = [name for row in block.splitlines()[3:] if row.startswith("| `")
              for name in re.findall(r"`(\w+)`", row.split("|")[1])]
    assert listed == list(COMMANDS)


def test_the_readmes_performance_table_is_the_committed_runs() -> None:
    """README's headline table is written from benchmarks/results.json by benchmarks/tables.py --readme, and is
    what that file says (or, with no run committed, says so)."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import json

    import tables

    block = README.read_text(encoding="utf-8").split(tables.README_BEGIN, 1)[1].split(tables.README_END, 1)[0]
    body = block.split("\n", 1)[1].strip()
    results = ROOT / "benchmarks" / "results.json"
    if results.exists():
        assert body == "\n".join(tables.headline_table(json.loads(results.read_text()))).strip()
    else:
        assert "No `benchmarks/results.json` has been committed yet" in body


def test_the_headline_table_is_written_between_its_markers(tmp_path: Path) -> None:
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import tables

    run = {"date": "D", "machine": {"cpu": "CPU X", "cpus": 2, "python": "3.11"},
           "controller_step": [{"bits": 2048, "encmc_fast_ms": 0.5, "eclib_ms": 900.0, "speedup_fast_vs_eclib": 1800}],
           "bilateral_step": [{"dense": {"median_ms": 0.07}}, {"dense": {"median_ms": 0.9}}],
           "record_replay": [{"bits": 2048, "record_command_seconds": 1.7, "real_time_factor": 9.0}],
           "scale": [{"steps": 100000, "ciphertexts_per_second": 3e5}]}
    readme = tmp_path / "README.md"
    readme.write_text(f"top\n{tables.README_BEGIN} (note) -->\nold\n{tables.README_END}\nbottom\n")
    tables.write_readme(run, readme)
    text = readme.read_text()
    assert text.startswith("top\n") and text.endswith(f"{tables.README_END}\nbottom\n") and "old" not in text
    assert "Measured D on CPU X (2 cores)" in text and "1800x faster than ECLib 2.0.2 (900 ms)" in text
