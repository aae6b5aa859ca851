"""The environment is the problem the shipped agents solve: the shipped DDPG rolled out through the
environment over the 12 test days equals ``cotwin simulate --controller ddpg --days 12``, slot by slot."""

import numpy as np
from numpy.testing import assert_allclose

from bridge.cli import run_simulate
from controllers.drl import actor_policy, load_actor, shipped_checkpoint
from twin.env import MicrogridEnv


def test_shipped_ddpg_through_the_env_equals_cotwin_simulate(summer):
    traj, kpis = run_simulate("kolkata-summer", "ddpg", days=12)
    actor, cfg = load_actor(shipped_checkpoint("ddpg", "kolkata-summer"))
    # the checkpoint records the environment's task options it was trained on
    env = MicrogridEnv("kolkata-summer", split="test", episode_days=12, randomize_initial=False, **cfg["task"])
    policy = actor_policy(actor)
    obs, _ = env.reset(options={"date": summer.test_days[0]})
    rows, done = [], False
    while not done:
        obs, _, _, done, info = env.step(policy(obs).reshape(env.action_space.shape))
        rows.append(info)
    assert len(rows) == 12 * 48 == kpis["slots"]
    for key in ("zone_temperature_c", "soc", "battery_kw", "hvac_kw", "grid_import_kw", "total_cost_rs",
                "discomfort_kh", "flow_kg_s", "dg_kw"):
        env_col = np.array([r[key] for r in rows])
        sim_col = traj.zones(key) if np.ndim(rows[0][key]) == 1 else np.asarray(traj[key], float)
        assert_allclose(env_col, sim_col, rtol=1e-9, atol=1e-9, err_msg=key)
    # the slots' total costs sum to the energy cost plus unserved energy (the KPI also credits stored energy)
    assert_allclose(sum(r["total_cost_rs"] for r in rows), kpis["cost_rs"] + kpis["unserved_cost_rs"], rtol=1e-9)
    assert_allclose(sum(r["discomfort_kh"].sum() for r in rows), kpis["tdis_kh"], rtol=1e-9, atol=1e-9)
