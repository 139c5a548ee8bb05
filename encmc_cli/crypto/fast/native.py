"""The optional C extension (``_rowmath.c``), loaded once; ``rowmath`` is None where setup.py could not build it.

``reads_mpz`` says whether its Dec+ may read gmpy2's mpz objects in place: the layout it assumes (gmpy2.h's
MPZ_Object) is checked on a known value first, so a gmpy2 that changed its layout makes encmc slower, never
wrong.
"""

from __future__ import annotations

from gmpy2 import mpz

try:  # built by setup.py where a C compiler and GMP's header exist; optional
    from encmc_cli.crypto.fast import _rowmath as rowmath
except ImportError:  # pragma: no cover - depends on the machine that installed encmc
    rowmath = None

reads_mpz: bool = bool(rowmath is not None and rowmath.bind_mpz(mpz, mpz(2**64 + 5)))


def loop_arithmetic() -> str:
    """Which implementation the encrypted loop's plant side uses, for ``encmc selfcheck`` and the benchmarks."""
    if rowmath is None:
        return "Python (C extension not built)"
    dec = "Dec+ in C" if reads_mpz else "Dec+ in Python (gmpy2's mpz layout not recognised)"
    return f"C extension ({rowmath.built_with()}): fixed-base powers, {dec}"
