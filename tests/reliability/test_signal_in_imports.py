"""A signal at any moment of the start-up, made deterministic: an import hook sends SIGTERM (or SIGINT) to the
process itself just as a given module is about to load, or from inside a ``__set_name__`` while the module's
classes are being made, where Python 3.11 wraps the KeyboardInterrupt into a RuntimeError ("Error calling
__set_name__ on 'Field' instance 'sensing' in 'Scenario'", seen once under load as a traceback from ``encmc
scale``). Whatever the moment: one line, the signal's exit code, nothing written."""

from __future__ import annotations

import signal
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import record_lab

#: Runs ``encmc ARGS`` (through the console entry point) with a hook that signals the process when ``MODULE`` loads.
HARNESS = r'''
import dataclasses, importlib.abc, os, signal, sys
module, moment, signum = sys.argv[1], sys.argv[2], int(sys.argv[3])

def fire():
    os.kill(os.getpid(), signum)  # the handler runs at the next instruction: here, inside the import

class Hook(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name != module:
            return None
        sys.meta_path.remove(self)
        if moment == "find":
            fire()
        else:  # the first dataclass field made after this point: inside type.__new__'s __set_name__ calls
            real = dataclasses.Field.__set_name__
            def set_name(field, owner, attribute):
                dataclasses.Field.__set_name__ = real
                fire()
                return real(field, owner, attribute)
            dataclasses.Field.__set_name__ = set_name
        return None

sys.meta_path.insert(0, Hook())
sys.argv = ["encmc", *sys.argv[4:]]
from encmc_cli.entry import main
main()
'''


@pytest.fixture(scope="module")
def lab(tmp_path_factory) -> Path:
    return record_lab(tmp_path_factory.mktemp("imports"))


@pytest.mark.parametrize("module, moment", [
    ("encmc_cli.cli.app", "find"),  # the first of the command line's modules
    ("numpy", "find"),
    ("encmc_cli.sim.scenarios", "find"),
    ("encmc_cli.sim.scenarios", "set_name"),  # the case seen: a RuntimeError wrapping the KeyboardInterrupt
    ("h5py", "find"),  # loaded by the command itself, after the start-up
    ("encmc_cli.memory.edits", "find"),
])
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_signal_during_any_import_is_one_line_and_writes_nothing(lab: Path, module: str, moment: str,
                                                                   sig: signal.Signals) -> None:
    target = lab / "o.h5"
    target.unlink(missing_ok=True)
    proc = subprocess.run([sys.executable, "-c", HARNESS, module, moment, str(int(sig)),
                           "scale", "a.h5", "--alpha", "2", "--out", "o.h5"],
                          cwd=lab, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 128 + sig, (proc.returncode, proc.stderr)
    assert "Traceback" not in proc.stderr and "internal error" not in proc.stderr, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error:") and "interrupted" in lines[0], proc.stderr
    assert "nothing was written" in lines[0]
    assert not target.exists() and not [p for p in lab.iterdir() if p.name.startswith(".o.h5.")]
