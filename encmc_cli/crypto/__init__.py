"""ElGamal over the quadratic-residue subgroup of a safe prime: groups, public and secret keys (each its own
module), key files, sealing, the encoding of eq. (1)-(2) and ciphertext arrays; fast/ holds the speed-ups."""
