"""The yardstick: the perfect-foresight oracle is a lower bound of the total cost at equal or lower
discomfort, on every shipped scenario; total cost prices unserved energy and credits stored energy."""

import numpy as np
import pytest

from controllers.evaluate import cost_at_tdis, lower_front, run_front
from twin.scenario import list_scenarios, load_scenario

#: the oracle's approximations (one convex QP a slot after the cold start, the running indicator branched
#: on the first slot only, the MPC family's slot model) leave it this close to optimal, not closer [-]
ORACLE_TOLERANCE = 0.003


def _test_day(name):
    sc = load_scenario(name)
    outage_days = [o.date for o in sc.outages if o.date in sc.test_days]
    return sc, [outage_days[0] if outage_days else sc.test_days[0]]


@pytest.mark.slow
@pytest.mark.parametrize("name", [n for n, _ in list_scenarios()])
def test_no_controller_beats_the_oracle_at_equal_or_lower_discomfort(name):
    sc, dates = _test_day(name)
    res = run_front(name, "rule,empc,empc-priced,mpc,ddpg,combo", dates=dates,
                    sweeps={"oracle": [{"comfort_weight_rs_per_kh": 10.0}, {"comfort_weight_rs_per_kh": 2.0},
                                       {"hard": True}]})
    front = res["fronts"]["oracle"]
    assert len(res["points"]) >= 6, res["missing"]
    for p in res["points"]:
        if p["controller"] == "oracle":
            continue
        bound = cost_at_tdis(front, p["tdis_kh"])
        assert p["total_cost_rs"] >= bound * (1.0 - ORACLE_TOLERANCE), (name, p, front)


def test_front_helpers():
    pts = [(0.1, 10.0), (0.5, 8.0), (0.3, 11.0), (1.0, 7.5), (2.0, 9.0)]
    assert lower_front(pts) == [(0.1, 10.0), (0.5, 8.0), (1.0, 7.5)]
    front = lower_front(pts)
    assert cost_at_tdis(front, 0.75) == pytest.approx(7.75)  # halfway between 8.0 and 7.5
    assert cost_at_tdis(front, 0.0) == 10.0   # more comfortable than the front's best: at least its cost
    assert cost_at_tdis(front, 5.0) == 7.5    # less comfortable than all: the cheapest


def test_total_cost_prices_unserved_energy_and_credits_stored_energy():
    from controllers.registry import make_controller
    from twin.kpi import compute_kpis
    from twin.sim import simulate

    sc = load_scenario("kolkata-outage")
    # a plant that cannot serve everything: no battery worth the name, no generator
    weak = sc.with_overrides(diesel={"rated_kw": 1.0, "min_kw": 0.5}, battery={"capacity_kwh": 2.0})
    day = [next(o.date for o in sc.outages if o.date in sc.test_days)]
    traj = simulate(weak, make_controller("rule"), dates=day)
    k = compute_kpis(traj)
    assert k["unserved_kwh"] > 1.0
    assert k["unserved_cost_rs"] == pytest.approx(112.0 * k["unserved_kwh"], rel=1e-9)
    # by hand: stored energy gained as delivered (x 0.95) at the run's mean price
    gained = (traj["soc"][-1] - traj["soc_start"][0]) * 2.0
    credit = gained * 0.95 * np.mean(traj["price_rs_per_kwh"])
    assert k["stored_energy_credit_rs"] == pytest.approx(credit, rel=1e-9, abs=1e-12)
    assert k["total_cost_rs"] == pytest.approx(k["cost_rs"] + k["unserved_cost_rs"] - credit, rel=1e-12)
