"""``cotwin record``: every message on ``cotwin/**`` into one Rerun recording (``.rrd``), headless.

Layout of the recording (entity paths mirror the keys; ``<b>`` is ``cotwin/<site>/<building>``):

- ``<b>/<kind>/raw``: the exact JSON payload of every valid message, as a TextDocument (replay and
  inspect rebuild the messages from these), on the ``sim_time`` (duration since the run's start) and
  ``slot`` timelines; ``<b>/<kind>/rejected``: a TextLog line per payload that failed validation.
- plotted signals: ``<b>/measurement/{zone_temperature_c, comfort_c, outdoor_temperature_c, soc,
  price_rs_per_kwh, power_kw, fallback}``, ``<b>/estimate/{zone_temperature_c, zone_temperature_std_c,
  disturbance_kw, soc}``, ``<b>/truth/{zone_temperature_c, soc}``, ``<b>/command/{flow_kg_s, battery_kw,
  dg_kw}``, ``<b>/forecast/price_rs_per_kwh`` (bar chart over the horizon), ``<b>/diagnostics/<role>/<name>``
  for scalar diagnostics and ``<b>/diagnostics/<role>/plan/<name>`` for predicted trajectories
  (diagnostics keys ending ``_plan``; bar charts, or tensors for one row per slot).
  ``power_kw`` holds the previous slot's means and is stamped at that slot's start.
- ``<b>/config/raw`` (static): the twin's answer to the config query; ``<b>/alive/<role>``: liveliness.

Series names and colours are logged once, statically, when an entity first appears. The default
blueprint opens on the zone temperatures with their comfort band (measured, estimated, true side by
side), then power flows, SOC and price, then the controller's diagnostics and plans.
"""

from __future__ import annotations

import collections
import datetime as dt
import json
import logging
import queue
import threading
import time
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
import zenoh

from .keys import MAX_BUILDINGS, SITE_BUILDING, Keys, check_id, parse_key
from .messages import ConfigMsg, MessageError, decode
from .session import PLANT_ROLES, NodeBase, SlotGuard

__all__ = ["run_recorder", "Recorder", "default_recording_path", "build_blueprint", "APPLICATION_ID"]

log = logging.getLogger("cotwin.record")

APPLICATION_ID = "cotwin"
#: measurement power_kw series, in this order
POWER_SERIES = ("pv_available_kw", "battery_kw", "dg_kw", "grid_import_kw", "grid_export_kw", "hvac_kw", "non_hvac_kw")
_POWER_COLOURS = [(255, 190, 0), (40, 160, 40), (140, 80, 40), (200, 40, 40), (240, 120, 160), (30, 110, 220),
                  (120, 120, 120)]
_ZONE_COLOURS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
                 (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]


#: running totals in the controller's diagnostics, left out of its default plot
_TOTALS = ("commands", "errors", "from_measurement", "from_estimate", "short_forecasts", "act_ms_max", "resets",
           "dropped", "final")


def default_recording_path(stem: str = "cotwin") -> Path:
    stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path("recordings") / f"{stem}-{stamp}.rrd"


def build_blueprint(prefixes: list[str], plans: dict[str, dict[str, int]] | None = None) -> rrb.Blueprint:
    """The default layout: one tab per building."""
    tabs = []
    for p in prefixes:
        m, e, t, c = f"/{p}/measurement", f"/{p}/estimate", f"/{p}/truth", f"/{p}/command"
        d = f"/{p}/diagnostics/controller"
        band = f"{m}/comfort_c"
        temps = rrb.Horizontal(
            rrb.TimeSeriesView(name="zone temperature: measured [C]", contents=[f"{m}/zone_temperature_c", band]),
            rrb.TimeSeriesView(name="estimated [C]", contents=[f"{e}/zone_temperature_c", band]),
            rrb.TimeSeriesView(name="true [C]", contents=[f"{t}/zone_temperature_c", band]),
        )
        flows = rrb.Horizontal(
            rrb.TimeSeriesView(name="power flows, slot means [kW]", contents=[f"{m}/power_kw"]),
            rrb.TimeSeriesView(name="SOC [-]", contents=[f"{m}/soc", f"{e}/soc", f"{t}/soc"]),
            rrb.TimeSeriesView(name="price [Rs/kWh]", contents=[f"{m}/price_rs_per_kwh"]),
            rrb.TimeSeriesView(name="commands", contents=[f"{c}/battery_kw", f"{c}/dg_kw", f"{m}/fallback"]),
        )
        plan_views = [(rrb.TensorView if ndim == 2 else rrb.BarChartView)(name=f"plan: {name}",
                                                                           origin=f"{d}/plan/{name}")
                      for name, ndim in sorted((plans or {}).get(p, {}).items())]
        bottom = rrb.Horizontal(
            rrb.TimeSeriesView(name="controller diagnostics", origin=d,
                               contents=[f"+ {d}/*"] + [f"- {d}/{t}" for t in _TOTALS]),
            rrb.TimeSeriesView(name="airflow commands [kg/s]", contents=[f"{c}/flow_kg_s"]),
            rrb.BarChartView(name="forecast price [Rs/kWh]", origin=f"/{p}/forecast/price_rs_per_kwh"),
            *plan_views,
        )
        tabs.append(rrb.Vertical(temps, flows, bottom, row_shares=[3, 2, 2], name=p.split("/")[-1]))
    if not tabs:
        tabs = [rrb.TimeSeriesView(name="cotwin", origin="/cotwin")]
    root = rrb.Tabs(*tabs) if len(tabs) > 1 else tabs[0]
    return rrb.Blueprint(root, collapse_panels=False)


class Recorder:
    """Turns decoded messages into Rerun log calls (one recording stream)."""

    def __init__(self, path: str | Path, serve: bool = False, grpc_port: int = 9876, recording_id: str | None = None,
                 grpc_bind: str = "127.0.0.1"):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id or f"cotwin-{time.time_ns()}")
        sinks = [rr.FileSink(str(self.path))]
        if serve:
            server = rr.GrpcServerSink(bind_ip=grpc_bind, port=grpc_port)
            sinks.append(server)
            log.warning("record: live viewer stream at %s (open it with: rerun %s)", server.uri, server.uri)
        self.rec.set_sinks(*sinks)
        self.styled: set[str] = set()
        self.prefixes: list[str] = []
        self.zone_names: dict[str, list[str]] = {}
        self.runs: dict[str, tuple[int, int]] = {}  # building prefix -> (slots of the run, forecast horizon)
        self.plans: dict[str, dict[str, int]] = {}  # building prefix -> plan name -> ndim
        self.last_time: dict[str, tuple[int, float]] = {}
        self.counts: dict[str, int] = {}
        self.rejected: dict[str, int] = {}
        self.lock = threading.Lock()
        self.rec.send_blueprint(build_blueprint([]))

    # -- bookkeeping
    def _prefix(self, key: str) -> str | None:
        info = parse_key(key)
        if info is None:
            return None
        return f"cotwin/{info.site}/{info.building}"

    def _new_building(self, prefix: str) -> None:
        if prefix in self.prefixes or prefix.endswith(f"/{SITE_BUILDING}"):
            return
        self.prefixes.append(prefix)
        self.rec.send_blueprint(build_blueprint(self.prefixes, self.plans))

    def _zones(self, prefix: str, n: int) -> list[str]:
        names = self.zone_names.get(prefix)
        if names is None or len(names) != n:
            names = [f"z{i + 1}" for i in range(n)]
        return names

    def _style(self, entity: str, names: list[str], colours=None, points: bool = False) -> None:
        if entity in self.styled:
            return
        self.styled.add(entity)
        colours = colours or [_ZONE_COLOURS[i % len(_ZONE_COLOURS)] for i in range(len(names))]
        if points:
            self.rec.log(entity, rr.SeriesPoints(colors=colours, names=names, marker_sizes=[2.0] * len(names)),
                         static=True)
        else:
            self.rec.log(entity, rr.SeriesLines(colors=colours, names=names), static=True)

    def _scalars(self, entity: str, values, names=None, colours=None, points: bool = False) -> None:
        vals = [np.nan if v is None else float(v) for v in (values if isinstance(values, list) else [values])]
        self._style(entity, names or [entity.rsplit("/", 1)[-1]], colours, points)
        self.rec.log(entity, rr.Scalars(vals))

    def _time(self, slot: int, sim_time_s: float) -> None:
        self.rec.set_time("slot", sequence=int(slot))
        self.rec.set_time("sim_time", duration=float(sim_time_s))

    # -- entry points
    def rejected_payload(self, key: str, payload: bytes, reason: str) -> None:
        with self.lock:
            self.rejected[key] = self.rejected.get(key, 0) + 1
            prefix = self._prefix(key)
            if prefix is not None and prefix in self.last_time:
                self._time(*self.last_time[prefix])
            text = payload[:200].decode("utf-8", errors="replace")
            self.rec.log(f"{key}/rejected", rr.TextLog(f"{reason} | {text}", level="WARN"))

    def liveliness(self, key: str, alive: bool) -> None:
        with self.lock:
            prefix = self._prefix(key)
            if prefix is not None and prefix in self.last_time:
                self._time(*self.last_time[prefix])
            self.rec.log(key, rr.TextLog("alive" if alive else "gone", level="INFO" if alive else "WARN"))

    def config(self, prefix: str, payload: bytes, cfg: ConfigMsg) -> None:
        with self.lock:
            self.zone_names[prefix] = list(cfg.zone_names)
            self.runs[prefix] = (len(cfg.dates) * (86_400 // cfg.slot_s), cfg.horizon)
            self.rec.log(f"{prefix}/config/raw", rr.TextDocument(payload.decode(), media_type="application/json"),
                         static=True)

    def message(self, key: str, payload: bytes, msg) -> None:
        with self.lock:
            self._message(key, payload, msg)

    def _message(self, key: str, payload: bytes, msg) -> None:
        info = parse_key(key)
        prefix = f"cotwin/{info.site}/{info.building}"
        self._new_building(prefix)
        self.counts[key] = self.counts.get(key, 0) + 1
        self.last_time[prefix] = (msg.slot, msg.sim_time_s)
        self._time(msg.slot, msg.sim_time_s)
        self.rec.log(f"{key}/raw", rr.TextDocument(payload.decode(), media_type="application/json"))
        kind = info.kind
        base = key
        if kind == "measurement":
            zones = self._zones(prefix, len(msg.zone_temperature_c))
            self._scalars(f"{base}/zone_temperature_c", msg.zone_temperature_c, zones, points=True)
            self._scalars(f"{base}/comfort_c", [msg.comfort_lower_c, msg.comfort_upper_c],
                          ["comfort lower", "comfort upper"], [(90, 90, 90), (90, 90, 90)])
            self._scalars(f"{base}/outdoor_temperature_c", msg.outdoor_temperature_c)
            self._scalars(f"{base}/soc", msg.soc, ["soc measured"])
            self._scalars(f"{base}/price_rs_per_kwh", msg.price_rs_per_kwh, ["price"])
            self._scalars(f"{base}/fallback", 1.0 if msg.fallback else 0.0, ["fallback"], [(200, 0, 0)])
            if msg.last_slot is not None:
                ls = msg.last_slot
                self.rec.set_time("sim_time", duration=max(msg.sim_time_s - msg.slot_s, 0.0))
                self.rec.set_time("slot", sequence=max(msg.slot - 1, 0))
                self._scalars(f"{base}/power_kw", [getattr(ls, n) for n in POWER_SERIES], list(POWER_SERIES),
                              _POWER_COLOURS)
                self._time(msg.slot, msg.sim_time_s)
        elif kind == "estimate":
            zones = self._zones(prefix, len(msg.zone_temperature_c))
            self._scalars(f"{base}/zone_temperature_c", msg.zone_temperature_c, zones)
            n = len(zones)
            std = [float(np.sqrt(max(msg.covariance[i][i], 0.0))) for i in range(min(n, len(msg.covariance)))]
            self._scalars(f"{base}/zone_temperature_std_c", std, zones)
            self._scalars(f"{base}/disturbance_kw", msg.disturbance_kw, zones)
            self._scalars(f"{base}/soc", msg.soc, ["soc estimated"], [(0, 150, 0)])
        elif kind == "truth":
            zones = self._zones(prefix, len(msg.zone_temperature_c))
            self._scalars(f"{base}/zone_temperature_c", msg.zone_temperature_c, zones)
            self._scalars(f"{base}/soc", msg.soc, ["soc true"], [(0, 0, 0)])
        elif kind == "command":
            zones = self._zones(prefix, len(msg.flow_kg_s))
            self._scalars(f"{base}/flow_kg_s", msg.flow_kg_s, zones)
            self._scalars(f"{base}/battery_kw", msg.battery_kw, ["battery command"], [(40, 160, 40)])
            self._scalars(f"{base}/dg_kw", msg.dg_kw, ["generator command"], [(140, 80, 40)])
        elif kind == "forecast":
            self.rec.log(f"{base}/price_rs_per_kwh", rr.BarChart(np.asarray(msg.price_rs_per_kwh, float)))
        elif kind == "diagnostics":
            self._diagnostics(prefix, base, msg.data)

    def _diagnostics(self, prefix: str, base: str, data: dict) -> None:
        flat = {k: v for k, v in data.items() if k != "diagnostics"}
        inner = data.get("diagnostics")
        if isinstance(inner, dict):
            flat.update(inner)
        new_plan = False
        for name, v in flat.items():
            if isinstance(v, bool):
                v = float(v)
            if isinstance(v, (int, float)):
                self._scalars(f"{base}/{name}", v)
            elif name.endswith("_plan") and isinstance(v, list) and v:
                arr = np.asarray([[np.nan if x is None else x for x in row] if isinstance(row, list)
                                  else (np.nan if row is None else row) for row in v], float)
                if arr.ndim == 1:
                    self.rec.log(f"{base}/plan/{name}", rr.BarChart(arr))
                elif arr.ndim == 2:
                    self.rec.log(f"{base}/plan/{name}", rr.Tensor(arr, dim_names=["slot ahead", "series"]))
                plans = self.plans.setdefault(prefix, {})
                if name not in plans and arr.ndim in (1, 2):
                    plans[name] = arr.ndim
                    new_plan = True
        if new_plan:
            self.rec.send_blueprint(build_blueprint(self.prefixes, self.plans))

    def close(self) -> None:
        with self.lock:
            self.rec.flush(blocking=True) if _flush_takes_blocking() else self.rec.flush()
            self.rec.disconnect()


def _flush_takes_blocking() -> bool:
    import inspect

    try:
        return "blocking" in inspect.signature(rr.RecordingStream.flush).parameters
    except (TypeError, ValueError):
        return False


#: slots a stream may jump ahead before the building's config says how many slots a day holds [slots]
DEFAULT_WINDOW = 96
#: after SIGINT/SIGTERM, how long the recorder goes on emptying its queue before it drops the rest [s]
DRAIN_S = 2.0
#: how long a building's messages wait for its config (then they are recorded unchecked against the run) [s]
CONFIG_WAIT_S = 30.0
#: most messages of one building held while its config is asked for [-]
HOLD_MAX = 20_000


def run_recorder(*, path: str | Path | None = None, site: str = "kolkata", serve: bool = False, grpc_port: int = 9876,
                 grpc_bind: str = "127.0.0.1", listen=(), connect=(), mode: str | None = "peer",
                 config_timeout_s: float = 5.0, zenoh_file: str | None = None, secure: str | None = None,
                 buildings: list[str] | None = None, max_buildings: int = MAX_BUILDINGS,
                 summary: str | Path | None = None, drain_s: float = DRAIN_S,
                 config_wait_s: float = CONFIG_WAIT_S) -> dict:
    """Record ``cotwin/<site>/**`` until SIGINT/SIGTERM; returns counts and the path.

    Only the ``buildings`` named (else the first ``max_buildings`` that show up) are recorded; messages for
    any other are counted (``ignored_why.unknown_building``), not recorded. A building's messages wait
    (at most ``config_wait_s``, :data:`HOLD_MAX` of them) until its config is in, so that they are checked
    against its zones, horizon and run. Per building and key, slots must go forward
    (:class:`bridge.session.SlotGuard`): replayed, stale and far-future slots are counted and not recorded,
    gaps counted as lost slots. After a stop signal the
    queue is emptied for at most ``drain_s`` seconds; what is left is dropped and counted.
    """
    path = Path(path) if path else default_recording_path()
    if path.suffix != ".rrd":
        raise ValueError(f"a recording path must end in .rrd, got {str(path)!r}")
    if buildings is not None:
        buildings = [check_id(b, "building") for b in buildings]
    if not 1 <= max_buildings <= 100_000:
        raise ValueError(f"max_buildings must be in 1..100000, got {max_buildings!r}")
    recorder = Recorder(path, serve=serve, grpc_port=grpc_port, grpc_bind=grpc_bind)
    node = NodeBase("recorder", site, SITE_BUILDING, list(listen), list(connect), mode, inbox_size=100_000,
                    inbox_bytes=512 * 2**20, zenoh_file=zenoh_file, secure=secure)
    node.stop.install()
    accepted: set[str] = set(buildings or [])
    guards: dict[str, SlotGuard] = {}
    asks: queue.Queue = queue.Queue()
    stats = {"unknown_buildings": 0, "dropped_at_exit": 0}
    refused_names: set[str] = set()

    held: dict[str, collections.deque] = {}    # building -> its messages until its config is in
    held_since: dict[str, float] = {}
    no_config: set[str] = set()                # buildings that gave no config within config_wait_s

    def ask_config(prefix: str) -> bool:
        """One short query for a building's config; True once a valid answer is in."""
        info = parse_key(f"{prefix}/config")
        keys = Keys(info.site, info.building)
        try:
            for reply in node.session.get(keys.config, consolidation=zenoh.ConsolidationMode.NONE,
                                          target=zenoh.QueryTarget.ALL,  # every answer, not the nearest only
                                          timeout=min(config_timeout_s, 1.0)):
                if reply.ok is None:
                    continue
                payload = reply.ok.payload.to_bytes()
                try:
                    cfg = decode(payload, kind="config", site=info.site, building=info.building)
                except MessageError as e:
                    node.counters.reject("config_reply", str(e), node.role)
                    recorder.rejected_payload(keys.config, payload, str(e))
                    continue
                guards[info.building].window = max(86_400 // cfg.slot_s, 1)
                recorder.config(prefix, payload, cfg)
                log.info("record: config of %s in (%s, %d slots)", prefix, cfg.scenario, recorder.runs[prefix][0])
                return True
        except Exception as e:  # noqa: BLE001 - a config we cannot get is logged, not fatal
            log.warning("record: no config from %s: %s", keys.config, e)
        return False

    def config_worker() -> None:
        """One thread asks every building, in turn, until each answers or its time is up (not one thread
        per building: a flood of made-up buildings must not make thousands)."""
        while True:
            prefix, deadline = asks.get()
            if prefix is None or node.stop:
                return
            if not ask_config(prefix) and time.monotonic() < deadline:
                if asks.empty():
                    node.stop.wait(0.25)
                asks.put((prefix, deadline))

    asked: set[str] = set()

    def ask(building: str) -> None:
        if building not in asked:
            asked.add(building)
            asks.put((f"cotwin/{site}/{building}", time.monotonic() + config_wait_s))

    def admitted(building: str) -> bool:
        if building in accepted:
            return True
        if buildings is None and len(accepted) < max_buildings:
            accepted.add(building)
            guards[building] = SlotGuard(DEFAULT_WINDOW)
            return True
        if building not in refused_names and len(refused_names) < 64:
            refused_names.add(building)
            log.warning("record: messages for building %r refused (%s)", building[:64],
                        "not configured" if buildings is not None else f"more than {max_buildings} buildings")
        return False

    def _valid(item, info) -> bool:
        """Whether a payload decodes at all (no context): what does not is rejected at once, not held."""
        try:
            decode(item.payload, kind=info.kind, site=info.site, building=info.building, explain=False)
            return True
        except MessageError:
            return False

    def handle(item, info) -> None:
        prefix = f"cotwin/{info.site}/{info.building}"
        zones = recorder.zone_names.get(prefix)  # known once the building's config is in
        slots, horizon = recorder.runs.get(prefix, (None, None))
        msg = node.decode(item, n_zones=len(zones) if zones else None, slots=slots, horizon=horizon)
        if msg is None:
            recorder.rejected_payload(item.key, item.payload, node.counters.last_error.get(info.label, "invalid"))
            return
        if node.admit(guards[info.building], info.label, msg, lead=info.kind == "measurement",
                      same_ok=info.kind == "diagnostics") is None:
            return
        recorder.message(item.key, item.payload, msg)

    def release(building: str, until: float | None = None) -> None:
        q = held.get(building, ())
        while q and (until is None or time.perf_counter() < until):
            it = q.popleft()
            handle(it, parse_key(it.key))
        if not q:
            held.pop(building, None)
            held_since.pop(building, None)

    for b in accepted:
        guards[b] = SlotGuard(DEFAULT_WINDOW)
    worker = threading.Thread(target=config_worker, daemon=True, name="record-config")
    with node:
        worker.start()
        node.subscribe(f"cotwin/{site}/**")

        def on_token(sample) -> None:
            info = parse_key(str(sample.key_expr))
            if info is not None and (info.building == SITE_BUILDING or admitted(info.building)):
                recorder.liveliness(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
                if info.role in PLANT_ROLES and info.building != SITE_BUILDING and \
                        sample.kind == zenoh.SampleKind.PUT:
                    ask(info.building)  # the plant is up: its config can be asked before its first message

        live = node.session.liveliness().declare_subscriber(f"cotwin/{site}/**", on_token, history=True)
        t0 = time.perf_counter()
        t_stop = None
        while True:
            if node.stop:
                t_stop = t_stop or time.perf_counter()
                if (not len(node.inbox) and not held) or time.perf_counter() - t_stop > drain_s:
                    break
            for b in list(held):  # a building's held messages go on once its config is in (or will not come)
                if f"cotwin/{site}/{b}" in recorder.runs or node.stop or \
                        time.monotonic() - held_since[b] > config_wait_s:
                    if f"cotwin/{site}/{b}" not in recorder.runs and b not in no_config:
                        no_config.add(b)
                        log.warning("record: no config from %s within %.0f s: recording its messages unchecked "
                                    "against the run", b, config_wait_s)
                    release(b, t_stop + drain_s if t_stop is not None else None)
            item = node.inbox.get(0.2)
            if item is None:
                continue
            info = parse_key(item.key)
            if info is None or info.building == SITE_BUILDING:  # a wildcard, a foreign key: decode counts it
                node.decode(item)
                continue
            if not admitted(info.building):
                node.counters.received[info.label] += 1
                node.counters.ignore(info.label, "unknown_building", node.role, info.building[:64])
                stats["unknown_buildings"] = len(refused_names)
                continue
            if info.kind in ("alive", "config"):  # tokens and config answers never come as puts
                node.counters.received[info.label] += 1
                node.counters.ignore(info.label, f"put_on_{info.kind}", node.role)
                continue
            b = info.building
            if f"cotwin/{site}/{b}" not in recorder.runs and b not in no_config and _valid(item, info):
                # before its config the recorder cannot tell the plant's messages from near misses (zones,
                # horizon, slots of the run unknown): they wait for it, a bounded backlog
                ask(b)
                q = held.setdefault(b, collections.deque())
                held_since.setdefault(b, time.monotonic())
                if len(q) >= HOLD_MAX:
                    q.popleft()
                    node.counters.ignore(info.label, "over_capacity", node.role, f"{b}: waiting for its config")
                q.append(item)
                continue
            if b in held and f"cotwin/{site}/{b}" in recorder.runs:  # its config came in a moment ago: what
                release(b)                                                 # waited goes first, in order
            handle(item, info)
        stats["dropped_at_exit"] = sum(len(held.pop(b)) for b in list(held))  # the drain's time ran out
        stats["no_config"] = sorted(no_config)
        stats["dropped_at_exit"] += node.inbox.discard()
        asks.put((None, 0.0))
        worker.join(2.0)
        live.undeclare()
        recorder.close()
    total = sum(recorder.counts.values())
    log.info("record: %d messages in %.1f s into %s", total, time.perf_counter() - t0, path)
    out = {"path": str(path), "messages": total, "counts": dict(recorder.counts), "rejected": dict(recorder.rejected),
           "dropped": node.inbox.dropped, "counters": node.counters.as_dict(), "buildings": sorted(accepted),
           **stats}
    if summary:
        Path(summary).parent.mkdir(parents=True, exist_ok=True)
        Path(summary).write_text(json.dumps(out))
    return out
