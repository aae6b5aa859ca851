"""The wire messages of cotwin: typed, strict, bounded msgspec schemas, one JSON codec.

Every payload is one UTF-8 JSON object ``{"kind": "<kind>", "schema": 2, <header>, <body>}``. The header
(:class:`Message`'s fields) says where and when: site, building, the run's slot index, the date and the
slot of that day, the simulated time (ISO 8601 local time of the site and seconds since the start of the
run) and the slot length. ``docs/protocol.md`` lists every field with its type, unit and range.

The schema is the classes below (``msgspec.Struct``): each field's type says what it holds and each
number's ``msgspec.Meta`` its physical range, so that decoding is validation -- in C, at JSON-parsing speed.
:func:`decode` then checks what a type cannot say, against what the receiver knows (a :class:`Context`):
one value per zone in every per-zone list, ``horizon`` values in every forecast series, the covariance
(2n+1) x (2n+1), ``slot`` within the run, the building the key promises and the configured ones, a
calendar date, a comfort band with lower <= upper, rectangular ``*_plan`` diagnostics. Every failure is a
:class:`MessageError` naming the field (its path, ``last_slot.battery_kw``) and the bad value (shortened);
receivers count and log those, they never crash on them. Unknown fields are rejected (schema 2; schema 1
ignored them).

The compact form: any numeric list may travel as ``{"f8": <base64 of little-endian float64>, "shape":
[...]}``; :func:`encode` packs the series, matrices and covariance when asked, and every decoder reads both.
"""

from __future__ import annotations

import base64
import binascii
import datetime as dt
import functools
import json
import logging
import math
import operator
import re
import sys
from array import array
from dataclasses import dataclass
from typing import Annotated, Any, ClassVar, Literal, Union

import msgspec
import numpy as np
from msgspec import Meta

from twin.schema import PATTERN_NAMES, STRUCT_NAMES, explain, read_loosely, short

from .keys import ID_PATTERN

__all__ = [
    "SCHEMA_VERSION", "LEGACY_SCHEMAS", "MessageError", "Context", "Message", "LastSlot", "Measurement", "ForecastMsg",
    "Estimate", "CommandMsg", "Diagnostics", "Truth", "ConfigMsg", "Packed", "MESSAGE_TYPES", "encode", "decode",
    "jsonable", "header_for", "MAX_ZONES", "MAX_HORIZON", "MAX_SLOTS",
]

log = logging.getLogger("cotwin.messages")

SCHEMA_VERSION = 2
#: schema versions :func:`decode` reads with ``legacy=True`` (recordings made by older versions)
LEGACY_SCHEMAS = (1,)


class MessageError(ValueError):
    """A payload that does not decode or validate; the message names the field and the bad value."""


# ---------------------------------------------------------------------------------------------
# Bounds: static limits that keep every decoded value usable (no overflow, no huge allocation)
MAX_ZONES = 256
"""Most zones a building may have. [-]"""
MAX_HORIZON = 4096
"""Longest forecast (and ``*_plan``) a message may carry. [slots]"""
MAX_SLOTS = 10_000_000
"""Largest slot index of any run (a run's own slot count, when the receiver knows it, is the real bound). [-]"""
MAX_SIM_TIME_S = 4.0e9
"""Largest simulated time since the run's start (126 years; in nanoseconds it still fits an int64). [s]"""
MAX_DAYS = 36_600
"""Most dates a run (a config message) may list. [-]"""
_MAX_TEXT = 256
_MAX_ENTRIES = 4096     # entries of a free-form object
_MAX_DEPTH = 8          # nesting of free-form diagnostics
_FREE_FLOAT = 1e15      # magnitude bound of free-form numbers
_FREE_INT = 2**53       # integers exactly representable as float64


def _num(lo: float, hi: float) -> Any:
    return Annotated[float, Meta(ge=lo, le=hi)]


Id = Annotated[str, Meta(pattern=ID_PATTERN)]
PATTERN_NAMES[ID_PATTERN] = ("an id: 1-64 letters, digits, '_', '.' or '-', starting with a letter or digit "
                             "(no wildcards)")
_DATE_PATTERN = r"^\d{4}-\d{2}-\d{2}\Z"
PATTERN_NAMES[_DATE_PATTERN] = "a date YYYY-MM-DD"
DateText = Annotated[str, Meta(pattern=_DATE_PATTERN)]
_TIME_PATTERN = r"^\d{4}-\d{2}-\d{2}T\d{2}:\d{2}(:\d{2}(\.\d{1,6})?)?\Z"
PATTERN_NAMES[_TIME_PATTERN] = "an ISO 8601 local date-time YYYY-MM-DDTHH:MM:SS (no offset)"
TimeText = Annotated[str, Meta(pattern=_TIME_PATTERN)]
_LABEL_PATTERN = r"^[^\x00-\x1f\x7f*$?#/\\]{1,64}\Z"
PATTERN_NAMES[_LABEL_PATTERN] = "a label of 1-64 characters without control characters or * $ ? # / \\"
Label = Annotated[str, Meta(pattern=_LABEL_PATTERN)]
#: keys of free-form objects (diagnostics, the truth's trajectory row): no wildcards, no control characters
_KEY_PATTERN = r"^[A-Za-z0-9_][A-Za-z0-9_.:/ ()+-]{0,127}\Z"
PATTERN_NAMES[_KEY_PATTERN] = ("a name of 1-128 letters, digits or '_ . : / ( ) + -' and spaces, starting with a "
                               "letter, digit or '_'")
_KEY_RE = re.compile(_KEY_PATTERN)
_KEY = _KEY_PATTERN[1:-2]
#: every key of an object at once ("\x00"-joined): one regex call instead of one per key (the free-form
#: objects hold about a hundred keys; msgspec's per-string pattern check costs ~0.35 us each)
_KEYS_RE = re.compile(f"{_KEY}(?:\x00{_KEY})*\\Z")
Text = Annotated[str, Meta(max_length=_MAX_TEXT)]
LongText = Annotated[str, Meta(max_length=4096)]

Slot = Annotated[int, Meta(ge=0, le=MAX_SLOTS)]
Temperature = _num(-60.0, 90.0)          # zone air, comfort bands [C]
Outdoor = _num(-80.0, 70.0)              # outdoor air [C]
Irradiance = _num(0.0, 2000.0)           # [W/m2]
Power = _num(0.0, 1e5)                   # non-negative power [kW]
SignedPower = _num(-1e5, 1e5)            # battery power, + charging [kW]
Price = _num(-1e5, 1e5)                  # [Rs/kWh]
Money = _num(-1e12, 1e12)                # over one slot [Rs]
Fuel = _num(0.0, 1e6)                    # over one slot [L]
Flow = _num(0.0, 1000.0)                 # supply air [kg/s]
Fraction = _num(0.0, 1.0)                # SOC [-]
Humidity = _num(0.0, 0.2)                # humidity ratio [kg/kg]
Gain = _num(-1e4, 1e4)                   # heat gain or disturbance per zone [kW]
Millis = _num(0.0, 1e7)                  # [ms]
Covariance = _num(-1e12, 1e12)           # [C^2], [kW^2], [-] and products
FreeFloat = _num(-_FREE_FLOAT, _FREE_FLOAT)
FreeInt = Annotated[int, Meta(ge=-_FREE_INT, le=_FREE_INT)]


class Packed(msgspec.Struct, forbid_unknown_fields=True):
    """A numeric array in the compact form: little-endian float64, row-major, base64 (RFC 4648, padded)."""

    f8: Annotated[str, Meta(max_length=12_000_000)]
    shape: Annotated[list[Annotated[int, Meta(ge=0, le=MAX_HORIZON)]], Meta(min_length=1, max_length=2)]


STRUCT_NAMES[Packed] = "a packed array {f8, shape}"


def _zones(item) -> Any:
    return Union[Annotated[list[item], Meta(min_length=1, max_length=MAX_ZONES)], Packed]  # noqa: UP007


def _series(item) -> Any:
    return Union[Annotated[list[item], Meta(max_length=MAX_HORIZON)], Packed]  # noqa: UP007


def _matrix(item) -> Any:
    return Union[Annotated[list[Annotated[list[item], Meta(max_length=MAX_ZONES)]],  # noqa: UP007
                           Meta(max_length=MAX_HORIZON)], Packed]


Bools = Annotated[list[bool], Meta(max_length=MAX_HORIZON)]
ZoneIndices = Annotated[list[Annotated[int, Meta(ge=0, lt=MAX_ZONES)]], Meta(max_length=MAX_ZONES)]


# ---------------------------------------------------------------------------------------------
class Message(msgspec.Struct, forbid_unknown_fields=True, tag_field="kind"):
    """The header every message carries (``kind`` is the tag: the class's ``KIND``)."""

    KIND: ClassVar[str] = ""

    schema: Literal[2]
    """Schema version (:data:`SCHEMA_VERSION`). [-]"""
    site: Id
    """Site id (the second part of the key). [-]"""
    building: Id
    """Building id (the third part of the key). [-]"""
    slot: Slot
    """Index of the slot from the start of the run (0, 1, ...): the lockstep counter. [-]"""
    date: DateText
    """Local date of the slot, YYYY-MM-DD. [-]"""
    slot_of_day: Annotated[int, Meta(ge=0, le=86_399)]
    """Index of the slot within its day. [-]"""
    sim_time: TimeText
    """Simulated local time of the start of the slot, ISO 8601 (no offset: site local time). [-]"""
    sim_time_s: Annotated[float, Meta(ge=0.0, le=MAX_SIM_TIME_S)]
    """Simulated time since 00:00 of the run's first date. [s]"""
    slot_s: Annotated[int, Meta(ge=1, le=86_400)]
    """Length of a control slot (a divisor of 86400). [s]"""

    def header(self) -> dict:
        """The header fields (with ``schema``): ``SomeMessage(**msg.header(), ...)`` answers for the same slot."""
        return {name: getattr(self, name) for name in _HEADER}


_HEADER = Message.__struct_fields__


class LastSlot(msgspec.Struct, forbid_unknown_fields=True):
    """Meter readings over the previous slot [t_(k-1), t_k] (means of powers, sums of energies and costs).

    Everything but ``flow_kg_s`` may be null (or absent) where a plant has no such meter.
    """

    flow_kg_s: _zones(Flow)
    """Supply airflow applied per zone, slot mean. [kg/s]"""
    fallback: bool = False
    """True if the slot ran on the plant's local fallback, not on a controller's command. [-]"""
    outdoor_temperature_c: Outdoor | None = None
    ghi_w_m2: Irradiance | None = None
    pv_available_kw: Power | None = None
    pv_used_kw: Power | None = None
    pv_curtailed_kw: Power | None = None
    battery_kw: SignedPower | None = None
    battery_charge_kw: Power | None = None
    battery_discharge_kw: Power | None = None
    battery_loss_kw: Power | None = None
    dg_kw: Power | None = None
    dg_fuel_l: Fuel | None = None
    grid_import_kw: Power | None = None
    grid_export_kw: Power | None = None
    hvac_kw: Power | None = None
    non_hvac_kw: Power | None = None
    unserved_kw: Power | None = None
    price_rs_per_kwh: Price | None = None
    sell_price_rs_per_kwh: Price | None = None
    import_cost_rs: Money | None = None
    export_revenue_rs: Money | None = None
    fuel_cost_rs: Money | None = None
    cost_rs: Money | None = None
    comfort_lower_c: Temperature | None = None
    comfort_upper_c: Temperature | None = None


class Measurement(Message, tag="measurement"):
    """Sensor readings at the start of slot ``slot`` and the meters of the slot before (twin or hardware)."""

    KIND: ClassVar[str] = "measurement"

    zone_temperature_c: _zones(Temperature | None)
    """Zone air temperature readings; null for a missing reading. [C]"""
    outdoor_temperature_c: Outdoor
    """Outdoor air temperature now. [C]"""
    soc: Fraction | None
    """Battery state of charge reading; null if missing. [-]"""
    dg_power_kw: Power
    """Diesel generator output now. [kW]"""
    price_rs_per_kwh: Price
    """Buying price of this slot. [Rs/kWh]"""
    sell_price_rs_per_kwh: Price
    """Selling price of this slot. [Rs/kWh]"""
    grid_available: bool
    """False while the grid is out (islanded) in this slot. [-]"""
    comfort_lower_c: Temperature
    """Lower bound of this slot's comfort band. [C]"""
    comfort_upper_c: Temperature
    """Upper bound of this slot's comfort band. [C]"""
    occupied: bool
    """Whether the building is occupied in this slot. [-]"""
    fallback: bool = False
    """True while the plant runs on its local fallback (the previous slot had no valid command). [-]"""
    final: bool = False
    """True for the closing measurement at the end of a run: readings only, no command expected. [-]"""
    last_slot: LastSlot | None = None
    """Meters of the previous slot; null at the first slot of a run. [-]"""
    flags: Annotated[list[Text], Meta(max_length=32)] = []
    """Free-form tags (e.g. "replay"). [-]"""
    zone_humidity_kg_kg: _zones(Humidity) | None = None
    """Zone humidity ratio readings; null where the site measures none. [kg/kg]"""
    outdoor_humidity_kg_kg: Humidity | None = None
    """Outdoor humidity ratio now; null if not measured. [kg/kg]"""


class ForecastMsg(Message, tag="forecast"):
    """Forecasts over ``horizon`` slots from this slot (lead 0) on, slot means, with their error model."""

    KIND: ClassVar[str] = "forecast"

    horizon: Annotated[int, Meta(ge=1, le=MAX_HORIZON)]
    error: Text
    outdoor_c: _series(Outdoor)
    ghi_w_m2: _series(Irradiance)
    pv_kw: _series(Power)
    solar_gains_kw: _matrix(Gain)
    internal_gains_kw: _matrix(Gain)
    non_hvac_kw: _series(Power)
    price_rs_per_kwh: _series(Price)
    sell_price_rs_per_kwh: _series(Price)
    grid_available: Bools
    occupied: Bools
    comfort_lower_c: _series(Temperature)
    comfort_upper_c: _series(Temperature)
    outdoor_humidity_kg_kg: _series(Humidity) | None = None
    """Outdoor humidity ratio; null from a plant without a moisture model. [kg/kg]"""
    ventilation_kg_s: _series(Flow) | None = None
    """Outdoor air the occupants need (nominal schedule); null from a plant without a moisture model. [kg/s]"""
    latent_gains_kw: _matrix(Gain) | None = None
    """Occupants' latent heat per zone (nominal schedule); null from a plant without a moisture model. [kW]"""
    facade_irradiance_w_m2: _matrix(Irradiance) | None = None
    """Irradiance on vertical planes facing N, E, S, W, horizon x 4 (a model's solar gains come from it). [W/m2]"""
    occupancy: _series(Fraction) | None = None
    """The schedule's occupied share (a model's internal gains come from it). [-]"""


class Estimate(Message, tag="estimate"):
    """The estimator's state at the start of slot ``slot``: state order [T_1..T_n, d_1..d_n, soc]."""

    KIND: ClassVar[str] = "estimate"

    zone_temperature_c: _zones(Temperature)
    """Estimated zone temperatures. [C]"""
    disturbance_kw: _zones(Gain)
    """Estimated unmeasured heat gain per zone (offset-free MPC). [kW]"""
    soc: Fraction
    """Estimated battery state of charge. [-]"""
    covariance: Union[Annotated[list[Annotated[list[Covariance], Meta(max_length=2 * MAX_ZONES + 1)]],  # noqa: UP007
                                Meta(min_length=3, max_length=2 * MAX_ZONES + 1)], Packed]
    """Covariance of the state, (2n+1) x (2n+1), units [C^2], [kW^2], [-]. [-]"""
    estimator: Text = ""
    innovation_rejected: ZoneIndices = []
    """Zones whose reading failed the innovation gate this slot. [-]"""
    predicted_only: ZoneIndices = []
    """Zones without a usable reading this slot (missing or rejected): prediction only. [-]"""


class CommandMsg(Message, tag="command"):
    """Setpoints for slot ``slot``."""

    KIND: ClassVar[str] = "command"

    flow_kg_s: _zones(Flow)
    """Supply airflow per zone. [kg/s]"""
    battery_kw: SignedPower
    """Battery power at the bus, positive charging. [kW]"""
    dg_kw: Power
    """Diesel generator power command. [kW]"""
    controller: Text = ""
    """Name of the controller that decided. [-]"""
    act_ms: Millis | None = None
    """Time the controller took to decide. [ms]"""
    source: Text = ""
    """What the decision was based on: "measurement" or "estimate". [-]"""


def _free_value(depth: int) -> Any:
    """A free-form JSON value at most ``depth`` containers deep, every number and string bounded."""
    value = Union[FreeInt, FreeFloat, bool, LongText, None]  # noqa: UP007
    for _ in range(depth):
        value = Union[FreeInt, FreeFloat, bool, LongText, None,  # noqa: UP007
                      Annotated[list[value], Meta(max_length=_MAX_ENTRIES)],
                      Annotated[dict[str, value], Meta(max_length=_MAX_ENTRIES)]]
    return value


class Diagnostics(Message, tag="diagnostics"):
    """Free-form figures of one process: counters, solve times, predicted trajectories (``*_plan``)."""

    KIND: ClassVar[str] = "diagnostics"

    role: Id
    data: Annotated[dict[str, _free_value(_MAX_DEPTH - 1)], Meta(max_length=_MAX_ENTRIES)] = {}
    """Names -> finite numbers, booleans, strings, null, lists and objects (at most 8 deep); a name ending
    ``_plan`` holds a trajectory: H numbers (or null), or H rows of equally many. [-]"""


Cell = Union[FreeInt, FreeFloat, bool, LongText, None,  # noqa: UP007
             Annotated[list[FreeFloat | None], Meta(max_length=MAX_ZONES)]]


class Truth(Message, tag="truth"):
    """Simulation ground truth at the start of slot ``slot`` and the full record of the slot before."""

    KIND: ClassVar[str] = "truth"

    zone_temperature_c: _zones(Temperature)
    soc: Fraction
    dg_power_kw: Power
    outdoor_temperature_c: Outdoor
    last_slot: Annotated[dict[str, Cell], Meta(max_length=_MAX_ENTRIES)] | None = None
    """The twin's trajectory row of the previous slot (column name -> number, boolean, string or null)."""


class ConfigMsg(Message, tag="config"):
    """The twin's answer to a ``config`` query: the scenario, self-contained (nothing for a receiver to open)."""

    KIND: ClassVar[str] = "config"

    scenario: Text
    """Scenario name. [-]"""
    zone_names: Annotated[list[Label], Meta(min_length=1, max_length=MAX_ZONES)]
    """Zone labels, n of them. [-]"""
    dates: Annotated[list[DateText], Meta(min_length=1, max_length=MAX_DAYS)]
    """The run's dates. [-]"""
    horizon: Annotated[int, Meta(ge=1, le=MAX_HORIZON)]
    """Forecast horizon the plant publishes. [slots]"""
    tables: dict[str, Any]
    """The scenario's TOML tables, ``extends`` resolved and ``[building]`` holding the building's parameters in
    full (no ``file``): the receiver rebuilds the scenario from them alone (:func:`twin.scenario.scenario_from_dict`
    with ``building_files="none"``)."""
    scenario_source: LongText = ""
    """Where the twin's scenario came from (informational: a receiver never opens it). [-]"""
    clock: Literal["lockstep", "realtime"] = "lockstep"


MESSAGE_TYPES: dict[str, type[Message]] = {c.KIND: c for c in (Measurement, ForecastMsg, Estimate, CommandMsg,
                                                               Diagnostics, Truth, ConfigMsg)}


# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Context:
    """What a receiver knows and holds a message to; None: not known (only the static bounds apply)."""

    n_zones: int | None = None
    """Zones of the building: the length of every per-zone list. [-]"""
    horizon: int | None = None
    """The forecast horizon the plant publishes (from its config): a forecast's ``horizon``. [slots]"""
    slots: int | None = None
    """Slots of the run: ``slot`` <= slots (the closing measurement has slot == slots; commands and forecasts
    are for slots < slots). [-]"""
    site: str | None = None
    """The site the key promises. [-]"""
    building: str | None = None
    """The building the key promises. [-]"""
    buildings: frozenset[str] | None = None
    """The configured buildings: a message for any other is refused. [-]"""


def _others(kind: str) -> list[type]:
    """Empty stand-ins for the other kinds, so that a kind-specific decoder still requires ``kind`` and says
    which kind it got."""
    return [_STANDIN[k] for k in MESSAGE_TYPES if k != kind]


_STANDIN = {k: msgspec.defstruct(f"Other{k.title()}", [], tag_field="kind", tag=k) for k in MESSAGE_TYPES}
_ANY = Union[tuple(MESSAGE_TYPES.values())]  # noqa: UP007
_DECODERS: dict[str | None, msgspec.json.Decoder] = {None: msgspec.json.Decoder(_ANY)}
_TYPES: dict[str | None, Any] = {None: _ANY}
for _k, _c in MESSAGE_TYPES.items():
    _TYPES[_k] = Union[tuple([_c] + _others(_k))]  # noqa: UP007
    _DECODERS[_k] = msgspec.json.Decoder(_TYPES[_k])


def _fail(field: str, rule: str, value) -> MessageError:
    return MessageError(f"{field} must be {rule}, got {short(value)}")


@functools.lru_cache(maxsize=4096)
def _valid_date(text: str) -> bool:
    try:
        dt.date.fromisoformat(text)
        return True
    except ValueError:
        return False


def _check_header(m: Message, ctx: Context) -> None:
    if not _valid_date(m.date):
        raise _fail("date", "a calendar date YYYY-MM-DD", m.date)
    try:
        dt.datetime.fromisoformat(m.sim_time)
    except ValueError:
        raise _fail("sim_time", "a calendar date-time", m.sim_time) from None
    if 86_400 % m.slot_s:
        raise _fail("slot_s", "a divisor of 86400 s", m.slot_s)
    if m.slot_of_day * m.slot_s >= 86_400:
        raise _fail("slot_of_day", f"< {86_400 // m.slot_s} (slots of {m.slot_s} s in a day)", m.slot_of_day)
    if ctx.site is not None and m.site != ctx.site:
        raise MessageError(f"site must be {ctx.site!r} on this key, got {short(m.site)}")
    if ctx.building is not None and m.building != ctx.building:
        raise MessageError(f"building must be {ctx.building!r} on this key, got {short(m.building)}")
    if ctx.buildings is not None and m.building not in ctx.buildings:
        raise MessageError(f"building must be one of the configured {sorted(ctx.buildings)[:8]}, got "
                           f"{short(m.building)}")
    if ctx.slots is not None:
        last = ctx.slots - 1 if type(m) in (CommandMsg, ForecastMsg) else ctx.slots
        if m.slot > last:
            raise _fail("slot", f"an integer in [0, {last}] (this run has {ctx.slots} slots)", m.slot)


def _unpack(p: Packed, name: str, check: msgspec.json.Decoder | Any, lo: float, hi: float, ndim: int) -> list:
    """The list a packed array stands for, checked: shape, bytes, finiteness and range."""
    if len(p.shape) != ndim:
        raise _fail(f"{name}.shape", f"{ndim} size{'s' if ndim > 1 else ''}", p.shape)
    count = math.prod(p.shape)
    if count > MAX_HORIZON * (2 * MAX_ZONES + 1):
        raise _fail(f"{name}.shape", "an array of at most a forecast's or a covariance's size", p.shape)
    try:
        raw = base64.b64decode(p.f8, validate=True)
    except (binascii.Error, ValueError):
        raise _fail(f"{name}.f8", "base64 (RFC 4648, standard alphabet, padded)", p.f8) from None
    if len(raw) != 8 * count:
        raise MessageError(f"{name}.f8 holds {len(raw)} bytes, the shape {p.shape} needs {8 * count}")
    if ndim == 1:  # short series: the array module and msgspec's bound check (NaN fails every bound) are quickest
        a = array("d")
        a.frombytes(raw)
        if _BIG_ENDIAN:
            a.byteswap()
        values = a.tolist()
        try:
            msgspec.convert(values, check)
            return values
        except msgspec.ValidationError:
            pass
    else:  # matrices: numpy
        m = np.frombuffer(raw, dtype="<f8")
        if (m >= lo).all() and (m <= hi).all():
            return m.reshape(p.shape).tolist()
        values = m.tolist()
    i = next(i for i, x in enumerate(values) if not lo <= x <= hi)
    where = f"{i}" if ndim == 1 else f"{i // p.shape[1]}][{i % p.shape[1]}"
    raise _fail(f"{name}[{where}]", f"a number in [{lo:g}, {hi:g}]", values[i])


_BIG_ENDIAN = sys.byteorder == "big"


def _packed_fields(cls) -> dict:
    """name -> (lo, hi, ndim) of the fields of ``cls`` that may be packed."""
    out = {}
    for f in msgspec.inspect.type_info(cls).fields:
        t = f.type
        if isinstance(t, msgspec.inspect.UnionType) and any(isinstance(x, msgspec.inspect.StructType) and
                                                            x.cls is Packed for x in t.types):
            lst = next(x for x in t.types if isinstance(x, msgspec.inspect.ListType))
            item, ndim = lst.item_type, 1
            if isinstance(item, msgspec.inspect.ListType):
                item, ndim = item.item_type, 2
            if isinstance(item, msgspec.inspect.UnionType):  # number or null: a packed array has no null
                item = next(x for x in item.types if isinstance(x, msgspec.inspect.FloatType))
            out[f.name] = (list[Annotated[float, Meta(ge=item.ge, le=item.le)]], item.ge, item.le, ndim)
    return out


_PACKED = {c: _packed_fields(c) for c in (LastSlot, *MESSAGE_TYPES.values())}
#: what encode(compact=True) packs: the series, matrices and covariance, not the short per-zone vectors
_PACK_ON_ENCODE = {ForecastMsg: [k for k in _PACKED[ForecastMsg]], Estimate: ["covariance"]}


def _unpack_all(obj, prefix: str = "") -> None:
    for name, spec in _PACKED[type(obj)].items():
        v = getattr(obj, name)
        if type(v) is Packed:
            setattr(obj, name, _unpack(v, prefix + name, *spec))


def _length(name: str, values: list, n: int, what: str = "values") -> None:
    if len(values) != n:
        raise MessageError(f"{name} must hold {n} {what} (one per zone), got {len(values)}")


def _rows(name: str, rows: list, h: int, n: int | None) -> int | None:
    if len(rows) != h:
        raise MessageError(f"{name} must hold {h} rows (the horizon), got {len(rows)}")
    if not rows:
        return n
    if n is None:
        n = len(rows[0])
    lengths = set(map(len, rows))
    if lengths != {n}:
        i = next(i for i, row in enumerate(rows) if len(row) != n)
        raise MessageError(f"{name}[{i}] must hold {n} values (one per zone), got {len(rows[i])}")
    return n


def _check_measurement(m: Measurement, ctx: Context) -> None:
    n = ctx.n_zones or len(m.zone_temperature_c)
    _length("zone_temperature_c", m.zone_temperature_c, n)
    ls = m.last_slot
    if ls is not None:
        _unpack_all(ls, "last_slot.")
        _length("last_slot.flow_kg_s", ls.flow_kg_s, n)
        if ls.comfort_lower_c is not None and ls.comfort_upper_c is not None and \
                ls.comfort_lower_c > ls.comfort_upper_c:
            raise MessageError(f"last_slot.comfort_lower_c must be <= last_slot.comfort_upper_c, got "
                               f"{ls.comfort_lower_c} > {ls.comfort_upper_c}")
    if m.comfort_lower_c > m.comfort_upper_c:
        raise MessageError(f"comfort_lower_c must be <= comfort_upper_c, got {m.comfort_lower_c} > "
                           f"{m.comfort_upper_c}")
    if m.zone_humidity_kg_kg is not None:
        _length("zone_humidity_kg_kg", m.zone_humidity_kg_kg, n)


_SERIES = ("outdoor_c", "ghi_w_m2", "pv_kw", "non_hvac_kw", "price_rs_per_kwh", "sell_price_rs_per_kwh",
           "grid_available", "occupied", "comfort_lower_c", "comfort_upper_c")


def _check_forecast(m: ForecastMsg, ctx: Context) -> None:
    h = m.horizon
    if ctx.horizon is not None and h != ctx.horizon:
        raise _fail("horizon", f"{ctx.horizon} (the plant's forecast horizon)", h)
    for name in _SERIES:
        v = getattr(m, name)
        if len(v) != h:
            raise MessageError(f"{name} must hold {h} values (the horizon), got {len(v)}")
    for name in ("outdoor_humidity_kg_kg", "ventilation_kg_s"):
        v = getattr(m, name)
        if v is not None and len(v) != h:
            raise MessageError(f"{name} must hold {h} values (the horizon), got {len(v)}")
    if m.occupancy is not None and len(m.occupancy) != h:
        raise MessageError(f"occupancy must hold {h} values (the horizon), got {len(m.occupancy)}")
    f = m.facade_irradiance_w_m2
    if f is not None:
        if len(f) != h:
            raise MessageError(f"facade_irradiance_w_m2 must hold {h} rows (the horizon), got {len(f)}")
        bad = next((i for i, row in enumerate(f) if len(row) != 4), None)
        if bad is not None:
            raise MessageError(f"facade_irradiance_w_m2[{bad}] must hold 4 values (facades N, E, S, W), got "
                               f"{len(f[bad])}")
    n = _rows("solar_gains_kw", m.solar_gains_kw, h, ctx.n_zones)
    _rows("internal_gains_kw", m.internal_gains_kw, h, n)
    if m.latent_gains_kw is not None:
        _rows("latent_gains_kw", m.latent_gains_kw, h, n)
    if n == 0:
        raise MessageError("solar_gains_kw rows must hold one value per zone, got empty rows")
    if any(map(operator.gt, m.comfort_lower_c, m.comfort_upper_c)):
        i = next(i for i, (lo, hi) in enumerate(zip(m.comfort_lower_c, m.comfort_upper_c, strict=True)) if lo > hi)
        raise MessageError(f"comfort_lower_c[{i}] must be <= comfort_upper_c[{i}], got {m.comfort_lower_c[i]} > "
                           f"{m.comfort_upper_c[i]}")


def _check_estimate(m: Estimate, ctx: Context) -> None:
    n = ctx.n_zones or len(m.zone_temperature_c)
    _length("zone_temperature_c", m.zone_temperature_c, n)
    _length("disturbance_kw", m.disturbance_kw, n)
    size = 2 * n + 1
    cov = m.covariance
    if len(cov) != size:
        raise MessageError(f"covariance must be {size} x {size} (2n+1 states), got {len(cov)} rows")
    for i, row in enumerate(cov):
        if len(row) != size:
            raise MessageError(f"covariance[{i}] must hold {size} values, got {len(row)}")
        if row[i] < 0:
            raise _fail(f"covariance[{i}][{i}]", ">= 0 (a variance)", row[i])
    for name in ("innovation_rejected", "predicted_only"):
        for i, z in enumerate(getattr(m, name)):
            if z >= n:
                raise _fail(f"{name}[{i}]", f"a zone index in [0, {n - 1}]", z)


def _check_command(m: CommandMsg, ctx: Context) -> None:
    _length("flow_kg_s", m.flow_kg_s, ctx.n_zones or len(m.flow_kg_s))


def _check_keys(obj: dict, path: str) -> None:
    """Every key of ``obj`` a name (no wildcard, no control character), in one regex call."""
    if obj:
        joined = "\x00".join(obj)
        if _KEYS_RE.match(joined) is None or joined.count("\x00") != len(obj) - 1:
            bad = next(k for k in obj if _KEY_RE.match(k) is None)
            raise _fail(f"{path} key", PATTERN_NAMES[_KEY_PATTERN], bad)


def _check_truth(m: Truth, ctx: Context) -> None:
    n = ctx.n_zones or len(m.zone_temperature_c)
    _length("zone_temperature_c", m.zone_temperature_c, n)
    if m.last_slot is not None:
        _check_keys(m.last_slot, "last_slot")
        for k, v in m.last_slot.items():
            if type(v) is list:
                _length(f"last_slot.{k}", v, n)


_CONTAINERS = (list, dict)
_NUMBERS = {float, int, type(None)}


def _walk(value, path: str) -> None:
    """Keys and ``*_plan`` trajectories of a free-form value (the schema bounds the rest)."""
    if type(value) is dict:
        _check_keys(value, path)
        for k, v in value.items():
            if type(v) in _CONTAINERS:
                if k.endswith("_plan"):
                    _plan(v, f"{path}.{k}")  # numbers or rows of numbers: nothing further inside
                else:
                    _walk(v, f"{path}.{k}")
    elif value and not set(map(type, value)).isdisjoint(_CONTAINERS):
        for i, v in enumerate(value):
            if type(v) in _CONTAINERS:
                _walk(v, f"{path}[{i}]")


def _plan(rows, path: str) -> None:
    """A ``*_plan`` trajectory: numbers or null (one per slot ahead), or rows of equally many."""
    if type(rows) is not list:
        raise _fail(path, "a list (a trajectory: one value, or one row, per slot ahead)", rows)
    if not rows:
        return
    kinds = set(map(type, rows))
    if kinds <= _NUMBERS:
        return
    if kinds != {list}:
        odd = (lambda r: type(r) is not list) if list in kinds else (lambda r: type(r) not in _NUMBERS)
        i = next(i for i, r in enumerate(rows) if odd(r))
        raise MessageError(f"{path} must be rectangular: numbers (or null) or rows of numbers, got {short(rows[i])} "
                           f"at [{i}]")
    widths = set(map(len, rows))
    if len(widths) != 1:
        width = len(rows[0])
        i = next(i for i, row in enumerate(rows) if len(row) != width)
        raise MessageError(f"{path} must be rectangular: row {i} holds {len(rows[i])} values, row 0 holds {width}")
    try:  # numbers or null in every row (msgspec, in C; strict: true is not a number)
        msgspec.convert(rows, _PLAN_ROWS)
    except msgspec.ValidationError:
        i, j = next((i, j) for i, row in enumerate(rows) for j, x in enumerate(row) if type(x) not in _NUMBERS)
        raise _fail(f"{path}[{i}][{j}]", "a number or null", rows[i][j]) from None


_PLAN_ROWS = list[list[float | None]]


def _check_diagnostics(m: Diagnostics, ctx: Context) -> None:
    _walk(m.data, "data")


def _check_config(m: ConfigMsg, ctx: Context) -> None:
    if ctx.n_zones is not None and len(m.zone_names) != ctx.n_zones:
        raise MessageError(f"zone_names must hold {ctx.n_zones} names (one per zone), got {len(m.zone_names)}")
    if ctx.horizon is not None and m.horizon != ctx.horizon:
        raise _fail("horizon", str(ctx.horizon), m.horizon)
    for i, d in enumerate(m.dates):
        if not _valid_date(d):
            raise _fail(f"dates[{i}]", "a calendar date YYYY-MM-DD", d)
    from twin.scenario import ScenarioError, check_tables

    try:
        check_tables(m.tables, name=m.scenario, building_files="none", where="tables")
    except ScenarioError as e:
        raise MessageError(str(e)) from None


_CHECKS = {Measurement: _check_measurement, ForecastMsg: _check_forecast, Estimate: _check_estimate,
           CommandMsg: _check_command, Diagnostics: _check_diagnostics, Truth: _check_truth, ConfigMsg: _check_config}


# ---------------------------------------------------------------------------------------------
def _enc_hook(obj):
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (dt.date, dt.datetime, dt.time)):
        return obj.isoformat()
    raise NotImplementedError(f"cannot put a {type(obj).__name__} on the wire")


_ENCODER = msgspec.json.Encoder(enc_hook=_enc_hook)


def _pack(value) -> Packed:
    """The compact form of a numeric list or list of rows: little-endian float64, base64, with its shape."""
    a = np.asarray(value, dtype="<f8")
    return Packed(f8=base64.b64encode(a.tobytes()).decode("ascii"), shape=list(a.shape))


def _non_finite(obj) -> str | None:
    """The first field of ``obj`` (a message or LastSlot) that must be a finite number and is not."""
    for name, kind in _NUMERIC[type(obj)]:
        v = getattr(obj, name)
        if kind == "scalar":
            if v is not None and not math.isfinite(v):
                return name
        elif kind == "nested":
            if v is not None:
                inner = _non_finite(v)
                if inner:
                    return f"{name}.{inner}"
        elif type(v) is list:
            flat = v if kind == "list" else [x for row in v for x in row]
            if not all(x is None or math.isfinite(x) for x in flat):
                return name
    return None


def _numeric_fields(cls) -> list[tuple[str, str]]:
    out = []
    mi = msgspec.inspect
    for f in mi.type_info(cls).fields:
        t = f.type
        types = t.types if isinstance(t, mi.UnionType) else (t,)
        if any(isinstance(x, mi.FloatType) for x in types):
            out.append((f.name, "scalar"))
        elif any(isinstance(x, mi.StructType) and x.cls is LastSlot for x in types):
            out.append((f.name, "nested"))
        else:
            lst = next((x for x in types if isinstance(x, mi.ListType)), None)
            if lst is None:
                continue
            item = lst.item_type
            if isinstance(item, mi.UnionType):  # number or null: NaN goes out as null, a missing reading
                continue
            if isinstance(item, mi.FloatType):
                out.append((f.name, "list"))
            elif isinstance(item, mi.ListType) and isinstance(item.item_type, mi.FloatType):
                out.append((f.name, "matrix"))
    return out


_NUMERIC = {c: _numeric_fields(c) for c in (LastSlot, *MESSAGE_TYPES.values())}


def encode(msg: Message, *, compact: bool = False) -> bytes:
    """One JSON object; raises ValueError for a non-finite number where the schema wants a number (JSON has
    no NaN: msgspec would write null, which the receiver would reject).

    ``compact``: the message's series, matrices and covariance travel as packed arrays
    ``{"f8": <base64 of little-endian float64>, "shape": [...]}`` (about a quarter smaller, and faster to
    encode and decode). Every decoder accepts both forms.
    """
    if compact and type(msg) in _PACK_ON_ENCODE:
        packed = {}
        for name in _PACK_ON_ENCODE[type(msg)]:
            v = getattr(msg, name)
            if type(v) is list and v:
                a = np.asarray(v, dtype=float)
                if not np.isfinite(a).all():
                    raise ValueError(f"{name} holds a non-finite number; the wire carries finite numbers only")
                packed[name] = _pack(a)
        if packed:
            msg = msgspec.structs.replace(msg, **packed)
    try:
        payload = _ENCODER.encode(msg)
    except (TypeError, NotImplementedError, OverflowError) as e:
        raise ValueError(f"cannot encode {msg.KIND}: {e}") from None
    if b"null" in payload:  # msgspec writes NaN and inf as null: find out whether a number was meant
        bad = _non_finite(msg)
        if bad is not None:
            raise ValueError(f"{bad} holds a non-finite number; the wire carries finite numbers only")
    return payload


# ---------------------------------------------------------------------------------------------
def _why(payload, data, exc: msgspec.ValidationError, want: str | None, ctx: Context) -> str:
    """The reason a payload failed, the most telling first: not an object, schema, kind, ids, then the field."""
    if not isinstance(data, dict):
        return f"payload must be a JSON object, got {type(data).__name__ if data is not None else 'null'}"
    schema = data.get("schema")
    if schema != SCHEMA_VERSION:
        return f"schema must be {SCHEMA_VERSION}, got {short(schema)}" + (
            " (a message of cotwin 0.1)" if schema in LEGACY_SCHEMAS else "")
    kind = data.get("kind")
    if not isinstance(kind, str) or kind not in MESSAGE_TYPES:
        return f"kind must be one of {sorted(MESSAGE_TYPES)}, got {short(kind)}"
    if want is not None and kind != want:
        return f"kind must be {want!r} on this key, got {short(kind)}"
    for name in ("site", "building"):
        expect = getattr(ctx, name)
        if expect is not None and data.get(name) != expect:
            return f"{name} must be {expect!r} on this key, got {short(data.get(name))}"
    return explain(exc, data, MESSAGE_TYPES[kind])[1]


def _reason(payload, data, exc, want, ctx) -> str:
    try:
        return _why(payload, data, exc, want, ctx)
    except Exception:  # noqa: BLE001 - explaining must never be what fails; msgspec's own words then
        log.exception("decode: could not explain %s", exc)
        return f"invalid payload: {str(exc)[:200]}"


def decode(payload: bytes | bytearray | memoryview | str, *, kind: str | None = None, n_zones: int | None = None,
           site: str | None = None, building: str | None = None, horizon: int | None = None,
           slots: int | None = None, buildings=None, context: Context | None = None,
           legacy: bool = False, explain: bool = True) -> Message:
    """Parse and validate one payload; raises :class:`MessageError` (and nothing else) when it does not fit.

    Parameters
    ----------
    kind : expected message kind (from the key); None accepts any.
    n_zones, horizon, slots, site, building, buildings : what the receiver knows (see :class:`Context`);
        ``context`` gives them at once (keywords given here override it).
    legacy : also read schema 1 (recordings of cotwin 0.1), upgraded to schema 2 on the way.
    explain : name the field and the value in the error (the payload is read again, in Python: ~2 ms for a
        forecast); False: msgspec's own words (the field's path and the rule), for a receiver under a flood.
    """
    ctx = context or Context()
    if n_zones is not None or site is not None or building is not None or horizon is not None or \
            slots is not None or buildings is not None:
        ctx = Context(n_zones=int(n_zones) if n_zones is not None else ctx.n_zones,
                      horizon=horizon if horizon is not None else ctx.horizon,
                      slots=slots if slots is not None else ctx.slots, site=site if site is not None else ctx.site,
                      building=building if building is not None else ctx.building,
                      buildings=frozenset(buildings) if buildings is not None else ctx.buildings)
    decoder = _DECODERS.get(kind)
    if decoder is None:
        raise MessageError(f"kind must be one of {sorted(MESSAGE_TYPES)}, got {short(kind)}")
    try:
        msg = decoder.decode(payload)
    except msgspec.ValidationError as e:
        if not explain and not legacy:
            raise MessageError(f"invalid {kind or 'message'}: {str(e)[:200]}") from None
        data = read_loosely(payload)
        if legacy and isinstance(data, dict) and data.get("schema") in LEGACY_SCHEMAS:
            msg = _upgrade(data, kind)
        else:
            raise MessageError(_reason(payload, data, e, kind, ctx)) from None
    except msgspec.DecodeError as e:
        raise MessageError(f"payload is not UTF-8 JSON: {str(e)[:80]}") from None
    except RecursionError:
        raise MessageError("payload is not usable JSON: nested too deeply") from None
    if type(msg) not in _CHECKS:
        raise MessageError(f"kind must be {kind!r} on this key, got {msg.__struct_config__.tag!r}")
    try:
        _unpack_all(msg)
        _check_header(msg, ctx)
        _CHECKS[type(msg)](msg, ctx)
    except MessageError:
        raise
    except (TypeError, ValueError, OverflowError, RecursionError) as e:  # a corner no check foresaw
        raise MessageError(f"malformed {msg.KIND}: {str(e)[:120]}") from None
    return msg


def _upgrade(data: dict, kind: str | None) -> Message:
    """A schema-1 payload (already parsed) as the schema-2 message it stands for."""
    data = dict(data, schema=SCHEMA_VERSION)
    if data.get("kind") == "config":
        from twin.scenario import ScenarioError, scenario_from_dict, self_contained_tables

        raw = data.pop("raw", None) or {}
        data.pop("plant", None)
        try:
            sc = scenario_from_dict(raw, name=str(data.get("scenario", "recorded")), building_files="package")
        except ScenarioError as e:
            raise MessageError(f"the recorded (schema 1) config does not rebuild: {e}") from None
        data["tables"] = self_contained_tables(sc)
    payload = json.dumps(data, allow_nan=False)
    try:
        return _DECODERS[kind].decode(payload)
    except msgspec.ValidationError as e:
        raise MessageError("(recorded with schema 1) " + _reason(payload, data, e, kind, Context())) from None


# ---------------------------------------------------------------------------------------------
def jsonable(obj, depth: int = 0):
    """Plain JSON types for free-form data: numpy arrays to lists, NaN and inf to null, dates to strings.

    Through msgspec (encode, which writes NaN and inf as null, then decode: in C, exact for floats), else
    -- objects it cannot encode, integers beyond its reach -- the same conversion in Python.
    """
    if depth == 0:
        try:
            return _PLAIN_DECODER.decode(_JSONABLE_ENCODER.encode(obj))
        except (TypeError, ValueError, OverflowError, RecursionError, NotImplementedError, msgspec.MsgspecError):
            pass
    return _jsonable(obj, depth)


def _jsonable_hook(obj):
    if isinstance(obj, (np.generic, np.ndarray)):
        return obj.tolist()
    raise NotImplementedError(type(obj).__name__)  # the Python path turns it into its str()


_JSONABLE_ENCODER = msgspec.json.Encoder(enc_hook=_jsonable_hook)
_PLAIN_DECODER = msgspec.json.Decoder()


def _jsonable(obj, depth: int = 0):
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
        return {str(k): _jsonable(v, depth + 1) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v, depth + 1) for v in obj]
    tolist = getattr(obj, "tolist", None)  # numpy arrays and scalars
    if tolist is not None:
        return _jsonable(tolist(), depth + 1)
    return str(obj)


def header_for(site: str, building: str, date: dt.date, slot_of_day: int, index: int, slot_s: int,
               start: dt.date) -> dict:
    """Header fields (with ``schema``) of slot ``index`` (``slot_of_day`` of ``date``) of a run that began on
    ``start``."""
    t = dt.datetime.combine(date, dt.time()) + dt.timedelta(seconds=slot_of_day * slot_s)
    t0 = dt.datetime.combine(start, dt.time())
    return dict(schema=SCHEMA_VERSION, site=site, building=building, slot=int(index), date=date.isoformat(),
                slot_of_day=int(slot_of_day), sim_time=t.isoformat(), sim_time_s=float((t - t0).total_seconds()),
                slot_s=int(slot_s))

