"""Moisture: psychrometrics, the zones' humidity, the cooling coil's dehumidification (the latent load).

Each zone's air holds a humidity ratio W_i [kg water / kg dry air] (one moisture node per zone, the air
alone; furnishings' moisture buffering is not modelled)::

    m_i dW_i/dt = mdot_i (W_s - W_i) + mdot_inf,i (W_out - W_i) + g_i

with m_i = rho V_i the zone's air mass, mdot_i its supply airflow, mdot_inf,i its infiltration (the
building's air changes, ``twin.zones.BuildingParams.infiltration_kg_s``), g_i the occupants' moisture
(their latent heat over h_fg) and W_s the supply air leaving the coil. The air entering the coil mixes
the return air (the flow-weighted zone humidity) with the outdoor air of the air handler (share f,
``twin.hvac.outdoor_air_share``): W_mix = (1 - f) W_ret + f W_out. The coil leaves the air at most
saturated at the coil temperature T_c:

    W_s = min(W_mix, W_sat(T_c))

- **Wet coil** (W_mix > W_sat(T_c)): W_s = W_sat(T_c), a constant, so every zone's equation is its own
  linear ODE with constant coefficients over a step of held airflow; it is solved exactly
  (:func:`zone_moisture_step`), and so is its mean over the step. The coil condenses
  M (W_mix - W_s) of water, the **latent coil load** h_fg M (W_mix - W_s) [kW], which the chiller removes
  with the sensible load (``twin.hvac.chiller_power_kw``). Written per zone it is linear in the zone
  airflows: h_fg sum_i mdot_i ((1 - f) W_i + f W_out - W_sat(T_c)) (:func:`latent_coil_coefficients_kj_kg`,
  :func:`latent_coil_load_kw`).
- **Dry coil** (W_mix <= W_sat(T_c)): W_s = W_mix, nothing condenses, the zones are coupled through the
  return air; the coupled linear system is solved exactly with the zones' matrix exponential
  (``twin.zones.expm_phi1``).

The regime is decided at the start of each step from the mixed air then; a switch within a step is taken
at the next step (the latent load of a wet step whose mix dries below saturation within it is floored at
0).

Psychrometrics (ASHRAE Handbook - Fundamentals 2017, ch. 1): saturation pressure of water vapour by the
Hyland-Wexler equations (over liquid water from 0 C, over ice below), W = 0.621945 p_w / (p - p_w),
relative humidity p_w / p_ws. The latent heat h_fg = 2500 kJ/kg is the one behind ASHRAE's latent-load
formula q_l = 3010 Q dW [W, L/s] (1.204 kg/m3 x 2500 kJ/kg, Fundamentals ch. 18).

One model, many consumers: the plant runs :func:`zone_moisture_step`; the MPC family prices the latent
load with :func:`latent_coil_coefficients_kj_kg` (at the zones' current humidity and the forecast outdoor
humidity, held over its horizon) times its linearised zone airflows (:func:`latent_coil_load_kw`, plain
arithmetic); the rule baseline's HVAC guess calls :func:`coil_latent_kw`. Latent load is not sensible heat:
the zone temperatures, and so the Kalman filter, do not see it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ._checks import check, fraction, positive

__all__ = [
    "MoistureParams",
    "WATER_AIR_MOLAR_MASS_RATIO",
    "saturation_vapour_pressure_pa",
    "humidity_ratio_kg_kg",
    "saturation_humidity_ratio_kg_kg",
    "relative_humidity",
    "humidity_ratio_at_rh_kg_kg",
    "coil_saturation_kg_kg",
    "default_zone_humidity_kg_kg",
    "moisture_gain_kg_s",
    "latent_coil_coefficients_kj_kg",
    "latent_coil_load_kw",
    "coil_latent_kw",
    "zone_moisture_step",
]

#: Ratio of the molar masses of water and dry air (ASHRAE Fundamentals 2017, ch. 1). [-]
WATER_AIR_MOLAR_MASS_RATIO = 0.621945

# Hyland-Wexler coefficients (ASHRAE Fundamentals 2017, ch. 1, eqs. 5 and 6), ln(p_ws / Pa) in T [K]
_ICE = (-5.6745359e03, 6.3925247e00, -9.6778430e-03, 6.2215701e-07, 2.0747825e-09, -9.4840240e-13, 4.1635019e00)
_WATER = (-5.8002206e03, 1.3914993e00, -4.8640239e-02, 4.1764768e-05, -1.4452093e-08, 6.5459673e00)
_TRIPLE_POINT_C = 0.01


@dataclass(frozen=True)
class MoistureParams:
    """The moisture model: zone humidity and the coil's latent load (``PlantParams.moisture``; None there
    leaves the plant sensible only, as the paper's)."""

    latent_heat_kj_kg: float = 2500.0
    """h_fg, the latent heat of the water the occupants give off and the coil condenses (ASHRAE's latent
    load factor 3010 W per L/s and kg/kg = 1.204 kg/m3 x 2500 kJ/kg). [kJ/kg]"""
    pressure_pa: float = 101325.0
    """Atmospheric pressure (the standard atmosphere; Kolkata is at sea level). [Pa]"""
    initial_relative_humidity: float = 0.5
    """Zone humidity when a plant state does not give one: this relative humidity at the zone
    temperatures. [-]"""

    def __post_init__(self) -> None:
        positive(self, "latent_heat_kj_kg")
        check(math.isfinite(self.pressure_pa) and 50_000.0 <= self.pressure_pa <= 110_000.0, "moisture",
              "pressure_pa", "in [50000, 110000] Pa", self.pressure_pa)
        fraction(self, "initial_relative_humidity")


# ---- psychrometrics ----

def saturation_vapour_pressure_pa(temperature_c):
    """Saturation pressure of water vapour, over liquid water from the triple point, over ice below
    (Hyland-Wexler, ASHRAE Fundamentals 2017 ch. 1). [Pa]"""
    t = np.asarray(temperature_c, float) + 273.15
    c1, c2, c3, c4, c5, c6, c7 = _ICE
    ice = c1 / t + c2 + c3 * t + c4 * t**2 + c5 * t**3 + c6 * t**4 + c7 * np.log(t)
    c8, c9, c10, c11, c12, c13 = _WATER
    water = c8 / t + c9 + c10 * t + c11 * t**2 + c12 * t**3 + c13 * np.log(t)
    return np.exp(np.where(t >= _TRIPLE_POINT_C + 273.15, water, ice))


def humidity_ratio_kg_kg(vapour_pressure_pa, pressure_pa: float = 101325.0):
    """Humidity ratio of moist air at a partial pressure of water vapour, 0.621945 p_w / (p - p_w). [kg/kg]"""
    pw = np.asarray(vapour_pressure_pa, float)
    return WATER_AIR_MOLAR_MASS_RATIO * pw / (pressure_pa - pw)


def saturation_humidity_ratio_kg_kg(temperature_c, pressure_pa: float = 101325.0):
    """Humidity ratio of saturated air at a temperature. [kg/kg]"""
    return humidity_ratio_kg_kg(saturation_vapour_pressure_pa(temperature_c), pressure_pa)


def relative_humidity(temperature_c, humidity_ratio_kg_kg_, pressure_pa: float = 101325.0):
    """Relative humidity p_w / p_ws of air at a temperature and humidity ratio. [-]"""
    w = np.asarray(humidity_ratio_kg_kg_, float)
    pw = pressure_pa * w / (WATER_AIR_MOLAR_MASS_RATIO + w)
    return pw / saturation_vapour_pressure_pa(temperature_c)


def humidity_ratio_at_rh_kg_kg(temperature_c, rh, pressure_pa: float = 101325.0):
    """Humidity ratio of air at a temperature and relative humidity (0..1). [kg/kg]"""
    return humidity_ratio_kg_kg(np.asarray(rh, float) * saturation_vapour_pressure_pa(temperature_c), pressure_pa)


def coil_saturation_kg_kg(hvac, params: MoistureParams) -> float:
    """W_sat(T_c): the most humid air the coil can leave, saturated at the coil leaving temperature. [kg/kg]"""
    return float(saturation_humidity_ratio_kg_kg(hvac.coil_leaving_c, params.pressure_pa))


def default_zone_humidity_kg_kg(temperature_c, params: MoistureParams) -> np.ndarray:
    """The zone humidity a state without one starts from: ``initial_relative_humidity`` at the zone
    temperatures. [kg/kg]"""
    return humidity_ratio_at_rh_kg_kg(temperature_c, params.initial_relative_humidity, params.pressure_pa)


def moisture_gain_kg_s(latent_gains_kw, params: MoistureParams):
    """Water given off in the zones for a latent heat gain: Q_lat / h_fg. [kg/s]"""
    return np.asarray(latent_gains_kw, float) / params.latent_heat_kj_kg


# ---- the coil ----

def latent_coil_coefficients_kj_kg(zone_humidity_kg_kg, outdoor_humidity_kg_kg, outdoor_share, hvac,
                                   params: MoistureParams):
    """The wet coil's latent load per kg/s of each zone's supply air:
    beta_i = h_fg ((1 - f) W_i + f W_out - W_sat(T_c)), so that the latent load is sum_i mdot_i beta_i
    (:func:`latent_coil_load_kw`). [kJ/kg], shape of ``zone_humidity_kg_kg``

    Parameters
    ----------
    zone_humidity_kg_kg : array (..., n)
        Zone (return air) humidity ratios. [kg/kg]
    outdoor_humidity_kg_kg : array (...)
        Outdoor humidity ratio. [kg/kg]
    outdoor_share : array (...)
        Outdoor air share f of the air entering the coil (``twin.hvac.outdoor_air_share``). [-]
    """
    f = np.asarray(outdoor_share, float)[..., None]
    w_out = np.asarray(outdoor_humidity_kg_kg, float)[..., None]
    w_mix = (1.0 - f) * np.asarray(zone_humidity_kg_kg, float) + f * w_out
    return params.latent_heat_kj_kg * (w_mix - coil_saturation_kg_kg(hvac, params))


def latent_coil_load_kw(flow_kg_s, coefficients_kj_kg):
    """Each zone's share mdot_i beta_i of the wet coil's latent load; their sum over the zones is the
    latent load. Plain arithmetic, elementwise (numpy arrays or CasADi symbols). [kW]"""
    return flow_kg_s * coefficients_kj_kg


def coil_latent_kw(zone_humidity_kg_kg, flow_kg_s, outdoor_humidity_kg_kg, outdoor_share, hvac,
                   params: MoistureParams) -> np.ndarray:
    """The coil's latent load for airflows at zone and outdoor humidities: h_fg M max(W_mix - W_sat(T_c), 0),
    0 for a dry coil. [kW], shape (...)"""
    beta = latent_coil_coefficients_kj_kg(zone_humidity_kg_kg, outdoor_humidity_kg_kg, outdoor_share, hvac, params)
    return np.maximum(latent_coil_load_kw(np.asarray(flow_kg_s, float), beta).sum(axis=-1), 0.0)


# ---- the zones ----

def _phi1_phi2(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """phi_1(z) = (e^z - 1) / z and phi_2(z) = (e^z - 1 - z) / z^2, elementwise, series near 0."""
    small = np.abs(z) < 1e-5
    zs = np.where(small, 1.0, z)
    phi1 = np.where(small, 1.0 + z / 2.0 + z**2 / 6.0, np.expm1(zs) / zs)
    phi2 = np.where(small, 0.5 + z / 6.0 + z**2 / 24.0, (np.expm1(zs) - zs) / zs**2)
    return phi1, phi2


def zone_moisture_step(humidity_kg_kg, flow_kg_s, outdoor_humidity_kg_kg, moisture_gain_kg_s_, outdoor_share,
                       building, hvac, params: MoistureParams, dt_s: float):
    """The zones' humidity after ``dt_s`` with airflows, outdoor humidity, moisture gains and the outdoor
    air share held, and the coil's mean latent load over the step (exact within the coil's regime at the
    start of the step, see the module docstring).

    Parameters
    ----------
    humidity_kg_kg : array (B, n)
        Zone humidity ratios now. [kg/kg]
    flow_kg_s : array (B, n)
        Supply airflow per zone. [kg/s]
    outdoor_humidity_kg_kg : array (B,)
        Outdoor humidity ratio. [kg/kg]
    moisture_gain_kg_s_ : array (B, n)
        Water given off in each zone (occupants). [kg/s]
    outdoor_share : array (B,)
        Outdoor air share f of the air entering the coil. [-]
    dt_s : float
        Step. [s]

    Returns
    -------
    (humidity_kg_kg (B, n) after the step, latent_kw (B,) the coil's mean latent load over the step,
    wet (B,) whether the coil condensed, mean_humidity_kg_kg (B, n) the zones' mean over the step (exact
    for a wet coil or no airflow; the mean of the two ends for a dry coil, whose latent load is 0))
    """
    w0 = np.asarray(humidity_kg_kg, float)
    flow = np.asarray(flow_kg_s, float)
    w_out = np.asarray(outdoor_humidity_kg_kg, float)
    gain = np.asarray(moisture_gain_kg_s_, float)
    f = np.asarray(outdoor_share, float)
    mass = building.zone_air_mass_kg[None, :]
    inf = building.infiltration_kg_s[None, :]
    w_sc = coil_saturation_kg_kg(hvac, params)
    total = flow.sum(axis=-1)
    ret = np.where(total > 0, (flow * w0).sum(axis=-1) / np.where(total > 0, total, 1.0), 0.0)
    mix = (1.0 - f) * ret + f * w_out
    wet = (total > 0) & (mix > w_sc)
    dry = (total > 0) & ~wet

    # each zone on its own: the coil's supply at W_sat(T_c) (wet), or no supply at all
    k = (flow + inf) / mass                                       # [1/s]
    b = (np.where(wet[:, None], flow * w_sc, 0.0) + inf * w_out[:, None] + gain) / mass   # [kg/kg/s]
    decay = np.exp(-k * dt_s)
    phi1, phi2 = _phi1_phi2(-k * dt_s)
    w_end = decay * w0 + dt_s * phi1 * b
    w_mean = phi1 * w0 + dt_s * phi2 * b
    beta = latent_coil_coefficients_kj_kg(w_mean, w_out, f, hvac, params)
    latent = np.where(wet, np.maximum(latent_coil_load_kw(flow, beta).sum(axis=-1), 0.0), 0.0)

    if dry.any():
        # the supply is the mixed air: dW/dt = A W + c, A = -diag(k) + diag(mdot/m) (1 - f) mdot^T / M
        from .zones import expm_phi1  # the zones' batched matrix functions

        rows = np.nonzero(dry)[0]
        fl, m_ = flow[rows], mass[0]
        share = ((1.0 - f[rows]) / total[rows])[:, None] * fl          # (r, n): d W_ret / d W_j times (1 - f)
        a = -np.einsum("ri,ij->rij", k[rows], np.eye(fl.shape[1])) + (fl / m_)[:, :, None] * share[:, None, :]
        c = (fl * (f[rows] * w_out[rows])[:, None] + inf * w_out[rows][:, None] + gain[rows]) / m_
        e, phi = expm_phi1(a * dt_s)
        w_end[rows] = np.einsum("rij,rj->ri", e, w0[rows]) + dt_s * np.einsum("rij,rj->ri", phi, c)
        w_mean[rows] = 0.5 * (w0[rows] + w_end[rows])
    return w_end, latent, wet, w_mean
