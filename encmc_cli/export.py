"""Export: decrypt an archive with the secret key (the plant side's privilege) to CSV or NumPy.

Each stored signal is decoded with its own total gain (γ_ξ times γ_α for each scaling), so the result is in SI
units after any scaling. A key whose fingerprint differs from the archive's is refused before anything is read.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from encmc_cli.archive import Archive
from encmc_cli.atomic import atomic_output
from encmc_cli.crypto import elgamal
from encmc_cli.crypto.keys import SecretKey
from encmc_cli.errors import EncmcError, KeyFileError


def require_matching_key(archive: Archive, secret_key: SecretKey) -> None:
    if secret_key.public.fingerprint != archive.public_key.fingerprint:
        raise KeyFileError(
            f"the key (fingerprint {secret_key.public.fingerprint[:16]}…) is not the archive's "
            f"({archive.public_key.fingerprint[:16]}…)",
            "use the secret key the archive was recorded with",
        )


def decrypt_signals(archive: Archive, secret_key: SecretKey) -> dict[str, np.ndarray]:
    """{"t": ..., signal: values} for every stored signal, decrypted chunk by chunk."""
    require_matching_key(archive, secret_key)
    out: dict[str, np.ndarray] = {"t": np.arange(archive.steps) * float(archive.session["Ts"])}
    for name in archive.signals:
        parts = [elgamal.decrypt(secret_key, archive.cipher_array(name, c1, c2))
                 for _, c1, c2 in archive.chunks(name)]
        out[name] = np.concatenate(parts) if parts else np.zeros(0)
    return out


def export_archive(archive: Archive, secret_key: SecretKey, out: Path, force: bool = False) -> dict[str, Any]:
    """Write the decrypted signals to ``out`` (.csv or .npz), atomically."""
    data = decrypt_signals(archive, secret_key)
    units = {"t": "s", **{name: spec.unit for name, spec in archive.signals.items()}}
    write_table(out, data, units, force)
    return {"path": str(out), "steps": archive.steps, "columns": list(data), "units": units}


def write_table(out: Path, columns: dict[str, np.ndarray], units: dict[str, str] | None = None,
                force: bool = False) -> None:
    """Equal-length columns to .csv (header row) or .npz (plus a 'units' array), atomically."""
    suffix = out.suffix.lower()
    if suffix not in (".csv", ".npz"):
        raise EncmcError(f"cannot write '{out.name}'", "name the output .csv or .npz")
    with atomic_output(out, force=force) as tmp:
        if suffix == ".csv":
            np.savetxt(tmp, np.column_stack(list(columns.values())), delimiter=",", header=",".join(columns),
                       comments="", fmt="%.9g")
        else:
            with open(tmp, "wb") as f:
                np.savez(f, **columns, units=np.array([f"{k}:{v}" for k, v in (units or {}).items()]))
