"""The networked configuration measured over loopback: real `encmc serve` processes, real CURVE.

- step latency at 2048 bits with the controller side remote against in-process (same runs, interleaved);
- bytes per step each way (the protocol's payload, exact; and what crossed the loopback interface per step);
- `record --realtime` at 50 Hz and 500 Hz with the controller side remote (late periods, missed replies);
- N concurrent sessions on one controller service: throughput and latency against N;
- `scale` on the memory service against the local command, on the same archive.

Run by bench.py (``bash benchmarks/run.sh``), or alone: ``python benchmarks/network.py [--quick]`` (merges its
block into benchmarks/results.json). On 2 cores the services, the loop and its randomness worker share the
machine: the remote figures include that competition, which a separate controller host would not have.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from encmc_cli.loops.arms import joint_bounds
from encmc_cli.crypto import elgamal, keyfiles, secret
from encmc_cli.loops.saving import run_saving, saving_steps
from encmc_cli.loops.trace import collect
from encmc_cli.memory import format as fmt
from encmc_cli.memory import writer
from encmc_cli.net.controller_client import remote_controllers
from encmc_cli.net.protocol import HEADER
from encmc_cli.net.transport import generate_transport_keys
from encmc_cli.roles.plant import LoopOptions
from encmc_cli.sim.scenarios import get_scenario

ROOT = Path(__file__).resolve().parent.parent
EXE = Path(sys.executable).with_name("encmc")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextmanager
def service(kind: str, work: Path, *args: str):
    """`encmc serve KIND` on a free loopback port; yields its address."""
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    log = open(work / f"{kind}-{port}.log", "w")
    proc = subprocess.Popen([str(EXE), "serve", kind, "--listen", address, "--identity",
                             str(work / f"{kind}.zkey"), *args], stderr=log)
    deadline = time.monotonic() + 30
    while "listening on" not in (work / f"{kind}-{port}.log").read_text():
        if proc.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"{kind} service did not start")
        time.sleep(0.05)
    try:
        yield address, port
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
        log.close()


def _loopback_bytes() -> int:
    """Bytes the loopback interface has carried (each byte counted once: sent = received on lo)."""
    for line in Path("/proc/net/dev").read_text().splitlines():
        if line.strip().startswith("lo:"):
            return int(line.split(":", 1)[1].split()[0])
    return 0


def bench_latency(sk: secret.SecretKey, address: str, work: Path, duration: float, repeats: int) -> dict:
    """Bilateral steps of the free scenario, in-process and with both controller sides on the service."""
    scenario = get_scenario("free").override({"duration": duration})
    runs: dict[str, list[tuple[float, float]]] = {"in_process": [], "remote": []}
    wire: list[float] = []
    for _ in range(repeats):
        wall = list(run_saving(scenario, sk, options=LoopOptions())[0]["wall"])
        runs["in_process"].append((1e3 * statistics.median(wall), 1e3 * float(np.percentile(wall, 99))))
        before = _loopback_bytes()
        with remote_controllers(address, work / "controller.zpub", sk.public, 5.0, work / "robot.zkey") as make:
            trace = collect(saving_steps(scenario, sk, LoopOptions(), controllers=make), scenario)[0]
        wire.append((_loopback_bytes() - before) / scenario.steps)
        wall = list(trace["wall"])
        runs["remote"].append((1e3 * statistics.median(wall), 1e3 * float(np.percentile(wall, 99))))
    out: dict = {"bits": sk.public.group.bits, "steps": scenario.steps, "repeats": repeats}
    for name, values in runs.items():
        medians, p99s = zip(*values)
        out[name] = {"median_ms": statistics.median(medians), "median_ms_range": [min(medians), max(medians)],
                     "p99_ms": statistics.median(p99s)}
    out["remote_over_in_process"] = out["remote"]["median_ms"] / out["in_process"]["median_ms"]
    out["loopback_bytes_per_bilateral_step"] = statistics.median(wire)
    return out


def payload_bytes(bits: int) -> dict:
    """The protocol's bytes per arm and step (header, fields and body of STEP and of PRODUCTS; CURVE adds
    16 bytes of MAC and a few of framing per frame), dense and sparse Φ."""
    w = (bits + 7) // 8
    frame = HEADER.size
    dense, sparse = 88, 35  # Φ's entries, all or the non-zero ones (sim.design's Φ has 35)
    return {"bits": bits, "up_per_arm": frame + 11 * 2 * w,
            "down_per_arm_dense": frame + dense * 2 * w, "down_per_arm_sparse": frame + sparse * 2 * w,
            "open_per_arm_dense_bytes": dense * 2 * w}


def bench_realtime_remote(bits: int, Ts: float, seconds: float, runs: int, address: str, work: Path) -> dict:
    """`encmc record --realtime --controller ...` at ``Ts`` (whole command), ``runs`` times."""
    out = []
    for _ in range(runs):
        proc = subprocess.run([str(EXE), "record", "--key", str(work / f"k{bits}.key"), "--out", str(work / "rt.h5"),
                               "--force", "--json", "--realtime", "--set", f"controller.Ts={Ts}", "--set",
                               f"duration={seconds}", "--controller", address, "--controller-key",
                               str(work / "controller.zpub"), "--identity", str(work / "robot.zkey"),
                               "--max-misses", "1000000"], capture_output=True, text=True)
        if proc.returncode != 0:
            out.append({"error": proc.stderr.strip().splitlines()[-1]})
            continue
        r = json.loads(proc.stdout)
        out.append({k: r[k] for k in ("steps", "deadline_misses", "controller_misses", "worst_lateness_ms",
                                      "latency_median_ms", "latency_p99_ms")})
        out[-1]["late_percent"] = 100 * r["deadline_misses"] / r["steps"]
    return {"bits": bits, "Ts": Ts, "seconds": seconds, "runs": out}


def _session_client(address: str, work: str, bits: int, seconds: float, start: float, queue) -> None:  # noqa: ANN001
    """One plant side asking for one arm's products back to back (one request outstanding), for ``seconds``."""
    from encmc_cli.crypto import keyfiles as kf
    from encmc_cli.net.controller_client import ControllerLink
    from encmc_cli.net.transport import load_identity, load_public
    from encmc_cli.roles.plant import PlantSide
    from encmc_cli.sim.design import controller_matrix

    sk = kf.load_secret_key(Path(work) / f"k{bits}.key")
    scenario = get_scenario("free")
    plant = PlantSide(sk, scenario.gains.xi, joint_bounds(scenario), LoopOptions(worker=False))
    phi = controller_matrix(scenario.controller)
    enc, cols = plant.parameters(phi, scenario.gains.phi, scenario.bounds.phi_bound(phi))
    own = plant.send(np.zeros(9))
    other = own.take([5, 7])
    link = ControllerLink(address, load_public(Path(work) / "controller.zpub"), sk.public,
                          load_identity(Path(work) / "robot.zkey"))
    ctrl = link.controller(enc, cols, 5.0)
    ctrl.submit(own, other)
    ctrl.collect()  # the session is open
    while time.time() < start:
        time.sleep(0.001)
    latencies = []
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        t = time.perf_counter()
        ctrl.submit(own, other)
        ctrl.collect()
        latencies.append(time.perf_counter() - t)
    ctrl.close()
    link.close()
    queue.put(latencies)


def bench_sessions(bits: int, address: str, work: Path, counts: list[int], seconds: float) -> list[dict]:
    """N plant sides at once on one controller service: steps served per second, and each step's latency."""
    out = []
    ctx = multiprocessing.get_context("spawn")
    for n in counts:
        queue = ctx.Queue()
        start = time.time() + 3.0 + 0.5 * n  # every client connected and its session open before the clock runs
        procs = [ctx.Process(target=_session_client, args=(address, str(work), bits, seconds, start, queue))
                 for _ in range(n)]
        for p in procs:
            p.start()
        results = [queue.get(timeout=120) for _ in procs]
        for p in procs:
            p.join()
        all_latencies = [x for r in results for x in r]
        out.append({"sessions": n, "bits": bits, "steps_per_second": len(all_latencies) / seconds,
                    "latency_median_ms": 1e3 * statistics.median(all_latencies),
                    "latency_p99_ms": 1e3 * float(np.percentile(all_latencies, 99))})
        print(json.dumps(out[-1]), flush=True)
    return out


def bench_scale_remote(bits: int, steps: int, work: Path) -> dict:
    """`encmc scale` of one archive: the local command on a file, and on the memory service (whole commands)."""
    sk = secret.generate(bits)
    pk = sk.public
    block = elgamal.encrypt(pk, np.linspace(-1, 1, 1024), 1e6, bound=3.2)
    rows = fmt.to_rows(block.c1, block.c2, fmt.width(pk))
    specs = [fmt.SignalSpec("theta", 0, "rad", "", 1e6, 3.2, float(np.log2(3.2e6 + 257))),
             fmt.SignalSpec("tau_ext", 1, "N m", "", 1e6, 2, float(np.log2(2e6 + 257)))]
    root = work / "store"
    root.mkdir(exist_ok=True)
    session = {"scenario": "free", "Ts": 0.02, "steps": steps, "phi_magnitude_bits": 25.6, "gain_phi": 1e6}
    writer.write_archive(root / "big.h5", pk, session, specs, [],
                         ({"theta": rows[: min(1024, steps - i)], "tau_ext": rows[: min(1024, steps - i)]}
                          for i in range(0, steps, 1024)), force=True)
    out: dict = {"bits": bits, "steps": steps}
    t = time.perf_counter()
    local = subprocess.run([str(EXE), "scale", str(root / "big.h5"), "--alpha", "2,1", "--out",
                            str(work / "local.h5"), "--force", "--json"], capture_output=True, text=True, check=True)
    out["local_command_seconds"] = time.perf_counter() - t
    out["local_ciphertexts_per_second"] = json.loads(local.stdout)["ciphertexts_per_second"]
    with service("memory", work, "--root", str(root)) as (_, port):
        t = time.perf_counter()
        remote = subprocess.run([str(EXE), "scale", f"encmc://127.0.0.1:{port}/big", "--alpha", "2,1", "--out",
                                 f"encmc://127.0.0.1:{port}/scaled", "--force", "--json", "--memory-key",
                                 str(work / "memory.zpub"), "--identity", str(work / "robot.zkey")],
                                capture_output=True, text=True, check=True)
        out["memory_command_seconds"] = time.perf_counter() - t
        out["memory_ciphertexts_per_second"] = json.loads(remote.stdout)["ciphertexts_per_second"]
    out["memory_over_local"] = out["memory_command_seconds"] / out["local_command_seconds"]
    return out


def bench_network(quick: bool, work: Path) -> dict:
    for name in ("controller", "memory", "robot"):
        generate_transport_keys(work / name, force=True)
    keys = {bits: secret.generate(bits) for bits in (128, 2048)}
    for bits, sk in keys.items():
        keyfiles.save_key_pair(sk, work / f"k{bits}", force=True)
    results: dict = {"payload": [payload_bytes(128), payload_bytes(2048)]}
    with service("controller", work) as (address, _):
        results["latency"] = [bench_latency(keys[2048], address, work, 5.0 if quick else 10.0, 2 if quick else 3),
                              bench_latency(keys[128], address, work, 5.0, 2 if quick else 3)]
        print(json.dumps(results["latency"], indent=1), flush=True)
        results["realtime"] = [
            bench_realtime_remote(2048, 0.02, 10.0 if quick else 30.0, 1 if quick else 2, address, work),
            bench_realtime_remote(2048, 0.002, 10.0 if quick else 60.0, 1 if quick else 2, address, work)]
        print(json.dumps(results["realtime"], indent=1), flush=True)
        results["sessions"] = bench_sessions(2048, address, work, [1, 2, 4, 8], 3.0 if quick else 6.0)
    results["scale"] = bench_scale_remote(2048, 10_000 if quick else 100_000, work)
    print(json.dumps(results["scale"], indent=1), flush=True)
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", default=str(ROOT / "benchmarks" / "results.json"))
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(dir=ROOT / "benchmarks") as tmp:
        block = bench_network(args.quick, Path(tmp))
    path = Path(args.out)
    results = json.loads(path.read_text()) if path.exists() else {}
    results["network"] = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "cpus": os.cpu_count(),
                          **block}
    path.write_text(json.dumps(results, indent=1, ensure_ascii=False) + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
