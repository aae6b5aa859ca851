"""The outage reserve (twin/dispatch.py, task option ``outage_reserve``): the SOC floor rises ahead of an
announced outage and not otherwise, the generator spares the battery only when it cannot carry the rest of
the outage, and training on a scenario with announced outages turns it on."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from twin.dispatch import generator_rule_kw, outage_reserve_soc, reserve_power_kw
from twin.env import MicrogridEnv
from twin.scenario import load_scenario


@pytest.fixture(scope="module")
def outage():
    return load_scenario("kolkata-outage")


def test_reserve_floor_by_hand(params):
    # 30 kWh, SOC in [0.05, 0.95], 95 % each way; 9.5 kWh needed at the bus: 10 kWh stored above the floor
    need = np.array([9.5, 9.5, 9.5, 9.5, 100.0, 0.0])
    n = np.array([0.0, 2.0, 10.0, np.inf, 0.0, 0.0])
    got = outage_reserve_soc(n, need, params, 7.5)
    res = 0.05 + 10.0 / 30.0
    # 2 slots ahead: 2 x 0.5 h x 0.95 x 7.5 kW / 30 kWh = 0.2375 lower; 10 slots: below the battery's floor;
    # none announced: the floor; a need beyond the battery: full; nothing needed: the floor
    assert_allclose(got, [res, res - 0.2375, 0.05, 0.05, 0.95, 0.05], rtol=1e-12)


def test_reserve_power_by_hand(params):
    d = (1.0 - 0.0004) ** 0.5  # self-discharge over the slot
    soc = np.array([0.30, 0.90, 0.10])
    floor = np.array([0.50, 0.50, 0.95])
    got = reserve_power_kw(soc, floor, params)
    charge = (0.50 * 30 - d * 0.30 * 30) / (0.95 * 0.5)        # 6 kWh (and self-discharge) in half an hour
    discharge = (0.50 * 30 - d * 0.90 * 30) * 0.95 / 0.5       # down to the floor, delivered at the bus
    assert_allclose(got, [charge, discharge, 15.0], rtol=1e-12)  # far below the floor: the charge limit
    assert got[0] > 12.0 and got[1] < -20.0


def test_generator_spares_the_battery_only_when_it_cannot_carry_the_outage(params):
    soc = np.array([0.25, 0.25, 0.25])
    grid = np.array([False, False, True])
    net = np.array([8.0, 8.0, 8.0])
    # SOC 0.25 holds 0.2 x 30 x 0.95 = 5.7 kWh at the bus above its floor
    got = generator_rule_kw(soc, grid, net, params, need_kwh=np.array([5.0, 6.0, 6.0]))
    assert_allclose(got, [0.0, 8.0, 0.0])  # carries 5 kWh to the end; cannot carry 6: spared; grid up: off
    assert_allclose(generator_rule_kw(soc, grid, net, params), [8.0, 8.0, 0.0])  # without the need: spared


def _run(sc, date, **options):
    env = MicrogridEnv(sc, split="test", **options)
    env.reset(options={"date": date})
    action = np.zeros(env.action_space.shape, np.float32)
    action[:, 0] = -1.0  # discharge all the net load it can, all day
    rows = []
    for _ in range(48):
        _, _, _, trunc, info = env.step(action)
        rows.append((info["soc"], info["battery_command_kw"], info["dg_fuel_l"]))
        if trunc:
            break
    return np.array(rows, float)


def test_reserve_rises_before_an_announced_outage_and_not_otherwise(outage):
    # 22 May: the grid is out 15:00-19:00 (slots 30-37); an agent that discharges all day
    off = _run(outage, "2024-05-22")
    on = _run(outage, "2024-05-22", outage_reserve=True)
    assert off[29, 0] < 0.1  # without the reserve the battery is empty when the grid goes out
    assert on[29, 0] > 0.6   # with it the battery holds the 4 h outage's need (the SOC at the end of 14:30-15:00)
    assert on[37, 2] + on[30:37, 2].sum() < off[30:38, 2].sum()  # less fuel through the outage
    # through the outage the reserve is spent: the agent's discharge command (15 kW islanded) passes
    assert_allclose(on[30:38, 1], -15.0, rtol=0, atol=1e-12)
    # in the morning, hours before the floor starts rising, the agent's commands pass unchanged
    assert_allclose(on[:12], off[:12], rtol=0, atol=0)
    # a day with no outage: nothing changes all day
    assert_allclose(_run(outage, "2024-05-21", outage_reserve=True), _run(outage, "2024-05-21"), rtol=0, atol=0)


def test_reserve_reads_the_announcement_not_the_outage(outage):
    unannounced = outage.with_overrides(forecast={"outages_announced": False})
    got = _run(unannounced, "2024-05-22", outage_reserve=True)
    assert got[29, 0] < 0.1  # the same outage, not announced: no reserve (the floor sees forecasts only)


def test_training_on_announced_outages_turns_the_reserve_on(outage):
    from controllers.runs import outage_reserve_default

    assert outage_reserve_default("kolkata-outage") and outage_reserve_default(outage)
    assert not outage_reserve_default("kolkata-summer") and not outage_reserve_default("paper")
    assert not outage_reserve_default(outage.with_overrides(forecast={"outages_announced": False}))


def test_outage_task_defaults_turn_the_reserve_on_everywhere_and_the_combos_outage_options(outage):
    from controllers.runs import outage_task_defaults

    combo = {"task_outage_reserve": True, "task_outage_features": True, "task_empc_island_budget": True,
             "task_outage_hvac_cap": "none"}
    assert outage_task_defaults("combo", ("kolkata-summer", outage)) == combo
    assert outage_task_defaults("combo-priced", (outage,)) == {**combo, "task_outage_hvac_cap": "power"}
    for pure in ("ddpg", "td3"):
        assert outage_task_defaults(pure, (outage,)) == {"task_outage_reserve": True, "task_outage_features": False}
    assert outage_task_defaults("combo", ("kolkata-summer", "paper")) == {}


def test_outage_outlook_and_its_need_by_hand(outage):
    import datetime as dt

    from twin.tasks import Context

    env = MicrogridEnv(outage, split="test", outage_reserve=True)
    task = env.core.task
    exo = env.core._exo_rows([dt.date(2024, 5, 22)] * 3, 0)  # midnight; the outage is 15:00-19:00
    ctx = Context(np.full((3, 7), 25.0), np.full(3, 0.5), np.array([0.0, 20.0, 30.0]), exo)
    n, need = task._outage(ctx)
    assert_allclose(n, 30.0)  # 15 h ahead, in slots
    # with the HVAC at 20 and at 30 kW the load exceeds the PV in every outage slot: 10 kW more for 4 h
    assert_allclose(need[2] - need[1], 40.0, rtol=1e-12)
    assert 0.0 <= need[0] < need[1]
    none = env.core._exo_rows([dt.date(2024, 5, 21)], 0)  # no outage that day nor the next morning
    n0, need0 = task._outage(Context(np.full((1, 7), 25.0), np.full(1, 0.5), np.array([10.0]), none))
    assert np.isinf(n0[0]) and need0[0] == 0.0


@pytest.mark.parametrize("task", [{}, {"layout": "central"}, {"task": "combo"}])
def test_outage_features_add_the_announced_outages_hours_still_to_come_and_change_nothing_else(outage, task):
    """``outage_features``: one last column, the hours of the announced outage still to come (22 May: 15:00-19:00,
    so 4 h from midnight to its start, 3 h at 16:00, none after it; 21 May: none announced, nor the next
    morning); every other column as without it (the agents shipped before it see what they saw)."""
    import datetime as dt

    from drl_fakes import FakeEmpc

    from twin.tasks import Context

    kw = dict(split="test", outage_reserve=True, normalize=False, empc_factory=lambda cfg: FakeEmpc(cfg), **task)
    core = MicrogridEnv(outage, outage_features=True, **kw).core
    with_, without = core.task, MicrogridEnv(outage, **kw).core.task
    with_.reset(4, seed=0)
    without.reset(4, seed=0)
    assert with_.obs_dim == without.obs_dim + 1 and with_.features[-1].unit == "h"
    exo = np.concatenate([core._exo_rows([dt.date(2024, 5, 22)], k) for k in (0, 32, 40)]
                         + [core._exo_rows([dt.date(2024, 5, 21)], 0)])
    ctx = Context(np.full((4, 7), 25.0), np.full(4, 0.5), np.full(4, 5.0), exo)
    a, b = with_.observe(ctx), without.observe(ctx)
    a = a if a.ndim == 3 else a[:, None, :]
    b = b if b.ndim == 3 else b[:, None, :]
    assert_allclose(a[:, :, -1], np.broadcast_to(np.array([[4.0], [3.0], [0.0], [0.0]]), a.shape[:2]))
    assert_allclose(a[:, :, :-1], b)


def test_combos_priced_empc_sees_an_announced_outages_kwh_at_the_fuel_cost(outage):
    from drl_fakes import FakeEmpc

    from twin.diesel import marginal_fuel_cost_rs_per_kwh

    seen = {}

    class Recording(FakeEmpc):
        def act(self, observation, forecast):
            seen.setdefault("price", np.array(forecast.price_rs_per_kwh, float))
            seen.setdefault("grid", np.array(forecast.grid_available, bool))
            return super().act(observation, forecast)

    prices = {}
    for on in (False, True):
        seen.clear()
        env = MicrogridEnv(outage, split="test", task="combo", empc_energy="priced", outage_reserve=on,
                           empc_factory=lambda cfg: Recording(cfg))
        env.reset(options={"date": "2024-05-22"})
        env.step(np.zeros(env.action_space.shape, np.float32))
        prices[on] = seen["price"]
    out = ~seen["grid"]
    assert out.sum() == 8  # 15:00-19:00, seen from midnight
    fuel = marginal_fuel_cost_rs_per_kwh(outage.params.diesel)
    assert fuel > 20.0 and prices[False][out].max() < fuel  # the grid's price is below the fuel's
    assert_allclose(prices[True][out], fuel, rtol=1e-12)
    assert_allclose(prices[True][~out], prices[False][~out], rtol=0, atol=0)


def test_shipped_outage_agents_learned_with_the_reserve_and_the_others_without():
    """The kolkata-outage agents (and the family trained with its season among others) learned with the outage
    reserve, every other agent without; each kolkata-outage agent with the outage options its trainer defaults
    to."""
    import json

    from controllers.drl import CHECKPOINTS

    configs = {p.parent.relative_to(CHECKPOINTS).as_posix(): json.loads(p.read_text())["task"]
               for p in CHECKPOINTS.glob("*/*/config.json")}
    outage = {k for k in configs if k.startswith("kolkata-outage/")}
    assert outage == {f"kolkata-outage/{a}" for a in ("ddpg", "td3", "combo", "combo-priced")}
    seasons = {k for k in configs if k.startswith("family-seasons/")}  # kolkata-outage among their seasons
    assert "family-seasons/ddpg" in seasons
    for k, task in configs.items():
        assert task.get("outage_reserve", False) == (k in outage | seasons), k
    # the kolkata-outage agents learned with what `cotwin train` now defaults to there: they are what it makes
    from controllers.runs import outage_task_defaults

    for k in outage:
        for name, value in outage_task_defaults(k.split("/")[1], ("kolkata-outage",)).items():
            assert configs[k].get(name.removeprefix("task_"), False) == value, (k, name)
