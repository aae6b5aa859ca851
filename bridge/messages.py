"""The wire messages of cotwin: typed dataclasses, one JSON codec, validation on decode.

Every payload is one UTF-8 JSON object ``{"schema": 1, "kind": "<kind>", <header>, <body>}``. The header
(:class:`Message`'s fields) says where and when: site, building, the run's slot index, the date and the
slot of that day, the simulated time (ISO 8601 local time of the site and seconds since the start of the
run) and the slot length. ``docs/protocol.md`` lists every field with its type and unit.

:func:`decode` checks everything a receiver relies on -- the schema version, the kind, the building the
key promises, types, lengths (one value per zone, one per forecast slot), finiteness and physical
ranges -- and raises :class:`MessageError` naming the field; receivers count and log those, they never
crash on them. Unknown fields are ignored, so a newer sender may add fields without a version bump.
"""

from __future__ import annotations

import base64
import binascii
import datetime as dt
import json
import math
from dataclasses import MISSING, dataclass, field, fields
from typing import Any, ClassVar

import numpy as np

__all__ = [
    "SCHEMA_VERSION", "MessageError", "Message", "LastSlot", "Measurement", "ForecastMsg", "Estimate", "CommandMsg",
    "Diagnostics", "Truth", "ConfigMsg", "MESSAGE_TYPES", "encode", "decode", "jsonable", "header_for",
]

SCHEMA_VERSION = 1
_INF = math.inf
_ISO_DATE_LEN = 10


class MessageError(ValueError):
    """A payload that does not decode or validate; the message names the field and the problem."""


# ---------------------------------------------------------------------------------------------
# Field specifications (kept in the dataclass field metadata)
@dataclass(frozen=True)
class _Spec:
    kind: str                # float, int, bool, str, date, datetime, zones, series, matrix, ints, strs, dict,
    #                          square, object, boolseries
    lo: float = -_INF
    hi: float = _INF
    nullable: bool = False   # the field itself may be null
    null_items: bool = False  # items of a vector may be null (missing reading)
    cls: Any = None          # nested dataclass for kind "object"


def _f(kind: str, *, lo=-_INF, hi=_INF, nullable=False, null_items=False, cls=None, default=...):
    md = {"spec": _Spec(kind, lo, hi, nullable, null_items, cls)}
    if default is ...:
        return field(metadata=md)
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda d=default: type(d)(d), metadata=md)
    return field(default=default, metadata=md)


def _num(x, name: str, spec: _Spec) -> float | None:
    if x is None:
        if spec.nullable or spec.null_items:
            return None
        raise MessageError(f"{name} must be a number, got null")
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise MessageError(f"{name} must be a number, got {type(x).__name__} {_short(x)}")
    x = float(x)
    if not math.isfinite(x):
        raise MessageError(f"{name} must be finite, got {x!r}")
    if not spec.lo <= x <= spec.hi:
        raise MessageError(f"{name} must be in [{spec.lo:g}, {spec.hi:g}], got {x!r}")
    return x


def _short(x) -> str:
    s = repr(x)
    return s if len(s) <= 40 else s[:37] + "..."


_NUMBER_TYPES = (float, int)


def _vector(x, name: str, spec: _Spec, length: int | None) -> list:
    if not isinstance(x, list):
        raise MessageError(f"{name} must be a list, got {type(x).__name__} {_short(x)}")
    if length is not None and len(x) != length:
        raise MessageError(f"{name} must hold {length} values, got {len(x)}")
    if x and all(type(v) in _NUMBER_TYPES for v in x):  # fast path: plain numbers (JSON has no NaN literal)
        lo, hi = min(x), max(x)
        if math.isfinite(lo) and math.isfinite(hi) and spec.lo <= lo and hi <= spec.hi:
            return [float(v) for v in x]
    item = _Spec("float", spec.lo, spec.hi, False, spec.null_items)
    return [_num(v, f"{name}[{i}]", item) for i, v in enumerate(x)]


#: field kinds that may travel as packed arrays (the compact form), and their number of dimensions
PACKABLE = {"zones": 1, "series": 1, "matrix": 2, "square": 2}


def _pack(value: list) -> dict:
    """The compact form of a numeric list or list of rows: little-endian float64, base64, with its shape."""
    a = np.asarray(value, dtype="<f8")
    return {"f8": base64.b64encode(a.tobytes()).decode("ascii"), "shape": list(a.shape)}


def _unpack(value: dict, name: str, spec: _Spec, ctx: dict) -> list:
    """Validate a packed array ``{"f8": base64, "shape": [...]}`` as the list field it stands for."""
    k = spec.kind
    if set(value) != {"f8", "shape"}:
        raise MessageError(f"{name} must be a list or a packed array {{f8, shape}}, got keys {sorted(value)[:5]}")
    shape = value["shape"]
    if (not isinstance(shape, list) or len(shape) != PACKABLE[k]
            or not all(isinstance(d, int) and not isinstance(d, bool) and 0 <= d <= 100_000 for d in shape)):
        raise MessageError(f"{name}.shape must be {PACKABLE[k]} sizes, got {_short(shape)}")
    if not isinstance(value["f8"], str):
        raise MessageError(f"{name}.f8 must be a base64 string, got {_short(value['f8'])}")
    try:
        raw = base64.b64decode(value["f8"], validate=True)
    except (binascii.Error, ValueError):
        raise MessageError(f"{name}.f8 is not valid base64") from None
    if len(raw) != 8 * math.prod(shape):
        raise MessageError(f"{name}.f8 holds {len(raw)} bytes, the shape {shape} needs {8 * math.prod(shape)}")
    a = np.frombuffer(raw, dtype="<f8").reshape(shape)
    rows = shape[0]
    want_rows = {"zones": ctx.get("n_zones"), "series": ctx.get("horizon"), "matrix": ctx.get("horizon"),
                 "square": None}[k]
    if want_rows is not None and rows != want_rows:
        raise MessageError(f"{name} must hold {want_rows} {'rows' if a.ndim == 2 else 'values'}, got {rows}")
    if k == "matrix" and ctx.get("n_zones") is not None and shape[1] != ctx["n_zones"]:
        raise MessageError(f"{name} rows must hold {ctx['n_zones']} values, got {shape[1]}")
    if k == "square" and (rows == 0 or shape[1] != rows):
        raise MessageError(f"{name} must be a non-empty square matrix, got shape {shape}")
    if k == "zones" and rows == 0:
        raise MessageError(f"{name} must hold one value per zone, got an empty list")
    if a.size and not np.isfinite(a).all():
        raise MessageError(f"{name} must be finite, got {a[~np.isfinite(a)][0]!r}")
    if a.size and (a.min() < spec.lo or a.max() > spec.hi):
        raise MessageError(f"{name} must be in [{spec.lo:g}, {spec.hi:g}], got {a.min()!r} .. {a.max()!r}")
    if k == "square" and np.any(np.diag(a) < 0):
        raise MessageError(f"{name} diagonal must be >= 0 (variances)")
    if k == "zones":
        ctx.setdefault("n_zones", rows)
    if k == "matrix" and rows:
        ctx.setdefault("n_zones", shape[1])
    return a.tolist()


def _check_field(value, name: str, spec: _Spec, ctx: dict):
    """Validate and normalise one field value; ``ctx`` carries the expected lengths (n zones, horizon)."""
    if value is None and spec.nullable:
        return None
    k = spec.kind
    if k in PACKABLE and isinstance(value, dict):
        return _unpack(value, name, spec, ctx)
    if k == "float":
        return _num(value, name, spec)
    if k == "int":
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                value = int(value)
            else:
                raise MessageError(f"{name} must be an integer, got {_short(value)}")
        if not spec.lo <= value <= spec.hi:
            raise MessageError(f"{name} must be in [{spec.lo:g}, {spec.hi:g}], got {value}")
        return value
    if k == "bool":
        if not isinstance(value, bool):
            raise MessageError(f"{name} must be true or false, got {_short(value)}")
        return value
    if k == "str":
        if not isinstance(value, str) or len(value) > 4096:
            raise MessageError(f"{name} must be a string (at most 4096 characters), got {_short(value)}")
        return value
    if k == "date":
        if not isinstance(value, str) or len(value) != _ISO_DATE_LEN:
            raise MessageError(f"{name} must be a date YYYY-MM-DD, got {_short(value)}")
        try:
            dt.date.fromisoformat(value)
        except ValueError:
            raise MessageError(f"{name} must be a date YYYY-MM-DD, got {_short(value)}") from None
        return value
    if k == "datetime":
        if not isinstance(value, str):
            raise MessageError(f"{name} must be an ISO 8601 date-time, got {_short(value)}")
        try:
            dt.datetime.fromisoformat(value)
        except ValueError:
            raise MessageError(f"{name} must be an ISO 8601 date-time, got {_short(value)}") from None
        return value
    if k == "zones":
        out = _vector(value, name, spec, ctx.get("n_zones"))
        if not out:
            raise MessageError(f"{name} must hold one value per zone, got an empty list")
        ctx.setdefault("n_zones", len(out))
        return out
    if k == "series":
        return _vector(value, name, spec, ctx.get("horizon"))
    if k == "boolseries":
        if not isinstance(value, list) or not all(isinstance(v, bool) for v in value):
            raise MessageError(f"{name} must be a list of true/false, got {_short(value)}")
        if ctx.get("horizon") is not None and len(value) != ctx["horizon"]:
            raise MessageError(f"{name} must hold {ctx['horizon']} values, got {len(value)}")
        return list(value)
    if k == "matrix":  # (horizon, n_zones)
        if not isinstance(value, list):
            raise MessageError(f"{name} must be a list of rows, got {_short(value)}")
        if ctx.get("horizon") is not None and len(value) != ctx["horizon"]:
            raise MessageError(f"{name} must hold {ctx['horizon']} rows, got {len(value)}")
        item = _Spec("zones", spec.lo, spec.hi)
        return [_check_field(row, f"{name}[{i}]", item, ctx) for i, row in enumerate(value)]
    if k == "square":
        if not isinstance(value, list) or not value:
            raise MessageError(f"{name} must be a non-empty square matrix, got {_short(value)}")
        m = len(value)
        rows = [_vector(row, f"{name}[{i}]", spec, m) for i, row in enumerate(value)]
        for i in range(m):
            if rows[i][i] < 0:
                raise MessageError(f"{name}[{i}][{i}] must be >= 0 (a variance), got {rows[i][i]!r}")
        return rows
    if k == "ints":
        if not isinstance(value, list) or not all(isinstance(v, int) and not isinstance(v, bool) for v in value):
            raise MessageError(f"{name} must be a list of integers, got {_short(value)}")
        n = ctx.get("n_zones")
        if any(v < 0 or (n is not None and v >= n) for v in value):
            raise MessageError(f"{name} must hold zone indices 0..{'n-1' if n is None else n - 1}, got {value}")
        return list(value)
    if k == "strs":
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise MessageError(f"{name} must be a list of strings, got {_short(value)}")
        return list(value)
    if k == "dict":
        if not isinstance(value, dict):
            raise MessageError(f"{name} must be an object, got {_short(value)}")
        return value
    if k == "object":
        if not isinstance(value, dict):
            raise MessageError(f"{name} must be an object, got {_short(value)}")
        return _build(spec.cls, value, ctx, prefix=f"{name}.")
    raise AssertionError(k)


def _build(cls, data: dict, ctx: dict, prefix: str = ""):
    kwargs = {}
    for f in fields(cls):
        spec: _Spec = f.metadata["spec"]
        if f.name not in data:
            if f.default is not MISSING or f.default_factory is not MISSING:
                continue
            raise MessageError(f"{prefix}{f.name} is missing")
        kwargs[f.name] = _check_field(data[f.name], prefix + f.name, spec, ctx)
    obj = cls(**kwargs)
    check = getattr(obj, "_check", None)
    if check is not None:
        check(ctx)
    return obj


# ---------------------------------------------------------------------------------------------
@dataclass
class Message:
    """The header every message carries."""

    KIND: ClassVar[str] = ""

    site: str = _f("str")
    """Site id (the second part of the key). [-]"""
    building: str = _f("str")
    """Building id (the third part of the key). [-]"""
    slot: int = _f("int", lo=0)
    """Index of the slot from the start of the run (0, 1, ...): the lockstep counter. [-]"""
    date: str = _f("date")
    """Local date of the slot, YYYY-MM-DD. [-]"""
    slot_of_day: int = _f("int", lo=0, hi=10_000)
    """Index of the slot within its day. [-]"""
    sim_time: str = _f("datetime")
    """Simulated local time of the start of the slot, ISO 8601 (no offset: site local time). [-]"""
    sim_time_s: float = _f("float", lo=0.0)
    """Simulated time since 00:00 of the run's first date. [s]"""
    slot_s: int = _f("int", lo=1, hi=86_400)
    """Length of a control slot. [s]"""

    def header(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(Message)}


@dataclass
class LastSlot:
    """Meter readings over the previous slot [t_(k-1), t_k] (means of powers, sums of energies and costs).

    Everything but ``flow_kg_s`` may be null where a plant has no such meter.
    """

    flow_kg_s: list = _f("zones", lo=0.0, hi=1000.0)
    """Supply airflow applied per zone, slot mean. [kg/s]"""
    fallback: bool = _f("bool", default=False)
    """True if the slot ran on the plant's local fallback, not on a controller's command. [-]"""
    outdoor_temperature_c: float | None = _f("float", lo=-80.0, hi=70.0, nullable=True, default=None)
    ghi_w_m2: float | None = _f("float", lo=0.0, hi=2000.0, nullable=True, default=None)
    pv_available_kw: float | None = _f("float", lo=0.0, nullable=True, default=None)
    pv_used_kw: float | None = _f("float", lo=0.0, nullable=True, default=None)
    pv_curtailed_kw: float | None = _f("float", lo=0.0, nullable=True, default=None)
    battery_kw: float | None = _f("float", nullable=True, default=None)
    battery_charge_kw: float | None = _f("float", lo=0.0, nullable=True, default=None)
    battery_discharge_kw: float | None = _f("float", lo=0.0, nullable=True, default=None)
    battery_loss_kw: float | None = _f("float", lo=0.0, nullable=True, default=None)
    dg_kw: float | None = _f("float", lo=0.0, nullable=True, default=None)
    dg_fuel_l: float | None = _f("float", lo=0.0, nullable=True, default=None)
    grid_import_kw: float | None = _f("float", lo=0.0, nullable=True, default=None)
    grid_export_kw: float | None = _f("float", lo=0.0, nullable=True, default=None)
    hvac_kw: float | None = _f("float", lo=0.0, nullable=True, default=None)
    non_hvac_kw: float | None = _f("float", lo=0.0, nullable=True, default=None)
    unserved_kw: float | None = _f("float", lo=0.0, nullable=True, default=None)
    price_rs_per_kwh: float | None = _f("float", nullable=True, default=None)
    sell_price_rs_per_kwh: float | None = _f("float", nullable=True, default=None)
    import_cost_rs: float | None = _f("float", nullable=True, default=None)
    export_revenue_rs: float | None = _f("float", nullable=True, default=None)
    fuel_cost_rs: float | None = _f("float", nullable=True, default=None)
    cost_rs: float | None = _f("float", nullable=True, default=None)
    comfort_lower_c: float | None = _f("float", lo=-60.0, hi=90.0, nullable=True, default=None)
    comfort_upper_c: float | None = _f("float", lo=-60.0, hi=90.0, nullable=True, default=None)


@dataclass
class Measurement(Message):
    """Sensor readings at the start of slot ``slot`` and the meters of the slot before (twin or hardware)."""

    KIND: ClassVar[str] = "measurement"

    zone_temperature_c: list = _f("zones", lo=-60.0, hi=90.0, null_items=True)
    """Zone air temperature readings; null for a missing reading. [C]"""
    outdoor_temperature_c: float = _f("float", lo=-80.0, hi=70.0)
    """Outdoor air temperature now. [C]"""
    soc: float | None = _f("float", lo=0.0, hi=1.0, nullable=True)
    """Battery state of charge reading; null if missing. [-]"""
    dg_power_kw: float = _f("float", lo=0.0, hi=1e5)
    """Diesel generator output now. [kW]"""
    price_rs_per_kwh: float = _f("float", lo=-1e5, hi=1e5)
    """Buying price of this slot. [Rs/kWh]"""
    sell_price_rs_per_kwh: float = _f("float", lo=-1e5, hi=1e5)
    """Selling price of this slot. [Rs/kWh]"""
    grid_available: bool = _f("bool")
    """False while the grid is out (islanded) in this slot. [-]"""
    comfort_lower_c: float = _f("float", lo=-60.0, hi=90.0)
    """Lower bound of this slot's comfort band. [C]"""
    comfort_upper_c: float = _f("float", lo=-60.0, hi=90.0)
    """Upper bound of this slot's comfort band. [C]"""
    occupied: bool = _f("bool")
    """Whether the building is occupied in this slot. [-]"""
    fallback: bool = _f("bool", default=False)
    """True while the plant runs on its local fallback (the previous slot had no valid command). [-]"""
    final: bool = _f("bool", default=False)
    """True for the closing measurement at the end of a run: readings only, no command expected. [-]"""
    last_slot: LastSlot | None = _f("object", cls=LastSlot, nullable=True, default=None)
    """Meters of the previous slot; null at the first slot of a run. [-]"""
    flags: list = _f("strs", default=[])
    """Free-form tags (e.g. "replay"). [-]"""
    zone_humidity_kg_kg: list | None = _f("zones", lo=0.0, hi=0.2, nullable=True, default=None)
    """Zone humidity ratio readings; null where the site measures none. [kg/kg]"""
    outdoor_humidity_kg_kg: float | None = _f("float", lo=0.0, hi=0.2, nullable=True, default=None)
    """Outdoor humidity ratio now; null if not measured. [kg/kg]"""

    def _check(self, ctx):
        if self.comfort_lower_c > self.comfort_upper_c:
            raise MessageError(f"comfort_lower_c must be <= comfort_upper_c, got {self.comfort_lower_c} > "
                               f"{self.comfort_upper_c}")


@dataclass
class ForecastMsg(Message):
    """Forecasts over ``horizon`` slots from this slot (lead 0) on, slot means, with their error model."""

    KIND: ClassVar[str] = "forecast"

    horizon: int = _f("int", lo=1, hi=10_000)
    error: str = _f("str")
    outdoor_c: list = _f("series", lo=-80.0, hi=70.0)
    ghi_w_m2: list = _f("series", lo=0.0, hi=2000.0)
    pv_kw: list = _f("series", lo=0.0)
    solar_gains_kw: list = _f("matrix")
    internal_gains_kw: list = _f("matrix")
    non_hvac_kw: list = _f("series", lo=0.0)
    price_rs_per_kwh: list = _f("series", lo=-1e5, hi=1e5)
    sell_price_rs_per_kwh: list = _f("series", lo=-1e5, hi=1e5)
    grid_available: list = _f("boolseries")
    occupied: list = _f("boolseries")
    comfort_lower_c: list = _f("series", lo=-60.0, hi=90.0)
    comfort_upper_c: list = _f("series", lo=-60.0, hi=90.0)
    outdoor_humidity_kg_kg: list | None = _f("series", lo=0.0, hi=0.2, nullable=True, default=None)
    ventilation_kg_s: list | None = _f("series", lo=0.0, hi=1e4, nullable=True, default=None)
    latent_gains_kw: list | None = _f("matrix", lo=0.0, hi=1e4, nullable=True, default=None)


@dataclass
class Estimate(Message):
    """The estimator's state at the start of slot ``slot``: state order [T_1..T_n, d_1..d_n, soc]."""

    KIND: ClassVar[str] = "estimate"

    zone_temperature_c: list = _f("zones", lo=-60.0, hi=90.0)
    """Estimated zone temperatures. [C]"""
    disturbance_kw: list = _f("zones", lo=-1e4, hi=1e4)
    """Estimated unmeasured heat gain per zone (offset-free MPC). [kW]"""
    soc: float = _f("float", lo=0.0, hi=1.0)
    """Estimated battery state of charge. [-]"""
    covariance: list = _f("square")
    """Covariance of the state, (2n+1) x (2n+1), units [C^2], [kW^2], [-]. [-]"""
    estimator: str = _f("str", default="")
    innovation_rejected: list = _f("ints", default=[])
    """Zones whose reading failed the innovation gate this slot. [-]"""
    predicted_only: list = _f("ints", default=[])
    """Zones without a usable reading this slot (missing or rejected): prediction only. [-]"""


@dataclass
class CommandMsg(Message):
    """Setpoints for slot ``slot``."""

    KIND: ClassVar[str] = "command"

    flow_kg_s: list = _f("zones", lo=0.0, hi=1000.0)
    """Supply airflow per zone. [kg/s]"""
    battery_kw: float = _f("float", lo=-1e5, hi=1e5)
    """Battery power at the bus, positive charging. [kW]"""
    dg_kw: float = _f("float", lo=0.0, hi=1e5)
    """Diesel generator power command. [kW]"""
    controller: str = _f("str", default="")
    """Name of the controller that decided. [-]"""
    act_ms: float | None = _f("float", lo=0.0, nullable=True, default=None)
    """Time the controller took to decide. [ms]"""
    source: str = _f("str", default="")
    """What the decision was based on: "measurement" or "estimate". [-]"""


@dataclass
class Diagnostics(Message):
    """Free-form figures of one process: counters, solve times, predicted trajectories (``*_plan``)."""

    KIND: ClassVar[str] = "diagnostics"

    role: str = _f("str")
    data: dict = _f("dict", default={})


@dataclass
class Truth(Message):
    """Simulation ground truth at the start of slot ``slot`` and the full record of the slot before."""

    KIND: ClassVar[str] = "truth"

    zone_temperature_c: list = _f("zones", lo=-60.0, hi=90.0)
    soc: float = _f("float", lo=0.0, hi=1.0)
    dg_power_kw: float = _f("float", lo=0.0)
    outdoor_temperature_c: float = _f("float", lo=-80.0, hi=70.0)
    last_slot: dict | None = _f("dict", nullable=True, default=None)
    """The twin's trajectory row of the previous slot (column name -> number or one value per zone)."""

    def _check(self, ctx):
        if self.last_slot is None:
            return
        for k, v in self.last_slot.items():
            if isinstance(v, list):
                _vector(v, f"last_slot.{k}", _Spec("float"), ctx.get("n_zones"))
            elif isinstance(v, bool) or v is None:
                continue
            elif isinstance(v, (int, float)):
                _num(v, f"last_slot.{k}", _Spec("float"))
            elif not isinstance(v, str):
                raise MessageError(f"last_slot.{k} must be a number, a list or a string, got {_short(v)}")


@dataclass
class ConfigMsg(Message):
    """The twin's answer to a ``config`` query: the scenario and the plant parameters."""

    KIND: ClassVar[str] = "config"

    scenario: str = _f("str")
    zone_names: list = _f("strs")
    dates: list = _f("strs")
    horizon: int = _f("int", lo=1)
    scenario_source: str = _f("str", default="")
    raw: dict = _f("dict", default={})
    """The scenario's TOML tables (``extends`` resolved, dates as strings)."""
    plant: dict = _f("dict", default={})
    """The plant parameters (twin.params dataclasses as nested objects)."""
    clock: str = _f("str", default="lockstep")

    def _check(self, ctx):
        if not self.zone_names:
            raise MessageError("zone_names must not be empty")


MESSAGE_TYPES: dict[str, type[Message]] = {c.KIND: c for c in (Measurement, ForecastMsg, Estimate, CommandMsg,
                                                               Diagnostics, Truth, ConfigMsg)}


# ---------------------------------------------------------------------------------------------
def _to_plain(obj):
    out = {}
    for f in fields(obj):
        v = getattr(obj, f.name)
        if hasattr(v, "__dataclass_fields__"):
            v = _to_plain(v)
        out[f.name] = v
    return out


def encode(msg: Message, *, compact: bool = False) -> bytes:
    """One JSON object; raises ValueError for non-finite numbers (never put NaN on the wire).

    ``compact``: the message's series, matrices and square matrices travel as packed arrays
    ``{"f8": <base64 of little-endian float64>, "shape": [...]}`` (about a quarter smaller, and several
    times faster to encode and decode). Every decoder accepts both forms.
    """
    body = {"schema": SCHEMA_VERSION, "kind": msg.KIND}
    body.update(_to_plain(msg))
    if compact:
        for f in fields(msg):
            v = body.get(f.name)
            spec = f.metadata.get("spec")
            if spec is not None and spec.kind in ("series", "matrix", "square") and isinstance(v, list) and v:
                a = np.asarray(v, dtype=float)
                if not np.isfinite(a).all():
                    raise ValueError(f"{f.name} holds a non-finite number; the wire carries finite numbers only")
                body[f.name] = _pack(a)
    return json.dumps(body, allow_nan=False, separators=(",", ":")).encode()


class _NonFinite(Exception):
    pass


def _no_constants(name: str):
    raise _NonFinite(f"payload holds {name}, which is not JSON (numbers must be finite)")


def decode(payload: bytes | bytearray | memoryview | str, *, kind: str | None = None, n_zones: int | None = None,
           site: str | None = None, building: str | None = None) -> Message:
    """Parse and validate one payload.

    Parameters
    ----------
    kind : expected message kind (from the key); None accepts any.
    n_zones : expected number of zones; None checks only that the zone vectors agree with each other.
    site, building : the ids the key promises; a payload that names another is rejected.
    """
    try:
        text = payload if isinstance(payload, str) else bytes(payload).decode("utf-8")
        data = json.loads(text, parse_constant=_no_constants)
    except _NonFinite as e:
        raise MessageError(str(e)) from None
    except (UnicodeDecodeError, ValueError, RecursionError) as e:
        raise MessageError(f"payload is not UTF-8 JSON: {str(e)[:80]}") from None
    if not isinstance(data, dict):
        raise MessageError(f"payload must be a JSON object, got {type(data).__name__}")
    schema = data.get("schema")
    if schema != SCHEMA_VERSION:
        raise MessageError(f"schema must be {SCHEMA_VERSION}, got {_short(schema)}")
    k = data.get("kind")
    if kind is not None and k != kind:
        raise MessageError(f"kind must be {kind!r} on this key, got {_short(k)}")
    cls = MESSAGE_TYPES.get(k) if isinstance(k, str) else None
    if cls is None:
        raise MessageError(f"kind {_short(k)} is not one of {sorted(MESSAGE_TYPES)}")
    if site is not None and data.get("site") != site:
        raise MessageError(f"site must be {site!r} on this key, got {_short(data.get('site'))}")
    if building is not None and data.get("building") != building:
        raise MessageError(f"unknown building {_short(data.get('building'))} on the key of building {building!r}")
    ctx: dict = {}
    if n_zones is not None:
        ctx["n_zones"] = int(n_zones)
    if cls is ForecastMsg:
        h = data.get("horizon")
        if isinstance(h, int) and not isinstance(h, bool):
            ctx["horizon"] = h
    try:
        return _build(cls, data, ctx)
    except MessageError:
        raise
    except (TypeError, ValueError, RecursionError) as e:  # a malformed nested value we did not foresee
        raise MessageError(f"malformed {k}: {str(e)[:80]}") from None


def jsonable(obj, depth: int = 0):
    """Plain JSON types for free-form data: numpy arrays to lists, NaN and inf to null, dates to strings."""
    if depth > 20:
        return None
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, int):
        return int(obj)
    if isinstance(obj, float):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, (dt.date, dt.datetime, dt.time)):
        return obj.isoformat()
    if isinstance(obj, dict):
        return {str(k): jsonable(v, depth + 1) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v, depth + 1) for v in obj]
    tolist = getattr(obj, "tolist", None)  # numpy arrays and scalars
    if tolist is not None:
        return jsonable(tolist(), depth + 1)
    return str(obj)


def header_for(site: str, building: str, date: dt.date, slot_of_day: int, index: int, slot_s: int,
               start: dt.date) -> dict:
    """Header fields of slot ``index`` (``slot_of_day`` of ``date``) of a run that began on ``start``."""
    t = dt.datetime.combine(date, dt.time()) + dt.timedelta(seconds=slot_of_day * slot_s)
    t0 = dt.datetime.combine(start, dt.time())
    return dict(site=site, building=building, slot=int(index), date=date.isoformat(), slot_of_day=int(slot_of_day),
                sim_time=t.isoformat(), sim_time_s=float((t - t0).total_seconds()), slot_s=int(slot_s))
