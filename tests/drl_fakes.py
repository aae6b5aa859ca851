"""A stand-in for the HVAC eMPC with its interface (reset, set_weights, act, diagnostics), for tests of the
Combo plumbing that must not depend on the solver: a thermostat whose setpoint moves with w_c."""

from __future__ import annotations

import numpy as np

from twin.interface import Setpoints


class FakeEmpc:
    name = "fake-empc"
    horizon = 12

    def __init__(self, cfg=None, horizon: int = 12, w_e: float = 0.5, w_c: float = 0.5):
        self.horizon = horizon
        self.w_e, self.w_c = w_e, w_c
        self.diagnostics: dict = {}

    def reset(self, scenario, seed=None) -> None:
        self.params = scenario.params

    def set_weights(self, w_e: float, w_c: float) -> None:
        self.w_e, self.w_c = float(w_e), float(w_c)

    def act(self, observation, forecast) -> Setpoints:
        hi = float(forecast.comfort_upper_c[min(1, forecast.horizon - 1)])
        target = hi - 2.0 * self.w_c
        t = np.asarray(observation.zone_temperature_c, float)
        frac = np.clip(t - target, 0.0, 1.0)
        flow = np.asarray(self.params.hvac.flow_hi) * frac
        self.diagnostics = {"solve_ms": 0.0, "status": "fake"}
        return Setpoints(flow, 0.0, 0.0)


def tanh_policy(obs):
    """An outside policy on the default env's spaces (obs (7, 58) -> action (7, 2)): any deterministic
    function of the observation."""
    return np.tanh(0.7 * np.asarray(obs)[:, :2])


def central_policy(obs):
    """An outside policy for the central layout, which it declares in ``env_options``."""
    return np.tanh(np.asarray(obs)[:8] - 0.5)


central_policy.env_options = {"layout": "central"}
