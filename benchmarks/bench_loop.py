"""What the Zenoh loop costs: per-slot overhead of a lockstep ``cotwin run`` against ``cotwin simulate``,
and the measurement-to-command latency with the rule controller.

Runs, on this machine:

1. ``simulate`` in one process (the plant and the rule controller, no transport), best of ``--repeats``;
2. ``cotwin run`` lockstep (twin and controller as two processes over Zenoh on loopback, no estimator,
   no recorder, sensor noise off), ``--repeats`` times; then the same with the Kalman estimator and the
   recorder (the whole chain, five processes).

Figures: the twin's loop time per slot minus simulate's time per slot (the transport's overhead per
slot: JSON encoding, publication, the controller's decoding and Observation rebuild, the round trip,
the per-slot diagnostics); the latency from the twin handing measurement k to Zenoh to its callback
receiving command k (p50, p99 over slots 1.. of every repeat; the first slot of a run, which pays
first-call costs, is reported on its own), and the same less the controller's own act time (the
transport's part); the wall time of a one-day lockstep loop after start-up, and the start-up itself
(process start, imports, links).

Prints a table and, as its last line, one JSON object whose keys say their units.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def bench_simulate(scenario: str, repeats: int) -> dict:
    from controllers.rule import RuleBasedController
    from twin.scenario import load_scenario
    from twin.sim import simulate

    sc = load_scenario(scenario)
    simulate(sc, RuleBasedController(), days=1, seed=0)  # warm caches (weather, prices)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        traj = simulate(sc, RuleBasedController(), days=1, seed=0)
        times.append(time.perf_counter() - t0)
    return {"day_s": min(times), "slot_ms": min(times) / len(traj) * 1e3, "slots": len(traj)}


def bench_run(scenario: str, repeats: int, estimator: str, record: bool, tmp: Path, codec: str = "json") -> dict:
    from bridge.launcher import RunOptions, run

    loops, starts, lat, transport, loop_ms, first = [], [], [], [], [], []
    slots = 0
    for i in range(repeats):
        r = run(RunOptions(scenario=scenario, controller="rule", estimator=estimator, sensor_noise=False,
                           no_record=not record, record=str(tmp / f"bench-{estimator}-{i}.rrd") if record else None,
                           keep_samples=True, verbose=False, codec=codec))
        if not r["complete"]:
            raise RuntimeError(f"benchmark run {i} did not complete: {r.get('logs')}")
        b = r["buildings"]["b1"]
        slots = b["slots"]
        loops.append(b["loop_s"])
        starts.append(r["timing"]["startup_s"])
        lat.extend(b["latency_samples_ms"][1:])  # steady state; the first slot pays first-call costs
        transport.extend(b["transport_samples_ms"][1:])
        first.append(b["latency_samples_ms"][0])
        loop_ms.append(b["loop_s"] / slots * 1e3)
    return {"loop_s": float(np.median(loops)), "loop_s_all": loops, "startup_s": float(np.median(starts)),
            "slot_ms": float(np.median(loop_ms)), "slots": slots,
            "latency_p50_ms": float(np.percentile(lat, 50)), "latency_p99_ms": float(np.percentile(lat, 99)),
            "transport_p50_ms": float(np.percentile(transport, 50)),
            "transport_p99_ms": float(np.percentile(transport, 99)), "samples": len(lat),
            "first_slot_latency_ms": float(np.median(first)), "samples_ms": lat,
            "latency_p99_all_slots_ms": float(np.percentile(lat + first, 99))}


def bench_run_at(rev: str, scenario: str, repeats: int, tmp: Path) -> dict:
    """:func:`bench_run` (twin + rule controller, JSON codec) of an earlier version: its tree extracted from git
    into a temporary folder (``git archive``), run there in a subprocess with this Python."""
    import subprocess

    tree = tmp / f"tree-{rev}"
    if not tree.exists():
        tree.mkdir(parents=True)
        archive = subprocess.run(["git", "archive", rev], cwd=ROOT, check=True, capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", str(tree)], input=archive, check=True)
    code = ("import json, sys; sys.path.insert(0, '.'); from bridge.launcher import RunOptions, run; "
            f"r = run(RunOptions(scenario={scenario!r}, controller='rule', estimator='none', sensor_noise=False, "
            "no_record=True, keep_samples=True, verbose=False)); b = r['buildings']['b1']; "
            "print(json.dumps({'complete': r['complete'], 'samples_ms': b['latency_samples_ms'][1:], "
            "'slot_ms': b['loop_s'] / b['slots'] * 1e3}))")
    runs = []
    for _ in range(repeats):
        out = subprocess.run([sys.executable, "-c", code], cwd=tree, check=True, capture_output=True, text=True)
        r = json.loads(out.stdout.strip().splitlines()[-1])
        if not r["complete"]:
            raise RuntimeError(f"the {rev} run did not complete")
        runs.append(r)
    return _merge(runs) | {"samples_ms": [x for r in runs for x in r["samples_ms"]]}


def _merge(runs: list[dict]) -> dict:
    """Runs of one repeat each, pooled: latency percentiles over all their slots."""
    lat = [x for r in runs for x in r["samples_ms"]]
    return {"latency_p50_ms": float(np.percentile(lat, 50)), "latency_p99_ms": float(np.percentile(lat, 99)),
            "slot_ms": float(np.median([r["slot_ms"] for r in runs])), "samples": len(lat)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", default="kolkata-summer")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--no-full-chain", action="store_true", help="skip the run with estimator and recorder")
    p.add_argument("--baseline", metavar="REV", default=None,
                   help="also run twin + rule controller of an earlier version (a git revision, e.g. 231348c for "
                        "v0.1), interleaved with today's, one repeat each in turn, so that both see the same load")
    args = p.parse_args(argv)
    import tempfile

    tmp = Path(tempfile.mkdtemp(prefix="cotwin-bench-"))
    sim = bench_simulate(args.scenario, args.repeats)
    bare = bench_run(args.scenario, args.repeats, "none", False, tmp)
    packed = bench_run(args.scenario, args.repeats, "none", False, tmp, codec="compact")
    full = None if args.no_full_chain else bench_run(args.scenario, max(1, args.repeats - 1), "kalman", True, tmp)
    paired = None
    if args.baseline:
        now_runs, then_runs = [], []
        for _ in range(args.repeats):
            then_runs.append(bench_run_at(args.baseline, args.scenario, 1, tmp))
            now_runs.append(bench_run(args.scenario, 1, "none", False, tmp))
        paired = {"now": _merge(now_runs), "then": _merge(then_runs)}

    rows = [("simulate (one process)", sim["slot_ms"], None, None, sim["day_s"], None),
            ("run: twin + rule controller", bare["slot_ms"], bare["latency_p50_ms"], bare["latency_p99_ms"],
             bare["loop_s"], bare["startup_s"]),
            ("run: twin + rule, compact codec", packed["slot_ms"], packed["latency_p50_ms"], packed["latency_p99_ms"],
             packed["loop_s"], packed["startup_s"])]
    if full:
        rows.append(("run: + kalman estimator + recorder", full["slot_ms"], full["latency_p50_ms"],
                     full["latency_p99_ms"], full["loop_s"], full["startup_s"]))
    print(f"cotwin loop benchmark: {args.scenario}, one day of {sim['slots']} slots, {args.repeats} repeats, "
          f"{os.cpu_count()} CPUs, Python {platform.python_version()}")
    print(f"{'':<36}{'per slot':>10}{'latency p50':>13}{'latency p99':>13}{'day loop':>10}{'start-up':>10}")
    for name, slot_ms, p50, p99, day_s, start in rows:
        cell = lambda v, u: f"{v:.2f} {u}" if v is not None else "-"  # noqa: E731
        print(f"{name:<36}{cell(slot_ms, 'ms'):>10}{cell(p50, 'ms'):>13}{cell(p99, 'ms'):>13}"
              f"{cell(day_s, 's'):>10}{cell(start, 's'):>10}")
    overhead = bare["slot_ms"] - sim["slot_ms"]
    print(f"\ntransport overhead per slot (run - simulate): {overhead:.2f} ms")
    print(f"measurement-to-command latency, slots 1..47 of every repeat: p50 {bare['latency_p50_ms']:.2f} ms, "
          f"p99 {bare['latency_p99_ms']:.2f} ms; less the controller's act time: p50 {bare['transport_p50_ms']:.2f} "
          f"ms, p99 {bare['transport_p99_ms']:.2f} ms")
    print(f"with the compact codec (packed float64 arrays): per slot {packed['slot_ms'] - sim['slot_ms']:.2f} ms over "
          f"simulate; less the controller's act time: p50 {packed['transport_p50_ms']:.2f} ms, "
          f"p99 {packed['transport_p99_ms']:.2f} ms")
    if paired:
        a, b = paired["then"], paired["now"]
        print(f"against {args.baseline}, interleaved ({args.repeats} runs each, {b['samples']} slots): latency p50 "
              f"{a['latency_p50_ms']:.2f} -> {b['latency_p50_ms']:.2f} ms, p99 {a['latency_p99_ms']:.2f} -> "
              f"{b['latency_p99_ms']:.2f} ms, per slot {a['slot_ms']:.2f} -> {b['slot_ms']:.2f} ms")
    print(f"first slot of a run (first-call costs in both processes): {bare['first_slot_latency_ms']:.2f} ms "
          f"(median); p99 over all slots {bare['latency_p99_all_slots_ms']:.2f} ms")
    out = {"scenario": args.scenario, "slots": sim["slots"], "repeats": args.repeats,
           "simulate_slot_ms": sim["slot_ms"], "simulate_day_s": sim["day_s"],
           "lockstep_slot_ms": bare["slot_ms"], "overhead_per_slot_ms": overhead,
           "p50_latency_ms": bare["latency_p50_ms"], "p99_latency_ms": bare["latency_p99_ms"],
           "p50_transport_ms": bare["transport_p50_ms"], "p99_transport_ms": bare["transport_p99_ms"],
           "first_slot_latency_ms": bare["first_slot_latency_ms"],
           "p99_latency_all_slots_ms": bare["latency_p99_all_slots_ms"],
           "lockstep_day_s": bare["loop_s"], "startup_s": bare["startup_s"],
           "compact_overhead_per_slot_ms": packed["slot_ms"] - sim["slot_ms"],
           "compact_p50_transport_ms": packed["transport_p50_ms"],
           "compact_p99_transport_ms": packed["transport_p99_ms"],
           "compact_p99_latency_ms": packed["latency_p99_ms"]}
    if full:
        out.update({"full_chain_slot_ms": full["slot_ms"], "full_chain_p50_latency_ms": full["latency_p50_ms"],
                    "full_chain_p99_latency_ms": full["latency_p99_ms"], "full_chain_day_s": full["loop_s"],
                    "full_chain_startup_s": full["startup_s"]})
    if paired:
        out.update({"baseline": args.baseline, "baseline_p50_latency_ms": paired["then"]["latency_p50_ms"],
                    "baseline_p99_latency_ms": paired["then"]["latency_p99_ms"],
                    "baseline_slot_ms": paired["then"]["slot_ms"],
                    "paired_p50_latency_ms": paired["now"]["latency_p50_ms"],
                    "paired_p99_latency_ms": paired["now"]["latency_p99_ms"],
                    "paired_slot_ms": paired["now"]["slot_ms"]})
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
