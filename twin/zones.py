"""Zones and their envelope: a multi-zone RC network, one thermal node per zone.

Zone balance (the zone air lumped with its furniture and structure)::

    C_i dT_i/dt = ua_i (T_out - T_i) + ua_g,i (T_g - T_i) + sum_j ua_ij (T_j - T_i) + mdot_i c_p (T_c - T_i) + Q_i

with ua_i the walls, windows, roof and infiltration to outdoors, ua_g,i a ground-coupled floor (to the
ground temperature T_g, a constant), Q_i the internal and solar gains [kW] (plus, for an estimator or an
MPC, an unmeasured disturbance).
In matrix form C dT/dt = -K T + ua T_out + ua_g T_g + Q + c_p mdot (T_c - T), K the conductance matrix.

Two exact discretisations, one for each kind of consumer:

- **Airflow held** (the plant, the Kalman filter): for airflows and inputs constant over a step,
  T+ = Phi T + Gamma b, Phi = exp(A dt), Gamma = dt phi_1(A dt), A = -C^-1 (K + diag(c_p mdot)),
  b = C^-1 (ua T_out + ua_g T_g + c_p mdot T_c + Q) (:func:`zone_transition`, :func:`zone_input_k_s`).
- **Cooling power held** (the MPC family): with the zone cooling Q_cool,i = c_p mdot_i (T_i - T_c) as the
  input instead of the airflow, the network is linear and time-invariant:
  T+ = Phi0 T + B0 (ua T_out + ua_g T_g + Q - Q_cool), Phi0 = exp(-C^-1 K dt), B0 = dt phi_1(-C^-1 K dt) C^-1
  (:func:`cooling_input_form`). It is exact for a cooling power held over the step; the plant holds
  the airflow instead, so the cooling it delivers drifts with the zone temperature within the step. The
  difference is the MPC's one modelling approximation on the zone side (tested against the plant).

The matrix functions are computed by a Taylor series with scaling and squaring, batched over buildings,
so the step is stable and accurate for any airflow and any capacitance (no step-size limit).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ._checks import check, fraction, positive
from .hvac import HvacParams

__all__ = [
    "THERMAL_MASS_CLASSES_KJ_M2K",
    "BuildingParams",
    "expm_phi1",
    "heat_input_kw",
    "zone_system",
    "zone_input_k_s",
    "zone_transition",
    "zone_step",
    "cooling_input_form",
    "solar_gains_kw",
    "FACADE_AZIMUTHS_DEG",
    "wall_irradiance_w_m2",
]

#: Orientations of the vertical planes whose irradiance a forecast carries (N, E, S, W): what a site's
#: weather forecast gives a model to compute its own solar gains from. [deg from north]
FACADE_AZIMUTHS_DEG = (0.0, 90.0, 180.0, 270.0)

#: ISO 13790:2008 table 12, internal heat capacity C_m per floor area, by thermal-mass class [kJ/(m2 K)].
THERMAL_MASS_CLASSES_KJ_M2K = {
    "very-light": 80.0,
    "light": 110.0,
    "medium": 165.0,
    "heavy": 260.0,
    "very-heavy": 370.0,
}




@dataclass(frozen=True)
class BuildingParams:
    """The zones and their envelope: a multi-zone RC network with one thermal node per zone.

    Each zone node lumps the zone air with its furniture and structure (ISO 13790 thermal-mass class),
    so zone time constants are hours, not the sub-second air-only constants of the paper's released code.
    """

    zone_names: tuple[str, ...]
    """Zone labels, one per zone. [-]"""
    zone_volume_m3: tuple[float, ...]
    """Zone air volume. [m3]"""
    exterior_walls: tuple[tuple[int, float, float], ...]
    """Exterior walls as (zone index from 0, gross area [m2], outward azimuth [deg from north])."""
    interior_walls: tuple[tuple[int, int, float], ...]
    """Interior walls as (zone index, zone index, area [m2]), zone indices from 0."""
    zone_height_m: float = 3.0
    """Floor-to-ceiling height; floor area = volume / height. [m]"""
    u_exterior_w_m2k: float = 2.29
    """U-value of the opaque exterior walls. [W/(m2 K)]"""
    u_interior_w_m2k: float = 1.49
    """U-value of the interior walls. [W/(m2 K)]"""
    h_outside_w_m2k: float = 10.0
    """Outside surface film coefficient, for the sol-air gain of opaque surfaces. [W/(m2 K)]"""
    air_density_kg_m3: float = 1.05
    """Air density. [kg/m3]"""
    air_cp_kj_kg_k: float = 1.007
    """Specific heat of zone air. [kJ/(kg K)]"""
    window_to_wall_ratio: float = 0.30
    """Glazed share of each exterior wall's gross area. [-]"""
    u_window_w_m2k: float = 3.0
    """U-value of the windows. [W/(m2 K)]"""
    window_shgc: float = 0.40
    """Solar heat gain coefficient of the windows. [-]"""
    wall_solar_absorptance: float = 0.6
    """Solar absorptance of the opaque exterior walls. [-]"""
    roof_u_w_m2k: float = 0.45
    """U-value of the roof over each zone (roof area = floor area); 0 for an adiabatic ceiling. [W/(m2 K)]"""
    roof_solar_absorptance: float = 0.7
    """Solar absorptance of the roof. [-]"""
    infiltration_ach: float = 0.5
    """Outdoor-air infiltration. [1/h]"""
    floor_u_w_m2k: float = 0.0
    """U-value of a ground-coupled floor under every zone (floor area; the equivalent U of ISO 13370 for a
    slab on the ground); 0 for an adiabatic floor. [W/(m2 K)]"""
    ground_temperature_c: float = 27.0
    """Temperature on the ground side of the floor: the annual mean outdoor temperature (the steady
    state of ISO 13370). [C]"""
    thermal_mass_class: str = "medium"
    """ISO 13790 thermal-mass class (very-light, light, medium, heavy, very-heavy)."""
    extra_capacitance_kj_k: tuple[float, ...] | None = None
    """Optional per-zone override of the total zone capacitance (replaces air + mass). [kJ/K]"""
    name: str = "building"
    """Label. [-]"""
    # ---- multipliers on the derived network: what a model differs by (``[model]``, ``cotwin calibrate``) ----
    capacitance_scale: tuple[float, ...] | None = None
    """Per-zone multiplier on the zone capacitance (None: 1). [-]"""
    ua_exterior_scale: tuple[float, ...] | None = None
    """Per-zone multiplier on the conductance to outdoors (walls, windows, roof, infiltration; None: 1). [-]"""
    ua_interior_scale: float = 1.0
    """Multiplier on every interior wall's conductance. [-]"""
    solar_aperture_scale: tuple[float, ...] | None = None
    """Per-zone multiplier on the solar gains (the zone's effective solar aperture; None: 1). [-]"""
    internal_gains_scale: tuple[float, ...] | None = None
    """Per-zone multiplier on the scheduled internal gains that reach the zone's node (None: 1). A model's
    parameter: in a plant it would part the zones' heat from the electrical load that makes it, so the
    building family varies the load densities instead. [-]"""

    def __post_init__(self) -> None:
        n = len(self.zone_names)
        check(n >= 1, "building", "zone_names", "a non-empty list", self.zone_names)
        check(len(self.zone_volume_m3) == n, "building", "zone_volume_m3", f"a list of {n} volumes",
               self.zone_volume_m3)
        positive(self, "zone_volume_m3", "zone_height_m", "air_density_kg_m3", "air_cp_kj_kg_k",
                  "h_outside_w_m2k")
        positive(self, "u_exterior_w_m2k", "u_interior_w_m2k", "u_window_w_m2k", "roof_u_w_m2k",
                  "infiltration_ach", "floor_u_w_m2k", strict=False)
        check(math.isfinite(self.ground_temperature_c) and -30.0 <= self.ground_temperature_c <= 50.0, "building",
              "ground_temperature_c", "in [-30, 50] C", self.ground_temperature_c)
        fraction(self, "window_to_wall_ratio", "window_shgc", "wall_solar_absorptance",
                  "roof_solar_absorptance")
        check(self.thermal_mass_class in THERMAL_MASS_CLASSES_KJ_M2K, "building", "thermal_mass_class",
               f"one of {sorted(THERMAL_MASS_CLASSES_KJ_M2K)}", self.thermal_mass_class)
        for k, wall in enumerate(self.exterior_walls):
            check(len(wall) == 3 and 0 <= int(wall[0]) < n and wall[1] > 0, "building",
                   f"exterior_walls[{k}]", f"[zone 1..{n}, area > 0, azimuth]", wall)
        for k, wall in enumerate(self.interior_walls):
            ok = len(wall) == 3 and 0 <= int(wall[0]) < n and 0 <= int(wall[1]) < n and wall[0] != wall[1]
            check(ok and wall[2] > 0, "building", f"interior_walls[{k}]",
                   f"[zone, other zone, area > 0] with zones in 1..{n}", wall)
        if self.extra_capacitance_kj_k is not None:
            check(len(self.extra_capacitance_kj_k) == n, "building", "extra_capacitance_kj_k",
                   f"a list of {n} values", self.extra_capacitance_kj_k)
            positive(self, "extra_capacitance_kj_k")
        for name in ("capacitance_scale", "ua_exterior_scale", "solar_aperture_scale", "internal_gains_scale"):
            v = getattr(self, name)
            if v is not None:
                check(len(v) == n, "building", name, f"a list of {n} values", v)
        positive(self, "ua_interior_scale", strict=False)
        for name in ("capacitance_scale", "ua_exterior_scale"):
            if getattr(self, name) is not None:
                positive(self, name)
        for name in ("solar_aperture_scale", "internal_gains_scale"):
            if getattr(self, name) is not None:
                positive(self, name, strict=False)

    # ---- derived quantities (one place; every consumer calls these) ----
    @property
    def n_zones(self) -> int:
        return len(self.zone_names)

    @cached_property
    def floor_area_m2(self) -> np.ndarray:
        """Floor area per zone. [m2]"""
        return np.asarray(self.zone_volume_m3, float) / self.zone_height_m

    @cached_property
    def capacitance_kj_k(self) -> np.ndarray:
        """Effective zone capacitance: air plus the thermal-mass class times floor area. [kJ/K]"""
        if self.extra_capacitance_kj_k is not None:
            c = np.asarray(self.extra_capacitance_kj_k, float)
        else:
            air = self.air_density_kg_m3 * np.asarray(self.zone_volume_m3, float) * self.air_cp_kj_kg_k
            c = air + THERMAL_MASS_CLASSES_KJ_M2K[self.thermal_mass_class] * self.floor_area_m2
        return c * _scale(self.capacitance_scale, self.n_zones)

    @cached_property
    def window_area_m2(self) -> np.ndarray:
        """Window area per exterior wall (same order as ``exterior_walls``). [m2]"""
        return np.array([w[1] for w in self.exterior_walls], float) * self.window_to_wall_ratio

    @cached_property
    def wall_zone(self) -> np.ndarray:
        return np.array([int(w[0]) for w in self.exterior_walls], int)

    @cached_property
    def wall_azimuth_deg(self) -> np.ndarray:
        return np.array([float(w[2]) for w in self.exterior_walls], float)

    @cached_property
    def zone_air_mass_kg(self) -> np.ndarray:
        """Mass of each zone's air, rho V. [kg]"""
        return self.air_density_kg_m3 * np.asarray(self.zone_volume_m3, float)

    @cached_property
    def infiltration_kg_s(self) -> np.ndarray:
        """Outdoor air leaking into each zone (and as much leaving it), ACH / 3600 x rho V. [kg/s]"""
        return self.infiltration_ach / 3600.0 * self.zone_air_mass_kg

    @cached_property
    def ua_exterior_kw_k(self) -> np.ndarray:
        """Conductance from each zone to outdoors: opaque walls, windows, roof, infiltration. [kW/K]"""
        n = self.n_zones
        ua = np.zeros(n)
        gross = np.array([w[1] for w in self.exterior_walls], float)
        opaque = gross * (1.0 - self.window_to_wall_ratio)
        np.add.at(ua, self.wall_zone, opaque * self.u_exterior_w_m2k + self.window_area_m2 * self.u_window_w_m2k)
        ua += self.floor_area_m2 * self.roof_u_w_m2k
        return (ua / 1000.0 + self.infiltration_kg_s * self.air_cp_kj_kg_k) * _scale(self.ua_exterior_scale, n)

    @cached_property
    def ua_ground_kw_k(self) -> np.ndarray:
        """Conductance from each zone to the ground through its floor. [kW/K]"""
        return self.floor_area_m2 * self.floor_u_w_m2k / 1000.0

    @cached_property
    def ua_interior_kw_k(self) -> np.ndarray:
        """Symmetric matrix of zone-to-zone conductances, zero diagonal. [kW/K]"""
        n = self.n_zones
        m = np.zeros((n, n))
        for i, j, area in self.interior_walls:
            m[int(i), int(j)] += area * self.u_interior_w_m2k / 1000.0
            m[int(j), int(i)] += area * self.u_interior_w_m2k / 1000.0
        return m * self.ua_interior_scale

    @cached_property
    def conductance_kw_k(self) -> np.ndarray:
        """Conductance matrix K of the network, C dT/dt = -K T + ua_ext T_out + ua_g T_g + ...: the Laplacian
        of the interior walls plus the exterior and ground conductances on the diagonal. [kW/K]"""
        u = self.ua_interior_kw_k
        return np.diag(self.ua_exterior_kw_k + self.ua_ground_kw_k + u.sum(axis=1)) - u

    @cached_property
    def time_constant_h(self) -> np.ndarray:
        """Each zone's time constant to outdoors with no airflow and neighbours at its temperature. [h]"""
        return self.capacitance_kj_k / np.maximum(self.ua_exterior_kw_k, 1e-12) / 3600.0




_TAYLOR_ORDER = 8
_TAYLOR_NORM = 0.25


def expm_phi1(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Matrix exponential exp(Z) and phi_1(Z) = sum_k Z^k / (k+1)! of a batch of square matrices.

    Parameters
    ----------
    z : array (..., n, n)
        Matrices (dimensionless, e.g. A dt).

    Returns
    -------
    (exp(Z), phi_1(Z)), each (..., n, n). phi_1(Z) = Z^-1 (exp(Z) - I) where Z is invertible.
    """
    z = np.asarray(z, float)
    n = z.shape[-1]
    eye = np.eye(n)
    norm = float(np.max(np.abs(z).sum(axis=-2))) if z.size else 0.0
    s = max(0, int(np.ceil(np.log2(norm / _TAYLOR_NORM)))) if norm > _TAYLOR_NORM else 0
    zs = z / (2.0**s)
    # Horner for phi_1 = sum_{k=0}^{q} zs^k / (k+1)!
    fact = [1.0]
    for k in range(1, _TAYLOR_ORDER + 2):
        fact.append(fact[-1] * k)
    phi = eye / fact[_TAYLOR_ORDER + 1] + np.zeros_like(zs)
    for k in range(_TAYLOR_ORDER - 1, -1, -1):
        phi = eye / fact[k + 1] + zs @ phi
    e = eye + zs @ phi
    for _ in range(s):
        phi = 0.5 * phi @ (e + eye)
        e = e @ e
    return e, phi


def heat_input_kw(outdoor_c, gains_kw, building: BuildingParams):
    """Heat reaching each zone from outdoors, the ground and the gains: ua T_out + ua_g T_g + Q. [kW]

    ``outdoor_c`` (..., 1) or a scalar, ``gains_kw`` (..., n); plain arithmetic, so it also builds the
    right-hand side of the MPC's zone dynamics.
    """
    return (building.ua_exterior_kw_k * outdoor_c + building.ua_ground_kw_k * building.ground_temperature_c
            + gains_kw)


def zone_heat_balance_kw(temperature_c, flow_kg_s, outdoor_c, gains_kw, building: BuildingParams, hvac: HvacParams,
                         ua_exterior_kw_k=None, interior_scale=1.0):
    """Net heat into each zone of one building, C dT/dt: ua (T_out - T) + ua_g (T_g - T) + s sum_j ua_ij (T_j - T)
    + c_p mdot (T_c - T) + Q. [kW]

    The zone balance as the continuous-time right-hand side, for a consumer that integrates it itself (the
    calibration's multiple shooting): numpy vectors (n,) or CasADi column symbols (n, 1), with the exterior
    conductances ``ua_exterior_kw_k`` (default the building's) and a factor ``interior_scale`` on the
    interior walls given as numbers or symbols (what a calibration estimates). The plant's exact step
    (:func:`zone_system`, :func:`zone_input_k_s`) is this balance divided by C.
    """
    ua = building.ua_exterior_kw_k if ua_exterior_kw_k is None else ua_exterior_kw_k
    kint = building.ua_interior_kw_k
    t = temperature_c
    if isinstance(t, np.ndarray):
        exchange = kint @ t - kint.sum(axis=1) * t
        ground = building.ua_ground_kw_k
    else:  # a CasADi symbol
        import casadi as ca

        exchange = ca.mtimes(ca.DM(kint), t) - ca.DM(kint.sum(axis=1)) * t
        ground = ca.DM(building.ua_ground_kw_k)
    return (ua * (outdoor_c - t) + ground * (building.ground_temperature_c - t) + interior_scale * exchange
            + hvac.supply_cp_kj_kg_k * flow_kg_s * (hvac.coil_leaving_c - t) + gains_kw)


def zone_system(flow_kg_s: np.ndarray, building: BuildingParams, hvac: HvacParams) -> np.ndarray:
    """System matrix A of the zone network for given airflows, dT/dt = A T + b. [1/s]

    Parameters
    ----------
    flow_kg_s : array (B, n)
        Supply airflow per zone. [kg/s]

    Returns
    -------
    A : array (B, n, n). [1/s]
    """
    flow = np.asarray(flow_kg_s, float)
    k = building.conductance_kw_k
    c = building.capacitance_kj_k
    return -(k[None, :, :] + _diag(hvac.supply_cp_kj_kg_k * flow)) / c[None, :, None]


def zone_input_k_s(outdoor_c, flow_kg_s, gains_kw, building: BuildingParams, hvac: HvacParams) -> np.ndarray:
    """Input vector b of the zone network, dT/dt = A T + b: C^-1 (ua T_out + ua_g T_g + c_p mdot T_c + Q). [K/s]

    Parameters
    ----------
    outdoor_c : array (B,) or (B, S)
        Outdoor air temperature. [C]
    flow_kg_s : array (B, n)
        Supply airflow per zone. [kg/s]
    gains_kw : array (B, n) or (B, S, n)
        Internal plus solar heat gains per zone (and any disturbance). [kW]
    """
    outdoor = np.asarray(outdoor_c, float)[..., None]
    flow = np.asarray(flow_kg_s, float)
    if np.ndim(gains_kw) == 3:
        flow = flow[:, None, :]
    supply = hvac.supply_cp_kj_kg_k * flow * hvac.coil_leaving_c
    return (heat_input_kw(outdoor, np.asarray(gains_kw, float), building) + supply) / building.capacitance_kj_k


def zone_transition(flow_kg_s, building: BuildingParams, hvac: HvacParams, dt_s: float):
    """Exact discrete-time transition over ``dt_s`` for airflows held constant.

    Returns
    -------
    (Phi, Gamma) : arrays (B, n, n); T(t + dt) = Phi T(t) + Gamma b with b from :func:`zone_input_k_s`.
    Gamma has units of seconds.
    """
    a = zone_system(flow_kg_s, building, hvac)
    e, phi = expm_phi1(a * dt_s)
    return e, phi * dt_s


def zone_step(temperature_c, flow_kg_s, outdoor_c, gains_kw, building: BuildingParams, hvac: HvacParams,
              dt_s: float) -> np.ndarray:
    """Zone temperatures after ``dt_s`` with airflow, outdoor temperature and gains held constant.

    Parameters
    ----------
    temperature_c : array (B, n)
        Zone temperatures now. [C]
    flow_kg_s : array (B, n)
        Supply airflow per zone. [kg/s]
    outdoor_c : array (B,)
        Outdoor air temperature. [C]
    gains_kw : array (B, n)
        Heat gains per zone. [kW]
    dt_s : float
        Step. [s]

    Returns
    -------
    array (B, n), zone temperatures after the step. [C]
    """
    phi, gamma = zone_transition(flow_kg_s, building, hvac, dt_s)
    b = zone_input_k_s(outdoor_c, flow_kg_s, gains_kw, building, hvac)
    return _matvec(phi, temperature_c) + _matvec(gamma, b)


def cooling_input_form(building: BuildingParams, dt_s) -> tuple[np.ndarray, np.ndarray]:
    """The cooling-power-held discretisation: T+ = Phi0 T + B0 (ua T_out + Q - Q_cool).

    Parameters
    ----------
    dt_s : float or array (K,)
        Step length(s). [s]

    Returns
    -------
    (Phi0, B0) : (n, n) each for a scalar ``dt_s``, (K, n, n) for an array; B0 in K/kW.
    """
    dts = np.atleast_1d(np.asarray(dt_s, float))
    a0 = -building.conductance_kw_k / building.capacitance_kj_k[:, None]
    e, phi = expm_phi1(a0[None, :, :] * dts[:, None, None])
    b0 = phi * dts[:, None, None] / building.capacitance_kj_k[None, None, :]
    if np.ndim(dt_s) == 0:
        return e[0], b0[0]
    return e, b0


def solar_gains_kw(wall_irradiance_w_m2, horizontal_irradiance_w_m2, building: BuildingParams) -> np.ndarray:
    """Solar heat gains per zone: transmitted through the windows (SHGC) and absorbed by the opaque walls
    and the roof, of which the sol-air share alpha U / h_o reaches the zone. [kW]

    Parameters
    ----------
    wall_irradiance_w_m2 : array (N, walls)
        Irradiance on each exterior wall's plane, in the order of ``building.exterior_walls``. [W/m2]
    horizontal_irradiance_w_m2 : array (N,)
        Irradiance on the roof (GHI). [W/m2]

    Returns
    -------
    array (N, n), times the building's ``solar_aperture_scale``. [kW]
    """
    gross = np.array([w[1] for w in building.exterior_walls], float)
    window = building.window_area_m2
    w_per_w_m2 = (window * building.window_shgc
                  + (gross - window) * building.wall_solar_absorptance * building.u_exterior_w_m2k
                  / building.h_outside_w_m2k)
    per_wall = np.asarray(wall_irradiance_w_m2, float) * w_per_w_m2[None, :]
    gains = np.zeros((per_wall.shape[0], building.n_zones))
    np.add.at(gains.T, building.wall_zone, per_wall.T)
    roof = (building.floor_area_m2 * building.roof_solar_absorptance * building.roof_u_w_m2k
            / building.h_outside_w_m2k)
    gains += roof[None, :] * np.asarray(horizontal_irradiance_w_m2, float)[:, None]
    return gains / 1000.0 * _scale(building.solar_aperture_scale, building.n_zones)


def wall_irradiance_w_m2(facade_irradiance_w_m2, building: BuildingParams) -> np.ndarray:
    """Irradiance on each of ``building``'s exterior walls from the irradiance on the vertical planes of
    :data:`FACADE_AZIMUTHS_DEG`. [W/m2]

    Parameters
    ----------
    facade_irradiance_w_m2 : array (N, 4)
        Irradiance on vertical planes facing N, E, S, W. [W/m2]

    Returns
    -------
    array (N, walls), in the order of ``building.exterior_walls``. Raises ValueError for a wall facing
    another direction (its irradiance is not in a forecast).
    """
    cols = []
    for k, az in enumerate(building.wall_azimuth_deg):
        hit = [i for i, a in enumerate(FACADE_AZIMUTHS_DEG) if abs((az - a + 180.0) % 360.0 - 180.0) < 1e-6]
        if not hit:
            raise ValueError(f"building.exterior_walls[{k}] faces {az:g} deg; a forecast carries the irradiance "
                             f"of facades facing {list(FACADE_AZIMUTHS_DEG)} deg only")
        cols.append(hit[0])
    return np.asarray(facade_irradiance_w_m2, float)[:, cols]


def _scale(v, n: int) -> np.ndarray:
    """A per-zone multiplier field as an array (None: ones)."""
    return np.ones(n) if v is None else np.asarray(v, float)


def _diag(v: np.ndarray) -> np.ndarray:
    n = v.shape[-1]
    out = np.zeros(v.shape + (n,))
    idx = np.arange(n)
    out[..., idx, idx] = v
    return out


def _matvec(m: np.ndarray, v: np.ndarray) -> np.ndarray:
    return np.einsum("bij,bj->bi", m, v)
