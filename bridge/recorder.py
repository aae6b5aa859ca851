"""``cotwin record``: every message on ``cotwin/<site>/**`` into one Rerun recording (``.rrd``), and, with
``--serve``, a live stream that a Rerun viewer (native or web) opens while the run goes on.

Layout of the recording (``<b>`` is ``cotwin/<site>/<building>``; the plotted paths and their colours are
defined in :mod:`bridge.blueprint`):

- ``<b>/<kind>/raw``: the exact JSON payload of every valid message, as a TextDocument (replay and
  inspect rebuild the messages from these); ``<b>/<kind>/rejected``: a TextLog line per payload that
  failed validation (its reason and first 200 bytes).
- plotted signals, one entity per zone where there is one value per zone: readings, the estimate and its
  +-2 sigma band, the truth, the comfort band, outdoor temperature, humidity (zones and outdoors, where
  the plant sends it, and each zone's relative humidity), power flows (slot means, stamped at
  the slot's start and drawn as steps), SOC in %, prices, commands, disturbances, the controller's and
  estimator's numeric diagnostics (``<b>/diagnostics/<role>/<name>[/<zone>]``), the latest plan over the
  horizon drawn against hours ahead (``<b>/diagnostics/controller/plan/<group>``), the price forecast.
- ``<b>/events/<topic>`` (TextLog with levels) and ``<b>/status/<lane>`` (state lanes) from
  :mod:`bridge.events`; ``<b>/kpi/*``: running totals (cost, discomfort, grid import) for the site view.
- ``<b>/config/raw`` (static): the twin's answer to the config query.

Every entity is on two timelines: ``sim_time``, the site's wall clock as a timestamp (the run's date and
time of day; Rerun labels it UTC, the figures are the site's local time), and ``slot``. Series names and
colours are logged once, statically, when an entity first appears; the default blueprint is rebuilt from
what has been logged whenever that adds a panel (:func:`bridge.blueprint.build_blueprint`).
"""

from __future__ import annotations

import collections
import datetime as dt
import errno
import json
import logging
import math
import queue
import socket
import threading
import time
import urllib.parse
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import rerun as rr
import zenoh

from twin.kpi import band_violation_integral_kh, band_violation_k

from . import blueprint as bp
from .blueprint import BARS, PLOT2D, ROLE, SCALARS, STATE, TEXT, E, Logged
from .events import LANES, BuildingEvents, Event, State
from .keys import DRAIN_S, MAX_BUILDINGS, SITE_BUILDING, STOP_GRACE_S, Keys, check_id, parse_key
from .messages import ConfigMsg, MessageError, decode
from .session import PLANT_ROLES, NodeBase, SlotGuard

__all__ = ["run_recorder", "Recorder", "default_recording_path", "APPLICATION_ID", "DEFAULT_GRPC_PORT",
           "DEFAULT_WEB_PORT", "resolve_port", "viewer_urls", "LiveStream"]

log = logging.getLogger("cotwin.record")

APPLICATION_ID = "cotwin"
DEFAULT_GRPC_PORT = 9876
"""Rerun's own default: ``rerun --connect`` with no URL connects here."""
DEFAULT_WEB_PORT = 9090
#: the blueprint is sent again (when what is logged adds a panel) at most this often [s]
BLUEPRINT_MIN_INTERVAL_S = 5.0
#: how long log calls are batched before they go to the file and the live stream [s]
BATCH_S = 0.5


def default_recording_path(stem: str = "cotwin") -> Path:
    stamp = dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path("recordings") / f"{stem}-{stamp}.rrd"


# ---------------------------------------------------------------------------------------------
# the live stream: ports, URLs
def _port_free(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError as e:
            if e.errno in (errno.EADDRINUSE, errno.EACCES):
                return False
            raise
    return True


def _any_free_port(host: str) -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def resolve_port(host: str, port: int | None, default: int, what: str) -> tuple[int, str | None]:
    """The port to serve ``what`` on, and a note when it is not the default.

    ``port`` None: the default if it is free, else any free port (the note says so); 0: any free port;
    an explicit port that is taken is an error (``ValueError`` naming it).
    """
    if port is None:
        if _port_free(host, default):
            return default, None
        chosen = _any_free_port(host)
        return chosen, f"port {default} is in use (a Rerun viewer or another run?): {what} on port {chosen} instead"
    if port == 0:
        return _any_free_port(host), None
    if not 0 < port < 65536:
        raise ValueError(f"{what} port must be in 1..65535 (or 0 for any free port), got {port}")
    if not _port_free(host, port):
        raise ValueError(f"{what}: port {port} on {host} is in use (a Rerun viewer or another run?); choose "
                         "another, or 0 for any free port")
    return port, None


def viewer_urls(grpc_bind: str, grpc_port: int, web_port: int | None) -> dict[str, str]:
    """What to open: the gRPC URL for ``rerun URL`` and, if the web viewer is hosted, its http address."""
    host = "127.0.0.1" if grpc_bind in ("0.0.0.0", "127.0.0.1", "") else grpc_bind
    grpc = f"rerun+http://{host}:{grpc_port}/proxy"
    out = {"grpc": grpc, "native": f"rerun {grpc}"}
    if web_port is not None:
        out["web"] = f"http://{host}:{web_port}/?url={urllib.parse.quote(grpc, safe='')}"
    return out


class LiveStream:
    """Where the live stream is served (resolved ports) and what a viewer opens."""

    def __init__(self, grpc_bind: str = "127.0.0.1", grpc_port: int | None = None, web: bool = True,
                 web_port: int | None = None):
        self.grpc_bind = grpc_bind
        self.notes: list[str] = []
        self.grpc_port, note = resolve_port(grpc_bind, grpc_port, DEFAULT_GRPC_PORT, "live viewer stream")
        if note:
            self.notes.append(note)
        self.web_port = None
        if web:  # Rerun hosts its web viewer on every interface
            self.web_port, note = resolve_port("0.0.0.0", web_port, DEFAULT_WEB_PORT, "web viewer")
            if note:
                self.notes.append(note)
        self.urls = viewer_urls(grpc_bind, self.grpc_port, self.web_port)

    def argv(self) -> list[str]:
        """The ``cotwin record`` options that serve exactly here."""
        out = ["--serve", "--grpc-bind", self.grpc_bind, "--grpc-port", str(self.grpc_port)]
        return out + (["--web-port", str(self.web_port)] if self.web_port is not None else ["--no-web"])

    def describe(self) -> str:
        lines = [f"live view: {self.urls['native']}"]
        if "web" in self.urls:
            lines.append(f"       or: {self.urls['web']} (web viewer)")
        return "\n".join(self.notes + lines)


def _wait_listening(host: str, port: int, timeout_s: float = 3.0) -> bool:
    target = "127.0.0.1" if host in ("0.0.0.0", "") else host
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            with socket.create_connection((target, port), timeout=0.5):
                return True
        except OSError:
            time.sleep(0.05)
    return False


# ---------------------------------------------------------------------------------------------
def _r(v, nd: int = 2) -> float:
    """A plotted value, rounded for tooltips (the raw payloads keep every digit); None -> NaN."""
    if v is None:
        return math.nan
    v = float(v)
    return round(v, nd) if math.isfinite(v) else math.nan


def power_series(val) -> dict[str, float | None]:
    """The plotted power flows (:data:`bridge.blueprint.POWER_SERIES`) from a getter of meter names."""
    imp, exp = val("grid_import_kw"), val("grid_export_kw")
    return {"grid": None if imp is None or exp is None else imp - exp, "pv": val("pv_available_kw"),
            "battery": val("battery_kw"), "generator": val("dg_kw"), "hvac": val("hvac_kw"),
            "other": val("non_hvac_kw")}


def _timestamp(iso: str) -> dt.datetime:
    """The site's wall clock as a timestamp (an offset, if any, is dropped: the axis reads local time)."""
    return dt.datetime.fromisoformat(iso).replace(tzinfo=dt.UTC)


class _Building:
    """Per building: what is logged, the events, the running totals, the latest forecast band."""

    def finished_truth_slot(self, t) -> bool:
        """Whether this truth closes the run (it follows the last slot): its steps need an end point."""
        return self.last_slot_index is not None and t.slot == self.last_slot_index + 1

    def __init__(self, prefix: str):
        self.logged = Logged(prefix)
        self.events: BuildingEvents | None = None
        self.last_time: tuple[int, dt.datetime] | None = None
        self.cost_rs = 0.0
        self.discomfort_kh = 0.0
        self.grid_import_kwh = 0.0
        self.held: np.ndarray | None = None  # last valid reading per zone
        self.band: tuple[list[float], list[float]] | None = None  # the latest forecast's comfort band
        self.finished = False
        self.slots_seen = 0  # measurements so far
        self.last_slot_index: int | None = None  # the run's last slot (from the config), to close the steps
        self.pending: list = []  # events and states from before the first message


class Recorder:
    """Turns decoded messages into Rerun log calls (one recording stream, a file and optionally a live
    stream)."""

    def __init__(self, path: str | Path, live: LiveStream | None = None, recording_id: str | None = None):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=recording_id or f"cotwin-{time.time_ns()}",
                                      batcher_config=rr.ChunkBatcherConfig(flush_tick=dt.timedelta(seconds=BATCH_S)))
        sinks = [rr.FileSink(str(self.path))]
        self.live = live
        if live is not None:
            sinks.append(rr.GrpcServerSink(bind_ip=live.grpc_bind, port=live.grpc_port))
        self.rec.set_sinks(*sinks)
        if live is not None:
            if not _wait_listening(live.grpc_bind, live.grpc_port):
                raise RuntimeError(f"the live viewer stream could not listen on {live.grpc_bind}:{live.grpc_port}")
            if live.web_port is not None:
                rr.serve_web_viewer(web_port=live.web_port, open_browser=False, connect_to=live.urls["grpc"])
        self.buildings: dict[str, _Building] = {}
        self.zone_names: dict[str, list[str]] = {}
        self.runs: dict[str, tuple[int, int]] = {}  # building prefix -> (slots of the run, forecast horizon)
        self.counts: dict[str, int] = {}
        self.rejected: dict[str, int] = {}
        self.lock = threading.Lock()
        self._signature = None
        self._now = dt.datetime(1970, 1, 1, tzinfo=dt.UTC)
        self._blueprint_due = False
        self._blueprint_sent_at = -math.inf
        self._style_done: set[str] = set()
        self._closed = False

    # -- bookkeeping
    def _building(self, prefix: str) -> _Building:
        b = self.buildings.get(prefix)
        if b is None:
            b = self.buildings[prefix] = _Building(prefix)
        return b

    def _zones(self, b: _Building, n: int) -> list[str]:
        names = self.zone_names.get(b.logged.prefix)
        if names is None or len(names) != n:
            names = [f"z{i + 1}" for i in range(n)]
        if b.logged.zones != names:
            b.logged.zones = list(names)
        if b.events is None:
            b.events = BuildingEvents(b.logged.name, names)
        return names

    def _send_blueprint(self, force: bool = False) -> None:
        """Send the layout of what has been logged if it changed: not before every building has shown its
        first two complete slots, then at most every :data:`BLUEPRINT_MIN_INTERVAL_S` (a blueprint is as large
        as a few slots of data), and at the end."""
        shown = sorted((b.logged for p, b in self.buildings.items() if not p.endswith(f"/{SITE_BUILDING}")),
                       key=lambda lg: lg.prefix)
        if not shown:
            return
        ready = all(b.slots_seen >= 3 for p, b in self.buildings.items() if not p.endswith(f"/{SITE_BUILDING}"))
        now = time.monotonic()
        if not force and (not ready or now - self._blueprint_sent_at < BLUEPRINT_MIN_INTERVAL_S):
            self._blueprint_due = True
            return
        root = bp.build_root(shown)
        sig = bp.signature(root)
        self._blueprint_due = False
        if sig != self._signature:
            self._signature = sig
            self._blueprint_sent_at = now
            self.rec.send_blueprint(bp.build_blueprint(shown, root))

    def _time(self, slot: int, when: dt.datetime) -> None:
        self.rec.set_time(bp.SLOT_TIMELINE, sequence=int(slot))
        self.rec.set_time(bp.TIMELINE, timestamp=when)
        self._now = when

    def _at(self, b: _Building, msg, previous_slot: bool = False) -> None:
        when = _timestamp(msg.sim_time)
        if previous_slot:
            self._time(max(msg.slot - 1, 0), when - dt.timedelta(seconds=msg.slot_s))
        else:
            self._time(msg.slot, when)

    def _log(self, b: _Building, rel: str, kind: str, archetype, static: bool = False) -> None:
        b.logged.kinds.setdefault(rel, kind)
        self.rec.log(b.logged.abs(rel)[1:], archetype, static=static)

    def _styled(self, b: _Building, rel: str, style) -> bool:
        """Log the static style of ``rel`` once; False if it was already there."""
        key = b.logged.abs(rel) + "#style"
        if key in self._style_done:
            return False
        self._style_done.add(key)
        self.rec.log(b.logged.abs(rel)[1:], style, static=True)
        return True

    def _points(self, b: _Building, rel: str, value, name: str, colour, nd: int = 2) -> None:
        """A reading: a dot per slot (Scalars, styled as points)."""
        self._styled(b, rel, rr.SeriesPoints(colors=[colour], names=[name], marker_sizes=[2.5]))
        self._log(b, rel, SCALARS, rr.Scalars([_r(value, nd)]))

    def _lines(self, b: _Building, rel: str, values, names: list[str], colours, unit: str, *, step: bool = False,
               width: float = 1.5, nd: int = 2, variances=None) -> None:
        """Series drawn as lines (steps for slot means and held values), with their unit in tooltips and
        legends; ``variances`` draw a band of one square root of them either side."""
        vals = [_r(v, nd) for v in (values if isinstance(values, (list, tuple)) else [values])]
        self._styled(b, rel, rr.Measurements.from_fields(
            colors=colours, names=names, units=[unit] * len(names), widths=[width] * len(names),
            interpolation_mode="StepAfter" if step else None))
        if variances is None:
            self._log(b, rel, SCALARS, rr.Measurements.from_fields(values=vals))
        else:
            self._log(b, rel, SCALARS, rr.Measurements.from_fields(values=vals, variances=variances))

    def _emit(self, b: _Building, msg, items: list[Event | State]) -> None:
        """Log events and state changes at the message's time (or the building's latest); before the
        building's first message they wait for it (the time axis starts there)."""
        if msg is None and b.last_time is None:
            b.pending.extend(items)
            return
        for it in items:
            if msg is not None:
                self._at(b, msg, it.previous_slot)
            else:
                self._time(*b.last_time)
            if isinstance(it, Event):
                text = f"{self._now:%H:%M} {it.text}"
                self._log(b, f"{E.EVENTS}/{it.topic}", TEXT, rr.TextLog(text, level=it.level))
            else:
                rel = f"{E.STATUS}/{it.lane}"
                lane = it.lane.split("/")[0]
                if lane in LANES:
                    self._styled(b, rel, rr.StateConfiguration(values=[v for v, _ in LANES[lane]],
                                                               labels=[v for v, _ in LANES[lane]],
                                                               colors=[c for _, c in LANES[lane]]))
                self._log(b, rel, STATE, rr.StateChange(state=it.value))
        if msg is not None:
            self._at(b, msg)

    # -- entry points (thread-safe)
    def rejected_payload(self, key: str, payload: bytes, reason: str) -> None:
        with self.lock:
            self.rejected[key] = self.rejected.get(key, 0) + 1
            info = parse_key(key)
            prefix = f"cotwin/{info.site}/{info.building}" if info else None
            b = self.buildings.get(prefix) if prefix else None
            if b is not None and b.last_time is not None:
                self._time(*b.last_time)
            text = payload[:200].decode("utf-8", errors="replace")
            self.rec.log(f"{key}/rejected", rr.TextLog(f"{reason} | {text}", level="WARN"))
            if b is not None and b.events is not None:
                self._emit(b, None, b.events.rejected_by_recorder(info.label, reason))

    def dropped(self, n_new: int, total: int) -> None:
        with self.lock:
            for b in self.buildings.values():
                if b.events is not None:
                    self._emit(b, None, b.events.dropped_by_recorder(n_new, total))

    def liveliness(self, key: str, alive: bool) -> None:
        info = parse_key(key)
        if info is None or info.kind != "alive" or info.building == SITE_BUILDING:
            return
        with self.lock:
            b = self._building(f"cotwin/{info.site}/{info.building}")
            if b.events is None:
                b.events = BuildingEvents(b.logged.name, b.logged.zones)
            self._emit(b, None, b.events.liveliness(info.role, alive))

    def config(self, prefix: str, payload: bytes, cfg: ConfigMsg) -> None:
        with self.lock:
            self.zone_names[prefix] = list(cfg.zone_names)
            self.runs[prefix] = (len(cfg.dates) * (86_400 // cfg.slot_s), cfg.horizon)
            self.rec.log(f"{prefix}/config/raw", rr.TextDocument(payload.decode(), media_type="application/json"),
                         static=True)
            dates = list(cfg.dates)
            self.rec.send_recording_name(f"{cfg.scenario} {dates[0] if dates else ''}".strip())
            b = self._building(prefix)
            if dates:
                b.last_slot_index = len(dates) * (86_400 // max(cfg.slot_s, 1)) - 1

    def message(self, key: str, payload: bytes, msg) -> bool:
        """Record a decoded message; False (logged and counted as rejected) if recording it failed: a
        payload never stops the recorder."""
        with self.lock:
            try:
                self._message(key, payload, msg)
                self._send_blueprint()
                return True
            except Exception as e:  # noqa: BLE001 - a message that validates but cannot be drawn
                log.warning("record: could not record a message on %s: %s: %s", key, type(e).__name__, e)
                self.rejected[key] = self.rejected.get(key, 0) + 1
                self.rec.log(f"{key}/rejected", rr.TextLog(f"could not record it: {type(e).__name__}: {e}",
                                                            level="WARN"))
                return False

    def flush(self) -> None:
        with self.lock:
            self.rec.flush()

    def _message(self, key: str, payload: bytes, msg) -> None:
        info = parse_key(key)
        prefix = f"cotwin/{info.site}/{info.building}"
        b = self._building(prefix)
        self.counts[key] = self.counts.get(key, 0) + 1
        now = (msg.slot, _timestamp(msg.sim_time))
        if b.last_time is None or now[1] >= b.last_time[1]:  # the building's latest time: a late message of an
            b.last_time = now                                 # earlier slot does not take it back
        if b.pending:
            pending, b.pending = b.pending, []
            self._emit(b, None, pending)
        self._at(b, msg)
        self.rec.log(f"{key}/raw", rr.TextDocument(payload.decode(), media_type="application/json"))
        kind = info.kind
        if kind == "measurement":
            self._measurement(b, msg)
        elif kind == "estimate":
            self._estimate(b, msg)
        elif kind == "truth":
            self._truth(b, msg)
        elif kind == "command":
            self._command(b, msg)
        elif kind == "forecast":
            self._forecast(b, msg)
        elif kind == "diagnostics":
            self._diagnostics(b, msg)

    # -- per kind
    def _measurement(self, b: _Building, m) -> None:
        b.slots_seen += 1
        zones = self._zones(b, len(m.zone_temperature_c))
        for z, v in zip(zones, m.zone_temperature_c, strict=True):
            self._points(b, f"{E.READING}/{z}", v, "reading", ROLE.READING)
        self._lines(b, E.COMFORT, [m.comfort_lower_c, m.comfort_upper_c], ["comfort lower", "comfort upper"],
                    [ROLE.COMFORT] * 2, "C", step=True)
        self._points(b, E.OUTDOOR, m.outdoor_temperature_c, "outdoor reading", ROLE.READING)
        self._humidity(b, zones, m)
        if m.soc is not None:
            self._points(b, E.SOC, 100.0 * m.soc, "SOC reading", ROLE.READING, nd=1)
        self._lines(b, E.PRICE, [m.price_rs_per_kwh, m.sell_price_rs_per_kwh], ["buy", "sell"],
                    [ROLE.BUY, ROLE.SELL], "Rs/kWh", step=True)
        ls = m.last_slot
        if ls is not None:
            self._at(b, m, previous_slot=True)  # slot means: from the start of the slot they cover
            self._power(b, ls)
            if m.final:  # the closing measurement also ends the last step
                self._at(b, m)
                self._power(b, ls)
            self._at(b, m)
        self._totals(b, m, ls)
        self._emit(b, m, b.events.measurement(m))
        if m.final:
            b.finished = True
            self.rec.flush()

    def _humidity(self, b: _Building, zones: list[str], m) -> None:
        """Humidity readings (optional on the wire) in g/kg, and each zone's relative humidity from its
        humidity and temperature readings (none in a slot without a temperature reading)."""
        if m.outdoor_humidity_kg_kg is not None:
            self._points(b, E.OUTDOOR_HUMIDITY, 1e3 * m.outdoor_humidity_kg_kg, "outdoor humidity reading",
                         ROLE.READING)
        if m.zone_humidity_kg_kg is None:
            return
        from twin.moisture import relative_humidity

        for i, (z, w, t) in enumerate(zip(zones, m.zone_humidity_kg_kg, m.zone_temperature_c, strict=True)):
            colour = bp.zone_colour(i)
            self._lines(b, f"{E.HUMIDITY}/{z}", 1e3 * w, [f"{z} humidity"], [colour], "g/kg")
            if t is not None:
                self._lines(b, f"{E.RH}/{z}", 100.0 * float(relative_humidity(t, w)), [f"{z} RH"], [colour], "%",
                            nd=1)

    def _power(self, b: _Building, ls, truth: bool = False) -> None:
        """The slot means of the power flows, measured (``last_slot`` of a measurement) or true (``last_slot``
        of the truth, a dict), drawn as steps from the slot's start."""
        def val(name):
            v = ls.get(name) if isinstance(ls, dict) else getattr(ls, name, None)
            return v if isinstance(v, (int, float)) and not isinstance(v, bool) else None

        values = power_series(val)
        root = E.POWER_TRUTH if truth else E.POWER
        for key, label, colour in bp.POWER_SERIES:
            if values[key] is not None:
                name = label.split(" [")[0]
                if truth:
                    self._lines(b, f"{root}/{key}", values[key], [f"{name} truth"], [ROLE.TRUTH], "kW", step=True,
                                width=1.0)
                else:
                    self._lines(b, f"{root}/{key}", values[key], [name], [colour], "kW", step=True, width=2.0)

    def _totals(self, b: _Building, m, ls) -> None:
        """Running totals for the site overview: billed cost, grid import, discomfort from the readings."""
        slot_h = m.slot_s / 3600.0
        if ls is not None and ls.cost_rs is not None:
            b.cost_rs += ls.cost_rs
        if ls is not None and ls.grid_import_kw is not None:
            b.grid_import_kwh += ls.grid_import_kw * slot_h
        t = np.array([np.nan if v is None else v for v in m.zone_temperature_c], float)
        if b.held is not None and b.held.shape != t.shape:
            b.held = None  # another number of zones than before (the building's config was not in yet)
        start = b.held
        held = t.copy() if b.held is None else np.where(np.isnan(t), b.held, t)
        b.held = held
        lo = ls.comfort_lower_c if ls is not None and ls.comfort_lower_c is not None else m.comfort_lower_c
        hi = ls.comfort_upper_c if ls is not None and ls.comfort_upper_c is not None else m.comfort_upper_c
        if start is not None and ls is not None:
            # the readings' discomfort, T linear within the slot (inspect's measured tdis, slot by slot)
            b.discomfort_kh += float(np.nansum(band_violation_integral_kh(start, held, lo, hi, slot_h)))
        worst = band_violation_k(held, m.comfort_lower_c, m.comfort_upper_c)
        self._at(b, m)
        colour = bp.building_colour(sorted(self.buildings).index(b.logged.prefix))
        for key, value, unit in (("cost_rs", b.cost_rs, "Rs"), ("discomfort_kh", b.discomfort_kh, "K h"),
                                 ("grid_import_kwh", b.grid_import_kwh, "kWh"),
                                 ("worst_zone_k", float(np.nanmax(worst)) if np.isfinite(worst).any() else None, "K")):
            self._lines(b, f"{E.KPI}/{key}", value, [b.logged.name], [colour], unit, width=2.0)

    def _estimate(self, b: _Building, e) -> None:
        zones = self._zones(b, len(e.zone_temperature_c))
        for i, (z, t) in enumerate(zip(zones, e.zone_temperature_c, strict=True)):
            var = e.covariance[i][i] if i < len(e.covariance) else 0.0
            # the band of a Measurements series is one square root of its variance wide: (2 sigma)^2 draws +-2 sigma
            self._lines(b, f"{E.ESTIMATE}/{z}", t, ["estimate +- 2 sigma"], [ROLE.ESTIMATE], "C", width=2.0,
                        variances=[4.0 * max(var, 0.0)])
            self._lines(b, f"{E.DISTURBANCE}/{z}", e.disturbance_kw[i], ["disturbance estimate"], [ROLE.ESTIMATE],
                        "kW", nd=3)
        k = 2 * len(zones)
        svar = 1e4 * e.covariance[k][k] if k < len(e.covariance) else 0.0
        self._lines(b, E.SOC_ESTIMATE, 100.0 * e.soc, ["SOC estimate +- 2 sigma"], [ROLE.ESTIMATE], "%", width=2.0,
                    nd=1, variances=[4.0 * max(svar, 0.0)])

    def _truth(self, b: _Building, t) -> None:
        zones = self._zones(b, len(t.zone_temperature_c))
        for z, v in zip(zones, t.zone_temperature_c, strict=True):
            self._lines(b, f"{E.TRUTH}/{z}", v, ["truth"], [ROLE.TRUTH], "C")
        self._lines(b, E.SOC_TRUTH, 100.0 * t.soc, ["SOC truth"], [ROLE.TRUTH], "%", nd=1)
        self._lines(b, E.OUTDOOR_TRUTH, t.outdoor_temperature_c, ["outdoor truth"], [ROLE.TRUTH], "C")
        if t.last_slot:  # the true slot means, beside the meters' readings
            self._at(b, t, previous_slot=True)
            self._power(b, t.last_slot, truth=True)
            if t.slot > 0 and b.finished_truth_slot(t):
                self._at(b, t)
                self._power(b, t.last_slot, truth=True)
            self._at(b, t)

    def _command(self, b: _Building, c) -> None:
        zones = self._zones(b, len(c.flow_kg_s))
        for i, (z, f) in enumerate(zip(zones, c.flow_kg_s, strict=True)):
            self._lines(b, f"{E.FLOW}/{z}", f, ["airflow command"], [bp.zone_colour(i)], "kg/s", step=True, nd=3)
        self._lines(b, E.BATTERY_CMD, c.battery_kw, ["battery command"], [ROLE.COMMAND], "kW", step=True, width=1.0)
        self._lines(b, E.DG_CMD, c.dg_kw, ["generator command"], [ROLE.COMMAND], "kW", step=True, width=1.0)

    def _forecast(self, b: _Building, f) -> None:
        prices = np.asarray(f.price_rs_per_kwh, float)
        hours = np.arange(len(prices)) * f.slot_s / 3600.0
        self._log(b, E.FORECAST_PRICE, BARS, rr.BarChart(np.round(prices, 2), abscissa=hours, color=ROLE.BUY))
        b.band = (list(f.comfort_lower_c), list(f.comfort_upper_c))

    def _diagnostics(self, b: _Building, d) -> None:
        role, data = d.role, d.data
        if b.events is None and b.logged.zones:
            b.events = BuildingEvents(b.logged.name, b.logged.zones)
        if b.events is not None:
            self._emit(b, d, b.events.diagnostics(role, data))
        flat = {k: v for k, v in data.items() if k not in ("diagnostics", "estimator_diagnostics")}
        for inner in ("diagnostics", "estimator_diagnostics"):
            if isinstance(data.get(inner), dict):
                flat.update(data[inner])
        zones = b.logged.zones
        plans: dict[str, list] = {}
        for name, v in flat.items():
            if name in bp.NOT_PLOTTED:
                continue
            if isinstance(v, bool):
                continue  # flags: the event log says when they change
            if isinstance(v, (int, float)):
                self._lines(b, E.diag(role, name), v, [name], [bp.diagnostic_colour(name)], bp.unit_of(name), nd=3)
            elif name.endswith("_plan") and isinstance(v, list) and v:
                plans[name] = v
            elif isinstance(v, list) and zones and len(v) in (len(zones), len(zones) + 1) and \
                    all(x is None or (isinstance(x, (int, float)) and not isinstance(x, bool)) for x in v):
                names = list(zones) + ["soc"]
                for z, x in zip(names, v, strict=False):
                    self._lines(b, f"{E.diag(role, name)}/{z}", x, [f"{name} {z}"], [ROLE.ESTIMATE], bp.unit_of(name),
                                nd=3)
        if plans and role == "controller":
            self._plans(b, d, plans)

    # -- the plan over the horizon, drawn against hours ahead
    def _plans(self, b: _Building, d, plans: dict[str, list]) -> None:
        slot_h = d.slot_s / 3600.0
        groups: dict[str, list[tuple[str, tuple, np.ndarray, bool]]] = {}
        zones = b.logged.zones
        for name, v in plans.items():
            try:
                arr = np.asarray([[np.nan if x is None else x for x in row] if isinstance(row, list)
                                  else (np.nan if row is None else row) for row in v], float)
            except (TypeError, ValueError):
                continue
            label = name[: -len("_plan")].replace("_", " ")
            if arr.ndim == 2 and name.startswith("zone_temperature"):
                for i in range(arr.shape[1]):
                    z = zones[i] if i < len(zones) else f"{i + 1}"
                    groups.setdefault("temperature", []).append((z, bp.zone_colour(i), arr[:, i], False))
            elif arr.ndim == 1 and name.startswith("soc"):
                groups.setdefault("soc", []).append(("SOC", ROLE.ESTIMATE, 100.0 * arr, False))
            elif arr.ndim == 1:
                colour = {"battery": (46, 160, 67), "grid import": (214, 69, 65), "dg": (160, 110, 70),
                          "generator": (160, 110, 70)}.get(label, bp.zone_colour(len(groups.get("power", []))))
                groups.setdefault("power", []).append((label, colour, arr, True))
        for group, series in groups.items():
            band = b.band if group == "temperature" else None
            self._plot2d(b, f"{E.PLAN}/{group}", series, slot_h, bp.PLAN_GROUPS[group], band)

    def _plot2d(self, b: _Building, rel: str, series, slot_h: float, unit: str, band) -> None:
        """Lines against hours ahead in a 2D view (:data:`bridge.blueprint.PLOT2D_SIZE`), with grid lines,
        tick labels in the margins and each line's name at its end (pushed apart so that none overlap)."""
        width, height = bp.PLOT2D_SIZE
        n = max(len(v) for _, _, v, _ in series)
        horizon_h = max((n - (0 if series[0][3] else 1)) * slot_h, slot_h)
        ys = [v[np.isfinite(v)] for _, _, v, _ in series]
        if band is not None:
            ys += [np.asarray(band[0], float), np.asarray(band[1], float)]
        ys = [y for y in ys if y.size]
        if not ys:
            return
        lo, hi = float(min(y.min() for y in ys)), float(max(y.max() for y in ys))
        ticks = bp.nice_ticks(lo, hi, 5)
        lo, hi = min(lo, ticks[0]), max(hi, ticks[-1])
        span = hi - lo if hi > lo else 1.0

        def xy(x_h, y):
            return [x_h / horizon_h * width, -(y - lo) / span * height]

        def strip(values, step: bool):
            pts = []
            for j, y in enumerate(values):
                if not math.isfinite(y):
                    continue
                pts.append(xy(j * slot_h, y))
                if step:
                    pts.append(xy((j + 1) * slot_h, y))
            return pts

        strips, colours, radii, ends = [], [], [], []
        if band is not None:
            for edge in band:
                strips.append(strip(np.asarray(edge, float)[: int(round(horizon_h / slot_h))], True))
                colours.append(ROLE.COMFORT)
                radii.append(0.2)
        for label, colour, values, step in series:
            pts = strip(values, step)
            if len(pts) < 2:
                continue
            strips.append(pts)
            colours.append(colour)
            radii.append(0.35)
            ends.append((pts[-1][1], label, colour))
        self._log(b, f"{rel}/lines", PLOT2D, rr.LineStrips2D(strips, colors=colours, radii=radii, draw_order=10.0))
        if ends:  # names at the right margin, in order, at least GAP apart
            gap, placed = 3.2, []
            for y, label, colour in sorted(ends, key=lambda e: e[0]):  # from the top (the most negative y) down
                y = max(y, placed[-1][0] + gap) if placed else y
                placed.append((y, label, colour))
            self._log(b, f"{rel}/labels", PLOT2D, rr.Points2D([[width + 3.0, y] for y, _, _ in placed],
                                                             labels=[lbl for _, lbl, _ in placed],
                                                             colors=[c for _, _, c in placed], radii=0.01,
                                                             show_labels=True))
        x_ticks = [x for x in bp.nice_ticks(0.0, horizon_h, 5) if x <= horizon_h + 1e-9]
        grid = [[xy(0.0, t), xy(horizon_h, t)] for t in ticks] + [[xy(x, lo), xy(x, hi)] for x in x_ticks]
        self._log(b, f"{rel}/axes/grid", PLOT2D, rr.LineStrips2D(grid, colors=[(110, 110, 110)] * len(grid),
                                                                radii=0.06, draw_order=1.0))
        pos = [[-8.0, xy(0, t)[1]] for t in ticks] + [[xy(x, lo)[0], 5.0] for x in x_ticks]
        labels = [f"{t:g} {unit.strip('[]')}" for t in ticks] + [f"+{x:g} h" for x in x_ticks]
        self._log(b, f"{rel}/axes/ticks", PLOT2D, rr.Points2D(pos, labels=labels, colors=(110, 110, 110), radii=0.01,
                                                             show_labels=True))

    def close(self) -> None:
        with self.lock:
            if self._closed:
                return
            self._closed = True
            try:
                if self._blueprint_due:
                    self._send_blueprint(force=True)
                self.rec.flush()
            except RuntimeError as e:  # e.g. the live stream's server thread is gone: the file is still written
                log.warning("record: flushing the live stream failed: %s", e)
            self.rec.disconnect()


def compact(path: Path, timeout_s: float = 120.0) -> bool:
    """Rewrite the closed recording with Rerun's own ``rrd optimize`` (fewer, larger chunks: a smaller file
    that opens faster); the original stays if that fails. True if the file was rewritten."""
    import os
    import subprocess
    import sys

    tmp = path.with_name(path.name + ".optimizing")
    try:
        done = subprocess.run([sys.executable, "-m", "rerun", "rrd", "optimize", str(path), "-o", str(tmp)],
                              capture_output=True, text=True, timeout=timeout_s)
    except (OSError, subprocess.TimeoutExpired) as e:
        log.warning("record: could not compact %s: %s", path, e)
        tmp.unlink(missing_ok=True)
        return False
    if done.returncode != 0 or not tmp.is_file() or tmp.stat().st_size == 0:
        log.warning("record: could not compact %s: %s", path, done.stderr.strip()[-300:])
        tmp.unlink(missing_ok=True)
        return False
    before, after = path.stat().st_size, tmp.stat().st_size
    os.replace(tmp, path)
    log.info("record: compacted %s: %.2f MB -> %.2f MB", path, before / 1e6, after / 1e6)
    return True


#: slots a stream may jump ahead before the building's config says how many slots a day holds [slots]
DEFAULT_WINDOW = 96
#: how long a building's messages wait for its config (then they are recorded unchecked against the run) [s]
CONFIG_WAIT_S = 30.0
#: most messages of one building held while its config is asked for [-]
HOLD_MAX = 20_000


@dataclass(frozen=True)
class _Token:
    """A liveliness change, queued with the messages."""

    key: str
    alive: bool


def run_recorder(*, path: str | Path | None = None, site: str = "kolkata", live: LiveStream | None = None,
                 listen=(), connect=(), mode: str | None = "peer", config_timeout_s: float = 5.0,
                 on_ready=None, zenoh_file: str | None = None, secure: str | None = None,
                 buildings: list[str] | None = None, max_buildings: int = MAX_BUILDINGS,
                 summary: str | Path | None = None, drain_s: float = DRAIN_S,
                 config_wait_s: float = CONFIG_WAIT_S) -> dict:
    """Record ``cotwin/<site>/**`` until SIGINT/SIGTERM; returns counts and the path.

    ``live``: also serve the recording to viewers (see :class:`LiveStream`); ``on_ready(recorder)`` is
    called once the file and the stream are open.

    Only the ``buildings`` named (else the first ``max_buildings`` that show up) are recorded; messages for
    any other are counted (``ignored_why.unknown_building``), not recorded. A building's messages wait
    (at most ``config_wait_s``, :data:`HOLD_MAX` of them) until its config is in, so that they are checked
    against its zones, horizon and run. Per building and key, slots must go forward
    (:class:`bridge.session.SlotGuard`): replayed, stale and far-future slots are counted and not recorded,
    gaps counted as lost slots. After a stop signal it empties its queue (it ends once the queue is empty),
    for at most ``drain_s`` seconds; what is left is dropped and counted (``dropped_at_exit``). After
    :data:`STOP_GRACE_S` of it, it takes no more messages in (counted: ``after_stop``), so that a sender
    that goes on cannot keep it from ending.
    """
    path = Path(path) if path else default_recording_path()
    if path.suffix != ".rrd":
        raise ValueError(f"a recording path must end in .rrd, got {str(path)!r}")
    if buildings is not None:
        buildings = [check_id(b, "building") for b in buildings]
    if not 1 <= max_buildings <= 100_000:
        raise ValueError(f"max_buildings must be in 1..100000, got {max_buildings!r}")
    recorder = Recorder(path, live=live)
    node = NodeBase("recorder", site, SITE_BUILDING, list(listen), list(connect), mode, inbox_size=100_000,
                    inbox_bytes=512 * 2**20, zenoh_file=zenoh_file, secure=secure)
    node.stop.install()
    accepted: set[str] = set(buildings or [])
    guards: dict[str, SlotGuard] = {}
    same_slot: dict[tuple[str, str], set[bytes]] = {}  # per building and stream, the payloads taken in its last slot
    asks: queue.Queue = queue.Queue()
    stats = {"unknown_buildings": 0, "dropped_at_exit": 0, "after_stop": 0}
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
        verdict = node.admit(guards[info.building], info.label, msg, lead=info.kind == "measurement",
                             same_ok=info.kind == "diagnostics")
        if verdict is None:
            return
        # a process may say several diagnostics in one slot (hence "same" is taken), but a byte-for-byte copy of
        # one taken in this slot is a replay: counted, not recorded twice
        seen = same_slot.setdefault((info.building, info.label), set())
        if verdict != "same" or len(seen) >= 256:  # bounded: a flood of distinct ones in one slot is recorded
            seen.clear()
        elif item.payload in seen:
            node.counters.ignore(info.label, "replayed", node.role, f"slot {msg.slot}: a copy of one recorded")
            return
        seen.add(item.payload)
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

        def on_token(sample) -> None:  # through the inbox, in order with the data it follows
            info = parse_key(str(sample.key_expr))
            if info is not None and (info.building == SITE_BUILDING or admitted(info.building)):
                node.inbox.push(_Token(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))
                if info.role in PLANT_ROLES and info.building != SITE_BUILDING and \
                        sample.kind == zenoh.SampleKind.PUT:
                    ask(info.building)  # the plant is up: its config can be asked before its first message

        live_sub = node.session.liveliness().declare_subscriber(f"cotwin/{site}/**", on_token, history=True)
        if on_ready is not None:
            on_ready(recorder)
        t0 = time.perf_counter()
        t_stop = None
        dropped = 0
        try:
            while True:
                if node.stop:
                    now = time.perf_counter()
                    if t_stop is None:
                        t_stop = t_said = now
                    if not node.inbox.sealed and now - t_stop >= min(STOP_GRACE_S, drain_s):
                        node.inbox.seal()  # what is on its way is in; a sender that goes on cannot keep it open
                    if (not len(node.inbox) and not held) or now - t_stop > drain_s:
                        break
                    if now - t_said > 10:  # a long drain says how it goes
                        t_said = now
                        log.warning("record: stopping; %d message(s) still to record (%.0f s of %.0f s to drain)",
                                    len(node.inbox) + sum(map(len, held.values())), now - t_stop, drain_s)
                for b in list(held):  # a building's held messages go on once its config is in (or will not come)
                    if f"cotwin/{site}/{b}" in recorder.runs or node.stop or \
                            time.monotonic() - held_since[b] > config_wait_s:
                        if f"cotwin/{site}/{b}" not in recorder.runs and b not in no_config:
                            no_config.add(b)
                            log.warning("record: no config from %s within %.0f s: recording its messages unchecked "
                                        "against the run", b, config_wait_s)
                        release(b, t_stop + drain_s if t_stop is not None else None)
                item = node.inbox.get(0.2)
                if node.inbox.dropped > dropped:
                    recorder.dropped(node.inbox.dropped - dropped, node.inbox.dropped)
                    dropped = node.inbox.dropped
                if item is None:
                    continue
                if isinstance(item, _Token):
                    recorder.liveliness(item.key, item.alive)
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
            stats["after_stop"] = node.inbox.after_seal  # arrived after the grace: counted, not recorded
            asks.put((None, 0.0))
            worker.join(2.0)
        finally:
            live_sub.undeclare()
            recorder.close()
    compact(path)
    total = sum(recorder.counts.values())
    log.info("record: %d messages in %.1f s into %s", total, time.perf_counter() - t0, path)
    out = {"path": str(path), "messages": total, "counts": dict(recorder.counts), "rejected": dict(recorder.rejected),
           "dropped": node.inbox.dropped, "counters": node.counters.as_dict(), "buildings": sorted(accepted),
           "live": live.urls if live else None, **stats}
    if summary:
        Path(summary).parent.mkdir(parents=True, exist_ok=True)
        Path(summary).write_text(json.dumps(out))
    return out
