"""``cotwin plant``: a real building's field devices in the twin's place on the Zenoh keys.

The adapter reads a building's points (BACnet/IP, Modbus TCP: :mod:`bridge.devices`) through its point map
(:mod:`bridge.pointmap`) and plays the plant of ``docs/protocol.md``: each slot k it publishes, in the
twin's order, the forecast (the scenario's weather and prices through cotwin's :class:`~twin.forecast.Forecaster`,
as the twin does) and the measurement (the points' readings, the meters of the slot just ended, the
scenario's prices and comfort band), then its diagnostics; it waits for the command of slot k as the
twin does (:class:`bridge.twin_node.CommandSlot`) and writes it to the devices (BACnet at the map's
priority). It holds the plant's liveliness token (``alive/twin``), answers config queries without the
building's parameters (a real building has none to give), and publishes no ``truth``.

Clocks:

- **realtime** (a building): slot k starts at ``k * slot_s / speed`` seconds after the start; the meters of
  a slot are the means of the polls made during it (each meter every ``poll_s`` of its point, else of
  the options; simulated seconds);
- **lockstep** (the twin as a device, :mod:`bridge.twin_device`): the handshake points ``sync.twin_slot``
  (the device says which slot its values are of) and ``sync.command_slot`` (the adapter says it has
  written that slot's commands) pace both sides; the meters are the device's own slot means. Every point
  is polled then (a COV notification of the slot's value could arrive after the handshake).

No valid command in time (or the controller's token gone): the map's ``adapter.fallback`` -- ``thermostat``
(the twin's own fallback, :meth:`controllers.base.Controller.safe_setpoints`, on the measured temperatures,
written to the devices) or ``relinquish`` (every command point given back to the devices' own control) --
and the next measurement says ``fallback: true``. On exit every command point is relinquished.

A point that fails (timeout, refusal, lost link) is counted by signal and reason (``device_errors``); a
reading outside its range is refused (``out_of_range``); a reading unchanged over ``stale_after`` slots is
stale (``stale``, the reading is dropped until it changes); a command write that fails is counted
(``write_failures``), a command outside its point's range clipped (``clipped``). Missing zone temperatures,
SOC and meters go out as null (the estimator predicts through them); the readings a measurement cannot
leave null (outdoor temperature, generator power, the applied airflows) hold their last value, counted
(``held_readings``).
"""

from __future__ import annotations

import asyncio
import collections
import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np

from controllers.rule import RuleBasedController
from twin.forecast import Forecaster
from twin.grid import energy_cost_rs
from twin.interface import Setpoints
from twin.scenario import Scenario, load_scenario
from twin.sim import run_dates
from twin.world import World

from .convert import ReadingFiller, forecast_to_msg, observation_from, setpoints_from
from .devices.base import DeviceServer, PointError, Transport
from .messages import LastSlot, Measurement, encode, header_for
from .pointmap import MapPoint, PointMap
from .session import NodeBase
from .twin_node import CommandSlot, _drain, config_message, serve_config, take_commands

__all__ = ["AdapterOptions", "PointIO", "run_plant", "make_transports", "make_servers", "measurement_values",
           "MEASUREMENT_METERS"]

log = logging.getLogger("cotwin.plant")

#: meter signals (``meter.<LastSlot field>``) besides the per-zone airflow
MEASUREMENT_METERS = ("pv_available_kw", "battery_kw", "dg_kw", "grid_import_kw", "grid_export_kw", "hvac_kw",
                      "non_hvac_kw", "outdoor_temperature_c", "dg_fuel_l")


# ---------------------------------------------------------------------------------------------
def make_transports(pm: PointMap) -> dict[str, Transport]:
    """One client per protocol of the map."""
    out: dict[str, Transport] = {}
    for proto in pm.protocols():
        addrs = sorted({d.address for d in pm.devices.values() if d.protocol == proto})
        if proto == "modbus":
            from .devices.modbus import ModbusTransport

            out[proto] = ModbusTransport(addrs)
        else:
            out[proto] = _bacnet("BACnetTransport")(pm.bacnet_local)
    return out


def make_servers(pm: PointMap) -> dict[str, DeviceServer]:
    """One server per protocol of the map, serving every point (the twin as a device)."""
    out: dict[str, DeviceServer] = {}
    for proto in pm.protocols():
        pts = [p.point for p in pm.points.values() if p.protocol == proto]
        if proto == "modbus":
            from .devices.modbus import ModbusServer

            out[proto] = ModbusServer(pts)
        else:
            from .pointmap import BACNET_UNITS

            analog = [p for p in pm.points.values() if p.protocol == proto and "analog" in p.point.object_type]
            out[proto] = _bacnet("BACnetServer")(pts, units={p.signal: BACNET_UNITS[p.units] for p in analog})
    return out


def _bacnet(name: str):
    try:
        from .devices import bacnet
    except ModuleNotFoundError as e:
        raise ValueError(f"the point map has BACnet devices, but BACnet support is not available here ({e})") from None
    return getattr(bacnet, name)


def measurement_values(meas: Measurement, pm: PointMap) -> dict[str, float]:
    """The value (cotwin's units) of every read signal of the map in a measurement: what a device shows when
    it is the plant of that measurement (the twin as a device). A reading that is null, and the meters at the
    first slot (none yet), are left out."""
    out: dict[str, float] = {}
    for i, z in enumerate(pm.zones):
        if meas.zone_temperature_c[i] is not None:
            out[f"zone_temperature_c.{z}"] = float(meas.zone_temperature_c[i])
        if meas.zone_humidity_kg_kg is not None:
            out[f"zone_humidity_kg_kg.{z}"] = float(meas.zone_humidity_kg_kg[i])
    out["outdoor_temperature_c"] = float(meas.outdoor_temperature_c)
    if meas.outdoor_humidity_kg_kg is not None:
        out["outdoor_humidity_kg_kg"] = float(meas.outdoor_humidity_kg_kg)
    if meas.soc is not None:
        out["soc"] = float(meas.soc)
    out["dg_power_kw"] = float(meas.dg_power_kw)
    out["grid_available"] = float(meas.grid_available)
    last = meas.last_slot
    if last is not None:
        for i, z in enumerate(pm.zones):
            out[f"meter.flow_kg_s.{z}"] = float(last.flow_kg_s[i])
        for name in MEASUREMENT_METERS:
            v = getattr(last, name)
            if v is not None:
                out[f"meter.{name}"] = float(v)
    return {k: v for k, v in out.items() if k in pm.points}


# ---------------------------------------------------------------------------------------------
class PointIO:
    """A map's points through its transports: reads converted to cotwin's units and checked, commands
    converted, clipped and written, every failure counted by signal."""

    def __init__(self, pm: PointMap, transports: dict[str, Transport]):
        self.pm = pm
        self.transports = transports
        self.device_errors: collections.Counter = collections.Counter()
        """Failed reads and writes by reason (timeout, refused, unknown, decode, disconnected)."""
        self.errors_by_signal: collections.Counter = collections.Counter()
        self.out_of_range: collections.Counter = collections.Counter()
        self.stale: collections.Counter = collections.Counter()
        """Slots a signal was stale, by signal."""
        self.write_failures: collections.Counter = collections.Counter()
        self.clipped: collections.Counter = collections.Counter()
        self.relinquished = 0
        self.unit_checks: dict[str, str] = {}
        self.last_error: str = ""
        self._prev: dict[str, float] = {}
        self._same: collections.Counter = collections.Counter()
        self.stale_now: set[str] = set()

    async def open(self) -> None:
        for t in self.transports.values():
            await t.open()
        self.unit_checks = await self.check_units()

    async def check_units(self) -> dict[str, str]:
        """BACnet: each analog object's own engineering units against the map's (a site's commissioning error
        -- a BMS in degF where the map says degC -- is refused before any slot, naming the point and both
        units). A device that cannot say (no answer, ``no-units``) is let through, and logged. Returns what
        each checked point said."""
        from .pointmap import BACNET_UNITS

        t = self.transports.get("bacnet")
        pts = [p for p in self.pm.points.values() if p.protocol == "bacnet" and "analog" in p.point.object_type]
        if t is None or not pts or not hasattr(t, "read_units"):
            return {}
        got = await t.read_units([p.point for p in pts], self.pm.timeout_s)
        said, wrong = {}, []
        for p in pts:
            v = got[p.signal]
            if isinstance(v, PointError) or v == "no-units":
                log.warning("plant: %s: the device does not say its units (%s); trusting the map's %s", p.signal,
                            v, p.units)
                continue
            said[p.signal] = v
            if v != BACNET_UNITS[p.units]:
                wrong.append(f"{p.signal} is in {v} on the device, the map says {p.units} ({BACNET_UNITS[p.units]})")
        if wrong:
            raise ValueError(f"point map {self.pm.source}: units differ from the devices': " + "; ".join(wrong))
        return said

    async def close(self) -> None:
        for t in self.transports.values():
            try:
                await t.close()
            except Exception as e:  # noqa: BLE001 - on the way out
                log.warning("plant: closing a transport: %s", e)

    def _fail(self, e: PointError, write: bool = False) -> None:
        self.device_errors[e.reason] += 1
        (self.write_failures if write else self.errors_by_signal)[e.point] += 1
        self.last_error = str(e)
        n = sum(self.device_errors.values())
        if n <= 5 or n & (n - 1) == 0:
            log.warning("plant: %s (%d device errors so far)", e, n)

    async def read_raw(self, points: list[MapPoint], timeout_s: float | None = None, count: bool = True
                       ) -> dict[str, float | None]:
        """Read ``points`` (all protocols at once); cotwin-unit values, None for a failed or out-of-range one
        (counted unless ``count`` is False: waiting for a device to come up before the first slot)."""
        timeout = timeout_s or self.pm.timeout_s
        by = collections.defaultdict(list)
        for p in points:
            by[p.protocol].append(p)
        results = await asyncio.gather(*(self.transports[proto].read([p.point for p in ps], timeout)
                                         for proto, ps in by.items()))
        got: dict[str, float | PointError] = {}
        for r in results:
            got.update(r)
        out: dict[str, float | None] = {}
        for p in points:
            v = got.get(p.signal, PointError(p.signal, "unknown", "the transport returned nothing for it"))
            if isinstance(v, PointError):
                if count:
                    self._fail(v)
                out[p.signal] = None
                continue
            x = p.to_cotwin(v)
            if not p.in_range(x):
                self.out_of_range[p.signal] += 1
                self.last_error = f"point {p.signal!r}: {x!r} outside its range {list(p.range)}"
                if self.out_of_range[p.signal] <= 3:
                    log.warning("plant: %s", self.last_error)
                out[p.signal] = None
                continue
            out[p.signal] = x
        return out

    async def read_slot(self) -> dict[str, float | None]:
        """One slot's reading of every read point (no handshake point), with the stale check: a reading
        unchanged over its point's ``stale_after`` slots is dropped (None) until it changes."""
        pts = [p for p in self.pm.reads() if not p.signal.startswith("sync.")]
        vals = await self.read_raw(pts)
        for p in pts:
            v = vals[p.signal]
            if v is None or p.stale_after <= 0:
                continue
            if self._prev.get(p.signal) == v:
                self._same[p.signal] += 1
            else:
                self._same[p.signal] = 0
            self._prev[p.signal] = v
            if self._same[p.signal] >= p.stale_after:
                if p.signal not in self.stale_now:
                    log.warning("plant: %s is stale (unchanged at %g over %d slots)", p.signal, v, self._same[p.signal])
                self.stale_now.add(p.signal)
                self.stale[p.signal] += 1
                vals[p.signal] = None
            elif p.signal in self.stale_now:
                log.info("plant: %s updates again", p.signal)
                self.stale_now.discard(p.signal)
        return vals

    def _device_value(self, signal: str, value: float) -> tuple[MapPoint, float]:
        """A command signal's point and device value (cotwin's units clipped to its range, counted)."""
        p = self.pm.points[signal]
        v = float(value)
        if not p.in_range(v):
            self.clipped[signal] += 1
            v = p.clip(v) if math.isfinite(v) else p.range[0]
        return p, p.to_device(v)

    async def write(self, signal: str, value: float) -> bool:
        """Write a command signal (cotwin's units, clipped to its range); False if it failed (counted)."""
        p, v = self._device_value(signal, value)
        try:
            await self.transports[p.protocol].write(p.point, v, self.pm.timeout_s)
            return True
        except PointError as e:
            self._fail(e, write=True)
            return False

    async def write_setpoints(self, sp: Setpoints) -> int:
        """A slot's setpoints to the command points, one batch per protocol (BACnet: one
        WritePropertyMultiple per device); returns how many writes failed (each counted)."""
        values = {f"command.flow_kg_s.{z}": float(sp.flow_kg_s[i]) for i, z in enumerate(self.pm.zones)}
        values.update({"command.battery_kw": float(sp.battery_kw), "command.dg_kw": float(sp.dg_kw)})
        batches: dict[str, list] = {}
        for signal, value in values.items():
            p, v = self._device_value(signal, value)
            batches.setdefault(p.protocol, []).append((p.point, v))
        done = await asyncio.gather(*(self.transports[proto].write_many(cmds, self.pm.timeout_s)
                                      for proto, cmds in batches.items()))
        failed = [e for outcome in done for e in outcome.values() if e is not None]
        for e in failed:
            self._fail(e, write=True)
        return len(failed)

    async def relinquish_all(self) -> int:
        """Give every command point back to its device (BACnet: null at the priority; Modbus: the map's
        ``relinquish_value`` if it has one); returns how many failed."""
        async def one(p: MapPoint) -> bool:
            try:
                await self.transports[p.protocol].relinquish(p.point, self.pm.timeout_s)
                if p.relinquish_value is not None:
                    await self.transports[p.protocol].write(p.point, p.relinquish_value, self.pm.timeout_s)
                return True
            except PointError as e:
                self._fail(e, write=True)
                return False

        ok = await asyncio.gather(*(one(p) for p in self.pm.writes() if not p.signal.startswith("sync.")))
        self.relinquished += 1
        return sum(not x for x in ok)

    def counters(self) -> dict:
        return {"device_errors": dict(self.device_errors), "read_errors": dict(self.errors_by_signal),
                "out_of_range": dict(self.out_of_range), "stale": dict(self.stale), "stale_now": sorted(self.stale_now),
                "write_failures": dict(self.write_failures), "clipped": dict(self.clipped),
                "relinquished": self.relinquished, "units_checked": len(self.unit_checks),
                "last_device_error": self.last_error}


# ---------------------------------------------------------------------------------------------
@dataclass
class AdapterOptions:
    scenario: str | Scenario = "kolkata-summer"
    """The site's scenario: weather, prices, comfort band, dates (the building's parameters are not used)."""
    days: int = 1
    clock: str = "realtime"
    speed: float = 1.0
    """Realtime clock: simulated seconds per wall second."""
    timeout_s: float = 10.0
    """Longest wait for a slot's command. [s]"""
    absent_wait_s: float = 0.2
    horizon: int | None = None
    forecast_error: str | None = None
    fallback: str | None = None
    """thermostat or relinquish (None: the map's)."""
    poll_s: float = 60.0
    """Realtime clock: how often the meters are polled within a slot (simulated seconds). [s]"""
    sync_timeout_s: float = 30.0
    """Lockstep: longest wait for the device's next slot. [s]"""
    wait_for: list[str] = field(default_factory=list)
    start_timeout_s: float = 60.0
    summary: str | None = None
    linger_s: float = 0.3
    seed: int = 0

    def __post_init__(self) -> None:
        if self.clock not in ("lockstep", "realtime"):
            raise ValueError(f"clock must be lockstep or realtime, got {self.clock!r}")
        if self.fallback is not None and self.fallback not in ("thermostat", "relinquish"):
            raise ValueError(f"fallback must be thermostat or relinquish, got {self.fallback!r}")
        for name in ("speed", "timeout_s", "poll_s", "sync_timeout_s"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise ValueError(f"{name} must be > 0, got {v!r}")


class _Plant(CommandSlot):
    """The adapter's state for one building."""

    def __init__(self, opts: AdapterOptions, node: NodeBase, pm: PointMap, io: PointIO):
        self.opts, self.node, self.pm, self.io = opts, node, pm, io
        sc = opts.scenario if isinstance(opts.scenario, Scenario) else load_scenario(opts.scenario)
        pm.check_zones(sc.zone_names, f"scenario {sc.name!r}")
        self.scenario = sc
        self.dates = run_dates(sc, opts.days)
        self.world = World(sc)
        self.forecaster = Forecaster(self.world, error=opts.forecast_error, seed=None)
        self.spd = sc.params.slots_per_day
        self.slot_s = sc.params.slot_s
        self.total = len(self.dates) * self.spd
        self.horizon = opts.horizon or self.spd
        self.fallback_mode = opts.fallback or pm.fallback
        self.fallback_ctrl = RuleBasedController()
        self.fallback_ctrl.reset(sc, opts.seed)
        self.filler = ReadingFiller(sc.n_zones, sc.comfort.setpoint_c, sc.initial.soc)
        node.n_zones, node.slots = sc.n_zones, self.total
        self.held: dict[str, float] = {}
        self.held_count: collections.Counter = collections.Counter()
        self.fallback = False
        self.fallback_slots: list[int] = []
        self.stale_commands = 0
        self.first: int | None = None
        self.last_sp: Setpoints | None = None
        self.means: dict[str, list[float]] = collections.defaultdict(list)
        self.timing: dict[str, list[float]] = collections.defaultdict(list)
        self.published = {"measurement": 0, "forecast": 0}
        self.pending_diagnostics: dict | None = None
        self.lost_slots = 0
        self.sync_timeouts = 0
        self.cmd = None
        self.closed_out = False

    # -- the slot's context from the scenario (prices, comfort band, grid) and its header
    def header(self, index: int) -> dict:
        if index < self.total:
            date, k = self.dates[index // self.spd], index % self.spd
        else:
            import datetime as dt

            date, k = self.dates[-1] + dt.timedelta(days=1), 0
        return header_for(self.node.site, self.node.building, date, k, index, self.slot_s, self.dates[0])

    def context(self, index: int) -> dict:
        i = min(index, self.total - 1)  # the closing measurement repeats the last slot's prices and band
        day = self.world.day(self.dates[i // self.spd])
        k = i % self.spd
        return dict(price=float(day.price_rs_per_kwh[k]), sell=float(day.sell_price_rs_per_kwh[k]),
                    grid=bool(day.grid_available[k]), lo=float(day.comfort_lower_c[k]),
                    hi=float(day.comfort_upper_c[k]), occupied=bool(day.occupied[k]),
                    outdoor=float(day.outdoor_c[k * self.scenario.params.substeps]))

    def _hold(self, signal: str, value: float | None, default: float) -> float:
        """A reading that cannot be null: the last good one while it is missing (counted)."""
        if value is not None:
            self.held[signal] = value
            return value
        self.held_count[signal] += 1
        return self.held.get(signal, default)

    def measurement(self, index: int, vals: dict[str, float | None]) -> Measurement:
        pm, ctx = self.pm, self.context(index)
        zones = pm.zones
        temps = [vals.get(f"zone_temperature_c.{z}") for z in zones]
        hum = [vals.get(f"zone_humidity_kg_kg.{z}") for z in zones]
        extra = {}
        if all(h is not None for h in hum):
            extra["zone_humidity_kg_kg"] = hum
        if vals.get("outdoor_humidity_kg_kg") is not None:
            extra["outdoor_humidity_kg_kg"] = vals["outdoor_humidity_kg_kg"]
        grid = vals.get("grid_available")
        grid = ctx["grid"] if grid is None else grid >= 0.5
        last = None
        if self.first is not None and index > self.first:
            prev = self.context(index - 1)
            applied = self.last_sp.flow_kg_s if self.last_sp is not None else np.zeros(len(zones))
            flows = [self._hold(f"meter.flow_kg_s.{z}", self._meter(f"meter.flow_kg_s.{z}", vals), float(applied[i]))
                     for i, z in enumerate(zones)]
            meters = {}
            for name in MEASUREMENT_METERS:
                s = f"meter.{name}"
                if s in pm.points:
                    meters[name] = self._meter(s, vals)
            if meters.get("outdoor_temperature_c") is None and self.opts.clock == "realtime":
                meters["outdoor_temperature_c"] = self._mean("outdoor_temperature_c")
            last = LastSlot(flow_kg_s=flows, fallback=self.fallback, price_rs_per_kwh=prev["price"],
                            sell_price_rs_per_kwh=prev["sell"], comfort_lower_c=prev["lo"], comfort_upper_c=prev["hi"],
                            **meters, **self.money(meters, prev))
        return Measurement(**self.header(index), **extra, zone_temperature_c=temps,
                           outdoor_temperature_c=self._hold("outdoor_temperature_c", vals.get("outdoor_temperature_c"),
                                                            ctx["outdoor"]),
                           soc=vals.get("soc"), dg_power_kw=self._hold("dg_power_kw", vals.get("dg_power_kw"), 0.0),
                           price_rs_per_kwh=ctx["price"], sell_price_rs_per_kwh=ctx["sell"], grid_available=grid,
                           comfort_lower_c=ctx["lo"], comfort_upper_c=ctx["hi"], occupied=ctx["occupied"],
                           fallback=self.fallback, final=index >= self.total, last_slot=last)

    def money(self, meters: dict, prev: dict) -> dict:
        """The slot's import cost, export revenue, fuel cost and their sum from the meters and the site's
        tariff (as the twin computes them); a part without its meter is left out, and then the sum."""
        h = self.slot_s / 3600.0
        fuel_price = self.scenario.params.diesel.fuel_price_rs_per_l

        def cost(import_kw=0.0, export_kw=0.0, fuel_l=0.0):  # the twin's one definition (twin.grid)
            return float(energy_cost_rs(import_kw, export_kw, fuel_l, prev["price"], prev["sell"], fuel_price, h))

        out = {}
        imp, exp, fuel = meters.get("grid_import_kw"), meters.get("grid_export_kw"), meters.get("dg_fuel_l")
        if fuel is None and meters.get("dg_kw") == 0.0:
            fuel = 0.0
        if imp is not None:
            out["import_cost_rs"] = cost(import_kw=imp)
        if exp is not None:
            out["export_revenue_rs"] = -cost(export_kw=exp)
        if fuel is not None:
            out["fuel_cost_rs"] = cost(fuel_l=fuel)
        if len(out) == 3:
            out["cost_rs"] = cost(imp, exp, fuel)
        return out

    def _mean(self, signal: str) -> float | None:
        xs = [x for x in self.means.get(signal, []) if x is not None]
        return float(np.mean(xs)) if xs else None

    def _meter(self, signal: str, vals: dict) -> float | None:
        """A meter of the slot just ended: lockstep, the device's slot mean (read now); realtime, the mean of
        the polls made during the slot."""
        if self.opts.clock == "lockstep":
            return vals.get(signal)
        return self._mean(signal)

    def diagnostics(self) -> dict:
        return {"fallback_slots": len(self.fallback_slots), "stale_commands": self.stale_commands,
                "fallback_mode": self.fallback_mode, "held_readings": dict(self.held_count),
                "lost_slots": self.lost_slots, "sync_timeouts": self.sync_timeouts, **self.io.counters(),
                "timing_ms": {k: _pct(v, 50) for k, v in self.timing.items()}}


def _pct(xs, q):
    return float(np.percentile(xs, q)) if xs else None


async def _to_thread_wait(stop, seconds: float) -> None:
    if seconds > 0:
        await asyncio.to_thread(stop.wait, seconds)


async def _run(plant: _Plant, inbox, stop) -> dict:
    opts, node, io, pm = plant.opts, plant.node, plant.io, plant.pm
    keys = node.keys
    lockstep = opts.clock == "lockstep"
    if lockstep and not pm.lockstep_capable:
        raise ValueError(f"point map {pm.source}: the lockstep clock needs sync.twin_slot and sync.command_slot "
                         "(the twin as a device); a building runs with --clock realtime")
    try:
        await io.open()
    except BaseException:
        await io.close()
        raise
    sync_in, sync_out = pm.points.get("sync.twin_slot"), pm.points.get("sync.command_slot")
    meters = [p for p in pm.reads() if p.signal.startswith("meter.") or p.signal == "outdoor_temperature_c"]
    t_start = time.perf_counter()
    period = plant.slot_s / opts.speed
    index = 0
    try:
        while index <= plant.total and not stop:
            # 1. the slot's start: lockstep, the device says which slot its values are of
            if lockstep:
                got = await _wait_sync(plant, sync_in, index, stop)
                if got is None:
                    continue  # (stopping) or waiting again
                if got > index:
                    plant.lost_slots += got - index
                    log.warning("plant: the device is at slot %d, the adapter expected %d", got, index)
                index = got
            t0 = time.perf_counter()
            vals = await io.read_slot()
            t_read = time.perf_counter()
            if plant.first is None:
                plant.first = index
            plant.index = index
            # 2. forecast, measurement, diagnostics (the twin's order)
            if index < plant.total:
                date, k = plant.dates[index // plant.spd], index % plant.spd
                fc = plant.forecaster.forecast(date, k, plant.horizon)
                node.put(keys.forecast, forecast_to_msg(fc, plant.header(index)))
                plant.published["forecast"] += 1
            meas = plant.measurement(index, vals)
            plant.t_pub = node.put(keys.measurement, meas)
            plant.published["measurement"] += 1
            t_pubd = time.perf_counter()
            if plant.pending_diagnostics is not None:
                node.extra_diagnostics.update(plant.diagnostics())
                node.publish_diagnostics(plant.pending_diagnostics)
                plant.pending_diagnostics = None
            node.last_header = plant.header(index)
            plant.means.clear()
            if index >= plant.total:  # the closing measurement: no command; give the devices back
                await io.relinquish_all()
                plant.closed_out = True
                if lockstep:
                    await io.write(sync_out.signal, float(index))
                break
            # 3. the command of the slot, as the twin waits for it
            plant.cmd = plant.t_cmd = None
            slot_end = None if lockstep else t_start + (index + 1) * period
            await asyncio.to_thread(take_commands, {node.building: plant}, inbox, stop, slot_end)
            t_w0 = time.perf_counter()
            if plant.cmd is not None:
                if plant.fallback:
                    log.info("plant %s: slot %d: commands are back, controller in charge", node.building, index)
                plant.fallback = False
                sp = setpoints_from(plant.cmd)
                await io.write_setpoints(sp)
            else:
                if not plant.fallback:
                    log.warning("plant %s: slot %d: no valid command in time (controller %s): %s", node.building,
                                index, "alive" if node.alive("controller") else "gone", plant.fallback_mode)
                plant.fallback = True
                plant.fallback_slots.append(index)
                sp = plant.fallback_ctrl.safe_setpoints(observation_from(meas, plant.filler))
                if plant.fallback_mode == "thermostat":
                    await io.write_setpoints(sp)
                else:
                    await io.relinquish_all()
            plant.last_sp = sp
            if lockstep:
                await io.write(sync_out.signal, float(index))
            t_w1 = time.perf_counter()
            plant.timing["read_ms"].append((t_read - t0) * 1e3)
            plant.timing["publish_ms"].append((t_pubd - t_read) * 1e3)
            plant.timing["write_ms"].append((t_w1 - t_w0) * 1e3)
            plant.timing["overhead_ms"].append((t_read - t0 + t_pubd - t_read + t_w1 - t_w0) * 1e3)
            plant.pending_diagnostics = plant.header(index)
            index += 1
            if not lockstep:  # poll the meters through the rest of the slot, each at its point's poll_s
                nxt = t_start + index * period
                due = {p.signal: time.perf_counter() for p in meters}
                while not stop:
                    now = time.perf_counter()
                    ready = [p for p in meters if due[p.signal] <= now]
                    if ready:
                        vals = await io.read_raw(ready)
                        for p in ready:
                            plant.means[p.signal].append(vals[p.signal])
                            due[p.signal] = now + (p.poll_s or opts.poll_s) / opts.speed
                    wake = min(min(due.values()), nxt) if due else nxt
                    if nxt - time.perf_counter() <= 0:
                        break
                    await _to_thread_wait(stop, wake - time.perf_counter())
    finally:
        if not plant.closed_out:  # stopped, or failed, before the closing measurement: give the devices back
            await io.relinquish_all()
        await io.close()
    return {"elapsed_s": time.perf_counter() - t_start, "last_index": index}


async def _wait_sync(plant: _Plant, sync_in: MapPoint, index: int, stop) -> int | None:
    """Lockstep: poll the device's slot point until it reaches ``index``; the slot it says (None after
    ``sync_timeout_s``, counted, or when stopping)."""
    deadline = time.perf_counter() + plant.opts.sync_timeout_s
    while not stop:
        # before the first slot a device that is not up yet is waited for, not counted as failing
        v = (await plant.io.read_raw([sync_in], 0.5, count=plant.first is not None))[sync_in.signal]
        if v is not None and v >= index:
            return int(round(v))
        if v is None:
            await asyncio.sleep(0.05)
        if time.perf_counter() > deadline:
            plant.sync_timeouts += 1
            log.warning("plant: the device has not reached slot %d in %.0f s (it says %s)", index,
                        plant.opts.sync_timeout_s, v)
            return None
        await asyncio.sleep(0.001)
    return None


def run_plant(opts: AdapterOptions, pm: PointMap, *, site: str, building: str = "b1", listen=(), connect=(),
              mode: str | None = "peer", zenoh_file: str | None = None, secure: str | None = None,
              transports: dict[str, Transport] | None = None, stop=None) -> dict:
    """Run the plant adapter to the end of its days (or until SIGINT/SIGTERM, or ``stop`` set); returns its
    summary. ``transports``: the protocol clients (default: :func:`make_transports` of the map)."""
    import json
    from pathlib import Path

    if opts.clock == "lockstep":  # a COV notification may land after the handshake: poll every point
        pm = dataclasses.replace(pm, points={s: dataclasses.replace(p, point=dataclasses.replace(p.point, cov=False))
                                             for s, p in pm.points.items()})
    node = NodeBase("twin", site, building, list(listen), list(connect), mode, zenoh_file=zenoh_file, secure=secure)
    io = PointIO(pm, transports or make_transports(pm))
    plant = _Plant(opts, node, pm, io)
    if stop is not None:
        node.stop = stop
        stop.watch(node.inbox)
    else:
        node.stop.install()
    with node:
        keys = node.keys
        node.subscribe(keys.command)
        node.declare(keys.forecast, keys.measurement, keys.diagnostics(node.role))
        # a real building has no parameters to give: the estimator and controller take --scenario or --model
        cfg = encode(config_message(plant.scenario, plant.header(0), plant.dates, plant.horizon, opts.clock,
                                    with_building=False))

        queryable = serve_config(node, cfg)
        if opts.wait_for:
            missing = node.wait_for(opts.wait_for, opts.start_timeout_s)
            if missing:
                log.warning("plant: starting without %s", ", ".join(missing))
        try:
            out = asyncio.run(_run(plant, node.inbox, node.stop))
        finally:
            _drain({building: plant}, node.inbox)
            summary = {**plant.diagnostics(),
                       "site": site, "building": building, "scenario": plant.scenario.name, "clock": opts.clock,
                       "slots": len(plant.timing["overhead_ms"]), "total_slots": plant.total,
                       "fallback_slots": plant.fallback_slots, "published": plant.published,
                       "counters": node.counters.as_dict(), "point_map": pm.source,
                       "timing_samples_ms": {k: list(v) for k, v in plant.timing.items()}}
            node.extra_diagnostics.update(plant.diagnostics())
            node.publish_diagnostics(plant.header(min(getattr(plant, "index", 0), plant.total)), done=True)
            if opts.linger_s > 0:
                node.stop.wait(opts.linger_s)
            queryable.undeclare()
    summary.update(out)
    summary["complete"] = out["last_index"] >= plant.total
    if opts.summary:
        Path(opts.summary).parent.mkdir(parents=True, exist_ok=True)
        Path(opts.summary).write_text(json.dumps(summary, default=str))
    return summary

