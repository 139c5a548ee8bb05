"""Who owns each archive on a memory service: the client key that stored it (PROTOCOL.md, "Ownership").

An archive stored by a PUT, or written by a SCALE into a new name, belongs to the transport key of the client that
asked (ZeroMQ's CURVE User-Id, which the handshake authenticates). Only that key, or a key the service was started
with ``--admin``, may replace it (a PUT or SCALE with ``force``) or scale it in place; an archive the service did
not store (put in its folder by hand) belongs to the admins alone. Reading (LIST, GET, DESCRIBE, a SCALE into a new
name) stays open to every admitted client.

The record is a JSON object {archive name: owner's key (Z85)} in ``.owners.json`` in the memory's folder, replaced
atomically on every change; a missing record is an empty one (every archive the admins'), a damaged one stops the
service at its start rather than hand the archives to whoever asks first.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from pathlib import Path

from encmc_cli.errors import EncmcError

RECORD = ".owners.json"


class Owners:
    """The owner of each stored archive, and who may change it (``admins``: Z85 public keys)."""

    def __init__(self, root: Path, admins: list[bytes] | tuple[bytes, ...] = ()) -> None:
        self.path = Path(root) / RECORD
        self.admins = {bytes(a) for a in admins}
        self.owners: dict[str, str] = {}
        if os.path.lexists(self.path):
            try:
                data = json.loads(self.path.read_text(encoding="utf-8"))
            except (OSError, UnicodeDecodeError, ValueError) as exc:
                raise EncmcError(f"the memory's owner record {self.path} cannot be read ({type(exc).__name__})",
                                 "restore it from a copy, or remove it (every archive then belongs to the --admin "
                                 "keys)") from None
            if not (isinstance(data, dict) and all(isinstance(k, str) and isinstance(v, str) for k, v in data.items())):
                raise EncmcError(f"the memory's owner record {self.path} is not a map of names to keys",
                                 "restore it from a copy, or remove it (every archive then belongs to the --admin "
                                 "keys)")
            self.owners = data

    def owner(self, name: str) -> str:
        """The Z85 key that owns ``name`` ("" where none does: the admins')."""
        return self.owners.get(name, "")

    def may_change(self, name: str, client: bytes, exists: bool) -> bool:
        """Whether ``client`` may replace or edit in place the archive ``name`` (any client may make a new one)."""
        if not exists or client in self.admins:
            return True
        owner = self.owner(name)
        return bool(owner) and owner.encode() == client

    def claim(self, name: str, client: bytes) -> str | None:
        """``name`` now belongs to ``client`` (a new archive); returns why the record could not be saved (a full
        disk), or None. Unsaved, the claim holds until the service stops; after a restart the archive is the
        admins' (the safe side)."""
        self.owners[name] = client.decode(errors="replace")
        try:
            self._save()
        except OSError as exc:
            return exc.strerror or str(exc)
        return None

    def forget_missing(self, names: set[str]) -> None:
        """Drop the record of archives no longer in the folder (removed by hand), so that a new archive of that
        name is its writer's."""
        gone = [name for name in self.owners if name not in names]
        if gone:
            for name in gone:
                del self.owners[name]
            self._save()

    def _save(self) -> None:
        """Write the record beside itself and rename it into place. Not through ``atomic_output``: that raises a
        pending SIGTERM once the file is in place, and the service must still send its replies while it stops."""
        fd, tmp = tempfile.mkstemp(prefix=f".{RECORD}.", suffix=".tmp", dir=self.path.parent)
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as out:
                out.write(json.dumps(self.owners, sort_keys=True, indent=0))
                out.flush()
                os.fsync(out.fileno())
            os.chmod(tmp, 0o600)
            os.replace(tmp, self.path)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise
