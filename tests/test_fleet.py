"""A fleet: one process per role serving several buildings.

- the batched plant step of a fleet twin (``twin.sim.step_many``) gives each building exactly the row and
  state it gets stepped alone;
- ``cotwin run --buildings 3`` starts one twin and one controller for the three (real processes, real Zenoh
  on loopback, multicast off) and each building gets the KPIs of ``cotwin simulate``;
- fleet and single-building processes are interchangeable building by building: a fleet controller and
  a fleet estimator serve b1 and b2 while a single-building controller serves b3; when that one is killed,
  b3 alone runs on its fallback, and b1 and b2 lose nothing;
- ``--buildings`` parsing.
"""

from __future__ import annotations

import json
import os
import signal

import numpy as np
import pytest
from live_helpers import Watch, end, spawn

from bridge.fleet import parse_buildings
from bridge.keys import Keys
from bridge.launcher import RunOptions, run, split_buildings
from bridge.session import loopback_endpoint

SCENARIO = "kolkata-summer"
KPI_RTOL = 1e-12


@pytest.fixture(scope="module")
def simulated():
    from bridge.cli import run_simulate

    _, kpis = run_simulate(SCENARIO, "rule", days=1, seed=0)
    return kpis


def assert_kpis_equal(a: dict, b: dict, rtol: float = KPI_RTOL) -> None:
    assert set(a) == set(b)
    for k in a:
        np.testing.assert_allclose(a[k], b[k], rtol=rtol, atol=1e-12, err_msg=k)


# ---------------------------------------------------------------------------------------------
def test_a_batched_step_gives_each_building_what_it_gets_alone(summer):
    from twin.interface import Setpoints
    from twin.sim import Simulator, run_dates, step_many
    from twin.world import World

    dates = run_dates(summer, 1)
    world = World(summer)
    fleet = [Simulator(summer, dates, world=world) for _ in range(3)]
    alone = [Simulator(summer, dates) for _ in range(3)]
    n = summer.n_zones
    rng = np.random.default_rng(3)
    for _ in range(6):  # different commands per building, so that a mixed-up row shows
        sps = [Setpoints(rng.uniform(0.0, 1.5, n), float(rng.uniform(-20, 20)), float(rng.choice([0.0, 30.0])))
               for _ in fleet]
        step_many(fleet, sps, [{"tag": float(i)} for i in range(3)])
        for sim, sp in zip(alone, sps, strict=True):
            sim.step(sp)
    for f, a in zip(fleet, alone, strict=True):
        np.testing.assert_allclose(f.state.zone_temperature_c, a.state.zone_temperature_c, rtol=1e-13)
        np.testing.assert_allclose(f.state.soc, a.state.soc, rtol=1e-13)
        tf, ta = f.trajectory(), a.trajectory()
        assert "tag" in tf.columns and set(tf.columns) - {"tag"} == set(ta.columns)
        for col, val in ta.columns.items():  # every column of the row: states, meters, costs, per zone
            if np.asarray(val).dtype.kind in "fiub":
                np.testing.assert_allclose(np.asarray(tf[col], float), np.asarray(val, float), rtol=1e-13,
                                           atol=1e-15, err_msg=col)
    assert list(fleet[2].trajectory()["tag"]) == [2.0] * 6


def test_step_many_refuses_simulators_at_different_slots(summer):
    from controllers.rule import RuleBasedController
    from twin.sim import Simulator, run_dates, step_many
    from twin.world import World

    world = World(summer)
    a, b = (Simulator(summer, run_dates(summer, 1), world=world) for _ in range(2))
    rule = RuleBasedController()
    rule.reset(summer, 0)
    sp = rule.safe_setpoints(a.observe())
    a.step(sp)
    with pytest.raises(ValueError, match="same slot"):
        step_many([a, b], [sp, sp])


def test_buildings_are_a_count_or_a_list_of_ids():
    assert parse_buildings("3") == ["b1", "b2", "b3"]
    assert parse_buildings("north,south") == ["north", "south"]
    assert parse_buildings(None, "b7") == ["b7"]
    with pytest.raises(ValueError, match="more than once"):
        parse_buildings("b1,b2,b1")
    with pytest.raises(ValueError, match="building"):
        parse_buildings("b1,*")
    with pytest.raises(ValueError, match="1..1024"):
        parse_buildings("0")
    assert split_buildings([f"b{i}" for i in range(10)], 3) == [["b0", "b1", "b2"], ["b3", "b4", "b5", "b6"],
                                                                ["b7", "b8", "b9"]]


# ---------------------------------------------------------------------------------------------
@pytest.mark.timeout(300)
def test_cotwin_run_of_three_buildings_is_one_twin_and_one_controller_with_the_kpis_of_simulate(tmp_path, simulated):
    result = run(RunOptions(scenario=SCENARIO, controller="rule", estimator="none", sensor_noise=False, buildings=3,
                            no_record=True, log_dir=str(tmp_path / "logs"), days=1, seed=0))
    assert result["complete"], result
    assert result["exit_codes"] == {"controller-b1-b3": 0, "twin-b1-b3": 0}
    assert sorted(result["buildings"]) == ["b1", "b2", "b3"]
    for b, s in result["buildings"].items():
        assert s["building"] == b and s["slots"] == 48 and s["fallback_slots"] == [], (b, s["fallback_slots"])
        assert_kpis_equal(s["kpis"], simulated)


@pytest.mark.timeout(360)
def test_a_building_whose_controller_dies_runs_on_its_fallback_alone(tmp_path, simulated):
    ep_twin, ep_est, ep_ctrl, ep_b3, ep_watch = (loopback_endpoint() for _ in range(5))
    common = ["--scenario", SCENARIO]
    est = spawn("estimate", "--buildings", "b1,b2,b3", "--estimator", "passthrough", "--listen", ep_est,
                "--connect", ep_twin, log=tmp_path / "estimator.log")
    ctrl = spawn("control", "--buildings", "b1,b2", "--controller", "rule", "--source", "estimate", *common,
                 "--listen", ep_ctrl, "--connect", ep_twin, "--connect", ep_est, log=tmp_path / "controller.log")
    solo = spawn("control", "--building", "b3", "--controller", "rule", "--source", "estimate", *common,
                 "--listen", ep_b3, "--connect", ep_twin, "--connect", ep_est, log=tmp_path / "controller-b3.log")
    watch = Watch(ep_watch, Keys("kolkata", "b3"))
    killed_at: list[int] = []

    def kill_at_slot_10(sample):  # the moment the twin asks b3 for slot 10, b3's controller dies
        if not killed_at and str(sample.key_expr).endswith("/measurement"):
            slot = json.loads(sample.payload.to_bytes())["slot"]
            if slot >= 10:
                os.kill(solo.pid, signal.SIGKILL)
                killed_at.append(slot)

    killer = watch.session.declare_subscriber(Keys("kolkata", "b3").measurement, kill_at_slot_10)
    twin = spawn("twin", "--buildings", "b1,b2,b3", *common, "--no-sensor-noise", "--timeout", "60",
                 "--absent-wait", "0.3", "--wait-for", "controller,estimator", "--start-timeout", "240",
                 "--summary", str(tmp_path / "summary-{building}.json"), "--listen", ep_twin, "--connect", ep_est,
                 "--connect", ep_ctrl, "--connect", ep_b3, "--connect", ep_watch, log=tmp_path / "twin.log")
    try:
        assert twin.wait(280) == 0, (tmp_path / "twin.log").read_text()[-3000:]
    finally:
        killer.undeclare()
        watch.close()
        for p in (twin, ctrl, est, solo):
            end(p)
    s = {b: json.loads((tmp_path / f"summary-{b}.json").read_text()) for b in ("b1", "b2", "b3")}
    assert killed_at, "b3's controller was never killed"
    k = killed_at[0]
    # b3: every slot from the one after its controller's last command on, none before
    fb = s["b3"]["fallback_slots"]
    assert fb and fb == list(range(fb[0], 48)) and k <= fb[0] <= k + 2, (k, fb)
    # the others: nothing lost, the KPIs of simulate (the passthrough estimate of noise-free readings is exact)
    for b in ("b1", "b2"):
        assert s[b]["fallback_slots"] == [], (b, s[b]["fallback_slots"])
        assert_kpis_equal(s[b]["kpis"], simulated)
    assert s["b3"]["kpis"]["cost_rs"] != pytest.approx(simulated["cost_rs"], rel=1e-6)


def test_building_i_of_a_fleet_twin_reads_its_sensors_as_a_twin_of_building_index_i(summer):
    import dataclasses

    from bridge.twin_node import TwinOptions, _Twin
    from twin.scenario import SensorSpec

    noisy = dataclasses.replace(summer, sensors=SensorSpec(temperature_noise_c=0.3, seed=13))

    class _Node:  # what building the twin's messages needs from its node
        site, building, n_zones = "kolkata", "b3", None

    def readings(twin):
        return [twin.measurement(k, twin.sim.observe(), False).zone_temperature_c for k in range(3)]

    in_fleet = _Twin(TwinOptions(scenario=noisy, building_index=4), _Node(), index=2)
    alone = _Twin(TwinOptions(scenario=noisy, building_index=6), _Node())
    first = _Twin(TwinOptions(scenario=noisy, building_index=4), _Node(), index=0)
    assert readings(in_fleet) == readings(alone)
    assert readings(in_fleet) != readings(first)  # the seed differs by building: the noise does
