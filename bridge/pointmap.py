"""A building's point map: which cotwin signal sits on which field-device point, in which units.

A point map is a TOML file (``examples/pointmap-default.toml`` is the default building's). Its tables:

``[building]``
    ``zones``: the zone ids in the scenario's order (the measurement's order); ``air_density_kg_m3``: the
    density that converts volume airflows (L/s, m3/h, m3/s, cfm) to kg/s (default 1.2).
``[adapter]``
    ``fallback``: what the plant adapter does when the controller's command does not come (``thermostat``,
    the twin's: a local thermostat on the measured temperatures, battery held, generator off unless
    islanded, written to the devices; ``relinquish``: give every command point back to the devices' own
    control); ``timeout_s``: a device request's timeout; ``stale_after``: a reading unchanged over this many
    slots is stale (0: never; per point too); ``priority``: the BACnet priority commands are written at;
    ``bacnet_local``: the adapter's own BACnet/IP address (default ``127.0.0.1:0``: any free port).
``[devices.<id>]``
    ``protocol`` (``bacnet`` or ``modbus``), ``address`` (``host:port``); BACnet ``device_instance``;
    Modbus ``unit``, ``word_order``, ``byte_order`` (defaults of its points).
``[points.<signal>]``
    one device point per signal (the signal's dotted name is the table's path, e.g.
    ``[points.zone_temperature_c.z1]``, ``[points.command.battery_kw]``): ``device``, the protocol's fields
    (BACnet ``object = "analog-input:1"``, ``property``, ``priority``, ``cov``; Modbus ``register``,
    ``table``, ``type``, ``scale``, ``offset``, ``unit``, ``word_order``, ``byte_order``,
    ``relinquish_value``), ``units`` (the device's engineering units), ``range`` (in cotwin's units),
    ``poll_s``, ``stale_after`` (default: the adapter's for zone and outdoor temperatures, 0 for the
    others, whose values may rightly stay put), ``brick`` (a Brick class name, checked for its form only).

The signals are the wire protocol's fields (:data:`SIGNALS`): readings of a measurement
(``zone_temperature_c.<zone>``, ``outdoor_temperature_c``, ``soc``, ``dg_power_kw``, ...), meters of the
slot just ended (``meter.<LastSlot field>``), commands (``command.<CommandMsg field>``) and the twin's
lockstep handshake (``sync.twin_slot``, ``sync.command_slot``). A device value ``v`` (what the protocol
reads: a BACnet present-value, a Modbus register decoded with its type) becomes cotwin's
``a * (v * scale + offset) + b`` with ``(a, b)`` the unit conversion (:data:`UNITS`); a command goes the
other way. Readings outside ``range`` are refused (counted, the reading is missing); commands outside it
are clipped (counted).

Validation is strict: an unknown key, a missing signal of one of the building's zones, two points on the
same address, a range that a Modbus register cannot hold -- each is a :class:`PointMapError` that names
the point and the value.
"""

from __future__ import annotations

import collections
import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path

from .devices.base import DevicePoint

__all__ = ["PointMapError", "Signal", "SIGNALS", "UNITS", "MapPoint", "Device", "PointMap", "load_pointmap",
           "parse_pointmap", "merge_pointmaps", "FALLBACKS", "BACNET_OBJECT_TYPES", "modbus_variant", "map_document"]

FALLBACKS = ("thermostat", "relinquish")
PROTOCOLS = ("bacnet", "modbus")
BACNET_OBJECT_TYPES = ("analog-input", "analog-output", "analog-value", "binary-input", "binary-output",
                       "binary-value")
MODBUS_TABLES = ("holding", "input", "coil", "discrete")
MODBUS_TYPES = {"int16": (-2**15, 2**15 - 1), "uint16": (0, 2**16 - 1), "int32": (-2**31, 2**31 - 1),
                "uint32": (0, 2**32 - 1), "float32": (-3.4e38, 3.4e38)}
_BRICK = re.compile(r"^(brick:)?[A-Z][A-Za-z0-9]*(_[A-Za-z0-9]+)*$")


class PointMapError(ValueError):
    """A point map that cannot be used; the message names the file, the point and the value."""


@dataclass(frozen=True)
class Signal:
    """One cotwin signal a point can carry."""

    quantity: str
    """temperature, power, fraction, flow, humidity, binary or count (its units: :data:`UNITS`)."""
    direction: str
    """``read`` (a measurement or meter) or ``write`` (a command)."""
    range: tuple[float, float]
    """Default plausible range in cotwin's units."""
    required: bool = True
    """A map without it is refused."""
    stale_after: int = 0
    """Default: slots unchanged before the reading is stale (0: never)."""


_T = (-60.0, 90.0)
#: signals without a zone; the per-zone ones take ``.<zone>`` after the name
SIGNALS: dict[str, Signal] = {
    "zone_temperature_c": Signal("temperature", "read", (-20.0, 60.0), stale_after=4),
    "zone_humidity_kg_kg": Signal("humidity", "read", (0.0, 0.05), required=False),
    "outdoor_temperature_c": Signal("temperature", "read", _T, stale_after=4),
    "outdoor_humidity_kg_kg": Signal("humidity", "read", (0.0, 0.05), required=False),
    "soc": Signal("fraction", "read", (0.0, 1.0)),
    "dg_power_kw": Signal("power", "read", (0.0, 1e5)),
    "grid_available": Signal("binary", "read", (0.0, 1.0), required=False),
    "meter.flow_kg_s": Signal("flow", "read", (0.0, 50.0)),
    "meter.pv_available_kw": Signal("power", "read", (0.0, 1e5)),
    "meter.battery_kw": Signal("power", "read", (-1e5, 1e5)),
    "meter.dg_kw": Signal("power", "read", (0.0, 1e5), required=False),
    "meter.outdoor_temperature_c": Signal("temperature", "read", _T, required=False),
    "meter.dg_fuel_l": Signal("fuel", "read", (0.0, 1e4), required=False),
    "meter.grid_import_kw": Signal("power", "read", (0.0, 1e5)),
    "meter.grid_export_kw": Signal("power", "read", (0.0, 1e5)),
    "meter.hvac_kw": Signal("power", "read", (0.0, 1e5)),
    "meter.non_hvac_kw": Signal("power", "read", (0.0, 1e5)),
    "command.flow_kg_s": Signal("flow", "write", (0.0, 50.0)),
    "command.battery_kw": Signal("power", "write", (-1e5, 1e5)),
    "command.dg_kw": Signal("power", "write", (0.0, 1e5)),
    "sync.twin_slot": Signal("count", "read", (-1.0, 2.0**24), required=False),
    "sync.command_slot": Signal("count", "write", (-1.0, 2.0**24), required=False),
}
PER_ZONE = ("zone_temperature_c", "zone_humidity_kg_kg", "meter.flow_kg_s", "command.flow_kg_s")

#: quantity -> unit -> (a, b): cotwin value = a * device engineering value + b (flow units: a is per kg/m3)
UNITS: dict[str, dict[str, tuple[float, float]]] = {
    "temperature": {"degC": (1.0, 0.0), "degF": (5.0 / 9.0, -32.0 * 5.0 / 9.0), "K": (1.0, -273.15)},
    "power": {"kW": (1.0, 0.0), "W": (1e-3, 0.0), "MW": (1e3, 0.0)},
    "fraction": {"fraction": (1.0, 0.0), "%": (0.01, 0.0)},
    "flow": {"kg/s": (1.0, 0.0), "L/s": (1e-3, 0.0), "m3/s": (1.0, 0.0), "m3/h": (1.0 / 3600.0, 0.0),
             "cfm": (0.3048**3 / 60.0, 0.0)},
    "humidity": {"kg/kg": (1.0, 0.0), "g/kg": (1e-3, 0.0)},
    "binary": {"bool": (1.0, 0.0)},
    "count": {"slot": (1.0, 0.0)},
    "fuel": {"L": (1.0, 0.0), "m3": (1e3, 0.0)},
}
_VOLUME_FLOWS = ("L/s", "m3/s", "m3/h", "cfm")
#: a map's units as BACnet engineering units (what the twin as a BACnet device says its objects measure)
BACNET_UNITS = {"degC": "degrees-celsius", "degF": "degrees-fahrenheit", "K": "degrees-kelvin", "kW": "kilowatts",
                "W": "watts", "MW": "megawatts", "fraction": "no-units", "%": "percent", "kg/s": "kilograms-per-second",
                "L/s": "liters-per-second", "m3/s": "cubic-meters-per-second", "m3/h": "cubic-meters-per-hour",
                "cfm": "cubic-feet-per-minute", "kg/kg": "no-units", "g/kg": "grams-of-water-per-kilogram-dry-air",
                "bool": "no-units", "slot": "no-units", "L": "liters", "m3": "cubic-meters"}
_COTWIN_UNIT = {"temperature": "degC", "power": "kW", "fraction": "fraction", "flow": "kg/s", "humidity": "kg/kg",
                "binary": "bool", "count": "slot", "fuel": "L"}

_DEVICE_KEYS = {"protocol", "address", "device_instance", "unit", "word_order", "byte_order"}
_POINT_KEYS = {"device", "units", "range", "poll_s", "stale_after", "brick", "description",
               "object", "property", "priority", "cov",
               "register", "table", "type", "scale", "offset", "unit", "word_order", "byte_order", "relinquish_value"}
_BACNET_ONLY = {"object", "property", "priority", "cov"}
_MODBUS_ONLY = {"register", "table", "type", "scale", "offset", "unit", "word_order", "byte_order", "relinquish_value"}
_ADAPTER_KEYS = {"fallback", "timeout_s", "stale_after", "priority", "poll_s", "bacnet_local"}
_BUILDING_KEYS = {"zones", "air_density_kg_m3", "name"}
_TOP_KEYS = {"building", "adapter", "devices", "points"}


@dataclass(frozen=True)
class Device:
    id: str
    protocol: str
    address: str
    device_instance: int | None = None
    unit: int | None = None
    word_order: str = "big"
    byte_order: str = "big"


@dataclass(frozen=True)
class MapPoint:
    """One signal on one device point, with its conversion and checks."""

    signal: str
    """The cotwin signal, e.g. ``zone_temperature_c.z1`` or ``command.battery_kw``."""
    device: Device
    point: DevicePoint
    units: str
    a: float
    """cotwin value = a * (device value * scale + offset) + b."""
    b: float
    scale: float = 1.0
    offset: float = 0.0
    range: tuple[float, float] = (-math.inf, math.inf)
    """Plausible values in cotwin's units."""
    poll_s: float | None = None
    stale_after: int = 0
    brick: str | None = None
    relinquish_value: float | None = None
    """Modbus: the device value written when the adapter gives the point back (None: nothing written)."""

    @property
    def protocol(self) -> str:
        return self.device.protocol

    @property
    def base(self) -> str:
        """The signal without its zone (``zone_temperature_c`` for ``zone_temperature_c.z1``)."""
        return _base(self.signal)

    @property
    def zone(self) -> str | None:
        return self.signal[len(self.base) + 1:] or None if self.base in PER_ZONE else None

    @property
    def spec(self) -> Signal:
        return SIGNALS[self.base]

    def to_cotwin(self, device_value: float) -> float:
        """The device's value in cotwin's units (no range check)."""
        return self.a * (float(device_value) * self.scale + self.offset) + self.b

    def to_device(self, value: float) -> float:
        """A cotwin value as the device's value (no range check)."""
        return ((float(value) - self.b) / self.a - self.offset) / self.scale

    def in_range(self, value: float) -> bool:
        return math.isfinite(value) and self.range[0] <= value <= self.range[1]

    def clip(self, value: float) -> float:
        return min(max(float(value), self.range[0]), self.range[1])


@dataclass
class PointMap:
    """A validated point map: the building's zones, the adapter's settings, the points by signal."""

    zones: tuple[str, ...]
    points: dict[str, MapPoint]
    devices: dict[str, Device]
    fallback: str = "thermostat"
    timeout_s: float = 1.0
    air_density_kg_m3: float = 1.2
    source: str = ""
    name: str = ""
    bacnet_local: str = "127.0.0.1:0"
    """The adapter's own BACnet/IP address (port 0: any free one; on one host, not the devices' port)."""

    def reads(self) -> list[MapPoint]:
        return [p for p in self.points.values() if p.spec.direction == "read"]

    def writes(self) -> list[MapPoint]:
        return [p for p in self.points.values() if p.spec.direction == "write"]

    def protocols(self) -> list[str]:
        return sorted({d.protocol for d in self.devices.values()})

    def get(self, signal: str) -> MapPoint | None:
        return self.points.get(signal)

    def zone_signal(self, base: str, i: int) -> str:
        return f"{base}.{self.zones[i]}"

    @property
    def lockstep_capable(self) -> bool:
        """Both handshake points are mapped (the twin as a device; a real building runs in real time)."""
        return "sync.twin_slot" in self.points and "sync.command_slot" in self.points

    def check_zones(self, zone_names, what: str = "the scenario") -> None:
        """The map's zones are ``zone_names`` (in that order)."""
        if tuple(zone_names) != self.zones:
            raise PointMapError(f"point map {self.source}: building.zones {list(self.zones)} are not the zones of "
                                f"{what} {list(zone_names)}")


def _base(signal: str) -> str:
    for b in PER_ZONE:
        if signal.startswith(b + "."):
            return b
    return signal


def _err(src: str, where: str, msg: str) -> PointMapError:
    return PointMapError(f"point map {src}: {where}: {msg}")


def _unknown(src: str, where: str, got: dict, allowed: set) -> None:
    bad = sorted(set(got) - allowed)
    if bad:
        raise _err(src, where, f"unknown key(s) {', '.join(repr(k) for k in bad)} "
                               f"(known: {', '.join(sorted(allowed))})")


def _num(src, where, key, v, *, lo=None, hi=None, integer=False, positive=False):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or (integer and not isinstance(v, int)):
        raise _err(src, where, f"{key} must be {'an integer' if integer else 'a number'}, got {v!r}")
    if not math.isfinite(v) or (positive and v <= 0) or (lo is not None and v < lo) or (hi is not None and v > hi):
        rng = "> 0" if positive else f"in [{lo}, {hi}]"
        raise _err(src, where, f"{key} must be {rng}, got {v!r}")
    return v


def _choice(src, where, key, v, choices):
    if v not in choices:
        raise _err(src, where, f"{key} must be one of {', '.join(choices)}, got {v!r}")
    return v


def _address(src, where, v) -> str:
    ok = isinstance(v, str) and re.fullmatch(r"[A-Za-z0-9_.\-]+:\d{1,5}", v) is not None
    if not ok or not 0 < int(v.rsplit(":", 1)[1]) < 65536:
        raise _err(src, where, f"address must be host:port (e.g. 127.0.0.1:5020), got {v!r}")
    return v


def _flatten(tree: dict, prefix: str, out: dict, src: str) -> None:
    """``[points.a.b]`` tables -> {"a.b": table}: a table with a ``device`` key is a point."""
    for k, v in tree.items():
        name = f"{prefix}.{k}" if prefix else k
        if not isinstance(v, dict):
            raise _err(src, f"points.{prefix or k}", f"a point is a table with a device key; got {k} = {v!r}")
        if "device" in v:
            out[name] = v
        else:
            _flatten(v, name, out, src)


def _device(src: str, did: str, d: dict) -> Device:
    where = f"devices.{did}"
    if not isinstance(d, dict):
        raise _err(src, where, f"must be a table, got {d!r}")
    _unknown(src, where, d, _DEVICE_KEYS)
    proto = _choice(src, where, "protocol", d.get("protocol"), PROTOCOLS)
    addr = _address(src, where, d.get("address"))
    if proto == "bacnet":
        for k in ("unit", "word_order", "byte_order"):
            if k in d:
                raise _err(src, where, f"{k} is a Modbus field, this device is bacnet")
        inst = _num(src, where, "device_instance", d.get("device_instance"), lo=0, hi=4194302, integer=True)
        return Device(did, proto, addr, device_instance=inst)
    if "device_instance" in d:
        raise _err(src, where, "device_instance is a BACnet field, this device is modbus")
    unit = _num(src, where, "unit", d.get("unit", 1), lo=0, hi=247, integer=True)
    wo = _choice(src, where, "word_order", d.get("word_order", "big"), ("big", "little"))
    bo = _choice(src, where, "byte_order", d.get("byte_order", "big"), ("big", "little"))
    return Device(did, proto, addr, unit=unit, word_order=wo, byte_order=bo)


def _point(src: str, signal: str, t: dict, devices: dict, defaults: dict, density: float) -> MapPoint:
    where = f"points.{signal}"
    base = _base(signal)
    spec = SIGNALS.get(base)
    if spec is None:
        raise _err(src, where, f"unknown signal {signal!r} (known: {', '.join(SIGNALS)}; per zone: "
                               f"{', '.join(PER_ZONE)} with .<zone>)")
    _unknown(src, where, t, _POINT_KEYS)
    did = t["device"]
    if did not in devices:
        raise _err(src, where, f"device {did!r} is not under [devices] (known: {', '.join(devices) or 'none'})")
    dev = devices[did]
    other = _MODBUS_ONLY if dev.protocol == "bacnet" else _BACNET_ONLY
    wrong = sorted(set(t) & other)
    if wrong:
        raise _err(src, where, f"{', '.join(wrong)} do(es) not apply to a {dev.protocol} device ({did})")
    units = t.get("units", _COTWIN_UNIT[spec.quantity])
    table = UNITS[spec.quantity]
    if units not in table:
        raise _err(src, where, f"units {units!r} do not measure a {spec.quantity} (use one of {', '.join(table)})")
    a, b = table[units]
    if units in _VOLUME_FLOWS:
        a *= density
    rng = t.get("range", list(spec.range))
    if not (isinstance(rng, list) and len(rng) == 2):
        raise _err(src, where, f"range must be [low, high] in cotwin's units, got {rng!r}")
    lo = _num(src, where, "range[0]", rng[0])
    hi = _num(src, where, "range[1]", rng[1])
    if not lo < hi:
        raise _err(src, where, f"range must have low < high, got {rng!r}")
    poll = t.get("poll_s", defaults.get("poll_s"))
    if poll is not None:
        poll = _num(src, where, "poll_s", poll, positive=True)
    # the adapter's stale_after applies to the signals that watch for staleness; a point may set its own
    default_stale = defaults.get("stale_after", spec.stale_after) if spec.stale_after else 0
    stale = _num(src, where, "stale_after", t.get("stale_after", default_stale), lo=0, hi=10_000, integer=True)
    brick = t.get("brick")
    if brick is not None and (not isinstance(brick, str) or not _BRICK.match(brick)):
        raise _err(src, where, f"brick must name a Brick class like Zone_Air_Temperature_Sensor, got {brick!r}")
    writable = spec.direction == "write"
    scale, offset, relinquish = 1.0, 0.0, None
    if dev.protocol == "bacnet":
        obj = t.get("object")
        m = re.fullmatch(r"([a-z\-]+):(\d+)", obj) if isinstance(obj, str) else None
        if m is None or m.group(1) not in BACNET_OBJECT_TYPES:
            raise _err(src, where, f"object must be '<type>:<instance>' with type one of "
                                   f"{', '.join(BACNET_OBJECT_TYPES)}, got {obj!r}")
        otype, oinst = m.group(1), int(m.group(2))
        if oinst > 4194302:
            raise _err(src, where, f"object instance must be <= 4194302, got {obj!r}")
        if writable and otype.endswith("-input"):
            raise _err(src, where, f"a command cannot be written to an {otype} ({obj!r}); use an -output or -value")
        if (spec.quantity == "binary") != otype.startswith("binary"):
            raise _err(src, where, f"a {spec.quantity} signal on a {otype} object ({obj!r})")
        prop = t.get("property", "present-value")
        if not isinstance(prop, str) or not re.fullmatch(r"[a-z\-]+", prop):
            raise _err(src, where, f"property must be a BACnet property name like present-value, got {prop!r}")
        prio = None
        if writable:
            prio = _num(src, where, "priority", t.get("priority", defaults.get("priority", 10)), lo=1, hi=16,
                        integer=True)
        elif "priority" in t:
            raise _err(src, where, f"priority applies to commands only, this is a reading ({t['priority']!r})")
        cov = t.get("cov", False)
        if not isinstance(cov, bool):
            raise _err(src, where, f"cov must be true or false, got {cov!r}")
        dp = DevicePoint(signal, writable, address=dev.address, device_instance=dev.device_instance,
                         object_type=otype, object_instance=oinst, property=prop, priority=prio, cov=cov)
    else:
        reg = _num(src, where, "register", t.get("register"), lo=0, hi=65535, integer=True)
        tbl = _choice(src, where, "table", t.get("table", "holding" if writable else "input"), MODBUS_TABLES)
        bits = tbl in ("coil", "discrete")
        if writable and tbl in ("input", "discrete"):
            raise _err(src, where, f"a command cannot be written to the {tbl} table (read-only); use holding or coil")
        if bits != (spec.quantity == "binary"):
            raise _err(src, where, f"a {spec.quantity} signal in the {tbl} table")
        dtype = _choice(src, where, "type", t.get("type", "float32"), tuple(MODBUS_TYPES))
        if bits and "type" in t:
            raise _err(src, where, f"type applies to registers, not to the {tbl} table")
        scale = _num(src, where, "scale", t.get("scale", 1.0))
        if scale == 0:
            raise _err(src, where, "scale must not be 0")
        offset = _num(src, where, "offset", t.get("offset", 0.0))
        unit = _num(src, where, "unit", t.get("unit", dev.unit), lo=0, hi=247, integer=True)
        wo = _choice(src, where, "word_order", t.get("word_order", dev.word_order), ("big", "little"))
        bo = _choice(src, where, "byte_order", t.get("byte_order", dev.byte_order), ("big", "little"))
        if "relinquish_value" in t:
            if not writable:
                raise _err(src, where, "relinquish_value applies to commands only")
            relinquish = _num(src, where, "relinquish_value", t["relinquish_value"])
        dp = DevicePoint(signal, writable, address=dev.address, unit=unit, register=reg, table=tbl,
                         dtype="uint16" if bits else dtype, word_order=wo, byte_order=bo)
        if not bits:  # the register must hold the whole range
            rlo, rhi = MODBUS_TYPES[dtype]
            ends = sorted(((x - b) / a - offset) / scale for x in (lo, hi))
            if ends[0] < rlo - 0.5 or ends[1] > rhi + 0.5:
                raise _err(src, where, f"range {rng!r} is [{ends[0]:g}, {ends[1]:g}] in the register at scale "
                                       f"{scale:g} offset {offset:g}, beyond {dtype} [{rlo}, {rhi}]")
    return MapPoint(signal, dev, dp, units, a, b, float(scale), float(offset), (float(lo), float(hi)), poll,
                    int(stale), brick, relinquish)


def _modbus_words(p: MapPoint) -> range:
    n = 2 if p.point.dtype in ("int32", "uint32", "float32") else 1
    return range(p.point.register, p.point.register + n)


def parse_pointmap(data: dict, source: str = "<map>") -> PointMap:
    """A :class:`PointMap` from a parsed TOML document (strict: see the module's docstring)."""
    src = source
    if not isinstance(data, dict):
        raise _err(src, "top", f"must be a table, got {type(data).__name__}")
    _unknown(src, "top level", data, _TOP_KEYS)
    bld = data.get("building", {})
    _unknown(src, "building", bld, _BUILDING_KEYS)
    zones = bld.get("zones")
    if not (isinstance(zones, list) and zones and all(isinstance(z, str) and re.fullmatch(r"[A-Za-z0-9_\-]+", z)
                                                       for z in zones)):
        raise _err(src, "building", f"zones must be a list of zone ids (letters, digits, _ -), got {zones!r}")
    if len(set(zones)) != len(zones):
        raise _err(src, "building", f"zones must be distinct, got {zones!r}")
    density = _num(src, "building", "air_density_kg_m3", bld.get("air_density_kg_m3", 1.2), lo=0.5, hi=2.0)
    ad = data.get("adapter", {})
    _unknown(src, "adapter", ad, _ADAPTER_KEYS)
    fallback = _choice(src, "adapter", "fallback", ad.get("fallback", "thermostat"), FALLBACKS)
    timeout = _num(src, "adapter", "timeout_s", ad.get("timeout_s", 1.0), positive=True)
    defaults = {k: ad[k] for k in ("stale_after", "priority", "poll_s") if k in ad}
    local = ad.get("bacnet_local", "127.0.0.1:0")
    if not (isinstance(local, str) and re.fullmatch(r"[0-9.]+:\d{1,5}", local)):
        raise _err(src, "adapter", f"bacnet_local must be ip:port (port 0: any), got {local!r}")
    devs = data.get("devices", {})
    if not isinstance(devs, dict) or not devs:
        raise _err(src, "devices", "at least one [devices.<id>] table is needed")
    devices = {did: _device(src, did, d) for did, d in devs.items()}
    flat: dict[str, dict] = {}
    _flatten(data.get("points", {}), "", flat, src)
    points = {s: _point(src, s, t, devices, defaults, density) for s, t in flat.items()}
    for s, p in points.items():
        if p.zone is not None and p.zone not in zones:
            raise _err(src, f"points.{s}", f"zone {p.zone!r} is not one of building.zones {zones}")
    missing = []
    for base, spec in SIGNALS.items():
        if not spec.required:
            continue
        names = [f"{base}.{z}" for z in zones] if base in PER_ZONE else [base]
        missing += [n for n in names if n not in points]
    if missing:
        raise _err(src, "points", f"missing signal(s) {', '.join(missing)}")
    for base in ("zone_humidity_kg_kg",):  # optional per-zone signals: all the zones or none
        have = [z for z in zones if f"{base}.{z}" in points]
        if have and len(have) != len(zones):
            raise _err(src, "points", f"{base} is mapped for {have} but not for "
                                      f"{[z for z in zones if z not in have]}: all the zones or none")
    if ("sync.twin_slot" in points) != ("sync.command_slot" in points):
        raise _err(src, "points", "the lockstep handshake needs both sync.twin_slot and sync.command_slot")
    seen: dict[tuple, str] = {}
    for s, p in points.items():
        dp = p.point
        if p.protocol == "bacnet":
            keys = [("bacnet", dp.address, dp.device_instance, dp.object_type, dp.object_instance, dp.property)]
        else:
            tbl = "bits" if dp.table in ("coil", "discrete") else "regs"
            keys = [("modbus", dp.address, dp.unit, dp.table, w) for w in
                    ([dp.register] if tbl == "bits" else _modbus_words(p))]
        for k in keys:
            if k in seen:
                raise _err(src, f"points.{s}", f"the same device address as points.{seen[k]} "
                                               f"({', '.join(str(x) for x in k[1:])})")
            seen[k] = s
    return PointMap(tuple(zones), points, devices, fallback, float(timeout), float(density), src,
                    str(bld.get("name", "")), local)


def load_pointmap(path: str | Path) -> PointMap:
    """Read and validate a point map file."""
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise FileNotFoundError(f"point map {str(path)!r}: no such file") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise PointMapError(f"point map {path}: not valid TOML: {e}") from None
    return parse_pointmap(data, str(path))


def merge_pointmaps(maps: list[tuple[str | None, str | Path]]) -> PointMap:
    """One map from several files, each given with the protocol it must use (``--bacnet A --modbus B``;
    None: any): the devices and points of all, the building and adapter tables of the first, each signal on
    one device only; the union is validated as one map."""
    if not maps:
        raise ValueError("give a point map")
    docs = []
    for proto, path in maps:
        try:
            data = tomllib.loads(Path(path).read_text())
        except FileNotFoundError:
            raise FileNotFoundError(f"point map {str(path)!r}: no such file") from None
        except tomllib.TOMLDecodeError as e:
            raise PointMapError(f"point map {path}: not valid TOML: {e}") from None
        for did, d in (data.get("devices") or {}).items():
            got = d.get("protocol") if isinstance(d, dict) else None
            if proto is not None and got != proto:
                raise PointMapError(f"point map {path}: devices.{did}: given as --{proto}, its protocol is {got!r}")
        docs.append((str(path), data))
    if len(docs) == 1:
        return parse_pointmap(docs[0][1], docs[0][0])
    merged = {k: v for k, v in docs[0][1].items() if k in ("building", "adapter")}
    merged["devices"], merged["points"] = {}, {}
    for path, data in docs:
        for did, d in (data.get("devices") or {}).items():
            if did in merged["devices"]:
                raise PointMapError(f"point map {path}: devices.{did} is also in another map")
            merged["devices"][did] = d
        flat: dict[str, dict] = {}
        _flatten(data.get("points", {}), "", flat, path)
        for s, t in flat.items():
            if s in merged["points"]:
                raise PointMapError(f"point map {path}: points.{s} is also in another map")
            merged["points"][s] = t
    tree: dict = {}
    for s, t in merged["points"].items():  # back to nested tables (parse_pointmap flattens them again)
        node = tree
        parts = s.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = t
    merged["points"] = tree
    return parse_pointmap(merged, " + ".join(p for p, _ in docs))


def map_document(path: str | Path) -> dict:
    """A point map file as its TOML document (for :func:`modbus_variant`; :func:`load_pointmap` validates)."""
    return tomllib.loads(Path(path).read_text())


def _walk_points(tree: dict, prefix: str = ""):
    for k, v in tree.items():
        name = f"{prefix}.{k}" if prefix else k
        if "device" in v:
            yield name, v
        else:
            yield from _walk_points(v, name)


def modbus_variant(doc: dict, port, host: str = "127.0.0.1") -> dict:
    """A map document with every device moved to Modbus TCP on ``host`` (``port()`` gives each device's
    port): the twin as a device and the adapter can then be tried on a machine without BACnet. Each point
    keeps its units and range; a BACnet object becomes a float32 register (outputs in the holding table,
    the rest in the input table), a binary one a discrete input; the handshake points get a device of their
    own (so that a fault on another device leaves the lockstep pace alone)."""
    import copy

    doc = copy.deepcopy(doc)
    devices = doc.setdefault("devices", {})
    points = doc.setdefault("points", {})
    if "sync" in points:
        devices["sync"] = {"protocol": "modbus", "address": "", "unit": 9}
        for t in points["sync"].values():
            t["device"] = "sync"
    moved = {did for did, d in devices.items() if d.get("protocol") == "bacnet"}
    for did in moved:
        devices[did] = {"protocol": "modbus", "address": "", "unit": 3}
    for d in devices.values():
        d["address"] = f"{host}:{port()}"
    reg: dict[tuple, int] = collections.defaultdict(int)
    for _, t in _walk_points(points):
        if t["device"] not in moved:
            continue
        otype = t.pop("object").split(":")[0]
        for k in ("cov", "priority", "property"):
            t.pop(k, None)
        if otype.startswith("binary"):
            table = "coil" if otype == "binary-output" else "discrete"
            t.update(table=table, register=reg[(t["device"], table)])
            reg[(t["device"], table)] += 1
        else:
            table = "holding" if otype == "analog-output" else "input"
            t.update(table=table, register=reg[(t["device"], table)], type="float32")
            reg[(t["device"], table)] += 2
    return doc
