"""The shipped sample recording, the estimator judged on it, replay with the Kalman filter, the docs'
example payloads, and the command line's answers to bad input."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bridge.inspect_rrd import inspect_recording, read_recording
from bridge.messages import decode
from bridge.replay import ReplayOptions, replay

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "recordings" / "sample-noisy-summer-rule-kalman.rrd"
KEY = "cotwin/kolkata/b1"
pytestmark = pytest.mark.timeout(120)


def cotwin(*args, timeout=90.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "bridge.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


@pytest.fixture(scope="module")
def sample():
    return inspect_recording(SAMPLE)


def test_sample_recording_is_small_complete_and_styled(sample):
    assert SAMPLE.stat().st_size < 2_500_000  # 2.0 MB with the humidity readings
    assert sample["messages"][f"{KEY}/measurement"] == 49 and sample["messages"][f"{KEY}/command"] == 48
    assert sample["messages"][f"{KEY}/estimate"] == 49 and sample["messages"][f"{KEY}/forecast"] == 48
    assert sample["blueprints"] >= 1 and "sim_time" in sample["timelines"]
    for entity in ("measurement/zone_temperature_c/z1", "estimate/zone_temperature_c/z1",
                   "truth/zone_temperature_c/z7", "measurement/power_kw/grid", "measurement/comfort_c"):
        assert f"{KEY}/{entity}" in sample["static_entities"], entity  # names and colours, logged once
    b = sample["buildings"][KEY]
    assert b["fallback_slots"] == [] and b["config"]
    for k in ("cost_rs", "grid_import_kwh", "hvac_energy_kwh"):  # meters are noisy, money is billed exactly
        assert b["kpis"][k] == pytest.approx(b["kpis_truth"][k], rel=0.05), k
    assert b["kpis"]["cost_rs"] == pytest.approx(b["kpis_truth"]["cost_rs"], rel=1e-9)


def test_estimator_beats_the_raw_readings_and_stays_bounded_through_dropouts(sample):
    judged = sample["buildings"][KEY]["estimator"]
    assert judged["estimator"] == "kalman" and judged["slots"] == 49
    assert judged["rms_estimate_c"] < 0.75 * judged["rms_measurement_c"], judged
    rec = read_recording(SAMPLE)
    truth = {m.slot: np.asarray(m.zone_temperature_c) for m in rec.messages(f"{KEY}/truth")}
    est = {m.slot: np.asarray(m.zone_temperature_c) for m in rec.messages(f"{KEY}/estimate")}
    dropped = [(m.slot, z) for m in rec.messages(f"{KEY}/measurement")
               for z, v in enumerate(m.zone_temperature_c) if v is None]
    assert dropped, "the sample's scenario drops readings"
    worst = max(abs(est[k][z] - truth[k][z]) for k, z in dropped)
    assert worst < 1.0, worst  # predicted through the missing reading, not lost
    stuck = [abs(est[k][5] - truth[k][5]) for k in range(30, 49)]  # zone 6 is stuck from slot 30
    assert max(stuck) < 1.0, stuck


def test_replaying_the_sample_through_the_kalman_filter_reproduces_its_commands(tmp_path):
    result = replay(ReplayOptions(path=str(SAMPLE), no_record=True, controller="rule", estimator="kalman",
                                  log_dir=str(tmp_path / "logs")))
    v = result["buildings"][KEY]["versus_recorded"]
    # a command the controller made from the readings because the slot's estimate came after its bounded
    # wait (a loaded machine) is not the recorded one, and says so in its source; every other is equal
    assert v["compared"] == 48 and v["equal_same_source"] == v["same_source"] >= 45, v


def test_every_example_payload_in_the_protocol_page_decodes():
    text = (ROOT / "docs" / "protocol.md").read_text()
    blocks = re.findall(r"```json\n(.*?)\n```", text, re.S)
    kinds = [decode(b, n_zones=7).KIND for b in blocks]
    assert set(kinds) == {"measurement", "forecast", "estimate", "command", "diagnostics", "truth", "config"}


def test_inspect_cli_prints_json_and_a_table():
    out = cotwin("inspect", str(SAMPLE), "--json")
    assert out.returncode == 0, out.stderr
    info = json.loads(out.stdout)
    assert info["buildings"][KEY]["measurements"] == 49
    table = cotwin("inspect", str(SAMPLE))
    assert table.returncode == 0 and "KPIs recomputed from the recording" in table.stdout


@pytest.mark.parametrize("args, match", [
    (("inspect", "no/such/file.rrd"), "no recording at"),
    (("inspect", "pyproject.toml"), "not a readable Rerun recording"),
    (("replay", "no/such/file.rrd"), "no recording at"),
    (("run", "--days", "0", "--no-record", "--controller", "rule"), "days must be >= 1"),
    (("run", "--estimator", "none", "--buildings", "0", "--controller", "rule"), "buildings must be in 1..1024, got 0"),
    (("run", "--record", "out.csv", "--controller", "rule"), "must end in .rrd"),
    (("twin", "--clock", "realtime", "--speed", "0"), "speed must be > 0"),
    (("record", "--out", "x.txt"), "must end in .rrd"),
])
def test_bad_input_gives_a_one_line_error_and_exit_code_2(args, match):
    out = cotwin(*args)
    assert out.returncode == 2, (out.returncode, out.stdout, out.stderr)
    assert re.search(match, out.stderr), out.stderr
    assert "Traceback" not in out.stderr


def test_the_default_controller_is_the_mpc_or_a_clear_fallback():
    from bridge.launcher import DEFAULT_CONTROLLER, resolve_controller
    from controllers.registry import make_controller
    from twin.scenario import load_scenario

    params = load_scenario("kolkata-summer").params
    assert DEFAULT_CONTROLLER == "mpc"
    name, horizon, note = resolve_controller(DEFAULT_CONTROLLER, {}, params)
    assert name == DEFAULT_CONTROLLER and note is None  # CasADi is a dependency: the MPC is always there
    assert horizon == 48  # a day of 30-minute slots
    with pytest.raises(ValueError, match="unknown controller 'nosuch'"):
        resolve_controller("nosuch", {}, params)
    assert resolve_controller("empc", {}, params)[1] == 12  # the eMPC looks 6 h ahead
    assert make_controller("mpc", horizon=24).forecast_slots(params) == resolve_controller("mpc", {"horizon": 24},
                                                                                           params)[1] == 24


def test_run_falls_back_to_the_rule_when_the_default_controller_cannot_be_built(monkeypatch):
    from bridge.launcher import DEFAULT_CONTROLLER, FALLBACK_CONTROLLER, resolve_controller
    from controllers import registry
    from twin.scenario import load_scenario

    monkeypatch.delitem(registry.CONTROLLERS, DEFAULT_CONTROLLER)
    name, horizon, note = resolve_controller(DEFAULT_CONTROLLER, {}, load_scenario("kolkata-summer").params)
    assert name == FALLBACK_CONTROLLER and "not available" in note and horizon == 48


def test_compare_commands_by_hand():
    """Three slots: equal from the same source, different from the same source (0.3 kg/s off), and
    different because one was made from the readings; slot 3 missing from the new run."""
    import datetime as dt

    from bridge.messages import CommandMsg, header_for
    from bridge.replay import compare_commands

    def cmd(k, flow, source):
        return CommandMsg(**header_for("s", "b1", dt.date(2024, 5, 20), k, k, 1800, dt.date(2024, 5, 20)),
                          flow_kg_s=[flow, 0.1], battery_kw=0.0, dg_kw=0.0, source=source)

    old = {0: cmd(0, 0.5, "estimate"), 1: cmd(1, 0.5, "estimate"), 2: cmd(2, 0.5, "estimate"),
           3: cmd(3, 0.5, "estimate")}
    new = {0: cmd(0, 0.5, "estimate"), 1: cmd(1, 0.8, "estimate"), 2: cmd(2, 0.6, "measurement")}
    v = compare_commands(old, new)
    assert v == {"compared": 3, "equal": 1, "max_abs_diff": pytest.approx(0.3), "missing": [3], "same_source": 2,
                 "equal_same_source": 1, "source_differs": [2]}


def test_a_run_whose_recorder_dropped_messages_at_exit_says_so():
    from bridge.launcher import format_run

    result = {"scenario": "kolkata-summer", "controller": "rule", "estimator": "kalman", "days": 1,
              "dates": ["2024-05-20"], "seed": 0, "complete": True, "recording": "r.rrd",
              "buildings": {"b1": {"slots": 48, "fallback_slots": [], "latency_ms": {}}},
              "recorder": {"messages": 300, "dropped": 0, "dropped_at_exit": 7}}
    assert "the recording is incomplete: 7 message(s)" in format_run(result)
    result["recorder"]["dropped_at_exit"] = 0
    assert "incomplete" not in format_run(result)
