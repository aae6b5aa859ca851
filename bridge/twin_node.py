"""``cotwin twin``: the plant as a Zenoh process.

Each slot k the twin publishes, in this order, the forecast and the (noisy) measurement of slot k, then
the ground truth (and its diagnostics of slot k-1) while the controller works, waits for the command of
slot k and steps the plant with it:

- **lockstep** clock: it waits up to ``timeout_s`` for a valid command of slot k;
- **realtime** clock: slot k lasts ``slot_s / speed`` seconds of wall time; a command must arrive
  within the slot (and within ``timeout_s``); the next measurement goes out when the slot's time is up.

When no valid command arrives in time -- or at once, after ``absent_wait_s``, when the controller's
liveliness token is gone -- the slot runs on the local fallback (a thermostat on the measured
temperatures, battery held, generator on only while islanded: :meth:`Controller.safe_setpoints`) and
the next measurement says ``fallback: true``. The first valid command in time hands control back.

After the last slot it publishes a closing measurement (``final: true``) with the meters of the last
slot, and writes its summary (KPIs of its own trajectory, counters, latencies) if asked to.
The plant runs through :class:`twin.sim.Simulator`, the same object ``cotwin simulate`` uses.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from controllers.rule import RuleBasedController
from twin.forecast import Forecaster
from twin.interface import Observation
from twin.kpi import compute_kpis
from twin.scenario import HIDDEN_PLANT_TABLES, Scenario, load_scenario, self_contained_tables
from twin.sensors import SensorModel
from twin.sim import Simulator, run_dates, step_many
from twin.world import World

from .convert import ReadingFiller, forecast_to_msg, observation_from, setpoints_from
from .keys import parse_key
from .messages import ConfigMsg, LastSlot, Measurement, Truth, encode, header_for, jsonable
from .session import NodeBase

__all__ = ["TwinOptions", "run_twin", "run_twins", "config_message", "scenario_from_config", "CommandSlot",
           "take_commands"]

log = logging.getLogger("cotwin.twin")

CLOCKS = ("lockstep", "realtime")

@dataclass
class TwinOptions:
    scenario: str | Scenario = "kolkata-summer"
    days: int = 1
    seed: int = 0
    clock: str = "lockstep"
    speed: float = 1.0
    """Realtime clock: simulated seconds per wall second. [-]"""
    timeout_s: float = 10.0
    """Longest wait for the command of a slot. [s]"""
    absent_wait_s: float = 0.2
    """Wait for a command while the controller's token is gone (a new one may be starting). [s]"""
    horizon: int | None = None
    """Forecast horizon published each slot (the controller's; None: a day of slots). [slots]"""
    forecast_error: str | None = None
    sensor_noise: bool = True
    """Apply the scenario's sensor errors (noise, dropouts, stuck sensors)."""
    building_index: int = 0
    """Index of this building in a fleet: offsets the sensor seed. [-]"""
    wait_for: list[str] = field(default_factory=list)
    """Roles whose liveliness must be present before slot 0 (e.g. controller, estimator, recorder)."""
    start_timeout_s: float = 60.0
    summary: str | None = None
    """Write the summary JSON (KPIs, counters, latencies) here at the end."""
    trajectory: str | None = None
    """Write the trajectory (.csv or .parquet) here at the end."""
    linger_s: float = 0.3
    """Keep the session open this long after the closing measurement (so that it is delivered). [s]"""
    publish_building: bool = True
    """Answer config queries with the building's parameters; False: stand in for a plant that publishes no
    building model (the estimator and controller must be given a model file)."""

    def __post_init__(self) -> None:
        if self.clock not in CLOCKS:
            raise ValueError(f"clock must be one of {CLOCKS}, got {self.clock!r}")
        if not (self.speed > 0 and math.isfinite(self.speed)):
            raise ValueError(f"speed must be > 0, got {self.speed!r}")
        if not self.timeout_s > 0:
            raise ValueError(f"timeout must be > 0 s, got {self.timeout_s!r}")
        if self.horizon is not None and self.horizon < 1:
            raise ValueError(f"horizon must be >= 1 slot, got {self.horizon!r}")


def config_message(sc: Scenario, header: dict, dates, horizon: int, clock: str,
                   with_building: bool = True) -> ConfigMsg:
    """The answer to a config query: the scenario self-contained (the building's parameters in full, no file
    for a receiver to open), the run's dates and the forecast horizon. ``with_building=False``: a plant
    that publishes no building model (a real building, or the twin standing in for one) leaves out the
    tables a calibration identifies (:data:`twin.scenario.HIDDEN_PLANT_TABLES`) and the ``[model]``, so
    that an estimator or controller must be given a model file."""
    tables = self_contained_tables(sc)
    if not with_building:
        tables = {k: v for k, v in tables.items() if k not in (*HIDDEN_PLANT_TABLES, "model")}
    return ConfigMsg(**header, scenario=sc.name, scenario_source=sc.source, zone_names=list(sc.zone_names),
                     dates=[d.isoformat() for d in dates], horizon=int(horizon), tables=tables, clock=clock)


def serve_config(node, payload: bytes):
    """Declare the building's ``config`` queryable answering ``payload`` (an encoded :class:`ConfigMsg`); a
    failed reply is logged, never raised into the plant's process. Returns the queryable."""
    key, role = node.keys.config, node.role

    def answer(query):
        try:
            query.reply(key, payload)
        except Exception as e:  # noqa: BLE001 - a failed reply must not hurt the plant
            log.warning("%s: config reply failed: %s", role, e)

    return node.session.declare_queryable(key, answer)


def scenario_from_config(cfg: ConfigMsg, model: str | None = None) -> Scenario:
    """Rebuild the twin's scenario from its config answer: from the tables alone, opening no file (a
    ``building.file`` in them is refused). A config that carries no building model needs ``model`` (a
    model file): the result then holds the model's tables only (:meth:`Scenario.as_told`)."""
    from twin.scenario import scenario_from_dict, tables_with_model

    if not cfg.tables:
        raise ValueError(f"the config of {cfg.building!r} carries no scenario tables; pass --scenario")
    if "building" in cfg.tables:
        return scenario_from_dict(cfg.tables, name=cfg.scenario, source=cfg.scenario_source, building_files="none")
    if model is None:
        raise ValueError(f"the config of {cfg.building!r} carries no building model (a plant that publishes "
                         "none); pass --model with a model file (cotwin calibrate writes one)")
    tables = tables_with_model(cfg.tables, model, name=cfg.scenario)
    return scenario_from_dict(tables, name=cfg.scenario, source=cfg.scenario_source,
                              building_files="none").as_told()


class SharedForecaster:
    """One forecaster for the buildings of a fleet twin that share a world: a forecast depends on the date,
    slot and horizon only (its errors are seeded by them), so each slot's is computed once for all."""

    def __init__(self, forecaster: Forecaster):
        self.forecaster = forecaster
        self._key = None
        self._last = None

    def forecast(self, date, slot: int, horizon: int):
        key = (date, int(slot), int(horizon))
        if key != self._key:
            self._key, self._last = key, self.forecaster.forecast(date, slot, horizon)
        return self._last


class CommandSlot:
    """Waiting for one slot's command, as the twin does it (the plant adapter does it the same way): the
    deadline of the wait and the taking of a command. Needs ``node``, ``opts.timeout_s``,
    ``opts.absent_wait_s``, and per slot ``index``, ``t_pub`` and ``cmd`` (None until taken);
    counts ``stale_commands``."""

    def deadline(self, slot_end: float | None) -> float:
        """When this slot's command is given up: after ``timeout_s``, at the end of a realtime slot, and
        after ``absent_wait_s`` while the controller's token is gone."""
        d = self.t_pub + self.opts.timeout_s
        if slot_end is not None:
            d = min(d, slot_end)
        if not self.node.alive("controller"):
            d = min(d, self.t_pub + self.opts.absent_wait_s)
        return d

    def offer(self, item) -> bool:
        """A payload on this building's command key: taken if it is a valid command of the slot and the
        first one (True); anything else is counted (rejected, or ignored as stale)."""
        msg = self.node.decode(item, "command")
        if msg is None:
            return False
        if msg.slot != self.index or self.cmd is not None:
            self.stale_commands += 1
            why = "replayed" if msg.slot == self.index else "stale" if msg.slot < self.index else "future"
            self.node.counters.ignore("command", why, self.node.role, f"slot {msg.slot} while slot {self.index} runs")
            return False
        self.cmd, self.t_cmd = msg, item.t_wall
        return True


class _Twin(CommandSlot):
    """One building of a twin process: its plant, sensors, fallback and the messages it sends and takes.
    ``world`` (with ``scenario``): shared by a fleet's buildings; ``index``: the building's place in the fleet
    (added to ``opts.building_index`` for its sensor seed)."""

    def __init__(self, opts: TwinOptions, node: NodeBase, *, scenario: Scenario | None = None,
                 world: World | None = None, index: int = 0, forecaster: SharedForecaster | None = None):
        self.opts = opts
        self.node = node
        sc = scenario or (opts.scenario if isinstance(opts.scenario, Scenario) else load_scenario(opts.scenario))
        self.scenario = sc
        self.dates = run_dates(sc, opts.days)
        world = world or World(sc)
        self.sim = Simulator(sc, self.dates, world=world,
                             forecaster=forecaster or Forecaster(world, error=opts.forecast_error, seed=None),
                             meta=dict(controller="zenoh", seed=opts.seed, building=node.building))
        self.horizon = opts.horizon or sc.params.slots_per_day
        self.sensors = SensorModel(sc.sensors, sc.n_zones, opts.building_index + index, opts.sensor_noise)
        self.fallback_ctrl = RuleBasedController()
        self.fallback_ctrl.reset(sc, opts.seed)
        self.filler = ReadingFiller(sc.n_zones, sc.comfort.setpoint_c, sc.initial.soc)
        node.n_zones = sc.n_zones
        node.slots = self.sim.total_slots  # commands for later slots are refused
        self.latency_ms: list[float] = []
        self.transport_ms: list[float] = []
        self.loop_ms: list[float] = []
        self.fallback_slots: list[int] = []
        self.stale_commands = 0
        self.published = {"measurement": 0, "forecast": 0, "truth": 0}
        self.pending_diagnostics: dict | None = None
        self.fallback = False
        self.queryable = None

    def header(self, index: int) -> dict:
        spd = self.sim.slots_per_day
        if index < self.sim.total_slots:
            date, k = self.dates[index // spd], index % spd
        else:  # the closing measurement: 00:00 after the last date
            date, k = self.dates[-1] + dt.timedelta(days=1), 0
        return header_for(self.node.site, self.node.building, date, k, index, self.sim.params.slot_s, self.dates[0])

    # -- what goes out
    def last_slot(self, fallback: bool) -> LastSlot | None:
        res = self.sim.last
        if res is None:
            return None
        row = self.sim.last_row
        s, sens = self.scenario.sensors, self.sensors
        vals = sens.meters(res, s.power_noise_kw)
        return LastSlot(flow_kg_s=[float(x) for x in res.flow_kg_s[0]], fallback=fallback,
                        outdoor_temperature_c=sens.scalar(row["outdoor_c"], s.outdoor_noise_c),
                        ghi_w_m2=float(row["ghi_w_m2"]), comfort_lower_c=float(row["comfort_lower_c"]),
                        comfort_upper_c=float(row["comfort_upper_c"]), **vals)

    def measurement(self, index: int, obs: Observation | None, fallback: bool) -> Measurement:
        """Readings at the start of slot ``index`` (obs None: the closing measurement after the last slot)."""
        s = self.scenario.sensors
        st = self.sim.state
        temps = self.sensors.zone_temperatures(index, st.zone_temperature_c[0])
        if obs is None:
            row = self.sim.last_row
            ctx = dict(outdoor=float(self.sim.world.day(self.dates[-1]).outdoor_c[-1]),
                       price=row["price_rs_per_kwh"], sell=row["sell_price_rs_per_kwh"],
                       grid=bool(row["grid_available"]), lo=row["comfort_lower_c"], hi=row["comfort_upper_c"],
                       occupied=bool(row["occupied"]))
        else:
            ctx = dict(outdoor=obs.outdoor_temperature_c, price=obs.price_rs_per_kwh, sell=obs.sell_price_rs_per_kwh,
                       grid=obs.grid_available, lo=obs.comfort_lower_c, hi=obs.comfort_upper_c, occupied=obs.occupied)
        outdoor = self.sensors.scalar(ctx["outdoor"], s.outdoor_noise_c)
        soc = self.sensors.scalar(float(st.soc[0]), s.soc_noise, 0.0, 1.0)
        # humidity readings (no sensor error model): the zones' and, while the slot runs, the outdoor air's
        humid = {} if st.zone_humidity_kg_kg is None else {"zone_humidity_kg_kg": st.zone_humidity_kg_kg[0].tolist()}
        if obs is not None and obs.outdoor_humidity_kg_kg is not None:
            humid["outdoor_humidity_kg_kg"] = float(obs.outdoor_humidity_kg_kg)
        return Measurement(**self.header(index), **humid, zone_temperature_c=temps, outdoor_temperature_c=outdoor,
                           soc=soc,
                           dg_power_kw=float(st.dg_power_kw[0]), price_rs_per_kwh=float(ctx["price"]),
                           sell_price_rs_per_kwh=float(ctx["sell"]), grid_available=bool(ctx["grid"]),
                           comfort_lower_c=float(ctx["lo"]), comfort_upper_c=float(ctx["hi"]),
                           occupied=bool(ctx["occupied"]), fallback=fallback, final=obs is None,
                           last_slot=self.last_slot(fallback))

    def truth(self, index: int, obs_outdoor: float) -> Truth:
        st = self.sim.state
        last = None
        if self.sim.last_row is not None:
            last = jsonable(self.sim.last_row)
        return Truth(**self.header(index), zone_temperature_c=[float(x) for x in st.zone_temperature_c[0]],
                     soc=float(st.soc[0]), dg_power_kw=float(st.dg_power_kw[0]),
                     outdoor_temperature_c=float(obs_outdoor), last_slot=last)

    def publish_slot(self, index: int, obs: Observation | None, fallback: bool):
        node, keys = self.node, self.node.keys
        if obs is not None:
            fc = self.sim.forecast(self.horizon)
            node.put(keys.forecast, forecast_to_msg(fc, self.header(index)))
            self.published["forecast"] += 1
        meas = self.measurement(index, obs, fallback)
        t_sent = node.put(keys.measurement, meas)
        self.published["measurement"] += 1
        # what nobody waits for goes out while the controller works on the measurement
        outdoor = obs.outdoor_temperature_c if obs is not None else float(
            self.sim.world.day(self.dates[-1]).outdoor_c[-1])
        node.put(keys.truth, self.truth(index, outdoor))
        self.published["truth"] += 1
        if self.pending_diagnostics is not None:
            node.publish_diagnostics(self.pending_diagnostics)
            self.pending_diagnostics = None
        node.last_header = self.header(index)
        return meas, t_sent

    # -- the run in steps (run_twins drives all the buildings of a process through them together)
    def start(self) -> None:
        """Subscribe to the commands, declare the publishers, answer config queries."""
        opts, node = self.opts, self.node
        keys = node.keys
        node.subscribe(keys.command)
        node.declare(keys.forecast, keys.truth, keys.measurement, keys.diagnostics(node.role))
        cfg = encode(config_message(self.scenario, self.header(0), self.dates, self.horizon, opts.clock,
                                    with_building=opts.publish_building))
        self.queryable = serve_config(node, cfg)
        node.extra_diagnostics = {"fallback_slots": 0, "stale_commands": 0}

    def begin_slot(self) -> None:
        """Publish the slot's forecast, measurement and truth; from now on its command is awaited."""
        self.t0 = time.perf_counter()
        self.index = self.sim.index
        self.meas, self.t_pub = self.publish_slot(self.index, self.sim.observe(), self.fallback)
        self.cmd = self.t_cmd = None

    def setpoints(self):
        """The slot's setpoints -- the command's, or (none in time) the local fallback's -- and the extra
        columns of its trajectory row."""
        node, index = self.node, self.index
        if self.cmd is not None:
            sp = setpoints_from(self.cmd)
            if self.fallback:
                log.info("twin %s: slot %d: commands are back, controller in charge", node.building, index)
            self.fallback = False
            lat = (self.t_cmd - self.t_pub) * 1e3
            self.latency_ms.append(lat)
            if self.cmd.act_ms is not None:
                self.transport_ms.append(max(lat - self.cmd.act_ms, 0.0))
        else:
            if not self.fallback:
                log.warning("twin %s: slot %d: no valid command in time (controller %s): local fallback",
                            node.building, index, "alive" if node.alive("controller") else "gone")
            self.fallback = True
            lat = math.nan
            local = observation_from(self.meas, self.filler)
            sp = self.fallback_ctrl.safe_setpoints(local)
            self.fallback_slots.append(index)
        return sp, {"fallback": float(self.fallback), "command_latency_ms": lat}

    def end_slot(self) -> None:
        """After the plant step: the slot's diagnostics (sent with the next measurement)."""
        self.node.extra_diagnostics.update(fallback_slots=len(self.fallback_slots), stale_commands=self.stale_commands,
                                           slot=self.index, mode="fallback" if self.fallback else "controller")
        self.pending_diagnostics = self.header(self.index)
        self.loop_ms.append((time.perf_counter() - self.t0) * 1e3)

    def finish(self, elapsed: float) -> dict:
        """The closing measurement (after the last slot), the summary, the last diagnostics."""
        sim, node = self.sim, self.node
        if sim.done:
            self.publish_slot(sim.index, None, self.fallback)
        summary = self.summary(elapsed)
        node.extra_diagnostics["summary"] = {k: summary[k] for k in ("kpis", "fallback_slots", "published")}
        node.publish_diagnostics(self.header(sim.index), done=True)
        return summary

    def summary(self, elapsed_s: float) -> dict:
        traj = self.sim.trajectory()
        kpis = compute_kpis(traj) if len(traj) else {}

        def pct(xs, q):
            return float(np.percentile(xs, q)) if xs else None

        out = {
            "site": self.node.site, "building": self.node.building, "scenario": self.scenario.name,
            "dates": [d.isoformat() for d in self.dates], "slots": len(traj), "complete": self.sim.done,
            "clock": self.opts.clock, "kpis": kpis, "fallback_slots": self.fallback_slots,
            "stale_commands": self.stale_commands, "published": self.published,
            "counters": self.node.counters.as_dict(), "dropped": self.node.inbox.dropped,
            "loop_s": elapsed_s, "t_start_epoch": getattr(self, "t_start_epoch", None),
            "latency_ms": {"p50": pct(self.latency_ms, 50), "p99": pct(self.latency_ms, 99),
                           "max": max(self.latency_ms) if self.latency_ms else None},
            "transport_ms": {"p50": pct(self.transport_ms, 50), "p99": pct(self.transport_ms, 99)},
            "loop_ms": {"mean": float(np.mean(self.loop_ms)) if self.loop_ms else None,
                        "p99": pct(self.loop_ms, 99)},
            "latency_samples_ms": self.latency_ms, "transport_samples_ms": self.transport_ms,
        }
        if self.opts.trajectory:
            traj.save(self.opts.trajectory)
            out["trajectory"] = self.opts.trajectory
        return out


def run_twins(twins: list[_Twin], inbox, stop, opts: TwinOptions) -> list[dict]:
    """Run the buildings of a twin process lockstep, together, to the end of their days (or until ``stop``):
    each slot every building publishes, then the commands are taken as they come (``inbox``: the one all
    the buildings' command subscriptions feed) until each building has its command or its deadline has
    passed (that building alone runs the slot on its fallback), then one batched plant step
    (:func:`twin.sim.step_many`) moves them all on. Returns each building's summary."""
    by_building = {t.node.building: t for t in twins}
    for t in twins:
        t.start()
    first = twins[0]
    if opts.wait_for:
        missing = first.node.wait_for(opts.wait_for, opts.start_timeout_s, buildings=list(by_building))
        if missing:
            log.warning("twin: starting without %s (not alive after %.0f s)", ", ".join(missing),
                        opts.start_timeout_s)
    sim = first.sim
    log.info("twin %s: %d slots from %s, clock %s", ",".join(by_building) if len(twins) <= 4 else
             f"of {len(twins)} buildings", sim.total_slots, first.dates[0], opts.clock)
    period = sim.params.slot_s / opts.speed if opts.clock == "realtime" else None
    t_start = time.perf_counter()
    for t in twins:
        t.t_start_epoch = time.time()
    slot_ms: list[float] = []  # wall time of each slot, all the buildings together
    while not sim.done and not stop:
        t_slot = time.perf_counter()
        for t in twins:
            t.begin_slot()
        slot_end = t_start + (sim.index + 1) * period if period else None
        take_commands(by_building, inbox, stop, slot_end)
        steps = [t.setpoints() for t in twins]
        step_many([t.sim for t in twins], [sp for sp, _ in steps], [extra for _, extra in steps])
        for t in twins:
            t.end_slot()
        slot_ms.append((time.perf_counter() - t_slot) * 1e3)
        if slot_end is not None:
            pause = slot_end - time.perf_counter()
            if pause > 0:
                stop.wait(pause)
    elapsed = time.perf_counter() - t_start
    _drain(by_building, inbox)
    summaries = [t.finish(elapsed) for t in twins]
    for s in summaries:
        s["buildings_in_process"] = len(twins)
        s["slot_wall_ms"] = {"p50": _pct(slot_ms, 50), "p95": _pct(slot_ms, 95), "max": max(slot_ms, default=None)}
        s["slot_wall_samples_ms"] = slot_ms
    if opts.linger_s > 0:
        stop.wait(opts.linger_s)
    for t in twins:
        t.queryable.undeclare()
    return summaries


def _pct(xs, q):
    return float(np.percentile(xs, q)) if xs else None


def _route(by_building: dict[str, _Twin], item):
    """The building a received payload is for (an unknown key or building: the first one, which counts it
    as not its own)."""
    info = parse_key(item.key)
    t = by_building.get(info.building) if info is not None else None
    return t if t is not None else next(iter(by_building.values()))


def take_commands(by_building: dict[str, _Twin], inbox, stop, slot_end: float | None) -> None:
    """Take the slot's commands until every building has one or is past its deadline. The deadlines are
    checked again when one passes and when the inbox wakes without a message (a token came or went)."""
    waiting = dict(by_building)
    limits = {b: t.deadline(slot_end) for b, t in waiting.items()}
    while waiting and not stop:
        now = time.perf_counter()
        nxt = min(limits.values())
        item = inbox.get(max(nxt - now, 0.0)) if now < nxt else None
        if item is None:
            now = time.perf_counter()
            for b in list(waiting):
                limits[b] = waiting[b].deadline(slot_end)
                if now >= limits[b]:
                    del waiting[b], limits[b]
            continue
        t = _route(by_building, item)
        if t.offer(item) and t.node.building in waiting:
            del waiting[t.node.building], limits[t.node.building]


def _drain(by_building: dict[str, _Twin], inbox) -> None:
    """Commands still in the inbox after the last slot: counted (stale)."""
    while len(inbox):
        item = inbox.get(0)
        if item is not None:
            _route(by_building, item).offer(item)


def run_twin(opts: TwinOptions, *, site: str, building: str = "b1", listen=(), connect=(), mode: str | None = "peer",
             zenoh_file: str | None = None, secure: str | None = None, buildings: list[str] | None = None):
    """Run the twin node to the end of its days (or until SIGINT/SIGTERM); returns its summary. With
    ``buildings`` (a list of ids) one process steps all of them (one session, one batched plant step a
    slot; building i's sensors are seeded with ``opts.building_index + i``) and returns the summaries by
    building; ``opts.summary`` and ``opts.trajectory`` then need ``{building}`` in their paths."""
    from .fleet import FleetSession

    ids = list(buildings or [building])
    if len(ids) > 1:
        for name, path in (("summary", opts.summary), ("trajectory", opts.trajectory)):
            if path and "{building}" not in path:
                raise ValueError(f"{name} {path!r}: a twin of {len(ids)} buildings writes one file each; put "
                                 "{building} in the path")
    fleet = FleetSession("twin", site, ids, list(listen), list(connect), mode, zenoh_file=zenoh_file, secure=secure,
                         shared_inbox=True)
    sc = opts.scenario if isinstance(opts.scenario, Scenario) else load_scenario(opts.scenario)
    world = World(sc)
    forecaster = SharedForecaster(Forecaster(world, error=opts.forecast_error, seed=None))
    twins = []
    for i, b in enumerate(ids):  # builds the plants first: bad input fails before any session opens
        o = opts if not (opts.summary or opts.trajectory) else dataclasses.replace(
            opts, summary=opts.summary and opts.summary.replace("{building}", b),
            trajectory=opts.trajectory and opts.trajectory.replace("{building}", b))
        twins.append(_Twin(o, fleet.nodes[b], scenario=sc, world=world, index=i, forecaster=forecaster))
    fleet.stop.install()
    with fleet:
        for t in twins:
            t.node.__enter__()
        try:
            summaries = run_twins(twins, fleet.inbox, fleet.stop, opts)
        finally:
            for t in twins:
                t.node.__exit__(None, None, None)
    for t, summary in zip(twins, summaries, strict=True):
        if t.opts.summary:
            Path(t.opts.summary).parent.mkdir(parents=True, exist_ok=True)
            Path(t.opts.summary).write_text(json.dumps(jsonable(summary)))
    out = dict(zip(ids, summaries, strict=True))
    return out if buildings else out[building]
