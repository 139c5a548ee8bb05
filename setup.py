"""Only the optional C part of encmc; everything else is in pyproject.toml.

encmc_cli/crypto/fast/_montgomery.c and its parts (Montgomery products on fixed-width limb buffers: the controller
side's ⊗, Dec+, encryption, the randomness and `scale`) needs a C compiler with unsigned __int128 (gcc or clang on a
64-bit machine) and nothing else. Where it cannot be built, the build goes on without it and encmc runs the
same arithmetic in Python, much slower; `encmc selfcheck` says which one runs.
"""

import sys

from setuptools import Extension, setup

# -O3 and unrolling: the inner loops have a compile-time limb count (see the source); measured in benchmarks/
flags = [] if sys.platform == "win32" else ["-O3", "-funroll-loops"]
# one module from its parts (one job each, sharing montgomery.h; see _montgomery.c)
parts = ["_montgomery.c", "kernels.c", "encryption.c", "decplus.c", "scale.c"]
setup(ext_modules=[Extension("encmc_cli.crypto.fast._montgomery", [f"encmc_cli/crypto/fast/{part}" for part in parts],
                             depends=["encmc_cli/crypto/fast/montgomery.h"], extra_compile_args=flags,
                             optional=True)])
