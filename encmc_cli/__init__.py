"""encmc: encrypted motion-copying (Takanashi, Teranishi, Kogiso, "Secure Motion-Copying via Homomorphic
Encryption").

The public API (:mod:`encmc_cli.api`), from a key to a replay (this is the example; the README and the API's
docstrings point here)::

    import encmc_cli as encmc
    key = encmc.generate_key(bits=2048)
    encmc.save_key(key, "lab")                       # lab.key (mode 0600) and lab.pub; encmc.load_key("lab.key")
    rec = encmc.record(key, "contact", out="c.h5")   # the paper's 15-s contact session, seeded from secrets
    arc = encmc.open_archive("c.h5")                 # keyless: metadata, checks, history
    encmc.scale("c.h5", alpha=(1, 2), out="c2.h5")   # keyless: the same motion, twice the force
    rep = encmc.replay("c2.h5", key)
    print(rep.metrics["tau_env_ratio"])              # follower's force / (2 x the leader's): about 1
    fig = rep.plot()                                 # panels (e)-(h); rec.plot() gives (a)-(d)

Options that travel together are small dataclasses: ``encmc.Outputs(path, force, plot, pdf)``,
``encmc.Loop(realtime=True, ...)``, ``encmc.Remote(controller="tcp://HOST:PORT", controller_key=..., ...)``,
``encmc.Trust(keys, pin)``, ``encmc.EditOptions(force, sign_key, trust)``, ``encmc.KeyFile(path, passphrase)``.

The names are loaded on first use (PEP 562), so that importing one role's package, e.g. the controller side or
the memory, loads nothing of the others: that is what keeps the secret key out of their reach.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.4.0"

#: Public name -> the module that defines it.
_API = {
    **{name: "encmc_cli.api" for name in (
        "generate_key", "generate_lattice_key", "save_key", "load_key", "load_lattice_key",
        "load_lattice_public_key", "load_public_key", "seal_key", "unseal_key", "record", "scale",
        "retime", "cut", "concat", "blend", "smooth", "replay", "open_archive", "export", "inspect", "list_archives", "list_robots",
        "selfcheck", "make_randomness",
        "scenarios", "build_scenario", "study_delay", "study_quantization", "KeyFile", "Remote", "Outputs", "Loop",
        "Trust", "EditOptions")},
    **{name: "encmc_cli.results" for name in ("Result", "Recording", "Scaling", "Edit", "Replay")},
    **{name: "encmc_cli.errors" for name in (
        "EncmcError", "KeyFileError", "ArchiveError", "CiphertextError", "PlaintextOverflowError",
        "ParameterError", "EncmcWarning", "WeakKeyWarning")},
    "Trace": "encmc_cli.loops.trace",
    "Archive": "encmc_cli.memory.reader",
    "Scenario": "encmc_cli.sim.scenarios",
    "SecretKey": "encmc_cli.crypto.secret",
    "PublicKey": "encmc_cli.crypto.public",
}

__all__ = ["__version__", *sorted(_API)]


def __getattr__(name: str) -> Any:
    module = _API.get(name)
    if module is None:
        raise AttributeError(f"module 'encmc_cli' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # the next access is a plain attribute
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_API))
