"""``encmc study``: the delay margin and the quantization study as commands, with their figures."""

from __future__ import annotations

import json
from pathlib import Path

from conftest import assert_one_line_error, run_encmc


def test_study_delay_command(tmp_path: Path) -> None:
    proc = run_encmc("study", "delay", "--scenario", "free", "--max-delay", "0.01", "--step", "0.0025", "--set",
                     "duration=6", "--plot", str(tmp_path), "--json")
    assert proc.returncode == 0, proc.stderr
    result = json.loads(proc.stdout)
    assert [r["delay"] for r in result["rows"]] == [0.0, 0.0025, 0.005, 0.0075, 0.01]
    margin = result["margins"]["free"]
    assert margin["margin"] == 0.005 and margin["first_unstable"] == 0.0075, margin
    assert (tmp_path / "delay-study.png").read_bytes()[:4] == b"\x89PNG"
    text = run_encmc("study", "delay", "--scenario", "free", "--max-delay", "0.005", "--set", "duration=2")
    assert text.returncode == 0 and "delay margin" in text.stdout
    assert_one_line_error(run_encmc("study", "delay", "--step", "0"), "--step 0")
    assert_one_line_error(run_encmc("study", "delay", "--scenario", "nope"), "unknown scenario")


def test_study_quantization_command(tmp_path: Path) -> None:
    proc = run_encmc("study", "quantization", "--bits", "128", "--scenario", "free", "--duration", "2",
                     "--exponent", "2", "--exponent", "6", "--exponent", "30", "--plot", str(tmp_path), "--json")
    assert proc.returncode == 0, proc.stderr
    rows = {(r["gain_xi"], r["gain_phi"]): r for r in json.loads(proc.stdout)["rows"]}
    assert rows[(1e6, 1e6)]["outcome"] == "ran"
    assert 0 < rows[(1e6, 1e6)]["max_deviation"] and rows[(1e6, 1e6)]["estimate"] > 0  # held: tests/loops
    assert rows[(1e6, 1e2)]["outcome"] == "unstable" and "safe stop" in rows[(1e6, 1e2)]["why"]
    assert rows[(1e30, 1e6)]["outcome"] == "refused" and "plaintext space" in rows[(1e30, 1e6)]["why"]
    assert (tmp_path / "quantization-study.png").read_bytes()[:4] == b"\x89PNG"
    assert_one_line_error(run_encmc("study", "quantization", "--bits", "7"), "--bits 7")
