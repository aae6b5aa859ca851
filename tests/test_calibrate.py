"""cotwin calibrate: the shooting model against the twin's zone model, recovery of a mismatched prior from a
noisy closed-loop run, what the data cannot identify, the .rrd path end to end, and bad input."""

import dataclasses
import json

import numpy as np
import pytest
from numpy.testing import assert_allclose

from bridge.calibrate_commands import data_from_trajectory, run_calibrate
from bridge.cli import main
from controllers.base import controller_model
from controllers.rule import RuleBasedController
from twin.calibrate import _base_theta, _layout, _slot_function, identify, prior_building, validate
from twin.scenario import load_model_table
from twin.sim import simulate
from twin.zones import zone_step

SAMPLE = "recordings/sample-noisy-summer-rule-kalman.rrd"
PRIOR = {"capacitance_scale": 0.7, "envelope_ua_scale": 1.3, "chiller_cop_scale": 0.875}


def test_shooting_model_equals_the_twins_zone_model(summer):
    """The CasADi slot model (RK4) with multipliers is the zone model of twin/zones.py for the building
    with those multipliers (the exact discretisation) within 2 mK over a slot."""
    bare = prior_building(summer.params.building)
    n = bare.n_zones
    rng = np.random.default_rng(3)
    theta = rng.normal(0.0, 0.3, len(_layout(n)))
    from twin.calibrate import _scales_of, scaled_building

    b = scaled_building(bare, _scales_of(theta, n))
    F = _slot_function(bare, summer.params.hvac, 1800.0)
    t0 = rng.uniform(22, 30, n)
    flow = rng.uniform(0, 0.3, n)
    qs, qi = rng.uniform(0, 1.5, n), rng.uniform(0, 1.0, n)
    got = np.asarray(F(t0, flow, 33.0, qs, qi, theta)).ravel()
    want = zone_step(t0[None], flow[None], np.array([33.0]), (np.asarray(b.solar_aperture_scale) * qs
                                                                + np.asarray(b.internal_gains_scale) * qi)[None],
                     b, summer.params.hvac, 1800.0)[0]
    assert_allclose(got, want, atol=2e-3)
    assert np.max(np.abs(got - t0)) > 0.3  # the slot moves the zones: the comparison means something


@pytest.fixture(scope="module")
def measured(summer, tmp_path_factory):
    """Six summer days of the rule controller on the plant (a trajectory file), 0.15 C noise added to the
    zone readings, the prior told C x0.7, UA x1.3."""
    sc = summer.with_overrides(model=PRIOR)
    traj = simulate(summer, RuleBasedController(), dates=summer.train_days[:6])
    path = tmp_path_factory.mktemp("cal") / "run.csv"
    traj.save(path)
    data = data_from_trajectory(path, sc)
    noisy = data.temperature_c + np.random.default_rng(0).normal(0, 0.15, data.temperature_c.shape)
    return sc, dataclasses.replace(data, temperature_c=noisy), path


def test_identify_recovers_the_plant_from_a_mismatched_prior(summer, measured):
    sc, data, _ = measured
    prior = controller_model(sc)
    train = data.select(data.days()[:4])
    res = identify(train, prior.building, prior.hvac, noise_c=0.15)
    truth = summer.params.building
    c_err = res.building.capacitance_kj_k / truth.capacitance_kj_k - 1
    ua_err = res.building.ua_exterior_kw_k / truth.ua_exterior_kw_k - 1
    assert np.max(np.abs(c_err)) < 0.10, c_err
    assert np.max(np.abs(ua_err)) < 0.25, ua_err
    # the prior was 30 % off: the data moved it
    assert np.all(np.abs(prior.building.capacitance_kj_k / truth.capacitance_kj_k - 1) > 0.29)
    val = validate(data.select(data.days()[4:]), res.building, prior.hvac)
    assert max(val["day_rmse_truth_c"]) < 0.5
    wrong = validate(data.select(data.days()[4:]), prior.building, prior.hvac)
    assert max(val["day_rmse_c"]) < max(wrong["day_rmse_c"])
    se = {(p.name, p.zone): p.std_error for p in res.parameters}
    assert all(np.isfinite(v) and v > 0 for v in se.values())


def test_a_zone_without_readings_is_reported_unidentified(summer, measured):
    sc, data, _ = measured
    prior = controller_model(sc)
    t = data.temperature_c.copy()
    t[:, 2] = np.nan  # zone 3 never read
    train = dataclasses.replace(data, temperature_c=t).select(data.days()[:3])
    res = identify(train, prior.building, prior.hvac, noise_c=0.15)
    flagged = {(p.name, p.zone) for p in res.parameters if not p.identifiable}
    # (its capacitance shows, weakly, through the neighbours it exchanges heat with)
    assert {("envelope_ua", "z3"), ("solar_aperture", "z3"), ("internal_gains", "z3")} <= flagged
    assert not any(z == "z1" for _, z in flagged)
    assert any("zone z3" in w for w in res.warnings)
    # its standard error is near the prior's spread, a read zone's far below
    se = {(p.name, p.zone): p.std_error / p.value for p in res.parameters}
    assert se[("envelope_ua", "z3")] > 5 * se[("envelope_ua", "z1")]
    assert np.exp(_base_theta(prior.building))[9] == pytest.approx(1.3)


def test_calibrate_a_recording_end_to_end(tmp_path, summer, capsys):
    out = tmp_path / "model.toml"
    fig = tmp_path / "fig.png"
    rc = main(["calibrate", SAMPLE, "--validation-days", "0", "--out", str(out), "--json"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    assert any("zone 6" in w and "stuck" in w for w in res["warnings"])  # the sample's frozen sensor
    assert {p["name"] for p in res["parameters"]} >= {"capacitance", "envelope_ua", "chiller_cop"}
    table = load_model_table(out)
    assert table["calibration"]["source"] == SAMPLE
    sc = summer.with_model(out)
    c = [p["value"] for p in res["parameters"] if p["name"] == "capacitance"]
    assert_allclose(controller_model(sc).building.capacitance_kj_k, c, rtol=1e-9)
    assert fig.exists() is False


@pytest.mark.parametrize("args, needle", [
    (["nonexistent.rrd"], "no calibration source"),
    (["pyproject.toml"], ".rrd recording or a .csv/.parquet"),
    ([SAMPLE, "--validation-days", "5"], "--validation-days"),
    ([SAMPLE, "--noise", "-1"], "--noise"),
])
def test_bad_calibration_input_is_named(args, needle, capsys):
    assert main(["calibrate", *args]) == 2
    assert needle in capsys.readouterr().err


def test_calibrate_a_trajectory_needs_a_prior(measured):
    with pytest.raises(ValueError, match="--prior"):
        run_calibrate(measured[2])


def test_excitation_varies_the_airflow_only_while_unoccupied_and_within_comfort(summer):
    from controllers.excite import ExcitationController

    traj = simulate(summer, ExcitationController(), dates=summer.test_days[:1])
    rule = simulate(summer, RuleBasedController(), dates=summer.test_days[:1])
    occ = np.asarray(traj["occupied"], bool)
    flow, flow_rule = traj.zones("flow_kg_s"), rule.zones("flow_kg_s")
    hi = summer.params.hvac.flow_hi
    levels = np.unique(np.round(flow[~occ] / hi, 3))
    assert {0.0, 0.5, 1.0} <= set(levels)  # three levels while nobody is in
    assert np.mean(flow[~occ] > 0) > 0.3 and np.mean(flow_rule[~occ] > 0) < 0.3
    t = traj.zones("zone_temperature_c")
    lo, up = traj["comfort_lower_c"][:, None], traj["comfort_upper_c"][:, None]
    assert np.all((t[~occ] > lo[~occ] - 0.1) & (t[~occ] < up[~occ] + 0.1))
    with pytest.raises(ValueError, match="margin_k"):
        ExcitationController(margin_k=-1)


def test_hvac_fit_recovers_cop_and_fan_from_the_meter(summer, measured):
    """With the coil's latent load known (a trajectory carries it), the meter gives COP and fan coefficient
    back from a prior told COP 3.5 (the recorded-humidity case is in docs/calibration.md: it misses)."""
    from twin.calibrate import fit_hvac

    sc, data, _ = measured
    cop, kf, info = fit_hvac(data, controller_model(sc).hvac)
    assert cop == pytest.approx(summer.params.hvac.chiller_cop, rel=0.02)
    assert kf == pytest.approx(summer.params.hvac.fan_coefficient_kw_s2_kg2, rel=0.03)
    assert info["slots"] > 50
