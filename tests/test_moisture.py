"""The moisture model: psychrometrics against PsychroLib (ASHRAE's own implementation), the zones' exact
humidity step against an ODE solver, the water balance, the steady state by hand, the scenarios' switch, and
the MPC's latent load against the plant on monsoon days (the weather's humidity: tests/test_weather.py)."""

import dataclasses
import datetime as dt

import numpy as np
import pytest
import scipy.integrate
from numpy.testing import assert_allclose

from twin import moisture as m
from twin.scenario import ScenarioError, load_scenario, scenario_from_dict

psychrolib = pytest.importorskip("psychrolib")
psychrolib.SetUnitSystem(psychrolib.SI)


def test_psychrometrics_match_psychrolib():
    """Saturation pressure (Hyland-Wexler), humidity ratio and relative humidity, over ice and water."""
    t = np.array([-20.0, -1.0, 0.5, 12.0, 24.0, 30.0, 45.0])
    assert_allclose(m.saturation_vapour_pressure_pa(t), [psychrolib.GetSatVapPres(x) for x in t], rtol=1e-9)
    assert_allclose(m.saturation_humidity_ratio_kg_kg(t), [psychrolib.GetSatHumRatio(x, 101325.0) for x in t],
                    rtol=1e-9)
    rh = np.array([0.1, 0.3, 0.5, 0.6, 0.7, 0.83, 0.95])
    w = m.humidity_ratio_at_rh_kg_kg(t, rh)
    assert_allclose(w, [psychrolib.GetHumRatioFromRelHum(x, r, 101325.0) for x, r in zip(t, rh, strict=True)],
                    rtol=1e-9)
    assert_allclose(m.relative_humidity(t, w), rh, rtol=1e-12)
    # a hand check: saturated at the coil's 12 C, 1402.8 Pa of vapour, W = 0.621945 pw / (p - pw)
    assert_allclose(m.saturation_humidity_ratio_kg_kg(12.0), 0.621945 * 1402.8 / (101325.0 - 1402.8), rtol=5e-4)


@pytest.fixture(scope="module")
def plant(summer):
    return summer.params


def _ode(plant, w0, flow, w_out, gain, share, dry):
    """The zone moisture ODE of twin/moisture.py's docstring, integrated by scipy (RK45, tight tolerance);
    returns the state after the step and the mean latent load, the condensate integrated alongside."""
    bld, hv = plant.building, plant.hvac
    mass, inf = bld.zone_air_mass_kg, bld.infiltration_kg_s
    w_sc = psychrolib.GetSatHumRatio(hv.coil_leaving_c, 101325.0)
    total = flow.sum()

    def rhs(_, y):
        w = y[:-1]
        mix = (1 - share) * (flow @ w) / total + share * w_out
        supply = mix if dry else w_sc
        cond = total * max(mix - supply, 0.0)
        return np.append((flow * (supply - w) + inf * (w_out - w) + gain) / mass, cond)

    sol = scipy.integrate.solve_ivp(rhs, (0, 300.0), np.append(w0, 0.0), rtol=1e-11, atol=1e-14)
    return sol.y[:-1, -1], sol.y[-1, -1] / 300.0 * 2500.0


@pytest.mark.parametrize("dry", [False, True], ids=["wet coil", "dry coil"])
def test_exact_step_equals_an_ode_solver(plant, dry):
    rng = np.random.default_rng(2)
    flow = rng.uniform(0.05, 0.4, 7)
    share = 0.15
    if dry:  # dry zones and dry outdoor air: the mix stays below saturation at 12 C (8.7 g/kg)
        w0, w_out, gain = rng.uniform(0.005, 0.007, 7), 0.004, np.full(7, 2e-6)
    else:
        w0, w_out, gain = rng.uniform(0.009, 0.016, 7), 0.021, rng.uniform(0, 4e-5, 7)
    w1, lat, wet, _ = m.zone_moisture_step(w0[None], flow[None], np.array([w_out]), gain[None], np.array([share]),
                                           plant.building, plant.hvac, plant.moisture, 300.0)
    assert wet[0] != dry
    w_ref, lat_ref = _ode(plant, w0, flow, w_out, gain, share, dry)
    assert_allclose(w1[0], w_ref, rtol=1e-8)
    assert_allclose(lat[0], lat_ref, rtol=1e-7, atol=1e-9)
    if dry:
        assert lat[0] == 0.0


def test_water_balance_closes(plant):
    """No infiltration and no outdoor air: what the occupants give off is either held by the zone air or
    condensed on the coil (latent load / h_fg)."""
    bld = dataclasses.replace(plant.building, infiltration_ach=0.0)
    rng = np.random.default_rng(5)
    w0, flow, gain = rng.uniform(0.010, 0.014, (3, 7)), rng.uniform(0.1, 0.4, (3, 7)), rng.uniform(0, 5e-5, (3, 7))
    w1, lat, wet, _ = m.zone_moisture_step(w0, flow, np.full(3, 0.02), gain, np.zeros(3), bld, plant.hvac,
                                           plant.moisture, 600.0)
    assert wet.all()
    stored = ((w1 - w0) * bld.zone_air_mass_kg).sum(axis=1)          # kg
    assert_allclose(stored, gain.sum(axis=1) * 600.0 - lat / 2500.0 * 600.0, rtol=1e-10)


def test_steady_state_by_hand(plant):
    """Held long enough, each zone sits at (mdot W_sc + inf W_out + g) / (mdot + inf), and the coil condenses
    what enters: infiltration and occupants' moisture plus the outdoor air's excess over the return air."""
    bld, hv, mo = plant.building, plant.hvac, plant.moisture
    flow, gain, w_out, share = np.full((1, 7), 0.25), np.full((1, 7), 3e-5), np.array([0.021]), np.array([0.1])
    w = np.full((1, 7), 0.015)
    for _ in range(40):
        w, lat, _, _ = m.zone_moisture_step(w, flow, w_out, gain, share, bld, hv, mo, 300.0)
    w_sc = 0.621945 * 1402.8 / (101325.0 - 1402.8)
    inf = 0.5 / 3600.0 * 1.19 * np.array([80, 100, 140, 192, 140, 100, 80])  # 0.5 ACH of air at 1.19 kg/m3
    assert_allclose(w[0], (0.25 * w_sc + inf * 0.021 + 3e-5) / (0.25 + inf), rtol=5e-4)
    ret = w[0].mean()
    water_in = (inf * (0.021 - w[0])).sum() + 7 * 3e-5 + share[0] * 1.75 * (0.021 - ret)
    assert_allclose(lat[0], 2500.0 * water_in, rtol=1e-6)


def test_plant_is_sensible_only_without_moisture_model(summer):
    """Without the moisture model no latent load reaches the chiller and no humidity is carried."""
    from twin.plant import Command, PlantState, step_slot
    from twin.world import World

    world = World(summer)
    inp = world.slot_inputs([summer.test_days[0]], [26])
    cmd = Command(summer.params.hvac.flow_hi[None] * 0.6, np.zeros(1), np.zeros(1))
    state = PlantState(np.full((1, 7), 25.0), np.array([0.5]), np.zeros(1))
    wet_next, wet = step_slot(summer.params, state, cmd, inp)
    dry_params = dataclasses.replace(summer.params, moisture=None)
    dry_next, dry = step_slot(dry_params, state, cmd, inp)
    assert wet.coil_latent_kw[0] > 2.0 and dry.coil_latent_kw[0] == 0.0
    assert_allclose(wet.hvac_chiller_kw - dry.hvac_chiller_kw, wet.coil_latent_kw / 4.0, rtol=1e-9)
    assert_allclose(wet.zone_temperature_c, dry.zone_temperature_c, rtol=1e-12)  # latent is not sensible heat
    assert dry_next.zone_humidity_kg_kg is None and np.isnan(dry.zone_humidity_kg_kg).all()
    assert wet_next.zone_humidity_kg_kg.shape == (1, 7)
    # the moisture model needs the outdoor humidity
    with pytest.raises(ValueError, match="inputs.outdoor_humidity_kg_kg is required"):
        step_slot(summer.params, state, cmd, dataclasses.replace(inp, outdoor_humidity_kg_kg=None))


def test_scenarios_switch_the_moisture_model():
    assert load_scenario("kolkata-monsoon").params.moisture == m.MoistureParams()
    assert load_scenario("paper").params.moisture is None
    base = {"days": {"train": ["2024-04-01"], "test": ["2024-04-02"]}}
    assert scenario_from_dict(base).params.moisture is None
    with pytest.raises(ScenarioError, match=r"moisture.enabled must be true or false, got 'yes'"):
        scenario_from_dict(dict(base, moisture={"enabled": "yes"}))
    with pytest.raises(ScenarioError, match=r"moisture.pressure_pa must be in \[50000, 110000\] Pa, got 2000.0"):
        scenario_from_dict(dict(base, moisture={"enabled": True, "pressure_pa": 2000.0}))


@pytest.mark.slow
def test_mpc_latent_load_prediction_matches_the_plant_on_monsoon_days():
    """With perfect forecasts, the MPC's prediction of the latent coil load and the chiller power of the slot
    it acts in (its linear latent form at the reference plan's zone humidity) against the plant, over the
    occupied slots of two monsoon test days: within 2 % on average, 10 % in every slot."""
    from controllers.mpc import IntegratedMpc
    from twin.sim import simulate

    sc = load_scenario("kolkata-monsoon").with_overrides(forecast={"error": "none"}, loads={"daily_variation": 0.0})
    tr = simulate(sc, IntegratedMpc(), days=2)
    occ = tr["occupied"].astype(bool)
    pred, real = tr["ctrl_coil_latent_pred_kw"][occ], tr["coil_latent_kw"][occ]
    assert real.mean() > 5.0  # a real latent load: about a third of the coil's
    assert np.abs(pred - real).mean() < 0.02 * real.mean()
    assert np.all(np.abs(pred - real) < 0.1 * real + 0.05)
    chil_pred, chil = tr["ctrl_chiller_pred_kw"][occ], tr["hvac_chiller_kw"][occ]
    assert np.abs(chil_pred - chil).mean() < 0.02 * chil.mean()


def test_world_gives_the_occupants_moisture_and_the_ventilation_by_hand(summer):
    """A weekday noon, fully occupied: 0.1 person/m2 at 55 W latent per zone, and 62.1's 2.5 L/s per person +
    0.3 L/s per m2 at 1.2 kg/m3 for the 277.3 m2 (0.55 L/s per m2, 0.183 kg/s); a Sunday at 5 % occupancy."""
    from twin.world import World

    world = World(summer)
    area = np.array([80, 100, 140, 192, 140, 100, 80]) / 3.0
    monday = world.day(dt.date(2024, 5, 20))
    noon = 12 * 12  # the 5-minute sub-step 12:00-12:05
    assert_allclose(monday.latent_gains_nominal_kw[noon], 0.1 * 55.0 * area / 1000.0, rtol=1e-12)
    assert_allclose(monday.ventilation_kg_s[noon], 0.55 * area.sum() * 1.2e-3, rtol=1e-12)
    sunday = world.day(dt.date(2024, 5, 19))
    assert_allclose(sunday.ventilation_kg_s[noon], 0.05 * 0.55 * area.sum() * 1.2e-3, rtol=1e-12)
    # the realised day's latent gains carry the day's random occupancy factors, the forecast does not
    assert not np.allclose(monday.latent_gains_kw[noon], monday.latent_gains_nominal_kw[noon])


def test_occupants_latent_heat_as_water_by_hand():
    """2.5 kW of latent heat is 1 g/s of water at h_fg = 2500 kJ/kg; 0.3 kW is 0.12 g/s."""
    assert_allclose(m.moisture_gain_kg_s(np.array([2.5, 0.3]), m.MoistureParams()), [1e-3, 1.2e-4], rtol=1e-12)
