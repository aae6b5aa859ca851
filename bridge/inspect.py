"""``cotwin inspect``: read a recording back with Rerun's own reader (``rerun.chunk.RrdReader``) and say
what it holds -- entities, messages per key, time range -- and the KPIs of its measurement stream.

The KPIs are recomputed by :func:`twin.kpi.compute_kpis` on a trajectory rebuilt from the recorded
messages: slot k's row takes the zone temperatures of measurement k (start) and k+1 (end), and the
meters of slot k from measurement k+1's ``last_slot`` (powers, energies, costs, the comfort band). A
missing reading is replaced by the last valid one (before the first valid one, by that one). Where the
recording also holds the twin's ground truth, the same KPIs are computed from the truth rows
(``kpis_truth``, equal to the twin's own), and the estimator is judged against it (RMS error of the
estimates and of the raw readings).
"""

from __future__ import annotations

import collections
import datetime as dt
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from twin.kpi import compute_kpis
from twin.trajectory import TrajectoryRecorder

from .keys import parse_key
from .messages import ConfigMsg, MessageError, decode

__all__ = ["Recorded", "read_recording", "inspect_recording", "format_inspection", "measurement_trajectory",
           "truth_trajectory", "KPI_FIELDS"]

log = logging.getLogger("cotwin.inspect")

#: LastSlot fields that become trajectory columns of the same name
KPI_FIELDS = ("cost_rs", "pv_available_kw", "pv_used_kw", "pv_curtailed_kw", "battery_kw", "battery_charge_kw",
              "battery_discharge_kw", "battery_loss_kw", "dg_kw", "dg_fuel_l", "grid_import_kw", "grid_export_kw",
              "hvac_kw", "non_hvac_kw", "unserved_kw", "price_rs_per_kwh", "sell_price_rs_per_kwh",
              "import_cost_rs", "export_revenue_rs", "fuel_cost_rs")


@dataclass
class Recorded:
    """The contents of a recording: entity row counts, the raw messages by key, time range."""

    path: Path
    entities: dict[str, int] = field(default_factory=dict)
    static_entities: list[str] = field(default_factory=list)
    timelines: set[str] = field(default_factory=set)
    raw: dict[str, list[tuple[int, float, str]]] = field(default_factory=dict)
    """key -> [(slot, sim_time_s, JSON text)] in recording order"""
    rejected: dict[str, int] = field(default_factory=dict)
    configs: dict[str, str] = field(default_factory=dict)
    """building prefix cotwin/<site>/<building> -> config JSON text"""
    recordings: list[dict] = field(default_factory=list)
    blueprints: int = 0
    sim_time_s: tuple[float, float] | None = None

    def messages(self, key: str, n_zones: int | None = None) -> list:
        """The decoded messages of one key that validate (sorted by slot, duplicates of a slot kept in order)."""
        info = parse_key(key)
        if n_zones is None and info is not None:  # the building's config says how many zones it has
            cfg = self.config(f"cotwin/{info.site}/{info.building}")
            n_zones = len(cfg.zone_names) if cfg is not None else None
        out = []
        for _slot, _t, text in self.raw.get(key, []):
            try:
                out.append(decode(text, kind=info.kind if info else None, n_zones=n_zones,
                                  site=info.site if info else None, building=info.building if info else None,
                                  legacy=True))
            except MessageError as e:
                log.debug("inspect: a recorded payload on %s does not validate: %s", key, e)
        out.sort(key=lambda m: m.slot)
        return out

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


def _seconds(v) -> float | None:
    if v is None:
        return None
    if isinstance(v, dt.timedelta):
        return v.total_seconds()
    if hasattr(v, "total_seconds"):
        return float(v.total_seconds())
    return float(v) / 1e9  # nanoseconds


def read_recording(path: str | Path) -> Recorded:
    """Read every chunk of the file's first recording store."""
    import rerun.chunk as rc

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no recording at {str(path)!r}")
    try:
        reader = rc.RrdReader(path)
        stores = reader.recordings()
    except Exception as e:  # noqa: BLE001 - Rerun raises its own error types for a bad file
        raise ValueError(f"{str(path)!r} is not a readable Rerun recording: {e}") from None
    out = Recorded(path=path)
    out.recordings = [{"application_id": s.application_id, "recording_id": s.recording_id} for s in stores]
    out.blueprints = len(reader.blueprints())
    if not stores:
        return out
    t_lo, t_hi = math.inf, -math.inf
    raw_rows: dict[str, list] = collections.defaultdict(list)
    for chunk in reader.stream(store=stores[0]):
        entity = chunk.entity_path.lstrip("/")
        rows = chunk.num_rows
        out.entities[entity] = out.entities.get(entity, 0) + rows
        if chunk.is_static and entity not in out.static_entities:
            out.static_entities.append(entity)
        out.timelines.update(chunk.timeline_names)
        if rows == 0:
            continue
        batch = chunk.to_record_batch()
        names = batch.schema.names
        sim = [_seconds(v) for v in batch.column("sim_time").to_pylist()] if "sim_time" in names else [None] * rows
        for t in sim:
            if t is not None:
                t_lo, t_hi = min(t_lo, t), max(t_hi, t)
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
                    raw_rows[key].append((slot if slot is not None else -1, t if t is not None else math.nan, text[0]))
    out.raw = dict(raw_rows)
    if t_lo <= t_hi:
        out.sim_time_s = (t_lo, t_hi)
    return out


def _zone_names(rec: Recorded, prefix: str, n: int) -> list[str]:
    cfg = rec.config(prefix)
    if cfg is not None and len(cfg.zone_names) == n:
        return list(cfg.zone_names)
    return [f"z{i + 1}" for i in range(n)]


def _meta(rec: Recorded, prefix: str, zones: list[str], slot_s: int) -> dict:
    cfg = rec.config(prefix)
    meta = {"slot_s": slot_s, "battery_capacity_kwh": math.nan, "source": str(rec.path)}
    if cfg is not None:
        from .twin_node import scenario_from_config

        try:
            p = scenario_from_config(cfg).params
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


def inspect_recording(path: str | Path) -> dict:
    rec = read_recording(path)
    counts, unfit = {}, {}
    for k in sorted(rec.raw):
        counts[k] = len(rec.messages(k))  # valid against the building's config (its number of zones)
        if counts[k] != len(rec.raw[k]):
            unfit[k] = len(rec.raw[k]) - counts[k]
    out = {
        "path": str(rec.path), "size_bytes": rec.path.stat().st_size, "recordings": rec.recordings,
        "blueprints": rec.blueprints, "timelines": sorted(rec.timelines),
        "entities": dict(sorted(rec.entities.items())), "static_entities": sorted(rec.static_entities),
        "messages": counts, "rejected": dict(sorted(rec.rejected.items())), "recorded_unfit": unfit,
        "sim_time_s": list(rec.sim_time_s) if rec.sim_time_s else None, "buildings": {},
    }
    for prefix in rec.buildings:
        meas = rec.messages(f"{prefix}/measurement")
        b: dict = {"measurements": len(meas), "slots": [meas[0].slot, meas[-1].slot] if meas else None,
                   "dates": sorted({m.date for m in meas}), "config": prefix in rec.configs,
                   "fallback_slots": sorted({m.slot - 1 for m in meas if m.last_slot is not None and
                                             m.last_slot.fallback})}
        traj = measurement_trajectory(rec, prefix)
        b["kpis"] = compute_kpis(traj) if traj is not None else {}
        tt = truth_trajectory(rec, prefix)
        if tt is not None:
            b["kpis_truth"] = compute_kpis(tt)
        judged = _estimator_judgement(rec, prefix)
        if judged:
            b["estimator"] = judged
        cmds = rec.messages(f"{prefix}/command")
        b["commands"] = len(cmds)
        out["buildings"][prefix] = b
    return out


def format_inspection(info: dict) -> str:
    from twin.kpi import format_kpi_table

    lines = [f"{info['path']}: {info['size_bytes'] / 1e6:.2f} MB, "
             f"{', '.join(r['recording_id'] for r in info['recordings']) or 'no recording'}; "
             f"{info['blueprints']} blueprint(s); timelines {', '.join(info['timelines'])}"]
    if info["sim_time_s"]:
        a, b = info["sim_time_s"]
        lines.append(f"sim_time {a / 3600:.1f} h .. {b / 3600:.1f} h")
    lines.append(f"{len(info['entities'])} entities; messages per key:")
    for k, n in info["messages"].items():
        rej = info["rejected"].get(k, 0) + info["recorded_unfit"].get(k, 0)
        lines.append(f"  {k:<50} {n:>6}" + (f"   ({rej} rejected)" if rej else ""))
    for k, n in info["rejected"].items():
        if k not in info["messages"]:
            lines.append(f"  {k:<50} {0:>6}   ({n} rejected)")
    for prefix, b in info["buildings"].items():
        lines.append("")
        lines.append(f"{prefix}: {b['measurements']} measurements, slots {b['slots']}, {b['commands']} commands, "
                     f"{len(b['fallback_slots'])} fallback slots")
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
    return "\n".join(lines)

