"""``cotwin control``: a supervisor (rule, MPC, DRL: whatever :func:`controllers.base.make_controller`
builds) as a Zenoh process.

For each slot k it collects the measurement and the forecast of slot k and, with ``--source estimate``,
the estimate of slot k; then it rebuilds the :class:`twin.interface.Observation` (the estimate's zone
temperatures, disturbances and SOC replace the readings when there is one), asks the controller, and
publishes the command of slot k and its diagnostics (act time, status, the controller's own figures,
predicted trajectories under keys ending ``_plan``).

Waiting for the estimate: at most ``estimate_wait_s`` after the measurement, and not at all while the
estimator's liveliness token is absent (except in the first ``estimate_wait_s`` of a run before any
estimator was seen: its token may still be on its way) -- then the measurement is used (the readings, with a missing
one replaced by its last valid value) and the diagnostics say ``source: measurement``. A controller that
raises, or returns a non-finite command, is answered with its safe setpoints and ``status: error``.
A measurement marked ``final`` gets no command. A measurement of slot 0 after later slots means a new
run (or a replay) has begun: the controller is reset.
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np

from twin.scenario import Scenario, load_scenario

from .convert import ReadingFiller, forecast_from_msg, observation_from
from .estimator_node import told_scenario
from .messages import CommandMsg, Estimate, ForecastMsg, Measurement, encode, jsonable
from .session import NodeBase, SlotGuard

__all__ = ["run_controller", "build_controller", "SOURCES"]

log = logging.getLogger("cotwin.control")

SOURCES = ("measurement", "estimate")
#: most slots the controller keeps waiting for their measurement, forecast or estimate [slots]
MAX_PENDING = 64


def build_controller(name: str, **options):
    """:func:`controllers.base.make_controller` (which imports only the named controller's family)."""
    from controllers.base import make_controller

    return make_controller(name, **options)


class _Slot:
    __slots__ = ("m", "f", "e", "t_ready", "t_m")

    def __init__(self):
        self.m: Measurement | None = None
        self.f: ForecastMsg | None = None
        self.e: Estimate | None = None
        self.t_ready: float | None = None
        self.t_m: float | None = None  # arrival of the measurement


def run_controller(*, site: str, building: str = "b1", controller: str = "rule", options: dict | None = None,
                   seed: int = 0, source: str = "measurement", scenario: str | Scenario | None = None, listen=(),
                   connect=(), mode: str | None = "peer", estimate_wait_s: float = 2.0, config_timeout_s: float = 60.0,
                   zenoh_file: str | None = None, secure: str | None = None,
                   buildings: list[str] | None = None, model: str | None = None) -> dict:
    """Run the controller node until SIGINT/SIGTERM; returns its counters (with ``buildings``, a list of ids:
    one process for all of them, one session, a controller per building, each building's loop in a thread;
    returns each one's counters by building)."""
    from .estimator_node import ScenarioCache
    from .fleet import FleetSession, serve_buildings

    if source not in SOURCES:
        raise ValueError(f"source must be one of {SOURCES}, got {source!r}")
    ids = list(buildings or [building])
    # unknown names fail here, before any session
    ctrls = {b: build_controller(controller, **(options or {})) for b in ids}
    sc = load_scenario(scenario) if isinstance(scenario, str) else scenario
    fleet = FleetSession("controller", site, ids, list(listen), list(connect), mode, announce_on_enter=False,
                         zenoh_file=zenoh_file, secure=secure)
    fleet.stop.install()
    cache = ScenarioCache()
    with fleet:
        out = serve_buildings(fleet, lambda node: _serve(node, ctrls[node.building], controller, seed, source, sc,
                                                         estimate_wait_s, config_timeout_s, cache, model),
                              "controller")
    return out if buildings else out[building]


def _serve(node: NodeBase, ctrl, controller: str, seed: int, source: str, sc: Scenario | None,
           estimate_wait_s: float, config_timeout_s: float, cache=None, model: str | None = None) -> dict:
    """One building's controller loop on its node, until the stop flag."""
    with node:
        keys = node.keys
        node.subscribe(keys.measurement)
        node.subscribe(keys.forecast)
        if source == "estimate":
            node.subscribe(keys.estimate)
        node.declare(keys.command, keys.diagnostics(node.role))
        sc = told_scenario(node, sc, config_timeout_s, cache, model)
        ctrl.reset(sc, seed)
        horizon = int(getattr(ctrl, "horizon", None) or sc.params.slots_per_day)
        log.info("controller %s for %s/%s (source %s, horizon %d)", controller, node.site, node.building, source,
                 horizon)
        filler = ReadingFiller(sc.n_zones, sc.comfort.setpoint_c, sc.initial.soc)
        _warm_up(sc, horizon)
        node.announce()  # ready: the twin may start
        pending: dict[int, _Slot] = {}
        last_acted = -1
        stats = {"commands": 0, "errors": 0, "from_measurement": 0, "from_estimate": 0, "short_forecasts": 0,
                 "act_ms_max": 0.0, "resets": 0, "skipped_slots": 0, "model": sc.model_source}
        node.extra_diagnostics = stats
        warned_short = False
        seen_estimator, t_first_ready = False, None
        guard = SlotGuard(sc.params.slots_per_day)
        while not node.stop:
            wait = 0.5
            waiting = [s for k, s in pending.items() if k > last_acted and s.t_ready is not None]
            if waiting:
                wait = max(0.0, min(s.t_ready for s in waiting) + estimate_wait_s - time.perf_counter())
            item = node.inbox.get(wait)
            if item is not None:
                msg = node.decode(item)
                if isinstance(msg, (Measurement, ForecastMsg, Estimate)):
                    label = msg.KIND
                    is_meas = isinstance(msg, Measurement)
                    verdict = node.admit(guard, label, msg, lead=is_meas)
                    if verdict == "new_run" and is_meas:
                        if last_acted >= 0:
                            log.info("controller: slot %d again: a new run, resetting %s", msg.slot, controller)
                            ctrl.reset(sc, seed)
                            filler = ReadingFiller(sc.n_zones, sc.comfort.setpoint_c, sc.initial.soc)
                            stats["resets"] += 1
                        # the new run's forecast (and estimate) of this slot came first: kept, the rest dropped
                        pending = {k: v for k, v in pending.items() if k <= msg.slot}
                        last_acted = msg.slot - 1
                    if verdict is None:
                        pass
                    elif msg.slot > last_acted or verdict == "new_run":  # a new run's first slot: kept until then
                        slot = pending.setdefault(msg.slot, _Slot())
                        if is_meas:
                            node.plant_done = bool(msg.final)
                            slot.m = msg
                            slot.t_m = item.t_wall
                        elif isinstance(msg, ForecastMsg):
                            slot.f = msg
                        else:
                            slot.e = msg
                        if slot.m is not None and slot.f is not None and slot.t_ready is None:
                            slot.t_ready = time.perf_counter()
                        if len(pending) > MAX_PENDING:  # bounded: the oldest slots go first (counted)
                            for j in sorted(pending)[:len(pending) - MAX_PENDING]:
                                del pending[j]
                                node.counters.ignore("pending", "over_capacity", node.role)
                    else:
                        node.counters.ignore(label, "late", node.role, f"slot {msg.slot}, acted on {last_acted}")
                elif msg is not None:
                    node.counters.ignore(item.key.rsplit("/", 1)[-1], "not_read", node.role)
            # the newest slot whose measurement and forecast are in
            ready = [k for k, s in pending.items() if k > last_acted and s.m is not None and s.f is not None]
            if not ready:
                continue
            k = max(ready)
            s = pending[k]
            if s.m.final:
                last_acted = k
                pending.clear()
                continue
            use_estimate = source == "estimate" and s.e is not None
            seen_estimator = seen_estimator or s.e is not None or node.alive("estimator")
            if t_first_ready is None:
                t_first_ready = s.t_ready
            now = time.perf_counter()
            # at start-up the estimator's token may not have reached this process yet: the first slots
            # wait for it as well (at most estimate_wait_s in all, not per slot)
            starting = not seen_estimator and now < t_first_ready + estimate_wait_s
            if source == "estimate" and s.e is None and (node.alive("estimator") or starting) and \
                    now < s.t_ready + estimate_wait_s:
                continue  # the estimate of this slot is on its way
            act(node, ctrl, controller, s, use_estimate, filler, horizon, stats)
            if s.f.horizon < horizon and not warned_short:
                log.warning("controller: forecasts hold %d slots, the controller asks for %d", s.f.horizon, horizon)
                warned_short = True
            last_acted = k
            for old in [j for j in pending if j <= k]:
                if old < k and pending[old].m is not None:  # measured but overtaken by a newer slot: no command
                    stats["skipped_slots"] += 1
                del pending[old]
        node.inbox.discard()  # what is left unread at the stop is dropped, and counted
        return {"counters": node.counters.as_dict(), "dropped": node.inbox.dropped, **stats}


_warmed: set = set()


def _warm_up(sc: Scenario, horizon: int) -> None:
    """Run the codec and the conversions once on a made-up slot, so that slot 0 does not pay their
    first-call costs (once per process, scenario and horizon: a fleet's buildings share it). The controller
    is not asked: a warm start from a made-up slot could change what it decides at slot 0."""
    if (id(sc), horizon) in _warmed:
        return
    _warmed.add((id(sc), horizon))
    from twin.sim import Simulator

    from .convert import forecast_to_msg
    from .messages import LastSlot, decode, header_for

    try:
        day = sc.test_days[0]
        sim = Simulator(sc, [day])
        obs, fc = sim.observe(), sim.forecast(horizon)
        hdr = header_for("warm", "up", day, 0, 0, sc.params.slot_s, day)
        f = decode(encode(forecast_to_msg(fc, hdr)), kind="forecast")
        m = Measurement(**hdr, zone_temperature_c=obs.zone_temperature_c.tolist(),
                        outdoor_temperature_c=obs.outdoor_temperature_c, soc=obs.soc, dg_power_kw=0.0,
                        price_rs_per_kwh=obs.price_rs_per_kwh, sell_price_rs_per_kwh=obs.sell_price_rs_per_kwh,
                        grid_available=obs.grid_available, comfort_lower_c=obs.comfort_lower_c,
                        comfort_upper_c=obs.comfort_upper_c, occupied=obs.occupied,
                        last_slot=LastSlot(flow_kg_s=[0.0] * sc.n_zones))
        observation_from(decode(encode(m), kind="measurement"))
        forecast_from_msg(f, horizon)
    except Exception as e:  # noqa: BLE001 - warming up is an optimisation, never a failure
        log.debug("controller: warm-up skipped: %s", e)


def act(node: NodeBase, ctrl, name: str, s: _Slot, use_estimate: bool, filler: ReadingFiller, horizon: int,
        stats: dict) -> None:
    meas = s.m
    hdr = meas.header()
    node.last_header = hdr
    obs = observation_from(meas, filler, s.e if use_estimate else None)
    fc = forecast_from_msg(s.f, horizon)
    if s.f.horizon < horizon:
        stats["short_forecasts"] += 1
    status = "ok"
    t0 = time.perf_counter()
    try:
        sp = ctrl.act(obs, fc)
        flow = np.asarray(sp.flow_kg_s, float).reshape(-1)
        if flow.shape != (len(meas.zone_temperature_c),) or not (np.isfinite(flow).all() and
                                                                 math.isfinite(sp.battery_kw) and
                                                                 math.isfinite(sp.dg_kw)):
            raise ValueError(f"controller returned a non-finite or misshapen command: {sp}")
    except Exception as e:  # noqa: BLE001 - a failing controller must not stop the loop
        log.exception("controller %s failed at slot %d: %s; sending its safe setpoints", name, meas.slot, e)
        status = "error"
        stats["errors"] += 1
        sp = ctrl.safe_setpoints(obs)
        flow = np.asarray(sp.flow_kg_s, float)
    act_ms = (time.perf_counter() - t0) * 1e3
    cmd = CommandMsg(**hdr, flow_kg_s=[max(float(x), 0.0) for x in flow], battery_kw=float(sp.battery_kw),
                     dg_kw=max(float(sp.dg_kw), 0.0), controller=name, act_ms=act_ms,
                     source="estimate" if use_estimate else "measurement")
    t_sent = node.put(node.keys.command, encode(cmd))
    handle_ms = (t_sent - s.t_m) * 1e3 if s.t_m is not None else None
    stats["commands"] += 1
    stats["from_estimate" if use_estimate else "from_measurement"] += 1
    stats["act_ms_max"] = max(stats["act_ms_max"], act_ms)
    node.publish_diagnostics(hdr, act_ms=act_ms, handle_ms=handle_ms, status=status, controller=name, source=cmd.source,
                             diagnostics=jsonable(getattr(ctrl, "diagnostics", {}) or {}))
