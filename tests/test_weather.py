"""Tests of twin.weather: calibration against the shipped normals, determinism, conventions.

On the statistical tests: by design a single synthetic year is one draw of the weather, and its monthly
means scatter around the normals (the AR(1) temperature anomaly, std 1.2 K and rho 0.7, gives a monthly
mean a standard error of about 0.5 K; the monsoon clear-sky index gives monthly GHI about 10 %). A test of
one year at 0.5 K / 10 % would therefore pass or fail by luck of the seed. The calibration is tested on an
ensemble of seeds (whose means have a standard error about six times smaller) at the tolerances of the
specification, and one fixed-seed year is tested at tolerances set from its sampling spread (about three
standard errors) and, over the whole year, at the tight tolerances.
"""

from __future__ import annotations

import datetime

import numpy as np
import pandas as pd
import pvlib
import pytest
from numpy.testing import assert_allclose, assert_array_equal

from twin import _data
from twin.moisture import humidity_ratio_at_rh_kg_kg, relative_humidity
from twin.weather import (
    _ARRAY_FIELDS,
    CLEARSKY_INDEX_BOUNDS,
    MONSOON_MONTHS,
    Site,
    WeatherDay,
    _mean_preserving_daily_normals,
    kolkata_weather,
    paper_day_weather,
    solar_time_offset_min,
)

YEAR = 2024
ENSEMBLE_SEEDS = range(40)
FIXED_SEED = 7
NORMALS = _data.climate_normals()


def _year_dates(year: int) -> list[datetime.date]:
    first = datetime.date(year, 1, 1)
    return [first + datetime.timedelta(days=i) for i in range((datetime.date(year + 1, 1, 1) - first).days)]


def _monthly_stats(days: list[WeatherDay]) -> dict[str, np.ndarray]:
    """Monthly means of daily max, min, (max+min)/2, mean temperature, daily GHI and clear-sky GHI."""
    month = np.array([d.date.month for d in days])
    temperature = np.array([d.outdoor_temperature_c for d in days])
    step_h = days[0].step_s / 3600.0
    ghi = np.array([d.ghi_w_m2.sum() for d in days]) * step_h / 1000.0
    clearsky = np.array([d.clearsky_ghi_w_m2.sum() for d in days]) * step_h / 1000.0
    k = np.array([d.clearsky_index for d in days])
    humidity = np.array([d.outdoor_humidity_ratio_kg_kg for d in days])
    daily = {
        "w": humidity.mean(axis=1),
        "rh": relative_humidity(temperature, humidity).mean(axis=1),
        "rh_max": relative_humidity(temperature, humidity).max(axis=1),
        "t_max": temperature.max(axis=1),
        "t_min": temperature.min(axis=1),
        "t_mid": 0.5 * (temperature.max(axis=1) + temperature.min(axis=1)),
        "t_24h": temperature.mean(axis=1),
        "ghi": ghi,
        "clearsky": clearsky,
        "k": k,
    }
    return {key: np.array([v[month == m].mean() for m in range(1, 13)]) for key, v in daily.items()}


@pytest.fixture(scope="module")
def year_days() -> list[WeatherDay]:
    """One whole year at the default step_s = 300 with a fixed seed."""
    return kolkata_weather(_year_dates(YEAR), seed=FIXED_SEED)


@pytest.fixture(scope="module")
def ensemble() -> list[dict[str, np.ndarray]]:
    """Monthly statistics of the same year for 40 seeds at step_s = 300 (the geometry is cached)."""
    dates = _year_dates(YEAR)
    return [_monthly_stats(kolkata_weather(dates, seed=s)) for s in ENSEMBLE_SEEDS]


# --------------------------------------------------------------------------------------------------
# Site and arguments
# --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"latitude_deg": 91.0}, "latitude_deg must be in"),
        ({"latitude_deg": float("nan")}, "latitude_deg"),
        ({"longitude_deg": -180.5}, "longitude_deg must be in"),
        ({"timezone": "Mars/Olympus"}, "timezone"),
    ],
)
def test_site_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Site(**kwargs)


def test_bad_arguments():
    day = datetime.date(2024, 5, 21)
    with pytest.raises(ValueError, match="step_s must be a positive divisor of 86400, got 7"):
        kolkata_weather([day], seed=0, step_s=7)
    with pytest.raises(ValueError, match="seed must be >= 0"):
        kolkata_weather([day], seed=-1)
    with pytest.raises(TypeError, match="datetime.date"):
        kolkata_weather([datetime.datetime(2024, 5, 21, 12)], seed=0)
    with pytest.raises(ValueError, match="multiple of 60"):
        paper_day_weather([day], step_s=90)


# --------------------------------------------------------------------------------------------------
# Calibration against the normals
# --------------------------------------------------------------------------------------------------


def test_ensemble_monthly_humidity_matches_normals(ensemble):
    """Each month's mean humidity ratio is the air's at the normals' mean temperature and mean relative
    humidity within 2 %; the mean relative humidity is the normals' within 6 points (the humidity ratio is
    held over the day while the temperature swings); the air never holds more than saturation."""
    w = np.mean([e["w"] for e in ensemble], axis=0)
    target = humidity_ratio_at_rh_kg_kg(NORMALS["t_mean_c"], NORMALS["rh_mean_pct"] / 100.0)
    print("\nensemble monthly humidity ratio error [%]:", np.round(100 * (w / target - 1), 2))
    assert np.all(np.abs(w / target - 1.0) < 0.02)
    rh = 100 * np.mean([e["rh"] for e in ensemble], axis=0)
    print("ensemble monthly RH minus normal [points]:", np.round(rh - NORMALS["rh_mean_pct"], 1))
    assert np.all(np.abs(rh - NORMALS["rh_mean_pct"]) < 6.0)
    assert max(e["rh_max"].max() for e in ensemble) <= 1.0 + 1e-12


def test_ensemble_monthly_temperature_matches_normals(ensemble):
    mean = {key: np.mean([e[key] for e in ensemble], axis=0) for key in ("t_max", "t_min", "t_mid")}
    print("\nensemble monthly temperature error [K] (max, min, (max+min)/2):")
    print(
        np.round(
            np.c_[
                mean["t_max"] - NORMALS["t_max_c"],
                mean["t_min"] - NORMALS["t_min_c"],
                mean["t_mid"] - NORMALS["t_mean_c"],
            ],
            3,
        )
    )
    assert_allclose(mean["t_max"], NORMALS["t_max_c"], rtol=0, atol=0.5)
    assert_allclose(mean["t_min"], NORMALS["t_min_c"], rtol=0, atol=0.5)
    assert_allclose(mean["t_mid"], NORMALS["t_mean_c"], rtol=0, atol=0.5)


def test_ensemble_monthly_irradiation_matches_estimates(ensemble):
    ghi = np.mean([e["ghi"] for e in ensemble], axis=0)
    clearsky = np.mean([e["clearsky"] for e in ensemble], axis=0)
    print("\nensemble monthly GHI error [%]:", np.round(100 * (ghi / NORMALS["ghi_est_kwh_m2_day"] - 1), 2))
    print(
        "monthly clear-sky GHI error [%]:",
        np.round(100 * (clearsky / NORMALS["ghi_clearsky_ineichen_kwh_m2_day"] - 1), 2),
    )
    assert_allclose(ghi, NORMALS["ghi_est_kwh_m2_day"], rtol=0.10)
    assert_allclose(clearsky, NORMALS["ghi_clearsky_ineichen_kwh_m2_day"], rtol=0.03)


def test_ensemble_clearsky_index_is_the_monthly_beta(ensemble):
    k = np.mean([e["k"] for e in ensemble], axis=0)
    assert_allclose(k, NORMALS["clearsky_index_est"], rtol=0, atol=0.02)


def test_fixed_seed_year_within_its_sampling_spread(year_days):
    stats = _monthly_stats(year_days)
    t_err = np.c_[
        stats["t_max"] - NORMALS["t_max_c"],
        stats["t_min"] - NORMALS["t_min_c"],
        stats["t_mid"] - NORMALS["t_mean_c"],
    ]
    ghi_err = stats["ghi"] / NORMALS["ghi_est_kwh_m2_day"] - 1
    cs_err = stats["clearsky"] / NORMALS["ghi_clearsky_ineichen_kwh_m2_day"] - 1
    print(f"\nseed {FIXED_SEED}, {YEAR}: monthly temperature errors [K]\n{np.round(t_err, 2)}")
    print("monthly GHI errors [%]:", np.round(100 * ghi_err, 1))
    print("monthly clear-sky GHI errors [%]:", np.round(100 * cs_err, 2))
    # Monthly: about three standard errors of one year's monthly mean.
    assert np.all(np.abs(t_err) < 1.75)
    assert np.all(np.abs(ghi_err) < 0.33)
    # The clear sky is deterministic: the tight tolerance applies to a single year.
    assert np.all(np.abs(cs_err) < 0.03)
    # Over the whole year the sampling error is small: the tight tolerances apply.
    assert abs(t_err.mean()) < 0.5
    assert abs(stats["ghi"].mean() / NORMALS["ghi_est_kwh_m2_day"].mean() - 1) < 0.05


def test_daily_mean_is_the_ashrae_shape_mean(year_days):
    # The 24-hour mean of T = Tmax - f (Tmax - Tmin) is Tmax - 0.53625 (Tmax - Tmin) (module docstring);
    # per day the night limbs use the neighbouring days' extremes, so this holds on average.
    temperature = np.array([d.outdoor_temperature_c for d in year_days])
    t_max, t_min = temperature.max(axis=1), temperature.min(axis=1)
    departure = temperature.mean(axis=1) - (t_max - 0.53625 * (t_max - t_min))
    assert_allclose(departure.mean(), 0.0, atol=0.03)
    assert np.all(np.abs(departure) < 1.0)


def test_temperature_is_continuous_across_midnight(year_days):
    temperature = np.array([d.outdoor_temperature_c for d in year_days])
    within_day = np.abs(np.diff(temperature, axis=1)).max()
    across_midnight = np.abs(temperature[1:, 0] - temperature[:-1, -1]).max()
    assert within_day < 0.3
    assert across_midnight < 0.3
    last, first = kolkata_weather(
        [datetime.date(YEAR - 1, 12, 31), datetime.date(YEAR, 1, 1)], seed=FIXED_SEED
    )
    assert abs(first.outdoor_temperature_c[0] - last.outdoor_temperature_c[-1]) < 0.3


def test_clearsky_index_spread_and_persistence():
    dates = _year_dates(YEAR)
    k = np.array([[d.clearsky_index for d in kolkata_weather(dates, seed=s, step_s=3600)] for s in range(20)])
    month = np.array([d.month for d in dates])
    low, high = CLEARSKY_INDEX_BOUNDS
    assert np.all((k >= low) & (k <= high))
    monsoon = np.isin(month, MONSOON_MONTHS)
    assert k[:, monsoon].std() > k[:, ~monsoon].std()
    # Day-to-day persistence of the departures from the month's mean (the copula's rho is 0.6).
    departure = k - np.array([k[:, month == m].mean() for m in month])[None, :]
    lag1 = np.mean([np.corrcoef(row[:-1], row[1:])[0, 1] for row in departure])
    assert 0.4 < lag1 < 0.7


def test_normal_temperature_has_no_jump_and_keeps_monthly_means():
    for year in (2023, 2024):
        t_max, t_min = _mean_preserving_daily_normals(year)
        month = np.array([d.month for d in _year_dates(year)])
        assert np.max(np.abs(np.diff(np.r_[t_max, t_max[0]]))) < 0.3
        assert np.max(np.abs(np.diff(np.r_[t_min, t_min[0]]))) < 0.3
        assert_allclose([t_max[month == m].mean() for m in range(1, 13)], NORMALS["t_max_c"], atol=1e-9)
        assert_allclose([t_min[month == m].mean() for m in range(1, 13)], NORMALS["t_min_c"], atol=1e-9)


def test_anomaly_persists_across_new_year():
    dates = [datetime.date(2023, 12, 30), datetime.date(2023, 12, 31), datetime.date(2024, 1, 1)]
    daily_mean = np.array(
        [
            [d.outdoor_temperature_c.mean() for d in kolkata_weather(dates, seed=s, step_s=3600)]
            for s in range(60)
        ]
    )
    anomaly = daily_mean - daily_mean.mean(axis=0)
    across_new_year = np.corrcoef(anomaly[:, 1], anomaly[:, 2])[0, 1]
    within_december = np.corrcoef(anomaly[:, 0], anomaly[:, 1])[0, 1]
    assert across_new_year > 0.4
    assert within_december > 0.4


# --------------------------------------------------------------------------------------------------
# Determinism
# --------------------------------------------------------------------------------------------------


def _assert_same_weather(a: WeatherDay, b: WeatherDay):
    assert a.date == b.date and a.step_s == b.step_s and a.source == b.source
    assert a.clearsky_index == b.clearsky_index
    for name in _ARRAY_FIELDS:
        assert_array_equal(getattr(a, name), getattr(b, name))


def test_same_seed_same_weather():
    dates = [datetime.date(2024, 5, 21), datetime.date(2024, 8, 2)]
    for a, b in zip(kolkata_weather(dates, seed=3), kolkata_weather(dates, seed=3), strict=True):
        _assert_same_weather(a, b)


def test_date_does_not_depend_on_other_dates_requested():
    target = datetime.date(2024, 7, 15)
    alone = kolkata_weather([target], seed=11)[0]
    among = kolkata_weather([datetime.date(2024, 7, 20), target, datetime.date(2025, 1, 3)], seed=11)[1]
    single = kolkata_weather(target, seed=11)[0]
    _assert_same_weather(alone, among)
    _assert_same_weather(alone, single)


def test_different_seeds_differ():
    dates = [datetime.date(2024, 3, 1) + datetime.timedelta(days=i) for i in range(10)]
    a, b = kolkata_weather(dates, seed=1), kolkata_weather(dates, seed=2)
    assert not np.allclose([d.clearsky_index for d in a], [d.clearsky_index for d in b])
    assert not np.allclose([d.outdoor_temperature_c for d in a], [d.outdoor_temperature_c for d in b])
    assert a[0].source == "kolkata-synthetic (seed 1)"


# --------------------------------------------------------------------------------------------------
# Irradiance physics and conventions
# --------------------------------------------------------------------------------------------------


def test_irradiance_zero_at_night_finite_and_closed(year_days):
    for day in year_days[::7]:
        night = day.solar_zenith_deg >= 90.0
        assert night.any() and (~night).any()
        for arr in (day.ghi_w_m2, day.dni_w_m2, day.dhi_w_m2, day.clearsky_ghi_w_m2):
            assert np.all(np.isfinite(arr))
            assert np.all(arr >= 0.0)
            assert np.all(arr[night] == 0.0)
        closure = day.dni_w_m2 * np.cos(np.radians(day.solar_zenith_deg)) + day.dhi_w_m2
        assert_allclose(closure, day.ghi_w_m2, rtol=1e-9, atol=1e-6)
        assert_allclose(day.ghi_w_m2, day.clearsky_index * day.clearsky_ghi_w_m2, rtol=1e-12, atol=1e-9)
        assert np.all(day.dni_w_m2 <= day.dni_extra_w_m2)
        assert np.all(day.dni_extra_w_m2 > 1300.0)


def test_values_are_at_interval_midpoints():
    site = Site()
    date = datetime.date(2024, 5, 21)
    day = kolkata_weather([date], seed=0, step_s=300)[0]
    # Interval 120 is [10:00, 10:05) IST, evaluated at 10:02:30.
    midpoint = pd.DatetimeIndex([pd.Timestamp("2024-05-21 10:02:30")]).tz_localize("Asia/Kolkata")
    position = pvlib.location.Location(
        site.latitude_deg, site.longitude_deg, altitude=site.altitude_m
    ).get_solarposition(midpoint)
    assert_allclose(day.solar_zenith_deg[120], position["apparent_zenith"].iloc[0], rtol=0, atol=1e-6)
    assert_allclose(day.solar_azimuth_deg[120], position["azimuth"].iloc[0], rtol=0, atol=1e-6)
    # Solar noon falls in the interval with the smallest zenith.
    solar_noon_s = 12 * 3600 - 60 * solar_time_offset_min(date, site)
    assert int(np.argmin(day.solar_zenith_deg)) == int(solar_noon_s // 300)


def test_solar_time_offset():
    site = Site()
    # Longitude correction 4 x (88.36 - 82.5) = 23.44 min plus the equation of time
    # (about -14.2 min on 11 Feb, +16.4 min on 3 Nov).
    assert_allclose(solar_time_offset_min(datetime.date(2024, 2, 11), site), 23.44 - 14.2, atol=0.6)
    assert_allclose(solar_time_offset_min(datetime.date(2024, 11, 3), site), 23.44 + 16.4, atol=0.6)


def test_temperature_extremes_at_solar_hours():
    # The ASHRAE shape has its minimum at 05 h and its maximum at 14-15 h solar time.
    date = datetime.date(2024, 1, 15)
    day = kolkata_weather([date], seed=0, step_s=300)[0]
    offset_h = solar_time_offset_min(date, Site()) / 60.0
    solar_h = (np.arange(288) + 0.5) / 12.0 + offset_h
    assert abs(solar_h[np.argmin(day.outdoor_temperature_c)] - 5.0) < 0.1
    assert 13.9 < solar_h[np.argmax(day.outdoor_temperature_c)] < 15.1


@pytest.mark.parametrize("year", [1, 1900, 2500, 9999])
def test_any_year_works(year):
    day = kolkata_weather([datetime.date(year, 6, 21)], seed=1, step_s=1800)[0]
    assert day.n_intervals == 48
    assert np.all(np.isfinite(day.ghi_w_m2)) and day.ghi_w_m2.max() > 100.0
    assert day.solar_zenith_deg.min() < 5.0  # near the Tropic of Cancer at the June solstice


def test_step_sizes_give_consistent_daily_totals():
    date = datetime.date(2024, 4, 10)
    totals = [
        kolkata_weather([date], seed=4, step_s=s)[0].clearsky_ghi_w_m2.sum() * s / 3.6e6
        for s in (240, 300, 1800)
    ]
    assert_allclose(totals, totals[0], rtol=0.01)


def test_weather_day_is_read_only():
    day = kolkata_weather([datetime.date(2024, 1, 2)], seed=0)[0]
    with pytest.raises(ValueError):
        day.ghi_w_m2[0] = 1.0


# --------------------------------------------------------------------------------------------------
# The paper's day
# --------------------------------------------------------------------------------------------------


def test_paper_day_temperature_is_the_csv():
    csv = _data.paper_day_outdoor_temperature_c()
    dates = [datetime.date(2024, 5, 21), datetime.date(2024, 12, 1)]
    days = paper_day_weather(dates, seed=2)
    synthetic = kolkata_weather(dates, seed=2)
    for day, reference in zip(days, synthetic, strict=True):
        assert_array_equal(day.outdoor_temperature_c, csv)
        assert_array_equal(day.ghi_w_m2, reference.ghi_w_m2)
        assert day.source.startswith("paper-day")
    t = days[0].outdoor_temperature_c
    assert_allclose(t.mean(), 30.38, atol=0.005)
    assert_allclose([t.min(), t.max()], [27.6, 36.0], atol=1e-12)


def test_paper_day_resampling_keeps_the_mean():
    csv = _data.paper_day_outdoor_temperature_c()
    date = datetime.date(2024, 5, 21)
    hourly = paper_day_weather([date], step_s=3600)[0].outdoor_temperature_c
    assert_allclose(hourly, csv.reshape(24, 12).mean(axis=1), rtol=1e-12)
    for step_s in (240, 720, 1200):
        t = paper_day_weather([date], step_s=step_s)[0].outdoor_temperature_c
        assert t.shape == (86400 // step_s,)
        assert_allclose(t.mean(), csv.mean(), rtol=0, atol=1e-9)
        assert 27.6 - 1e-9 <= t.min() and t.max() <= 36.0 + 1e-9
