"""Office occupancy, internal gains and the non-HVAC electrical load.

Lights and equipment are electrical loads whose power ends up as heat in the zones, so the same
schedule gives both the zones' internal gains and the non-HVAC load on the bus (plus a base load outside
the zones): no energy appears on one side without the other. People add sensible heat, and latent heat
(the water they give off, which the moisture model turns into zone humidity and the coil's latent load).

The nominal schedule is what a controller can know (it is in the forecast); the realised day multiplies
occupancy and equipment use by a random daily factor per zone, which a controller cannot see.
"""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import dataclass

import numpy as np

from ._checks import ParameterError

__all__ = ["LoadParams", "occupancy_fraction", "internal_loads", "zone_loads_kw", "parse_clock"]


def parse_clock(text: str, where: str) -> float:
    """'HH:MM' to hours since midnight; '24:00' allowed. Raises ParameterError naming ``where``."""
    try:
        hh, mm = str(text).split(":")
        h, m = int(hh), int(mm)
        if not (0 <= h <= 24 and 0 <= m < 60) or (h == 24 and m != 0):
            raise ValueError
    except ValueError:
        raise ParameterError(f"{where} must be a clock time 'HH:MM', got {text!r}") from None
    return h + m / 60.0


@dataclass(frozen=True)
class LoadParams:
    """Office loads. Power densities are per floor area and apply to the occupied share."""

    lighting_w_m2: float = 10.0
    """Lighting power density at full occupancy. [W/m2]"""
    equipment_w_m2: float = 12.0
    """Plug-load density at full occupancy. [W/m2]"""
    people_per_m2: float = 0.1
    """Occupant density at full occupancy. [1/m2]"""
    sensible_w_per_person: float = 75.0
    """Sensible heat per occupant (ASHRAE Fundamentals ch. 18, moderately active office work). [W]"""
    latent_w_per_person: float = 55.0
    """Latent heat per occupant, the water they give off times h_fg (ASHRAE Fundamentals ch. 18, moderately
    active office work). [W]"""
    unoccupied_lighting_fraction: float = 0.10
    """Lighting left on when the office is empty. [-]"""
    unoccupied_equipment_fraction: float = 0.35
    """Plug loads left on when the office is empty. [-]"""
    occupied_start: str = "09:00"
    """Start of full occupancy (ramps up over the hour before). [HH:MM]"""
    occupied_end: str = "18:00"
    """End of full occupancy (ramps down over the hour after). [HH:MM]"""
    workdays: tuple[int, ...] = (0, 1, 2, 3, 4)
    """Working weekdays, Monday = 0. [-]"""
    weekend_occupancy: float = 0.05
    """Occupancy on other days. [-]"""
    daily_variation: float = 0.10
    """Standard deviation of the random daily factor on occupancy and equipment, per zone. [-]"""
    seed: int = 11
    """Seed of the daily factors. [-]"""
    constant_occupancy: float | None = None
    """If set, the occupied share every hour of every day (the paper's constant loads). [-]"""

    def __post_init__(self) -> None:
        for name in ("lighting_w_m2", "equipment_w_m2", "people_per_m2", "sensible_w_per_person",
                     "latent_w_per_person", "daily_variation"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ParameterError(f"loads.{name} must be >= 0, got {v!r}")
        for name in ("unoccupied_lighting_fraction", "unoccupied_equipment_fraction", "weekend_occupancy"):
            v = getattr(self, name)
            if not (math.isfinite(v) and 0 <= v <= 1):
                raise ParameterError(f"loads.{name} must be in [0, 1], got {v!r}")
        a = parse_clock(self.occupied_start, "loads.occupied_start")
        b = parse_clock(self.occupied_end, "loads.occupied_end")
        if not a < b:
            raise ParameterError(f"loads.occupied_end must be after occupied_start, got {self.occupied_end!r}")
        c = self.constant_occupancy
        if c is not None and not (math.isfinite(c) and 0 <= c <= 1):
            raise ParameterError(f"loads.constant_occupancy must be in [0, 1], got {c!r}")
        for d in self.workdays:
            if d not in range(7):
                raise ParameterError(f"loads.workdays must hold weekdays 0..6, got {self.workdays!r}")

    @property
    def start_h(self) -> float:
        return parse_clock(self.occupied_start, "loads.occupied_start")

    @property
    def end_h(self) -> float:
        return parse_clock(self.occupied_end, "loads.occupied_end")


def occupancy_fraction(date: dt.date, hours: np.ndarray, loads: LoadParams) -> np.ndarray:
    """Nominal occupied share at clock times ``hours`` [h] of ``date``: 1 in office hours, linear ramps
    over the hour before the start and the hour after the end, ``weekend_occupancy`` on other days. [-]"""
    h = np.asarray(hours, float)
    if loads.constant_occupancy is not None:
        return np.full(h.shape, float(loads.constant_occupancy))
    if date.weekday() not in loads.workdays:
        return np.full(h.shape, loads.weekend_occupancy)
    up = np.clip(h - (loads.start_h - 1.0), 0.0, 1.0)
    down = np.clip((loads.end_h + 1.0) - h, 0.0, 1.0)
    return np.minimum(up, down)


def internal_loads(date: dt.date, hours: np.ndarray, floor_area_m2: np.ndarray, loads: LoadParams,
                   base_load_kw: float, *, realised: bool):
    """Internal gains per zone and non-HVAC electrical load over a day.

    Parameters
    ----------
    date : datetime.date
    hours : array (N,)
        Clock times of the interval midpoints. [h]
    floor_area_m2 : array (n,)
        Zone floor areas. [m2]
    realised : bool
        False for the nominal schedule (what a forecast knows); True for the realised day, with its
        random daily factor per zone (seeded by ``loads.seed`` and the date).

    Returns
    -------
    gains_kw : array (N, n), occupancy_share : array (N,), non_hvac_kw : array (N,), latent_kw : array (N, n)
        Sensible heat to each zone [kW], the nominal occupied share [-], the electrical load of lights,
        equipment and the base load [kW], and the occupants' latent heat in each zone [kW].
    """
    occ = occupancy_fraction(date, hours, loads)
    area = np.asarray(floor_area_m2, float)
    factor = np.ones_like(area)
    if realised and loads.daily_variation > 0:
        rng = np.random.default_rng([loads.seed, date.toordinal()])
        factor = np.clip(1.0 + loads.daily_variation * rng.standard_normal(area.shape), 0.3, 1.7)
    occ_z = np.clip(occ[:, None] * factor[None, :], 0.0, 1.5)
    gains_kw, electric_kw, latent_kw = zone_loads_kw(occ_z, area, loads)
    non_hvac_kw = electric_kw.sum(axis=1) + base_load_kw
    return gains_kw, occ, non_hvac_kw, latent_kw


def zone_loads_kw(occupancy, floor_area_m2, loads: LoadParams):
    """Heat gains and electrical load of each zone's lights, equipment and people for an occupied share.

    Parameters
    ----------
    occupancy : array (..., n) or (..., 1)
        Occupied share of each zone (a share of the whole building, (..., 1), broadcasts over the zones). [-]
    floor_area_m2 : array (n,)
        Zone floor areas. [m2]

    Returns
    -------
    gains_kw, electric_kw, latent_kw : arrays (..., n)
        Sensible heat to each zone (lights, equipment, people), the electrical part of it, and the
        occupants' latent heat. [kW]
        Affine in the share up to full occupancy, so the mean over an interval of a share <= 1 is the
        value at the interval's mean share (what a model computes from a forecast's occupancy).
    """
    occ_z = np.asarray(occupancy, float)
    area = np.asarray(floor_area_m2, float)
    light = loads.lighting_w_m2 * (loads.unoccupied_lighting_fraction
                                   + (1 - loads.unoccupied_lighting_fraction) * np.minimum(occ_z, 1.0))
    equip = loads.equipment_w_m2 * (loads.unoccupied_equipment_fraction
                                    + (1 - loads.unoccupied_equipment_fraction) * occ_z)
    people = loads.people_per_m2 * loads.sensible_w_per_person * occ_z
    electric_kw = (light + equip) * area / 1000.0
    latent_kw = loads.people_per_m2 * loads.latent_w_per_person * occ_z * area / 1000.0
    return electric_kw + people * area / 1000.0, electric_kw, latent_kw
