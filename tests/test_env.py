"""The Gymnasium environments: Gymnasium's checker, make_vec in every mode, splits, the neutral action,
multi-day episodes, and the vector form against single buildings."""

import datetime as dt
import warnings

import gymnasium as gym
import numpy as np
import pytest
from drl_fakes import FakeEmpc
from gymnasium.utils.env_checker import check_env
from numpy.testing import assert_allclose

import twin.env  # noqa: F401  (registers the ids)
from twin.env import MicrogridEnv, MicrogridVectorEnv


def _fake_empc(cfg):
    return FakeEmpc(cfg)


@pytest.mark.parametrize("options", [{}, {"layout": "central"}, {"features": "paper"}, {"normalize": False},
                                     {"task": "combo", "empc_factory": _fake_empc}])
def test_check_env_passes(summer, options):
    env = MicrogridEnv(summer, **options)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*Box observation space (minimum|maximum) value is")
        check_env(env, skip_render_check=True)


def test_spaces_of_the_default_task(summer):
    """The shipped agents' task: 7 zones share a policy, each row 58 features; the action per zone is
    [battery share, airflow]."""
    env = MicrogridEnv(summer)
    assert env.observation_space.shape == (7, 58) and env.action_space.shape == (7, 2)
    lo, hi = env.observation_space.low, env.observation_space.high
    # normalised SOC in [-1, 1] (ref 0.5, scale 0.5), sin/cos in [-1, 1], zone temperatures (-50..100 C - 25) / 5
    assert lo[0, 0] == -1 and hi[0, 0] == 1 and lo[0, 2] == -15 and hi[0, 2] == 15
    central = MicrogridEnv(summer, layout="central")
    assert central.observation_space.shape == (68,) and central.action_space.shape == (8,)


def test_registered_ids_and_truncation_at_day_end():
    env = gym.make("cotwin/Microgrid-v0")
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    steps, term, trunc = 0, False, False
    while not (term or trunc):
        obs, r, term, trunc, info = env.step(env.action_space.sample())
        steps += 1
        assert np.isfinite(r) and env.observation_space.contains(obs)
    assert steps == 48 and trunc and not term
    assert set(info["episode"]) >= {"r", "l", "total_cost_rs", "tdis_kh"} and info["episode"]["l"] == 48
    with pytest.raises(RuntimeError, match="reset"):
        env.step(env.action_space.sample())
    paper = gym.make("cotwin/MicrogridPaper-v0")
    assert paper.unwrapped.core.scenario.name == "paper"


@pytest.mark.parametrize("env_id", ["cotwin/Microgrid-v0", "cotwin/MicrogridPaper-v0"])
@pytest.mark.parametrize("mode", ["sync", "async", "vector_entry_point"])
def test_make_vec_in_every_mode(env_id, mode):
    envs = gym.make_vec(env_id, num_envs=2, vectorization_mode=mode, split="test")
    try:
        obs, _ = envs.reset(seed=0)
        assert obs.shape == (2, 7, 58)
        for _ in range(3):
            obs, r, term, trunc, infos = envs.step(envs.action_space.sample())
        assert r.shape == (2,) and not term.any() and not trunc.any() and np.all(np.isfinite(r))
    finally:
        envs.close()


def test_splits_are_disjoint_and_a_date_outside_the_split_is_an_error(summer):
    sets = {s: set(twin.env.split_days(summer, s)) for s in twin.env.SPLITS}
    assert sets["train"] and sets["validation"] and sets["test"]
    assert not (sets["train"] & sets["validation"] or sets["train"] & sets["test"] or sets["validation"] & sets["test"])
    assert len(sets["validation"]) == 5 and max(sets["train"]) < min(sets["validation"]) < min(sets["test"])
    env = MicrogridEnv(summer)
    with pytest.raises(ValueError, match="not a start day of the train split"):
        env.reset(options={"date": summer.test_days[0]})
    with pytest.raises(ValueError, match="not a start day of the train split"):
        env.reset(options={"date": "2019-01-01"})
    with pytest.raises(ValueError, match="not a start day of the train split"):
        env.reset(options={"date": summer.validation_days[0]})
    with pytest.raises(ValueError, match="unknown reset option"):
        env.reset(options={"day": summer.train_days[0]})
    _, info = MicrogridEnv(summer, split="validation").reset(options={"date": "2024-05-13"})
    assert info["date"] == "2024-05-13"
    # an episode of three days cannot start on the last two days of its split
    with pytest.raises(ValueError, match="starts from"):
        MicrogridEnv(summer, split="test", episode_days=3).reset(options={"date": summer.test_days[-2]})
    with pytest.raises(ValueError, match="episode_days"):
        MicrogridEnv(summer, split="test", episode_days=13)
    with pytest.raises(ValueError, match="unknown task option"):
        MicrogridEnv(summer, comfort_weight=3.0)
    rng = np.random.default_rng(0)
    env.reset(seed=1)
    seen = set()
    for _ in range(30):
        seen.add(env.reset(seed=int(rng.integers(1 << 30)))[1]["date"])
    assert {dt.date.fromisoformat(d) for d in seen} <= sets["train"]


def test_the_neutral_action_starts_no_generator(summer):
    """Zeros on a day with the grid up: the generator stays off, no fuel, airflows at mid-range."""
    env = MicrogridEnv(summer, split="test", randomize_initial=False)
    env.reset(options={"date": summer.test_days[0]})
    fuel, dg = 0.0, 0.0
    for _ in range(48):
        _, _, _, trunc, info = env.step(np.zeros(env.action_space.shape, np.float32))
        fuel += info["dg_fuel_l"]
        dg = max(dg, info["dg_kw"], info["dg_setpoint_kw"])
        assert info["battery_command_kw"] == 0.0
    assert trunc and fuel == 0.0 and dg == 0.0
    p = summer.params.hvac
    assert_allclose(info["flow_kg_s"], 0.5 * (p.flow_lo + p.flow_hi), rtol=1e-12)


def test_multi_day_episodes_carry_the_state_across_midnight(summer):
    env = MicrogridEnv(summer, split="test", episode_days=2, randomize_initial=False)
    obs, _ = env.reset(options={"date": summer.test_days[0]})
    a = np.full(env.action_space.shape, 0.3, np.float32)
    for k in range(96):
        obs, _, _, trunc, info = env.step(a)
        if k == 47:  # midnight: the episode goes on with the plant's state, on the next test day
            assert not trunc and info["date"] == "2024-05-21" and info["slot"] == 0
            t_midnight, soc_midnight = info["zone_temperature_c"], info["soc"]
            assert_allclose(env.unwrapped.core.state.zone_temperature_c[0], t_midnight, rtol=0)
            assert_allclose(env.unwrapped.core.state.soc[0], soc_midnight, rtol=0)
            # the observation's own-zone temperature is that state, normalised (T - 25) / 5
            assert_allclose(obs[:, 2], (t_midnight - 25.0) / 5.0, rtol=1e-6)
    assert trunc and info["episode"]["l"] == 96 and info["date"] == "2024-05-22"


def test_physical_and_normalised_observations(summer):
    """The same state seen both ways: x_normalised = (x - ref) / scale for every column (SOC: 2 SOC - 1)."""
    envs = [MicrogridEnv(summer, split="test", randomize_initial=False, normalize=v) for v in (True, False)]
    obs = [e.reset(options={"date": summer.test_days[0]})[0] for e in envs]
    task = envs[0].task
    assert_allclose(obs[0], (obs[1] - task.ref) / task.scale, rtol=1e-5, atol=1e-6)
    assert_allclose(obs[1][:, 0], summer.initial.soc, rtol=1e-6)
    assert_allclose(obs[0][:, 0], 2 * summer.initial.soc - 1, rtol=1e-6)
    assert_allclose(obs[1][0, 2:9], summer.initial.zone_temperature_c, rtol=1e-6)


def rollout(seed):
    env = MicrogridEnv("kolkata-summer")
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(0)
    out, rewards = [obs], []
    for _ in range(48):
        obs, r, _, _, _ = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        out.append(obs)
        rewards.append(r)
    return np.array(out), np.array(rewards)


def test_same_seed_same_trajectory():
    a, ra = rollout(5)
    b, rb = rollout(5)
    c, _ = rollout(6)
    assert_allclose(a, b, rtol=0)
    assert_allclose(ra, rb, rtol=0)
    assert not np.allclose(a, c)


def test_vector_env_matches_single_envs_and_resets_together(summer):
    venv = MicrogridVectorEnv(3, summer, split="test")
    dates = [str(d) for d in summer.test_days[:3]]
    obs, info = venv.reset(seed=1, options={"date": dates})
    assert obs.shape == (3, 7, 58) and list(info["date"]) == dates
    rng = np.random.default_rng(2)
    actions = rng.uniform(-1, 1, (48, 3, 7, 2))
    singles = [MicrogridEnv(summer, split="test") for _ in range(3)]
    for e, d in zip(singles, dates, strict=True):
        e.reset(options={"date": d})
    for k in range(48):
        obs, r, term, trunc, infos = venv.step(actions[k])
        for b, e in enumerate(singles):
            o1, r1, _, t1, i1 = e.step(actions[k, b])
            ref = infos["final_obs"][b] if trunc[b] else obs[b]
            assert_allclose(ref, o1, rtol=1e-5, atol=1e-6)
            assert_allclose(r[b], r1, rtol=1e-9)
            assert_allclose(infos["agent_rewards"][b].sum(), r1, rtol=1e-9)
            assert_allclose(infos["total_cost_rs"][b], i1["total_cost_rs"], rtol=1e-12)
        assert infos["_total_cost_rs"].all() and not term.any()
    assert trunc.all() and infos["_final_obs"].all()
    ep = infos["final_info"]["episode"]
    assert_allclose(ep["l"], 48) and ep["r"].shape == (3,)
    # the same step reset the buildings: the observation returned is a new episode's first
    assert venv.core.slot == 0 and venv.core.day == 0


def test_zone_rewards_share_the_cost_and_keep_each_zones_discomfort(summer):
    """env reward, zone layout: -(total cost / n + W discomfort_i) x scale per zone, plus the shaping
    split equally; without shaping the building's reward is -(total cost + W tdis) x scale."""
    env = MicrogridEnv(summer, split="test", randomize_initial=False, soc_shaping=False)
    env.reset(options={"date": summer.test_days[0]})
    for _ in range(30):
        _, r, _, _, info = env.step(np.full(env.action_space.shape, -0.8, np.float32))
    w, scale = 40.0, 0.05
    assert_allclose(info["agent_rewards"], -(info["total_cost_rs"] / 7 + w * info["discomfort_kh"]) * scale,
                    rtol=1e-12)
    assert_allclose(r, -(info["total_cost_rs"] + w * info["discomfort_kh"].sum()) * scale, rtol=1e-12)
    assert info["discomfort_kh"].sum() > 0  # zones warm at low airflow: the discomfort term is exercised
