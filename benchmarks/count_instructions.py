"""Instructions per step of the saving loop, counted by valgrind (steadier than seconds on a shared machine).

    python benchmarks/count_instructions.py [--bits 128] [--randomness ahead|inline]

Runs the loop twice under `valgrind --tool=callgrind`, for 50 and for 250 steps after the same set-up, and
prints the difference divided by 200: the cost of one step, set-up excluded. The randomness worker is off (it
would run outside the count); with ``--randomness ahead`` the (g^r, h^r, h^-r) triples are made during set-up,
so the figure is the step's own work. A plaintext run (``--bits 0``) gives the cost of everything around the
encryption (the arms' simulation, the loop's bookkeeping).
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
from pathlib import Path

CHILD = r"""
import sys
from encmc_cli.crypto import keyfiles
from encmc_cli.loops import saving
from encmc_cli.roles.plant import LoopOptions
from encmc_cli.sim.scenarios import get_scenario

key_file, steps, ahead = sys.argv[1], int(sys.argv[2]), sys.argv[3] == "ahead"
sk = keyfiles.load_secret_key(key_file) if key_file != "-" else None
if ahead:
    make = saving.make_encryptor

    def prefilled(secret_key, options):
        encryptor = make(secret_key, options)
        if encryptor is not None:
            encryptor.refill(300 * 18 + 200)  # the same amount whatever the step count
        return encryptor

    saving.make_encryptor = prefilled
loop = saving.saving_steps(get_scenario("free").override({"duration": 6.0}), sk, options=LoopOptions(worker=False))
for _ in range(steps + 1):
    next(loop)
"""


def count(key_file: str, steps: int, randomness: str) -> int:
    proc = subprocess.run(["valgrind", "--tool=callgrind", "--callgrind-out-file=/dev/null", sys.executable, "-c",
                           CHILD, key_file, str(steps), randomness], capture_output=True, text=True, check=True)
    return int(re.search(r"Collected : (\d+)", proc.stderr).group(1))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bits", type=int, default=128, help="key size; 0 for the plaintext loop")
    parser.add_argument("--randomness", choices=("ahead", "inline"), default="ahead")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        key_file = "-"
        if args.bits:
            from encmc_cli.crypto import keyfiles, secret

            # one key file for both runs: a fresh group's prime search would make the set-ups differ
            keyfiles.save_key_pair(secret.generate(args.bits), Path(tmp) / "k", force=True)
            key_file = str(Path(tmp) / "k.key")
        per_step = (count(key_file, 250, args.randomness) - count(key_file, 50, args.randomness)) / 200
    print(f"{args.bits} bits, randomness {args.randomness}: {per_step / 1e6:.2f}M instructions per step")


if __name__ == "__main__":
    main()
