"""The simulated bilateral session: plaintext and encrypted saving loops, tracking, determinism, roles."""

from __future__ import annotations

import dataclasses
import secrets

import gmpy2
import numpy as np
import pytest
from gmpy2 import mpz

from encmc_cli.infra import workers
from encmc_cli.loops.arms import joint_bounds, robot_joints
from encmc_cli.crypto import secret
from encmc_cli.sim import design, stability
from encmc_cli.roles.controller import ControllerSide
from encmc_cli.roles.plant import PlantSide

from encmc_cli.crypto.elgamal import CipherArray, SecondComponents
from encmc_cli.crypto.groups import group_from_integers
from encmc_cli.crypto.public import PublicKey, short_exponent_bits
from encmc_cli.crypto.secret import SecretKey
from encmc_cli.errors import EncmcError, ParameterError, PlaintextOverflowError, SafeStop
from encmc_cli.sim.scenarios import SCENARIOS, Scenario, get_scenario
from encmc_cli.loops.metrics import tracking_metrics
from encmc_cli.loops.saving import run_saving, saving_steps
from encmc_cli.roles.plant import LoopOptions

# Thresholds (justification):
# - position: the leader and follower are coupled by a PD loop at 50 rad/s sampled at 20 ms; a 0.25 Hz motion of
#   ~1 rad then lags by a few mrad. We require max |θl - θf| < 2 % and RMS < 0.5 % of the motion's range.
#   In contact, the impact and the force channel's residual add to that (see the test).
# - contact: the follower must stop at the block (within 10 mrad: the block's compliance gives ~4 mrad at the
#   contact torques here) and the force channel must make τ̂e_l ≈ -τ̂e_f: RMS of the sum < 5 % of the mean
#   contact torque while pressing.
POSITION_MAX, POSITION_RMS = 0.02, 0.005
POSITION_RMS_SIX_JOINTS = 0.01  # the UR5e at a fifth of the bandwidth: see the test


@pytest.fixture(scope="module")
def plain_runs():
    return {name: run_saving(scenario)[0] for name, scenario in SCENARIOS.items()}


@pytest.mark.parametrize("name", list(SCENARIOS))
def test_scenarios_run_to_the_end_bounded_and_tracking(plain_runs, name: str) -> None:
    trace = plain_runs[name]
    scenario = SCENARIOS[name]
    assert len(trace["t"]) == scenario.steps
    for signal in ("theta_l", "theta_f", "tau_hat_l", "tau_hat_f", "current_l", "current_f"):
        assert np.all(np.isfinite(trace[signal]))
    assert np.max(np.abs(trace["current_l"])) < robot_joints(scenario)[0].current_limit  # the robot's own limit
    m = tracking_metrics(trace)
    assert m["motion_range"] > 0.4
    # At impact the block stops the follower within milliseconds while the leader needs about two periods to be
    # told: allow the impact speed times 2 Ts on top.
    impact = 0.0
    if scenario.environment.block_angle is not None:
        k = int(np.argmax(trace["tau_f"] > 0))
        impact = 2 * scenario.Ts * float(np.max(np.abs(trace["omega_l"][max(k - 5, 0) : k + 5])))
    assert m["max_position_error"] < POSITION_MAX * m["motion_range"] + impact, m
    # In contact the position channel balances whatever force-sum error is left: an offset of about
    # (τ̂e_l + τ̂e_f) / (J̄ Kp / 2) comes on top.
    offset = 0.0
    if scenario.environment.block_angle is not None:
        offset = m["rms_force_sum"] / (robot_joints(scenario)[0].J_nom * scenario.controller.Kp / 2)
    # the six-joint arm's gains are a fifth of the paper's bandwidth for its inertias (sim/scenarios.py, UR5E):
    # it tracks within 1 % of its range, the paper's arms within 0.5 %
    rms = POSITION_RMS_SIX_JOINTS if name.startswith("ur5e") else POSITION_RMS
    assert m["rms_position_error"] < rms * m["motion_range"] + offset, m


def test_free_and_paper_lengths() -> None:
    assert SCENARIOS["free"].steps == 750 and SCENARIOS["free"].Ts == 0.02


def _true_model(scenario: Scenario) -> Scenario:
    """The scenario with the plant side's friction model equal to the true arm's."""
    arm = scenario.arm
    return scenario.override({f"model.a{n}": getattr(arm, f"a{n}") for n in range(1, 6)})


def test_free_motion_has_no_contact_and_a_small_force_sum(plain_runs) -> None:
    trace = plain_runs["free"]
    assert np.all(trace["tau_f"] == 0.0)
    # the follower's observer sees nothing but friction-model error (10 % by default) and the velocity estimate's
    # lag; the leader's sees the operator
    rms = lambda x: np.sqrt(np.mean(x**2))  # noqa: E731
    assert rms(trace["tau_hat_f"]) < 0.5 * rms(trace["tau_hat_l"])
    exact = run_saving(_true_model(SCENARIOS["free"]))[0]
    assert rms(exact["tau_hat_f"]) < 0.2 * rms(exact["tau_hat_l"])
    assert rms(exact["tau_hat_f"]) < 0.5 * rms(trace["tau_hat_f"])  # the model's error is most of it


@pytest.mark.parametrize("name, contact_time", [("contact", 5.0), ("scaling-contact", 2.0)])
def test_contact_begins_on_time_and_forces_balance(plain_runs, name: str, contact_time: float) -> None:
    trace = plain_runs[name]
    block = SCENARIOS[name].environment.block_angle
    t = trace["t"]
    first = t[np.argmax(trace["tau_f"] > 0)]
    assert abs(first - contact_time) < 0.5, first
    pressing = t > contact_time + 1.0
    assert np.all(trace["tau_f"][pressing] > 0)
    assert np.max(np.abs(trace["theta_f"][pressing] - block)) < 0.01  # the follower stopped at the block
    contact_force = np.mean(trace["tau_f"][pressing])
    assert contact_force > 0.005
    force_sum = trace["tau_hat_l"][pressing] + trace["tau_hat_f"][pressing]
    assert np.sqrt(np.mean(force_sum**2)) < 0.05 * contact_force
    # the observer estimates the true contact torque, up to the friction model's static error at the block
    scenario = SCENARIOS[name]
    model_error = abs(scenario.arm.friction(block, 0.0) - scenario.model.friction(block, 0.0))
    assert 0 < model_error < 0.02 * contact_force
    error = trace["tau_hat_f"][pressing] - trace["tau_f"][pressing]
    assert np.sqrt(np.mean(error**2)) < 0.05 * contact_force + model_error


def test_plaintext_runs_are_deterministic(plain_runs) -> None:
    again = run_saving(SCENARIOS["contact"])[0]
    for name in ("theta_l", "theta_f", "tau_hat_l", "tau_hat_f"):
        assert np.array_equal(again[name], plain_runs["contact"][name])
    other_seed = run_saving(SCENARIOS["free"].override({"trajectory.seed": 7}))[0]
    assert not np.allclose(other_seed["theta_l"], plain_runs["free"]["theta_l"])


def _deviation_bound(scenario: Scenario, plain) -> float:
    """Bound from the gains (stability.quantization_deviation_estimate), with the plaintext run's |ξ| maxima."""
    # 16.5 units: rounding plus a nearest-element shift; a shift of more than 16 has probability ~2^-31.
    return stability.quantization_deviation_estimate(scenario, plain.xi_abs_max, shift_units=16.5)


def _assert_matches_plaintext(sk: SecretKey, scenario: Scenario) -> None:
    plain = run_saving(scenario)[0]
    enc = run_saving(scenario, sk, keep_ciphertexts=True)[0]
    bound = _deviation_bound(scenario, plain)
    deviation = max(np.max(np.abs(enc["theta_l"] - plain["theta_l"])),
                    np.max(np.abs(enc["theta_f"] - plain["theta_f"])))
    assert 0 < deviation <= bound, (deviation, bound)  # > 0: it really ran on quantized, encrypted data
    assert bound < 0.1 * tracking_metrics(plain)["motion_range"]  # and the bound itself is not vacuous
    assert np.all(enc.psi_error_abs_max > 0) and not np.any(plain.psi_error_abs_max)
    # Enc(θ_l) and Enc(τ̂e_l) as they entered the leader's controller
    assert len(enc.enc_theta_l) == scenario.steps
    theta = np.array([secret.decrypt(sk, c) for c in enc.enc_theta_l])
    tau = np.array([secret.decrypt(sk, c) for c in enc.enc_tau_l])
    # the encoder's reading of θ_l: within half a count of the true angle
    half_count = np.pi / scenario.arm.encoder_counts
    assert np.all(np.abs(theta - enc["theta_l"]) <= 16.5 / scenario.gains.xi + half_count)
    assert np.all(np.abs(tau[1:] - enc["tau_hat_l"][:-1]) <= 16.5 / scenario.gains.xi)  # τ̂e from step k-1
    assert tau[0] == pytest.approx(0.0, abs=16.5 / scenario.gains.xi)


def test_encrypted_run_at_128_bits_matches_plaintext_whole_scenario(sk128) -> None:
    _assert_matches_plaintext(sk128, SCENARIOS["contact"])


def test_encrypted_run_at_2048_bits_matches_plaintext_short(sk2048) -> None:
    _assert_matches_plaintext(sk2048, SCENARIOS["free"].override({"duration": 0.8}))


def test_encrypted_runs_are_deterministic_for_one_key(sk128) -> None:
    scenario = SCENARIOS["free"].override({"duration": 2.0})
    a, b = run_saving(scenario, sk128, True)[0], run_saving(scenario, sk128, True)[0]
    assert np.array_equal(a["theta_f"], b["theta_f"]) and np.array_equal(a["tau_hat_l"], b["tau_hat_l"])
    assert a.enc_theta_l[5].c1 != b.enc_theta_l[5].c1  # fresh randomness every time


def _holds_secret(obj, seen=None) -> bool:
    seen = set() if seen is None else seen
    if id(obj) in seen:
        return False
    seen.add(id(obj))
    if isinstance(obj, SecretKey):
        return True
    if isinstance(obj, dict):
        return any(_holds_secret(v, seen) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return any(_holds_secret(v, seen) for v in obj)
    if hasattr(obj, "__dict__"):
        return any(_holds_secret(v, seen) for v in vars(obj).values())
    if dataclasses.is_dataclass(obj):
        return any(_holds_secret(getattr(obj, f.name), seen) for f in dataclasses.fields(obj))
    return False


def test_controller_side_holds_only_ciphertexts(sk128) -> None:
    plant = PlantSide(sk128, 1e6, joint_bounds(SCENARIOS["free"]))
    ctrl = ControllerSide(*plant.parameters(design.controller_matrix(), 1e6))
    assert isinstance(ctrl.phi, CipherArray) and not _holds_secret(ctrl)
    assert _holds_secret(plant)
    own = plant.send(np.zeros(9))
    products = ctrl.products(own, own[[5, 7]])
    # the products' second components alone: their first are the plant side's to compute
    assert isinstance(products, SecondComponents) and products.shape == (88,)
    assert products.data.shape == (88, sk128.public.group.field.n)
    assert not _holds_secret(products)


def test_a_signal_beyond_its_declared_bound_is_refused_by_name() -> None:
    tight = SCENARIOS["free"].override({"bounds.tau_ext": 1e-4})
    with pytest.raises(PlaintextOverflowError, match="signal 'tau_ext' = .* exceeds its declared bound"):
        for _ in saving_steps(tight):
            pass
    # a tight bound on θ is met before the arm gets there: the current that would take it beyond is refused
    tight = SCENARIOS["free"].override({"bounds.theta": 0.1})
    with pytest.raises(SafeStop, match=r"would take the joint to 0\.1\d* rad within two periods, outside its range "
                                       r"\[-0\.1, 0\.1\]") as info:
        for _ in saving_steps(tight):
            pass
    assert info.value.signal == "current" and info.value.bound == 0.1


def test_encoder_quantization_option_still_tracks() -> None:
    coarse = SCENARIOS["free"].override({"arm.encoder_counts": 4096})
    m = tracking_metrics(run_saving(coarse)[0])
    assert m["max_position_error"] < POSITION_MAX * m["motion_range"]


def test_scenarios_are_data() -> None:
    scenario = get_scenario("contact")
    again = Scenario(scenario.name, scenario.description).override(scenario.parameters())
    assert again == scenario  # every parameter is in the registry, by dotted name
    changed = scenario.override({"duration": 3.0, "arm.J": 5e-5, "environment.block_angle": 0.3})
    assert changed.steps == 150 and changed.arm.J == 5e-5 and changed.environment.block_angle == 0.3
    with pytest.raises(EncmcError, match="unknown scenario parameter 'arm.X'"):
        scenario.override({"arm.X": 1})
    with pytest.raises(EncmcError, match="unknown scenario 'nope'"):
        get_scenario("nope")
    for bad in (0.0, -1.0, float("nan"), 1e9):
        with pytest.raises(EncmcError, match="duration"):
            scenario.override({"duration": bad})


def test_real_time_keeps_the_randomness_worker_only_for_short_periods() -> None:
    """On the wall clock a 20-ms period prepares its randomness in idle time where it can (``period`` set: the
    plant sides decide once they exist); a 2-ms period has no idle time for it, so the worker runs there, as it
    does off the clock whenever there is a second core."""
    from encmc_cli.api.options import Loop
    from encmc_cli.api.running import loop_options
    from encmc_cli.config import tunable
    from encmc_cli.loops.clock import realtime_options

    assert realtime_options(LoopOptions(), 0.02) == LoopOptions(period=0.02)
    assert realtime_options(LoopOptions(), 0.002) == LoopOptions()
    assert realtime_options(LoopOptions(worker=True), 0.02) == LoopOptions(worker=True)  # the caller's choice stands
    assert loop_options(Loop(realtime=True), 0.02).period == 0.02  # what record and replay use
    assert loop_options(Loop(), 0.02) == LoopOptions()
    assert 0.002 < tunable("loops.realtime_worker_below") <= 0.02


@pytest.mark.skipif(workers.available_cores() < 2, reason="the worker runs only where there is a second core")
@pytest.mark.parametrize("share, started", [(1.0, False), (0.0, True)])
def test_on_a_long_period_the_worker_starts_only_where_idle_time_cannot_make_the_randomness(sk128, share: float,
                                                                                          started: bool) -> None:
    """At 20 ms the worker is started once the plant sides exist, only where making a period's randomness (18
    encryptions for one joint's two arms, at a triple's measured cost) would take more than ``loops.idle_share``
    of the period: never with the whole period to spare, always with none. Off the clock the worker runs."""
    import multiprocessing

    from encmc_cli.config import tuned
    from encmc_cli.loops.clock import RealtimeClock, realtime_options

    scenario = get_scenario("free").override({"controller.Ts": 0.02, "duration": 0.06})
    options = realtime_options(LoopOptions(), scenario.Ts)
    before = set(multiprocessing.active_children())
    with tuned(loops__idle_share=share):
        steps = saving_steps(scenario, sk128, options, RealtimeClock(scenario.Ts))
        next(steps)
        assert len(set(multiprocessing.active_children()) - before) == int(started)
        steps.close()
    assert set(multiprocessing.active_children()) <= before  # the worker ends with the loop


@pytest.mark.parametrize("ending", ["the end", "closed early"])
def test_a_loop_on_the_wall_clock_keeps_the_collector_out_of_its_periods_and_gives_it_back(sk128,
                                                                                         ending: str) -> None:
    """From the first release on, no automatic collection can run inside a period (a collection of the older
    generations took 12 ms after 25 000 periods): the collector is off, the set-up's garbage collected once, and
    the young generation collected while waiting for a release (the encrypted loop's idle work runs then too).
    However the loop ends, the collector is as it was; a second clock of the process keeps it off until it stops
    too."""
    import gc

    from encmc_cli.loops.clock import RealtimeClock

    scenario = get_scenario("free").override({"controller.Ts": 0.002, "duration": 0.6})
    clock = RealtimeClock(scenario.Ts)
    enabled: list[bool] = []
    collected: list[int] = []
    # the collections made while the collector is off (automatic ones run before the hold and after it)
    gc.callbacks.append(callback := lambda phase, info: collected.append(info["generation"])
                        if phase == "stop" and not gc.isenabled() else None)
    try:
        steps = saving_steps(scenario, sk128, LoopOptions(worker=False), clock)
        for k, _ in enumerate(steps):
            assert clock.idle is not None  # the encrypted loop's idle work is set
            enabled.append(gc.isenabled())
            for _ in range(1000):  # cycles, as a caller's code between periods might make
                cycle: list = []
                cycle.append(cycle)
            if ending == "closed early" and k == 100:
                steps.close()
                break
    finally:
        gc.callbacks.remove(callback)
    assert enabled and not any(enabled)
    # the set-up's garbage once before the first release; then only the young generation, while waiting
    assert collected[0] == 2 and len(collected) > 10 and set(collected[1:]) == {0}
    assert gc.isenabled()
    first, second = RealtimeClock(0.01), RealtimeClock(0.01)
    first.wait(0), second.wait(0)
    first.stop()
    assert not gc.isenabled()  # the second still runs
    second.stop()
    assert gc.isenabled()


def test_a_tunable_is_read_where_it_is_used_and_can_be_changed_for_a_block() -> None:
    """config.tuned() changes a tunable for a with-block (checked against its range), and the code that uses it
    reads it then, not at import."""
    from encmc_cli.config import tunable, tuned
    from encmc_cli.loops.clock import realtime_options

    below = tunable("loops.realtime_worker_below")
    with tuned(loops__realtime_worker_below=0.001):
        assert tunable("loops.realtime_worker_below") == 0.001
        assert realtime_options(LoopOptions(), 0.002).period == 0.002  # 2 ms is now above the threshold
    assert tunable("loops.realtime_worker_below") == below and realtime_options(LoopOptions(), 0.002).period is None
    with pytest.raises(ParameterError, match="unknown tunable 'loops.nothing'"):
        with tuned(loops__nothing=1):
            pass
    with pytest.raises(ParameterError, match="out of range"):
        with tuned(loops__idle_hints=-1):
            pass
    with pytest.raises(KeyError):
        tunable("arm.J")  # a scenario parameter is the scenario's, not a tunable


#: Three 128-bit safe primes (generator 4): the encrypted loop's decoded values depend on the group alone (the
#: nearest-element shifts of the encoding), not on s or r, so these runs are the same on every machine.
FIXED_PRIMES = (0xE79C54BC49181494DFBA27044F1B5AD7, 0x94E944E23FEC4E3BD1249619DA9917DB,
                0xD034A01552D3458C9F26776C225088E3)


def _fixed_key(p: int) -> SecretKey:
    group = group_from_integers("fresh", p, 4)
    s = mpz(secrets.randbelow(int(group.q) - 2) + 2)
    return SecretKey(PublicKey(group, gmpy2.powmod(group.g, s, group.p), short_exponent_bits(group)), s)


@pytest.mark.parametrize("name", ["free", "contact"])
@pytest.mark.parametrize("xi, phi, within", [(1e6, 1e6, 10), (1e7, 1e6, 20), (1e6, 1e7, 20), (1e8, 1e7, 20)])
def test_the_measured_error_bound_holds_over_the_gains(name: str, xi: float, phi: float, within: float) -> None:
    """From the paper's γ = 10^6 on, with continuous angle sensing, for three fixed groups: the deviation from the
    plaintext run never exceeds the bound from the outputs' measured decoding errors (stability.deviation_estimate),
    and the bound is within 10x of it at 10^6 (20x at finer gains, where the errors are a few units). Coarser
    gains move the loop far enough from the plaintext one (contact begins at another moment) that the
    linearization, and so the bound, is only an estimate (README: the quantization study)."""
    scenario = SCENARIOS[name].override({"gains.xi": xi, "gains.phi": phi, "duration": 8.0,
                                         "arm.encoder_counts": 0})
    plain = run_saving(scenario)[0]
    for p in FIXED_PRIMES:
        enc = run_saving(scenario, _fixed_key(p))[0]
        deviation = max(np.max(np.abs(enc[n] - plain[n])) for n in ("theta_l", "theta_f"))
        bound = stability.deviation_estimate(scenario, enc.psi_error)
        assert 0 < deviation <= bound < within * deviation, (hex(p), deviation, bound)
        assert bound <= stability.deviation_estimate(scenario, enc.psi_error_abs_max)  # the ℓ1 form is looser


def test_an_encoder_puts_a_floor_under_the_deviation(sk128) -> None:
    """With an encoder, an encrypted and a plaintext run that differ at all soon read angles a whole count
    apart: the deviation stops shrinking with γ, at about a count or two (stated in the README's study)."""
    scenario = SCENARIOS["free"].override({"gains.xi": 1e8, "gains.phi": 1e8, "duration": 8.0})
    count = 2 * np.pi / scenario.arm.encoder_counts
    plain, enc = run_saving(scenario)[0], run_saving(scenario, sk128)[0]
    deviation = max(np.max(np.abs(enc[n] - plain[n])) for n in ("theta_l", "theta_f"))
    continuous = stability.deviation_estimate(scenario, enc.psi_error)
    assert continuous < 0.5 * count < deviation < 10 * count, (continuous, count, deviation)


@pytest.mark.parametrize("model", ["builtin", "yaw"], ids=["one-axis loop", "loop of several joints"])
def test_a_recording_whose_write_fails_stops_its_worker_before_the_error_arrives(sk128, tmp_path, model) -> None:
    """The loop owns the randomness worker: a write that fails (a full disk, a memory service gone) must end it
    then, not when the traceback holding the loop is collected (here, pytest keeps that traceback)."""
    import multiprocessing

    from encmc_cli.loops.recording import record_session

    def failing_writer(out, public_key, session, signals, history, rows, **options):
        for n, _ in enumerate(rows):
            if n == 3:
                raise EncmcError("the disk is full", "free some space")
        raise AssertionError("the writer was given fewer than four blocks")

    scenario = get_scenario("free").override({"duration": 1.0, "robot.model": model})
    assert not multiprocessing.active_children()
    with pytest.raises(EncmcError, match="the disk is full") as caught:
        record_session(scenario, sk128, tmp_path / "never.h5", options=LoopOptions(worker=True),
                       writer=failing_writer)
    assert caught.tb is not None  # held: record_session's frame, and whatever it did not close, are still alive
    assert not multiprocessing.active_children()


@pytest.mark.parametrize("model", ["builtin", "yaw"], ids=["one-axis loop", "loop of several joints"])
def test_a_replay_that_fails_mid_loop_stops_its_worker_before_the_error_arrives(sk128, tmp_path, model) -> None:
    """The same for a replay: a step that fails (here the caller's on_step) ends the follower's worker at once."""
    import multiprocessing

    from encmc_cli.loops.loading import replay_archive
    from encmc_cli.loops.recording import record_session
    from encmc_cli.memory.reader import open_archive

    scenario = get_scenario("free").override({"duration": 1.0, "robot.model": model})
    record_session(scenario, sk128, tmp_path / "a.h5", options=LoopOptions(worker=False))

    def failing_step(k: int) -> None:
        if k == 3:
            raise EncmcError("the operator stopped it", "start again")

    with open_archive(tmp_path / "a.h5") as archive, \
            pytest.raises(EncmcError, match="the operator stopped it") as caught:
        replay_archive(scenario, sk128, archive, on_step=failing_step, options=LoopOptions(worker=True))
    assert caught.tb is not None
    assert not multiprocessing.active_children()


class _Beyond:
    """A robot (the interface's five calls) whose joint ``joint`` reads an angle beyond any bound from step 3 on:
    a sensor fault, as a driver would report it."""

    def __init__(self, arm, joint: int) -> None:
        self._arm, self.joints, self._joint, self._reads = arm, arm.joints, joint, 0

    def read(self):
        theta, omega = (np.array(a, dtype=float) for a in self._arm.read())
        self._reads += 1
        if self._reads > 3:
            theta[self._joint] = 100.0
        return theta, omega

    def command(self, current):
        self._arm.command(current)

    def hold(self, Ts):
        self._arm.hold(Ts)

    def stop(self):
        self._arm.stop()

    def close(self):
        self._arm.close()


class _Inflated(ControllerSide):
    """A controller side whose products, from step 3 on, are each ⊗ Enc(2^20) under the plant side's public key
    (what an adversary who holds only ciphertexts and the public key can do): ψ comes out 2^20 times too large."""

    def collect(self):
        from encmc_cli.crypto import elgamal
        products = super().collect()
        self.steps = getattr(self, "steps", 0) + 1
        if self.steps <= 3:
            return products
        ones = np.ones(products.size)
        big = elgamal.encrypt(self.public_key, ones * 2.0**20, ones, bound=ones * 2.0**20)
        p = products.group.p  # each c2 times Enc(2^20)'s: all that a controller side sends of a product
        c2 = [a * b % p for a, b in zip(products.c2, big.c2)]
        return elgamal.SecondComponents(products.group, products.group.field.from_ints(c2), products.shape,
                                        products.gain, products.magnitude_bits)


@pytest.mark.parametrize("stage", ["send", "receive"])
@pytest.mark.parametrize("arm, joint", [(0, 0), (0, 1), (1, 0), (1, 1)])
def test_a_safe_stop_names_the_arm_and_joint_it_came_from(sk128, stage: str, arm: int, joint: int) -> None:
    """On an arm of several joints, a safe stop says whose measurement (send) or reply (receive) it refused,
    whichever of the period's calls it came from; the other arm and joints are not named."""
    from encmc_cli.errors import SafeStop
    from encmc_cli.robots.mujoco import MujocoRobot
    from encmc_cli.sim.arm import Environment, Operator
    scenario = get_scenario("free").override({"robot.model": "yaw-pitch", "duration": 0.2})
    robots = [MujocoRobot("yaw-pitch", scenario.Ts, scenario.arm.substeps, operator=Operator()),
              MujocoRobot("yaw-pitch", scenario.Ts, scenario.arm.substeps, environment=Environment())]
    made = []

    def controllers(phi, cols):  # made leader's joints first, then the follower's
        made.append(None)
        if stage == "receive" and len(made) - 1 == 2 * arm + joint:
            side = _Inflated(phi, cols)
            side.public_key = sk128.public
            return side
        return ControllerSide(phi, cols)

    if stage == "send":
        robots[arm] = _Beyond(robots[arm], joint)
    with pytest.raises(SafeStop) as stop:
        for _ in saving_steps(scenario, sk128, controllers=controllers, robots=tuple(robots)):
            pass
    where = f"{('leader', 'follower')[arm]} {('yaw', 'pitch')[joint]}: "
    assert stop.value.detail.startswith(where) and stop.value.step == 3, stop.value.detail


def test_a_reading_without_one_value_per_joint_is_refused_in_one_line(sk128) -> None:
    """A driver whose read() gives fewer angles than its arm has joints stops the run with the arm's name and
    the counts, before anything is encrypted (not an IndexError from deep in the loop)."""
    from encmc_cli.robots.mujoco import MujocoRobot
    from encmc_cli.sim.arm import Environment, Operator
    scenario = get_scenario("free").override({"robot.model": "yaw-pitch", "duration": 0.1})
    leader = MujocoRobot("yaw-pitch", scenario.Ts, scenario.arm.substeps, operator=Operator())
    follower = _Beyond(MujocoRobot("yaw-pitch", scenario.Ts, scenario.arm.substeps, environment=Environment()), 0)
    follower.read = lambda: (np.zeros(1), np.zeros(2))
    with pytest.raises(EncmcError, match="the follower robot read 1 angles and 2 velocities for its 2 joints"):
        next(saving_steps(scenario, sk128, robots=(leader, follower)))
