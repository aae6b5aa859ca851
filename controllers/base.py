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

__all__ = ["Controller", "CONTROLLERS", "make_controller", "register"]


class Controller(abc.ABC):
    """Base class of every supervisor."""

    name = "controller"
    horizon = 48  # forecast slots the controller asks for

    def __init__(self) -> None:
        self.diagnostics: dict = {}
        self.scenario: Scenario | None = None

    def reset(self, scenario: Scenario, seed: int | None = None) -> None:
        """Prepare for a run on ``scenario``; called before the first ``act``."""
        self.scenario = scenario
        self.params = scenario.params
        self.seed = seed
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


CONTROLLERS: dict[str, type] = {}


def register(cls):
    CONTROLLERS[cls.name] = cls
    return cls


#: which module defines each shipped controller, so that building one imports only its family
#: (the learning family pulls in torch, the MPC family CasADi)
CONTROLLER_MODULES = {"rule": "controllers.rule", "mpc": "controllers.mpc", "empc": "controllers.mpc",
                      "empc-priced": "controllers.mpc", "oracle": "controllers.mpc", "ddpg": "controllers.drl",
                      "td3": "controllers.drl", "combo": "controllers.drl", "combo-priced": "controllers.drl"}


def make_controller(name: str, **options) -> Controller:
    """Build a controller by name with its options (``cotwin simulate --controller NAME``)."""
    if name not in CONTROLLERS:
        mods = [CONTROLLER_MODULES[name]] if name in CONTROLLER_MODULES else sorted(set(CONTROLLER_MODULES.values()))
        for mod in mods:
            _import(mod)
    if name not in CONTROLLERS:
        known = sorted(set(CONTROLLERS) | set(CONTROLLER_MODULES))
        raise ValueError(f"unknown controller {name!r}; known: {', '.join(known)}")
    return CONTROLLERS[name](**options)


def _import(mod: str) -> None:
    import importlib

    try:
        importlib.import_module(mod)
    except ModuleNotFoundError as e:
        if e.name != mod:
            raise
