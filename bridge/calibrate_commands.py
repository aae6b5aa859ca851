"""``cotwin calibrate SOURCE --out model.toml``: a building's model from a recording or a trajectory file.

SOURCE is a Rerun recording (``.rrd``, what ``cotwin record``/``cotwin run`` write): the calibration reads
the building's measurements (zone readings, the applied airflows and the HVAC meter of ``last_slot``, the
outdoor reading) and the forecast's lead 0 (facade and horizontal irradiance, occupancy), never the
recorded truth (which, if present, only judges the result). Or SOURCE is a trajectory file (``.csv`` or
``.parquet`` with its ``.meta.json``, what ``cotwin simulate --out`` writes): its zone temperatures,
airflows, outdoor temperature and HVAC power, with the weather of the scenario's site for the gains.

The prior is the building of ``--prior`` (a scenario: its ``[model]`` if it has one, else its plant), by
default the recorded config's model. The output is a model file that ``--model`` takes everywhere.
"""

from __future__ import annotations

import datetime as dt
import json
import logging
import math
import sys
from pathlib import Path

import numpy as np

__all__ = ["data_from_recording", "data_from_trajectory", "run_calibrate", "format_calibration", "add_subcommands"]

log = logging.getLogger(__name__)


def _exogenous_from_world(scenario, dates, slots):
    """Facade irradiance, GHI and occupancy slot means from the scenario's site weather (a trajectory file
    carries none of them)."""
    from twin.world import World

    world = World(scenario)
    fac, ghi, occ = [], [], []
    for d, s in zip(dates, slots, strict=True):
        h = world.horizon(d, int(s), 1)
        fac.append(h["facade_irradiance_w_m2"][0])
        ghi.append(h["ghi_w_m2"][0])
        occ.append(h["occupancy"][0])
    return np.array(fac), np.array(ghi), np.array(occ)


def _latent(scenario, t_mid, w_zone, w_out, flow, vent):
    """The coil's latent load from humidity readings (twin.moisture.coil_latent_kw), None without them."""
    p = scenario.params
    if p.moisture is None or w_zone is None:
        return None
    from twin.hvac import outdoor_air_share
    from twin.moisture import coil_latent_kw

    share = outdoor_air_share(flow.sum(axis=1), vent, p.hvac)
    return coil_latent_kw(w_zone, flow, w_out, share, p.hvac, p.moisture)


def data_from_trajectory(path: str | Path, scenario):
    """:class:`twin.calibrate.CalibrationData` from a trajectory file, its gains bases from ``scenario``'s
    site weather and schedule (the prior building's geometry)."""
    from twin.calibrate import CalibrationData, gain_bases_kw
    from twin.trajectory import Trajectory

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no trajectory at {str(path)!r}")
    if not Path(str(path) + ".meta.json").is_file():
        raise ValueError(f"trajectory {str(path)!r} has no {path.name}.meta.json beside it")
    tr = Trajectory.load(path)
    need = ["date", "slot", "outdoor_c", "hvac_kw"]
    missing = [c for c in need if c not in tr.columns]
    if missing:
        raise ValueError(f"trajectory {str(path)!r} lacks the column(s) {missing}")
    if len(tr.zone_names) != scenario.n_zones:
        raise ValueError(f"trajectory {str(path)!r} has {len(tr.zone_names)} zones, the prior's building "
                         f"{scenario.n_zones}")
    dates = [dt.date.fromisoformat(str(d)) for d in tr["date"]]
    slots = np.asarray(tr["slot"], int)
    t = np.vstack([tr.zones("zone_temperature_start_c"), tr.zones("zone_temperature_c")[-1:]])
    fac, ghi, occ = _exogenous_from_world(scenario, dates, slots)
    solar, internal = gain_bases_kw(fac, ghi, occ, scenario.params.building, scenario.loads)
    idx = np.asarray(tr["index"], int) if "index" in tr.columns else np.arange(len(dates))
    breaks = np.ones(len(dates), bool)
    breaks[1:] = np.diff(idx) != 1
    vent = np.asarray(tr["ventilation_need_kg_s"], float) if "ventilation_need_kg_s" in tr.columns else None
    flow = tr.zones("flow_kg_s")
    lat = None
    if "coil_latent_kw" in tr.columns:
        lat = np.asarray(tr["coil_latent_kw"], float)
    return CalibrationData(dates=dates, slot_of_day=slots, slot_s=float(tr.meta["slot_s"]), temperature_c=t,
                           flow_kg_s=flow, outdoor_c=np.asarray(tr["outdoor_c"], float), solar_basis_kw=solar,
                           internal_basis_kw=internal, hvac_kw=np.asarray(tr["hvac_kw"], float),
                           ventilation_kg_s=vent, latent_kw=lat, breaks=breaks, truth_c=t.copy(),
                           source=str(path))


def _recorded_prefix(rec, building: str | None) -> str:
    prefixes = rec.buildings
    if not prefixes:
        raise ValueError(f"recording {str(rec.path)!r} holds no measurements")
    if building is None:
        if len(prefixes) > 1:
            raise ValueError(f"recording {str(rec.path)!r} holds {len(prefixes)} buildings "
                             f"({', '.join(p.rsplit('/', 1)[-1] for p in prefixes)}): pick one with --building")
        return prefixes[0]
    match = [p for p in prefixes if p.rsplit("/", 1)[-1] == building]
    if not match:
        raise ValueError(f"recording {str(rec.path)!r} has no building {building!r}; it has "
                         f"{', '.join(p.rsplit('/', 1)[-1] for p in prefixes)}")
    return match[0]


def recorded_scenario(path: str | Path, building: str | None = None):
    """The scenario the recorded config describes (None without a config)."""
    from .inspect_rrd import read_recording
    from .twin_node import scenario_from_config

    rec = read_recording(path)
    cfg = rec.config(_recorded_prefix(rec, building))
    return None if cfg is None else scenario_from_config(cfg)


def data_from_recording(path: str | Path, scenario, building: str | None = None):
    """:class:`twin.calibrate.CalibrationData` from a recording's measurements and forecasts (the truth, if
    recorded, only as ``truth_c`` for judging). ``scenario`` gives the prior building's geometry and the
    schedule's load densities for the gain bases."""
    from twin.calibrate import CalibrationData, gain_bases_kw

    from .inspect_rrd import read_recording

    rec = read_recording(path)
    prefix = _recorded_prefix(rec, building)
    n = scenario.n_zones
    meas = {}
    for m in rec.messages(f"{prefix}/measurement", n_zones=n):
        meas[m.slot] = m
    fcs = {}
    for f in rec.messages(f"{prefix}/forecast", n_zones=n):
        fcs[f.slot] = f
    truth = {}
    for t in rec.messages(f"{prefix}/truth", n_zones=n):
        truth[t.slot] = t
    slots = [k for k in sorted(meas) if k + 1 in meas and meas[k + 1].last_slot is not None]
    if len(slots) < 24:
        raise ValueError(f"recording {str(path)!r}: {len(slots)} slots with measurements and meters, need "
                         f"24 at least")
    lost = {"forecast": 0}
    dates, sod, temps, flow, tout, hvac_kw, fac, ghi, occ, brk, wz, wo = ([] for _ in range(12))
    prev = None
    for k in slots:
        m, nx = meas[k], meas[k + 1]
        ls = nx.last_slot
        dates.append(dt.date.fromisoformat(m.date))
        sod.append(m.slot_of_day)
        if prev is None or prev + 1 != k:
            brk.append(True)
            temps.append(None)  # a segment's start reading comes below
        else:
            brk.append(False)
        temps.append([math.nan if v is None else v for v in m.zone_temperature_c])
        flow.append(ls.flow_kg_s)
        tout.append(0.5 * (m.outdoor_temperature_c + nx.outdoor_temperature_c))
        hvac_kw.append(math.nan if ls.hvac_kw is None else ls.hvac_kw)
        f = fcs.get(k)
        if f is not None and f.facade_irradiance_w_m2 is not None and f.occupancy is not None:
            fac.append(f.facade_irradiance_w_m2[0])
            ghi.append(f.ghi_w_m2[0])
            occ.append(f.occupancy[0])
        else:
            lost["forecast"] += 1
            fac.append(None)
            ghi.append(None)
            occ.append(None)
        # humidity over the slot: the mean of the readings at its ends (the coil dries the zone within it)
        both = m.zone_humidity_kg_kg is not None and nx.zone_humidity_kg_kg is not None
        wz.append([0.5 * (a + b) for a, b in zip(m.zone_humidity_kg_kg, nx.zone_humidity_kg_kg, strict=True)]
                  if both else None)
        wo.append(0.5 * (m.outdoor_humidity_kg_kg + nx.outdoor_humidity_kg_kg)
                  if m.outdoor_humidity_kg_kg is not None and nx.outdoor_humidity_kg_kg is not None else None)
        prev = k
    # boundaries: each slot's start reading, plus the last slot's end reading
    t_rows = [r for r in temps if r is not None]
    t_rows.append([math.nan if v is None else v for v in meas[slots[-1] + 1].zone_temperature_c])
    warnings = []
    if lost["forecast"]:  # the gains then come from the site's weather as the scenario computes it
        warnings.append(f"{lost['forecast']} slot(s) without a forecast carrying facade irradiance and occupancy: "
                        f"their gains come from the prior scenario's site weather")
        wf, wg, wocc = _exogenous_from_world(scenario, [dates[i] for i, v in enumerate(fac) if v is None],
                                             [sod[i] for i, v in enumerate(fac) if v is None])
        j = 0
        for i, v in enumerate(fac):
            if v is None:
                fac[i], ghi[i], occ[i] = wf[j], wg[j], wocc[j]
                j += 1
    fac_a, ghi_a, occ_a = np.array(fac, float), np.array(ghi, float), np.array(occ, float)
    solar, internal = gain_bases_kw(fac_a, ghi_a, occ_a, scenario.params.building, scenario.loads)
    flow_a = np.array(flow, float)
    p = scenario.params
    from twin.hvac import ventilation_kg_s

    area = float(p.building.floor_area_m2.sum())
    vent = ventilation_kg_s(scenario.loads.people_per_m2 * area * occ_a, area, occ_a, p.hvac)
    lat = None
    have = np.array([a is not None and b is not None for a, b in zip(wz, wo, strict=True)])
    if have.mean() > 0.5:  # the site measures humidity: the coil's latent load where both readings are there
        wz_a = np.array([a if h else [math.nan] * n for a, h in zip(wz, have, strict=True)], float)
        wo_a = np.array([b if h else math.nan for b, h in zip(wo, have, strict=True)], float)
        lat = _latent(scenario, None, np.nan_to_num(wz_a), np.nan_to_num(wo_a), flow_a, vent)
        lat = np.where(have, lat, math.nan) if lat is not None else None
    truth_c = None
    if all(k in truth for k in slots) and slots[-1] + 1 in truth:
        truth_c = np.array([truth[k].zone_temperature_c for k in slots] + [truth[slots[-1] + 1].zone_temperature_c])
    return CalibrationData(dates=dates, slot_of_day=np.array(sod, int), slot_s=float(meas[slots[0]].slot_s),
                           temperature_c=np.array(t_rows, float), flow_kg_s=flow_a, outdoor_c=np.array(tout, float),
                           solar_basis_kw=solar, internal_basis_kw=internal, hvac_kw=np.array(hvac_kw, float),
                           ventilation_kg_s=vent, latent_kw=lat, breaks=np.array(brk, bool), truth_c=truth_c,
                           source=str(path), warnings=warnings)


def _split_days(days: list[dt.date], validation: int) -> tuple[list[dt.date], list[dt.date]]:
    if validation < 0 or validation >= len(days):
        raise ValueError(f"--validation-days must be in 0..{len(days) - 1} (the source holds {len(days)} days), "
                         f"got {validation}")
    return (days[:len(days) - validation], days[len(days) - validation:]) if validation else (days, [])


def run_calibrate(source: str | Path, out: str | Path | None = None, *, prior: str | None = None,
                  building: str | None = None, validation_days: int = 7, training_days: int | None = None,
                  noise_c: float = 0.3, truth: str | None = None, figure: str | Path | None = None,
                  progress=None) -> dict:
    """Calibrate from ``source`` (see the module); write the model file ``out`` (and the figure). Returns the
    result as a JSON-able dict."""
    import time

    import tomli_w

    from twin.calibrate import (
        calibrated_params,
        drop_stuck,
        fit_hvac,
        identify,
        validate,
    )
    from twin.scenario import load_scenario, model_tables

    t0 = time.perf_counter()
    source = Path(source)
    if not source.is_file():
        raise FileNotFoundError(f"no calibration source at {str(source)!r}")
    if noise_c <= 0 or not math.isfinite(noise_c):
        raise ValueError(f"--noise must be > 0 [C], got {noise_c!r}")
    is_rrd = source.suffix == ".rrd"
    if source.suffix not in (".rrd", ".csv", ".parquet"):
        raise ValueError(f"calibration source must be a .rrd recording or a .csv/.parquet trajectory, got "
                         f"{str(source)!r}")
    if prior is not None:
        sc = load_scenario(prior)
    elif is_rrd:
        sc = recorded_scenario(source, building)
        if sc is None:
            raise ValueError(f"recording {str(source)!r} carries no config: give the prior building with --prior")
    else:
        raise ValueError("a trajectory file needs --prior (the scenario whose site and building geometry it is)")
    from controllers.base import controller_model

    prior_params = controller_model(sc)
    report = progress or (lambda stage, info: None)
    report("read", {"source": str(source)})
    if is_rrd:
        data = data_from_recording(source, sc, building)
    else:
        data = data_from_trajectory(source, sc)
    data = drop_stuck(data)
    days = data.days()
    train_d, val_d = _split_days(days, validation_days)
    if training_days is not None:
        if training_days < 1:
            raise ValueError(f"--training-days must be >= 1, got {training_days}")
        train_d = train_d[-training_days:]
    train = data.select(train_d)
    report("solve", {"training_days": len(train_d), "slots": train.n_slots, "zones": train.n_zones})
    res = identify(train, prior_params.building, prior_params.hvac, noise_c=noise_c,
                   progress=lambda k, f: report("iteration", {"iteration": k, "objective": f}))
    warnings = res.warnings
    cop, kf, hinfo = fit_hvac(train, prior_params.hvac, warnings)
    model = calibrated_params(prior_params, res.building, cop, kf)
    val = validate(data.select(val_d), model.building, model.hvac) if val_d else {}
    train_fit = validate(train, model.building, model.hvac)
    truth_params = None
    truth_sc = load_scenario(truth) if truth else (recorded_scenario(source, building) if is_rrd else None)
    if truth_sc is not None:
        truth_params = truth_sc.params
    params_out = []
    for pe in res.parameters:
        d = {"name": pe.name, "zone": pe.zone, "value": pe.value, "prior": pe.prior, "lower": pe.lower,
             "upper": pe.upper, "unit": pe.unit, "std_error": pe.std_error, "identifiable": pe.identifiable}
        if truth_params is not None:
            d["truth"] = _truth_of(pe, truth_params.building)
        params_out.append(d)
    for name, value, prior_v, std in (("chiller_cop", cop, prior_params.hvac.chiller_cop, hinfo.get("cop_std")),
                                      ("fan_coefficient_kw_s2_kg2", kf, prior_params.hvac.fan_coefficient_kw_s2_kg2,
                                       hinfo.get("k_f_std"))):
        d = {"name": name, "zone": "", "value": float(value), "prior": float(prior_v), "lower": 0.0, "upper": 0.0,
             "unit": "-" if name == "chiller_cop" else "kW s2/kg2", "identifiable": std is not None}
        if std is not None:
            d["std_error"] = float(std)
        if truth_params is not None:
            d["truth"] = float(getattr(truth_params.hvac, name))
        params_out.append(d)
    elapsed = time.perf_counter() - t0
    calib = {"source": str(source), "created": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
             "method": f"multiple shooting (RK4, {res.iterations} IPOPT iterations, {res.status}), output error, "
                       f"log-normal prior; COP and fan by least squares on the HVAC meter",
             "training_days": train_d, "validation_days": val_d, "parameters": params_out,
             "one_slot_rmse_c": val.get("one_slot_rmse_c", []), "day_rmse_c": val.get("day_rmse_c", []),
             "warnings": warnings, "solve_s": res.solve_s}
    if "residual_reference_c" in val:
        calib["residual_reference_c"] = val["residual_reference_c"]
    result = {"source": str(source), "prior": sc.name, "model_file": str(out) if out else None,
              "training_days": [d.isoformat() for d in train_d], "validation_days": [d.isoformat() for d in val_d],
              "parameters": params_out, "validation": val, "training_fit": train_fit,
              "residual_rms_c": res.residual_rms_c, "iterations": res.iterations, "status": res.status,
              "solve_s": res.solve_s, "elapsed_s": elapsed, "hvac_fit": hinfo, "warnings": warnings}
    if out:
        tables = model_tables(model)
        tables = {"description": f"calibrated by cotwin calibrate from {source.name}", **tables,
                  "calibration": _toml_plain(calib)}
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(tomli_w.dumps(tables))
        from twin.scenario import load_model_table

        load_model_table(out)  # what we wrote reads back under the schema
    if figure and val_d:
        result["figure"] = str(plot_calibration(data.select(val_d), model, Path(figure), sc.zone_names))
    return result


def _truth_of(pe, b) -> float:
    i = list(b.zone_names).index(pe.zone) if pe.zone else None
    if pe.name == "capacitance":
        return float(b.capacitance_kj_k[i])
    if pe.name == "envelope_ua":
        return float(b.ua_exterior_kw_k[i])
    if pe.name == "interior_ua":
        return float(b.ua_interior_scale)
    if pe.name == "solar_aperture":
        return float(1.0 if b.solar_aperture_scale is None else b.solar_aperture_scale[i])
    return float(1.0 if b.internal_gains_scale is None else b.internal_gains_scale[i])


def _toml_plain(obj):
    """TOML has no null: drop None values, dates as dates."""
    if isinstance(obj, dict):
        return {k: _toml_plain(v) for k, v in obj.items() if v is not None}
    if isinstance(obj, (list, tuple)):
        return [_toml_plain(v) for v in obj]
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    return obj


def plot_calibration(data, model, path: Path, zone_names) -> Path:
    """Predicted (24 h open loop from each midnight, and one slot ahead) against measured, per zone (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from twin.calibrate import predict_one_slot, predict_open_loop

    spd = int(round(86400 / data.slot_s))
    n = data.n_zones
    fig, axes = plt.subplots(n, 1, figsize=(11, 1.7 * n + 0.8), sharex=True)
    h = np.arange(data.n_slots + 1) * data.slot_s / 3600.0
    one = predict_one_slot(data, model.building, model.hvac)
    for i, ax in enumerate(np.atleast_1d(axes)):
        ax.plot(h, data.temperature_c[:, i], ".", ms=2, color="0.4", label="measured")
        if data.truth_c is not None:
            ax.plot(h, data.truth_c[:, i], "-", lw=0.6, color="0.7", label="truth")
        ax.plot(h[1:], one[:, i], "-", lw=0.7, color="tab:green", label="one slot ahead")
        first = True
        for a, b in data.segments():
            for s in range(a, b - spd + 1):
                if data.slot_of_day[s] == 0:
                    pred = predict_open_loop(data, model.building, model.hvac, s, spd)
                    ax.plot(h[s + 1:s + spd + 1], pred[:, i], "-", lw=1.0, color="tab:red",
                            label="24 h open loop" if first else None)
                    first = False
        ax.set_ylabel(f"{zone_names[i]} [C]")
    np.atleast_1d(axes)[0].legend(loc="upper right", ncol=4, fontsize=7)
    np.atleast_1d(axes)[-1].set_xlabel("hours from the first validation slot")
    fig.suptitle(f"cotwin calibrate: predicted vs measured on {len(data.days())} held-out day(s)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def format_calibration(res: dict) -> str:
    lines = [f"cotwin calibrate: {res['source']} (prior {res['prior']}), {len(res['training_days'])} training day(s), "
             f"{len(res['validation_days'])} validation day(s); {res['iterations']} IPOPT iterations "
             f"({res['status']}), "
             f"solve {res['solve_s']:.1f} s, total {res['elapsed_s']:.1f} s", ""]
    has_truth = any("truth" in p for p in res["parameters"])
    head = f"{'parameter':<26}{'zone':<6}{'prior':>11}{'value':>11}{'std err':>10}"
    head += f"{'truth':>11}{'error':>8}" if has_truth else ""
    lines.append(head + "  identified")
    for p in res["parameters"]:
        se = p.get("std_error")
        row = f"{p['name']:<26}{p['zone']:<6}{p['prior']:>11.4g}{p['value']:>11.4g}{(f'{se:.2g}' if se else '-'):>10}"
        if has_truth:
            t = p.get("truth")
            row += f"{t:>11.4g}{(p['value'] / t - 1) * 100:>7.1f}%" if t else f"{'':>19}"
        lines.append(row + f"  {'yes' if p['identifiable'] else 'NO'}")
    v = res["validation"]
    if v:
        zones = [p["zone"] for p in res["parameters"] if p["name"] == "capacitance"]
        lines += ["", f"validation RMSE [K] per zone ({', '.join(zones)}):",
                  "  one slot ahead vs readings:  " + " ".join(f"{x:.3f}" for x in v["one_slot_rmse_c"])]
        if "day_rmse_c" in v:
            lines.append("  24 h open loop vs readings:  " + " ".join(f"{x:.3f}" for x in v["day_rmse_c"]))
        if "day_rmse_truth_c" in v:
            lines.append("  24 h open loop vs truth:     " + " ".join(f"{x:.3f}" for x in v["day_rmse_truth_c"]))
    for w in res["warnings"]:
        lines.append(f"warning: {w}")
    if res.get("model_file"):
        lines.append(f"\nmodel file: {res['model_file']}")
    if res.get("figure"):
        lines.append(f"figure: {res['figure']}")
    return "\n".join(lines)


def cmd_calibrate(args) -> int:
    show = not args.json

    def progress(stage, info):
        if not show:
            return
        if stage == "iteration":
            if info["iteration"] % 10 == 0:
                print(f"\r  IPOPT iteration {info['iteration']}, objective {info['objective']:.6g}   ", end="",
                      file=sys.stderr, flush=True)
        elif stage == "solve":
            print(f"calibrate: {info['slots']} slots of {info['zones']} zones over {info['training_days']} day(s)",
                  file=sys.stderr, flush=True)
        else:
            print(f"calibrate: reading {info['source']}", file=sys.stderr, flush=True)

    res = run_calibrate(args.source, args.out, prior=args.prior, building=args.building,
                        validation_days=args.validation_days, training_days=args.training_days, noise_c=args.noise,
                        truth=args.truth, figure=args.figure, progress=progress)
    if show:
        print("", file=sys.stderr)
    if args.json:
        print(json.dumps(res, default=str))
    else:
        print(format_calibration(res))
    return 0


def add_subcommands(sub, add_controller_args) -> None:
    s = sub.add_parser("calibrate", help="identify the building's model from a recording or a trajectory file")
    s.add_argument("source", help="a .rrd recording (measurements only) or a .csv/.parquet trajectory")
    s.add_argument("--out", help="the model file to write (TOML; --model takes it)")
    s.add_argument("--prior", help="scenario of the prior building (default: the recording's config)")
    s.add_argument("--building", help="the building of a multi-building recording")
    s.add_argument("--validation-days", type=int, default=7, help="the last N days are held out (default 7)")
    s.add_argument("--training-days", type=int, help="use only the last N days before the validation days")
    s.add_argument("--noise", type=float, default=0.3, help="zone sensor noise, standard deviation [C]")
    s.add_argument("--truth", help="scenario whose plant judges the parameters (default: the recording's config)")
    s.add_argument("--figure", help="PNG of predicted vs measured on the validation days")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_calibrate)
