import json

import numpy as np
from numpy.testing import assert_allclose

from bridge.cli import main, run_simulate
from controllers.rule import RuleBasedController
from twin.kpi import compute_kpis
from twin.sim import simulate
from twin.trajectory import Trajectory


def test_simulate_cli_prints_kpi_table(capsys):
    assert main(["simulate", "--days", "1"]) == 0
    out = capsys.readouterr().out
    assert "cost_rs" in out and "tdis_kh" in out and "paper_rmse_k" in out


def test_simulate_cli_json_and_trajectory_recomputes_everything(tmp_path, capsys):
    path = tmp_path / "traj.csv"
    assert main(["simulate", "--days", "1", "--json", "--out", str(path)]) == 0
    res = json.loads(capsys.readouterr().out)
    kpis = res["kpis"]
    traj = Trajectory.load(path)
    assert len(traj) == 48
    again = compute_kpis(traj)
    for k, v in kpis.items():
        assert_allclose(again[k], v, rtol=1e-6, atol=1e-9, err_msg=k)
    c = traj.columns
    supply = c["grid_import_kw"] - c["grid_export_kw"] + c["pv_used_kw"] + c["dg_kw"] + c["battery_discharge_kw"] \
        - c["battery_charge_kw"]
    assert_allclose(supply, c["hvac_kw"] + c["non_hvac_kw"], atol=1e-6)
    cost = c["grid_import_kw"] * 0.5 * c["price_rs_per_kwh"] - c["grid_export_kw"] * 0.5 * c["sell_price_rs_per_kwh"] \
        + c["dg_fuel_l"] * 90.76
    assert_allclose(cost, c["cost_rs"], rtol=1e-6, atol=1e-6)


def test_parquet_output(tmp_path):
    traj, _ = run_simulate("kolkata-summer", "rule", days=1, out=str(tmp_path / "t.parquet"))
    back = Trajectory.load(tmp_path / "t.parquet")
    assert_allclose(back["cost_rs"], traj["cost_rs"])


def test_bad_input_exits_with_a_clear_error(capsys):
    assert main(["simulate", "--scenario", "nowhere"]) == 2
    assert "unknown scenario 'nowhere'" in capsys.readouterr().err
    assert main(["simulate", "--days", "99"]) == 2
    assert "has 12 test days, asked for 99" in capsys.readouterr().err


def test_scenarios_command(capsys):
    assert main(["scenarios"]) == 0
    out = capsys.readouterr().out
    for name in ("kolkata-summer", "kolkata-monsoon", "kolkata-winter", "kolkata-outage", "paper"):
        assert name in out
    assert main(["scenarios", "--json"]) == 0
    assert len(json.loads(capsys.readouterr().out)) >= 5


def test_same_seed_same_run(summer):
    a = simulate(summer, RuleBasedController(), days=1, seed=3)
    b = simulate(summer, RuleBasedController(), days=1, seed=3)
    for k in a.columns:
        if k != "ctrl_act_ms":
            assert np.array_equal(a[k], b[k]), k


def test_outage_day_rule_uses_battery_and_generator():
    from twin.scenario import load_scenario

    sc = load_scenario("kolkata-outage")
    traj = simulate(sc, RuleBasedController(), days=1)
    islanded = ~traj["grid_available"].astype(bool)
    assert islanded.any()
    assert np.all(traj["grid_import_kw"][islanded] == 0)
    k = compute_kpis(traj)
    assert k["unserved_kwh"] < 1.0
