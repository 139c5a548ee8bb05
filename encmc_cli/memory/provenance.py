"""Tamper evidence for the edit history: entries chained by digests, optionally signed with Ed25519.

ElGamal is malleable by design (that is what makes scaling possible), so anyone holding an archive can also
alter it without the content digest noticing: they can recompute it. The chain and the signatures are what an
alteration cannot recompute without the signer's key:

- every history entry stores ``prev_entry_digest``, the SHA-256 of the previous entry (its attributes as
  canonical JSON, signature included, and its datasets' bytes), and ``data_digest``, the SHA-256 of the signals'
  ciphertext data as that edit left them;
- a signed entry stores ``signer`` (the raw Ed25519 public key, hex) and ``signature`` (hex) over the entry's
  canonical bytes without ``signature``.

Only the newest entry's ``data_digest`` can be checked against the data (older ones describe earlier versions);
an unsigned archive stays valid, it just proves nothing about who wrote it.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable
from typing import Any
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from encmc_cli.errors import ArchiveError, EncmcError, ParameterError
from encmc_cli.infra.atomic import atomic_outputs, key_prefix
from encmc_cli.infra.safefiles import read_checked
from encmc_cli.memory.format import attrs_json, plain, set_attr

Signer = Callable[[bytes], tuple[str, str]]  # message -> (signer public key hex, signature hex)
_UNSIGNED = ("signature",)


def entry_bytes(group: h5py.Group, skip: tuple[str, ...] = ()) -> bytes:
    """Canonical bytes of a history entry: its attributes as canonical JSON and each dataset's SHA-256."""
    parts = [attrs_json(group, skip).encode()]
    for name in sorted(group):
        data = np.ascontiguousarray(group[name][()]).tobytes()
        parts.append(f"\n{name}:{hashlib.sha256(data).hexdigest()}".encode())
    return b"".join(parts)


def entry_digest(group: h5py.Group) -> str:
    return hashlib.sha256(entry_bytes(group)).hexdigest()


def data_digest(signal_hashes: list[str]) -> str:
    """SHA-256 over the signals' ciphertext-data digests, in signal order."""
    return hashlib.sha256("\n".join(signal_hashes).encode()).hexdigest()


def manifest(f: h5py.File, signal_hashes: list[str]) -> str:
    """Everything a reader uses to decode, check or replay the archive, as canonical JSON (format version 2):
    the format and version, the public key's fields (fingerprint included), every session attribute (Ts,
    steps, scenario, Φ's magnitude bound, …), every signal's attributes (unit, gain, bound, magnitude bits, …)
    and the digest of the ciphertext data. Stored in the newest history entry, so that its signature covers it;
    a reader recomputes it from the file and compares."""
    return _manifest_text(f, data_digest(signal_hashes))


def _manifest_text(f: h5py.File, digest: str) -> str:
    signals = f["signals"]
    body = {
        "format": plain(f.attrs.get("format")),
        "format_version": plain(f.attrs.get("format_version")),
        "key": {k: plain(v) for k, v in sorted(f["key"].attrs.items())},
        "session": {k: plain(v) for k, v in sorted(f["session"].attrs.items())},
        "signals": {name: {k: plain(v) for k, v in sorted(signals[name].attrs.items())} for name in sorted(signals)},
        "data_digest": digest,
    }
    return json.dumps(body, sort_keys=True, allow_nan=True)


def _signature(entry: h5py.Group, attrs: dict) -> str:
    """The entry's signature: "unsigned", "valid" (by its ``signer``) or "INVALID"."""
    if "signature" not in attrs:
        return "unsigned"
    try:
        Ed25519PublicKey.from_public_bytes(bytes.fromhex(str(attrs.get("signer", "")))).verify(
            bytes.fromhex(str(attrs["signature"])), entry_bytes(entry, _UNSIGNED))
    except (InvalidSignature, ValueError):
        return "INVALID"
    return "valid"


def newest_entry_report(history: h5py.Group, trusted: list[str]) -> EntryReport | None:
    """The newest entry's signature and manifest, checked before any signal data is read: its manifest against
    the file's metadata with the data digest it names (which the data is checked against later, with the chain);
    None without entries. :func:`history_failure` of it says what is wrong, as of the whole history."""
    names = sorted(history)
    if not names:
        return None
    entry = history[names[-1]]
    attrs = {k: plain(v) for k, v in entry.attrs.items()}
    metadata = None
    if "manifest" in attrs:
        try:
            named = json.loads(str(attrs["manifest"])).get("data_digest")
        except (ValueError, AttributeError):
            named = None
        metadata = isinstance(named, str) and attrs["manifest"] == _manifest_text(history.file, named)
    status, signer = _signature(entry, attrs), str(attrs.get("signer", ""))
    return EntryReport(len(names) - 1, str(attrs.get("operation", "?")), True, None, status, signer,
                       status == "valid" and signer in trusted, metadata)


def seal_entry(history: h5py.Group, name: str, signal_hashes: list[str], sign: Signer | None) -> None:
    """Chain the newest entry to its predecessor and to the data, store the manifest of the archive's metadata
    (:func:`manifest`), and sign it all if a signer is given."""
    names = sorted(history)
    entry = history[name]
    previous = names.index(name) - 1
    set_attr(entry, "prev_entry_digest", entry_digest(history[names[previous]]) if previous >= 0 else "")
    set_attr(entry, "data_digest", data_digest(signal_hashes))
    set_attr(entry, "manifest", manifest(history.file, signal_hashes))
    if sign is not None:
        public_hex, _ = sign(b"")  # learn the signer's key first: it is part of what is signed
        set_attr(entry, "signer", public_hex)
        set_attr(entry, "signature", sign(entry_bytes(entry, _UNSIGNED))[1])


# ------------------------------------------------------------------------------------------- signing keys


def generate_signing_key(prefix: str | os.PathLike[str], force: bool) -> tuple[Path, Path]:
    """PREFIX.sign (PKCS#8 PEM, 0600) and PREFIX.sign.pub (raw public key, hex)."""
    prefix = key_prefix(prefix, "alice")
    for suffix in (".sign.pub", ".sign"):  # --out alice.sign means alice (as keygen's --out k.key means k)
        if prefix.name.endswith(suffix) and prefix.name != suffix:
            prefix = prefix.with_name(prefix.name[: -len(suffix)])
            break
    private = Ed25519PrivateKey.generate()
    key_path, pub_path = prefix.with_name(prefix.name + ".sign"), prefix.with_name(prefix.name + ".sign.pub")
    pem = private.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                serialization.NoEncryption())
    raw = private.public_key().public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    with atomic_outputs([key_path, pub_path], force=force, modes=[0o600, 0o644]) as (key_tmp, pub_tmp):
        key_tmp.write_bytes(pem)  # a pair or nothing
        pub_tmp.write_text(raw.hex() + "\n")
    return key_path, pub_path


def load_signer(path: Path) -> Signer:
    """An Ed25519 signing key file (PREFIX.sign): a regular file of this user's, mode 0600, checked before read."""
    raw = read_checked(Path(path), "signing key", True, EncmcError, "create one with 'encmc signkey'")
    try:
        private = serialization.load_pem_private_key(raw, password=None)
    except (ValueError, TypeError, OSError):
        raise EncmcError(f"{path} is not an Ed25519 signing key", "create one with 'encmc signkey'") from None
    if not isinstance(private, Ed25519PrivateKey):
        raise EncmcError(f"{path} is not an Ed25519 signing key", "create one with 'encmc signkey'")
    public_hex = private.public_key().public_bytes(serialization.Encoding.Raw,
                                                   serialization.PublicFormat.Raw).hex()
    return lambda message: (public_hex, private.sign(message).hex())


def load_trusted(path: Path) -> str:
    """A trusted signer: the hex public key written by 'encmc signkey' (PREFIX.sign.pub)."""
    raw = read_checked(Path(path), "trusted key", False, EncmcError, "give a PREFIX.sign.pub file")
    try:
        text = raw.decode("utf-8").strip()
        Ed25519PublicKey.from_public_bytes(bytes.fromhex(text))
    except (ValueError, OSError, UnicodeDecodeError):
        raise EncmcError(f"{path} is not an Ed25519 public key", "give a PREFIX.sign.pub file") from None
    return text


# ------------------------------------------------------------------------------------------- verification


@dataclass(frozen=True)
class EntryReport:
    index: int
    operation: str
    chained: bool  # prev_entry_digest matches the previous entry
    data: bool | None  # newest entry only: data_digest matches the data
    signature: str  # "unsigned", "valid", "INVALID"
    signer: str
    trusted: bool
    # newest entry only: its manifest matches the archive's metadata; None: no manifest (format version 1, where
    # a signature covers the entry only: "metadata not signed")
    metadata: bool | None = None

    def failure(self, newest: bool, trusted_required: bool) -> str | None:
        """Why this entry breaks the archive's integrity (or, with trusted keys required, its trust), or None."""
        if self.signature == "INVALID":
            return "its signature is INVALID"
        if self.data is False:
            return "its data digest does not match the data"
        if not self.chained:
            return "it is not chained to the entry before it"
        if self.metadata is False:
            return "its manifest does not match the archive's metadata (gains, bounds, Ts or the key were altered)"
        if newest and trusted_required:
            if self.signature == "unsigned":
                return "it is not signed (a trusted signature is required)"
            if not self.trusted:
                return f"it is signed by {self.signer[:16]}…, which is not a trusted key"
            if self.metadata is None:
                return "its signature does not cover the metadata (format version 1: metadata not signed)"
        return None


def history_failure(path: str | os.PathLike[str], entries: list[EntryReport],
                    trusted_required: bool = False) -> ArchiveError | None:
    """The first break in the verified history ``entries`` (:func:`verify_history`) of the archive at ``path`` as
    the error to report, or None if it is intact; with ``trusted_required``, also the newest entry's lack of a
    valid trusted signature over the manifest."""
    for e in entries:
        what = e.failure(e is entries[-1], trusted_required)
        if what is not None:
            return ArchiveError(f"{path}: history entry {e.index} ({e.operation}): {what}", _fix(e))
    if trusted_required and not entries:
        return ArchiveError(f"{path}: the archive has no history entry to verify", "restore it from a copy")
    return None


def _fix(e: EntryReport) -> str:
    """What to do about entry ``e``'s failure: a damaged or altered entry needs a good copy; an intact one that
    fails only the trust check needs a trusted signature (there is no signer to trust where nothing signed it)."""
    if e.failure(True, False) is not None:
        return "restore the archive from a copy"
    if e.signature == "valid" and e.metadata is not None:
        return ("if you know the key that signed it as its editor's, trust it (--trust ITS.sign.pub); else restore "
                "the archive from a copy")
    return "use a copy whose newest edit was signed (--sign-key) by a key you trust"


def verify_history(history: h5py.Group, signal_hashes: list[str], trusted: list[str]) -> list[EntryReport]:
    names = sorted(history)
    reports = []
    for n, name in enumerate(names):
        entry = history[name]
        attrs = {k: plain(v) for k, v in entry.attrs.items()}
        expected_prev = entry_digest(history[names[n - 1]]) if n else ""
        chained = attrs.get("prev_entry_digest") == expected_prev
        newest = n == len(names) - 1
        data = attrs.get("data_digest") == data_digest(signal_hashes) if newest else None
        metadata = None
        if newest and "manifest" in attrs:
            metadata = attrs["manifest"] == manifest(history.file, signal_hashes)
        status, signer = _signature(entry, attrs), str(attrs.get("signer", ""))
        reports.append(EntryReport(n, str(attrs.get("operation", "?")), chained, data, status, signer,
                                   status == "valid" and signer in trusted, metadata))
    return reports


# ------------------------------------------------------------------------------------------- trust


def check_provenance(opened: Any, trusted: list[str], pin: str | None,
                     content: Callable[[], None] | None = None) -> None:
    """The trust checks of an open archive of any version (ElGamal's :class:`Archive`, the lattice scheme's
    PackedArchive): with ``trusted`` (signers' public keys, hex), with ``pin``, or where the history carries a
    signature, the newest entry first (before ``content``, the content's own checks, where they remain), then the
    whole chain; raises the one-line ArchiveError of the first failure."""
    if pin is not None and opened.version != pin:  # another version: refused on what it is, before any data
        raise _pin_failure(opened, [], pin)
    verifying = bool(trusted) or pin is not None or opened.signed
    if verifying:
        failure = opened.newest_entry_failure(trusted)
        if failure is not None:
            raise failure
    if content is not None:
        content()
    if verifying:
        entries = opened.provenance(trusted)
        failure = history_failure(opened.path, entries, trusted_required=bool(trusted))
        if failure is None and pin is not None:
            failure = _pin_failure(opened, entries, pin)
        if failure is not None:
            raise failure


def _pin_failure(archive: Any, entries: list[EntryReport], pin: str) -> ArchiveError | None:
    """Why ``archive`` is not the pinned version (its version differs, or, its history verified as ``entries``,
    its newest entry binds no metadata), or None."""
    version = archive.version or ""
    if version != pin:
        return ArchiveError(f"{archive.path} is the version {version[:16]}…, not the pinned {pin[:16]}…",
                            "find the version you pinned (a copy, or the memory it was stored on), or check this "
                            "one (encmc inspect --verify) and pin it instead")
    if not entries or entries[-1].metadata is not True:  # format version 1: the entry does not bind the metadata
        return ArchiveError(f"{archive.path} cannot be pinned: its newest entry has no manifest of the metadata",
                            "pin an archive whose newest edit this encmc made (every edit writes the manifest; "
                            "a scale by α = (1, 1) changes nothing else)")
    return None


def check_pin(pin: str | None) -> str | None:
    """``pin`` as a version's digest: 64 hex digits (what ``inspect`` prints as the version), case ignored."""
    if pin is None:
        return None
    text = pin.strip().lower()
    if len(text) != 64 or any(c not in "0123456789abcdef" for c in text):
        raise ParameterError(f"«pin» {pin[:80]!r} is not a version digest",
                             "give the 64 hex digits that 'encmc inspect' prints as the archive's version")
    return text
