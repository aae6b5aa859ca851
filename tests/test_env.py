import gymnasium as gym
import numpy as np
from gymnasium.utils.env_checker import check_env
from numpy.testing import assert_allclose

import twin.env  # noqa: F401  (registers the ids)
from twin.env import ActionMap, MicrogridEnv, MicrogridVectorEnv


def test_check_env_passes():
    env = MicrogridEnv("kolkata-summer")
    check_env(env, skip_render_check=True)


def test_registered_ids_and_truncation_at_day_end():
    env = gym.make("cotwin/Microgrid-v0")
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    steps, term, trunc = 0, False, False
    while not (term or trunc):
        obs, r, term, trunc, info = env.step(env.action_space.sample())
        steps += 1
        assert np.isfinite(r)
    assert steps == 48 and trunc and not term
    paper = gym.make("cotwin/MicrogridPaper-v0")
    paper.reset(seed=0)


def rollout(seed):
    env = MicrogridEnv("kolkata-summer")
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(0)
    out = [obs]
    rewards = []
    for _ in range(48):
        obs, r, _, _, _ = env.step(rng.uniform(-1, 1, env.action_space.shape).astype(np.float32))
        out.append(obs)
        rewards.append(r)
    return np.array(out), np.array(rewards)


def test_same_seed_same_trajectory():
    a, ra = rollout(5)
    b, rb = rollout(5)
    c, _ = rollout(6)
    assert_allclose(a, b)
    assert_allclose(ra, rb)
    assert not np.allclose(a, c)


def test_action_map_round_trip(summer):
    am = ActionMap(summer)
    a = np.array([0.5, -0.2] + [0.1 * k - 0.3 for k in range(7)])
    cmd = am.to_command(a)
    back = am.from_command(cmd.flow_kg_s[0], cmd.battery_kw[0], cmd.dg_kw[0])
    assert_allclose(back, a, atol=1e-12)
    # NaN actions never reach the plant
    cmd = am.to_command(np.full(9, np.nan))
    assert np.all(np.isfinite(cmd.flow_kg_s))


def test_vector_env_matches_single_envs_and_resets_together(summer):
    venv = MicrogridVectorEnv(3, summer, randomize_initial=False)
    obs, info = venv.reset(seed=1)
    assert obs.shape == (3, venv.single_observation_space.shape[0])
    total = 0
    for _ in range(48):
        obs, r, term, trunc, infos = venv.step(np.zeros((3, 9)))
        total += 1
        assert r.shape == (3,) and not term.any()
    assert trunc.all() and "final_obs" in infos
    # the batch follows the same physics as a single building on the same date
    env = MicrogridEnv(summer, randomize_initial=False)
    venv2 = MicrogridVectorEnv(2, summer, randomize_initial=False)
    venv2.reset(seed=0)
    d = venv2.core.dates[0]
    env.reset(seed=0, options={"date": d})
    for _ in range(10):
        o1, r1, *_ = env.step(np.zeros(9, np.float32))
        ov, rv, *_ = venv2.step(np.zeros((2, 9)))
    assert_allclose(o1, ov[0], rtol=1e-5)
    assert_allclose(r1, rv[0], rtol=1e-6)
