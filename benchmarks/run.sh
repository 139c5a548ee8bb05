#!/usr/bin/env bash
# Run every benchmark in its own virtual environment, with ECLib (PyPI `eclib`) as the peer.
# eclib 2.x declares Python >= 3.12, but its ElGamal runs on 3.11: install it without its metadata checks.
# Usage: bash benchmarks/run.sh [--quick] [--beside COMMIT]
#   results: benchmarks/results.json and on stdout; with --beside, also the figures a change must not make slower,
#   this tree and COMMIT's taking turns in one sitting (benchmarks/turns.py, into benchmarks/turns.json)
set -euo pipefail
cd "$(dirname "$0")/.."
beside=""
args=()
while [ $# -gt 0 ]; do
  case "$1" in
    --beside) beside="$2"; shift 2 ;;
    *) args+=("$1"); shift ;;
  esac
done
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
"$venv/bin/python" benchmarks/bench.py ${args[@]+"${args[@]}"}
if [ -n "$beside" ]; then  # COMMIT checked out beside this tree (its own environment, made by turns.py)
  other="benchmarks/.beside-$(git rev-parse --short "$beside")"
  [ -d "$other" ] || git worktree add -f --detach "$other" "$beside" >/dev/null
  "$venv/bin/python" benchmarks/turns.py "$other" --rounds 4 --out benchmarks/turns.json
fi
