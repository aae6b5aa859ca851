"""Diesel generator: first-order lag towards its setpoint, minimum stable load, linear fuel curve.

The paper's eq. (3), P(k+1) = -P(k)/tau + u(k)/tau, is not a discretisation of a first-order lag (it
is unstable for tau < 1/2 and has the wrong sign). The lag tau dP/dt = u - P is integrated exactly for a
setpoint held over the step: P(t+dt) = u + (P(t) - u) e^(-dt/tau), and the mean power over the step is
u + (P(t) - u) tau/dt (1 - e^(-dt/tau)). A setpoint of 0 stops the set at once (no fuel, no power).
"""

from __future__ import annotations

import math

import numpy as np

from .params import DieselParams

__all__ = ["setpoint_kw", "lag_step", "fuel_l"]


def setpoint_kw(command_kw, diesel: DieselParams) -> np.ndarray:
    """Feasible setpoint for a command: 0 (off) or within [min_kw, rated_kw].

    Commands below half the minimum stable load switch the set off; others below the minimum are raised
    to it. [kW]
    """
    u = np.clip(np.asarray(command_kw, float), 0.0, diesel.rated_kw)
    return np.where(u < 0.5 * diesel.min_kw, 0.0, np.maximum(u, diesel.min_kw) * (u > 0))


def lag_step(power_kw, setpoint, diesel: DieselParams, dt_s: float):
    """Advance the lag by ``dt_s``. Returns (power at the end [kW], mean power over the step [kW])."""
    a = math.exp(-dt_s / diesel.lag_s)
    p0 = np.asarray(power_kw, float)
    u = np.asarray(setpoint, float)
    on = u > 0
    end = np.where(on, u + (p0 - u) * a, 0.0)
    mean = np.where(on, u + (p0 - u) * diesel.lag_s / dt_s * (1.0 - a), 0.0)
    return end, mean


def fuel_l(mean_power_kw, running, diesel: DieselParams, dt_s: float) -> np.ndarray:
    """Fuel over the step by the linear fuel curve: (intercept * rated * running + slope * P) dt. [L]"""
    per_h = (diesel.fuel_intercept_l_per_h_per_kw * diesel.rated_kw * np.asarray(running, float)
             + diesel.fuel_slope_l_per_kwh * np.asarray(mean_power_kw, float))
    return per_h * dt_s / 3600.0
