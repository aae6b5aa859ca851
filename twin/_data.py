"""Loaders for the reference tables shipped in ``twin/data``.

The files and their sources are described in ``twin/data/PROVENANCE.md``. They are read with
:mod:`importlib.resources` (package ``twin``, folder ``data``), so they work from a source checkout, an
installed wheel or a zip; nothing is ever downloaded.

Every loader is cached and returns either an immutable object or a fresh copy, so callers cannot change
the cached table by accident.
"""

from __future__ import annotations

import csv
import functools
import io
import tomllib
from importlib import resources
from types import MappingProxyType

import numpy as np

__all__ = [
    "read_text",
    "climate_normals",
    "ashrae_fraction_of_daily_range",
    "paper_day_outdoor_temperature_c",
    "paper_price_profile",
    "tariffs_and_fuel",
]

_PACKAGE = "twin"
_FOLDER = "data"


def read_text(name: str) -> str:
    """Return the text of the shipped data file ``twin/data/<name>``.

    Parameters
    ----------
    name : str
        File name inside ``twin/data``, e.g. ``"kolkata_climate_normals.csv"``.

    Returns
    -------
    str
        The file's contents (UTF-8).
    """
    return resources.files(_PACKAGE).joinpath(_FOLDER, name).read_text(encoding="utf-8")


def _read_csv_columns(name: str) -> dict[str, np.ndarray]:
    """Read a small numeric CSV with a header into read-only float64 columns."""
    reader = csv.reader(io.StringIO(read_text(name)))
    header = [h.strip() for h in next(reader)]
    rows = [[float(x) for x in row] for row in reader if row and any(c.strip() for c in row)]
    table = np.array(rows, dtype=np.float64)
    if table.ndim != 2 or table.shape[1] != len(header):
        raise ValueError(f"twin/data/{name}: expected {len(header)} columns, got shape {table.shape}")
    columns = {}
    for j, h in enumerate(header):
        col = table[:, j].copy()
        col.setflags(write=False)
        columns[h] = col
    return columns


@functools.cache
def climate_normals() -> MappingProxyType:
    """Monthly climate normals of Kolkata (``kolkata_climate_normals.csv``).

    Returns
    -------
    mappingproxy of str to numpy.ndarray
        One read-only array of 12 values (January first) per column: ``month``, ``t_max_c``,
        ``t_mean_c``, ``t_min_c`` [C], ``rh_mean_pct`` [%], ``sunshine_h_month`` [h], ``rain_mm`` [mm],
        ``rainy_days`` [-], ``ghi_est_kwh_m2_day`` and ``ghi_clearsky_ineichen_kwh_m2_day``
        [kWh/m2/day], ``clearsky_index_est`` [-], ``linke_turbidity`` [-].
    """
    columns = _read_csv_columns("kolkata_climate_normals.csv")
    if not np.array_equal(columns["month"], np.arange(1, 13)):
        raise ValueError("twin/data/kolkata_climate_normals.csv: months must be 1..12 in order")
    return MappingProxyType(columns)


@functools.cache
def ashrae_fraction_of_daily_range() -> tuple[np.ndarray, np.ndarray]:
    """ASHRAE fraction of the daily temperature range (``ashrae_fraction_of_daily_temperature_range.csv``).

    Returns
    -------
    hour_ending_solar_h : numpy.ndarray
        Hours 1..24 of apparent solar time (hour ending). [h]
    fraction : numpy.ndarray
        Fraction f(h) of the daily range below the daily maximum: T(h) = Tmax - f(h) (Tmax - Tmin). [-]
    """
    columns = _read_csv_columns("ashrae_fraction_of_daily_temperature_range.csv")
    hours = columns["hour_ending_solar_time"]
    if not np.array_equal(hours, np.arange(1, 25)):
        raise ValueError("twin/data/ashrae_fraction_of_daily_temperature_range.csv: hours must be 1..24")
    return hours, columns["fraction_of_daily_range"]


@functools.cache
def paper_day_outdoor_temperature_c() -> np.ndarray:
    """The paper's outdoor temperature day (``paper_day_outdoor_temperature_5min.csv``).

    Returns
    -------
    numpy.ndarray
        288 read-only values; element i is the temperature of the 5-minute interval starting at
        minute 5 i of the day. [C]
    """
    columns = _read_csv_columns("paper_day_outdoor_temperature_5min.csv")
    if not np.array_equal(columns["minute_of_day"], np.arange(0, 1440, 5)):
        raise ValueError("twin/data/paper_day_outdoor_temperature_5min.csv: minutes must be 0, 5, ..., 1435")
    return columns["outdoor_temperature_c"]


@functools.cache
def paper_price_profile() -> np.ndarray:
    """The 25 price values of the paper's code (``paper_price_profile.csv``), read-only. [Rs/kWh]"""
    columns = _read_csv_columns("paper_price_profile.csv")
    if not np.array_equal(columns["index"], np.arange(25)):
        raise ValueError("twin/data/paper_price_profile.csv: index must be 0..24")
    return columns["price"]


@functools.cache
def _tariffs_and_fuel_text() -> str:
    return read_text("tariffs_and_fuel.toml")


def tariffs_and_fuel() -> dict:
    """Tariffs, IEX statistics and diesel figures (``tariffs_and_fuel.toml``), as a fresh dict."""
    return tomllib.loads(_tariffs_and_fuel_text())
