#!/usr/bin/env bash
# Run every benchmark in its own virtual environment, with ECLib (PyPI `eclib`) as the peer.
# eclib 2.x declares Python >= 3.12, but its ElGamal runs on 3.11: install it without its metadata checks.
# Usage: bash benchmarks/run.sh [--quick]      (results: benchmarks/results.json and on stdout)
set -euo pipefail
cd "$(dirname "$0")/.."
venv=benchmarks/.venv
if [ ! -x "$venv/bin/python" ]; then
  python3 -m venv "$venv"
  "$venv/bin/pip" install -q -e .
  "$venv/bin/pip" install -q --no-deps --ignore-requires-python eclib==2.0.2
else  # the C part as the code is now (an editable install builds it once, at install time), and any dependency
      # added since the environment was made (eclib keeps its --no-deps install)
  "$venv/bin/pip" install -q -e .
fi
# the peer, wherever it went missing (an environment made by hand, or by an older run.sh): no figure without it
"$venv/bin/python" -c "import eclib.elgamal" 2>/dev/null ||
  "$venv/bin/pip" install -q --no-deps --ignore-requires-python eclib==2.0.2
"$venv/bin/python" benchmarks/bench.py "$@"
