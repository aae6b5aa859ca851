"""Invariants of the plant step: balance, bounds, finiteness, clipping and rejection of bad commands."""

import dataclasses

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from numpy.testing import assert_allclose

from twin.battery import battery_step, feasible_power_kw
from twin.diesel import fuel_l, lag_step, setpoint_kw
from twin.plant import Command, CommandError, PlantState, SlotInputs, step_slot

finite = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_infinity=False)


def make_inputs(params, b=1, outdoor=33.0, gains=0.5, non_hvac=5.0, pv=8.0, price=5.0, grid=True):
    """A slot's inputs, with humid outdoor air, ventilation and occupants' moisture (a monsoon afternoon)."""
    s, n = params.substeps, params.n_zones
    return SlotInputs(np.full((b, s), outdoor), np.full((b, s, n), gains), np.full((b, s), non_hvac),
                      np.full((b, s), pv), np.full(b, price), np.full(b, price * 0.3), np.full(b, grid),
                      outdoor_humidity_kg_kg=np.full((b, s), 0.021), latent_gains_kw=np.full((b, s, n), 0.2),
                      ventilation_kg_s=np.full((b, s), 0.18))


def balance_residual(r):
    supply = r.grid_import_kw - r.grid_export_kw + r.pv_used_kw + r.dg_kw + r.battery_discharge_kw - r.battery_charge_kw
    return supply - (r.hvac_kw + r.non_hvac_kw)


@given(flows=st.lists(finite, min_size=7, max_size=7), bat=finite, dg=finite,
       soc=st.floats(0.05, 0.95), t0=st.floats(10, 40), pv=st.floats(0, 40), nh=st.floats(0, 60),
       grid=st.booleans(), dg0=st.floats(0, 25))
def test_balance_closes_and_bounds_hold_for_any_finite_command(params, flows, bat, dg, soc, t0, pv, nh, grid, dg0):
    state = PlantState(np.full((1, 7), t0), np.array([soc]), np.array([dg0]))
    cmd = Command(np.array([flows]), np.array([bat]), np.array([dg]))
    nxt, r = step_slot(params, state, cmd, make_inputs(params, pv=pv, non_hvac=nh, grid=grid))
    assert_allclose(balance_residual(r), 0.0, atol=1e-9)
    assert_allclose(r.pv_used_kw + r.pv_curtailed_kw, r.pv_available_kw, atol=1e-9)
    assert params.battery.soc_min - 1e-12 <= nxt.soc[0] <= params.battery.soc_max + 1e-12
    assert np.all(r.flow_kg_s >= params.hvac.flow_lo - 1e-12) and np.all(r.flow_kg_s <= params.hvac.flow_hi + 1e-12)
    assert 0 <= r.grid_import_kw[0] <= (params.grid.import_limit_kw if grid else 0.0) + 1e-9
    assert 0 <= r.grid_export_kw[0] <= (params.grid.export_limit_kw if grid else 0.0) + 1e-9
    assert -params.battery.max_discharge_kw - 1e-9 <= r.battery_kw[0] <= params.battery.max_charge_kw + 1e-9
    assert 0 <= r.dg_kw[0] <= params.diesel.rated_kw + 1e-9
    assert r.unserved_kw[0] >= 0 and r.hvac_shed_kw[0] >= 0
    for name, v in r.as_dict().items():
        assert np.all(np.isfinite(np.asarray(v, float))), name
    # the battery cannot store more than 95 % of what it took, nor deliver more than 95 % of what it lost
    de = (nxt.soc[0] - soc) * 30.0  # kWh, capacity 30
    assert de <= 0.95 * r.battery_charge_kw[0] * 0.5 + 1e-9
    assert -de >= r.battery_discharge_kw[0] * 0.5 / 0.95 * (1.0 - 1e-9) - 0.95 * r.battery_charge_kw[0] * 0.5
    assert r.battery_loss_kw[0] >= -1e-12  # losses, never gains


@given(bad=st.sampled_from([np.nan, np.inf, -np.inf]), field=st.sampled_from(["flow_kg_s", "battery_kw", "dg_kw"]))
def test_nan_and_inf_commands_are_rejected_by_name(params, bad, field):
    state = PlantState(np.full((1, 7), 25.0), np.array([0.5]), np.array([0.0]))
    cmd = Command(np.full((1, 7), 0.1), np.array([0.0]), np.array([0.0]))
    arr = getattr(cmd, field).copy()
    arr.flat[0] = bad
    cmd = dataclasses.replace(cmd, **{field: arr})
    with pytest.raises(CommandError, match=rf"command\.{field} must be finite, got .* for building 0"):
        step_slot(params, state, cmd, make_inputs(params))


def test_wrong_shape_is_rejected(params):
    state = PlantState(np.full((1, 7), 25.0), np.array([0.5]), np.array([0.0]))
    with pytest.raises(CommandError, match=r"command\.flow_kg_s must have shape \(1, 7\)"):
        step_slot(params, state, Command(np.zeros((1, 6)), np.zeros(1), np.zeros(1)), make_inputs(params))


def test_out_of_range_commands_are_clipped_and_reported(params):
    state = PlantState(np.full((1, 7), 25.0), np.array([0.5]), np.array([0.0]))
    cmd = Command(np.full((1, 7), 5.0), np.array([100.0]), np.array([0.0]))
    _, r = step_slot(params, state, cmd, make_inputs(params))
    assert_allclose(r.flow_kg_s[0], params.hvac.flow_hi)
    assert_allclose(r.flow_clip_kg_s[0], 5.0 - params.hvac.flow_hi)
    assert_allclose(r.battery_kw, [params.battery.max_charge_kw])
    assert_allclose(r.battery_limit_clip_kw, [100.0 - params.battery.max_charge_kw])


def test_islanded_deficit_uses_battery_then_sheds_hvac_then_other_load(params):
    # islanded, no PV, no generator, battery nearly empty: loads cannot all be served
    state = PlantState(np.full((1, 7), 28.0), np.array([0.06]), np.array([0.0]))
    cmd = Command(params.hvac.flow_hi[None, :], np.array([0.0]), np.array([0.0]))
    nxt, r = step_slot(params, state, cmd, make_inputs(params, pv=0.0, non_hvac=6.0, grid=False))
    assert r.battery_balance_kw[0] < 0            # the battery discharged beyond its (zero) command
    assert r.unserved_kw[0] > 0                   # but could not carry everything
    assert r.hvac_shed_kw[0] > 0                  # HVAC is shed first
    assert r.grid_import_kw[0] == 0 and r.grid_export_kw[0] == 0
    assert_allclose(balance_residual(r), 0.0, atol=1e-9)
    assert nxt.soc[0] >= params.battery.soc_min - 1e-12
    # with the generator commanded, the same slot is served
    cmd = dataclasses.replace(cmd, dg_kw=np.array([25.0]))
    _, r2 = step_slot(params, state, cmd, make_inputs(params, pv=0.0, non_hvac=6.0, grid=False))
    assert r2.unserved_kw[0] < r.unserved_kw[0]


def test_surplus_islanded_goes_to_battery_then_curtailment(params):
    state = PlantState(np.full((1, 7), 22.0), np.array([0.94]), np.array([0.0]))
    cmd = Command(np.zeros((1, 7)), np.array([0.0]), np.array([0.0]))
    _, r = step_slot(params, state, cmd, make_inputs(params, pv=30.0, non_hvac=2.0, grid=False))
    assert r.pv_curtailed_kw[0] > 0
    assert_allclose(balance_residual(r), 0.0, atol=1e-9)


def test_battery_round_trip_efficiency(params):
    """Charge 5 kWh from the bus, discharge until the SOC is back: the bus gets 0.95 x 0.95 of it back, less
    the self-discharge of the hour (0.04 %/h)."""
    state = PlantState(np.full((1, 7), 22.0), np.array([0.5]), np.array([0.0]))
    inp = make_inputs(params, pv=0.0, non_hvac=20.0)
    s1, r1 = step_slot(params, state, Command(np.zeros((1, 7)), np.array([10.0]), np.array([0.0])), inp)
    stored = (s1.soc[0] - 0.5) * 30.0
    # discharge what was stored: the bus receives 95 % of it
    s2, r2 = step_slot(params, s1, Command(np.zeros((1, 7)), np.array([-stored * 0.95 / 0.5]), np.array([0.0])), inp)
    energy_in, energy_out = r1.battery_charge_kw[0] * 0.5, r2.battery_discharge_kw[0] * 0.5
    assert_allclose(energy_in, 5.0)
    assert_allclose(energy_out / energy_in, 0.95 * 0.95, rtol=1e-3)  # less the half hour's self-discharge
    # back where it started but for the second half hour's self-discharge (the first one's is in ``stored``):
    # 0.02 % of the 15-20 kWh held meanwhile, 3 to 4 Wh
    lost = (0.5 - s2.soc[0]) * 30.0
    assert 0.003 < lost < 0.004


def test_battery_hand_computed(params):
    bt = params.battery
    dt = 1800.0
    soc1, loss = battery_step(np.array([0.5]), np.array([10.0]), bt, dt)
    decay = (1 - bt.self_discharge_per_h) ** 0.5
    e = 0.5 * 30 * decay + 0.95 * 10 * 0.5
    assert_allclose(soc1, [e / 30])
    assert_allclose(loss, [0.5 * 30 * (1 - decay) + 0.05 * 10 * 0.5])
    lo, hi = feasible_power_kw(np.array([0.05, 0.95]), bt, dt)
    assert lo[0] > 0 or lo[0] == pytest.approx(0.0, abs=0.01)  # at gamma, self-discharge forces a tiny charge
    assert hi[1] < 0.05  # full: (almost) nothing more can be stored


def test_diesel_lag_exact_and_fuel(params):
    ds = params.diesel
    end, mean = lag_step(np.array([0.0]), np.array([20.0]), ds, 300.0)
    a = np.exp(-300.0 / ds.lag_s)
    assert_allclose(end, [20.0 * (1 - a)])
    assert_allclose(mean, [20.0 - 20.0 * ds.lag_s / 300.0 * (1 - a)])
    # two half steps equal one full step (a valid discretisation)
    e1, _ = lag_step(np.array([0.0]), np.array([20.0]), ds, 150.0)
    e2, _ = lag_step(e1, np.array([20.0]), ds, 150.0)
    assert_allclose(e2, end)
    assert_allclose(setpoint_kw(np.array([-5.0, 2.0, 5.0, 10.0, 99.0]), ds), [0.0, 0.0, 7.5, 10.0, 25.0])
    assert_allclose(fuel_l(np.array([20.0]), np.array([True]), ds, 3600.0), [0.08415 * 25 + 0.246 * 20])


def test_batch_rows_are_independent(params):
    rng = np.random.default_rng(1)
    b = 5
    state = PlantState(rng.uniform(20, 30, (b, 7)), rng.uniform(0.1, 0.9, b), np.zeros(b))
    cmd = Command(rng.uniform(0, 0.5, (b, 7)), rng.uniform(-15, 15, b), np.zeros(b))
    nxt, r = step_slot(params, state, cmd, make_inputs(params, b=b))
    for i in range(b):
        s1 = PlantState(state.zone_temperature_c[i:i + 1], state.soc[i:i + 1], state.dg_power_kw[i:i + 1])
        c1 = Command(cmd.flow_kg_s[i:i + 1], cmd.battery_kw[i:i + 1], cmd.dg_kw[i:i + 1])
        n1, r1 = step_slot(params, s1, c1, make_inputs(params))
        assert_allclose(n1.zone_temperature_c[0], nxt.zone_temperature_c[i], rtol=1e-12)
        assert_allclose(r1.cost_rs[0], r.cost_rs[i], rtol=1e-12)


@given(flows=st.lists(st.floats(0, 1), min_size=7, max_size=7), bat=st.floats(-20, 20), dg=st.floats(0, 30),
       soc=st.floats(0.05, 0.95), t0=st.floats(15, 35), pv=st.floats(0, 30), nh=st.floats(0, 50),
       grid=st.booleans(), dg0=st.floats(0, 25))
def test_fast_path_equals_the_general_path(params, flows, bat, dg, soc, t0, pv, nh, grid, dg0):
    state = PlantState(np.full((1, 7), t0), np.array([soc]), np.array([dg0]))
    cmd = Command(np.array([flows]), np.array([bat]), np.array([dg]))
    inp = make_inputs(params, pv=pv, non_hvac=nh, grid=grid)
    n1, r1 = step_slot(params, state, cmd, inp)
    n2, r2 = step_slot(params, state, cmd, inp, force_general=True)
    for name, v in r1.as_dict().items():
        assert_allclose(np.asarray(v, float), np.asarray(getattr(r2, name), float), rtol=1e-9, atol=1e-9,
                        err_msg=name)
    assert_allclose(n1.zone_temperature_c, n2.zone_temperature_c, rtol=1e-12)
    assert_allclose(n1.dg_power_kw, n2.dg_power_kw, atol=1e-9)


def test_islanded_running_generator_picks_up_before_load_is_shed(params):
    """Islanded, the battery at its floor, the set running at 8 kW under a 20 kW load: the set picks up the
    shortfall (within its 25 kW) and nothing is shed; with the set off the same slot sheds load."""
    state = PlantState(np.full((1, 7), 27.0), np.array([0.05]), np.array([8.0]))
    inp = make_inputs(params, pv=0.0, non_hvac=20.0, grid=False)
    cmd = Command(np.zeros((1, 7)), np.array([0.0]), np.array([8.0]))
    _, r = step_slot(params, state, cmd, inp)
    assert r.unserved_kw[0] < 1e-9
    # 20 kW of load, an 8 kW setpoint: the set delivers the 20 kW; what it picks up beyond what the setpoint
    # alone would give is less than 12 kW, since after the first sub-step its lag starts from the higher output
    assert 9.0 < r.dg_pickup_kw[0] < 12.0
    assert r.dg_kw[0] == pytest.approx(20.0, abs=0.05)
    # fuel by the linear curve on what it delivered: (0.08415 x 25 + 0.246 x 20) L/h over half an hour
    assert r.dg_fuel_l[0] == pytest.approx((0.08415 * 25 + 0.246 * 20.0) * 0.5, rel=0.01)
    assert_allclose(balance_residual(r), 0.0, atol=1e-9)
    off = dataclasses.replace(cmd, dg_kw=np.array([0.0]))
    _, r_off = step_slot(params, PlantState(state.zone_temperature_c, state.soc, np.array([0.0])), off, inp)
    assert r_off.unserved_kw[0] > 15.0 and r_off.dg_kw[0] == 0.0
    # beyond its rating it cannot help: 40 kW of load, 25 kW at most, less in the first five minutes while it
    # ramps from 8 kW (lag 60 s: 25 - 17 x 0.2 = 21.6 kW on average there)
    _, r_big = step_slot(params, state, cmd, make_inputs(params, pv=0.0, non_hvac=40.0, grid=False))
    assert r_big.dg_kw[0] == pytest.approx((21.6 + 5 * 25.0) / 6, abs=0.05)
    assert r_big.unserved_kw[0] == pytest.approx(40.0 - r_big.dg_kw[0], abs=0.01)  # (+ the floor's trickle)


def test_stored_energy_is_worth_what_it_delivers(params):
    from twin.battery import deliverable_kwh

    assert deliverable_kwh(20.0, params.battery) == pytest.approx(19.0)  # 95 % of it reaches the bus
