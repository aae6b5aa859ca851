"""Combo's eMPC planned within the island's energy budget (task option ``empc_island_budget``;
``controllers.mpc.HvacEmpc(island_budget=True)``): the budget is what the battery can carry of the announced
outage beside its non-HVAC need, the eMPC weighs HVAC energy beyond it at the generator's fuel cost, and with no
outage in its horizon it plans as without the option."""

import datetime as dt

import numpy as np
import pytest
from numpy.testing import assert_allclose

from controllers.policy import combo_empc
from twin.dispatch import curtailed_flows, outage_reserve_soc, usable_kwh
from twin.env import MicrogridEnv
from twin.scenario import load_scenario
from twin.tasks import Context


@pytest.fixture(scope="module")
def outage():
    return load_scenario("kolkata-outage")


def test_the_island_budget_is_the_batterys_usable_energy_less_the_outages_non_hvac_need(outage):
    env = MicrogridEnv(outage, split="test", task="combo", outage_reserve=True, empc_island_budget=True,
                       empc_factory=combo_empc)
    task, core = env.core.task, env.core
    exo = np.concatenate([core._exo_rows([dt.date(2024, 5, 22)], 32),   # 16:00, islanded (15:00-19:00)
                          core._exo_rows([dt.date(2024, 5, 22)], 24),   # 12:00, 3 h before it
                          core._exo_rows([dt.date(2024, 5, 22)], 24),
                          core._exo_rows([dt.date(2024, 5, 21)], 24)])  # no outage ahead
    soc = np.array([0.9, 0.2, 0.95, 0.9])
    ctx = Context(np.full((4, 7), 25.0), soc, np.array([8.0, 8.0, 0.0, 8.0]), exo)
    got = task.island_budget_kwh(ctx)
    base = exo[:, -9]  # the outage's need with the HVAC off
    assert base[0] > 0 and base[0] < base[1]  # 3 h of it left at 16:00, all 4 h at noon
    # islanded: the battery's usable energy now, less the rest of the outage's non-HVAC need
    assert_allclose(got[0], usable_kwh(0.9, task.params) - base[0], rtol=1e-12)
    # ahead of it at SOC 0.2: what the reserve will hold when it starts (the need with the HVAC at 8 kW)
    need = task._outage(ctx)[1][1]
    target = outage_reserve_soc(np.zeros(1), np.array([need]), task.params, 7.5)[0]
    assert target > 0.5
    assert_allclose(got[1], usable_kwh(target, task.params) - base[1], rtol=1e-12)
    # the HVAC off last slot: a reserve below SOC 0.95, so the battery's own SOC counts
    assert outage_reserve_soc(np.zeros(1), task._outage(ctx)[1][2:3], task.params, 7.5)[0] < 0.9
    assert_allclose(got[2], usable_kwh(0.95, task.params) - base[2], rtol=1e-12)
    assert got[3] == 0.0


def _islanded_run(sc, **options):
    env = MicrogridEnv(sc, split="test", task="combo", outage_reserve=True, empc_factory=combo_empc, **options)
    env.reset(options={"date": "2024-05-22"})
    action = np.zeros(env.action_space.shape, np.float32)
    action[1] = 1.0  # the eMPC's comfort weight at its top (0.9): it would cool through the outage
    rows = []
    for _ in range(48):
        _, _, _, trunc, info = env.step(action)
        rows.append([info["hvac_kw"], info["dg_fuel_l"], info["soc"], *np.ravel(info["flow_kg_s"])])
        if trunc:
            break
    return np.array(rows, float)


@pytest.mark.slow
def test_the_budgeted_empc_saves_its_cooling_for_what_the_battery_carries(outage):
    without = _islanded_run(outage)
    with_ = _islanded_run(outage, empc_island_budget=True)
    out = slice(30, 38)  # 15:00-19:00
    assert without[out, 1].sum() > 0  # the kWh eMPC at w_c 0.9 cools through the outage: the set runs
    # with the budget (about 10 kWh of HVAC here), what it plans beyond it weighs as the generator's fuel: it
    # lets the zones drift first and cools less (the comfort weight at 0.9 still buys some fuel)
    assert with_[out, 1].sum() < 0.6 * without[out, 1].sum()
    assert with_[out, 0].sum() < 0.8 * without[out, 0].sum()
    assert np.all(with_[30:32, 0] < 0.5) and np.all(without[30:32, 0] > 10.0)
    # before 09:00 the outage is beyond the eMPC's 6 h horizon: it plans as without the option
    assert_allclose(with_[:18, 3:], without[:18, 3:], rtol=0, atol=1e-4)  # to the QP solver's tolerance


def test_an_island_budget_is_a_finite_number_of_kwh():
    from controllers.mpc import HvacEmpc

    e = HvacEmpc(island_budget=True)
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="island budget"):
            e.set_island_budget(bad)


def test_with_a_planned_budget_the_generator_spares_the_battery_only_for_the_non_hvac_need(outage):
    from drl_fakes import FakeEmpc

    ctxs = {}
    for on in (False, True):
        env = MicrogridEnv(outage, split="test", task="combo", outage_reserve=True, empc_island_budget=on,
                           empc_factory=lambda cfg: FakeEmpc(cfg))
        task, core = env.core.task, env.core
        exo = np.concatenate([core._exo_rows([dt.date(2024, 5, 22)], k) for k in (37, 37, 35)])
        # 18:30, the outage's last slot, SOC 0.28: 6.6 kWh left, short of the slot at the last slot's 10 kW of
        # HVAC (7.3 kWh), enough for its non-HVAC need (2.3 kWh); SOC 0.06: short of even that; 17:30 at SOC
        # 0.28: short of the non-HVAC need of the outage's last 1.5 h (9.7 kWh)
        ctx = Context(np.full((3, 7), 25.0), np.array([0.28, 0.06, 0.28]), np.full(3, 10.0), exo)
        # airflows that draw 5 kW: a net load above the set's 7.5 kW minimum, within the battery's power
        flow = curtailed_flows(np.tile(task.flow_hi, (3, 1)), task.flow_lo, np.full(3, 5.0), task._hvac_kw_of(ctx))
        ctxs[on] = task._generator_kw(flow, ctx)
    assert ctxs[False][0] > 0.0  # without: the SOC is below 0.3 and the battery cannot carry that: spared
    assert ctxs[True][0] == 0.0  # planned within its budget, the HVAC will not ask that: the battery carries it
    assert np.all(ctxs[True][1:] > 0.0) and np.all(ctxs[False][1:] > 0.0)
