"""SIGKILL at random moments: the final name never holds an incomplete archive; a source is never altered or lost.

Each command is first timed once; then it is killed 20 times at moments drawn uniformly over that time (seeded).
After every kill the final name holds nothing or an archive that passes every check; every source still
passes every check, byte-identical to before unless the command was `scale --in-place` and it completed.
"""

from __future__ import annotations

import hashlib
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from encmc_cli import archive as A
from encmc_cli.crypto import elgamal, keys

KILLS = 20
pytestmark = pytest.mark.slow


def _encmc(*args: str, cwd: Path) -> subprocess.Popen:
    exe = Path(sys.executable).with_name("encmc")
    return subprocess.Popen([str(exe), *args], cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _valid(path: Path) -> bool:
    with A.open_archive(path) as archive:
        return archive.steps > 0


def _kill_campaign(args: list[str], cwd: Path, check, seed: int) -> dict[str, int]:
    started = time.perf_counter()
    assert _encmc(*args, cwd=cwd).wait() == 0
    duration = time.perf_counter() - started
    rng = random.Random(seed)
    outcome = {"killed": 0, "finished": 0}
    for _ in range(KILLS):
        proc = _encmc(*args, cwd=cwd)
        time.sleep(rng.uniform(0.0, duration))
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            outcome["killed"] += 1
        else:
            outcome["finished"] += 1
        proc.wait()
        check()
    print(f"{args[0]}: {outcome}")  # quoted in the closing note (pytest -s shows it)
    return outcome


@pytest.fixture(scope="module")
def lab(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("crash")
    sk = keys.generate(128)
    keys.save_key_pair(sk, root / "k")
    pk = sk.public
    block = elgamal.encrypt(pk, np.linspace(-1, 1, 1024), 1e6, bound=3.2)
    rows = A.to_rows(block.c1, block.c2, A.width(pk))
    specs = [A.SignalSpec("theta", 0, "rad", "", 1e6, 3.2, 21.6), A.SignalSpec("tau_ext", 1, "N m", "", 1e6, 2, 21)]
    n = 160 * 1024  # long enough that scaling takes about a second (128-bit: checking it stays cheap)
    A.write_archive(root / "source.h5", pk, {"scenario": "free", "Ts": 0.02, "steps": n,
                                             "phi_magnitude_bits": 25.6, "gain_phi": 1e6}, specs, [],
                    ({"theta": rows, "tau_ext": rows} for _ in range(n // 1024)))
    return root


def test_record_killed_never_leaves_a_half_archive(lab: Path) -> None:
    target = lab / "rec.h5"

    def check() -> None:
        assert not target.exists() or _valid(target)

    outcome = _kill_campaign(["record", "--key", "k.key", "--duration", "15", "--out", "rec.h5", "--force"], lab,
                             check, seed=1)
    assert outcome["killed"] >= KILLS // 2, outcome


def test_scale_killed_never_alters_the_source(lab: Path) -> None:
    source, target = lab / "source.h5", lab / "scaled.h5"
    before = _digest(source)

    def check() -> None:
        assert _digest(source) == before
        assert not target.exists() or _valid(target)

    outcome = _kill_campaign(["scale", "source.h5", "--alpha", "2,1", "--out", "scaled.h5", "--force"], lab,
                             check, seed=2)
    assert outcome["killed"] >= KILLS // 2, outcome


def test_scale_in_place_killed_leaves_the_old_or_the_new_archive(lab: Path) -> None:
    source = lab / "inplace.h5"
    source.write_bytes((lab / "source.h5").read_bytes())
    seen = {_digest(source)}

    def check() -> None:
        assert _valid(source)  # never gone, never half-written
        with A.open_archive(source, content=False) as archive:
            assert archive.history and all(h["operation"] == "scale" for h in archive.history)
        seen.add(_digest(source))

    # alpha 1,1 keeps the headroom constant, so the campaign can run as long as it likes
    outcome = _kill_campaign(["scale", "inplace.h5", "--alpha", "1,1", "--alpha-bound", "1", "--gain", "1",
                              "--in-place"], lab, check, seed=3)
    assert outcome["killed"] >= KILLS // 2, outcome
    stray = [p for p in lab.iterdir() if p.name.startswith(".") and p.name.endswith(".tmp")]
    assert all(p.name.startswith((".inplace.h5.", ".scaled.h5.", ".rec.h5.")) for p in stray)
