"""The role boundary of the paper's fig. 2, held by tests rather than by comments.

The controller side and the memory must not be able to reach a secret key: importing either (in a fresh
interpreter) may load no module that defines the secret-key type or reads a secret key file, and arithmetic with
s happens in the secret key's own module only.
"""

from __future__ import annotations

import ast
import json
import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

import encmc_cli
import encmc_cli.memory

PACKAGE = Path(encmc_cli.__file__).parent
MEMORY_MODULES = sorted(f"encmc_cli.memory.{m.name}" for m in pkgutil.iter_modules(encmc_cli.memory.__path__))
#: Modules that hold, define or read a secret key, by name (the check below also finds them by content).
SECRET_MODULES = {"encmc_cli.crypto.secret", "encmc_cli.crypto.keyfiles", "encmc_cli.crypto.keyseal",
                  "encmc_cli.roles.plant", "encmc_cli.api", "encmc_cli.loops.saving", "encmc_cli.loops.loading",
                  "encmc_cli.loops.arms", "encmc_cli.crypto.lattice.secret", "encmc_cli.crypto.lattice.keyfiles"}
#: The plant side's own machinery, which the controller side and the memory never load: the fast Dec+, which
#: decrypts with the secret key's hints. (The fast encryptor's pool is not in it: the memory encrypts with a public
#: key too, retime's weights.)
PLANT_ONLY_MODULES = {"encmc_cli.crypto.fast.decplus"}

_PROBE = """
import importlib, inspect, json, sys
for name in sys.argv[1:]:
    importlib.import_module(name)
found = []
for name, module in sorted(sys.modules.items()):
    if not name.startswith("encmc_cli") or module is None:
        continue
    for attr, value in vars(module).items():
        defined_here = getattr(value, "__module__", None) == name
        if defined_here and inspect.isclass(value) and value.__name__ in ("SecretKey", "LatticeSecretKey"):
            found.append(f"{name} defines {value.__name__}")
        if defined_here and inspect.isfunction(value) and value.__name__ in ("load_secret_key",
                                                                              "load_lattice_secret_key"):
            found.append(f"{name} reads secret key files")
print(json.dumps({"loaded": sorted(m for m in sys.modules if m.startswith("encmc_cli")), "found": found}))
"""


def _loaded_after_import(*names: str) -> dict:
    proc = subprocess.run([sys.executable, "-c", _PROBE, *names], capture_output=True, text=True, check=True)
    return json.loads(proc.stdout)


@pytest.mark.parametrize("names", [("encmc_cli.roles.controller",), tuple(MEMORY_MODULES), ("encmc_cli.memory",),
                                   ("encmc_cli.net.controller_service",),
                                   ("encmc_cli.net.memory_service", "encmc_cli.memory.edits"),
                                   ("encmc_cli.crypto.lattice.ckks", "encmc_cli.crypto.lattice.params",
                                    "encmc_cli.crypto.lattice.publicfile", "encmc_cli.roles.lattice_controller")],
                         ids=["controller", "memory-modules", "memory-package", "controller-service", "memory-service",
                              "lattice-controller"])
def test_controller_side_and_memory_load_nothing_that_holds_a_secret_key(names: tuple[str, ...]) -> None:
    seen = _loaded_after_import(*names)
    assert not seen["found"], seen["found"]
    assert not SECRET_MODULES & set(seen["loaded"]), sorted(SECRET_MODULES & set(seen["loaded"]))
    assert not PLANT_ONLY_MODULES & set(seen["loaded"]), sorted(PLANT_ONLY_MODULES & set(seen["loaded"]))
    assert set(names) <= set(seen["loaded"])  # the probe did import what it was asked to


@pytest.mark.parametrize("kind", ["controller", "memory"])
def test_a_service_process_loads_nothing_that_holds_a_secret_key(kind: str) -> None:
    """`encmc serve KIND` loads only the serve commands (cli/commands.py's table): what the process loads, up to the
    service's own modules and what they load when they work (writing, scaling), holds no secret key."""
    probe = (f"import sys; from encmc_cli.cli.commands import register; register(['serve', '{kind}']); "
             "import encmc_cli.net.memory_service, encmc_cli.net.controller_service, encmc_cli.memory.edits, "
             "encmc_cli.memory.writer, encmc_cli.memory.reader, encmc_cli.net.transport; "
             "print('\\n'.join(sys.modules))")
    loaded = set(subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                                check=True).stdout.split())
    assert "encmc_cli.cli.serve" in loaded and "encmc_cli.net.memory_service" in loaded
    assert not SECRET_MODULES & loaded, sorted(SECRET_MODULES & loaded)


@pytest.mark.parametrize("names", [("encmc_cli.roles.controller",), ("encmc_cli.net.controller_service",)])
def test_the_controller_side_loads_no_plant_side_machinery(names: tuple[str, ...]) -> None:
    """Enc's randomness pool (it holds r ahead of use) and Dec+ (hints c1^-s) are the plant side's: the controller
    side imports the fast steps' module for its products, and loads neither (that module names them for its type
    annotations only)."""
    loaded = set(_loaded_after_import(*names)["loaded"])
    assert "encmc_cli.crypto.fast.steps" in loaded  # the controller side's own fast step is there
    assert not {"encmc_cli.crypto.fast.pool", "encmc_cli.crypto.fast.decplus"} & loaded, sorted(loaded)


def test_the_probe_would_find_a_secret_key() -> None:
    """The check above can fail: importing the plant side loads the secret key's module, and the probe sees it."""
    seen = _loaded_after_import("encmc_cli.roles.plant")
    assert "encmc_cli.crypto.secret defines SecretKey" in seen["found"]
    seen = _loaded_after_import("encmc_cli.crypto.keyfiles")
    assert "encmc_cli.crypto.keyfiles reads secret key files" in seen["found"]
    seen = _loaded_after_import("encmc_cli.crypto.lattice.keyfiles")
    assert {"encmc_cli.crypto.lattice.secret defines LatticeSecretKey",
            "encmc_cli.crypto.lattice.keyfiles reads secret key files"} <= set(seen["found"])


def test_memory_covers_every_module_of_the_package() -> None:
    assert {"encmc_cli.memory.format", "encmc_cli.memory.reader", "encmc_cli.memory.writer",
            "encmc_cli.memory.edits", "encmc_cli.memory.provenance", "encmc_cli.memory.export"} <= set(MEMORY_MODULES)


def _uses_of_s(path: Path) -> list[int]:
    """Lines where ``something.s`` (the secret exponent) is read."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    return [node.lineno for node in ast.walk(tree) if isinstance(node, ast.Attribute) and node.attr == "s"]


def _powmod_calls(path: Path) -> list[int]:
    """Lines that call gmpy2's powmod (every exponentiation with s would be one)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    return [node.lineno for node in ast.walk(tree) if isinstance(node, (ast.Attribute, ast.Name))
            and (getattr(node, "attr", None) or getattr(node, "id", None)) == "powmod"]


def _modules_where(find) -> dict[str, list[int]]:
    return {str(path.relative_to(PACKAGE)): lines for path in sorted(PACKAGE.rglob("*.py")) if (lines := find(path))}


def test_arithmetic_with_s_lives_in_the_secret_key_module_only() -> None:
    """Only the secret key's module reads s to compute with it; its file module reads it only to write it to disk
    (hex, or sealed). Exponentiations elsewhere have public exponents: r (public.py encrypts) and the group
    checks (groups.py)."""
    readers = _modules_where(_uses_of_s)
    assert set(readers) <= {"crypto/secret.py", "crypto/keyfiles.py"}, readers
    assert "crypto/secret.py" in readers
    powmods = _modules_where(_powmod_calls)
    assert set(powmods) <= {"crypto/secret.py", "crypto/public.py", "crypto/groups.py"}, powmods
    assert "crypto/secret.py" in powmods


def test_importing_the_package_loads_no_role() -> None:
    """``import encmc_cli`` is light (the API is loaded on first use), so a role's import stays its own."""
    seen = _loaded_after_import("encmc_cli")
    assert seen["loaded"] == ["encmc_cli"]


def test_reading_a_scenario_loads_no_cryptography() -> None:
    """The simulation is plain data and physics: no gmpy2, no C extension, no worker processes, no HDF5."""
    probe = ("import sys, encmc_cli.sim.scenarios, encmc_cli.sim.stability; "
             "print(sorted(m for m in sys.modules if m.split('.')[0] in ('encmc_cli', 'gmpy2', 'h5py')))")
    loaded = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout
    assert "gmpy2" not in loaded and "h5py" not in loaded and "encmc_cli.crypto" not in loaded
    assert "encmc_cli.infra.workers" not in loaded and "encmc_cli.sim.scenarios" in loaded
