"""Scenarios: TOML files that fix the site, the plant, loads, comfort, tariff, weather, forecast and
sensor errors, outages and the training and test days.

Named scenarios ship in ``twin/scenarios/``; a user's own file works the same way and may start from a
named one with ``extends = "kolkata-summer"`` (tables are merged key by key). Every field is checked:
unknown keys and bad values raise :class:`ScenarioError` naming the scenario, the field and the value.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from .occupancy import LoadParams, parse_clock
from .params import (
    BatteryParams,
    BuildingParams,
    DieselParams,
    GridParams,
    HvacParams,
    MoistureParams,
    ParameterError,
    PlantParams,
    PvParams,
)

__all__ = [
    "Scenario",
    "ScenarioError",
    "ComfortParams",
    "Outage",
    "PriceSpec",
    "WeatherSpec",
    "ForecastSpec",
    "SensorSpec",
    "InitialState",
    "load_scenario",
    "list_scenarios",
    "scenario_from_dict",
    "FORECAST_ERROR_LEVELS",
    "COMFORT_OBJECTIVES",
]

FORECAST_ERROR_LEVELS = ("none", "low", "medium", "high")
PRICE_SOURCES = ("cesc-tod-2016", "tod-2024", "iex-synthetic", "paper", "flat")
WEATHER_SOURCES = ("kolkata-synthetic", "paper-day")
COMFORT_OBJECTIVES = ("band", "criticality")


class ScenarioError(ValueError):
    """A scenario file that cannot be used; the message names the scenario, the field and the value."""


@dataclass(frozen=True)
class ComfortParams:
    """Comfort bands over the day and the thermostat setpoint."""

    occupied_c: tuple[float, float] = (21.0, 25.0)
    """Comfort band during occupied hours (occupancy share >= 0.5). [C]"""
    unoccupied_c: tuple[float, float] = (19.0, 30.0)
    """Comfort band at other times. [C]"""
    setpoint_c: float = 24.0
    """Desired temperature (the thermostat setpoint; T_desire of the eMPC). [C]"""
    criticality: tuple[float, ...] = ()
    """Zone criticality CR_i in (0, 1) of the eMPC, one per zone; empty for 0.5 everywhere. [-]"""
    objective: str = "band"
    """Comfort objective of the HVAC eMPC: 'band' (violation penalty) or 'criticality' (the paper's). [-]"""

    def __post_init__(self) -> None:
        for name in ("occupied_c", "unoccupied_c"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ParameterError(f"comfort.{name} must be [lower, upper] with lower < upper, "
                                     f"got {list(getattr(self, name))!r}")
        for c in self.criticality:
            if not 0 < c < 1:
                raise ParameterError(f"comfort.criticality must hold values in (0, 1), got {list(self.criticality)}")
        if self.objective not in COMFORT_OBJECTIVES:
            raise ParameterError(f"comfort.objective must be one of {COMFORT_OBJECTIVES}, got {self.objective!r}")


@dataclass(frozen=True)
class Outage:
    """A grid outage window on one date (islanded slots). ``end`` may be '24:00'."""

    date: dt.date
    start: str
    end: str

    @property
    def start_h(self) -> float:
        return parse_clock(self.start, "grid.outages.start")

    @property
    def end_h(self) -> float:
        return parse_clock(self.end, "grid.outages.end")


@dataclass(frozen=True)
class PriceSpec:
    source: str = "iex-synthetic"
    """One of cesc-tod-2016, tod-2024, iex-synthetic (SYNTHETIC), paper, flat."""
    flat_rs_per_kwh: float | None = None
    """Price of the 'flat' source. [Rs/kWh]"""
    seed: int = 3
    """Seed of the synthetic price series. [-]"""


@dataclass(frozen=True)
class WeatherSpec:
    source: str = "kolkata-synthetic"
    """kolkata-synthetic (SYNTHETIC, from climate normals) or paper-day (the paper's temperature profile)."""
    seed: int = 7
    """Seed of the synthetic weather. [-]"""


@dataclass(frozen=True)
class ForecastSpec:
    error: str = "low"
    """Forecast error model: none, low, medium, high (AR(1) errors growing with the lead time)."""
    seed: int = 5
    """Seed of the forecast errors. [-]"""
    price_error: bool = True
    """Whether synthetic real-time prices are forecast with errors (published tariffs never are)."""
    outages_announced: bool = True
    """Whether outage windows are known in advance (scheduled load shedding) or a surprise."""


@dataclass(frozen=True)
class SensorSpec:
    """Measurement errors of the live twin's sensors (used by ``cotwin twin``)."""

    temperature_noise_c: float = 0.0
    """Standard deviation of zone temperature sensor noise. [C]"""
    outdoor_noise_c: float = 0.0
    """Standard deviation of outdoor temperature sensor noise. [C]"""
    soc_noise: float = 0.0
    """Standard deviation of the SOC reading. [-]"""
    power_noise_kw: float = 0.0
    """Standard deviation of power meter noise. [kW]"""
    dropout_probability: float = 0.0
    """Probability that a zone temperature reading is missing in a slot. [-]"""
    stuck_zones: tuple[int, ...] = ()
    """Zones (1-based) whose temperature sensor is stuck from ``stuck_from_slot`` on. [-]"""
    stuck_from_slot: int = 0
    """Slot index (from the start of the run) at which the stuck sensors freeze. [-]"""
    seed: int = 13
    """Seed of the sensor errors. [-]"""

    def __post_init__(self) -> None:
        for name in ("temperature_noise_c", "outdoor_noise_c", "soc_noise", "power_noise_kw"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ParameterError(f"sensors.{name} must be >= 0, got {v!r}")
        if not 0 <= self.dropout_probability < 1:
            raise ParameterError(f"sensors.dropout_probability must be in [0, 1), got {self.dropout_probability!r}")


@dataclass(frozen=True)
class InitialState:
    zone_temperature_c: tuple[float, ...]
    """Zone temperatures at the start of a run or episode. [C]"""
    soc: float = 0.5
    """Battery SOC at the start. [-]"""
    dg_power_kw: float = 0.0
    """Generator output at the start. [kW]"""


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    params: PlantParams
    site: Any  # twin.weather.Site
    loads: LoadParams
    comfort: ComfortParams
    price: PriceSpec
    weather: WeatherSpec
    forecast: ForecastSpec
    sensors: SensorSpec
    initial: InitialState
    outages: tuple[Outage, ...]
    train_days: tuple[dt.date, ...]
    test_days: tuple[dt.date, ...]
    source: str = ""
    raw: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def n_zones(self) -> int:
        return self.params.n_zones

    @property
    def zone_names(self) -> tuple[str, ...]:
        return self.params.building.zone_names

    @property
    def criticality(self) -> tuple[float, ...]:
        return self.comfort.criticality or (0.5,) * self.n_zones

    def with_overrides(self, **sections: dict) -> Scenario:
        """A copy with some TOML tables overridden, e.g. ``with_overrides(forecast={"error": "none"})``."""
        raw = _deep_merge(self.raw, sections)
        return scenario_from_dict(raw, name=self.name, source=self.source)


# ------------------------------------------------------------------------------------------------


def _scenario_dir():
    return resources.files("twin").joinpath("scenarios")


def list_scenarios() -> list[tuple[str, str]]:
    """(name, description) of the scenarios shipped with the package, sorted by name."""
    out = []
    for entry in _scenario_dir().iterdir():
        if entry.name.endswith(".toml") and not entry.name.startswith("_"):
            data = tomllib.loads(entry.read_text())
            out.append((entry.name[:-5], str(data.get("description", ""))))
    return sorted(out)


def _read_named(name: str) -> dict:
    entry = _scenario_dir() / f"{name}.toml"
    if not entry.is_file():
        known = ", ".join(n for n, _ in list_scenarios())
        raise ScenarioError(f"unknown scenario {name!r}; shipped scenarios: {known} (or give a path to a .toml file)")
    return tomllib.loads(entry.read_text())


def _resolve(data: dict, seen: tuple[str, ...], name: str) -> dict:
    base_name = data.pop("extends", None)
    if base_name is None:
        return data
    if base_name in seen:
        raise ScenarioError(f"scenario {name!r}: 'extends' forms a cycle through {base_name!r}")
    base = _resolve(_read_named(str(base_name)), seen + (str(base_name),), str(base_name))
    base.pop("description", None)
    return _deep_merge(base, data)


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a shipped scenario by name or a TOML file by path."""
    text = str(name_or_path)
    path = Path(text)
    if text.endswith(".toml") or path.exists():
        if not path.is_file():
            raise ScenarioError(f"scenario file {text!r} does not exist")
        try:
            data = tomllib.loads(path.read_text())
        except tomllib.TOMLDecodeError as e:
            raise ScenarioError(f"scenario file {text!r} is not valid TOML: {e}") from None
        name = str(data.get("name", path.stem))
        source = str(path.resolve())
    else:
        data = _read_named(text)
        name, source = text, f"package:{text}"
    data = _resolve(data, (name,), name)
    return scenario_from_dict(data, name=name, source=source)


def _deep_merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


class _Table:
    """Reads one TOML table, remembering which keys were used, so unknown keys can be reported."""

    def __init__(self, scenario: str, path: str, data: Any):
        if not isinstance(data, dict):
            raise ScenarioError(f"scenario {scenario!r}: [{path}] must be a table, got {data!r}")
        self.scenario, self.path, self.data, self.used = scenario, path, data, set()

    def get(self, key: str, default=None):
        self.used.add(key)
        return self.data.get(key, default)

    def has(self, key: str) -> bool:
        return key in self.data

    def sub(self, key: str) -> _Table:
        self.used.add(key)
        return _Table(self.scenario, f"{self.path}.{key}" if self.path else key, self.data.get(key, {}))

    def error(self, key: str, rule: str, value) -> ScenarioError:
        where = f"{self.path}.{key}" if self.path else key
        return ScenarioError(f"scenario {self.scenario!r}: {where} must be {rule}, got {value!r}")

    def finish(self, allowed_extra: tuple[str, ...] = ()) -> None:
        unknown = set(self.data) - self.used - set(allowed_extra)
        if unknown:
            where = f"[{self.path}]" if self.path else "the top level"
            known = ", ".join(sorted(self.used | set(allowed_extra)))
            raise ScenarioError(f"scenario {self.scenario!r}: unknown field(s) {sorted(unknown)} in {where} "
                                f"(known here: {known})")


def _dataclass_from(table: _Table, cls, fixed: dict | None = None, tuples: tuple[str, ...] = ()):
    """Build ``cls`` from the table's keys that are fields of ``cls``; every field optional."""
    kwargs = dict(fixed or {})
    for f in dataclasses.fields(cls):
        if f.name in kwargs or not table.has(f.name):
            continue
        v = table.get(f.name)
        if f.name in tuples or isinstance(v, list):
            v = tuple(tuple(x) if isinstance(x, list) else x for x in v) if isinstance(v, list) else v
        kwargs[f.name] = v
    table.finish()
    try:
        return cls(**kwargs)
    except ParameterError as e:
        raise ScenarioError(f"scenario {table.scenario!r}: {e}") from None
    except TypeError as e:
        raise ScenarioError(f"scenario {table.scenario!r}: [{table.path}] {e}") from None


def _date(table: _Table, key: str, value) -> dt.date:
    if isinstance(value, dt.date) and not isinstance(value, dt.datetime):
        return value
    try:
        return dt.date.fromisoformat(str(value))
    except ValueError:
        raise table.error(key, "a date YYYY-MM-DD", value) from None


def _days(table: _Table, key: str) -> tuple[dt.date, ...]:
    """A day list: [first, last] as an inclusive range {start, end}, or a list of dates."""
    v = table.get(key)
    if isinstance(v, dict):
        a, b = _date(table, key, v.get("start")), _date(table, key, v.get("end"))
        extra = set(v) - {"start", "end", "exclude"}
        if extra:
            raise table.error(key, "{start = ..., end = ..., exclude = [...]}", v)
        if b < a:
            raise table.error(key, "a range with end >= start", v)
        excl = {_date(table, key, x) for x in v.get("exclude", [])}
        return tuple(a + dt.timedelta(days=i) for i in range((b - a).days + 1) if a + dt.timedelta(days=i) not in excl)
    if isinstance(v, list) and v:
        return tuple(_date(table, key, x) for x in v)
    raise table.error(key, "a date range {start, end} or a non-empty list of dates", v)


def _building(t: _Table, scenario: str) -> BuildingParams:
    file = t.get("file", "building_7zone.toml")
    entry = resources.files("twin") / "data" / str(file)
    if not entry.is_file():
        p = Path(str(file))
        if not p.is_file():
            raise t.error("file", "a building TOML shipped in twin/data or a path", file)
        text = p.read_text()
    else:
        text = entry.read_text()
    data = tomllib.loads(text)
    merged = dict(data)
    for k, v in t.data.items():
        if k != "file":
            merged[k] = v
    inner = _Table(scenario, t.path, merged)
    fixed = {}
    try:
        fixed["exterior_walls"] = tuple((int(w[0]) - 1, float(w[1]), float(w[2])) for w in inner.get("exterior_walls"))
        fixed["interior_walls"] = tuple((int(w[0]) - 1, int(w[1]) - 1, float(w[2]))
                                        for w in inner.get("interior_walls", []))
    except (TypeError, ValueError, IndexError):
        raise inner.error("exterior_walls", "lists [zone 1..n, area, azimuth] and interior_walls [zone, zone, area]",
                          merged.get("exterior_walls")) from None
    b = _dataclass_from(inner, BuildingParams, fixed)
    t.used |= set(t.data)
    return b


def _hvac(t: _Table, building: BuildingParams) -> HvacParams:
    n = building.n_zones
    fixed = {}
    for key in ("min_flow_kg_s", "max_flow_kg_s"):
        v = t.get(key)
        if v is None and key == "min_flow_kg_s":
            v = 0.0
        if v is None:
            # default sizing: 0.0045 kg/s per m3 of zone volume (about 15 air changes per hour)
            v = [round(0.0045 * vol, 4) for vol in building.zone_volume_m3]
        if isinstance(v, (int, float)):
            v = [float(v)] * n
        if not isinstance(v, list) or len(v) != n:
            raise t.error(key, f"a number or a list of {n} flows", v)
        fixed[key] = tuple(float(x) for x in v)
    return _dataclass_from(t, HvacParams, fixed)


def scenario_from_dict(data: dict, *, name: str = "custom", source: str = "") -> Scenario:
    """Build a :class:`Scenario` from a parsed TOML dictionary (``extends`` already resolved)."""
    from .weather import Site  # local: weather pulls in pvlib

    raw = _deep_merge({}, data)
    top = _Table(name, "", data)
    top.get("name")
    description = str(top.get("description", ""))

    building = _building(top.sub("building"), name)
    hvac = _hvac(top.sub("hvac"), building)
    pv = _dataclass_from(top.sub("pv"), PvParams)
    battery = _dataclass_from(top.sub("battery"), BatteryParams)
    diesel = _dataclass_from(top.sub("diesel"), DieselParams)
    mt = top.sub("moisture")
    enabled = mt.get("enabled", False)
    if not isinstance(enabled, bool):
        raise mt.error("enabled", "true or false", enabled)
    moisture = _dataclass_from(mt, MoistureParams)

    gt = top.sub("grid")
    outages = []
    for k, o in enumerate(gt.get("outages", []) or []):
        if not isinstance(o, dict) or set(o) - {"date", "start", "end"} or not {"date", "start", "end"} <= set(o):
            raise gt.error(f"outages[{k}]", "{date = YYYY-MM-DD, start = 'HH:MM', end = 'HH:MM'}", o)
        out = Outage(_date(gt, f"outages[{k}].date", o["date"]), str(o["start"]), str(o["end"]))
        try:
            if not out.start_h < out.end_h:
                raise gt.error(f"outages[{k}]", "a window with end after start", o)
        except ParameterError as e:
            raise ScenarioError(f"scenario {name!r}: {e}") from None
        outages.append(out)
    grid = _dataclass_from(gt, GridParams)

    tt = top.sub("time")
    slot_s, substep_s = tt.get("slot_s", 1800), tt.get("substep_s", 300)
    tt.finish()
    loads = _dataclass_from(top.sub("loads"), LoadParams, tuples=("workdays",))
    pt = top.sub("plant")
    base_load = pt.get("base_load_kw", 2.0)
    pt.finish()
    try:
        params = PlantParams(building=building, hvac=hvac, pv=pv, battery=battery, diesel=diesel, grid=grid,
                             moisture=moisture if enabled else None, base_load_kw=float(base_load), slot_s=int(slot_s),
                             substep_s=int(substep_s))
    except ParameterError as e:
        raise ScenarioError(f"scenario {name!r}: {e}") from None

    comfort = _dataclass_from(top.sub("comfort"), ComfortParams, tuples=("occupied_c", "unoccupied_c", "criticality"))
    if comfort.criticality and len(comfort.criticality) != building.n_zones:
        raise ScenarioError(f"scenario {name!r}: comfort.criticality must hold {building.n_zones} values, "
                            f"got {list(comfort.criticality)}")

    price = _dataclass_from(top.sub("price"), PriceSpec)
    if price.source not in PRICE_SOURCES:
        raise ScenarioError(f"scenario {name!r}: price.source must be one of {PRICE_SOURCES}, got {price.source!r}")
    if price.source == "flat" and not (price.flat_rs_per_kwh and price.flat_rs_per_kwh > 0):
        raise ScenarioError(f"scenario {name!r}: price.flat_rs_per_kwh must be > 0 for source 'flat', "
                            f"got {price.flat_rs_per_kwh!r}")
    weather = _dataclass_from(top.sub("weather"), WeatherSpec)
    if weather.source not in WEATHER_SOURCES:
        raise ScenarioError(f"scenario {name!r}: weather.source must be one of {WEATHER_SOURCES}, "
                            f"got {weather.source!r}")
    forecast = _dataclass_from(top.sub("forecast"), ForecastSpec)
    if forecast.error not in FORECAST_ERROR_LEVELS:
        raise ScenarioError(f"scenario {name!r}: forecast.error must be one of {FORECAST_ERROR_LEVELS}, "
                            f"got {forecast.error!r}")
    sensors = _dataclass_from(top.sub("sensors"), SensorSpec, tuples=("stuck_zones",))
    for z in sensors.stuck_zones:
        if not 1 <= z <= building.n_zones:
            raise ScenarioError(f"scenario {name!r}: sensors.stuck_zones must hold zones 1..{building.n_zones}, "
                                f"got {list(sensors.stuck_zones)}")

    site = _dataclass_from(top.sub("site"), Site)

    it = top.sub("initial")
    t0 = it.get("zone_temperature_c", 28.0)
    if isinstance(t0, (int, float)):
        t0 = [float(t0)] * building.n_zones
    if not isinstance(t0, list) or len(t0) != building.n_zones or not all(math.isfinite(x) for x in t0):
        raise it.error("zone_temperature_c", f"a number or a list of {building.n_zones} temperatures", t0)
    soc0 = float(it.get("soc", 0.5))
    if not battery.soc_min <= soc0 <= battery.soc_max:
        raise it.error("soc", f"in [{battery.soc_min}, {battery.soc_max}]", soc0)
    initial = InitialState(tuple(float(x) for x in t0), soc0, float(it.get("dg_power_kw", 0.0)))
    it.finish()

    dtab = top.sub("days")
    train, test = _days(dtab, "train"), _days(dtab, "test")
    dtab.finish()
    overlap = sorted(set(train) & set(test))
    if overlap:
        raise ScenarioError(f"scenario {name!r}: days.train and days.test must be disjoint, both hold "
                            f"{[d.isoformat() for d in overlap[:5]]}")
    top.finish()
    return Scenario(name=name, description=description, params=params, site=site, loads=loads, comfort=comfort,
                    price=price, weather=weather, forecast=forecast, sensors=sensors, initial=initial,
                    outages=tuple(outages), train_days=train, test_days=test, source=source, raw=raw)
