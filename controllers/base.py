"""The one controller protocol: ``reset(scenario, seed)`` and ``act(observation, forecast) -> Setpoints``.

A controller sees only what a real one would: the observation (or the estimator's estimate) and the
twin's forecast, never the future truth. After each ``act`` its ``diagnostics`` dict holds what it wants
to report (solve time, solver status, iterations, predicted trajectories under keys ending ``_plan``).
"""

from __future__ import annotations

import abc

import numpy as np

from twin.forecast import Forecast
from twin.interface import Observation, Setpoints
from twin.scenario import Scenario

__all__ = ["Controller", "controller_model", "make_controller"]


class Controller(abc.ABC):
    """Base class of every supervisor."""

    name = "controller"
    horizon_h: float = 24.0
    """The forecast the controller asks for, unless a horizon in slots is given. [h]"""

    def __init__(self, horizon: int | None = None) -> None:
        if horizon is not None and not (isinstance(horizon, (int, np.integer)) and horizon >= 1):
            raise ValueError(f"{self.name}: horizon must be an integer >= 1 slot, got {horizon!r}")
        self.fixed_horizon = None if horizon is None else int(horizon)
        self.horizon: int | None = self.fixed_horizon
        """Forecast slots the controller asks for (known once ``reset`` has seen the slot length)."""
        self.diagnostics: dict = {}
        self.scenario: Scenario | None = None

    def forecast_slots(self, params) -> int:
        """Forecast slots this controller asks for at the plant's slot length: the horizon given in slots,
        else ``horizon_h`` in whole slots."""
        return self.fixed_horizon if self.fixed_horizon is not None else params.slots_in(self.horizon_h)

    def reset(self, scenario: Scenario, seed: int | None = None) -> None:
        """Prepare for a run on ``scenario``; called before the first ``act``."""
        self.scenario = scenario
        self.params = controller_model(scenario)
        """The plant model this controller is told (never the plant's truth unless they are the same)."""
        self.seed = seed
        self.horizon = self.forecast_slots(scenario.params)
        self.diagnostics = {}

    @abc.abstractmethod
    def act(self, observation: Observation, forecast: Forecast) -> Setpoints:
        """Setpoints for the current slot."""

    def safe_setpoints(self, observation: Observation) -> Setpoints:
        """A safe action when a controller cannot decide: cool the zones above the band's middle at full
        flow, hold the battery (discharge while islanded), generator on while islanded."""
        p = self.params
        mid = 0.5 * (observation.comfort_lower_c + observation.comfort_upper_c)
        flow = np.where(np.asarray(observation.zone_temperature_c) > mid, p.hvac.flow_hi, p.hvac.flow_lo)
        if observation.grid_available:
            return Setpoints(flow, 0.0, 0.0)
        return Setpoints(flow, -p.battery.max_discharge_kw, p.diesel.rated_kw)


def controller_model(scenario: Scenario):
    """The plant model a controller or estimator is given for ``scenario``: what the scenario's ``[model]``
    tells the controllers (multipliers on the plant's parameters, or a model file that ``cotwin calibrate``
    wrote, ``--model``), by default the plant's own parameters. The one place every controller, the MPC
    family and the Kalman filter take their model from. The oracle alone is given the truth
    (:attr:`Scenario.params`): it is the yardstick, not a controller a site could run."""
    return scenario.model_params if scenario.model_params is not None else scenario.params


def make_controller(name: str, **options) -> Controller:
    """Build a controller by name (see :mod:`controllers.registry`)."""
    from .registry import make_controller as make

    return make(name, **options)
