"""Parameters of the plant, one frozen dataclass per component.

Every field carries its unit in its name or docstring; ``__post_init__`` validates each field and names
the field and the bad value in the message. Derived quantities (the thermal network, capacitances) are
properties computed from the fields, so that the simulator, the MPC and the estimator all derive them
from the same numbers.

Units: kW, kWh, kJ, K or C, kg/s, m, m2, m3, s; see ``docs/model.md`` for the glossary.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from functools import cached_property

import numpy as np

__all__ = [
    "THERMAL_MASS_CLASSES_KJ_M2K",
    "BuildingParams",
    "HvacParams",
    "PvParams",
    "BatteryParams",
    "DieselParams",
    "GridParams",
    "PlantParams",
    "ParameterError",
]

#: ISO 13790:2008 table 12, internal heat capacity C_m per floor area, by thermal-mass class [kJ/(m2 K)].
THERMAL_MASS_CLASSES_KJ_M2K = {
    "very-light": 80.0,
    "light": 110.0,
    "medium": 165.0,
    "heavy": 260.0,
    "very-heavy": 370.0,
}


class ParameterError(ValueError):
    """A parameter value that is out of its physical range (the message names field and value)."""


def _check(cond: bool, where: str, name: str, rule: str, value) -> None:
    if not cond:
        raise ParameterError(f"{where}.{name} must be {rule}, got {value!r}")


def _positive(obj, *names: str, strict: bool = True) -> None:
    where = type(obj).__name__.removesuffix("Params").lower()
    for name in names:
        v = getattr(obj, name)
        ok = np.all(np.isfinite(np.asarray(v, float))) and (
            np.all(np.asarray(v) > 0) if strict else np.all(np.asarray(v) >= 0)
        )
        _check(bool(ok), where, name, "> 0" if strict else ">= 0", v)


def _fraction(obj, *names: str, lo: float = 0.0, hi: float = 1.0, closed: bool = True) -> None:
    where = type(obj).__name__.removesuffix("Params").lower()
    for name in names:
        v = getattr(obj, name)
        ok = math.isfinite(v) and ((lo <= v <= hi) if closed else (lo < v < hi))
        rule = f"in [{lo}, {hi}]" if closed else f"in ({lo}, {hi})"
        _check(ok, where, name, rule, v)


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
    thermal_mass_class: str = "medium"
    """ISO 13790 thermal-mass class (very-light, light, medium, heavy, very-heavy)."""
    extra_capacitance_kj_k: tuple[float, ...] | None = None
    """Optional per-zone override of the total zone capacitance (replaces air + mass). [kJ/K]"""
    name: str = "building"
    """Label. [-]"""

    def __post_init__(self) -> None:
        n = len(self.zone_names)
        _check(n >= 1, "building", "zone_names", "a non-empty list", self.zone_names)
        _check(len(self.zone_volume_m3) == n, "building", "zone_volume_m3", f"a list of {n} volumes",
               self.zone_volume_m3)
        _positive(self, "zone_volume_m3", "zone_height_m", "air_density_kg_m3", "air_cp_kj_kg_k",
                  "h_outside_w_m2k")
        _positive(self, "u_exterior_w_m2k", "u_interior_w_m2k", "u_window_w_m2k", "roof_u_w_m2k",
                  "infiltration_ach", strict=False)
        _fraction(self, "window_to_wall_ratio", "window_shgc", "wall_solar_absorptance",
                  "roof_solar_absorptance")
        _check(self.thermal_mass_class in THERMAL_MASS_CLASSES_KJ_M2K, "building", "thermal_mass_class",
               f"one of {sorted(THERMAL_MASS_CLASSES_KJ_M2K)}", self.thermal_mass_class)
        for k, wall in enumerate(self.exterior_walls):
            _check(len(wall) == 3 and 0 <= int(wall[0]) < n and wall[1] > 0, "building",
                   f"exterior_walls[{k}]", f"[zone 1..{n}, area > 0, azimuth]", wall)
        for k, wall in enumerate(self.interior_walls):
            ok = len(wall) == 3 and 0 <= int(wall[0]) < n and 0 <= int(wall[1]) < n and wall[0] != wall[1]
            _check(ok and wall[2] > 0, "building", f"interior_walls[{k}]",
                   f"[zone, other zone, area > 0] with zones in 1..{n}", wall)
        if self.extra_capacitance_kj_k is not None:
            _check(len(self.extra_capacitance_kj_k) == n, "building", "extra_capacitance_kj_k",
                   f"a list of {n} values", self.extra_capacitance_kj_k)
            _positive(self, "extra_capacitance_kj_k")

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
            return np.asarray(self.extra_capacitance_kj_k, float)
        air = self.air_density_kg_m3 * np.asarray(self.zone_volume_m3, float) * self.air_cp_kj_kg_k
        return air + THERMAL_MASS_CLASSES_KJ_M2K[self.thermal_mass_class] * self.floor_area_m2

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
    def ua_exterior_kw_k(self) -> np.ndarray:
        """Conductance from each zone to outdoors: opaque walls, windows, roof, infiltration. [kW/K]"""
        n = self.n_zones
        ua = np.zeros(n)
        gross = np.array([w[1] for w in self.exterior_walls], float)
        opaque = gross * (1.0 - self.window_to_wall_ratio)
        np.add.at(ua, self.wall_zone, opaque * self.u_exterior_w_m2k + self.window_area_m2 * self.u_window_w_m2k)
        ua += self.floor_area_m2 * self.roof_u_w_m2k
        ua_w = ua
        infiltration_w = (self.infiltration_ach / 3600.0 * np.asarray(self.zone_volume_m3, float)
                          * self.air_density_kg_m3 * self.air_cp_kj_kg_k * 1000.0)
        return (ua_w + infiltration_w) / 1000.0

    @cached_property
    def ua_interior_kw_k(self) -> np.ndarray:
        """Symmetric matrix of zone-to-zone conductances, zero diagonal. [kW/K]"""
        n = self.n_zones
        m = np.zeros((n, n))
        for i, j, area in self.interior_walls:
            m[int(i), int(j)] += area * self.u_interior_w_m2k / 1000.0
            m[int(j), int(i)] += area * self.u_interior_w_m2k / 1000.0
        return m

    @cached_property
    def conductance_kw_k(self) -> np.ndarray:
        """Conductance matrix K of the network, C dT/dt = -K T + ua_ext T_out + ...: the Laplacian of
        the interior walls plus the exterior conductances on the diagonal. [kW/K]"""
        u = self.ua_interior_kw_k
        return np.diag(self.ua_exterior_kw_k + u.sum(axis=1)) - u

    @cached_property
    def time_constant_h(self) -> np.ndarray:
        """Each zone's time constant to outdoors with no airflow and neighbours at its temperature. [h]"""
        return self.capacitance_kj_k / np.maximum(self.ua_exterior_kw_k, 1e-12) / 3600.0


@dataclass(frozen=True)
class HvacParams:
    """Central air handler with one supply fan and a chiller coil, VAV boxes per zone.

    Fan: P_f = k_f (sum_i mdot_i)^2. Chiller: P_c = c_p / COP * M * (T_s - T_c), T_s the mixed air
    entering the coil (flow-weighted return air, plus an outdoor-air fraction), M the total flow.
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
    """Share of outdoor air in the air entering the coil. [-]"""

    def __post_init__(self) -> None:
        _check(len(self.min_flow_kg_s) == len(self.max_flow_kg_s), "hvac", "min_flow_kg_s",
               f"as long as max_flow_kg_s ({len(self.max_flow_kg_s)})", self.min_flow_kg_s)
        _positive(self, "min_flow_kg_s", strict=False)
        _positive(self, "max_flow_kg_s", "fan_coefficient_kw_s2_kg2", "chiller_cop", "supply_cp_kj_kg_k")
        lo, hi = np.asarray(self.min_flow_kg_s), np.asarray(self.max_flow_kg_s)
        _check(bool(np.all(lo <= hi)), "hvac", "min_flow_kg_s", "<= max_flow_kg_s zone by zone",
               self.min_flow_kg_s)
        _check(math.isfinite(self.coil_leaving_c) and -10 <= self.coil_leaving_c <= 30, "hvac",
               "coil_leaving_c", "in [-10, 30] C", self.coil_leaving_c)
        _fraction(self, "outdoor_air_fraction")

    @cached_property
    def flow_lo(self) -> np.ndarray:
        return np.asarray(self.min_flow_kg_s, float)

    @cached_property
    def flow_hi(self) -> np.ndarray:
        return np.asarray(self.max_flow_kg_s, float)


@dataclass(frozen=True)
class PvParams:
    """Rooftop PV array, P = A y r R (the paper's eq. 1) on plane-of-array irradiance."""

    area_m2: float = 100.0
    """Panel area A. [m2]"""
    panel_yield: float = 0.20
    """Panel yield y (module efficiency at STC). [-]"""
    performance_ratio: float = 0.78
    """Performance ratio R (inverter, wiring, soiling, mismatch). [-]"""
    tilt_deg: float = 22.5
    """Panel tilt from horizontal. [deg]"""
    azimuth_deg: float = 180.0
    """Panel azimuth (180 = facing south). [deg]"""
    temperature_coefficient_per_k: float = -0.004
    """Power temperature coefficient for cell-temperature derating; 0 disables derating. [1/K]"""
    noct_c: float = 45.0
    """Nominal operating cell temperature. [C]"""

    def __post_init__(self) -> None:
        _positive(self, "area_m2", strict=False)
        _fraction(self, "panel_yield", "performance_ratio")
        _check(0 <= self.tilt_deg <= 90, "pv", "tilt_deg", "in [0, 90]", self.tilt_deg)
        _check(-0.02 <= self.temperature_coefficient_per_k <= 0, "pv", "temperature_coefficient_per_k",
               "in [-0.02, 0]", self.temperature_coefficient_per_k)

    @property
    def peak_kw(self) -> float:
        """Output at 1 kW/m2 before temperature derating. [kW]"""
        return self.area_m2 * self.panel_yield * self.performance_ratio


@dataclass(frozen=True)
class BatteryParams:
    """Battery energy storage (the paper's eq. 2 in kW and kWh, separate efficiencies)."""

    capacity_kwh: float = 30.0
    """Usable-plus-reserve energy capacity. [kWh]"""
    max_charge_kw: float = 15.0
    """Charging power limit (at the bus). [kW]"""
    max_discharge_kw: float = 15.0
    """Discharging power limit (at the bus). [kW]"""
    charge_efficiency: float = 0.95
    """Share of bus energy stored while charging. [-]"""
    discharge_efficiency: float = 0.95
    """Share of stored energy delivered to the bus while discharging. [-]"""
    self_discharge_per_h: float = 0.0004
    """Fractional self-discharge per hour (0.04 %/h, the paper's figure). [1/h]"""
    soc_margin: float = 0.05
    """gamma: SOC is kept in [gamma, 1 - gamma]. [-]"""

    def __post_init__(self) -> None:
        _positive(self, "capacity_kwh", "max_charge_kw", "max_discharge_kw")
        _fraction(self, "charge_efficiency", "discharge_efficiency", lo=0.0, hi=1.0)
        _check(self.charge_efficiency > 0 and self.discharge_efficiency > 0, "battery", "efficiency",
               "> 0", (self.charge_efficiency, self.discharge_efficiency))
        _fraction(self, "self_discharge_per_h", hi=0.5)
        _fraction(self, "soc_margin", lo=0.0, hi=0.45)

    @property
    def soc_min(self) -> float:
        return self.soc_margin

    @property
    def soc_max(self) -> float:
        return 1.0 - self.soc_margin


@dataclass(frozen=True)
class DieselParams:
    """Diesel generator: first-order lag to its command, a minimum stable load, linear fuel curve."""

    rated_kw: float = 25.0
    """Rated (maximum) output. [kW]"""
    min_kw: float = 7.5
    """Minimum stable output while running (30 % of rated). [kW]"""
    lag_s: float = 60.0
    """Time constant of the first-order response to the command. [s]"""
    fuel_slope_l_per_kwh: float = 0.246
    """Fuel curve slope (Skarstein & Uhlen 1989). [L/kWh]"""
    fuel_intercept_l_per_h_per_kw: float = 0.08415
    """No-load fuel per rated kW while running. [L/(h kW)]"""
    fuel_price_rs_per_l: float = 90.76
    """Diesel price, Kolkata retail 15 Mar 2024. [Rs/L]"""

    def __post_init__(self) -> None:
        _positive(self, "rated_kw", "lag_s")
        _positive(self, "min_kw", "fuel_slope_l_per_kwh", "fuel_intercept_l_per_h_per_kw",
                  "fuel_price_rs_per_l", strict=False)
        _check(self.min_kw <= self.rated_kw, "diesel", "min_kw", f"<= rated_kw ({self.rated_kw})", self.min_kw)


@dataclass(frozen=True)
class GridParams:
    """Connection to the utility grid."""

    import_limit_kw: float = 40.0
    """Maximum import. [kW]"""
    export_limit_kw: float = 10.0
    """Maximum export. [kW]"""
    sell_price_ratio: float = 0.3
    """sigma: export is paid sigma * v_t. [-]"""

    def __post_init__(self) -> None:
        _positive(self, "import_limit_kw", "export_limit_kw", strict=False)
        _fraction(self, "sell_price_ratio")


@dataclass(frozen=True)
class PlantParams:
    """Everything the plant needs, gathered; one instance is shared by a batch of buildings."""

    building: BuildingParams
    hvac: HvacParams
    pv: PvParams = field(default_factory=PvParams)
    battery: BatteryParams = field(default_factory=BatteryParams)
    diesel: DieselParams = field(default_factory=DieselParams)
    grid: GridParams = field(default_factory=GridParams)
    base_load_kw: float = 2.0
    """Non-HVAC electrical load outside the zones, always on (lifts, pumps, IT room). [kW]"""
    slot_s: int = 1800
    """Control slot. [s]"""
    substep_s: int = 300
    """Plant integration sub-step; the exogenous inputs are piecewise constant over it. [s]"""

    def __post_init__(self) -> None:
        _check(len(self.hvac.max_flow_kg_s) == self.building.n_zones, "hvac", "max_flow_kg_s",
               f"a list of {self.building.n_zones} flows (one per zone)", self.hvac.max_flow_kg_s)
        _positive(self, "base_load_kw", strict=False)
        _check(self.slot_s > 0 and self.substep_s > 0 and self.slot_s % self.substep_s == 0, "plant",
               "substep_s", f"a positive divisor of slot_s ({self.slot_s})", self.substep_s)
        _check(86400 % self.slot_s == 0, "plant", "slot_s", "a divisor of 86400", self.slot_s)

    @property
    def n_zones(self) -> int:
        return self.building.n_zones

    @property
    def substeps(self) -> int:
        return self.slot_s // self.substep_s

    @property
    def slots_per_day(self) -> int:
        return 86400 // self.slot_s


def dataclass_to_dict(obj) -> dict:
    """Plain-dict view of a (nested) parameter dataclass, for configs and recordings."""
    out = {}
    for f in fields(obj):
        v = getattr(obj, f.name)
        if hasattr(v, "__dataclass_fields__"):
            v = dataclass_to_dict(v)
        elif isinstance(v, tuple):
            v = [list(x) if isinstance(x, tuple) else x for x in v]
        out[f.name] = v
    return out
