"""Where the time of one lockstep slot goes in the node hot paths, stage by stage, in one process (no
Zenoh): what the twin does before and after it hands the measurement to Zenoh, what the controller
does between the measurement and its command (the measurement-to-command latency of
``benchmarks/bench_loop.py`` is this, plus two Zenoh hops and two thread wake-ups), and what the twin
does with the command.

Codec stages (encode, decode, ``jsonable``) are timed with today's code and with the v0.1 codec of the
same messages, loaded from git history at run time (``git show 231348c:bridge/messages.py``, as
``benchmarks/bench_codec.py`` does); the other stages (the plant, the forecast, the rule controller, the
conversions of ``bridge/convert.py``) are the same code in both and are timed once. Real messages of a
``kolkata-summer`` slot with the rule controller; best of ``--repeats`` runs of ``--number`` calls.

Prints a table and, as its last line, one JSON object whose keys say their units.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import sys
import timeit
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--number", type=int, default=300)
    p.add_argument("--repeats", type=int, default=7)
    args = p.parse_args(argv)

    from bench_codec import V01_COMMIT, load_v01, v01_payload

    from bridge import messages as new
    from bridge.convert import ReadingFiller, forecast_from_msg, forecast_to_msg, observation_from, setpoints_from
    from bridge.messages import CommandMsg, Diagnostics, Measurement, Truth, header_for
    from bridge.session import Counters
    from controllers.rule import RuleBasedController
    from twin.scenario import load_scenario
    from twin.sim import Simulator

    old = load_v01()
    sc = load_scenario("kolkata-summer")
    day = sc.test_days[0]
    sim = Simulator(sc, [day])
    rule = RuleBasedController()
    rule.reset(sc, 0)
    for _ in range(20):
        sim.step(rule.act(sim.observe(), sim.forecast(48)))
    obs, fc = sim.observe(), sim.forecast(48)
    hdr = header_for("kolkata", "b1", day, obs.slot, sim.index, obs.slot_s, day)
    old_hdr = {k: v for k, v in hdr.items() if k != "schema"}
    fmsg = forecast_to_msg(fc, hdr)
    meas = Measurement(**hdr, zone_temperature_c=obs.zone_temperature_c.tolist(),
                       outdoor_temperature_c=obs.outdoor_temperature_c, soc=obs.soc, dg_power_kw=obs.dg_power_kw,
                       price_rs_per_kwh=obs.price_rs_per_kwh, sell_price_rs_per_kwh=obs.sell_price_rs_per_kwh,
                       grid_available=obs.grid_available, comfort_lower_c=obs.comfort_lower_c,
                       comfort_upper_c=obs.comfort_upper_c, occupied=obs.occupied,
                       last_slot=new.LastSlot(flow_kg_s=sim.last.flow_kg_s[0].tolist(),
                                              battery_kw=float(sim.last.battery_kw[0])))
    row = sim.last_row
    counters = Counters()
    counters.received.update({"command": 20})
    twin_diag = {"counters": counters.as_dict(), "dropped": 0, "fallback_slots": 0, "stale_commands": 0,
                 "slot": sim.index, "mode": "controller"}
    ctx = new.Context(n_zones=7, site="kolkata", building="b1", slots=48)
    p_f, p_m = new.encode(fmsg), new.encode(meas)
    o_f, o_m = v01_payload(fmsg, new), v01_payload(meas, new)
    filler = ReadingFiller(7, 24.0, 0.5)
    m_dec, f_dec = new.decode(p_m, context=ctx), new.decode(p_f, context=ctx)
    o_obs, o_fc = observation_from(m_dec, filler), forecast_from_msg(f_dec, 48)
    sp = rule.act(o_obs, o_fc)
    cmd = CommandMsg(**hdr, flow_kg_s=[float(x) for x in sp.flow_kg_s], battery_kw=float(sp.battery_kw),
                     dg_kw=float(sp.dg_kw), controller="rule", act_ms=0.1, source="measurement")
    p_c, o_c = new.encode(cmd), v01_payload(cmd, new)
    ctrl_diag = {"act_ms": 0.1, "handle_ms": 0.4, "status": "ok", "controller": "rule", "source": "measurement",
                 "diagnostics": dict(rule.diagnostics), "counters": counters.as_dict(), "commands": 20}

    old_meas = old.decode(o_m)

    def t(fn) -> float:
        return min(timeit.repeat(fn, number=args.number, repeat=args.repeats)) / args.number * 1e6

    # (where, stage, on the latency path, today's call, v0.1's call or None when the code is the same)
    stages = [
        ("twin, before", "observe + forecast (plant)", False, lambda: (sim.observe(), sim.forecast(48)), None),
        ("twin, before", "encode forecast", False, lambda: new.encode(fmsg),
         lambda: old.encode(old.ForecastMsg(**old_hdr, **{k: getattr(fmsg, k) for k in fmsg.__struct_fields__
                                                           if k not in hdr}))),
        ("twin, before", "encode measurement", False, lambda: new.encode(meas), lambda: old.encode(old_meas)),
        ("twin, after", "truth: jsonable(row) + encode", False,
         lambda: new.encode(Truth(**hdr, zone_temperature_c=[24.0] * 7, soc=0.5, dg_power_kw=0.0,
                                  outdoor_temperature_c=30.0, last_slot=new.jsonable(row))),
         lambda: old.encode(old.Truth(**old_hdr, zone_temperature_c=[24.0] * 7, soc=0.5, dg_power_kw=0.0,
                                      outdoor_temperature_c=30.0, last_slot=old.jsonable(row)))),
        ("twin, after", "diagnostics: jsonable + encode", False,
         lambda: new.encode(Diagnostics(**hdr, role="twin", data=new.jsonable(twin_diag))),
         lambda: old.encode(old.Diagnostics(**old_hdr, role="twin", data=old.jsonable(twin_diag)))),
        ("controller", "decode forecast", True, lambda: new.decode(p_f, kind="forecast", context=ctx),
         lambda: old.decode(o_f, kind="forecast", n_zones=7, site="kolkata", building="b1")),
        ("controller", "decode measurement", True, lambda: new.decode(p_m, kind="measurement", context=ctx),
         lambda: old.decode(o_m, kind="measurement", n_zones=7, site="kolkata", building="b1")),
        ("controller", "observation_from", True, lambda: observation_from(m_dec, filler), None),
        ("controller", "forecast_from_msg", True, lambda: forecast_from_msg(f_dec, 48), None),
        ("controller", "rule controller act", True, lambda: rule.act(o_obs, o_fc), None),
        ("controller", "command: build + encode", True,
         lambda: new.encode(CommandMsg(**hdr, flow_kg_s=[max(float(x), 0.0) for x in sp.flow_kg_s],
                                       battery_kw=float(sp.battery_kw), dg_kw=max(float(sp.dg_kw), 0.0),
                                       controller="rule", act_ms=0.1, source="measurement")),
         lambda: old.encode(old.CommandMsg(**old_hdr, flow_kg_s=[max(float(x), 0.0) for x in sp.flow_kg_s],
                                           battery_kw=float(sp.battery_kw), dg_kw=max(float(sp.dg_kw), 0.0),
                                           controller="rule", act_ms=0.1, source="measurement"))),
        ("twin, command", "decode command", True, lambda: new.decode(p_c, kind="command", context=ctx),
         lambda: old.decode(o_c, kind="command", n_zones=7, site="kolkata", building="b1")),
        ("twin, command", "setpoints_from", True, lambda: setpoints_from(cmd), None),
        ("controller, after", "diagnostics: jsonable + encode", False,
         lambda: new.encode(Diagnostics(**hdr, role="controller", data=new.jsonable(ctrl_diag))),
         lambda: old.encode(old.Diagnostics(**old_hdr, role="controller", data=old.jsonable(ctrl_diag)))),
    ]
    rows, out = [], {"number": args.number, "repeats": args.repeats, "v01_commit": V01_COMMIT}
    for where, stage, critical, now, before in stages:
        t_now = t(now)
        t_old = t(before) if before is not None else t_now
        rows.append((where, stage, critical, t_old, t_now))
        key = re.sub(r"[^a-z0-9]+", "_", f"{where} {stage}".replace("+", "and")).strip("_")
        out[f"{key}_v01_us"], out[f"{key}_us"] = t_old, t_now
    print(f"cotwin hot path of one slot, in one process (no Zenoh): v0.1 codec ({V01_COMMIT}) against today's; "
          f"best of {args.repeats} x {args.number}; {os.cpu_count()} CPUs, Python {platform.python_version()}")
    print(f"{'where':<19}{'stage':<34}{'latency':>8}{'v0.1 [us]':>11}{'now [us]':>10}")
    for where, stage, critical, t_old, t_now in rows:
        same = "" if t_old != t_now else "  (same code)"
        print(f"{where:<19}{stage:<34}{'yes' if critical else '':>8}{t_old:>11.1f}{t_now:>10.1f}{same}")
    crit_old = sum(r[3] for r in rows if r[2])
    crit_new = sum(r[4] for r in rows if r[2])
    act = next(r[4] for r in rows if r[1] == "rule controller act")
    print(f"\non the latency path: {crit_old:.0f} us of CPU with the v0.1 codec, {crit_new:.0f} us now (of which the "
          f"rule controller's own act {act:.0f} us); the rest of the measured latency is two Zenoh hops and two "
          "thread wake-ups")
    out.update({"latency_path_v01_us": crit_old, "latency_path_us": crit_new, "rule_act_us": act})
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
