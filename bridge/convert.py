"""Between the wire messages and the twin's objects: Forecast <-> ForecastMsg, Measurement -> Observation,
the estimator's measurement dict, and a command's Setpoints.

The conversions are exact: JSON carries a float's shortest repr, which reads back to the same float, so a
controller fed from the wire sees bit for bit what it would see in ``cotwin simulate``.
"""

from __future__ import annotations

import datetime as dt

import numpy as np

from twin.forecast import Forecast
from twin.interface import Observation, Setpoints

from .messages import CommandMsg, Estimate, ForecastMsg, Measurement

__all__ = ["forecast_to_msg", "forecast_from_msg", "observation_from", "estimator_input", "setpoints_from",
           "ReadingFiller", "METER_FIELDS"]

_FORECAST_ARRAYS = ("outdoor_c", "ghi_w_m2", "pv_kw", "solar_gains_kw", "internal_gains_kw", "non_hvac_kw",
                    "price_rs_per_kwh", "sell_price_rs_per_kwh", "grid_available", "occupied", "comfort_lower_c",
                    "comfort_upper_c")
#: forecast series a plant without a moisture model (or an older sender) leaves out; and the weather a model
#: computes its own gains from (a publisher may leave them out)
_FORECAST_OPTIONAL = ("outdoor_humidity_kg_kg", "ventilation_kg_s", "latent_gains_kw", "facade_irradiance_w_m2",
                      "occupancy")
#: Observation field <- LastSlot field (means over the previous slot)
METER_FIELDS = {"pv_kw": "pv_available_kw", "hvac_kw": "hvac_kw", "non_hvac_kw": "non_hvac_kw",
                "battery_kw": "battery_kw", "grid_import_kw": "grid_import_kw", "grid_export_kw": "grid_export_kw"}


def forecast_to_msg(fc: Forecast, header: dict) -> ForecastMsg:
    return ForecastMsg(**header, horizon=int(fc.horizon), error=str(fc.error),
                       **{k: np.asarray(getattr(fc, k)).tolist() for k in _FORECAST_ARRAYS},
                       **{k: np.asarray(getattr(fc, k)).tolist() for k in _FORECAST_OPTIONAL
                          if getattr(fc, k) is not None})


def forecast_from_msg(msg: ForecastMsg, horizon: int | None = None) -> Forecast:
    """The Forecast of a message, cut to ``horizon`` slots if it is longer."""
    h = msg.horizon if horizon is None else min(horizon, msg.horizon)
    arrays = {}
    for k in _FORECAST_ARRAYS:
        kind = bool if k in ("grid_available", "occupied") else float
        arrays[k] = np.asarray(getattr(msg, k), dtype=kind)[:h]
    for k in _FORECAST_OPTIONAL:
        v = getattr(msg, k)
        arrays[k] = None if v is None else np.asarray(v, dtype=float)[:h]
    return Forecast(date=dt.date.fromisoformat(msg.date), slot=msg.slot_of_day, horizon=h, slot_s=msg.slot_s,
                    error=msg.error, **arrays)


class ReadingFiller:
    """Fills missing readings (null) with the last valid one, or with a default before the first."""

    def __init__(self, n: int, default_c: float, default_soc: float):
        self.temps = np.full(n, float(default_c))
        self.soc = float(default_soc)

    def fill(self, meas: Measurement) -> tuple[np.ndarray, float]:
        t = np.array([np.nan if v is None else v for v in meas.zone_temperature_c], float)
        ok = ~np.isnan(t)
        self.temps = np.where(ok, t, self.temps)
        if meas.soc is not None:
            self.soc = float(meas.soc)
        return self.temps.copy(), self.soc


def observation_from(meas: Measurement, filler: ReadingFiller | None = None, estimate: Estimate | None = None
                     ) -> Observation:
    """The Observation a controller gets: the measurement, with the estimate's state if there is one."""
    if filler is None:
        filler = ReadingFiller(len(meas.zone_temperature_c), 0.5 * (meas.comfort_lower_c + meas.comfort_upper_c),
                               0.5)
    temps, soc = filler.fill(meas)
    disturbance = None
    if estimate is not None:
        temps = np.asarray(estimate.zone_temperature_c, float)
        soc = float(estimate.soc)
        disturbance = np.asarray(estimate.disturbance_kw, float)
    last = meas.last_slot
    meters = {}
    for obs_name, ls_name in METER_FIELDS.items():
        v = None if last is None else getattr(last, ls_name)
        meters[obs_name] = 0.0 if v is None else float(v)
    flags = tuple(meas.flags) + (("fallback",) if meas.fallback else ())
    return Observation(
        date=dt.date.fromisoformat(meas.date), slot=meas.slot_of_day, slot_s=meas.slot_s,
        zone_temperature_c=temps, outdoor_temperature_c=float(meas.outdoor_temperature_c), soc=soc,
        dg_power_kw=float(meas.dg_power_kw), price_rs_per_kwh=float(meas.price_rs_per_kwh),
        sell_price_rs_per_kwh=float(meas.sell_price_rs_per_kwh), grid_available=bool(meas.grid_available),
        comfort_lower_c=float(meas.comfort_lower_c), comfort_upper_c=float(meas.comfort_upper_c),
        occupied=bool(meas.occupied), flow_kg_s=None if last is None else np.asarray(last.flow_kg_s, float),
        disturbance_kw=disturbance, flags=flags,
        zone_humidity_kg_kg=None if meas.zone_humidity_kg_kg is None else np.asarray(meas.zone_humidity_kg_kg, float),
        outdoor_humidity_kg_kg=meas.outdoor_humidity_kg_kg, **meters)


def estimator_input(meas: Measurement, previous: Measurement | None, previous_forecast: ForecastMsg | None) -> dict:
    """The dict :meth:`controllers.estimator.ZoneEstimator.update` takes, from measurement k, measurement k-1
    (for the outdoor reading when the meters carry no slot mean) and the forecast of slot k-1 (its lead-0
    gains are the nominal gains of the slot just past)."""
    n = len(meas.zone_temperature_c)
    last = meas.last_slot
    out = {"slot": meas.slot, "zone_temperature_c": list(meas.zone_temperature_c), "soc": meas.soc}
    out["flow_kg_s"] = list(last.flow_kg_s) if last is not None else [0.0] * n
    if last is not None and last.outdoor_temperature_c is not None:
        out["outdoor_temperature_c"] = last.outdoor_temperature_c
    elif previous is not None:
        out["outdoor_temperature_c"] = previous.outdoor_temperature_c
    else:
        out["outdoor_temperature_c"] = meas.outdoor_temperature_c
    out["battery_kw"] = 0.0 if last is None or last.battery_kw is None else float(last.battery_kw)
    if previous_forecast is not None and previous_forecast.slot == meas.slot - 1:
        g = np.asarray(previous_forecast.solar_gains_kw[0], float) + np.asarray(previous_forecast.internal_gains_kw[0],
                                                                                 float)
        out["gains_forecast_kw"] = g.tolist()
        out["forecast"] = forecast_from_msg(previous_forecast, 1)  # a model's own gains come from its weather
    return out


def setpoints_from(cmd: CommandMsg) -> Setpoints:
    return Setpoints(np.asarray(cmd.flow_kg_s, float), float(cmd.battery_kw), float(cmd.dg_kw))
