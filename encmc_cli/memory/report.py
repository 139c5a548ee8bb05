"""What a reader may know of an archive without any key, as JSON-able data (``encmc inspect --json``, and the
text the command line renders from it): format, key, session, signals with their headroom, history and the
checks run so far."""

from __future__ import annotations

import dataclasses
from typing import Any

from encmc_cli.memory.format import Check, SignalSpec
from encmc_cli.memory.reader import DAMAGE, Archive

__all__ = ["archive_report", "headroom_after_controller"]


def headroom_after_controller(archive: Archive, spec: SignalSpec) -> float:
    """Bits of plaintext space left for a signal of ``spec`` once replay multiplies in Enc(Φ): log2 q minus the
    signal's and Φ's magnitude bounds (negative: the product could overflow)."""
    phi_bits = float(archive.session.get("phi_magnitude_bits", 0.0))
    return archive.public_key.group.log2_q - spec.magnitude_bits - phi_bits


def archive_report(archive: Archive) -> dict[str, Any]:
    """The report of ``archive`` (opened, its checks run as far as they went). Metadata too damaged to read (a
    failed check stopped before it) leaves the path and the checks only, and a failed check "report" where no
    check has said yet why the file cannot be read."""
    try:
        return _report(archive)
    except DAMAGE as exc:
        if not archive.checks or archive.checks[-1].ok:  # nothing said yet why this file cannot be read
            archive.checks.append(Check("report", False, f"unreadable metadata ({type(exc).__name__})"))
        return {"path": str(archive.path), "checks": [dataclasses.asdict(c) for c in archive.checks]}


def _report(archive: Archive) -> dict[str, Any]:
    report: dict[str, Any] = {"path": str(archive.path), "checks": [dataclasses.asdict(c) for c in archive.checks],
                              "format": archive.format, "format_version": archive.format_version}
    pk = archive.public_key
    if pk is not None:
        report["key"] = {"group": pk.group.name, "bits": pk.group.bits, "fingerprint": pk.fingerprint}
    if archive.session:
        report["session"] = archive.session
    if archive.signals and pk is not None:
        report["signals"] = [
            {**dataclasses.asdict(spec), "headroom_bits": pk.group.log2_q - spec.magnitude_bits,
             "headroom_after_controller_bits": headroom_after_controller(archive, spec)}
            for spec in archive.signals.values()]
    report["history"] = archive.history
    return report
