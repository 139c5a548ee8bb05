"""``encmc selfcheck``: a key and this installation checked end to end on random data.

- Enc, ⊗ and Dec+: Dec+(Enc(Φ) ⊗ Enc(ξ)) against Φ ξ for random 8x11 Φ and ξ, within the encoding's bound;
- the scale arithmetic (C or Python) against gmpy2, on random residues mod p;
- a few steps of the encrypted loop on the fast path (C where built) against the reference path, bit for bit.
"""

from __future__ import annotations

import secrets
import time
from typing import Any

import numpy as np
from gmpy2 import mpz

from encmc_cli.crypto import elgamal
from encmc_cli.crypto.fast import limbs, rowproduct
from encmc_cli.crypto.public import PublicKey
from encmc_cli.crypto.secret import SecretKey, dec_plus
from encmc_cli.loops.saving import run_saving
from encmc_cli.memory.format import width
from encmc_cli.roles.plant import LoopOptions
from encmc_cli.sim.scenarios import get_scenario

#: The random data's ranges and gain: ``|Φ| <= 50``, ``|ξ| <= 10``, γ = 10^6.
PHI_MAX, XI_MAX, GAIN = 50.0, 10.0, 1e6


def dec_plus_error(sk: SecretKey, trials: int) -> tuple[float, float]:
    """(largest ``|Dec+(Enc(Φ) ⊗ Enc(ξ)) - Φ ξ|`` over ``trials`` random pairs, the bound it must stay within)."""
    rng = np.random.default_rng()
    worst = 0.0
    for _ in range(trials):
        phi = rng.uniform(-PHI_MAX, PHI_MAX, size=(8, 11))
        xi = rng.uniform(-XI_MAX, XI_MAX, size=11)
        enc_phi = elgamal.encrypt(sk.public, phi, GAIN, bound=PHI_MAX)
        enc_xi = elgamal.encrypt(sk.public, xi, GAIN, bound=XI_MAX)
        worst = max(worst, float(np.max(np.abs(dec_plus(sk, enc_phi * enc_xi) - phi @ xi))))
    # Each product errs by at most (0.5 + shift) units of 1/γ in each factor; 11 terms of |Φ|<=50, |ξ|<=10.
    return worst, 11 * (PHI_MAX + XI_MAX) * (0.5 + 256) / GAIN


def loop_arithmetic_agrees(sk: SecretKey) -> bool:
    """A few steps of the contact session, fast path (C where built) against the reference path: bit for bit."""
    scenario = get_scenario("contact")
    scenario = scenario.override({"duration": 8 * scenario.Ts})
    fast = run_saving(scenario, sk, options=LoopOptions(worker=False))[0]
    reference = run_saving(scenario, sk, options=LoopOptions(fast=False))[0]
    return all(np.array_equal(fast[name], reference[name])
               for name in ("theta_l", "theta_f", "tau_hat_l", "tau_hat_f", "current_l", "current_f"))


def scale_arithmetic_agrees(pk: PublicKey, trials: int) -> bool:
    """The products ``scale`` computes (C or Python) against gmpy2's, on random residues mod p."""
    p, w = pk.group.p, width(pk)
    values = [mpz(secrets.randbelow(int(p))) for _ in range(8 * trials)]
    factor = mpz(secrets.randbelow(int(p)))
    raw = b"".join(int(v).to_bytes(w, "big") for v in values)
    return rowproduct.multiply_bytes(raw, factor, p, w) == b"".join(
        int(v * factor % p).to_bytes(w, "big") for v in values)


def run_selfcheck(sk: SecretKey, trials: int) -> dict[str, Any]:
    """All three checks; ``"ok"`` is True only if every one passed."""
    started = time.perf_counter()
    worst, tolerance = dec_plus_error(sk, trials)
    seconds = time.perf_counter() - started
    scale_ok = scale_arithmetic_agrees(sk.public, trials)
    loop_ok = loop_arithmetic_agrees(sk)
    return {"fingerprint": sk.public.fingerprint, "bits": sk.public.group.bits, "trials": trials,
            "max_error": worst, "tolerance": tolerance, "dec_plus_ok": worst <= tolerance,
            "ok": worst <= tolerance and scale_ok and loop_ok, "ms_per_trial": round(1e3 * seconds / trials, 2),
            "scale_arithmetic": rowproduct.arithmetic(), "scale_arithmetic_ok": scale_ok,
            "loop_arithmetic": limbs.arithmetic(), "loop_arithmetic_ok": loop_ok}
