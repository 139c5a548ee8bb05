"""The performance tables, printed from benchmarks/results.json (so that README, docs and run agree).

    python benchmarks/tables.py [results.json]            # every table, on stdout
    python benchmarks/tables.py --readme [results.json]   # README.md's headline table, written in place
"""

from __future__ import annotations

import json
import statistics
import sys
from pathlib import Path


def _ms(x: float) -> str:
    return f"{x:.3g} ms" if x < 1000 else f"{x / 1000:.3g} s"


def controller_table(r: dict) -> list[str]:
    out = ["| key | ECLib 2.0.2 | ECLib, short secret key | encmc reference path | encmc fast path | "
           "same, randomness made ahead | fast vs ECLib |", "| --- | --- | --- | --- | --- | --- | --- |"]
    for c in r["controller_step"]:
        out.append(f"| {c['bits']} bits | {_ms(c['eclib_ms'])} | {_ms(c['eclib_short_key_ms'])} | "
                   f"{_ms(c['encmc_reference_ms'])} | {_ms(c['encmc_fast_ms'])} | "
                   f"{_ms(c['encmc_fast_randomness_ahead_ms'])} | {c['speedup_fast_vs_eclib']:.0f}x "
                   f"({c['speedup_fast_randomness_ahead_vs_eclib']:.0f}x ahead) |")
    return out


def system_rows(r: dict) -> dict[str, str]:
    b128, b2048 = r["bilateral_step"]
    rows = {}
    for b in (b128, b2048):
        d = b["dense"]
        rows[f"bilateral {b['bits']}"] = (f"{d['median_ms']:.3f} ({d['median_ms_range'][0]:.3f}–"
                                          f"{d['median_ms_range'][1]:.3f}) / {d['p99_ms']:.2f} ms")
        rows[f"sparse {b['bits']}"] = f"{b['sparse']['median_ms']:.3f} ms"
        if "period_ms" in d:  # a period's whole cost, its randomness made before it included
            rows[f"period {b['bits']}"] = (f"{d['period_ms']:.3f} ms with the worker, "
                                           f"{b['dense_no_worker']['period_ms']:.3f} ms without")
        else:
            rows[f"no worker {b['bits']}"] = f"{b['dense_no_worker']['median_ms']:.3f} ms"
    rows["scale"] = " / ".join(f"{s['ciphertexts_per_second'] / 1e3:.0f}k" for s in r["scale"]) + " ct/s (alone: " + \
        " / ".join(f"{s['serial_ciphertexts_per_second'] / 1e3:.0f}k" for s in r["scale"]) + "); peak RSS " + \
        " / ".join(f"{s['peak_rss_mb']:.0f}" for s in r["scale"]) + " MB" + \
        ("; retime β = 2: " + " / ".join(f"{s['retime_ciphertexts_per_second'] / 1e3:.0f}k" for s in r["scale"])
         + " output ct/s" if "retime_ciphertexts_per_second" in r["scale"][0] else "")
    rt = r["realtime_500hz"]["runs"]
    rows["500 Hz"] = ", ".join(f"{x['late_percent']:.2f} %" for x in rt) + " late (latency median " + \
        ", ".join(f"{x['latency_median_ms']:.2f}" for x in rt) + " ms, p99 " + \
        ", ".join(f"{x['latency_p99_ms']:.2f}" for x in rt) + " ms, worst " + \
        ", ".join(f"{x['worst_lateness_ms']:.0f}" for x in rt) + " ms late)"
    if "joints" in r:
        j = r["joints"]
        rows["joints 2048"] = " / ".join(
            f"{j[k]['median_ms']:.2f} ({j[k]['median_ms_range'][0]:.2f}–{j[k]['median_ms_range'][1]:.2f}), "
            f"p99 {j[k]['p99_ms']:.2f} ms" for k in ("builtin_one_axis_loop", "mujoco_yaw", "mujoco_yaw_pitch")) + \
            f" (one axis / MuJoCo yaw / yaw-pitch; two over one joint {j['two_over_one_joint']:.2f}x)"
    if "realtime_50hz_two_joints" in r:
        rt2 = r["realtime_50hz_two_joints"]["runs"]
        rows["50 Hz, 2 joints"] = ", ".join(f"{x['late_percent']:.2f} %" for x in rt2) + " late (latency median " + \
            ", ".join(f"{x['latency_median_ms']:.2f}" for x in rt2) + " ms, p99 " + \
            ", ".join(f"{x['latency_p99_ms']:.2f}" for x in rt2) + " ms)"
    if "six_joints" in r:
        six = r["six_joints"]
        rows["6 joints"] = " / ".join(f"{six[k]['median_ms']:.2f} ms" for k in ("dense_128", "sparse_128", "dense_2048",
                                                                               "sparse_2048")) + \
            " (128 bits dense / sparse, 2048 bits dense / sparse; ur5e-free, both arms)"
    if "realtime_50hz_six_joints" in r:
        rt6 = r["realtime_50hz_six_joints"]["runs"]
        rows["50 Hz, 6 joints"] = ", ".join(f"{x['late_percent']:.2f} %" for x in rt6) + \
            " late at 2048 bits (latency median " + ", ".join(f"{x['latency_median_ms']:.2f}" for x in rt6) + \
            " ms, p99 " + ", ".join(f"{x['latency_p99_ms']:.2f}" for x in rt6) + " ms)"
    for name, label in (("realtime_500hz_ahead", "500 Hz, randomness ahead"),
                        ("realtime_50hz_six_joints_ahead", "50 Hz, 6 joints, randomness ahead"),
                        ("realtime_1khz_2048_ahead", "1 kHz, 2048 bits, randomness ahead"),
                        ("realtime_1khz_128_free", "1 kHz, 128 bits (free)")):
        if name in r:
            runs = r[name]["runs"]
            rows[label] = (", ".join(f"{x['late_percent']:.3f} % ({x['deadline_misses']} of {x['steps']})"
                                     for x in runs)
                           + f" late over {r[name]['seconds']:g} s (latency p99 "
                           + ", ".join(f"{x['latency_p99_ms']:.2f}" for x in runs) + " ms, worst "
                           + ", ".join(f"{x['worst_lateness_ms']:.1f}" for x in runs) + " ms late)")
    if "realtime_1khz_128" in r:
        kilo = r["realtime_1khz_128"]
        chain = kilo["runs"]
        rows["1 kHz, 128 bits"] = "; ".join(
            f"{phase} " + ", ".join(f"{x[phase]['late_percent']:.2f} %" for x in chain) + " late (p99 "
            + ", ".join(f"{x[phase]['latency_p99_ms']:.2f}" for x in chain) + " ms)"
            for phase in ("record", "replay")) + f" ({kilo['scenario']}, {kilo['seconds']:g} s, scaled by α = (1, 2))"
    for rr in r["record_replay"]:
        rows[f"record {rr['bits']}"] = (f"{rr['record_command_seconds']:.2f} s ({rr['real_time_factor']:.0f}x real "
                                        f"time); replay step {rr['replay_step_median_ms']:.3f} ms "
                                        f"({rr['replay_over_record_step']:.2f}x a saving step)")
    return rows


def budget_table(r: dict) -> list[str]:
    out = []
    for b in r["budget"]:
        table = b.get("table_product_us", b["product_us"])
        out.append(f"{b['bits']} bits (product {b['product_us']:.3f} µs, "
                   f"one at a time {b['scalar_product_us']:.3f} µs, from a table {table:.3f} µs):")
        out.append("")
        out.append("| kind | products per step | × cost |")
        out.append("| --- | --- | --- |")
        for kind, n in sorted(b["products_per_step"].items(), key=lambda kv: -kv[1]):
            cost = _product_cost(b, kind)
            out.append(f"| {kind} | {n:.1f} | {n * cost / 1e3:.3f} ms |")
        out.append(f"| **predicted** | {sum(b['products_per_step'].values()):.0f} | **{b['predicted_ms']:.3f} ms** |")
        out.append(f"| **measured CPU per step** (plaintext loop alone: {b['plaintext_cpu_ms_per_step']:.3f} ms) | | "
                   f"**{b['cpu_ms_per_step']:.3f} ms** ({b['measured_over_predicted']:.2f}x"
                   + (f"; by run {', '.join(f'{x:.2f}' for x in b['measured_over_predicted_by_run'])}"
                      if "measured_over_predicted_by_run" in b else "") + ") |")
        out.append("")
    return out


#: The kinds of product a step makes on its own path: the randomness is made ahead or by the worker, off it.
_OFF_THE_PATH = ("randomness", "set-up")


def _product_cost(b: dict, kind: str) -> float:
    """The measured cost (µs) of one product of ``kind`` at the budget's key size."""
    if kind.endswith("one at a time"):
        return b["scalar_product_us"]
    if kind.endswith("from tables"):
        return b.get("table_product_us", b["product_us"])
    return b["product_us"]


def floor_table(r: dict) -> list[str]:
    """Per key size: the products a bilateral step needs on its own path (counted by budget.py), what they cost
    at the measured price of one product, and the step's measured median against that floor."""
    steps = {b["bits"]: b for b in r["bilateral_step"]}
    out = ["| key | products a step needs | their cost (the floor) | step, median (dense) | step / floor |",
           "| --- | --- | --- | --- | --- |"]
    for b in r["budget"]:
        on_path = {k: n for k, n in b["products_per_step"].items() if not k.startswith(_OFF_THE_PATH)}
        floor_ms = sum(n * _product_cost(b, k) for k, n in on_path.items()) / 1e3
        step = steps.get(b["bits"])
        median = step["dense"]["median_ms"] if step else float("nan")
        out.append(f"| {b['bits']} bits | {sum(on_path.values()):.0f} | {floor_ms:.3f} ms | {median:.3f} ms | "
                   f"{median / floor_ms:.1f}x |")
    return out


def beside_table(t: dict) -> list[str]:
    """benchmarks/turns.json: this tree and another taking turns in one sitting (median over the rounds, the
    rounds' spread, the ratio of the medians)."""
    this, other = t["rounds"]["this"], t["rounds"]["other"]
    commits = t.get("commits", {})
    out = [f"This tree ({commits.get('this', '?')}) and {commits.get('other', '?')} taking turns, {len(this)} "
           f"rounds, {t.get('date', '?')} (`bash benchmarks/run.sh --beside {commits.get('other', 'COMMIT')}`): a "
           "ratio inside both spreads is noise on this machine.", "",
           f"| figure | {commits.get('this', 'this')} (spread) | {commits.get('other', 'other')} (spread) | ratio |",
           "| --- | --- | --- | --- |"]
    for figure in this[0]:
        cells = []
        for rounds in (this, other):
            v = [r[figure] for r in rounds]
            cells.append(f"{statistics.median(v):.4g} ({min(v):.4g}–{max(v):.4g})")
        ratio = statistics.median(r[figure] for r in this) / statistics.median(r[figure] for r in other)
        out.append(f"| {figure} | {cells[0]} | {cells[1]} | {ratio:.2f} |")
    return out


README_BEGIN = "<!-- performance: begin"
README_END = "<!-- performance: end -->"


def _day(stamp: str) -> str:
    """The run's day as words ("24 December 2026"): the README dates its one table, without reading as a log of
    timestamped runs (results.json keeps the time)."""
    import datetime

    try:
        day = datetime.datetime.strptime(stamp[:10], "%Y-%m-%d")
    except ValueError:
        return stamp
    return f"{day.day} {day:%B %Y}"


def headline_table(r: dict) -> list[str]:
    """README's one table: the figures a new user asks for first, with the machine and the date of the run."""
    c2048 = next(c for c in r["controller_step"] if c["bits"] == 2048)
    b128, b2048 = r["bilateral_step"]
    rec = {x["bits"]: x for x in r["record_replay"]}
    biggest = r["scale"][-1]
    m = r["machine"]
    return [f"Measured {_day(r.get('date', '?'))} on {m.get('cpu', '?')} ({m['cpus']} cores), Python {m['python']}.",
            "",
            "| what | figure |", "| --- | --- |",
            f"| a bilateral step, both arms, 2048-bit key | {_ms(b2048['dense']['median_ms'])} (128 bits: "
            f"{_ms(b128['dense']['median_ms'])}) |",
            f"| the controller side's step, 2048 bits | {_ms(c2048['encmc_fast_ms'])}, "
            f"{c2048['speedup_fast_vs_eclib']:.0f}x faster than ECLib 2.0.2 ({_ms(c2048['eclib_ms'])}) |",
            f"| `encmc record` of the 15-s session, 2048 bits | {rec[2048]['record_command_seconds']:.2f} s "
            f"({rec[2048]['real_time_factor']:.0f}x real time) |",
            f"| `encmc scale`, {biggest['steps']:,}-step archive, 2048 bits | "
            f"{biggest['ciphertexts_per_second'] / 1e3:.0f}k ciphertexts/s |"]


def stored_randomness_table(r: dict) -> list[str]:
    """Randomness made ahead (``encmc randomness``): what a second of session at 500 Hz costs to make and to keep."""
    rows = r.get("stored_randomness")
    if not rows:
        return ["(not measured in this run: `python benchmarks/bench.py --only stored_randomness`)"]
    out = ["| key | triples per second of session (500 Hz, one joint) | file per second of session | time to make "
           "it, one core | a take of the loop's (block, zeroed, fsync) |", "| --- | --- | --- | --- | --- |"]
    for x in rows:
        out.append(f"| {x['bits']} bits | {x['triples'] / x['session_seconds']:,.0f} | "
                   f"{x['mb_per_session_second']:.2f} MB | {x['make_seconds_per_session_second']:.2f} s | "
                   f"{x['take_block_ms']:.2f} ms for {x['take_block']} |")
    updated = r.get("updated", {}).get("stored_randomness")
    if updated:
        out += ["", f"(this table measured {_day(updated)}, on its own)"]
    return out


def _realtime_run(e: dict) -> str:
    """One `record --realtime` run of the schemes section, in words."""
    if "error" in e:
        return f"{e['realtime_seconds']:.0f} s: stopped ({e['error']})"
    return (f"{e['realtime_seconds']:.0f} s: {e['deadline_misses']} of {e['steps']} late (median "
            f"{_ms(e['latency_median_ms'])}, p99 {_ms(e['latency_p99_ms'])}"
            + (f"; {e['controller_misses']} replies missed" if e.get("controller_misses") else "") + ")")


def schemes_table(r: dict) -> list[str]:
    """ElGamal and the lattice scheme side by side (``schemes``): keys, and the bilateral step's cryptography."""
    x = r.get("schemes")
    if not x:
        return ["(not measured in this run: `python benchmarks/bench.py --only schemes`)"]
    lat = x["lattice"]
    out = ["| scheme | security | key generation | public key file | bilateral exchange, 1 joint | 6 joints |",
           "| --- | --- | --- | --- | --- | --- |"]
    for e in x["elgamal"]:
        one, six = e["bilateral_exchange"]
        out.append(f"| ElGamal {e['bits']} bits | {e['security_bits']}-bit | {e['keygen_ms']:.0f} ms | "
                   f"{e['public_key_file_bytes'] / 1e3:.1f} KB | {_ms(one['step_ms'])} | {_ms(six['step_ms'])} |")
    one, six = lat["bilateral_exchange"]
    out.append(f"| CKKS {lat['parameters']} (N {lat['poly_degree']}, {lat['modulus_bits']}-bit modulus) | "
               f"{lat['security_bits']}-bit, post-quantum | {lat['keygen_ms']:.0f} ms | "
               f"{lat['public_key_file_bytes'] / 1e6:.1f} MB | {_ms(one['step_ms'])} | {_ms(six['step_ms'])} |")
    out += ["", f"CKKS's step: pack and encrypt ξ {_ms(one['send_ms'])}, the controller side's product "
            f"{_ms(one['controller_ms'])} (at level 1, relinearized; at the top level "
            f"{_ms(lat['product_relinearized_ms'])}, or {_ms(lat['product_ms'])} without the key switch), the "
            f"plant side's check, decryption and sums {_ms(one['receive_ms'])}; a ciphertext "
            f"{lat['ciphertext_bytes'] / 1e3:.0f} KB, the product {lat['product_bytes'] / 1e3:.0f} KB. One "
            "ciphertext holds every joint of both arms, so six joints cost about what one does. ElGamal's figures "
            "are its fast path with randomness made ahead. Neither includes the arm's simulation."]
    records = [e for e in x.get("record", []) if "archive_bytes" in e]
    if records:
        out += ["", "| key | `record` of the 15-s session (whole command) | archive | step median, p99 | "
                "from the plaintext twin |", "| --- | --- | --- | --- | --- |"]
        out += [f"| {e['key']} | {e['record_command_seconds']:.2f} s | {e['archive_bytes'] / 1e3:,.0f} KB | "
                f"{_ms(e['step_median_ms'])}, {_ms(e['step_p99_ms'])} | {1e3 * e['max_deviation_from_plaintext']:.2f}"
                " mrad |" for e in records]
    edits = [e["edits"] for e in x.get("record", []) if "edits" in e]
    if edits:
        out += ["", "The keyless edits of that archive (through the API, in one process) and its replay:", "",
                "| key | scale | retime by 2 | cut 5 s | concat | blend | smooth | replay (15 s) | replay's RMS "
                "error | from Remark 2's | retimed archive's replay |",
                "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for e in edits:
            cells = [f"{e[f'{op}_seconds']:.2f} s ({e[f'archive_bytes_{k}'] / 1e3:,.0f} KB)"
                     if f"{op}_seconds" in e else "-" for op, k in (("scale", "s"), ("retime", "r"), ("cut", "c"),
                                                                    ("concat", "j"), ("blend", "b"), ("smooth", "f"))]
            out.append(f"| {e['key']} | {' | '.join(cells)} | {e['replay_seconds']:.1f} s | "
                       f"{1e3 * e['replay_rms_error']:.2f} mrad | {1e3 * e['replay_from_plaintext_max']:.2f} mrad | "
                       f"{1e3 * e['retimed_replay_rms_error']:.2f} mrad |")
        out += ["", "Every key records the same motion (one seed). 'From Remark 2's': the largest distance of the "
                "replayed follower from the same archive replayed through the plaintext controller on the plant side "
                "(the paper's Remark 2), what the encrypted loop's quantization (ElGamal) or CKKS error changes in the "
                "motion. ElGamal's retimed archive holds two terms a step; the lattice scheme's edits each spend one "
                "of its two levels."]
    late = [e for e in x.get("record", []) if "late_percent" in e or "realtime_seconds" in e]
    if late:
        for where, runs in (("in one process", [e for e in late if "over" not in e]),
                            ("over a controller service on loopback", [e for e in late if "over" in e])):
            if runs:
                out += ["", f"`record --realtime` at 50 Hz with the lattice key, {where}: "
                        + ", ".join(_realtime_run(e) for e in runs) + "."]
    updated = r.get("updated", {}).get("schemes")
    if updated:
        out += ["", f"(this table measured {_day(updated)}, on its own)"]
    return out


def write_readme(r: dict, readme: Path) -> None:
    """Replace README's headline table (between its markers) by the one of ``r``."""
    text = readme.read_text(encoding="utf-8")
    head, rest = text.split(README_BEGIN, 1)
    marker_line, _, tail = rest.partition("\n")
    _, end = tail.split(README_END, 1)
    readme.write_text(head + README_BEGIN + marker_line + "\n" + "\n".join(headline_table(r)) + "\n" + README_END
                      + end, encoding="utf-8")


def main() -> None:
    args = [a for a in sys.argv[1:] if a != "--readme"]
    path = Path(args[0] if args else Path(__file__).parent / "results.json")
    r = json.loads(path.read_text())
    if "--readme" in sys.argv[1:]:
        write_readme(r, Path(__file__).resolve().parent.parent / "README.md")
        return
    print(f"{r.get('date', '?')}, {r['machine'].get('cpu', '?')}, {r['machine']['cpus']} cores, "
          f"Python {r['machine']['python']}, {r['machine'].get('arithmetic', '?')}\n")
    print("\n".join(controller_table(r)), "\n")
    for k, v in system_rows(r).items():
        print(f"{k}: {v}")
    print()
    for x in r["randomness"]:
        print(f"randomness {x['bits']}: {x['triple_us']:.1f} µs a triple, {x['triples_per_second_one_core']:.0f}/s on "
              f"one core = {x['bilateral_steps_per_second_one_core']:.0f} bilateral steps/s; "
              f"{x['products_per_triple']:.1f} products a triple; tables {x['table_mb']:.1f} MB in "
              f"{x['tables_seconds']:.3f} s (window {x['window']})")
    t = r.get("tables_vs_montgomery")
    if t:
        print(f"bilateral step {t['bits']} bits, constants as Montgomery residues / as tables, taking turns "
              f"{t['repeats']} times: " + "; ".join(
                  f"{label} {', '.join(f'{x:.2f}' for x in t['montgomery' + key]['runs_ms'])} / "
                  f"{', '.join(f'{x:.2f}' for x in t['tables' + key]['runs_ms'])} ms"
                  for label, key in (("with the worker", ""), ("without", "_no_worker"))))
    print()
    print("\n".join(stored_randomness_table(r)))
    print()
    print("\n".join(budget_table(r)))
    print(json.dumps(r.get("mont_vs_gmp"), indent=1))


if __name__ == "__main__":
    main()
