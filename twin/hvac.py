"""HVAC: a central air handler with one supply fan and a chiller coil, VAV boxes per zone.

- Fan: P_f = k_f M^2, M = sum_i mdot_i the total supply flow.
- Zone cooling: Q_cool,i = c_p mdot_i (T_i - T_c), the heat the supply air takes out of zone i.
- Outdoor air: the air handler mixes outdoor air into the return air, the ventilation the occupants need
  (V, scheduled with the occupancy, ASHRAE 62.1's rates) or at least a fixed share f0 of the supply:
  f = max(f0, V / M), at most 1 (a supply smaller than the ventilation need is all outdoor air)
  (:func:`outdoor_air_share`). The outdoor air leaves the zones again as exhaust and exfiltration, so the
  zones see the same supply at T_c; the coil sees it.
- Coil sensible load: c_p M (T_s - T_c) with T_s = (1 - f) T_return + f T_out the mixed air entering the
  coil, T_return the flow-weighted zone temperature; equivalently (1 - f) sum_i Q_cool,i + f c_p M
  (T_out - T_c), which is linear in the zone cooling powers for a given share.
- Chiller: P_c = (max(sensible coil load, 0) + latent coil load) / COP (the paper's eta, used as a
  divisor); the latent load, the water the coil condenses, is the moisture model's (``twin/moisture.py``).

One model, many consumers: the plant evaluates these on arrays (:func:`hvac_power_kw`); the MPC family
takes the zone cooling powers as its decisions and builds its HVAC power from :func:`coil_load_kw` (with
the outdoor air share at its reference airflow), :func:`chiller_power_linear_kw` (the coil load is >= 0
there: Q_cool >= 0 and no outdoor air colder than the coil in the default building) and the fan. The only
nonlinearity left is the airflow that a cooling power needs, M = sum_i Q_cool,i / (c_p (T_i - T_c)),
inside the fan's k_f M^2: the MPC linearises M in (Q_cool, T) at a reference plan
(:func:`airflow_linearised_kg_s`) and the fan at a reference airflow (:func:`fan_power_tangent_kw`), and
prices the fan's curvature as a proximal term (controllers/mpc.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ._checks import check, fraction, positive

__all__ = [
    "HvacParams",
    "MIN_COIL_APPROACH_K",
    "outdoor_air_share",
    "ventilation_kg_s",
    "coil_sensible_kw",
    "fan_power_kw",
    "fan_power_tangent_kw",
    "zone_cooling_kw",
    "coil_load_kw",
    "chiller_power_kw",
    "chiller_power_linear_kw",
    "hvac_power_kw",
    "airflow_kg_s",
    "airflow_for_cooling_kg_s",
    "airflow_linearised_kg_s",
]

#: Smallest zone-minus-coil temperature difference used to convert a cooling power into an airflow (a
#: zone at the coil temperature cannot be cooled by supply air at all). [K]
MIN_COIL_APPROACH_K = 0.5


@dataclass(frozen=True)
class HvacParams:
    """Central air handler with one supply fan and a chiller coil, VAV boxes per zone.

    Fan: P_f = k_f M^2. Chiller: P_c = (c_p M (T_s - T_c) + latent) / COP, T_s the mixed air entering the
    coil (flow-weighted return air and outdoor air), M = sum_i mdot_i the total flow.
    """

    min_flow_kg_s: tuple[float, ...]
    """Lower airflow bound per zone. [kg/s]"""
    max_flow_kg_s: tuple[float, ...]
    """Upper airflow bound per zone. [kg/s]"""
    fan_coefficient_kw_s2_kg2: float = 0.30
    """k_f in P_f = k_f M^2, with M the total supply flow. [kW/(kg/s)^2]"""
    chiller_cop: float = 4.0
    """Coefficient of performance of the chiller (the paper's eta, used as a divisor). [-]"""
    supply_cp_kj_kg_k: float = 1.006
    """c_p of the supply air in the chiller formula. [kJ/(kg K)]"""
    coil_leaving_c: float = 12.0
    """Coil leaving (supply) air temperature T_c. [C]"""
    outdoor_air_fraction: float = 0.0
    """Smallest share f0 of outdoor air in the air entering the coil. [-]"""
    ventilation_l_s_per_person: float = 0.0
    """Outdoor air per occupant, R_p of ASHRAE 62.1 (2.5 for office space); 0 for none. [L/s]"""
    ventilation_l_s_per_m2: float = 0.0
    """Outdoor air per m2 of floor while occupied, R_a of ASHRAE 62.1 (0.3 for office space). [L/(s m2)]"""
    outdoor_air_density_kg_m3: float = 1.2
    """Density that turns the ventilation rates [L/s] into mass flows (ASHRAE's standard air). [kg/m3]"""

    def __post_init__(self) -> None:
        check(len(self.min_flow_kg_s) == len(self.max_flow_kg_s), "hvac", "min_flow_kg_s",
               f"as long as max_flow_kg_s ({len(self.max_flow_kg_s)})", self.min_flow_kg_s)
        positive(self, "min_flow_kg_s", strict=False)
        positive(self, "max_flow_kg_s", "fan_coefficient_kw_s2_kg2", "chiller_cop", "supply_cp_kj_kg_k")
        lo, hi = np.asarray(self.min_flow_kg_s), np.asarray(self.max_flow_kg_s)
        check(bool(np.all(lo <= hi)), "hvac", "min_flow_kg_s", "<= max_flow_kg_s zone by zone",
               self.min_flow_kg_s)
        check(math.isfinite(self.coil_leaving_c) and -10 <= self.coil_leaving_c <= 30, "hvac",
               "coil_leaving_c", "in [-10, 30] C", self.coil_leaving_c)
        fraction(self, "outdoor_air_fraction")
        positive(self, "ventilation_l_s_per_person", "ventilation_l_s_per_m2", strict=False)
        positive(self, "outdoor_air_density_kg_m3")

    @cached_property
    def flow_lo(self) -> np.ndarray:
        return np.asarray(self.min_flow_kg_s, float)

    @cached_property
    def flow_hi(self) -> np.ndarray:
        return np.asarray(self.max_flow_kg_s, float)


def ventilation_kg_s(people, floor_area_m2, occupied_share, hvac: HvacParams):
    """Outdoor air the occupants need, ASHRAE 62.1's breathing-zone rate R_p P + R_a A, with the area part
    scaled by the occupied share (none in an empty building). [kg/s]

    Parameters
    ----------
    people : array (...)
        Occupants. [-]
    floor_area_m2 : float
        Floor area served. [m2]
    occupied_share : array (...)
        Occupied share of the building (0 empty, 1 fully occupied). [-]
    """
    litres = (hvac.ventilation_l_s_per_person * np.asarray(people, float)
              + hvac.ventilation_l_s_per_m2 * floor_area_m2 * np.asarray(occupied_share, float))
    return litres * hvac.outdoor_air_density_kg_m3 / 1000.0


def outdoor_air_share(total_flow_kg_s, ventilation_kg_s_, hvac: HvacParams) -> np.ndarray:
    """Outdoor air share f of the air entering the coil: max(f0, V / M), at most 1; f0 where no air flows. [-]"""
    m = np.asarray(total_flow_kg_s, float)
    need = np.where(m > 0, np.asarray(ventilation_kg_s_, float) / np.where(m > 0, m, 1.0), 0.0)
    return np.minimum(np.maximum(hvac.outdoor_air_fraction, need), 1.0)


def fan_power_kw(total_flow_kg_s, hvac: HvacParams):
    """Supply fan power P_f = k_f M^2 of the total supply flow M (arrays or CasADi symbols). [kW]"""
    return hvac.fan_coefficient_kw_s2_kg2 * total_flow_kg_s**2


def fan_power_tangent_kw(total_flow_kg_s, reference_kg_s, hvac: HvacParams):
    """The fan's tangent at a reference airflow: k_f (2 M_ref M - M_ref^2); it under-estimates k_f M^2 by
    k_f (M - M_ref)^2 (the MPC's proximal term). [kW]"""
    return hvac.fan_coefficient_kw_s2_kg2 * (2.0 * reference_kg_s * total_flow_kg_s - reference_kg_s**2)


def zone_cooling_kw(temperature_c, flow_kg_s, hvac: HvacParams):
    """Q_cool,i = c_p mdot_i (T_i - T_c): heat removed from each zone by its supply air. [kW]"""
    return hvac.supply_cp_kj_kg_k * flow_kg_s * (temperature_c - hvac.coil_leaving_c)


def coil_load_kw(zone_cooling_total_kw, total_flow_kg_s, outdoor_c, hvac: HvacParams, outdoor_share=None):
    """Sensible coil load (1 - f) sum_i Q_cool,i + f c_p M (T_out - T_c) = c_p M (T_s - T_c), f the outdoor
    air share (``outdoor_share``; None: the fixed share f0). [kW]

    Plain arithmetic (arrays or CasADi symbols)."""
    f = hvac.outdoor_air_fraction if outdoor_share is None else outdoor_share
    return ((1.0 - f) * zone_cooling_total_kw
            + f * hvac.supply_cp_kj_kg_k * total_flow_kg_s * (outdoor_c - hvac.coil_leaving_c))


def chiller_power_kw(coil_load, hvac: HvacParams, latent_kw=0.0) -> np.ndarray:
    """P_c = (max(sensible coil load, 0) + latent coil load) / COP: a coil never heats. [kW]"""
    return (np.maximum(np.asarray(coil_load, float), 0.0) + np.asarray(latent_kw, float)) / hvac.chiller_cop


def chiller_power_linear_kw(coil_load, hvac: HvacParams, latent_kw=0.0):
    """P_c = (coil load + latent load) / COP, for a coil load known to be >= 0 (the MPC's form;
    arithmetic). [kW]"""
    return (coil_load + latent_kw) / hvac.chiller_cop


def coil_sensible_kw(temperature_c, flow_kg_s, outdoor_c, hvac: HvacParams, ventilation_kg_s_=0.0) -> np.ndarray:
    """Sensible coil load of airflows at zone temperatures, an outdoor temperature and a ventilation need,
    floored at 0 (a coil never heats). [kW], shape (...)

    Parameters
    ----------
    temperature_c : array (..., n)
        Zone (return air) temperatures. [C]
    flow_kg_s : array (..., n)
        Supply airflow per zone. [kg/s]
    outdoor_c : array (...)
        Outdoor air temperature. [C]
    ventilation_kg_s_ : array (...)
        Outdoor air the occupants need (:func:`ventilation_kg_s`). [kg/s]
    """
    flow = np.asarray(flow_kg_s, float)
    total = flow.sum(axis=-1)
    cooling = zone_cooling_kw(np.asarray(temperature_c, float), flow, hvac).sum(axis=-1)
    share = outdoor_air_share(total, ventilation_kg_s_, hvac)
    return np.maximum(coil_load_kw(cooling, total, np.asarray(outdoor_c, float), hvac, share), 0.0)


def hvac_power_kw(temperature_c, flow_kg_s, outdoor_c, hvac: HvacParams, ventilation_kg_s_=0.0,
                  latent_kw=0.0) -> tuple[np.ndarray, np.ndarray]:
    """(fan, chiller) electrical power of airflows at zone temperatures and an outdoor temperature, with the
    ventilation need and the coil's latent load (``twin.moisture.coil_latent_kw``; 0 for a sensible-only
    plant).

    Parameters
    ----------
    temperature_c : array (..., n)
        Zone (return air) temperatures. [C]
    flow_kg_s : array (..., n)
        Supply airflow per zone. [kg/s]
    outdoor_c : array (...)
        Outdoor air temperature. [C]
    ventilation_kg_s_ : array (...)
        Outdoor air the occupants need. [kg/s]
    latent_kw : array (...)
        Latent coil load. [kW]

    Returns
    -------
    (fan [kW], chiller [kW]), each of shape (...).
    """
    flow = np.asarray(flow_kg_s, float)
    coil = coil_sensible_kw(temperature_c, flow, outdoor_c, hvac, ventilation_kg_s_)
    return fan_power_kw(flow.sum(axis=-1), hvac), chiller_power_kw(coil, hvac, latent_kw)


def airflow_kg_s(cooling_kw, temperature_c, hvac: HvacParams):
    """The airflow that delivers zone cooling Q at zone temperature T: Q / (c_p (T - T_c)), the inverse of
    :func:`zone_cooling_kw` (no bounds; T must be above T_c). [kg/s]"""
    return cooling_kw / (hvac.supply_cp_kj_kg_k * (temperature_c - hvac.coil_leaving_c))


def airflow_for_cooling_kg_s(cooling_kw, temperature_c, hvac: HvacParams) -> np.ndarray:
    """:func:`airflow_kg_s` with T - T_c floored at :data:`MIN_COIL_APPROACH_K`, within the airflow bounds:
    the airflow command for a planned cooling power. [kg/s]"""
    t = np.maximum(np.asarray(temperature_c, float), hvac.coil_leaving_c + MIN_COIL_APPROACH_K)
    return np.clip(airflow_kg_s(np.asarray(cooling_kw, float), t, hvac), hvac.flow_lo, hvac.flow_hi)


def airflow_linearised_kg_s(cooling_kw, temperature_c, cooling_ref_kw, temperature_ref_c, hvac: HvacParams):
    """Each zone's airflow Q_i / (c_p (T_i - T_c)) linearised in (Q, T) at a reference (Q_ref, T_ref):
    [Q_i / D_i - Q_ref,i (T_i - T_ref,i) / D_i^2] / c_p with D_i = T_ref,i - T_c. Their sum over the zones
    is the linearised total airflow M.

    Plain arithmetic, elementwise (numpy arrays or CasADi symbols). [kg/s]"""
    d = temperature_ref_c - hvac.coil_leaving_c
    return (cooling_kw / d - cooling_ref_kw * (temperature_c - temperature_ref_c) / d**2) / hvac.supply_cp_kj_kg_k
