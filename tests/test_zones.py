import numpy as np
import pytest
import scipy.linalg
from numpy.testing import assert_allclose

from twin.params import BuildingParams, HvacParams, ParameterError
from twin.zones import cooling_input_form, expm_phi1, zone_step, zone_system, zone_transition


def one_zone(cap_kj_k=3600.0, ua_w_k=100.0):
    # one zone, one wall of 10 m2 with U chosen so that UA = ua_w_k, no windows/roof/infiltration
    b = BuildingParams(zone_names=("a",), zone_volume_m3=(30.0,), exterior_walls=((0, 10.0, 180.0),),
                       interior_walls=(), u_exterior_w_m2k=ua_w_k / 10.0, window_to_wall_ratio=0.0,
                       roof_u_w_m2k=0.0, infiltration_ach=0.0, extra_capacitance_kj_k=(cap_kj_k,))
    h = HvacParams(min_flow_kg_s=(0.0,), max_flow_kg_s=(1.0,))
    return b, h


@pytest.mark.parametrize("scale", [1e-3, 1.0, 30.0])
def test_expm_phi1_matches_scipy(scale):
    rng = np.random.default_rng(0)
    z = rng.normal(size=(4, 7, 7)) * scale / 7
    e, phi = expm_phi1(z)
    for k in range(4):
        ref = scipy.linalg.expm(z[k])
        assert_allclose(e[k], ref, rtol=1e-9, atol=1e-12 * max(1.0, np.abs(ref).max()))
        assert_allclose(z[k] @ phi[k], ref - np.eye(7), rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("dt_s", [1.0, 300.0, 1800.0, 86400.0 * 30])
def test_expm_phi1_on_the_zone_network(params, dt_s):
    rng = np.random.default_rng(1)
    flow = rng.uniform(params.hvac.flow_lo, params.hvac.flow_hi, size=(3, 7))
    a = zone_system(flow, params.building, params.hvac) * dt_s
    e, phi = expm_phi1(a)
    for k in range(3):
        assert_allclose(e[k], scipy.linalg.expm(a[k]), atol=1e-12)
        assert_allclose(phi[k], np.linalg.solve(a[k], e[k] - np.eye(7)), atol=1e-9)


def test_zone_relaxes_to_outdoor_with_rc_time_constant():
    b, h = one_zone(cap_kj_k=3600.0, ua_w_k=100.0)  # tau = 3600 kJ/K / 0.1 kW/K = 36000 s = 10 h
    assert_allclose(b.time_constant_h, [10.0])
    t = np.array([[30.0]])
    out = 20.0
    for _ in range(120):  # 10 h in 5-minute steps
        t = zone_step(t, np.zeros((1, 1)), np.array([out]), np.zeros((1, 1)), b, h, 300.0)
    # after one time constant the deviation is e^-1 of the initial one
    assert_allclose(t[0, 0] - out, 10.0 * np.exp(-1.0), rtol=1e-10)


def test_step_is_exact_for_any_step_length():
    b, h = one_zone()
    t0 = np.array([[28.0]])
    flow = np.array([[0.5]])
    one = zone_step(t0, flow, np.array([33.0]), np.array([[1.0]]), b, h, 1800.0)
    six = t0
    for _ in range(6):
        six = zone_step(six, flow, np.array([33.0]), np.array([[1.0]]), b, h, 300.0)
    assert_allclose(one, six, rtol=1e-12)
    # steady state of the ODE: (ua T_out + cp m T_c + Q) / (ua + cp m)
    ua, cpm = 0.1, 1.006 * 0.5
    steady = (ua * 33.0 + cpm * 12.0 + 1.0) / (ua + cpm)
    far = zone_step(t0, flow, np.array([33.0]), np.array([[1.0]]), b, h, 1e7)
    assert_allclose(far[0, 0], steady, rtol=1e-12)


def test_stable_for_stiff_air_only_capacitance(params):
    # the paper's air-only capacitance (time constants of seconds) with maximum airflow: no blow-up
    b = params.building
    air = tuple(b.air_density_kg_m3 * v * b.air_cp_kj_kg_k for v in b.zone_volume_m3)
    import dataclasses

    stiff = dataclasses.replace(b, extra_capacitance_kj_k=air)
    t = np.full((1, 7), 30.0)
    flow = params.hvac.flow_hi[None, :]
    for _ in range(10):
        t = zone_step(t, flow, np.array([35.0]), np.zeros((1, 7)), stiff, params.hvac, 300.0)
    assert np.all(np.isfinite(t))
    assert np.all(t > 12.0) and np.all(t < 35.0)


def test_system_matrix_structure(params):
    b, h = params.building, params.hvac
    a = zone_system(np.zeros((1, 7)), b, h)[0]
    # rows of -C A sum to the exterior and ground conductances (Laplacian plus diagonal)
    assert_allclose((-(a * b.capacitance_kj_k[:, None])).sum(axis=1), b.ua_exterior_kw_k + b.ua_ground_kw_k,
                    rtol=1e-12)
    phi, gamma = zone_transition(np.zeros((2, 7)), b, h, 300.0)
    assert phi.shape == gamma.shape == (2, 7, 7)
    assert np.all(np.linalg.eigvals(phi[0]).real < 1.0)


def test_cooling_input_form_is_the_flow_free_network_with_cooling_as_a_heat_sink():
    """Holding a cooling power Q is the same as a negative gain: the MPC's form equals the plant's exact
    step with no airflow and the gains lowered by Q (and the step composes: two halves make a whole)."""
    b, h = one_zone(cap_kj_k=3600.0, ua_w_k=100.0)
    phi, b0 = cooling_input_form(b, 1800.0)
    t0, out, gain, q = 27.0, 33.0, 1.0, 2.5
    by_form = phi @ [t0] + b0 @ [0.1 * out + gain - q]  # ua = 0.1 kW/K
    by_plant = zone_step(np.array([[t0]]), np.zeros((1, 1)), np.array([out]), np.array([[gain - q]]), b, h, 1800.0)
    assert_allclose(by_form, by_plant[0], rtol=1e-12)
    # hand-worked: tau = 10 h, steady state 33 + (1 - 2.5) / 0.1 = 18 C, half an hour of relaxation
    assert_allclose(by_form, [18.0 + (27.0 - 18.0) * np.exp(-0.05)], rtol=1e-12)
    halves = cooling_input_form(b, np.array([900.0, 900.0]))
    assert_allclose(halves[0][0] @ halves[0][1], phi, rtol=1e-12)


def test_building_parameter_validation(params):
    import dataclasses

    with pytest.raises(ParameterError, match=r"building.window_to_wall_ratio must be in \[0.0, 1.0\], got 1.5"):
        dataclasses.replace(params.building, window_to_wall_ratio=1.5)
    with pytest.raises(ParameterError, match="thermal_mass_class"):
        dataclasses.replace(params.building, thermal_mass_class="granite")
    with pytest.raises(ParameterError, match="hvac.min_flow_kg_s"):
        HvacParams(min_flow_kg_s=(0.5,), max_flow_kg_s=(0.1,))


def test_default_building_time_constants_are_hours(params):
    tau = params.building.time_constant_h
    assert np.all(tau > 5) and np.all(tau < 48)


def test_envelope_conductances_hand_computed():
    """Two zones (30 m3 and 60 m3, 3 m high: 10 and 20 m2 of floor), one 12 m2 exterior wall on zone a, a
    6 m2 interior wall. By hand, zone a: opaque wall 12 x 0.7 x 0.4 = 3.36 W/K, window 12 x 0.3 x 3.0 =
    10.8, roof 10 x 0.33 = 3.3, infiltration 0.5/3600 x 1.2 x 30 kg/s x 1.006 kJ/(kg K) = 5.03 W/K:
    22.49 W/K; zone b: roof 6.6 + infiltration 10.06 = 16.66 W/K; ground 10 x 0.25 = 2.5 and 5.0 W/K;
    the interior wall 6 x 1.5 = 9 W/K between them."""
    b = BuildingParams(zone_names=("a", "b"), zone_volume_m3=(30.0, 60.0), exterior_walls=((0, 12.0, 180.0),),
                       interior_walls=((0, 1, 6.0),), u_exterior_w_m2k=0.4, window_to_wall_ratio=0.3,
                       u_window_w_m2k=3.0, roof_u_w_m2k=0.33, infiltration_ach=0.5, air_density_kg_m3=1.2,
                       air_cp_kj_kg_k=1.006, u_interior_w_m2k=1.5, floor_u_w_m2k=0.25)
    assert_allclose(b.ua_exterior_kw_k * 1000.0, [22.49, 16.66], atol=0.01)
    assert_allclose(b.ua_ground_kw_k * 1000.0, [2.5, 5.0], rtol=1e-12)
    assert_allclose(b.conductance_kw_k * 1000.0, [[22.49 + 2.5 + 9.0, -9.0], [-9.0, 16.66 + 5.0 + 9.0]], atol=0.01)


def test_solar_gains_hand_computed():
    """One zone (10 m2 of floor), one 10 m2 wall at 30 % glazing, SHGC 0.25, 500 W/m2 on the wall and 800 on
    the roof. By hand: windows 3 x 0.25 x 500 = 375 W; opaque wall 7 x 0.6 x 0.4 / 10 x 500 = 84 W (the
    sol-air share alpha U / h_o); roof 10 x 0.7 x 0.33 / 10 x 800 = 184.8 W; 643.8 W in all."""
    from twin.zones import solar_gains_kw

    b = BuildingParams(zone_names=("a",), zone_volume_m3=(30.0,), exterior_walls=((0, 10.0, 180.0),),
                       interior_walls=(), u_exterior_w_m2k=0.4, window_to_wall_ratio=0.3, window_shgc=0.25,
                       wall_solar_absorptance=0.6, roof_u_w_m2k=0.33, roof_solar_absorptance=0.7,
                       h_outside_w_m2k=10.0)
    assert_allclose(solar_gains_kw(np.array([[500.0]]), np.array([800.0]), b), [[0.6438]], rtol=1e-12)


def test_heat_balance_is_the_plants_zone_dynamics_numerically_and_symbolically(params):
    """The continuous-time balance the calibration integrates equals C (A T + b) of the plant's exact step
    for any state and inputs, as numbers and as a CasADi expression."""
    import casadi as ca

    from twin.zones import zone_heat_balance_kw, zone_input_k_s

    b, h = params.building, params.hvac
    rng = np.random.default_rng(3)
    t, m, q = rng.uniform(20, 32, 7), rng.uniform(0.05, 0.4, 7), rng.uniform(-1, 3, 7)
    tout = 34.0
    plant = (zone_system(m[None], b, h)[0] @ t + zone_input_k_s(np.array([tout]), m[None], q[None], b, h)[0])
    assert_allclose(zone_heat_balance_kw(t, m, tout, q, b, h) / b.capacitance_kj_k, plant, rtol=1e-12)
    ts, ms = ca.SX.sym("t", 7), ca.SX.sym("m", 7)
    f = ca.Function("f", [ts, ms], [zone_heat_balance_kw(ts, ms, tout, ca.DM(q), b, h)])
    assert_allclose(np.asarray(f(t, m)).ravel() / b.capacitance_kj_k, plant, rtol=1e-12)
    # the calibration's multipliers act where they should: interior walls x2 changes only the exchange
    two = zone_heat_balance_kw(t, m, tout, q, b, h, interior_scale=2.0) - zone_heat_balance_kw(t, m, tout, q, b, h)
    k = b.ua_interior_kw_k
    assert_allclose(two, k @ t - k.sum(axis=1) * t, rtol=1e-12)
