"""The MPC told a wrong model, the calibrated model, and the calibrated model with offset-free estimation,
on the same test days (issue 11's mismatch table, re-measured).

Each row tells the integrated MPC a wrong model of the default plant (multipliers in the scenario's
``[model]`` table). Columns, all on the plant's own test days, in one run:

- **wrong**: the MPC plans with the wrong model (its fixed-gain disturbance integrator, as shipped);
- **wrong + KF**: the same, offset-free from the Kalman filter's disturbance estimate (``observer=kalman``);
- **calibrated**: ``cotwin calibrate`` on a recording of the plant (3 weeks of the rule controller with
  sensor noise, ``examples/calibration-summer.toml``; 14 days identify, 7 validate) with the wrong model
  as the prior, then the MPC on the calibrated model file;
- **calibrated + KF**: the calibrated model, offset-free from the Kalman filter.

The matched MPC (told the truth) is measured in the same run. Usage::

    nice -n 10 python benchmarks/bench_mismatch.py [--days 12] [--workers 2] [--recording R.rrd] [--json]

A recording is made with ``cotwin run`` when none is given (about a minute). Prints a table, then one JSON
line whose keys carry units.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

CASES = {
    "matched": {},
    "C x0.5": {"capacitance_scale": 0.5},
    "C x2": {"capacitance_scale": 2.0},
    "UA x1.5": {"envelope_ua_scale": 1.5},
    "UA x0.67": {"envelope_ua_scale": 0.67},
    "COP 3 (plant 4)": {"chiller_cop_scale": 0.75},
    "C x0.7, UA x1.3, COP 3.5": {"capacitance_scale": 0.7, "envelope_ua_scale": 1.3, "chiller_cop_scale": 0.875},
}
ROOT = Path(__file__).resolve().parents[1]
CALIBRATION_SCENARIO = ROOT / "examples" / "calibration-summer.toml"


def _run(job: tuple) -> tuple:
    """One closed loop: (row, column, scenario, model table or file, observer, days) -> KPIs."""
    row, col, scenario, model, observer, days = job
    from controllers.base import make_controller
    from twin.kpi import compute_kpis
    from twin.scenario import load_scenario
    from twin.sim import simulate

    sc = load_scenario(scenario)
    if model:
        sc = sc.with_model(model)
    t0 = time.perf_counter()
    traj = simulate(sc, make_controller("mpc", observer=observer), dates=sc.test_days[:days])
    k = compute_kpis(traj)
    return row, col, {"total_cost_rs": k["total_cost_rs"], "tdis_kh": k["tdis_kh"],
                      "wall_s": time.perf_counter() - t0}


def make_recording(path: Path) -> Path:
    from bridge.launcher import RunOptions, run

    res = run(RunOptions(scenario=str(CALIBRATION_SCENARIO), controller="rule", days=21, record=str(path),
                         progress=False, verbose=False))
    if not res.get("complete"):
        raise SystemExit(f"bench_mismatch: the calibration run did not complete: {res.get('exit_codes')}")
    return path


def calibrate_all(recording: Path, folder: Path) -> dict:
    """A model file per mismatched prior; returns row -> (file, calibration result)."""
    from bridge.calibrate_commands import run_calibrate

    out = {}
    for row, table in CASES.items():
        if not table:
            continue
        prior = folder / f"prior-{len(out)}.toml"
        body = "\n".join(f"{k} = {v}" for k, v in table.items())
        prior.write_text(f'name = "prior"\nextends = "kolkata-summer"\n[model]\n{body}\n')
        model = folder / f"model-{len(out)}.toml"
        t0 = time.perf_counter()
        res = run_calibrate(recording, model, prior=str(prior), validation_days=7)
        res["wall_s"] = time.perf_counter() - t0
        out[row] = (str(model), res)
        print(f"calibrated ({row}): {res['elapsed_s']:.1f} s, 24 h RMSE max "
              f"{max(res['validation']['day_rmse_c']):.3f} K", file=sys.stderr, flush=True)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--days", type=int, default=12, help="test days (default all 12 of kolkata-summer)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--recording", help="a .rrd of the plant to calibrate from (default: make one)")
    ap.add_argument("--out", help="write the results JSON here")
    ap.add_argument("--json", action="store_true", help="only the JSON line")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    folder = Path(tempfile.mkdtemp(prefix="bench_mismatch-"))
    rec = Path(args.recording) if args.recording else make_recording(folder / "plant.rrd")
    models = calibrate_all(rec, folder)
    jobs = [("matched", "matched", "kolkata-summer", None, "gain", args.days)]
    for row, table in CASES.items():
        if not table:
            continue
        jobs += [(row, "wrong", "kolkata-summer", table, "gain", args.days),
                 (row, "wrong + KF", "kolkata-summer", table, "kalman", args.days),
                 (row, "calibrated", "kolkata-summer", models[row][0], "gain", args.days),
                 (row, "calibrated + KF", "kolkata-summer", models[row][0], "kalman", args.days)]
    results: dict = {}
    with cf.ProcessPoolExecutor(max_workers=args.workers) as ex:
        futs = [ex.submit(_run, j) for j in jobs]
        for i, f in enumerate(cf.as_completed(futs), 1):
            row, col, k = f.result()
            results.setdefault(row, {})[col] = k
            print(f"[{i}/{len(jobs)}] {row} / {col}: {k['total_cost_rs']:,.0f} Rs, {k['tdis_kh']:.2f} K h "
                  f"({k['wall_s']:.0f} s)", file=sys.stderr, flush=True)
    m = results["matched"]["matched"]
    cols = ["wrong", "wrong + KF", "calibrated", "calibrated + KF"]
    if not args.json:
        print(f"\nbench_mismatch: integrated MPC on {args.days} kolkata-summer test day(s); cost [Rs] / tdis [K h]; "
              f"matched {m['total_cost_rs']:,.0f} / {m['tdis_kh']:.2f}")
        print(f"{'MPC told':<28}" + "".join(f"{c:>22}" for c in cols))
        for row in CASES:
            if row == "matched":
                continue
            cells = [f"{results[row][c]['total_cost_rs']:,.0f} / {results[row][c]['tdis_kh']:.2f}" for c in cols]
            print(f"{row:<28}" + "".join(f"{c:>22}" for c in cells))
        print("\ncalibration per prior: C and UA error vs the plant (max over zones), 24 h RMSE (max zone), time")
        for row, (_f, res) in models.items():
            ce = [abs(p["value"] / p["truth"] - 1) for p in res["parameters"] if p["name"] == "capacitance"]
            ue = [abs(p["value"] / p["truth"] - 1) for p in res["parameters"] if p["name"] == "envelope_ua"]
            print(f"  {row:<28} C {max(ce):.1%}  UA {max(ue):.1%}  24 h RMSE "
                  f"{max(res['validation']['day_rmse_c']):.3f} K "
                  f"(vs truth {max(res['validation'].get('day_rmse_truth_c', [float('nan')])):.3f} K)  "
                  f"{res['elapsed_s']:.1f} s")
    line = {"days": args.days, "matched_total_cost_rs": m["total_cost_rs"], "matched_tdis_kh": m["tdis_kh"]}
    for row in CASES:
        if row == "matched":
            continue
        for c in cols:
            key = f"{row}|{c}"
            line[f"{key}|total_cost_rs"] = results[row][c]["total_cost_rs"]
            line[f"{key}|tdis_kh"] = results[row][c]["tdis_kh"]
        res = models[row][1]
        line[f"{row}|calibration_s"] = res["elapsed_s"]
        line[f"{row}|calibration_c_err_max_pct"] = 100 * max(
            abs(p["value"] / p["truth"] - 1) for p in res["parameters"] if p["name"] == "capacitance")
        line[f"{row}|calibration_ua_err_max_pct"] = 100 * max(
            abs(p["value"] / p["truth"] - 1) for p in res["parameters"] if p["name"] == "envelope_ua")
        line[f"{row}|day_rmse_max_k"] = max(res["validation"]["day_rmse_c"])
    line["wall_s"] = time.perf_counter() - t_start
    if args.out:
        Path(args.out).write_text(json.dumps({"results": results, "line": line, "calibrations": {
            r: v[1] for r, v in models.items()}}, indent=2, default=str))
    print(json.dumps(line))
    return 0


if __name__ == "__main__":
    sys.exit(main())
