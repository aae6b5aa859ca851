"""Synthetic weather for the Kolkata site: outdoor temperature and solar irradiance.

The series made here are SYNTHETIC. They are generated from published monthly statistics (climate
normals, an estimated monthly irradiation, a standard daily temperature shape); they are not measured
data and no day of them ever happened. The sources are listed in ``twin/data/PROVENANCE.md``:

* ``kolkata_climate_normals.csv``: monthly mean daily maximum and minimum temperature (1971-1990
  normals), the estimated monthly clear-sky index ``clearsky_index_est`` (Angstrom-Prescott irradiation
  from sunshine hours, divided by the pvlib Ineichen clear-sky irradiation);
* ``ashrae_fraction_of_daily_temperature_range.csv``: the ASHRAE (Handbook - Fundamentals, ch. 14,
  table 6) fraction of the daily range, hour-ending, in apparent solar time;
* ``paper_day_outdoor_temperature_5min.csv``: the one summer day used by the paper's reference code;
* pvlib's bundled ``LinkeTurbidities.h5`` (a local file; nothing is downloaded).

Time convention
---------------
A day is split into ``N = 86400 / step_s`` intervals of local clock time; element ``i`` describes the
interval ``[i step_s, (i + 1) step_s)`` and is evaluated at its midpoint ``i step_s + step_s / 2``, so the
values are good interval averages. The clock is the site's time zone: for Kolkata IST, UTC+5:30, no DST
(the UTC offset in force at local noon of the date, from the tz database, is used for every interval of
the date).

Irradiance
----------
1. Solar position (pvlib NREL SPA, apparent zenith) and the Ineichen clear-sky GHI with the Linke
   turbidity from pvlib's lookup table (``pvlib.clearsky.lookup_linke_turbidity``) and the site's
   altitude passed explicitly.
2. GHI = clear-sky GHI x the day's clear-sky index ``k_d``. ``k_d`` is random per day with a Beta
   marginal whose mean is the month's ``clearsky_index_est`` (the day's month; nothing interpolated) and
   whose concentration (alpha + beta) is :data:`CLEARSKY_INDEX_CONCENTRATION_DRY` or, in the monsoon
   months :data:`MONSOON_MONTHS`, the smaller :data:`CLEARSKY_INDEX_CONCENTRATION_MONSOON` (more
   variable). Day-to-day persistence comes from a Gaussian copula: a stationary AR(1) standard normal
   sequence ``z_d`` (:data:`CLEARSKY_INDEX_DAY_TO_DAY_RHO`) mapped through ``Phi`` and the Beta quantile
   function, so the marginal stays exactly Beta. ``k_d`` is clipped to :data:`CLEARSKY_INDEX_BOUNDS`.
3. Beam and diffuse by Erbs (``pvlib.irradiance.erbs``); extraterrestrial normal irradiance by
   ``pvlib.irradiance.get_extra_radiation``. Irradiance is zero while the apparent zenith is >= 90 deg.
   ``dni_extra_w_m2`` is the extraterrestrial *normal* irradiance and is positive at night as well.

Outdoor temperature
-------------------
1. Normal daily maximum and minimum: the monthly normals ``t_max_c`` and ``t_min_c`` placed at the middle
   of each month and interpolated linearly (on the circular calendar) to each day, with knot values
   solved so that the mean over every calendar month reproduces the normal exactly (plain interpolation
   through the normals would shift the monthly means by up to 0.5 K near the annual extremes). There is
   no jump on the 1st of a month. Leap and common years get their own (near-identical) knots.
2. A day-to-day anomaly ``a_d``: AR(1) across days (:data:`TEMPERATURE_ANOMALY_RHO`, stationary standard
   deviation :data:`TEMPERATURE_ANOMALY_STD_K`), added to both maximum and minimum.
3. The daily range scaled by ``g_d = 1 + RANGE_SENSITIVITY (k_d - m) / m``, ``m`` the month's mean
   clear-sky index: cloudy days have a smaller range, clear days a larger one, and ``E[g_d] = 1`` over
   the month. The range is scaled about the midpoint ``(Tmax + Tmin) / 2``.
4. Within the day ``T(h) = Tmax - f(h) (Tmax - Tmin)``, ``f`` the ASHRAE fraction, with ``h`` the
   apparent solar time of the interval midpoint (clock time + :func:`solar_time_offset_min`). The
   hour-ending table values are taken as the values at the end of each solar hour (hour 24 = hour 0) and
   interpolated periodically with a monotone cubic (PCHIP), so the curve is smooth and never overshoots
   the table (its minimum 0 and maximum 1 are kept). Between the minimum (05 h solar, f = 1) and the
   maximum (the plateau f = 0 at 14-15 h) the day's own Tmax and Tmin are used. On the night limbs the
   neighbouring day's extreme replaces the one that is not reached on that limb: before 05 h ``Tmax`` is
   the previous day's, after 14.5 h ``Tmin`` is the next day's. The limbs meet where f = 1 or f = 0, so
   the temperature is continuous within the day and across midnight (a per-day profile would step by the
   change of the anomaly, about 1 K rms and up to 3 K, at every midnight). Each clock day's maximum is
   exactly its Tmax; its minimum is its Tmin except on the roughly 6 % of days followed by a much colder
   night, whose late evening dips below it (by up to about 2 K). The monthly means of the daily extremes
   are unaffected within the tested 0.5 K.

Outdoor humidity
----------------
1. The month's normal humidity ratio ``W_m`` is the humidity ratio of air at the normals' mean temperature
   ``t_mean_c`` and mean relative humidity ``rh_mean_pct`` (``twin.moisture``, the standard atmosphere),
   interpolated to each day like the temperature normals (monthly means reproduced).
2. A day-to-day factor ``exp(s z_d - s^2 / 2)``, ``z_d`` a stationary AR(1) standard normal sequence
   (:data:`HUMIDITY_ANOMALY_RHO`, ``s`` = :data:`HUMIDITY_ANOMALY_STD`), so the month's mean is kept: the
   day's humidity ratio ``W_d``. A dew point that moves by about 1.3 K rms from day to day.
3. Within the day the humidity ratio (the dew point) is constant, as it nearly is in a humid climate
   while the temperature swings, except that air holds no more than saturation: ``W(t) = min(W_d,
   W_sat(T(t)))`` (humid nights reach 100 %).

Note: the ASHRAE shape's 24-hour mean is ``Tmax - 0.536 (Tmax - Tmin)`` (mean of f = 0.53625 for both the
table and its PCHIP interpolant), about 0.4 K (0.036 x the daily range) *below* the ``(Tmax + Tmin) / 2``
that the normals' ``t_mean_c`` column holds. The generated daily mean temperature is therefore that much
lower than ``t_mean_c`` on average; ``(Tmax + Tmin) / 2`` matches it.

Randomness and determinism
--------------------------
The random sequences (``z_d`` for the clear-sky index, the temperature anomaly) are whole-year sequences
generated from ``numpy.random.default_rng([seed, year, stream])`` and cached. Each year's AR(1) starts
from the last value of the *previous* year's stand-alone sequence, so persistence runs across New Year
while each year still depends on only two seeded streams. The weather of a date with a given seed is
therefore the same whichever other dates are requested, and the same on every run. The deterministic
geometry (solar position, clear-sky irradiance) is also computed once per (site, year, step) and sliced.

Years outside the range of pandas timestamps (1678-2261) use, for the solar geometry only, the year in
1800-2199 with the same position in the 400-year Gregorian cycle (same day of year, same leap days); the
random sequences still use the real year.
"""

from __future__ import annotations

import dataclasses
import datetime
import functools
import math
import warnings
import zoneinfo
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import pandas as pd
import pvlib
import scipy.signal
import scipy.stats
from scipy.interpolate import PchipInterpolator

from twin import _data
from twin.moisture import humidity_ratio_at_rh_kg_kg, saturation_humidity_ratio_kg_kg

__all__ = [
    "Site",
    "WeatherDay",
    "kolkata_weather",
    "paper_day_weather",
    "solar_time_offset_min",
    "monthly_humidity_ratio_kg_kg",
    "CLEARSKY_INDEX_CONCENTRATION_DRY",
    "CLEARSKY_INDEX_CONCENTRATION_MONSOON",
    "MONSOON_MONTHS",
    "CLEARSKY_INDEX_DAY_TO_DAY_RHO",
    "CLEARSKY_INDEX_BOUNDS",
    "TEMPERATURE_ANOMALY_RHO",
    "TEMPERATURE_ANOMALY_STD_K",
    "RANGE_SENSITIVITY",
    "HUMIDITY_ANOMALY_RHO",
    "HUMIDITY_ANOMALY_STD",
]

DAY_S = 86400
"""Length of a day. [s]"""

CLEARSKY_INDEX_CONCENTRATION_DRY = 15.0
"""Concentration alpha + beta of the daily clear-sky index's Beta distribution, October to May. [-]"""

CLEARSKY_INDEX_CONCENTRATION_MONSOON = 9.0
"""Concentration alpha + beta of the daily clear-sky index's Beta distribution in the monsoon. [-]"""

MONSOON_MONTHS = (6, 7, 8, 9)
"""Months (1-12) that use :data:`CLEARSKY_INDEX_CONCENTRATION_MONSOON`."""

CLEARSKY_INDEX_DAY_TO_DAY_RHO = 0.6
"""Lag-one-day correlation of the Gaussian copula of the daily clear-sky index. [-]"""

CLEARSKY_INDEX_BOUNDS = (0.05, 1.05)
"""Bounds the daily clear-sky index is clipped to. [-]"""

TEMPERATURE_ANOMALY_RHO = 0.7
"""Lag-one-day correlation of the daily temperature anomaly. [-]"""

TEMPERATURE_ANOMALY_STD_K = 1.2
"""Stationary standard deviation of the daily temperature anomaly. [K]"""

RANGE_SENSITIVITY = 0.5
"""Relative change of the daily temperature range per relative change of the clear-sky index. [-]"""

HUMIDITY_ANOMALY_RHO = 0.7
"""Lag-one-day correlation of the daily humidity-ratio anomaly (SYNTHETIC: chosen like the temperature's). [-]"""

HUMIDITY_ANOMALY_STD = 0.08
"""Standard deviation of the log of the daily humidity ratio about the month's normal (about 1.3 K of dew
point; SYNTHETIC: chosen). [-]"""

_STREAM_CLEARSKY_INDEX = 1
_STREAM_TEMPERATURE = 2
_STREAM_HUMIDITY = 3
_PANDAS_YEARS = (1678, 2261)


# --------------------------------------------------------------------------------------------------
# Parameters and results
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Site:
    """Where the building is.

    The climate tables are Kolkata's whatever the site; the site sets the solar geometry and the clock.
    """

    name: str = "Kolkata"
    """Name, for labels. [-]"""
    latitude_deg: float = 22.57
    """Latitude, north positive. [deg]"""
    longitude_deg: float = 88.36
    """Longitude, east positive. [deg]"""
    altitude_m: float = 6.0
    """Altitude above sea level. [m]"""
    timezone: str = "Asia/Kolkata"
    """IANA time zone of the local clock. [-]"""

    def __post_init__(self):
        if not (math.isfinite(self.latitude_deg) and -90.0 <= self.latitude_deg <= 90.0):
            raise ValueError(f"site.latitude_deg must be in [-90, 90], got {self.latitude_deg}")
        if not (math.isfinite(self.longitude_deg) and -180.0 <= self.longitude_deg <= 180.0):
            raise ValueError(f"site.longitude_deg must be in [-180, 180], got {self.longitude_deg}")
        if not (math.isfinite(self.altitude_m) and -500.0 <= self.altitude_m <= 9000.0):
            raise ValueError(f"site.altitude_m must be in [-500, 9000], got {self.altitude_m}")
        try:
            zoneinfo.ZoneInfo(self.timezone)
        except (zoneinfo.ZoneInfoNotFoundError, ValueError, TypeError) as exc:
            raise ValueError(f"site.timezone must be an IANA time zone, got {self.timezone!r}") from exc


_ARRAY_FIELDS = (
    "outdoor_temperature_c",
    "outdoor_humidity_ratio_kg_kg",
    "ghi_w_m2",
    "dni_w_m2",
    "dhi_w_m2",
    "dni_extra_w_m2",
    "solar_zenith_deg",
    "solar_azimuth_deg",
    "clearsky_ghi_w_m2",
)


@dataclass(frozen=True)
class WeatherDay:
    """One day of weather at interval midpoints; every array has shape (N,), N = 86400 / step_s.

    The arrays are stored as read-only float64 copies.
    """

    date: datetime.date
    """Local calendar date. [-]"""
    step_s: int
    """Interval length. [s]"""
    outdoor_temperature_c: np.ndarray
    """Outdoor dry-bulb temperature. [C]"""
    outdoor_humidity_ratio_kg_kg: np.ndarray
    """Outdoor humidity ratio. [kg/kg]"""
    ghi_w_m2: np.ndarray
    """Global horizontal irradiance. [W/m2]"""
    dni_w_m2: np.ndarray
    """Direct normal irradiance. [W/m2]"""
    dhi_w_m2: np.ndarray
    """Diffuse horizontal irradiance. [W/m2]"""
    dni_extra_w_m2: np.ndarray
    """Extraterrestrial normal irradiance (positive at night too). [W/m2]"""
    solar_zenith_deg: np.ndarray
    """Apparent (refraction-corrected) solar zenith. [deg]"""
    solar_azimuth_deg: np.ndarray
    """Solar azimuth, clockwise from north. [deg]"""
    clearsky_ghi_w_m2: np.ndarray
    """Clear-sky (Ineichen) global horizontal irradiance. [W/m2]"""
    clearsky_index: float
    """The day's clear-sky index applied, GHI / clear-sky GHI. [-]"""
    source: str
    """Where the series come from, e.g. ``"kolkata-synthetic (seed 7)"``. [-]"""

    def __post_init__(self):
        if not isinstance(self.date, datetime.date) or isinstance(self.date, datetime.datetime):
            raise TypeError(f"weather.date must be a datetime.date, got {self.date!r}")
        _check_step_s(self.step_s, "weather.step_s")
        n = DAY_S // self.step_s
        for name in _ARRAY_FIELDS:
            value = np.array(getattr(self, name), dtype=np.float64)
            if value.shape != (n,):
                raise ValueError(f"weather.{name} must have shape ({n},), got {value.shape}")
            if not np.all(np.isfinite(value)):
                raise ValueError(
                    f"weather.{name} must be finite, got {np.sum(~np.isfinite(value))} non-finite"
                )
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        if not (math.isfinite(self.clearsky_index) and self.clearsky_index >= 0.0):
            raise ValueError(f"weather.clearsky_index must be finite and >= 0, got {self.clearsky_index}")
        object.__setattr__(self, "clearsky_index", float(self.clearsky_index))

    @property
    def n_intervals(self) -> int:
        """Number of intervals in the day, 86400 / step_s. [-]"""
        return DAY_S // self.step_s

    @property
    def interval_midpoint_s(self) -> np.ndarray:
        """Clock time of each interval's midpoint since local midnight. [s]"""
        return (np.arange(self.n_intervals) + 0.5) * self.step_s


# --------------------------------------------------------------------------------------------------
# Argument checks
# --------------------------------------------------------------------------------------------------


def _check_step_s(step_s, name: str = "step_s") -> int:
    if isinstance(step_s, bool) or not isinstance(step_s, int | np.integer):
        raise TypeError(f"{name} must be an int, got {step_s!r}")
    if step_s <= 0 or DAY_S % step_s != 0:
        raise ValueError(f"{name} must be a positive divisor of 86400, got {step_s}")
    return int(step_s)


def _check_seed(seed) -> int:
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
        raise TypeError(f"seed must be an int, got {seed!r}")
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    return int(seed)


def _as_date_list(dates) -> list[datetime.date]:
    """Accept one date or an iterable of dates; reject datetimes (their time of day would be lost)."""
    if isinstance(dates, datetime.date):
        dates = [dates]
    if not isinstance(dates, Iterable) or isinstance(dates, str | bytes):
        raise TypeError(f"dates must be a datetime.date or an iterable of them, got {dates!r}")
    out = []
    for d in dates:
        if isinstance(d, datetime.datetime) or not isinstance(d, datetime.date):
            raise TypeError(f"dates must hold datetime.date objects (not datetimes), got {d!r}")
        out.append(d)
    return out


def _check_site(site) -> Site:
    if not isinstance(site, Site):
        raise TypeError(f"site must be a twin.weather.Site, got {site!r}")
    return site


# --------------------------------------------------------------------------------------------------
# Calendar and clock
# --------------------------------------------------------------------------------------------------


def _days_in_year(year: int) -> int:
    return 366 if (year % 4 == 0 and (year % 100 != 0 or year % 400 == 0)) else 365


def _month_of_day(year: int) -> np.ndarray:
    """Month (1-12) of each day of the year (index 0 = 1 January)."""
    start = datetime.date(year, 1, 1).toordinal()
    return np.array([datetime.date.fromordinal(start + i).month for i in range(_days_in_year(year))])


def _utc_offset_h(date: datetime.date, timezone: str) -> float:
    """UTC offset of the local clock at local noon of ``date``. [h]"""
    noon = datetime.datetime(date.year, date.month, date.day, 12, tzinfo=zoneinfo.ZoneInfo(timezone))
    return noon.utcoffset().total_seconds() / 3600.0


def solar_time_offset_min(date: datetime.date, site: Site = Site()) -> float:
    """Minutes to add to local clock time to get apparent solar time.

    ``offset = 4 min/deg x (longitude - 15 deg/h x UTC offset) + equation of time``: the longitude
    correction against the time zone's meridian (82.5 E for IST, UTC+5:30) plus the equation of time
    (Spencer 1971, ``pvlib.solarposition.equation_of_time_spencer71``). About +23 min at Kolkata, varying
    from about +9 to +40 min over the year.

    Parameters
    ----------
    date : datetime.date
        Local calendar date. [-]
    site : Site
        Site (longitude and time zone). [-]

    Returns
    -------
    float
        Apparent solar time minus clock time. [min]
    """
    (date,) = _as_date_list(date)
    _check_site(site)
    meridian_deg = 15.0 * _utc_offset_h(date, site.timezone)
    equation_of_time_min = float(pvlib.solarposition.equation_of_time_spencer71(date.timetuple().tm_yday))
    return 4.0 * (site.longitude_deg - meridian_deg) + equation_of_time_min


# --------------------------------------------------------------------------------------------------
# Random sequences (whole years, cached)
# --------------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=256)
def _standalone_ar1_year(seed: int, year: int, stream: int, rho: float, n: int) -> np.ndarray:
    """Stationary AR(1) N(0, 1) sequence of length n from the stream (seed, year, stream)."""
    e = np.random.default_rng([seed, year, stream]).standard_normal(n)
    out = np.empty(n)
    out[0] = e[0]
    if n > 1:
        out[1:], _ = scipy.signal.lfilter([math.sqrt(1.0 - rho * rho)], [1.0, -rho], e[1:], zi=[rho * e[0]])
    out.setflags(write=False)
    return out


@functools.lru_cache(maxsize=256)
def _ar1_year(seed: int, year: int, stream: int, rho: float, n_per_day: int = 1) -> np.ndarray:
    """Stationary AR(1) N(0, 1) values for every day (x n_per_day) of ``year``, persistent across years.

    The sequence continues from the last value of the previous year's stand-alone sequence (which, after
    a year of forgetting, equals that year's own value to rounding), so it runs smoothly across New Year
    while depending on two seeded streams only.
    """
    n = _days_in_year(year) * n_per_day
    n_prev = _days_in_year(year - 1) * n_per_day if year > 1 else 1
    previous_last = _standalone_ar1_year(seed, year - 1, stream, rho, n_prev)[-1]
    e = np.random.default_rng([seed, year, stream]).standard_normal(n)
    out, _ = scipy.signal.lfilter([math.sqrt(1.0 - rho * rho)], [1.0, -rho], e, zi=[rho * previous_last])
    out.setflags(write=False)
    return out


def _monthly_column(name: str) -> np.ndarray:
    return np.asarray(_data.climate_normals()[name], dtype=np.float64)


def _clearsky_index_beta_parameters(months: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Beta (alpha, beta) of the daily clear-sky index for each month in ``months`` (1-12)."""
    mean = _monthly_column("clearsky_index_est")[months - 1]
    concentration = np.where(
        np.isin(months, MONSOON_MONTHS),
        CLEARSKY_INDEX_CONCENTRATION_MONSOON,
        CLEARSKY_INDEX_CONCENTRATION_DRY,
    )
    return mean * concentration, (1.0 - mean) * concentration


@functools.lru_cache(maxsize=64)
def _clearsky_index_year(seed: int, year: int) -> np.ndarray:
    """Daily clear-sky index of every day of ``year``. [-]"""
    z = _ar1_year(seed, year, _STREAM_CLEARSKY_INDEX, CLEARSKY_INDEX_DAY_TO_DAY_RHO)
    a, b = _clearsky_index_beta_parameters(_month_of_day(year))
    k = scipy.stats.beta.ppf(scipy.stats.norm.cdf(z), a, b)
    k = np.clip(k, *CLEARSKY_INDEX_BOUNDS)
    k.setflags(write=False)
    return k


@functools.lru_cache(maxsize=4)
def _mean_preserving_weights(year: int) -> tuple[np.ndarray, np.ndarray]:
    """(weights, system) of the mean-preserving interpolation of monthly values to the days of ``year``:
    daily = weights @ solve(system, monthly). Piecewise-linear on the circular calendar between mid-month
    knots; the knot values solve the 12 x 12 system "mean over month m of the interpolant = value of month
    m"."""
    n = _days_in_year(year)
    months = _month_of_day(year)
    starts = np.array([np.argmax(months == m) for m in range(1, 13)], dtype=float)
    lengths = np.bincount(months, minlength=13)[1:].astype(float)
    knots = starts + lengths / 2.0
    ext_knots = np.concatenate([[knots[-1] - n], knots, [knots[0] + n]])
    day_mid = np.arange(n) + 0.5
    weights = np.empty((n, 12))
    for j in range(12):
        unit = np.zeros(12)
        unit[j] = 1.0
        weights[:, j] = np.interp(day_mid, ext_knots, np.concatenate([[unit[-1]], unit, [unit[0]]]))
    month_mean = np.zeros((12, n))
    month_mean[months - 1, np.arange(n)] = 1.0 / lengths[months - 1]
    return weights, month_mean @ weights


def _mean_preserving_daily(year: int, monthly: np.ndarray) -> np.ndarray:
    """Daily values of ``year`` whose calendar-month means equal ``monthly`` (12 values)."""
    weights, system = _mean_preserving_weights(year)
    out = weights @ np.linalg.solve(system, np.asarray(monthly, float))
    out.setflags(write=False)
    return out


@functools.lru_cache(maxsize=4)
def _mean_preserving_daily_normals(year: int) -> tuple[np.ndarray, np.ndarray]:
    """Normal daily (Tmax, Tmin) of every day of ``year`` whose calendar-month means equal the normals."""
    return (_mean_preserving_daily(year, _monthly_column("t_max_c")),
            _mean_preserving_daily(year, _monthly_column("t_min_c")))


def monthly_humidity_ratio_kg_kg() -> np.ndarray:
    """The months' normal humidity ratio: air at the normals' mean temperature and mean relative
    humidity, at the standard atmosphere. [kg/kg], (12,)"""
    return np.asarray(humidity_ratio_at_rh_kg_kg(_monthly_column("t_mean_c"), _monthly_column("rh_mean_pct") / 100.0))


@functools.lru_cache(maxsize=64)
def _daily_humidity_ratio_year(seed: int, year: int) -> np.ndarray:
    """The day's humidity ratio W_d of every day of ``year`` (before the saturation cap). [kg/kg]"""
    normal = _mean_preserving_daily(year, monthly_humidity_ratio_kg_kg())
    z = np.asarray(_ar1_year(seed, year, _STREAM_HUMIDITY, HUMIDITY_ANOMALY_RHO))
    out = normal * np.exp(HUMIDITY_ANOMALY_STD * z - 0.5 * HUMIDITY_ANOMALY_STD**2)
    out.setflags(write=False)
    return out


@functools.lru_cache(maxsize=64)
def _daily_tmax_tmin_year(seed: int, year: int) -> tuple[np.ndarray, np.ndarray]:
    """Daily maximum and minimum temperature of every day of ``year``. [C]"""
    tmax_n, tmin_n = _mean_preserving_daily_normals(year)
    anomaly = TEMPERATURE_ANOMALY_STD_K * np.asarray(
        _ar1_year(seed, year, _STREAM_TEMPERATURE, TEMPERATURE_ANOMALY_RHO)
    )
    k = _clearsky_index_year(seed, year)
    k_mean = _monthly_column("clearsky_index_est")[_month_of_day(year) - 1]
    range_factor = 1.0 + RANGE_SENSITIVITY * (k - k_mean) / k_mean
    midpoint = 0.5 * (tmax_n + tmin_n) + anomaly
    half_range = 0.5 * range_factor * (tmax_n - tmin_n)
    tmax, tmin = midpoint + half_range, midpoint - half_range
    tmax.setflags(write=False)
    tmin.setflags(write=False)
    return tmax, tmin


@functools.lru_cache(maxsize=1)
def _ashrae_interpolant() -> PchipInterpolator:
    """Periodic PCHIP through the ASHRAE fractions at the end of solar hours 1..24 (24 = 0)."""
    hours, fraction = _data.ashrae_fraction_of_daily_range()
    x = np.concatenate([hours - 24.0, hours, hours + 24.0])
    return PchipInterpolator(x, np.tile(fraction, 3))


def _fraction_of_daily_range(solar_hour: np.ndarray) -> np.ndarray:
    """ASHRAE fraction of the daily range at apparent solar hour(s), periodic in 24 h. [-]"""
    return _ashrae_interpolant()(np.mod(solar_hour, 24.0))


_SOLAR_HOUR_OF_MINIMUM = 5.0
"""Solar hour at which the ASHRAE fraction is 1 (the daily minimum). [h]"""
_SOLAR_HOUR_OF_MAXIMUM = 14.5
"""A solar hour inside the ASHRAE plateau f = 0 (14-15 h, the daily maximum). [h]"""


def _daily_extremes_c(seed: int, date: datetime.date) -> tuple[float, float]:
    """(Tmax, Tmin) of one date. [C]"""
    tmax, tmin = _daily_tmax_tmin_year(seed, date.year)
    day = date.timetuple().tm_yday - 1
    return float(tmax[day]), float(tmin[day])


def _diurnal_temperature_c(date, site, step_s, seed) -> np.ndarray:
    """T = Tmax - f(h) (Tmax - Tmin) at the solar hour h of each interval midpoint. [C]

    Between the 05 h minimum and the 14-15 h maximum the date's own extremes are used; on the night
    limbs the neighbouring day's: before 05 h the previous day's maximum, after 14.5 h the next day's
    minimum. Where the limbs meet f is 1 or 0, so the curve is continuous within the day and across
    midnight; the day's maximum is exactly Tmax, its minimum Tmin unless the next night is colder.
    """
    tmax, tmin = _daily_extremes_c(seed, date)
    one_day = datetime.timedelta(days=1)
    tmax_prev = _daily_extremes_c(seed, date - one_day)[0] if date > datetime.date.min else tmax
    tmin_next = _daily_extremes_c(seed, date + one_day)[1] if date < datetime.date.max else tmin
    clock_h = (np.arange(DAY_S // step_s) + 0.5) * step_s / 3600.0
    solar_h = clock_h + solar_time_offset_min(date, site) / 60.0
    high = np.where(solar_h < _SOLAR_HOUR_OF_MINIMUM, tmax_prev, tmax)
    low = np.where(solar_h >= _SOLAR_HOUR_OF_MAXIMUM, tmin_next, tmin)
    return high - _fraction_of_daily_range(solar_h) * (high - low)


# --------------------------------------------------------------------------------------------------
# Solar geometry and clear sky (whole years, cached)
# --------------------------------------------------------------------------------------------------


def _geometry_year(year: int) -> int:
    """A pandas-representable year in the same place of the 400-year Gregorian cycle as ``year``."""
    if _PANDAS_YEARS[0] <= year <= _PANDAS_YEARS[1]:
        return year
    return 1800 + (year - 1800) % 400


@functools.lru_cache(maxsize=8)
def _clear_sky_year(site: Site, year: int, step_s: int) -> dict[str, np.ndarray]:
    """Solar position, Ineichen clear-sky GHI and dni_extra at every interval midpoint of ``year``.

    Arrays of shape (days, N), read-only.
    """
    n_days = _days_in_year(year)
    n = DAY_S // step_s
    first = datetime.date(year, 1, 1).toordinal()
    dates = [datetime.date.fromordinal(first + i) for i in range(n_days)]
    offset_s = np.array([_utc_offset_h(d, site.timezone) * 3600.0 for d in dates])
    geo_start = pd.Timestamp(_geometry_year(year), 1, 1)
    day_start_ns = (np.arange(n_days) * DAY_S - offset_s) * 1e9
    mid_ns = (np.arange(n) + 0.5) * step_s * 1e9
    utc_ns = (day_start_ns[:, None] + mid_ns[None, :]).ravel()
    times = pd.DatetimeIndex(geo_start.value + np.round(utc_ns).astype(np.int64), tz="UTC")

    location = pvlib.location.Location(
        site.latitude_deg, site.longitude_deg, tz="UTC", altitude=site.altitude_m, name=site.name
    )
    solar_position = location.get_solarposition(times)
    # The Linke turbidity depends on the day of year only: look it up at local noon of each day.
    noons = pd.DatetimeIndex([geo_start + pd.Timedelta(days=i, hours=12) for i in range(n_days)])
    with warnings.catch_warnings():
        # pvlib 0.16 still calls DatetimeIndex.dayofyear, deprecated by pandas 3 (harmless here).
        warnings.filterwarnings("ignore", message=".*dayofyear is deprecated.*")
        linke = pvlib.clearsky.lookup_linke_turbidity(noons, site.latitude_deg, site.longitude_deg)
    linke = np.repeat(np.asarray(linke, dtype=float), n)
    day_of_year = np.repeat(np.arange(1, n_days + 1), n)
    dni_extra = np.asarray(pvlib.irradiance.get_extra_radiation(day_of_year), dtype=float)
    clear_sky = location.get_clearsky(
        times,
        model="ineichen",
        solar_position=solar_position,
        dni_extra=dni_extra,
        linke_turbidity=linke,
    )
    zenith = solar_position["apparent_zenith"].to_numpy(dtype=float)
    ghi = np.where(zenith < 90.0, clear_sky["ghi"].to_numpy(dtype=float), 0.0)
    out = {
        "apparent_zenith": zenith,
        "azimuth": solar_position["azimuth"].to_numpy(dtype=float),
        "clearsky_ghi": np.nan_to_num(np.maximum(ghi, 0.0)),
        "dni_extra": dni_extra,
    }
    for key, value in out.items():
        value = value.reshape(n_days, n)
        value.setflags(write=False)
        out[key] = value
    return out


# --------------------------------------------------------------------------------------------------
# Public generators
# --------------------------------------------------------------------------------------------------


def _synthetic_day(date: datetime.date, seed: int, site: Site, step_s: int) -> WeatherDay:
    day = date.timetuple().tm_yday - 1
    geometry = _clear_sky_year(site, date.year, step_s)
    k = float(_clearsky_index_year(seed, date.year)[day])
    zenith = geometry["apparent_zenith"][day]
    daylight = zenith < 90.0
    clearsky_ghi = geometry["clearsky_ghi"][day]
    ghi = k * clearsky_ghi
    split = pvlib.irradiance.erbs(ghi, zenith, day + 1)
    dni = np.where(daylight, split["dni"], 0.0)
    dhi = np.where(daylight, split["dhi"], 0.0)
    temperature = _diurnal_temperature_c(date, site, step_s, seed)
    humidity = np.minimum(_daily_humidity_ratio_year(seed, date.year)[day],
                          saturation_humidity_ratio_kg_kg(temperature))
    return WeatherDay(
        date=date,
        step_s=step_s,
        outdoor_temperature_c=temperature,
        outdoor_humidity_ratio_kg_kg=humidity,
        ghi_w_m2=np.where(daylight, ghi, 0.0),
        dni_w_m2=dni,
        dhi_w_m2=dhi,
        dni_extra_w_m2=geometry["dni_extra"][day],
        solar_zenith_deg=zenith,
        solar_azimuth_deg=geometry["azimuth"][day],
        clearsky_ghi_w_m2=clearsky_ghi,
        clearsky_index=k,
        source=f"kolkata-synthetic (seed {seed})",
    )


def kolkata_weather(dates, *, seed: int, site: Site = Site(), step_s: int = 300) -> list[WeatherDay]:
    """Synthetic Kolkata weather for each date (see the module docstring for the method).

    Parameters
    ----------
    dates : datetime.date or iterable of datetime.date
        Local calendar dates, any year, in any order, repeats allowed. [-]
    seed : int
        Seed (>= 0) of the random clear-sky index and temperature anomaly. [-]
    site : Site, optional
        Site for the solar geometry and the clock (the climate is Kolkata's). [-]
    step_s : int, optional
        Interval length, a divisor of 86400. [s]

    Returns
    -------
    list of WeatherDay
        One per date, in the order given. A date's weather depends only on (date, seed, site, step_s).
    """
    date_list = _as_date_list(dates)
    seed = _check_seed(seed)
    site = _check_site(site)
    step_s = _check_step_s(step_s)
    return [_synthetic_day(d, seed, site, step_s) for d in date_list]


def _paper_temperature_c(step_s: int) -> np.ndarray:
    """The paper's 5-minute day as interval averages over intervals of ``step_s``. [C]"""
    values = np.asarray(_data.paper_day_outdoor_temperature_c(), dtype=np.float64)
    if step_s % 300 == 0:
        return values.reshape(-1, step_s // 300).mean(axis=1)
    # Not a multiple of 5 min: treat the 5-minute values as samples at their interval midpoints,
    # interpolate linearly (periodically) to 1-minute midpoints, then average those over each interval.
    x = np.arange(288) * 5.0 + 2.5
    minute_mid = np.arange(1440) + 0.5
    per_minute = np.interp(minute_mid, x, values, period=1440.0)
    return per_minute.reshape(-1, step_s // 60).mean(axis=1)


def paper_day_weather(dates, *, site: Site = Site(), step_s: int = 300, seed: int = 0) -> list[WeatherDay]:
    """The paper's outdoor temperature day, with synthetic irradiance, for each date.

    The temperature is the paper's 5-minute profile (``paper_day_outdoor_temperature_5min.csv``, the same
    for every date): block means when ``step_s`` is a multiple of 300 s, otherwise the 5-minute values are
    interpolated linearly (periodically, between interval midpoints) to 1-minute resolution and averaged
    over each interval. The irradiance is :func:`kolkata_weather`'s for that date and seed, and so is the
    outdoor humidity ratio (capped at saturation at the paper's temperature).

    Parameters
    ----------
    dates : datetime.date or iterable of datetime.date
        Local calendar dates. [-]
    site : Site, optional
        Site for the irradiance. [-]
    step_s : int, optional
        Interval length, a multiple of 60 s that divides 86400. [s]
    seed : int, optional
        Seed of the synthetic irradiance. [-]

    Returns
    -------
    list of WeatherDay
        One per date; ``source`` starts with ``"paper-day"``.
    """
    step_s = _check_step_s(step_s)
    if step_s % 60 != 0:
        raise ValueError(f"step_s must be a multiple of 60 for the paper day, got {step_s}")
    temperature = _paper_temperature_c(step_s)
    source = f"paper-day (temperature: paper; irradiance: kolkata-synthetic, seed {seed})"
    return [
        dataclasses.replace(day, outdoor_temperature_c=temperature, source=source,
                            outdoor_humidity_ratio_kg_kg=np.minimum(day.outdoor_humidity_ratio_kg_kg,
                                                                    saturation_humidity_ratio_kg_kg(temperature)))
        for day in kolkata_weather(dates, seed=seed, site=site, step_s=step_s)
    ]
