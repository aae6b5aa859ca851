"""The utility grid and the building's bus: limits, the balance every sub-step must close, energy cost.

Power balance of the bus (all kW, means over a step; unserved load is demand the bus could not serve)::

    import - export = hvac + non_hvac + charge - discharge - pv_used - dg - unserved

The grid buys at the price v_t and sells at sigma v_t, within its import and export limits, and neither
while islanded. Unserved load is priced at the value of lost load (:func:`unserved_cost_rs`): the total
cost a ranking uses is the energy cost plus that (and less the stored energy a run gains, ``twin.kpi``).
:func:`net_demand_kw` and :func:`energy_cost_rs` are plain arithmetic, so the plant (arrays) and the MPC
family (CasADi symbols) evaluate the same bus and the same bill.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ._checks import fraction, positive

__all__ = ["GridParams", "grid_limits_kw", "net_demand_kw", "energy_cost_rs", "unserved_cost_rs"]


@dataclass(frozen=True)
class GridParams:
    """Connection to the utility grid."""

    import_limit_kw: float = 40.0
    """Maximum import. [kW]"""
    export_limit_kw: float = 10.0
    """Maximum export. [kW]"""
    sell_price_ratio: float = 0.3
    """sigma: export is paid sigma * v_t. [-]"""
    value_of_lost_load_rs_per_kwh: float = 112.0
    """What a kWh of load the bus could not serve costs the building (VOLL): the upper end of Power Grid
    Corporation of India's estimate for India, Rs 34-112/kWh (reported in Wartsila India, "The Real Cost
    of Power", 2009), the upper end because an office's lost load is commercial. [Rs/kWh]"""

    def __post_init__(self) -> None:
        positive(self, "import_limit_kw", "export_limit_kw", "value_of_lost_load_rs_per_kwh", strict=False)
        fraction(self, "sell_price_ratio")


def grid_limits_kw(grid: GridParams, available) -> tuple[np.ndarray, np.ndarray]:
    """(import limit, export limit) for each building: the connection's, or 0 while islanded. [kW]"""
    ok = np.asarray(available, bool)
    return np.where(ok, grid.import_limit_kw, 0.0), np.where(ok, grid.export_limit_kw, 0.0)


def net_demand_kw(hvac_kw, non_hvac_kw, charge_kw, discharge_kw, pv_used_kw, dg_kw):
    """What the grid (or unserved load) must make up: hvac + non_hvac + charge - discharge - pv - dg. [kW]"""
    return hvac_kw + non_hvac_kw + charge_kw - discharge_kw - pv_used_kw - dg_kw


def energy_cost_rs(import_kw, export_kw, fuel_l, price_rs_per_kwh, sell_price_rs_per_kwh, fuel_price_rs_per_l,
                   dt_h):
    """Energy cost of a step: import bought at v_t, export sold at sigma v_t, fuel at its price. [Rs]"""
    return (price_rs_per_kwh * import_kw - sell_price_rs_per_kwh * export_kw) * dt_h + fuel_price_rs_per_l * fuel_l


def unserved_cost_rs(unserved_kw, grid: GridParams, dt_h):
    """What the load the bus could not serve costs, at the value of lost load. [Rs]"""
    return grid.value_of_lost_load_rs_per_kwh * unserved_kw * dt_h
