"""Documented dispatch rules that a supervisor may delegate to: the generator rule of the rule-based
controller, which the learning tasks' action maps (``twin/tasks.py``) also apply, so that the rule is
written once (``controllers/rule.py`` and the environment both call :func:`generator_rule_kw`).
"""

from __future__ import annotations

import numpy as np

from .battery import feasible_power_kw

__all__ = ["generator_rule_kw", "GENERATOR_SOC_ON"]

#: SOC below which the rule spares the battery and runs the set for the whole net load [-]
GENERATOR_SOC_ON = 0.3


def generator_rule_kw(soc, grid_available, net_kw, params, soc_on: float = GENERATOR_SOC_ON) -> np.ndarray:
    """The generator command of the rule [kW], vectorised over buildings.

    Off while the grid is up. Islanded, the battery carries the net load while it can; the set runs when
    the battery cannot carry it this slot (too much power, or not enough energy above its floor), then at
    the part the battery cannot take, and when the SOC is below ``soc_on`` and the net load is at least the
    set's minimum stable load, then at the whole net load (the battery is spared). A small load is never
    worth starting the set for while the battery can carry it: the set's no-load fuel alone costs more.
    Within [min_kw, rated_kw].

    Parameters
    ----------
    soc : array (B,)
        Battery state of charge now. [-]
    grid_available : array (B,) of bool
        The grid is up this slot. [-]
    net_kw : array (B,)
        Net load the building expects this slot (HVAC + other load - PV). [kW]
    params : PlantParams
    soc_on : float
        SOC below which the set carries the whole net load. [-]
    """
    soc = np.asarray(soc, float)
    net = np.asarray(net_kw, float)
    grid = np.asarray(grid_available, bool)
    ds = params.diesel
    lo, _ = feasible_power_kw(soc, params.battery, float(params.slot_s))
    battery_can_kw = np.maximum(-lo, 0.0)  # what the battery can deliver over the slot
    short = net - np.where(soc >= soc_on, battery_can_kw, 0.0)
    spare = (soc < soc_on) & (net >= ds.min_kw)
    cmd = np.where(net > battery_can_kw, np.clip(short, ds.min_kw, ds.rated_kw),
                   np.where(spare, np.clip(net, ds.min_kw, ds.rated_kw), 0.0))
    return np.where(grid, 0.0, cmd)
