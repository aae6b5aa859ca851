"""Solve time and closed-loop quality of the integrated economic MPC.

For horizons H = 12, 24 and 48 slots, the fast MPC runs in closed loop on the first test days of
``kolkata-summer`` in two forms: ``rti``, one convex QP per slot (PIQP) linearised at the previous slot's
plan (real-time iteration, the default), and ``scp3``, up to three sequential QPs per slot until the
linearised airflow terms settle; the same problems solved exactly (the bilinear airflow terms
and the quadratic fan as they are) by IPOPT with exact Hessians to tol 1e-10 run on the same days.
Reported: median and p95 of the controller's whole step (data, all SCP iterations, solver, checks) and
of the solver time of the step (the sum over every solver call the step made: SCP iterations and the
generator's on/off branches), the mean number of solver calls per step, and the closed-loop cost and
discomfort of both.

The other QP plugins of CasADi the MPC can be built with (``solver=``, :data:`controllers.mpc.QP_SOLVERS`)
run the same real-time iteration on the same days at the horizons of ``--solver-horizons``: a plugin that
cannot take the problem is reported with CasADi's reason, and one whose first slots take longer than
``--max-step-ms`` a step is reported with that time and not run through the days.

    python benchmarks/bench_mpc.py [--days 2] [--horizons 12,24,48] [--solvers osqp,...] [--json]
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from controllers.mpc import QP_SOLVERS, IntegratedMpc
from twin.kpi import compute_kpis
from twin.scenario import load_scenario
from twin.sim import Simulator, run_dates, simulate

PROBE_SLOTS = 4


def run(sc, days, horizon, solver, scp_max_iter=None):
    kw = {} if scp_max_iter is None else {"scp_max_iter": scp_max_iter}
    ctrl = IntegratedMpc(horizon=horizon, solver=solver, **kw)
    t0 = time.perf_counter()
    traj = simulate(sc, ctrl, days=days)
    wall = time.perf_counter() - t0
    k = compute_kpis(traj)
    act = np.asarray(traj["ctrl_act_ms"], float)
    solve = np.asarray(traj["ctrl_solve_ms"], float)  # all solver calls of each step
    solves = np.asarray(traj["ctrl_solves"], float)
    label = solver if solver != "piqp" else ("rti" if ctrl.scp_max_iter == 1 else f"scp{ctrl.scp_max_iter}")
    return {"horizon": horizon, "solver": label, "cost_rs": k["cost_rs"], "tdis_kh": k["tdis_kh"],
            "act_median_ms": float(np.median(act)), "act_p95_ms": float(np.percentile(act, 95)),
            "solve_median_ms": float(np.median(solve)), "solve_p95_ms": float(np.percentile(solve, 95)),
            "solves_mean": float(np.mean(solves)), "scp_mean": float(np.mean(traj["ctrl_scp_iterations"])),
            "fallbacks": int(traj["ctrl_fallbacks"][-1]),
            "wall_s": wall}


def probe(sc, horizon, solver) -> tuple[float | None, str | None]:
    """(median step time of the first slots of the first day [ms], or None and why the solver cannot run)."""
    ctrl = IntegratedMpc(horizon=horizon, solver=solver)
    try:
        ctrl.reset(sc, 0)
    except ValueError as e:
        return None, str(e)
    sim = Simulator(sc, run_dates(sc, 1))
    times = []
    for _ in range(PROBE_SLOTS):
        obs, fc = sim.observe(), sim.forecast(ctrl.forecast_slots(sc.params))
        t0 = time.perf_counter()
        sp = ctrl.act(obs, fc)
        times.append((time.perf_counter() - t0) * 1e3)
        sim.step(sp)
    return float(np.median(times)), None


def other_solver(sc, days, horizon, solver, max_step_ms) -> dict:
    step_ms, why = probe(sc, horizon, solver)
    base = {"horizon": horizon, "solver": solver}
    if why is not None:
        return {**base, "error": why}
    if step_ms > max_step_ms:
        return {**base, "error": f"too slow: {step_ms:.0f} ms a step over the first {PROBE_SLOTS} slots",
                "probe_step_median_ms": step_ms}
    return run(sc, days, horizon, solver)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--days", type=int, default=2)
    ap.add_argument("--horizons", default="12,24,48")
    ap.add_argument("--scenario", default="kolkata-summer")
    ap.add_argument("--solvers", default=",".join(k for k in QP_SOLVERS if k != "piqp"),
                    help="other QP plugins to measure beside PIQP (empty: none)")
    ap.add_argument("--solver-horizons", default="48", help="horizons at which the other solvers run")
    ap.add_argument("--max-step-ms", type=float, default=1000.0,
                    help="a solver slower than this a step over the first slots is not run through the days")
    ap.add_argument("--json", action="store_true", help="print only the JSON line")
    args = ap.parse_args()
    others = [x for x in args.solvers.split(",") if x]
    solver_horizons = {int(x) for x in args.solver_horizons.split(",") if x}
    sc = load_scenario(args.scenario)
    rows = []
    for h in [int(x) for x in args.horizons.split(",")]:
        rti, scp, exact = (run(sc, args.days, h, "piqp", 1), run(sc, args.days, h, "piqp", 3),
                           run(sc, args.days, h, "ipopt"))
        more = [other_solver(sc, args.days, h, name, args.max_step_ms) for name in others] \
            if h in solver_horizons else []
        for r in (rti, scp, *more):
            if "error" not in r:
                r["cost_vs_ipopt_pct"] = 100.0 * (r["cost_rs"] / exact["cost_rs"] - 1.0)
        rows += [rti, scp, *more, exact]
    if not args.json:
        print(f"integrated MPC, scenario {args.scenario}, {args.days} test day(s) "
              f"({args.days * 48} closed-loop slots per row)")
        hdr = (f"{'H':>3} {'solver':>7} {'step med':>9} {'step p95':>9} {'solve med':>10} {'solve p95':>10} "
               f"{'solves':>6} {'cost Rs':>9} {'tdis Kh':>8} {'vs IPOPT':>9} {'fallbacks':>9}")
        print(hdr)
        print("-" * len(hdr))
        for r in rows:
            if "error" in r:
                print(f"{r['horizon']:>3} {r['solver']:>7}  not run: {r['error'][:150]}")
                continue
            vs = f"{r['cost_vs_ipopt_pct']:+.2f} %" if "cost_vs_ipopt_pct" in r else ""
            print(f"{r['horizon']:>3} {r['solver']:>7} {r['act_median_ms']:>7.1f}ms {r['act_p95_ms']:>7.1f}ms "
                  f"{r['solve_median_ms']:>8.1f}ms {r['solve_p95_ms']:>8.1f}ms {r['solves_mean']:>6.2f} "
                  f"{r['cost_rs']:>9.2f} {r['tdis_kh']:>8.3f} {vs:>9} {r['fallbacks']:>9}")
        print("step = the controller's whole act() (all SCP iterations, solver calls, result checks); solve = the sum "
              "of every solver call of the step; solves = solver calls per step; rti/scp3: PIQP; "
              "aim at H = 48: median <= 2 ms, p95 <= 5 ms, cost within 0.5 % of IPOPT")
        ok = [r for r in rows if r.get("horizon") == 48 and "cost_vs_ipopt_pct" in r
              and abs(r["cost_vs_ipopt_pct"]) <= 0.5]
        if ok:
            best = min(ok, key=lambda r: r["act_median_ms"])
            print(f"fastest within 0.5 % of IPOPT at H = 48: {best['solver']} "
                  f"({best['act_median_ms']:.1f} ms median step)")
    out = {}
    for r in rows:
        tag = f"h{r['horizon']}_{r['solver']}"
        if "error" in r:
            out[f"{tag}_error"] = r["error"]
            if "probe_step_median_ms" in r:
                out[f"{tag}_probe_step_median_ms"] = r["probe_step_median_ms"]
            continue
        out[f"{tag}_step_median_ms"] = r["act_median_ms"]
        out[f"{tag}_step_p95_ms"] = r["act_p95_ms"]
        out[f"{tag}_solve_median_ms"] = r["solve_median_ms"]
        out[f"{tag}_solve_p95_ms"] = r["solve_p95_ms"]
        out[f"{tag}_solves_per_step"] = r["solves_mean"]
        out[f"{tag}_cost_rs"] = r["cost_rs"]
        out[f"{tag}_tdis_kh"] = r["tdis_kh"]
        out[f"{tag}_fallback_slots"] = r["fallbacks"]
        if "cost_vs_ipopt_pct" in r:
            out[f"{tag}_cost_vs_ipopt_pct"] = r["cost_vs_ipopt_pct"]
    out["days"] = args.days
    print(json.dumps(out))


if __name__ == "__main__":
    main()
