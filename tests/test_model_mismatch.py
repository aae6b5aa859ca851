"""Mismatch as a scenario feature: the ``[model]`` table the controllers are told, model files, the seeded
building family, and that every model-based consumer takes its model from ``controller_model``."""

import numpy as np
import pytest
import tomli_w
from numpy.testing import assert_allclose

from controllers.base import controller_model
from controllers.estimator import ZoneEstimator
from controllers.mpc import HvacEmpc, IntegratedMpc, Oracle
from controllers.rule import RuleBasedController
from twin.family import FAMILY_RANGES, building_family, family_member, parse_family
from twin.forecast import Forecaster, model_gains_kw
from twin.scenario import ScenarioError, list_scenarios, load_scenario, model_tables
from twin.world import World

MISMATCH = {"capacitance_scale": 0.7, "envelope_ua_scale": 1.3, "chiller_cop_scale": 3.5 / 4.0}


@pytest.fixture(scope="module")
def told(summer):
    return summer.with_overrides(model=MISMATCH)


def test_shipped_scenarios_tell_the_controllers_the_truth():
    for name, _ in list_scenarios():
        sc = load_scenario(name)
        assert sc.model_params is None and sc.model_source == "plant", name
        assert controller_model(sc) is sc.params


def test_model_multipliers_change_the_model_not_the_plant(summer, told):
    b, m = summer.params.building, controller_model(told).building
    assert_allclose(m.capacitance_kj_k, 0.7 * b.capacitance_kj_k)
    assert_allclose(m.ua_exterior_kw_k, 1.3 * b.ua_exterior_kw_k)
    assert_allclose(m.ua_interior_kw_k, b.ua_interior_kw_k)
    assert_allclose(m.ua_ground_kw_k, b.ua_ground_kw_k)
    assert controller_model(told).hvac.chiller_cop == pytest.approx(3.5)
    # the plant is the truth, untouched
    assert_allclose(told.params.building.capacitance_kj_k, b.capacitance_kj_k)
    assert told.params.hvac.chiller_cop == summer.params.hvac.chiller_cop


def test_every_model_based_consumer_gets_the_told_model_the_oracle_the_truth(told):
    mpc = IntegratedMpc()
    mpc.reset(told, 0)
    assert_allclose(mpc.model.building.capacitance_kj_k, controller_model(told).building.capacitance_kj_k)
    assert mpc.params.hvac.chiller_cop == pytest.approx(3.5)
    empc = HvacEmpc()
    empc.reset(told, 0)
    assert_allclose(empc.model.building.ua_exterior_kw_k, controller_model(told).building.ua_exterior_kw_k)
    est = ZoneEstimator(told)
    assert_allclose(est.params.building.ua_exterior_kw_k, controller_model(told).building.ua_exterior_kw_k)
    rule = RuleBasedController()
    rule.reset(told, 0)
    assert rule.params.hvac.chiller_cop == pytest.approx(3.5)
    oracle = Oracle()
    oracle.prepare(told.test_days[:1])
    oracle.reset(told, 0)
    assert oracle.model is told.params


def test_model_gains_of_the_plant_equal_the_forecast_and_follow_the_model(summer):
    world = World(summer)
    fc = Forecaster(world).forecast(summer.test_days[0], 20, 48)
    assert_allclose(model_gains_kw(fc, summer.params.building, summer.loads), fc.gains_kw, atol=1e-9)
    sc2 = summer.with_overrides(model={"solar_aperture_scale": 2.0, "internal_gains_scale": 0.5})
    g = model_gains_kw(fc, controller_model(sc2).building, sc2.loads)
    assert_allclose(g, 2.0 * fc.solar_gains_kw + 0.5 * fc.internal_gains_kw, atol=1e-9)


def test_a_model_file_round_trips(summer, told, tmp_path):
    path = tmp_path / "model.toml"
    path.write_text(tomli_w.dumps(model_tables(controller_model(told))))
    sc = summer.with_model(path)
    assert sc.model_source == f"file:{path}"
    a, b = controller_model(sc), controller_model(told)
    assert_allclose(a.building.capacitance_kj_k, b.building.capacitance_kj_k)
    assert_allclose(a.building.conductance_kw_k, b.building.conductance_kw_k)
    assert a.hvac.chiller_cop == pytest.approx(b.hvac.chiller_cop)
    # multipliers on top of a file multiply the file's model
    sc3 = summer.with_model({"file": str(path), "capacitance_scale": 2.0})
    assert_allclose(controller_model(sc3).building.capacitance_kj_k, 2 * b.building.capacitance_kj_k)


def test_a_process_told_a_model_keeps_no_copy_of_the_plant(summer, told):
    t = told.as_told()
    assert t.model_params is None and t.model_source == told.model_source
    assert_allclose(t.params.building.capacitance_kj_k, 0.7 * summer.params.building.capacitance_kj_k)
    assert_allclose(t.params.building.ua_exterior_kw_k, 1.3 * summer.params.building.ua_exterior_kw_k)
    assert t.params.hvac.chiller_cop == pytest.approx(3.5)
    # what the controllers are told is unchanged (the multipliers apply once, not twice)
    assert_allclose(controller_model(t).building.capacitance_kj_k, controller_model(told).building.capacitance_kj_k)
    assert summer.as_told() is summer


def test_a_config_without_the_building_needs_a_model_file_and_holds_only_it(summer, told, tmp_path):
    from bridge.messages import decode, encode, header_for
    from bridge.twin_node import config_message, scenario_from_config

    header = header_for("kolkata", "b1", summer.test_days[0], 0, 0, 1800, summer.test_days[0])
    hidden = decode(encode(config_message(summer, header, summer.test_days[:1], 48, "lockstep",
                                          with_building=False)), kind="config")
    assert not {"building", "hvac", "model"} & set(hidden.tables)
    assert {"battery", "pv", "grid", "price"} <= set(hidden.tables)
    with pytest.raises(ValueError, match="--model"):
        scenario_from_config(hidden)
    path = tmp_path / "model.toml"
    # a model file with multipliers on its own tables: they apply once
    path.write_text(tomli_w.dumps({**model_tables(controller_model(told)), "capacitance_scale": 2.0}))
    sc = scenario_from_config(hidden, str(path))
    assert sc.model_params is None
    assert_allclose(sc.params.building.capacitance_kj_k, 1.4 * summer.params.building.capacitance_kj_k)
    assert_allclose(sc.params.building.ua_exterior_kw_k, 1.3 * summer.params.building.ua_exterior_kw_k)
    assert sc.params.hvac.chiller_cop == pytest.approx(3.5)
    assert sc.price == summer.price and sc.params.battery == summer.params.battery
    # a config with the building rebuilds the plant as before
    full = decode(encode(config_message(summer, header, summer.test_days[:1], 48, "lockstep")), kind="config")
    assert_allclose(scenario_from_config(full).params.building.capacitance_kj_k,
                    summer.params.building.capacitance_kj_k)


def test_an_estimator_or_controller_given_a_model_file_holds_no_plant_parameters(summer, told, tmp_path):
    from types import SimpleNamespace

    from bridge.estimator_node import told_scenario

    path = tmp_path / "model.toml"
    path.write_text(tomli_w.dumps(model_tables(controller_model(told))))
    node = SimpleNamespace(role="controller", n_zones=None)
    sc = told_scenario(node, summer, 1.0, None, str(path))  # a --scenario with the plant in it, and --model
    assert node.n_zones == 7 and sc.model_params is None and sc.model_source == f"file:{path}"
    assert_allclose(sc.params.building.capacitance_kj_k, 0.7 * summer.params.building.capacitance_kj_k)
    assert sc.params.hvac.chiller_cop == pytest.approx(3.5)
    assert told_scenario(node, summer, 1.0) is summer  # no model: the scenario as given


def test_a_process_without_a_model_stops_at_once_on_a_config_without_the_building(summer):
    """fetch_scenario does not retry until its timeout: the answer is valid, it only lacks the building."""
    import time
    from types import SimpleNamespace

    from bridge.estimator_node import NeedsModel, fetch_scenario
    from bridge.keys import Keys
    from bridge.messages import encode, header_for
    from bridge.twin_node import config_message

    h = header_for("kolkata", "b1", summer.test_days[0], 0, 0, 1800, summer.test_days[0])
    payload = encode(config_message(summer, h, summer.test_days[:1], 48, "lockstep", with_building=False))
    reply = SimpleNamespace(ok=SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: payload)))
    from bridge.session import StopFlag

    node = SimpleNamespace(stop=StopFlag(), site="kolkata", building="b1", keys=Keys("kolkata", "b1"),
                           session=SimpleNamespace(get=lambda *a, **k: [reply]))
    t0 = time.monotonic()
    with pytest.raises(NeedsModel, match="--model"):
        fetch_scenario(node, 30.0)
    assert time.monotonic() - t0 < 5.0


@pytest.mark.parametrize("table, needle", [
    ({"capacitance_scale": -1.0}, "capacitance_scale"),
    ({"envelope_ua_scale": [1.0, 2.0]}, "envelope_ua_scale"),
    ({"chiller_cop_scale": "x"}, "chiller_cop_scale"),
    ({"file": "/nonexistent/model.toml"}, "does not exist"),
    ({"bogus": 1.0}, "bogus"),
])
def test_bad_model_tables_are_named(summer, table, needle):
    with pytest.raises(ScenarioError, match=needle):
        summer.with_overrides(model=table)


def test_building_family_is_seeded_within_its_ranges(summer):
    fam = building_family(summer, 3, seed=7)
    again = family_member(summer, 7, 1)
    assert_allclose(fam[1].params.building.capacitance_kj_k, again.params.building.capacitance_kj_k)
    assert not np.allclose(fam[0].params.building.capacitance_kj_k, fam[1].params.building.capacitance_kj_k)
    base = summer.params
    for m in fam:
        assert m.model_params is None  # each member is a plant told its own parameters
        ratio = m.params.building.capacitance_kj_k / base.building.capacitance_kj_k
        r = FAMILY_RANGES["capacitance"]
        assert np.all((ratio >= r.low - 1e-9) & (ratio <= r.high + 1e-9))
        f = m.raw["family"]["factors"]
        ua = m.params.building.ua_interior_kw_k.sum() / base.building.ua_interior_kw_k.sum()
        assert FAMILY_RANGES["interior_ua"].low <= ua <= FAMILY_RANGES["interior_ua"].high
        cop = m.params.hvac.chiller_cop / base.hvac.chiller_cop
        assert FAMILY_RANGES["chiller_cop"].low <= cop <= FAMILY_RANGES["chiller_cop"].high
        f = m.raw["family"]["factors"]
        assert ua == pytest.approx(f["interior_ua"])
        assert m.params.battery.capacity_kwh == pytest.approx(base.battery.capacity_kwh * f["battery"])
        assert m.loads.lighting_w_m2 == pytest.approx(summer.loads.lighting_w_m2 * f["internal_gains"])
    assert parse_family("4@3") == (4, 3) and parse_family("2") == (2, 0)
    for bad in ("0", "x@1", "3@y"):
        with pytest.raises(ValueError, match="--family"):
            parse_family(bad)


def test_compare_runs_a_building_family(summer):
    from controllers.evaluate import run_compare_family

    res = run_compare_family(summer, 2, 0, controllers="rule", days=1)
    costs = [m["kpis"]["rule"]["total_cost_rs"] for m in res["members"]]
    assert costs[0] != costs[1]  # two different buildings
    assert res["mean"]["rule"]["total_cost_rs"] == pytest.approx(np.mean(costs))
    assert [m["scenario"] for m in res["members"]] == ["kolkata-summer@family0.0", "kolkata-summer@family0.1"]


def test_offset_free_mpc_takes_the_kalman_filters_disturbance(summer):
    """An MPC told that the internal gains are a fifth of the plant's, with the Kalman observer: its
    disturbance estimate in the occupied afternoon carries the missing gains (the filter sees the zones
    warm faster than its model says)."""
    from twin.sim import Simulator

    sc = summer.with_overrides(model={"internal_gains_scale": 0.2})
    mpc = IntegratedMpc(observer="kalman")
    mpc.reset(sc, 0)
    sim = Simulator(sc, summer.test_days[:1])
    world = World(sc)
    d, missing = [], []
    while not sim.done:
        obs, fc = sim.observe(), sim.forecast(mpc.horizon)
        sp = mpc.act(obs, fc)
        if 26 <= obs.slot < 34:  # 13:00-17:00, occupied
            d.append(mpc.d_hat.copy())
            missing.append(0.8 * world.horizon(obs.date, obs.slot - 1, 1)["internal_gains_nominal_kw"][0])
        sim.step(sp)
    d, missing = np.mean(d, axis=0), np.mean(missing, axis=0)
    assert np.all(d > 0.4 * missing), (d, missing)
    assert np.all(d < 1.6 * missing), (d, missing)
    with pytest.raises(ValueError, match="observer"):
        IntegratedMpc(observer="magic")
