"""The studies beyond the paper's figures: the delay margin of the loop, and the quantization error over the
encoding gains and key sizes."""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np

from encmc_cli.api.keys import check_bits, generate_key
from encmc_cli.api.options import Outputs
from encmc_cli.config import scenario_parameter
from encmc_cli.errors import ParameterError, WeakKeyWarning
from encmc_cli.plots import figure_target, save_figure
from encmc_cli.sim.scenarios import get_scenario

__all__ = ["MAX_STUDY_DELAYS", "study_delay", "study_quantization"]

#: The most delays one delay study runs per scenario (each is a whole run of the loop).
MAX_STUDY_DELAYS = 1000


def study_delay(scenarios: list[str] | tuple[str, ...] = ("free", "contact"), max_delay: float = 0.04,
                step: float = 0.0025, network: dict[str, float] | None = None,
                overrides: dict[str, Any] | None = None, figures: Outputs = Outputs(),
                on_run: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """The delay study (:func:`encmc_cli.experiments.studies.delay_study`): tracking and force errors against the round-trip
    delay between the plant and controller sides, and the delay margin per scenario.

    Parameters
    ----------
    scenarios : list of str
        The paper's scenarios to study.
    max_delay : float
        The longest round-trip delay [s] (at most 10).
    step : float
        The delays' spacing [s], from 0 to ``max_delay``.
    network : dict, optional
        ``{"jitter": s, "loss": fraction}`` beside each delay [default: none].
    overrides : dict, optional
        Changes by dotted name for every run.
    figures : Outputs
        ``plot`` (a folder for ``delay-study.png``), ``pdf`` and ``force``.
    on_run : callable, optional
        Called as ``on_run(runs done, runs in all)``.

    Returns
    -------
    dict
        Every run's outcome and errors, and ``"margins"`` per scenario.
    """
    from encmc_cli.experiments import studies

    if not (0 < step <= max_delay <= 10.0):
        raise ParameterError(f"«step» {step:g} and «max_delay» {max_delay:g} s must satisfy 0 < step <= max-delay "
                             "<= 10", "e.g. «max_delay» 0.04 «step» 0.0025")
    if max_delay / step > MAX_STUDY_DELAYS:  # each delay is a whole run per scenario
        raise ParameterError(f"«max_delay» {max_delay:g} s in steps of {step:g} s is {max_delay / step:.3g} delays, "
                             f"more than {MAX_STUDY_DELAYS}",
                             f"raise «step» to {max_delay / MAX_STUDY_DELAYS:g} s or more")
    for name in scenarios:
        get_scenario(name)
    figure = figure_target(figures.plot, "delay-study", figures.force, figures.pdf)
    delays = np.round(np.arange(0.0, max_delay + step / 2, step), 9)
    jitter, loss = (network or {}).get("jitter", 0.0), (network or {}).get("loss", 0.0)
    result = studies.delay_study(scenarios, delays, jitter, loss, overrides, on_run=on_run)
    if figure is not None:
        result["figures"] = save_figure(studies.delay_figure(result), figure, figures.pdf, figures.force)
    return result


def study_quantization(bits: list[int] | tuple[int, ...] = (128, 2048),
                       scenarios: list[str] | tuple[str, ...] = ("free", "contact"),
                       exponents: list[int] | tuple[int, ...] = (2, 3, 4, 5, 6, 7, 8, 10, 12, 16, 20, 24, 30),
                       duration: float | None = None, figures: Outputs = Outputs(),
                       on_run: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """The quantization study (:func:`encmc_cli.experiments.studies.quantization_study`): γ_ξ and γ_Φ each over
    10^exponents at each key size (keys made for the study and discarded), the deviation from the plaintext
    run, its bound, stability and refusal.

    Parameters
    ----------
    bits : list of int
        Key sizes.
    scenarios : list of str
        The paper's scenarios to study.
    exponents : list of int
        The gains' exponents of 10.
    duration : float, optional
        Seconds of each run [default: the scenario's].
    figures : Outputs
        ``plot`` (a folder for ``quantization-study.png``), ``pdf`` and ``force``.
    on_run : callable, optional
        Called as ``on_run(runs done, runs in all)``.

    Returns
    -------
    dict
        Every run's deviation, bound and outcome.
    """
    from encmc_cli.experiments import studies

    for b in bits:
        check_bits(b)
    for name in scenarios:
        get_scenario(name)
    gains = scenario_parameter("gains.xi")
    for e in exponents:  # 10.0**400 would overflow; 10^e must be a gain the scenario takes
        if not (isinstance(e, int) and -300 <= e <= 300 and gains.low < 10.0**e <= gains.high):
            raise ParameterError(f"«exponents» {e}: the gain 10^{e} is outside {gains.range_text()}",
                                 f"choose exponents up to {math.floor(math.log10(gains.high))}")
    figure = figure_target(figures.plot, "quantization-study", figures.force, figures.pdf)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", WeakKeyWarning)  # a study's 128-bit key protects nothing and is thrown away
        keys = {b: generate_key(b) for b in bits}
    result = studies.quantization_study(keys, scenarios, exponents, duration=duration, on_run=on_run)
    if figure is not None:
        result["figures"] = save_figure(studies.quantization_figure(result), figure, figures.pdf, figures.force)
    return result
