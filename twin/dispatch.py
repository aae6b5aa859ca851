"""Documented dispatch rules that a supervisor may delegate to: the generator rule of the rule-based
controller, which the learning tasks' action maps (``twin/tasks.py``) also apply, so that the rule is
written once (``controllers/rule.py`` and the environment both call :func:`generator_rule_kw`), and the
outage reserve: a floor under the battery's SOC that rises ahead of an announced outage so that the battery
holds the energy the outage is forecast to need (:func:`outage_reserve_soc`, :func:`reserve_power_kw`).
Both read announced outages only (the forecast), never the outage as it will happen. The net load the
generator rule is given comes from one estimate of the HVAC's power, :func:`expected_hvac_kw`, for the rule
controller and the action maps alike.
"""

from __future__ import annotations

import numpy as np

from .battery import _power_for_delta_kw, deliverable_kwh, energy_bounds_kwh, feasible_power_kw, stored_energy_kwh
from .hvac import hvac_power_kw, outdoor_air_share
from .moisture import coil_latent_kw, default_zone_humidity_kg_kg

__all__ = ["generator_rule_kw", "GENERATOR_SOC_ON", "outage_reserve_soc", "reserve_power_kw", "expected_hvac_kw",
           "forecast_now", "usable_kwh", "deliverable_kw", "curtailed_flows"]


def expected_hvac_kw(temperature_c, flow_kg_s, outdoor_c, params, ventilation_kg_s=None, outdoor_humidity_kg_kg=None,
                     zone_humidity_kg_kg=None) -> np.ndarray:
    """The HVAC's electrical power [kW] that airflows will draw, as a supervisor estimates it from what it
    sees: the plant's HVAC model (:func:`twin.hvac.hvac_power_kw`) at the zones' temperatures now, with the
    forecast's ventilation need and, for a plant with a moisture model and a humidity forecast, the coil's
    latent load at the zones' humidity (measured, else the model's default at their temperatures).
    The net load the generator rule is given by the rule controller and by the learners' action maps.

    Parameters
    ----------
    temperature_c, flow_kg_s : arrays (..., n)
        Zone temperatures now [C] and supply airflows [kg/s].
    outdoor_c : array (...)
        Outdoor temperature now. [C]
    params : PlantParams
    ventilation_kg_s, outdoor_humidity_kg_kg : arrays (...), optional
        The forecast's first values (None: none forecast). [kg/s], [kg/kg]
    zone_humidity_kg_kg : array (..., n), optional
        Measured zone humidity ratios. [kg/kg]
    """
    t = np.asarray(temperature_c, float)
    flow = np.asarray(flow_kg_s, float)
    vent = 0.0 if ventilation_kg_s is None else np.asarray(ventilation_kg_s, float)
    latent = 0.0
    if params.moisture is not None and outdoor_humidity_kg_kg is not None:
        w = default_zone_humidity_kg_kg(t, params.moisture) if zone_humidity_kg_kg is None else \
            np.asarray(zone_humidity_kg_kg, float)
        share = outdoor_air_share(flow.sum(axis=-1), vent, params.hvac)
        latent = coil_latent_kw(w, flow, outdoor_humidity_kg_kg, share, params.hvac, params.moisture)
    fan, chiller = hvac_power_kw(t, flow, outdoor_c, params.hvac, vent, latent)
    return fan + chiller


def forecast_now(fc) -> tuple:
    """(ventilation need [kg/s], outdoor humidity [kg/kg]) of a forecast's first slot, for
    :func:`expected_hvac_kw`; None where the forecast has none."""
    return (None if fc.ventilation_kg_s is None else float(fc.ventilation_kg_s[0]),
            None if fc.outdoor_humidity_kg_kg is None else float(fc.outdoor_humidity_kg_kg[0]))


def usable_kwh(soc, params) -> np.ndarray:
    """Energy the battery can deliver at the bus from SOC ``soc`` down to its floor [kWh] (after a slot's
    self-discharge, at the discharge efficiency), vectorised."""
    bt = params.battery
    e_free = stored_energy_kwh(np.asarray(soc, float) * bt.capacity_kwh, 0.0, 0.0, bt, float(params.slot_s))
    return deliverable_kwh(e_free - energy_bounds_kwh(bt)[0], bt)


def deliverable_kw(soc, params) -> np.ndarray:
    """The largest discharge the battery can hold over the next slot from SOC ``soc`` [kW] (>= 0): its power
    limit, or what its energy above the floor allows."""
    lo, _ = feasible_power_kw(np.asarray(soc, float), params.battery, float(params.slot_s))
    return np.maximum(-lo, 0.0)


def curtailed_flows(flow_kg_s, flow_lo_kg_s, cap_kw, hvac_kw_of, iterations: int = 20) -> np.ndarray:
    """Airflows scaled towards their minimum, ``lo + s (flow - lo)`` with the largest ``s`` in [0, 1] whose
    HVAC power ``hvac_kw_of(flows)`` is at most ``cap_kw``, per building (bisection; ``s`` = 1 where the
    flows are within the cap, 0 where even the minimum is not). The HVAC's power rises with every airflow,
    so ``s`` is found to 2^-iterations.

    Parameters
    ----------
    flow_kg_s : array (B, n)
        Airflows asked for. [kg/s]
    flow_lo_kg_s : array (n,) or (B, n)
        The zones' minimum airflows. [kg/s]
    cap_kw : array (B,)
        The HVAC power allowed. [kW]
    hvac_kw_of : callable
        (B, n) airflows -> (B,) the HVAC's power [kW] (:func:`expected_hvac_kw` at the zones' state).
    """
    flow = np.asarray(flow_kg_s, float)
    lo = np.broadcast_to(np.asarray(flow_lo_kg_s, float), flow.shape)
    cap = np.asarray(cap_kw, float)
    over = hvac_kw_of(flow) > cap
    if not over.any():
        return flow
    a, b = np.zeros(len(flow)), np.ones(len(flow))
    for _ in range(iterations):
        m = 0.5 * (a + b)
        ok = hvac_kw_of(lo + m[:, None] * (flow - lo)) <= cap
        a, b = np.where(ok, m, a), np.where(ok, b, m)
    return np.where(over[:, None], lo + a[:, None] * (flow - lo), flow)


#: SOC below which the rule spares the battery and runs the set for the whole net load [-]
GENERATOR_SOC_ON = 0.3


def generator_rule_kw(soc, grid_available, net_kw, params, soc_on: float = GENERATOR_SOC_ON,
                      need_kwh=None) -> np.ndarray:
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
    need_kwh : array (B,), optional
        Energy the rest of the announced outage is forecast to ask of the battery, this slot included
        (:func:`outage_reserve_soc`'s ``need_kwh`` while islanded). Given, the battery is spared below
        ``soc_on`` only when what it can deliver falls short of it: a battery that can carry the outage to
        its end is not spared by burning fuel at the set's minimum load. [kWh]
    """
    soc = np.asarray(soc, float)
    net = np.asarray(net_kw, float)
    grid = np.asarray(grid_available, bool)
    ds = params.diesel
    battery_can_kw = deliverable_kw(soc, params)  # what the battery can deliver over the slot
    short = net - np.where(soc >= soc_on, battery_can_kw, 0.0)
    spare = (soc < soc_on) & (net >= ds.min_kw)
    if need_kwh is not None:
        spare &= usable_kwh(soc, params) < np.asarray(need_kwh, float)
    cmd = np.where(net > battery_can_kw, np.clip(short, ds.min_kw, ds.rated_kw),
                   np.where(spare, np.clip(net, ds.min_kw, ds.rated_kw), 0.0))
    return np.where(grid, 0.0, cmd)


def outage_reserve_soc(slots_to_outage, need_kwh, params, ramp_kw) -> np.ndarray:
    """The SOC the battery should hold ``slots_to_outage`` slots before an announced outage starts [-],
    vectorised over buildings.

    ``need_kwh`` is what the outage is forecast to ask of the battery at the bus; the battery must hold it
    above its floor when the grid goes out: ``soc_res = soc_min + need / (eta_dis capacity)``, at most
    ``soc_max``. Earlier, the floor is what charging at ``ramp_kw`` from it would still bring to ``soc_res``
    in time, ``soc_res - slots_to_outage * slot_h * eta_ch * ramp_kw / capacity``, and never below
    ``soc_min``: it rises from the battery's own floor at ``ramp_kw`` towards the outage. No outage
    announced (``slots_to_outage`` inf) or nothing needed: ``soc_min``. Once the outage has begun the
    reserve is there to be spent: the caller applies no floor while islanded.

    Parameters
    ----------
    slots_to_outage : array (B,)
        Slots from the moment the floor is for to the start of the next announced outage (inf: none). [slots]
    need_kwh : array (B,)
        Energy the outage is forecast to need from the battery at the bus. [kWh]
    params : PlantParams
    ramp_kw : float
        Charging power the floor's rise assumes. [kW]
    """
    bt = params.battery
    n = np.asarray(slots_to_outage, float)
    need = np.maximum(np.asarray(need_kwh, float), 0.0)
    soc_res = np.minimum(bt.soc_min + need / (bt.discharge_efficiency * bt.capacity_kwh), bt.soc_max)
    finite = np.isfinite(n)
    rise = np.where(finite, np.maximum(n, 0.0), 0.0) * params.slot_h * bt.charge_efficiency * ramp_kw / bt.capacity_kwh
    return np.where(finite, np.maximum(soc_res - rise, bt.soc_min), bt.soc_min)


def reserve_power_kw(soc, floor_soc, params) -> np.ndarray:
    """The lowest bus power [kW] (+ charging) that ends the slot at SOC ``floor_soc`` or above: negative (a
    discharge the floor allows) when the SOC is above the floor, positive (the charge it asks for, at most
    the charge limit) when below. A battery command ``max(command, reserve_power_kw(...))`` keeps the floor.

    Parameters
    ----------
    soc : array (B,)
        SOC now. [-]
    floor_soc : array (B,)
        SOC the slot must end at or above. [-]
    params : PlantParams
    """
    bt = params.battery
    dt_s = float(params.slot_s)
    e_free = stored_energy_kwh(np.asarray(soc, float) * bt.capacity_kwh, 0.0, 0.0, bt, dt_s)
    p = _power_for_delta_kw(np.asarray(floor_soc, float) * bt.capacity_kwh - e_free, bt, dt_s / 3600.0)
    return np.minimum(p, bt.max_charge_kw)
