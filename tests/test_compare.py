"""cotwin compare and cotwin train: the importable functions and the command line, with tiny budgets."""

import json

import numpy as np
import pytest
from numpy.testing import assert_allclose

from bridge.cli import main
from controllers.evaluate import format_paper_table, paper_table, run_compare
from controllers.runs import run_train


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    out = tmp_path_factory.mktemp("ckpt") / "ddpg"
    run_train("ddpg", episodes=2, seed=0, out=str(out), num_envs=2, learning_starts=48, batch_size=16, hidden=16,
              validation=False, test_days=0)
    return out


def test_compare_writes_tables_and_figures_and_lists_missing(tmp_path, tiny_checkpoint):
    res = run_compare("kolkata-summer", "rule,ddpg,no-such", days=1, out=str(tmp_path),
                      options={"ddpg": {"checkpoint": str(tiny_checkpoint)}})
    assert list(res["kpis"]) == ["rule", "ddpg"]
    assert "no-such" in res["missing"]
    assert res["dates"] == ["2024-05-20"]
    for name in ("paper_table.md", "paper_table.csv", "kpis.md", "kpis.csv", "compare.json", "temperatures.png",
                 "rmse_chunks.png", "power.png"):
        assert (tmp_path / name).exists(), name
    rows = res["paper_table"]
    k = res["kpis"]["rule"]
    assert rows[0]["controller"] == "rule"
    assert_allclose([rows[0]["power_kw_mean"], rows[0]["temperature_c_std"], rows[0]["rmse_k_mean"]],
                    [k["hvac_power_mean_kw"], k["temperature_std_c"], k["paper_rmse_k"]])
    assert res["cost_ratio_to_oracle"]["rule"] is None  # no oracle in this run
    text = format_paper_table(rows)
    assert "mean" in text and "standard deviation" in text and "ddpg" in text
    csv_lines = (tmp_path / "kpis.csv").read_text().splitlines()
    head = "controller,total_cost_rs,cost_rs,unserved_cost_rs,stored_energy_credit_rs,tdis_kh"
    assert csv_lines[0].startswith(head) and len(csv_lines) == 3


def test_paper_table_columns():
    """Each of the paper's six columns comes from its own KPI (distinct values, so a swap shows)."""
    kp = {"oracle": {"cost_rs": 100.0, "hvac_power_mean_kw": 1.0, "hvac_power_std_kw": 2.0, "temperature_mean_c": 3.0,
                     "temperature_std_c": 4.0, "paper_rmse_k": 5.0, "paper_rmse_std_k": 6.0}}
    row = paper_table(kp)[0]
    assert [row[c] for c in ("power_kw_mean", "power_kw_std", "temperature_c_mean", "temperature_c_std",
                             "rmse_k_mean", "rmse_k_std")] == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]


def test_compare_on_the_paper_scenario():
    res = run_compare("paper", "rule", days=1)
    assert res["dates"] == ["2024-05-15"] and np.isfinite(res["kpis"]["rule"]["paper_rmse_k"])


def test_cli_compare_json(capsys, tiny_checkpoint):
    rc = main(["compare", "--controllers", "rule,ddpg", "--days", "1", "--json", "--checkpoint",
               f"ddpg={tiny_checkpoint}"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out["kpis"]) == {"rule", "ddpg"} and out["paper_table"][1]["controller"] == "ddpg"
    assert main(["compare", "--controllers", "rule", "--days", "1", "--checkpoint", "bad"]) == 2


def test_cli_train_json_and_table(tmp_path, capsys):
    rc = main(["train", "--agent", "td3", "--episodes", "2", "--num-envs", "2", "--seed", "4", "--out",
               str(tmp_path / "run"), "--json", "--test-days", "1", "--no-validation"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["agent"] == "td3" and out["episodes"] == 2 and out["test_kpis"]["slots"] == 48
    assert (tmp_path / "run" / "training_curve.png").exists()
    rc = main(["train", "--agent", "ddpg", "--episodes", "2", "--num-envs", "2", "--test-days", "0",
               "--no-validation", "--layout", "zone", "--features", "paper"])
    assert rc == 0
    assert "env steps/s" in capsys.readouterr().out
    assert main(["train", "--agent", "ddpg", "--episodes", "0"]) == 2  # bad input: one line, no traceback


def test_cli_compare_table(tmp_path, capsys):
    rc = main(["compare", "--controllers", "rule,nope", "--days", "1", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert rc == 0 and "The paper's table" in out and "cost ratio to the oracle" in out and "missing: nope" in out
    assert (tmp_path / "paper_table.md").exists()
    assert main(["compare", "--controllers", "nope", "--days", "1"]) == 1  # nothing ran


def test_compare_lists_the_priced_empc_beside_the_papers():
    pytest.importorskip("controllers.mpc")
    res = run_compare("kolkata-summer", "empc,empc-priced", days=1)
    assert list(res["kpis"]) == ["empc", "empc-priced"] and not res["missing"]
    assert res["kpis"]["empc-priced"]["cost_rs"] != res["kpis"]["empc"]["cost_rs"]
