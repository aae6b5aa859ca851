"""The point map: unit conversions against hand-computed values, and strict validation (each error names
the point and the value)."""

from __future__ import annotations

import copy

import pytest
from hil_helpers import DEFAULT_MAP, default_map_doc, modbus_doc

from bridge.pointmap import PointMapError, load_pointmap, merge_pointmaps, parse_pointmap


@pytest.fixture(scope="module")
def pm():
    return load_pointmap(DEFAULT_MAP)


def test_the_default_map_covers_the_default_building(pm):
    from twin.scenario import load_scenario

    pm.check_zones(load_scenario("kolkata-summer").zone_names)
    assert pm.protocols() == ["bacnet", "modbus"] and pm.lockstep_capable
    assert {p.protocol for s, p in pm.points.items() if s.startswith(("zone_", "meter.flow", "command.flow"))} == \
        {"bacnet"}
    assert {pm.points[s].protocol for s in ("soc", "command.battery_kw", "dg_power_kw", "command.dg_kw")} == {"modbus"}
    assert pm.points["command.flow_kg_s.z1"].point.priority == 10 and pm.points["command.flow_kg_s.z1"].point.writable
    assert pm.points["zone_temperature_c.z1"].point.cov and pm.points["zone_temperature_c.z1"].stale_after == 4
    assert pm.points["meter.hvac_kw"].stale_after == 0  # a meter may rightly stay at 0


def test_conversions_by_hand(pm):
    t = pm.points["zone_temperature_c.z1"]                     # degF
    assert t.to_cotwin(212.0) == pytest.approx(100.0) and t.to_cotwin(32.0) == pytest.approx(0.0, abs=1e-12)
    assert t.to_device(22.0) == pytest.approx(71.6)
    f = pm.points["command.flow_kg_s.z3"]                      # L/s at 1.2 kg/m3
    assert f.to_device(0.3) == pytest.approx(250.0) and f.to_cotwin(100.0) == pytest.approx(0.12)
    soc = pm.points["soc"]                                     # uint16 in 0.01 %
    assert soc.to_cotwin(5432) == pytest.approx(0.5432)
    assert pm.points["meter.pv_available_kw"].to_cotwin(2500.0) == pytest.approx(2.5)   # W
    b = pm.points["command.battery_kw"]                        # int32 in W
    assert b.to_device(-7.5) == pytest.approx(-7500.0)
    assert pm.points["zone_humidity_kg_kg.z1"].to_cotwin(11.0) == pytest.approx(0.011)  # g/kg
    dg = pm.points["dg_power_kw"]                              # int16 in 10 W
    assert dg.to_cotwin(1234) == pytest.approx(12.34)


def test_cfm_and_m3h_airflows_use_the_stated_density():
    doc = default_map_doc()
    doc["building"]["air_density_kg_m3"] = 1.15
    doc["points"]["command"]["flow_kg_s"]["z1"]["units"] = "cfm"
    doc["points"]["command"]["flow_kg_s"]["z2"]["units"] = "m3/h"
    pm = parse_pointmap(doc)
    assert pm.points["command.flow_kg_s.z1"].to_cotwin(100.0) == pytest.approx(100 * 0.000471947443 * 1.15, rel=1e-6)
    assert pm.points["command.flow_kg_s.z2"].to_cotwin(360.0) == pytest.approx(0.115)


def _broken(edit) -> dict:
    doc = default_map_doc()
    edit(doc)
    return doc


@pytest.mark.parametrize("edit, match", [
    (lambda d: d["points"]["zone_temperature_c"]["z1"].update(colour="red"), r"zone_temperature_c\.z1.*'colour'"),
    (lambda d: d["points"]["zone_temperature_c"].pop("z4"), r"missing signal\(s\) zone_temperature_c\.z4"),
    (lambda d: d["points"]["command"]["flow_kg_s"].pop("z7"), r"missing signal\(s\) command\.flow_kg_s\.z7"),
    (lambda d: d["points"]["zone_temperature_c"]["z2"].update(object="analog-input:1"),
     r"zone_temperature_c\.z2: the same device address as points\.zone_temperature_c\.z1"),
    (lambda d: d["points"]["zone_temperature_c"]["z1"].update(units="kW"),
     r"zone_temperature_c\.z1: units 'kW' do not measure a temperature"),
    (lambda d: d["points"]["dg_power_kw"].update(range=[0.0, 400.0]),
     r"dg_power_kw: range \[0.0, 400.0\] is \[0, 40000\] in the register.*int16"),
    (lambda d: d["points"]["command"]["battery_kw"].update(table="input"),
     r"command\.battery_kw: a command cannot be written to the input table"),
    (lambda d: d["points"]["command"]["flow_kg_s"]["z1"].update(object="analog-input:61"),
     r"command\.flow_kg_s\.z1: a command cannot be written to an analog-input"),
    (lambda d: d["points"]["soc"].update(cov=True), r"soc: cov do\(es\) not apply to a modbus device"),
    (lambda d: d["points"]["zone_temperature_c"]["z1"].update(brick="zone temp"), r"brick must name.*'zone temp'"),
    (lambda d: d["points"]["zone_temperature_c"].update(z9=dict(d["points"]["zone_temperature_c"]["z1"],
                                                                object="analog-input:99")),
     r"zone 'z9' is not one of building.zones"),
    (lambda d: d["devices"]["inverter"].update(address="localhost"), r"devices\.inverter: address must be host:port"),
    (lambda d: d["adapter"].update(fallback="panic"), r"adapter: fallback must be one of thermostat, relinquish"),
    (lambda d: d["points"]["sync"].pop("command_slot"), r"needs both sync\.twin_slot and sync\.command_slot"),
    (lambda d: d["points"].update(pressure={"device": "bms", "object": "analog-input:500"}),
     r"unknown signal 'pressure'"),
    (lambda d: d["points"]["command"]["flow_kg_s"]["z1"].update(priority=17), r"priority must be in \[1, 16\], got 17"),
])
def test_a_bad_map_names_the_point_and_the_value(edit, match):
    doc = _broken(edit)
    with pytest.raises(PointMapError, match=match):
        parse_pointmap(doc, "bad.toml")


def test_overlapping_32_bit_registers_are_refused():
    doc = default_map_doc()
    doc["points"]["meter"]["battery_kw"]["register"] = 3   # float32 on 3..4 vs soc's uint16 on 0: fine
    parse_pointmap(doc)
    doc["points"]["soc"]["register"] = 4                   # now soc sits on the float's second word
    with pytest.raises(PointMapError, match=r"points\.(soc|meter\.battery_kw): the same device address"):
        parse_pointmap(doc)


def test_two_maps_one_per_protocol_merge_into_one(tmp_path):
    import tomli_w

    doc = default_map_doc()
    bac, mod = copy.deepcopy(doc), copy.deepcopy(doc)
    bac["devices"] = {"bms": doc["devices"]["bms"]}
    mod["devices"] = {k: v for k, v in doc["devices"].items() if k != "bms"}

    def keep(tree, device):
        out = {}
        for k, v in tree.items():
            if "device" in v:
                if v["device"] == device or (isinstance(device, tuple) and v["device"] in device):
                    out[k] = v
            else:
                sub = keep(v, device)
                if sub:
                    out[k] = sub
        return out

    bac["points"] = keep(doc["points"], "bms")
    mod["points"] = keep(doc["points"], ("inverter", "genset"))
    (tmp_path / "b.toml").write_text(tomli_w.dumps(bac))
    (tmp_path / "m.toml").write_text(tomli_w.dumps(mod))
    pm = merge_pointmaps([("bacnet", tmp_path / "b.toml"), ("modbus", tmp_path / "m.toml")])
    assert set(pm.points) == set(load_pointmap(DEFAULT_MAP).points)
    with pytest.raises(PointMapError, match=r"given as --modbus, its protocol is 'bacnet'"):
        merge_pointmaps([("modbus", tmp_path / "b.toml")])


def test_the_modbus_variant_of_the_default_map_validates():
    pm = parse_pointmap(modbus_doc())
    assert pm.protocols() == ["modbus"] and len(pm.points) == len(load_pointmap(DEFAULT_MAP).points)
