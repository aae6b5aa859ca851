"""The closed loop in one process: observe, forecast, decide, step, record.

:class:`Simulator` holds one building's plant over a run of consecutive dates; ``cotwin simulate``,
``cotwin compare``, the live twin process and the tests all drive the plant through it, so the same
seed and controller give the same trajectory whichever of them runs it.
"""

from __future__ import annotations

import datetime as dt
import time
from collections.abc import Callable, Sequence

import numpy as np

from .forecast import Forecast, Forecaster
from .interface import Observation, Setpoints
from .moisture import relative_humidity
from .plant import Command, PlantState, SlotInputs, SlotResult, step_slot
from .scenario import Scenario
from .trajectory import Trajectory, TrajectoryRecorder
from .world import World

__all__ = ["Simulator", "simulate", "step_many", "run_dates", "observation_of"]


def run_dates(scenario: Scenario, days: int | None = None, dates: Sequence[dt.date] | None = None,
              split: str = "test") -> list[dt.date]:
    """The dates of a run: ``dates`` if given, else the first ``days`` of the scenario's test (or train, or
    validation) days."""
    if dates is not None:
        return list(dates)
    pools = {"test": scenario.test_days, "train": scenario.train_days, "validation": scenario.validation_days}
    if split not in pools:
        raise ValueError(f"split must be one of {tuple(pools)}, got {split!r}")
    pool = list(pools[split])
    if not pool:
        raise ValueError(f"scenario {scenario.name!r} has no {split} days")
    if days is None:
        return pool
    if days < 1:
        raise ValueError(f"days must be >= 1, got {days}")
    if days > len(pool):
        raise ValueError(f"scenario {scenario.name!r} has {len(pool)} {split} days, asked for {days}")
    return pool[:days]


def observation_of(world: World, params, date: dt.date, slot: int, state: PlantState, b: int,
                   last: SlotResult | None) -> Observation:
    """Building ``b``'s exact observation at (``date``, ``slot``): the state at the slot's start, that slot's
    outdoor temperature, prices, grid and comfort band, and the meters of the previous slot (``last``, None at
    the start of a run: then 0). The one definition of an observation: the simulator, the learning tasks
    and the environment all build it here."""
    day = world.day(date)

    def prev(name):
        return 0.0 if last is None else float(getattr(last, name)[b])

    return Observation(
        date=date, slot=slot, slot_s=params.slot_s,
        zone_temperature_c=state.zone_temperature_c[b].copy(),
        outdoor_temperature_c=float(day.outdoor_c[slot * params.substeps]),
        soc=float(state.soc[b]), dg_power_kw=float(state.dg_power_kw[b]),
        price_rs_per_kwh=float(day.price_rs_per_kwh[slot]),
        sell_price_rs_per_kwh=float(day.sell_price_rs_per_kwh[slot]),
        grid_available=bool(day.grid_available[slot]), comfort_lower_c=float(day.comfort_lower_c[slot]),
        comfort_upper_c=float(day.comfort_upper_c[slot]), occupied=bool(day.occupied[slot]),
        pv_kw=prev("pv_available_kw"), hvac_kw=prev("hvac_kw"), non_hvac_kw=prev("non_hvac_kw"),
        battery_kw=prev("battery_kw"), grid_import_kw=prev("grid_import_kw"), grid_export_kw=prev("grid_export_kw"),
        flow_kg_s=None if last is None else last.flow_kg_s[b].copy(),
        zone_humidity_kg_kg=None if state.zone_humidity_kg_kg is None else state.zone_humidity_kg_kg[b].copy(),
        outdoor_humidity_kg_kg=(float(day.outdoor_humidity_kg_kg[slot * params.substeps])
                                if params.moisture is not None else None),
    )


class Simulator:
    """One building over consecutive slots of ``dates`` (each date runs all its slots)."""

    def __init__(self, scenario: Scenario, dates: Sequence[dt.date], *, world: World | None = None,
                 forecaster: Forecaster | None = None, initial: PlantState | None = None, meta: dict | None = None):
        if not dates:
            raise ValueError("a run needs at least one date")
        self.scenario = scenario
        self.params = scenario.params
        self.dates = list(dates)
        self.world = world or World(scenario)
        self.world.prefetch(self.dates)
        self.forecaster = forecaster or Forecaster(self.world)
        ini = scenario.initial
        self.state = initial.copy() if initial is not None else PlantState(
            np.asarray(ini.zone_temperature_c, float)[None, :], np.array([ini.soc]), np.array([ini.dg_power_kw]))
        self.index = 0
        self.last: SlotResult | None = None
        self.recorder = TrajectoryRecorder(scenario.zone_names, dict(
            scenario=scenario.name, scenario_source=scenario.source, slot_s=self.params.slot_s,
            battery_capacity_kwh=self.params.battery.capacity_kwh,
            battery_discharge_efficiency=self.params.battery.discharge_efficiency, pv_peak_kw=self.params.pv.peak_kw,
            dates=[d.isoformat() for d in self.dates], **(meta or {})))

    @property
    def slots_per_day(self) -> int:
        return self.params.slots_per_day

    @property
    def total_slots(self) -> int:
        return len(self.dates) * self.slots_per_day

    @property
    def done(self) -> bool:
        return self.index >= self.total_slots

    @property
    def date(self) -> dt.date:
        return self.dates[self.index // self.slots_per_day]

    @property
    def slot(self) -> int:
        return self.index % self.slots_per_day

    def observe(self) -> Observation:
        """The exact observation of the current slot (sensor noise is the live twin's business)."""
        return observation_of(self.world, self.params, self.date, self.slot, self.state, 0, self.last)

    def forecast(self, horizon: int) -> Forecast:
        return self.forecaster.forecast(self.date, self.slot, horizon)

    def step(self, setpoints: Setpoints, extra: dict | None = None) -> SlotResult:
        """Apply ``setpoints`` for the current slot, record the row, and move on."""
        return step_many([self], [setpoints], [extra])[0]

    def _record(self, b: int, start: PlantState, cmd: Command, inputs: SlotInputs, res: SlotResult,
                extra: dict | None) -> None:
        """Record the row of the slot just stepped, from row ``b`` of a batched step, and move on."""
        date, k = self.date, self.slot
        day = self.world.day(date)
        row = {
            "date": date.isoformat(), "slot": k, "index": self.index,
            "time_h": self.index * self.params.slot_s / 3600.0,
            "outdoor_c": float(inputs.outdoor_c[b].mean()),
            "outdoor_humidity_kg_kg": float(inputs.outdoor_humidity_kg_kg[b].mean()),
            "ventilation_need_kg_s": float(inputs.ventilation_kg_s[b].mean()),
            "ghi_w_m2": float(day.ghi_w_m2[k * self.params.substeps:(k + 1) * self.params.substeps].mean()),
            "comfort_lower_c": float(day.comfort_lower_c[k]), "comfort_upper_c": float(day.comfort_upper_c[k]),
            "occupied": bool(day.occupied[k]),
            "zone_temperature_start_c": start.zone_temperature_c[b],
            "soc_start": float(start.soc[b]),
            "flow_command_kg_s": cmd.flow_kg_s[b],
            "gains_kw": inputs.gains_kw[b].mean(axis=0),
        }
        for name, val in res.as_dict().items():
            row[name] = val[b]
        mo = self.params.moisture
        row["zone_relative_humidity"] = (np.full(self.params.n_zones, np.nan) if mo is None else
                                         relative_humidity(res.zone_temperature_c[b], res.zone_humidity_kg_kg[b],
                                                           mo.pressure_pa))
        for name, val in (extra or {}).items():
            row[name] = val
        self.recorder.append(row)
        self.index += 1

    @property
    def last_row(self) -> dict | None:
        """The trajectory row of the last slot stepped (flat columns), or None before the first step."""
        return self.recorder.rows[-1] if self.recorder.rows else None

    def trajectory(self) -> Trajectory:
        return self.recorder.build()


def _rows(x, b: int):
    """Row ``b`` of a batched array (kept 2-D: a batch of one), or None."""
    return None if x is None else x[b:b + 1]


def step_many(sims: Sequence[Simulator], setpoints: Sequence[Setpoints],
              extras: Sequence[dict | None] | None = None) -> list[SlotResult]:
    """Step several buildings' simulators over their current slot in one batched plant step
    (:func:`twin.plant.step_slot` is vectorised over buildings), record each one's row and move each on.

    The simulators must share one :class:`World` and one plant model and stand at the same slot (a fleet
    twin's buildings); ``Simulator.step`` is this with one building. Returns each building's result (a
    batch of one)."""
    if not sims:
        return []
    first = sims[0]
    if len(setpoints) != len(sims) or (extras is not None and len(extras) != len(sims)):
        raise ValueError(f"step_many: {len(sims)} simulators, {len(setpoints)} setpoints"
                         + ("" if extras is None else f", {len(extras)} extras"))
    for s in sims:
        if s.done:
            raise RuntimeError("the run is over: no slot left to step")
        if s.world is not first.world or s.params is not first.params or s.index != first.index or \
                s.dates != first.dates:
            raise ValueError("step_many: the simulators must share one world, one plant model and stand at the "
                             "same slot of the same dates")
    date, k = first.date, first.slot
    n = len(sims)
    cmd = Command(np.stack([np.asarray(sp.flow_kg_s, float).reshape(-1) for sp in setpoints]),
                  np.array([float(sp.battery_kw) for sp in setpoints]), np.array([float(sp.dg_kw) for sp in setpoints]))
    inputs = first.world.slot_inputs([date] * n, [k] * n)
    states = [s.state for s in sims]
    humid = [st.zone_humidity_kg_kg for st in states]
    start = PlantState(np.concatenate([st.zone_temperature_c for st in states]),
                       np.concatenate([st.soc for st in states]), np.concatenate([st.dg_power_kw for st in states]),
                       None if any(h is None for h in humid) else np.concatenate(humid))
    state, res = step_slot(first.params, start, cmd, inputs)
    out = []
    for b, s in enumerate(sims):
        s.state = PlantState(state.zone_temperature_c[b:b + 1].copy(), state.soc[b:b + 1].copy(),
                             state.dg_power_kw[b:b + 1].copy(), _rows(state.zone_humidity_kg_kg, b))
        if s.state.zone_humidity_kg_kg is not None:
            s.state.zone_humidity_kg_kg = s.state.zone_humidity_kg_kg.copy()
        s.last = SlotResult(**{name: val[b:b + 1] for name, val in res.as_dict().items()})
        s._record(b, start, cmd, inputs, res, None if extras is None else extras[b])
        out.append(s.last)
    return out


def simulate(scenario: Scenario, controller, *, dates: Sequence[dt.date] | None = None, days: int | None = None,
             seed: int = 0, horizon: int | None = None, progress: Callable[[int, int], None] | None = None,
             forecast_error: str | None = None) -> Trajectory:
    """Run ``controller`` in the closed loop on the scenario's test days (or ``dates``).

    The controller is ``reset(scenario, seed)`` first, then asked ``act(observation, forecast)`` each slot.
    Its ``diagnostics`` (a dict of scalars, if it has one) are recorded as ``ctrl_<key>`` columns.
    """
    run = run_dates(scenario, days, dates)
    world = World(scenario)
    sim = Simulator(scenario, run, world=world, forecaster=Forecaster(world, error=forecast_error, seed=None),
                    meta=dict(controller=getattr(controller, "name", type(controller).__name__), seed=seed))
    if hasattr(controller, "prepare"):
        controller.prepare(run)  # controllers that plan over the whole run (the oracle)
    controller.reset(scenario, seed)
    h = horizon or getattr(controller, "horizon", None) or sim.slots_per_day
    while not sim.done:
        obs = sim.observe()
        fc = sim.forecast(h)
        t0 = time.perf_counter()
        sp = controller.act(obs, fc)
        act_ms = (time.perf_counter() - t0) * 1e3
        diag = {f"ctrl_{k}": v for k, v in (getattr(controller, "diagnostics", None) or {}).items()
                if np.ndim(v) == 0}
        diag["ctrl_act_ms"] = act_ms
        sim.step(sp, diag)
        if progress is not None:
            progress(sim.index, sim.total_slots)
    return sim.trajectory()
