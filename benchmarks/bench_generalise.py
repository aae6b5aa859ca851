"""Learners that generalise: every supervisor on buildings of the family that no learner trained or was
selected on (issue 11's generalisation table).

For each held-out member of the building family (``twin.family.FAMILY_SPLITS["held-out"]``, drawn around
kolkata-summer's plant), on the same test days, in one run:

- **MPC matched**: the integrated MPC told the building's own parameters (the yardstick);
- **MPC wrong**: the MPC told the default building (kolkata-summer's ``[building]`` and ``[hvac]``, its
  internal gain densities; the building's own PV and battery, which a site knows from their datasheets);
- **MPC calibrated**: ``cotwin calibrate`` on 21 days of that building under the rule controller
  (``examples/calibration-summer.toml``'s April weeks: 14 identify, 7 validate) with the wrong model as the
  prior, then the MPC on the calibrated model file. The data: by default a simulated trajectory with that
  scenario's sensor noise added (``--calibration-source trajectory``); ``recording`` makes a live noisy
  ``cotwin run`` recording instead, as bench_mismatch does (minutes per building on a loaded machine);
- **MPC calibrated + KF** (``--kf``): the same, offset-free from the Kalman filter's disturbance;
- the learners: the shipped kolkata-summer agents (``ddpg``, ``td3``, trained on the default building
  only) and the family-trained ones (``controllers/checkpoints/family/<agent>/``: domain randomisation
  over the family's training members, selected on its validation members), model-free: no model to tell.

Usage::

    nice -n 10 python benchmarks/bench_generalise.py [--days 12] [--workers 2] [--kf] [--json] [--out R.json]
    python benchmarks/bench_generalise.py --season kolkata-outage --no-calibration   # another season's plant

``--season``: the held-out buildings drawn around another season's plant (monsoon, winter, outage) on that
season's test days, with the MPC matched and wrong and the learners (the ``family+seasons`` ones trained
over all four seasons: ``cotwin train --buildings train --seasons ...``).

Prints the table (total cost [Rs] / tdis [K h] per building and the mean), the ratio of the best learner
to the calibrated MPC against the issue's aim (<= 1.1), then one JSON line whose keys carry units.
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

ROOT = Path(__file__).resolve().parents[1]
CALIBRATION_SCENARIO = ROOT / "examples" / "calibration-summer.toml"
FAMILY_CHECKPOINTS = ROOT / "controllers" / "checkpoints" / "family"
FAMILY_SEASONS_CHECKPOINTS = ROOT / "controllers" / "checkpoints" / "family-seasons"
#: the issue's aim: the best learner's total cost over the calibrated MPC's, on held-out buildings
AIM_RATIO = 1.1
MPC_COLUMNS = ("MPC matched", "MPC wrong", "MPC calibrated", "MPC calibrated + KF")


def learner_columns(season: str) -> dict[str, tuple[str, str | None]]:
    """column -> (agent, checkpoint folder). Named, never the controller's default: that one follows the
    scenario's name, which a family member's is not (a member of kolkata-outage would get the summer agent,
    the default building the outage one)."""
    shipped = FAMILY_CHECKPOINTS.parent
    cols = {f"{a} (summer)": (a, str(shipped / "kolkata-summer" / a)) for a in ("ddpg", "td3")}
    if season != "kolkata-summer":  # the season's own agents, trained on the default building's days of it
        for a in ("ddpg", "td3"):  # model-free (combo-priced's eMPC would be told each building)
            if (shipped / season / a / "actor.pt").exists():
                cols[f"{a} ({season.removeprefix('kolkata-')})"] = (a, str(shipped / season / a))
    for folder, tag in ((FAMILY_CHECKPOINTS, "family"), (FAMILY_SEASONS_CHECKPOINTS, "family+seasons")):
        for agent in ("ddpg", "td3"):
            if (folder / agent / "actor.pt").exists():
                cols[f"{agent} ({tag})"] = (agent, str(folder / agent))
    return cols


def wrong_model(member) -> dict:
    """The ``[model]`` table that tells a member's controllers the default building: kolkata-summer's
    building and HVAC tables, and its internal gain densities (the member's over its factor); the member's
    own PV and battery (merged from its plant)."""
    from twin.scenario import load_scenario, model_tables

    default = model_tables(load_scenario("kolkata-summer").params)
    f = member.raw["family"]["factors"]["internal_gains"]
    return {"building": default["building"], "hvac": default["hvac"], "internal_gains_scale": round(1.0 / f, 6)}


def members(index, season: str = "kolkata-summer"):
    """(the member of ``season`` (the scenario whose plant the held-out buildings are drawn around and whose
    test days they run), the same building under examples/calibration-summer.toml's sensors); ``"default"``:
    the season's own plant (the mismatch table's building)."""
    from twin.family import FAMILY_SEED, family_member
    from twin.scenario import load_scenario

    if index == "default":
        return load_scenario(season), load_scenario(str(CALIBRATION_SCENARIO))

    return (family_member(load_scenario(season), FAMILY_SEED, index),
            family_member(load_scenario(str(CALIBRATION_SCENARIO)), FAMILY_SEED, index))


def _plain_raw(sc) -> dict:
    return {k: v for k, v in sc.raw.items() if k != "family"}


def noisy_trajectory(calib, path: Path, index: int) -> Path:
    """21 days of the member under the rule controller (``cotwin simulate``, the calibration scenario's
    April weeks) written as a trajectory file with the calibration scenario's sensor noise added to what
    ``cotwin calibrate`` reads from it: the zone temperatures (0.3 C), the outdoor temperature (0.5 C) and
    the HVAC meter (0.2 kW), seeded by the member's index. No dropouts; the coil's latent load is the
    plant's (a recording gives it from humidity readings only)."""
    import numpy as np

    from controllers.base import make_controller
    from twin.sim import simulate

    traj = simulate(calib, make_controller("rule"), dates=list(calib.test_days)[:21], seed=0)
    sens = calib.raw.get("sensors", {})
    rng = np.random.default_rng([13, int(index)])
    n = len(traj)
    for z in traj.zone_names:
        for col in ("zone_temperature_start_c", "zone_temperature_c"):
            traj.columns[f"{col}.{z}"] = traj.columns[f"{col}.{z}"] + rng.normal(
                0.0, float(sens.get("temperature_noise_c", 0.3)), n)
    traj.columns["outdoor_c"] = traj.columns["outdoor_c"] + rng.normal(0.0, float(sens.get("outdoor_noise_c", 0.5)), n)
    traj.columns["hvac_kw"] = traj.columns["hvac_kw"] + rng.normal(0.0, float(sens.get("power_noise_kw", 0.2)), n)
    traj.save(path)
    return path


def calibrate_member(job: tuple) -> tuple:
    """(index, folder, source) -> (index, model file, calibration result): 21 days of the member with the
    rule controller, calibrated with the wrong model as prior. ``source``: ``trajectory`` (a simulated
    trajectory with sensor noise added, :func:`noisy_trajectory`) or ``recording`` (a live ``cotwin run``
    with the scenario's noisy sensors, as bench_mismatch)."""
    index, folder, source = job
    import tomli_w

    from bridge.calibrate_commands import run_calibrate

    folder = Path(folder)
    plant, calib = members(index)
    scen = folder / f"member-{index}.toml"
    scen.write_text(tomli_w.dumps(_plain_raw(calib)))
    prior = folder / f"prior-{index}.toml"
    prior.write_text(tomli_w.dumps({**_plain_raw(calib), "name": f"prior-{index}", "model": wrong_model(plant)}))
    model = folder / f"model-{index}.toml"
    t0 = time.perf_counter()
    if source == "trajectory":
        data = noisy_trajectory(calib, folder / f"member-{index}.csv", index)
        cal = run_calibrate(data, model, prior=str(prior), validation_days=7)
        cal["record_s"], cal["record_attempts"] = time.perf_counter() - t0 - cal["elapsed_s"], 1
        return index, str(model), cal
    from bridge.launcher import RunOptions, run

    rec = folder / f"member-{index}.rrd"
    # The realtime clock paces the twin (0.2 s, then 0.4 s a slot) so that the recorder keeps up on a loaded
    # machine: in lockstep the twin outran it and its 2 s drain at the end dropped the last two weeks (seen
    # twice here with 12+ runnable processes on 2 cores; counted in the run's recorder.dropped_at_exit).
    for attempt, slot_wall_s in ((1, 0.2), (2, 0.4)):
        res = run(RunOptions(scenario=str(scen), controller="rule", days=21, record=str(rec), progress=False,
                             verbose=False, clock="realtime", speed=calib.params.slot_s / slot_wall_s))
        if not res.get("complete"):
            raise RuntimeError(f"bench_generalise: the recording of member {index} did not complete: "
                               f"{res.get('exit_codes')}")
        t_rec = time.perf_counter() - t0
        try:
            cal = run_calibrate(rec, model, prior=str(prior), validation_days=7)
            break
        except ValueError as e:
            if attempt == 2 or "the source holds" not in str(e):
                raise
            print(f"bench_generalise: the recording of member {index} is short ({e}); recording again",
                  file=sys.stderr, flush=True)
    cal["record_s"] = t_rec
    cal["record_attempts"] = attempt
    cal["recorder"] = res.get("recorder")
    return index, str(model), cal


def model_errors(index: int, model: str) -> dict:
    """Largest relative error over the zones of the calibrated model's capacitances and envelope
    conductances against the building's own (its plant's parameters, which the calibration never saw)."""
    import numpy as np

    from controllers.base import controller_model

    plant, _ = members(index)
    told = controller_model(plant.with_model(model)).building
    true = plant.params.building
    return {"c_err_max": float(np.max(np.abs(told.capacitance_kj_k / true.capacitance_kj_k - 1))),
            "ua_err_max": float(np.max(np.abs(told.ua_exterior_kw_k / true.ua_exterior_kw_k - 1)))}


def closed_loop(job: tuple) -> tuple:
    """(index, column, model table / file / None, controller, options, days, season) -> (index, column, KPIs)."""
    index, col, model, controller, options, days, season = job
    from controllers.base import make_controller
    from twin.kpi import compute_kpis
    from twin.sim import simulate

    plant, _ = members(index, season)
    sc = plant.with_model(model) if model is not None else plant
    t0 = time.perf_counter()
    traj = simulate(sc, make_controller(controller, **options), dates=sc.test_days[:days])
    k = compute_kpis(traj)
    return index, col, {"total_cost_rs": k["total_cost_rs"], "tdis_kh": k["tdis_kh"], "cost_rs": k["cost_rs"],
                        "wall_s": time.perf_counter() - t0}


def main(argv=None) -> int:
    from twin.family import family_split

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--days", type=int, default=12, help="test days (default all 12 of kolkata-summer)")
    ap.add_argument("--buildings", type=int, help="the first N held-out buildings (default all)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--kf", action="store_true", help="also the calibrated MPC with the Kalman filter's disturbance")
    ap.add_argument("--no-calibration", action="store_true", help="skip the recordings and the calibrated MPC")
    ap.add_argument("--calibration-source", choices=["trajectory", "recording"], default="trajectory",
                    help="what each building is calibrated from: a simulated trajectory with sensor noise added "
                         "(default) or a live recording (cotwin run; several minutes each on a loaded machine)")
    ap.add_argument("--no-default", action="store_true",
                    help="skip the default building's row (the matched MPC and the learners on kolkata-summer's "
                         "plant: the learners' column of bench_mismatch's table, which no told model changes)")
    ap.add_argument("--models", help="a folder of model-<member>.toml files an earlier run calibrated (the same "
                                     "seeded data give the same files): use them instead of calibrating again")
    ap.add_argument("--learners-only", action="store_true",
                    help="only the learners' columns (no MPC, no recording): a learner shipped after a full run")
    ap.add_argument("--season", default="kolkata-summer",
                    help="the scenario whose plant the held-out buildings are drawn around and whose test days "
                         "they run (kolkata-monsoon, kolkata-winter, kolkata-outage: with --no-calibration, the "
                         "calibration data being kolkata-summer's April weeks)")
    ap.add_argument("--out", help="write the results JSON here")
    ap.add_argument("--json", action="store_true", help="only the JSON line")
    args = ap.parse_args(argv)
    if args.season != "kolkata-summer" and not (args.no_calibration or args.learners_only):
        ap.error(f"--season {args.season} needs --no-calibration (the calibration data are kolkata-summer's)")
    t_start = time.perf_counter()
    held = list(family_split("held-out"))[: args.buildings]
    folder = Path(tempfile.mkdtemp(prefix="bench_generalise-"))
    season = args.season
    learners = learner_columns(season)
    jobs = []
    for i in held:
        plant, _ = members(i, season)
        if not args.learners_only:
            jobs += [(i, "MPC matched", None, "mpc", {}, args.days, season),
                     (i, "MPC wrong", wrong_model(plant), "mpc", {}, args.days, season)]
        jobs += [(i, col, None, agent, {"checkpoint": ck} if ck else {}, args.days, season)
                 for col, (agent, ck) in learners.items()]
    if not args.no_default:
        jobs += [] if args.learners_only else [("default", "MPC matched", None, "mpc", {}, args.days, season)]
        jobs += [("default", col, None, agent, {"checkpoint": ck} if ck else {}, args.days, season)
                 for col, (agent, ck) in learners.items()]
    results: dict = {i: {} for i in held + ([] if args.no_default else ["default"])}
    calibrations: dict[int, dict] = {}
    if args.learners_only:
        args.no_calibration = True
    done, total = 0, len(jobs) + (0 if args.no_calibration else len(held) * (2 + args.kf))

    def report(i, col, k):
        nonlocal done
        done += 1
        results[i][col] = k
        print(f"[{done}/{total}] building {i} / {col}: {k['total_cost_rs']:,.0f} Rs, {k['tdis_kh']:.2f} K h "
              f"({k['wall_s']:.0f} s)", file=sys.stderr, flush=True)
        if args.out:  # what is done so far, in case the run is cut short
            Path(args.out + ".partial").write_text(json.dumps({"results": {str(a): v for a, v in results.items()}},
                                                              indent=2))

    with cf.ProcessPoolExecutor(max_workers=args.workers) as ex:
        futs = [ex.submit(closed_loop, j) for j in jobs]
        # the recordings (live runs) and calibrations here, one after the other, while the pool runs the loops
        for i in [] if args.no_calibration else held:
            reuse = Path(args.models) / f"model-{i}.toml" if args.models else None
            if reuse is not None and reuse.is_file():
                import tomllib

                c = tomllib.loads(reuse.read_text())["calibration"]
                model = str(reuse)
                cal = {"validation": {"day_rmse_c": c["day_rmse_c"]}, "elapsed_s": c["solve_s"],
                       "record_s": float("nan"), "reused": model}
            else:
                i, model, cal = calibrate_member((i, str(folder), args.calibration_source))
            done += 1
            calibrations[i] = {"model": model, **cal, **model_errors(i, model)}
            print(f"[{done}/{total}] building {i}: data in {cal['record_s']:.0f} s, calibrated in "
                  f"{cal['elapsed_s']:.1f} s, 24 h RMSE max {max(cal['validation']['day_rmse_c']):.3f} K",
                  file=sys.stderr, flush=True)
            futs.append(ex.submit(closed_loop, (i, "MPC calibrated", model, "mpc", {}, args.days, season)))
            if args.kf:
                futs.append(ex.submit(closed_loop, (i, "MPC calibrated + KF", model, "mpc", {"observer": "kalman"},
                                                    args.days, season)))
        for f in cf.as_completed(futs):
            report(*f.result())

    cols = [c for c in MPC_COLUMNS if any(c in r for r in results.values())] + list(learners)
    mean = {c: {k: sum(results[i][c][k] for i in held) / len(held) for k in ("total_cost_rs", "tdis_kh")}
            for c in cols}
    best = min(learners, key=lambda c: mean[c]["total_cost_rs"])
    ref = "MPC calibrated" if "MPC calibrated" in mean else "MPC matched" if "MPC matched" in mean else best
    ratio = mean[best]["total_cost_rs"] / mean[ref]["total_cost_rs"]
    per_building = {i: min(results[i][c]["total_cost_rs"] for c in learners) / results[i][ref]["total_cost_rs"]
                    for i in held}
    if not args.json:
        print(f"\nbench_generalise: {len(held)} held-out buildings of the family (members {held}), "
              f"{args.days} {season} test day(s) each; total cost [Rs] / tdis [K h]")
        w = max(16, max(len(c) for c in cols) + 2)
        print(f"{'building':<10}" + "".join(f"{c:>{w}}" for c in cols))
        for i in held:
            r = results[i]
            print(f"{i:<10}" + "".join(f"{r[c]['total_cost_rs']:>{w - 8},.0f} / {r[c]['tdis_kh']:5.2f}" for c in cols))
        print(f"{'mean':<10}" + "".join(f"{mean[c]['total_cost_rs']:>{w - 8},.0f} / {mean[c]['tdis_kh']:5.2f}"
                                        for c in cols))
        if "default" in results:
            r = results["default"]
            print(f"{'default':<10}" + "".join(f"{r[c]['total_cost_rs']:>{w - 8},.0f} / {r[c]['tdis_kh']:5.2f}"
                                               if c in r else f"{'-':>{w}}" for c in cols)
                  + f"   ({season}'s own plant: no wrong model to tell, not in the mean)")
        if ref == best:
            print("\n(no MPC column in this run: no ratio to the calibrated MPC)")
        print(f"\nbest learner on the mean: {best}, {ratio:.3f} x the {ref}'s total cost (aim <= {AIM_RATIO}: "
              f"{'meets' if ratio <= AIM_RATIO else 'misses'}); per building "
              + ", ".join(f"{i}: {r:.3f}" for i, r in per_building.items()))
        for c in cols:
            print(f"  {c:<22} {mean[c]['total_cost_rs'] / mean[ref]['total_cost_rs']:.3f} x {ref}")
        for i, cal in sorted(calibrations.items()):
            ce, ue = cal["c_err_max"], cal["ua_err_max"]
            print(f"  calibration of building {i}: C {ce:.1%}  UA {ue:.1%}  24 h RMSE max "
                  f"{max(cal['validation']['day_rmse_c']):.3f} K  ({cal['record_s']:.0f} s making the data, "
                  f"{cal['elapsed_s']:.1f} s calibration)")
    line = {"season": season, "days": args.days, "held_out_members": held,
            "calibration_source": args.calibration_source,
            "best_learner": best, "reference": ref,
            "best_learner_over_reference_ratio": ratio, "aim_ratio": AIM_RATIO}
    for c in cols:
        line[f"mean|{c}|total_cost_rs"] = mean[c]["total_cost_rs"]
        line[f"mean|{c}|tdis_kh"] = mean[c]["tdis_kh"]
        for i in held:
            line[f"{i}|{c}|total_cost_rs"] = results[i][c]["total_cost_rs"]
            line[f"{i}|{c}|tdis_kh"] = results[i][c]["tdis_kh"]
    for c, k in results.get("default", {}).items():
        line[f"default|{c}|total_cost_rs"] = k["total_cost_rs"]
        line[f"default|{c}|tdis_kh"] = k["tdis_kh"]
    for i, cal in calibrations.items():
        line[f"{i}|calibration_s"] = cal["elapsed_s"]
        line[f"{i}|record_s"] = cal["record_s"]
        line[f"{i}|day_rmse_max_k"] = max(cal["validation"]["day_rmse_c"])
        line[f"{i}|c_err_max_pct"] = 100 * cal["c_err_max"]
        line[f"{i}|ua_err_max_pct"] = 100 * cal["ua_err_max"]
    line["wall_s"] = time.perf_counter() - t_start
    if args.out:
        Path(args.out).write_text(json.dumps({"results": {str(k): v for k, v in results.items()}, "line": line,
                                              "calibrations": {str(k): v for k, v in calibrations.items()}},
                                             indent=2, default=str))
    print(json.dumps(line))
    return 0


if __name__ == "__main__":
    sys.exit(main())
