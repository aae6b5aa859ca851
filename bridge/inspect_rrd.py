"""``cotwin inspect``: read a recording back with Rerun's own reader (``rerun.chunk.RrdReader``) and say
what it holds -- the run (scenario, controller, estimator, dates), entities with their row counts,
messages per key, the time range, the panels of its layout -- and the KPIs of its measurement stream.

The KPIs are recomputed by :func:`twin.kpi.compute_kpis` on a trajectory rebuilt from the recorded
messages: slot k's row takes the zone temperatures of measurement k (start) and k+1 (end), and the
meters of slot k from measurement k+1's ``last_slot`` (powers, energies, costs, the comfort band). A
missing reading is replaced by the last valid one (before the first valid one, by that one). Where the
recording also holds the twin's ground truth, the same KPIs are computed from the truth rows
(``kpis_truth``, equal to the twin's own), the estimator is judged against it (RMS error of the
estimates and of the raw readings), and the gaps between measured and true energies are set against
what the scenario's meter noise explains (:func:`meter_noise`).

The result says whether the recording is complete (:func:`recording_status`): a file cut short (a
recorder that did not close) is read up to the cut with Rerun's own salvage (``rerun rrd merge
--continue-on-error``), or as it is when it ends between two messages without its footer, and reported
as truncated; a recording with no cotwin messages is empty; one whose
runs lack their closing measurement, or skip slots, is incomplete. ``cotwin inspect`` exits 1 for
any of these.
"""

from __future__ import annotations

import collections
import datetime as dt
import logging
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from twin.kpi import band_violation_integral_kh, band_violation_k, compute_kpis
from twin.trajectory import TrajectoryRecorder

from .blueprint import BARS, PLOT2D, SCALARS, STATE, TEXT, VIEW_KINDS, E, Logged
from .keys import SITE_BUILDING, parse_key
from .messages import ConfigMsg, MessageError, decode

__all__ = ["Recorded", "read_recording", "inspect_recording", "format_inspection", "measurement_trajectory",
           "truth_trajectory", "KPI_FIELDS", "ViewInfo", "query_matches", "empty_views", "logged_buildings",
           "recording_status", "meter_noise"]

log = logging.getLogger("cotwin.inspect")

#: LastSlot fields that become trajectory columns of the same name
KPI_FIELDS = ("cost_rs", "pv_available_kw", "pv_used_kw", "pv_curtailed_kw", "battery_kw", "battery_charge_kw",
              "battery_discharge_kw", "battery_loss_kw", "dg_kw", "dg_fuel_l", "grid_import_kw", "grid_export_kw",
              "hvac_kw", "non_hvac_kw", "unserved_kw", "price_rs_per_kwh", "sell_price_rs_per_kwh",
              "import_cost_rs", "export_revenue_rs", "fuel_cost_rs")


@dataclass
class Recorded:
    """The contents of a recording: entities and their kinds, the raw messages by key, time range, layout."""

    path: Path
    entities: dict[str, int] = field(default_factory=dict)
    """entity -> rows on the timelines (static rows not counted)"""
    static_entities: list[str] = field(default_factory=list)
    kinds: dict[str, set[str]] = field(default_factory=dict)
    """entity -> what it holds that a view draws (scalars, text, state, plot2d, bars, document, tensor)"""
    timelines: set[str] = field(default_factory=set)
    raw: dict[str, list[tuple[int, dt.datetime | None, str]]] = field(default_factory=dict)
    """key -> [(slot, sim_time, JSON text)] in recording order"""
    rejected: dict[str, int] = field(default_factory=dict)
    configs: dict[str, str] = field(default_factory=dict)
    """building prefix cotwin/<site>/<building> -> config JSON text"""
    recordings: list[dict] = field(default_factory=list)
    blueprints: int = 0
    layout: list = field(default_factory=list)
    """the views of the blueprint a viewer opens (:class:`ViewInfo`)"""
    time_panel: dict = field(default_factory=dict)
    """that blueprint's time panel: timeline, playback_speed, play_state"""
    time_range: tuple[dt.datetime, dt.datetime] | None = None
    """first and last ``sim_time`` (the site's wall clock)"""
    truncated: str | None = None
    """what was wrong with a file cut short (None: the file is whole)"""
    _decoded: dict = field(default_factory=dict, repr=False)

    def messages(self, key: str, n_zones: int | None = None) -> list:
        """The decoded messages of one key that validate (sorted by slot, duplicates of a slot kept in order)."""
        info = parse_key(key)
        if n_zones is None and info is not None and info.kind != "diagnostics":
            n_zones = self.zone_count(f"cotwin/{info.site}/{info.building}")
        cached = self._decoded.get((key, n_zones))
        if cached is not None:
            return list(cached)
        out = []
        for _slot, _t, text in self.raw.get(key, []):
            try:
                out.append(decode(text, kind=info.kind if info else None, n_zones=n_zones,
                                  site=info.site if info else None, building=info.building if info else None,
                                  legacy=True))
            except MessageError as e:
                log.debug("inspect: a recorded payload on %s does not validate: %s", key, e)
        out.sort(key=lambda m: m.slot)
        self._decoded[(key, n_zones)] = out
        return list(out)

    def zone_count(self, prefix: str) -> int | None:
        """How many zones a building has: its config says, or else most of its measurements do."""
        cfg = self.config(prefix)
        if cfg is not None:
            return len(cfg.zone_names)
        if (prefix, "zones") not in self._decoded:
            counts = collections.Counter()
            for _slot, _t, text in self.raw.get(f"{prefix}/measurement", []):
                try:
                    counts[len(decode(text, kind="measurement", legacy=True).zone_temperature_c)] += 1
                except MessageError:
                    continue
            self._decoded[(prefix, "zones")] = counts.most_common(1)[0][0] if counts else None
        return self._decoded[(prefix, "zones")]

    def config(self, prefix: str) -> ConfigMsg | None:
        text = self.configs.get(prefix)
        if text is None:
            return None
        try:
            return decode(text, kind="config", legacy=True)
        except MessageError:
            return None

    @property
    def buildings(self) -> list[str]:
        """Prefixes cotwin/<site>/<building> that have measurements."""
        out = []
        for key in self.raw:
            info = parse_key(key)
            if info and info.kind == "measurement":
                out.append(f"cotwin/{info.site}/{info.building}")
        return sorted(set(out))


#: the component column that marks an entity as drawable by a kind of view (see bridge.blueprint.VIEW_KINDS)
_KIND_OF_COLUMN = {"Scalars:scalars": SCALARS, "Measurements:values": SCALARS, "TextLog:text": TEXT,
                   "StateChange:state": STATE, "LineStrips2D:strips": PLOT2D, "Points2D:positions": PLOT2D,
                   "BarChart:values": BARS, "TextDocument:text": "document", "Tensor:data": "tensor"}


#: what Rerun's reader says of a file that ends inside a message (a recorder that did not close)
_CUT_SHORT = ("exceeds file size", "unexpected end of file", "UnexpectedEof", "failed to fill whole buffer")


def _timestamp(v) -> dt.datetime | None:
    if v is None:
        return None
    if hasattr(v, "to_pydatetime"):
        v = v.to_pydatetime()
    if isinstance(v, dt.datetime):
        return v.replace(tzinfo=None)
    return None  # an older recording: sim_time as a duration


def _open(path: Path):
    """A reader of the file, salvaging what a truncated file holds (Rerun's own ``rrd merge
    --continue-on-error``, into a temporary file); (reader, what was wrong or None)."""
    import warnings

    import rerun.chunk as rc

    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            reader = rc.RrdReader(path)
            reader.recordings()
        if any("no footer" in str(w.message) for w in caught):
            # a recorder that closes its file writes a footer (rerun-sdk 0.41); this one did not: the file
            # stops where the recorder stopped, here at a message boundary
            return reader, "the file has no footer: the recorder did not close it"
        return reader, None
    except Exception as e:  # noqa: BLE001 - Rerun raises its own error types for a bad file
        problem = str(e)
    if path.stat().st_size == 0 or "too small" in problem:
        raise ValueError(f"{str(path)!r} is not a readable Rerun recording: the file is empty") from None
    if not any(s in problem for s in _CUT_SHORT):  # not a recording at all, or a damaged one: no salvage
        raise ValueError(f"{str(path)!r} is not a readable Rerun recording: {problem}") from None
    import subprocess
    import sys
    import tempfile

    tmp = Path(tempfile.mkdtemp(prefix="cotwin-inspect-")) / "salvaged.rrd"
    try:
        done = subprocess.run([sys.executable, "-m", "rerun", "rrd", "merge", "--continue-on-error", str(path),
                               "-o", str(tmp)], capture_output=True, text=True, timeout=120)
    except (OSError, subprocess.TimeoutExpired) as e:
        raise ValueError(f"{str(path)!r} is not a readable Rerun recording: {problem} ({e})") from None
    if done.returncode != 0 or not tmp.is_file() or tmp.stat().st_size == 0:
        raise ValueError(f"{str(path)!r} is not a readable Rerun recording: {problem}") from None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            reader = rc.RrdReader(tmp)
            if not reader.recordings():
                raise ValueError("no recording before the cut")
        except Exception:  # noqa: BLE001
            raise ValueError(f"{str(path)!r} is not a readable Rerun recording: {problem}") from None
    log.warning("inspect: %s is truncated (%s); reading what precedes the cut", path, problem)
    return reader, problem


def read_recording(path: str | Path) -> Recorded:
    """Read every chunk of the file's first recording store (what precedes the cut of a truncated file)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no recording at {str(path)!r}")
    reader, problem = _open(path)
    stores = reader.recordings()
    out = Recorded(path=path, truncated=problem)
    out.recordings = [{"application_id": s.application_id, "recording_id": s.recording_id} for s in stores]
    out.blueprints = len(reader.blueprints())
    out.layout, out.time_panel = _read_layout(reader)
    if not stores:
        return out
    t_lo, t_hi = None, None
    raw_rows: dict[str, list] = collections.defaultdict(list)
    for chunk in reader.stream(store=stores[0]):
        entity = chunk.entity_path.lstrip("/")
        rows = chunk.num_rows
        if chunk.is_static:
            if entity not in out.static_entities:
                out.static_entities.append(entity)
        else:
            out.entities[entity] = out.entities.get(entity, 0) + rows
        out.timelines.update(chunk.timeline_names)
        if rows == 0:
            continue
        batch = chunk.to_record_batch()
        names = batch.schema.names
        for col, kind in _KIND_OF_COLUMN.items():
            if col in names:
                out.kinds.setdefault(entity, set()).add(kind)
        sim = [_timestamp(v) for v in batch.column("sim_time").to_pylist()] if "sim_time" in names else [None] * rows
        for t in sim:
            if t is not None:
                t_lo = t if t_lo is None or t < t_lo else t_lo
                t_hi = t if t_hi is None or t > t_hi else t_hi
        if entity.endswith("/rejected"):
            out.rejected[entity[: -len("/rejected")]] = out.rejected.get(entity[: -len("/rejected")], 0) + rows
            continue
        if "TextDocument:text" not in names:
            continue
        texts = batch.column("TextDocument:text").to_pylist()
        slots = batch.column("slot").to_pylist() if "slot" in names else [None] * rows
        if entity.endswith("/config/raw"):
            for t in texts:
                if t:
                    out.configs[entity[: -len("/config/raw")]] = t[0]
            continue
        if entity.endswith("/raw"):
            key = entity[: -len("/raw")]
            for slot, t, text in zip(slots, sim, texts, strict=True):
                if text:
                    raw_rows[key].append((slot if slot is not None else -1, t, text[0]))
    out.raw = dict(raw_rows)
    if t_lo is not None:
        out.time_range = (t_lo, t_hi)
    return out


# ---------------------------------------------------------------------------------------------
# the layout a viewer opens on, and which of its panels would be empty
@dataclass(frozen=True)
class ViewInfo:
    """A panel of a stored blueprint: Rerun's view class, its title, origin and query rules."""

    view_class: str
    name: str
    origin: str
    query: tuple[str, ...]


def _read_layout(reader) -> tuple[list[ViewInfo], dict]:
    """The views of the blueprint a viewer opens (the one sent last), reachable from its root container,
    and its time panel's settings (``timeline``, ``playback_speed``, ``play_state``, ``state``)."""
    latest, best = None, None
    for store in reader.blueprints():
        rows: dict[str, dict] = collections.defaultdict(dict)
        newest = None
        for chunk in reader.stream(store=store):
            batch = chunk.to_record_batch()
            cols = batch.schema.names
            if "log_time" in cols:
                for t in batch.column("log_time").to_pylist():
                    newest = t if newest is None or (t is not None and t > newest) else newest
            for c in cols:
                if ":" in c:
                    vals = batch.column(c).to_pylist()
                    if vals and vals[-1] is not None:
                        rows[chunk.entity_path.lstrip("/")][c.split(":", 1)[1]] = vals[-1]
        if newest is not None and (best is None or newest > best):
            latest, best = rows, newest
    if latest is None:
        return [], {}
    settings = {k: _first(v) for k, v in latest.get("time_panel", {}).items()}
    root = latest.get("viewport", {}).get("root_container")
    todo = []
    if root:
        import uuid

        todo.append(f"container/{uuid.UUID(bytes=bytes(root[0] if isinstance(root[0], list) else root))}")
    views: list[ViewInfo] = []
    seen: set[str] = set()
    while todo:
        node = todo.pop(0)
        if node in seen:
            continue
        seen.add(node)
        fields = latest.get(node, {})
        if node.startswith("container/"):
            todo.extend(fields.get("contents") or [])
        elif node.startswith("view/"):
            query = latest.get(f"{node}/ViewContents", {}).get("query") or ["$origin/**"]
            views.append(ViewInfo(_first(fields.get("class_identifier")), _first(fields.get("display_name")),
                                  _first(fields.get("space_origin")) or "/", tuple(query)))
    return views, settings


def _first(v):
    return v[0] if isinstance(v, list) and v else v


def query_matches(query: Iterable[str], origin: str, entity: str) -> bool:
    """Whether a view's query includes ``entity``, by Rerun's rules: ``+`` includes (the default), ``-``
    excludes, a trailing ``/**`` matches the path and everything below it, ``$origin`` is the view's
    origin; the most specific matching rule wins (the last of equals); any other ``*`` is a literal
    character, so ``/a/*`` matches nothing but an entity named ``*``."""
    entity = "/" + entity.strip("/")
    best = None  # (specificity, order, include)
    for order, rule in enumerate(query):
        rule = rule.strip()
        if not rule:
            continue
        include = not rule.startswith("-")
        path = rule[1:].strip() if rule[0] in "+-" else rule
        path = path.replace("$origin", origin.rstrip("/") if origin != "/" else "")
        recursive = path.endswith("/**")
        base = "/" + path[: -3].strip("/") if recursive else "/" + path.strip("/")
        base = base if base != "/" else "/"
        if recursive:
            hit = base == "/" or entity == base or entity.startswith(base + "/")
        else:
            hit = entity == base
        if hit:
            spec = (len(base.strip("/").split("/")) if base != "/" else 0, 0 if recursive else 1, order)
            if best is None or spec > best[0]:
                best = (spec, include)
    return bool(best and best[1])


def empty_views(rec: Recorded) -> list[ViewInfo]:
    """The panels of the recording's layout whose query matches no entity of the kind they draw."""
    out = []
    for v in rec.layout:
        want = VIEW_KINDS.get(v.view_class)
        if want is None:
            continue  # a view class the monitor does not use: nothing to say
        if not any(want in kinds and query_matches(v.query, v.origin, e) for e, kinds in rec.kinds.items()):
            out.append(v)
    return out


def logged_buildings(rec: Recorded) -> list[Logged]:
    """What the recorder logged per building, rebuilt from the file (for :func:`bridge.blueprint.build_root`)."""
    out: dict[str, Logged] = {}
    order = {"scalars": SCALARS, "text": TEXT, "state": STATE, "plot2d": PLOT2D, "bars": BARS}
    for entity in rec.kinds:
        parts = entity.split("/")
        if len(parts) < 4 or parts[0] != "cotwin" or parts[2] == SITE_BUILDING:
            continue
        prefix = "/".join(parts[:3])
        b = out.setdefault(prefix, Logged(prefix))
        for k in rec.kinds[entity]:
            if k in order.values():
                b.kinds.setdefault("/".join(parts[3:]), k)
    for prefix, b in out.items():
        cfg = rec.config(prefix)
        zones = [p.rsplit("/", 1)[-1] for p in b.kinds if p.startswith(E.READING + "/")]
        b.zones = list(cfg.zone_names) if cfg is not None else zones
    return [out[p] for p in sorted(out)]


def _recorded_site(cfg):
    """The recorded config's scenario, for what inspect needs of the site (battery, grid, sensors): a plant
    that published no building model gets the package's default building in its place, which none of
    those parts depends on."""
    from twin.scenario import HIDDEN_PLANT_TABLES, scenario_from_dict

    from .twin_node import scenario_from_config

    if cfg.tables and "building" not in cfg.tables:
        tables = {k: v for k, v in cfg.tables.items() if k not in HIDDEN_PLANT_TABLES}
        return scenario_from_dict(tables, name=cfg.scenario, source=cfg.scenario_source, building_files="package")
    return scenario_from_config(cfg)


def _zone_names(rec: Recorded, prefix: str, n: int) -> list[str]:
    cfg = rec.config(prefix)
    if cfg is not None and len(cfg.zone_names) == n:
        return list(cfg.zone_names)
    return [f"z{i + 1}" for i in range(n)]


def _meta(rec: Recorded, prefix: str, zones: list[str], slot_s: int) -> dict:
    cfg = rec.config(prefix)
    meta = {"slot_s": slot_s, "battery_capacity_kwh": math.nan, "source": str(rec.path)}
    if cfg is not None:
        try:
            p = _recorded_site(cfg).params
        except ValueError as e:
            log.warning("inspect: the recorded config of %s does not rebuild its scenario: %s", prefix, e)
        else:  # what the total cost needs (twin.kpi): the battery and the value of lost load
            meta.update(battery_capacity_kwh=p.battery.capacity_kwh,
                        battery_discharge_efficiency=p.battery.discharge_efficiency,
                        value_of_lost_load_rs_per_kwh=p.grid.value_of_lost_load_rs_per_kwh)
    return meta


def _latest_per_slot(msgs: list) -> dict[int, object]:
    """One message per slot: the last one recorded (a replay that re-sends a slot overrides it)."""
    out = {}
    for m in msgs:
        out[m.slot] = m
    return out


def measurement_trajectory(rec: Recorded, prefix: str):
    """The trajectory rebuilt from a building's recorded measurements (None if fewer than two)."""
    meas = _latest_per_slot(rec.messages(f"{prefix}/measurement"))
    if len(meas) < 2:
        return None
    slots = sorted(meas)
    n = len(meas[slots[0]].zone_temperature_c)
    zones = _zone_names(rec, prefix, n)
    filled = {}
    last = np.full(n, np.nan)
    for k in slots:  # a missing reading holds the last valid one ...
        t = np.array([np.nan if v is None else v for v in meas[k].zone_temperature_c], float)
        last = np.where(np.isnan(t), last, t)
        filled[k] = last.copy()
    nxt = np.full(n, np.nan)
    for k in reversed(slots):  # ... or, before the first one, takes the first valid one
        nxt = np.where(np.isnan(filled[k]), nxt, filled[k])
        filled[k] = np.where(np.isnan(filled[k]), nxt, filled[k])
    tr = TrajectoryRecorder(zones, _meta(rec, prefix, zones, meas[slots[0]].slot_s))
    for k in slots:
        nxt = meas.get(k + 1)
        if nxt is None or nxt.last_slot is None:
            continue
        m, ls = meas[k], nxt.last_slot
        row = {"slot": k, "date": m.date, "time_h": m.sim_time_s / 3600.0,
               "comfort_lower_c": ls.comfort_lower_c if ls.comfort_lower_c is not None else m.comfort_lower_c,
               "comfort_upper_c": ls.comfort_upper_c if ls.comfort_upper_c is not None else m.comfort_upper_c,
               "zone_temperature_start_c": filled[k], "zone_temperature_c": filled[k + 1],
               "flow_kg_s": np.asarray(ls.flow_kg_s, float), "fallback": float(ls.fallback),
               "occupied": bool(m.occupied),
               "soc_start": math.nan if m.soc is None else float(m.soc),
               "soc": math.nan if meas[k + 1].soc is None else float(meas[k + 1].soc)}
        for name in KPI_FIELDS:
            v = getattr(ls, name)
            row[name] = math.nan if v is None else float(v)
        if ls.battery_charge_kw is None and ls.battery_kw is not None:
            row["battery_charge_kw"], row["battery_discharge_kw"] = max(ls.battery_kw, 0.0), max(-ls.battery_kw, 0.0)
        tr.append(row)
    return tr.build() if tr.rows else None


def truth_trajectory(rec: Recorded, prefix: str):
    """The twin's own trajectory rows, from the recorded truth (None without truth)."""
    truth = _latest_per_slot(rec.messages(f"{prefix}/truth"))
    rows = [truth[k].last_slot for k in sorted(truth) if truth[k].last_slot]
    if not rows:
        return None
    n = len(next(iter(truth.values())).zone_temperature_c)
    zones = _zone_names(rec, prefix, n)
    tr = TrajectoryRecorder(zones, _meta(rec, prefix, zones, next(iter(truth.values())).slot_s))
    for r in rows:
        tr.append({k: (math.nan if v is None else v) for k, v in r.items()})
    return tr.build()


def _estimator_judgement(rec: Recorded, prefix: str) -> dict | None:
    truth = _latest_per_slot(rec.messages(f"{prefix}/truth"))
    est = _latest_per_slot(rec.messages(f"{prefix}/estimate"))
    meas = _latest_per_slot(rec.messages(f"{prefix}/measurement"))
    both = sorted(set(truth) & set(est) & set(meas))
    if not both:
        return None
    e_est, e_meas = [], []
    for k in both:
        t = np.asarray(truth[k].zone_temperature_c, float)
        e_est.extend((np.asarray(est[k].zone_temperature_c, float) - t).tolist())
        for v, tv in zip(meas[k].zone_temperature_c, t, strict=True):
            if v is not None:
                e_meas.append(v - tv)
    rms = lambda xs: float(np.sqrt(np.mean(np.square(xs)))) if xs else None  # noqa: E731
    return {"slots": len(both), "rms_estimate_c": rms(e_est), "rms_measurement_c": rms(e_meas),
            "max_abs_estimate_c": float(np.max(np.abs(e_est))) if e_est else None,
            "estimator": next(iter(est.values())).estimator}


#: energies measured by integrating noisy power meters (clipped at 0), and the meters they come from
_METERED = {"grid_import_kwh": ("grid_import_kw",), "grid_export_kwh": ("grid_export_kw",),
            "dg_energy_kwh": ("dg_kw",), "pv_energy_kwh": ("pv_available_kw",), "hvac_energy_kwh": ("hvac_kw",),
            "energy_kwh": ("hvac_kw", "non_hvac_kw")}


def _phi(x):
    return np.exp(-0.5 * np.square(x)) / math.sqrt(2.0 * math.pi)


def _cdf(x):
    return 0.5 * (1.0 + np.vectorize(math.erf)(np.asarray(x, float) / math.sqrt(2.0)))


def _clipped_moments(x: np.ndarray, sigma: float) -> tuple[np.ndarray, np.ndarray]:
    """Mean and variance of max(0, x + sigma Z), Z standard normal (a meter with Gaussian noise that
    cannot read below 0): mean = x Phi(x/s) + s phi(x/s), E[Y^2] = (x^2 + s^2) Phi(x/s) + x s phi(x/s)."""
    x = np.asarray(x, float)
    a = x / sigma
    mean = x * _cdf(a) + sigma * _phi(a)
    second = (x * x + sigma * sigma) * _cdf(a) + x * sigma * _phi(a)
    return mean, np.maximum(second - mean * mean, 0.0)


def _hinge_mean(d: np.ndarray, sigma: float) -> np.ndarray:
    """E[max(0, d + sigma Z)]: the expected band violation of a reading whose true excess is ``d``."""
    a = np.asarray(d, float) / sigma
    return d * _cdf(a) + sigma * _phi(a)


def meter_noise(rec: Recorded, prefix: str, measured: dict, true: dict) -> list[dict]:
    """Each gap between a measured and a true KPI set against what the scenario's sensor noise explains.

    Energies: every slot's meter reads max(0, x + sigma Z) (power_noise_kw; the twin clips non-negative
    meters at 0), so a meter that truly reads 0 (a stopped generator, no export, PV at night) reads
    sigma/sqrt(2 pi) on average: the measured energy is biased up. The expected gap and its spread are
    computed slot by slot from the truth; a gap beyond three spreads is more than the noise explains.
    Discomfort: the recording holds the zone temperatures once a slot, so the measured tdis integrates a
    straight line between readings where the plant integrates its continuous trajectory; and a reading
    with noise (temperature_noise_c) outside the band by d is outside by E[max(0, d + sigma Z)] > d on
    average. The expected measured tdis takes both from the truth; what is left (a stuck sensor, held
    readings) is "not what sensor noise alone predicts".
    """
    sensors = _sensor_spec(rec, prefix)
    tt = truth_trajectory(rec, prefix)
    if tt is None or not measured or not true:
        return []
    slot_h = float(tt.meta.get("slot_s", 1800)) / 3600.0
    out = []
    sigma_p = float(sensors.get("power_noise_kw", 0.0) or 0.0)
    for kpi, meters in _METERED.items():
        if kpi not in measured or kpi not in true:
            continue
        gap = float(measured[kpi]) - float(true[kpi])
        row = {"kpi": kpi, "measured": float(measured[kpi]), "true": float(true[kpi]), "gap": gap,
               "noise": f"power meters, sigma {sigma_p:g} kW, clipped at 0"}
        if sigma_p > 0 and all(m in tt.columns for m in meters):
            bias = var = 0.0
            zero = 0
            for m in meters:
                x = np.maximum(np.nan_to_num(np.asarray(tt[m], float)), 0.0)
                mean, v = _clipped_moments(x, sigma_p)
                bias += float(np.sum(mean - x)) * slot_h
                var += float(np.sum(v)) * slot_h ** 2
                zero = max(zero, int(np.sum(x <= 1e-9)))
            row.update(expected_gap=bias, spread=math.sqrt(var), slots_at_zero=zero)
        out.append(row)
    sigma_t = float(sensors.get("temperature_noise_c", 0.0) or 0.0)
    if "tdis_kh" in measured and "tdis_kh" in true:
        row = {"kpi": "tdis_kh", "measured": float(measured["tdis_kh"]), "true": float(true["tdis_kh"]),
               "gap": float(measured["tdis_kh"]) - float(true["tdis_kh"]),
               "noise": f"zone temperature sensors, sigma {sigma_t:g} C; readings once a slot"}
        names = tt.zone_names
        if all(f"zone_temperature_c.{z}" in tt.columns for z in names):
            lo = np.asarray(tt["comfort_lower_c"], float)[:, None]
            hi = np.asarray(tt["comfort_upper_c"], float)[:, None]
            t0, t1 = tt.zones("zone_temperature_start_c"), tt.zones("zone_temperature_c")
            # readings once a slot: the integral with T linear between the true start and end ...
            expect = float(np.sum(band_violation_integral_kh(t0, t1, lo, hi, slot_h)))
            if sigma_t > 0:  # ... and, at each reading, the hinge of a noisy value (half a slot either side)
                for t in (t0, t1):
                    noisy = _hinge_mean(t - hi, sigma_t) + _hinge_mean(lo - t, sigma_t)
                    expect += 0.5 * float(np.sum(noisy - band_violation_k(t, lo, hi))) * slot_h
            row["expected_gap"] = expect - row["true"]
            row["spread"] = None
        extra = []
        if sensors.get("dropout_probability"):
            extra.append(f"{100 * float(sensors['dropout_probability']):g} % dropouts (held readings)")
        if sensors.get("stuck_zones"):
            extra.append(f"zone(s) {', '.join(map(str, sensors['stuck_zones']))} stuck from slot "
                         f"{sensors.get('stuck_from_slot', 0)}")
        if extra:
            row["noise"] += "; " + "; ".join(extra)
        out.append(row)
    for row in out:
        exp, spread = row.get("expected_gap"), row.get("spread")
        if exp is None:
            row["verdict"] = "no sensor noise in the scenario" if abs(row["gap"]) < 1e-9 else "not modelled"
        elif spread:
            row["verdict"] = "explained by meter noise" if abs(row["gap"] - exp) <= 3.0 * spread + 1e-9 else \
                "more than meter noise explains"
        else:
            row["verdict"] = "as sensor noise predicts" if abs(row["gap"] - exp) <= 0.25 * max(abs(exp), 0.05) else \
                "not what sensor noise alone predicts"
    return out


def _sensor_spec(rec: Recorded, prefix: str) -> dict:
    """The scenario's sensor errors, from the recorded config (rebuilt as the processes rebuild it)."""
    cfg = rec.config(prefix)
    if cfg is None:
        return {}
    try:
        s = _recorded_site(cfg).sensors
    except ValueError as e:
        log.warning("inspect: the recorded config of %s does not rebuild its scenario: %s", prefix, e)
        return {}
    return {"power_noise_kw": s.power_noise_kw, "temperature_noise_c": s.temperature_noise_c,
            "dropout_probability": s.dropout_probability, "stuck_zones": list(s.stuck_zones),
            "stuck_from_slot": s.stuck_from_slot}


def _run_facts(rec: Recorded, prefix: str) -> dict:
    cfg = rec.config(prefix)
    meas = rec.messages(f"{prefix}/measurement")
    cmds = rec.messages(f"{prefix}/command")
    ests = rec.messages(f"{prefix}/estimate")
    slots = sorted({m.slot for m in meas})
    final = [m for m in meas if m.final]
    first = min(slots) if slots else None
    missing = sorted(set(range(first, max(slots) + 1)) - set(slots)) if slots else []
    problems = []
    if not slots:
        problems.append("no measurements")
    else:
        if first > 0:
            problems.append(f"starts at slot {first} (the recorder joined a run under way)")
        if missing:
            problems.append(f"{len(missing)} slot(s) missing: {_ranges(missing)}")
        if not final:
            problems.append(f"no closing measurement: the run stops at slot {max(slots)} "
                            f"({meas[-1].sim_time})")
    return {
        "scenario": cfg.scenario if cfg is not None else None,
        "controller": sorted({c.controller for c in cmds if c.controller}),
        "estimator": sorted({e.estimator for e in ests if e.estimator}),
        "dates": sorted({m.date for m in meas if not m.final}),
        "first": meas[0].sim_time if meas else None, "last": meas[-1].sim_time if meas else None,
        "complete": not problems, "problems": problems,
    }


def _ranges(xs: list[int]) -> str:
    out, start, prev = [], None, None
    for x in xs:
        if start is None:
            start = prev = x
        elif x == prev + 1:
            prev = x
        else:
            out.append(f"{start}" if start == prev else f"{start}-{prev}")
            start = prev = x
    if start is not None:
        out.append(f"{start}" if start == prev else f"{start}-{prev}")
    return ", ".join(out[:8]) + (" ..." if len(out) > 8 else "")


def recording_status(info: dict) -> tuple[str, list[str]]:
    """("complete" | "incomplete" | "truncated" | "empty", reasons)."""
    if info.get("truncated"):
        return "truncated", [f"the file is cut short ({info['truncated']}); what precedes the cut is read"]
    if not info["messages"]:
        return "empty", ["no cotwin messages in the recording"]
    reasons = [f"{p}: {r}" for p, b in info["buildings"].items() for r in b["run"]["problems"]]
    if not info["buildings"]:
        reasons.append("no building has measurements")
    return ("incomplete" if reasons else "complete"), reasons


def inspect_recording(path: str | Path) -> dict:
    rec = read_recording(path)
    counts, unfit = {}, {}
    for k in sorted(rec.raw):
        counts[k] = len(rec.messages(k))  # valid against the building's config (its number of zones)
        if counts[k] != len(rec.raw[k]):
            unfit[k] = len(rec.raw[k]) - counts[k]
    empty = empty_views(rec)
    out = {
        "path": str(rec.path), "size_bytes": rec.path.stat().st_size, "recordings": rec.recordings,
        "blueprints": rec.blueprints, "timelines": sorted(rec.timelines), "truncated": rec.truncated,
        "entities": dict(sorted(rec.entities.items())), "static_entities": sorted(rec.static_entities),
        "messages": counts, "rejected": dict(sorted(rec.rejected.items())), "recorded_unfit": unfit,
        "time_range": [t.isoformat() for t in rec.time_range] if rec.time_range else None,
        "sim_time_s": None, "buildings": {},
        "layout": {"views": len(rec.layout), "empty": [{"name": v.name, "class": v.view_class, "query": list(v.query)}
                                                       for v in empty]},
    }
    spans = []
    for prefix in rec.buildings:
        meas = rec.messages(f"{prefix}/measurement")
        run = _run_facts(rec, prefix)
        if meas:
            spans += [meas[0].sim_time_s, meas[-1].sim_time_s]
        b: dict = {"run": run, "measurements": len(meas), "slots": [meas[0].slot, meas[-1].slot] if meas else None,
                   "dates": run["dates"], "config": prefix in rec.configs,
                   "fallback_slots": sorted({m.slot - 1 for m in meas if m.last_slot is not None and
                                             m.last_slot.fallback})}
        traj = measurement_trajectory(rec, prefix)
        b["kpis"] = compute_kpis(traj) if traj is not None else {}
        tt = truth_trajectory(rec, prefix)
        if tt is not None:
            b["kpis_truth"] = compute_kpis(tt)
            b["measured_vs_true"] = meter_noise(rec, prefix, b["kpis"], b["kpis_truth"])
        judged = _estimator_judgement(rec, prefix)
        if judged:
            b["estimator"] = judged
        b["commands"] = len(rec.messages(f"{prefix}/command"))
        out["buildings"][prefix] = b
    if spans:
        out["sim_time_s"] = [min(spans), max(spans)]
    out["run"] = {key: sorted({v for b in out["buildings"].values() for v in _as_list(b["run"][key])})
                  for key in ("scenario", "controller", "estimator", "dates")}
    out["status"], out["problems"] = recording_status(out)
    return out


def _as_list(v) -> list:
    if v is None:
        return []
    return list(v) if isinstance(v, (list, tuple)) else [v]


def _entity_lines(entities: dict[str, int], zones: set[str]) -> list[str]:
    """One line per entity, per-zone siblings folded into one (``.../{z1..z7}``)."""
    groups: dict[str, list[tuple[str, int]]] = collections.defaultdict(list)
    order: list[str] = []
    for e, n in entities.items():
        parent, _, last = e.rpartition("/")
        key = f"{parent}/*" if last in zones else e
        if key not in groups:
            order.append(key)
        groups[key].append((last, n))
    lines = []
    for key in order:
        items = groups[key]
        if key.endswith("/*") and len(items) > 1:
            names = [i for i, _ in items]
            rows = {n for _, n in items}
            label = f"{key[:-2]}/{{{names[0]}..{names[-1]}}}"
            lines.append(f"  {label:<64} {'/'.join(map(str, sorted(rows)))} rows each")
        else:
            for last, n in items:
                name = key if not key.endswith("/*") else f"{key[:-2]}/{last}"
                lines.append(f"  {name:<64} {n} rows")
    return lines


def format_inspection(info: dict) -> str:
    from twin.kpi import format_kpi_table

    run = info.get("run", {})
    lines = [f"{info['path']}: {info['size_bytes'] / 1e6:.2f} MB, "
             f"{', '.join(r['recording_id'] for r in info['recordings']) or 'no recording'}; "
             f"{info['blueprints']} blueprint(s); timelines {', '.join(info['timelines'])}"]
    if run:
        lines.append(f"run: scenario {', '.join(run['scenario']) or '?'}, controller "
                     f"{', '.join(run['controller']) or 'none'}, estimator {', '.join(run['estimator']) or 'none'}, "
                     f"date(s) {', '.join(run['dates']) or '?'}")
    if info.get("time_range"):
        a, b = info["time_range"]
        lines.append(f"time {a} .. {b} (site clock)")
    lay = info.get("layout", {})
    if lay.get("views"):
        empty = lay.get("empty", [])
        lines.append(f"layout: {lay['views']} panels, " + ("all with data" if not empty else
                     f"{len(empty)} EMPTY: " + "; ".join(f"{v['name']} ({', '.join(v['query'])})" for v in empty)))
    lines.append("messages per key:")
    for k, n in info["messages"].items():
        rej = info["rejected"].get(k, 0) + info["recorded_unfit"].get(k, 0)
        lines.append(f"  {k:<50} {n:>6}" + (f"   ({rej} rejected)" if rej else ""))
    for k, n in info["rejected"].items():
        if k not in info["messages"]:
            lines.append(f"  {k:<50} {0:>6}   ({n} rejected)")
    zones = {e.rsplit("/", 1)[-1] for e in info["entities"] if f"/{E.READING}/" in e}
    lines.append(f"{len(info['entities'])} entities with rows on the timelines "
                 f"(+ {len(info['static_entities'])} with static styling or config):")
    lines.extend(_entity_lines(info["entities"], zones))
    for prefix, b in info["buildings"].items():
        lines.append("")
        r = b["run"]
        lines.append(f"{prefix}: {b['measurements']} measurements, slots {b['slots']}, {b['commands']} commands, "
                     f"{len(b['fallback_slots'])} fallback slots; {r['first']} .. {r['last']}")
        if b.get("estimator"):
            e = b["estimator"]
            raw = e["rms_measurement_c"] if e["rms_measurement_c"] is not None else float("nan")
            lines.append(f"  estimator {e['estimator']}: RMS error {e['rms_estimate_c']:.3f} C against truth "
                         f"(raw readings {raw:.3f} C), {e['slots']} slots")
        tables = {"measurements": b["kpis"]}
        if "kpis_truth" in b:
            tables["truth"] = b["kpis_truth"]
        if b["kpis"]:
            lines.append(format_kpi_table(tables, "KPIs recomputed from the recording"))
        gaps = [g for g in b.get("measured_vs_true", []) if abs(g["gap"]) > 1e-6]
        if gaps:
            lines.append("  measured against true, and what the sensor noise explains:")
            for g in gaps:
                exp = g.get("expected_gap")
                why = (f"expected {exp:+.3g}" + (f" +- {g['spread']:.2g}" if g.get("spread") else "")
                       if exp is not None else "")
                lines.append(f"    {g['kpi']:<16} {g['measured']:>9.3f} vs {g['true']:>9.3f} (gap {g['gap']:+.3g}; "
                             f"{why}): {g['verdict']} [{g['noise']}]")
    status, problems = info.get("status", "complete"), info.get("problems", [])
    lines.append("")
    lines.append(f"status: {status}" + ("" if not problems else ": " + "; ".join(problems)))
    return "\n".join(lines)
