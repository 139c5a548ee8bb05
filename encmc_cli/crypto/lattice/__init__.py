"""The lattice scheme beside ElGamal: CKKS (Cheon, Kim, Kim and Song) over Microsoft SEAL, through TenSEAL's
``sealapi`` (SEAL's own API); believed post-quantum, and additive, so that archives pack many steps into one
ciphertext and edits that add (blend, smoothing, retiming) need no key.

- :mod:`.params`: the parameter sets and their check against the Homomorphic Encryption Standard.
- :mod:`.ckks`: the public key with its evaluation keys, packed encryption, the evaluations (no secret).
- :mod:`.secret`: the secret key (a seed), decryption with noise flooding (the plant side's only).
- :mod:`.keyfiles`: the key files.

Why CKKS and not BFV: measured here at N = 8192, a BFV product of two ciphertexts takes 25 ms and its
relinearization 7 ms, so the controller's Enc(Φ)·Enc(ξ) alone exceeds a 20-ms period; CKKS's takes a few.
CKKS is approximate, and its decryptions leak the secret key where an adversary sees them beside their
ciphertexts; docs/guide/security.md gives the argument for the loop (the plant side decrypts only ciphertexts it
computed itself, and floods every decryption).
"""
