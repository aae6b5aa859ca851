"""Forecasts of weather, PV, loads and prices over a controller's horizon, with seeded errors.

The error models follow BOPTEST's approach: errors are AR(1) processes over the lead time, so they
start small and grow towards a stationary level, and they are drawn from a generator seeded by
(seed, date, slot) so a forecast is reproducible and independent of which other forecasts were asked.

========= ============================ ================================== ================= ====================
level     outdoor temperature (add.)   irradiance, PV, solar gains (rel.) price (relative)  outdoor humidity (rel.)
========= ============================ ================================== ================= ====================
none      0                            0                                  0                 0
low       0.15 K per slot, phi 0.9     0.04 per slot, phi 0.85            0.02, phi 0.9     0.01, phi 0.9
medium    0.30 K                       0.08                               0.05              0.02
high      0.60 K                       0.15                               0.10              0.04
========= ============================ ================================== ================= ====================

Stationary standard deviations are sigma / sqrt(1 - phi^2): about 0.34 / 0.69 / 1.4 K for temperature,
2.3 / 4.6 / 9 % for the outdoor humidity ratio (a dew point off by about 0.4 / 0.8 / 1.5 K). The
ventilation the occupants need and their latent heat follow the nominal schedule, like the internal gains.
Internal gains and the non-HVAC load are forecast by the nominal office schedule: the realised day's
random factors are never in a forecast. Published tariffs are known exactly; synthetic real-time prices
get the price error when ``forecast.price_error`` is true. Outages are in the forecast only when
``forecast.outages_announced`` is true.
"""

from __future__ import annotations

import datetime as dt
import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import scipy.signal

from .occupancy import LoadParams, zone_loads_kw
from .scenario import FORECAST_ERROR_LEVELS, Scenario
from .zones import BuildingParams, solar_gains_kw, wall_irradiance_w_m2

if TYPE_CHECKING:  # the world pulls in pvlib; a forecast's consumers need not
    from .world import World

__all__ = ["Forecast", "Forecaster", "ERROR_LEVELS", "model_gains_kw", "gain_parts_kw"]

log = logging.getLogger(__name__)

#: level -> (temperature sigma [K], phi), (irradiance sigma [-], phi), (price sigma [-], phi),
#: (outdoor humidity ratio sigma [-], phi)
ERROR_LEVELS = {
    "none": ((0.0, 0.9), (0.0, 0.85), (0.0, 0.9), (0.0, 0.9)),
    "low": ((0.15, 0.9), (0.04, 0.85), (0.02, 0.9), (0.01, 0.9)),
    "medium": ((0.30, 0.9), (0.08, 0.85), (0.05, 0.9), (0.02, 0.9)),
    "high": ((0.60, 0.9), (0.15, 0.85), (0.10, 0.9), (0.04, 0.9)),
}
assert set(ERROR_LEVELS) == set(FORECAST_ERROR_LEVELS)


@dataclass(frozen=True)
class Forecast:
    """Slot-mean forecasts over ``horizon`` slots starting with the current slot (lead 0)."""

    date: dt.date
    slot: int
    horizon: int
    slot_s: int
    error: str
    outdoor_c: np.ndarray                # (H,) [C]
    ghi_w_m2: np.ndarray                 # (H,) [W/m2]
    pv_kw: np.ndarray                    # (H,) available PV [kW]
    solar_gains_kw: np.ndarray           # (H, n) [kW]
    internal_gains_kw: np.ndarray        # (H, n) nominal schedule [kW]
    non_hvac_kw: np.ndarray              # (H,) nominal [kW]
    price_rs_per_kwh: np.ndarray         # (H,) [Rs/kWh]
    sell_price_rs_per_kwh: np.ndarray    # (H,) [Rs/kWh]
    grid_available: np.ndarray           # (H,) bool
    occupied: np.ndarray                 # (H,) bool
    comfort_lower_c: np.ndarray          # (H,) [C]
    comfort_upper_c: np.ndarray          # (H,) [C]
    outdoor_humidity_kg_kg: np.ndarray | None = None  # (H,) humidity ratio (None: not forecast) [kg/kg]
    ventilation_kg_s: np.ndarray | None = None        # (H,) outdoor air the occupants need (nominal) [kg/s]
    latent_gains_kw: np.ndarray | None = None         # (H, n) occupants' latent heat (nominal schedule) [kW]
    facade_irradiance_w_m2: np.ndarray | None = None  # (H, 4) on vertical planes facing N, E, S, W [W/m2]
    occupancy: np.ndarray | None = None  # (H,) the schedule's occupied share [-]

    @property
    def gains_kw(self) -> np.ndarray:
        """Solar plus internal gains per zone of the building the forecaster knows (the plant's, in the twin).
        [kW], (H, n). A model-based consumer computes its own from the weather and the schedule:
        :func:`model_gains_kw`."""
        return self.solar_gains_kw + self.internal_gains_kw

    def as_dict(self) -> dict:
        out = {}
        for k, v in self.__dict__.items():
            out[k] = v.tolist() if isinstance(v, np.ndarray) else (v.isoformat() if isinstance(v, dt.date) else v)
        return out


def _ar1(rng: np.random.Generator, n: int, sigma: float, phi: float) -> np.ndarray:
    """e_i = phi e_(i-1) + sigma w_i from e_(-1) = 0, w standard normal (draws n numbers whatever sigma)."""
    if sigma == 0:
        return np.zeros(n)
    return scipy.signal.lfilter([1.0], [1.0, -phi], rng.standard_normal(n) * sigma)


class Forecaster:
    """Answers "weather, loads and price for the next H slots" for a scenario's world."""

    def __init__(self, world: World, error: str | None = None, seed: int | None = None):
        sc: Scenario = world.scenario
        self.world = world
        self.error = sc.forecast.error if error is None else error
        if self.error not in ERROR_LEVELS:
            raise ValueError(f"forecast error must be one of {tuple(ERROR_LEVELS)}, got {self.error!r}")
        self.seed = sc.forecast.seed if seed is None else int(seed)
        self.price_error = sc.forecast.price_error and sc.price.source == "iex-synthetic"
        self.outages_announced = sc.forecast.outages_announced

    def forecast(self, date: dt.date, slot: int, horizon: int) -> Forecast:
        if horizon < 1:
            raise ValueError(f"forecast horizon must be >= 1 slot, got {horizon}")
        truth = self.world.horizon(date, slot, horizon)
        (st, pt), (si, pi), (sp, pp), (sw, pw) = ERROR_LEVELS[self.error]
        rng = np.random.default_rng([self.seed, date.toordinal(), int(slot)])
        e_t = _ar1(rng, horizon, st, pt)
        e_i = _ar1(rng, horizon, si, pi)
        e_p = _ar1(rng, horizon, sp, pp)
        e_w = _ar1(rng, horizon, sw, pw)  # drawn last: the other errors are those of a forecast without it
        solar_factor = np.clip(1.0 + e_i, 0.0, None)
        price_factor = np.clip(1.0 + e_p, 0.05, None) if self.price_error else np.ones(horizon)
        grid = truth["grid_available"] if self.outages_announced else np.ones(horizon, bool)
        return Forecast(
            date=date, slot=int(slot), horizon=int(horizon), slot_s=self.world.params.slot_s, error=self.error,
            outdoor_c=truth["outdoor_c"] + e_t,
            ghi_w_m2=truth["ghi_w_m2"] * solar_factor,
            pv_kw=truth["pv_kw"] * solar_factor,
            solar_gains_kw=truth["solar_gains_kw"] * solar_factor[:, None],
            internal_gains_kw=truth["internal_gains_nominal_kw"],
            non_hvac_kw=truth["non_hvac_nominal_kw"],
            price_rs_per_kwh=truth["price_rs_per_kwh"] * price_factor,
            sell_price_rs_per_kwh=truth["sell_price_rs_per_kwh"] * price_factor,
            grid_available=grid.copy(),
            occupied=truth["occupied"].copy(),
            comfort_lower_c=truth["comfort_lower_c"].copy(),
            comfort_upper_c=truth["comfort_upper_c"].copy(),
            outdoor_humidity_kg_kg=truth["outdoor_humidity_kg_kg"] * np.clip(1.0 + e_w, 0.05, None),
            ventilation_kg_s=truth["ventilation_kg_s"].copy(),
            latent_gains_kw=truth["latent_gains_nominal_kw"].copy(),
            facade_irradiance_w_m2=truth["facade_irradiance_w_m2"] * solar_factor[:, None],
            occupancy=truth["occupancy"].copy(),
        )


_warned_no_weather = [False]


def model_gains_kw(fc: Forecast, building: BuildingParams, loads: LoadParams) -> np.ndarray:
    """The heat gains per zone over the forecast's horizon by a model's own building: its solar gains from
    the forecast irradiance on the facades and the roof (its windows, walls, roof and solar aperture
    scale), its internal gains from the schedule's occupied share (its floor areas, the site's load
    densities, its internal gains scale). [kW], (H, n)

    The one place where a model-based consumer (the MPC family, the Kalman filter) turns a forecast into
    gains, so that a controller with a wrong or calibrated model never sees gains of the true building.
    For the plant's own building it equals the forecast's ``gains_kw`` (both are linear in the slot means
    of irradiance and occupancy; tested). A forecast without facade irradiance or occupancy (a
    publisher that does not send them) leaves the forecast's own gains, with a warning once.
    """
    if fc.facade_irradiance_w_m2 is None or fc.occupancy is None:
        if not _warned_no_weather[0]:
            log.warning("forecast carries no facade irradiance or occupancy: the model uses the forecast's gains")
            _warned_no_weather[0] = True
        return np.asarray(fc.gains_kw, float)
    solar, internal = gain_parts_kw(fc.facade_irradiance_w_m2, fc.ghi_w_m2, fc.occupancy, building, loads)
    return solar + internal


def gain_parts_kw(facade_irradiance_w_m2, ghi_w_m2, occupancy, building: BuildingParams, loads: LoadParams):
    """Solar and internal heat gains per zone of a model's building from the weather and the schedule.

    Parameters
    ----------
    facade_irradiance_w_m2 : array (N, 4)
        Irradiance on vertical planes facing N, E, S, W. [W/m2]
    ghi_w_m2 : array (N,)
        Global horizontal irradiance (the roof's). [W/m2]
    occupancy : array (N,)
        The schedule's occupied share. [-]

    Returns
    -------
    solar_kw, internal_kw : arrays (N, n), with the building's solar aperture and internal gains scales. [kW]
    """
    solar = solar_gains_kw(wall_irradiance_w_m2(facade_irradiance_w_m2, building), ghi_w_m2, building)
    internal, _, _ = zone_loads_kw(np.asarray(occupancy, float)[:, None], building.floor_area_m2, loads)
    if building.internal_gains_scale is not None:
        internal = internal * np.asarray(building.internal_gains_scale, float)
    return solar, internal
