"""The learning supervisors' building blocks and tiny real training runs (DDPG, TD3, Combo)."""

import json

import numpy as np
import pytest
import torch
from drl_fakes import FakeEmpc
from hypothesis import given
from hypothesis import strategies as st
from numpy.testing import assert_allclose

from controllers.policy import EnvPolicy
from controllers.replay_buffer import OUNoise, ReplayBuffer
from twin.env import MicrogridEnv
from twin.sim import simulate
from twin.tasks import TaskConfig, make_task

TINY = dict(num_envs=2, learning_starts=64, batch_size=32, hidden=32, validation=False, eval_every=2,
            updates_per_step=1)


def test_replay_buffer_wraps_and_samples():
    rb = ReplayBuffer(3, 2, 5, np.random.default_rng(0))
    for i in range(7):
        rb.add(np.full((1, 3), i), np.full((1, 2), -i), [float(i)], np.full((1, 3), i + 1))
    assert len(rb) == 5
    assert set(rb.rew[:, 0].astype(int)) == {2, 3, 4, 5, 6}
    s, a, r, s2, d = rb.sample(8)
    assert s.shape == (8, 3) and a.shape == (8, 2) and r.shape == (8, 1) and d.sum() == 0
    assert_allclose(s2.numpy(), s.numpy() + 1)
    with pytest.raises(ValueError, match="capacity"):
        ReplayBuffer(3, 2, 0, np.random.default_rng(0))


def test_ou_noise_is_seeded_and_mean_reverting():
    a = OUNoise((4, 2), np.random.default_rng(1), sigma=0.3)
    b = OUNoise((4, 2), np.random.default_rng(1), sigma=0.3)
    xa = np.array([a() for _ in range(2000)])
    xb = np.array([b() for _ in range(2000)])
    assert_allclose(xa, xb)
    assert abs(xa.mean()) < 0.1
    # stationary sd of the discretised process: sigma / sqrt(theta (2 - theta))
    assert_allclose(xa[200:].std(), 0.3 / np.sqrt(0.15 * 1.85), rtol=0.2)


def _ctx(env):
    return env.unwrapped.core.ctx


@pytest.mark.parametrize("layout,features,dim", [("central", "paper", 11), ("central", "rich", 68),
                                                 ("zone", "paper", 11), ("zone", "rich", 58)])
def test_pure_task_dimensions_and_rotation(summer, layout, features, dim):
    env = MicrogridEnv(summer, layout=layout, features=features, split="test", randomize_initial=False)
    obs, _ = env.reset(options={"date": summer.test_days[0]})
    assert env.task.obs_dim == dim
    x = obs.reshape(-1, dim)
    assert x.dtype == np.float32 and np.all(np.isfinite(x))
    if layout == "zone":
        t = (env.unwrapped.core.state.zone_temperature_c[0] - 25.0) / 5.0
        for i in range(7):  # the paper's rotation: the zone's own temperature first
            assert_allclose(x[i, 2:9], np.roll(t, -i), rtol=1e-6)


@pytest.fixture(scope="module")
def summer_envs():
    from twin.scenario import load_scenario

    sc = load_scenario("kolkata-summer")
    out = {}
    for layout in ("central", "zone"):
        env = MicrogridEnv(sc, layout=layout, split="test", randomize_initial=False)
        env.reset(options={"date": sc.test_days[0]})
        out[layout] = env
    return out


@given(st.lists(st.one_of(st.floats(-5, 5), st.just(float("nan"))), min_size=14, max_size=14),
       st.sampled_from(["central", "zone"]))
def test_actions_always_map_into_the_plant_bounds(summer_envs, values, layout):
    env = summer_envs[layout]
    task = env.task
    a = np.array(values[: task.agents * task.act_dim])
    flow, bat, dg = task.setpoints(a[None], _ctx(env))
    p = task.params
    assert np.all(flow >= np.asarray(p.hvac.flow_lo) - 1e-12)
    assert np.all(flow <= np.asarray(p.hvac.flow_hi) + 1e-12)
    assert -p.battery.max_discharge_kw - 1e-9 <= bat[0] <= p.battery.max_charge_kw + 1e-9
    assert dg[0] == 0.0  # grid up: the documented rule keeps the generator off


def test_full_and_off_actions_reach_the_flow_limits(summer_envs, summer):
    env = summer_envs["central"]
    off = env.task.setpoints(np.full((1, 8), -0.96), _ctx(env))[0]  # what tanh gives for "off"
    full = env.task.setpoints(np.full((1, 8), 0.96), _ctx(env))[0]
    assert np.all(off == 0.0)
    assert_allclose(full[0], summer.params.hvac.flow_hi)


@pytest.mark.parametrize("options", [{}, {"task": "combo", "empc_factory": FakeEmpc}])
def test_the_policy_adapter_sees_what_the_env_gives(summer, options):
    """Deployment (EnvPolicy under simulate) builds the same observation as the environment, slot by slot,
    across midnight, and its setpoints drive the plant to the same state (Combo: with its eMPC's airflows)."""
    env = MicrogridEnv(summer, split="test", episode_days=2, randomize_initial=False, **options)
    obs, _ = env.reset(options={"date": summer.test_days[0]})
    seen = []

    def policy(x):
        seen.append(x.copy())
        return np.tanh(x[..., :2] * 0.7)  # any deterministic function of the observation

    task = {k: v for k, v in options.items() if k != "empc_factory"}
    ctrl = EnvPolicy(policy, task, empc_factory=options.get("empc_factory"))
    traj = simulate(summer, ctrl, dates=summer.test_days[:2])
    env_t = []
    for k in range(96):
        assert_allclose(seen[k], obs, rtol=0, atol=0, err_msg=f"slot {k}")
        obs, _, _, _, info = env.step(np.tanh(obs[..., :2] * 0.7))
        env_t.append(info["zone_temperature_c"])
    assert_allclose(np.array(env_t), traj.zones("zone_temperature_c"), rtol=0, atol=1e-12)


def _train(agent, seed, **kw):
    from controllers.runs import run_train

    opts = dict(TINY, **kw)
    factory = FakeEmpc if agent == "combo" else None
    return run_train(agent, episodes=opts.pop("episodes", 4), seed=seed, empc_factory=factory, test_days=1, **opts)


def _weights(actor):
    return torch.cat([p.detach().flatten() for p in actor.parameters()]).numpy()


def test_ddpg_same_seed_same_checkpoint_bit_for_bit(tmp_path):
    """Two trainings with the same seed write the same actor.pt, byte for byte (deterministic kernels, one
    thread, every generator seeded); another seed differs. Selection on the validation days runs too."""
    kw = dict(validation=True, eval_every=2, episodes=2)
    a, b = _train("ddpg", 7, out=str(tmp_path / "a"), **kw), _train("ddpg", 7, out=str(tmp_path / "b"), **kw)
    c = _train("ddpg", 8, out=str(tmp_path / "c"), **kw)
    for name in ("actor.pt", "final/actor.pt"):
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name
    assert (tmp_path / "a" / "actor.pt").read_bytes() != (tmp_path / "c" / "actor.pt").read_bytes()
    assert [r["return"] for r in a["run"].episodes] == [r["return"] for r in b["run"].episodes]
    assert a["validation_kpis"]["total_cost_rs"] == b["validation_kpis"]["total_cost_rs"]
    assert a["test_kpis"]["cost_rs"] == b["test_kpis"]["cost_rs"]
    assert not np.allclose(_weights(a["actor"]), _weights(c["actor"]))


@pytest.mark.parametrize("agent,kw", [("td3", {}), ("combo", {}), ("ddpg", {"task_layout": "central"})])
def test_tiny_training_runs_write_a_run_folder(tmp_path, agent, kw):
    out = tmp_path / agent
    s = _train(agent, 1, out=str(out), **kw)
    for name in ("hyperparameters.json", "episodes.csv", "training_curve.png", "actor.pt",
                 "config.json", "summary.json", "final/actor.pt"):
        assert (out / name).exists(), name
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["agent"] == agent and cfg["algorithm"] == ("td3" if agent == "td3" else "ddpg")
    lines = (out / "episodes.csv").read_text().strip().splitlines()
    assert len(lines) == 1 + s["episodes"]
    assert s["test_kpis"]["slots"] == 48


def test_paper_presets_train(tmp_path):

    from controllers.runs import run_train

    s = run_train("ddpg", preset="paper", episodes=1, seed=0, test_days=1, learning_starts=32, batch_size=16)
    assert s["episodes"] == 1
    # the paper's network reaches the trained actor: 128 units a layer, batch normalisation, the paper's task
    actor = s["actor"]
    linear = [m for m in actor.modules() if isinstance(m, torch.nn.Linear)]
    assert [m.out_features for m in linear[:-1]] == [128, 128]
    assert any(isinstance(m, torch.nn.BatchNorm1d) for m in actor.modules())
    assert linear[-1].out_features == 2  # the zone layout's action: battery share and the zone's airflow
    s = run_train("combo", preset="paper", episodes=1, seed=0, test_days=1, empc_factory=FakeEmpc,
                  learning_starts=32, batch_size=16)
    assert s["test_kpis"]["slots"] == 48


def test_combo_paper_reward_terms(summer):
    """r^b at the SOC bounds and the kappa penalties for w_c out of range, with the paper's factors."""
    env = MicrogridEnv(summer, task="combo", reward="paper", w_c_mode="increment", reward_scale=1.0,
                       empc_factory=FakeEmpc, split="test", randomize_initial=False)
    env.reset(options={"date": summer.test_days[0]})
    task = env.task
    task.w_c[0] = 0.9
    _, r, _, _, info = env.step(np.array([0.0, 1.0], np.float32))  # asks for w_c = 1.0: above w_max by 0.1
    assert task.w_raw[0] == pytest.approx(1.0) and task.w_c[0] == pytest.approx(0.9)
    u = 0.3 * info["price_rs_per_kwh"]
    p_net = (info["hvac_kw"] + info["non_hvac_kw"] - info["pv_available_kw"]) * 0.5
    assert 0.05 < info["soc"] < 0.95  # r^b is zero inside the SOC band
    assert r == pytest.approx(-p_net * u - 0.5 * (1.0 - 0.9), rel=1e-9)


def test_net_load_battery_never_discharges_beyond_the_estimated_net_load(summer):
    env = MicrogridEnv(summer, layout="central", split="test", randomize_initial=False)
    env.reset(options={"date": summer.test_days[0]})
    env.step(np.zeros(8, np.float32))  # a slot of HVAC: the next observation's hvac_kw is that slot's
    ctx = _ctx(env)
    s = ctx.exo[0]
    # by hand: last slot's HVAC power + forecast non-HVAC load - forecast PV (exogenous columns 6, 7)
    net = max(0.0, float(env.unwrapped.core.last.hvac_kw[0]) + s[6] - s[7])
    assert net > 0
    bat = env.task.setpoints(np.array([[-1.0] + [0.0] * 7]), ctx)[1][0]
    assert bat == pytest.approx(-min(net, summer.params.battery.max_discharge_kw))
    bat = env.task.setpoints(np.array([[0.5] + [0.0] * 7]), ctx)[1][0]  # charging is the power map
    assert bat == pytest.approx(0.5 * summer.params.battery.max_charge_kw)
    power = MicrogridEnv(summer, layout="central", battery_mode="power", split="test", randomize_initial=False)
    power.reset(options={"date": summer.test_days[0]})
    assert power.task.setpoints(np.array([[-1.0] + [0.0] * 7]), _ctx(power))[1][0] == -15.0


def test_soc_shaping_is_potential_based(summer):
    """gamma Phi(s') - Phi(s), shared by the zones; off in the paper preset."""
    kw = dict(split="test", randomize_initial=False)
    env, flat = MicrogridEnv(summer, **kw), MicrogridEnv(summer, soc_shaping=False, **kw)
    a = np.tile([0.8, 0.0], (7, 1)).astype(np.float32)  # charge: the stored energy's value changes
    for e in (env, flat):
        e.reset(options={"date": summer.test_days[0]})
    view = (env.unwrapped.core.state.soc[0], summer.initial.soc)
    fc = [env.unwrapped.core.forecaster.forecast(summer.test_days[0], k, 48) for k in (0, 1)]
    _, r, _, _, info = env.step(a)
    _, r0, _, _, _ = flat.step(a)
    # by hand: Phi = SOC x 30 kWh x 0.95 (delivered) x the mean price of the next 24 h, times the reward
    # scale 0.05, split by the 7 zones
    phi = [soc * 30.0 * 0.95 * np.mean(f.price_rs_per_kwh[:48]) for soc, f in ((view[0], fc[0]), (info["soc"], fc[1]))]
    assert info["soc"] > view[0]
    assert r - r0 == pytest.approx((0.99 * phi[1] - phi[0]) * 0.05, rel=1e-9)
    from controllers.ddpg import preset

    assert preset("paper").task.soc_shaping is False and preset("default").task.soc_shaping is True


def test_td3_is_a_small_diff_of_ddpg():
    import difflib
    from pathlib import Path

    here = Path(__file__).resolve().parents[1] / "controllers"
    a = (here / "ddpg.py").read_text().splitlines()
    b = (here / "td3.py").read_text().splitlines()
    changed = [ln for ln in difflib.unified_diff(a, b, lineterm="", n=0) if ln[:1] in "+-" and ln[:3] not in "+++---"]
    assert len(changed) < 80, len(changed)


def test_tiny_combo_training_with_the_real_empc():
    pytest.importorskip("controllers.mpc")
    from controllers.runs import run_train

    s = run_train("combo", episodes=2, seed=0, test_days=1, **TINY)
    assert s["test_kpis"]["slots"] == 48 and np.isfinite(s["test_kpis"]["cost_rs"])


def test_combo_empc_energy_option_reaches_the_empc_and_old_configs_load_as_kwh(summer):
    pytest.importorskip("controllers.mpc")
    from controllers.mpc import HvacEmpc

    old = TaskConfig(task="combo").to_dict()
    del old["empc_energy"]  # a config.json written before the field existed
    assert TaskConfig(**old).empc_energy == "kwh"
    from controllers.policy import combo_empc

    for energy in ("kwh", "priced"):
        task = make_task(summer, TaskConfig(task="combo", empc_energy=energy), combo_empc)
        task.reset(2, seed=0)
        assert all(isinstance(e, HvacEmpc) and e.energy == energy and e.battery_mode == "idle" for e in task.empcs)
    with pytest.raises(ValueError, match="task.empc_energy must be one of"):
        TaskConfig(task="combo", empc_energy="cheap")


def test_combo_priced_agent_records_its_energy_term_and_loads_by_name(tmp_path, summer):
    """``combo-priced`` is ``combo`` with task ``empc_energy="priced"``: training writes it into config.json,
    the controller of that name rebuilds the priced eMPC from it; ``combo`` stays the paper's kWh eMPC."""
    pytest.importorskip("controllers.mpc")
    from controllers.base import make_controller
    from controllers.runs import run_train

    out = tmp_path / "combo-priced"
    run_train("combo-priced", episodes=1, seed=0, out=str(out), empc_factory=FakeEmpc, test_days=0, **TINY)
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["agent"] == "combo-priced" and cfg["task"]["task"] == "combo"
    assert cfg["task"]["empc_energy"] == "priced"
    ctrl = make_controller("combo-priced", checkpoint=str(out))
    ctrl.reset(summer, 0)
    assert ctrl.task.empcs[0].energy == "priced"
    shipped = make_controller("combo")  # the paper-faithful Combo: its checkpoint predates the field
    shipped.reset(summer, 0)
    assert shipped.task.cfg.empc_energy == "kwh" and shipped.task.empcs[0].energy == "kwh"


def _hold(sim):
    from twin.interface import Setpoints

    return Setpoints(0.5 * sim.params.hvac.flow_hi, 0.0, 0.0)


def test_empc_priced_is_the_empc_with_its_energy_priced(summer):
    pytest.importorskip("controllers.mpc")
    from controllers.base import make_controller
    from twin.sim import Simulator

    sim = Simulator(summer, summer.test_days[:1])
    ctrls = {name: make_controller(name) for name in ("empc", "empc-priced")}
    for c in ctrls.values():
        c.reset(summer, 0)
    differ = 0
    for _ in range(40):  # the same states for both; the priced energy term plans differently on some slots
        obs, fc = sim.observe(), sim.forecast(12)
        flows = [c.act(obs, fc).flow_kg_s for c in ctrls.values()]
        differ += not np.allclose(flows[0], flows[1], atol=1e-3)
        sim.step(_hold(sim))
    assert differ > 0
    with pytest.raises(ValueError, match="empc: w_c must be in"):
        make_controller("empc-priced", w_e=0.7, w_c=1.3)
