"""The learning problem as Gymnasium environments: one building (:class:`MicrogridEnv`) and a batch of
buildings stepped together by the vectorised plant (:class:`MicrogridVectorEnv`), over one
implementation (:class:`EnvCore`). The task - observation, action map, reward - is ``twin/tasks.py``'s,
chosen by keyword options; the defaults are the task cotwin's shipped agents learn, and cotwin's trainers
learn through the vector form. ``docs/learning.md`` documents the spaces, the reward and the episodes.

Ids: ``cotwin/Microgrid-v0`` (scenario ``kolkata-summer``) and ``cotwin/MicrogridPaper-v0`` (``paper``),
each with a vector entry point, so ``gym.make_vec`` works in every vectorisation mode.

Options (keywords of both classes, of ``gym.make`` and of ``gym.make_vec``)
---------------------------------------------------------------------------
``scenario``: a shipped scenario's name, a TOML path or a :class:`~twin.scenario.Scenario`.
``split``: ``train`` (default), ``validation`` or ``test``: the scenario's disjoint day sets; an episode
never leaves its split, and a date outside it is an error. ``episode_days``: consecutive days of the split
per episode (default 1); the plant's state carries across midnight within an episode, so an episode over
the test days reproduces ``cotwin simulate``. ``randomize_initial``: perturb the initial zone temperatures
and SOC (default: on the train split only). ``forecast_error``: override the scenario's forecast error.
``empc_factory``: the eMPC builder, for ``task="combo"``. ``buildings`` (domain randomisation): a split of the
building family (``"train"``, ``"validation"`` or ``"held-out"``: ``twin/family.py``'s disjoint member sets
around ``scenario``'s plant) or a list of scenarios (other buildings or seasons, same zones); each
environment draws its episode's building from it at every reset, and a batch steps each building with its
own parameters. The reset option ``building`` (an index into that list, or one per environment) pins the
next episode's buildings; ``info["building"]`` names them. Every other keyword is a task option
(:class:`~twin.tasks.TaskConfig`: ``task``, ``layout``, ``features``, ``normalize``, ``reward``,
``comfort_weight_rs_per_kh``, ``soc_shaping``, ``battery_mode``, ...); an unknown one is an error.

Episodes end by **truncation** only (``terminated`` is always False): the end of the last day is not a
terminal state, and bootstrapping goes on through it (the final observation, at 00:00 of the next day,
is returned by :class:`MicrogridEnv` and in ``infos["final_obs"]`` by the vector form, which resets all
its buildings in the same step: ``AutoresetMode.SAME_STEP``).
"""

from __future__ import annotations

import datetime as dt

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from .forecast import Forecaster
from .plant import Command, PlantState, SlotResult, step_buildings
from .scenario import Scenario, load_scenario
from .sim import observation_of
from .tasks import Context, TaskConfig, make_task
from .world import World

__all__ = ["MicrogridEnv", "MicrogridVectorEnv", "EnvCore", "split_days", "register_envs", "SPLITS"]

SPLITS = ("train", "validation", "test")
_DAY = dt.timedelta(days=1)
#: the episode figures reported at an episode's end (``info["episode"]``)
EPISODE_KEYS = ("r", "l", "cost_rs", "total_cost_rs", "tdis_kh", "unserved_kwh", "objective_rs")


def split_days(scenario: Scenario, split: str) -> list[dt.date]:
    """The days of a split of the scenario (train, validation or test)."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    days = list({"train": scenario.train_days, "validation": scenario.validation_days,
                 "test": scenario.test_days}[split])
    if not days:
        raise ValueError(f"scenario {scenario.name!r} has no {split} days (see [days] in its TOML)")
    return days


def _as_date(value) -> dt.date:
    if isinstance(value, dt.date):
        return value
    try:
        return dt.date.fromisoformat(str(value))
    except ValueError:
        raise ValueError(f"options['date'] must be a date or YYYY-MM-DD, got {value!r}") from None


class _Building:
    """One building an environment runs episodes on: its scenario, world, forecaster and task, the days of
    the split, and its table of exogenous values (computed once per (date, slot))."""

    def __init__(self, sc: Scenario, split: str, episode_days: int, forecast_error, cfg: TaskConfig,
                 empc_factory):
        self.scenario, self.params = sc, sc.params
        self.days = split_days(sc, split)
        if episode_days > len(self.days):
            raise ValueError(f"episode_days must be an integer in [1, {len(self.days)}] (the {split} days of "
                             f"{sc.name!r}), got {episode_days!r}")
        self.starts = self.days[:len(self.days) - episode_days + 1]
        self.task = make_task(sc, cfg, empc_factory)
        self.world = World(sc)
        self.world.prefetch(sorted(set(self.days) | {d + k * _DAY for d in self.days for k in (1, 2)}))
        self.forecaster = Forecaster(self.world, error=forecast_error)
        self.horizon = self.task.horizon
        self.spd = self.params.slots_per_day
        self._ids: dict[dt.date, int] = {}
        self._table = np.empty((0, self.spd, 0))
        self._blank = PlantState(np.zeros((1, sc.n_zones)), np.zeros(1), np.zeros(1))
        self.exo_rows(sorted(set(self.days) | {d + _DAY for d in self.days}), 0)  # every date once, now

    def exo_rows(self, dates: list[dt.date], slot: int) -> np.ndarray:
        missing = [d for d in dict.fromkeys(dates) if d not in self._ids]
        if missing:
            rows = []
            for d in missing:
                rows.append(np.stack([self.task.exogenous(
                    observation_of(self.world, self.params, d, k, self._blank, 0, None),
                    self.forecaster.forecast(d, k, self.horizon)) for k in range(self.spd)]))
                self._ids[d] = len(self._ids)
            new = np.stack(rows)
            self._table = new if self._table.size == 0 else np.concatenate([self._table, new])
        return self._table[[self._ids[d] for d in dates], slot]


def _buildings_of(sc: Scenario, buildings) -> list[Scenario]:
    """The scenarios of the ``buildings`` option: a family split's name (``train``, ``validation``,
    ``held-out``: :func:`twin.family.split_members` around ``sc``) or a sequence of scenarios / names."""
    from .family import FAMILY_SPLITS, split_members

    if isinstance(buildings, str):
        if buildings not in FAMILY_SPLITS:
            raise ValueError(f"buildings must be a family split {tuple(FAMILY_SPLITS)} or a list of scenarios, "
                             f"got {buildings!r}")
        return split_members(sc, buildings)
    out = [load_scenario(b) if isinstance(b, str) else b for b in buildings]
    if not out or not all(isinstance(b, Scenario) for b in out):
        raise ValueError(f"buildings must be a non-empty list of scenarios, got {buildings!r}")
    bad = [b.name for b in out if b.n_zones != sc.n_zones or b.params.slot_s != sc.params.slot_s]
    if bad:
        raise ValueError(f"buildings must have {sc.n_zones} zones and {sc.params.slot_s} s slots like "
                         f"{sc.name!r}, got {bad[0]!r}")
    return out


class EnvCore:
    """``num_envs`` buildings, each on its own episode of ``episode_days`` consecutive days of a split, all
    at the same slot, stepped together by the batched plant; the task turns the plant's state and the
    exogenous values into observations, actions into setpoints and slots into rewards.

    With ``buildings`` (domain randomisation), each environment draws, at each reset, the building of its
    episode from that list (uniformly, from the environment's generator); the batch then holds different
    buildings, each stepped with its own parameters, world and task (:func:`twin.plant.step_buildings`).
    Without it every environment is ``scenario``'s plant. ``scenario`` gives the spaces either way.

    The exogenous values of each (date, slot) are computed once, from the same observation and forecast a
    controller gets under ``simulate`` (:func:`twin.sim.observation_of`, :class:`twin.forecast.Forecaster`).
    """

    def __init__(self, scenario: str | Scenario, num_envs: int = 1, *, split: str = "train",
                 episode_days: int = 1, randomize_initial: bool | None = None, forecast_error: str | None = None,
                 empc_factory=None, buildings=None, **task_options):
        sc = load_scenario(scenario) if isinstance(scenario, str) else scenario
        if not (isinstance(num_envs, (int, np.integer)) and num_envs >= 1):
            raise ValueError(f"num_envs must be an integer >= 1, got {num_envs!r}")
        self.n = int(num_envs)
        self.split = split
        days = split_days(sc, split)
        if not (isinstance(episode_days, (int, np.integer)) and 1 <= episode_days <= len(days)):
            raise ValueError(f"episode_days must be an integer in [1, {len(days)}] (the {split} days of "
                             f"{sc.name!r}), got {episode_days!r}")
        self.episode_days = int(episode_days)
        self.randomize = (split == "train") if randomize_initial is None else bool(randomize_initial)
        self.cfg = TaskConfig.from_options(task_options)
        members = [sc] if buildings is None else _buildings_of(sc, buildings)
        if len(members) > 1 and self.cfg.task == "combo":
            raise ValueError("buildings: task 'combo' keeps an eMPC per environment and runs on one building; "
                             "domain randomisation is for the pure task")
        self.buildings = [_Building(m, split, self.episode_days, forecast_error, self.cfg, empc_factory)
                          for m in members]
        ref = self.buildings[0]
        self.scenario, self.params = ref.scenario, ref.params
        self.days, self.task, self.world, self.forecaster = ref.days, ref.task, ref.world, ref.forecaster
        self.horizon = ref.horizon
        self.spd = ref.spd
        for b in self.buildings:
            b.task.reset(self.n, None)
        self.member = np.zeros(self.n, int)
        self._set_groups()
        self.start = np.zeros(self.n, int)
        self.day, self.slot, self.done = 0, 0, True
        self.state: PlantState | None = None
        self.obs_dates: list[dt.date] = []
        self._dates, self._dates_day = [], -1

    def _set_groups(self) -> None:
        """(building index, its environments' rows) for the buildings drawn now."""
        self.groups = [(int(m), np.nonzero(self.member == m)[0]) for m in np.unique(self.member)]

    def building_names(self) -> list[str]:
        """Each environment's building (its scenario's name) now."""
        return [self.buildings[m].scenario.name for m in self.member.tolist()]

    # ---- exogenous values, once per (date, slot) ----
    def _exo_rows(self, dates: list[dt.date], slot: int) -> np.ndarray:
        if len(self.groups) == 1:
            return self.buildings[self.groups[0][0]].exo_rows(dates, slot)
        parts = [(rows, self.buildings[m].exo_rows([dates[i] for i in rows], slot)) for m, rows in self.groups]
        out = np.empty((len(dates), parts[0][1].shape[1]))
        for rows, x in parts:
            out[rows] = x
        return out

    def dates(self) -> list[dt.date]:
        """Each building's date now."""
        if self._dates_day != self.day:
            self._dates = [self.buildings[m].days[i + self.day] for m, i in zip(self.member.tolist(),
                                                                                  self.start.tolist(), strict=True)]
            self._dates_day = self.day
        return self._dates

    def _context(self, dates, slot, hvac_kw) -> Context:
        st, last = self.state, self.last

        def views(b):
            bd = self.buildings[self.member[b]]
            return (observation_of(bd.world, bd.params, dates[b], slot, st, b, last),
                    bd.forecaster.forecast(dates[b], slot, self.horizon))

        return Context(st.zone_temperature_c, st.soc, hvac_kw, self._exo_rows(dates, slot), views,
                       st.zone_humidity_kg_kg)

    # ---- episodes ----
    def valid_starts(self) -> list[dt.date]:
        return self.days[:len(self.days) - self.episode_days + 1]

    def reset(self, rng: np.random.Generator, dates=None, seed: int | None = None, buildings=None) -> None:
        """New episodes for all environments: from ``dates`` (one start date per environment) or random
        ones; on ``buildings`` (one index into the building list per environment) or, with several
        buildings, on buildings drawn from ``rng``."""
        nbd = len(self.buildings)
        if buildings is not None:
            m = np.asarray(buildings, int).reshape(-1)
            if m.shape != (self.n,) or m.min() < 0 or m.max() >= nbd:
                raise ValueError(f"options['building'] must be {self.n} indices in [0, {nbd}), got {buildings!r}")
            self.member = m.copy()
        elif nbd > 1:
            self.member = rng.integers(nbd, size=self.n)
        self._set_groups()
        if dates is None:
            if nbd == 1:
                self.start = rng.integers(len(self.buildings[0].starts), size=self.n)
            else:
                self.start = rng.integers(np.array([len(self.buildings[m].starts) for m in self.member.tolist()]))
        else:
            start = np.zeros(self.n, int)
            for b, (m, d) in enumerate(zip(self.member.tolist(), dates, strict=True)):
                starts = self.buildings[m].starts
                if d not in starts:
                    days = self.buildings[m].days
                    raise ValueError(
                        f"date {d.isoformat()} is not a start day of the {self.split} split of "
                        f"{self.buildings[m].scenario.name!r}: {len(days)} days {days[0]} to {days[-1]}, an "
                        f"episode of {self.episode_days} day(s) starts from {starts[0]} to {starts[-1]}")
                start[b] = starts.index(d)
            self.start = start
        self._dates_day = -1
        t0 = np.stack([np.asarray(self.buildings[m].scenario.initial.zone_temperature_c, float)
                       for m in self.member.tolist()])
        soc0 = np.array([self.buildings[m].scenario.initial.soc for m in self.member.tolist()], float)
        dg0 = np.array([self.buildings[m].scenario.initial.dg_power_kw for m in self.member.tolist()], float)
        if self.randomize:
            p = self.params
            t0 = t0 + rng.uniform(-1.5, 1.5, size=(self.n, 1)) + rng.normal(0, 0.3, size=(self.n, p.n_zones))
            bt = p.battery
            soc0 = rng.uniform(bt.soc_min + 0.1, bt.soc_max - 0.1, size=self.n)
        self.state = PlantState(t0, soc0, dg0)
        self.last = None
        self.day, self.slot, self.done = 0, 0, False
        for b in range(self.n):
            self.buildings[self.member[b]].task.reset_one(b, seed)
        self.obs_dates = self.dates()
        self.ctx = self._context(self.obs_dates, 0, np.zeros(self.n))
        self.totals = {k: np.zeros(self.n) for k in EPISODE_KEYS}

    def observe(self) -> np.ndarray:
        """(B, *obs_shape) observations now (after the last slot of an episode: at 00:00 of the next day)."""
        return self._by_group(lambda task, rows, sub: task.observe(sub[0]), self.ctx)

    def _by_group(self, fn, *ctxs):
        """``fn(task, rows, contexts of those rows)`` for each building's rows, assembled in the batch's order."""
        if len(self.groups) == 1:
            return fn(self.buildings[self.groups[0][0]].task, np.arange(self.n), ctxs)
        out = None
        for m, rows in self.groups:
            x = fn(self.buildings[m].task, rows, [_rows(c, rows) for c in ctxs])
            if out is None:
                out = np.empty((self.n,) + np.shape(x)[1:], np.asarray(x).dtype)
            out[rows] = x
        return out

    def step(self, actions):
        """Apply actions for the current slot; returns (agent rewards (B, agents), truncated, SlotResult)."""
        if self.done:
            raise RuntimeError("the episode is over: call reset() first")
        ctx, dates = self.ctx, self.dates()
        actions = np.asarray(actions, float)
        flow, bat, dg = (np.empty((self.n, self.scenario.n_zones)), np.empty(self.n), np.empty(self.n))
        parts = []
        for m, rows in self.groups:
            bd = self.buildings[m]
            sub = ctx if len(self.groups) == 1 else _rows(ctx, rows)
            flow[rows], bat[rows], dg[rows] = bd.task.setpoints(actions[rows], sub)
            parts.append((bd.params, rows, bd.world.slot_inputs([dates[i] for i in rows], self.slot)))
        self.state, res = step_buildings(parts, self.state, Command(flow, bat, dg))
        self.last = res
        self.slot += 1
        if self.slot == self.spd:
            self.slot = 0
            self.day += 1
        truncated = self.day == self.episode_days
        nxt_dates = [d + _DAY for d in dates] if truncated else self.dates() if self.slot == 0 else dates
        self.obs_dates = nxt_dates
        self.ctx = self._context(nxt_dates, self.slot, res.hvac_kw)
        if len(self.groups) == 1:
            rewards = self.buildings[self.groups[0][0]].task.rewards(res, ctx, self.ctx)
        else:
            rewards = self._by_group(lambda task, rows, c: task.rewards(_result_rows(res, rows), c[0], c[1]),
                                     ctx, self.ctx)
        t = self.totals
        t["r"] += rewards.sum(axis=1)
        t["l"] += 1
        t["cost_rs"] += res.cost_rs
        t["total_cost_rs"] += res.total_cost_rs
        t["tdis_kh"] += res.discomfort_kh.sum(axis=1)
        t["unserved_kwh"] += res.unserved_kw * self.params.slot_h
        t["objective_rs"] += self.task.objective_rs(res)
        self.done = truncated
        return rewards, truncated, res


def _rows(ctx: Context, rows: np.ndarray) -> Context:
    """The context of some environments of a batch (their row ``b`` is the batch's ``rows[b]``)."""
    views = None if ctx.views is None else (lambda b: ctx.views(int(rows[b])))
    return Context(ctx.temperature_c[rows], ctx.soc[rows], np.asarray(ctx.hvac_kw)[rows], ctx.exo[rows], views,
                   None if ctx.humidity_kg_kg is None else ctx.humidity_kg_kg[rows])


def _result_rows(res: SlotResult, rows: np.ndarray) -> SlotResult:
    return SlotResult(**{k: v[rows] for k, v in res.as_dict().items()})


def _start_dates(options: dict | None, n: int) -> list[dt.date] | None:
    if not options:
        return None
    unknown = set(options) - {"date", "building"}
    if unknown:
        raise ValueError(f"unknown reset option(s) {sorted(unknown)}; known: ['building', 'date']")
    if "date" not in options:
        return None
    d = options["date"]
    if isinstance(d, (list, tuple, np.ndarray)):
        if len(d) != n:
            raise ValueError(f"options['date'] must be one date or {n} dates (one per environment), got {len(d)}")
        return [_as_date(x) for x in d]
    return [_as_date(d)] * n


def _start_buildings(options: dict | None, n: int):
    """options['building']: one index into the environment's building list, or one per environment."""
    if not options or options.get("building") is None:
        return None
    m = np.asarray(options["building"])
    if m.ndim == 0:
        m = np.full(n, m)
    if m.dtype.kind not in "iu":
        raise ValueError(f"options['building'] must be integer indices, got {options['building']!r}")
    return m


def _spaces(task) -> tuple[spaces.Box, spaces.Box]:
    lo, hi = task.bounds()
    shape = task.obs_shape
    obs = spaces.Box(np.broadcast_to(lo, shape).astype(np.float32), np.broadcast_to(hi, shape).astype(np.float32),
                     shape, np.float32)
    return spaces.Box(-1.0, 1.0, task.act_shape, np.float32), obs


class MicrogridEnv(gym.Env):
    """One building; an episode is ``episode_days`` consecutive days of the split (see the module docstring).

    ``info`` holds the slot's plant outputs (every :class:`~twin.plant.SlotResult` field for this building:
    costs [Rs], powers [kW], ``discomfort_kh`` per zone [K h], ...), ``agent_rewards`` (the reward of each
    agent sharing the policy; they sum to the reward), ``objective_rs`` (the unscaled, unshaped total cost
    plus W times discomfort), ``date`` and ``slot`` of the next observation; at the episode's end also
    ``episode`` (its return ``r``, length ``l`` and its cost, total cost, tdis, unserved energy, objective).
    """

    metadata = {"render_modes": []}

    def __init__(self, scenario: str | Scenario = "kolkata-summer", **options):
        super().__init__()
        self.core = EnvCore(scenario, 1, **options)
        self.task = self.core.task
        self.action_space, self.observation_space = _spaces(self.task)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.core.reset(self.np_random, _start_dates(options, 1), seed, _start_buildings(options, 1))
        return self.core.observe()[0], {"date": self.core.obs_dates[0].isoformat(), "slot": 0,
                                        "building": self.core.building_names()[0]}

    def step(self, action):
        rewards, truncated, res = self.core.step(np.asarray(action, float)[None])
        info = {k: v[0] for k, v in res.as_dict().items()}
        info["agent_rewards"] = rewards[0]
        info["objective_rs"] = float(self.task.objective_rs(res)[0])
        c = self.core
        info["date"] = c.obs_dates[0].isoformat()
        info["slot"] = c.slot
        if truncated:
            info["episode"] = {k: float(v[0]) for k, v in c.totals.items()}
        return c.observe()[0], float(rewards[0].sum()), False, bool(truncated), info


class MicrogridVectorEnv(gym.vector.VectorEnv):
    """``num_envs`` buildings stepped together by the batched plant. All episodes have the same length and
    end together; the vector environment then resets them in the same step (``AutoresetMode.SAME_STEP``):
    the observations returned are the new episodes' first ones, the final observations are in
    ``infos["final_obs"]`` and the episodes' figures in ``infos["final_info"]["episode"]`` (each key with
    its ``_key`` mask, as Gymnasium's vector environments do). ``infos`` also holds every slot output of
    :class:`~twin.plant.SlotResult` per building, ``agent_rewards`` (B, agents) and ``objective_rs``."""

    metadata = {"autoreset_mode": gym.vector.AutoresetMode.SAME_STEP, "render_modes": []}

    def __init__(self, num_envs: int = 1, scenario: str | Scenario = "kolkata-summer", **options):
        self.core = EnvCore(scenario, num_envs, **options)
        self.task = self.core.task
        self.num_envs = self.core.n
        self.single_action_space, self.single_observation_space = _spaces(self.task)
        self.action_space = gym.vector.utils.batch_space(self.single_action_space, self.num_envs)
        self.observation_space = gym.vector.utils.batch_space(self.single_observation_space, self.num_envs)
        self.render_mode = None
        self._rng = np.random.default_rng()
        self._seed = None
        self._mask = np.ones(self.num_envs, bool)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
            self._seed = seed
        self.core.reset(self._rng, _start_dates(options, self.num_envs), self._seed,
                        _start_buildings(options, self.num_envs))
        return self.core.observe(), {"date": np.array([d.isoformat() for d in self.core.dates()]),
                                     "_date": self._mask, "building": np.array(self.core.building_names()),
                                     "_building": self._mask}

    def step(self, actions):
        c = self.core
        rewards, truncated, res = c.step(np.asarray(actions, float).reshape((self.num_envs,) + self.task.act_shape))
        infos = {}
        for k, v in res.as_dict().items():
            infos[k], infos["_" + k] = v, self._mask
        infos["agent_rewards"], infos["_agent_rewards"] = rewards, self._mask
        infos["objective_rs"], infos["_objective_rs"] = self.task.objective_rs(res), self._mask
        if truncated:
            infos["final_obs"], infos["_final_obs"] = c.observe(), self._mask
            infos["final_info"] = {"episode": {k: v.copy() for k, v in c.totals.items()}, "_episode": self._mask}
            infos["_final_info"] = self._mask
            c.reset(self._rng, None, self._seed)
        trunc = np.full(self.num_envs, truncated)
        return c.observe(), rewards.sum(axis=1), np.zeros(self.num_envs, bool), trunc, infos


def register_envs() -> None:
    """Register ``cotwin/Microgrid-v0`` (kolkata-summer) and ``cotwin/MicrogridPaper-v0`` (paper), each with
    its vector entry point. No ``max_episode_steps``: the environment truncates its own episodes."""
    for env_id, kwargs in (("cotwin/Microgrid-v0", {}), ("cotwin/MicrogridPaper-v0", {"scenario": "paper"})):
        if env_id not in gym.registry:
            gym.register(env_id, entry_point="twin.env:MicrogridEnv", vector_entry_point="twin.env:MicrogridVectorEnv",
                         kwargs=kwargs)


register_envs()
