"""The live subcommands of ``cotwin``: twin, estimate, control, record, run, inspect, replay.

``bridge.cli`` calls :func:`add_subcommands`; each ``cmd_*`` wraps an importable function (the tests
call those directly) and prints a table for people or one JSON object with ``--json``.
"""

from __future__ import annotations

import json
import os
import signal
import sys

from .cli import _controller_options, controller_help
from .keys import DRAIN_S, MAX_BUILDINGS
from .session import add_zenoh_args, loopback_endpoint, zenoh_options

__all__ = ["add_subcommands"]


def _print(obj, as_json: bool, text: str | None = None) -> None:
    if as_json:
        print(json.dumps(obj, default=str))
    elif text is not None:
        print(text)


# ---------------------------------------------------------------------------------------------
def _buildings(args) -> list[str] | None:
    """``--buildings`` (a count or a list of ids) of a process serving several buildings, else None."""
    from .fleet import parse_buildings

    return parse_buildings(args.buildings) if args.buildings else None


def _point_map(args, prefix: str):
    """The point map of ``--{prefix}`` / ``--{prefix}-bacnet`` / ``--{prefix}-modbus`` (None if none is given)."""
    from .pointmap import merge_pointmaps

    maps = [(None, m) for m in getattr(args, prefix or "map") or []]
    for proto in ("bacnet", "modbus"):
        maps += [(proto, m) for m in getattr(args, f"{prefix}_{proto}".lstrip("_")) or []]
    return merge_pointmaps(maps) if maps else None


def _add_map_args(s, prefix: str, what: str) -> None:
    dash = f"--{prefix}-" if prefix else "--"
    s.add_argument(f"--{prefix or 'map'}", dest=prefix or "map", action="append", metavar="MAP",
                   help=f"point map (TOML, examples/pointmap-default.toml) {what}; its devices name their protocols")
    for proto in ("bacnet", "modbus"):
        s.add_argument(f"{dash}{proto}", dest=f"{prefix}_{proto}".lstrip("_"), action="append", metavar="MAP",
                       help=f"a point map whose devices are all {proto} (may be given with the other protocol's)")


def cmd_twin(args) -> int:
    from .twin_node import TwinOptions, run_twin

    opts = TwinOptions(scenario=args.scenario, days=args.days, seed=args.seed, clock=args.clock, speed=args.speed,
                       timeout_s=args.timeout, absent_wait_s=args.absent_wait, horizon=args.horizon_slots,
                       forecast_error=args.forecast_error, sensor_noise=not args.no_sensor_noise,
                       building_index=args.building_index, wait_for=[r for r in args.wait_for.split(",") if r],
                       start_timeout_s=args.start_timeout, summary=args.summary, trajectory=args.out,
                       publish_building=not args.no_building_model)
    ids = _buildings(args)
    pm = _point_map(args, "serve")
    if pm is not None:  # the twin as the map's devices: no Zenoh session
        from .twin_device import run_twin_device

        if ids:
            raise ValueError("--serve: the twin as a device is one building (drop --buildings)")
        s = run_twin_device(opts, pm, site=args.site, building=args.building)
        _print({k: s[k] for k in ("slots", "complete", "fallback_slots", "handshake_timeouts", "local_control",
                                  "kpis")}, args.json)
        if not args.json:
            from twin.kpi import format_kpi_table

            print(format_kpi_table(s["kpis"], f"cotwin twin --serve {pm.source}: {s['slots']} slots, "
                                              f"{s['handshake_timeouts']} handshake timeouts"))
        return 0
    out = run_twin(opts, site=args.site, building=args.building, buildings=ids, **zenoh_options(args))
    summaries = out if ids else {args.building: out}
    short = {b: {k: s[k] for k in ("site", "building", "scenario", "slots", "complete", "fallback_slots",
                                   "latency_ms", "kpis")} for b, s in summaries.items()}
    if args.json:
        print(json.dumps(short if ids else short[args.building]))
    else:
        from twin.kpi import format_kpi_table

        for b, s in summaries.items():
            print(format_kpi_table(s["kpis"], f"cotwin twin {b}: {s['slots']} slots, "
                                              f"{len(s['fallback_slots'])} on fallback"))
    return 0


def cmd_plant(args) -> int:
    from .plant_adapter import AdapterOptions, run_plant

    pm = _point_map(args, "")
    if pm is None:
        raise ValueError("cotwin plant: give a point map (--map, --bacnet or --modbus)")
    opts = AdapterOptions(scenario=args.scenario, days=args.days, clock=args.clock, speed=args.speed,
                          timeout_s=args.timeout, absent_wait_s=args.absent_wait, horizon=args.horizon_slots,
                          forecast_error=args.forecast_error, fallback=args.fallback, poll_s=args.poll,
                          sync_timeout_s=args.sync_timeout, wait_for=[r for r in args.wait_for.split(",") if r],
                          start_timeout_s=args.start_timeout, summary=args.summary)
    s = run_plant(opts, pm, site=args.site, building=args.building, **zenoh_options(args))
    short = {k: s[k] for k in ("slots", "complete", "fallback_slots", "device_errors", "read_errors", "stale",
                               "write_failures", "clipped", "timing_ms")}
    _print(short, args.json, None if args.json else
           f"cotwin plant: {s['slots']} slots of {s['total_slots']}, {len(s['fallback_slots'])} on fallback, "
           f"{sum(s['device_errors'].values())} device errors, {sum(s['write_failures'].values())} write failures, "
           f"stale {s['stale'] or 'none'}; overhead {s['timing_ms'].get('overhead_ms')} ms/slot (median)")
    return 0


def cmd_estimate(args) -> int:
    from .estimator_node import run_estimator

    ids = _buildings(args)
    out = run_estimator(site=args.site, building=args.building, estimator=args.estimator, scenario=args.scenario,
                        config_timeout_s=args.config_timeout, buildings=ids, model=args.model,
                        **zenoh_options(args))
    n = sum(o.get("estimates", 0) for o in out.values()) if ids else out["estimates"]
    _print(out, args.json, f"cotwin estimate: {n} estimates published")
    return 0


def cmd_control(args) -> int:
    from .controller_node import run_controller

    ids = _buildings(args)
    out = run_controller(site=args.site, building=args.building, controller=args.controller,
                         options=_controller_options(args), seed=args.seed, source=args.source,
                         scenario=args.scenario, estimate_wait_s=args.estimate_wait,
                         config_timeout_s=args.config_timeout, buildings=ids, model=args.model,
                         **zenoh_options(args))
    n = sum(o.get("commands", 0) for o in out.values()) if ids else out["commands"]
    _print(out, args.json, f"cotwin control: {n} commands published")
    return 0


def _say(text: str) -> None:
    """A line for the person at the terminal (stderr: stdout is the result)."""
    print(text, file=sys.stderr, flush=True)


def _live_stream(args):
    """The live stream the ``--serve`` options ask for (ports resolved: a taken port is an error here)."""
    from .recorder import LiveStream

    if not args.serve:
        return None
    return LiveStream(args.grpc_bind, args.grpc_port, not args.no_web, args.web_port)


def cmd_record(args) -> int:
    from .launcher import LOCAL_ENDPOINT
    from .recorder import run_recorder

    live = _live_stream(args)
    zo = zenoh_options(args)
    if (not zo["listen"] and not zo["connect"] and zo["mode"] in (None, "peer") and not zo["zenoh_file"]
            and not zo["secure"] and not os.environ.get("ZENOH_CONFIG")):
        # no endpoints, no configuration: join an open `cotwin run` on this machine (its launcher listens
        # there), now or when it starts
        zo["connect"], zo["listen"] = [LOCAL_ENDPOINT], [loopback_endpoint()]
        _say(f"cotwin record: joining the run on {LOCAL_ENDPOINT} (where `cotwin run` listens), now or when one "
             "starts; --connect ENDPOINT joins another")

    def ready(recorder) -> None:
        if live is not None:
            _say(live.describe())
        _say(f"cotwin record: recording site {args.site} into {recorder.path}; Ctrl-C to stop")

    out = run_recorder(path=args.out, site=args.site, live=live, on_ready=ready,
                       buildings=args.buildings.split(",") if args.buildings else None,
                       max_buildings=args.max_buildings, summary=args.summary, drain_s=args.drain_s, **zo)
    _print(out, args.json, f"cotwin record: {out['messages']} messages into {out['path']}")
    if not out["messages"]:  # said, and a failure: nothing of site args.site reached the recorder
        _say(f"cotwin record: no message of site {args.site!r} arrived (endpoints: listen {zo['listen']}, connect "
             f"{zo['connect']}); is a run going, on this site?")
        return 1
    return 0


def cmd_run(args) -> int:
    from .launcher import LOCAL_ENDPOINT, RunOptions, format_run, run

    opts = RunOptions(scenario=args.scenario, controller=args.controller, options=_controller_options(args),
                      days=args.days, seed=args.seed, record=args.record, no_record=args.no_record,
                      estimator=args.estimator, buildings=args.buildings, procs=args.procs, site=args.site,
                      listen=args.listen,
                      connect=args.connect, mode=args.mode or "peer", zenoh_file=args.zenoh_file, secure=args.secure,
                      router=args.router, codec=args.codec, clock=args.clock, speed=args.speed,
                      timeout_s=args.timeout, sensor_noise=not args.no_sensor_noise,
                      forecast_error=args.forecast_error, log_dir=args.log_dir, progress=not args.json,
                      serve=args.serve, model=args.model, grpc_port=args.grpc_port, grpc_bind=args.grpc_bind,
                      web=not args.no_web,
                      web_port=args.web_port,
                      serve_linger_s=args.serve_linger,
                      local_endpoint=None if args.local_endpoint == "none" else args.local_endpoint or LOCAL_ENDPOINT,
                      notify=_say)
    # a recorder that failed means a recording that may lack part of the run: not a success
    return _launch("run", run, opts, format_run, args.json,
                   ok=lambda r: bool(r.get("complete")) and "recorder" not in r.get("failed_processes", {}))


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def _launch(name: str, job, opts, fmt, as_json: bool, ok=lambda r: True) -> int:
    """Run a multi-process job: a process that could not start, or Ctrl-C (or SIGTERM), is a one-line
    message (the processes are stopped either way); the result prints as a table or JSON, as soon as
    the job hands it over (a live stream may stay up after that)."""
    shown: list[dict] = []

    def show(result: dict) -> None:
        if not shown:
            shown.append(result)
            print(json.dumps(result, default=str) if as_json else fmt(result), flush=True)

    if hasattr(opts, "on_result"):
        opts.on_result = show
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        result = job(opts)
    except RuntimeError as e:  # a process that could not start: its log tail says why
        print(f"cotwin {name}: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"cotwin {name}: interrupted; the processes were stopped", file=sys.stderr)
        return 130
    show(result)
    return 0 if ok(result) else 1


def cmd_inspect(args) -> int:
    from .inspect_rrd import format_inspection, inspect_recording

    out = inspect_recording(args.file)
    if args.json:
        print(json.dumps(out, default=str))
    else:
        print(format_inspection(out))
    if out["status"] != "complete":  # empty, truncated or incomplete: say so, and fail
        print(f"cotwin inspect: {args.file}: {out['status']}: {'; '.join(out['problems'])}", file=sys.stderr)
        return 1
    return 0


def cmd_replay(args) -> int:
    from .replay import ReplayOptions, format_replay, replay

    opts = ReplayOptions(path=args.file, speed=args.speed, timeout_s=args.timeout, record=args.record,
                         no_record=args.no_record, controller=args.controller, options=_controller_options(args),
                         seed=args.seed, estimator=args.estimator, launch=not args.external, site=args.site,
                         listen=args.listen, connect=args.connect, mode=args.mode or "peer", log_dir=args.log_dir,
                         scenario=args.scenario, zenoh_file=args.zenoh_file, secure=args.secure)
    return _launch("replay", replay, opts, format_replay, args.json)


def _buildings_arg(s) -> None:
    s.add_argument("--buildings", metavar="N|b1,b2,...",
                   help="serve several buildings from this one process: a count (b1..bN) or a list of ids "
                        "(instead of --building)")


# ---------------------------------------------------------------------------------------------
def _scenario_arg(s, required_default: str | None = "kolkata-summer") -> None:
    if required_default:
        s.add_argument("--scenario", default=required_default, help="shipped scenario name or path to a .toml")
    else:
        s.add_argument("--scenario", help="scenario of the plant model (default: ask the twin's config)")


def add_serve_args(s, linger: bool = False) -> None:
    """The live-view options (defined once: record and run)."""
    g = s.add_argument_group("live view")
    g.add_argument("--serve", action="store_true",
                   help="also stream the recording to Rerun viewers while it is written; prints what to open "
                        "(`rerun rerun+http://...` or the web viewer's address)")
    g.add_argument("--grpc-port", type=int,
                   help="port of the live stream (default 9876 if free, else any free port; 0: any free port; "
                        "a port given here must be free)")
    g.add_argument("--grpc-bind", default="127.0.0.1",
                   help="address the live stream binds to (0.0.0.0 for viewers on other machines)")
    g.add_argument("--web-port", type=int, help="port of the web viewer (default 9090 if free, else any free port)")
    g.add_argument("--no-web", action="store_true", help="do not host the web viewer")
    if linger:
        g.add_argument("--serve-linger", type=float, metavar="SECONDS",
                       help="after the run, keep the live stream up this long (default: until Ctrl-C)")


def add_subcommands(sub, add_controller_args) -> None:
    from controllers.registry import estimator_help, estimator_names

    from .launcher import DEFAULT_CONTROLLER, ESTIMATOR_CHOICES

    s = sub.add_parser("twin", help="the plant as a Zenoh process (measurements, forecasts, truth)")
    _scenario_arg(s)
    s.add_argument("--days", type=int, default=1)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--clock", choices=["lockstep", "realtime"], default="lockstep")
    s.add_argument("--speed", type=float, default=1.0, help="realtime clock: simulated seconds per wall second")
    s.add_argument("--timeout", type=float, default=10.0, help="longest wait for a slot's command [s]")
    s.add_argument("--absent-wait", type=float, default=0.2,
                   help="wait for a command while the controller's liveliness is gone [s]")
    s.add_argument("--horizon-slots", type=int, help="forecast horizon to publish [slots] (default: a day)")
    s.add_argument("--forecast-error", choices=["none", "low", "medium", "high"])
    s.add_argument("--no-sensor-noise", action="store_true", help="ignore the scenario's sensor errors")
    s.add_argument("--building-index", type=int, default=0, help="offsets the sensor seed in a fleet")
    s.add_argument("--wait-for", default="", help="roles to wait for before slot 0, e.g. controller,recorder")
    s.add_argument("--start-timeout", type=float, default=60.0)
    s.add_argument("--summary", help="write the summary JSON here at the end ({building} in the path: one file "
                                     "per building of a fleet twin)")
    s.add_argument("--out", help="write the trajectory (.csv or .parquet) here at the end")
    s.add_argument("--no-building-model", action="store_true",
                   help="answer config queries without the building's parameters (the zones' network, chiller, "
                        "fan), as a real building would: the estimator and controller then need --model")
    s.add_argument("--json", action="store_true")
    _add_map_args(s, "serve", "to serve the twin's points from, as devices (no Zenoh then)")
    _buildings_arg(s)
    add_zenoh_args(s)
    s.set_defaults(func=cmd_twin)

    s = sub.add_parser("plant", help="a building's BACnet/Modbus points in the twin's place on the Zenoh keys",
                       description="The plant adapter: reads the point map's devices each slot, publishes forecast "
                       "and measurement as the twin does, writes the controller's commands to the devices.")
    _add_map_args(s, "", "of the building")
    s.add_argument("--scenario", default="kolkata-summer",
                   help="the site's scenario: weather, prices, comfort band and dates (not the building's parameters)")
    s.add_argument("--days", type=int, default=1)
    s.add_argument("--clock", choices=["realtime", "lockstep"], default="realtime",
                   help="realtime (a building) or lockstep (the twin as a device: needs the map's sync points)")
    s.add_argument("--speed", type=float, default=1.0, help="realtime clock: simulated seconds per wall second")
    s.add_argument("--timeout", type=float, default=10.0, help="longest wait for a slot's command [s]")
    s.add_argument("--absent-wait", type=float, default=0.2,
                   help="wait for a command while the controller's liveliness is gone [s]")
    s.add_argument("--fallback", choices=["thermostat", "relinquish"],
                   help="no command in time: the twin's thermostat written to the devices, or give the points back "
                        "to the devices' own control (default: the map's adapter.fallback)")
    s.add_argument("--poll", type=float, default=60.0, help="realtime: meter polls within a slot, every [sim s]")
    s.add_argument("--sync-timeout", type=float, default=30.0, help="lockstep: longest wait for the device's slot [s]")
    s.add_argument("--horizon-slots", type=int, help="forecast horizon to publish [slots] (default: a day)")
    s.add_argument("--forecast-error", choices=["none", "low", "medium", "high"])
    s.add_argument("--wait-for", default="", help="roles to wait for before slot 0, e.g. controller,estimator")
    s.add_argument("--start-timeout", type=float, default=60.0)
    s.add_argument("--summary", help="write the summary JSON here at the end")
    s.add_argument("--json", action="store_true")
    add_zenoh_args(s)
    s.set_defaults(func=cmd_plant)

    s = sub.add_parser("estimate", help="Kalman estimator as a Zenoh process")
    _scenario_arg(s, None)
    s.add_argument("--estimator", choices=estimator_names(), default="kalman", help=estimator_help())
    s.add_argument("--config-timeout", type=float, default=60.0)
    s.add_argument("--model", help="model file (cotwin calibrate) to plan and estimate with instead of the plant's "
                                   "parameters (a plant that publishes no building model)")
    s.add_argument("--json", action="store_true")
    _buildings_arg(s)
    add_zenoh_args(s)
    s.set_defaults(func=cmd_estimate)

    s = sub.add_parser("control", help="a controller as a Zenoh process")
    _scenario_arg(s, None)
    s.add_argument("--controller", default="rule", help=controller_help())
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--source", choices=["measurement", "estimate"], default="estimate",
                   help="act on the estimator's estimate (default) or the raw measurement")
    s.add_argument("--estimate-wait", type=float, default=2.0, help="longest wait for a slot's estimate [s]")
    s.add_argument("--config-timeout", type=float, default=60.0)
    s.add_argument("--model", help="model file (cotwin calibrate) to plan and estimate with instead of the plant's "
                                   "parameters (a plant that publishes no building model)")
    s.add_argument("--json", action="store_true")
    add_controller_args(s)
    _buildings_arg(s)
    add_zenoh_args(s)
    s.set_defaults(func=cmd_control)

    s = sub.add_parser("record", help="record cotwin/** into a Rerun .rrd; --serve also streams it to viewers",
                       description="Record every message of a site into a Rerun recording. Without --listen or "
                       "--connect it joins a `cotwin run` on this machine (on tcp/127.0.0.1:7447).")
    s.add_argument("--out", help="path of the .rrd (default recordings/cotwin-<time>.rrd)")
    s.add_argument("--buildings", metavar="LIST",
                   help="record only these buildings (comma-separated ids); messages for others are counted, not kept")
    s.add_argument("--max-buildings", type=int, default=MAX_BUILDINGS,
                   help=f"without --buildings: record the first N buildings that show up (default {MAX_BUILDINGS})")
    s.add_argument("--summary", metavar="FILE", help="write the counts and counters as JSON here at the end")
    s.add_argument("--drain-s", type=float, default=DRAIN_S,
                   help=f"after a stop signal, empty the queue for at most this long; the rest is dropped and "
                        f"counted (default {DRAIN_S:g} s)")
    s.add_argument("--json", action="store_true")
    add_serve_args(s)
    add_zenoh_args(s, building=False)
    s.set_defaults(func=cmd_record)

    s = sub.add_parser("run", help="twin, estimator, controller and recorder as processes, lockstep to the end")
    _scenario_arg(s)
    s.add_argument("--controller", default=DEFAULT_CONTROLLER,
                   help=f"default {DEFAULT_CONTROLLER} (rule if that is not available); {controller_help()}")
    s.add_argument("--days", type=int, default=1)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--record", help="path of the .rrd (default recordings/run-<scenario>-<controller>-<time>.rrd)")
    s.add_argument("--no-record", action="store_true", help="run without a recorder")
    s.add_argument("--estimator", choices=ESTIMATOR_CHOICES, default="kalman",
                   help=f"{estimator_help()}; none: the controller acts on the raw measurement")
    s.add_argument("--buildings", type=int, default=1, help="number of buildings under the site")
    s.add_argument("--procs", type=int,
                   help="processes per role (twin, estimator, controller), each serving a share of the buildings "
                        "(default: one of each for the whole site; one per building in secure mode)")
    s.add_argument("--clock", choices=["lockstep", "realtime"], default="lockstep")
    s.add_argument("--speed", type=float, default=1.0)
    s.add_argument("--timeout", type=float, default=30.0, help="twin's longest wait for a command [s]")
    s.add_argument("--no-sensor-noise", action="store_true")
    s.add_argument("--forecast-error", choices=["none", "low", "medium", "high"])
    s.add_argument("--log-dir", help="keep the processes' logs here")
    s.add_argument("--router", action="store_true",
                   help="start a cotwin router and run every process as its client (--connect: where it connects)")
    s.add_argument("--model", help="model file (cotwin calibrate) the estimator and the controller are given "
                                   "instead of the plant's parameters (a plant that publishes no building model)")
    s.add_argument("--json", action="store_true")
    s.add_argument("--local-endpoint", metavar="ENDPOINT",
                   help="also listen here if it is free, so that processes started without endpoints on this "
                        "machine (e.g. `cotwin record`) join the run (default tcp/127.0.0.1:7447; 'none': do not)")
    add_serve_args(s, linger=True)
    add_controller_args(s)
    add_zenoh_args(s, building=False)
    s.set_defaults(func=cmd_run)

    s = sub.add_parser("inspect", help="what a .rrd recording holds, and the KPIs of its measurements",
                       description="Name the run (scenario, controller, estimator, dates), list the entities with "
                       "their row counts and the messages per key, check the layout's panels, recompute the KPIs. "
                       "Exits 1 for an empty, truncated or incomplete recording, 2 for an unreadable one.")
    s.add_argument("file")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_inspect)

    s = sub.add_parser("replay", help="publish a recording's measurements and forecasts again")
    s.add_argument("file")
    s.add_argument("--speed", type=float, help="pace: simulated seconds per wall second (default: lockstep)")
    s.add_argument("--timeout", type=float, default=30.0, help="lockstep: longest wait for a command [s]")
    s.add_argument("--record", help="record what the processes decide into this .rrd")
    s.add_argument("--no-record", action="store_true")
    s.add_argument("--controller", default="rule", help=controller_help())
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--estimator", choices=ESTIMATOR_CHOICES, default="none",
                   help=f"{estimator_help()}; none: the controller acts on the raw measurement")
    s.add_argument("--scenario", help="plant model for the estimator and controller (default: the recorded config)")
    s.add_argument("--external", action="store_true",
                   help="start no estimator, controller or recorder: only publish (bring your own processes)")
    s.add_argument("--log-dir")
    s.add_argument("--json", action="store_true")
    add_controller_args(s)
    add_zenoh_args(s, building=False)
    s.set_defaults(func=cmd_replay)

