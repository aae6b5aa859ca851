"""Throughput of the twin's plant step: simulated zone-slots per second for 1, 64 and 1024 buildings.

Each building runs one day (48 slots) of the default scenario with varying commands; the exogenous
inputs are cut once beforehand so that only the physics is timed. Single-threaded BLAS.

    python benchmarks/bench_twin.py [--json]
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from twin.plant import Command, PlantState, step_slot  # noqa: E402
from twin.scenario import load_scenario  # noqa: E402
from twin.world import World  # noqa: E402


def run(batch: int, repeats: int) -> dict:
    sc = load_scenario("kolkata-summer")
    p = sc.params
    world = World(sc)
    dates = [sc.test_days[b % len(sc.test_days)] for b in range(batch)]
    world.prefetch(dates)
    inputs = [world.slot_inputs(dates, k) for k in range(p.slots_per_day)]
    rng = np.random.default_rng(0)
    cmds = [Command(rng.uniform(p.hvac.flow_lo, p.hvac.flow_hi, (batch, p.n_zones)),
                    rng.uniform(-15, 15, batch), np.where(rng.random(batch) < 0.2, 15.0, 0.0))
            for _ in range(p.slots_per_day)]
    best = float("inf")
    for _ in range(repeats):
        state = PlantState(np.full((batch, p.n_zones), 28.0), np.full(batch, 0.5), np.zeros(batch))
        t0 = time.perf_counter()
        for k in range(p.slots_per_day):
            state, _ = step_slot(p, state, cmds[k], inputs[k])
        best = min(best, time.perf_counter() - t0)
    zone_slots = batch * p.n_zones * p.slots_per_day
    return {"buildings": batch, "day_s": best, "zone_slots_per_s": zone_slots / best}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--json", action="store_true", help="print only the JSON line")
    args = ap.parse_args()
    rows = [run(1, 20), run(64, 5), run(1024, 3)]
    if not args.json:
        print(f"{'buildings':>10} {'one day [ms]':>14} {'zone-slots/s':>14}")
        for r in rows:
            print(f"{r['buildings']:>10} {r['day_s'] * 1e3:>14.1f} {r['zone_slots_per_s']:>14,.0f}")
        print("aim: one building-day well under 50 ms; >= 1,000,000 zone-slots/s at 1024 buildings (one core)")
    print(json.dumps({
        "one_building_day_ms": rows[0]["day_s"] * 1e3,
        "zone_slots_per_s_1": rows[0]["zone_slots_per_s"],
        "zone_slots_per_s_64": rows[1]["zone_slots_per_s"],
        "zone_slots_per_s_1024": rows[2]["zone_slots_per_s"],
        "day_1024_buildings_s": rows[2]["day_s"],
    }))


if __name__ == "__main__":
    main()
