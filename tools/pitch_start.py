"""The yaw-pitch arm's pitch link at the start of a free-motion run, and its force channel's bias (issue 36).

Prints, for the plaintext saving run of ``arm2-free`` (or the scenario given, with ``NAME=VALUE`` changes):
the largest |θ| of the pitch link, leader and follower, over the first 0.1 s and 0.2 s (its sag: the operator's
trajectory is still within 0.2 mrad of 0 then), and the mean of the follower's τ̂e over the run (in free motion
it should be zero: what remains is a phantom force the operator feels), with the leader's for comparison.

    .venv/bin/python tools/pitch_start.py
    .venv/bin/python tools/pitch_start.py arm2-free robot.model=PATH.xml
"""

from __future__ import annotations

import sys

import numpy as np

from encmc_cli.loops.saving import run_saving
from encmc_cli.sim.scenarios import get_scenario


def main(argv: list[str]) -> int:
    name = argv[0] if argv and "=" not in argv[0] else "arm2-free"
    changes = dict(arg.split("=", 1) for arg in argv if "=" in arg)
    scenario = get_scenario(name).override(changes)
    traces = run_saving(scenario)
    pitch = traces[-1]
    t = pitch["t"]
    for span in (0.1, 0.2):
        first = t <= span + 1e-9
        print(f"pitch sag in the first {span:.1f} s: leader {1e3 * np.abs(pitch['theta_l'][first]).max():.2f} mrad, "
              f"follower {1e3 * np.abs(pitch['theta_f'][first]).max():.2f} mrad "
              f"(reference within {1e3 * np.abs(pitch['theta_ref'][first]).max():.2f} mrad of 0)")
    print(f"pitch force channel's bias (mean τ̂e over {t[-1] + scenario.Ts:.0f} s): follower "
          f"{1e3 * pitch['tau_hat_f'].mean():+.3f} mN m, leader {1e3 * pitch['tau_hat_l'].mean():+.3f} mN m")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
