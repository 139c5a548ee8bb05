"""The hot arithmetic, made fast: fixed-base tables, the randomness pool and its worker, Dec+ from hints, the
products of scale, and the optional C extension (_rowmath.c) that runs them where it was built."""
