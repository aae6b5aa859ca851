"""HVAC power: fan, zone cooling, coil load and chiller, by hand; the MPC's linearised forms against the
exact ones."""

import dataclasses

import numpy as np
from numpy.testing import assert_allclose

from twin.hvac import (
    airflow_for_cooling_kg_s,
    airflow_kg_s,
    airflow_linearised_kg_s,
    coil_load_kw,
    fan_power_kw,
    fan_power_tangent_kw,
    hvac_power_kw,
    outdoor_air_share,
    ventilation_kg_s,
    zone_cooling_kw,
)

T = np.array([[24.0, 26.0, 24, 24, 24, 24, 24]])
FLOW = np.array([[0.2, 0.2, 0, 0, 0, 0, 0]])


def test_hvac_power_hand_computed(params):
    h = params.hvac  # k_f 0.55 kW/(kg/s)^2, c_p 1.006 kJ/(kg K), COP 4, T_c 12 C, no fixed outdoor air share
    fan, chiller = hvac_power_kw(T, FLOW, np.array([35.0]), h)
    assert_allclose(fan, [0.55 * 0.4**2], rtol=1e-12)
    # return air 25 C (flow-weighted), coil load 1.006 * 0.4 * 13 = 5.2312 kW
    assert_allclose(chiller, [5.2312 / 4.0], rtol=1e-12)
    h2 = dataclasses.replace(h, outdoor_air_fraction=0.2)  # mixed air 0.8 * 25 + 0.2 * 35 = 27 C
    assert_allclose(hvac_power_kw(T, FLOW, np.array([35.0]), h2)[1], [1.006 * 0.4 * 15.0 / 4.0], rtol=1e-12)
    # a coil never heats: outdoor air colder than the coil, no return air to cool
    h3 = dataclasses.replace(h, outdoor_air_fraction=1.0)
    assert hvac_power_kw(T, FLOW, np.array([5.0]), h3)[1][0] == 0.0
    # ventilation: 0.1 kg/s of outdoor air in 0.4 kg/s of supply, mixed air 0.75 * 25 + 0.25 * 35 = 27.5 C;
    # the latent coil load adds to the sensible one in the chiller
    assert_allclose(hvac_power_kw(T, FLOW, np.array([35.0]), h, 0.1, 2.0)[1], [(1.006 * 0.4 * 15.5 + 2.0) / 4.0],
                    rtol=1e-12)
    # a ventilation need above the supply makes it all outdoor air; the fixed share f0 is a floor
    assert_allclose(outdoor_air_share(np.array([0.4, 0.4, 0.0]), np.array([0.1, 0.6, 0.1]), h), [0.25, 1.0, 0.0])
    assert_allclose(outdoor_air_share(0.4, 0.02, dataclasses.replace(h, outdoor_air_fraction=0.2)), 0.2)


def test_ventilation_is_ashrae_62_1_office_rate(params):
    """2.5 L/s per person and 0.3 L/s per m2 (ASHRAE 62.1, office space) at 1.2 kg/m3: 28 people on
    277.3 m2 fully occupied need 70 + 83.2 L/s; the area part goes with the occupied share."""
    h = params.hvac
    assert_allclose(ventilation_kg_s(28.0, 277.3, 1.0, h), (70.0 + 83.19) * 1.2e-3, rtol=1e-12)
    assert_allclose(ventilation_kg_s(np.array([0.0, 14.0]), 277.3, np.array([0.0, 0.5]), h),
                    [0.0, (35.0 + 41.595) * 1.2e-3], rtol=1e-12)


def test_zone_cooling_and_its_airflow_are_inverse(params):
    h = params.hvac
    q = zone_cooling_kw(T[0], FLOW[0], h)
    assert_allclose(q[:2], [1.006 * 0.2 * 12.0, 1.006 * 0.2 * 14.0], rtol=1e-12)
    assert_allclose(airflow_kg_s(q[:2], T[0, :2], h), [0.2, 0.2], rtol=1e-12)
    # bounds: a demand beyond the box's maximum is clipped; a zone at the coil temperature gets the floor
    big = airflow_for_cooling_kg_s(np.full(7, 100.0), np.full(7, 24.0), h)
    assert_allclose(big, h.flow_hi)
    assert np.all(airflow_for_cooling_kg_s(np.full(7, 0.1), np.full(7, 12.0), h) <= 0.1 / (1.006 * 0.5) + 1e-12)
    # the coil load written with zone cooling equals the mixed-air form
    coil = coil_load_kw(q.sum(), FLOW.sum(), 35.0, dataclasses.replace(h, outdoor_air_fraction=0.2))
    assert_allclose(coil, 1.006 * 0.4 * (27.0 - 12.0), rtol=1e-12)


def test_linearised_airflow_and_fan_tangent_are_first_order_exact(params):
    """The MPC's linearisation: exact at the reference, error of second order around it; the tangent
    under-estimates the fan by exactly k_f (M - M_ref)^2."""
    h = params.hvac
    rng = np.random.default_rng(0)
    q_ref, t_ref = rng.uniform(0.5, 3.0, 7), rng.uniform(22, 27, 7)
    m_exact = airflow_kg_s(q_ref, t_ref, h)
    assert_allclose(airflow_linearised_kg_s(q_ref, t_ref, q_ref, t_ref, h), m_exact, rtol=1e-12)
    errs = []
    for eps in (0.1, 0.05):
        q, t = q_ref * (1 + eps), t_ref + 10 * eps
        errs.append(np.abs(airflow_linearised_kg_s(q, t, q_ref, t_ref, h) - airflow_kg_s(q, t, h)).max())
    assert errs[1] < errs[0] / 3.5  # halving the step quarters the error
    m, m_ref = 2.3, 1.7
    assert_allclose(fan_power_kw(m, h) - fan_power_tangent_kw(m, m_ref, h), 0.55 * 0.6**2, rtol=1e-12)




def test_airflow_command_respects_a_minimum_flow(params):
    """VAV boxes with a minimum flow (ventilation): a small cooling demand still gets the minimum."""
    h = dataclasses.replace(params.hvac, min_flow_kg_s=tuple(0.1 for _ in range(7)))
    flow = airflow_for_cooling_kg_s(np.full(7, 0.05), np.full(7, 24.0), h)
    assert_allclose(flow, 0.1)  # 0.05 kW at 12 K would need 0.004 kg/s
