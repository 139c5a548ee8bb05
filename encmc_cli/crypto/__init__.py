"""ElGamal over the quadratic-residue subgroup of a safe prime: groups, public and secret keys (each its own
module), key files, sealing, the encoding of eq. (1)-(2) and ciphertext arrays; fast/ holds the speed-ups.

What the roles need from a scheme
---------------------------------
This is the seam a second encryption scheme (the lattice one of the paper's future work) plugs into: these are
the operations the roles, the loops, the archive and the services need from ElGamal, and a second scheme must
offer each of them (the fast paths are optional; where the code still reaches past them, e.g. ``scale``'s row
products in :mod:`encmc_cli.crypto.fast.rowproduct`, that is ElGamal's fast path of "⊗ with a constant").

- **keygen**: a key pair of a size (:func:`secret.generate`, :class:`secret.SecretKey`); ``encmc keygen``.
- **the public key's identity and fields** (:class:`public.PublicKey`, its ``fingerprint``): the archive and
  the services name and check keys by them.
- **encrypt** an array of values with a gain and a declared bound (:func:`elgamal.encrypt`: eq. (1), then Enc):
  the plant side.
- **decrypt** an array (:func:`secret.decrypt`: Dec, then eq. (2)): the plant side only.
- **⊗ with a ciphertext** (:func:`elgamal.multiply`; :class:`elgamal.Multiplier` keeps Enc(Φ) ready for many
  products): the controller side.
- **⊗ with a constant**, for the keyless edits (a ciphertext of the constant, then ⊗): the memory's ``scale``.
- **Dec+ with hints** (:class:`fast.decplus.HintDecPlus`; a hint is the c1^(-s) the plant side keeps from its own
  encryptions): the plant side only.
- **headroom bookkeeping** (``CipherArray.gain`` and ``magnitude_bits``; ⊗ refuses a product that could leave
  the plaintext space): the controller side and the memory.
- **the row codec** (:meth:`CipherArray.rows`, :meth:`CipherArray.from_rows`: big-endian rows of one width, see
  archives/README.md): the archive and the network.
- **membership checks** of what came in (:func:`elgamal.first_invalid`, ``Field.first_outside``): the plant side
  and the reader.

A scheme's arrays are made on its own buffers by a public constructor (:meth:`CipherArray.from_limbs` for
ElGamal's limb buffers). The fast steps (:mod:`encmc_cli.crypto.fast.steps`: a plant side's send and receive, a
controller side's ⊗ without joining its operands) are strategies each role chooses once; a scheme without them
runs the reference path, with the same results.
"""
