"""What a controller sees and what it sends: the :class:`Observation` of one building at the start of a
slot, and the :class:`Setpoints` it answers with. The same structures travel over the wire (``bridge``)."""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Observation", "Setpoints"]


@dataclass
class Observation:
    """One building at the start of slot ``slot`` of ``date``.

    Power fields are the means over the previous slot (0 at the first slot of a run).
    """

    date: dt.date
    slot: int
    slot_s: int
    zone_temperature_c: np.ndarray       # (n,) [C]
    outdoor_temperature_c: float         # [C]
    soc: float                           # [-]
    dg_power_kw: float                   # generator output now [kW]
    price_rs_per_kwh: float              # buying price of this slot [Rs/kWh]
    sell_price_rs_per_kwh: float         # [Rs/kWh]
    grid_available: bool
    comfort_lower_c: float               # band of this slot [C]
    comfort_upper_c: float               # [C]
    occupied: bool
    pv_kw: float = 0.0
    hvac_kw: float = 0.0
    non_hvac_kw: float = 0.0
    battery_kw: float = 0.0              # + charging
    grid_import_kw: float = 0.0
    grid_export_kw: float = 0.0
    flow_kg_s: np.ndarray | None = None  # (n,) applied in the previous slot [kg/s]
    disturbance_kw: np.ndarray | None = None  # (n,) estimated unmeasured gains, if an estimator gives it [kW]
    zone_humidity_kg_kg: np.ndarray | None = None  # (n,) zone humidity ratios, if measured [kg/kg]
    outdoor_humidity_kg_kg: float | None = None    # outdoor humidity ratio now, if measured [kg/kg]
    flags: tuple[str, ...] = field(default_factory=tuple)

    @property
    def time_of_day_h(self) -> float:
        return self.slot * self.slot_s / 3600.0

    @property
    def weekday(self) -> int:
        return self.date.weekday()


@dataclass
class Setpoints:
    """A controller's answer for one building and one slot."""

    flow_kg_s: np.ndarray                # (n,) supply airflow per zone [kg/s]
    battery_kw: float                    # + charging [kW]
    dg_kw: float                         # generator command [kW]

    def __post_init__(self) -> None:
        self.flow_kg_s = np.asarray(self.flow_kg_s, float).reshape(-1)
        self.battery_kw = float(self.battery_kw)
        self.dg_kw = float(self.dg_kw)
