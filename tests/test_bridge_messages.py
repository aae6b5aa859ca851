"""The wire protocol without a network: keys, the codec's round trip (Hypothesis), strict bounded validation,
errors that name the field and the value, and decoders that raise nothing but MessageError."""

from __future__ import annotations

import datetime as dt
import functools
import json
import math
import re

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bridge.convert import forecast_from_msg, forecast_to_msg, observation_from
from bridge.keys import Keys, check_id, parse_key
from bridge.messages import (
    MESSAGE_TYPES,
    SCHEMA_VERSION,
    CommandMsg,
    ConfigMsg,
    Context,
    Diagnostics,
    Estimate,
    ForecastMsg,
    LastSlot,
    Measurement,
    MessageError,
    Truth,
    decode,
    encode,
    header_for,
    jsonable,
)

# derandomised (the CI profile of tests/conftest.py), set per test so that other modules' profiles are untouched
CODEC = settings(derandomize=True, max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
FUZZ = settings(derandomize=True, max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])

# ---------------------------------------------------------------------------------------------
ids = st.from_regex(r"[a-z][a-z0-9_-]{0,8}", fullmatch=True)
keys_ = st.from_regex(r"[a-z_][a-z0-9_.]{0,10}", fullmatch=True)
finite = st.floats(min_value=-1e4, max_value=1e4, allow_nan=False, allow_infinity=False)


def bounded(lo, hi):
    return st.floats(min_value=lo, max_value=hi, allow_nan=False, allow_infinity=False)


temps = bounded(-60, 90)
nonneg = bounded(0, 1e4)


@st.composite
def headers(draw):
    start = draw(st.dates(min_value=dt.date(2000, 1, 1), max_value=dt.date(2100, 1, 1)))
    slot_s = draw(st.sampled_from([300, 900, 1800, 3600]))
    index = draw(st.integers(0, 500))
    spd = 86400 // slot_s
    date = start + dt.timedelta(days=index // spd)
    return header_for(draw(ids), draw(ids), date, index % spd, index, slot_s, start)


@st.composite
def last_slots(draw, n):
    opt = lambda s: st.none() | s  # noqa: E731
    return LastSlot(flow_kg_s=draw(st.lists(bounded(0, 1000), min_size=n, max_size=n)), fallback=draw(st.booleans()),
                    outdoor_temperature_c=draw(opt(bounded(-80, 70))), pv_available_kw=draw(opt(nonneg)),
                    battery_kw=draw(opt(finite)), grid_import_kw=draw(opt(nonneg)), cost_rs=draw(opt(finite)),
                    comfort_lower_c=draw(opt(bounded(-60, 20))), comfort_upper_c=draw(opt(bounded(20, 90))))


@st.composite
def measurements(draw):
    n = draw(st.integers(1, 8))
    lo = draw(bounded(-60, 80))
    hi = draw(bounded(lo, 90))
    return Measurement(**draw(headers()), zone_temperature_c=draw(st.lists(st.none() | temps, min_size=n, max_size=n)),
                       outdoor_temperature_c=draw(bounded(-80, 70)), soc=draw(st.none() | bounded(0, 1)),
                       dg_power_kw=draw(bounded(0, 1e5)), price_rs_per_kwh=draw(finite),
                       sell_price_rs_per_kwh=draw(finite), grid_available=draw(st.booleans()), comfort_lower_c=lo,
                       comfort_upper_c=hi, occupied=draw(st.booleans()), fallback=draw(st.booleans()),
                       final=draw(st.booleans()), last_slot=draw(st.none() | last_slots(n)),
                       flags=draw(st.lists(st.text(max_size=10), max_size=3)))


@st.composite
def forecasts(draw):
    n, h = draw(st.integers(1, 5)), draw(st.integers(1, 6))

    def series(s):
        return draw(st.lists(s, min_size=h, max_size=h))

    def matrix():
        return [draw(st.lists(finite, min_size=n, max_size=n)) for _ in range(h)]

    lo = series(bounded(-60, 20))
    return ForecastMsg(**draw(headers()), horizon=h, error=draw(st.sampled_from(["none", "low", "high"])),
                       outdoor_c=series(bounded(-80, 70)), ghi_w_m2=series(bounded(0, 2000)), pv_kw=series(nonneg),
                       solar_gains_kw=matrix(), internal_gains_kw=matrix(), non_hvac_kw=series(nonneg),
                       price_rs_per_kwh=series(finite), sell_price_rs_per_kwh=series(finite),
                       grid_available=series(st.booleans()), occupied=series(st.booleans()),
                       comfort_lower_c=lo, comfort_upper_c=[x + draw(bounded(0, 70)) for x in lo])


@st.composite
def estimates(draw):
    n = draw(st.integers(1, 4))
    m = 2 * n + 1
    cov = [[draw(nonneg) if i == j else draw(finite) for j in range(m)] for i in range(m)]
    return Estimate(**draw(headers()), zone_temperature_c=draw(st.lists(temps, min_size=n, max_size=n)),
                    disturbance_kw=draw(st.lists(finite, min_size=n, max_size=n)), soc=draw(bounded(0, 1)),
                    covariance=cov, estimator=draw(st.sampled_from(["kalman", "passthrough"])),
                    innovation_rejected=draw(st.lists(st.integers(0, n - 1), max_size=n)),
                    predicted_only=draw(st.lists(st.integers(0, n - 1), max_size=n)))


@st.composite
def commands(draw):
    n = draw(st.integers(1, 8))
    return CommandMsg(**draw(headers()), flow_kg_s=draw(st.lists(bounded(0, 1000), min_size=n, max_size=n)),
                      battery_kw=draw(finite), dg_kw=draw(nonneg), controller=draw(st.sampled_from(["rule", "mpc"])),
                      act_ms=draw(st.none() | nonneg), source=draw(st.sampled_from(["measurement", "estimate"])))


json_leaf = st.none() | st.booleans() | st.integers(-10**6, 10**6) | finite | st.text(max_size=8)
json_values = st.recursive(json_leaf, lambda c: st.lists(c, max_size=4) | st.dictionaries(keys_, c, max_size=4),
                           max_leaves=12)
plans = st.integers(1, 6).flatmap(lambda h: st.lists(st.none() | finite, min_size=h, max_size=h) |
                                  st.integers(1, 3).flatmap(lambda w: st.lists(st.lists(finite, min_size=w,
                                                                                         max_size=w),
                                                                                min_size=h, max_size=h)))


@st.composite
def diagnostics(draw):
    data = draw(st.dictionaries(keys_, json_values, max_size=5))
    data.update(draw(st.dictionaries(keys_.map(lambda k: k + "_plan"), plans, max_size=2)))
    return Diagnostics(**draw(headers()), role=draw(ids), data=data)


@st.composite
def truths(draw):
    n = draw(st.integers(1, 5))
    cell = finite | st.integers(-1000, 1000) | st.booleans() | st.text(max_size=5) | st.none()
    row = draw(st.none() | st.dictionaries(keys_, cell, max_size=6))
    return Truth(**draw(headers()), zone_temperature_c=draw(st.lists(temps, min_size=n, max_size=n)),
                 soc=draw(bounded(0, 1)), dg_power_kw=draw(nonneg), outdoor_temperature_c=draw(bounded(-80, 70)),
                 last_slot=row)


@functools.cache
def _tables() -> dict:
    from twin.scenario import load_scenario, self_contained_tables

    return self_contained_tables(load_scenario("kolkata-summer"))


@st.composite
def configs(draw):
    tables = json.loads(json.dumps(_tables()))
    tables["battery"]["capacity_kwh"] = draw(bounded(1, 500))
    return ConfigMsg(**draw(headers()), scenario=draw(ids), zone_names=draw(st.lists(ids, min_size=1, max_size=7)),
                     dates=["2024-05-20"], horizon=draw(st.integers(1, 96)), tables=tables,
                     scenario_source=draw(st.text(max_size=20)), clock=draw(st.sampled_from(["lockstep", "realtime"])))


STRATEGIES = {"measurement": measurements(), "forecast": forecasts(), "estimate": estimates(), "command": commands(),
              "diagnostics": diagnostics(), "truth": truths(), "config": configs()}
ALL = st.one_of(*STRATEGIES.values())


@CODEC
@given(ALL)
def test_every_message_survives_a_round_trip_exactly(msg):
    payload = encode(msg)
    back = decode(payload, kind=msg.KIND, site=msg.site, building=msg.building)
    assert type(back) is type(msg)
    assert back == msg
    assert encode(back) == payload  # bit for bit: JSON carries a float's shortest repr
    assert decode(payload) == msg  # and without a kind: the tag picks the class


@CODEC
@given(ALL)
def test_payloads_are_plain_json_with_schema_and_kind(msg):
    data = json.loads(encode(msg))
    assert data["schema"] == SCHEMA_VERSION == 2 and data["kind"] == msg.KIND
    for k in ("site", "building", "slot", "date", "slot_of_day", "sim_time", "sim_time_s", "slot_s"):
        assert k in data


# ---------------------------------------------------------------------------------------------
# Mutations: whatever a peer sends, a decoder answers with a message or a MessageError, nothing else

HOSTILE = [None, True, False, 0, -1, 1.5, -0.0, 10**18, 2**64, -(10**18), 10**400, 1e308, -1e308, "", "x", "*", "**",
           "$*", "b1/*", "9" * 50, [], [None], [1e308], [[1.0], [1.0, 2.0]], {}, {"f8": "AAAA", "shape": [1]},
           {"f8": "!", "shape": [10**9]}, {"a": {"b": {"c": {}}}}, [10**400]]


def _big_int_text(payload: bytes, field: str, digits: int) -> bytes:
    """The payload with ``field`` (top level) set to an integer of ``digits`` digits, written as text (Python
    could not even print such an integer with its default limit)."""
    d = json.loads(payload)
    d[field] = "__BIG__"
    return json.dumps(d).replace('"__BIG__"', "9" * digits).encode()


def _paths(value, prefix=()):
    """Every path into a JSON value (fields, items), for mutating one at a time."""
    yield prefix
    if isinstance(value, dict):
        for k, v in value.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(value, list):
        for i, v in enumerate(value[:3]):
            yield from _paths(v, prefix + (i,))


def _set(doc, path, value):
    if not path:
        return value
    cur = doc
    for p in path[:-1]:
        cur = cur[p]
    if value is KeyError:
        if isinstance(cur, dict):
            del cur[path[-1]]
        else:
            cur.pop(path[-1])
    else:
        cur[path[-1]] = value
    return doc


@FUZZ
@given(ALL, st.data())
def test_a_valid_message_mutated_field_by_field_never_raises_anything_but_message_error(msg, data):
    base = json.loads(encode(msg))
    paths = list(_paths(base))
    path = data.draw(st.sampled_from(paths))
    value = data.draw(st.sampled_from(HOSTILE + [KeyError]) | json_values)
    doc = _set(json.loads(json.dumps(base)), path, value)
    if value is KeyError and not path:
        doc = {}
    payload = json.dumps(doc).encode()
    for kind in (msg.KIND, None):
        for ctx in (Context(), Context(n_zones=3, horizon=48, slots=48, site="kolkata", building="b1",
                                       buildings=frozenset({"b1", "b2"}))):
            try:
                out = decode(payload, kind=kind, context=ctx)
            except MessageError as e:
                assert str(e) and len(str(e)) < 600
                assert not str(e).startswith("invalid payload"), str(e)  # explained, not msgspec's fallback
            else:
                assert out.KIND == doc["kind"]
                encode(out)  # what was accepted can be sent on


@FUZZ
@given(st.binary(max_size=300) | st.text(max_size=200).map(str.encode) |
       json_values.map(lambda v: json.dumps(v).encode()))
def test_garbage_never_raises_anything_but_message_error(payload):
    for kind in (None, "command", "measurement", "diagnostics", "config"):
        with pytest.raises(MessageError) as e:
            decode(payload, kind=kind)
        assert not str(e.value).startswith("invalid payload"), str(e.value)


# ---------------------------------------------------------------------------------------------
def _command(**over):
    h = header_for("kolkata", "b1", dt.date(2024, 5, 20), 3, 3, 1800, dt.date(2024, 5, 20))
    body = dict(flow_kg_s=[0.1, 0.2, 0.0], battery_kw=-3.0, dg_kw=0.0, controller="rule")
    body.update(over)
    h.update({k: body.pop(k) for k in list(body) if k in h})
    return CommandMsg(**h, **body)


GOOD = encode(_command())


def _mutate(**changes) -> bytes:
    d = json.loads(GOOD)
    for k, v in changes.items():
        if v is KeyError:
            del d[k]
        else:
            d[k] = v
    return json.dumps(d).encode()


@pytest.mark.parametrize("payload, match", [
    (b"\xff\xfe garbage", "not UTF-8 JSON"),
    (b"{not json", "not UTF-8 JSON"),
    (b"[1, 2, 3]", "must be a JSON object, got list"),
    (b"null", "must be a JSON object"),
    (_mutate(schema=1), r"schema must be 2, got 1 \(a message of cotwin 0.1\)"),
    (_mutate(schema=KeyError), "schema must be 2, got null"),
    (_mutate(kind="measurement"), "kind must be 'command' on this key, got 'measurement'"),
    (_mutate(kind=KeyError), "kind must be one of"),
    (_mutate(building="b9"), "building must be 'b1' on this key, got 'b9'"),
    (_mutate(site="elsewhere"), "site must be 'kolkata' on this key, got 'elsewhere'"),
    (_mutate(flow_kg_s=[0.1, 0.2]), r"flow_kg_s must hold 3 values \(one per zone\), got 2"),
    (_mutate(flow_kg_s=[0.1, -0.2, 0.0]), r"flow_kg_s\[1\] must be a number in \[0, 1000\], got -0.2"),
    (_mutate(flow_kg_s=[0.1, "x", 0.0]), r"flow_kg_s\[1\] must be a number in \[0, 1000\], got 'x'"),
    (_mutate(flow_kg_s=[0.1, None, 0.0]), r"flow_kg_s\[1\] must be a number in \[0, 1000\], got null"),
    (_mutate(flow_kg_s="0.1"), r"flow_kg_s must be a list of 1..256 values of numbers in \[0, 1000\] or a packed "
                               r"array \{f8, shape\}, got '0.1'"),
    (_mutate(battery_kw=True), r"battery_kw must be a number in \[-100000, 100000\], got true"),
    (_mutate(battery_kw=KeyError), "battery_kw is missing"),
    (_mutate(slot=-1), r"slot must be an integer in \[0, 10000000\], got -1"),
    (_mutate(slot=1.5), r"slot must be an integer .*, got 1.5"),
    (_mutate(slot=3.0), r"slot must be an integer .*, got 3.0"),  # strict: an integer is written as one
    (_mutate(slot=10**18), r"slot must be an integer in \[0, 10000000\], got 1000000000000000000"),
    (_mutate(slot=1e308), r"slot must be an integer .*, got 1e\+308"),
    (_big_int_text(GOOD, "slot", 4000), r"slot must be an integer .*, got 999999999999\.\.\.999999 \(4000 characters"),
    (_big_int_text(GOOD, "slot", 5000), r"slot must be an integer .*, got 999999999999\.\.\.999999 \(5000 characters"),
    (_mutate(date="2024-13-01"), r"date must be a calendar date YYYY-MM-DD, got '2024-13-01'"),
    (_mutate(date="20240520"), r"date must be a date YYYY-MM-DD, got '20240520'"),
    (_mutate(sim_time="yesterday"), r"sim_time must be an ISO 8601 local date-time .* got 'yesterday'"),
    (_mutate(sim_time_s=1e308), r"sim_time_s must be a number in \[0, 4000000000\], got 1e\+308"),
    (_mutate(slot_s=7), r"slot_s must be a divisor of 86400 s, got 7"),
    (_mutate(slot_of_day=48), r"slot_of_day must be < 48 \(slots of 1800 s in a day\), got 48"),
    (_mutate(controller="x" * 300), r"controller must be a string of at most 256 characters, got 'xxxx"),
    (_mutate(extra_field=1), r"unknown field 'extra_field' in the top level \(value 1;"),
    (GOOD.replace(b'"battery_kw":-3.0', b'"battery_kw":NaN'), "not UTF-8 JSON"),
    (GOOD.replace(b'"battery_kw":-3.0', b'"battery_kw":-Infinity'), "not UTF-8 JSON"),
    (GOOD.replace(b'"battery_kw":-3.0', b'"battery_kw":1e999'), r"battery_kw must be a number .*, got 1e999"),
    (("[" * 5000 + "]" * 5000).encode(), "must be a JSON object|nested too deeply"),
])
def test_bad_payloads_are_rejected_naming_the_field_and_the_value(payload, match):
    with pytest.raises(MessageError, match=match):
        decode(payload, kind="command", n_zones=3, site="kolkata", building="b1")


def _samples() -> dict:
    """One valid message of each kind, from the strategies (a fixed draw)."""
    return {kind: _first(strat) for kind, strat in STRATEGIES.items()}


def _first(strat):
    found = []

    @settings(derandomize=True, max_examples=1, database=None, deadline=None,
              suppress_health_check=list(HealthCheck))
    @given(strat)
    def grab(x):
        found.append(x)

    grab()
    return found[0]


SAMPLES = _samples()


def _numeric_fields():
    """(kind, path) of every number in the samples, and of every number in a measurement's last_slot."""
    out = []
    for kind, msg in SAMPLES.items():
        doc = json.loads(encode(msg))
        for k, v in doc.items():
            if isinstance(v, (int, float)) and not isinstance(v, bool) and k != "schema":
                out.append((kind, (k,)))
            elif isinstance(v, list) and v and isinstance(v[0], (int, float)) and not isinstance(v[0], bool):
                out.append((kind, (k, 0)))
            elif isinstance(v, list) and v and isinstance(v[0], list) and v[0]:
                out.append((kind, (k, 0, 0)))
    meas = json.loads(encode(SAMPLES["measurement"]))
    meas["last_slot"] = json.loads(encode(LastSlot(flow_kg_s=[0.0] * len(meas["zone_temperature_c"]),
                                                   battery_kw=1.0, cost_rs=2.0, dg_fuel_l=0.5)))
    for k, v in meas["last_slot"].items():
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            out.append(("measurement+", ("last_slot", k)))
    return out, meas


NUMERIC, MEAS_WITH_METERS = _numeric_fields()


def _payload_with(kind: str, path: tuple, text: str) -> bytes:
    doc = MEAS_WITH_METERS if kind == "measurement+" else json.loads(encode(SAMPLES[kind]))
    doc = json.loads(json.dumps(doc))
    _set(doc, path, "__X__")
    return json.dumps(doc).replace('"__X__"', text).encode()


@pytest.mark.parametrize("kind, path", NUMERIC, ids=[f"{k}:{'.'.join(map(str, p))}" for k, p in NUMERIC])
@pytest.mark.parametrize("text", ["9" * 400, "9" * 4300, "9" * 4301, "-" + "9" * 10000, "1e308", "-1e308",
                                  "1" + "0" * 4000 + ".5", "1e999"])
def test_long_integers_and_huge_floats_in_every_numeric_field_are_counted_errors(kind, path, text):
    payload = _payload_with(kind, path, text)
    with pytest.raises(MessageError) as e:
        decode(payload)
    field = ".".join(str(p) for p in path[:1]) if path[0] != "last_slot" else f"last_slot.{path[1]}"
    assert field in str(e.value), str(e.value)


@pytest.mark.parametrize("slot, match", [
    ("1" + "0" * 4000, r"slot must be an integer"), ("1e308", r"slot must be an integer"),
    ("1000000000000000000", r"slot must be an integer in \[0, 10000000\]"), ("-1", r"slot must be an integer"),
    ("49", r"slot must be an integer in \[0, 48\] \(this run has 48 slots\), got 49"),
])
def test_slots_outside_the_run_are_refused(slot, match):
    meas = _payload_with("measurement", ("slot",), slot)
    with pytest.raises(MessageError, match=match):
        decode(meas, kind="measurement", slots=48)
    assert decode(_payload_with("measurement", ("slot",), "48"), slots=48).slot == 48  # the closing measurement
    with pytest.raises(MessageError, match=r"slot must be an integer in \[0, 47\]"):  # no command after the run
        decode(encode(_command(slot=48)), slots=48)


@pytest.mark.parametrize("field, value", [("site", "*"), ("building", "**"), ("building", "$*"), ("site", "kol*ata"),
                                          ("building", "b1/command"), ("building", "b1\n"), ("building", "")])
def test_wildcards_and_bad_ids_are_refused_in_the_header(field, value):
    with pytest.raises(MessageError, match=rf"{field} must be an id: 1-64 letters"):
        decode(_mutate(**{field: value}), kind="command")


def test_wildcards_are_refused_in_keys_and_in_free_form_names():
    assert parse_key("cotwin/kolkata/*/command") is None
    assert parse_key("cotwin/kolkata/**/command") is None
    assert parse_key("cotwin/$*/b1/command") is None
    assert parse_key("cotwin/kolkata/b1/diagnostics/*") is None
    assert parse_key("cotwin/kolkata/b1/command").building == "b1"
    diag = json.loads(encode(SAMPLES["diagnostics"]))
    diag["role"] = "*"
    with pytest.raises(MessageError, match="role must be an id"):
        decode(json.dumps(diag))
    diag["role"] = "controller"
    diag["data"] = {"counters": {"received": {"cotwin/*/b1": 1}}}
    with pytest.raises(MessageError, match=r"data.counters.received key must be a name .*, got 'cotwin/\*/b1'"):
        decode(json.dumps(diag))
    diag["data"] = {"a$*": 1}
    with pytest.raises(MessageError, match=r"data key must be a name .*, got 'a\$\*'"):
        decode(json.dumps(diag))


def test_a_node_refuses_a_put_on_a_wildcard_key_and_counts_it():
    from bridge.session import NodeBase, Received

    node = NodeBase("twin", "kolkata", "b1")
    node.n_zones = 3
    evil = encode(_command(building="b1"))
    for key in ("cotwin/kolkata/*/command", "cotwin/kolkata/**", "cotwin/kolkata/b2/command",
                "cotwin/other/b1/command"):
        assert node.decode(Received(key, evil, 0.0), "command") is None
    assert sum(node.counters.rejected.values()) == 4
    assert node.counters.rejected["invalid_key"] == 2
    other = encode(_command(building="b2"))  # a valid command of another building, on its own key
    assert node.decode(Received("cotwin/kolkata/b2/command", other, 0.0), "command") is None
    assert node.counters.rejected["command"] == 3
    assert node.decode(Received("cotwin/kolkata/b1/command", evil, 0.0), "command") == _command()
    star = encode(_command()).replace(b'"building":"b1"', b'"building":"*"')
    assert node.decode(Received("cotwin/kolkata/b1/command", star, 0.0), "command") is None
    assert node.counters.rejected["command"] == 4 and "got '*'" in node.counters.last_error["command"]


def test_the_configured_buildings_are_the_only_ones_accepted():
    payload = encode(_command(building="b3"))
    with pytest.raises(MessageError, match=r"building must be one of the configured \['b1', 'b2'\], got 'b3'"):
        decode(payload, buildings={"b1", "b2"})
    assert decode(encode(_command()), buildings={"b1", "b2"}).building == "b1"


def _diag(data: dict) -> bytes:
    h = header_for("kolkata", "b1", dt.date(2024, 5, 20), 3, 3, 1800, dt.date(2024, 5, 20))
    return json.dumps(dict(json.loads(encode(Diagnostics(**h, role="controller"))), data=data)).encode()


@pytest.mark.parametrize("data, match", [
    ({"diagnostics": {"soc_plan": [[0.1, 0.2], [0.3]]}},
     r"data.diagnostics.soc_plan must be rectangular: row 1 holds 1"),
    ({"zone_temperature_plan": [[1.0], 2.0]},
     r"zone_temperature_plan must be rectangular: numbers .* got 2.0 at \[1\]"),
    ({"battery_plan": [1.0, "x"]}, r"data.battery_plan must be rectangular: numbers .* got 'x' at \[1\]"),
    ({"battery_plan": [[1.0, [2.0]]]}, r"battery_plan\[0\]\[1\] must be a number or null, got \[2.0\]"),
    ({"x": 1e308}, r"data.x must be .*a number in \[-1e\+15, 1e\+15\].*, got 1e\+308"),
    ({"x": [2**64]}, r"data.x\[0\] must be an integer in \[-9007199254740992, 9007199254740992\].*, got "
                     r"18446744073709551616"),
    ({"x": {"a": {"b": {"c": {"d": {"e": {"f": {"g": {}}}}}}}}}, r"data.x.a.b.c.d.e.f.g must be an integer .* or "
                                                                r"null, got \{\}"),
    ({"x": "y" * 5000}, r"data.x must be .*a string of at most 4096 characters.*, got 'yyyy"),
    ({"x": [{"ok": 1, "b*d": 2}]}, r"data.x\[0\] key must be a name"),
])
def test_free_form_diagnostics_are_bounded_and_plans_rectangular(data, match):
    with pytest.raises(MessageError, match=match):
        decode(_diag(data), kind="diagnostics")


def test_a_plan_of_a_real_mpc_shape_is_accepted():
    plan = np.random.default_rng(0).normal(20, 2, (48, 7)).tolist()
    msg = decode(_diag({"diagnostics": {"zone_temperature_plan": plan, "soc_plan": [0.5] * 48}}))
    assert msg.data["diagnostics"]["zone_temperature_plan"] == plan


def test_non_finite_numbers_never_go_on_the_wire():
    with pytest.raises(ValueError, match="battery_kw holds a non-finite number"):
        encode(_command(battery_kw=math.nan))
    with pytest.raises(ValueError, match="flow_kg_s holds a non-finite number"):
        encode(_command(flow_kg_s=[0.1, math.inf, 0.0]))
    h = header_for("kolkata", "b1", dt.date(2024, 5, 20), 0, 0, 1800, dt.date(2024, 5, 20))
    m = Measurement(**h, zone_temperature_c=[24.0, math.nan], outdoor_temperature_c=30.0, soc=None, dg_power_kw=0.0,
                    price_rs_per_kwh=5.0, sell_price_rs_per_kwh=1.5, grid_available=True, comfort_lower_c=21.0,
                    comfort_upper_c=25.0, occupied=True, last_slot=LastSlot(flow_kg_s=[0.0, 0.0], battery_kw=math.nan))
    with pytest.raises(ValueError, match="last_slot.battery_kw holds a non-finite number"):
        encode(m)
    m.last_slot.battery_kw = None  # a meter that is not there is null, and so is a missing reading
    assert decode(encode(m)).zone_temperature_c == [24.0, None]
    assert jsonable({"a": math.inf, "b": np.array([1.0, np.nan]), "c": dt.date(2024, 1, 2)}) == \
        {"a": None, "b": [1.0, None], "c": "2024-01-02"}
    assert decode(encode(_command(flow_kg_s=np.array([0.1, 0.2, 0.0]), battery_kw=np.float64(-3.0)))) == _command()


def test_measurement_band_forecast_lengths_and_covariance_shape_are_checked():
    h = header_for("kolkata", "b1", dt.date(2024, 5, 20), 0, 0, 1800, dt.date(2024, 5, 20))
    m = Measurement(**h, zone_temperature_c=[24.0], outdoor_temperature_c=30.0, soc=0.5, dg_power_kw=0.0,
                    price_rs_per_kwh=5.0, sell_price_rs_per_kwh=1.5, grid_available=True, comfort_lower_c=26.0,
                    comfort_upper_c=25.0, occupied=True)
    with pytest.raises(MessageError, match="comfort_lower_c must be <= comfort_upper_c, got 26.0 > 25.0"):
        decode(encode(m))
    f = json.loads(encode(ForecastMsg(**h, horizon=2, error="none", outdoor_c=[1.0, 2.0], ghi_w_m2=[0.0, 0.0],
                                      pv_kw=[0.0, 0.0], solar_gains_kw=[[0.0], [0.0]], internal_gains_kw=[[0.0], [0.0]],
                                      non_hvac_kw=[1.0, 1.0], price_rs_per_kwh=[5.0, 5.0],
                                      sell_price_rs_per_kwh=[1.0, 1.0], grid_available=[True, True],
                                      occupied=[False, True], comfort_lower_c=[19.0, 21.0],
                                      comfort_upper_c=[30.0, 25.0])))
    assert decode(json.dumps(f), horizon=2).horizon == 2
    with pytest.raises(MessageError, match=r"horizon must be 48 \(the plant's forecast horizon\), got 2"):
        decode(json.dumps(f), horizon=48)
    for field, value, match in [
        ("pv_kw", [0.0], r"pv_kw must hold 2 values \(the horizon\), got 1"),
        ("internal_gains_kw", [[0.0], [0.0, 1.0]],
         r"internal_gains_kw\[1\] must hold 1 values \(one per zone\), got 2"),
        ("solar_gains_kw", [[1e308], [0.0]], r"solar_gains_kw\[0\]\[0\] must be a number in \[-10000, 10000\]"),
        ("comfort_upper_c", [30.0, 20.0], r"comfort_lower_c\[1\] must be <= comfort_upper_c\[1\], got 21.0 > 20.0"),
        ("occupied", [True, "no"], r"occupied\[1\] must be true or false, got 'no'"),
    ]:
        g = dict(f, **{field: value})
        with pytest.raises(MessageError, match=match):
            decode(json.dumps(g))
    e = json.loads(encode(SAMPLES["estimate"]))
    n = len(e["zone_temperature_c"])
    e["covariance"] = [[1.0] * (2 * n + 2) for _ in range(2 * n + 2)]
    with pytest.raises(MessageError, match=rf"covariance must be {2 * n + 1} x {2 * n + 1} \(2n\+1 states\)"):
        decode(json.dumps(e))
    e["covariance"] = [[-1.0 if i == j else 0.0 for j in range(2 * n + 1)] for i in range(2 * n + 1)]
    with pytest.raises(MessageError, match=r"covariance\[0\]\[0\] must be >= 0 \(a variance\), got -1.0"):
        decode(json.dumps(e))


def test_unknown_fields_are_rejected_at_every_level():
    d = json.loads(GOOD)
    d["added_in_a_later_version"] = {"x": 1}
    with pytest.raises(MessageError, match="unknown field 'added_in_a_later_version'"):
        decode(json.dumps(d), kind="command")
    meas = json.loads(json.dumps(MEAS_WITH_METERS))
    meas["last_slot"]["battery_kwh"] = 1.0
    with pytest.raises(MessageError, match=r"unknown field 'battery_kwh' in last_slot"):
        decode(json.dumps(meas))


def test_every_top_level_field_of_every_kind_is_named_with_its_value_when_wrong():
    for kind, msg in SAMPLES.items():
        for field in json.loads(encode(msg)):
            if field == "kind":
                continue
            raised = 0
            for value in ({"oops": {"x": [1]}}, "oops$*"):
                try:
                    decode(_payload_with(kind, (field,), json.dumps(value)))
                except MessageError as e:
                    raised += 1
                    assert field in str(e) and "oops" in str(e), (kind, field, str(e))
            assert raised, (kind, field)


def test_legacy_schema_1_is_read_only_when_asked():
    old = json.loads(GOOD)
    old["schema"] = 1
    with pytest.raises(MessageError, match="schema must be 2, got 1"):
        decode(json.dumps(old))
    assert decode(json.dumps(old), legacy=True) == _command()


# ---------------------------------------------------------------------------------------------
def test_the_config_carries_the_building_and_never_a_path_to_open(tmp_path, summer):
    from bridge.twin_node import config_message, scenario_from_config
    from twin.scenario import ScenarioError, scenario_from_dict

    h = header_for("kolkata", "b1", summer.test_days[0], 0, 0, 1800, summer.test_days[0])
    cfg = decode(encode(config_message(summer, h, summer.test_days[:1], 48, "lockstep")), kind="config")
    assert "file" not in cfg.tables["building"]
    assert scenario_from_config(cfg).params == summer.params  # the building travelled in full
    # a building file of small zones, that a receiver would read if it opened paths named on the wire
    other = tmp_path / "small.toml"
    other.write_text('zone_names = ["a", "b", "c", "d", "e", "f", "g"]\nzone_volume_m3 = [10, 10, 10, 10, 10, 10, 10]\n'
                     'exterior_walls = [[1, 5, 0]]\ninterior_walls = []\n')
    evil = json.loads(encode(cfg))
    evil["tables"]["building"] = {"file": str(other)}
    with pytest.raises(MessageError, match=r"tables.building.file must not be given here .* never a file to open"):
        decode(json.dumps(evil), kind="config")
    with pytest.raises(ScenarioError, match="building.file must not be given here"):
        scenario_from_dict(evil["tables"], building_files="none")
    read = scenario_from_dict(evil["tables"], building_files="any")  # the test can tell whether it was read
    assert read.params.building.zone_volume_m3 == (10.0,) * 7
    with pytest.raises(ScenarioError, match=r"building.file must be a building TOML shipped in twin/data, got"):
        scenario_from_dict(evil["tables"], building_files="package")
    for bad, match in [({"raw": {}}, "unknown field 'raw'"), ({"tables": {"battery": {"capacity_kwh": "30"}}},
                                                                 r"tables.battery.capacity_kwh must be a number"),
                       ({"tables": {"extends": "kolkata-summer"}}, "unknown field 'extends'")]:
        with pytest.raises(MessageError, match=match):
            decode(json.dumps(dict(json.loads(encode(cfg)), **bad)), kind="config")


def test_keys_follow_the_design():
    k = Keys("kolkata", "b1")
    assert k.measurement == "cotwin/kolkata/b1/measurement"
    assert k.diagnostics("controller") == "cotwin/kolkata/b1/diagnostics/controller"
    assert k.alive("twin") == "cotwin/kolkata/b1/alive/twin"
    assert parse_key(k.command).kind == "command"
    info = parse_key(k.diagnostics("estimator"))
    assert (info.site, info.building, info.kind, info.role, info.label) == \
        ("kolkata", "b1", "diagnostics", "estimator", "diagnostics/estimator")
    assert parse_key("cotwin/kolkata/b1/bogus") is None and parse_key("other/a/b/measurement") is None
    for bad in ("", "a/b", "*", "_hidden", "x" * 65, "b1\n"):
        with pytest.raises(ValueError, match="must be 1-64 letters"):
            check_id(bad, "building")


def test_message_types_are_the_documented_kinds():
    assert set(MESSAGE_TYPES) == {"measurement", "forecast", "estimate", "command", "diagnostics", "truth", "config"}
    doc = open("docs/protocol.md").read()
    for cls in MESSAGE_TYPES.values():  # every field of every message has a row in docs/protocol.md
        for name in cls.__struct_fields__:
            assert re.search(rf"`{name}`", doc), (cls.KIND, name)
    for name in LastSlot.__struct_fields__:
        assert re.search(rf"`{name}`", doc), name


def test_forecast_and_observation_conversions_are_exact():
    from controllers.rule import RuleBasedController
    from twin.scenario import load_scenario
    from twin.sim import Simulator

    sc = load_scenario("kolkata-summer")
    sim = Simulator(sc, [sc.test_days[0]])
    rule = RuleBasedController()
    rule.reset(sc, 0)
    for _ in range(3):  # a few slots in, so that the previous slot's meters are there
        obs, fc = sim.observe(), sim.forecast(48)
        sim.step(rule.act(obs, fc))
    obs, fc = sim.observe(), sim.forecast(48)
    hdr = header_for("kolkata", "b1", obs.date, obs.slot, sim.index, obs.slot_s, sc.test_days[0])
    back = forecast_from_msg(decode(encode(forecast_to_msg(fc, hdr))))
    for name in ("outdoor_c", "pv_kw", "solar_gains_kw", "internal_gains_kw", "price_rs_per_kwh", "occupied"):
        np.testing.assert_array_equal(getattr(back, name), getattr(fc, name))
    assert (back.date, back.slot, back.horizon) == (fc.date, fc.slot, fc.horizon)
    res = sim.last
    meas = Measurement(**hdr, zone_temperature_c=obs.zone_temperature_c.tolist(),
                       outdoor_temperature_c=obs.outdoor_temperature_c, soc=obs.soc, dg_power_kw=obs.dg_power_kw,
                       price_rs_per_kwh=obs.price_rs_per_kwh, sell_price_rs_per_kwh=obs.sell_price_rs_per_kwh,
                       grid_available=obs.grid_available, comfort_lower_c=obs.comfort_lower_c,
                       comfort_upper_c=obs.comfort_upper_c, occupied=obs.occupied,
                       last_slot=LastSlot(flow_kg_s=res.flow_kg_s[0].tolist(),
                                          pv_available_kw=float(res.pv_available_kw[0]),
                                          hvac_kw=float(res.hvac_kw[0]), non_hvac_kw=float(res.non_hvac_kw[0]),
                                          battery_kw=float(res.battery_kw[0]),
                                          grid_import_kw=float(res.grid_import_kw[0]),
                                          grid_export_kw=float(res.grid_export_kw[0])))
    rebuilt = observation_from(decode(encode(meas)))
    for name in ("date", "slot", "outdoor_temperature_c", "soc", "pv_kw", "hvac_kw", "battery_kw", "grid_import_kw"):
        assert getattr(rebuilt, name) == getattr(obs, name), name
    np.testing.assert_array_equal(rebuilt.zone_temperature_c, obs.zone_temperature_c)
    np.testing.assert_array_equal(rebuilt.flow_kg_s, obs.flow_kg_s)
