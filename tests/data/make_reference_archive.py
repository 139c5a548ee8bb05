"""Write tests/data/reference-vN.h5 for this encmc's format version N: a 1-second free-motion archive (from
version 3 on, retimed by β = 2, so that the reference holds the two-term signals version 3 introduced; from
version 4 on, of the yaw-and-pitch arm, so that it holds the per-joint signals version 4 introduced).

Run once per format version (python tests/data/make_reference_archive.py) and commit the result; with
``--lattice``, tests/data/reference-v5.h5: the lattice scheme's packed archive (format version 5) of the same
1-second free motion, retimed by β = 2 (one level spent, the edit's entry chained to the recording's). The two files
here were rewritten object by object with HDF5 1.8-1.10 object versions when encmc 0.3 set those bounds (their
content, digests and signatures unchanged), so that HDF5 1.10's h5dump reads them too. The secret key
is generated in memory and discarded: the archive carries only the public key, as every archive does.
"""

from __future__ import annotations

from pathlib import Path

import sys
import tempfile

from encmc_cli.crypto.secret import generate
from encmc_cli.loops.recording import record_session
from encmc_cli.memory.format import VERSION
from encmc_cli.memory.reader import open_archive
from encmc_cli.memory.retime import retime_archive
from encmc_cli.sim.scenarios import get_scenario

HERE = Path(__file__).resolve().parent
TARGET = HERE / f"reference-v{VERSION}.h5"

def make_lattice_reference() -> None:
    from encmc_cli.crypto.lattice.secret import generate as generate_lattice
    from encmc_cli.memory.packed import PACKED_VERSION, open_packed_archive
    from encmc_cli.memory.packed_maps import retime_packed

    key = generate_lattice()  # discarded: the archive holds its fingerprint and primes only
    target = HERE / f"reference-v{PACKED_VERSION}.h5"
    with tempfile.TemporaryDirectory() as folder:
        source = Path(folder) / "source.h5"
        record_session(get_scenario("free").override({"duration": 1.0}), key, source, force=True)
        with open_packed_archive(source) as archive:
            metrics = retime_packed(archive, 2.0, key.public, target, force=True)
    print(target, metrics["steps"], metrics["content_digest"])


if __name__ == "__main__" and "--lattice" in sys.argv:
    make_lattice_reference()
elif __name__ == "__main__":
    key = generate(128)
    with tempfile.TemporaryDirectory() as folder:
        source = Path(folder) / "source.h5"
        scenario = get_scenario("arm2-free" if VERSION >= 4 else "free").override({"duration": 1.0})
        result = record_session(scenario, key, source, force=True)
        with open_archive(source) as archive:
            metrics = retime_archive(archive, 2.0, TARGET, force=True)
    print(TARGET, metrics["steps"], metrics["content_digest"])
