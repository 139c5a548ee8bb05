"""Keys: generating, saving and loading the plant side's key pair (ElGamal, or the lattice scheme's), and the
self-check of a key and of this installation."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any, Union

import numpy as np

from encmc_cli.api.options import KeyFile, Passphrase, PathLike
from encmc_cli.crypto import keyfiles
from encmc_cli.crypto.public import SECURE_BITS, PublicKey
from encmc_cli.crypto.secret import SecretKey
from encmc_cli.errors import ParameterError, WeakKeyWarning
from encmc_cli.memory.provenance import Signer, load_signer

__all__ = ["KeyLike", "MIN_BITS", "MAX_BITS", "check_bits", "generate_key", "generate_lattice_key", "save_key",
           "load_key", "load_lattice_key", "load_lattice_public_key", "load_public_key", "make_randomness", "seal_key", "unseal_key", "secret_key", "signer", "selfcheck"]

#: A secret key, the path of its file, or its file with the passphrase that unseals it.
KeyLike = Union[SecretKey, PathLike, KeyFile]

#: Key sizes :func:`generate_key` accepts (bits of p).
MIN_BITS, MAX_BITS = 64, 16384


def warn_if_weak(bits: int) -> None:
    """A :class:`WeakKeyWarning` for a key below SECURE_BITS (for reproducing the paper only)."""
    if bits < SECURE_BITS:
        warnings.warn(f"a {bits}-bit key is breakable and is for reproducing the paper only; use «bits» "
                      f"{SECURE_BITS} or more for anything real", WeakKeyWarning, stacklevel=3)


def check_bits(bits: int) -> None:
    """Refuse a key size outside [MIN_BITS, MAX_BITS] before any work.

    Parameters
    ----------
    bits : int
        Bit length of the safe prime p.
    """
    if isinstance(bits, bool) or not isinstance(bits, int) or not MIN_BITS <= bits <= MAX_BITS:
        raise ParameterError(f"«bits» {bits} is out of range", f"choose {MIN_BITS} to {MAX_BITS} (2048 or more "
                             "for real use)")


def generate_key(bits: int = 2048, group: str | None = None, full_exponents: bool = False) -> SecretKey:
    """Generate an ElGamal key pair over a safe-prime group (nothing is written; see :func:`save_key`).

    Parameters
    ----------
    bits : int
        Bit length of the safe prime p; 2048, 3072 and 4096 use the RFC 7919 groups (instant), other sizes a
        fresh safe prime. Below 2048 bits the key is breakable and a :class:`WeakKeyWarning` says so.
    group : str, optional
        ``"ffdhe2048"``, ``"ffdhe3072"``, ``"ffdhe4096"`` or ``"fresh"`` (default: named where one exists).
    full_exponents : bool
        Exponents as long as q instead of twice the security level.

    Returns
    -------
    SecretKey
        The key pair (its public part is ``.public``).

    Examples
    --------
    >>> import encmc_cli as encmc
    >>> key = encmc.generate_key(bits=2048)
    >>> key.public.group.name
    'ffdhe2048'
    """
    check_bits(bits)
    warn_if_weak(bits)
    from encmc_cli.crypto.secret import generate

    return generate(bits, group, short_exponents=not full_exponents)


def generate_lattice_key(parameters: str = "ckks-8192") -> Any:
    """Generate a lattice (CKKS) key pair: post-quantum, and additive (nothing is written; see :func:`save_key`).

    Parameters
    ----------
    parameters : str
        The parameter set (:data:`encmc_cli.crypto.lattice.params.PARAMETER_SETS`), 128-bit secure by the
        Homomorphic Encryption Standard's tables.

    Returns
    -------
    LatticeSecretKey
        The key pair (its public part, with the evaluation keys, is ``.public``).

    Examples
    --------
    >>> import encmc_cli as encmc
    >>> key = encmc.generate_lattice_key()
    >>> key.public.params.slots
    4096
    """
    from encmc_cli.crypto.lattice.secret import generate

    return generate(parameters)


def load_lattice_key(path: PathLike, passphrase: Passphrase = None) -> Any:
    """Read a lattice secret key file (refused if others can read it); its seed gives the whole key pair. (ElGamal's
    :func:`load_key` refuses a lattice key in one line, so that no command takes one it cannot use.)

    Parameters
    ----------
    path : str or path
        ``PREFIX.key`` of ``encmc keygen --scheme lattice``, or PREFIX.
    passphrase : bytes or callable, optional
        What unseals a sealed seed (a function is called only for a sealed file).

    Returns
    -------
    LatticeSecretKey
        The secret key, with its public key and evaluation keys as ``.public``.
    """
    from encmc_cli.crypto.lattice.keyfiles import load_lattice_secret_key

    return load_lattice_secret_key(keyfiles.resolve_key_file(path, ".key"), passphrase)


def load_lattice_public_key(path: PathLike) -> Any:
    """Read a lattice public key file: its parameters checked against the standard, its material against its
    fingerprint.

    Parameters
    ----------
    path : str or path
        The ``PREFIX.pub`` file, or its prefix.

    Returns
    -------
    LatticePublicKey
        The public key with its evaluation keys.
    """
    from encmc_cli.crypto.lattice.publicfile import load_lattice_public_key as load

    return load(keyfiles.resolve_key_file(path, ".pub"))


def save_key(key: Any, prefix: PathLike, force: bool = False,
             passphrase: Passphrase = None) -> tuple[Path, Path]:
    """Write ``PREFIX.pub`` and ``PREFIX.key`` (mode 0600; the secret sealed under ``passphrase`` if given).

    Parameters
    ----------
    key : SecretKey or LatticeSecretKey
        The key pair to write (ElGamal's, or the lattice scheme's: its seed, and the public material).
    prefix : str or path
        The files' common name: PREFIX.pub and PREFIX.key.
    force : bool
        Overwrite existing key files.
    passphrase : bytes or callable, optional
        Seal the secret exponent under it (scrypt and AES-GCM); a function that returns it is called only once
        both names are known to be free (so that a prompt never comes before a refusal).

    Returns
    -------
    (Path, Path)
        The public and the secret key file.

    Examples
    --------
    >>> import encmc_cli as encmc, tempfile, pathlib
    >>> folder = pathlib.Path(tempfile.mkdtemp())
    >>> pub, sec = encmc.save_key(encmc.generate_key(), folder / "lab")
    >>> oct(sec.stat().st_mode & 0o777)
    '0o600'
    """
    if getattr(key, "scheme", "elgamal") != "elgamal":
        from encmc_cli.crypto.lattice.keyfiles import save_lattice_key_pair

        return save_lattice_key_pair(key, prefix, force=force, passphrase=passphrase)
    return keyfiles.save_key_pair(key, prefix, force=force, passphrase=passphrase)


def load_key(path: PathLike, passphrase: Passphrase = None) -> SecretKey:
    """Read and validate a secret key file (``PREFIX.key``, or ``PREFIX``); refused if others can read it.

    Parameters
    ----------
    path : str or path
        The key file, or its prefix.
    passphrase : bytes or callable, optional
        The passphrase of a sealed key, or a function that returns it (called only if the file is sealed).

    Returns
    -------
    SecretKey
        The key pair.

    Examples
    --------
    >>> import encmc_cli as encmc, tempfile, pathlib
    >>> folder = pathlib.Path(tempfile.mkdtemp())
    >>> _ = encmc.save_key(encmc.generate_key(), folder / "lab")
    >>> encmc.load_key(folder / "lab").public.group.bits
    2048
    """
    key = keyfiles.load_secret_key(keyfiles.resolve_key_file(path, ".key"), passphrase=passphrase)
    warn_if_weak(key.public.group.bits)
    return key


def seal_key(path: PathLike, passphrase: Passphrase, current: Passphrase = None) -> Path:
    """Seal an existing secret key file under ``passphrase``: the same key (its public file and every archive of
    it stay valid), s sealed (scrypt and AES-GCM), the file replaced atomically with mode 0600.

    Parameters
    ----------
    path : str or path
        The secret key file (``PREFIX.key``, or ``PREFIX``).
    passphrase : bytes or callable
        The passphrase to seal it under, or a function that returns it (called once the key is read).
    current : bytes or callable, optional
        The passphrase the file is sealed under now, if it is (to change a passphrase).

    Returns
    -------
    Path
        The key file.

    Examples
    --------
    >>> import encmc_cli as encmc, tempfile, pathlib
    >>> folder = pathlib.Path(tempfile.mkdtemp())
    >>> _ = encmc.save_key(encmc.generate_key(), folder / "lab")
    >>> encmc.seal_key(folder / "lab.key", b"correct horse").name
    'lab.key'
    >>> encmc.load_key(folder / "lab", b"correct horse").public.group.name
    'ffdhe2048'
    """
    if passphrase is None:
        raise ParameterError("sealing needs a «passphrase»", "give one (unseal_key writes the key in the clear)")
    target = keyfiles.resolve_key_file(path, ".key")
    keyfiles.reseal_secret_key(target, passphrase, current)
    return target


def unseal_key(path: PathLike, passphrase: Passphrase) -> Path:
    """Write a sealed secret key file's s in the clear again (the same key; mode 0600, replaced atomically).

    Parameters
    ----------
    path : str or path
        The sealed secret key file (``PREFIX.key``, or ``PREFIX``).
    passphrase : bytes or callable
        Its passphrase, or a function that returns it.

    Returns
    -------
    Path
        The key file.
    """
    target = keyfiles.resolve_key_file(path, ".key")
    keyfiles.reseal_secret_key(target, None, passphrase)
    return target


def load_public_key(path: PathLike) -> PublicKey:
    """Read and validate a public key file (``PREFIX.pub``; a secret key file gives its public part).

    Parameters
    ----------
    path : str or path
        The key file, or its prefix.

    Returns
    -------
    PublicKey
        The public key.

    Examples
    --------
    >>> import encmc_cli as encmc, tempfile, pathlib
    >>> folder = pathlib.Path(tempfile.mkdtemp())
    >>> key = encmc.generate_key()
    >>> _ = encmc.save_key(key, folder / "lab")
    >>> encmc.load_public_key(folder / "lab.pub").fingerprint == key.public.fingerprint
    True
    """
    return keyfiles.load_public_key(keyfiles.resolve_key_file(path, ".pub"))


def make_randomness(key: PublicKey | PathLike, out: PathLike, seconds: float, rate: float, joints: int = 1,
                    force: bool = False) -> dict[str, Any]:
    """Make the encryption randomness of a session ahead of it: a file of (g^r, h^r, h^-r) triples for ``key``
    (its public key is enough), as many as a recording of ``joints`` joints uses in ``seconds`` at ``rate`` Hz
    (9 encryptions per joint, arm and step), for ``Loop(randomness=out)`` (``record --randomness``).

    The file is as secret as the secret key (h^r unmasks the ciphertext made with it): it is written mode 0600,
    each triple is used at most once, even across a crash or a kill, and zeroed on disk before it is used
    (:mod:`encmc_cli.crypto.fast.stored`).

    Parameters
    ----------
    key : PublicKey, str or path
        The public key (or its key file, or the secret key's file: its public part is read).
    out : str or path
        The file to write.
    seconds : float
        Seconds of session the randomness is for.
    rate : float
        The session's sampling rate in Hz.
    joints : int
        Joints of the arms (1 to 64).
    force : bool
        Overwrite an existing file.

    Returns
    -------
    dict
        ``path``, ``triples``, ``bytes`` (the file's size), ``seconds`` (the time it took to make).

    Examples
    --------
    >>> import encmc_cli as encmc, tempfile, pathlib
    >>> folder = pathlib.Path(tempfile.mkdtemp())
    >>> key = encmc.generate_key()
    >>> encmc.make_randomness(key.public, folder / "ahead.rnd", seconds=0.1, rate=50)["triples"]
    90
    """
    import time

    from encmc_cli.crypto.fast import stored

    pk = key if isinstance(key, PublicKey) else load_public_key(key)
    for name, value in (("seconds", seconds), ("rate", rate)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value < float("inf"):
            raise ParameterError(f"«{name}» {value} is out of range", "give a positive number")
    if isinstance(joints, bool) or not isinstance(joints, int) or not 1 <= joints <= 64:
        raise ParameterError(f"«joints» {joints} is out of range", "give 1 to 64")
    count = int(np.ceil(seconds * stored.encryptions_per_second(rate, joints)))
    started = time.perf_counter()
    path = stored.make(pk, out, count, force=force)
    return {"path": str(path), "triples": count, "bytes": path.stat().st_size,
            "seconds": round(time.perf_counter() - started, 3)}


def secret_key(key: KeyLike, lattice: bool = False) -> Any:
    """``key`` itself, or read from its file (unsealed with its passphrase, where a :class:`KeyFile` gives one).

    Parameters
    ----------
    key : SecretKey, LatticeSecretKey, path or KeyFile
        The key, its file, or its file and passphrase.
    lattice : bool
        Whether the caller takes a lattice key too (else such a key is refused in one line, naming its scheme).

    Returns
    -------
    SecretKey or LatticeSecretKey
        The key pair.
    """
    if isinstance(key, SecretKey):
        return key
    if getattr(key, "scheme", None) == "ckks":
        if not hasattr(key, "decrypt"):
            raise ParameterError("«key» is a lattice public key; this needs the secret key", "pass the .key file")
        if not lattice:
            raise ParameterError("this takes an ElGamal key, and «key» is a lattice (ckks) key",
                                 "pass an ElGamal key, or a command that takes lattice keys")
        return key
    path, passphrase = (key.path, key.passphrase) if isinstance(key, KeyFile) else (key, None)
    if lattice:
        from encmc_cli.crypto.lattice.publicfile import key_scheme

        if key_scheme(keyfiles.resolve_key_file(path, ".key")) == "ckks":
            return load_lattice_key(path, passphrase)
    return load_key(path, passphrase)


def signer(sign_key: Signer | PathLike | None) -> Signer | None:
    """A signing function: ``sign_key`` itself where it is one, else read from its file."""
    if sign_key is None or callable(sign_key):
        return sign_key
    return load_signer(Path(sign_key))


def selfcheck(key: KeyLike, trials: int = 20) -> dict[str, Any]:
    """Check a key and this installation end to end (Enc/Dec, ⊗, Dec+ on random data; the C arithmetic against
    the reference path).

    Parameters
    ----------
    key : SecretKey, path or KeyFile
        The key to check.
    trials : int
        Random trials of each operation (1 to 10000).

    Returns
    -------
    dict
        ``"ok"`` says whether all agreed; the other keys, what each check found.

    Examples
    --------
    >>> import encmc_cli as encmc
    >>> encmc.selfcheck(encmc.generate_key(), trials=2)["ok"]
    True
    """
    from encmc_cli.api.selfcheck import run_selfcheck

    if isinstance(trials, bool) or not isinstance(trials, int) or not 1 <= trials <= 10000:
        raise ParameterError(f"«trials» {trials} is out of range", "choose 1 to 10000")
    return run_selfcheck(secret_key(key), trials)
