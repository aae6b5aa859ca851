"""Nothing assumes 30-minute slots: the plant, every controller family, the estimator and the environment at
15-minute slots."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from controllers.estimator import ZoneEstimator
from controllers.registry import make_controller
from twin.env import MicrogridEnv
from twin.kpi import compute_kpis
from twin.plant import Command, PlantState, step_slot
from twin.sim import Simulator, simulate
from twin.world import World


@pytest.fixture(scope="module")
def quarter(summer):
    return summer.with_overrides(time={"slot_s": 900})


def test_two_quarter_hours_equal_one_half_hour(summer, quarter):
    """The same command held over two 15-minute slots gives the 30-minute slot's end state and energy."""
    p30, p15 = summer.params, quarter.params
    d = summer.test_days[0]
    w30, w15 = World(summer), World(quarter)
    state = PlantState(np.full((1, 7), 27.0), np.array([0.5]), np.array([0.0]))
    cmd = Command(0.6 * p30.hvac.flow_hi[None, :], np.array([4.0]), np.array([0.0]))
    end30, r30 = step_slot(p30, state, cmd, w30.slot_inputs([d], [26]))
    mid, a = step_slot(p15, state, cmd, w15.slot_inputs([d], [52]))
    end15, b = step_slot(p15, mid, cmd, w15.slot_inputs([d], [53]))
    assert_allclose(end15.zone_temperature_c, end30.zone_temperature_c, rtol=1e-12)
    assert_allclose(end15.soc, end30.soc, rtol=1e-12)
    # energies (prices are the tariff's own at each resolution, so costs may differ)
    for name in ("hvac_kw", "grid_import_kw", "battery_loss_kw", "pv_used_kw"):
        assert_allclose((getattr(a, name) + getattr(b, name)) / 2, getattr(r30, name), rtol=1e-9, err_msg=name)


@pytest.mark.parametrize("name", ["rule", "mpc", "empc", "ddpg"])
def test_controllers_run_a_day_of_quarter_hours(summer, quarter, name):
    traj = simulate(quarter, make_controller(name), days=1)
    assert len(traj) == 96
    k15 = compute_kpis(traj)
    k30 = compute_kpis(simulate(summer, make_controller(name), days=1))
    # the same day's loads: the energy served agrees within a few per cent, the discomfort is no worse
    assert k15["energy_kwh"] == pytest.approx(k30["energy_kwh"], rel=0.05)
    if name == "ddpg":
        # a policy trained at 30-minute slots: at 15 minutes its comfort need not match its own (shipped
        # checkpoint of 2026-12-15: 2.45 against 1.42 K h), but it must still hold the zones better than the
        # rule baseline does at the same slots (about 10 K h)
        assert k15["tdis_kh"] <= compute_kpis(simulate(quarter, make_controller("rule"), days=1))["tdis_kh"]
    else:
        assert k15["tdis_kh"] <= k30["tdis_kh"] + 0.5


def test_a_learners_forecast_features_are_in_hours(summer):
    """The price outlook, the time features and the weather outlook read the forecast by hours: a forecast
    at 15-minute slots that holds each 30-minute value for two slots gives the same look-ahead values (the
    shares of cheaper slots may differ: they count slots)."""
    import dataclasses

    from twin.forecast import Forecaster
    from twin.tasks import price_outlook, time_values, weather_values

    d = summer.test_days[0]
    fc30 = Forecaster(World(summer)).forecast(d, 14, 48)  # 07:00, before the occupied hours
    fc15 = dataclasses.replace(fc30, slot=28, horizon=96, slot_s=900, **{
        f.name: np.repeat(getattr(fc30, f.name), 2, axis=0) for f in dataclasses.fields(fc30)
        if isinstance(getattr(fc30, f.name), np.ndarray)})
    obs = Simulator(summer, [d]).observe()  # its fields are the same in both calls
    w30, w15 = weather_values(obs, fc30), weather_values(obs, fc15)
    assert_allclose(w15, w30, atol=1e-12)  # outdoor in 1, 3 and 6 h, PV over 2 h
    assert not np.allclose(w30[1:4], w30[1], atol=0.05)  # (the outlook is not flat)
    p30, p15 = price_outlook(fc30), price_outlook(fc15)
    assert_allclose(p15[[0, 4, 5, 6, 7]], p30[[0, 4, 5, 6, 7]], atol=1e-12)  # now, 24-h mean, 12-h max/min, 3-h mean
    assert_allclose(p15[8:], p30[8:], atol=1e-12)  # the next 24 h hour by hour
    assert_allclose(time_values(obs, fc15), time_values(obs, fc30), atol=1e-12)  # hours to occupancy, outage


def test_horizons_and_blocking_are_in_hours(quarter):
    mpc = make_controller("mpc")
    mpc.reset(quarter, 0)
    assert mpc.horizon == 96  # 24 h
    steps = list(mpc.problem.steps)
    assert steps[:24] == [1] * 24 and set(steps[24:]) == {4}  # single slots for 6 h, then hours
    empc = make_controller("empc")
    empc.reset(quarter, 0)
    assert empc.horizon == 24  # 6 h
    rule = make_controller("rule")
    rule.reset(quarter, 0)
    assert rule.horizon == 96


def test_estimator_and_env_at_quarter_hours(quarter):
    sim = Simulator(quarter, quarter.test_days[:1])
    est = ZoneEstimator(quarter)
    est.reset(sim.observe())
    rule = make_controller("rule")
    rule.reset(quarter, 0)
    for _ in range(8):
        obs = sim.observe()
        res = sim.step(rule.act(obs, sim.forecast(rule.horizon)))
        est.update({"slot": sim.index, "zone_temperature_c": list(sim.state.zone_temperature_c[0]),
                    "soc": float(sim.state.soc[0]), "flow_kg_s": list(res.flow_kg_s[0]),
                    "outdoor_temperature_c": obs.outdoor_temperature_c, "battery_kw": float(res.battery_kw[0])})
    # a 15-minute model: the SOC prediction follows the plant within the sensor-free tolerance
    assert abs(est.kf.x[-1, 0] - sim.state.soc[0]) < 0.01
    env = MicrogridEnv(quarter, split="test", randomize_initial=False)
    env.reset(seed=0)
    steps, truncated = 0, False
    while not truncated:
        _, _, _, truncated, _ = env.step(env.action_space.sample() * 0.0)
        steps += 1
    assert steps == 96
