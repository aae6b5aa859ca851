"""``cotwin twin --serve MAP``: the twin as a building's field devices (BACnet/IP, Modbus TCP).

The twin keeps simulating, but instead of Zenoh it speaks its point map's protocols: each slot it sets
every read point of the map to what its measurement of that slot says (the same sensor model as
``cotwin twin``; the meters are the means of the slot just ended), and it takes as its command what the
clients have written to the command points. So any BMS tool, a vendor's supervisor, or ``cotwin plant``
can be tested against it.

A command point that no client holds (never written, or relinquished: a BACnet priority array with every
slot null) is run by the twin's local control -- the twin's own fallback (a thermostat on the measured
temperatures, battery held, generator off unless islanded) -- for that actuator alone.

Clocks:

- **lockstep** (twin only: a real building runs in real time): the handshake points pace the two sides.
  After setting a slot's values, the twin sets ``sync.twin_slot`` to the slot index (last, so that a
  client that sees it reads the slot's values); it steps when a client has written the same index to
  ``sync.command_slot`` (after its commands), or after ``timeout_s`` (counted: ``handshake_timeouts``), with
  whatever the command points then hold (the first slot waits up to ``start_timeout_s`` for a client to
  come). After the last slot it posts the closing values (slot index =
  the number of slots) and waits for their acknowledgement the same way, then stops serving.
- **realtime**: slot k lasts ``slot_s / speed`` seconds; the twin steps at the end of it with whatever the
  command points hold.

The twin as a device opens no Zenoh session: the plant adapter is the plant on the Zenoh keys. Its summary
(KPIs of its own trajectory, counters) is what ``cotwin twin`` writes.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from twin.interface import Setpoints

from .convert import observation_from
from .devices.base import DeviceServer
from .messages import jsonable
from .plant_adapter import make_servers, measurement_values
from .pointmap import PointMap
from .session import NodeBase
from .twin_node import TwinOptions, _Twin

__all__ = ["DeviceTwin", "run_twin_device"]

log = logging.getLogger("cotwin.twin.device")


class DeviceTwin:
    """The twin behind a point map's device servers.

    Fault injection (tests, and a site engineer's dry run of an adapter): ``frozen`` holds signals the
    device stops updating (a sensor that sticks); ``on_slot(index, self)`` (a coroutine function) runs
    before each slot's values are posted (it may stop and start a server: a device restart).
    """

    def __init__(self, opts: TwinOptions, pm: PointMap, *, site: str = "kolkata", building: str = "b1",
                 servers: dict[str, DeviceServer] | None = None, on_slot: Callable | None = None):
        self.opts, self.pm = opts, pm
        self.node = NodeBase("twin", site, building)  # never entered: the header's ids and the counters
        self.twin = _Twin(opts, self.node)
        pm.check_zones(self.twin.scenario.zone_names, f"scenario {self.twin.scenario.name!r}")
        if opts.clock == "lockstep" and not pm.lockstep_capable:
            raise ValueError(f"point map {pm.source}: the twin's lockstep clock needs sync.twin_slot and "
                             "sync.command_slot; use --clock realtime")
        self.servers = servers if servers is not None else make_servers(pm)
        self.frozen: set[str] = set()
        self.on_slot = on_slot
        self.handshake_timeouts = 0
        self.local_control: dict[str, int] = {}
        """Slots each command signal ran on the twin's local control (no client held the point)."""
        self.handshake_ms: list[float] = []
        self.serving = threading.Event()
        """Set once every server listens."""

    # -- points in cotwin's units
    def set_point(self, signal: str, value: float) -> None:
        p = self.pm.points[signal]
        self.servers[p.protocol].set_value(signal, p.to_device(value))

    def commanded(self, signal: str) -> float | None:
        p = self.pm.points[signal]
        v = self.servers[p.protocol].commanded(signal)
        return None if v is None else p.to_cotwin(v)

    def post(self, meas, index: int) -> None:
        """Set the read points to a measurement's values (the frozen ones stay), then the slot point."""
        for signal, v in measurement_values(meas, self.pm).items():
            if signal not in self.frozen:
                self.set_point(signal, v)
        if "sync.twin_slot" in self.pm.points:
            self.set_point("sync.twin_slot", float(index))

    async def wait_ack(self, index: int, until: float, stop=None) -> bool:
        """Lockstep: wait until a client wrote ``index`` to the command-slot point (True), ``until``, or
        ``stop``."""
        t0 = time.perf_counter()
        while time.perf_counter() < until and not (stop is not None and stop.is_set()):
            v = self.commanded("sync.command_slot")
            if v is not None and round(v) >= index:
                self.handshake_ms.append((time.perf_counter() - t0) * 1e3)
                return True
            await asyncio.sleep(0.0005)
        self.handshake_timeouts += 1
        log.warning("twin device: slot %d: no handshake in time; stepping with the points as they are", index)
        return False

    def setpoints(self, meas) -> tuple[Setpoints, bool]:
        """The commanded setpoints; an actuator no client holds takes the local fallback's value. True if
        any did."""
        t = self.twin
        safe = t.fallback_ctrl.safe_setpoints(observation_from(meas, t.filler))
        local = False

        def take(signal: str, default: float) -> float:
            nonlocal local
            v = self.commanded(signal)
            if v is None or not math.isfinite(v):
                self.local_control[signal] = self.local_control.get(signal, 0) + 1
                local = True
                return float(default)
            return v

        flow = np.array([take(f"command.flow_kg_s.{z}", safe.flow_kg_s[i]) for i, z in enumerate(self.pm.zones)])
        sp = Setpoints(flow, take("command.battery_kw", safe.battery_kw), take("command.dg_kw", safe.dg_kw))
        return sp, local

    async def run(self, stop=None) -> dict:
        """Serve and simulate to the end of the days (or until ``stop`` is set); returns the summary."""
        t, opts = self.twin, self.opts
        sim = t.sim
        for s in self.servers.values():
            await s.start()
        if "sync.twin_slot" in self.pm.points:
            self.set_point("sync.twin_slot", -1.0)
        self.serving.set()
        period = sim.params.slot_s / opts.speed if opts.clock == "realtime" else None
        t_start = time.perf_counter()
        t.t_start_epoch = time.time()
        try:
            while not sim.done and not (stop and stop.is_set()):
                index = sim.index
                t.index = index
                t0 = time.perf_counter()
                if self.on_slot is not None:
                    await self.on_slot(index, self)
                meas = t.measurement(index, sim.observe(), t.fallback)
                t.meas = meas
                self.post(meas, index)
                if period is None:  # the first slot waits for a client to come (up to start_timeout_s)
                    wait = opts.start_timeout_s if index == 0 else opts.timeout_s
                    await self.wait_ack(index, time.perf_counter() + wait, stop)
                else:
                    await asyncio.sleep(max(t_start + (index + 1) * period - time.perf_counter(), 0.0))
                sp, local = self.setpoints(meas)
                t.fallback = local
                if local:
                    t.fallback_slots.append(index)
                sim.step(sp, {"fallback": float(local), "command_latency_ms": math.nan})
                t.loop_ms.append((time.perf_counter() - t0) * 1e3)
            elapsed = time.perf_counter() - t_start
            if sim.done:  # the closing values, acknowledged by the client
                if self.on_slot is not None:
                    await self.on_slot(sim.index, self)
                self.post(t.measurement(sim.index, None, t.fallback), sim.index)
                if period is None:
                    await self.wait_ack(sim.index, time.perf_counter() + opts.timeout_s, stop)
            self.final_commands = {s: self.commanded(s) for s in
                                   [p.signal for p in self.pm.writes() if not p.signal.startswith("sync.")]}
        finally:
            for s in self.servers.values():
                await s.stop()
        summary = t.summary(elapsed)
        summary.update(handshake_timeouts=self.handshake_timeouts, local_control=dict(self.local_control),
                       final_commands=self.final_commands, point_map=self.pm.source,
                       handshake_ms={"p50": float(np.percentile(self.handshake_ms, 50)) if self.handshake_ms else None})
        return summary


def run_twin_device(opts: TwinOptions, pm: PointMap, *, site: str, building: str = "b1") -> dict:
    """``cotwin twin --serve MAP``: run the twin as its map's devices until the end (or SIGINT/SIGTERM)."""
    import signal

    dev = DeviceTwin(opts, pm, site=site, building=building)
    stop = threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    log.info("twin device: serving %d point(s) of %s (%s), clock %s", len(pm.points), pm.source,
             ", ".join(pm.protocols()), opts.clock)
    summary = asyncio.run(dev.run(stop))
    if opts.summary:
        Path(opts.summary).parent.mkdir(parents=True, exist_ok=True)
        Path(opts.summary).write_text(json.dumps(jsonable(summary)))
    if opts.trajectory:
        summary["trajectory"] = opts.trajectory
    return summary
