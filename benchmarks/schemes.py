"""ElGamal and the lattice scheme (CKKS, ckks-8192) side by side in one run: key generation, the key files'
sizes, encryption and decryption, the controller step of both arms, and the plant side's whole exchange of a
bilateral step (pack and encrypt ξ, the controller side's product, the check against the product computed again,
the decryption and the sums), for one joint and six (`bench.py --only schemes`, or the full run).

The lattice figures are the step's cryptography only, as the ElGamal ones beside them (bench.py's
``elgamal_fast_step``, once per arm): neither includes the arm's simulation. Then the whole workflow on the 15-s
free session, with each key: ``record`` (the command as a user runs it, and its archive's size), the keyless
edits through the API (scale; retime by 2; cut of 5 s; concat of two; blend and smooth, the lattice scheme's
only), and replay: its reproduction error, and the replayed follower's distance from the same archive replayed
through the plaintext controller (the paper's Remark 2: what the encrypted loop's quantization or CKKS error
changes in the motion).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from encmc_cli.crypto import keyfiles
from encmc_cli.crypto.lattice.keyfiles import save_lattice_key_pair
from encmc_cli.crypto.lattice.secret import generate
from encmc_cli.loops.arms import joint_bounds
from encmc_cli.roles.lattice_controller import LatticeControllerSide
from encmc_cli.roles.lattice_plant import LatticePlantSide
from encmc_cli.roles.layout import XI_ORDER
from encmc_cli.roles.plant import psi_bounds
from encmc_cli.sim import design
from encmc_cli.sim.scenarios import get_scenario


def _median_ms(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        started = time.perf_counter()
        fn()
        times.append(time.perf_counter() - started)
    return 1e3 * float(np.median(times))


def bench_lattice(repeat: int) -> dict:
    """The lattice scheme's figures (module docstring)."""
    started = time.perf_counter()
    sk = generate()
    out: dict = {"scheme": "ckks", "parameters": sk.public.params.name, "poly_degree": sk.public.params.poly_degree,
                 "modulus_bits": sk.public.params.log_q, "security_bits": 128,
                 "keygen_ms": 1e3 * (time.perf_counter() - started)}
    pk = sk.public
    with tempfile.TemporaryDirectory() as folder:
        pub, key = save_lattice_key_pair(sk, Path(folder) / "lat")
        out["public_key_file_bytes"], out["secret_key_file_bytes"] = pub.stat().st_size, key.stat().st_size
    values = np.random.default_rng(0).uniform(-1, 1, pk.slots)
    ct = pk.encrypt(values)
    out["encrypt_public_ms"] = _median_ms(lambda: pk.encrypt(values), repeat)
    out["encrypt_symmetric_ms"] = _median_ms(lambda: sk.encrypt_symmetric(values), repeat)
    out["decrypt_ms"] = _median_ms(lambda: sk.decrypt(ct), repeat)
    out["product_relinearized_ms"] = _median_ms(lambda: pk.multiply(ct, ct), repeat)
    out["product_ms"] = _median_ms(lambda: pk.multiply(ct, ct, relinearize=False), repeat)
    out["ciphertext_bytes"] = len(pk.ciphertext_bytes(ct))
    out["product_bytes"] = len(pk.ciphertext_bytes(pk.multiply(ct, ct, relinearize=False)))
    scenario = get_scenario("free")
    phi, bounds = design.controller_matrix(scenario.controller), psi_bounds(joint_bounds(scenario))
    out["bilateral_exchange"] = []
    for joints in (1, 6):
        plant = LatticePlantSide(sk, [phi] * joints, [bounds] * joints)
        controller = LatticeControllerSide(pk, plant.phi_for_controller())
        xis = np.random.default_rng(1).uniform(-1e-3, 1e-3, (joints, 2, len(XI_ORDER)))
        parts: dict[str, list[float]] = {"send_ms": [], "controller_ms": [], "receive_ms": []}
        for _ in range(repeat):
            t0 = time.perf_counter()
            xi = plant.send(xis)
            t1 = time.perf_counter()
            reply = controller.times(xi)
            t2 = time.perf_counter()
            psi = plant.receive(reply)
            t3 = time.perf_counter()
            for name, (a, b) in zip(parts, ((t0, t1), (t1, t2), (t2, t3))):
                parts[name].append(b - a)
        assert np.allclose(psi, np.einsum("rc,jac->jar", phi, xis), atol=1e-4)
        figures = {name: 1e3 * float(np.median(v)) for name, v in parts.items()}
        figures["step_ms"] = sum(figures.values())
        out["bilateral_exchange"].append({"joints": joints, **figures})
    return out


def bench_elgamal(bits: int, repeat: int) -> dict:
    """ElGamal's figures beside them: key generation, key files, and the bilateral exchange (both arms' fast
    controller steps, randomness made ahead, as a loop's idle time or worker makes it) for one joint and six."""
    from bench import elgamal_fast_step, representative_xi

    from encmc_cli.crypto import secret

    started = time.perf_counter()
    sk = secret.generate(bits)
    out: dict = {"scheme": "elgamal", "bits": bits, "security_bits": {2048: 112, 3072: 128}.get(bits),
                 "keygen_ms": 1e3 * (time.perf_counter() - started)}
    with tempfile.TemporaryDirectory() as folder:
        pub, key = keyfiles.save_key_pair(sk, Path(folder) / "k")
        out["public_key_file_bytes"], out["secret_key_file_bytes"] = pub.stat().st_size, key.stat().st_size
    phi, xi = design.controller_matrix(), representative_xi()
    step, refill = elgamal_fast_step(sk, phi, xi, 1e6)
    out["bilateral_exchange"] = []
    for joints in (1, 6):
        refill(11 * 2 * joints * (repeat + 1))  # every arm-joint's controller step, its randomness ready

        def exchange(calls: int = 2 * joints) -> None:
            for _ in range(calls):
                step()

        out["bilateral_exchange"].append({"joints": joints, "step_ms": _median_ms(exchange, repeat)})
    return out


def bench_edits(work: Path, name: str) -> dict:
    """The keyless edits and the replay of ``work/NAME.h5`` (the 15-s free session recorded with ``work/NAME.key``),
    timed in this process (module docstring)."""
    import warnings

    import encmc_cli as encmc

    archive, key, pub = work / f"{name}.h5", work / f"{name}.key", work / f"{name}.pub"
    lattice = name.startswith("ckks")
    public = {"public_key": pub} if lattice else {}
    out: dict = {"key": name}

    def timed(label: str, call) -> None:
        started = time.perf_counter()
        call()
        out[f"{label}_seconds"] = time.perf_counter() - started

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the key-size warnings are not what is measured
        timed("scale", lambda: encmc.scale(archive, (1.5, 0.5), out=work / f"{name}-s.h5", **public))
        timed("retime", lambda: encmc.retime(archive, 2.0, work / f"{name}-r.h5", **public))
        timed("cut", lambda: encmc.cut(archive, 5.0, 10.0, work / f"{name}-c.h5", **public))
        timed("concat", lambda: encmc.concat([archive, work / f"{name}-c.h5"], work / f"{name}-j.h5", **public))
        if lattice:
            timed("blend", lambda: encmc.blend(archive, work / f"{name}-s.h5", 0.3, pub, work / f"{name}-b.h5"))
            timed("smooth", lambda: encmc.smooth(archive, [0.25, 0.5, 0.25], pub, work / f"{name}-f.h5"))
        for edit in ("s", "r", "c", "j") + (("b", "f") if lattice else ()):
            out[f"archive_bytes_{edit}"] = (work / f"{name}-{edit}.h5").stat().st_size
        started = time.perf_counter()
        replayed = encmc.replay(archive, key)
        out["replay_seconds"] = time.perf_counter() - started
        remark2 = encmc.replay(archive, key, loop=encmc.Loop(follower="plaintext"))
        twice = encmc.replay(work / f"{name}-r.h5", key)
    out["replay_rms_error"] = replayed.metrics["rms_reproduction_error"]
    out["replay_step_median_ms"] = replayed.metrics["step_median_ms"]
    out["replay_from_plaintext_max"] = float(np.max(np.abs(replayed.trace["theta_f"] - remark2.trace["theta_f"])))
    out["retimed_replay_rms_error"] = twice.metrics["rms_reproduction_error"]
    return out


def bench_record(seconds_realtime: float, runs: int) -> list[dict]:
    """`encmc record` of the 15-s free session as a user runs it (whole command: its time and archive's size) with
    an ElGamal key of 2048 and 3072 bits and a lattice key, then `record --realtime` at 50 Hz with the lattice
    key, ``runs`` times: late periods and the step."""
    import json
    import subprocess
    import sys

    exe = str(Path(sys.executable).with_name("encmc"))
    out = []
    with tempfile.TemporaryDirectory() as folder:
        work = Path(folder)
        for name, keygen in (("elgamal-2048", ["--bits", "2048"]), ("elgamal-3072", ["--bits", "3072"]),
                             ("ckks-8192", ["--scheme", "lattice"])):
            subprocess.run([exe, "keygen", *keygen, "--out", str(work / name)], check=True, capture_output=True)
            started = time.perf_counter()
            # one seed: every key records the same motion, so that the replays' errors compare
            proc = subprocess.run([exe, "record", "--key", str(work / f"{name}.key"), "--out", str(work / f"{name}.h5"),
                                   "--seed", "1", "--json"], check=True, capture_output=True, text=True)
            r = json.loads(proc.stdout)
            out.append({"key": name, "record_command_seconds": time.perf_counter() - started,
                        "archive_bytes": (work / f"{name}.h5").stat().st_size,
                        "step_median_ms": r["step_median_ms"], "step_p99_ms": r["step_p99_ms"],
                        "max_deviation_from_plaintext": r["max_deviation_from_plaintext"]})
            out.append({"edits": bench_edits(work, name)})
        for _ in range(runs):
            out.append(_realtime(exe, work, seconds_realtime, []))
        # the same over a controller service on loopback (benchmarks/network.py's service), taking turns with it
        from network import service

        from encmc_cli.net.transport import generate_transport_keys

        for name in ("controller", "robot"):
            generate_transport_keys(work / name)
        with service("controller", work) as (address, _):
            for _ in range(runs):
                out.append({**_realtime(exe, work, seconds_realtime, [
                    "--controller", address, "--controller-key", str(work / "controller.zpub"), "--identity",
                    str(work / "robot.zkey"), "--max-misses", "1000000"]), "over": "controller service"})
    return out


def _realtime(exe: str, work: Path, seconds: float, extra: list[str]) -> dict:
    """`encmc record --realtime` at 50 Hz with the lattice key for ``seconds`` (``extra``: its options)."""
    import json
    import subprocess

    proc = subprocess.run([exe, "record", "--key", str(work / "ckks-8192.key"), "--out", str(work / "rt.h5"),
                           "--force", "--json", "--realtime", "--set", f"duration={seconds}", *extra],
                          capture_output=True, text=True)
    if proc.returncode != 0:  # e.g. a safe stop: reported as the run's result, not lost with the section's
        return {"key": "ckks-8192", "realtime_seconds": seconds, "error": (proc.stderr.strip().splitlines()
                                                                          or ["no output"])[-1][:300]}
    r = json.loads(proc.stdout)
    return {"key": "ckks-8192", "realtime_seconds": seconds, "Ts": 0.02, "steps": r["steps"],
            "deadline_misses": r["deadline_misses"], "controller_misses": r["controller_misses"],
            "worst_lateness_ms": r["worst_lateness_ms"], "latency_median_ms": r["latency_median_ms"],
            "latency_p99_ms": r["latency_p99_ms"], "late_percent": 100 * r["deadline_misses"] / r["steps"]}


def bench_schemes(quick: bool) -> dict:
    """Both schemes in one run."""
    repeat = 10 if quick else 40
    return {"lattice": bench_lattice(repeat),
            "elgamal": [bench_elgamal(2048, repeat), bench_elgamal(3072, max(5, repeat // 4))],
            "record": bench_record(20.0 if quick else 60.0, 1 if quick else 2)}
