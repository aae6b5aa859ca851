"""Grid buying prices v_t [Rs/kWh] for the Kolkata site.

Sources (all read from ``twin/data/tariffs_and_fuel.toml`` and ``twin/data/paper_price_profile.csv``;
provenance in ``twin/data/PROVENANCE.md``):

``"cesc-tod-2016"``
    CESC "Commercial (Urban) Rate M(i) TOD", normal meter, WBERC order of 28 Oct 2016 (FY 2016-17):
    06-17 h Rs 7.60, 17-23 h Rs 8.36 (peak), 23-06 h Rs 7.07 (off-peak). A published tariff.
``"tod-2024"``
    NOT a published tariff: a scenario derived from the Electricity (Rights of Consumers) Amendment Rules
    2023 (ToD mandatory for C&I from 1 Apr 2024): normal Rs 7.60, solar hours 09-17 h x 0.80, peak 17-23 h
    x 1.20, normal otherwise.
``"iex-synthetic"``
    A SYNTHETIC IEX-like day-ahead "real-time" price in 15-minute blocks, generated from published
    statistics of the Indian Energy Exchange day-ahead market (band averages of two days in 2024, monthly
    means, the Rs 10/kWh price cap, the share of hours at the cap). It is not market data; see
    :func:`iex_synthetic_blocks` for the method.
``"paper"``
    The hourly profile of the paper's released code (``power_amt``): value ``h`` for hour ``h`` = 0..23.
    The file holds 25 values (index 0..24); the 25th (index 24, Rs 6.5) is not used, since a day has 24
    hours (the paper's code cycles through all 25, which drifts one hour a day).
``"flat"``
    ``flat_rs_per_kwh`` in every slot.

Tariffs are the same on every date (no weekday, holiday or seasonal distinctions are modelled).
A slot that straddles a tariff boundary gets the time-weighted mean price.

Monthly IEX means
-----------------
:func:`monthly_mean_iex_rs_per_kwh` builds a 12-month table. A month with published figures uses the one
closest to 2024 (2024 preferred; ties go to the earlier year), so June uses 2023-06, May 2024-05 (not
2025-05) and November 2024-11 (not 2025-11). The six months with no figure (Jan-Mar, Jul-Sep) are
interpolated linearly on the circular calendar between the neighbouring published months, and all of them
are then shifted by one common offset so that the plain 12-month mean equals the published 2024
calendar-year (volume-weighted) mean, Rs 4.59/kWh. The table records which months are interpolated.
"""

from __future__ import annotations

import functools
import math
import re

import numpy as np

from twin import _data
from twin.weather import DAY_S, _ar1_year, _as_date_list, _check_seed, _days_in_year, _month_of_day

__all__ = [
    "PRICE_SOURCES",
    "price_profile_rs_per_kwh",
    "iex_synthetic_blocks",
    "monthly_mean_iex_rs_per_kwh",
    "iex_band_multipliers",
    "IEX_BLOCK_S",
    "IEX_BLOCK_RHO",
    "IEX_BLOCK_SIGMA",
    "IEX_DAY_RHO",
    "IEX_DAY_SIGMA",
    "IEX_FLOOR_RS_PER_KWH",
]

PRICE_SOURCES = ("cesc-tod-2016", "tod-2024", "iex-synthetic", "paper", "flat")
"""Names accepted by :func:`price_profile_rs_per_kwh`."""

IEX_BLOCK_S = 900
"""Length of an IEX day-ahead market block. [s]"""

IEX_BLOCK_RHO = 0.97
"""Lag-one-block correlation of the log block noise (AR(1), continuous across days). [-]"""

IEX_BLOCK_SIGMA = 0.6
"""Stationary standard deviation of the log block noise. [-]"""

IEX_DAY_RHO = 0.7
"""Day-to-day correlation of the log daily price level. [-]"""

IEX_DAY_SIGMA = 0.2
"""Stationary standard deviation of the log daily price level. [-]"""

IEX_FLOOR_RS_PER_KWH = 0.10
"""Lowest synthetic block price. [Rs/kWh]"""

_REFERENCE_YEAR = 2024
_STREAM_IEX_DAY = 11
_STREAM_IEX_BLOCK = 12
_BLOCKS_PER_DAY = DAY_S // IEX_BLOCK_S


# --------------------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------------------


def _check_slot_s(slot_s) -> int:
    if isinstance(slot_s, bool) or not isinstance(slot_s, int | np.integer):
        raise TypeError(f"slot_s must be an int, got {slot_s!r}")
    if slot_s <= 0 or DAY_S % slot_s != 0:
        raise ValueError(f"slot_s must be a positive divisor of 86400, got {slot_s}")
    return int(slot_s)


def _clock_s(text: str, name: str) -> int:
    """Seconds after midnight of an "HH:MM" clock time (24:00 allowed)."""
    match = re.fullmatch(r"(\d{2}):(\d{2})", text)
    if not match or int(match[1]) > 24 or int(match[2]) > 59 or (int(match[1]) == 24 and int(match[2])):
        raise ValueError(f"{name} must be a clock time 'HH:MM', got {text!r}")
    return int(match[1]) * 3600 + int(match[2]) * 60


def _slot_means(values: np.ndarray, slot_s: int) -> np.ndarray:
    """Time-weighted slot means of a piecewise-constant day profile.

    Parameters
    ----------
    values : numpy.ndarray
        (D, S) values on S equal segments of the day. [any]
    slot_s : int
        Slot length, a divisor of 86400. [s]

    Returns
    -------
    numpy.ndarray
        (D, 86400 // slot_s) mean of the profile over each slot. [same as values]
    """
    values = np.asarray(values, dtype=np.float64)
    n_segments = values.shape[-1]
    segment_s = DAY_S // n_segments
    n_slots = DAY_S // slot_s
    if slot_s % segment_s == 0:
        return values.reshape(values.shape[0], n_slots, slot_s // segment_s).mean(axis=-1)
    if segment_s % slot_s == 0:
        return np.repeat(values, segment_s // slot_s, axis=-1)
    # General case: difference the exact cumulative integral at the slot edges.
    cumulative = np.concatenate(
        [np.zeros((values.shape[0], 1)), np.cumsum(values * segment_s, axis=-1)], axis=-1
    )
    edges_s = np.arange(n_slots + 1) * slot_s
    k = np.minimum(edges_s // segment_s, n_segments - 1)
    integral = cumulative[:, k] + values[:, k] * (edges_s - k * segment_s)
    return np.diff(integral, axis=-1) / slot_s


def _segments_from_windows(windows: list[tuple[int, int, float]], default: float | None, name: str):
    """Piecewise-constant day profile (segment values, segment length) from [start, end) windows.

    Windows may wrap past midnight; later windows override earlier ones. Every second must be covered
    (by a window or by ``default``).
    """
    boundaries = [0, DAY_S] + [t for start, end, _ in windows for t in (start, end)]
    segment_s = math.gcd(*boundaries)
    n = DAY_S // segment_s
    profile = np.full(n, np.nan if default is None else float(default))
    for start, end, price in windows:
        i0, i1 = start // segment_s, end // segment_s
        idx = np.arange(i0, i1) if i1 > i0 else np.r_[np.arange(i0, n), np.arange(0, i1)]
        profile[idx] = price
    if np.any(np.isnan(profile)):
        raise ValueError(f"{name}: the tariff windows do not cover the whole day")
    return profile


# --------------------------------------------------------------------------------------------------
# Published tariffs
# --------------------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=1)
def _cesc_tod_2016_profile() -> np.ndarray:
    table = _data.tariffs_and_fuel()["cesc_commercial_tod_2016_17"]["energy_rs_per_kwh"]
    name = "tariffs_and_fuel.toml [cesc_commercial_tod_2016_17]"
    windows = [(_clock_s(w["start"], name), _clock_s(w["end"], name), float(w["price"])) for w in table]
    covered = sum((end - start) % DAY_S or DAY_S for start, end, _ in windows)
    if covered != DAY_S:
        raise ValueError(f"{name}: the tariff windows must cover the day exactly once, cover {covered} s")
    profile = _segments_from_windows(windows, None, name)
    profile.setflags(write=False)
    return profile


@functools.lru_cache(maxsize=1)
def _tod_2024_profile() -> np.ndarray:
    table = _data.tariffs_and_fuel()["tod_rule_2024_scenario"]
    name = "tariffs_and_fuel.toml [tod_rule_2024_scenario]"
    normal = float(table["normal_rs_per_kwh"])
    windows = [
        (
            _clock_s(table[key]["start"], name),
            _clock_s(table[key]["end"], name),
            normal * table[key]["factor"],
        )
        for key in ("solar_hours", "peak_hours")
    ]
    profile = _segments_from_windows(windows, normal, name)
    profile.setflags(write=False)
    return profile


@functools.lru_cache(maxsize=1)
def _paper_profile() -> np.ndarray:
    # 25 values in the file; hour h = 0..23 uses value h, the 25th is not used (see module docstring).
    profile = np.array(_data.paper_price_profile()[:24], dtype=np.float64)
    profile.setflags(write=False)
    return profile


# --------------------------------------------------------------------------------------------------
# IEX statistics and the synthetic series
# --------------------------------------------------------------------------------------------------


def _iex_table() -> dict:
    return _data.tariffs_and_fuel()["iex_day_ahead_market"]


@functools.lru_cache(maxsize=1)
def _iex_bands() -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
    """Band names, the band index of each 15-minute block, and the band multipliers."""
    multipliers = _iex_table()["band_multiplier"]
    names = tuple(multipliers)
    band_of_block = np.full(_BLOCKS_PER_DAY, -1)
    block_hour = np.arange(_BLOCKS_PER_DAY) * IEX_BLOCK_S / 3600.0
    for j, key in enumerate(names):
        match = re.fullmatch(r"[a-z]+_(\d{2})_(\d{2})", key)
        if not match:
            raise ValueError(f"tariffs_and_fuel.toml band_multiplier: cannot read the hours of {key!r}")
        start, end = int(match[1]), int(match[2])
        inside = (
            (block_hour >= start) & (block_hour < end)
            if end > start
            else ((block_hour >= start) | (block_hour < end))
        )
        band_of_block[inside] = j
    if np.any(band_of_block < 0):
        raise ValueError("tariffs_and_fuel.toml band_multiplier: the bands do not cover the day")
    values = np.array([float(multipliers[k]) for k in names])
    band_of_block.setflags(write=False)
    values.setflags(write=False)
    return names, band_of_block, values


def iex_band_multipliers() -> dict[str, tuple[int, int, float]]:
    """The IEX day-ahead band shape used by the synthetic series.

    Returns
    -------
    dict of str to (int, int, float)
        Band name -> (start hour, end hour, multiplier of the daily mean) from
        ``tariffs_and_fuel.toml`` (the mean of the band averages of 28 Apr and 3 Jul 2024 over each
        day's mean). [h, h, -]
    """
    names, _, values = _iex_bands()
    out = {}
    for key, value in zip(names, values, strict=True):
        start, end = (int(x) for x in key.split("_")[-2:])
        out[key] = (start, end, float(value))
    return out


@functools.lru_cache(maxsize=1)
def _monthly_mean_table() -> tuple[tuple[float, str], ...]:
    table = _iex_table()
    published: dict[int, tuple[int, float]] = {}
    for key, value in table["monthly_mean_rs_per_kwh"].items():
        year, month = (int(x) for x in key.split("-"))
        rank = (abs(year - _REFERENCE_YEAR), year)
        if month not in published or rank < (abs(published[month][0] - _REFERENCE_YEAR), published[month][0]):
            published[month] = (year, float(value))
    if not published:
        raise ValueError("tariffs_and_fuel.toml: no monthly IEX means")
    anchor = float(table["calendar_year_weighted_mean_rs_per_kwh"][str(_REFERENCE_YEAR)])

    known = sorted(published)
    means = np.zeros(12)
    notes = [""] * 12
    missing = []
    for month in range(1, 13):
        if month in published:
            year, value = published[month]
            means[month - 1] = value
            notes[month - 1] = f"published {year}-{month:02d}"
            continue
        before = max((m for m in known if m < month), default=known[-1])
        after = min((m for m in known if m > month), default=known[0])
        gap = (after - before) % 12
        fraction = ((month - before) % 12) / gap
        means[month - 1] = (1 - fraction) * published[before][1] + fraction * published[after][1]
        notes[month - 1] = (
            f"interpolated (linear between published {published[before][0]}-{before:02d} and "
            f"{published[after][0]}-{after:02d} on the circular calendar"
        )
        missing.append(month - 1)
    offset = 0.0
    if missing:
        offset = (12 * anchor - means.sum()) / len(missing)
        means[missing] += offset
        for i in missing:
            notes[i] += f", {offset:+.3f} so that the 12-month mean is the 2024 calendar-year mean {anchor})"
    return tuple((float(m), n) for m, n in zip(means, notes, strict=True))


def monthly_mean_iex_rs_per_kwh() -> dict[int, tuple[float, str]]:
    """Monthly mean IEX day-ahead price used by the synthetic series, with its provenance.

    Returns
    -------
    dict of int to (float, str)
        Month (1-12) -> (mean price [Rs/kWh], note): ``"published 2024-04"`` for a published figure,
        ``"interpolated (...)"`` with the rule for the others (see the module docstring).
    """
    return {month: entry for month, entry in enumerate(_monthly_mean_table(), start=1)}


def _rescale_to_capped_mean(uncapped: np.ndarray, target: float, floor: float, cap: float) -> np.ndarray:
    """Scale ``uncapped`` by s so that mean(clip(s uncapped, floor, cap)) = target; return the clipped series.

    Fixed-point iteration s <- s target / mean(clip(s uncapped)): the map is increasing with slope
    1 - (elasticity of the capped mean) < 1 at the solution, so it converges monotonically.
    """
    if not floor < target < cap:
        raise ValueError(f"target mean must be in ({floor}, {cap}), got {target}")
    scale = target / uncapped.mean()
    for _ in range(1000):
        mean = np.clip(scale * uncapped, floor, cap).mean()
        new_scale = scale * target / mean
        if abs(new_scale - scale) <= 1e-13 * scale:
            scale = new_scale
            break
        scale = new_scale
    else:
        raise RuntimeError(f"IEX calibration did not converge (target {target}, last mean {mean})")
    return np.clip(scale * uncapped, floor, cap)


@functools.lru_cache(maxsize=32)
def _iex_year(seed: int, year: int) -> np.ndarray:
    """(days, 96) synthetic block prices of ``year``, calibrated month by month. [Rs/kWh]"""
    n_days = _days_in_year(year)
    months = _month_of_day(year)
    _, band_of_block, multipliers = _iex_bands()
    cap = float(_iex_table()["price_cap_rs_per_kwh"])
    floor = IEX_FLOOR_RS_PER_KWH
    block_weights = np.bincount(band_of_block, minlength=len(multipliers)) / _BLOCKS_PER_DAY
    mean_multiplier = float(block_weights @ multipliers)

    day_level = IEX_DAY_SIGMA * np.asarray(_ar1_year(seed, year, _STREAM_IEX_DAY, IEX_DAY_RHO))
    block_noise = IEX_BLOCK_SIGMA * np.asarray(
        _ar1_year(seed, year, _STREAM_IEX_BLOCK, IEX_BLOCK_RHO, _BLOCKS_PER_DAY)
    ).reshape(n_days, _BLOCKS_PER_DAY)
    log_noise = day_level[:, None] + block_noise
    uncapped = multipliers[band_of_block][None, :] * np.exp(
        log_noise - 0.5 * (IEX_DAY_SIGMA**2 + IEX_BLOCK_SIGMA**2)
    )

    monthly = _monthly_mean_table()
    prices = np.empty_like(uncapped)
    for month in range(1, 13):
        in_month = months == month
        for band, multiplier in enumerate(multipliers):
            # Band target: month mean x multiplier / (time-weighted mean multiplier), so that both the
            # month's mean and every band's ratio to it come out as published, after capping.
            selection = in_month[:, None] & (band_of_block == band)[None, :]
            target = monthly[month - 1][0] * multiplier / mean_multiplier
            prices[selection] = _rescale_to_capped_mean(uncapped[selection], target, floor, cap)
    prices.setflags(write=False)
    return prices


def iex_synthetic_blocks(dates, *, seed: int) -> np.ndarray:
    """SYNTHETIC IEX-like day-ahead prices in 15-minute blocks.

    ``price = clip(s[month, band] x m[band] x L_d x exp(x_b), floor, cap)`` with

    * ``m[band]`` the band multipliers (:func:`iex_band_multipliers`; bands 06-10, 10-17, 17-23, 23-06 h);
    * ``L_d`` a lognormal daily level, AR(1) from day to day (:data:`IEX_DAY_SIGMA`, :data:`IEX_DAY_RHO`);
    * ``x_b`` an AR(1) log noise across blocks, continuous across days and years (:data:`IEX_BLOCK_SIGMA`,
      :data:`IEX_BLOCK_RHO` per block);
    * ``cap`` = ``price_cap_rs_per_kwh`` (Rs 10/kWh) and ``floor`` = :data:`IEX_FLOOR_RS_PER_KWH`;
    * ``s[month, band]`` found, for every calendar month of the generated year and every band, by a
      deterministic fixed-point iteration so that after capping the band's mean over the month is
      ``monthly mean x m[band] / (time-weighted mean of m)``. Hence the capped monthly mean equals
      :func:`monthly_mean_iex_rs_per_kwh` and each band's mean over the daily mean equals ``m[band]``
      (to 0.2 %: the weighted mean of m is 0.998).

    The noise levels were chosen so that the share of blocks at the cap comes out near the published
    shares of hours at the cap: about 16 % in April (published 13.9 % for 2024-04), 18 % in May (20.3 %)
    and 12 % over the year (11.9 % for FY 2024-25), varying by about 1.5 points between seeds.

    The series is generated per (seed, year) for the whole year and cached, so a date's prices do not
    depend on the other dates requested.

    Parameters
    ----------
    dates : datetime.date or iterable of datetime.date
        Local calendar dates. [-]
    seed : int
        Seed (>= 0). [-]

    Returns
    -------
    numpy.ndarray
        (len(dates), 96) block prices; block j covers [15 j, 15 (j + 1)) minutes of local clock time.
        [Rs/kWh]
    """
    date_list = _as_date_list(dates)
    seed = _check_seed(seed)
    out = np.empty((len(date_list), _BLOCKS_PER_DAY))
    for i, date in enumerate(date_list):
        out[i] = _iex_year(seed, date.year)[date.timetuple().tm_yday - 1]
    return out


# --------------------------------------------------------------------------------------------------
# Public entry point
# --------------------------------------------------------------------------------------------------


def price_profile_rs_per_kwh(
    source: str,
    dates,
    *,
    slot_s: int = 1800,
    seed: int = 0,
    flat_rs_per_kwh: float | None = None,
) -> np.ndarray:
    """Buying price v_t of every slot of every date.

    Parameters
    ----------
    source : str
        One of :data:`PRICE_SOURCES` (see the module docstring). [-]
    dates : datetime.date or iterable of datetime.date
        Local calendar dates. [-]
    slot_s : int, optional
        Slot length, a divisor of 86400. A slot straddling a tariff boundary (or several IEX blocks) gets
        the time-weighted mean. [s]
    seed : int, optional
        Seed of the ``"iex-synthetic"`` series (ignored by the other sources). [-]
    flat_rs_per_kwh : float, optional
        Price of the ``"flat"`` source, required there (> 0) and not allowed with the others. [Rs/kWh]

    Returns
    -------
    numpy.ndarray
        (len(dates), 86400 // slot_s) price of each slot. [Rs/kWh]
    """
    if source not in PRICE_SOURCES:
        raise ValueError(f"price source must be one of {PRICE_SOURCES}, got {source!r}")
    date_list = _as_date_list(dates)
    slot_s = _check_slot_s(slot_s)
    if source == "flat":
        if flat_rs_per_kwh is None:
            raise ValueError("flat_rs_per_kwh is required for price source 'flat', got None")
        if not (
            isinstance(flat_rs_per_kwh, int | float)
            and math.isfinite(flat_rs_per_kwh)
            and flat_rs_per_kwh > 0
        ):
            raise ValueError(f"flat_rs_per_kwh must be a finite number > 0, got {flat_rs_per_kwh!r}")
        return np.full((len(date_list), DAY_S // slot_s), float(flat_rs_per_kwh))
    if flat_rs_per_kwh is not None:
        raise ValueError(
            f"flat_rs_per_kwh is only used by price source 'flat', got {flat_rs_per_kwh!r} "
            f"with source {source!r}"
        )
    if source == "iex-synthetic":
        segments = iex_synthetic_blocks(date_list, seed=seed)
    else:
        profile = {
            "cesc-tod-2016": _cesc_tod_2016_profile,
            "tod-2024": _tod_2024_profile,
            "paper": _paper_profile,
        }[source]()
        segments = np.tile(profile, (len(date_list), 1))
    if not date_list:
        return np.zeros((0, DAY_S // slot_s))
    return _slot_means(segments, slot_s)
