"""The motion-saving loop (paper fig. 5(a)): leader and follower arms under the four-channel bilateral controller.

One step function, :func:`saving_steps`, runs in both modes; the mode is decided only by whether the plant
sides hold a key (see :mod:`encmc_cli.control.encrypted`). Each step yields what the archive and the plots
need, including Enc(θ_l) and Enc(τ̂e_l) exactly as they entered the leader's controller (eq. (11)).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np

from encmc_cli import interrupts
from encmc_cli.control import design as d
from encmc_cli.control.encrypted import XI_ORDER, ControllerSide, HintBook, LoopOptions, PlantSide, shared
from encmc_cli.control.plant import Arm, ExternalTorque
from encmc_cli.crypto.elgamal import CipherArray
from encmc_cli.crypto.keys import SecretKey
from encmc_cli.scenarios import Scenario

TRACE_FIELDS = ("t", "theta_l", "theta_f", "omega_l", "omega_f", "tau_hat_l", "tau_hat_f", "tau_l", "tau_f",
                "current_l", "current_f", "theta_ref", "wall")


@dataclass
class Step:
    """One sampling period k: signals at t_k, the currents applied over [t_k, t_k+1), and the step's cost."""

    k: int
    t: float
    theta_l: float
    theta_f: float
    omega_l: float
    omega_f: float
    tau_hat_l: float  # τ̂e computed at step k
    tau_hat_f: float
    tau_l: float  # true external torque at t_k
    tau_f: float
    current_l: float
    current_f: float
    theta_ref: float
    wall: float  # s spent in the controller step (encode/encrypt, ⊗, Dec+)
    own_l: np.ndarray | None = None  # plant side's [x, θ, ω, τ̂e(k-1), f] (plaintext; never archived)
    own_f: np.ndarray | None = None
    enc_theta_l: CipherArray | None = None  # Enc(θ_l,k) as it entered the leader's controller
    enc_tau_l: CipherArray | None = None  # Enc(τ̂e_l,k-1) likewise (the value the controller was given)


class RealtimeClock:
    """Runs a loop on the wall clock: step k is released at t0 + k Ts and must be done before the next release.

    While waiting for a release it spends the idle time on ``idle`` (preparing encryption randomness), then
    sleeps. It records each step's latency (release to done) and counts deadline misses (latency > Ts).
    """

    SPIN = 0.002  # s

    def __init__(self, Ts: float, idle: Callable[[], None] | None = None) -> None:
        self.Ts = Ts
        self.idle = idle
        self.t0: float | None = None
        self.release = 0.0
        self.latencies: list[float] = []

    def wait(self, k: int) -> None:
        now = time.perf_counter()
        if self.t0 is None:
            self.t0 = now
        self.release = self.t0 + k * self.Ts
        while self.idle is not None and time.perf_counter() < self.release - 0.2 * self.Ts:
            self.idle()
        remaining = self.release - time.perf_counter() - self.SPIN
        if remaining > 0:
            time.sleep(remaining)
        while time.perf_counter() < self.release:  # spin the last moment: a sleeping core wakes up slow
            pass

    def done(self) -> None:
        self.latencies.append(time.perf_counter() - self.release)

    def report(self) -> dict[str, float]:
        lat = np.asarray(self.latencies)
        late = lat - self.Ts
        return {
            "deadline_misses": int(np.sum(late > 0)),
            "worst_lateness_ms": float(max(0.0, late.max()) * 1e3) if lat.size else 0.0,
            "latency_median_ms": float(np.median(lat) * 1e3) if lat.size else 0.0,
            "latency_p99_ms": float(np.percentile(lat, 99) * 1e3) if lat.size else 0.0,
        }


class ArmSide:
    """One arm with its plant side: true arm, its controller state x, and the last τ̂e."""

    def __init__(self, scenario: Scenario, plant: PlantSide, external: ExternalTorque) -> None:
        self.arm = Arm(scenario.arm)
        self.plant = plant
        self.external = external
        self.x = np.zeros(d.N_STATE)
        self.tau_hat = 0.0
        self.tau_true = 0.0

    def own(self) -> np.ndarray:
        """[x (5), θ, ω, τ̂e(k-1), f(θ, ω)]: measured and computed on the plant side."""
        arm, p = self.arm, self.arm.params
        theta = p.measure(arm.theta)
        return np.array([*self.x, theta, arm.omega, self.tau_hat, p.friction(theta, arm.omega)])

    def apply(self, psi: np.ndarray) -> float:
        """Take ψ = [x_next; τ̂d, τ̂e, i]: keep the state and τ̂e, return the current to apply."""
        self.x = psi[: d.N_STATE]
        self.tau_hat = float(psi[d.TAU_EXT_OUT])
        return float(psi[d.CURRENT_OUT])


def saving_steps(scenario: Scenario, secret_key: SecretKey | None = None,
                 options: LoopOptions = LoopOptions(), clock: RealtimeClock | None = None) -> Iterator[Step]:
    """Run the saving loop of ``scenario``; encrypted when a secret key is given (the plant sides hold it)."""
    params = scenario.controller
    bounds = scenario.bounds.own(params)
    # One plant computer for both arms shares its hints and its randomness; two computers share nothing.
    hints = HintBook() if options.shared_plant else None
    encryptor = options.encryptor(secret_key) if options.shared_plant else None
    leader = ArmSide(scenario, PlantSide(secret_key, scenario.gains.xi, bounds, options, hints, encryptor),
                     ExternalTorque(scenario.operator))
    follower = ArmSide(scenario, PlantSide(secret_key, scenario.gains.xi, bounds, options, hints, encryptor),
                       ExternalTorque(environment=scenario.environment))
    if clock is not None and encryptor is not None:
        clock.idle = lambda: encryptor.top_up(options.pool)
    try:
        yield from _saving_loop(scenario, leader, follower, clock)
    finally:
        for side in (leader, follower):
            side.plant.close()
        if encryptor is not None:
            encryptor.close()


def _saving_loop(scenario: Scenario, leader: ArmSide, follower: ArmSide,
                 clock: RealtimeClock | None) -> Iterator[Step]:
    params = scenario.controller
    phi = d.controller_matrix(params)
    # Each controller side receives Enc(Φ) from its plant side at set-up; afterwards it never sees a key.
    ctrl_l = ControllerSide(*leader.plant.parameters(phi, scenario.gains.phi))
    ctrl_f = ControllerSide(*follower.plant.parameters(phi, scenario.gains.phi))

    Ts, substeps = scenario.Ts, scenario.arm.substeps
    grid = np.arange(scenario.steps * substeps + 1) * (Ts / substeps)
    theta_ref, omega_ref = scenario.trajectory.sample(grid)
    for k in range(scenario.steps):
        interrupts.check()
        if clock is not None:
            clock.wait(k)
        started = time.perf_counter()
        plain_l, plain_f = leader.own(), follower.own()
        own_l, own_f = leader.plant.send(plain_l), follower.plant.send(plain_f)
        psi_l = leader.plant.receive(ctrl_l.products(own_l, shared(own_f)))
        psi_f = follower.plant.receive(ctrl_f.products(own_f, shared(own_l)))
        wall = time.perf_counter() - started
        if clock is not None:
            clock.done()  # the currents are ready: this is what the hardware waits for

        enc = isinstance(own_l, CipherArray)
        step = Step(
            k=k, t=k * Ts,
            theta_l=leader.arm.theta, theta_f=follower.arm.theta,
            omega_l=leader.arm.omega, omega_f=follower.arm.omega,
            tau_hat_l=float(psi_l[d.TAU_EXT_OUT]), tau_hat_f=float(psi_f[d.TAU_EXT_OUT]),
            tau_l=leader.tau_true, tau_f=follower.tau_true,
            current_l=float(psi_l[d.CURRENT_OUT]), current_f=float(psi_f[d.CURRENT_OUT]),
            theta_ref=float(theta_ref[k * substeps]), wall=wall, own_l=plain_l, own_f=plain_f,
            enc_theta_l=own_l[5] if enc else None, enc_tau_l=own_l[7] if enc else None,
        )
        window = slice(k * substeps, (k + 1) * substeps + 1)
        leader.external.set_reference(theta_ref[window], omega_ref[window])
        leader.tau_true = leader.arm.advance(leader.apply(psi_l), Ts, leader.external)
        follower.tau_true = follower.arm.advance(follower.apply(psi_f), Ts, follower.external)
        yield step


@dataclass
class Trace:
    """The whole run as arrays (one entry per step), for metrics and plots."""

    scenario: Scenario
    signals: dict[str, np.ndarray]
    enc_theta_l: list[CipherArray] = field(default_factory=list)
    enc_tau_l: list[CipherArray] = field(default_factory=list)
    own_abs_max: np.ndarray = field(default_factory=lambda: np.zeros(9))  # max |own| over both arms

    @property
    def xi_abs_max(self) -> np.ndarray:
        """max |ξ_j| over the run and both arms, in ξ's order."""
        return np.concatenate([self.own_abs_max, self.own_abs_max[[5, 7]]])[XI_ORDER]

    def __getitem__(self, name: str) -> np.ndarray:
        return self.signals[name]


class TraceBuilder:
    """Accumulates steps into a :class:`Trace`: floats only, plus ciphertexts when asked (tests, small runs)."""

    def __init__(self, scenario: Scenario, keep_ciphertexts: bool = False) -> None:
        self.trace = Trace(scenario, {})
        self.keep_ciphertexts = keep_ciphertexts
        self._rows: dict[str, list[float]] = {name: [] for name in TRACE_FIELDS}

    def add(self, step: Step) -> None:
        for name in TRACE_FIELDS:
            self._rows[name].append(getattr(step, name))
        for own in (step.own_l, step.own_f):
            np.maximum(self.trace.own_abs_max, np.abs(own), out=self.trace.own_abs_max)
        if self.keep_ciphertexts and step.enc_theta_l is not None:
            self.trace.enc_theta_l.append(step.enc_theta_l)
            self.trace.enc_tau_l.append(step.enc_tau_l)

    def finish(self) -> Trace:
        self.trace.signals = {name: np.asarray(values, dtype=float) for name, values in self._rows.items()}
        return self.trace


def collect(steps: Iterator[Step], scenario: Scenario, keep_ciphertexts: bool = False) -> Trace:
    builder = TraceBuilder(scenario, keep_ciphertexts)
    for step in steps:
        builder.add(step)
    return builder.finish()


def tracking_metrics(trace: Trace) -> dict[str, float]:
    """Coupling quality (eq. (3)): position error, force sum, and the observers' error against the true τe."""
    s = trace.signals
    dtheta = s["theta_l"] - s["theta_f"]
    force_sum = s["tau_hat_l"] + s["tau_hat_f"]
    rms = lambda x: float(np.sqrt(np.mean(np.square(x)))) if x.size else 0.0  # noqa: E731
    # τ̂e at step k estimates τe up to t_k, filtered; compare with the true torque at t_k.
    observer = np.concatenate([s["tau_hat_l"] - s["tau_l"], s["tau_hat_f"] - s["tau_f"]])
    wall = s["wall"]
    return {
        "max_position_error": float(np.max(np.abs(dtheta))) if dtheta.size else 0.0,
        "rms_position_error": rms(dtheta),
        "rms_force_sum": rms(force_sum),
        "rms_observer_error": rms(observer),
        "motion_range": float(np.ptp(s["theta_l"])) if dtheta.size else 0.0,
        "max_contact_torque": float(np.max(s["tau_f"])) if dtheta.size else 0.0,
        "step_median_ms": float(np.median(wall) * 1e3) if wall.size else 0.0,
        "step_p99_ms": float(np.percentile(wall, 99) * 1e3) if wall.size else 0.0,
    }


def run_saving(scenario: Scenario, secret_key: SecretKey | None = None, keep_ciphertexts: bool = False,
               options: LoopOptions = LoopOptions()) -> Trace:
    return collect(saving_steps(scenario, secret_key, options), scenario, keep_ciphertexts)
