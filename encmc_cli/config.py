"""One registry of every parameter: the scenarios' (dotted names such as ``arm.J``) and encmc's own tunables.

Each :class:`Parameter` has a type, a unit, a valid range, a default and a one-line description, here and
nowhere else. The scenario dataclasses (:mod:`encmc_cli.sim`) take their defaults from it, the paper's
scenarios are written as changes that go through it, and so do ``--set NAME=VALUE`` and the Python API's
``overrides=``: a value of the wrong type or outside its range is refused with one line that names the
parameter, its unit and its range. ``encmc scenarios`` prints the registry.

The tunables (chunk sizes, batch sizes, the real-time rules) are listed so that a reader finds every number
that shapes encmc's behaviour in one place; the loops and the workers read theirs where they use them
(:func:`tunable`), so that :func:`tuned` changes them for a block of code. (The edits' gains γ_α and γ_λ are read
once, at import: they are the defaults of the API's ``gain`` parameters, which a caller changes by passing one.)

This module imports nothing of encmc but its errors (and of the rest, numpy's scalar types), so that any module
may use it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import numbers
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from encmc_cli.errors import ParameterError


def number_text(value: float) -> str:
    """``value`` as short as "%g" writes it where that is exact, else in full (2π as 6.283185307179586, not
    6.28319): a bound a user copies from a message or a table must be one the check accepts."""
    if isinstance(value, int):  # a whole number in full (a seed's 2^128 - 1 is not 3.40282e+38)
        return str(value)
    short = f"{value:g}"
    return short if float(short) == value else repr(float(value))


@dataclass(frozen=True)
class Parameter:
    """One named value: its type (``float``, ``int`` or ``str``), unit, valid range and default."""

    name: str
    kind: type
    default: Any
    unit: str
    help: str
    low: float | None = None
    high: float | None = None
    low_open: bool = False  # the range excludes ``low`` (a value must be greater than it)
    choices: tuple[str, ...] = ()
    optional: bool = False  # None is a valid value (e.g. "no block")
    multiple_of: int = 1  # an int must be a multiple of this
    flag: str | None = None  # the API parameter that gives it, where it has its own (duration: --duration)

    def range_text(self) -> str:
        """The valid values as a person reads them, e.g. "(0, 1000]" or "sines | press"."""
        if self.choices:
            return " | ".join(self.choices)
        if self.low is None and self.high is None:
            return "any"
        low = "-inf" if self.low is None else number_text(self.low)
        high = "inf" if self.high is None else number_text(self.high)
        text = f"{'(' if self.low_open else '['}{low}, {high}]"
        return text + (" or none" if self.optional else "")

    def _refuse(self, value: Any, why: str) -> ParameterError:
        unit = f" [{self.unit}]" if self.unit else ""
        # named as the user gave it: its own parameter (the CLI's own option), or the registry's name (--set)
        named, example = (f"«{self.flag}»", f"«{self.flag}» {self.default!r}") if self.flag else \
            (f"parameter {self.name}", f"{self.name}={self.default!r}")
        return ParameterError(f"{named}{unit}: {value!r} {why}",
                              f"give a value in {self.range_text()}, e.g. {example}"
                              if self.default is not None else f"give a value in {self.range_text()}")

    def parse(self, value: Any) -> Any:
        """``value`` (a Python value, or the text of ``--set NAME=VALUE``) as this parameter's type, checked
        against its range; raises :class:`~encmc_cli.errors.ParameterError` with one line otherwise."""
        if isinstance(value, str) and self.kind is str and len(value) >= 2 and value[0] == value[-1] == '"':
            value = value[1:-1]  # --set trajectory.kind='"press"' (JSON-quoted, as earlier versions took it)
        if isinstance(value, str) and self.kind is not str:
            text = value.strip()
            if self.optional and text.lower() in ("none", "null", ""):
                return None
            try:
                value = int(text) if self.kind is int else float(text)
            except ValueError:
                raise self._refuse(value, f"is not {'a whole number' if self.kind is int else 'a number'}") \
                    from None
        if value is None:
            if self.optional:
                return None
            raise self._refuse(value, "is required")
        if self.kind is str:
            if not isinstance(value, str) or (self.choices and value not in self.choices):
                raise self._refuse(value, "is not one of the choices")
            return value
        import numpy as np  # here, not at the top: every command's start-up imports this module

        if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
            raise self._refuse(value, "is not a number")
        if self.kind is int:
            if not isinstance(value, numbers.Integral):
                if not (math.isfinite(value) and float(value).is_integer()):
                    raise self._refuse(value, "is not a whole number")
            value = int(value)
        else:
            value = float(value)
            if not math.isfinite(value):
                raise self._refuse(value, "is not finite")
        if self.low is not None and (value < self.low or (self.low_open and value == self.low)):
            raise self._refuse(value, "is out of range")
        if self.high is not None and value > self.high:
            raise self._refuse(value, "is out of range")
        if self.kind is int and value % self.multiple_of:
            raise self._refuse(value, f"is not a multiple of {self.multiple_of}")
        return value

    def describe(self) -> dict[str, Any]:
        """The parameter as JSON-able data (``encmc scenarios --json``)."""
        return {"name": self.name, "type": self.kind.__name__, "unit": self.unit, "default": self.default,
                "range": self.range_text(), "help": self.help}


_PI = math.pi
_TWO_PI = 2 * math.pi
_DAY = 86400.0

#: Scenario parameters, by dotted name (the part of the scenario, then the field).
SCENARIO_PARAMETERS: tuple[Parameter, ...] = (
    Parameter("duration", float, 15.0, "s", "length of the recording (at least one sampling period)",
              0.0, _DAY, low_open=True),
    # the operator's intended trajectory
    Parameter("trajectory.kind", str, "sines", "", "sines: a sum of seeded sinusoids; press: a move toward a "
              "target, then held", choices=("sines", "press")),
    Parameter("trajectory.amplitude", float, 0.8, "rad", "total amplitude of the sinusoids (sines)", 0.0, _TWO_PI),
    Parameter("trajectory.frequency", float, 0.25, "Hz", "centre frequency of the sinusoids (sines)", 0.0, 50.0,
              low_open=True),
    Parameter("trajectory.components", int, 3, "", "number of sinusoids (sines)", 1, 100),
    Parameter("trajectory.ramp", float, 1.0, "s", "fade-in time of the sinusoids (sines)", 0.0, _DAY,
              low_open=True),
    Parameter("trajectory.target", float, 0.9, "rad", "angle the move goes to (press)", -_TWO_PI, _TWO_PI),
    Parameter("trajectory.start", float, 0.5, "s", "time the move starts (press)", 0.0, _DAY),
    Parameter("trajectory.move", float, 5.0, "s", "duration of the minimum-jerk move (press)", 0.0, _DAY,
              low_open=True),
    Parameter("trajectory.wobble", float, 0.05, "rad", "amplitude of the slow wobble while holding (press)",
              0.0, _TWO_PI),
    Parameter("trajectory.seed", int, 0, "", "seed of the trajectory's frequencies and phases", 0, 2**128 - 1),
    # the robot: the built-in integrator of the paper's one yaw axis, or an arm with n joints in MuJoCo
    Parameter("robot.model", str, "builtin", "", "builtin: the paper's yaw axis, integrated by encmc; yaw, "
              "yaw-pitch: MuJoCo models shipped with encmc (encmc_cli/robots/models); or the path of an MJCF "
              "file of one's own (.xml, with encmc's numerics per joint: README, 'Arms of several joints')"),
    # the follower's environment
    Parameter("environment.block_angle", float, None, "rad", "angle of the block the follower meets (none: free "
              "space)", -_TWO_PI, _TWO_PI, optional=True),
    Parameter("environment.stiffness", float, 5.0, "N m/rad", "stiffness of the block", 0.0, 1e6),
    Parameter("environment.damping", float, 0.02, "N m s/rad", "damping of the block", 0.0, 1e4),
    # the controller (nominal plant, observers, gains)
    Parameter("controller.J_nom", float, 4.1e-5, "kg m^2", "nominal inertia J̄ (the paper's)", 0.0, 1e3,
              low_open=True),
    Parameter("controller.K_nom", float, 0.5, "N m/A", "nominal torque constant K̄ (the paper's)", 0.0, 1e3,
              low_open=True),
    Parameter("controller.g", float, 50.0, "rad/s", "cutoff of the disturbance and reaction-force observers",
              0.0, 1e5, low_open=True),
    Parameter("controller.Ts", float, 0.02, "s", "sampling period", 1e-5, 10.0),
    Parameter("controller.Kp", float, 2500.0, "1/s^2", "position gain", 0.0, 1e9),
    Parameter("controller.Kd", float, 100.0, "1/s", "velocity gain", 0.0, 1e7),
    Parameter("controller.Kf", float, 1.2e4, "1/(N m s^2)", "force gain", 0.0, 1e9),
    # the true arm
    Parameter("arm.J", float, 4.5e-5, "kg m^2", "true inertia of each arm", 0.0, 1e3, low_open=True),
    Parameter("arm.K", float, 0.48, "N m/A", "true torque constant", 0.0, 1e3, low_open=True),
    Parameter("arm.a1", float, 2.0e-3, "N m/rad", "cable tension a1 of f = a1 θ + a2 atan(a3 ω + a4) + a5",
              -1e3, 1e3),
    Parameter("arm.a2", float, 1.5e-3, "N m", "friction amplitude a2", -1e3, 1e3),
    Parameter("arm.a3", float, 20.0, "s/rad", "friction sharpness a3", -1e6, 1e6),
    Parameter("arm.a4", float, 0.05, "", "friction asymmetry a4", -1e3, 1e3),
    Parameter("arm.a5", float, -7.5e-5, "N m", "friction offset a5", -1e3, 1e3),
    Parameter("arm.encoder_counts", int, 51200, "counts/rev", "encoder resolution at the joint (a 512-line "
              "quadrature encoder on the motor, 2048 counts, through a 1:25 gear; 0: ideal angle)", 0, 2**31),
    Parameter("arm.current_limit", float, 0.2, "A", "the motor's current limit, which the plant side never commands "
              "beyond (an assumption: the paper gives no rating; 5x the largest current of its scenarios)", 0.0, 1e6,
              low_open=True),
    Parameter("arm.velocity_limit", float, 10.0, "rad/s", "the joint's velocity limit, which the plant side keeps the "
              "arm within (an assumption: 6x the fastest motion of the paper's scenarios)", 0.0, 1e9, low_open=True),
    Parameter("arm.substeps", int, 40, "", "integration sub-steps per sampling period", 1, 10000),
    # the plant side's friction model (identified, so not the true arm's)
    Parameter("model.a1", float, 1.8e-3, "N m/rad", "plant side's model of a1 (default 10 % below the true arm's)",
              -1e3, 1e3),
    Parameter("model.a2", float, 1.35e-3, "N m", "plant side's model of a2 (10 % below)", -1e3, 1e3),
    Parameter("model.a3", float, 18.0, "s/rad", "plant side's model of a3 (10 % below)", -1e6, 1e6),
    Parameter("model.a4", float, 0.045, "", "plant side's model of a4 (10 % below)", -1e3, 1e3),
    Parameter("model.a5", float, -6.75e-5, "N m", "plant side's model of a5 (10 % below in magnitude)", -1e3, 1e3),
    # what the plant side measures
    Parameter("sensing.velocity", str, "difference", "", "difference: ω from the encoder by a pseudo-"
              "differentiator; exact: the true ω", choices=("difference", "exact")),
    Parameter("sensing.velocity_cutoff", float, 100.0, "rad/s", "cutoff g_v of the pseudo-differentiator "
              "(time constant 1/g_v; a very high cutoff is the plain backward difference)", 0.0, 1e7,
              low_open=True),
    Parameter("sensing.noise", float, 0.0, "rad", "standard deviation of Gaussian noise on each angle reading",
              0.0, 1.0),
    Parameter("sensing.seed", int, 0, "", "seed of the sensor noise", 0, 2**63 - 1),
    # the network between the plant and controller sides (simulated)
    Parameter("network.delay", float, 0.0, "s", "round trip from a plant side's request to its reply (whole and "
              "fractional periods)", 0.0, 10.0),
    Parameter("network.jitter", float, 0.0, "s", "extra delay of each reply, uniform in [0, jitter]", 0.0, 10.0),
    Parameter("network.loss", float, 0.0, "", "fraction of replies lost", 0.0, 1.0),
    Parameter("network.seed", int, 0, "", "seed of the jitter and the losses", 0, 2**63 - 1),
    # what the plant side commands in a period without a valid reply (sim.network.Faults)
    Parameter("faults.on_miss", str, "hold", "", "hold: a missed reply holds the last applied current, and "
              "further misses in a row take it to zero over faults.ramp; zero: zero current in every missed period "
              "(safe in free space; in contact it releases the stored energy)", choices=("hold", "zero")),
    Parameter("faults.ramp", float, 0.2, "s", "how long after the first of missed replies in a row the held "
              "current reaches zero (faults.on_miss=hold; the default: when net.max_misses at 20 ms end the run)",
              0.0, 60.0),
    Parameter("faults.fallback", float, 0.5, "s", "after a safe stop, how long the plant side holds the arm "
              "where it is with its own plaintext controller before it commands zero current (0: at once)",
              0.0, 60.0),
    # the operator
    Parameter("operator.stiffness", float, 0.05, "N m/rad", "operator's stiffness toward the intended angle",
              0.0, 1e6),
    Parameter("operator.damping", float, 2.0e-3, "N m s/rad", "operator's damping", 0.0, 1e4),
    # quantization
    Parameter("gains.xi", float, 1e6, "", "quantization gain γ_ξ of the signals", 0.0, 1e30, low_open=True),
    Parameter("gains.phi", float, 1e6, "", "quantization gain γ_Φ of the controller's parameters", 0.0, 1e30,
              low_open=True),
    # declared physical bounds (public design data)
    Parameter("bounds.theta", float, _PI, "rad", "declared bound on |θ|", 0.0, 1e6, low_open=True),
    Parameter("bounds.omega", float, None, "rad/s", "declared bound on |ω| (none: each joint's velocity limit; "
              "a joint's own limit applies where it is tighter)", 0.0, 1e9, low_open=True, optional=True),
    Parameter("bounds.tau_ext", float, 2.0, "N m", "declared bound on |τe|", 0.0, 1e6, low_open=True),
    Parameter("bounds.friction", float, 0.5, "N m", "declared bound on |f(θ, ω)|", 0.0, 1e6, low_open=True),
    Parameter("bounds.current", float, None, "A", "declared bound on |i| (none: each joint's current limit; a "
              "joint's own limit applies where it is tighter)", 0.0, 1e6, low_open=True, optional=True),
    Parameter("bounds.phi", float, None, "", "declared bound on |Φ|'s entries (none: the power of two at or above "
              "max |Φ|, which reveals only its order of magnitude)", 0.0, 1e12, low_open=True, optional=True),
)

#: encmc's own tunables: how it runs, never what it computes.
TUNABLES: tuple[Parameter, ...] = (
    Parameter("memory.chunk_rows", int, 1024, "rows", "archive rows per HDF5 chunk, and per block read or "
              "written (a multiple of the 64-row blocks a verified archive is pinned by)", 64, 1 << 20,
              multiple_of=64),
    Parameter("loops.pool", int, 64, "triples", "encryption randomness kept ready per plant side", 0, 1 << 20),
    Parameter("loops.realtime_block_rows", int, 64, "rows", "archive rows read at a time by a real-time replay "
              "(a short block is read and checked between two periods; a multiple of the pinned blocks)", 64, 1 << 20,
              multiple_of=64),
    Parameter("loops.realtime_worker_below", float, 0.010, "s", "below this period a real-time loop keeps the "
              "randomness worker; above, idle time prepares the randomness where it can (loops.idle_share)",
              0.0, 10.0),
    Parameter("loops.idle_share", float, 0.25, "periods", "the part of a long period that idle time may spend on "
              "the next period's randomness; a loop needing more starts the worker", 0.0, 1.0),
    Parameter("loops.realtime_spin", float, 0.002, "s", "the last moment before a release is spun, not slept",
              0.0, 1.0),
    Parameter("loops.idle_margin", float, 0.2, "periods", "idle-time work stops this part of a period before the "
              "next release", 0.0, 1.0),
    Parameter("loops.idle_triples", int, 4, "triples", "randomness triples made per idle-time call (keeps each "
              "call short next to a period)", 1, 1 << 16),
    Parameter("loops.idle_hints", int, 2, "ciphertexts", "archive c1^-s prepared per idle-time call of a "
              "real-time replay", 1, 1 << 16),
    Parameter("net.max_misses", int, 10, "periods", "consecutive periods without a valid reply of a remote "
              "controller side (faults.on_miss in each) after which a loop stops", 1, 1 << 20),
    Parameter("net.timeout", float, 1.0, "s", "how long a loop off the wall clock waits for a remote controller "
              "side's reply (on the wall clock: one period)", 0.001, 3600.0),
    Parameter("net.connect_timeout", float, 3.0, "s", "how long a client waits for its authenticated connection to "
              "a service (a refused key is told at once)", 0.1, 3600.0),
    Parameter("net.memory_timeout", float, 5.0, "s", "how long a client waits for a memory service's reply (or "
              "for its connection to take a message)", 0.1, 3600.0),
    Parameter("net.max_sessions", int, 64, "sessions", "sessions a controller service holds at once (its "
              "--max-sessions)", 1, 4096),
    Parameter("net.idle_timeout", float, 60.0, "s", "a service drops a session (or an upload) idle this long",
              0.1, 1e6),
    Parameter("net.max_fresh_bits", int, 1024, "bits", "largest fresh group (a key of no RFC 7919 group) a service "
              "verifies from a peer, by Miller-Rabin once per key (its --max-fresh-bits)", 64, 16384),
    Parameter("workers.poll", float, 0.5, "s", "how often a waiting worker checks that its parent is alive",
              0.01, 60.0),
    Parameter("crypto.randomness_batch", int, 64, "triples", "randomness triples per message from the worker "
              "(at least: small keys send about 24 KiB a message; 32 cost ~10 % at 128 bits in system calls)", 1, 1 << 16),
    Parameter("crypto.table_window", int, 0, "bits", "window of the fixed-base tables (0: 10 bits at 2048 and "
              "above, 8 below)", 0, 16),
    Parameter("scale.initial_share", float, 0.6, "", "the scaling worker's first share of a block", 0.0, 1.0),
    Parameter("scale.worker_capacity", int, 4 << 20, "bytes", "largest share of a block sent to the scaling "
              "worker (larger blocks are computed here alone)", 1 << 10, 1 << 32),
    Parameter("scale.smoothing", float, 0.3, "", "weight of the newest block in the scaling speeds", 0.0, 1.0),
    Parameter("scale.alpha_bound", float, 10.0, "", "declared bound on |α| when --alpha-bound is not given",
              0.0, 1e12, low_open=True),
    Parameter("scale.gain_alpha", float, 1e6, "", "quantization gain γ_α of α (the paper's)", 0.0, 1e30,
              low_open=True),
    Parameter("retime.gain_weight", float, 1e6, "", "quantization gain γ_λ of retime's interpolation weights",
              0.0, 1e30, low_open=True),
)

def _second_trajectory() -> tuple[Parameter, ...]:
    """``trajectory2.*``: the intended motion of every joint after the first (each with its own seed, the
    joint's index added to ``trajectory2.seed``), with the first joint's parameters and defaults of its own."""
    defaults = {"amplitude": 0.3, "frequency": 0.2, "target": 0.3, "wobble": 0.02, "seed": 1}
    made = []
    for entry in SCENARIO_PARAMETERS:
        head, _, tail = entry.name.partition(".")
        if head == "trajectory":
            made.append(dataclasses.replace(entry, name=f"trajectory2.{tail}", default=defaults.get(tail, entry.default),
                                            help=f"{entry.help}; of the joints after the first"))
    return tuple(made)


SCENARIO_PARAMETERS = (*SCENARIO_PARAMETERS, *_second_trajectory())

REGISTRY: dict[str, Parameter] = {p.name: p for p in (*SCENARIO_PARAMETERS, *TUNABLES)}


def default(name: str) -> Any:
    """The default of parameter ``name``: what the scenario dataclasses and the tunables' users read."""
    return REGISTRY[name].default


#: Tunables set for this process (:func:`tuned`), by name; the others are at their defaults.
_TUNED: dict[str, Any] = {}


def tunable(name: str) -> Any:
    """The tunable ``name`` as it is now: read where it is used (never frozen at import), so that a test or an
    API caller can change it with :func:`tuned`."""
    entry = REGISTRY[name]
    if entry not in TUNABLES:
        raise KeyError(f"{name} is not a tunable")
    return _TUNED.get(name, entry.default)


@contextlib.contextmanager
def tuned(**values: Any) -> Iterator[None]:
    """Tunables set for the duration of a ``with`` block, by name with ``__`` for the dot (``tuned(
    loops__idle_hints=8)``), each checked against its range as ``--set`` checks a scenario parameter."""
    changes = {}
    for key, value in values.items():
        name = key.replace("__", ".")
        entry = REGISTRY.get(name)
        if entry is None or entry not in TUNABLES:
            raise ParameterError(f"unknown tunable '{name}'", "see 'encmc scenarios --json', \"tunables\"")
        changes[name] = entry.parse(value)
    before = dict(_TUNED)
    _TUNED.update(changes)
    try:
        yield
    finally:
        _TUNED.clear()
        _TUNED.update(before)


def scenario_parameter(name: str) -> Parameter:
    """A parameter that ``--set`` and ``overrides=`` may change (not a tunable)."""
    entry = REGISTRY.get(name)
    if entry is None:
        raise ParameterError(f"unknown scenario parameter '{name}'", "see 'encmc scenarios' for the names")
    if entry not in SCENARIO_PARAMETERS:
        raise ParameterError(f"'{name}' is a tunable of encmc, not a scenario parameter",
                             "see 'encmc scenarios' for the scenario parameters")
    return entry
