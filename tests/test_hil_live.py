"""The plant adapter against the twin as a device, on loopback: real pymodbus servers and clients, real Zenoh
sessions (multicast off, explicit endpoints), a real rule controller process.

- a lockstep day twin-as-device <-> Modbus <-> adapter <-> Zenoh <-> controller gives the KPIs of the plain
  run within the points' quantisation (``cotwin simulate``'s: test_bridge_live holds the plain Zenoh run equal
  to them to 1e-12);
- faults, each with its outcome: a device that stops answering (timeouts), a reading that stops updating
  (stale), a write the device refuses, a device restart; the controller's loss (the fallback, written to
  the devices or relinquished to the twin's local control), and the command points given back at the end;
- the adapter in secure mode (the plant's certificate, mutual TLS) with a secure controller.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from hil_helpers import DeviceThread, bacnet_doc, modbus_doc
from live_helpers import Watch, end, spawn

from bridge.plant_adapter import AdapterOptions, run_plant
from bridge.pointmap import parse_pointmap
from bridge.session import StopFlag, loopback_endpoint
from bridge.twin_device import DeviceTwin
from bridge.twin_node import TwinOptions

SCENARIO = "kolkata-summer"
pytestmark = pytest.mark.timeout(240)


@pytest.fixture(scope="module")
def controller(tmp_path_factory):
    """One rule controller (on the raw measurement) for the module's runs: each run is a new plant to it."""
    ep = loopback_endpoint()
    log = tmp_path_factory.mktemp("hil") / "controller.log"
    p = spawn("control", "--scenario", SCENARIO, "--controller", "rule", "--source", "measurement", "--listen", ep,
              log=log)
    yield ep
    end(p)


@pytest.fixture(scope="module")
def simulated():
    from bridge.cli import run_simulate

    return run_simulate(SCENARIO, "rule", days=1, seed=0)[1]


def run_loop(doc: dict, controller: str | None, *, on_slot=None, watch: bool = False, adapter: dict | None = None,
             twin: dict | None = None):
    """One lockstep day: the twin as the map's devices (a thread), the adapter (here), the controller (its
    process, or none). Returns (adapter summary, device summary, watch or None)."""
    pm = parse_pointmap(doc, "test-map")
    dev = DeviceTwin(TwinOptions(scenario=SCENARIO, sensor_noise=False, **{"timeout_s": 10.0, **(twin or {})}), pm,
                     on_slot=on_slot)
    th = DeviceThread(dev).start()
    ep = loopback_endpoint()
    w = Watch(ep) if watch else None
    try:
        opts = AdapterOptions(scenario=SCENARIO, clock="lockstep", timeout_s=10.0, linger_s=0.2,
                              wait_for=["controller"] if controller else [], **(adapter or {}))
        s = run_plant(opts, pm, site="kolkata", listen=[loopback_endpoint()],
                      connect=[e for e in (controller, ep if w else None) if e], stop=StopFlag())
        d = th.join()
    finally:
        if w is not None:
            w.close()
    return s, d, w


def _wait_for_controller(endpoint: str, timeout_s: float = 60.0) -> None:
    import zenoh

    from bridge.session import zenoh_config

    with zenoh.open(zenoh_config([], [endpoint])) as session:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if [r for r in session.liveliness().get("cotwin/kolkata/b1/alive/controller", timeout=1.0)
                    if r.ok is not None]:
                return
            time.sleep(0.1)
    raise AssertionError(f"no controller at {endpoint} within {timeout_s} s")


def _excess(a: dict, b: dict, rtol: float = 1e-4, atol: float = 0.01) -> dict:
    """KPIs of ``a`` farther from ``b`` than ``rtol * |b| + atol`` (in each KPI's own unit), with the distance."""
    return {k: abs(a[k] - b[k]) for k in b if abs(a[k] - b[k]) > rtol * abs(b[k]) + atol}


# ---------------------------------------------------------------------------------------------
def test_a_lockstep_day_through_modbus_gives_the_plain_runs_kpis(controller, simulated):
    s, d, w = run_loop(modbus_doc(), controller, watch=True)
    assert s["complete"] and s["slots"] == 48 and s["fallback_slots"] == [] and d["fallback_slots"] == []
    assert d["handshake_timeouts"] == 0 and d["local_control"] == {}
    assert s["device_errors"] == {} and s["write_failures"] == {} and s["stale"] == {} and s["clipped"] == {}
    assert s["published"] == {"measurement": 49, "forecast": 48} and s["counters"]["received"]["command"] == 48
    # quantisation: float32 readings and airflows (~6e-8 relative), the inverter's power command in whole W
    # (<= 0.5 Wh a slot, 0.024 kWh a day at most), the genset's reading in 10 W steps: every KPI within
    # 1e-4 of its value + 0.01 of its unit (measured: cost 4e-3 Rs, 7e-6 relative; export 5e-4 kWh of 1.72;
    # discomfort 5e-7 K h)
    assert _excess(d["kpis"], simulated) == {}
    assert abs(d["kpis"]["tdis_kh"] - simulated["tdis_kh"]) < 1e-5
    assert d["kpis"] != simulated                 # (it did go through the quantisation)
    # the adapter's slot costs (metered import and export at the site's tariff) add up to the twin's own cost
    costs = [m.last_slot.cost_rs for m in w.measurements.values() if m.last_slot is not None]
    assert len(costs) == 48 and sum(costs) == pytest.approx(d["kpis"]["cost_rs"], rel=1e-5)
    for part in ("import_cost_rs", "export_revenue_rs"):  # and so do its parts
        got = sum(getattr(m.last_slot, part) for m in w.measurements.values() if m.last_slot is not None)
        assert got == pytest.approx(d["kpis"][part], rel=1e-4, abs=0.01), part
    # the commands were given back at the end: the inverter and genset to their relinquish value (0)
    assert d["final_commands"]["command.battery_kw"] == 0.0 and d["final_commands"]["command.dg_kw"] == 0.0
    assert s["relinquished"] == 1


def test_a_lockstep_day_through_bacnet_and_modbus_gives_the_plain_runs_kpis(controller, simulated):
    """The shipped default map: zones, airflows and meters on a BACnet/IP BMS (COV on the temperatures),
    the inverter and the genset on Modbus."""
    s, d, _ = run_loop(bacnet_doc("127.0.0.51"), controller)
    assert s["complete"] and s["slots"] == 48 and s["fallback_slots"] == [] and d["handshake_timeouts"] == 0
    assert d["local_control"] == {} and s["device_errors"] == {} and s["write_failures"] == {} and s["stale"] == {}
    # BACnet REALs are float32 (degF and L/s on the BMS): the same bound as the Modbus run
    assert _excess(d["kpis"], simulated) == {}
    assert abs(d["kpis"]["tdis_kh"] - simulated["tdis_kh"]) < 1e-5
    # given back at the end: the BMS's airflow objects relinquished (every priority null), the Modbus
    # devices at their relinquish value
    assert all(d["final_commands"][f"command.flow_kg_s.z{i}"] is None for i in range(1, 8))
    assert d["final_commands"]["command.battery_kw"] == 0.0


def test_a_device_that_stops_answering_is_counted_and_read_again(controller):
    doc = modbus_doc()
    doc["adapter"]["timeout_s"] = 0.2
    inverter = doc["devices"]["inverter"]["address"]

    async def on_slot(k, dev):
        if k == 10:
            dev.servers["modbus"].silent.add(inverter)
        if k == 13:
            dev.servers["modbus"].silent.discard(inverter)

    s, d, w = run_loop(doc, controller, on_slot=on_slot, watch=True)
    assert s["complete"] and s["fallback_slots"] == []          # the controller stays in charge
    assert s["read_errors"] == {"soc": 3, "meter.battery_kw": 3}  # slots 10, 11, 12 (one grouped request each)
    assert s["write_failures"] == {"command.battery_kw": 3}
    assert s["device_errors"] == {"timeout": 9}                  # counted by point: 2 reads + 1 write a slot
    socs = {k: m.soc for k, m in w.measurements.items()}
    assert [k for k, v in socs.items() if v is None] == [10, 11, 12]   # null while it hangs, read again after
    assert w.measurements[12].last_slot.battery_kw is None             # a meter that cannot be read: null
    assert w.measurements[14].last_slot.battery_kw is not None


def test_a_reading_that_stops_updating_is_stale_until_it_moves(controller):
    async def on_slot(k, dev):
        if k == 10:
            dev.frozen.add("zone_temperature_c.z3")
        if k == 20:
            dev.frozen.discard("zone_temperature_c.z3")

    s, d, w = run_loop(modbus_doc(), controller, on_slot=on_slot, watch=True)
    assert s["complete"] and s["device_errors"] == {}
    # the value of slot 9 is read again at 10, 11, 12, 13: unchanged over 4 slots from 13; it moves at 20
    assert s["stale"] == {"zone_temperature_c.z3": 7} and s["stale_now"] == []
    missing = sorted(k for k, m in w.measurements.items() if m.zone_temperature_c[2] is None)
    assert missing == list(range(13, 20))
    assert all(m.zone_temperature_c[1] is not None for m in w.measurements.values())


def test_a_refused_write_is_counted_and_the_device_keeps_its_last_command(controller):
    async def on_slot(k, dev):
        if k == 5:
            dev.servers["modbus"].refuse_writes.add("command.battery_kw")
        if k == 9:
            dev.servers["modbus"].refuse_writes.discard("command.battery_kw")

    s, d, w = run_loop(modbus_doc(), controller, on_slot=on_slot, watch=True)
    assert s["complete"] and s["fallback_slots"] == []
    assert s["write_failures"] == {"command.battery_kw": 4} and s["device_errors"] == {"refused": 4}
    assert "command.battery_kw" in s["last_device_error"] or s["last_device_error"]
    assert d["local_control"] == {}           # the inverter held the command of slot 4 through 5..8


def test_a_device_restart_is_ridden_through(controller):
    doc = modbus_doc()
    inverter = doc["devices"]["inverter"]["address"]

    async def on_slot(k, dev):
        if k == 15:
            await dev.servers["modbus"].stop(inverter)
        if k == 18:
            await dev.servers["modbus"].start(inverter)   # back with its registers cleared

    s, d, w = run_loop(doc, controller, on_slot=on_slot, watch=True)
    assert s["complete"] and s["fallback_slots"] == []
    assert s["read_errors"] == {"soc": 3, "meter.battery_kw": 3}
    # the link the device dropped may first time out, then the connection is refused until it listens again
    assert s["write_failures"] == {"command.battery_kw": 3} and "disconnected" in s["device_errors"]
    assert set(s["device_errors"]) <= {"disconnected", "timeout"} and sum(s["device_errors"].values()) == 9
    assert [k for k, m in w.measurements.items() if m.soc is None] == [15, 16, 17]
    assert d["local_control"] == {}          # the adapter wrote slot 18's command before the twin stepped


def test_without_a_controller_the_fallback_is_the_twins_written_or_relinquished(simulated):
    fast = {"absent_wait_s": 0.01}
    s1, d1, _ = run_loop(modbus_doc(), None, adapter={**fast, "fallback": "thermostat"})
    s2, d2, _ = run_loop(modbus_doc(), None, adapter={**fast, "fallback": "relinquish"})
    for s in (s1, s2):
        assert s["complete"] and s["fallback_slots"] == list(range(48))
    # thermostat: the adapter wrote the fallback's setpoints, the twin ran none of its own
    assert d1["local_control"] == {}
    # relinquish: the adapter gave the points back; the airflows (no relinquish value) ran on the twin's local
    # control every slot, the inverter and genset at their relinquish value 0 (= what the fallback holds)
    assert d2["local_control"] == {f"command.flow_kg_s.z{i}": 48 for i in range(1, 8)}
    assert s2["relinquished"] == 49
    assert _excess(d1["kpis"], d2["kpis"]) == {}
    # and the fallback is the thermostat, not a controller: no discomfort, much dearer than the rule's day
    assert d1["kpis"]["tdis_kh"] < 0.1 * simulated["tdis_kh"]
    assert d1["kpis"]["total_cost_rs"] > 1.5 * simulated["total_cost_rs"]


def test_the_adapter_stops_cleanly_on_its_stop_flag_and_relinquishes(controller):
    doc = modbus_doc()
    pm = parse_pointmap(doc, "test-map")
    dev = DeviceTwin(TwinOptions(scenario=SCENARIO, sensor_noise=False, timeout_s=5.0), pm)
    th = DeviceThread(dev).start()
    stop = StopFlag()
    seen = threading.Event()

    async def on_slot(k, _dev):
        if k == 6:
            seen.set()

    dev.on_slot = on_slot
    threading.Thread(target=lambda: (seen.wait(60), stop.set()), daemon=True).start()
    s = run_plant(AdapterOptions(scenario=SCENARIO, clock="lockstep", wait_for=["controller"], linger_s=0.0), pm,
                  site="kolkata", listen=[loopback_endpoint()], connect=[controller], stop=stop)
    assert not s["complete"] and 5 <= s["slots"] < 48 and s["relinquished"] == 1
    th.stop.set()
    d = th.join()
    assert d["final_commands"]["command.battery_kw"] == 0.0


def test_the_cli_runs_the_twin_as_a_device_and_the_adapter(tmp_path, controller):
    import json

    import tomli_w

    doc = modbus_doc()
    (tmp_path / "map.toml").write_text(tomli_w.dumps(doc))
    twin = spawn("twin", "--scenario", SCENARIO, "--no-sensor-noise", "--serve-modbus", str(tmp_path / "map.toml"),
                 "--summary", str(tmp_path / "twin.json"), log=tmp_path / "twin.log")
    try:
        plant = spawn("plant", "--modbus", str(tmp_path / "map.toml"), "--scenario", SCENARIO, "--clock", "lockstep",
                      "--wait-for", "controller", "--listen", loopback_endpoint(), "--connect", controller,
                      "--summary", str(tmp_path / "plant.json"), log=tmp_path / "plant.log")
        assert plant.wait(120) == 0, (tmp_path / "plant.log").read_text()[-2000:]
        assert twin.wait(60) == 0, (tmp_path / "twin.log").read_text()[-2000:]
    finally:
        end(twin)
    s = json.loads((tmp_path / "plant.json").read_text())
    d = json.loads((tmp_path / "twin.json").read_text())
    assert s["complete"] and s["fallback_slots"] == [] and d["slots"] == 48 and d["handshake_timeouts"] == 0
    assert np.isfinite(d["kpis"]["total_cost_rs"])


def test_the_adapter_refuses_a_map_whose_zones_are_not_the_scenarios():
    doc = modbus_doc()
    doc["building"]["zones"] = ["a", "b", "c", "d", "e", "f", "g"]
    for tree in (doc["points"]["zone_temperature_c"], doc["points"]["zone_humidity_kg_kg"],
                 doc["points"]["meter"]["flow_kg_s"], doc["points"]["command"]["flow_kg_s"]):
        for old, new in zip([f"z{i}" for i in range(1, 8)], "abcdefg", strict=True):
            tree[new] = tree.pop(old)
    pm = parse_pointmap(doc, "letters.toml")
    with pytest.raises(ValueError, match=r"building.zones \['a', .*are not the zones of scenario 'kolkata-summer'"):
        run_plant(AdapterOptions(scenario=SCENARIO), pm, site="kolkata", stop=StopFlag())



def test_the_adapter_runs_in_secure_mode_with_the_plants_certificate(tmp_path):
    """The adapter's Zenoh side is the twin's session code: with --secure it holds the plant's certificate
    (mutual TLS, the site's ACL) and a --secure controller commands every slot."""
    from bridge.security import make_certs

    site = tmp_path / "site"
    make_certs("kolkata", ["b1"], site)
    ep_c, ep_a = loopback_endpoint(protocol="tls"), loopback_endpoint(protocol="tls")
    ctl = spawn("control", "--scenario", SCENARIO, "--controller", "rule", "--source", "measurement",
                "--secure", str(site), "--listen", ep_c, log=tmp_path / "controller.log")
    pm = parse_pointmap(modbus_doc(), "test-map")
    th = DeviceThread(DeviceTwin(TwinOptions(scenario=SCENARIO, sensor_noise=False), pm)).start()
    try:
        with pytest.raises(ValueError, match=r"secure mode: endpoint 'tcp/.*' \(listen\) is not TLS"):
            run_plant(AdapterOptions(scenario=SCENARIO, clock="lockstep"), pm, site="kolkata",
                      listen=[loopback_endpoint()], secure=str(site), stop=StopFlag())
        s = run_plant(AdapterOptions(scenario=SCENARIO, clock="lockstep", wait_for=["controller"], linger_s=0.2), pm,
                      site="kolkata", listen=[ep_a], connect=[ep_c], secure=str(site), stop=StopFlag())
    finally:
        end(ctl)
    d = th.join()
    assert s["complete"] and s["fallback_slots"] == [] and s["counters"]["received"]["command"] == 48
    assert d["handshake_timeouts"] == 0 and s["counters"]["rejected"] == {}


def test_the_realtime_clock_paces_the_slots_and_averages_the_meters_over_polls(controller):
    """A building runs in real time: slot k starts k * slot_s / speed after the start, the meters are the
    means of the polls within the slot. Here the twin as a device runs its own realtime clock (no handshake),
    both at 1800 simulated s per 0.25 s of wall time."""
    speed = 1800 / 0.25
    pm = parse_pointmap(modbus_doc(), "test-map")
    _wait_for_controller(controller)       # the twin's clock starts at once: the controller must be up
    ep = loopback_endpoint()
    w = Watch(ep)
    th = DeviceThread(DeviceTwin(TwinOptions(scenario=SCENARIO, sensor_noise=False, clock="realtime", speed=speed),
                                 pm)).start()
    try:
        s = run_plant(AdapterOptions(scenario=SCENARIO, clock="realtime", speed=speed, poll_s=300.0, linger_s=0.2,
                                     timeout_s=0.2), pm, site="kolkata", listen=[loopback_endpoint()],
                      connect=[controller, ep], stop=StopFlag())
        d = th.join()
    finally:
        w.close()
    assert s["complete"] and s["published"]["measurement"] == 49
    assert 48 * 0.25 * 0.9 < s["elapsed_s"] < 48 * 0.25 * 1.5 + 2
    # the rule controller answers within the slot (a few slots may miss it on a loaded machine: 0.25 s slots)
    assert len(s["fallback_slots"]) <= 12
    assert d["slots"] == 48
    # a meter is the mean of the slot's polls: with the twin's slots out of phase with the adapter's, the
    # HVAC meter takes values between two of the twin's slot means at some slot
    hvac = [m.last_slot.hvac_kw for k, m in sorted(w.measurements.items()) if m.last_slot is not None]
    assert len(hvac) == 48 and sum(h is not None for h in hvac) >= 40   # a slot whose polls all failed: null
    assert len({round(h, 6) for h in hvac if h is not None}) > 5


def test_the_adapter_refuses_a_map_whose_units_are_not_the_bms_objects():
    """A BMS that reads zone 3 in degC where the map says degF: refused before any slot, naming the point and
    both units (the twin as the BMS announces each object's engineering units from its own map)."""
    doc = bacnet_doc("127.0.0.52")
    served = parse_pointmap(doc, "served")
    doc["points"]["zone_temperature_c"]["z3"]["units"] = "degC"
    wrong = parse_pointmap(doc, "site.toml")
    th = DeviceThread(DeviceTwin(TwinOptions(scenario=SCENARIO, sensor_noise=False, start_timeout_s=5.0), served)
                      ).start()
    try:
        with pytest.raises(ValueError, match=r"site.toml: units differ from the devices': zone_temperature_c\.z3 is "
                                             r"in degrees-fahrenheit on the device, the map says degC"):
            run_plant(AdapterOptions(scenario=SCENARIO, clock="lockstep"), wrong, site="kolkata",
                      listen=[loopback_endpoint()], stop=StopFlag())
    finally:
        th.stop.set()
        th.thread.join(30)
