import numpy as np
from numpy.testing import assert_allclose

from twin.forecast import Forecaster
from twin.world import World


def test_none_error_equals_truth_and_crosses_midnight(summer):
    world = World(summer)
    d = summer.test_days[0]
    f = Forecaster(world, error="none").forecast(d, 40, 24)
    truth = world.horizon(d, 40, 24)
    assert f.horizon == 24 and f.outdoor_c.shape == (24,)
    assert_allclose(f.outdoor_c, truth["outdoor_c"])
    assert_allclose(f.pv_kw, truth["pv_kw"])
    assert_allclose(f.price_rs_per_kwh, truth["price_rs_per_kwh"])
    # nominal schedule, not the realised day
    assert_allclose(f.internal_gains_kw, truth["internal_gains_nominal_kw"])
    # lead 8 is slot 0 of the next day
    nxt = world.day(d + __import__("datetime").timedelta(days=1))
    assert_allclose(f.price_rs_per_kwh[8], nxt.price_rs_per_kwh[0])


def test_errors_are_seeded_grow_with_lead_and_never_leak(summer):
    world = World(summer)
    d = summer.test_days[0]
    truth = world.horizon(d, 10, 48)
    errs = []
    for slot in range(0, 48):
        f = Forecaster(world, error="medium", seed=1).forecast(d, slot, 48)
        g = Forecaster(world, error="medium", seed=1).forecast(d, slot, 48)
        assert_allclose(f.outdoor_c, g.outdoor_c)  # reproducible
        errs.append(f.outdoor_c - world.horizon(d, slot, 48)["outdoor_c"])
    errs = np.array(errs)
    assert np.all(np.abs(errs[:, 1:]) > 0)  # never exact
    assert errs[:, 40:].std() > 1.5 * errs[:, :1].std()  # grows with lead
    f2 = Forecaster(world, error="medium", seed=2).forecast(d, 10, 48)
    assert not np.allclose(f2.outdoor_c, truth["outdoor_c"] + errs[10])


def test_tariff_prices_are_known_exactly():
    from twin.scenario import load_scenario

    sc = load_scenario("kolkata-winter")
    world = World(sc)
    d = sc.test_days[0]
    f = Forecaster(world, error="high").forecast(d, 0, 48)
    assert_allclose(f.price_rs_per_kwh, world.horizon(d, 0, 48)["price_rs_per_kwh"])
