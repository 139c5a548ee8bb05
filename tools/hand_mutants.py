"""Issue 32's table of realistic bugs, and more of the same classes, each applied alone to a copy of the project.

    python tools/hand_mutants.py            # every one (minutes each where a mutant survives)
    python tools/hand_mutants.py M12 J5     # some, by id

Each mutant is one textual change to one module (it must match exactly once), run against the test folders that
guard it with ``pytest -x``; the line says KILLED (and by which test) or SURVIVED. tools/mutation.py finds
mutants by operator; these are the bugs a person would make, named in the issue (M..) or found since in the
safety paths the operators do not reach (J..: the loops' safe stops, C..: the controller service's owner check).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: (id, module under encmc_cli/, the text as it is, the text of the bug, the test folders that guard it)
MUTANTS = [
    ('M02', 'crypto/encoding.py',  # eq. (2)'s centring, one helper for decode, the row sums and the Φ codes
     'return [m if m <= q else m - p for m in elements]',
     'return [m if m < q else m - p for m in elements]',
     ['tests/crypto/test_encoding.py', 'tests/roles']),
    ('M04', 'crypto/elgamal.py',
     ' or jacobi(b, p) != 1:',
     ':',
     ['tests/crypto', 'tests/memory']),
    ('M04b', 'crypto/elgamal.py',
     ' or jacobi(a, p) != 1 or',
     ' or',
     ['tests/crypto', 'tests/memory']),
    ('M05', 'crypto/secret.py',
     's = mpz(secrets.randbits(exponent_bits))',
     's = mpz(secrets.randbits(exponent_bits // 2))',
     ['tests/crypto']),
    ('M10', 'roles/plant.py',
     '    _check_bounds(pose, np.full(len(pose), float(bound)), tuple(names))\n',
     '',
     ['tests/roles', 'tests/robots']),
    ('M12', 'loops/arms.py',
     '        self.robot.stop()\n        self.robot.hold(Ts)',
     '        self.robot.hold(Ts)',
     ['tests/robots', 'tests/loops']),
    ('M13b', 'memory/format.py',
     '        if isinstance(obj, h5py.Dataset):\n',
     "        if isinstance(obj, h5py.Dataset) and path.startswith('signals/'):\n",
     ['tests/memory']),
    ('M17', 'memory/writer.py',
     '("created_by", f"encmc {__version__}"), ("complete", False)):',
     '("created_by", f"encmc {__version__}"), ("complete", True)):',
     ['tests/memory']),
    ('M18', 'infra/atomic.py',
     '                _fsync_path(tmp, os.O_RDWR)\n',
     '                pass\n',
     ['tests/reliability']),
    ('M18b', 'infra/atomic.py',
     '                    _fsync_path(folder)\n',
     '                    pass\n',
     ['tests/reliability']),
    ('M20', 'net/protocol.py',
     '    if len(body) > max_body:\n',
     '    if False:\n',
     ['tests/net']),
    ('M20m', 'net/protocol.py',
     '    if len(meta) > MAX_META:\n',
     '    if False:\n',
     ['tests/net']),
    ('M20b', 'net/transport.py',
     '        self.socket.setsockopt(zmq.MAXMSGSIZE, max_message)  # a larger frame drops its connection, unread\n',
     '',
     ['tests/net']),
    ('M22', 'net/memory_service.py',
     'if upload is None or upload.owner != owner or upload.commit is not None:',
     'if upload is None or upload.commit is not None:',
     ['tests/net']),
    ('M24', 'net/transport.py',
     'not all(ipaddress.ip_address(a).is_loopback for a in literals)',
     'not any(ipaddress.ip_address(a).is_loopback for a in literals)',
     ['tests/net']),
    ('J1', 'loops/arms.py',
     '        self.robot.stop()\n        self.robot.hold(Ts)',
     '        self.robot.stop()',
     ['tests/robots', 'tests/loops']),
    ('J2', 'loops/arms.py',
     '        try:\n            self.robot.stop()\n        finally:',
     '        try:\n            pass\n        finally:',
     ['tests/robots', 'tests/loops']),
    ('J3', 'loops/arms.py',
     '                self.robot.close()\n',
     '                pass\n',
     ['tests/robots', 'tests/loops']),
    ('J4', 'loops/saving.py',
     '            fall_back(arms, Ts)\n            for side in arms:\n                side.stop(Ts)\n            stop = stop.at(k)',
     '            fall_back(arms, Ts)\n            for side in arms:\n                pass\n            stop = stop.at(k)',
     ['tests/robots', 'tests/loops']),
    ('J5', 'loops/saving.py',
     '            fall_back(arms, Ts)\n            for side in arms:\n                side.stop(Ts)\n            raise',
     '            fall_back(arms, Ts)\n            for side in arms:\n                pass\n            raise',
     ['tests/robots', 'tests/loops']),
    ('J6', 'loops/loading.py',
     '            except SafeStop as stop:\n                fall_back([follower], scenario.Ts)\n                follower.stop(scenario.Ts)\n',
     '            except SafeStop as stop:\n                fall_back([follower], scenario.Ts)\n                pass\n',
     ['tests/robots', 'tests/loops']),
    ('J7', 'loops/loading.py',
     '                fall_back([follower], scenario.Ts)\n                follower.stop(scenario.Ts)\n                raise',
     '                fall_back([follower], scenario.Ts)\n                pass\n                raise',
     ['tests/robots', 'tests/loops']),
    ('J8', 'loops/loading.py',
     '        if follower is not None:\n            follower.close()\n',
     '        if follower is not None:\n            pass\n',
     ['tests/robots', 'tests/loops']),
    ('J9', 'loops/arms.py',  # the fallback's own bound check: it must not hold an arm that is past its bounds
     '            if np.any(np.abs(o) > side.plant.own_bounds):\n                return False\n',
     '',
     ['tests/robots', 'tests/loops']),
    ('J10', 'loops/saving.py',  # the saving loop's check of each current against the joint's velocity and range
     'psi_l.append(admit_l[j](receive_l[j](products, other_l[j])) if',
     'psi_l.append((receive_l[j](products, other_l[j])) if',
     ['tests/robots', 'tests/loops', 'tests/roles']),
    ('J11', 'loops/loading.py',  # the replay's
     'psis.append(follower.joints[j].admit(plants[j].receive(products, others[j]))',
     'psis.append((plants[j].receive(products, others[j]))',
     ['tests/robots', 'tests/loops', 'tests/roles']),
    ('J12', 'loops/arms.py',  # the range's look-ahead of two periods cut to one
     '        theta_next = theta + 2 * self.Ts * omega_next\n',
     '        theta_next = theta + self.Ts * omega_next\n',
     ['tests/robots', 'tests/loops', 'tests/roles']),
    ('J13', 'loops/arms.py',  # the modelled weight no longer starts the controller state
     '        if self.theta is None and (self.joint.gravity or arm_torque is not None):\n'
     '            self.settle(theta, arm_torque)\n',
     '',
     ['tests/robots', 'tests/loops']),
    ('J14', 'loops/arms.py',  # the fallback's current no longer brought within the bounds
     '            psi[d.CURRENT_OUT] = psi[d.I_PREV] = side.limit(psi.item(d.CURRENT_OUT),\n'
     '                                                            side.others(psi.item(d.TAU_DIST_OUT)))\n',
     '',
     ['tests/robots', 'tests/loops']),
    ('J15', 'sim/bounds.py',  # a joint's own limit no longer tightens the declared bound
     '    return min(value for value in (declared, limit) if value is not None)  # one is known (for_joint)\n',
     '    return declared if declared is not None else limit\n',
     ['tests/robots', 'tests/loops', 'tests/roles']),
    ('J16', 'loops/arms.py',  # a missed period's held current no longer brought within the bounds
     '            current = self.limit(float(self.faults.current(self.replied, self.missed, self.Ts)))\n',
     '            current = float(self.faults.current(self.replied, self.missed, self.Ts))\n',
     ['tests/roles', 'tests/loops', 'tests/robots']),
    ('J17', 'loops/arms.py',  # the braking exemption made symmetric again (a reversal past the bound admitted)
     '        return (min(-bound, coasting), max(bound, coasting), min(low, theta_coasting), max(high, theta_coasting))\n',
     '        return (-max(bound, abs(coasting)), max(bound, abs(coasting)), min(low, theta_coasting),\n'
     '                max(high, theta_coasting))\n',
     ['tests/roles', 'tests/loops', 'tests/robots']),
    ('C22', 'net/controller_service.py',
     'if session is None or not secrets.compare_digest(session.owner, owner):',
     'if session is None:',
     ['tests/net']),
]

def run(mid: str, module: str, old: str, new: str, tests: list[str]) -> bool:
    """Apply one mutant to a scratch copy and run its folders; True if a test failed (the mutant was killed)."""
    work = Path(tempfile.gettempdir()) / "encmc-hand-mutants" / mid
    if work.exists():
        shutil.rmtree(work)
    ignore = shutil.ignore_patterns("__pycache__", ".hypothesis")
    shutil.copytree(ROOT / "encmc_cli", work / "encmc_cli", ignore=ignore)
    shutil.copytree(ROOT / "tests", work / "tests", ignore=ignore)
    shutil.copy(ROOT / "pyproject.toml", work / "pyproject.toml")
    try:
        path = work / "encmc_cli" / module
        source = path.read_text()
        if source.count(old) != 1:
            raise SystemExit(f"{mid}: its text is found {source.count(old)} times in {module}, not once; update it")
        path.write_text(source.replace(old, new))
        env = dict(os.environ, PYTHONPATH=str(work), PYTHONDONTWRITEBYTECODE="1")
        proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-n", "0", "-p", "no:cacheprovider", *tests],
                              cwd=work, env=env, capture_output=True, text=True)
        said = [line for line in proc.stdout.splitlines()
                if line.startswith("FAILED") or " passed" in line or " failed" in line][-2:]
        print(f"{mid:5s} {'KILLED' if proc.returncode else 'SURVIVED':8s} {' ; '.join(said)[:200]}", flush=True)
        return proc.returncode != 0
    finally:
        shutil.rmtree(work)


def main(argv: list[str]) -> int:
    chosen = [m for m in MUTANTS if not argv or m[0] in argv]
    survived = [m[0] for m in chosen if not run(*m)]
    print(f"{len(chosen) - len(survived)} of {len(chosen)} killed" + (f"; survived: {', '.join(survived)}"
                                                                      if survived else ""))
    return 1 if survived else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
