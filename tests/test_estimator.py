"""The Kalman estimator: against the Riccati equation, and on real runs of the twin (noise, dropout, a gain
step, outliers, a stuck sensor), plus bad input."""

import json
import math

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given
from hypothesis import strategies as st
from numpy.testing import assert_allclose

from controllers.estimator import ZoneEstimator, slot_model
from controllers.rule import RuleBasedController
from twin.plant import Command, PlantState, SlotInputs, step_slot
from twin.sim import Simulator
from twin.world import World

NOISE_C = 0.3


@pytest.fixture(scope="module")
def noisy(summer):
    """kolkata-summer with 0.3 C zone sensors and 0.01 SOC readings (the estimator's defaults follow)."""
    return summer.with_overrides(sensors={"temperature_noise_c": NOISE_C, "soc_noise": 0.01})


class GainStepWorld(World):
    """The scenario's world with ``extra_kw`` added to one zone's gains from plant slot ``from_index`` on
    (the forecast does not know it); it remembers the realised slot-mean gains."""

    def __init__(self, scenario, zone: int, extra_kw: float, from_index: int):
        super().__init__(scenario)
        self.zone, self.extra_kw, self.from_index = zone, extra_kw, from_index
        self.calls = 0
        self.realised_gains_kw = []

    def slot_inputs(self, dates, slots):
        inputs = super().slot_inputs(dates, slots)
        if self.calls >= self.from_index:
            inputs.gains_kw[:, :, self.zone] += self.extra_kw
        self.calls += 1
        self.realised_gains_kw.append(inputs.gains_kw[0].mean(axis=0))
        return inputs


def run_loop(scenario, *, days=1, seed=0, corrupt=None, world=None, **estimator_options):
    """Drive the real plant with the rule controller (acting on the true state) over ``days`` test days,
    feed the estimator noisy readings as the live twin would (``corrupt(index, readings)`` may drop or
    spoil them), and return the histories as arrays indexed by slot."""
    sim = Simulator(scenario, scenario.test_days[:days], world=world)
    controller = RuleBasedController()
    controller.reset(scenario, seed)
    est = ZoneEstimator(scenario, **estimator_options)
    rng = np.random.default_rng(seed)
    sensors = scenario.sensors
    h = {k: [] for k in ("truth", "readings", "estimate", "std", "disturbance", "rejected", "predicted_only",
                         "soc_truth", "soc_reading", "soc_estimate", "gains_forecast")}
    previous = None
    while not sim.done:
        obs = sim.observe()
        fc = sim.forecast(controller.horizon)
        z = obs.zone_temperature_c + rng.normal(0.0, sensors.temperature_noise_c, scenario.n_zones)
        readings = [float(v) for v in z]
        if corrupt is not None:
            readings = corrupt(sim.index, readings)
        soc = float(obs.soc + rng.normal(0.0, sensors.soc_noise))
        m = {"slot": obs.slot, "zone_temperature_c": readings, "soc": soc,
             "outdoor_temperature_c": obs.outdoor_temperature_c, "battery_kw": obs.battery_kw,
             "flow_kg_s": None if obs.flow_kg_s is None else obs.flow_kg_s.tolist(),
             "gains_forecast_kw": None if previous is None else previous.gains_kw[0].tolist()}
        if previous is None:
            est.reset({"zone_temperature_c": readings, "soc": soc})
        r = est.update(m)
        h["truth"].append(obs.zone_temperature_c.copy())
        h["readings"].append([np.nan if v is None else v for v in readings])
        h["estimate"].append(r["zone_temperature_c"])
        h["std"].append(r["zone_temperature_std_c"])
        h["disturbance"].append(r["disturbance_kw"])
        h["rejected"].append(r["innovation_rejected"])
        h["predicted_only"].append(r["predicted_only"])
        h["soc_truth"].append(obs.soc)
        h["soc_reading"].append(soc)
        h["soc_estimate"].append(r["soc"])
        h["gains_forecast"].append(fc.gains_kw[0])
        previous = fc
        sim.step(controller.act(obs, fc))
    out = {k: (v if k in ("rejected", "predicted_only") else np.asarray(v, float)) for k, v in h.items()}
    out["estimator"] = est
    return out


def rms(a, b):
    return float(np.sqrt(np.nanmean((np.asarray(a) - np.asarray(b)) ** 2)))


# ---- theory ----

@pytest.mark.parametrize(("soc", "battery_kw"), [(0.5, 2.0), (0.5, -15.0), (0.94, 1.0), (0.06, -1.0)])
def test_slot_model_predicts_the_plant(noisy, soc, battery_kw):
    """The filter's one-slot prediction, F x + u, equals the plant's slot (six exact 5-minute sub-steps)
    for the airflow, outdoor temperature and battery power applied, with the disturbance state as an extra
    gain; at the SOC limits too (the filter is given the power the battery took)."""
    p = noisy.params
    n = p.n_zones
    rng = np.random.default_rng(4)
    t0, d = rng.uniform(23, 28, n), rng.normal(0, 0.8, n)
    flow, gains = rng.uniform(0.1, 0.9, n) * p.hvac.flow_hi, rng.uniform(0.2, 1.5, n)
    s = p.substeps
    # humid outdoor air, ventilation and occupants' moisture: a latent load the zone temperatures never see
    inputs = SlotInputs(np.full((1, s), 32.0), np.tile(gains + d, (1, s, 1)), np.full((1, s), 5.0),
                        np.zeros((1, s)), np.full(1, 5.0), np.full(1, 1.5), np.ones(1, bool),
                        outdoor_humidity_kg_kg=np.full((1, s), 0.021), latent_gains_kw=np.full((1, s, n), 0.2),
                        ventilation_kg_s=np.full((1, s), 0.18))
    nxt, res = step_slot(p, PlantState(t0[None], np.array([soc]), np.zeros(1)),
                         Command(flow[None], np.array([battery_kw]), np.zeros(1)), inputs)
    f, u = slot_model(p, res.flow_kg_s[0], 32.0, gains, float(res.battery_kw[0]))
    x = f @ np.concatenate([t0, d, [soc]]) + u
    assert_allclose(x[:n], nxt.zone_temperature_c[0], rtol=1e-10)
    assert_allclose(x[n:2 * n], d)
    # the SOC model decays the slot's starting energy, the plant the energy of each sub-step: 1e-4 of SOC at
    # most (a twentieth of the SOC sensor's noise floor)
    assert_allclose(x[2 * n], nxt.soc[0], atol=1e-4)


def test_covariance_converges_to_the_riccati_solution(noisy):
    """Constant airflow and inputs: the a-priori covariance tends to the solution of the filter's discrete
    algebraic Riccati equation, and the a-posteriori one to its measurement update."""
    p = noisy.params
    n = p.n_zones
    flow = 0.5 * p.hvac.flow_hi
    gains = np.full(n, 0.8)
    est = ZoneEstimator(noisy, gate_sigma=np.inf)
    f, u = slot_model(p, flow, 32.0, gains, 2.0)

    rng = np.random.default_rng(1)
    est.reset({"zone_temperature_c": [26.0] * n, "soc": 0.5})
    for k in range(400):
        m = {"slot": k % 48, "zone_temperature_c": (26.0 + rng.normal(0, NOISE_C, n)).tolist(),
             "soc": 0.5 + rng.normal(0, 0.01), "flow_kg_s": flow.tolist(), "outdoor_temperature_c": 32.0,
             "battery_kw": 2.0, "gains_forecast_kw": gains.tolist()}
        r = est.update(m)
        assert r["innovation_rejected"] == [] and r["predicted_only"] == []
    h, q, rr = est.H, est.Q, est.R
    prior = scipy.linalg.solve_discrete_are(f.T, h.T, q, rr)
    post = prior - prior @ h.T @ np.linalg.solve(h @ prior @ h.T + rr, h @ prior)
    scale = np.sqrt(np.outer(np.diag(prior), np.diag(prior)))
    assert_allclose(est.kf.P_prior / scale, prior / scale, atol=1e-6)
    assert_allclose(np.asarray(r["covariance"]) / scale, post / scale, atol=1e-6)
    print(f"\nRiccati: max |P_prior - P_dare| = {np.abs(est.kf.P_prior - prior).max():.2e}, "
          f"max |P_post - P_dare+| = {np.abs(np.asarray(r['covariance']) - post).max():.2e}")


def test_first_update_only_corrects(noisy):
    n = noisy.n_zones
    est = ZoneEstimator(noisy)
    est.reset({"zone_temperature_c": [27.0] * n, "soc": None})
    p0 = est.kf.P.copy()
    r = est.update({"slot": 0, "zone_temperature_c": [27.2] * n, "soc": 0.6})
    # one correction of the reset prior, no prediction: variances shrink, x moves towards the readings
    assert_allclose(np.diag(r["covariance"])[:n], p0[0, 0] * NOISE_C**2 / (p0[0, 0] + NOISE_C**2), rtol=1e-9)
    assert_allclose(r["zone_temperature_c"], 27.1, rtol=1e-9)
    assert r["disturbance_kw"] == [0.0] * n and 0.5 < r["soc"] < 0.6
    json.dumps(r)  # plain lists and floats


# ---- real runs ----

def test_noisy_sensors_estimate_beats_raw_readings(noisy):
    h = run_loop(noisy, days=2)
    raw, est = rms(h["readings"], h["truth"]), rms(h["estimate"], h["truth"])
    soc_raw, soc_est = rms(h["soc_reading"], h["soc_truth"]), rms(h["soc_estimate"], h["soc_truth"])
    print(f"\nzone temperature RMS error: raw {raw:.3f} K, estimate {est:.3f} K; "
          f"SOC: raw {soc_raw:.4f}, estimate {soc_est:.4f}; reported std {h['std'].mean():.3f} K")
    assert raw == pytest.approx(NOISE_C, rel=0.1)
    assert est < 0.7 * raw
    assert soc_est < 0.5 * soc_raw
    # the reported uncertainty is honest: within a factor 1.5 of the error actually made
    assert 1 / 1.5 < h["std"].mean() / est < 1.5
    assert sum(len(r) for r in h["rejected"]) <= 2  # noise alone is (almost) never gated out


def test_dropout_error_bounded_and_std_grows_then_shrinks(noisy):
    lost = range(20, 26)

    def drop(k, z):
        return [None] * len(z) if k in lost else z

    h = run_loop(noisy, corrupt=drop)
    err = np.abs(h["estimate"] - h["truth"])
    std = h["std"].mean(axis=1)
    print(f"\ndropout of slots {lost.start}-{lost.stop - 1}: max error during it {err[lost].max():.3f} K, "
          f"mean std before {std[lost.start - 1]:.3f}, at its end {std[lost.stop - 1]:.3f}, "
          f"3 slots after {std[lost.stop + 2]:.3f} K")
    assert err[lost].max() < 1.0
    assert err[lost.stop:].max() < 1.0
    assert all(h["predicted_only"][k] == list(range(noisy.n_zones)) for k in lost)
    assert np.all(np.diff(std[lost.start - 1:lost.stop]) > 0)  # grows through the dropout
    assert std[lost.stop - 1] > 1.5 * std[lost.start - 1]
    assert std[lost.stop + 2] < 0.7 * std[lost.stop - 1]  # shrinks once the readings are back


def test_disturbance_tracks_an_unmodelled_gain_step(summer):
    scenario = summer.with_overrides(sensors={"temperature_noise_c": 0.1}, forecast={"error": "none"})
    zone, step_at = 2, 12
    world = GainStepWorld(scenario, zone=zone, extra_kw=1.0, from_index=step_at)
    h = run_loop(scenario, world=world)
    # d estimated at slot k is the gain error of slot k - 1
    true_d = np.asarray(world.realised_gains_kw)[:-1] - h["gains_forecast"][:-1]
    d = h["disturbance"][1:]
    before, late = slice(4, step_at), slice(step_at + 16, None)
    rise = d[late, zone].mean() - d[before, zone].mean()
    miss = np.abs(d[late, zone] - true_d[late, zone]).mean()
    print(f"\n1 kW gain step in zone {zone}: estimated d rose by {rise:.2f} kW; mean |d - true| afterwards "
          f"{miss:.2f} kW; other zones' mean |d - true| {np.abs(d[late] - true_d[late]).mean(axis=0).round(2)}")
    assert rise == pytest.approx(1.0, abs=0.25)
    assert miss < 0.25
    others = [i for i in range(scenario.n_zones) if i != zone]
    assert np.abs(d[late][:, others] - true_d[late][:, others]).mean() < 0.25


def test_single_spike_is_rejected_and_reported(noisy):
    zone, at = 1, 30

    def spike(k, z):
        return [v + 10.0 if (k == at and i == zone) else v for i, v in enumerate(z)]

    h = run_loop(noisy, corrupt=spike)
    assert h["rejected"][at] == [zone]
    assert zone in h["predicted_only"][at]
    assert all(not r for k, r in enumerate(h["rejected"]) if k != at)
    assert abs(h["estimate"][at, zone] - h["truth"][at, zone]) < 0.6
    assert h["estimator"].diagnostics["stuck_zones"] == []


def test_stuck_sensor_is_gated_out(noisy):
    zone, frozen_from = 3, 10
    held = {}

    def freeze(k, z):
        if k >= frozen_from:
            held.setdefault("value", z[zone])
            z = list(z)
            z[zone] = held["value"]
        return z

    h = run_loop(noisy, corrupt=freeze)
    gap = np.abs(h["readings"][:, zone] - h["truth"][:, zone])
    err = np.abs(h["estimate"][:, zone] - h["truth"][:, zone])
    late = slice(20, 40)
    print(f"\nstuck sensor in zone {zone} from slot {frozen_from}: reading up to {gap.max():.2f} K off the truth, "
          f"estimate at most {err[frozen_from:].max():.2f} K off (mean {err[late].mean():.2f} K over slots 20-39)")
    assert gap[late].min() > 2.0  # the truth moved away from the frozen reading
    assert all(zone in r for r in h["rejected"][frozen_from + 4:])
    assert err[frozen_from:].max() < 1.0
    assert h["estimator"].diagnostics["stuck_zones"] == [zone]


def test_a_real_jump_is_accepted_again_after_a_few_rejections(noisy):
    """After a genuine 5 K jump every reading first looks like an outlier; the estimator must not lock out."""
    n = noisy.n_zones
    est = ZoneEstimator(noisy)
    est.reset({"zone_temperature_c": [25.0] * n, "soc": 0.5})
    flow = np.zeros(n).tolist()
    rng = np.random.default_rng(3)
    rejected = []
    for k in range(16):
        t = 30.0 if k >= 2 else 25.0
        r = est.update({"slot": k, "zone_temperature_c": (t + rng.normal(0, NOISE_C, n)).tolist(), "soc": 0.5,
                        "flow_kg_s": flow, "outdoor_temperature_c": 25.0, "battery_kw": 0.0,
                        "gains_forecast_kw": np.zeros(n).tolist()})
        rejected.append(r["innovation_rejected"])
    assert rejected[2] == list(range(n))
    assert rejected[-1] == []
    assert any(zone not in rejected[5] for zone in range(n))  # accepted again after three rejected slots
    # the plant here is a stand-in (held at 30 C with no cause): d has to learn it, so the tolerance is wide
    assert_allclose(r["zone_temperature_c"], 30.0, atol=0.6)


def test_reset_from_an_observation(noisy):
    sim = Simulator(noisy, noisy.test_days[:1])
    obs = sim.observe()
    est = ZoneEstimator(noisy)
    est.reset(obs)
    assert_allclose(est.kf.x[:noisy.n_zones, 0], obs.zone_temperature_c)
    assert est.kf.x[-1, 0] == obs.soc
    r = est.update({"slot": obs.slot, "zone_temperature_c": obs.zone_temperature_c.tolist(), "soc": obs.soc})
    assert_allclose(r["zone_temperature_c"], obs.zone_temperature_c, rtol=1e-12)


reading = st.one_of(st.none(), st.floats(-20.0, 60.0))


@given(st.lists(st.tuples(st.lists(reading, min_size=7, max_size=7), st.one_of(st.none(), st.floats(0.0, 1.0)),
                          st.lists(st.floats(0.0, 1.0), min_size=7, max_size=7), st.floats(-10.0, 50.0),
                          st.floats(-15.0, 15.0)), min_size=1, max_size=8))
def test_any_finite_input_gives_a_finite_estimate_and_a_valid_covariance(noisy, steps):
    n = noisy.n_zones
    est = ZoneEstimator(noisy)
    est.reset({"zone_temperature_c": [25.0] * n, "soc": 0.5})
    for k, (temps, soc, flow_share, outdoor, battery) in enumerate(steps):
        r = est.update({"slot": k, "zone_temperature_c": temps, "soc": soc,
                        "flow_kg_s": (np.asarray(flow_share) * noisy.params.hvac.flow_hi).tolist(),
                        "outdoor_temperature_c": outdoor, "battery_kw": battery})
        p = np.asarray(r["covariance"])
        assert np.isfinite(p).all() and np.isfinite(r["zone_temperature_c"]).all() and np.isfinite(r["soc"])
        assert_allclose(p, p.T, atol=0.0)
        assert np.linalg.eigvalsh(p).min() > 0
        assert set(r["innovation_rejected"]) <= set(r["predicted_only"])
        assert {i for i, v in enumerate(temps) if v is None} <= set(r["predicted_only"])


# ---- bad input ----

def test_bad_input_raises_naming_the_field(noisy):
    n = noisy.n_zones
    est = ZoneEstimator(noisy)
    with pytest.raises(RuntimeError, match="reset"):
        est.update({"slot": 0, "zone_temperature_c": [25.0] * n})
    with pytest.raises(ValueError, match="zone_temperature_c must have 7 entries"):
        est.reset({"zone_temperature_c": [25.0] * (n - 1), "soc": 0.5})
    with pytest.raises(ValueError, match="at least one"):
        est.reset({"zone_temperature_c": [None] * n})
    est.reset({"zone_temperature_c": [25.0] * n, "soc": 0.5})
    good = {"slot": 1, "zone_temperature_c": [25.0] * n, "soc": 0.5, "flow_kg_s": [0.1] * n,
            "outdoor_temperature_c": 30.0}
    cases = [
        ({"zone_temperature_c": [25.0] * (n + 1)}, r"measurement\.zone_temperature_c must have 7 entries"),
        ({"zone_temperature_c": [25.0, float("nan")] + [25.0] * (n - 2)},
         r"measurement\.zone_temperature_c\[1\] must be finite"),
        ({"zone_temperature_c": "hot"}, r"measurement\.zone_temperature_c must be a list"),
        ({"soc": float("inf")}, r"measurement\.soc must be finite"),
        ({"flow_kg_s": [0.1] * (n - 1)}, r"measurement\.flow_kg_s must have 7 entries"),
        ({"flow_kg_s": [-0.1] + [0.1] * (n - 1)}, r"measurement\.flow_kg_s\[0\] must be >= 0"),
        ({"outdoor_temperature_c": float("nan")}, r"measurement\.outdoor_temperature_c must be finite"),
        ({"gains_forecast_kw": [1.0] * 3}, r"measurement\.gains_forecast_kw must have 7 entries"),
        ({"battery_kw": "full"}, r"measurement\.battery_kw must be a number"),
        ({"slot": 1.5}, r"measurement\.slot must be an integer"),
    ]
    for change, match in cases:
        with pytest.raises(ValueError, match=match):
            est.update({**good, **change})
    est.update({**good, "slot": 0, "flow_kg_s": None, "outdoor_temperature_c": None})  # first: no inputs needed
    with pytest.raises(ValueError, match=r"measurement\.flow_kg_s is required"):
        est.update({**good, "flow_kg_s": None})
    with pytest.raises(ValueError, match=r"process_noise\.disturbance_kw must be >= 0"):
        ZoneEstimator(noisy, process_noise={"disturbance_kw": -1.0})
    with pytest.raises(ValueError, match=r"measurement_noise: unknown key"):
        ZoneEstimator(noisy, measurement_noise={"temperature": 0.3})
    with pytest.raises(ValueError, match=r"measurement_noise must be positive definite"):
        ZoneEstimator(noisy, measurement_noise=np.zeros((n + 1, n + 1)))
    with pytest.raises(ValueError, match="gate_sigma"):
        ZoneEstimator(noisy, gate_sigma=0.0)


def test_defaults_follow_the_scenario_sensors_and_overrides(summer, noisy):
    n = summer.n_zones
    quiet = ZoneEstimator(summer)  # noise-free sensors: the floor keeps R regular
    assert_allclose(np.diag(quiet.R), [0.05**2] * n + [0.002**2])
    est = ZoneEstimator(noisy)
    assert_allclose(np.diag(est.R), [NOISE_C**2] * n + [0.01**2])
    assert_allclose(np.diag(est.Q)[:n], 0.1**2)
    assert_allclose(np.diag(est.Q)[n:2 * n], 0.2**2)
    custom = ZoneEstimator(noisy, process_noise={"disturbance_kw": [0.3] * n},
                           measurement_noise={"temperature_c": 0.5})
    assert_allclose(np.diag(custom.Q)[n:2 * n], 0.09)
    assert_allclose(np.diag(custom.R)[:n], 0.25)
    full = ZoneEstimator(noisy, process_noise=np.eye(2 * n + 1) * 1e-3, measurement_noise=np.eye(n + 1) * 0.04)
    assert_allclose(full.Q, np.eye(2 * n + 1) * 1e-3)
    assert_allclose(full.R, np.eye(n + 1) * 0.04)


def test_shadow_mode_drift_score_rises_when_the_model_no_longer_fits(noisy):
    """Shadow mode: the model's one-slot residual per zone and the drift score stay near 1 for the plant's own
    model and rise for a model told the wrong capacitances and envelope (same plant, same readings)."""
    fits = run_loop(noisy)["estimator"].diagnostics
    wrong = run_loop(noisy.with_overrides(model={"capacitance_scale": 0.5, "envelope_ua_scale": 2.0}))
    off = wrong["estimator"].diagnostics
    assert len(fits["shadow_residual_c"]) == noisy.n_zones
    assert 0.5 < fits["drift_score"] < 1.6, fits["drift_score"]
    assert off["drift_score"] > 1.5 * fits["drift_score"], (off["drift_score"], fits["drift_score"])
    assert fits["shadow_rms_c"] == pytest.approx(fits["drift_score"] * math.sqrt(2) * NOISE_C)
