"""The hot arithmetic, made fast: fixed-base tables, the randomness pool and its worker, Dec+ from hints, the
products of scale, all on limb buffers (limbs.py), and the optional C part (_montgomery.c) that runs them
where it was built."""
