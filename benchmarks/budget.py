"""The arithmetic a bilateral step needs, counted, against the CPU time it takes.

Every modular product of the loop runs in ``_montgomery.c``. This module wraps that module in a counter that
attributes each call to its kind by the caller (the controller side's ⊗, the plant side's Dec+, the last
product of encryption, the encryption randomness), runs a saving loop in one process (no randomness worker,
so that its products are counted and its CPU time is in the process's), and compares

    Σ (products of a kind per step) × (measured cost of one product)

with the process's CPU time per step. Not a test: numbers for the README's table (benchmarks/bench.py calls it).
"""

from __future__ import annotations

import sys
import time
from collections import Counter

import numpy as np

from encmc_cli.crypto.fast import limbs

#: The caller's function (module file stem, function name) that decides a product's kind.
KINDS = {("controller", "products"): "⊗ (controller side)", ("elgamal", "times"): "⊗ (controller side)",
         ("decplus", "__call__"): "Dec+ (plant side)", ("decplus", "_columns"): "Dec+ (plant side)",
         ("decplus", "usual_psi"): "Dec+ (plant side)", ("steps", "try_times"): "⊗ (controller side)",
         ("pool", "encrypt_within"): "encryption (m h^r)", ("decplus", "__init__"): "set-up", ("pool", "encrypt_elements"): "encryption (m h^r)",
         ("pool", "encrypt_values"): "encryption (m h^r)",
         ("pool", "fresh_triples"): "randomness (g^r, h^r, h^-r)", ("tables", "__init__"): "set-up",
         ("elgamal", "__init__"): "set-up"}


#: The suffix of the kinds whose products run one at a time (scalar) whatever the kernel.
SCALAR = ", one at a time"
#: The suffix of the products by a constant from its table (Field.constants), which cost less than Montgomery's.
TABLES = ", from tables"


def _tables(mod) -> bool:
    return len(mod) > 2 and mod[2] > 0


def _kind() -> str:
    frame = sys._getframe(2)
    while frame is not None:
        stem = frame.f_code.co_filename.rsplit("/", 1)[-1].removesuffix(".py")
        kind = KINDS.get((stem, frame.f_code.co_name))
        if kind is not None:
            return kind
        frame = frame.f_back
    return "other"


class CountingNative:
    """``_montgomery`` with a count of the products each call makes, by kind."""

    def __init__(self, native) -> None:
        self.native = native
        self.counts: Counter[str] = Counter()

    def __getattr__(self, name: str):
        return getattr(self.native, name)

    def mul(self, out, a, b, p, mod, *args):
        # every residue of out is one product
        self.counts[_kind() + (TABLES if _tables(mod) else "")] += out.size // out.shape[-1]
        return self.native.mul(out, a, b, p, mod, *args)

    def dec_sums(self, products, g_mont, h_mont, cols, column_c1, column_y, order, ends, p, q, mod, plus, minus,
                 mismatch):
        failed = self.native.dec_sums(products, g_mont, h_mont, cols, column_c1, column_y, order, ends, p, q, mod,
                                      plus, minus, mismatch)
        # the check for each (by g^-r), two more where it holds (by h^-r, then by the column's hint)
        self.counts[_kind() + (TABLES if _tables(mod) else "")] += 2 * len(g_mont) - failed
        self.counts[_kind()] += len(g_mont) - failed
        return failed

    def dec_plus_psi(self, products, gains, bits, plan_gains, plan_bits, phi_c2, cols, columns, *args):
        usual = self.native.dec_plus_psi(products, gains, bits, plan_gains, plan_bits, phi_c2, cols, columns, *args)
        if usual:  # the honest c2 of every entry (a product by its constant), and Dec of each used column (two)
            mod = args[9]  # after phi_codes, r2, hints, order, ends, group_gains, group_rows, p, q
            self.counts[_kind() + (TABLES if _tables(mod) else "")] += len(plan_gains)
            self.counts[_kind()] += 2 * len(columns)
        return usual

    def encode_encrypt(self, out, values, gains, triples, p, ninv, max_shift, *bounds):
        done = self.native.encode_encrypt(out, values, gains, triples, p, ninv, max_shift, *bounds)
        if done:  # one product per value (m h^r); otherwise the reference encoder's mul is counted instead
            self.counts[_kind()] += len(values)
        return done

    def powers(self, out, table, p, ninv, rows, window, exps, ewidth):
        digits = np.frombuffer(exps, dtype=np.uint8).reshape(-1, ewidth)
        count = 0
        for e in digits:
            value = int.from_bytes(e.tobytes(), "little")
            nonzero = sum(1 for i in range(rows) if (value >> (window * i)) & ((1 << window) - 1))
            count += max(nonzero - 1, 0)
        self.counts[_kind()] += count
        return self.native.powers(out, table, p, ninv, rows, window, exps, ewidth)

    # chains of dependent products (the batch inversion) are one product at a time: scalar, on every kernel
    def prefix_products(self, out, x, *args):
        self.counts[_kind() + SCALAR] += max(len(x) - 1, 0)
        return self.native.prefix_products(out, x, *args)

    def back_substitute(self, out, x, *args):
        self.counts[_kind() + SCALAR] += 2 * max(len(x) - 1, 0)
        return self.native.back_substitute(out, x, *args)


def product_cost_us(bits: int, kernel: int | None = None, count: int = 20000, repeat: int = 7,
                    tables: bool = False, constants: int = 704) -> float:
    """Median µs per Montgomery product at ``bits`` on ``kernel`` (default: the machine's), in one C call over
    ``count`` products; with ``tables``, per product by a constant from its table, ``constants`` of them taken
    in turn (704: a dense 2048-bit bilateral step's, so that the tables are read from where the loop reads
    them)."""
    from encmc_cli.crypto.fast.limbs import Field
    from encmc_cli.crypto.secret import generate

    field = Field(generate(bits).public.group.p, kernel=kernel, tables=tables or None)
    rng = np.random.default_rng(1)
    a = field.from_ints([int(x) for x in rng.integers(1, 2**62, size=count)])
    if tables:
        b = field.constants(field.to_mont(a[:constants]))
        ib = np.arange(count, dtype=np.int64) % len(b)
        product = lambda: field.mul_constants(a, b, None, ib)  # noqa: E731
    else:
        b = field.to_mont(a)
        product = lambda: field.mul(a, b)  # noqa: E731
    samples = []
    for _ in range(repeat):
        t = time.perf_counter()
        product()
        samples.append(time.perf_counter() - t)
    return 1e6 * float(np.median(samples)) / count


def budget(bits: int, duration: float = 5.0, runs: int = 3) -> dict:
    """Products per bilateral step by kind, their predicted time, and the measured CPU time per step; the ratio
    of the two is the median of the runs' own ratios (each run priced at the costs measured right before it)."""
    from encmc_cli.crypto.secret import generate
    from encmc_cli.loops.saving import run_saving
    from encmc_cli.roles.plant import LoopOptions
    from encmc_cli.sim.scenarios import get_scenario

    if limbs.native is None:
        return {"bits": bits, "error": "the C part was not built"}
    sk = generate(bits)
    scenario = get_scenario("free").override({"duration": duration})
    options = LoopOptions(worker=False)
    run_saving(scenario.override({"duration": 10 * scenario.Ts}), sk, options=options)  # tables, imports
    counter = CountingNative(limbs.native)
    limbs.native = counter
    try:
        run_saving(scenario, sk, options=options)
    finally:
        limbs.native = counter.native
    steps = scenario.steps
    per_step = {kind: n / steps for kind, n in counter.counts.items() if not kind.startswith("set-up")}
    tabled = bool(sk.public.group.field.table_rows)

    def costs() -> tuple[float, float, float]:
        cost = product_cost_us(bits)
        return cost, product_cost_us(bits, kernel=0), product_cost_us(bits, tables=True) if tabled else cost

    def predicted(cost: float, scalar_cost: float, table_cost: float) -> float:
        return sum(n * (scalar_cost if kind.endswith(SCALAR) else table_cost if kind.endswith(TABLES) else cost)
                   for kind, n in per_step.items()) / 1e3

    # each run's CPU time beside the products' costs measured just before it: on a shared machine whose speed
    # changes by 2x within minutes, a ratio of figures taken minutes apart says more about the machine
    cpu, ratios, samples = [], [], []
    for _ in range(runs):
        sample = costs()
        t = time.process_time()
        run_saving(scenario, sk, options=options)
        cpu.append((time.process_time() - t) / steps)
        samples.append(sample)
        ratios.append(1e3 * cpu[-1] / predicted(*sample))
    plain = []
    for _ in range(runs):  # the same loop without a key: the arms, the bookkeeping, no cryptography
        t = time.process_time()
        run_saving(scenario, None, options=options)
        plain.append((time.process_time() - t) / steps)
    cost, scalar_cost, table_cost = (float(np.median(column)) for column in zip(*samples))
    predicted_ms = predicted(cost, scalar_cost, table_cost)
    measured_ms = 1e3 * float(np.median(cpu))
    return {"bits": bits, "steps": steps, "products_per_step": per_step, "product_us": cost,
            "scalar_product_us": scalar_cost, "table_product_us": table_cost, "kernel": sk.public.group.field.kernel,
            "predicted_ms": predicted_ms, "cpu_ms_per_step": measured_ms,
            "plaintext_cpu_ms_per_step": 1e3 * float(np.median(plain)),
            "measured_over_predicted_by_run": ratios,
            "measured_over_predicted": float(np.median(ratios))}


if __name__ == "__main__":
    import json

    for b in (128, 2048):
        print(json.dumps(budget(b), indent=1, ensure_ascii=False))
