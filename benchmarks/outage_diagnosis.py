"""Where a controller's extra cost on outage days comes from: per day, its fuel, unserved energy, total
cost and the battery's SOC when the grid goes out, against a reference controller (the MPC by default).

    python benchmarks/outage_diagnosis.py [--scenario kolkata-outage] [--split test|validation|train]
        [--dates 2024-05-09,...] [--controllers mpc,rule,ddpg,td3,combo,combo-priced] [--reference mpc]
        [--checkpoint NAME=FOLDER] [--json]

It runs the controllers with ``run_compare`` (what ``cotwin compare`` wraps: same days, same seed). The
table has one row per controller and day; then one JSON line (keys carry units).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def per_day(traj) -> list[dict]:
    """One dict per date of a trajectory: fuel [Rs], unserved [kWh], total cost [Rs], the outage's
    window [h of day] and the SOC at its start (NaN on a day without an outage) [-], the SOC at its end."""
    slot_h = float(traj.meta.get("slot_s", 1800)) / 3600.0
    dates = np.asarray(traj["date"])
    rows = []
    for d in dict.fromkeys(dates.tolist()):
        m = dates == d
        grid = np.asarray(traj["grid_available"], bool)[m]
        soc0 = np.asarray(traj["soc_start"], float)[m]
        soc1 = np.asarray(traj["soc"], float)[m]
        slots = np.asarray(traj["slot"], int)[m]
        out = np.nonzero(~grid)[0]
        rows.append({
            "date": str(d),
            "outage_h": f"{slots[out[0]] * slot_h:g}-{(slots[out[-1]] + 1) * slot_h:g}" if out.size else "",
            "soc_at_outage": float(soc0[out[0]]) if out.size else float("nan"),
            "soc_after_outage": float(soc1[out[-1]]) if out.size else float("nan"),
            "fuel_rs": float(np.sum(np.asarray(traj["fuel_cost_rs"], float)[m])),
            "unserved_kwh": float(np.sum(np.asarray(traj["unserved_kw"], float)[m]) * slot_h),
            "total_cost_rs": float(np.sum(np.asarray(traj["total_cost_rs"], float)[m])),
        })
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="kolkata-outage")
    ap.add_argument("--split", default="test", choices=("test", "validation", "train"))
    ap.add_argument("--dates", default=None, help="comma-separated ISO dates (of any split) instead of --split")
    ap.add_argument("--days", type=int, default=None)
    ap.add_argument("--controllers", default="mpc,rule,ddpg,td3,combo,combo-priced")
    ap.add_argument("--reference", default="mpc")
    ap.add_argument("--checkpoint", action="append", default=[], metavar="NAME=FOLDER")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)

    from controllers.evaluate import run_compare

    options = {}
    for item in args.checkpoint:
        name, _, folder = item.partition("=")
        options[name] = {"checkpoint": folder}
    dates = [dt.date.fromisoformat(d.strip()) for d in args.dates.split(",")] if args.dates else None
    res = run_compare(args.scenario, args.controllers, days=args.days, split=args.split, options=options,
                      progress=not args.json, dates=dates)
    days = {name: per_day(t) for name, t in res["trajectories"].items()}
    ref = days.get(args.reference)
    lines = ["| controller | date | outage [h] | SOC at outage | ref SOC at outage | SOC after | fuel [Rs] | "
             "unserved [kWh] | total cost [Rs] | ref total [Rs] | extra [Rs] |", "|" + "---|" * 11]
    summary = {}
    for name, rows in days.items():
        for i, r in enumerate(rows):
            rr = ref[i] if ref else None
            if not r["outage_h"] and name != args.reference:
                continue  # a day without an outage: not this table's subject (the totals below include it)
            extra = r["total_cost_rs"] - rr["total_cost_rs"] if rr else float("nan")
            lines.append(f"| {name} | {r['date']} | {r['outage_h']} | {r['soc_at_outage']:.2f} | "
                         f"{rr['soc_at_outage'] if rr else float('nan'):.2f} | {r['soc_after_outage']:.2f} | "
                         f"{r['fuel_rs']:,.0f} | {r['unserved_kwh']:.2f} | {r['total_cost_rs']:,.0f} | "
                         f"{rr['total_cost_rs'] if rr else float('nan'):,.0f} | {extra:+,.0f} |")
        k = res["kpis"][name]
        out_days = [r for r in rows if r["outage_h"]]
        summary[name] = {
            "total_cost_rs": k["total_cost_rs"], "fuel_cost_rs": k["fuel_cost_rs"], "unserved_kwh": k["unserved_kwh"],
            "outage_days_total_cost_rs": sum(r["total_cost_rs"] for r in out_days),
            "other_days_total_cost_rs": sum(r["total_cost_rs"] for r in rows if not r["outage_h"]),
            "mean_soc_at_outage": float(np.mean([r["soc_at_outage"] for r in out_days])) if out_days else None,
            "ratio_to_reference": (k["total_cost_rs"] / res["kpis"][args.reference]["total_cost_rs"]
                                   if args.reference in res["kpis"] else None),
        }
    if not args.json:
        print("\n".join(lines))
        print()
        print("| controller | total cost [Rs] | on outage days | on other days | fuel [Rs] | unserved [kWh] | "
              "mean SOC at outage | total / ref |")
        print("|" + "---|" * 8)
        for name, s in summary.items():
            print(f"| {name} | {s['total_cost_rs']:,.0f} | {s['outage_days_total_cost_rs']:,.0f} | "
                  f"{s['other_days_total_cost_rs']:,.0f} | {s['fuel_cost_rs']:,.0f} | {s['unserved_kwh']:.2f} | "
                  f"{s['mean_soc_at_outage'] if s['mean_soc_at_outage'] is not None else float('nan'):.2f} | "
                  f"{s['ratio_to_reference'] or float('nan'):.3f} |")
    print(json.dumps({"scenario": args.scenario, "split": args.split, "dates": res["dates"],
                      "controllers": summary}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
