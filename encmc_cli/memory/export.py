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


#: What ``encmc export`` writes, by name: a table (.csv, .npz) or ROS 2 joint states (.mcap,
#: :mod:`encmc_cli.memory.joint_states`).
EXPORT_FORMATS = ("csv", "npz", "mcap")


def export_format(out: Path, file_format: str | None = None) -> str:
    """The format an export to ``out`` is written in: ``file_format`` where given (which ``out``'s suffix must then
    name too: a file's name says what it holds), else the one ``out``'s suffix names; refused, before any work,
    where neither names one of :data:`EXPORT_FORMATS`."""
    suffix = Path(out).suffix.lower()[1:]
    if file_format is None:
        if suffix not in EXPORT_FORMATS:
            raise ParameterError(f"cannot export to '{Path(out).name}'", "name the output .csv, .npz or .mcap")
        return suffix
    if file_format not in EXPORT_FORMATS:
        raise ParameterError(f"«file_format» {str(file_format)[:20]!r} is not a format encmc exports",
                             f"choose one of {', '.join(EXPORT_FORMATS)}")
    if suffix != file_format:
        raise ParameterError(f"«out» '{Path(out).name}' does not name a .{file_format} file",
                             f"name it {Path(out).stem}.{file_format}, or leave out «file_format»")
    return file_format
