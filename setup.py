"""Only the optional C part of encmc; everything else is in pyproject.toml.

encmc_cli/crypto/fast/_rowmath.c (the scale products, the fixed-base powers of the encryption randomness and the
plant side's Dec+) needs a C compiler and GMP's header (Debian: libgmp-dev). Where either is missing the build
skips it and encmc runs the same arithmetic in Python, slower (`encmc selfcheck` says which one runs).
"""

from setuptools import Extension, setup

setup(ext_modules=[Extension("encmc_cli.crypto.fast._rowmath", ["encmc_cli/crypto/fast/_rowmath.c"], libraries=["gmp"],
                             optional=True)])
