"""The monitor a building engineer watches: the layout of a fresh recording read back with Rerun's own
reader (no panel empty), the site clock, the event log, humidity, the live stream (a Rerun client
receives a run), ``cotwin record`` joining a run with no endpoints, and ``cotwin inspect``
on whole, empty, truncated and incomplete recordings. The event log of a killed controller is asserted in
tests/test_faults.py (the controller fault test records its run).

Real processes over Zenoh on loopback, real .rrd files, Rerun's own reader and its own command-line client.
"""

from __future__ import annotations

import datetime as dt
import json
import math
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import rerun as rr
import rerun.blueprint as rrb
import rerun.chunk as rc
from live_helpers import entity_columns, texts

from bridge import blueprint as bp
from bridge.events import COMFORT_MARGIN_K, BuildingEvents
from bridge.inspect_rrd import empty_views, inspect_recording, query_matches, read_recording
from bridge.launcher import RunOptions, run
from bridge.messages import Diagnostics, LastSlot, Measurement, decode, encode, header_for
from bridge.recorder import Recorder, resolve_port
from bridge.session import loopback_endpoint

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "recordings" / "sample-noisy-summer-rule-kalman.rrd"
NOISY = str(ROOT / "examples" / "noisy-summer.toml")
pytestmark = pytest.mark.timeout(420)  # generous: a loaded machine; a hang still fails


def cotwin(*args, timeout=120.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "bridge.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def spawn(*args, log: Path, **kw) -> subprocess.Popen:
    f = open(log, "w")  # noqa: SIM115 - closed when the process is reaped by the OS
    return subprocess.Popen([sys.executable, "-m", "bridge.cli", "-v", *args], stdout=f, stderr=f, cwd=ROOT, **kw)


def end(p: subprocess.Popen, sig=signal.SIGTERM, timeout: float = 30.0) -> int | None:
    if p.poll() is None:
        p.send_signal(sig)
        try:
            p.wait(timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)
    return p.returncode


# ---------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def fresh(tmp_path_factory):
    """A fresh recording of a real run: two buildings, the MPC, the Kalman filter, noisy sensors (dropouts
    and a stuck zone-6 sensor), so that every kind of panel, the site overview and the events are in it."""
    out = tmp_path_factory.mktemp("fresh")
    result = run(RunOptions(scenario=NOISY, controller="mpc", estimator="kalman", buildings=2,
                            record=str(out / "fresh.rrd"), log_dir=str(out / "logs"), days=1, seed=0))
    assert result["complete"], result
    return Path(result["recording"])


@pytest.fixture(scope="module")
def fresh_rec(fresh):
    """The fresh recording read back once (Rerun's own reader), for the tests that look at it whole."""
    return read_recording(fresh)


@pytest.mark.slow
def test_no_panel_of_a_fresh_recording_is_empty(fresh_rec):
    rec = fresh_rec
    views = rec.layout
    assert len(views) > 100, len(views)  # two buildings' overview, estimator and controller tabs, the site
    assert empty_views(rec) == []
    names = {v.name for v in views}
    for z in ("z1", "z4", "z7"):
        assert f"{z} [C]" in names and f"{z} disturbance [kW]" in names and f"{z} airflow [kg/s]" in names
    for n in ("outdoor [C]", "grid [kW]  + import, - export", "battery SOC [%]", "price [Rs/kWh]", "events",
              "zones in their band", "plan: temperature [C] vs hours ahead", "plan: power [kW] vs hours ahead",
              "cost so far [Rs]", "discomfort so far [K h]", "forecast price [Rs/kWh] vs hours ahead",
              "outdoor humidity [g/kg]", "zone humidity [g/kg]", "zone relative humidity [%]"):
        assert n in names, n
    for v in views:
        assert v.view_class in bp.VIEW_KINDS, v
        for rule in v.query:  # Rerun knows a trailing /** and nothing else with a star
            assert "*" not in rule.replace("/**", ""), (v.name, rule)
    # the zone panels are the building's own: z3 of b2 shows b2's readings, not b1's
    z3 = [v for v in views if v.name == "z3 [C]"]
    assert len(z3) == 2
    for v, b in zip(sorted(z3, key=lambda v: v.query), ("b1", "b2"), strict=True):
        assert query_matches(v.query, v.origin, f"cotwin/kolkata/{b}/measurement/zone_temperature_c/z3")
        assert not query_matches(v.query, v.origin, f"cotwin/kolkata/{b}/measurement/zone_temperature_c/z2")


@pytest.mark.slow
def test_the_time_axis_is_the_site_clock_and_plays_a_slot_a_second(fresh_rec):
    rec = fresh_rec
    assert rec.time_range == (dt.datetime(2024, 5, 20, 0, 0), dt.datetime(2024, 5, 21, 0, 0))
    assert rec.time_panel["timeline"] == "sim_time"
    assert rec.time_panel["playback_speed"] == 1800.0  # 30 simulated minutes a second: a day in 48 s
    assert "slot" in rec.timelines


def _luminance(rgba: int) -> float:
    r, g, b = ((rgba >> s) & 0xFF for s in (24, 16, 8))
    return (0.2126 * r + 0.7152 * g + 0.0722 * b) / 255.0


@pytest.mark.slow
def test_styles_steps_bands_and_colours_that_read_on_both_themes(fresh, fresh_rec):
    key = "/cotwin/kolkata/b1"
    step = rr.components.InterpolationMode.StepAfter.value
    comfort = entity_columns(fresh, f"{key}/measurement/comfort_c", static=True)
    assert comfort["Measurements:interpolation_mode"] == [[step]]  # the band changes in steps, not ramps
    assert comfort["Measurements:units"] == [["C", "C"]]
    power = entity_columns(fresh, f"{key}/measurement/power_kw/grid", static=True)
    assert power["Measurements:interpolation_mode"] == [[step]] and power["Measurements:units"] == [["kW"]]
    # the estimate's band is +-2 sigma: its variance is 4 times the estimate's own, slot by slot
    raw = [json.loads(t) for _, _, t in fresh_rec.raw[f"{key[1:]}/estimate"]]
    cov = {m["slot"]: m["covariance"][2][2] for m in raw}
    est = entity_columns(fresh, f"{key}/estimate/zone_temperature_c/z3", static=False)
    for slot, var in zip(est["slot"], est["Measurements:variances"], strict=True):
        assert var[0] == pytest.approx(4.0 * cov[slot], rel=1e-9)
    # every colour the recording draws with is a mid-tone: neither black on the dark theme nor white on the light
    reader = rc.RrdReader(fresh)
    seen = 0
    for chunk in reader.stream(store=reader.recordings()[0]):
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if name.endswith(":colors") or name.endswith(":color"):
                for row in batch.column(name).to_pylist():
                    for c in row if isinstance(row, list) else [row]:
                        assert 0.2 <= _luminance(c) <= 0.75, (chunk.entity_path, name, hex(c))
                        seen += 1
    assert seen > 100


@pytest.mark.slow
def test_the_noisy_run_tells_its_events(fresh, fresh_rec):
    key = "cotwin/kolkata/b1"
    sensor = texts(fresh, f"/{key}/events/sensor")
    stuck = [(t, lv) for t, lv, tx in sensor if "z6" in tx and "stuck" in tx]
    assert stuck and stuck[0][1] == "WARN", sensor
    assert stuck[0][0] >= dt.datetime(2024, 5, 20, 15, 0)  # the scenario freezes zone 6's sensor at slot 30
    comfort = texts(fresh, f"/{key}/events/comfort")
    assert any(lv == "WARN" and "too warm" in tx for _, lv, tx in comfort), comfort
    run_events = [tx for _, _, tx in texts(fresh, f"/{key}/events/run")]
    assert any("first measurement" in tx for tx in run_events) and any("closing" in tx for tx in run_events)
    lanes = fresh_rec.kinds
    for z in ("z1", "z7"):
        assert "state" in lanes[f"{key}/status/zone/{z}"]
    assert "state" in lanes[f"{key}/status/mode"] and "state" in lanes[f"{key}/status/solver"]


# ---------------------------------------------------------------------------------------------
def test_query_matching_follows_rerun_rules():
    q = ["+ /a/**", "- /a/b", "- /a/c/**", "+ /a/c/d"]
    assert query_matches(q, "/", "a") and query_matches(q, "/", "a/x/y")
    assert not query_matches(q, "/", "a/b") and query_matches(q, "/", "a/b/e")  # - /a/b is not recursive
    assert not query_matches(q, "/", "a/c") and not query_matches(q, "/", "a/c/e") and query_matches(q, "/", "a/c/d")
    assert not query_matches(["/a/*"], "/", "a/b")            # a star that is not /** is a literal character
    assert query_matches(["$origin/**"], "/x/y", "x/y/z") and not query_matches(["$origin/**"], "/x/y", "x/z")
    assert not query_matches([], "/", "a")                     # no rule: nothing
    assert not query_matches(["+ /a/b/**"], "/", "a/bc") and query_matches(["+ /a/b/**"], "/", "a/b")  # whole parts
    # the most specific rule wins, wherever it stands; of equals, the last
    assert not query_matches(["- /a/b", "+ /a/**"], "/", "a/b") and query_matches(["- /a/b", "+ /a/**"], "/", "a/c")
    assert query_matches(["- /a/**", "+ /a/**"], "/", "a/b") and not query_matches(["+ /a/**", "- /a/**"], "/", "a/b")
    assert not query_matches(["- /a/b/**", "+ /a/**"], "/", "a/b/c")


def test_a_panel_whose_query_matches_nothing_is_found(tmp_path):
    """The empty-panel check itself, on a real file: the old blueprint's ``.../controller/*`` query."""
    path = tmp_path / "wild.rrd"
    rec = rr.RecordingStream("cotwin", recording_id="wild")
    rec.set_sinks(rr.FileSink(str(path)))
    rec.set_time("sim_time", timestamp=dt.datetime(2024, 5, 20, tzinfo=dt.UTC))
    rec.log("cotwin/s/b1/diagnostics/controller/act_ms", rr.Scalars([1.0]))
    rec.log("cotwin/s/b1/events/run", rr.TextLog("started", level="INFO"))
    d = "/cotwin/s/b1/diagnostics/controller"
    rec.send_blueprint(rrb.Blueprint(rrb.Horizontal(
        rrb.TimeSeriesView(name="wild", origin=d, contents=[f"+ {d}/*"]),
        rrb.TimeSeriesView(name="subtree", origin=d, contents=[f"+ {d}/**"]),
        rrb.TimeSeriesView(name="text only", origin="/", contents=["+ /cotwin/s/b1/events/**"]),
        rrb.TextLogView(name="events", origin="/", contents=["+ /cotwin/s/b1/events/**"]))))
    rec.flush()
    rec.disconnect()
    empty = {v.name for v in empty_views(read_recording(path))}
    assert empty == {"wild", "text only"}  # a time series of text entities draws nothing either


# ---------------------------------------------------------------------------------------------
def _measurement(slot: int, temps, *, fallback=False, lo=21.0, hi=25.0, final=False, **humidity) -> Measurement:
    hdr = header_for("kolkata", "b1", dt.date(2024, 5, 20), slot, slot, 1800, dt.date(2024, 5, 20))
    return Measurement(**hdr, **humidity, zone_temperature_c=list(temps), outdoor_temperature_c=33.0, soc=0.5,
                       dg_power_kw=0.0,
                       price_rs_per_kwh=5.0, sell_price_rs_per_kwh=1.5, grid_available=True, comfort_lower_c=lo,
                       comfort_upper_c=hi, occupied=True, fallback=fallback, final=final,
                       last_slot=LastSlot(flow_kg_s=[0.1] * len(temps), fallback=fallback, cost_rs=2.0,
                                          grid_import_kw=4.0, grid_export_kw=0.0) if slot else None)


def _texts(items, topic=None):
    return [(e.level, e.text) for e in items if hasattr(e, "topic") and (topic is None or e.topic == topic)]


def test_comfort_events_have_a_margin_and_a_way_back():
    ev = BuildingEvents("b1", ["z1", "z2"])
    assert _texts(ev.measurement(_measurement(0, [24.0, 24.0])), "comfort") == []
    assert _texts(ev.measurement(_measurement(1, [25.0 + COMFORT_MARGIN_K - 0.1, 24.0])), "comfort") == []  # noise
    warm = _texts(ev.measurement(_measurement(2, [25.8, None])), "comfort")
    assert warm == [("WARN", "b1: too warm: z1 25.8 C (band 21.0-25.0 C)")]
    assert _texts(ev.measurement(_measurement(3, [25.2, 24.0])), "comfort") == []   # still out, no repeat
    assert _texts(ev.measurement(_measurement(4, [24.9, 20.0])), "comfort") == [
        ("WARN", "b1: too cold: z2 20.0 C (band 21.0-25.0 C)"), ("INFO", "b1: back in band: z1 (band 21.0-25.0 C)")]
    states = {s.lane: s.value for s in ev.measurement(_measurement(5, [23.0, 23.0])) if hasattr(s, "lane")}
    assert states == {"zone/z2": "in band", "zones": "all in band"}


def test_fallback_solver_and_rejection_events():
    ev = BuildingEvents("b1", ["z1"])
    ev.measurement(_measurement(0, [24.0]))
    on = ev.measurement(_measurement(3, [24.0], fallback=True))
    assert [lv for lv, _ in _texts(on, "fallback")] == ["WARN"]
    assert "fallback on from 01:00" in _texts(on, "fallback")[0][1]  # said by the measurement of 01:30
    assert _texts(ev.measurement(_measurement(4, [24.0], fallback=True)), "fallback") == []
    assert [lv for lv, _ in _texts(ev.measurement(_measurement(5, [24.0])), "fallback")] == ["INFO"]
    first = BuildingEvents("b1", ["z1"])  # the very first slot without a command is said too
    first.measurement(_measurement(0, [24.0]))
    assert [t for _, t in _texts(first.measurement(_measurement(1, [24.0], fallback=True)), "fallback")] == [
        "b1: fallback on from 00:00: no valid command in time, the twin's thermostat runs"]
    ok = {"status": "ok", "controller": "mpc", "diagnostics": {"status": "solved"},
          "counters": {"rejected": {}, "last_error": {}}, "dropped": 0}
    assert _texts(ev.diagnostics("controller", ok)) == []
    failed = dict(ok, diagnostics={"status": "Infeasible_Problem_Detected", "fallback": "rule"}, dropped=2,
                  counters={"rejected": {"estimate": 3}, "last_error": {"estimate": "soc must be in [0, 1]"}})
    out = _texts(ev.diagnostics("controller", failed))
    assert ("ERROR", "b1: mpc solve failed (Infeasible_Problem_Detected): fell back to rule") in out
    assert ("WARN", "b1: controller rejected 3 message(s) on estimate (3 so far): soc must be in [0, 1]") in out
    assert ("WARN", "b1: controller dropped 2 message(s) (2 so far): its inbox was full") in out
    assert _texts(ev.diagnostics("controller", ok)) == [("INFO", "b1: the controller solves again (solved)")]
    thinned = [ev.rejected_by_recorder("command", "bad") for _ in range(40)]
    assert sum(len(t) for t in thinned) == 5 + 3  # 1..5, then 8, 16 and 32: thinned, and counted
    assert "(32 so far)" in thinned[31][0].text and thinned[39] == []


def test_the_recorder_survives_a_message_it_cannot_draw(tmp_path, monkeypatch):
    """Before a building's config is in, a payload may validate with another number of zones; and whatever
    drawing a valid message raises, the recorder counts it as rejected and goes on."""
    recorder = Recorder(tmp_path / "odd.rrd")
    for slot, temps in ((0, [24.0] * 7), (1, [24.0] * 3), (2, [24.0] * 7)):
        m = _measurement(slot, temps)
        recorder.message("cotwin/kolkata/b1/measurement", encode(m), decode(encode(m)))
    recorder.close()
    info = inspect_recording(tmp_path / "odd.rrd")
    assert info["messages"]["cotwin/kolkata/b1/measurement"] == 2  # the odd one is recorded, and set apart
    assert info["recorded_unfit"]["cotwin/kolkata/b1/measurement"] == 1

    recorder = Recorder(tmp_path / "raises.rrd")
    original = Recorder._measurement

    def broken(self, b, m):
        if m.slot == 1:
            raise KeyError("a drawing bug")
        original(self, b, m)

    monkeypatch.setattr(Recorder, "_measurement", broken)
    done = [recorder.message("cotwin/kolkata/b1/measurement", encode(m), m)
            for m in (_measurement(k, [24.0] * 7) for k in range(3))]
    recorder.close()
    assert done == [True, False, True] and recorder.rejected == {"cotwin/kolkata/b1/measurement": 1}
    rejected = texts(tmp_path / "raises.rrd", "/cotwin/kolkata/b1/measurement/rejected")
    assert [tx for _, _, tx in rejected] == ["could not record it: KeyError: 'a drawing bug'"]


def test_new_diagnostics_get_panels_without_code_changes(tmp_path):
    """The calibration's shadow-mode figures (``residual_c`` per zone, ``drift_score``) under the estimator's
    diagnostics or on a role of their own, and a controller's per-zone figure, appear as panels as soon as
    they are published."""
    zones = [f"z{i + 1}" for i in range(7)]
    recorder = Recorder(tmp_path / "hooks.rrd")
    m = _measurement(0, [24.0] * 7)
    recorder.message("cotwin/kolkata/b1/measurement", encode(m), m)
    hdr = m.header()
    for role, data in (("estimator", {"estimator_diagnostics": {"residual_c": [0.1 * i for i in range(7)]},
                                      "drift_score": 0.3}),
                       ("controller", {"status": "ok", "diagnostics": {"slack_kw": [0.0] * 7, "status": "solved"}}),
                       ("calibration", {"shadow_residual_c": [0.2] * 7, "drift_score": 0.5, "mode": "shadow"})):
        d = Diagnostics(**hdr, role=role, data=data)
        recorder.message(f"cotwin/kolkata/b1/diagnostics/{role}", encode(d), d)
    recorder.close()
    rec = read_recording(tmp_path / "hooks.rrd")
    names = {v.name for v in rec.layout}
    assert {f"{z} residual [C]" for z in zones} <= names and "drift score [-]" in names
    assert {f"{z} slack [kW]" for z in zones} <= names
    calibration = [v for v in rec.layout if v.name in {f"{z} shadow residual [C]" for z in zones}]
    assert len(calibration) == 7 and all("/diagnostics/calibration/" in " ".join(v.query) for v in calibration)
    assert sum(v.name == "drift score [-]" for v in rec.layout) == 2  # the estimator's and the calibration's
    tabs = bp.building_tabs(recorder.buildings["cotwin/kolkata/b1"].logged)
    assert [str(t.name) for t in tabs.contents] == ["overview", "estimator", "controller", "calibration"]
    assert empty_views(rec) == []
    residual = entity_columns(tmp_path / "hooks.rrd", "/cotwin/kolkata/b1/diagnostics/estimator/residual_c/z4",
                              static=False)
    assert residual["Measurements:values"] == [[0.3]]


def test_an_event_without_a_message_is_stamped_at_the_buildings_latest_time(tmp_path):
    """A controller gone after the closing measurement is said at the run's end, even when a diagnostics
    message of the slot before arrives last."""
    recorder = Recorder(tmp_path / "late.rrd")
    for m in (_measurement(47, [24.0]), _measurement(48, [24.0], final=True)):
        recorder.message("cotwin/kolkata/b1/measurement", encode(m), m)
    late = Diagnostics(**_measurement(47, [24.0]).header(), role="controller", data={"status": "ok"})
    recorder.message("cotwin/kolkata/b1/diagnostics/controller", encode(late), late)
    recorder.liveliness("cotwin/kolkata/b1/alive/controller", True)
    recorder.liveliness("cotwin/kolkata/b1/alive/controller", False)
    recorder.close()
    gone = [(t, tx) for t, _, tx in texts(tmp_path / "late.rrd", "/cotwin/kolkata/b1/events/liveliness")
            if "gone" in tx]
    assert [t for t, _ in gone] == [dt.datetime(2024, 5, 21, 0, 0)], gone


def test_units_come_from_the_names_suffix():
    cases = {"solve_ms": "ms", "residual_c": "C", "fuel_pred_l": "L", "zone_humidity_g_kg": "g/kg",
             "outdoor_humidity_kg_kg": "kg/kg", "flow_kg_s": "kg/s", "grid_import_kwh": "kWh", "dg_pred_kw": "kW",
             "soc_pct": "%", "worst_zone_k": "K", "drift_score": "-", "iterations": "-"}
    assert {n: bp.unit_of(n) for n in cases} == cases


def test_humidity_is_drawn_where_the_plant_sends_it(tmp_path):
    """Zone and outdoor humidity readings in g/kg, each zone's relative humidity from its two readings (none
    where the temperature reading is missing), in a humidity row of the overview; no row without them."""
    recorder = Recorder(tmp_path / "humid.rrd")
    for slot, temps in ((0, [26.0, 24.0]), (1, [None, 24.0])):
        m = _measurement(slot, temps, zone_humidity_kg_kg=[0.0120, 0.0095], outdoor_humidity_kg_kg=0.0210)
        recorder.message("cotwin/kolkata/b1/measurement", encode(m), decode(encode(m)))
    recorder.close()
    b = "/cotwin/kolkata/b1/measurement"

    def values(entity):
        return [v[0] for v in entity_columns(tmp_path / "humid.rrd", entity, static=False)["Measurements:values"]]

    assert values(f"{b}/zone_humidity_g_kg/z1") == [12.0, 12.0] and values(f"{b}/zone_humidity_g_kg/z2") == [9.5, 9.5]
    assert [v[0] for v in entity_columns(tmp_path / "humid.rrd", f"{b}/outdoor_humidity_g_kg",
                                         static=False)["Scalars:scalars"]] == [21.0, 21.0]
    # by hand: p_w = 101325 W / (0.622 + W) = 1917.8 Pa; p_ws(26 C) = 3363 Pa (ASHRAE's table): 57.0 %
    assert values(f"{b}/zone_relative_humidity_pct/z1") == [pytest.approx(57.0, abs=0.15)]  # slot 1: no reading
    assert len(values(f"{b}/zone_relative_humidity_pct/z2")) == 2
    rec = read_recording(tmp_path / "humid.rrd")
    names = {v.name for v in rec.layout}
    assert {"outdoor humidity [g/kg]", "zone humidity [g/kg]", "zone relative humidity [%]"} <= names
    assert empty_views(rec) == []

    recorder = Recorder(tmp_path / "dry.rrd")
    for slot in range(2):
        m = _measurement(slot, [24.0, 24.0])
        recorder.message("cotwin/kolkata/b1/measurement", encode(m), m)
    recorder.close()
    assert not any("humidity" in v.name for v in read_recording(tmp_path / "dry.rrd").layout)


# ---------------------------------------------------------------------------------------------
def _port_holder() -> tuple[socket.socket, int]:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    return s, s.getsockname()[1]


def test_a_taken_port_fails_loudly_or_is_replaced_and_said(tmp_path):
    held, port = _port_holder()
    try:
        out = cotwin("record", "--serve", "--grpc-port", str(port), "--out", str(tmp_path / "x.rrd"),
                     "--connect", loopback_endpoint(), timeout=60)
        assert out.returncode == 2, (out.stdout, out.stderr)
        assert f"port {port} on 127.0.0.1 is in use" in out.stderr and "Traceback" not in out.stderr
        chosen, note = resolve_port("127.0.0.1", None, port, "live viewer stream")  # the default taken: another
        assert chosen != port and f"port {port} is in use" in note
        with pytest.raises(ValueError, match=f"port {port} on 127.0.0.1 is in use"):
            resolve_port("127.0.0.1", port, 9876, "live viewer stream")
    finally:
        held.close()


@pytest.mark.slow
def test_run_serve_streams_to_a_rerun_client_and_ends_cleanly_on_ctrl_c(tmp_path):
    """``cotwin run --serve``: the URLs are printed, Rerun's own client (``rerun URL --save``) receives the
    run as it goes, the web viewer answers, the stream stays up after the run until Ctrl-C, exit 0."""
    run_p = subprocess.Popen(
        [sys.executable, "-m", "bridge.cli", "run", "--serve", "--controller", "rule", "--estimator", "none",
         "--no-sensor-noise", "--local-endpoint", "none", "--record", str(tmp_path / "served.rrd"),
         "--log-dir", str(tmp_path / "logs")], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(run_p.stderr.readline, "")), daemon=True)
    reader.start()
    client = None
    try:
        deadline = time.monotonic() + 120  # start-up: a minute or more on a loaded machine
        while time.monotonic() < deadline and not any("live view: rerun " in ln for ln in lines):
            time.sleep(0.05)
        url = re.search(r"live view: rerun (rerun\+http://\S+)", "".join(lines))
        web = re.search(r"or: (http://\S+) \(web viewer\)", "".join(lines))
        assert url and web, lines
        client_port = _port_holder()
        client_port[0].close()
        client = subprocess.Popen([sys.executable, "-m", "rerun", url.group(1), "--save", str(tmp_path / "client.rrd"),
                                   "--port", str(client_port[1])], stdout=subprocess.DEVNULL,
                                  stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 180  # the processes' start-up and 48 lockstep slots
        while time.monotonic() < deadline and not any("the run is over" in ln for ln in lines):
            assert run_p.poll() is None, "".join(lines)
            time.sleep(0.1)
        assert any("the run is over" in ln for ln in lines), lines
        import urllib.request

        with urllib.request.urlopen(web.group(1), timeout=10) as page:
            assert page.status == 200 and b"<html" in page.read(4000).lower()
        run_p.send_signal(signal.SIGINT)  # Ctrl-C while the stream lingers
        stdout, _ = run_p.communicate(timeout=90)
        reader.join(5)
        assert run_p.returncode == 0, "".join(lines)
        assert "Traceback" not in "".join(lines)
        assert "cotwin run: scenario kolkata-summer, controller rule" in stdout  # the table came at the run's end
        client.wait(30)  # the stream ended: Rerun's client saves and exits by itself
    finally:
        for p in (run_p, client):
            if p is not None and p.poll() is None:
                p.kill()
    info = inspect_recording(tmp_path / "client.rrd")
    assert info["messages"]["cotwin/kolkata/b1/measurement"] == 49 and info["status"] == "complete"
    assert info["layout"]["views"] > 30 and info["layout"]["empty"] == []


@pytest.mark.slow
def test_record_joins_a_run_started_without_endpoints(tmp_path):
    """``cotwin record`` with no --listen/--connect joins ``cotwin run`` through tcp/127.0.0.1:7447."""
    deadline = time.monotonic() + 90  # another run of the suite may hold the port for a while
    while time.monotonic() < deadline:
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", 7447))
                break
            except OSError:
                time.sleep(0.5)
    site = f"join{int(time.time() * 1000) % 100000}"
    recorder = spawn("record", "--site", site, "--out", str(tmp_path / "joined.rrd"), log=tmp_path / "recorder.log")
    try:
        time.sleep(1.0)
        out = cotwin("run", "--site", site, "--controller", "rule", "--estimator", "none", "--no-sensor-noise",
                     "--clock", "realtime", "--speed", "14400", "--no-record", "--json", timeout=300)
        assert out.returncode == 0, out.stderr[-2000:]
        assert json.loads(out.stdout)["local_endpoint"] == "tcp/127.0.0.1:7447"
        time.sleep(1.0)
        assert end(recorder, signal.SIGINT, 60) == 0
    finally:
        end(recorder)
    log = (tmp_path / "recorder.log").read_text()
    assert "Traceback" not in log
    info = inspect_recording(tmp_path / "joined.rrd")
    n = info["messages"].get(f"cotwin/{site}/b1/measurement", 0)
    assert n >= 45, (n, info["messages"])  # all, or all but the first slots while the links came up


# ---------------------------------------------------------------------------------------------
def inspect_cli(capsys, *args: str) -> subprocess.CompletedProcess:
    """``cotwin inspect ARGS`` in this process (the command line's own entry point; a child process would
    spend seconds importing): its exit code, stdout and stderr."""
    from bridge.cli import main

    capsys.readouterr()
    rc = main(["inspect", *args])
    out = capsys.readouterr()
    return subprocess.CompletedProcess(["cotwin", "inspect", *args], rc, out.out, out.err)


def test_inspect_names_the_run_lists_entities_and_explains_the_meter_noise(capsys):
    out = inspect_cli(capsys, str(SAMPLE), "--json")
    assert out.returncode == 0, out.stderr
    info = json.loads(out.stdout)
    assert info["run"] == {"scenario": ["noisy-summer"], "controller": ["rule"], "estimator": ["kalman"],
                           "dates": ["2024-05-20"]}
    assert info["status"] == "complete" and info["layout"]["empty"] == []
    key = "cotwin/kolkata/b1"
    assert info["entities"][f"{key}/measurement/zone_temperature_c/z4"] == 49
    gaps = {g["kpi"]: g for g in info["buildings"][key]["measured_vs_true"]}
    dg = gaps["dg_energy_kwh"]
    assert dg["true"] == 0.0 and dg["measured"] > 1.0
    # a stopped set: 48 slots of 0.5 h, its meter reading max(0, 0.2 kW x N(0,1)), of mean 0.2/sqrt(2 pi) kW
    assert dg["expected_gap"] == pytest.approx(48 * 0.5 * 0.2 / math.sqrt(2 * math.pi), rel=1e-9)
    assert dg["verdict"] == "explained by meter noise"
    table = inspect_cli(capsys, str(SAMPLE)).stdout
    assert "run: scenario noisy-summer, controller rule, estimator kalman, date(s) 2024-05-20" in table
    assert re.search(r"measurement/zone_temperature_c/\{z1\.\.z7\}\s+49 rows each", table), table
    assert re.search(r"dg_energy_kwh .*explained by meter noise", table)


def test_inspect_fails_on_an_empty_truncated_or_incomplete_recording(tmp_path, capsys):
    empty = tmp_path / "empty.rrd"  # a valid recording with no cotwin message in it
    rec = rr.RecordingStream("cotwin", recording_id="empty")
    rec.set_sinks(rr.FileSink(str(empty)))
    rec.log("something/else", rr.TextLog("hello"))
    rec.flush()
    rec.disconnect()
    out = inspect_cli(capsys, str(empty))
    assert out.returncode == 1 and "empty: no cotwin messages" in out.stderr, (out.stdout, out.stderr)

    whole = inspect_recording(SAMPLE)
    data = SAMPLE.read_bytes()
    cut = tmp_path / "cut.rrd"  # a recorder that did not close: the file ends inside a message
    for frac in np.arange(0.30, 0.95, 0.01):  # the first cut that Rerun's reader refuses as it is
        cut.write_bytes(data[: int(len(data) * frac)])
        try:
            rc.RrdReader(cut).recordings()
        except Exception:  # noqa: BLE001 - Rerun's own error for a message cut short
            break
    else:
        pytest.fail("no cut of the sample ends inside a message")
    out = inspect_cli(capsys, str(cut), "--json")
    assert out.returncode == 1 and "truncated" in out.stderr, out.stderr
    info = json.loads(out.stdout)
    assert info["status"] == "truncated" and 0 < sum(info["entities"].values()) < sum(whole["entities"].values())

    killed = tmp_path / "killed.rrd"  # a recorder killed between two messages: whole messages, no footer
    first = next(t for _, _, t in sorted(read_recording(SAMPLE).raw["cotwin/kolkata/b1/measurement"]))
    subprocess.run([sys.executable, "-c", f"""
import os, rerun as rr
rec = rr.RecordingStream("cotwin", recording_id="killed")
rec.set_sinks(rr.FileSink({str(killed)!r}))
rec.log("cotwin/kolkata/b1/measurement/raw", rr.TextDocument({first!r}))
rec.flush()
os._exit(9)
"""], check=False, timeout=60)
    out = inspect_cli(capsys, str(killed))
    assert out.returncode == 1 and "truncated" in out.stderr and "no footer" in out.stderr, out.stderr

    zero = tmp_path / "zero.rrd"
    zero.write_bytes(b"")
    out = inspect_cli(capsys, str(zero))
    assert out.returncode == 2 and "the file is empty" in out.stderr

    partial = tmp_path / "partial.rrd"  # the first ten slots of the sample, recorded again: no closing measurement
    sample = read_recording(SAMPLE)
    recorder = Recorder(partial)
    rows = sorted((slot, key, text) for key in sample.raw for slot, _, text in sample.raw[key]
                  if "diagnostics" not in key)
    for slot, key, text in rows:
        if slot < 10:
            recorder.message(key, text.encode(), decode(text, legacy=True))
    recorder.close()
    out = inspect_cli(capsys, str(partial))
    assert out.returncode == 1 and "incomplete" in out.stderr, out.stderr
    assert "no closing measurement: the run stops at slot 9" in out.stderr


def test_the_screenshot_tool_is_importable_and_not_run_in_ci():
    """tools/screenshot.py needs a Vulkan driver; here only its pieces that need none."""
    sys.path.insert(0, str(ROOT / "tools"))
    try:
        import screenshot
    finally:
        sys.path.remove(str(ROOT / "tools"))
    assert screenshot._cursor("14:30", dt.datetime(2024, 5, 20, 0, 0)) == dt.datetime(2024, 5, 20, 14, 30)
    assert screenshot._ns(dt.datetime(2024, 5, 20)) == 1716163200 * 10**9  # 2024-05-20T00:00Z, by hand
    assert bp.nice_ticks(19.2, 30.4, 5) == [15.0, 20.0, 25.0, 30.0, 35.0]  # steps of 5 covering the range
    assert bp.nice_ticks(0.0, 24.0, 5) == [0.0, 10.0, 20.0, 30.0]
