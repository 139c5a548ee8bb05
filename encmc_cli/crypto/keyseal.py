"""The secret key at rest: s sealed under a passphrase with scrypt and AES-256-GCM (pyca/cryptography).

The sealed form replaces the field ``s`` of a key file by ``s_sealed`` = {kdf, salt, n, r, p, cipher, nonce,
ciphertext}, all hex or integers. The key's fingerprint is the AEAD's associated data, so a sealed s cannot be
moved under another public key unnoticed. scrypt's cost (n = 2^15, r = 8, p = 1: ~0.1 s and 32 MiB) is
stored, so it can be raised later without breaking old files; a file may ask for at most
:data:`SCRYPT_MAX_MEMORY` (256 MiB of scrypt's 128 n r bytes) and p <= 4, so that a crafted key file cannot
make encmc allocate gigabytes or spin for minutes.
"""

from __future__ import annotations

import os
from typing import Any

from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives.ciphers.aead import AESGCM
from cryptography.hazmat.primitives.kdf.scrypt import Scrypt

from encmc_cli.errors import KeyFileError

SCRYPT_N, SCRYPT_R, SCRYPT_P = 2**15, 8, 1
#: The largest scrypt cost a sealed key may ask for: memory 128 n r bytes, and parallelism p.
SCRYPT_MAX_MEMORY, SCRYPT_MAX_P = 256 << 20, 4


def _kek(passphrase: bytes, salt: bytes, n: int, r: int, p: int) -> bytes:
    return Scrypt(salt=salt, length=32, n=n, r=r, p=p).derive(passphrase)


def seal(secret: int, passphrase: bytes, fingerprint: str) -> dict[str, Any]:
    """The sealed form of s (see the module docstring)."""
    if not passphrase:
        raise KeyFileError("the passphrase is empty", "choose a passphrase, or write the key without one")
    salt, nonce = os.urandom(16), os.urandom(12)
    raw = secret.to_bytes((secret.bit_length() + 7) // 8, "big")
    box = AESGCM(_kek(passphrase, salt, SCRYPT_N, SCRYPT_R, SCRYPT_P)).encrypt(nonce, raw, fingerprint.encode())
    return {"kdf": "scrypt", "salt": salt.hex(), "n": SCRYPT_N, "r": SCRYPT_R, "p": SCRYPT_P,
            "cipher": "aes-256-gcm", "nonce": nonce.hex(), "ciphertext": box.hex()}


def unseal(sealed: Any, passphrase: bytes, fingerprint: str, source: str, field: str = "s_sealed") -> int:
    """s from its sealed form (the key file's ``field``); a wrong passphrase (or an altered file) is a
    KeyFileError."""
    try:
        if sealed["kdf"] != "scrypt" or sealed["cipher"] != "aes-256-gcm":
            raise KeyFileError(f"{source}: unknown key protection {sealed['kdf']}/{sealed['cipher']}",
                               "this encmc reads scrypt/aes-256-gcm")
        n, r, p = (int(sealed[k]) for k in ("n", "r", "p"))
        # n < 2^(16 r) is RFC 7914's own bound (N < 2^(128 r / 8)), which OpenSSL enforces as a MemoryError
        if not (2 <= n and n & (n - 1) == 0 and 1 <= r and 1 <= p <= SCRYPT_MAX_P
                and 128 * n * r <= SCRYPT_MAX_MEMORY and n < 1 << (16 * r)):
            raise KeyFileError(f"{source}: scrypt parameters n={n}, r={r}, p={p} are beyond what encmc accepts "
                               f"(n a power of two below 2^(16 r), 128 n r <= {SCRYPT_MAX_MEMORY >> 20} MiB, "
                               f"p <= {SCRYPT_MAX_P})", "the file is corrupt or was crafted")
        salt, nonce, box = (bytes.fromhex(sealed[k]) for k in ("salt", "nonce", "ciphertext"))
        kek = _kek(passphrase, salt, n, r, p)
        raw = AESGCM(kek).decrypt(nonce, box, fingerprint.encode())
    except KeyFileError:
        raise
    except InvalidTag:
        raise KeyFileError(f"{source}: wrong passphrase (or the sealed key was altered)",
                           "give the passphrase the key was written with") from None
    except (KeyError, TypeError, ValueError, AttributeError):
        raise KeyFileError(f"{source}: field '{field}' is malformed", "the file is corrupt") from None
    except MemoryError:  # scrypt's memory within the bound above, but not available on this machine now
        raise KeyFileError(f"{source}: this machine has not the memory its scrypt parameters need ({128 * n * r >> 20} "
                           "MiB)", "free some memory, or re-seal the key with 'encmc seal' on a larger machine") from None
    return int.from_bytes(raw, "big")
