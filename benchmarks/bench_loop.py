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

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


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
            "first_slot_latency_ms": float(np.median(first)),
            "latency_p99_all_slots_ms": float(np.percentile(lat + first, 99))}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", default="kolkata-summer")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--no-full-chain", action="store_true", help="skip the run with estimator and recorder")
    args = p.parse_args(argv)
    import tempfile

    tmp = Path(tempfile.mkdtemp(prefix="cotwin-bench-"))
    sim = bench_simulate(args.scenario, args.repeats)
    bare = bench_run(args.scenario, args.repeats, "none", False, tmp)
    packed = bench_run(args.scenario, args.repeats, "none", False, tmp, codec="compact")
    full = None if args.no_full_chain else bench_run(args.scenario, max(1, args.repeats - 1), "kalman", True, tmp)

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
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
