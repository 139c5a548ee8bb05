"""Write tests/data/one-axis-loops.npz: what the built-in one-axis arm's saving and loading loops compute, so that
a rebuilt loop can be held to them bit for bit (tests/loops/test_one_axis_regression.py).

The values were first written by the one-axis loops of encmc 0.x before they were folded into the loop over
``robots.Robot`` (issue 33); rerunning this script on a later encmc must write the same arrays (the test is
that check). Each case is a scenario of the paper's arm run for 3 s (the contact cases meet the block near
2 s): saving runs in plaintext, encrypted, and through the simulated network (delay, jitter, loss); loading
runs of one encrypted recording, encrypted, through the network, unencrypted on the plant side (Remark 2), and
of the recording cut in contact (the follower then starts at rest on the block). The key is a fixed 128-bit one (the paper's size; test data only, it guards
nothing): the encoding moves each value to the nearest element of the group's subgroup (crypto.encoding), so
the decoded values depend on p. Everything but the wall times is stored.

Run: python tests/data/make_one_axis_loops.py  (a minute)
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from gmpy2 import mpz, powmod

from encmc_cli.crypto.groups import group_from_integers
from encmc_cli.crypto.public import PublicKey, short_exponent_bits
from encmc_cli.crypto.secret import SecretKey
from encmc_cli.loops.loading import replay_archive
from encmc_cli.loops.recording import record_session
from encmc_cli.loops.saving import run_saving
from encmc_cli.memory.reader import open_archive
from encmc_cli.memory.splice import cut_archive
from encmc_cli.sim.scenarios import get_scenario

TARGET = Path(__file__).resolve().parent / "one-axis-loops.npz"

#: The simulated network of the network cases (delay and jitter within the free loop's margin).
#: The values were recorded under encmc 0.5's rule, zero current in a missed slot (faults.on_miss=zero).
NETWORK = {"network.delay": 0.002, "network.jitter": 0.0005, "network.loss": 0.05, "network.seed": 3,
           "faults.on_miss": "zero"}


#: The fixed test key: a 128-bit safe prime p, g = 4, and a secret exponent s.
P, G, S = 337428791479125926749477847022081699719, 4, 0x5D1B0A3C9E72F4E1


def fixed_key() -> SecretKey:
    """The test key (P, G, S)."""
    group = group_from_integers("fresh", P, G)
    return SecretKey(PublicKey(group, powmod(group.g, mpz(S), group.p), short_exponent_bits(group)), mpz(S))


def _first(traces: Any) -> Any:
    """A run's trace of its one joint (the loops return one trace per joint, or the one-axis loop's one)."""
    return traces[0] if isinstance(traces, list) else traces


def saving_cases(key: Any) -> dict[str, Any]:
    """name -> trace of each saving case."""
    contact = get_scenario("scaling-contact").override({"duration": 3.0})
    free = get_scenario("free").override({"duration": 3.0})
    return {
        "saving-plain": _first(run_saving(contact)),
        "saving-encrypted": _first(run_saving(contact, key)),
        "saving-network-plain": _first(run_saving(free.override(NETWORK))),
        "saving-network-encrypted": _first(run_saving(contact.override(NETWORK), key)),
    }


def loading_cases(key: Any, folder: Path) -> dict[str, Any]:
    """name -> replay result of each loading case, all of one encrypted recording of the contact scenario."""
    contact = get_scenario("scaling-contact").override({"duration": 3.0})
    source, cut = folder / "contact.h5", folder / "cut.h5"
    record_session(contact, key, source, force=True)
    out = {}
    with open_archive(source) as archive:
        out["loading-encrypted"] = replay_archive(contact, key, archive)
    with open_archive(source) as archive:
        out["loading-network"] = replay_archive(contact.override(NETWORK), key, archive)
    with open_archive(source) as archive:
        out["loading-plaintext"] = replay_archive(contact, key, archive, plaintext=True)
    with open_archive(source) as archive:
        cut_archive(archive, 2.4, None, cut, force=True)  # the block is met near 2 s: the cut starts in contact
    with open_archive(cut) as archive:
        out["loading-cut"] = replay_archive(contact.override({"duration": 0.6}), key, archive)
    return out


def arrays(key: Any) -> dict[str, np.ndarray]:
    """Every case's signals (but wall) and counters, as ``case/signal`` arrays."""
    out: dict[str, np.ndarray] = {}
    for name, trace in saving_cases(key).items():
        for signal in trace.names:
            if signal != "wall":
                out[f"{name}/{signal}"] = trace[signal]
        out[f"{name}/psi_error"] = trace.psi_error
    with tempfile.TemporaryDirectory() as folder:
        for name, result in loading_cases(key, Path(folder)).items():
            for signal in result.trace.names:
                if signal != "wall":
                    out[f"{name}/{signal}"] = result.trace[signal]
            for metric in ("controller_misses", "network_misses"):
                out[f"{name}/{metric}"] = np.array(result.metrics[metric])
    return out


if __name__ == "__main__":
    values = arrays(fixed_key())
    np.savez_compressed(TARGET, **values)
    print(TARGET, len(values), "arrays")
