"""The live twin with real processes, real Zenoh sessions on loopback (multicast off) and real .rrd files.

- a lockstep day over Zenoh gives exactly the KPIs of ``cotwin simulate`` (rule controller, no sensor
  noise, no estimator): the transport changes nothing;
- every measurement published is in the recording, and ``inspect`` recomputes the same KPIs;
- replaying the recording into the (deterministic) rule controller reproduces the live commands;
- garbage on every key is rejected and counted while the run goes on, unchanged;
- (pauses and kills of every process: test_faults.py)
- the example hardware adapter runs with the estimator and a controller.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from live_helpers import end, spawn

from bridge.inspect_rrd import inspect_recording, read_recording
from bridge.keys import Keys
from bridge.launcher import RunOptions, run
from bridge.messages import CommandMsg, Measurement, decode, encode, header_for
from bridge.replay import ReplayOptions, replay
from bridge.session import free_port, loopback_endpoint, zenoh_config

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = "kolkata-summer"
KPI_RTOL = 1e-12
pytestmark = pytest.mark.timeout(180)


def cotwin(*args, timeout=120.0, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "bridge.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, **kw)


def assert_kpis_equal(a: dict, b: dict, rtol: float = KPI_RTOL) -> None:
    assert set(a) == set(b)
    for k in a:
        np.testing.assert_allclose(a[k], b[k], rtol=rtol, atol=1e-12, err_msg=k)


@pytest.fixture(scope="module")
def simulated():
    from bridge.cli import run_simulate

    _, kpis = run_simulate(SCENARIO, "rule", days=1, seed=0)
    return kpis


@pytest.fixture(scope="module")
def simulated_once_a_slot():
    """The same run's KPIs from its zone temperatures once a slot (what a recording's measurements hold):
    the discomfort integral with T linear within each slot instead of the plant's own."""
    from bridge.cli import run_simulate
    from twin.kpi import compute_kpis
    from twin.trajectory import Trajectory

    traj, _ = run_simulate(SCENARIO, "rule", days=1, seed=0)
    cols = {k: v for k, v in traj.columns.items() if not k.startswith("discomfort_kh.")}
    return compute_kpis(Trajectory(cols, traj.meta))


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """One recorded lockstep day: rule controller, no estimator, no sensor noise."""
    out = tmp_path_factory.mktemp("live")
    result = run(RunOptions(scenario=SCENARIO, controller="rule", estimator="none", sensor_noise=False,
                            record=str(out / "live.rrd"), log_dir=str(out / "logs"), days=1, seed=0))
    assert result["complete"], result
    return result


# ---------------------------------------------------------------------------------------------
def test_lockstep_day_over_zenoh_gives_the_kpis_of_simulate(live, simulated):
    b1 = live["buildings"]["b1"]
    assert b1["slots"] == 48 and b1["fallback_slots"] == []
    assert_kpis_equal(live["kpis"], simulated)
    assert live["exit_codes"] == {"controller-b1": 0, "recorder": 0, "twin-b1": 0}
    assert live["timing"]["loop_s"] < 30.0  # generous: shared CI machines; the benchmark reports the figure


def test_every_measurement_is_recorded_and_inspect_recomputes_the_kpis(live, simulated, simulated_once_a_slot):
    info = inspect_recording(live["recording"])
    b1 = live["buildings"]["b1"]
    key = "cotwin/kolkata/b1"
    assert info["messages"][f"{key}/measurement"] == b1["published"]["measurement"] == 49
    assert info["messages"][f"{key}/forecast"] == b1["published"]["forecast"] == 48
    assert info["messages"][f"{key}/command"] == 48
    rec = read_recording(live["recording"])
    slots = sorted(m.slot for m in rec.messages(f"{key}/measurement"))
    assert slots == list(range(49))
    assert "sim_time" in info["timelines"] and info["blueprints"] >= 1
    assert info["sim_time_s"] == [0.0, 86400.0]
    assert f"{key}/measurement/zone_temperature_c/z1" in info["static_entities"]  # styling logged once, statically
    bld = info["buildings"][key]
    assert bld["config"]
    assert_kpis_equal(bld["kpis"], simulated_once_a_slot, rtol=1e-9)  # from the measurement stream
    assert_kpis_equal(bld["kpis_truth"], simulated)                  # from the twin's truth rows
    assert bld["kpis"]["cost_rs"] == pytest.approx(simulated["cost_rs"], rel=1e-9)
    out = cotwin("inspect", live["recording"], "--json", timeout=60)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["buildings"][key]["kpis"]["cost_rs"] == pytest.approx(simulated["cost_rs"],
                                                                                          rel=1e-9)


def test_replaying_the_recording_into_the_rule_controller_reproduces_its_commands(live, tmp_path):
    result = replay(ReplayOptions(path=live["recording"], record=str(tmp_path / "replay.rrd"), controller="rule",
                                  estimator="none", log_dir=str(tmp_path / "logs")))
    v = result["buildings"]["cotwin/kolkata/b1"]["versus_recorded"]
    assert v["compared"] == 48 and v["equal"] == 48 and v["missing"] == []
    old = {m.slot: m for m in read_recording(live["recording"]).messages("cotwin/kolkata/b1/command")}
    new = {m.slot: m for m in read_recording(tmp_path / "replay.rrd").messages("cotwin/kolkata/b1/command")}
    assert sorted(new) == list(range(48))
    for k in old:
        assert (new[k].flow_kg_s, new[k].battery_kw, new[k].dg_kw) == (old[k].flow_kg_s, old[k].battery_kw,
                                                                       old[k].dg_kw)
    assert inspect_recording(tmp_path / "replay.rrd")["messages"]["cotwin/kolkata/b1/measurement"] == 49


# ---------------------------------------------------------------------------------------------
def _garbage(keys: Keys) -> dict[str, list[bytes]]:
    """Invalid payloads for every key: not JSON, wrong schema, wrong kind, unknown building, NaN, wrong
    lengths, out of range, deep nesting; the near misses are built from real messages."""
    hdr = header_for(keys.site, keys.building, __import__("datetime").date(2024, 5, 20), 0, 0, 1800,
                     __import__("datetime").date(2024, 5, 20))
    cmd = json.loads(encode(CommandMsg(**hdr, flow_kg_s=[0.1] * 7, battery_kw=0.0, dg_kw=0.0, controller="evil")))
    meas = json.loads(encode(Measurement(**hdr, zone_temperature_c=[24.0] * 7, outdoor_temperature_c=30.0, soc=0.5,
                                         dg_power_kw=0.0, price_rs_per_kwh=5.0, sell_price_rs_per_kwh=1.5,
                                         grid_available=True, comfort_lower_c=21.0, comfort_upper_c=25.0,
                                         occupied=True)))

    def near(base: dict, **changes) -> bytes:
        d = dict(base)
        d.update(changes)
        return json.dumps(d).encode()

    common = [b"\x00\xff not json", b"{}", b"[1, 2]", b"null", ("[" * 3000 + "]" * 3000).encode(),
              b'{"schema": 1, "kind": "measurement", "soc": NaN}']
    out = {}
    for slot in range(0, 48, 6):
        out.setdefault(keys.command, []).extend([
            near(cmd, slot=slot, building="b9"), near(cmd, slot=slot, schema=1),
            near(cmd, slot=slot, flow_kg_s=[0.1] * 3), near(cmd, slot=slot, flow_kg_s=[-1.0] * 7),
            near(cmd, slot=slot, kind="measurement"), near(cmd, slot=slot, battery_kw="full")])
        out.setdefault(keys.measurement, []).extend([
            near(meas, slot=slot, building="b9"), near(meas, slot=slot, soc=7.0),
            near(meas, slot=slot, zone_temperature_c=[24.0] * 3), near(meas, slot=slot, schema=0)])
    for k in (keys.command, keys.measurement, keys.forecast, keys.estimate, keys.truth, keys.diagnostics("twin"),
              keys.diagnostics("garbage")):
        out.setdefault(k, []).extend(common + [near(meas, kind=k.rsplit("/", 1)[-1], building="b9")])
    return out


def test_garbage_on_every_key_is_rejected_and_counted_while_the_run_goes_on(tmp_path, simulated):
    keys = Keys("kolkata", "b1")
    payloads = _garbage(keys)
    ep = loopback_endpoint()
    stop = threading.Event()
    sent = {"n": 0}
    with zenoh.open(zenoh_config([ep], [])) as session:
        def bad_config(query):
            query.reply(keys.config, b'{"schema": 1, "kind": "config", "site": "kolkata"}')

        queryable = session.declare_queryable(keys.config, bad_config)

        flat = [(key, p) for key, items in payloads.items() for p in items]
        flat = [flat[i] for i in np.random.default_rng(0).permutation(len(flat))]

        def flood():  # about 250 bad payloads a second, every key over and over
            i = 0
            while not stop.is_set():
                for _ in range(10):
                    key, p = flat[i % len(flat)]
                    session.put(key, p)
                    sent["n"] += 1
                    i += 1
                stop.wait(0.04)

        thread = threading.Thread(target=flood, daemon=True)
        thread.start()
        try:
            out = cotwin("run", "--scenario", SCENARIO, "--controller", "rule", "--estimator", "passthrough",
                         "--no-sensor-noise", "--record", str(tmp_path / "garbage.rrd"), "--connect", ep, "--json",
                         "--log-dir", str(tmp_path / "logs"), timeout=150)
        finally:
            stop.set()
            thread.join(5)
            queryable.undeclare()
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout)
    assert result["complete"] and result["buildings"]["b1"]["fallback_slots"] == []
    assert_kpis_equal(result["kpis"], simulated)  # nothing the garbage said was applied
    d = result["diagnostics"]
    rejected = {role: d[f"{role}/b1"]["counters"]["rejected"] for role in ("twin", "controller", "estimator")}
    assert rejected["twin"].get("command", 0) > 0
    for label in ("measurement", "forecast", "estimate"):
        assert rejected["controller"].get(label, 0) > 0, (label, rejected)
    for label in ("measurement", "forecast"):
        assert rejected["estimator"].get(label, 0) > 0, (label, rejected)
    info = inspect_recording(tmp_path / "garbage.rrd")
    for key in payloads:
        assert info["rejected"].get(key, 0) > 0, (key, info["rejected"])
    assert info["messages"]["cotwin/kolkata/b1/measurement"] == 49
    assert sent["n"] > 100


# ---------------------------------------------------------------------------------------------
def test_example_hardware_adapter_runs_with_the_estimator_and_a_controller(tmp_path):
    keys = Keys("kolkata", "b1")
    ep_test, ep_hw, ep_est, ep_ctl = (loopback_endpoint() for _ in range(4))
    estimates = []
    procs = []
    with zenoh.open(zenoh_config([ep_test], [ep_hw])) as session:
        sub = session.declare_subscriber(keys.estimate, lambda s: estimates.append(decode(s.payload.to_bytes())))
        try:
            procs.append(spawn("estimate", "--scenario", SCENARIO, "--estimator", "kalman", "--listen", ep_est,
                               "--connect", ep_test, log=tmp_path / "estimator.log"))
            procs.append(spawn("control", "--scenario", SCENARIO, "--controller", "rule", "--source", "estimate",
                               "--listen", ep_ctl, "--connect", ep_est, "--connect", ep_test,
                               log=tmp_path / "controller.log"))
            tokens = set()
            deadline = time.monotonic() + 90
            while time.monotonic() < deadline and not {"estimator", "controller"} <= tokens:
                for r in session.liveliness().get("cotwin/kolkata/b1/alive/*", timeout=1.0):
                    if r.ok is not None:
                        tokens.add(str(r.ok.key_expr).rsplit("/", 1)[-1])
                time.sleep(0.1)
            assert {"estimator", "controller"} <= tokens, tokens
            hw = subprocess.run([sys.executable, str(ROOT / "examples" / "hil_adapter.py"), "--slots", "12",
                                 "--listen", ep_hw, "--connect", ep_test, "--connect", ep_est, "--connect", ep_ctl,
                                 "--summary", str(tmp_path / "hil.json")], capture_output=True, text=True,
                                timeout=120)
            assert hw.returncode == 0, hw.stderr
        finally:
            for p in procs:
                end(p)
            sub.undeclare()
    summary = json.loads((tmp_path / "hil.json").read_text())
    assert summary["commands"] == 12 and summary["fallback_slots"] == [] and summary["rejected"] == 0, summary
    slots = sorted({e.slot for e in estimates})
    assert slots == list(range(13)), slots                       # every measurement estimated, the closing one too
    assert all(e.estimator == "kalman" and len(e.covariance) == 15 for e in estimates)
    ctl = (tmp_path / "controller.log").read_text()
    assert "source estimate" in ctl


def test_unused_port_helper_gives_distinct_ports():
    assert len({free_port() for _ in range(5)}) == 5
