"""Decode + validate speed of the wire codec: the typed msgspec schema (schema 2, ``bridge/messages.py``)
against the hand-written validators of v0.1, measured in the same run, per message kind, for the plain
JSON form and the compact form (numeric arrays packed as base64 float64).

The v0.1 decoder is not in the tree any more: this script loads it from git history at run time
(``git show 231348c:bridge/messages.py``, the last commit of v0.1) into a temporary module, so both run on
the same machine, the same Python and the same messages. Each decoder reads its own schema's payload of
the same message (schema 1 for v0.1: the same fields; its config carries ``raw`` and ``plant``); both
get the receiver's context (site, building, number of zones).

The messages are a real slot of ``kolkata-summer`` (slot 20 of its first test day, after 20 slots of
the rule controller): the measurement with its meters, the 48-slot forecast, a Kalman estimate with
its 15 x 15 covariance, the command, the controller's diagnostics with a 48 x 7 plan, the truth with
its ~95-column trajectory row, and the config. Times are the best of ``--repeats`` runs of
``--number`` decodes each.

Prints a table and, as its last line, one JSON object whose keys say their units.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import subprocess
import sys
import tempfile
import timeit
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

V01_COMMIT = "231348c"


def load_v01():
    """The v0.1 codec module, from git history, imported from a temporary file."""
    try:
        text = subprocess.run(["git", "show", f"{V01_COMMIT}:bridge/messages.py"], cwd=ROOT, check=True,
                              capture_output=True, text=True).stdout
    except (OSError, subprocess.CalledProcessError) as e:
        raise SystemExit(f"bench_codec: cannot read the v0.1 decoder from git ({V01_COMMIT}): {e}") from None
    tmp = Path(tempfile.mkdtemp(prefix="cotwin-v01-")) / "messages_v01.py"
    tmp.write_text(text)
    spec = importlib.util.spec_from_file_location("messages_v01", tmp)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["messages_v01"] = mod
    spec.loader.exec_module(mod)
    return mod


def messages() -> dict:
    """One real message of each kind (schema 2 objects)."""
    import numpy as np

    from bridge.convert import forecast_to_msg
    from bridge.estimator_node import make_estimator
    from bridge.messages import CommandMsg, Diagnostics, Estimate, LastSlot, Measurement, Truth, header_for, jsonable
    from bridge.twin_node import config_message
    from controllers.rule import RuleBasedController
    from twin.scenario import load_scenario
    from twin.sim import Simulator

    sc = load_scenario("kolkata-summer")
    day = sc.test_days[0]
    sim = Simulator(sc, [day])
    rule = RuleBasedController()
    rule.reset(sc, 0)
    for _ in range(20):
        sim.step(rule.act(sim.observe(), sim.forecast(48)))
    obs, fc = sim.observe(), sim.forecast(48)
    sp = rule.act(obs, fc)
    hdr = header_for("kolkata", "b1", day, obs.slot, sim.index, obs.slot_s, day)
    res, row = sim.last, sim.last_row
    meters = {k: float(getattr(res, k)[0]) for k in ("pv_available_kw", "pv_used_kw", "pv_curtailed_kw", "battery_kw",
                                                      "battery_charge_kw", "battery_discharge_kw", "battery_loss_kw",
                                                      "dg_kw", "dg_fuel_l", "grid_import_kw", "grid_export_kw",
                                                      "hvac_kw", "non_hvac_kw", "unserved_kw", "price_rs_per_kwh",
                                                      "sell_price_rs_per_kwh", "import_cost_rs", "export_revenue_rs",
                                                      "fuel_cost_rs", "cost_rs")}
    last = LastSlot(flow_kg_s=res.flow_kg_s[0].tolist(), fallback=False, outdoor_temperature_c=row["outdoor_c"],
                    ghi_w_m2=row["ghi_w_m2"], comfort_lower_c=row["comfort_lower_c"],
                    comfort_upper_c=row["comfort_upper_c"], **meters)
    meas = Measurement(**hdr, zone_temperature_c=obs.zone_temperature_c.tolist(),
                       outdoor_temperature_c=obs.outdoor_temperature_c, soc=obs.soc, dg_power_kw=obs.dg_power_kw,
                       price_rs_per_kwh=obs.price_rs_per_kwh, sell_price_rs_per_kwh=obs.sell_price_rs_per_kwh,
                       grid_available=obs.grid_available, comfort_lower_c=obs.comfort_lower_c,
                       comfort_upper_c=obs.comfort_upper_c, occupied=obs.occupied, last_slot=last)
    est = make_estimator("kalman", sc)
    m_in = {"slot": sim.index, "zone_temperature_c": obs.zone_temperature_c.tolist(), "soc": obs.soc,
            "flow_kg_s": res.flow_kg_s[0].tolist(), "outdoor_temperature_c": row["outdoor_c"], "battery_kw": 0.0}
    est.reset(m_in)
    out = est.update(m_in)
    estimate = Estimate(**hdr, zone_temperature_c=list(out["zone_temperature_c"]),
                        disturbance_kw=list(out["disturbance_kw"]), soc=float(out["soc"]),
                        covariance=out["covariance"], estimator="kalman",
                        innovation_rejected=list(out["innovation_rejected"]),
                        predicted_only=list(out["predicted_only"]))
    cmd = CommandMsg(**hdr, flow_kg_s=[float(x) for x in sp.flow_kg_s], battery_kw=float(sp.battery_kw),
                     dg_kw=float(sp.dg_kw), controller="rule", act_ms=0.19, source="measurement")
    plan = (np.asarray(obs.zone_temperature_c)[None, :] + np.linspace(0, 1, 48)[:, None]).tolist()
    diag = Diagnostics(**hdr, role="controller", data=jsonable({
        "counters": {"received": {"forecast": 21, "measurement": 21}, "rejected": {}, "ignored": {},
                     "last_error": {}}, "dropped": 0, "commands": 21, "errors": 0, "act_ms": 0.19, "handle_ms": 1.9,
        "status": "ok", "controller": "rule", "source": "measurement",
        "diagnostics": {"solve_ms": 4.2, "status": "Solve_Succeeded", "zone_temperature_plan": plan,
                        "soc_plan": np.linspace(0.5, 0.9, 48).tolist()}}))
    truth = Truth(**hdr, zone_temperature_c=sim.state.zone_temperature_c[0].tolist(), soc=float(sim.state.soc[0]),
                  dg_power_kw=float(sim.state.dg_power_kw[0]), outdoor_temperature_c=obs.outdoor_temperature_c,
                  last_slot=jsonable(row))
    cfg = config_message(sc, header_for("kolkata", "b1", day, 0, 0, obs.slot_s, day), [day], 48, "lockstep")
    return {"measurement": meas, "forecast": forecast_to_msg(fc, hdr), "estimate": estimate, "command": cmd,
            "diagnostics": diag, "truth": truth, "config": (cfg, sc)}


def v01_payload(msg, new, sc=None) -> bytes:
    """The schema-1 payload of the same message: the same fields with schema 1 (the config with raw, plant)."""
    from twin.params import dataclass_to_dict

    d = json.loads(new.encode(msg))
    d["schema"] = 1
    if d["kind"] == "config":
        d.pop("tables")
        d["raw"] = new.jsonable(sc.raw)
        d["plant"] = new.jsonable(dataclass_to_dict(sc.params))
    return json.dumps(d, separators=(",", ":")).encode()


def v01_compact(payload: bytes, old) -> bytes:
    """The v0.1 compact form: its own packer on the fields it packs (series, matrices, covariance)."""
    d = json.loads(payload)
    cls = old.MESSAGE_TYPES[d["kind"]]
    for f in old.fields(cls):
        spec = f.metadata.get("spec")
        v = d.get(f.name)
        if spec is not None and spec.kind in ("series", "matrix", "square") and isinstance(v, list) and v:
            d[f.name] = old._pack(v)
    return json.dumps(d, separators=(",", ":")).encode()


def best_us(fn, number: int, repeats: int) -> float:
    return min(timeit.repeat(fn, number=number, repeat=repeats)) / number * 1e6


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--number", type=int, default=300, help="decodes per timing run")
    p.add_argument("--repeats", type=int, default=7, help="timing runs; the best is kept")
    args = p.parse_args(argv)

    from bridge import messages as new

    old = load_v01()
    msgs = messages()
    rows, out = [], {"number": args.number, "repeats": args.repeats, "v01_commit": V01_COMMIT}
    for kind, msg in msgs.items():
        sc = None
        if kind == "config":
            msg, sc = msg
        forms = {"json": (new.encode(msg), v01_payload(msg, new, sc))}
        packed = new.encode(msg, compact=True)
        if packed != forms["json"][0]:
            forms["compact"] = (packed, v01_compact(forms["json"][1], old))
        for form, (p_new, p_old) in forms.items():
            ctx = new.Context(n_zones=7, site="kolkata", building="b1")
            back_new = new.decode(p_new, kind=kind, context=ctx)
            back_old = old.decode(p_old, kind=kind, n_zones=7, site="kolkata", building="b1")
            assert back_new.slot == back_old.slot  # both read the same message
            t_new = best_us(lambda p_new=p_new, ctx=ctx, kind=kind: new.decode(p_new, kind=kind, context=ctx),
                            args.number, args.repeats)
            t_old = best_us(lambda p_old=p_old, kind=kind: old.decode(p_old, kind=kind, n_zones=7, site="kolkata",
                                                                      building="b1"), args.number, args.repeats)
            e_new = best_us(lambda m=msg, c=form == "compact": new.encode(m, compact=c), args.number, args.repeats)
            e_old = best_us(lambda m=back_old, c=form == "compact": old.encode(m, compact=c), args.number, args.repeats)
            rows.append((kind, form, len(p_new), t_old, t_new, t_old / t_new, e_old, e_new))
            key = f"{kind}_{form}"
            out.update({f"{key}_bytes": len(p_new), f"{key}_decode_v01_us": t_old, f"{key}_decode_us": t_new,
                        f"{key}_decode_speedup_x": t_old / t_new, f"{key}_encode_v01_us": e_old,
                        f"{key}_encode_us": e_new})
    print(f"cotwin codec benchmark: decode + validate, v0.1 ({V01_COMMIT}, hand-written validators) against the "
          f"msgspec schema, best of {args.repeats} x {args.number}; {os.cpu_count()} CPUs, Python "
          f"{platform.python_version()}, msgspec {__import__('msgspec').__version__}")
    print(f"{'kind':<12}{'form':<9}{'bytes':>7}{'v0.1 [us]':>11}{'schema 2 [us]':>15}{'speed-up':>10}"
          f"{'encode v0.1':>13}{'encode now':>12}")
    for kind, form, size, t_old, t_new, x, e_old, e_new in rows:
        print(f"{kind:<12}{form:<9}{size:>7}{t_old:>11.1f}{t_new:>15.1f}{x:>9.1f}x{e_old:>12.1f}{e_new:>12.1f}")
    json_rows = [r for r in rows if r[1] == "json"]
    total_old, total_new = sum(r[3] for r in json_rows), sum(r[4] for r in json_rows)
    slot_kinds = ("measurement", "forecast", "estimate", "command", "diagnostics", "truth")
    slot_old = sum(r[3] for r in json_rows if r[0] in slot_kinds)
    slot_new = sum(r[4] for r in json_rows if r[0] in slot_kinds)
    print(f"\none slot's messages (every kind but config), JSON form: {slot_old:.0f} us with v0.1, {slot_new:.0f} us "
          f"now: {slot_old / slot_new:.1f}x; slowest kind's speed-up {min(r[5] for r in json_rows):.1f}x")
    out.update({"slot_json_decode_v01_us": slot_old, "slot_json_decode_us": slot_new,
                "slot_json_decode_speedup_x": slot_old / slot_new, "all_json_decode_speedup_x": total_old / total_new,
                "min_json_decode_speedup_x": min(r[5] for r in json_rows)})
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
