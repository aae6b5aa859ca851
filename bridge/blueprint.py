"""The monitor's layout: the entity paths the recorder writes, their names and colours, and the default
blueprint, built from what has been logged.

Every entity path here is relative to a building's prefix ``cotwin/<site>/<building>`` and follows the
Zenoh key it comes from (``measurement/...``, ``estimate/...``), except three groups the recorder
derives: ``status/...`` (state lanes), ``events/...`` (the event log) and ``kpi/...`` (running totals
for the site overview). The recorder notes each path it logs with its kind (:data:`SCALARS`,
:data:`TEXT`, :data:`STATE`, :data:`PLOT2D`, :data:`BARS`); :func:`build_blueprint` puts a panel in the
layout only if an entity of the kind the panel draws is there, so that no panel opens empty.

The layout, per building (a tab of its own, or under the site overview when there are several):

- **overview**: one panel per zone (readings as dots, the estimate with its +-2 sigma band, the truth
  where the twin sends it, the comfort band as steps), the outdoor temperature beside them; where the
  plant sends humidity, a row with the outdoor humidity ratio, every zone's humidity ratio and every
  zone's relative humidity (one line per zone in the zone's colour); the power
  flows as slot means (grid, PV, battery with its command, generator with its command, HVAC, other
  load), the battery's SOC and the tariff; the state lanes (who is in charge, which zones are out of
  their band, which processes are alive) and the event log.
- **estimator**: the estimated disturbance of every zone, and any per-zone or scalar figure the
  estimator publishes in its diagnostics (e.g. the normalised innovation; a calibration's
  ``residual_c`` and ``drift_score`` appear here as soon as they are published).
- **controller**: the latest plan over the horizon (zone temperatures, powers, SOC against hours
  ahead), the airflow commands, the timings and the controller's other figures, the forecast price.
- **<role>**, for any other process that publishes numeric diagnostics on ``diagnostics/<role>`` (a
  calibration in shadow mode, say): its per-zone figures a row each, its scalars in a grid.

The time axis is the site's wall clock (``sim_time``, a timestamp: the run's date and time of day) and
plays a 30-minute slot per second; ``slot`` counts slots.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field

import rerun.blueprint as rrb

__all__ = ["TIMELINE", "SLOT_TIMELINE", "PLAYBACK_SPEED", "SCALARS", "TEXT", "STATE", "PLOT2D", "BARS",
           "VIEW_KINDS", "Logged", "build_blueprint", "build_root", "signature", "zone_colour", "building_colour",
           "POWER_SERIES", "PLAN_GROUPS", "ROLE", "E", "nice_ticks", "unit_of", "diagnostic_colour",
           "PLOT2D_SIZE", "PLOT2D_BOUNDS"]

#: the default timeline: the site's wall clock as a timestamp
TIMELINE = "sim_time"
SLOT_TIMELINE = "slot"
#: simulated seconds per wall second when the viewer plays: a 30-minute slot a second, a day in 48 s
PLAYBACK_SPEED = 1800.0

# kinds of logged entities
SCALARS, TEXT, STATE, PLOT2D, BARS = "scalars", "text", "state", "plot2d", "bars"
#: the kind of entity each view class draws (Rerun's class identifiers, as stored in a blueprint)
VIEW_KINDS = {"TimeSeries": SCALARS, "TextLog": TEXT, "StateTimeline": STATE, "2D": PLOT2D, "BarChart": BARS}

# ---------------------------------------------------------------------------------------------
# colours: mid-tones that read on Rerun's dark and light themes (no black, no white, no pale yellow)
RGB = tuple[int, int, int]
_PALETTE: tuple[RGB, ...] = ((52, 120, 200), (230, 126, 34), (46, 160, 67), (214, 69, 65), (148, 103, 189),
                             (160, 110, 70), (220, 100, 180), (150, 150, 40), (30, 170, 190))


def zone_colour(i: int) -> RGB:
    return _PALETTE[i % len(_PALETTE)]


def building_colour(i: int) -> RGB:
    return _PALETTE[i % len(_PALETTE)]


class ROLE:
    """What a series is, by colour: the same role has the same colour in every panel."""

    READING: RGB = (230, 126, 34)    # orange dots
    ESTIMATE: RGB = (52, 120, 200)   # blue line, with its +-2 sigma band
    TRUTH: RGB = (46, 160, 67)       # green line
    COMFORT: RGB = (140, 140, 140)   # grey steps
    COMMAND: RGB = (140, 140, 140)   # grey steps: what the controller asked for
    OUTDOOR: RGB = (200, 80, 160)
    SELL: RGB = (46, 160, 67)
    BUY: RGB = (214, 69, 65)


#: measured power flows (slot means) as (entity name, label, colour, [command entity])
POWER_SERIES: tuple[tuple[str, str, RGB], ...] = (
    ("grid", "grid [kW]  + import, - export", (214, 69, 65)),
    ("pv", "PV available [kW]", (225, 160, 0)),
    ("battery", "battery [kW]  + charge", (30, 170, 190)),
    ("generator", "generator [kW]", (160, 110, 70)),
    ("hvac", "HVAC [kW]", (52, 120, 200)),
    ("other", "other load [kW]", (148, 103, 189)),
)

#: plans (controller diagnostics keys ending ``_plan``) drawn together, with their unit
PLAN_GROUPS = {"temperature": "[C]", "power": "[kW]", "soc": "[%]"}
#: a plan is drawn in a 2D view as lines against hours ahead, in a box PLOT2D_SIZE wide and high (the y axis
#: of a 2D view points down: values go up as -y); the view shows PLOT2D_BOUNDS (labels in the margins)
PLOT2D_SIZE = (100.0, 40.0)
PLOT2D_BOUNDS = ((-16.0, 118.0), (-46.0, 9.0))


class E:
    """Entity paths under a building's prefix (``/<zone>``, ``/<series>``, ``/<role>`` where marked)."""

    READING = "measurement/zone_temperature_c"         # /<zone>, dots
    COMFORT = "measurement/comfort_c"                  # lower, upper: steps
    OUTDOOR = "measurement/outdoor_temperature_c"
    SOC = "measurement/soc_pct"
    HUMIDITY = "measurement/zone_humidity_g_kg"         # /<zone>: humidity ratio readings, in g/kg
    RH = "measurement/zone_relative_humidity_pct"      # /<zone>: relative humidity from a zone's two readings
    OUTDOOR_HUMIDITY = "measurement/outdoor_humidity_g_kg"
    PRICE = "measurement/price_rs_per_kwh"             # buy, sell: steps
    POWER = "measurement/power_kw"                     # /<series> of POWER_SERIES: steps, slot means
    POWER_TRUTH = "truth/power_kw"                     # /<series>: the true slot means
    ESTIMATE = "estimate/zone_temperature_c"           # /<zone>: with its +-2 sigma band
    DISTURBANCE = "estimate/disturbance_kw"            # /<zone>
    SOC_ESTIMATE = "estimate/soc_pct"
    TRUTH = "truth/zone_temperature_c"                 # /<zone>
    SOC_TRUTH = "truth/soc_pct"
    OUTDOOR_TRUTH = "truth/outdoor_temperature_c"
    FLOW = "command/flow_kg_s"                         # /<zone>
    BATTERY_CMD = "command/battery_kw"
    DG_CMD = "command/dg_kw"
    FORECAST_PRICE = "forecast/price_rs_per_kwh"       # bars over the horizon
    PLAN = "diagnostics/controller/plan"               # /<group of PLAN_GROUPS>
    STATUS = "status"                                  # /mode, /zones, /zone/<zone>, /alive/<role>, /solver
    EVENTS = "events"                                  # /<topic>
    KPI = "kpi"                                        # /cost_rs, /discomfort_kh, /grid_import_kwh

    @staticmethod
    def diag(role: str, name: str) -> str:
        """A scalar diagnostic (``/<zone>`` for one value per zone)."""
        return f"diagnostics/{role}/{name}"


#: running totals and bookkeeping in the diagnostics that the layout leaves out (the event log reports them),
#: and figures drawn elsewhere (the estimate's band is its standard deviation)
NOT_PLOTTED = frozenset({"commands", "errors", "from_measurement", "from_estimate", "short_forecasts", "act_ms_max",
                         "resets", "dropped", "final", "estimates", "gaps", "out_of_order", "update_ms_max",
                         "fallback_slots", "stale_commands", "slot", "fallbacks", "done", "zone_temperature_std_c"})

_UNITS = (("_c", "C"), ("_kw", "kW"), ("_ms", "ms"), ("_kwh", "kWh"), ("_rs", "Rs"), ("_kg_s", "kg/s"),
          ("_g_kg", "g/kg"), ("_kg_kg", "kg/kg"), ("_pct", "%"), ("_k", "K"), ("_l", "L"))


def unit_of(name: str) -> str:
    """The unit a diagnostic's name ends with (``residual_c`` -> ``C``); ``-`` for none."""
    return next((u for suffix, u in _UNITS if name.endswith(suffix)), "-")


def diagnostic_colour(name: str) -> RGB:
    """A stable colour per diagnostic name (the same figure has the same colour in every run)."""
    import zlib

    return _PALETTE[zlib.crc32(name.encode()) % len(_PALETTE)]


# ---------------------------------------------------------------------------------------------
@dataclass
class Logged:
    """What the recorder has logged for one building: its prefix, zone names and entity kinds."""

    prefix: str
    zones: list[str] = field(default_factory=list)
    kinds: dict[str, str] = field(default_factory=dict)
    """relative entity path -> kind"""

    def has(self, path: str, kind: str = SCALARS) -> bool:
        return self.kinds.get(path) == kind

    def under(self, path: str, kind: str = SCALARS) -> list[str]:
        """Logged children of ``path`` (one level), in logging order."""
        pre = path + "/"
        return [p for p, k in self.kinds.items() if k == kind and p.startswith(pre) and "/" not in p[len(pre):]]

    def any_under(self, path: str, kind: str) -> bool:
        """Whether an entity of ``kind`` is logged at ``path`` or anywhere below it."""
        pre = path + "/"
        return any(k == kind and (p == path or p.startswith(pre)) for p, k in self.kinds.items())

    @property
    def name(self) -> str:
        return self.prefix.rsplit("/", 1)[-1]

    def abs(self, path: str) -> str:
        return f"/{self.prefix}/{path}"


_WHOLE_RUN = rrb.TimeAxis(view_range=rrb.TimeRange(rrb.TimeRangeBoundary.infinite(),
                                                   rrb.TimeRangeBoundary.infinite()))
_NO_LEGEND = rrb.PlotLegend(visible=False)


def _series(name: str, entities: Iterable[str], *, legend: str | None = None,
            y_range: tuple[float, float] | None = None) -> rrb.TimeSeriesView:
    """A time-series panel over the whole run; no legend unless a corner is named."""
    return rrb.TimeSeriesView(
        name=name, origin="/", contents=[f"+ {e}" for e in entities], axis_x=_WHOLE_RUN,
        plot_legend=rrb.PlotLegend(corner=legend, visible=True) if legend else _NO_LEGEND,
        axis_y=rrb.ScalarAxis(range=y_range) if y_range else None)


def _ts(b: Logged, name: str, paths: Iterable[str], **kw) -> rrb.TimeSeriesView | None:
    got = [b.abs(p) for p in paths if b.has(p)]
    return _series(name, got, **kw) if got else None


def _grid(views: list, columns: int, name: str | None = None) -> rrb.Grid | None:
    views = [v for v in views if v is not None]
    if not views:
        return None
    return rrb.Grid(*views, grid_columns=min(columns, len(views)), name=name)


def _drop_none(*parts):
    return [p for p in parts if p is not None]


def _stack(parts: list, shares: list[float], name: str | None = None, horizontal: bool = False):
    keep = [(p, s) for p, s in zip(parts, shares, strict=True) if p is not None]
    if not keep:
        return None
    cls = rrb.Horizontal if horizontal else rrb.Vertical
    if horizontal:
        return cls(*[p for p, _ in keep], column_shares=[s for _, s in keep], name=name)
    return cls(*[p for p, _ in keep], row_shares=[s for _, s in keep], name=name)


def _events_view(name: str, entities: list[str]) -> rrb.TextLogView | None:
    if not entities:
        return None
    enc = rrb.encodings
    return rrb.TextLogView(
        name=name, origin="/", contents=[f"+ {e}" for e in entities],
        columns=rrb.TextLogColumns(
            timeline_columns=[enc.TimelineColumn(TIMELINE), enc.TimelineColumn(SLOT_TIMELINE, visible=False),
                              enc.TimelineColumn("log_time", visible=False)],
            text_log_columns=[enc.TextLogColumn("LogLevel"), enc.TextLogColumn("Body"),
                              enc.TextLogColumn("EntityPath", visible=False)]))


def _states_view(name: str, entities: list[str], origin: str = "/") -> rrb.StateTimelineView | None:
    """State lanes; an entry starting with ``-`` excludes."""
    if not entities:
        return None
    return rrb.StateTimelineView(name=name, origin=origin, time_view=_WHOLE_RUN,
                                 contents=[e if e.startswith("- ") else f"+ {e}" for e in entities])


# ---------------------------------------------------------------------------------------------
def _overview(b: Logged):
    zones = []
    for z in b.zones:
        zones.append(_ts(b, f"{z} [C]", [E.COMFORT, f"{E.ESTIMATE}/{z}", f"{E.TRUTH}/{z}", f"{E.READING}/{z}"]))
    zones.append(_ts(b, "outdoor [C]", [E.OUTDOOR_TRUTH, E.OUTDOOR]))
    # humidity, where the plant has a moisture model: outdoor air and every zone (one line per zone, in the
    # zone's colour, named in the tooltip)
    humidity = [_ts(b, "outdoor humidity [g/kg]", [E.OUTDOOR_HUMIDITY]),
                _ts(b, "zone humidity [g/kg]", [f"{E.HUMIDITY}/{z}" for z in b.zones]),
                _ts(b, "zone relative humidity [%]", [f"{E.RH}/{z}" for z in b.zones])]
    power = [_ts(b, label, [f"{E.POWER}/{key}", f"{E.POWER_TRUTH}/{key}"] +
                 ([E.BATTERY_CMD] if key == "battery" else []) + ([E.DG_CMD] if key == "generator" else []))
             for key, label, _ in POWER_SERIES]
    power.append(_ts(b, "battery SOC [%]", [E.SOC_TRUTH, E.SOC_ESTIMATE, E.SOC]))
    power.append(_ts(b, "price [Rs/kWh]", [E.PRICE]))
    control = ([f"{b.abs(E.STATUS)}/**", f"- {b.abs(E.STATUS)}/zone/**"]
               if any(k == STATE and p.startswith(E.STATUS + "/") and not p.startswith(f"{E.STATUS}/zone/")
                      for p, k in b.kinds.items()) else [])
    zone_lanes = [b.abs(f"{E.STATUS}/zone") + "/**"] if b.any_under(f"{E.STATUS}/zone", STATE) else []
    events = [b.abs(E.EVENTS) + "/**"] if b.any_under(E.EVENTS, TEXT) else []
    bottom = _stack([_states_view("in charge, solver, processes", control, origin=b.abs(E.STATUS)),
                     _states_view("zones in their band", zone_lanes, origin=b.abs(f"{E.STATUS}/zone")),
                     _events_view("events", events)], [1.0, 1.0, 1.8], horizontal=True)
    return _stack([_grid(zones, 4, "zone temperatures"), _stack(humidity, [1.0] * 3, "humidity", horizontal=True),
                   _grid(power, 4, "power and energy"), bottom], [4.0, 1.9, 3.0, 2.4], name="overview")


def _diagnostic_rows(b: Logged, role: str) -> list:
    """A role's plotted diagnostics: a row of per-zone panels per per-zone figure, then a grid of scalars."""
    per_zone, scalars = _diagnostic_names(b, role)
    rows = [_grid([_ts(b, f"{z} {_label(name)}", [f"{E.diag(role, name)}/{z}"]) for z in b.zones], 4)
            for name in per_zone]
    rows.append(_grid([_ts(b, _label(name), [E.diag(role, name)]) for name in scalars], 4))
    return [r for r in rows if r is not None]


def _estimator(b: Logged):
    rows = [_grid([_ts(b, f"{z} disturbance [kW]", [f"{E.DISTURBANCE}/{z}"]) for z in b.zones], 4)]
    rows = [r for r in rows if r is not None] + _diagnostic_rows(b, "estimator")
    return _stack(rows, [1.0] * len(rows), name="estimator")


#: roles whose diagnostics have a tab of their own by name (any other role gets one too: :func:`_other_roles`)
_OWN_TABS = ("estimator", "controller")


def _other_roles(b: Logged) -> list[str]:
    """Roles other than the estimator and the controller that published plotted diagnostics (a calibration
    running in shadow mode, a fault detector, ...), in the order they first did."""
    roles: list[str] = []
    for p, k in b.kinds.items():
        parts = p.split("/")
        if k == SCALARS and len(parts) >= 3 and parts[0] == "diagnostics" and parts[1] not in _OWN_TABS \
                and parts[1] not in roles:
            roles.append(parts[1])
    return roles


def _role_tab(b: Logged, role: str):
    rows = _diagnostic_rows(b, role)
    return _stack(rows, [1.0] * len(rows), name=role)


def _controller(b: Logged):
    plans = [rrb.Spatial2DView(name=f"plan: {group} {unit} vs hours ahead", origin=b.abs(f"{E.PLAN}/{group}"),
                               visual_bounds=rrb.VisualBounds2D(x_range=PLOT2D_BOUNDS[0], y_range=PLOT2D_BOUNDS[1]))
             for group, unit in PLAN_GROUPS.items() if b.has(f"{E.PLAN}/{group}/lines", PLOT2D)]
    flows = _grid([_ts(b, f"{z} airflow [kg/s]", [f"{E.FLOW}/{z}"]) for z in b.zones], 7)
    per_zone, scalars = _diagnostic_names(b, "controller")
    zone_rows = [_grid([_ts(b, f"{z} {_label(n)}", [f"{E.diag('controller', n)}/{z}"]) for z in b.zones], 7)
                 for n in per_zone]
    figures = [_ts(b, f"controller: {_label(n)}", [E.diag("controller", n)]) for n in scalars]
    figures.append(_ts(b, "estimator: update [ms]", [E.diag("estimator", "update_ms")]))
    forecast = (rrb.BarChartView(name="forecast price [Rs/kWh] vs hours ahead", origin=b.abs(E.FORECAST_PRICE),
                                 plot_legend=_NO_LEGEND)
                if b.has(E.FORECAST_PRICE, BARS) else None)
    figures = [f for f in (forecast, *figures) if f is not None]
    figures = _grid(figures, 4 if len(figures) <= 12 else 5)
    row_plans = _stack(plans, [1.0] * len(plans), horizontal=True) if plans else None
    return _stack([row_plans, flows, *zone_rows, figures], [3.0, 1.3, *[1.0] * len(zone_rows), 2.0],
                  name="controller")


def _diagnostic_names(b: Logged, role: str) -> tuple[list[str], list[str]]:
    """(per-zone names, scalar names) of a role's plotted diagnostics, in logging order."""
    base = f"diagnostics/{role}/"
    per_zone, scalars = [], []
    for p, k in b.kinds.items():
        if k != SCALARS or not p.startswith(base):
            continue
        rest = p[len(base):].split("/")
        if len(rest) == 1 and (role, rest[0]) != ("estimator", "update_ms"):
            scalars.append(rest[0])
        elif len(rest) == 2 and rest[1] in b.zones and rest[0] not in per_zone:
            per_zone.append(rest[0])
    return per_zone, scalars


def _label(name: str) -> str:
    """``residual_c`` -> ``residual [C]``; ``normalised_innovation`` -> ``normalised innovation [-]``."""
    for suffix, unit in _UNITS:
        if name.endswith(suffix):
            return f"{name[: -len(suffix)].replace('_', ' ')} [{unit}]"
    return f"{name.replace('_', ' ')} [-]"


def _site(buildings: list[Logged]):
    def each(path):
        return [b.abs(path) for b in buildings if b.has(path)]

    totals = [_series(title, each(f"{E.KPI}/{key}"), legend="LeftTop") if each(f"{E.KPI}/{key}") else None
              for key, title in (("cost_rs", "cost so far [Rs]"), ("discomfort_kh", "discomfort so far [K h]"),
                                 ("grid_import_kwh", "grid import so far [kWh]"))]
    worst = each(f"{E.KPI}/worst_zone_k")
    lanes = [b.abs(p) for b in buildings for p in (f"{E.STATUS}/mode", f"{E.STATUS}/zones") if b.has(p, STATE)]
    events = [b.abs(E.EVENTS) + "/**" for b in buildings if b.any_under(E.EVENTS, TEXT)]
    top = _stack(totals + [_series("worst zone outside its band [K]", worst, legend="LeftTop") if worst else None],
                 [1.0] * 4, horizontal=True)
    bottom = _stack([_states_view("who is in charge, zones in band", lanes), _events_view("events", events)],
                    [1.0, 1.4], horizontal=True)
    return _stack([top, bottom], [1.0, 1.0], name="site")


#: the tabs of a building, in order
BUILDING_TABS = ("overview", "estimator", "controller")


def building_tabs(b: Logged, active: str | None = None) -> rrb.Tabs | None:
    tabs = _drop_none(_overview(b), _estimator(b), _controller(b), *(_role_tab(b, r) for r in _other_roles(b)))
    names = [str(t.name) for t in tabs]
    # Rerun finds an active tab by name only among views: give containers by index
    return rrb.Tabs(*tabs, name=b.name, active_tab=names.index(active) if active in names else None) if tabs else None


def build_root(buildings: list[Logged], active: str | None = None):
    """The default layout for what has been logged: a site overview when there are several buildings,
    then one tab per building (overview, estimator, controller).

    ``active`` opens on another tab than the first: ``site``, ``b2`` (a building), ``b2/controller`` or
    ``controller`` (that tab of the first building).
    """
    parts = (active or "").split("/")
    top = parts[0] if parts[0] not in BUILDING_TABS else None
    sub = parts[-1] if parts[-1] in BUILDING_TABS or len(parts) > 1 else None  # b1/calibration: a role's tab
    names = [b.name for b in buildings]
    chosen = top if top in names else (names[0] if names else None)
    tabs = _drop_none(*(building_tabs(b, sub if b.name == chosen else None) for b in buildings))
    if len(buildings) > 1:
        site = _site(buildings)
        if site is not None:
            tabs.insert(0, site)
    if not tabs:
        return rrb.TextLogView(name="cotwin: waiting for messages", origin="/")
    if len(tabs) == 1:
        return tabs[0]
    names = [str(t.name) for t in tabs]
    return rrb.Tabs(*tabs, active_tab=names.index(top) if top in names else None)


def signature(part) -> tuple:
    """What a layout shows (containers, views, their names and queries), to tell whether it changed."""
    if hasattr(part, "class_identifier"):
        return ("view", part.class_identifier, str(part.name), str(part.origin), tuple(map(str, part.contents)))
    return (str(part.kind), str(part.name), tuple(signature(c) for c in part.contents))


def build_blueprint(buildings: list[Logged], root=None, active: str | None = None) -> rrb.Blueprint:
    """The blueprint of :func:`build_root` with the time panel on the site's clock, played a slot a second."""
    return rrb.Blueprint(
        root if root is not None else build_root(buildings, active),
        rrb.TimePanel(timeline=TIMELINE, playback_speed=PLAYBACK_SPEED, play_state="following", state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"),
        auto_views=False)


def nice_ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    """About ``n`` round tick values covering [lo, hi] (1, 2 or 5 times a power of ten apart)."""
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return []
    if hi - lo < 1e-9:
        lo, hi = lo - 1.0, hi + 1.0
    raw = (hi - lo) / max(n - 1, 1)
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 5, 10) if m * mag >= raw)
    first = math.floor(lo / step) * step
    ticks, t = [], first
    while t <= hi + 1e-9 * step:
        ticks.append(round(t, 10))
        t += step
    if ticks[-1] < hi - 1e-9:
        ticks.append(round(t, 10))
    return ticks
