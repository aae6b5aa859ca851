"""The documented generator rule (twin/dispatch.py), by hand, vectorised and through the rule controller."""

import numpy as np
from numpy.testing import assert_allclose

from controllers.rule import dg_rule
from twin.battery import feasible_power_kw
from twin.dispatch import generator_rule_kw


def test_generator_rule_by_hand(params):
    lo, _ = feasible_power_kw(np.array([0.5]), params.battery, float(params.slot_s))
    can = -float(lo[0])  # what the battery can deliver over a slot at SOC 0.5: its 15 kW limit
    assert can == 15.0
    soc = np.array([0.5, 0.5, 0.5, 0.25, 0.25, 0.1, 0.5])
    grid = np.array([False, False, False, False, False, False, True])
    net = np.array([3.0, 20.0, 40.0, 8.0, 3.0, 8.0, 40.0])
    got = generator_rule_kw(soc, grid, net, params)
    # the battery carries 3 kW; 20 kW: the 5 kW it cannot, raised to the set's 7.5 kW minimum; 40 kW: 25 kW,
    # the set's rating; SOC 0.25 < 0.3: the whole 8 kW; 3 kW is below the minimum: the battery carries it;
    # SOC 0.1: the battery cannot carry 8 kW (about 2.9 kW left above its floor) and is spared: the set
    # carries all 8 kW; grid up: off
    assert_allclose(got, [0.0, 7.5, 25.0, 8.0, 0.0, 8.0, 0.0])
    for b in range(len(soc)):  # the rule controller's scalar form is the same rule
        class Obs:
            pass

        o = Obs()
        o.soc, o.grid_available = float(soc[b]), bool(grid[b])
        assert dg_rule(o, None, params, float(net[b])) == got[b]


def test_the_supervisors_hvac_estimate_is_the_plants_hvac_power_with_ventilation_and_latent_load():
    """expected_hvac_kw at the slot's start against what the plant draws over the slot at the same airflows,
    humid summer afternoons: within 3 % (the sensible-only estimate misses the ventilation air and the coil's
    latent load: 31 % low here)."""
    from twin.dispatch import expected_hvac_kw
    from twin.plant import Command, PlantState, step_slot
    from twin.scenario import load_scenario
    from twin.world import World

    sc = load_scenario("kolkata-summer")
    world = World(sc)
    flow = sc.params.hvac.flow_hi[None] * 0.6
    state = PlantState(np.full((1, 7), 25.0), np.array([0.5]), np.zeros(1))
    for slot in (20, 26, 30):
        inp = world.slot_inputs([sc.test_days[0]], [slot])
        _, res = step_slot(sc.params, state, Command(flow, np.zeros(1), np.zeros(1)), inp)
        drawn = float(res.hvac_fan_kw[0] + res.hvac_chiller_kw[0])
        est = expected_hvac_kw(state.zone_temperature_c, flow, inp.outdoor_c[:, 0], sc.params,
                               inp.ventilation_kg_s[:, 0], inp.outdoor_humidity_kg_kg[:, 0])
        assert abs(float(est[0]) - drawn) < 0.03 * drawn, (slot, float(est[0]), drawn)
        assert res.coil_latent_kw[0] > 5.0  # a humid afternoon: the latent load is a real share


def test_the_learners_generator_carries_the_net_load_the_plant_draws_when_it_spares_the_battery():
    """Islanded at a low SOC with a long outage ahead, the action map's generator command is the whole net
    load; against what the plant then serves (HVAC + other load - PV) it is within 3 %. (With the
    sensible-only HVAC estimate the learners had until 2026-12-15, 2-3 kW short.)"""
    import dataclasses

    from twin.env import MicrogridVectorEnv
    from twin.plant import Command, step_slot

    env = MicrogridVectorEnv(1, "kolkata-outage", split="test", outage_reserve=True)
    env.reset(seed=0, options={"date": "2024-05-22"})
    core = env.core
    zero = np.zeros((1,) + env.single_action_space.shape)
    while core.slot < 31:  # 15:30, the grid out since 15:00
        env.step(zero)
    bd = core.buildings[0]
    inp = bd.world.slot_inputs(core.dates(), [core.slot])
    assert not inp.grid_available.any()
    core.state = dataclasses.replace(core.state, soc=np.array([0.2]))
    ctx = core._context(core.dates(), core.slot, core.ctx.hvac_kw)
    flow, bat, dg = bd.task.setpoints(zero, ctx)
    _, res = step_slot(bd.params, core.state, Command(flow, bat, dg), inp)
    net = float(res.hvac_kw[0] + res.non_hvac_kw[0] - res.pv_used_kw[0])
    assert dg[0] >= bd.params.diesel.min_kw and res.unserved_kw[0] == 0.0
    assert abs(dg[0] - net) < 0.03 * net, (float(dg[0]), net)
