"""Only the optional C part of encmc; everything else is in pyproject.toml.

The scale arithmetic (encmc_cli/crypto/_rowmath.c) needs a C compiler and GMP's header (Debian: libgmp-dev).
Where either is missing the build skips it and encmc uses the same arithmetic in Python, slower.
"""

from setuptools import Extension, setup

setup(ext_modules=[Extension("encmc_cli.crypto._rowmath", ["encmc_cli/crypto/_rowmath.c"], libraries=["gmp"],
                             optional=True)])
