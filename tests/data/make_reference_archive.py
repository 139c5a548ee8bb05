"""Write tests/data/reference-vN.h5 for this encmc's format version N: a 1-second free-motion archive (from
version 3 on, retimed by β = 2, so that the reference holds the two-term signals version 3 introduced; from
version 4 on, of the yaw-and-pitch arm, so that it holds the per-joint signals version 4 introduced).

Run once per format version (python tests/data/make_reference_archive.py) and commit the result. The two files
here were rewritten object by object with HDF5 1.8-1.10 object versions when encmc 0.3 set those bounds (their
content, digests and signatures unchanged), so that HDF5 1.10's h5dump reads them too. The secret key
is generated in memory and discarded: the archive carries only the public key, as every archive does.
"""

from __future__ import annotations

from pathlib import Path

import tempfile

from encmc_cli.crypto.secret import generate
from encmc_cli.loops.recording import record_session
from encmc_cli.memory.format import VERSION
from encmc_cli.memory.reader import open_archive
from encmc_cli.memory.retime import retime_archive
from encmc_cli.sim.scenarios import get_scenario

HERE = Path(__file__).resolve().parent
TARGET = HERE / f"reference-v{VERSION}.h5"

if __name__ == "__main__":
    key = generate(128)
    with tempfile.TemporaryDirectory() as folder:
        source = Path(folder) / "source.h5"
        scenario = get_scenario("arm2-free" if VERSION >= 4 else "free").override({"duration": 1.0})
        result = record_session(scenario, key, source, force=True)
        with open_archive(source) as archive:
            metrics = retime_archive(archive, 2.0, TARGET, force=True)
    print(TARGET, metrics["steps"], metrics["content_digest"])
