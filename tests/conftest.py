"""Shared fixtures: real keys, generated at test time (no key material is committed)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, settings

from encmc_cli.crypto import secret

settings.register_profile(
    "ci", max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
settings.register_profile("dev", max_examples=60, deadline=None,
                          suppress_health_check=[HealthCheck.function_scoped_fixture])
settings.load_profile("ci" if os.environ.get("CI") else "dev")

# pytest-xdist's workers export COLUMNS=80 and LINES, which encmc honours for piped output: every encmc a test
# starts then sees the width it asks for (env={"COLUMNS": ...}), else the piped default, as from a script.
for _name in ("COLUMNS", "LINES"):
    os.environ.pop(_name, None)

# Run as a background job or under nohup, this process starts with SIGINT or SIGHUP ignored, and every encmc it
# starts would inherit that (encmc keeps an ignored signal ignored, as a background job expects): the tests that
# interrupt a command would then see it run to its end. A handler that does nothing keeps ignoring the signal
# here, and, unlike SIG_IGN, is not inherited: a program this process starts gets the signal's default.
def _still_ignored(signum: int, frame: object) -> None:
    pass


for _sig in (signal.SIGINT, signal.SIGHUP, signal.SIGTERM):
    if signal.getsignal(_sig) == signal.SIG_IGN:
        signal.signal(_sig, _still_ignored)


def pytest_xdist_auto_num_workers(config: pytest.Config) -> int:
    """``-n auto`` (pyproject's addopts): one test process per core this process may use, at most four (each
    test may start services and workers of its own); none on one core, where the tests run in this process."""
    from encmc_cli.infra.workers import available_cores

    cores = available_cores()
    return min(cores, 4) if cores > 1 else 0


@pytest.fixture(scope="session")
def sk128() -> secret.SecretKey:
    """A fresh 128-bit key: the paper's setting."""
    return secret.generate(128)


@pytest.fixture(scope="session")
def sk2048() -> secret.SecretKey:
    """An ffdhe2048 key with short exponents: the secure default."""
    return secret.generate(2048)


@pytest.fixture(params=[128, 2048], ids=["128bit", "2048bit"])
def sk(request: pytest.FixtureRequest, sk128: secret.SecretKey, sk2048: secret.SecretKey) -> secret.SecretKey:
    return sk128 if request.param == 128 else sk2048


def run_encmc(*args: str, cwd: Path | None = None, env: dict[str, str] | None = None,
              timeout: float = 600) -> subprocess.CompletedProcess[str]:
    """Run the installed console command as a user would (a real process, real files)."""
    exe = Path(sys.executable).with_name("encmc")
    command = [str(exe)] if exe.exists() else [sys.executable, "-m", "encmc_cli"]
    return subprocess.run([*command, *args], cwd=cwd, env={**os.environ, **(env or {})}, capture_output=True,
                          text=True, timeout=timeout)


def assert_one_line_error(proc: subprocess.CompletedProcess[str], *needles: str) -> None:
    """A user error: non-zero exit, no traceback, one 'error:' line that says what is wrong."""
    assert proc.returncode != 0, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr and "Traceback" not in proc.stdout, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.startswith("error:")]
    assert len(lines) == 1, proc.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]


def beside_weak_key_warnings(stderr: str) -> list[str]:
    """``stderr``'s lines but the warnings every use of a 128-bit key or archive gives (the tests' keys are the
    paper's 128 bits): what a test asserts is the rest, exactly."""
    weak = ("warning: a 128-bit key is breakable", "is encrypted under a 128-bit key, which is breakable")
    return [line for line in stderr.strip().splitlines()
            if not (line.startswith("warning:") and any(w in line for w in weak))]


def record_lab(root: Path) -> Path:
    """``root`` with a 128-bit key pair (lab.key, lab.pub) and a 0.2 s recording (a.h5), made by the command line."""
    assert run_encmc("keygen", "--bits", "128", "--out", "lab", cwd=root).returncode == 0
    assert run_encmc("record", "--key", "lab.key", "--duration", "0.2", "--out", "a.h5", cwd=root).returncode == 0
    return root


def write_long_archive(root: Path, steps: int) -> secret.SecretKey:
    """A 128-bit key pair ``root/k.*`` and ``root/source.h5``: ``steps`` rows of Enc(linspace) per signal, written
    straight by the memory's writer (no simulation: long archives in a second, for crash and signal tests)."""
    import numpy as np

    from encmc_cli.crypto import elgamal, keyfiles
    from encmc_cli.memory import format as fmt
    from encmc_cli.memory import writer

    sk = secret.generate(128)
    keyfiles.save_key_pair(sk, root / "k")
    pk = sk.public
    block = elgamal.encrypt(pk, np.linspace(-1, 1, 1024), 1e6, bound=3.2)
    rows = fmt.to_rows(block.c1, block.c2, fmt.width(pk))
    specs = [fmt.SignalSpec("theta", 0, "rad", "", 1e6, 3.2, 21.7), fmt.SignalSpec("tau_ext", 1, "N m", "", 1e6, 2, 21)]
    writer.write_archive(root / "source.h5", pk, {"scenario": "free", "Ts": 0.02, "steps": steps,
                                                 "phi_magnitude_bits": 25.6, "gain_phi": 1e6}, specs, [],
                         ({"theta": rows, "tau_ext": rows} for _ in range(steps // 1024)))
    return sk


def whole_products(ctrl, own, other):  # noqa: ANN001, ANN201
    """The full products Enc(Φ_e) ⊗ [own; other]_gather(e), both components, by the reference ⊗: what the controller
    side's second components complete to on the plant side (the tests of Dec+ from hints take whole products)."""
    from encmc_cli.crypto import elgamal

    return ctrl.phi * elgamal.concatenate([own, other])[ctrl.gather]
