"""Islanded HVAC. The cap (task option ``outage_hvac_cap``, twin/tasks.py; twin/dispatch.py's
:func:`curtailed_flows`): islanded, the airflows are scaled towards their minimum so that the HVAC stays within
what the battery can deliver this slot (``power``) and what its usable energy carries to the announced outage's
end (``energy``); with the grid up, and with ``none``, the airflows pass unchanged. Combo's eMPC planned within
the island's energy budget (``empc_island_budget``; ``controllers.mpc.HvacEmpc(island_budget=True)``): the
budget is what the battery can carry of the announced outage beside its non-HVAC need, the eMPC weighs HVAC
energy beyond it at the generator's fuel cost, and with no outage in its horizon it plans as without it."""

import datetime as dt

import numpy as np
import pytest
from numpy.testing import assert_allclose

from controllers.policy import combo_empc
from twin.dispatch import curtailed_flows, deliverable_kw, outage_reserve_soc, usable_kwh
from twin.env import MicrogridEnv
from twin.scenario import load_scenario
from twin.tasks import Context, TaskConfig, outage_need_kwh


@pytest.fixture(scope="module")
def outage():
    return load_scenario("kolkata-outage")


def test_curtailed_flows_by_hand():
    def hvac(f):  # 1 kW fixed + 2 kW per kg/s
        return 1.0 + 2.0 * f.sum(axis=1)

    flow = np.array([[1.0, 3.0], [1.0, 3.0], [1.0, 3.0], [1.0, 3.0]])
    lo = np.array([0.5, 0.5])
    cap = np.array([100.0, 5.0, 1.0, 9.0])
    got = curtailed_flows(flow, lo, cap, hvac)
    # within the cap: unchanged; 5 kW: 1 + 2 (1 + s (0.5 + 2.5)) = 5 -> s = 1/3; below the minimum's 3 kW: the
    # minimum; exactly at the cap (9 kW): unchanged
    assert_allclose(got, [[1.0, 3.0], [0.5 + 0.5 / 3, 0.5 + 2.5 / 3], [0.5, 0.5], [1.0, 3.0]], atol=1e-5)
    keep = [0, 1, 3]  # where the minimum fits, the cap holds
    assert np.all(hvac(got)[keep] <= cap[keep] + 1e-9)


def test_battery_energy_and_power_by_hand(params):
    d = (1.0 - 0.0004) ** 0.5  # a slot's self-discharge
    soc = np.array([0.05, 0.25, 0.9])
    assert_allclose(usable_kwh(soc, params), 0.95 * (d * soc * 30.0 - 1.5), rtol=1e-12)
    # SOC 0.9: the 15 kW limit; 0.25: 0.95 x (d x 7.5 - 1.5) kWh in half an hour
    assert_allclose(deliverable_kw(soc, params), [0.0, 0.95 * (d * 7.5 - 1.5) / 0.5, 15.0], atol=1e-9)


def test_the_cap_mode_is_checked():
    with pytest.raises(ValueError, match="outage_hvac_cap.*'always'"):
        TaskConfig(outage_hvac_cap="always")


def test_the_steady_cap_spends_the_battery_to_the_outages_end(outage):
    env = MicrogridEnv(outage, split="test", outage_reserve=True, outage_hvac_cap="energy")
    task = env.core.task
    exo = env.core._exo_rows([dt.date(2024, 5, 22)] * 3, 34)  # 17:00; islanded 15:00-19:00: 2 h to go
    soc = np.array([0.9, 0.6, 0.05])
    steady, now = task.islanded_hvac_cap_kw(Context(np.full((3, 7), 25.0), soc, np.zeros(3), exo))
    tab = exo[:, -10:]  # slots to the outage, then its need with the HVAC at 0, 2, ... 30 kW
    # SOC 0.9 and 0.6: the battery's usable energy is the rest of the outage's need at the steady HVAC power
    assert_allclose(outage_need_kwh(tab[:2], steady[:2]), usable_kwh(soc, task.params)[:2], rtol=1e-9)
    assert steady[0] > steady[1] > 0.0 and steady[2] == 0.0  # an empty battery carries no HVAC
    base = exo[:, 6] - exo[:, 7]  # non-HVAC load less PV now
    assert_allclose(now, np.maximum(deliverable_kw(soc, task.params) - base, 0.0), rtol=1e-12)
    assert now[0] == pytest.approx(15.0 - base[0]) and now[2] == 0.0


def _day(sc, date, **options):
    """A day of the env with the reserve on and a fixed action: every zone at full airflow, the battery neutral
    (pure); or the eMPC's comfort weight at the top and the battery neutral (``task="combo"``). Rows: [SOC, HVAC
    kW, fuel L, airflows...]."""
    env = MicrogridEnv(sc, split="test", outage_reserve=True, **options)
    env.reset(options={"date": date})
    action = np.zeros(env.action_space.shape, np.float32)
    action[..., 1] = 1.0
    rows = []
    for _ in range(48):
        _, _, _, trunc, info = env.step(action)
        rows.append([info["soc"], info["hvac_kw"], info["dg_fuel_l"], *np.ravel(info["flow_kg_s"])])
        if trunc:
            break
    return np.array(rows, float)


def test_islanded_the_cap_holds_the_hvac_to_the_battery_and_passes_it_with_the_grid_up(outage):
    # 22 May: the grid is out 15:00-19:00 (slots 30-37)
    none = _day(outage, "2024-05-22")
    power = _day(outage, "2024-05-22", outage_hvac_cap="power")
    energy = _day(outage, "2024-05-22", outage_hvac_cap="energy")
    assert none[30:38, 2].sum() > 5.0  # full cooling through the outage empties the battery: the set runs
    assert energy[30:38, 2].sum() == 0.0  # held to its steady budget: no fuel at all
    assert 0.05 <= energy[37, 0] < 0.07  # and the battery is spent by the outage's end
    assert np.all(energy[30:38, 1] < 0.5 * none[30:38, 1])
    assert 0.0 < power[30:38, 2].sum() < none[30:38, 2].sum()  # the power cap alone: less fuel, not none
    # with the grid up the agent's airflows pass, to the bit, in every mode
    for got in (power, energy):
        assert_allclose(got[:30], none[:30], rtol=0, atol=0)
    # a day without an outage: nothing changes
    assert_allclose(_day(outage, "2024-05-21", outage_hvac_cap="energy"), _day(outage, "2024-05-21"), rtol=0, atol=0)


def test_in_a_batch_only_the_islanded_buildings_airflows_are_held(outage):
    env = MicrogridEnv(outage, split="test", outage_reserve=True, outage_hvac_cap="energy")
    task = env.core.task
    up = env.core._exo_rows([dt.date(2024, 5, 21)], 32)  # 16:00, the grid up
    out = env.core._exo_rows([dt.date(2024, 5, 22)], 32)  # 16:00, islanded (15:00-19:00)
    ctx = Context(np.full((2, 7), 26.0), np.array([0.5, 0.5]), np.full(2, 10.0), np.concatenate([up, out]))
    action = np.zeros((2, 7, 2))
    action[:, :, 1] = 1.0  # full airflow
    flow = task.setpoints(action, ctx)[0]
    assert_allclose(flow[0], task.flow_hi, rtol=0, atol=0)  # the grid up: the agent's airflows, to the bit
    assert np.all(flow[1] < 0.5 * task.flow_hi)  # islanded at SOC 0.5 with 3 h to go: held well below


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


@pytest.mark.slow
def test_the_budgeted_empc_saves_its_cooling_for_what_the_battery_carries(outage):
    # the eMPC's comfort weight at its top (0.9): it would cool through the outage
    without = _day(outage, "2024-05-22", task="combo", empc_factory=combo_empc)
    with_ = _day(outage, "2024-05-22", task="combo", empc_factory=combo_empc, empc_island_budget=True)
    out = slice(30, 38)  # 15:00-19:00
    hvac, fuel = 1, 2
    assert without[out, fuel].sum() > 0  # the kWh eMPC at w_c 0.9 cools through the outage: the set runs
    # with the budget (about 10 kWh of HVAC here), what it plans beyond it weighs as the generator's fuel: it
    # lets the zones drift first and cools less (the comfort weight at 0.9 still buys some fuel)
    assert with_[out, fuel].sum() < 0.6 * without[out, fuel].sum()
    assert with_[out, hvac].sum() < 0.8 * without[out, hvac].sum()
    assert np.all(with_[30:32, hvac] < 0.5) and np.all(without[30:32, hvac] > 10.0)
    # before 09:00 the outage is beyond the eMPC's 6 h horizon: it plans as without the option
    assert_allclose(with_[:18, 3:], without[:18, 3:], rtol=0, atol=1e-4)  # to the QP solver's tolerance


def test_the_island_budget_needs_an_empc_that_takes_one(outage):
    from drl_fakes import FakeEmpc

    with pytest.raises(ValueError, match="empc_island_budget.*FakeEmpc"):
        MicrogridEnv(outage, split="test", task="combo", empc_island_budget=True,
                     empc_factory=lambda cfg: FakeEmpc(cfg)).reset(options={"date": "2024-05-22"})


def test_an_island_budget_is_a_finite_number_of_kwh():
    from controllers.mpc import HvacEmpc

    e = HvacEmpc(island_budget=True)
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="island budget"):
            e.set_island_budget(bad)


def test_with_a_planned_budget_the_generator_spares_the_battery_only_for_the_non_hvac_need(outage):
    ctxs = {}
    for on in (False, True):
        env = MicrogridEnv(outage, split="test", task="combo", outage_reserve=True, empc_island_budget=on,
                           empc_factory=combo_empc)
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
