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
