"""Plane-of-array irradiance and PV power (pure functions over arrays).

``plane_of_array_irradiance_w_m2`` transposes a :class:`twin.weather.WeatherDay`'s GHI/DNI/DHI to a tilted
plane with ``pvlib.irradiance.get_total_irradiance`` (Hay-Davies sky diffuse by default). ``pv_power_kw``
is the paper's PV model ``P = A y r R``: area [m2] x panel yield (module efficiency) [-] x irradiance
[kW/m2] x performance ratio [-], optionally derated for cell temperature with the NOCT model

    T_cell = T_amb + (NOCT - 20) / 800 x POA,    factor = 1 + gamma (T_cell - 25).

Conventions: tilt 0 = horizontal, 90 = vertical; azimuth clockwise from north (180 = facing south).
"""

from __future__ import annotations

import math

import numpy as np
import pvlib

__all__ = ["SKY_DIFFUSE_MODELS", "plane_of_array_irradiance_w_m2", "pv_power_kw", "cell_temperature_c"]

SKY_DIFFUSE_MODELS = ("isotropic", "klucher", "haydavies", "reindl", "king", "perez", "perez-driesse")
"""Sky diffuse models accepted by :func:`plane_of_array_irradiance_w_m2` (those of pvlib)."""


def _check_scalar(name: str, value, low: float, high: float, *, low_open=False, high_open=False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{name} must be a number, got {value!r}")
    value = float(value)
    too_low = value <= low if low_open else value < low
    too_high = value >= high if high_open else value > high
    if not math.isfinite(value) or too_low or too_high:
        lo, hi = ("(" if low_open else "["), (")" if high_open else "]")
        raise ValueError(f"{name} must be in {lo}{low}, {high}{hi}, got {value}")
    return value


def _check_array(name: str, value, low: float, high: float, *, low_open=False) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64)
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    too_low = array <= low if low_open else array < low
    if np.any(too_low) or np.any(array > high):
        bad = array[too_low | (array > high)].ravel()[0]
        raise ValueError(f"{name} must be in {'(' if low_open else '['}{low}, {high}], got {bad}")
    return array


def plane_of_array_irradiance_w_m2(
    weather,
    surface_tilt_deg: float,
    surface_azimuth_deg: float,
    *,
    albedo: float = 0.2,
    model: str = "haydavies",
) -> np.ndarray:
    """Global plane-of-array irradiance of a fixed plane, at the weather's interval midpoints.

    Parameters
    ----------
    weather : twin.weather.WeatherDay
        The day's irradiance and solar position. [-]
    surface_tilt_deg : float
        Tilt from horizontal, 0 (horizontal, facing up) to 180. [deg]
    surface_azimuth_deg : float
        Azimuth the plane faces, clockwise from north, in [0, 360]: 180 faces south. [deg]
    albedo : float, optional
        Ground reflectance. [-]
    model : str, optional
        Sky diffuse model, one of :data:`SKY_DIFFUSE_MODELS`. [-]

    Returns
    -------
    numpy.ndarray
        (N,) beam + sky diffuse + ground-reflected irradiance on the plane; >= 0, 0 at night, no NaN.
        [W/m2]
    """
    tilt = _check_scalar("surface_tilt_deg", surface_tilt_deg, 0.0, 180.0)
    azimuth = _check_scalar("surface_azimuth_deg", surface_azimuth_deg, 0.0, 360.0)
    albedo = _check_scalar("albedo", albedo, 0.0, 1.0)
    if model not in SKY_DIFFUSE_MODELS:
        raise ValueError(f"model must be one of {SKY_DIFFUSE_MODELS}, got {model!r}")
    zenith = np.asarray(weather.solar_zenith_deg, dtype=np.float64)
    ghi = np.asarray(weather.ghi_w_m2, dtype=np.float64)
    daylight = (zenith < 90.0) & (ghi > 0.0)
    airmass = None
    if model in ("perez", "perez-driesse"):
        # Relative airmass is NaN below the horizon; any finite value will do there (output is zeroed).
        airmass = np.nan_to_num(pvlib.atmosphere.get_relative_airmass(np.minimum(zenith, 89.9)), nan=40.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        total = pvlib.irradiance.get_total_irradiance(
            surface_tilt=tilt,
            surface_azimuth=azimuth,
            solar_zenith=zenith,
            solar_azimuth=np.asarray(weather.solar_azimuth_deg, dtype=np.float64),
            dni=np.asarray(weather.dni_w_m2, dtype=np.float64),
            ghi=ghi,
            dhi=np.asarray(weather.dhi_w_m2, dtype=np.float64),
            dni_extra=np.asarray(weather.dni_extra_w_m2, dtype=np.float64),
            airmass=airmass,
            albedo=albedo,
            model=model,
        )
    poa = np.asarray(total["poa_global"], dtype=np.float64)
    poa = np.where(daylight, np.nan_to_num(poa, nan=0.0, posinf=0.0, neginf=0.0), 0.0)
    return np.maximum(poa, 0.0)


def cell_temperature_c(temperature_c, poa_w_m2, *, noct_c: float = 45.0) -> np.ndarray:
    """Cell temperature by the NOCT model, ``T_amb + (NOCT - 20) / 800 x POA``.

    Parameters
    ----------
    temperature_c : array_like
        Ambient air temperature. [C]
    poa_w_m2 : array_like
        Plane-of-array irradiance. [W/m2]
    noct_c : float, optional
        Nominal operating cell temperature (at 800 W/m2, 20 C air, 1 m/s wind). [C]

    Returns
    -------
    numpy.ndarray
        Cell temperature, broadcast shape of the inputs. [C]
    """
    noct_c = _check_scalar("noct_c", noct_c, 20.0, 100.0, low_open=True)
    temperature_c = _check_array("temperature_c", temperature_c, -90.0, 90.0)
    poa_w_m2 = np.maximum(_check_array("poa_w_m2", poa_w_m2, -np.inf, np.inf), 0.0)
    return temperature_c + (noct_c - 20.0) / 800.0 * poa_w_m2


def pv_power_kw(
    poa_w_m2,
    *,
    area_m2,
    panel_yield,
    performance_ratio,
    temperature_c=None,
    poa_for_cell=None,
    temperature_coefficient_per_k: float = -0.004,
    noct_c: float = 45.0,
) -> np.ndarray:
    """PV AC power by the paper's model ``P = A y r R``, optionally derated for cell temperature.

    Parameters
    ----------
    poa_w_m2 : array_like
        Plane-of-array irradiance r (negative values count as 0). [W/m2]
    area_m2 : array_like
        Array area A, > 0 (broadcasts, e.g. one value per building). [m2]
    panel_yield : array_like
        Panel yield y, i.e. module efficiency, in (0, 1]. [-]
    performance_ratio : array_like
        Performance ratio R, in (0, 1]. [-]
    temperature_c : array_like, optional
        Ambient temperature. If given, the power is multiplied by
        ``max(0, 1 + temperature_coefficient_per_k (T_cell - 25))``; if None, no derating. [C]
    poa_for_cell : array_like, optional
        Irradiance heating the cells in the NOCT model; defaults to ``poa_w_m2``. [W/m2]
    temperature_coefficient_per_k : float, optional
        Relative power change per kelvin of cell temperature above 25 C, in [-0.02, 0]. [1/K]
    noct_c : float, optional
        Nominal operating cell temperature, in (20, 100]. [C]

    Returns
    -------
    numpy.ndarray
        PV power, >= 0, broadcast shape of the inputs. [kW]
    """
    poa = np.maximum(_check_array("poa_w_m2", poa_w_m2, -np.inf, np.inf), 0.0)
    area = _check_array("area_m2", area_m2, 0.0, np.inf, low_open=True)
    efficiency = _check_array("panel_yield", panel_yield, 0.0, 1.0, low_open=True)
    ratio = _check_array("performance_ratio", performance_ratio, 0.0, 1.0, low_open=True)
    gamma = _check_scalar("temperature_coefficient_per_k", temperature_coefficient_per_k, -0.02, 0.0)
    noct_c = _check_scalar("noct_c", noct_c, 20.0, 100.0, low_open=True)
    power_kw = area * efficiency * (poa / 1000.0) * ratio
    if temperature_c is not None:
        heating = poa if poa_for_cell is None else poa_for_cell
        t_cell = cell_temperature_c(temperature_c, heating, noct_c=noct_c)
        power_kw = power_kw * np.maximum(1.0 + gamma * (t_cell - 25.0), 0.0)
    elif poa_for_cell is not None:
        raise ValueError("poa_for_cell is only used with temperature_c, got temperature_c=None")
    return np.maximum(power_kw, 0.0)
