"""The learning problem: what an agent sees, what its action does and what it is rewarded for.

A *task* defines the observation (a table of features with units and scales), the action map (actions in
[-1, 1] to setpoints) and the reward of the Gymnasium environment (``twin/env.py``), vectorised over a
batch of buildings. The environment, the trainers (through the environment) and the deployed agents
(``controllers/drl.py``, ``controllers/policy.py`` under ``simulate`` and ``compare``) all call the
functions below, so that the state an agent is trained on is, by construction, the state it acts on.

Every feature is split into an *exogenous* part, a function of the observation's exogenous fields
(time, price, outdoor temperature, band, grid) and of the forecast only (:meth:`Task.exogenous`; the
environment computes it once per date and slot), and the assembly with the plant's state
(:meth:`Task.observe`: zone temperatures, SOC, last slot's HVAC power, Combo's weight).

Tasks
-----
``pure`` (the paper's scenario 3, the HVAC model unknown): the agent sets the battery power and every
zone's airflow. Layouts: ``zone`` (the paper's; default) - one policy shared by all zones, each zone a row
of the observation ``(n, d)`` and of the action ``(n, 2)`` = [battery share, the zone's airflow], the
battery power the mean of the shares; ``central`` - one policy for the building, observation ``(d,)``,
action ``(1 + n,)`` = [battery, airflows].

``combo`` (scenario 2, the HVAC model known): the agent sets the battery power and the HVAC eMPC's comfort
weight w_c (w_E = 1 - w_c); the eMPC computes the airflows with those weights every slot. The eMPC is a
controller (``controllers.mpc.HvacEmpc``), so the caller hands it in (``empc_factory``): ``twin`` imports
no controller.

Action map. Airflow: ``(a + 1) / 2`` of [min, max] with a dead band ``flow_deadband`` at each end (a tanh
actor can switch a zone fully off). Battery: charging ``a x max_charge_kw``; discharging
(``battery_mode="net_load"``, default) covers the share ``|a|`` of the net load estimated from the last
slot's HVAC power and the forecast load and PV (never discharging into the grid at the selling price);
``"power"`` (the paper's) is ``a x max_discharge_kw``. The generator is not an action: it follows the
rule-based controller's documented rule (:func:`twin.dispatch.generator_rule_kw`): off while the grid is
up, so the neutral action (zeros) never starts it.

Rewards (per slot, times ``reward_scale``): ``env`` (default) ``-(total_cost_rs + W discomfort_kh)``
with the plant's own discomfort (the integral of the band violation, ``SlotResult.discomfort_kh``) and
its total cost (energy plus unserved energy at the scenario's value of lost load); zone layout: the
building's cost shared equally by the zones plus each zone's own discomfort. ``paper``: the paper's
rewards literally (see :class:`TaskConfig`). With ``soc_shaping`` the potential-based term
``gamma Phi(s') - Phi(s)`` is added, Phi = the stored energy at the discharge efficiency times the
coming 24 h's mean price (Ng, Harada and Russell, 1999: it leaves the optimal policy unchanged).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields

import numpy as np

from .battery import deliverable_kwh
from .diesel import marginal_fuel_cost_rs_per_kwh
from .dispatch import (
    curtailed_flows,
    deliverable_kw,
    expected_hvac_kw,
    forecast_now,
    generator_rule_kw,
    outage_reserve_soc,
    reserve_power_kw,
    usable_kwh,
)
from .forecast import Forecast
from .interface import Observation
from .kpi import band_violation_k
from .params import slots_in
from .plant import SlotResult
from .scenario import Scenario

__all__ = ["TaskConfig", "Feature", "Context", "Task", "PureTask", "ComboTask", "make_task", "FORECAST_HOURS",
           "STATE_VERSION", "feature_table_markdown"]

#: forecast every task asks for (the price outlook needs a day) [h]
FORECAST_HOURS = 24.0
#: version of the observation, action and reward definitions; a checkpoint records it, another is refused
STATE_VERSION = 5
PRICE_HOURS = 24  # hourly prices in the price outlook
INF = float("inf")


@dataclass
class TaskConfig:
    """What the agent sees, does and is rewarded for: the environment's task options (saved beside every
    checkpoint). The defaults are the shipped agents' task."""

    task: str = "pure"
    """``pure`` (scenario 3: battery and airflows) or ``combo`` (scenario 2: battery and the eMPC's w_c)."""
    layout: str = "zone"
    """pure task only: ``zone`` (the paper's policy shared by the zones) or ``central`` (one for the building)."""
    features: str = "rich"
    """``paper`` (the paper's state exactly) or ``rich`` (plus price outlook, occupancy and forecasts)."""
    normalize: bool = True
    """Observations scaled to order one, ``(x - ref) / scale`` (the agents' view), or in physical units."""
    reward: str = "env"
    """``paper`` (the paper's reward literally) or ``env`` (the plant's total cost + weighted discomfort)."""
    comfort_weight_rs_per_kh: float = 40.0
    """W: price of one kelvin-hour of band violation in the ``env`` reward. [Rs/(K h)]"""
    paper_lambda_per_k: float = 0.15
    """lambda: weight of the band violation T_delta in the paper's pure-DRL reward. [1/K]"""
    reward_scale: float = 0.05
    """Factor on every reward (keeps a critic's Q of order 10). [-]"""
    soc_shaping: bool = True
    """Add the potential-based shaping gamma Phi(s') - Phi(s) (``env`` reward only). [-]"""
    shaping_gamma: float = 0.99
    """gamma of the shaping term: the agent's discount per slot (the trainers set it to theirs). [-]"""
    battery_mode: str = "net_load"
    """``power`` (the paper's: the action times the battery's power limit) or ``net_load`` (a discharge
    action covers that share of the net load, estimated from the last slot's measured HVAC power and the
    forecast load and PV, so the battery never discharges into the grid at the low selling price). [-]"""
    shared_battery_noise: bool = True
    """zone layout: trainers draw one exploration noise on the battery share per building (else per zone,
    which averages to sigma / sqrt(n) on the battery). [-]"""
    flow_deadband: float = 0.05
    """pure: share of the airflow action's range at each end that maps to exactly off / exactly full. [-]"""
    w_c_mode: str = "absolute"
    """combo: ``absolute`` (the action sets w_c in [w_min, w_max]) or ``increment`` (the paper's: it moves
    w_c by up to ``w_c_step`` a slot, rounded to one decimal, out-of-range attempts penalised)."""
    w_c_step: float = 0.1
    """combo, increment mode: largest change of w_c per slot. [-]"""
    w_c_min: float = 0.1
    """combo: lower end of w_c's range. [-]"""
    w_c_max: float = 0.9
    """combo: upper end of w_c's range. [-]"""
    w_c_initial: float = 0.5
    """combo: w_c at the start of an episode (the paper's manual setting). [-]"""
    kappa_up: float = 0.5
    """combo: penalty factor for w_c above w_max (paper). [-]"""
    kappa_low: float = 0.5
    """combo: penalty factor for w_c below w_min (paper). [-]"""
    soc_gamma: float = 0.05
    """combo paper reward: SOC safety factor gamma. [-]"""
    epsilon: float = 0.35
    """combo: battery penalty factor eps (paper reward; ``env`` reward: Rs per kWh clipped at the SOC
    limits). [-]"""
    sigma: float = 0.3
    """combo paper reward: selling price ratio, u_t = sigma v_t. [-]"""
    empc_horizon: int | None = None
    """combo: the eMPC's horizon (None: the eMPC's own default of 6 h). [slots]"""
    empc_energy: str = "kwh"
    """combo: the eMPC's energy term, ``kwh`` (the paper's) or ``priced`` (each slot's energy weighted by its
    forecast price relative to the horizon's mean). [-]"""
    outage_reserve: bool = False
    """Outage-aware battery map and generator rule: ahead of an announced outage the battery's SOC is kept
    above a floor that rises (at ``outage_reserve_ramp_kw``) to what the outage is forecast to need
    (:func:`twin.dispatch.outage_reserve_soc`: forecast load and PV over the outage, the HVAC at the last
    slot's power, times ``outage_reserve_margin``); islanded, the set spares the battery only when it
    cannot carry the rest of the announced outage; Combo's priced eMPC prices an announced outage's kWh
    at least at the generator's marginal fuel cost (:func:`islanded_priced`). Off: none of these (the
    agents shipped for scenarios without outages). [-]"""
    outage_reserve_ramp_kw: float = 7.5
    """Charging power the reserve floor's rise ahead of an outage assumes. [kW]"""
    outage_reserve_margin: float = 1.0
    """Factor on the outage's forecast energy need the reserve holds. [-]"""
    outage_features: bool = False
    """One more observation column, last: the announced outage's hours still to come (from its start; the rest
    of it while islanded; 0 if none is in the forecast), at most 24. Without it a learner sees when the next
    outage starts and whether the grid is up, not how long the outage lasts. Off: the observation of the
    agents shipped before it. [-]"""
    outage_hvac_cap: str = "none"
    """Islanded, the HVAC is held to what the battery can carry: the airflows (the agent's, or Combo's eMPC's)
    are scaled towards their minimum so that the HVAC's expected power is at most what the battery can
    deliver this slot beside the net non-HVAC load (``power``), and also the constant HVAC power the
    battery's usable energy carries to the announced outage's end beside the forecast non-HVAC load and PV
    (``energy``; :meth:`Task.islanded_hvac_cap_kw`). A deferrable load is curtailed before the generator is
    started; the set still runs for what the battery cannot carry at the minimum airflows. ``none``: the
    action maps of the agents shipped before it. [-]"""
    empc_island_budget: bool = False
    """combo: the eMPC plans the HVAC within the island's energy budget: the HVAC energy over the announced
    outage's slots in its horizon beyond what the battery can carry (its usable energy when the outage starts,
    less the outage's forecast non-HVAC need: :meth:`ComboTask.island_budget_kwh`) is weighed at the
    generator's marginal fuel cost (``controllers.mpc.HvacEmpc``'s ``island_budget``). With it, a priced eMPC
    is not also told an islanded kWh costs the fuel (:func:`islanded_priced`). [-]"""

    def __post_init__(self) -> None:
        for name, allowed in (("task", ("pure", "combo")), ("layout", ("central", "zone")),
                              ("features", ("paper", "rich")), ("reward", ("paper", "env")),
                              ("w_c_mode", ("absolute", "increment")), ("battery_mode", ("power", "net_load")),
                              ("empc_energy", ("kwh", "priced")), ("outage_hvac_cap", ("none", "power", "energy"))):
            if getattr(self, name) not in allowed:
                raise ValueError(f"task.{name} must be one of {allowed}, got {getattr(self, name)!r}")
        if not 0.0 <= self.flow_deadband < 0.5:
            raise ValueError(f"task.flow_deadband must be in [0, 0.5), got {self.flow_deadband}")
        if not 0.0 <= self.w_c_min < self.w_c_max <= 1.0:
            raise ValueError(f"task.w_c_min < w_c_max within [0, 1] required, got {self.w_c_min}, {self.w_c_max}")
        for name in ("comfort_weight_rs_per_kh", "reward_scale"):
            if not getattr(self, name) > 0:
                raise ValueError(f"task.{name} must be > 0, got {getattr(self, name)}")
        if not 0.0 < self.shaping_gamma <= 1.0:
            raise ValueError(f"task.shaping_gamma must be in (0, 1], got {self.shaping_gamma}")
        for name in ("outage_reserve_ramp_kw", "outage_reserve_margin"):
            if not getattr(self, name) > 0:
                raise ValueError(f"task.{name} must be > 0, got {getattr(self, name)}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_options(cls, options: dict) -> TaskConfig:
        """A config from keyword options; an unknown option is an error that names it."""
        known = {f.name for f in fields(cls)}
        bad = sorted(set(options) - known)
        if bad:
            raise ValueError(f"unknown task option(s) {bad}; known: {sorted(known)}")
        return cls(**options)


@dataclass(frozen=True)
class Feature:
    """One column of the observation: physical value x, normalised (x - ref) / scale."""

    name: str
    unit: str
    ref: float
    scale: float
    low: float
    high: float
    """Physical bounds of x (the observation space's, normalised like x)."""


def _soc():
    return Feature("battery SOC", "-", 0.5, 0.5, 0.0, 1.0)


def _price(name="buying price of this slot"):
    return Feature(name, "Rs/kWh", 0.0, 5.0, 0.0, INF)


def _zone_t(name):
    return Feature(name, "C", 25.0, 5.0, -50.0, 100.0)


def _out_t(name):
    return Feature(name, "C", 30.0, 5.0, -50.0, 100.0)


def _kw(name, scale=10.0, low=0.0):
    return Feature(name, "kW", 0.0, scale, low, INF)


def _share(name):
    return Feature(name, "-", 0.0, 1.0, 0.0, 1.0)


def _hours(name):
    return Feature(name, "h", 0.0, 24.0, 0.0, 24.0)


def _outlook(with_now: bool) -> list[Feature]:
    out = [_price()] if with_now else []
    out += [_share(f"share of the next {h} h cheaper than now") for h in (6, 12, 24)]
    out += [_price("mean price of the next 24 h"), _price("highest price of the next 12 h"),
            _price("lowest price of the next 12 h"), _price("mean price of the next 3 h")]
    out += [_price(f"forecast price in hour {h + 1} from now") for h in range(PRICE_HOURS)]
    return out


def _weather(with_now: bool) -> list[Feature]:
    out = [_out_t("outdoor temperature now")] if with_now else []
    out += [_out_t(f"forecast outdoor temperature in {h} h") for h in (1, 3, 6)]
    return out + [_kw("forecast PV of this slot"), _kw("forecast mean PV of the next 2 h"),
                  _kw("forecast non-HVAC load of this slot")]


def _time() -> list[Feature]:
    return [Feature("sin of the time of day", "-", 0.0, 1.0, -1.0, 1.0),
            Feature("cos of the time of day", "-", 0.0, 1.0, -1.0, 1.0),
            _share("occupied now (1) or not (0)"), _hours("time until occupied (24 if not within a day)"),
            _hours("occupied time left (0 if not occupied)"), _share("grid available now (1) or islanded (0)"),
            _hours("time until the next announced outage (24 if none within a day)")]


# ---------------------------------------------------------------------------------------------
# exogenous values: functions of the forecast (and the observation's exogenous fields) only


def _first(mask: np.ndarray, default: float) -> float:
    idx = np.nonzero(mask)[0]
    return float(idx[0]) if idx.size else default


def _slots(fc: Forecast, hours: float) -> int:
    return slots_in(hours, fc.slot_s)


def _hourly(p: np.ndarray, slot_s: int) -> np.ndarray:
    """The next 24 h of a per-slot series, hour by hour (means of the slots within each hour)."""
    day = slots_in(24.0, slot_s)
    p = np.resize(p[:day], day)
    if 3600 % slot_s == 0:
        return p.reshape(PRICE_HOURS, -1).mean(axis=1)
    centres = (np.arange(day) + 0.5) * slot_s / 3600.0
    return np.interp(np.arange(PRICE_HOURS) + 0.5, centres, p)


def price_outlook(fc: Forecast) -> np.ndarray:
    """[price now, share of the next 6, 12 and 24 h cheaper than now, 24-h mean, max and min of the next
    12 h, mean of the next 3 h, then the next 24 h hour by hour (24)] [Rs/kWh; shares -]."""
    p = np.asarray(fc.price_rs_per_kwh, float)
    p0 = p[0]

    def rank(k):
        return float(np.mean(p[1:k + 1] < p0)) if p.size > 1 else 0.5

    day, half = _slots(fc, 24), _slots(fc, 12)
    return np.concatenate([[p0, rank(_slots(fc, 6)), rank(half), rank(day - 1), p[:day].mean(), p[:half].max(),
                            p[:half].min(), p[:_slots(fc, 3)].mean()], _hourly(p, fc.slot_s)])


def time_values(obs: Observation, fc: Forecast) -> np.ndarray:
    """[sin, cos of the time of day, occupied now, time to occupancy [h], occupied time left [h], grid
    available now, time to the next announced outage [h]], times capped at 24 h."""
    hour = obs.time_of_day_h
    occ = np.asarray(fc.occupied, bool)
    grid = np.asarray(fc.grid_available, bool)
    day = float(_slots(fc, 24))
    slot_h = fc.slot_s / 3600.0
    to_occ = _first(occ, day)
    left = _first(~occ, float(occ.size)) if occ[0] else 0.0
    return np.array([np.sin(2 * np.pi * hour / 24), np.cos(2 * np.pi * hour / 24), float(obs.occupied),
                     to_occ * slot_h, min(left, day) * slot_h, float(obs.grid_available),
                     _first(~grid, day) * slot_h])


def weather_values(obs: Observation, fc: Forecast) -> np.ndarray:
    """[outdoor now, in 1 h, 3 h, 6 h [C]; PV now, mean PV of the next 2 h, non-HVAC load now [kW]]."""
    o = np.asarray(fc.outdoor_c, float)
    at = [o[min(_slots(fc, h), o.size - 1)] for h in (1, 3, 6)]
    return np.array([obs.outdoor_temperature_c] + at
                    + [fc.pv_kw[0], np.mean(fc.pv_kw[:_slots(fc, 2)]), fc.non_hvac_kw[0]])


#: HVAC powers at which :func:`outage_outlook` tabulates an outage's energy need [kW]
OUTAGE_HVAC_KW = (0.0, 2.0, 4.0, 6.0, 8.0, 10.0, 15.0, 20.0, 30.0)


def next_outage(fc: Forecast) -> tuple[int, int] | None:
    """(first slot, slot after the last) of the next announced outage in the forecast (from now, if islanded
    now; its end is the forecast's if the grid is not forecast back within it), or None."""
    grid = np.asarray(fc.grid_available, bool)
    out = np.nonzero(~grid)[0]
    if not out.size:
        return None
    start = int(out[0])
    up = np.nonzero(grid[start:])[0]
    return start, start + (int(up[0]) if up.size else grid.size - start)


def outage_outlook(fc: Forecast) -> np.ndarray:
    """[slots until the next announced outage (0: islanded now, inf: none in the forecast), then the energy
    it is forecast to need at the bus with the HVAC at each power of :data:`OUTAGE_HVAC_KW` [kWh]]: the sum
    over its slots (from now, if islanded now) of ``max(0, non-HVAC load + HVAC - PV) slot_h``, forecasts
    only. The need is convex in the HVAC power, so interpolating the table over-estimates it, never less."""
    window = next_outage(fc)
    if window is None:
        return np.concatenate([[INF], np.zeros(len(OUTAGE_HVAC_KW))])
    start, end = window
    base = np.asarray(fc.non_hvac_kw[start:end], float) - np.asarray(fc.pv_kw[start:end], float)
    slot_h = fc.slot_s / 3600.0
    need = [float(np.maximum(base + h, 0.0).sum() * slot_h) for h in OUTAGE_HVAC_KW]
    return np.concatenate([[float(start)], need])


def outage_hours_left(fc: Forecast) -> float:
    """Hours of the next announced outage still to come [h]: its length from its start, or while islanded the
    rest of it; until the grid is forecast back or the forecast ends, at most 24; 0 if none is announced."""
    window = next_outage(fc)
    if window is None:
        return 0.0
    return min((window[1] - window[0]) * fc.slot_s / 3600.0, FORECAST_HOURS)


def _outage_length_feature() -> Feature:
    return _hours("hours of the announced outage still to come (from its start; the rest of it if islanded; 0 "
                  "if none)")


def outage_need_kwh(outlook: np.ndarray, hvac_kw) -> np.ndarray:
    """The announced outage's forecast need at the bus [kWh] with the HVAC at ``hvac_kw`` [kW], from
    :func:`outage_outlook` rows ``(..., 1 + len(OUTAGE_HVAC_KW))``: interpolated in its table."""
    rows = np.atleast_2d(np.asarray(outlook, float))
    h = np.broadcast_to(np.asarray(hvac_kw, float), rows.shape[:1])
    return np.array([np.interp(x, OUTAGE_HVAC_KW, row[1:]) for x, row in zip(h, rows, strict=True)])


def islanded_priced(fc: Forecast, params) -> Forecast:
    """The forecast with each announced outage slot's buying price raised to at least the generator's
    marginal fuel cost per kWh (what the integrated MPC prices an islanded kWh at), so that an eMPC with a
    priced energy term saves its cooling for the hours the grid is up (the ``outage_reserve`` task)."""
    out = ~np.asarray(fc.grid_available, bool)
    if not out.any():
        return fc
    price = np.asarray(fc.price_rs_per_kwh, float)
    price = np.where(out, np.maximum(price, marginal_fuel_cost_rs_per_kwh(params.diesel)), price)
    return dataclasses.replace(fc, price_rs_per_kwh=price)


def next_band(fc: Forecast) -> tuple[float, float]:
    """Comfort band at the end of this slot (the next slot's band, which the zones must meet). [C]"""
    k = 1 if fc.horizon > 1 else 0
    return float(fc.comfort_lower_c[k]), float(fc.comfort_upper_c[k])


# layout of the exogenous vector: scalars, then the zones' gains, outlook, weather, time, the generator rule's two
# HVAC inputs (ventilation need, outdoor humidity; not observed), the announced outage's hours still to come
# (observed with outage_features) and the outage outlook (these two read from the end)
_S = ("price", "outdoor", "band_lo", "band_hi", "next_lo", "next_hi", "non_hvac", "pv", "grid", "hour")
_IX = {k: i for i, k in enumerate(_S)}
_N_OUTLOOK, _N_WEATHER, _N_TIME = 8 + PRICE_HOURS, 7, 7


@dataclass
class Context:
    """What the action map, the observation and the reward need of a batch of B buildings at a slot."""

    temperature_c: np.ndarray          # (B, n) zone temperatures now [C]
    soc: np.ndarray                    # (B,) [-]
    hvac_kw: np.ndarray                # (B,) HVAC power of the last slot (0 at the start of a run) [kW]
    exo: np.ndarray                    # (B, E) exogenous values (Task.exogenous)
    views: Callable | None = None      # b -> (Observation, Forecast): the eMPC of Combo needs them
    humidity_kg_kg: np.ndarray | None = None  # (B, n) zone humidity ratios now (None: not measured) [kg/kg]


class Task:
    """Base of the two tasks, vectorised over a batch of buildings (see the module docstring)."""

    cfg: TaskConfig
    agents: int = 1
    act_dim: int
    #: action dimensions that are one decision of the building however many agents share it
    building_dims: tuple[int, ...] = ()

    def __init__(self, scenario: Scenario, cfg: TaskConfig):
        self.scenario = scenario
        self.params = scenario.params
        self.cfg = cfg
        self.n = scenario.n_zones
        self.features = self._features() + ([_outage_length_feature()] if cfg.outage_features else [])
        self.obs_dim = len(self.features)
        self.ref = np.array([f.ref for f in self.features])
        self.scale = np.array([f.scale for f in self.features])
        p = self.params
        self.horizon = max(p.slots_in(FORECAST_HOURS), cfg.empc_horizon or p.slots_in(6.0))
        """Forecast slots the task needs (a day; more if Combo's eMPC looks further)."""
        self.flow_hi = np.asarray(p.hvac.flow_hi, float)
        self.flow_lo = np.asarray(p.hvac.flow_lo, float)

    # ---- shapes ----
    @property
    def obs_shape(self) -> tuple[int, ...]:
        """Shape of one building's observation: (agents, d) when several agents share a policy, else (d,)."""
        return (self.agents, self.obs_dim) if self.agents > 1 else (self.obs_dim,)

    @property
    def act_shape(self) -> tuple[int, ...]:
        return (self.agents, self.act_dim) if self.agents > 1 else (self.act_dim,)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(low, high) of one row of the observation, physical or normalised like the observation."""
        lo = np.array([f.low for f in self.features])
        hi = np.array([f.high for f in self.features])
        if self.cfg.normalize:
            lo, hi = (lo - self.ref) / self.scale, (hi - self.ref) / self.scale
        return lo, hi

    # ---- episodes ----
    def reset(self, batch: int, seed: int | None = None) -> None:
        """Start a run of ``batch`` buildings (per-building task state, e.g. Combo's w_c and eMPCs)."""
        self.batch = batch

    def reset_one(self, b: int, seed: int | None = None) -> None:
        """Building ``b`` starts a new episode."""

    # ---- observation ----
    def exogenous(self, obs: Observation, fc: Forecast) -> np.ndarray:
        """(E,) the exogenous values at ``obs``'s slot: they depend on the observation's time, price, outdoor
        temperature, band and grid, and on the forecast, never on the plant's state."""
        lo, hi = next_band(fc)
        s = np.array([obs.price_rs_per_kwh, obs.outdoor_temperature_c, obs.comfort_lower_c, obs.comfort_upper_c,
                      lo, hi, fc.non_hvac_kw[0], fc.pv_kw[0], float(obs.grid_available), obs.time_of_day_h])
        vent, w_out = forecast_now(fc)  # what the generator rule's HVAC estimate needs (expected_hvac_kw)
        hvac = [0.0 if vent is None else vent, -1.0 if w_out is None else w_out]  # -1: no humidity forecast
        return np.concatenate([s, np.asarray(fc.gains_kw[0], float), price_outlook(fc), weather_values(obs, fc),
                               time_values(obs, fc), hvac, [outage_hours_left(fc)], outage_outlook(fc)])

    def _exo_parts(self, exo: np.ndarray):
        """(scalars by name, gains (B, n), outlook (B, 32), weather (B, 7), time (B, 7))."""
        ns, n = len(_S), self.n
        a = ns + n
        b = a + _N_OUTLOOK
        c = b + _N_WEATHER
        return exo[:, :ns], exo[:, ns:a], exo[:, a:b], exo[:, b:c], exo[:, c:c + _N_TIME]

    def _hvac_exo(self, exo: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """(ventilation need (B,) [kg/s], outdoor humidity (B,) [kg/kg] or None where not forecast)."""
        e = len(_S) + self.n + _N_OUTLOOK + _N_WEATHER + _N_TIME
        w_out = exo[:, e + 1]
        return exo[:, e], (None if (w_out < 0).any() else w_out)

    def _outage_hours_left(self, exo: np.ndarray) -> np.ndarray:
        """(B,) the announced outage's hours still to come (:func:`outage_hours_left`), just before the outlook."""
        return exo[:, -(2 + len(OUTAGE_HVAC_KW))]

    def _outage_base_kwh(self, exo: np.ndarray) -> np.ndarray:
        """(B,) the announced outage's forecast need at the bus with the HVAC off (the outlook's first need). [kWh]"""
        return exo[:, -len(OUTAGE_HVAC_KW)]

    def _outage(self, ctx: Context) -> tuple[np.ndarray, np.ndarray]:
        """(slots until the next announced outage (B,), its forecast energy need at the bus (B,) [kWh]) with
        the HVAC at the last slot's power, times ``outage_reserve_margin``."""
        tab = ctx.exo[:, -(1 + len(OUTAGE_HVAC_KW)):]
        return tab[:, 0], outage_need_kwh(tab, ctx.hvac_kw) * self.cfg.outage_reserve_margin

    def islanded_hvac_cap_kw(self, ctx: Context) -> tuple[np.ndarray, np.ndarray]:
        """(the HVAC power the battery can carry to the announced outage's end (B,), the HVAC power the
        battery can deliver this slot (B,)) [kW], for islanded buildings (``outage_hvac_cap``).

        The first is the constant HVAC power whose forecast need over the rest of the outage
        (:func:`outage_outlook`'s table, interpolated backwards) equals the battery's usable energy: 0 if the
        non-HVAC load alone needs more, the table's last power if even that fits. The second is the
        battery's deliverable power less this slot's non-HVAC load net of PV, at least 0."""
        return self._steady_hvac_kw(ctx), self._deliverable_hvac_kw(ctx)

    def _steady_hvac_kw(self, ctx: Context) -> np.ndarray:
        tab = ctx.exo[:, -(1 + len(OUTAGE_HVAC_KW)):]
        energy = usable_kwh(ctx.soc, self.params)
        return np.array([np.interp(e, row, OUTAGE_HVAC_KW) for e, row in zip(energy, tab[:, 1:], strict=True)])

    def _deliverable_hvac_kw(self, ctx: Context) -> np.ndarray:
        s = ctx.exo
        return np.maximum(deliverable_kw(ctx.soc, self.params) - (s[:, _IX["non_hvac"]] - s[:, _IX["pv"]]), 0.0)

    def _hvac_kw_of(self, ctx: Context) -> Callable:
        """airflows (B, n) -> the HVAC's expected power (B,) [kW] at the zones' state now
        (:func:`twin.dispatch.expected_hvac_kw`, the generator rule's estimate)."""
        s = ctx.exo
        vent, w_out = self._hvac_exo(s)
        return lambda flow: expected_hvac_kw(ctx.temperature_c, flow, s[:, _IX["outdoor"]], self.params, vent, w_out,
                                             ctx.humidity_kg_kg)

    def _islanded_flows(self, flow: np.ndarray, ctx: Context) -> np.ndarray:
        """The airflows, held to the battery's HVAC budget while islanded (``outage_hvac_cap``)."""
        islanded = ctx.exo[:, _IX["grid"]] <= 0.5
        if self.cfg.outage_hvac_cap == "none" or not islanded.any():
            return flow
        cap = self._deliverable_hvac_kw(ctx)
        if self.cfg.outage_hvac_cap == "energy":  # the steady cap's table look-up only where it is asked for
            cap = np.minimum(cap, self._steady_hvac_kw(ctx))
        cap = np.where(islanded, cap, np.inf)
        return curtailed_flows(flow, self.flow_lo, cap, self._hvac_kw_of(ctx))

    def observe(self, ctx: Context) -> np.ndarray:
        """(B, *obs_shape) float32 observations, normalised if ``cfg.normalize``."""
        x = self._physical(ctx)  # a new array: normalised in place
        if self.cfg.outage_features:  # the last column, every agent's
            left = self._outage_hours_left(ctx.exo)
            x = np.concatenate([x, np.broadcast_to(left[:, None, None], x.shape[:2] + (1,))], axis=2)
        if self.cfg.normalize:
            x -= self.ref
            x /= self.scale
        x = x.astype(np.float32)
        return x if self.agents > 1 else x[:, 0, :]

    def _physical(self, ctx: Context) -> np.ndarray:
        """(B, agents, d) observations in physical units."""
        raise NotImplementedError

    def _features(self) -> list[Feature]:
        raise NotImplementedError

    # ---- action ----
    def actions(self, action) -> np.ndarray:
        """(B, agents, act_dim) actions in [-1, 1] (NaN taken as 0), from any batch of the action shape."""
        a = np.clip(np.asarray(action, float), -1.0, 1.0)  # a new array; +-inf to +-1
        a[np.isnan(a)] = 0.0
        return a.reshape(-1, self.agents, self.act_dim)

    def setpoints(self, action, ctx: Context) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(airflows (B, n) [kg/s], battery power (B,) [kW, + charging], generator command (B,) [kW])."""
        raise NotImplementedError

    def _battery_kw(self, a: np.ndarray, ctx: Context) -> np.ndarray:
        """Battery power [kW] (+ charging) of battery actions ``a`` (B,) in [-1, 1] (see ``battery_mode``)."""
        bt = self.params.battery
        s = ctx.exo
        discharge = np.full(a.shape, bt.max_discharge_kw)
        if self.cfg.battery_mode == "net_load":
            net = np.maximum(0.0, ctx.hvac_kw + s[:, _IX["non_hvac"]] - s[:, _IX["pv"]])
            discharge = np.where(s[:, _IX["grid"]] > 0.5, np.minimum(net, bt.max_discharge_kw), discharge)
        p = np.where(a >= 0, a * bt.max_charge_kw, a * discharge)
        if self.cfg.outage_reserve:  # keep the SOC above the floor that rises ahead of an announced outage
            n, need = self._outage(ctx)
            ahead = (s[:, _IX["grid"]] > 0.5) & (n >= 1)  # the slot ends n - 1 slots before the outage
            floor = outage_reserve_soc(np.where(ahead, n - 1.0, np.inf), need, self.params,
                                       self.cfg.outage_reserve_ramp_kw)
            ahead &= floor > bt.soc_min  # the floor acts once it has risen above the battery's own
            p = np.where(ahead, np.maximum(p, reserve_power_kw(ctx.soc, floor, self.params)), p)
        return p

    def _generator_kw(self, flow: np.ndarray, ctx: Context) -> np.ndarray:
        """The generator by the documented rule, on the net load these airflows make at the zones'
        temperatures now (off while the grid is up)."""
        s = ctx.exo
        grid = s[:, _IX["grid"]] > 0.5
        if grid.all():
            return np.zeros(len(grid))
        net = s[:, _IX["non_hvac"]] + self._hvac_kw_of(ctx)(flow) - s[:, _IX["pv"]]
        need = self._outage(ctx)[1] if self.cfg.outage_reserve else None
        if need is not None and (self.cfg.empc_island_budget or self.cfg.outage_hvac_cap == "energy"):
            # the HVAC is planned (or held) within what the battery carries to the outage's end: the battery is
            # spared only if the non-HVAC need alone is more than it holds
            base = self._outage_base_kwh(ctx.exo) * self.cfg.outage_reserve_margin
            need = np.minimum(need, np.maximum(usable_kwh(ctx.soc, self.params), base))
        return generator_rule_kw(ctx.soc, grid, net, self.params, need_kwh=need)

    # ---- reward ----
    def potential(self, soc: np.ndarray, exo: np.ndarray) -> np.ndarray:
        """Phi(s): the stored energy at the discharge efficiency times the mean price of the next 24 h. [Rs]"""
        bt = self.params.battery
        mean24 = self._exo_parts(exo)[2][:, 4]
        return deliverable_kwh(np.asarray(soc, float) * bt.capacity_kwh, bt) * mean24

    def objective_rs(self, res: SlotResult) -> np.ndarray:
        """(B,) what the ``env`` reward prices, unscaled: total cost + W discomfort. [Rs]"""
        return res.total_cost_rs + self.cfg.comfort_weight_rs_per_kh * res.discomfort_kh.sum(axis=1)

    def rewards(self, res: SlotResult, start: Context, nxt: Context) -> np.ndarray:
        """(B, agents) rewards of the slot just stepped, times ``reward_scale``, with the shaping term."""
        r = self._rewards(res)
        if self.cfg.soc_shaping and self.cfg.reward == "env":
            f = self.cfg.shaping_gamma * self.potential(nxt.soc, nxt.exo) - self.potential(start.soc, start.exo)
            r = r + (f / self.agents)[:, None]
        return r * self.cfg.reward_scale

    def _rewards(self, res: SlotResult) -> np.ndarray:
        raise NotImplementedError


class PureTask(Task):
    """Scenario 3: battery power and every zone's airflow (see the module docstring)."""

    def __init__(self, scenario: Scenario, cfg: TaskConfig):
        n = scenario.n_zones
        if cfg.layout == "central":
            self.agents, self.act_dim = 1, 1 + n
        else:
            self.agents, self.act_dim = n, 2
            if cfg.shared_battery_noise:
                self.building_dims = (0,)
        super().__init__(scenario, cfg)
        self.rot = np.array([np.roll(np.arange(n), -i) for i in range(n)])  # row i: zone i first
        self.flow_share = self.flow_hi / self.flow_hi.max()

    def _features(self) -> list[Feature]:
        n, c = self.n, self.cfg
        rich = c.features == "rich"
        if c.layout == "central":
            if not rich:
                return ([_soc(), _price()] + [_zone_t(f"zone {i} temperature") for i in range(n)]
                        + [Feature("mean band violation of the zones", "K", 0.0, 2.0, 0.0, INF),
                           _out_t("outdoor temperature now")])
            return ([_soc()] + [_zone_t(f"zone {i} temperature") for i in range(n)]
                    + [Feature(f"zone {i} temperature minus the next slot's upper band edge", "K", 0.0, 3.0, -INF,
                               INF) for i in range(n)]
                    + [_kw(f"zone {i} forecast heat gains", 5.0) for i in range(n)]
                    + _outlook(True) + _weather(True) + _time())
        base = ([_soc(), _price()] + [_zone_t("own zone temperature" if k == 0 else f"temperature of zone +{k}")
                                      for k in range(n)]
                + [Feature("own zone's band violation", "K", 0.0, 2.0, 0.0, INF), _out_t("outdoor temperature now")])
        if not rich:
            return base
        own = [Feature("own zone temperature minus the next slot's upper band edge", "K", 0.0, 3.0, -INF, INF),
               _kw("own zone's forecast heat gains", 5.0),
               _share("own zone's maximum airflow / the largest zone's")]
        return base + own + _outlook(False) + _weather(False) + _time()

    def _physical(self, ctx):
        t = np.asarray(ctx.temperature_c, float)
        nb, n = t.shape
        sc, gains, outlook, weather, tm = self._exo_parts(ctx.exo)
        col = {k: sc[:, i] for k, i in _IX.items()}
        soc = np.asarray(ctx.soc, float)
        viol = band_violation_k(t, col["band_lo"][:, None], col["band_hi"][:, None])
        rich = self.cfg.features == "rich"
        if self.cfg.layout == "central":
            if not rich:
                x = np.concatenate([soc[:, None], col["price"][:, None], t, viol.mean(axis=1, keepdims=True),
                                    col["outdoor"][:, None]], axis=1)
            else:
                x = np.concatenate([soc[:, None], t, t - col["next_hi"][:, None], gains, outlook, weather, tm], axis=1)
            return x[:, None, :]

        def per_zone(v):  # (B,) -> (B, n, 1)
            return np.broadcast_to(v[:, None, None], (nb, n, 1))

        parts = [per_zone(soc), per_zone(col["price"]), t[:, self.rot], viol[:, :, None], per_zone(col["outdoor"])]
        if rich:
            parts += [(t - col["next_hi"][:, None])[:, :, None], gains[:, :, None],
                      np.broadcast_to(self.flow_share[None, :, None], (nb, n, 1))]
            shared = np.concatenate([outlook[:, 1:], weather[:, 1:], tm], axis=1)
            parts.append(np.broadcast_to(shared[:, None, :], (nb, n, shared.shape[1])))
        return np.concatenate(parts, axis=2)

    def setpoints(self, action, ctx):
        a = self.actions(action)
        if self.cfg.layout == "central":
            bat, fa = a[:, 0, 0], a[:, 0, 1:]
        else:
            bat, fa = a[:, :, 0].mean(axis=1), a[:, :, 1]
        d = self.cfg.flow_deadband
        frac = np.clip((0.5 * (fa + 1.0) - d) / (1.0 - 2.0 * d), 0.0, 1.0)
        flow = self._islanded_flows(self.flow_lo + frac * (self.flow_hi - self.flow_lo), ctx)
        return flow, self._battery_kw(bat, ctx), self._generator_kw(flow, ctx)

    def _rewards(self, res):
        c = self.cfg
        disc = res.discomfort_kh  # (B, n): the plant's integral of the band violation
        if c.reward == "paper":
            t_delta = disc / self.params.slot_h  # mean band violation over the slot, per zone [K]
            cost = res.cost_rs[:, None]
            if c.layout == "central":
                return -cost - c.paper_lambda_per_k * t_delta.mean(axis=1, keepdims=True)
            flow = np.asarray(res.flow_kg_s, float)
            tot = flow.sum(axis=1, keepdims=True)
            share = np.where(tot > 0, flow / np.where(tot > 0, tot, 1.0), 1.0 / self.n)
            return -cost * share - c.paper_lambda_per_k * t_delta
        w = c.comfort_weight_rs_per_kh
        if c.layout == "central":
            return -(res.total_cost_rs + w * disc.sum(axis=1))[:, None]
        return -(res.total_cost_rs[:, None] / self.n + w * disc)


class ComboTask(Task):
    """Scenario 2: battery power and the eMPC's comfort weight (see the module docstring)."""

    def __init__(self, scenario: Scenario, cfg: TaskConfig, empc_factory=None):
        self.agents, self.act_dim = 1, 2
        super().__init__(scenario, cfg)
        if empc_factory is None:
            raise ValueError("task 'combo' needs empc_factory: a callable (TaskConfig -> eMPC) that builds the "
                             "HVAC eMPC (controllers.drl.combo_empc); twin imports no controller")
        self._factory = empc_factory
        self.empcs: list = []
        self.w_c = np.zeros(0)
        self.w_raw = np.zeros(0)

    def _features(self) -> list[Feature]:
        base = [_soc(), _kw("net load estimate (last HVAC + forecast load - PV)", 10.0, -INF), _price(),
                _zone_t("mean zone temperature"), _out_t("outdoor temperature now"),
                Feature("eMPC comfort weight w_c", "-", 0.5, 0.5, 0.0, 1.0), _hours("time of day")]
        if self.cfg.features == "paper":
            return base
        return (base + _outlook(False) + _time()
                + [Feature("hottest zone minus the next slot's upper band edge", "K", 0.0, 3.0, -INF, INF)]
                + _weather(False)[:5])

    def _make_empc(self):
        return self._factory(self.cfg)

    def reset(self, batch: int, seed: int | None = None) -> None:
        super().reset(batch, seed)
        while len(self.empcs) < batch:
            e = self._make_empc()
            if self.cfg.empc_island_budget and not hasattr(e, "set_island_budget"):
                raise ValueError(f"task.empc_island_budget needs an eMPC that takes an island budget "
                                 f"(set_island_budget: controllers.mpc.HvacEmpc(island_budget=True)), got "
                                 f"{type(e).__name__}")
            self.empcs.append(e)
        for e in self.empcs[:batch]:
            e.reset(self.scenario, seed)
        self.w_c = np.full(batch, self.cfg.w_c_initial)
        self.w_raw = self.w_c.copy()

    def reset_one(self, b: int, seed: int | None = None) -> None:
        self.empcs[b].reset(self.scenario, seed)
        self.w_c[b] = self.w_raw[b] = self.cfg.w_c_initial

    def _physical(self, ctx):
        t = np.asarray(ctx.temperature_c, float)
        sc, gains, outlook, weather, tm = self._exo_parts(ctx.exo)
        col = {k: sc[:, i] for k, i in _IX.items()}
        p_net = ctx.hvac_kw + col["non_hvac"] - col["pv"]
        x = np.stack([np.asarray(ctx.soc, float), p_net, col["price"], t.mean(axis=1), col["outdoor"],
                      self.w_c[:len(t)], col["hour"]], axis=1)
        if self.cfg.features == "rich":
            x = np.concatenate([x, outlook[:, 1:], tm, (t.max(axis=1) - col["next_hi"])[:, None], weather[:, 1:6]],
                               axis=1)
        return x[:, None, :]

    def setpoints(self, action, ctx):
        c = self.cfg
        a = self.actions(action)[:, 0, :]
        nb = a.shape[0]
        flow = np.empty((nb, self.n))
        budget = self.island_budget_kwh(ctx) if c.empc_island_budget else None
        for b in range(nb):
            if c.w_c_mode == "absolute":
                raw = c.w_c_min + 0.5 * (a[b, 1] + 1.0) * (c.w_c_max - c.w_c_min)
                w = raw
            else:
                raw = self.w_c[b] + c.w_c_step * a[b, 1]
                w = float(np.clip(np.round(raw, 1), c.w_c_min, c.w_c_max))
            self.w_raw[b], self.w_c[b] = raw, w
            empc = self.empcs[b]
            empc.set_weights(1.0 - w, w)
            obs, fc = ctx.views(b)
            if c.empc_island_budget:
                empc.set_island_budget(float(budget[b]))
            elif c.outage_reserve and c.empc_energy == "priced":
                fc = islanded_priced(fc, self.params)
            if hasattr(empc, "airflows"):  # the eMPC's airflows only: the agent runs the battery
                flow[b] = np.asarray(empc.airflows(obs, fc), float)
            else:
                flow[b] = np.asarray(empc.act(obs, fc).flow_kg_s, float)
        flow = self._islanded_flows(flow, ctx)
        return flow, self._battery_kw(a[:, 0], ctx), self._generator_kw(flow, ctx)

    def island_budget_kwh(self, ctx: Context) -> np.ndarray:
        """(B,) the HVAC energy the battery can carry through the next announced outage [kWh]: its usable
        energy when the outage starts (the SOC now if islanded, else at least what the outage reserve holds
        for it, with ``outage_reserve``) less the outage's forecast need with the HVAC off; 0 if none."""
        n, need = self._outage(ctx)
        soc = np.asarray(ctx.soc, float)
        if self.cfg.outage_reserve:
            ahead = np.isfinite(n) & (n >= 1)
            target = outage_reserve_soc(np.zeros_like(n), need, self.params, self.cfg.outage_reserve_ramp_kw)
            soc = np.where(ahead, np.maximum(soc, target), soc)
        base = self._outage_base_kwh(ctx.exo)
        return np.where(np.isfinite(n), np.maximum(usable_kwh(soc, self.params) - base, 0.0), 0.0)

    def _rewards(self, res):
        c = self.cfg
        nb = len(res.cost_rs)
        raw = self.w_raw[:nb]
        r_w = -(c.kappa_up * np.maximum(raw - c.w_c_max, 0.0) + c.kappa_low * np.maximum(c.w_c_min - raw, 0.0))
        slot_h = self.params.slot_h
        if c.reward == "paper":
            cap = self.params.battery.capacity_kwh
            u = c.sigma * res.price_rs_per_kwh
            soc = res.soc
            e_b = soc * cap
            r_b = np.where(soc <= c.soc_gamma + 1e-9, -(e_b * u + c.epsilon * cap),
                           np.where(soc >= 1.0 - c.soc_gamma - 1e-9, -(e_b * u + (1.0 - c.epsilon) * cap), 0.0))
            p_net_kwh = (res.hvac_kw + res.non_hvac_kw - res.pv_available_kw) * slot_h
            r = r_b - p_net_kwh * u + r_w
        else:
            clip_kwh = np.abs(res.battery_limit_clip_kw) * slot_h
            r = -(self.objective_rs(res) + c.epsilon * clip_kwh) + r_w
        return r[:, None]


def make_task(scenario: Scenario, cfg: TaskConfig, empc_factory=None) -> Task:
    if cfg.task == "combo":
        return ComboTask(scenario, cfg, empc_factory)
    return PureTask(scenario, cfg)


def feature_table_markdown(task: Task) -> str:
    """The observation's columns as a Markdown table (index, feature, unit, ref, scale, bounds)."""

    def num(v):
        return "inf" if v == INF else "-inf" if v == -INF else f"{v:g}"

    rows = ["| index | feature | unit | ref | scale | low | high |", "|---|---|---|---|---|---|---|"]
    for i, f in enumerate(task.features):
        rows.append(f"| {i} | {f.name} | {f.unit} | {num(f.ref)} | {num(f.scale)} | {num(f.low)} | {num(f.high)} |")
    return "\n".join(rows) + "\n"
