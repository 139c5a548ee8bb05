"""encmc's public Python API: what ``import encmc_cli as encmc`` offers, and what the command line calls (the
example is in :mod:`encmc_cli`'s docstring).

``record``, ``scale`` and ``replay`` return results of one shape (:mod:`encmc_cli.results`): ``.metrics`` (the
keys of the command's ``--json``), ``.trace`` (named, time-major arrays in SI units) and ``.plot()`` (a
matplotlib Figure). Options that travel together are small frozen dataclasses (:mod:`encmc_cli.api.options`:
``KeyFile``, ``Remote``, ``Outputs``, ``Loop``, ``EditOptions``), whose defaults are the command line's.
Failures are the one-line error types the command line prints (:class:`~encmc_cli.errors.EncmcError` and its
subclasses); keys below 2048 bits and ``sparse=True`` warn with :class:`~encmc_cli.errors.EncmcWarning`.

Which role runs where: ``record`` and ``replay`` run the plant sides (they need the secret key), and the
controller sides in this process or, with ``Remote(controller=...)``, on a controller service (``encmc serve
controller``); ``open_archive`` and ``scale`` are the memory's work and take no key at all.

One module per job: :mod:`~encmc_cli.api.keys`, :mod:`~encmc_cli.api.scenarios`, :mod:`~encmc_cli.api.record`,
:mod:`~encmc_cli.api.edit`, :mod:`~encmc_cli.api.replay`, :mod:`~encmc_cli.api.archives` (open, inspect,
export, list) and :mod:`~encmc_cli.api.studies`.
"""

from __future__ import annotations

from encmc_cli.api.archives import export, inspect, list_archives, open_archive, open_trusted
from encmc_cli.api.edit import Alpha, concat, cut, retime, scale
from encmc_cli.api.lattice import blend, smooth
from encmc_cli.api.keys import (MAX_BITS, MIN_BITS, KeyLike, check_bits, generate_key, generate_lattice_key, load_key,
                                load_lattice_key, load_lattice_public_key, load_public_key, make_randomness, save_key, seal_key, secret_key, selfcheck, unseal_key)
from encmc_cli.api.options import EditOptions, KeyFile, Loop, Outputs, Passphrase, PathLike, Remote, Trust
from encmc_cli.api.record import default_archive_path, record
from encmc_cli.api.replay import replay
from encmc_cli.api.scenarios import build_scenario, list_robots, scenarios
from encmc_cli.api.studies import study_delay, study_quantization

__all__ = ["Alpha", "EditOptions", "KeyFile", "KeyLike", "Loop", "MAX_BITS", "MIN_BITS", "Outputs",
           "Passphrase", "PathLike", "Remote", "Trust", "blend", "build_scenario", "check_bits", "concat", "cut",
           "default_archive_path", "export", "generate_key", "generate_lattice_key", "inspect", "list_archives", "list_robots",
           "load_key", "load_lattice_key", "load_lattice_public_key", "load_public_key", "make_randomness", "open_archive", "open_trusted", "record", "replay", "retime",
           "save_key", "scale", "scenarios", "smooth", "seal_key", "secret_key", "selfcheck", "study_delay",
           "study_quantization", "unseal_key"]
