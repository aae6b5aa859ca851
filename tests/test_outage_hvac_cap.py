"""The islanded HVAC cap (task option ``outage_hvac_cap``, twin/tasks.py; twin/dispatch.py's
:func:`curtailed_flows`): islanded, the airflows are scaled towards their minimum so that the HVAC stays within
what the battery can deliver this slot (``power``) and what its usable energy carries to the announced outage's
end (``energy``); with the grid up, and with ``none``, the airflows pass unchanged."""

import datetime as dt

import numpy as np
import pytest
from numpy.testing import assert_allclose

from twin.dispatch import curtailed_flows, deliverable_kw, usable_kwh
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
    env = MicrogridEnv(sc, split="test", outage_reserve=True, **options)
    env.reset(options={"date": date})
    action = np.zeros(env.action_space.shape, np.float32)
    action[:, 1] = 1.0  # every zone at full airflow all day, the battery neutral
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
