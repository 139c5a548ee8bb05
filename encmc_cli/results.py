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

    from encmc_cli.plots import Panel


@dataclass
class Result:
    """The common shape; see the module docstring."""

    metrics: dict[str, Any]
    archive: Path
    trace: Trace | None = None
    title: str = ""
    #: an arm of several joints: every joint's trace by name (``trace`` is the first joint's)
    joint_traces: dict[str, Trace] = field(default_factory=dict)

    def panels(self) -> list[Panel]:
        """The figure's panels (the paper's letters), for :meth:`plot` or a figure of one's own."""
        raise NotImplementedError

    def plot(self) -> Figure:
        """The paper's panels as a matplotlib Figure (the backend is left as it is)."""
        from encmc_cli import plots

        return plots.figure(self.panels(), self.title)

    def _stored_c2(self) -> tuple[list[int], list[int], int]:
        """The c2 of every stored Enc(θ_l) and Enc(τ̂e_l), and p: read from the archive, no key needed."""
        from encmc_cli.memory.reader import open_archive

        with open_archive(self.archive, content=False) as archive:
            first = next(iter(archive.signals.values())).joint  # the first joint's, as in ``trace``
            c2 = {spec.quantity: [int(c) for _, _, block in archive.chunks(name) for c in block]
                  for name, spec in archive.signals.items() if spec.joint == first}
            return c2["theta"], c2["tau_ext"], int(archive.public_key.group.p)


@dataclass
class _LoopResult(Result):
    """A loop's result: its panels are the trace's signals ``SIGNALS`` drawn by ``plots.PANELS``, next to the
    stored ciphertexts."""

    PANELS: ClassVar[str] = ""
    SIGNALS: ClassVar[tuple[str, ...]] = ()

    def panels(self) -> list[Panel]:
        from encmc_cli import plots

        enc_theta, enc_tau, p = self._stored_c2()
        return getattr(plots, self.PANELS)(*(self.trace[name] for name in self.SIGNALS), enc_theta, enc_tau, p)


@dataclass
class Recording(_LoopResult):
    """A saving run written to an archive; ``plot()`` gives panels (a)-(d)."""

    PANELS: ClassVar[str] = "saving_panels"
    SIGNALS: ClassVar[tuple[str, ...]] = ("t", "theta_l", "theta_f", "tau_hat_l", "tau_hat_f")


@dataclass
class Scaling(Result):
    """An archive scaled without keys; ``plot()`` shows the ciphertexts it now stores."""

    def panels(self) -> list[Panel]:
        from encmc_cli import plots

        enc_theta, enc_tau, p = self._stored_c2()
        return plots.stored_panels(self.metrics["Ts"], enc_theta, enc_tau, p)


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
