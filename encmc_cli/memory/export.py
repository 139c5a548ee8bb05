"""Tables out of encmc: equal-length columns of floats to CSV (with a header row) or NumPy's .npz (with units),
written atomically. What goes in is the caller's: decrypted signals (the plant side's privilege, see
:func:`encmc_cli.roles.plant.decrypt_signals`) or a replay's trace.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from encmc_cli.errors import ParameterError
from encmc_cli.infra.atomic import atomic_output

#: The file types a table may be written as.
TABLE_SUFFIXES = (".csv", ".npz")


def check_table_path(out: Path, doing: str = "write", fix: str = "name the output .csv or .npz") -> None:
    """Refuse, before any work, an output name that is not .csv or .npz ("cannot DOING 'NAME'; FIX")."""
    if Path(out).suffix.lower() not in TABLE_SUFFIXES:
        raise ParameterError(f"cannot {doing} '{Path(out).name}'", fix)


def write_table(out: Path, columns: dict[str, np.ndarray], units: dict[str, str] | None = None,
                force: bool = False) -> None:
    """Equal-length columns to .csv (header row) or .npz (plus a 'units' array), atomically, mode 0600: every table
    written here (export's, replay's) holds decrypted motion, which belongs with the secret key, not with the
    archive."""
    check_table_path(out)
    suffix = out.suffix.lower()
    with atomic_output(out, force=force, mode=0o600) as tmp:
        if suffix == ".csv":
            np.savetxt(tmp, np.column_stack(list(columns.values())), delimiter=",", header=",".join(columns),
                       comments="", fmt="%.9g")
        else:
            with open(tmp, "wb") as f:
                np.savez(f, **columns, units=np.array([f"{k}:{v}" for k, v in (units or {}).items()]))
