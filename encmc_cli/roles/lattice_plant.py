"""The plant side on the lattice scheme: both arms' plant sides on one computer, every joint in one ciphertext.

Each step it packs ξ (:func:`~encmc_cli.roles.layout.lattice_row_blocks`), encrypts it, and, once the
controller side's product has come, computes the same product itself from the Enc(Φ) and Enc(ξ) it made and
compares the two ciphertexts in full: a controller side that deviates, re-randomizes or replays is refused
(:class:`~encmc_cli.errors.SafeStop`) before anything is decrypted, and what is decrypted is always the
ciphertext computed here, never one that came from outside (docs/guide/security.md: the lattice scheme). It
then decrypts the product (flooded) and sums each row's block into ψ, checked against its declared bounds.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from encmc_cli.crypto.lattice.secret import LatticeSecretKey
from encmc_cli.errors import ArchiveError, KeyFileError, SafeStop
from encmc_cli.roles.layout import LATTICE_ROW_SLOTS, lattice_row_blocks
from encmc_cli.roles.plant import DEVIATED, _check_bounds
from encmc_cli.sim.design import PSI_NAMES


#: The flooding of ψ's decryption: 2^7.6 times the relinearized product's own noise (2^-29.6, measured), and
#: small enough that the loop stays as close to its plaintext twin as the 128-bit ElGamal loop does (a flooding
#: of 2^-14 moved the follower by 13 mrad: the controller's state integrates it).
LOOP_FLOODING = 2.0 ** -22
#: The flooding of an export's decryption: 2^8 times a fresh archive block's noise (2^-32.3, measured).
EXPORT_FLOODING = 2.0 ** -24


class LatticePlantSide:
    """The plant sides of every joint of ``arms`` arms (both, in a recording; the follower's, in a replay):
    ``phis[j]`` is joint j's Φ (rows × columns of ξ, columns at most LATTICE_ROW_SLOTS), the same for every arm as
    in the ElGamal loop; ``psi_bounds[j]`` its ψ's bounds."""

    def __init__(self, secret_key: LatticeSecretKey, phis: list[np.ndarray], psi_bounds: list[np.ndarray],
                 arms: int = 2) -> None:
        self._secret_key = secret_key
        self.public = secret_key.public
        self.phis = [np.asarray(phi, dtype=float) for phi in phis]
        rows, cols = self.phis[0].shape
        if cols > LATTICE_ROW_SLOTS or any(phi.shape != (rows, cols) for phi in self.phis):
            raise ValueError(f"every joint's Φ must be {rows} x {cols}, at most {LATTICE_ROW_SLOTS} columns")
        self.rows, self.cols, self.joints, self.arms = rows, cols, len(self.phis), arms
        self.blocks = lattice_row_blocks(self.joints, rows, arms)
        if self.blocks.size * LATTICE_ROW_SLOTS > self.public.slots:
            raise ValueError(f"{self.joints} joints do not fit one ciphertext's {self.public.slots} slots")
        self.psi_bounds = np.stack([np.asarray(b, dtype=float) for b in psi_bounds])
        # the column of every slot of the packing, and its block: ξ_c lands in slot block + c
        self._columns = (self.blocks[..., None] + np.arange(cols)).reshape(-1)
        self._used = self.blocks.size * LATTICE_ROW_SLOTS
        packed = np.zeros(self._used)
        packed[self._columns] = np.stack([np.stack([phi] * arms) for phi in self.phis]).reshape(-1)
        # one product a step: both operands at the lowest level that allows it (a third less of everything)
        self.enc_phi = secret_key.encrypt_symmetric(packed, level=1)  # sent once to the controller side
        self._sent: Any = None
        self._expected: tuple[Any, bytes] | None = None
        self._ahead: tuple[Any, Any] | None = None  # the next step's Enc(0) and Enc(Φ)·Enc(0) (prepare)
        self._step: tuple[Any, Any] | None = None  # this step's Enc(Φ)·Enc(0) and the plaintext of its ξ

    def pack(self, xis: np.ndarray) -> np.ndarray:
        """ξ of every joint and arm ((joints, arms, cols)) repeated in each row's block."""
        xi = np.asarray(xis, dtype=float).reshape(self.joints, self.arms, 1, self.cols)
        packed = np.zeros(self._used)
        packed[self._columns] = np.broadcast_to(xi, (self.joints, self.arms, self.rows, self.cols)).reshape(-1)
        return packed

    def prepare(self) -> None:
        """The next step's randomness made ahead (in a period's idle time, on the wall clock): Enc(0) at the loop's
        level and its product with Enc(Φ), relinearized. A step then only adds its plaintext to the one (its
        Enc(ξ)) and finishes the other with a product by that plaintext (the product it expects): the same
        ciphertexts as encrypting and multiplying in the step, coefficient for coefficient
        (:meth:`~encmc_cli.crypto.lattice.ckks.LatticeEvaluator.finish_product`), in a third of the time. Each
        Enc(0) is used once; it is as secret as the key (what it adds to ξ is ξ's encryption noise)."""
        if self._ahead is None:
            zero = self._secret_key.encrypt_zero(1)
            self._ahead = (zero, self.public.tensor_relinearized(self.enc_phi, zero))

    def _encrypt(self, xis: np.ndarray) -> Any:
        """This step's Enc(ξ), from the randomness made ahead (or made now)."""
        self.prepare()
        (zero, zero_product), self._ahead = self._ahead, None
        plain = self.public.encode(self.pack(xis), like=zero)
        self._sent, self._step, self._expected = self.public.plus_plain(zero, plain), (zero_product, plain), None
        return self._sent

    def _honest(self) -> Any:
        """Enc(Φ)·Enc(ξ) of this step, as the controller side must return it, computed here."""
        zero_product, plain = self._step
        return self.public.finish_product(zero_product, self.enc_phi, plain)

    def phi_for_controller(self) -> Any:
        """Enc(Φ) as the controller side receives it: a copy, so that nothing it does reaches the one kept here."""
        return self.public.copy(self.enc_phi)

    def send(self, xis: np.ndarray) -> Any:
        """Enc(ξ) of this step, packed, as the controller side receives it: a copy; the original is kept here to
        check the reply with (a controller side that changed what it was given must not change the check)."""
        return self.public.copy(self._encrypt(xis))

    def send_bytes(self, xis: np.ndarray) -> bytes:
        """Enc(ξ) of this step as a controller service receives it, serialized; the plant side keeps the
        ciphertext itself. Not SEAL's seeded form, which would halve the bytes (115 KB for 235) but cannot be made
        from randomness made ahead and would cost the step 1.5 ms more on each side (the seed's expansion, and
        the ciphertext loaded back here, to compute with the same one as the service)."""
        return self.public.ciphertext_bytes(self._encrypt(xis))

    def expect(self) -> None:
        """The product the controller side must return, computed here while a service computes its own in
        another process (off the step's critical path), serialized for the comparison."""
        if self._sent is not None:
            honest = self._honest()
            self._expected = (honest, self.public.ciphertext_bytes(honest))

    def receive_bytes(self, reply: bytes) -> np.ndarray:
        """ψ from a controller service's reply (a serialized ciphertext): refused unless it is, byte for byte, the
        product computed here (:meth:`expect`); then that one is decrypted, as :meth:`receive` does."""
        if self._sent is None:
            raise SafeStop("xi", "this step's Enc(ξ) is not known to the plant side, so the controller side's "
                                 "product cannot be checked")
        if self._expected is None:
            self.expect()
        honest, data = self._expected
        self._sent = self._expected = None
        if not isinstance(reply, (bytes, bytearray, memoryview)) or bytes(reply) != data:
            raise SafeStop("products", DEVIATED)
        return self._psi(honest)

    def receive(self, reply: Any) -> np.ndarray:
        """ψ of every joint and arm ((joints, arms, rows)) from the controller side's Enc(Φ ⊙ ξ): refused unless it
        is the product computed here, in full; then decrypted (the one computed here) and summed row by row."""
        if self._sent is None:
            raise SafeStop("xi", "this step's Enc(ξ) is not known to the plant side, so the controller side's "
                                 "product cannot be checked")
        honest = self._honest()
        self._sent = None  # one reply a step: a second (replayed) one finds nothing to match
        if not self.public.same(reply, honest):
            raise SafeStop("products", DEVIATED)
        return self._psi(honest)

    def _psi(self, honest: Any) -> np.ndarray:
        """The product computed here, decrypted (flooded), each row's block summed, checked against the bounds."""
        values = self._secret_key.decrypt(honest, self._used, flooding=LOOP_FLOODING)
        psi = values.reshape(-1, LATTICE_ROW_SLOTS)[:, : self.cols].sum(axis=1).reshape(self.joints, self.arms,
                                                                                        self.rows)
        for j in range(self.joints):
            for arm in range(self.arms):
                _check_bounds(psi[j, arm], self.psi_bounds[j], PSI_NAMES)
        return psi


def decrypt_packed_signals(archive: Any, secret_key: LatticeSecretKey) -> dict[str, np.ndarray]:
    """{"t": ..., signal: values} of a packed archive (memory/packed.py), every block decrypted (flooded) and cut
    to the session's steps; refused unless ``secret_key`` is the archive's."""
    if secret_key.public.fingerprint != archive.fingerprint:
        raise KeyFileError(f"the key (fingerprint {secret_key.public.fingerprint[:16]}…) is not the archive's "
                           f"({archive.fingerprint[:16]}…)", "use the secret key the archive was recorded with")
    out: dict[str, np.ndarray] = {"t": np.arange(archive.steps) * float(archive.session["Ts"])}
    for name, spec in sorted(archive.signals.items(), key=lambda item: item[1].index):
        parts = []
        for data in archive.block_bytes(name):
            ct = secret_key.public.ciphertext_from_bytes(data)
            if secret_key.public.level(ct) != spec.levels:
                raise ArchiveError(f"{archive.path}: signal {name}'s ciphertexts are not at the level the archive "
                                   f"declares ({spec.levels})", "the archive was altered; restore it from a copy")
            parts.append(secret_key.decrypt(ct, spec.block_steps, flooding=EXPORT_FLOODING))
        values = np.concatenate(parts)[: archive.steps]
        # what a well-made archive decodes to stays within its declared bound; anything else was crafted, and
        # its decryption is not given out (a crafted ciphertext's decryption can reveal the key)
        if values.size and not float(np.max(np.abs(values))) <= spec.bound * (1 + 1e-6) + 1e-6:
            raise ArchiveError(f"{archive.path}: signal {name} decodes beyond its declared bound {spec.bound:g}",
                               "the archive was altered or made with another key; restore it from a copy")
        out[name] = values
    return out


def decrypt_packed_scalings(archive: Any, secret_key: LatticeSecretKey) -> dict[str, float]:
    """The total spatial scaling α per signal: the product of every scaling's Enc(α) in the archive's history
    (memory/packed_edits.scale_packed: per joint, α_x in the lower half of the slots and α_y in the upper),
    decrypted (the memory stores α encrypted only; the plant side may read it, it is the user's own input)."""
    if secret_key.public.fingerprint != archive.fingerprint:
        raise KeyFileError("the key is not the archive's", "use the secret key the archive was recorded with")
    total = {name: 1.0 for name in archive.signals}
    half = secret_key.public.slots // 2
    for entry in archive.history_entries:
        if entry.attrs.get("operation") != "scale":
            continue
        for name, spec in archive.signals.items():
            data = entry.ciphertexts.get(f"enc_alpha_{spec.joint}")
            if data is None:
                raise ArchiveError(f"{archive.path}: a scaling in its history lacks joint {spec.joint}'s Enc(α)",
                                   "the archive was altered; restore it from a copy")
            values = secret_key.decrypt(secret_key.public.ciphertext_from_bytes(bytes(data)), flooding=EXPORT_FLOODING)
            alpha = float(values[0] if name.split(".")[0] == "theta" else values[half])
            if not abs(alpha) <= float(entry.attrs.get("alpha_bound", 0.0)) * (1 + 1e-6):
                raise ArchiveError(f"{archive.path}: a scaling's Enc(α) decodes beyond its declared bound",
                                   "the archive was altered; restore it from a copy")
            total[name] *= alpha
    return total
