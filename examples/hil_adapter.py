#!/usr/bin/env python
"""A hardware-in-the-loop adapter that takes the place of ``cotwin twin`` on the Zenoh keys.

It speaks only the wire protocol of ``docs/protocol.md`` (JSON over Zenoh, schema 2) and imports
nothing from cotwin: copy it next to your plant and replace :class:`StandInDevice` with the code that
reads your sensors and drives your actuators.

The stand-in device is a row of first-order zones and a battery:

    T_(k+1) = T_k + dt_h * ((T_out - T_k) / tau_h + gain_k_per_h - flow * cooling_k_per_h_kg_s * (T_k - T_coil))
    SOC_(k+1) = SOC_k + dt_h * battery_kw / capacity_kwh

Each slot the adapter publishes a forecast (a crude diurnal outdoor temperature, flat price, office
hours) and the measurement, then waits for the command of that slot (lockstep, with a timeout); with
no valid command in time it runs its own thermostat for the slot and says ``fallback: true`` in the
next measurement. After the last slot it publishes the closing measurement (``final: true``).

Run ``python examples/hil_adapter.py --help``; docs/hil.md shows a whole session with the estimator
and a controller.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import math
import sys
import threading
import time

import zenoh

SCHEMA = 2


class StandInDevice:
    """Replace with your plant: ``read()`` returns readings, ``apply()`` drives the actuators for one slot."""

    def __init__(self, zones: int, slot_s: int, start_c: float = 28.0):
        self.n = zones
        self.dt_h = slot_s / 3600.0
        self.t = [start_c + 0.3 * i for i in range(zones)]
        self.soc = 0.5
        self.tau_h = 12.0
        self.gain_k_per_h = 0.6
        self.cooling = 1.2  # K/h per kg/s per K above the coil
        self.coil_c = 12.0
        self.capacity_kwh = 30.0
        self.max_flow = [0.36, 0.45, 0.63, 0.864, 0.63, 0.45, 0.36][:zones] + [0.5] * max(0, zones - 7)

    def outdoor_c(self, hour: float) -> float:
        return 31.0 + 4.0 * math.cos(2 * math.pi * (hour - 15.0) / 24.0)

    def read(self, hour: float) -> dict:
        return {"zone_temperature_c": [round(x, 4) for x in self.t], "soc": round(self.soc, 5),
                "outdoor_temperature_c": round(self.outdoor_c(hour), 3)}

    def apply(self, flow_kg_s: list, battery_kw: float, hour: float) -> dict:
        """Hold the setpoints for one slot; returns the slot's meters."""
        flow = [min(max(f, 0.0), hi) for f, hi in zip(flow_kg_s, self.max_flow, strict=False)]
        t_out = self.outdoor_c(hour + 0.5 * self.dt_h)
        self.t = [t + self.dt_h * ((t_out - t) / self.tau_h + self.gain_k_per_h - f * self.cooling * (t - self.coil_c))
                  for t, f in zip(self.t, flow, strict=True)]
        battery = max(-15.0, min(15.0, battery_kw))
        if not 0.05 <= self.soc + self.dt_h * battery / self.capacity_kwh <= 0.95:
            battery = 0.0
        self.soc += self.dt_h * battery / self.capacity_kwh
        fan_kw = 0.3 * sum(flow) ** 2
        return {"flow_kg_s": flow, "battery_kw": battery, "hvac_kw": fan_kw + 3.0 * sum(flow),
                "outdoor_temperature_c": t_out}


def header(site, building, start, slot, slot_s):
    day, k = divmod(slot, 86400 // slot_s)
    date = start + dt.timedelta(days=day)
    t = dt.datetime.combine(date, dt.time()) + dt.timedelta(seconds=k * slot_s)
    return {"site": site, "building": building, "slot": slot, "date": date.isoformat(), "slot_of_day": k,
            "sim_time": t.isoformat(), "sim_time_s": float(slot * slot_s), "slot_s": slot_s}


def band(hour: float) -> tuple[float, float, bool]:
    occupied = 9.0 <= hour < 18.0
    return (21.0, 25.0, True) if occupied else (19.0, 30.0, False)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--site", default="kolkata")
    p.add_argument("--building", default="b1")
    p.add_argument("--zones", type=int, default=7)
    p.add_argument("--slots", type=int, default=48)
    p.add_argument("--slot-s", type=int, default=1800)
    p.add_argument("--horizon", type=int, default=48)
    p.add_argument("--timeout", type=float, default=5.0, help="longest wait for a slot's command [s]")
    p.add_argument("--start-timeout", type=float, default=60.0, help="wait this long for a controller to appear")
    p.add_argument("--listen", action="append", default=[])
    p.add_argument("--connect", action="append", default=[])
    p.add_argument("--zenoh-config", metavar="FILE",
                   help="a Zenoh configuration file, e.g. the plant's zenoh.json5 made by 'cotwin certs' (secure "
                        "mode: mutual TLS and the site's access control); --listen/--connect override its endpoints")
    p.add_argument("--summary", help="write a JSON summary here at the end")
    args = p.parse_args(argv)

    if args.zenoh_config:  # the site's configuration as it is, endpoints from the command line if given
        conf = zenoh.Config.from_file(args.zenoh_config)
    else:  # open, loopback-style defaults: peer mode, no multicast scouting, explicit endpoints only
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("scouting/multicast/enabled", "false")
    if args.listen or not args.zenoh_config:
        conf.insert_json5("listen/endpoints", json.dumps(args.listen))
    if args.connect or not args.zenoh_config:
        conf.insert_json5("connect/endpoints", json.dumps(args.connect))
    base = f"cotwin/{args.site}/{args.building}"
    start = dt.date(2024, 5, 20)
    dev = StandInDevice(args.zones, args.slot_s)
    commands: dict[int, dict] = {}
    cv = threading.Condition()
    controller_alive = threading.Event()
    rejected = 0

    def on_command(sample):
        nonlocal rejected
        try:  # validate what we rely on; anything else is rejected and counted, never fatal
            msg = json.loads(sample.payload.to_bytes())
            ok = (msg.get("schema") == SCHEMA and msg.get("kind") == "command" and msg.get("building") == args.building
                  and isinstance(msg.get("slot"), int) and isinstance(msg.get("flow_kg_s"), list)
                  and len(msg["flow_kg_s"]) == args.zones
                  and all(isinstance(v, (int, float)) and math.isfinite(v) and v >= 0 for v in msg["flow_kg_s"])
                  and isinstance(msg.get("battery_kw"), (int, float)) and math.isfinite(msg["battery_kw"]))
        except (ValueError, UnicodeDecodeError):
            ok = False
        if not ok:
            rejected += 1
            return
        with cv:
            commands[msg["slot"]] = msg
            cv.notify_all()

    def on_token(sample):
        if str(sample.key_expr).endswith("/alive/controller"):
            if sample.kind == zenoh.SampleKind.PUT:
                controller_alive.set()
            else:
                controller_alive.clear()
            with cv:
                cv.notify_all()

    fallback_slots = []
    with zenoh.open(conf) as session:
        token = session.liveliness().declare_token(f"{base}/alive/twin")
        sub = session.declare_subscriber(f"{base}/command", on_command)
        live = session.liveliness().declare_subscriber(f"{base}/alive/*", on_token, history=True)
        controller_alive.wait(args.start_timeout)
        time.sleep(0.5)  # let the estimator and the controller subscribe
        last = None
        fallback = False
        for k in range(args.slots + 1):
            final = k == args.slots
            hdr = header(args.site, args.building, start, k, args.slot_s)
            hour = hdr["slot_of_day"] * args.slot_s / 3600.0
            lo, hi, occupied = band(hour)
            if not final:
                hours = [(hour + i * args.slot_s / 3600.0) % 24.0 for i in range(args.horizon)]
                bands = [band(h) for h in hours]
                forecast = dict(hdr, schema=SCHEMA, kind="forecast", horizon=args.horizon, error="persistence",
                                outdoor_c=[dev.outdoor_c(h) for h in hours], ghi_w_m2=[0.0] * args.horizon,
                                pv_kw=[0.0] * args.horizon, solar_gains_kw=[[0.0] * args.zones] * args.horizon,
                                internal_gains_kw=[[0.0] * args.zones] * args.horizon,
                                non_hvac_kw=[5.0] * args.horizon, price_rs_per_kwh=[6.0] * args.horizon,
                                sell_price_rs_per_kwh=[1.8] * args.horizon, grid_available=[True] * args.horizon,
                                occupied=[b[2] for b in bands], comfort_lower_c=[b[0] for b in bands],
                                comfort_upper_c=[b[1] for b in bands])
                session.put(f"{base}/forecast", json.dumps(forecast))
            reading = dev.read(hour)
            meas = dict(hdr, schema=SCHEMA, kind="measurement", **reading, dg_power_kw=0.0, price_rs_per_kwh=6.0,
                        sell_price_rs_per_kwh=1.8, grid_available=True, comfort_lower_c=lo, comfort_upper_c=hi,
                        occupied=occupied, fallback=fallback, final=final, last_slot=last, flags=["hil-example"])
            session.put(f"{base}/measurement", json.dumps(meas))
            if final:
                break
            deadline = time.monotonic() + args.timeout
            with cv:
                while k not in commands and time.monotonic() < deadline:
                    cv.wait(deadline - time.monotonic() if controller_alive.is_set() else 0.05)
                    if not controller_alive.is_set():
                        break
                cmd = commands.get(k)
            if cmd is None:  # local thermostat: full flow above the band's middle, battery held
                fallback = True
                fallback_slots.append(k)
                mid = 0.5 * (lo + hi)
                flow, battery = [hi_f if t > mid else 0.0 for t, hi_f in zip(dev.t, dev.max_flow, strict=False)], 0.0
            else:
                fallback = False
                flow, battery = cmd["flow_kg_s"], float(cmd["battery_kw"])
            meters = dev.apply(flow, battery, hour)
            last = {"flow_kg_s": meters["flow_kg_s"], "fallback": fallback, "battery_kw": meters["battery_kw"],
                    "hvac_kw": meters["hvac_kw"], "outdoor_temperature_c": meters["outdoor_temperature_c"],
                    "comfort_lower_c": lo, "comfort_upper_c": hi}
        time.sleep(0.3)
        live.undeclare()
        sub.undeclare()
        token.undeclare()
    summary = {"slots": args.slots, "commands": len(commands), "fallback_slots": fallback_slots,
               "rejected": rejected, "final_temperature_c": dev.t, "final_soc": dev.soc}
    if args.summary:
        with open(args.summary, "w") as f:
            json.dump(summary, f)
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
