"""Instructions per step of the saving loop, counted by valgrind (steadier than seconds on a shared machine).

    python benchmarks/count_instructions.py [--bits 128] [--randomness ahead|inline] [--per-operation]

Runs the loop twice under `valgrind --tool=callgrind`, for 50 and for 250 steps after the same set-up, and
prints the difference divided by 200: the cost of one step, set-up excluded. The randomness worker is off (it
would run outside the count); with ``--randomness ahead`` the (g^r, h^r, h^-r) triples are made during set-up,
so the figure is the step's own work. A plaintext run (``--bits 0``) gives the cost of everything around the
encryption (the arms' simulation, the loop's bookkeeping). ``--per-operation`` counts one arm's ``send``,
``shared`` + ``submit`` and ``receive`` apart: each 3000 times on a state captured from the loop at its 30th
step, minus the same script running none (under cachegrind, with PYTHONHASHSEED=0 so that the set-ups agree).
"""

from __future__ import annotations

import argparse
import os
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


OPERATIONS = r"""
import sys
from encmc_cli.crypto import keyfiles
from encmc_cli.loops import saving
from encmc_cli.roles import controller, plant
from encmc_cli.roles.plant import LoopOptions
from encmc_cli.sim.scenarios import get_scenario

key_file, calls, operation = sys.argv[1], int(sys.argv[2]), sys.argv[3]
seen = {}
receive, send, submit = plant.PlantSide.receive, plant.PlantSide.send, controller.ControllerSide.submit


def capture_receive(self, products, other):
    seen["receives"] = seen.get("receives", 0) + 1
    if seen["receives"] == 60:  # both arms receive once a step: the 30th step
        seen["side"], seen["products"], seen["other"] = self, products, other
        raise KeyboardInterrupt
    return receive(self, products, other)


def capture_send(self, own):
    seen.setdefault("own", {})[id(self)] = own
    return send(self, own)


def capture_submit(self, own, other):
    seen["controller"], seen["xi"] = self, (own, other)
    return submit(self, own, other)


plant.PlantSide.receive, plant.PlantSide.send = capture_receive, capture_send
controller.ControllerSide.submit = capture_submit
try:
    saving.run_saving(get_scenario("free").override({"duration": 2.0}), keyfiles.load_secret_key(key_file),
                      options=LoopOptions(worker=False))
except KeyboardInterrupt:
    pass
plant.PlantSide.receive, plant.PlantSide.send, controller.ControllerSide.submit = receive, send, submit
side, products, other, ctrl = seen["side"], seen["products"], seen["other"], seen["controller"]
own, (ctrl_own, ctrl_other) = seen["own"][id(side)], seen["xi"]
side._encryptor.refill(9 * 3000 + 64)  # the same randomness whatever the count
for _ in range(calls):
    if operation == "send":
        side.send(own)
    elif operation == "submit":
        controller.shared(ctrl_own)  # the loop takes each arm's shared entries once a step
        ctrl.submit(ctrl_own, ctrl_other)
        ctrl.collect()
    else:
        side.receive(products, other)
"""


def count(key_file: str, steps: int, randomness: str) -> int:
    proc = subprocess.run(["valgrind", "--tool=callgrind", "--callgrind-out-file=/dev/null", sys.executable, "-c",
                           CHILD, key_file, str(steps), randomness], capture_output=True, text=True, check=True)
    return int(re.search(r"Collected : (\d+)", proc.stderr).group(1))


def count_operation(key_file: str, calls: int, operation: str) -> int:
    proc = subprocess.run(["valgrind", "--tool=cachegrind", "--cache-sim=no", "--cachegrind-out-file=/dev/null",
                           sys.executable, "-c", OPERATIONS, key_file, str(calls), operation], capture_output=True,
                          text=True, check=True, env={**os.environ, "PYTHONHASHSEED": "0"})
    return int(re.search(r"I\s+refs:\s+([\d,]+)", proc.stderr).group(1).replace(",", ""))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bits", type=int, default=128, help="key size; 0 for the plaintext loop")
    parser.add_argument("--randomness", choices=("ahead", "inline"), default="ahead")
    parser.add_argument("--per-operation", action="store_true", help="one arm's send, submit and receive apart")
    args = parser.parse_args()
    if args.per_operation and not args.bits:
        parser.error("--per-operation needs a key: give --bits")
    with tempfile.TemporaryDirectory() as tmp:
        key_file = "-"
        if args.bits:
            from encmc_cli.crypto import keyfiles, secret

            # one key file for both runs: a fresh group's prime search would make the set-ups differ
            keyfiles.save_key_pair(secret.generate(args.bits), Path(tmp) / "k", force=True)
            key_file = str(Path(tmp) / "k.key")
        if args.per_operation:
            base = count_operation(key_file, 0, "send")
            for operation in ("send", "submit", "receive"):
                per_call = (count_operation(key_file, 3000, operation) - base) / 3000
                print(f"{args.bits} bits, one arm's {operation}: {per_call / 1e3:.0f}k instructions per step")
            return
        per_step = (count(key_file, 250, args.randomness) - count(key_file, 50, args.randomness)) / 200
    print(f"{args.bits} bits, randomness {args.randomness}: {per_step / 1e6:.2f}M instructions per step")


if __name__ == "__main__":
    main()
