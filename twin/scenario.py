"""Scenarios: TOML files that fix the site, the plant, loads, comfort, tariff, weather, forecast and
sensor errors, outages and the training and test days.

Named scenarios ship in ``twin/scenarios/``; a user's own file works the same way and may start from a
named one with ``extends = "kolkata-summer"`` (tables are merged key by key).

Every table has a typed schema (msgspec, :func:`schema`): strict types (no ``"30"`` for a number, no
``"no"`` for a boolean, no ``5.0`` for an integer), finite bounded numbers (seeds >= 0, no ``1e400``),
unknown fields rejected. The fields of each table are those of the parameter dataclass it fills
(:class:`twin.params.BatteryParams` for ``[battery]``, ...), read from the dataclass itself, so the two
cannot drift apart; the physical rules that tie fields together stay in the dataclasses'
``__post_init__``. Every error is a :class:`ScenarioError` naming the scenario, the field and the value.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import functools
import math
import tomllib
import types
import typing
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal, Union

import msgspec
from msgspec import UNSET, Meta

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
from .schema import PATTERN_NAMES

__all__ = [
    "Scenario",
    "ScenarioError",
    "ComfortParams",
    "ModelScales",
    "Outage",
    "PriceSpec",
    "WeatherSpec",
    "ForecastSpec",
    "SensorSpec",
    "InitialState",
    "load_scenario",
    "load_model_table",
    "tables_with_model",
    "HIDDEN_PLANT_TABLES",
    "model_params",
    "list_scenarios",
    "scenario_from_dict",
    "check_tables",
    "self_contained_tables",
    "building_table",
    "model_tables",
    "schema",
    "BUILDING_FILES",
    "FORECAST_ERROR_LEVELS",
    "COMFORT_OBJECTIVES",
]

FORECAST_ERROR_LEVELS = ("none", "low", "medium", "high")
PRICE_SOURCES = ("cesc-tod-2016", "tod-2024", "iex-synthetic", "paper", "flat")
WEATHER_SOURCES = ("kolkata-synthetic", "paper-day")
COMFORT_OBJECTIVES = ("band", "criticality")
#: where a ``[building]`` table's ``file`` may be looked up: anywhere (a path, or twin/data), only in the
#: package's twin/data, or nowhere (the table must hold the building's parameters in full)
BUILDING_FILES = ("any", "package", "none")
DEFAULT_BUILDING_FILE = "building_7zone.toml"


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
class ModelScales:
    """Multipliers that make the model the controllers are told (``[model]``) differ from its base (the
    plant's parameters, or a model file's): the mismatch of a study, or of a building nobody measured.

    Per-zone multipliers take one number (every zone) or a list of one per zone. They multiply what the
    base already has (a model file's calibrated scales included).
    """

    capacitance_scale: float | tuple[float, ...] = 1.0
    """Zone capacitances. [-]"""
    envelope_ua_scale: float | tuple[float, ...] = 1.0
    """Conductances to outdoors (walls, windows, roof, infiltration). [-]"""
    interior_ua_scale: float = 1.0
    """Interior wall conductances. [-]"""
    solar_aperture_scale: float | tuple[float, ...] = 1.0
    """Solar gains (glazing and sol-air aperture). [-]"""
    internal_gains_scale: float | tuple[float, ...] = 1.0
    """Scheduled internal gains reaching the zones. [-]"""
    chiller_cop_scale: float = 1.0
    """Chiller COP. [-]"""
    fan_coefficient_scale: float = 1.0
    """Fan coefficient k_f. [-]"""
    pv_scale: float = 1.0
    """PV output (the array's area). [-]"""
    battery_capacity_scale: float = 1.0
    """Battery capacity. [-]"""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            vals = v if isinstance(v, tuple) else (v,)
            if not vals or not all(math.isfinite(x) and 0 < x <= 100 for x in vals):
                raise ParameterError(f"model.{f.name} must be > 0 and <= 100 (a number or one per zone), "
                                     f"got {list(vals) if isinstance(v, tuple) else v!r}")

    @property
    def is_identity(self) -> bool:
        return all(all(x == 1.0 for x in (v if isinstance(v, tuple) else (v,)))
                   for v in (getattr(self, f.name) for f in dataclasses.fields(self)))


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
    """Days a learning agent trains on (the validation days are not among them)."""
    test_days: tuple[dt.date, ...]
    """Held-out days every comparison reports on; never used to train or to select."""
    validation_days: tuple[dt.date, ...] = ()
    """Held-out days for model selection and design choices (``[days] validation``: a number N, the last N
    days of ``train``, or dates); disjoint from both other splits."""
    source: str = ""
    raw: dict = field(default_factory=dict, repr=False, compare=False)
    model_params: PlantParams | None = None
    """The model the controllers and the estimator are told (``[model]``); None: the plant's own."""
    model_source: str = "plant"
    """Where the model comes from: "plant", "[model]" (multipliers or tables), or "file:<path>"."""
    model_table: dict = field(default_factory=dict, repr=False, compare=False)
    """The ``[model]`` table, its file read in (what a config message carries)."""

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
        raw = _deep_merge(self.raw, _plain(sections))
        return scenario_from_dict(raw, name=self.name, source=self.source)

    def with_model(self, model: str | Path | dict | None) -> Scenario:
        """A copy whose controllers are told ``model``: a model file (``cotwin calibrate`` writes one), a
        ``[model]`` table, or None for the plant's own parameters. It replaces any ``[model]`` the scenario
        has."""
        raw = dict(self.raw)
        raw.pop("model", None)
        family = raw.pop("family", None)  # a building family's member keeps its record (twin/family.py)
        if model is not None:
            raw["model"] = {"file": str(model)} if isinstance(model, (str, Path)) else _plain(model)
        out = scenario_from_dict(raw, name=self.name, source=self.source)
        if family is not None:
            out.raw["family"] = family
        return out

    def as_told(self) -> Scenario:
        """A copy that holds only what the controllers are told: its plant tables (``building``, ``hvac``,
        ``pv``, ``battery``) are the told model's in full and it has no ``[model]``, so that a process
        given a model file keeps no copy of the plant's parameters (its ``model_source`` still names the
        model). Unchanged when the controllers are told the plant's own parameters."""
        if self.model_params is None:
            return self
        raw = {k: v for k, v in self.raw.items() if k != "model"}
        raw.update(model_tables(self.model_params))
        told = scenario_from_dict(raw, name=self.name, source=self.source)
        return dataclasses.replace(told, model_source=self.model_source)


#: the tables a plant that publishes no building model leaves out of its config: the parameters a
#: calibration identifies (the thermal network, the chiller and the fan); PV, battery, generator and
#: grid are nameplate data a site states
HIDDEN_PLANT_TABLES = ("building", "hvac")


def tables_with_model(tables: dict, model: str | Path, *, name: str = "custom") -> dict:
    """Scenario tables that lack the building (a plant that publishes no building model) completed from a
    model file: its component tables stand in for the plant's and its multipliers, if any, are the
    ``[model]`` (so that they apply once); call :meth:`Scenario.as_told` on the result."""
    data = load_model_table(model, scenario=name)
    if "building" not in data:
        raise ScenarioError(f"scenario {name!r}: model file {str(model)!r} has no [building] table, and the "
                            "scenario carries none (a plant that publishes no building model needs one)")
    out = {k: v for k, v in tables.items() if k != "model"}
    out.update({k: data[k] for k in _MODEL_COMPONENTS if k in data})
    out["model"] = {k: v for k, v in data.items() if k not in _MODEL_COMPONENTS}
    return out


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
    if "/" in name or "\\" in name or not entry.is_file():
        known = ", ".join(n for n, _ in list_scenarios())
        raise ScenarioError(f"unknown scenario {name!r}; shipped scenarios: {known} (or give a path to a .toml file)")
    return tomllib.loads(entry.read_text())


def _resolve(data: dict, seen: tuple[str, ...], name: str) -> dict:
    base_name = data.pop("extends", None)
    if base_name is None:
        return data
    if not isinstance(base_name, str):
        raise ScenarioError(f"scenario {name!r}: extends must be the name of a shipped scenario, got {base_name!r}")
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
        except (tomllib.TOMLDecodeError, ValueError) as e:  # ValueError: an integer beyond 4300 digits
            raise ScenarioError(f"scenario file {text!r} is not valid TOML: {str(e)[:200]}") from None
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


def _plain(obj):
    """Python values a TOML file could hold: numpy scalars and arrays to numbers and lists, tuples to lists."""
    if isinstance(obj, dict):
        return {k: _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    item = getattr(obj, "tolist", None)  # numpy scalars (np.float64 is a float, but not to a strict schema)
    if item is not None and type(obj) not in (bool, int, float, str):
        return _plain(item())
    return obj


# ------------------------------------------------------------------------------------------------
# The schema: one msgspec Struct per table, its fields read from the dataclass the table fills

Number = Annotated[float, Meta(ge=-1e12, le=1e12)]
"""Any number of a scenario: finite and not absurd (the dataclasses check the physical range)."""
Integer = Annotated[int, Meta(ge=-(2**53), le=2**53)]
Seed = Annotated[int, Meta(ge=0, le=2**32 - 1)]
Text = Annotated[str, Meta(max_length=256)]
_MAX_ZONES = 256
Zone = Annotated[int, Meta(ge=1, le=_MAX_ZONES)]
"""A zone number, 1-based as in the TOML files."""
Clock = Annotated[str, Meta(pattern=r"^\d{2}:\d{2}\Z")]
Slots = Annotated[int, Meta(ge=1, le=86_400)]
Numbers = Annotated[list[Number], Meta(max_length=_MAX_ZONES)]
NumberOrNumbers = Union[Number, Numbers]  # noqa: UP007 - a msgspec union, built at import
Band = tuple[Number, Number]

PATTERN_NAMES[r"^\d{2}:\d{2}\Z"] = "a clock time 'HH:MM'"
PATTERN_NAMES[r"^[^\x00-\x1f\x7f*$?#/\\]{1,64}\Z"] = ("a label of 1-64 characters without control characters or "
                                                       "* $ ? # / \\")


class DayRange(msgspec.Struct, forbid_unknown_fields=True):
    start: dt.date
    end: dt.date
    exclude: list[dt.date] = []


Days = Union[Annotated[list[dt.date], Meta(min_length=1, max_length=36_600)], DayRange]  # noqa: UP007


class DaysTable(msgspec.Struct, forbid_unknown_fields=True):
    train: Days
    test: Days
    #: the last N days of ``train`` held out for validation, or dates of their own
    validation: Union[Annotated[int, Meta(ge=0, le=36_600)], Days] = 0  # noqa: UP007


class OutageTable(msgspec.Struct, forbid_unknown_fields=True):
    date: dt.date
    start: Clock
    end: Clock


class TimeTable(msgspec.Struct, forbid_unknown_fields=True):
    slot_s: Slots = UNSET
    substep_s: Slots = UNSET


class PlantTable(msgspec.Struct, forbid_unknown_fields=True):
    base_load_kw: Number = UNSET


class CalibrationParameter(msgspec.Struct, forbid_unknown_fields=True):
    """One identified parameter of a model file's ``[calibration]`` (informational: controllers read the
    component tables)."""

    name: Text
    value: Number
    prior: Number
    lower: Number
    upper: Number
    unit: Text = ""
    zone: Text = ""
    std_error: Number = UNSET
    truth: Number = UNSET
    identifiable: bool = True


class CalibrationTable(msgspec.Struct, forbid_unknown_fields=True):
    """What ``cotwin calibrate`` found and how well the model predicts held-out data."""

    source: Annotated[str, Meta(max_length=4096)] = ""
    created: Text = ""
    method: Text = ""
    training_days: Annotated[list[dt.date], Meta(max_length=36_600)] = []
    validation_days: Annotated[list[dt.date], Meta(max_length=36_600)] = []
    parameters: Annotated[list[CalibrationParameter], Meta(max_length=4096)] = []
    one_slot_rmse_c: Numbers = []
    day_rmse_c: Numbers = []
    residual_reference_c: Number = UNSET
    """RMS of the one-slot residual on the validation days, all zones: the drift score's unit. [C]"""
    warnings: Annotated[list[Annotated[str, Meta(max_length=4096)]], Meta(max_length=256)] = []
    solve_s: Number = UNSET


class InitialTable(msgspec.Struct, forbid_unknown_fields=True):
    zone_temperature_c: NumberOrNumbers = UNSET
    soc: Number = UNSET
    dg_power_kw: Number = UNSET


def _simple(hint) -> Any:
    """The schema type of a dataclass field's type: strict, finite, bounded."""
    args = typing.get_args(hint)
    origin = typing.get_origin(hint)
    if origin in (Union, types.UnionType) and type(None) in args:
        rest = [a for a in args if a is not type(None)]  # TOML has no null: an optional field is just absent
        return _simple(rest[0]) if len(rest) == 1 else None
    if hint is float:
        return Number
    if hint is bool:
        return bool
    if hint is int:
        return Integer
    if hint is str:
        return Text
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            item = _simple(args[0])
            return None if item is None else Annotated[list[item], Meta(max_length=4096)]
        items = [_simple(a) for a in args]
        return None if None in items else tuple[tuple(items)]
    return None


def _table(name: str, cls, overrides: dict | None = None, extra: dict | None = None) -> type:
    """A Struct with a field per field of the dataclass ``cls`` (all optional: absent means the dataclass's
    default), typed by :func:`_simple` unless ``overrides`` says otherwise, plus ``extra`` fields."""
    hints = typing.get_type_hints(cls)
    fields_ = []
    for f in dataclasses.fields(cls):
        t = (overrides or {}).get(f.name) or _simple(hints[f.name])
        if t is None:
            raise TypeError(f"scenario schema: no table type for {cls.__name__}.{f.name} ({hints[f.name]}); "
                            "give one in twin/scenario.py")
        fields_.append((f.name, t, UNSET))
    for k, t in (extra or {}).items():
        fields_.append((k, t, UNSET))
    return msgspec.defstruct(f"{name.title()}Table", fields_, forbid_unknown_fields=True, module=__name__)


@dataclass(frozen=True)
class _Schema:
    root: type
    """The scenario file (or a config message's ``tables``)."""
    building_file: type
    """A building file of twin/data (the ``[building]`` table without ``file``)."""
    labels: dict
    """struct class -> "[table]" for messages."""
    tables: dict = field(default_factory=dict)
    """table name -> its struct class."""


@functools.cache
def schema() -> _Schema:
    """The typed schema of a scenario file, built once from the parameter dataclasses."""
    from .params import THERMAL_MASS_CLASSES_KJ_M2K
    from .weather import Site  # local: weather pulls in pvlib

    zone_names = Annotated[list[Annotated[str, Meta(pattern=r"^[^\x00-\x1f\x7f*$?#/\\]{1,64}\Z")]],
                           Meta(min_length=1, max_length=_MAX_ZONES)]
    building = {"zone_names": zone_names, "zone_volume_m3": Numbers,
                "exterior_walls": Annotated[list[tuple[Zone, Number, Number]], Meta(max_length=4096)],
                "interior_walls": Annotated[list[tuple[Zone, Zone, Number]], Meta(max_length=4096)],
                "extra_capacitance_kj_k": Numbers,
                "thermal_mass_class": Literal[tuple(THERMAL_MASS_CLASSES_KJ_M2K)]}
    tables = {
        "site": _table("site", Site),
        "building": _table("building", BuildingParams, building, {"file": Text}),
        "hvac": _table("hvac", HvacParams, {"min_flow_kg_s": NumberOrNumbers, "max_flow_kg_s": NumberOrNumbers}),
        "pv": _table("pv", PvParams),
        "battery": _table("battery", BatteryParams),
        "diesel": _table("diesel", DieselParams),
        "moisture": _table("moisture", MoistureParams, extra={"enabled": bool}),
        "grid": _table("grid", GridParams, extra={"outages": Annotated[list[OutageTable], Meta(max_length=10_000)]}),
        "time": TimeTable,
        "plant": PlantTable,
        "loads": _table("loads", LoadParams, {"seed": Seed, "workdays": Annotated[
            list[Annotated[int, Meta(ge=0, le=6)]], Meta(max_length=7)], "occupied_start": Clock,
            "occupied_end": Clock}),
        "comfort": _table("comfort", ComfortParams, {"occupied_c": Band, "unoccupied_c": Band,
                                                      "criticality": Numbers,
                                                      "objective": Literal[COMFORT_OBJECTIVES]}),
        "price": _table("price", PriceSpec, {"seed": Seed, "source": Literal[PRICE_SOURCES]}),
        "weather": _table("weather", WeatherSpec, {"seed": Seed, "source": Literal[WEATHER_SOURCES]}),
        "forecast": _table("forecast", ForecastSpec, {"seed": Seed, "error": Literal[FORECAST_ERROR_LEVELS]}),
        "sensors": _table("sensors", SensorSpec, {"seed": Seed, "stuck_zones": Annotated[list[Zone], Meta(
            max_length=_MAX_ZONES)], "stuck_from_slot": Annotated[int, Meta(ge=0, le=10**7)]}),
        "initial": InitialTable,
    }
    per_zone = {"capacitance_scale", "envelope_ua_scale", "solar_aperture_scale", "internal_gains_scale"}
    tables["model"] = _table("model", ModelScales, {k: NumberOrNumbers for k in per_zone}, {
        "file": Text, "description": Annotated[str, Meta(max_length=4096)], "building": tables["building"],
        "hvac": tables["hvac"], "pv": tables["pv"], "battery": tables["battery"], "calibration": CalibrationTable})
    fields_ = [("name", Text, UNSET), ("description", Annotated[str, Meta(max_length=4096)], UNSET)]
    fields_ += [(k, t, UNSET) for k, t in tables.items()]
    fields_.append(("days", DaysTable, UNSET))
    root = msgspec.defstruct("ScenarioFile", fields_, forbid_unknown_fields=True, module=__name__)
    bfields = [(f, t, UNSET) for f, t in zip(tables["building"].__struct_fields__,
                                              typing.get_type_hints(tables["building"], include_extras=True).values(),
                                              strict=True) if f != "file"]
    building_file = msgspec.defstruct("BuildingFile", bfields, forbid_unknown_fields=True, module=__name__)
    labels = {t: f"[{k}]" for k, t in tables.items()}
    labels.update({DaysTable: "[days]", OutageTable: "[[grid.outages]]", DayRange: "a day range",
                   building_file: "the building file", CalibrationTable: "[calibration]",
                   CalibrationParameter: "a calibrated parameter"})
    labels[tables["model"]] = "[model]"
    return _Schema(root, building_file, labels, tables)


def _convert(data: Any, typ: type, scenario: str, where: str = ""):
    """``data`` converted to ``typ`` strictly, or a ScenarioError naming scenario, field and value."""
    from .schema import explain

    try:
        return msgspec.convert(data, typ, strict=True)
    except msgspec.ValidationError as e:
        sentence = explain(e, data, typ, names=schema().labels)[1].replace("must be an object", "must be a table")
        raise ScenarioError(f"scenario {scenario!r}: {where}{sentence}") from None


def _given(table) -> dict:
    """The fields a table sets (absent ones keep the dataclass's default), lists as tuples."""
    if table is UNSET:
        return {}
    return {k: _tuples(getattr(table, k)) for k in table.__struct_fields__ if getattr(table, k) is not UNSET}


def _tuples(v):
    return tuple(_tuples(x) for x in v) if isinstance(v, (list, tuple)) else v


def _build(cls, kwargs: dict, scenario: str, label: str):
    try:
        return cls(**kwargs)
    except ValueError as e:  # ParameterError and the Site's own checks: they name the field and the value
        raise ScenarioError(f"scenario {scenario!r}: {e}") from None
    except TypeError as e:  # a required field absent
        raise ScenarioError(f"scenario {scenario!r}: {label} {e}") from None


def _day_list(spec, where: str, scenario: str) -> tuple[dt.date, ...]:
    if isinstance(spec, DayRange):
        if spec.end < spec.start:
            raise ScenarioError(f"scenario {scenario!r}: {where} must be a range with end >= start, got "
                                f"{spec.start} .. {spec.end}")
        excl = set(spec.exclude)
        n = (spec.end - spec.start).days + 1
        return tuple(d for d in (spec.start + dt.timedelta(days=i) for i in range(n)) if d not in excl)
    return tuple(spec)


def _read_building_file(file: str, scenario: str, building_files: str) -> dict:
    if building_files == "none":
        raise ScenarioError(f"scenario {scenario!r}: building.file must not be given here (a scenario received "
                            f"over the wire carries the building's parameters, never a file to open), got {file!r}")
    entry = resources.files("twin") / "data" / file
    if "/" not in file and "\\" not in file and entry.is_file():
        text = entry.read_text()
    elif building_files == "any" and Path(file).is_file():
        text = Path(file).read_text()
    else:
        where = "a building TOML shipped in twin/data" + (" or a path" if building_files == "any" else "")
        raise ScenarioError(f"scenario {scenario!r}: building.file must be {where}, got {file!r}")
    try:
        return tomllib.loads(text)
    except (tomllib.TOMLDecodeError, ValueError) as e:
        raise ScenarioError(f"scenario {scenario!r}: building file {file!r} is not valid TOML: "
                            f"{str(e)[:200]}") from None


def _building(table, scenario: str, building_files: str) -> BuildingParams:
    given = _given(table)
    file = given.pop("file", None)
    if file is None and building_files != "none":
        file = DEFAULT_BUILDING_FILE
    merged = {}
    if file is not None:
        data = _read_building_file(file, scenario, building_files)
        merged = _given(_convert(data, schema().building_file, scenario, f"building file {file!r}: "))
    merged.update(given)
    if "exterior_walls" in merged:
        merged["exterior_walls"] = tuple((z - 1, a, az) for z, a, az in merged["exterior_walls"])
    if "interior_walls" in merged:
        merged["interior_walls"] = tuple((i - 1, j - 1, a) for i, j, a in merged["interior_walls"])
    return _build(BuildingParams, merged, scenario, "[building]")


def _hvac(table, building: BuildingParams, scenario: str) -> HvacParams:
    given = _given(table)
    n = building.n_zones
    for key in ("min_flow_kg_s", "max_flow_kg_s"):
        v = given.get(key)
        if v is None:
            # default sizing: 0.0045 kg/s per m3 of zone volume (about 15 air changes per hour); no lower bound
            v = 0.0 if key == "min_flow_kg_s" else tuple(round(0.0045 * vol, 4) for vol in building.zone_volume_m3)
        if not isinstance(v, tuple):
            v = (float(v),) * n
        if len(v) != n:
            raise ScenarioError(f"scenario {scenario!r}: hvac.{key} must be a number or a list of {n} flows, got "
                                f"{list(v)!r}")
        given[key] = tuple(float(x) for x in v)
    return _build(HvacParams, given, scenario, "[hvac]")


_SCALE_FIELDS = tuple(f.name for f in dataclasses.fields(ModelScales))
_MODEL_COMPONENTS = ("building", "hvac", "pv", "battery")


def load_model_table(path: str | Path, *, scenario: str = "model") -> dict:
    """A model file (``cotwin calibrate`` writes them): its tables, checked against the ``[model]`` schema
    (strict types, unknown fields rejected; a model file names no other file)."""
    text = str(path)
    if not Path(text).is_file():
        raise ScenarioError(f"scenario {scenario!r}: model file {text!r} does not exist")
    try:
        data = tomllib.loads(Path(text).read_text())
    except (tomllib.TOMLDecodeError, ValueError) as e:
        raise ScenarioError(f"scenario {scenario!r}: model file {text!r} is not valid TOML: {str(e)[:200]}") from None
    typed = _convert(data, schema().tables["model"], scenario, f"model file {text!r}: ")
    if typed.file is not UNSET:
        raise ScenarioError(f"scenario {scenario!r}: model file {text!r}: file must not be given in a model file, "
                            f"got {typed.file!r}")
    return data


def model_params(table: dict, plant_tables: dict, *, name: str = "custom", building_files: str = "any"):
    """The model a ``[model]`` table tells the controllers: ``(building, hvac, pv, battery, source, table)``
    with ``source`` "[model]" or "file:<path>" and ``table`` the table with its file read in.

    The table's component tables (``building``, ``hvac``, ``pv``, ``battery``, from its ``file`` first, then
    its own) are merged key by key over the plant's (``plant_tables``, the scenario's raw tables); a
    ``building`` that names its zones is a building of its own and replaces the plant's. Its multipliers
    (:class:`ModelScales`) then multiply the result.
    """
    tab = dict(table)
    source = "[model]"
    file = tab.pop("file", None)
    if file is not None:
        if building_files == "none":
            raise ScenarioError(f"scenario {name!r}: model.file must not be given here (a scenario received over "
                                f"the wire carries its model in full, never a file to open), got {file!r}")
        if not isinstance(file, str):
            raise ScenarioError(f"scenario {name!r}: model.file must be a path to a model file, got {file!r}")
        tab = _deep_merge(load_model_table(file, scenario=name), tab)
        source = f"file:{file}"
    typed = _convert(tab, schema().tables["model"], name, "model.")
    comp = {}
    for k in _MODEL_COMPONENTS:
        base = dict(plant_tables.get(k) or {})
        own = tab.get(k)
        if own is not None:
            base = dict(own) if k == "building" and "zone_names" in own else _deep_merge(base, own)
        comp[k] = _convert(base, schema().tables[k], name, f"model.{k}: " if own is not None else "")
    building = _building(comp["building"], name, building_files)
    hvac = _hvac(comp["hvac"], building, name)
    pv = _build(PvParams, _given(comp["pv"]), name, "[model.pv]")
    battery = _build(BatteryParams, _given(comp["battery"]), name, "[model.battery]")
    scales = _build(ModelScales, {k: v for k, v in _given(typed).items() if k in _SCALE_FIELDS}, name, "[model]")
    n = building.n_zones

    def per_zone(current, factor, field_name):
        f = factor if isinstance(factor, tuple) else (float(factor),) * n
        if len(f) != n:
            raise ScenarioError(f"scenario {name!r}: model.{field_name} must be a number or a list of {n} values, "
                                f"got {list(f)!r}")
        c = (1.0,) * n if current is None else current
        out = tuple(float(a) * float(b) for a, b in zip(c, f, strict=True))
        return None if current is None and all(x == 1.0 for x in out) else out

    building = _build(BuildingParams, {**{f.name: getattr(building, f.name) for f in dataclasses.fields(building)},
                                       "capacitance_scale": per_zone(building.capacitance_scale,
                                                                     scales.capacitance_scale, "capacitance_scale"),
                                       "ua_exterior_scale": per_zone(building.ua_exterior_scale,
                                                                     scales.envelope_ua_scale, "envelope_ua_scale"),
                                       "ua_interior_scale": building.ua_interior_scale * scales.interior_ua_scale,
                                       "solar_aperture_scale": per_zone(building.solar_aperture_scale,
                                                                        scales.solar_aperture_scale,
                                                                        "solar_aperture_scale"),
                                       "internal_gains_scale": per_zone(building.internal_gains_scale,
                                                                        scales.internal_gains_scale,
                                                                        "internal_gains_scale")},
                      name, "[model.building]")
    hvac = dataclasses.replace(hvac, chiller_cop=hvac.chiller_cop * scales.chiller_cop_scale,
                               fan_coefficient_kw_s2_kg2=hvac.fan_coefficient_kw_s2_kg2 * scales.fan_coefficient_scale)
    pv = dataclasses.replace(pv, area_m2=pv.area_m2 * scales.pv_scale)
    battery = _build(BatteryParams, {**{f.name: getattr(battery, f.name) for f in dataclasses.fields(battery)},
                                     "capacity_kwh": battery.capacity_kwh * scales.battery_capacity_scale},
                     name, "[model.battery]")
    return building, hvac, pv, battery, source, tab


def model_tables(params: PlantParams) -> dict:
    """The component tables of a model in full (``building``, ``hvac``, ``pv``, ``battery``, every field): what a
    model file and a config message carry, enough to rebuild the same model with no file and no multiplier."""
    from .params import dataclass_to_dict

    out = {"building": building_table(params.building)}
    for k in ("hvac", "pv", "battery"):
        out[k] = {f: _plain(v) for f, v in dataclass_to_dict(getattr(params, k)).items() if v is not None}
    return out


def check_tables(data: dict, *, name: str = "custom", building_files: str = "any", where: str = ""):
    """The scenario tables ``data`` (``extends`` resolved) checked against the schema (types, bounds, unknown
    fields); returns the typed tables. ``where`` prefixes the field paths in errors (e.g. "tables.")."""
    if building_files not in BUILDING_FILES:
        raise ValueError(f"building_files must be one of {BUILDING_FILES}, got {building_files!r}")
    typed = _convert(data, schema().root, name, f"{where}." if where else "")
    if building_files == "none" and typed.building is not UNSET and typed.building.file is not UNSET:
        raise ScenarioError(f"scenario {name!r}: {where + '.' if where else ''}building.file must not be given here "
                            "(a scenario received over the wire carries the building's parameters, never a file "
                            f"to open), got {typed.building.file!r}")
    return typed


def scenario_from_dict(data: dict, *, name: str = "custom", source: str = "", building_files: str = "any") -> Scenario:
    """Build a :class:`Scenario` from a parsed TOML dictionary (``extends`` already resolved).

    ``building_files`` says where ``[building] file`` may be read: ``any`` (twin/data, else a path),
    ``package`` (twin/data only) or ``none`` (never: the table holds the building in full -- what a process
    that got the scenario over the wire uses, so that no payload can make it open a file).
    """
    from .weather import Site  # local: weather pulls in pvlib

    raw = _deep_merge({}, data)
    t = check_tables(data, name=name, building_files=building_files)
    description = "" if t.description is UNSET else t.description

    building = _building(t.building, name, building_files)
    hvac = _hvac(t.hvac, building, name)
    pv = _build(PvParams, _given(t.pv), name, "[pv]")
    battery = _build(BatteryParams, _given(t.battery), name, "[battery]")
    diesel = _build(DieselParams, _given(t.diesel), name, "[diesel]")
    moisture_given = _given(t.moisture)
    enabled = moisture_given.pop("enabled", False)
    moisture = _build(MoistureParams, moisture_given, name, "[moisture]")

    grid_given = _given(t.grid)
    outages = []
    for k, o in enumerate(t.grid.outages if t.grid is not UNSET and t.grid.outages is not UNSET else []):
        out = Outage(o.date, o.start, o.end)
        try:
            ok = out.start_h < out.end_h
        except ParameterError as e:
            raise ScenarioError(f"scenario {name!r}: {e}") from None
        if not ok:
            raise ScenarioError(f"scenario {name!r}: grid.outages[{k}] must be a window with end after start, got "
                                f"{o.start!r} .. {o.end!r}")
        outages.append(out)
    grid_given.pop("outages", None)
    grid = _build(GridParams, grid_given, name, "[grid]")

    plant = {**_given(t.time), **_given(t.plant)}
    params = _build(PlantParams, dict(building=building, hvac=hvac, pv=pv, battery=battery, diesel=diesel, grid=grid,
                                      moisture=moisture if enabled else None, **plant), name, "[plant]")

    loads = _build(LoadParams, _given(t.loads), name, "[loads]")
    comfort = _build(ComfortParams, _given(t.comfort), name, "[comfort]")
    if comfort.criticality and len(comfort.criticality) != building.n_zones:
        raise ScenarioError(f"scenario {name!r}: comfort.criticality must hold {building.n_zones} values, "
                            f"got {list(comfort.criticality)}")

    price = _build(PriceSpec, _given(t.price), name, "[price]")
    if price.source == "flat" and not (price.flat_rs_per_kwh and price.flat_rs_per_kwh > 0):
        raise ScenarioError(f"scenario {name!r}: price.flat_rs_per_kwh must be > 0 for source 'flat', "
                            f"got {price.flat_rs_per_kwh!r}")
    weather = _build(WeatherSpec, _given(t.weather), name, "[weather]")
    forecast = _build(ForecastSpec, _given(t.forecast), name, "[forecast]")
    sensors = _build(SensorSpec, _given(t.sensors), name, "[sensors]")
    for z in sensors.stuck_zones:
        if not 1 <= z <= building.n_zones:
            raise ScenarioError(f"scenario {name!r}: sensors.stuck_zones must hold zones 1..{building.n_zones}, "
                                f"got {list(sensors.stuck_zones)}")
    site = _build(Site, _given(t.site), name, "[site]")

    it = _given(t.initial)
    t0 = it.get("zone_temperature_c", 28.0)
    if not isinstance(t0, tuple):
        t0 = (float(t0),) * building.n_zones
    if len(t0) != building.n_zones:
        raise ScenarioError(f"scenario {name!r}: initial.zone_temperature_c must be a number or a list of "
                            f"{building.n_zones} temperatures, got {list(t0)!r}")
    soc0 = float(it.get("soc", 0.5))
    if not battery.soc_min <= soc0 <= battery.soc_max:
        raise ScenarioError(f"scenario {name!r}: initial.soc must be in [{battery.soc_min}, {battery.soc_max}], "
                            f"got {soc0!r}")
    initial = InitialState(tuple(float(x) for x in t0), soc0, float(it.get("dg_power_kw", 0.0)))

    if t.days is UNSET:
        raise ScenarioError(f"scenario {name!r}: [days] is missing (train and test days)")
    train, test = _day_list(t.days.train, "days.train", name), _day_list(t.days.test, "days.test", name)
    overlap = sorted(set(train) & set(test))
    if overlap:
        raise ScenarioError(f"scenario {name!r}: days.train and days.test must be disjoint, both hold "
                            f"{[d.isoformat() for d in overlap[:5]]}")
    val_spec = t.days.validation
    if isinstance(val_spec, int):  # the last N days of the train range are held out for validation
        if not val_spec < len(train):
            raise ScenarioError(f"scenario {name!r}: days.validation must be a number of days below the "
                                f"{len(train)} of days.train, or dates, got {val_spec!r}")
        validation = train[len(train) - val_spec:] if val_spec else ()
        train = train[:len(train) - val_spec]
    else:
        validation = _day_list(val_spec, "days.validation", name)
    for label, days in (("days.train", train), ("days.test", test)):
        if not days:
            raise ScenarioError(f"scenario {name!r}: {label} must hold at least one day, got none")
    for (la, da), (lb, db) in ((("train", train), ("validation", validation)), (("validation", validation),
                                                                                  ("test", test))):
        overlap = sorted(set(da) & set(db))
        if overlap:
            raise ScenarioError(f"scenario {name!r}: days.{la} and days.{lb} must be disjoint, both hold "
                                f"{[d.isoformat() for d in overlap[:5]]}")
    model, model_source, model_table = None, "plant", {}
    if t.model is not UNSET:
        b, h, p_, bt, model_source, model_table = model_params(data["model"], data, name=name,
                                                             building_files=building_files)
        if b.n_zones != building.n_zones:
            raise ScenarioError(f"scenario {name!r}: model.building must have the plant's {building.n_zones} zones, "
                                f"got {b.n_zones}")
        model = dataclasses.replace(params, building=b, hvac=h, pv=p_, battery=bt)
    return Scenario(name=name, description=description, params=params, site=site, loads=loads, comfort=comfort,
                    price=price, weather=weather, forecast=forecast, sensors=sensors, initial=initial,
                    outages=tuple(outages), train_days=train, test_days=test, validation_days=validation,
                    source=source, raw=raw, model_params=model, model_source=model_source,
                    model_table=model_table)


def building_table(b: BuildingParams) -> dict:
    """The ``[building]`` table that rebuilds ``b`` with no file: every field, zones 1-based as in TOML."""
    out = {}
    for f in dataclasses.fields(b):
        v = getattr(b, f.name)
        if v is None:
            continue  # TOML has no null: absent is the default
        if f.name == "exterior_walls":
            v = [[int(z) + 1, float(a), float(az)] for z, a, az in v]
        elif f.name == "interior_walls":
            v = [[int(i) + 1, int(j) + 1, float(a)] for i, j, a in v]
        elif isinstance(v, tuple):
            v = [_plain(x) for x in v]
        out[f.name] = _plain(v)
    return out


def self_contained_tables(sc: Scenario) -> dict:
    """The scenario's tables as plain JSON values, ``[building]`` replaced by the building's parameters in
    full (no ``file``): what the config message carries, enough to rebuild the scenario with
    ``building_files="none"``."""

    def plain(v):
        if isinstance(v, dict):
            return {str(k): plain(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        if isinstance(v, (dt.date, dt.datetime, dt.time)):
            return v.isoformat()
        return v

    out = plain(sc.raw)
    out["building"] = building_table(sc.params.building)
    if sc.model_params is not None:  # the model resolved: its tables in full, no file, no multiplier
        out["model"] = plain(model_tables(sc.model_params))
    return out
