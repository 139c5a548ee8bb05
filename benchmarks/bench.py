"""encmc benchmarks: medians (and p99) measured in one run, with ECLib as the peer for the crypto.

Not part of the test suite. Run with `bash benchmarks/run.sh` (a venv with eclib is made on first use).
This machine has 2 cores and is noisy: read medians and ratios, not single numbers.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from encmc_cli.loops.arms import joint_bounds
from encmc_cli.crypto import elgamal, keyfiles, secret
from encmc_cli.crypto.encoding import integer_bound_bits
from encmc_cli.crypto.fast.decplus import HintBook
from encmc_cli.loops.loading import replay_archive
from encmc_cli.loops.saving import run_saving
from encmc_cli.memory import format as fmt, reader, writer
from encmc_cli.roles.controller import ControllerSide
from encmc_cli.roles.plant import LoopOptions, PlantSide
from encmc_cli.sim import design
from encmc_cli.sim.scenarios import get_scenario

ROOT = Path(__file__).resolve().parent.parent


def _run(args: list[str]) -> subprocess.CompletedProcess:
    """A measured command, its output captured; where it fails, the run stops with the command and what it said
    (a figure from a failed command would be no figure, and its error would otherwise be lost)."""
    proc = subprocess.run(args, capture_output=True, text=True)
    if proc.returncode != 0:
        tail = "\n".join(proc.stderr.strip().splitlines()[-3:])
        raise SystemExit(f"benchmark command failed ({proc.returncode}): {' '.join(args)}\n{tail}")
    return proc


def median_ms(samples: list[float]) -> float:
    return 1e3 * statistics.median(samples)


def p99_ms(samples: list[float]) -> float:
    return 1e3 * float(np.percentile(samples, 99))


def timed(fn, repeat: int) -> list[float]:
    out = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return out


def key_for(bits: int) -> secret.SecretKey:
    return secret.generate(bits)


def representative_xi() -> np.ndarray:
    """ξ_l at step 300 of the free-motion plaintext run: realistic magnitudes for every entry."""
    from encmc_cli.loops.saving import saving_steps

    for (step,) in saving_steps(get_scenario("free")):
        if step.k == 300:
            own, other = step.own_l, np.array([step.theta_f, step.tau_hat_f])
            return np.concatenate([own, other])[[0, 1, 2, 3, 4, 9, 5, 6, 10, 7, 8]]
    raise AssertionError


def elgamal_fast_step(sk: secret.SecretKey, phi: np.ndarray, xi: np.ndarray, gain: float):
    """One arm's encrypted controller step on the fast path (fixed-base tables, hint-based Dec+, both arms on one
    plant computer): Enc of the 11 values of ξ, Enc(Φ) ⊗ Enc(ξ), Dec+; and a function that makes n triples of
    randomness ahead (``refill(n)``)."""
    book = HintBook()
    bounds = joint_bounds(get_scenario("free"))
    plant = PlantSide(sk, gain, bounds, LoopOptions(worker=False), book)
    sibling = PlantSide(sk, gain, bounds, LoopOptions(worker=False), book)
    ctrl = ControllerSide(*plant.parameters(phi, gain))
    own = np.array([xi[i] for i in (0, 1, 2, 3, 4, 6, 7, 9, 10)])
    other = xi[[5, 8]]  # the other arm's θ and τ̂e: 9 + 2 = 11 fresh encryptions per step, as ECLib's
    other_gain, other_bound = np.full(2, gain), bounds[[5, 7]]
    other_bits = integer_bound_bits(other_gain, other_bound)

    def fast_step():
        mine = plant.send(own)
        # the sibling plant side encrypts only the two values this controller uses (its own controller would
        # take the other seven); its hints go to the shared book, as PlantSide.send does
        theirs, hints = sibling._encrypt(other, other_gain, other_bound, other_bits)
        book.put(sibling._slot, theirs.data[:, 0], hints)
        return plant.receive(ctrl.products(mine, theirs), theirs)

    def refill(n: int) -> None:
        for side in (plant, sibling):
            side._encryptor.refill(n)

    return fast_step, refill


def bench_controller_step(bits: int, repeat: int, eclib_repeat: int) -> dict:
    """One 8x11 encrypted controller step: Enc(ξ) (11 values), Enc(Φ) ⊗ Enc(ξ), Dec+; same Φ, ξ, gains."""
    sk = key_for(bits)
    pk = sk.public
    phi = design.controller_matrix()
    xi = representative_xi()
    gain = 1e6
    result: dict = {"bits": bits}

    # encmc, reference path: plain powmod encryption and full decryption of every product
    enc_phi = elgamal.encrypt(pk, phi, gain, bound=float(np.max(np.abs(phi))))
    result["encmc_reference_ms"] = median_ms(timed(
        lambda: secret.dec_plus(sk, enc_phi * elgamal.encrypt(pk, xi, gain, bound=1e3)), repeat))

    fast_step, refill = elgamal_fast_step(sk, phi, xi, gain)
    for label, ahead in (("encmc_fast_ms", False), ("encmc_fast_randomness_ahead_ms", True)):
        # ahead: the (g^r, h^r, h^-r) triples made before the step (what the worker does on the second core)
        refill(11 * (repeat + 2) if ahead else 0)
        fast_step()
        result[label] = median_ms(timed(fast_step, repeat))
    assert np.allclose(fast_step(), phi @ xi, atol=1e-3)

    try:
        from eclib import elgamal as ec
    except ImportError:  # every figure is against the peer measured in the same run: none without it
        raise SystemExit("ECLib is not installed in this environment: run the benchmarks with bash benchmarks/run.sh, "
                         "which installs it") from None
    params = ec.PublicParameters()
    params.p, params.q, params.g = int(pk.group.p), int(pk.group.q), int(pk.group.g)
    # ECLib as its users run it: its own key generation (s uniform in [1, q)) over the same group; and, to
    # separate the key-length lever from the implementation, ECLib with encmc's short secret key.
    for label, s in (("eclib_ms", ec.SecretKey(params).s), ("eclib_short_key_ms", int(sk.s))):
        ec_pk, ec_sk = ec.PublicKey(), ec.SecretKey()
        ec_sk.s = s
        ec_pk.h = pow(params.g, s, params.p)
        ec_phi = ec.enc(params, ec_pk, phi, 1 / gain)

        def eclib_step():
            return ec.dec_add(params, ec_sk, ec.mult(params, ec_phi, ec.enc(params, ec_pk, xi, 1 / gain)),
                              1 / gain**2)

        assert np.allclose(eclib_step(), phi @ xi, atol=1e-3)
        result[label] = median_ms(timed(eclib_step, eclib_repeat))
    result["eclib_repeats"] = eclib_repeat
    result["speedup_fast_vs_eclib"] = result["eclib_ms"] / result["encmc_fast_ms"]
    result["speedup_fast_randomness_ahead_vs_eclib"] = result["eclib_ms"] / result["encmc_fast_randomness_ahead_ms"]
    result["speedup_reference_vs_eclib"] = result["eclib_ms"] / result["encmc_reference_ms"]
    result["speedup_fast_vs_eclib_short_key"] = result["eclib_short_key_ms"] / result["encmc_fast_ms"]
    return result


def bench_bilateral(bits: int, duration: float, repeats: int) -> dict:
    """Full bilateral steps (both controllers and plant sides), from saving runs of the free scenario.

    The configurations take turns, ``repeats`` runs each, so that a slow phase of the machine hits all of them;
    each figure is the median over the runs of the per-run median (and p99), with the runs' range.
    """
    sk = key_for(bits)
    scenario = get_scenario("free").override({"duration": duration})
    out: dict = {"bits": bits, "steps": scenario.steps, "repeats": repeats}
    configs = (("dense", LoopOptions()), ("dense_no_worker", LoopOptions(worker=False)),
               ("sparse", LoopOptions(sparse=True)))
    runs: dict[str, list[tuple[float, float, float]]] = {name: [] for name, _ in configs}
    for _ in range(repeats):
        for name, options in configs:
            t = time.perf_counter()
            wall = list(run_saving(scenario, sk, options=options)[0]["wall"])
            runs[name].append((median_ms(wall), p99_ms(wall), time.perf_counter() - t))
    for name, results in runs.items():
        medians, p99s, loops = zip(*results)
        # the step is timed without its randomness (made before each period, see roles.plant.randomness_ahead);
        # a period's whole cost, randomness included, is the loop's seconds per step
        out[name] = {"median_ms": statistics.median(medians), "median_ms_range": [min(medians), max(medians)],
                     "p99_ms": statistics.median(p99s), "loop_seconds": statistics.median(loops),
                     "period_ms": statistics.median(loops) / scenario.steps * 1e3}
    return out


def bench_tables(bits: int, duration: float, repeats: int) -> dict:
    """The bilateral step (dense, with and without the worker) with constants as Montgomery residues and as
    tables (Field.constants), in one process on the same key, the two taking turns ``repeats`` times: what the
    tables change in the loop, where their 2 KiB each compete for the caches with the randomness's tables."""
    from encmc_cli.crypto.fast.limbs import Field

    sk = key_for(bits)
    group = sk.public.group
    fields = {"montgomery": Field(group.p, group.q, tables=False), "tables": Field(group.p, group.q, tables=True)}
    scenario = get_scenario("free").override({"duration": duration})
    runs: dict[str, list[float]] = {}
    try:
        for _ in range(repeats):
            for worker in (True, False):
                for name, field in fields.items():
                    group.__dict__["field"] = field  # the group's cached field: every role made below uses it
                    wall = list(run_saving(scenario, sk, options=LoopOptions(worker=worker))[0]["wall"])
                    runs.setdefault(f"{name}{'' if worker else '_no_worker'}", []).append(median_ms(wall))
    finally:
        group.__dict__.pop("field", None)
    return {"bits": bits, "repeats": repeats, **{name: {"median_ms": statistics.median(v), "runs_ms": v}
                                                 for name, v in runs.items()}}


def bench_record_and_replay(bits: int, work: Path) -> dict:
    """`encmc record` of the 15-s free session as a user runs it (whole command), and a replay of it."""
    sk = key_for(bits)
    keyfiles.save_key_pair(sk, work / f"k{bits}", force=True)
    exe = Path(sys.executable).with_name("encmc")
    archive = work / f"free{bits}.h5"
    t = time.perf_counter()
    proc = _run([str(exe), "record", "--key", str(work / f"k{bits}.key"), "--out", str(archive), "--force",
                 "--json"])
    command_seconds = time.perf_counter() - t
    summary = json.loads(proc.stdout)
    with reader.open_archive(archive) as a:
        t = time.perf_counter()
        replay = replay_archive(get_scenario("free"), sk, a)
        replay_seconds = time.perf_counter() - t
    m = replay.metrics
    return {
        "bits": bits,
        "record_command_seconds": command_seconds,
        "record_loop_seconds": summary["loop_seconds"],
        "real_time_factor": 15.0 / command_seconds,
        "record_step_median_ms": summary["step_median_ms"],
        "record_step_p99_ms": summary["step_p99_ms"],
        "replay_seconds": replay_seconds,
        "replay_step_median_ms": m["step_median_ms"],
        "replay_step_p99_ms": m["step_p99_ms"],
        "replay_over_record_step": m["step_median_ms"] / summary["step_median_ms"],
    }


def bench_randomness(bits: int, repeat: int) -> dict:
    """How fast one core makes the encryption randomness: (g^r, h^r, h^-r) triples in batches of 64, as the
    worker makes them, and the modular products each triple costs (counted, see budget.py)."""
    from budget import CountingNative

    from encmc_cli.crypto.fast import limbs
    from encmc_cli.crypto.fast.pool import fresh_triples
    from encmc_cli.crypto.fast.tables import fixed_base_tables

    pk = key_for(bits).public
    t = time.perf_counter()
    tables = fixed_base_tables(pk)
    tables_seconds = time.perf_counter() - t
    fresh_triples(pk, tables, 64)
    per_batch = statistics.median(timed(lambda: fresh_triples(pk, tables, 64), repeat))
    counter = CountingNative(limbs.native)
    limbs.native = counter
    try:
        fresh_triples(pk, tables, 64)
    finally:
        limbs.native = counter.native
    per_second = 64 / per_batch
    return {"bits": bits, "window": tables[0].window, "table_rows": tables[0].limbs,
            "table_mb": 2 * tables[0].table.nbytes / 2**20, "tables_seconds": tables_seconds,
            "triple_us": 1e6 / per_second, "triples_per_second_one_core": per_second,
            "products_per_triple": sum(counter.counts.values()) / 64,
            "bilateral_steps_per_second_one_core": per_second / 18}


def bench_stored_randomness(bits: int, rate: float, seconds: float, work: Path) -> dict:
    """Randomness made ahead (``encmc randomness``): the time to make a file for ``seconds`` of a one-joint
    recording at ``rate`` Hz (one core, as the command makes it), its bytes per second of session, and the time
    one block of the loop's takes costs (read, zeroed on disk, cursor, fsync: the file's thread does it)."""
    from encmc_cli.crypto.fast import stored
    from encmc_cli.crypto.fast.pool import Encryptor

    pk = key_for(bits).public
    count = int(np.ceil(seconds * stored.encryptions_per_second(rate)))
    path = work / f"ahead{bits}.rnd"
    t = time.perf_counter()
    stored.make(pk, path, count, force=True)
    make_seconds = time.perf_counter() - t
    with stored.StoredRandomness(path, pk) as pool:
        takes = timed(lambda: pool.take(Encryptor.STORED_BLOCK), max(1, min(20, count // Encryptor.STORED_BLOCK)))
    path.unlink()
    return {"bits": bits, "rate_hz": rate, "session_seconds": seconds, "triples": count,
            "make_seconds": make_seconds, "make_seconds_per_session_second": make_seconds / seconds,
            "mb_per_session_second": count * stored.triple_bytes(pk) / seconds / 2**20,
            "take_block": Encryptor.STORED_BLOCK, "take_block_ms": median_ms(takes)}


def bench_joints(bits: int, duration: float, repeats: int) -> dict:
    """Bilateral steps of arms of one and two joints (both arms, every joint's plant and controller sides, the
    physics), from saving runs of the free scenario: the built-in one-axis loop, the one-axis MuJoCo arm and the
    yaw-and-pitch MuJoCo arm, all through the one loop. Taking turns, ``repeats`` runs each, medians of the runs."""
    sk = key_for(bits)
    out: dict = {"bits": bits, "repeats": repeats}
    configs = (("builtin_one_axis_loop", "builtin", lambda s: run_saving(s, sk)[0]["wall"]),
               ("mujoco_yaw", "yaw", lambda s: run_saving(s, sk)[0]["wall"]),
               ("mujoco_yaw_pitch", "yaw-pitch", lambda s: run_saving(s, sk)[0]["wall"]))
    runs: dict[str, list[tuple[float, float]]] = {name: [] for name, _, _ in configs}
    for _ in range(repeats):
        for name, model, run in configs:
            scenario = get_scenario("free").override({"duration": duration, "robot.model": model})
            wall = list(run(scenario))
            runs[name].append((median_ms(wall), p99_ms(wall)))
    for name, results in runs.items():
        medians, p99s = zip(*results)
        out[name] = {"median_ms": statistics.median(medians), "median_ms_range": [min(medians), max(medians)],
                     "p99_ms": statistics.median(p99s)}
    out["two_over_one_joint"] = out["mujoco_yaw_pitch"]["median_ms"] / out["mujoco_yaw"]["median_ms"]
    return out


def bench_six_joints(duration: float, repeats: int) -> dict:
    """Bilateral steps of the six-joint arm (ur5e-free: both arms, every joint's plant and controller sides, the
    arm model's feedforward, the physics) at 128 and 2048 bits, dense and sparse, taking turns, ``repeats`` runs
    each, medians of the runs."""
    out: dict = {"scenario": "ur5e-free", "repeats": repeats}
    runs: dict[str, list[tuple[float, float]]] = {}
    for _ in range(repeats):
        for bits in (128, 2048):
            sk = key_for(bits)
            for config, options in (("dense", LoopOptions()), ("sparse", LoopOptions(sparse=True))):
                scenario = get_scenario("ur5e-free").override({"duration": duration})
                wall = list(run_saving(scenario, sk, options=options)[0]["wall"])
                runs.setdefault(f"{config}_{bits}", []).append((median_ms(wall), p99_ms(wall)))
    for name, results in runs.items():
        medians, p99s = zip(*results)
        out[name] = {"median_ms": statistics.median(medians), "median_ms_range": [min(medians), max(medians)],
                     "p99_ms": statistics.median(p99s)}
    return out


def bench_realtime(bits: int, Ts: float, seconds: float, runs: int, work: Path, extra: tuple[str, ...] = (),
                   randomness_joints: int = 0) -> dict:
    """`encmc record --realtime` at ``Ts`` (the whole command, archive written), ``runs`` times: late periods;
    ``extra``: more options (e.g. another robot); ``randomness_joints``: with randomness made ahead for an arm of
    that many joints (`encmc randomness`, a new file before each run, not timed), as a user at high rates runs it."""
    sk = key_for(bits)
    keyfiles.save_key_pair(sk, work / f"rt{bits}", force=True)
    exe = Path(sys.executable).with_name("encmc")
    out = []
    for _ in range(runs):
        ahead: tuple[str, ...] = ()
        if randomness_joints:
            _run([str(exe), "randomness", str(work / f"rt{bits}.pub"), "--seconds", str(seconds + 2), "--rate",
                  str(1 / Ts), "--joints", str(randomness_joints), "--out", str(work / "rt.rnd"), "--force"])
            ahead = ("--randomness", str(work / "rt.rnd"))
        proc = _run([str(exe), "record", "--key", str(work / f"rt{bits}.key"), "--out", str(work / "rt.h5"),
                     "--force", "--json", "--realtime", "--set", f"controller.Ts={Ts}", "--set",
                     f"duration={seconds}", *extra, *ahead])
        r = json.loads(proc.stdout)
        out.append({k: r[k] for k in ("steps", "deadline_misses", "worst_lateness_ms", "latency_median_ms",
                                      "latency_p99_ms")})
        out[-1]["late_percent"] = 100 * r["deadline_misses"] / r["steps"]
        (work / "rt.rnd").unlink(missing_ok=True)
    return {"bits": bits, "Ts": Ts, "seconds": seconds, "options": list(extra),
            "randomness_ahead": bool(randomness_joints), "runs": out}


def bench_realtime_chain(bits: int, scenario: str, seconds: float, runs: int, work: Path) -> dict:
    """``scenario`` end to end on the wall clock, ``runs`` times: `encmc record --realtime`, `encmc scale` (α =
    (1, 2), no key) and `encmc replay --realtime` of the scaled archive (whole commands): late periods of each."""
    sk = key_for(bits)
    keyfiles.save_key_pair(sk, work / f"chain{bits}", force=True)
    exe = str(Path(sys.executable).with_name("encmc"))
    key, recorded, scaled = str(work / f"chain{bits}.key"), str(work / "chain.h5"), str(work / "chain-scaled.h5")
    out = []
    for _ in range(runs):
        record = _run([exe, "record", "--key", key, "--scenario", scenario, "--duration", str(seconds),
                       "--out", recorded, "--force", "--json", "--realtime"])
        _run([exe, "scale", recorded, "--alpha", "1,2", "--out", scaled, "--force"])
        replay = _run([exe, "replay", scaled, "--key", key, "--json", "--realtime"])
        run = {}
        for phase, proc in (("record", record), ("replay", replay)):
            r = json.loads(proc.stdout)
            run[phase] = {k: r[k] for k in ("steps", "deadline_misses", "worst_lateness_ms", "latency_median_ms",
                                            "latency_p99_ms", "step_median_ms")}
            run[phase]["late_percent"] = 100 * r["deadline_misses"] / r["steps"]
        out.append(run)
    return {"bits": bits, "scenario": scenario, "seconds": seconds, "runs": out}


SCALE_CHILD = r"""
import json, resource, sys, time
from pathlib import Path
from encmc_cli.memory.reader import open_archive
from encmc_cli.memory.edits import scale_archive
from encmc_cli.memory.retime import retime_archive
src, dst, mode = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3]
with open_archive(src, content=False) as a:
    t = time.perf_counter()
    if mode == "retime":  # β = 2: two terms per signal for twice the steps, weights encrypted per row
        steps = retime_archive(a, 2.0, dst, force=True)["steps"] * 2  # output ciphertexts per signal
    else:
        scale_archive(a, (2.0, 1.0), dst, force=True, worker=mode == "worker")
        steps = a.steps
    seconds = time.perf_counter() - t
print(json.dumps({"seconds": seconds, "steps": steps,
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "worker_peak_rss_mb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024}))
"""


def bench_scale(bits: int, sizes: list[int], work: Path) -> list[dict]:
    """`scale` throughput (ciphertexts/s) and the scaling process's peak memory, by archive length; `retime`
    (β = 2, output ciphertexts/s: two terms of both signals per output step) beside it.

    The archives repeat real ciphertexts (generating 10^6 fresh ones would dominate the run); the work of
    scaling does not depend on their values.
    """
    sk = key_for(bits)
    pk = sk.public
    block = elgamal.encrypt(pk, np.linspace(-1, 1, 1024), 1e6, bound=3.2)
    rows = fmt.to_rows(block.c1, block.c2, fmt.width(pk))
    specs = [fmt.SignalSpec("theta", 0, "rad", "", 1e6, 3.2, float(np.log2(3.2e6 + 257))),
             fmt.SignalSpec("tau_ext", 1, "N m", "", 1e6, 2, float(np.log2(2e6 + 257)))]
    out = []
    for n in sizes:
        src = work / f"scale{n}.h5"
        session = {"scenario": "free", "Ts": 0.02, "steps": n, "phi_magnitude_bits": 25.6, "gain_phi": 1e6}
        writer.write_archive(src, pk, session, specs, [],
                        ({"theta": rows[: min(1024, n - i)], "tau_ext": rows[: min(1024, n - i)]}
                         for i in range(0, n, 1024)), force=True)
        runs = {}
        for mode in ("worker", "serial", "retime"):  # the default (a worker on the second core), one process alone
            proc = _run([sys.executable, "-c", SCALE_CHILD, str(src), str(work / f"scaled{n}.h5"), mode])
            runs[mode] = json.loads(proc.stdout)
            runs[mode]["ciphertexts_per_second"] = 2 * runs[mode]["steps"] / runs[mode]["seconds"]
        r = {**runs["worker"], "bits": bits,
             "serial_ciphertexts_per_second": runs["serial"]["ciphertexts_per_second"],
             "worker_over_serial": runs["worker"]["ciphertexts_per_second"]
             / runs["serial"]["ciphertexts_per_second"],
             "retime_ciphertexts_per_second": runs["retime"]["ciphertexts_per_second"],
             "retime_peak_rss_mb": runs["retime"]["peak_rss_mb"]}
        out.append(r)
        for f in (src, work / f"scaled{n}.h5"):
            f.unlink()
    return out


def bench_products(bits_list: tuple[int, ...] = (128, 1024, 2048, 3072), count: int = 256,
                   repeat: int = 300) -> list[dict]:
    """µs per Montgomery product for each code this machine runs: the scalar products in portable C and with
    mulx/adcx/adox, and AVX-512 IFMA's eight at once; and where constants take tables (Field.constants), the
    product by ``count`` distinct constants from their tables on the default scalar code ("tables"). One C call
    over ``count`` independent products (in cache), the codes taking turns ``repeat`` times; the minimum (the
    arithmetic's own cost, what a quiet moment of this shared machine gives) and the median."""
    from encmc_cli.crypto.fast import limbs
    from encmc_cli.crypto.fast.limbs import Field
    from encmc_cli.crypto.secret import generate

    if limbs.native is None:
        return [{"skipped": "the C part was not built"}]
    before, out = limbs.scalar_code(), []
    codes = [("portable", 0, True)] + ([("adx", 0, False)] if limbs.scalar_code(False) == "adx" else [])
    codes += [("ifma", 1, None)] if 1 in limbs.native.kernels() else []
    rng = np.random.default_rng(1)
    try:
        for bits in bits_list:
            p = generate(bits).public.group.p
            samples: dict[str, list[float]] = {name: [] for name, _, _ in codes}
            fields = {name: Field(p, kernel=kernel) for name, kernel, _ in codes}
            operands = {}
            for name, field in fields.items():
                a = field.from_ints([int(x) for x in rng.integers(1, 2**62, size=count)])
                operands[name] = (a, field.to_mont(a))
            tabled = Field(p, kernel=0, tables=True)
            if tabled.n >= limbs.TABLES_FROM_LIMBS:
                a = tabled.from_ints([int(x) for x in rng.integers(1, 2**62, size=count)])
                samples["tables"], tables = [], tabled.constants(tabled.to_mont(a))
            for _ in range(repeat):
                for name, _, portable in codes:
                    if portable is not None:
                        limbs.scalar_code(portable)
                    a, b = operands[name]
                    t = time.perf_counter()
                    fields[name].mul(a, b)
                    samples[name].append((time.perf_counter() - t) / count)
                if "tables" in samples:
                    limbs.scalar_code(before == "portable")
                    t = time.perf_counter()
                    tabled.mul_constants(a, tables)
                    samples["tables"].append((time.perf_counter() - t) / count)
            out.append({"bits": bits, "count": count, "repeat": repeat,
                        **{name: {"min_us": 1e6 * min(v), "median_us": 1e6 * statistics.median(v)}
                           for name, v in samples.items()}})
    finally:
        limbs.scalar_code(before == "portable")
    return out


def bench_mont_vs_gmp(work: Path) -> dict:
    """benchmarks/mont_vs_gmp.c (encmc's scalar kernels, portable C and mulx/adcx/adox, against GMP's mpn layer,
    2048 bits), built with and without -march=native, where a C compiler and GMP's header are present."""
    import sysconfig

    out: dict = {}
    common = ["-O3", "-funroll-loops", f"-I{sysconfig.get_paths()['include']}", "-ffunction-sections",
              "-fdata-sections", "-Wl,--gc-sections"]
    for label, flags in (("portable", common), ("native", [*common, "-march=native"])):
        exe = work / f"mont_vs_gmp_{label}"
        built = subprocess.run(["cc", *flags, "-o", str(exe), str(ROOT / "benchmarks" / "mont_vs_gmp.c"), "-lgmp"],
                               capture_output=True, text=True)
        if built.returncode != 0:
            return {"skipped": "no C compiler or no gmp.h here"}
        text = _run([str(exe)]).stdout
        out[label] = {line.split(":")[0].strip(): float(line.split(":")[1].split()[0])
                      for line in text.splitlines() if line.endswith(" us")}
    return out


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown"


#: Sections that run on their own (``--only``): each one measures everything it reports, its peer included.
SECTIONS = {
    "stored_randomness": lambda quick, work: [bench_stored_randomness(bits, 500.0, 1.0 if quick or bits > 2048
                                                                      else 2.0, work) for bits in (128, 2048, 3072)],
    "six_joints": lambda quick, work: bench_six_joints(5.0 if quick else 15.0, 1 if quick else 3),
    "realtime_500hz": lambda quick, work: bench_realtime(2048, 0.002, 10.0 if quick else 60.0, 1 if quick else 3,
                                                         work),
    "realtime_50hz_six_joints": lambda quick, work: bench_realtime(2048, 0.02, 20.0 if quick else 60.0,
                                                                   1 if quick else 2, work,
                                                                   ("--scenario", "ur5e-free")),
    # the same with randomness made ahead (`record --randomness`), and the rates that need it
    "realtime_500hz_ahead": lambda quick, work: bench_realtime(2048, 0.002, 10.0 if quick else 60.0,
                                                               1 if quick else 2, work, randomness_joints=1),
    "realtime_50hz_six_joints_ahead": lambda quick, work: bench_realtime(2048, 0.02, 20.0 if quick else 60.0,
                                                                         1 if quick else 2, work,
                                                                         ("--scenario", "ur5e-free"),
                                                                         randomness_joints=6),
    "realtime_1khz_2048_ahead": lambda quick, work: bench_realtime(2048, 0.001, 10.0 if quick else 30.0, 1, work,
                                                                   randomness_joints=1),
    "realtime_1khz_128_free": lambda quick, work: bench_realtime(128, 0.001, 10.0 if quick else 60.0,
                                                                 1 if quick else 2, work),
    "budget": lambda quick, work: _budget(quick),
    "schemes": lambda quick, work: _schemes(quick),
}


def _schemes(quick: bool) -> dict:
    """ElGamal and the lattice scheme side by side (schemes.py)."""
    from schemes import bench_schemes

    return bench_schemes(quick)


def _budget(quick: bool) -> list[dict]:
    """The products a step needs, counted, against its CPU time (budget.py), at 128 and 2048 bits."""
    from budget import budget

    return [budget(128, 5.0, 2 if quick else 3), budget(2048, 5.0, 2 if quick else 3)]


def _run_sections(names: list[str], quick: bool, out: Path) -> None:
    results = json.loads(out.read_text()) if out.exists() else {}
    with tempfile.TemporaryDirectory(dir=ROOT / "benchmarks") as tmp:
        for name in names:
            results[name] = SECTIONS[name](quick, Path(tmp))
            results.setdefault("updated", {})[name] = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
            print(json.dumps(results[name], indent=1), flush=True)
    out.write_text(json.dumps(results, indent=1, ensure_ascii=False) + "\n")
    print(f"wrote {out}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="fewer repeats and smaller archives")
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results.json"))
    parser.add_argument("--only", choices=sorted(SECTIONS), action="append",
                        help="run this section alone and replace its figures in --out (the others kept, its date "
                             "under 'updated'); repeatable")
    args = parser.parse_args()
    quick = args.quick
    if args.only:
        _run_sections(args.only, quick, Path(args.out))
        return
    from encmc_cli.crypto.fast import limbs

    results: dict = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                     "machine": {"cpus": os.cpu_count(), "python": sys.version.split()[0],
                                 "cpu": _cpu_model(), "arithmetic": limbs.arithmetic()}}
    with tempfile.TemporaryDirectory(dir=ROOT / "benchmarks") as tmp:
        work = Path(tmp)
        results["products"] = bench_products()
        print(json.dumps(results["products"], indent=1), flush=True)
        results["controller_step"] = [
            bench_controller_step(128, 200, 20),
            bench_controller_step(2048, 30 if quick else 100, 2 if quick else 5),
            bench_controller_step(3072, 10 if quick else 40, 1 if quick else 3),
        ]
        print(json.dumps(results["controller_step"], indent=1), flush=True)
        results["bilateral_step"] = [bench_bilateral(128, 15.0, 2 if quick else 5),
                                     bench_bilateral(2048, 5.0 if quick else 15.0, 1 if quick else 3)]
        print(json.dumps(results["bilateral_step"], indent=1), flush=True)
        results["tables_vs_montgomery"] = bench_tables(2048, 3.0, 2 if quick else 4)
        print(json.dumps(results["tables_vs_montgomery"], indent=1), flush=True)
        results["joints"] = bench_joints(2048, 5.0 if quick else 15.0, 1 if quick else 3)
        print(json.dumps(results["joints"], indent=1), flush=True)
        results["record_replay"] = [bench_record_and_replay(128, work), bench_record_and_replay(2048, work)]
        print(json.dumps(results["record_replay"], indent=1), flush=True)
        results["scale"] = bench_scale(2048, [10_000, 100_000] if quick else [10_000, 100_000, 1_000_000], work)
        print(json.dumps(results["scale"], indent=1), flush=True)
        results["randomness"] = [bench_randomness(128, 50), bench_randomness(2048, 10 if quick else 30)]
        results["stored_randomness"] = SECTIONS["stored_randomness"](quick, work)
        print(json.dumps(results["stored_randomness"], indent=1), flush=True)
        results["budget"] = SECTIONS["budget"](quick, work)
        print(json.dumps(results["randomness"] + results["budget"], indent=1, ensure_ascii=False), flush=True)
        results["mont_vs_gmp"] = bench_mont_vs_gmp(work)
        print(json.dumps(results["mont_vs_gmp"], indent=1), flush=True)
        results["realtime_500hz"] = SECTIONS["realtime_500hz"](quick, work)
        print(json.dumps(results["realtime_500hz"], indent=1), flush=True)
        results["realtime_1khz_128"] = bench_realtime_chain(128, "contact-1khz", 15.0, 1 if quick else 3, work)
        print(json.dumps(results["realtime_1khz_128"], indent=1), flush=True)
        results["realtime_50hz_two_joints"] = bench_realtime(2048, 0.02, 20.0 if quick else 60.0, 1 if quick else 3,
                                                             work, ("--set", "robot.model=yaw-pitch"))
        print(json.dumps(results["realtime_50hz_two_joints"], indent=1), flush=True)
        results["six_joints"] = bench_six_joints(5.0 if quick else 15.0, 1 if quick else 3)
        print(json.dumps(results["six_joints"], indent=1), flush=True)
        for name in ("realtime_50hz_six_joints", "realtime_500hz_ahead", "realtime_50hz_six_joints_ahead",
                     "realtime_1khz_2048_ahead", "realtime_1khz_128_free"):
            results[name] = SECTIONS[name](quick, work)
            print(json.dumps(results[name], indent=1), flush=True)
        results["schemes"] = SECTIONS["schemes"](quick, work)
        print(json.dumps(results["schemes"], indent=1), flush=True)
        from network import bench_network

        results["network"] = bench_network(quick, work)
    Path(args.out).write_text(json.dumps(results, indent=1, ensure_ascii=False) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
