"""Key files' JSON, whatever the scheme: format ``encmc-key`` version 1, read with the checks of
:func:`~encmc_cli.infra.safefiles.read_checked` (a secret file's owner and mode before a byte is read). Nothing
here holds or reads a secret key's value: the lattice scheme's public key files are read through it by the
controller side and the memory too."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from encmc_cli.errors import KeyFileError
from encmc_cli.infra.safefiles import MAX_BYTES, read_checked

KEY_FORMAT = "encmc-key"
KEY_VERSION = 1


#: A lattice public key carries its evaluation keys (a few MB); any other key file is a few KB.
MAX_KEY_FILE_BYTES = 32 << 20


def _read_key_file(path: Path, private: bool) -> str:
    """The key file's text, its type (and, for a secret key, owner and mode) checked before a byte is read."""
    raw = read_checked(path, "key file", private, KeyFileError, "run 'encmc keygen'",
                       MAX_KEY_FILE_BYTES if not private else MAX_BYTES)
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError:
        raise KeyFileError(f"{path} is not a JSON key file", "pass a file written by 'encmc keygen'") from None


def read_key_json(path: Path, private: bool = False) -> dict[str, Any]:
    """A key file's JSON object, its format and version checked (any scheme's)."""
    text = _read_key_file(path, private)
    try:
        data = json.loads(text)
    except (ValueError, RecursionError):  # not JSON, or an integer of more digits than Python converts
        raise KeyFileError(f"{path} is not a JSON key file", "pass a file written by 'encmc keygen'") from None
    if not isinstance(data, dict) or data.get("format") != KEY_FORMAT:
        raise KeyFileError(f"{path} is not an encmc key file", "pass a file written by 'encmc keygen'")
    if type(data.get("version")) is not int or data.get("version") != KEY_VERSION:  # true is not version 1
        raise KeyFileError(
            f"{path} has key format version {data.get('version')!r}; this encmc reads version {KEY_VERSION}",
            "upgrade encmc or regenerate the key",
        )
    return data
