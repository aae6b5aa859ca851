"""An identification experiment: the rule controller, with a pseudo-random binary airflow in the hours
nobody is in (``--controller excite``).

While the building is unoccupied, each zone's airflow switches between closed and its upper bound at
random (a PRBS-like sequence, each level held 1-3 slots, independently per zone and seeded), so that the
data separate a zone's capacitance from its conductances and the fan's power from the chiller's; the
zone stays inside the unoccupied comfort band (a margin of ``margin_k`` from either edge forces the
airflow closed or open). Occupied slots, the battery and the generator are the rule controller's.
Record a run with it, then ``cotwin calibrate`` the recording (docs/calibration.md).
"""

from __future__ import annotations

import numpy as np

from twin.forecast import Forecast
from twin.interface import Observation, Setpoints

from .rule import RuleBasedController

__all__ = ["ExcitationController"]


class ExcitationController(RuleBasedController):
    name = "excite"

    def __init__(self, margin_k: float = 0.5, max_hold_slots: int = 3, levels: tuple[float, ...] = (0.0, 0.5, 1.0),
                 **rule_options):
        super().__init__(**rule_options)
        if not 0 <= margin_k < 3:
            raise ValueError(f"excite: margin_k must be in [0, 3) K, got {margin_k!r}")
        if not (isinstance(max_hold_slots, int) and max_hold_slots >= 1):
            raise ValueError(f"excite: max_hold_slots must be an integer >= 1, got {max_hold_slots!r}")
        self.margin_k = float(margin_k)
        self.max_hold_slots = max_hold_slots
        self.levels = tuple(float(v) for v in levels)
        """Airflow levels as shares of each zone's upper bound (three: the fan's power is quadratic). [-]"""

    def reset(self, scenario, seed=None) -> None:
        super().reset(scenario, seed)
        n = scenario.n_zones
        self.rng = np.random.default_rng([0xE1C, 0 if seed is None else int(seed)])
        self.level = np.zeros(n)
        self.hold = np.zeros(n, int)

    def act(self, observation: Observation, forecast: Forecast) -> Setpoints:
        sp = super().act(observation, forecast)
        self.diagnostics["exciting"] = False
        if observation.occupied:
            return sp
        hv = self.params.hvac
        n = self.scenario.n_zones
        renew = self.hold <= 0
        self.level = np.where(renew, self.rng.choice(self.levels, n), self.level)
        self.hold = np.where(renew, self.rng.integers(1, self.max_hold_slots + 1, n), self.hold) - 1
        flow = hv.flow_lo + self.level * (hv.flow_hi - hv.flow_lo)
        t = np.asarray(observation.zone_temperature_c, float)
        flow = np.where(t > observation.comfort_upper_c - self.margin_k, hv.flow_hi, flow)
        flow = np.where(t < observation.comfort_lower_c + self.margin_k, hv.flow_lo, flow)
        self.diagnostics["exciting"] = True
        return Setpoints(flow, sp.battery_kw, sp.dg_kw)
