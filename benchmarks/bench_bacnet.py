"""BACnet/IP cost per slot on loopback: what the plant adapter spends talking to the building's devices.

The issue's aim is <= 50 ms per slot for poll + publish + write of 7 zones over BACnet on loopback. This
script measures the BACnet part (publish is the Zenoh side): per slot, the adapter reads the
measurements (7 zone temperatures and 12 other points: outdoor temperature, irradiance, PV, SOC, battery
and generator power, grid import/export, grid available, generator running, price, occupancy) and
writes the commands (7 airflows, battery power, generator power) at priority 8, with the real
``BACnetTransport`` against a real ``BACnetServer`` running **in another process** (as the twin does),
which moves its measurements every 20 ms so that COV notifications flow.

Configurations, all in the same run:
- ``rpm_wpm``: one ReadPropertyMultiple and one WritePropertyMultiple per device (``write_many``);
- ``rpm_gather``: ReadPropertyMultiple, then one WriteProperty per command, concurrent (``asyncio.gather``);
- ``rpm_seq``: the same, the writes one after another (what a naive adapter loop does);
- ``rpm_wpm_3dev``: as ``rpm_wpm``, the points split over three devices (zones, battery, generator and
  meters), the devices concurrently;
- ``readproperty``: the device serves neither multiple service: one ReadProperty / WriteProperty per point;
- ``cov_wpm``: the 7 zone temperatures by COV (served from notifications), the rest as ``rpm_wpm``.

Wall times on a shared 2-core machine measure the machine's load as much as the code: the table also
gives the CPU each side spends per slot (client: this process; device: the server process, including its
own loop that moves the measurements every 20 ms), and the load average during the run.

Prints a table and, as its last line, one JSON object whose keys say their units.

    python benchmarks/bench_bacnet.py [--slots 300] [--json]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import os
import platform
import statistics
import sys
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bridge.devices.bacnet import BACnetServer, BACnetTransport  # noqa: E402
from bridge.devices.base import DevicePoint  # noqa: E402

N_ZONES = 7
OTHER_INPUTS = ["outdoor_temperature", "ghi", "pv_power", "battery_soc", "battery_power_meas", "dg_power_meas",
                "grid_import", "grid_export", "price", "occupancy", "grid_available", "dg_running"]
BINARY_INPUTS = {"grid_available", "dg_running"}
COMMANDS = [f"zone{i + 1}_airflow" for i in range(N_ZONES)] + ["battery_power", "dg_power"]


def site(hosts: list[str], port: int) -> tuple[list[DevicePoint], list[DevicePoint], dict[str, str]]:
    """The measurement points, the command points and the analog units; over 1 or 3 devices."""
    def dev(kind: str) -> tuple[str, int]:
        if len(hosts) == 1:
            return f"{hosts[0]}:{port}", 1001
        k = {"zone": 0, "battery": 1, "other": 2}[kind]
        return f"{hosts[k]}:{port}", 1001 + k

    meas, cmds, units = [], [], {}
    for i in range(N_ZONES):
        a, d = dev("zone")
        meas.append(DevicePoint(f"zone{i + 1}_temperature", address=a, device_instance=d,
                                object_type="analog-input", object_instance=i + 1))
        units[meas[-1].name] = "degrees-celsius"
    for j, name in enumerate(OTHER_INPUTS):
        a, d = dev("battery" if name.startswith("battery") else "other")
        binary = name in BINARY_INPUTS
        meas.append(DevicePoint(name, address=a, device_instance=d,
                                object_type="binary-input" if binary else "analog-input", object_instance=100 + j))
        if not binary:
            units[name] = "kilowatts"
    for k, name in enumerate(COMMANDS):
        a, d = dev("zone" if "airflow" in name else "battery" if name.startswith("battery") else "other")
        cmds.append(DevicePoint(name, writable=True, priority=8, address=a, device_instance=d,
                                object_type="analog-output", object_instance=200 + k))
        units[name] = "kilograms-per-second" if "airflow" in name else "kilowatts"
    return meas, cmds, units


def serve(hosts: list[str], port: int, rpm: bool, conn) -> None:
    """The device process: serve the site, move the measurements every 20 ms; answer ``mark`` with its CPU
    time so far, stop on ``stop``."""
    meas, cmds, units = site(hosts, port)

    async def main():
        server = BACnetServer(meas + cmds, units=units, rpm=rpm, wpm=rpm)
        await server.start()
        conn.send("ready")
        loop = asyncio.get_running_loop()
        stop = loop.create_future()

        def on_message():
            msg = conn.recv()
            if msg == "mark":
                conn.send(time.process_time())
            elif not stop.done():
                stop.set_result(None)

        loop.add_reader(conn.fileno(), on_message)
        k = 0
        try:
            while not stop.done():
                k += 1
                for i in range(N_ZONES):
                    server.set_value(f"zone{i + 1}_temperature", 24.0 + 0.01 * ((k + i) % 50))
                server.set_value("pv_power", 10.0 + 0.1 * (k % 20))
                await asyncio.sleep(0.02)
        finally:
            loop.remove_reader(conn.fileno())
            await server.stop()

    asyncio.run(main())


def pct(xs: list[float], q: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q * (len(xs) - 1))))]


async def measure(meas, cmds, slots: int, warmup: int, writes: str, cov: bool, conn) -> dict:
    """Time ``slots`` slots (after ``warmup``): read every measurement, then write every command."""
    reads, write_ms, totals = [], [], []
    if cov:
        meas = [replace(p, cov=True) if p.name.startswith("zone") and p.name.endswith("_temperature") else p
                for p in meas]
    errors = 0
    async with BACnetTransport(cov_lifetime_s=60.0) as tr:
        if cov:  # let the subscriptions settle before timing
            await tr.read(meas, 1.0)
            t_end = time.monotonic() + 3.0
            while not all(tr.subscribed(p.name) for p in meas if p.cov) and time.monotonic() < t_end:
                await asyncio.sleep(0.01)
        for s in range(warmup + slots):
            if s == warmup:
                conn.send("mark")
                server_cpu0, cpu0, counters0 = conn.recv(), time.process_time(), dict(tr.counters)
            t0 = time.perf_counter()
            got = await tr.read(meas, 1.0)
            t1 = time.perf_counter()
            values = [0.1 + 0.001 * ((s + i) % 100) for i in range(len(cmds))]
            if writes == "wpm":
                res = await tr.write_many(list(zip(cmds, values, strict=True)), 1.0)
                errors += sum(r is not None for r in res.values())
            elif writes == "gather":
                res = await asyncio.gather(*(tr.write(p, v, 1.0) for p, v in zip(cmds, values, strict=True)),
                                           return_exceptions=True)
                errors += sum(isinstance(r, BaseException) for r in res)
            else:
                for p, v in zip(cmds, values, strict=True):
                    try:
                        await tr.write(p, v, 1.0)
                    except Exception:
                        errors += 1
            t2 = time.perf_counter()
            errors += sum(not isinstance(v, float) for v in got.values())
            if s >= warmup:
                reads.append((t1 - t0) * 1e3)
                write_ms.append((t2 - t1) * 1e3)
                totals.append((t2 - t0) * 1e3)
        cpu = time.process_time() - cpu0
        conn.send("mark")
        server_cpu = conn.recv() - server_cpu0
        requests = sum(tr.counters.get(k, 0) - counters0.get(k, 0) for k in ("rpm", "rp", "wpm", "write"))
        notifications = tr.counters.get("cov_notifications", 0) - counters0.get("cov_notifications", 0)
    return {
        "read_p50_ms": statistics.median(reads), "read_p95_ms": pct(reads, 0.95),
        "write_p50_ms": statistics.median(write_ms), "write_p95_ms": pct(write_ms, 0.95),
        "slot_p50_ms": statistics.median(totals), "slot_p95_ms": pct(totals, 0.95),
        "slot_max_ms": max(totals),
        "client_cpu_per_slot_ms": cpu / slots * 1e3, "device_cpu_per_slot_ms": server_cpu / slots * 1e3,
        "requests_per_slot": requests / slots, "cov_notifications_per_slot": notifications / slots,
        "errors": errors,
    }


CONFIGS = {  # name: (hosts, multiple services served, writes, cov temperatures)
    "rpm_wpm": (["127.0.0.61"], True, "wpm", False),
    "rpm_gather": (["127.0.0.61"], True, "gather", False),
    "rpm_seq": (["127.0.0.61"], True, "seq", False),
    "rpm_wpm_3dev": (["127.0.0.62", "127.0.0.63", "127.0.0.64"], True, "wpm", False),
    "readproperty": (["127.0.0.65"], False, "wpm", False),
    "cov_wpm": (["127.0.0.66"], True, "wpm", True),
}


def run_config(name: str, port: int, slots: int, warmup: int) -> dict:
    hosts, rpm, writes, cov = CONFIGS[name]
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=serve, args=(hosts, port, rpm, child), daemon=True)
    proc.start()
    try:
        if not parent.poll(30):
            raise SystemExit(f"bench_bacnet: the device process for {name} did not start")
        parent.recv()
        meas, cmds, _ = site(hosts, port)
        return asyncio.run(measure(meas, cmds, slots, warmup, writes, cov, parent))
    finally:
        parent.send("stop")
        proc.join(10)
        if proc.is_alive():
            proc.terminate()


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--slots", type=int, default=300, help="timed slots per configuration")
    ap.add_argument("--warmup", type=int, default=20, help="untimed slots first")
    ap.add_argument("--port", type=int, default=47960, help="UDP port of the devices")
    ap.add_argument("--configs", nargs="+", choices=list(CONFIGS), default=list(CONFIGS))
    ap.add_argument("--json", action="store_true", help="print the JSON line only")
    args = ap.parse_args(argv)
    if args.slots < 1:
        ap.error(f"--slots must be >= 1, got {args.slots}")
    results = {}
    load0 = os.getloadavg()[0]
    for name in args.configs:
        if not args.json:
            print(f"  {name}: {args.slots} slots ...", file=sys.stderr, flush=True)
        results[name] = run_config(name, args.port, args.slots, args.warmup)
    load1 = os.getloadavg()[0]
    meas, cmds, _ = site(["127.0.0.1"], args.port)
    if not args.json:
        print(f"BACnet/IP on loopback, device in another process: read {len(meas)} points, write {len(cmds)} "
              f"per slot, {args.slots} slots (aim: poll + publish + write <= 50 ms); "
              f"load average {load0:.1f} -> {load1:.1f} on {os.cpu_count()} CPUs")
        cols = {"read_p50_ms": "read p50", "read_p95_ms": "read p95", "write_p50_ms": "write p50",
                "write_p95_ms": "write p95", "slot_p50_ms": "slot p50", "slot_p95_ms": "slot p95",
                "client_cpu_per_slot_ms": "client CPU", "device_cpu_per_slot_ms": "device CPU",
                "requests_per_slot": "requests", "errors": "errors"}
        print(f"{'config':14s}" + "".join(f"{c:>12s}" for c in cols.values()) + "   [ms per slot; requests per slot]")
        for name, r in results.items():
            print(f"{name:14s}" + "".join(f"{r[c]:12.2f}" if isinstance(r[c], float) else f"{r[c]:12d}"
                                          for c in cols))
    out = {
        "bench": "bacnet", "read_points": len(meas), "write_points": len(cmds), "slots": args.slots,
        "aim_slot_ms": 50.0, "cpus": os.cpu_count(), "python": platform.python_version(),
        "load_average_start": round(load0, 2), "load_average_end": round(load1, 2),
        **{f"{name}_{k}": (round(v, 3) if isinstance(v, float) else v) for name, r in results.items()
           for k, v in r.items()},
    }
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
