"""What ``record``, ``scale`` and ``replay`` return: one shape for all three.

Each result has ``metrics`` (a dict with the same keys as the command's ``--json``), ``trace`` (named, time-major
arrays in SI units, where the command ran a loop; None for ``scale``), ``archive`` (the archive it wrote or read)
and ``plot()``, which returns a matplotlib Figure of the paper's panels. The ciphertext panels are read from the
archive when ``plot()`` is called (keyless: the archive's rows are exactly what entered the controller), so a
result keeps no ciphertexts in memory.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

from encmc_cli.loops.trace import Trace

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from encmc_cli.plots.panels import Panel


@dataclass
class Result:
    """The common shape; see the module docstring."""

    metrics: dict[str, Any]
    archive: Path
    trace: Trace | None = None
    title: str = ""
    #: an arm of several joints: every joint's trace by name (``trace`` is the first joint's)
    joint_traces: dict[str, Trace] = field(default_factory=dict)

    def panels(self, joint: str | None = None) -> list[Panel]:
        """The figure's panels (the paper's letters), for :meth:`plot` or a figure of one's own; of ``joint``
        (default: the first) for an arm of several joints."""
        raise NotImplementedError

    def plot(self, joint: str | None = None) -> Figure:
        """The paper's panels as a matplotlib Figure (the backend is left as it is); of ``joint`` (default: the
        first) for an arm of several joints."""
        from encmc_cli.plots import panels as plots

        title = self.title if joint is None else f"{self.title}, joint {joint}"
        return plots.figure(self.panels(joint), title)

    @property
    def joints(self) -> list[str]:
        """The joints of an arm of several (whose figures are drawn one per joint); empty for one."""
        return list(self.joint_traces) if len(self.joint_traces) > 1 else []

    def _stored(self, joint: str | None = None) -> tuple[tuple[list[int], list[int]], tuple[list[int], list[int]],
                                                         int, tuple[str, str]]:
        """(c1, c2) of every stored Enc(θ_l) and of every Enc(τ̂e_l) of ``joint`` (default: the first), p, and the
        components' names: read from the archive, no key needed. A packed (lattice) archive's: its ciphertexts'
        two polynomials, a coefficient per step, modulo the first prime."""
        from encmc_cli.memory.packed import is_packed
        from encmc_cli.memory.reader import open_archive
        from encmc_cli.plots.panels import ELGAMAL_LABELS

        if is_packed(self.archive):
            return self._stored_packed(joint)
        with open_archive(self.archive, content=False) as archive:
            chosen = joint or next(iter(archive.signals.values())).joint
            stored = {}
            for name, spec in archive.signals.items():
                if spec.joint == chosen:
                    blocks = list(archive.chunks(name))
                    stored[spec.quantity] = ([int(c) for _, c1, _ in blocks for c in c1],
                                             [int(c) for _, _, c2 in blocks for c in c2])
            return stored["theta"], stored["tau_ext"], int(archive.public_key.group.p), ELGAMAL_LABELS

    def _stored_packed(self, joint: str | None) -> tuple[tuple[list[int], list[int]], tuple[list[int], list[int]],
                                                         int, tuple[str, str]]:
        from encmc_cli.crypto.lattice.ckks import ciphertext_coefficients
        from encmc_cli.crypto.lattice.params import parameter_set
        from encmc_cli.memory.packed import open_packed_archive
        from encmc_cli.plots.panels import CKKS_LABELS

        with open_packed_archive(self.archive) as archive:
            params = parameter_set(archive.parameters)
            primes = archive.primes
            chosen = joint or next(iter(archive.signals.values())).joint
            stored = {}
            for name, spec in archive.signals.items():
                if spec.joint == chosen:
                    c0: list[int] = []
                    c1: list[int] = []
                    for b, data in enumerate(archive.block_bytes(name)):
                        a, c = ciphertext_coefficients(params, primes, data,
                                                       min(spec.block_steps, archive.steps - b * spec.block_steps))
                        c0 += a
                        c1 += c
                    stored[name.split(".")[0]] = (c0, c1)
            return stored["theta"], stored["tau_ext"], primes[0], CKKS_LABELS


@dataclass
class _LoopResult(Result):
    """A loop's result: its panels are the trace's signals ``SIGNALS`` drawn by ``plots.PANELS``, next to the
    stored ciphertexts."""

    PANELS: ClassVar[str] = ""
    SIGNALS: ClassVar[tuple[str, ...]] = ()

    def panels(self, joint: str | None = None) -> list[Panel]:
        from encmc_cli.plots import panels as plots

        trace = self.trace if joint is None else self.joint_traces[joint]
        enc_theta, enc_tau, p, labels = self._stored(joint)
        return getattr(plots, self.PANELS)(*(trace[name] for name in self.SIGNALS), enc_theta, enc_tau, p,
                                           labels=labels)


@dataclass
class Recording(_LoopResult):
    """A saving run written to an archive; ``plot()`` gives panels (a)-(d)."""

    PANELS: ClassVar[str] = "saving_panels"
    SIGNALS: ClassVar[tuple[str, ...]] = ("t", "theta_l", "theta_f", "tau_hat_l", "tau_hat_f")


@dataclass
class Scaling(Result):
    """An archive scaled without keys; ``plot()`` shows the ciphertexts it now stores."""

    def panels(self, joint: str | None = None) -> list[Panel]:
        from encmc_cli.plots import panels as plots

        enc_theta, enc_tau, p, labels = self._stored(joint)
        return plots.stored_panels(self.metrics["Ts"], enc_theta, enc_tau, p, labels=labels)


@dataclass
class Edit(Scaling):
    """An archive retimed, cut or concatenated without keys; ``plot()`` shows the ciphertexts it now stores
    (of a retimed signal, the first term's)."""


@dataclass
class Replay(_LoopResult):
    """A loading run driven by an archive; ``plot()`` gives panels (e)-(h)."""

    PANELS: ClassVar[str] = "loading_panels"
    SIGNALS: ClassVar[tuple[str, ...]] = ("t", "theta_f", "target_theta", "tau_hat_f", "target_tau")


__all__ = ["Edit", "Recording", "Replay", "Result", "Scaling"]
