"""What the building interfaces cost: the plant adapter's overhead per slot and a lockstep day through the
twin as a device, over Modbus TCP and over BACnet/IP + Modbus (the shipped default map), against the
plain Zenoh run measured in the same invocation.

Runs, on this machine (loopback, sensor noise off, the rule controller on the raw measurement):

1. ``cotwin run`` lockstep, twin and controller over Zenoh (no estimator, no recorder): the plain loop;
2. the twin as the devices of the default map moved to Modbus alone (``pointmap.modbus_variant``), the
   adapter, the controller;
3. the twin as the devices of the default map as shipped (zones, airflows and meters on a BACnet/IP
   BMS; inverter and genset on Modbus), the adapter, the controller.

Figures: the adapter's time per slot to read every point (``read``), to publish forecast and measurement
(``publish``) and to write the commands and the handshake (``write``), and their sum (``overhead``), p50
and p95 over the 48 slots; the lockstep day's wall time from slot 0 to the closing measurement (the plain
run's: the twin's loop); the KPIs' largest distance from the plain run's.

``--e2e`` adds the must-show run: the twin as BACnet + Modbus devices, the adapter, the Kalman estimator,
the MPC and the recorder as separate processes, against ``cotwin run`` with the same controller,
estimator and recorder, sensor noise on (the scenario's); the KPIs of both side by side, and those the
recording's measurements give (``cotwin inspect``).

Prints a table and, as its last line, one JSON object whose keys say their units.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SCENARIO = "kolkata-summer"
DEFAULT_MAP = ROOT / "examples" / "pointmap-default.toml"


def _cli(*args, log: Path) -> subprocess.Popen:
    f = open(log, "w")  # noqa: SIM115 - closed with the process
    return subprocess.Popen([sys.executable, "-m", "bridge.cli", "-v", *args], stdout=f, stderr=f, cwd=ROOT)


def _end(p: subprocess.Popen) -> None:
    if p.poll() is None:
        p.terminate()
        try:
            p.wait(20)
        except subprocess.TimeoutExpired:
            p.kill()


def _pct(xs, q):
    return float(np.percentile(xs, q)) if len(xs) else None


def plain_run(controller: str = "rule", estimator: str = "none", record: str | None = None,
              sensor_noise: bool = False) -> dict:
    from bridge.launcher import RunOptions, run

    with tempfile.TemporaryDirectory() as d:
        r = run(RunOptions(scenario=SCENARIO, controller=controller, estimator=estimator, sensor_noise=sensor_noise,
                           no_record=record is None, record=record, log_dir=d, days=1, seed=0))
    return {"kpis": r["kpis"], "day_s": r["timing"]["loop_s"], "complete": r["complete"]}


def _maps(which: str) -> dict:
    from bridge.pointmap import map_document, modbus_variant
    from bridge.session import free_port

    doc = map_document(DEFAULT_MAP)
    if which == "modbus":
        return modbus_variant(doc, free_port)
    doc["devices"]["bms"]["address"] = "127.0.0.61:47808"
    for k in ("inverter", "genset"):
        doc["devices"][k]["address"] = f"127.0.0.1:{free_port()}"
    return doc


def device_run(which: str, log_dir: Path) -> dict:
    """The twin as the devices (a thread), the adapter (here), the rule controller (a process)."""
    from bridge.plant_adapter import AdapterOptions, run_plant
    from bridge.pointmap import parse_pointmap
    from bridge.session import StopFlag, loopback_endpoint
    from bridge.twin_device import DeviceTwin
    from bridge.twin_node import TwinOptions

    pm = parse_pointmap(_maps(which), f"default map ({which})")
    dev = DeviceTwin(TwinOptions(scenario=SCENARIO, sensor_noise=False, timeout_s=10.0), pm)
    out: dict = {}
    th = threading.Thread(target=lambda: out.update(asyncio.run(dev.run())), daemon=True)
    th.start()
    ep_a, ep_c = loopback_endpoint(), loopback_endpoint()
    ctl = _cli("control", "--scenario", SCENARIO, "--controller", "rule", "--source", "measurement", "--listen", ep_c,
               "--connect", ep_a, log=log_dir / f"controller-{which}.log")
    try:
        s = run_plant(AdapterOptions(scenario=SCENARIO, clock="lockstep", wait_for=["controller"], linger_s=0.1), pm,
                      site="kolkata", listen=[ep_a], connect=[ep_c], stop=StopFlag())
    finally:
        _end(ctl)
    th.join(60)
    t = s["timing_samples_ms"]
    return {"points": len(pm.points), "complete": s["complete"] and out.get("complete", False),
            "day_s": s["elapsed_s"], "kpis": out["kpis"], "device_errors": sum(s["device_errors"].values()),
            "fallback_slots": len(s["fallback_slots"]),
            **{f"{k}_p50_ms": _pct(v, 50) for k, v in t.items()}, **{f"{k}_p95_ms": _pct(v, 95) for k, v in t.items()}}


def e2e(log_dir: Path, controller: str) -> dict:
    """The must-show run, as separate processes: twin as BACnet + Modbus devices, adapter, estimator,
    controller, recorder; then the same chain as a plain ``cotwin run``."""
    import tomli_w

    from bridge.inspect_rrd import inspect_recording
    from bridge.session import loopback_endpoint

    doc = _maps("bacnet")
    mp = log_dir / "map.toml"
    mp.write_text(tomli_w.dumps(doc))
    eps = {r: loopback_endpoint() for r in ("plant", "estimator", "controller", "recorder")}
    rrd = log_dir / "hil-e2e.rrd"
    procs = []
    t0 = time.perf_counter()
    try:
        twin = _cli("twin", "--scenario", SCENARIO, "--serve", str(mp), "--summary", str(log_dir / "twin.json"),
                    "--timeout", "120", "--start-timeout", "300", log=log_dir / "twin.log")
        procs.append(_cli("record", "--out", str(rrd), "--listen", eps["recorder"], log=log_dir / "recorder.log"))
        procs.append(_cli("estimate", "--scenario", SCENARIO, "--estimator", "kalman", "--listen", eps["estimator"],
                          "--connect", eps["recorder"], log=log_dir / "estimator.log"))
        procs.append(_cli("control", "--scenario", SCENARIO, "--controller", controller, "--source", "estimate",
                          "--listen", eps["controller"], "--connect", eps["estimator"], "--connect", eps["recorder"],
                          log=log_dir / "controller.log"))
        plant = _cli("plant", "--map", str(mp), "--scenario", SCENARIO, "--clock", "lockstep", "--timeout", "120",
                     "--wait-for", "controller,estimator,recorder", "--start-timeout", "180",
                     "--listen", eps["plant"], "--connect", eps["estimator"], "--connect", eps["controller"],
                     "--connect", eps["recorder"], "--summary", str(log_dir / "plant.json"), log=log_dir / "plant.log")
        rc = plant.wait(3600)
        twin.wait(120)
        wall = time.perf_counter() - t0
    finally:
        for p in procs[::-1]:
            _end(p)
            time.sleep(0.5)
    if rc != 0:
        raise SystemExit(f"the adapter exited {rc}: {(log_dir / 'plant.log').read_text()[-2000:]}")
    s = json.loads((log_dir / "plant.json").read_text())
    d = json.loads((log_dir / "twin.json").read_text())
    info = inspect_recording(rrd)
    rec = info["buildings"]["cotwin/kolkata/b1"]
    plain = plain_run(controller, "kalman", record=str(log_dir / "plain.rrd"), sensor_noise=True)
    return {"controller": controller, "wall_s": wall, "day_s": s["elapsed_s"], "complete": s["complete"],
            "fallback_slots": len(s["fallback_slots"]), "device_errors": sum(s["device_errors"].values()),
            "kpis": d["kpis"], "kpis_recording": rec["kpis"], "plain": plain,
            "messages": {k.rsplit("/", 1)[-1]: v for k, v in info["messages"].items() if "/b1/" in k}}


KPI_ROWS = ("total_cost_rs", "cost_rs", "tdis_kh", "energy_kwh", "hvac_energy_kwh", "grid_import_kwh",
            "grid_export_kwh", "battery_throughput_kwh", "peak_import_kw")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--e2e", action="store_true", help="also the must-show run with the estimator, the MPC and "
                                                      "the recorder (minutes)")
    p.add_argument("--controller", default="mpc", help="controller of the --e2e run")
    p.add_argument("--skip-bacnet", action="store_true")
    args = p.parse_args(argv)
    log_dir = Path(tempfile.mkdtemp(prefix="bench_hil-"))
    print(f"bench_hil: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; logs in {log_dir}",
          file=sys.stderr)
    plain = plain_run()
    runs = {"modbus": device_run("modbus", log_dir)}
    if not args.skip_bacnet:
        runs["bacnet+modbus"] = device_run("bacnet", log_dir)
    print(f"\nlockstep day, rule controller, 7 zones ({SCENARIO}, loopback)")
    print(f"{'':<16}{'points':>7}{'read':>8}{'publish':>9}{'write':>8}{'overhead':>10}{'p95':>8}{'day':>8}"
          f"{'max KPI dev':>13}")
    print(f"{'plain Zenoh':<16}{'':>7}{'':>8}{'':>9}{'':>8}{'':>10}{'':>8}{plain['day_s']:>7.1f}s{'':>13}")
    out = {"plain_day_s": plain["day_s"]}
    for name, r in runs.items():
        dev = max(abs(r["kpis"][k] - plain["kpis"][k]) / max(abs(plain["kpis"][k]), 1e-9) for k in plain["kpis"]
                  if abs(plain["kpis"][k]) > 1e-6)
        r["max_kpi_rel_dev"] = dev
        print(f"{name:<16}{r['points']:>7}{r['read_ms_p50_ms']:>6.1f}ms{r['publish_ms_p50_ms']:>7.1f}ms"
              f"{r['write_ms_p50_ms']:>6.1f}ms{r['overhead_ms_p50_ms']:>8.1f}ms{r['overhead_ms_p95_ms']:>6.1f}ms"
              f"{r['day_s']:>7.1f}s{dev:>13.1e}")
        key = name.replace("+", "_")
        out.update({f"{key}_read_p50_ms": r["read_ms_p50_ms"], f"{key}_publish_p50_ms": r["publish_ms_p50_ms"],
                    f"{key}_write_p50_ms": r["write_ms_p50_ms"], f"{key}_overhead_p50_ms": r["overhead_ms_p50_ms"],
                    f"{key}_overhead_p95_ms": r["overhead_ms_p95_ms"], f"{key}_day_s": r["day_s"],
                    f"{key}_max_kpi_rel_dev": dev, f"{key}_complete": r["complete"],
                    f"{key}_device_errors": r["device_errors"]})
    print("(p50 over the day's slots; overhead = read + publish + write; aims: <= 50 ms/slot over BACnet, "
          "a lockstep day <= 30 s)")
    if args.e2e:
        e = e2e(log_dir, args.controller)
        print(f"\nmust-show: twin as BACnet + Modbus devices -> adapter -> estimator (kalman) -> {e['controller']} "
              f"-> recorder; {e['day_s']:.0f} s for the day ({e['wall_s']:.0f} s with start-up), "
              f"{e['fallback_slots']} fallback slots, {e['device_errors']} device errors")
        print(f"{'KPI':<26}{'through devices':>17}{'plain cotwin run':>18}{'recording':>12}")
        for k in KPI_ROWS:
            rec = e["kpis_recording"].get(k, float("nan"))
            print(f"{k:<26}{e['kpis'][k]:>17.3f}{e['plain']['kpis'][k]:>18.3f}{rec:>12.3f}")
        out.update({"e2e_controller": e["controller"], "e2e_day_s": e["day_s"],
                    "e2e_plain_day_s": e["plain"]["day_s"],
                    "e2e_fallback_slots": e["fallback_slots"], "e2e_device_errors": e["device_errors"],
                    **{f"e2e_{k}": e["kpis"][k] for k in KPI_ROWS},
                    **{f"e2e_plain_{k}": e["plain"]["kpis"][k] for k in KPI_ROWS},
                    "e2e_messages": e["messages"]})
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
