"""Outside policies are scored like cotwin's own: ``module:callable``, TorchScript and Stable-Baselines3
files given to simulate and compare go through the environment's observation and action map, so their
closed loop equals a rollout of the same policy through the environment."""

import json

import numpy as np
import pytest
import torch
from numpy.testing import assert_allclose

from bridge.cli import main
from controllers.evaluate import run_compare
from controllers.registry import get_controller, make_controller
from twin.env import MicrogridEnv
from twin.kpi import compute_kpis
from twin.sim import simulate


def env_rollout(scenario, policy, days, **options):
    """KPIs the environment gives for ``policy`` over the first ``days`` test days, from the scenario's
    initial state: total cost, tdis and the zone temperatures slot by slot."""
    env = MicrogridEnv(scenario, split="test", episode_days=days, randomize_initial=False, **options)
    obs, _ = env.reset(options={"date": scenario.test_days[0]})
    total, tdis, temps, done = 0.0, 0.0, [], False
    while not done:
        obs, _, _, done, info = env.step(policy(obs))
        total += info["total_cost_rs"]
        tdis += info["discomfort_kh"].sum()
        temps.append(info["zone_temperature_c"])
    return total, tdis, np.array(temps)


def test_a_module_callable_is_scored_like_an_env_rollout(summer):
    from drl_fakes import tanh_policy

    res = run_compare("kolkata-summer", "rule,mine=drl_fakes:tanh_policy", days=1)
    assert list(res["kpis"]) == ["rule", "mine"] and not res["missing"]
    total, tdis, temps = env_rollout(summer, tanh_policy, 1)
    k = res["kpis"]["mine"]  # the slots' total cost: energy plus unserved (the KPI also credits stored energy)
    assert_allclose([k["cost_rs"] + k["unserved_cost_rs"], k["tdis_kh"]], [total, tdis], rtol=1e-12)
    assert_allclose(res["trajectories"]["mine"].zones("zone_temperature_c"), temps, rtol=0, atol=1e-12)
    assert k["total_cost_rs"] != res["kpis"]["rule"]["total_cost_rs"]


def test_a_callable_declares_its_task_options(summer):
    from drl_fakes import central_policy

    ctrl = make_controller("drl_fakes:central_policy")
    traj = simulate(summer, ctrl, days=1)
    total, tdis, _ = env_rollout(summer, central_policy, 1, layout="central")
    assert ctrl.task.cfg.layout == "central"
    k = compute_kpis(traj)
    assert_allclose(k["cost_rs"] + k["unserved_cost_rs"], total, rtol=1e-12)


def test_torchscript_file_acts_like_the_actor_it_was_traced_from(tmp_path, summer):
    from controllers.ddpg import Actor
    from controllers.drl import LearnedSupervisor, actor_policy

    torch.manual_seed(0)
    actor = Actor(58, 2, hidden=16).eval()
    path = tmp_path / "actor.pt"
    torch.jit.trace(actor, torch.zeros(7, 58)).save(str(path))
    ts = compute_kpis(simulate(summer, make_controller(str(path)), days=1))
    own = compute_kpis(simulate(summer, LearnedSupervisor(actor=actor, task={}), days=1))
    total, _, _ = env_rollout(summer, actor_policy(actor), 1)
    assert_allclose(ts["total_cost_rs"], own["total_cost_rs"], rtol=1e-9)
    assert_allclose(ts["cost_rs"] + ts["unserved_cost_rs"], total, rtol=1e-9)


def test_sb3_model_trained_on_the_env_is_scored_by_compare(tmp_path, summer, capsys):
    sb3 = pytest.importorskip("stable_baselines3")
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "examples"))
    from train_sb3 import train

    s = train("td3", steps=150, seed=0, out=str(tmp_path / "td3"), eval_every=100)
    path = tmp_path / "td3.zip"
    # the model kept is the best on the validation days (one evaluation within 150 steps)
    assert s["selected"] == "best on the validation days" and s["validation_timesteps"] == [100]
    assert len(s["validation_evaluations"]) == 1
    assert s["model"] == str(path) and path.exists() and (tmp_path / "td3.zip.env.json").exists()
    assert get_controller(f"sb3={path}").name == "sb3"
    rc = main(["compare", "--controllers", f"rule,sb3={path}", "--days", "1", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out["kpis"]) == {"rule", "sb3"}
    model = sb3.TD3.load(str(path), device="cpu")
    total, tdis, _ = env_rollout(summer, lambda o: model.predict(o, deterministic=True)[0], 1)
    k = out["kpis"]["sb3"]
    assert_allclose([k["cost_rs"] + k["unserved_cost_rs"], k["tdis_kh"]], [total, tdis], rtol=1e-9)


def test_cli_simulate_takes_a_policy_and_rejects_a_bad_one(capsys):
    assert main(["simulate", "--controller", "drl_fakes:tanh_policy", "--days", "1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["kpis"]["slots"] == 48
    assert main(["simulate", "--controller", "no_such_module:fn", "--days", "1"]) == 2
    assert "cannot import module 'no_such_module'" in capsys.readouterr().err
    assert main(["simulate", "--controller", "missing.zip", "--days", "1"]) == 2
    assert "does not exist" in capsys.readouterr().err
    with pytest.raises(ValueError, match="unknown controller"):
        get_controller("nonsense")
