"""Rule-based baseline: a thermostat with deadband per zone, a price- and PV-driven battery, and the
diesel generator only when the grid is out and the battery cannot carry the load."""

from __future__ import annotations

import numpy as np

from twin.dispatch import expected_hvac_kw, forecast_now, generator_rule_kw
from twin.forecast import Forecast
from twin.interface import Observation, Setpoints

from .base import Controller

__all__ = ["RuleBasedController", "dg_rule"]


def dg_rule(obs: Observation, fc: Forecast, params, net_kw: float, soc_on: float = 0.3) -> float:
    """The generator command of the rule [kW] for one building: :func:`twin.dispatch.generator_rule_kw`
    (written once there, because the learning tasks' action maps apply the same rule)."""
    return float(generator_rule_kw(obs.soc, obs.grid_available, net_kw, params, soc_on))


class RuleBasedController(Controller):
    """Thermostat, battery and generator rules.

    - Zones: cooling at full flow from ``setpoint + deadband/2`` until ``setpoint - deadband/2``, held
      in between (hysteresis). The setpoint is the scenario's during occupied slots and ``precool_h``
      before them, and ``unoccupied upper bound - 1 K`` otherwise.
    - Battery: charges with PV surplus and at the cheapest third of the next day's prices, discharges to
      cover the net load at the dearest third; within ``outage_lookahead_h`` of an announced outage it
      charges fully; islanded it
      carries the net load.
    - Generator: only while islanded, when the battery cannot carry the net load this slot, or the SOC is
      below ``dg_soc_on`` and the net load reaches the set's minimum load (:func:`dg_rule`).
    """

    name = "rule"

    def __init__(self, deadband_k: float = 1.0, precool_h: float = 1.0, cheap_quantile: float = 1 / 3,
                 dear_quantile: float = 2 / 3, dg_soc_on: float = 0.3, outage_lookahead_h: float = 3.0):
        super().__init__()
        if not deadband_k > 0:
            raise ValueError(f"rule: deadband_k must be > 0, got {deadband_k}")
        self.deadband_k = deadband_k
        self.precool_h = precool_h
        self.outage_lookahead_h = outage_lookahead_h
        self.cheap_quantile = cheap_quantile
        self.dear_quantile = dear_quantile
        self.dg_soc_on = dg_soc_on

    def reset(self, scenario, seed=None) -> None:
        super().reset(scenario, seed)
        self.cooling = np.zeros(scenario.n_zones, bool)

    def act(self, observation: Observation, forecast: Forecast) -> Setpoints:
        p = self.params
        sc = self.scenario
        t = np.asarray(observation.zone_temperature_c, float)
        soon = forecast.occupied[: p.slots_in(self.precool_h) + 1].any()
        sp = sc.comfort.setpoint_c if soon else sc.comfort.unoccupied_c[1] - 1.0
        half = 0.5 * self.deadband_k
        self.cooling = np.where(t >= sp + half, True, np.where(t <= sp - half, False, self.cooling))
        flow = np.where(self.cooling, p.hvac.flow_hi, p.hvac.flow_lo)

        bt = p.battery
        # the HVAC power these airflows draw at the zones' temperatures and humidity now (the HVAC model)
        hvac = expected_hvac_kw(t, flow, observation.outdoor_temperature_c, p, *forecast_now(forecast),
                                observation.zone_humidity_kg_kg)
        net = forecast.non_hvac_kw[0] + float(hvac) - forecast.pv_kw[0]
        prices = forecast.price_rs_per_kwh[: p.slots_per_day]
        cheap = np.quantile(prices, self.cheap_quantile)
        dear = np.quantile(prices, self.dear_quantile)
        price = forecast.price_rs_per_kwh[0]
        dg = 0.0
        if not observation.grid_available:
            dg = dg_rule(observation, forecast, p, net, self.dg_soc_on)
            battery = dg - net
        elif not forecast.grid_available[: p.slots_in(self.outage_lookahead_h)].all():
            battery = bt.max_charge_kw
        elif net < 0:
            battery = min(-net, bt.max_charge_kw)
        elif price <= cheap and price < dear:
            battery = bt.max_charge_kw
        elif price >= dear and price > cheap:
            battery = -min(net, bt.max_discharge_kw)
        else:
            battery = 0.0
        self.diagnostics = {"setpoint_c": sp, "zones_cooling": int(self.cooling.sum())}
        return Setpoints(flow, float(battery), dg)
