"""Domain randomisation over the building family: the family's splits, the environment's draw of a
building per episode and environment, and a batch of different buildings stepped each with its own
parameters (against a single-building run of each)."""

import datetime as dt
import json

import numpy as np
import pytest
from numpy.testing import assert_allclose

from twin.env import MicrogridEnv, MicrogridVectorEnv
from twin.family import FAMILY_SEED, FAMILY_SPLITS, family_member, family_split, split_members
from twin.plant import Command, PlantState, step_buildings, step_slot
from twin.scenario import load_scenario, scenario_from_dict
from twin.tasks import TaskConfig
from twin.world import World


@pytest.fixture(scope="module")
def short():
    """kolkata-summer with 4 training days and 1 validation day (the environment's tables build fast)."""
    sc = load_scenario("kolkata-summer")
    raw = {k: (dict(v) if isinstance(v, dict) else v) for k, v in sc.raw.items()}
    raw["days"] = {"train": {"start": "2024-04-01", "end": "2024-04-05"}, "validation": 1,
                   "test": {"start": "2024-05-20", "end": "2024-05-21"}}
    return scenario_from_dict(raw, name="short", source=sc.source)


def _index(name: str) -> int:
    head, _, idx = name.rpartition(".")
    assert head.endswith(f"@family{FAMILY_SEED}"), name
    return int(idx)


def test_family_splits_are_disjoint_and_documented_sizes():
    tr, va, ho = (set(family_split(s)) for s in ("train", "validation", "held-out"))
    assert (len(tr), len(va), len(ho)) == (24, 3, 4)
    assert not (tr & va) and not (tr & ho) and not (va & ho)
    with pytest.raises(ValueError, match="family split must be one of"):
        family_split("test")


def test_split_members_are_the_family_members_of_their_indices(short):
    got = split_members(short, "held-out")
    assert [_index(m.name) for m in got] == list(FAMILY_SPLITS["held-out"])
    want = family_member(short, FAMILY_SEED, FAMILY_SPLITS["held-out"][0])
    assert got[0].params.building == want.params.building
    assert got[0].params.building != short.params.building  # a member is not the default building


def test_randomisation_draws_training_members_only_and_differs_across_envs_and_episodes(short):
    env = MicrogridVectorEnv(8, short, buildings="train")
    names = [env.core.buildings[i].scenario.name for i in range(len(env.core.buildings))]
    assert sorted(_index(n) for n in names) == list(FAMILY_SPLITS["train"])
    seen, per_reset = set(), []
    _, info = env.reset(seed=4)
    a = np.zeros((8,) + env.single_action_space.shape)
    for _ in range(3):  # three episodes: the first reset, then two autoresets at the ends of days
        drawn = [_index(n) for n in info["building"]]
        per_reset.append(tuple(drawn))
        seen |= set(drawn)
        assert len(set(drawn)) > 1  # the environments of one batch hold different buildings
        for _ in range(env.core.spd):
            _, _, _, trunc, info = env.step(a)
        assert trunc.all()
        info = {"building": env.core.building_names()}
    assert seen <= set(FAMILY_SPLITS["train"])
    assert not seen & (set(FAMILY_SPLITS["validation"]) | set(FAMILY_SPLITS["held-out"]))
    assert len(set(per_reset)) == 3  # each episode draws again
    # deterministic given the seed
    again = MicrogridVectorEnv(8, short, buildings="train")
    _, info2 = again.reset(seed=4)
    assert tuple(_index(n) for n in info2["building"]) == per_reset[0]


def test_trainer_env_trains_on_train_members_and_selects_on_validation_members(short):
    from controllers.runs import make_envs, validation_buildings
    from twin.tasks import TaskConfig

    val = validation_buildings(short, "train")
    assert [_index(s.name) for s in val] == list(FAMILY_SPLITS["validation"])
    assert validation_buildings(short, None) == [short]
    envs = make_envs(short, 2, TaskConfig(), buildings="train")
    trained = {_index(b.scenario.name) for b in envs.unwrapped.core.buildings}
    assert trained == set(FAMILY_SPLITS["train"])
    assert not trained & set(FAMILY_SPLITS["held-out"])


def test_a_batch_of_two_buildings_steps_each_with_its_own_parameters(short):
    a, b = family_member(short, FAMILY_SEED, 0), family_member(short, FAMILY_SEED, 1)
    day = dt.date(2024, 4, 2)
    venv = MicrogridVectorEnv(2, short, buildings=[a, b], randomize_initial=False)
    obs, info = venv.reset(seed=0, options={"building": [0, 1], "date": [day, day]})
    assert list(info["building"]) == [a.name, b.name]
    singles = [MicrogridEnv(m, randomize_initial=False) for m in (a, b)]
    sobs = [e.reset(seed=0, options={"date": day})[0] for e in singles]
    rng = np.random.default_rng(7)
    costs = np.zeros(2)
    for _ in range(venv.core.spd):
        for i in range(2):
            assert_allclose(obs[i], sobs[i], rtol=1e-12, atol=1e-9)
        act = rng.uniform(-1, 1, (2,) + venv.single_action_space.shape)
        obs, rew, _, _, infos = venv.step(act)
        for i, e in enumerate(singles):
            sobs[i], r, _, _, sinfo = e.step(act[i])
            assert_allclose(rew[i], r, rtol=1e-12, atol=1e-9)
            assert_allclose(infos["zone_temperature_c"][i], sinfo["zone_temperature_c"], rtol=1e-12)
            assert_allclose(infos["total_cost_rs"][i], sinfo["total_cost_rs"], rtol=1e-12, atol=1e-12)
            costs[i] += sinfo["total_cost_rs"]
    assert abs(costs[0] - costs[1]) > 1.0  # the two buildings do differ under the same actions


def test_step_buildings_matches_step_slot_per_building(short):
    a, b = family_member(short, FAMILY_SEED, 2), family_member(short, FAMILY_SEED, 3)
    day, n = dt.date(2024, 4, 3), short.n_zones
    rng = np.random.default_rng(1)
    state = PlantState(rng.uniform(24, 29, (3, n)), rng.uniform(0.3, 0.8, 3), np.zeros(3))
    hv = short.params.hvac
    cmd = Command(rng.uniform(0, 1, (3, n)) * np.asarray(hv.flow_hi), rng.uniform(-20, 20, 3), np.zeros(3))
    rows_a, rows_b = np.array([0, 2]), np.array([1])
    slot = 26
    ia = World(a).slot_inputs([day, day], slot)
    ib = World(b).slot_inputs([day], slot)
    st, res = step_buildings([(a.params, rows_a, ia), (b.params, rows_b, ib)], state, cmd)
    for params, rows, inputs in ((a.params, rows_a, ia), (b.params, rows_b, ib)):
        sub = PlantState(state.zone_temperature_c[rows], state.soc[rows], state.dg_power_kw[rows])
        s1, r1 = step_slot(params, sub, Command(cmd.flow_kg_s[rows], cmd.battery_kw[rows], cmd.dg_kw[rows]), inputs)
        assert_allclose(st.zone_temperature_c[rows], s1.zone_temperature_c, rtol=1e-13)
        assert_allclose(st.soc[rows], s1.soc, rtol=1e-13)
        assert_allclose(res.total_cost_rs[rows], r1.total_cost_rs, rtol=1e-13)
        assert_allclose(res.hvac_kw[rows], r1.hvac_kw, rtol=1e-13)
    with pytest.raises(ValueError, match="partition the batch of 3"):
        step_buildings([(a.params, rows_a, ia)], state, cmd)


def test_buildings_option_refuses_bad_values(short):
    with pytest.raises(ValueError, match="buildings must be a family split"):
        MicrogridVectorEnv(2, short, buildings="test")
    with pytest.raises(ValueError, match="task 'combo'"):
        MicrogridVectorEnv(2, short, buildings=[short, family_member(short, 0, 0)], task="combo",
                           empc_factory=lambda cfg: None)
    env = MicrogridVectorEnv(2, short, buildings=[short, family_member(short, 0, 0)])
    with pytest.raises(ValueError, match=r"options\['building'\] must be 2 indices in \[0, 2\)"):
        env.reset(seed=0, options={"building": [0, 5]})


def test_with_model_keeps_a_members_record(short):
    m = family_member(short, FAMILY_SEED, 5)
    told = m.with_model({"capacitance_scale": 0.5})
    assert told.raw["family"] == m.raw["family"]
    assert told.params == m.params and told.model_params.building != m.params.building


SHORT_TOML = """name = "short"
extends = "kolkata-summer"
[days]
train = { start = "2024-04-01", end = "2024-04-04" }
validation = 1
test = { start = "2024-05-20", end = "2024-05-20" }
"""


@pytest.mark.slow
def test_family_training_is_deterministic_and_selects_on_the_validation_members(tmp_path):
    """Two tiny trainings over the family's training members with one seed write the same actor.pt; the
    selection's KPIs are the mean over the family's validation members, not the default building's."""
    from controllers.runs import evaluate_actor, run_train

    path = tmp_path / "short.toml"
    path.write_text(SHORT_TOML)
    kw = dict(num_envs=2, learning_starts=64, batch_size=32, hidden=32, validation=True, eval_every=2,
              updates_per_step=1, buildings="train")
    a = run_train("ddpg", str(path), episodes=2, seed=3, out=str(tmp_path / "a"), test_days=1, **kw)
    b = run_train("ddpg", str(path), episodes=2, seed=3, out=str(tmp_path / "b"), test_days=1, **kw)
    assert [r["return"] for r in a["run"].episodes] == [r["return"] for r in b["run"].episodes]
    assert (tmp_path / "a" / "actor.pt").read_bytes() == (tmp_path / "b" / "actor.pt").read_bytes()
    sc = load_scenario(str(path))
    cfg = TaskConfig(**json.loads((tmp_path / "a" / "config.json").read_text())["task"])
    per = [evaluate_actor(a["actor"], cfg, m, sc.validation_days, seed=3)[0]["total_cost_rs"]
           for m in split_members(sc, "validation")]
    own = evaluate_actor(a["actor"], cfg, sc, sc.validation_days, seed=3)[0]["total_cost_rs"]
    assert_allclose(a["validation_kpis"]["total_cost_rs"], np.mean(per), rtol=1e-12)
    assert abs(own - np.mean(per)) > 1.0


SHORT_OUTAGE_TOML = """name = "short-outage"
extends = "kolkata-outage"
[days]
train = { start = "2024-04-06", end = "2024-04-10" }
validation = 1
test = { start = "2024-05-20", end = "2024-05-20" }
"""


def _member_index(name: str) -> int:
    return int(name.rpartition(".")[2])


def test_seasons_draw_the_same_family_around_each_seasons_plant_on_its_own_days(short):
    """``seasons``: the family's training members around each season's plant (the same buildings, that
    season's days and outages), selected on each one's validation members on its own validation days."""
    from controllers import runs

    outage = scenario_from_dict({**load_scenario("kolkata-outage").raw,
                                 "days": {"train": {"start": "2024-04-06", "end": "2024-04-10"}, "validation": 1,
                                          "test": {"start": "2024-05-20", "end": "2024-05-20"}}},
                                name="short-outage", source=short.source)
    pool = runs.training_buildings(short, "train", (short, outage))
    n = len(FAMILY_SPLITS["train"])
    assert len(pool) == 2 * n
    assert [m.name.partition("@")[0] for m in pool] == ["short"] * n + ["short-outage"] * n
    for a, b in zip(pool[:n], pool[n:], strict=True):  # the same building in each season
        assert _member_index(a.name) == _member_index(b.name)
        assert a.raw["family"]["factors"] == b.raw["family"]["factors"]
        assert a.train_days == short.train_days and b.train_days == outage.train_days
        assert not a.outages and b.outages
    env = runs.make_envs(short, 2, TaskConfig(), buildings=pool)
    assert {tuple(bl.days) for bl in env.unwrapped.core.buildings} == {short.train_days, outage.train_days}
    assert runs.training_buildings(short, "train") == "train" and runs.training_buildings(short, None) is None
    with pytest.raises(ValueError, match="seasons"):
        runs.training_buildings(short, None, (short, outage))
    with pytest.raises(ValueError, match=r"seasons \['short', 'short-outage'\] needs buildings='train'"):
        runs.validation_buildings(short, None, ("short", "short-outage"))
    assert runs.validation_buildings(short, None) == [short]

    val = runs.validation_buildings(short, "train", (short, outage))
    assert [(_member_index(m.name), m.validation_days) for m in val] == \
        [(i, sc.validation_days) for sc in (short, outage) for i in FAMILY_SPLITS["validation"]]
    seen = []

    def fake(actor, task_cfg, sc, dates, **kw):  # each building on its own season's validation days
        seen.append((sc.name, tuple(dates)))
        return {"total_cost_rs": float(dates[0].month * 100 + dates[0].day + _member_index(sc.name))}, None

    import unittest.mock

    with unittest.mock.patch.object(runs, "evaluate_actor", fake):
        kpis = runs.evaluate_buildings(None, TaskConfig(), val)
    assert seen == [(m.name, m.validation_days) for m in val]
    assert_allclose(kpis["total_cost_rs"], np.mean([m.validation_days[0].month * 100 + m.validation_days[0].day
                                                    + _member_index(m.name) for m in val]))


@pytest.mark.slow
def test_a_tiny_training_over_seasons_has_the_outage_reserve_and_selects_over_every_season(tmp_path):
    from controllers.runs import evaluate_actor, run_train

    (tmp_path / "short.toml").write_text(SHORT_TOML)
    (tmp_path / "short-outage.toml").write_text(SHORT_OUTAGE_TOML)
    seasons = (str(tmp_path / "short.toml"), str(tmp_path / "short-outage.toml"))
    a = run_train("ddpg", seasons[0], episodes=2, seed=3, out=str(tmp_path / "a"), test_days=0, num_envs=2,
                  learning_starts=64, batch_size=32, hidden=32, validation=True, eval_every=2, updates_per_step=1,
                  buildings="train", seasons=seasons)
    hp = json.loads((tmp_path / "a" / "hyperparameters.json").read_text())
    assert hp["seasons"] == list(seasons)
    assert hp["task"]["outage_reserve"] is True  # one season announces outages
    assert hp["task"]["outage_features"] is False and a["actor"].net[0].in_features == 58  # Combo's only
    cfg = TaskConfig(**json.loads((tmp_path / "a" / "config.json").read_text())["task"])
    per = []
    for path in seasons:
        sc = load_scenario(path)
        per += [evaluate_actor(a["actor"], cfg, m, sc.validation_days, seed=3)[0]["total_cost_rs"]
                for m in split_members(sc, "validation")]
    assert_allclose(a["validation_kpis"]["total_cost_rs"], np.mean(per), rtol=1e-12)
    assert sorted(a["validation_dates"]) == sorted(m.name for p in seasons
                                                   for m in split_members(load_scenario(p), "validation"))
