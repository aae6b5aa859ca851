"""``cotwin estimate``: the state estimator as a Zenoh process.

Subscribes to the measurements and forecasts of one building and publishes, for every measurement of
slot k, the estimate of slot k (zone temperatures, unmeasured gain per zone, SOC, covariance). The
filter is :class:`controllers.estimator.ZoneEstimator` (``--estimator kalman``); ``passthrough`` hands
the readings on (the last valid one for a missing reading) with the sensors' variances, for comparison
and for plants without a model.

The estimator predicts through missing readings (null) itself. A measurement that arrives out of order
(an older slot than the last one estimated) is ignored; a gap of several slots is bridged by one update
with the newest measurement's inputs (the estimator's model is a one-slot model: a longer gap widens
the covariance by one slot's process noise only, and the log says so).
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time

import numpy as np
import zenoh

from twin.scenario import Scenario, load_scenario

from .convert import estimator_input
from .messages import ConfigMsg, Estimate, ForecastMsg, Measurement, MessageError, decode, encode, jsonable
from .session import NodeBase, SlotGuard, compact_codec

__all__ = ["make_estimator", "run_estimator", "fetch_scenario", "told_scenario", "ScenarioCache", "NeedsModel"]

log = logging.getLogger("cotwin.estimate")



def make_estimator(kind: str, scenario: Scenario, **options):
    """An estimator of the registry (:mod:`controllers.registry`)."""
    from controllers.registry import make_estimator as make

    return make(kind, scenario, **options)


class NeedsModel(ValueError):
    """The plant publishes no building model and this process was given no model file."""


def fetch_scenario(node: NodeBase, timeout_s: float, cache: ScenarioCache | None = None,
                   model: str | None = None) -> tuple[Scenario, ConfigMsg]:
    """Ask the building's ``config`` queryable for the scenario (retrying until ``timeout_s``); ``cache``
    reuses the scenario an identical config answer built before; ``model`` completes a config that carries
    no building model (:func:`bridge.twin_node.scenario_from_config`)."""
    from .twin_node import scenario_from_config

    deadline = time.monotonic() + timeout_s
    last_error = "no answer"
    while not node.stop and time.monotonic() < deadline:
        for reply in node.session.get(node.keys.config, consolidation=zenoh.ConsolidationMode.NONE,
                                      target=zenoh.QueryTarget.ALL,  # every answer, not the nearest only
                                      timeout=min(2.0, max(deadline - time.monotonic(), 0.1))):
            if reply.ok is None:
                last_error = "error reply"
                continue
            try:
                cfg = decode(reply.ok.payload.to_bytes(), kind="config", site=node.site, building=node.building)
                if cfg.tables and "building" not in cfg.tables and model is None:
                    raise NeedsModel(f"the config of {node.keys.config} carries no building model (a plant that "
                                     "publishes none): pass --model with a model file (cotwin calibrate)")
                sc = cache.get(cfg, model) if cache is not None else scenario_from_config(cfg, model)
                # what the run is, from now on the bounds of what this process accepts
                node.slots = len(cfg.dates) * (86_400 // cfg.slot_s)
                node.horizon = cfg.horizon
                return sc, cfg
            except NeedsModel:
                raise
            except ValueError as e:  # MessageError or a scenario that does not build
                node.counters.reject("config_reply", str(e), node.role)
                last_error = str(e)
        node.stop.wait(0.1)
    raise ValueError(f"no valid config from {node.keys.config} within {timeout_s:.0f} s ({last_error}); "
                     "is the twin running, or pass --scenario")


def run_estimator(*, site: str, building: str = "b1", estimator: str = "kalman",
                  scenario: str | Scenario | None = None, listen=(), connect=(), mode: str | None = "peer",
                  config_timeout_s: float = 60.0, options: dict | None = None, zenoh_file: str | None = None,
                  secure: str | None = None, buildings: list[str] | None = None, model: str | None = None) -> dict:
    """Run the estimator node until SIGINT/SIGTERM; returns its counters (with ``buildings``, a list of ids:
    one process for all of them, one session, each building's loop in a thread; returns each one's
    counters by building)."""
    from controllers.registry import estimator_names

    from .fleet import FleetSession, serve_buildings

    if estimator not in estimator_names():
        raise ValueError(f"unknown estimator {estimator!r}; known: {', '.join(estimator_names())}")
    sc = load_scenario(scenario) if isinstance(scenario, str) else scenario
    fleet = FleetSession("estimator", site, list(buildings or [building]), list(listen), list(connect), mode,
                         announce_on_enter=False, zenoh_file=zenoh_file, secure=secure)
    fleet.stop.install()
    cache = ScenarioCache()
    with fleet:
        out = serve_buildings(fleet, lambda node: _serve(node, estimator, sc, options, config_timeout_s, cache, model),
                              "estimator")
    return out if buildings else out[building]


def told_scenario(node: NodeBase, sc: Scenario | None, timeout_s: float, cache: ScenarioCache | None = None,
                  model: str | None = None) -> Scenario:
    """The scenario an estimator or controller works with: ``sc`` (``--scenario``) or the twin's config
    answer; given a ``model`` file, only what that file tells (:meth:`Scenario.as_told`: the process keeps
    no copy of the plant's building, chiller and fan). Sets the node's zone count."""
    if sc is None:
        sc, _ = fetch_scenario(node, timeout_s, cache, model)
    if model is not None:  # a plant that publishes no building model: plan/estimate with this file's
        sc = sc.with_model(model).as_told()
        log.info("%s uses the model %s", node.role, sc.model_source)
    node.n_zones = sc.n_zones
    return sc


class ScenarioCache:
    """Scenarios rebuilt from config answers, by the tables they came from: a fleet's buildings that run the
    same scenario build it once."""

    def __init__(self):
        self._lock = threading.Lock()
        self._by_tables: dict[str, Scenario] = {}

    def get(self, cfg: ConfigMsg, model: str | None = None) -> Scenario:
        from .twin_node import scenario_from_config

        key = json.dumps([cfg.scenario, cfg.scenario_source, cfg.tables, model], sort_keys=True, default=str)
        with self._lock:
            sc = self._by_tables.get(key)
            if sc is None:
                sc = self._by_tables[key] = scenario_from_config(cfg, model)
            return sc


def _serve(node: NodeBase, estimator: str, sc: Scenario | None, options: dict | None, config_timeout_s: float,
           cache: ScenarioCache | None = None, model: str | None = None) -> dict:
    """One building's estimator loop on its node, until the stop flag."""
    with node:
        keys = node.keys
        node.subscribe(keys.measurement)
        node.subscribe(keys.forecast)
        node.declare(keys.estimate, keys.diagnostics(node.role))
        sc = told_scenario(node, sc, config_timeout_s, cache, model)
        est = make_estimator(estimator, sc, **(options or {}))
        node.announce()  # ready: the twin may start
        log.info("estimator %s for %s/%s: %d zones", estimator, node.site, node.building, sc.n_zones)
        forecasts: dict[int, ForecastMsg] = {}
        previous: Measurement | None = None
        started = False
        stats = {"estimates": 0, "gaps": 0, "out_of_order": 0, "update_ms_max": 0.0, "estimator_errors": 0,
                 "model": sc.model_source}
        node.extra_diagnostics = stats
        guard = SlotGuard(sc.params.slots_per_day)
        while not node.stop:
            item = node.inbox.get(0.5)
            if item is None:
                continue
            msg = node.decode(item)
            if msg is None:
                continue
            if not isinstance(msg, (ForecastMsg, Measurement)):
                node.counters.ignore(item.key.rsplit("/", 1)[-1], "not_read", node.role)
                continue
            label = msg.KIND
            verdict = node.admit(guard, label, msg, lead=label == "measurement")
            if verdict is None:
                if label == "measurement":
                    stats["out_of_order"] += 1
                continue
            if isinstance(msg, ForecastMsg):
                if verdict == "new_run":  # the new run's forecasts replace the old run's
                    forecasts.clear()
                forecasts[msg.slot] = msg
                for k in [k for k in forecasts if k < msg.slot - 2 or k > msg.slot]:
                    del forecasts[k]
                continue
            node.plant_done = bool(msg.final)
            if verdict == "new_run" and previous is not None:  # a new run (or a replay) from the start: afresh
                log.info("estimator: slot %d again: a new run, resetting", msg.slot)
                started, previous = False, None
            elif verdict in ("gap", "jump") and previous is not None:
                stats["gaps"] += 1
                log.info("estimator: gap of %d slots before slot %d", msg.slot - previous.slot - 1, msg.slot)
            m = estimator_input(msg, previous, forecasts.get(msg.slot - 1))
            t0 = time.perf_counter()
            try:
                if not started:
                    est.reset(m)
                    started = True
                out = est.update(m)
            except Exception as e:  # noqa: BLE001 - no measurement may stop the estimator
                stats["estimator_errors"] += 1
                node.counters.reject("measurement", f"the estimator failed on it: {type(e).__name__}: {e}", node.role)
                if not isinstance(e, (ValueError, np.linalg.LinAlgError)):  # its state may be half-updated
                    log.exception("estimator: unexpected failure at slot %d; starting afresh", msg.slot)
                    started, previous = False, None
                continue
            ms = (time.perf_counter() - t0) * 1e3
            stats["update_ms_max"] = max(stats["update_ms_max"], ms)
            previous = msg
            hdr = msg.header()
            node.last_header = hdr
            soc = min(max(float(out["soc"]), 0.0), 1.0)
            cov = [[v if math.isfinite(v) else 1e6 for v in row] for row in out["covariance"]]
            est_msg = Estimate(**hdr, zone_temperature_c=list(out["zone_temperature_c"]),
                               disturbance_kw=list(out["disturbance_kw"]), soc=soc, covariance=cov,
                               estimator=estimator, innovation_rejected=list(out.get("innovation_rejected", [])),
                               predicted_only=list(out.get("predicted_only", [])))
            try:  # what it publishes must pass its receivers' checks: a state gone out of range is not sent
                payload = encode(est_msg, compact=compact_codec())
                decode(payload, kind="estimate", n_zones=sc.n_zones)
            except (MessageError, OverflowError, ValueError) as e:
                stats["estimator_errors"] += 1
                node.counters.reject("measurement", f"the estimate it led to is out of range ({e}); starting afresh",
                                     node.role)
                started, previous = False, None
                continue
            node.put(keys.estimate, payload)
            stats["estimates"] += 1
            diag = jsonable(getattr(est, "diagnostics", {}) or {})
            node.publish_diagnostics(hdr, update_ms=ms, estimator_diagnostics=diag,
                                     zone_temperature_std_c=out.get("zone_temperature_std_c"))
        node.inbox.discard()  # what is left unread at the stop is dropped, and counted
        return {"counters": node.counters.as_dict(), "dropped": node.inbox.dropped, **stats}
