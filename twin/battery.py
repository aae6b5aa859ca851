"""Battery energy storage: the paper's eq. (2) in kW and kWh.

E(k+1) = E(k) (1 - delta)^(dt_h) + eta_ch P_ch dt_h - P_dis / eta_dis dt_h, SOC = E / capacity, kept in
[gamma, 1 - gamma]. P is signed at the bus: positive charges, negative discharges. The paper writes the
self-discharge as (1 - delta t_s) and normalises by P_max; here the hourly rate is compounded over the
step and energies are in kWh, so that a 5-minute and a 30-minute step agree.
"""

from __future__ import annotations

import numpy as np

from .params import BatteryParams

__all__ = ["self_discharge_factor", "feasible_power_kw", "battery_step"]


def self_discharge_factor(battery: BatteryParams, dt_s: float) -> float:
    """Share of stored energy left after ``dt_s`` with no power flow. [-]"""
    return (1.0 - battery.self_discharge_per_h) ** (dt_s / 3600.0)


def _delta_to_power_kw(delta_kwh, battery: BatteryParams, dt_h: float):
    return np.where(delta_kwh >= 0, delta_kwh / (battery.charge_efficiency * dt_h),
                    delta_kwh * battery.discharge_efficiency / dt_h)


def feasible_power_kw(soc, battery: BatteryParams, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Range [lo, hi] of bus power [kW] that keeps SOC in [gamma, 1 - gamma] and within the power limits.

    ``lo`` may be positive: when self-discharge alone would take SOC below gamma, the battery management
    system must draw a small charge from the bus. Shapes follow ``soc``.
    """
    dt_h = dt_s / 3600.0
    cap = battery.capacity_kwh
    e_free = np.asarray(soc, float) * cap * self_discharge_factor(battery, dt_s)
    lo = _delta_to_power_kw(battery.soc_min * cap - e_free, battery, dt_h)
    hi = _delta_to_power_kw(battery.soc_max * cap - e_free, battery, dt_h)
    lo = np.maximum(lo, -battery.max_discharge_kw)
    hi = np.minimum(hi, battery.max_charge_kw)
    hi = np.maximum(hi, lo)
    return lo, hi


def battery_step(soc, power_kw, battery: BatteryParams, dt_s: float):
    """Advance the battery by ``dt_s`` at bus power ``power_kw`` (already within the feasible range).

    Returns
    -------
    soc_next : array, [-]
    loss_kwh : array, conversion plus self-discharge losses over the step. [kWh]
    """
    dt_h = dt_s / 3600.0
    cap = battery.capacity_kwh
    p = np.asarray(power_kw, float)
    e = np.asarray(soc, float) * cap
    decay = self_discharge_factor(battery, dt_s)
    ch = np.maximum(p, 0.0)
    dis = np.maximum(-p, 0.0)
    e_next = e * decay + battery.charge_efficiency * ch * dt_h - dis / battery.discharge_efficiency * dt_h
    # Round-off only: the power was clipped to the feasible range before the call.
    e_next = np.minimum(np.maximum(e_next, battery.soc_min * cap), battery.soc_max * cap)
    loss = (e - e_next) + (ch - dis) * dt_h
    return e_next / cap, loss
