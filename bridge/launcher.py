"""``cotwin run``: twin(s), estimator(s), controller(s) and the recorder as separate OS processes over
Zenoh on loopback, lockstep to the end; then a clean stop and the KPIs.

Topology: every process is a Zenoh peer with its own listen endpoint (``tcp/127.0.0.1:<free port>``)
and connects to the endpoints of every process started before it (the launcher's own session first),
so each pair of processes has one direct link; multicast scouting is off and no router is needed.
``--connect E`` makes every process also connect to E (a Zenoh router, or a peer on another machine);
``--listen E`` adds E to the launcher's own session so that processes elsewhere can join through it
(gossip then introduces them to the other peers; they need listen endpoints of their own).
``--mode client`` runs every process as a client of the router(s) given by ``--connect``; ``--router`` starts
a ``cotwin router`` first (on a free loopback port; it connects to ``--connect`` if given) and runs every
process as its client.

Secure mode (``--secure DIR``, a folder made by ``cotwin certs``): every link is mutual TLS (the endpoints
handed out are ``tls/127.0.0.1:<port>``), every process runs as the identity of its role and building, the
launcher's own session as ``monitor``, and each process enforces the site's access control.
The launcher's session also listens on :data:`LOCAL_ENDPOINT` (``tcp/127.0.0.1:7447``) when that port is
free and the run is open and peer-to-peer (``local_endpoint``; the command line's default), so that a
``cotwin record`` started on the same machine without endpoints joins the run.

Live view (``serve``): the recorder also streams the recording over gRPC, and hosts Rerun's web viewer;
the launcher picks the ports (Rerun's defaults 9876 and 9090 when free, any free ones otherwise, or the
ones asked for, which must be free), says where to point a viewer through ``notify``, and after the run
keeps the stream up for ``serve_linger_s`` seconds (None: until Ctrl-C) so that a viewer opened late
still gets the whole run.

Stop order: the twins end by themselves after the closing measurement; then the controllers and
estimators get SIGTERM (they undeclare their tokens and publish final diagnostics), then the recorder
(it drains its queue and closes the .rrd). The KPIs come from each twin's own trajectory (its summary).
"""

from __future__ import annotations

import json
import logging
import math
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from controllers.registry import OPTIONS, estimator_names

from .fleet import MAX_BUILDINGS
from .keys import parse_key
from .messages import Diagnostics, MessageError, decode
from .session import DEFAULT_SITE, loopback_endpoint, zenoh_config

__all__ = ["DEFAULT_CONTROLLER", "FALLBACK_CONTROLLER", "RunOptions", "run", "format_run", "resolve_controller",
           "Proc", "stop_processes", "LOCAL_ENDPOINT", "local_listen"]

log = logging.getLogger("cotwin.run")

#: The controller ``cotwin run`` uses when none is named (the issue's choice: the economic MPC).
DEFAULT_CONTROLLER = "mpc"
#: Used instead of the default when the default cannot be built here (with a message saying so).
FALLBACK_CONTROLLER = "rule"
#: the registry's estimators, or none (the controller acts on the raw measurement)
ESTIMATOR_CHOICES = (*estimator_names(), "none")
#: where a run on this machine can be joined by processes started without endpoints (Zenoh's usual port)
LOCAL_ENDPOINT = "tcp/127.0.0.1:7447"


@dataclass
class RunOptions:
    scenario: str = "kolkata-summer"
    controller: str = DEFAULT_CONTROLLER
    options: dict = field(default_factory=dict)
    days: int = 1
    seed: int = 0
    record: str | None = None
    no_record: bool = False
    estimator: str = "kalman"
    buildings: int = 1
    procs: int | None = None
    """Processes per role (twin, estimator, controller), each serving a share of the buildings; None: one of
    each for the whole site (in secure mode, where a process holds one building's certificate: one per
    building)."""
    site: str = DEFAULT_SITE
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    mode: str = "peer"
    zenoh_file: str | None = None
    """A Zenoh configuration file every process (and the launcher) opens its session with."""
    secure: str | None = None
    """A ``cotwin certs`` folder: mutual TLS and access control for every process."""
    router: bool = False
    """Start a ``cotwin router`` and run every process as its client."""
    codec: str = "json"
    """How every process publishes numeric arrays: json lists or compact packed arrays."""
    clock: str = "lockstep"
    speed: float = 1.0
    timeout_s: float = 30.0
    absent_wait_s: float = 0.2
    sensor_noise: bool = True
    forecast_error: str | None = None
    log_dir: str | None = None
    progress: bool = False
    serve: bool = False
    """The recorder also streams to live viewers (needs a recorder)."""
    grpc_port: int | None = None
    """Port of the live stream: None: 9876 if free, else any free one; 0: any free one."""
    grpc_bind: str = "127.0.0.1"
    """Address the live stream binds to (0.0.0.0 for viewers on other machines)."""
    web: bool = True
    """With ``serve``, also host Rerun's web viewer."""
    web_port: int | None = None
    serve_linger_s: float | None = 0.0
    """With ``serve``: keep the stream up this long after the run (None: until Ctrl-C). [s]"""
    local_endpoint: str | None = None
    """Also listen here if it is free (the command line passes :data:`LOCAL_ENDPOINT`)."""
    notify: Callable[[str], None] | None = None
    """Messages for the person at the terminal (where to point a viewer); default: the log."""
    on_result: Callable[[dict], None] | None = None
    """Called with the result as soon as the run is over (before the live stream lingers)."""
    start_timeout_s: float = 90.0
    verbose: bool = True
    """Children log at INFO level into their log files."""
    keep_samples: bool = False
    """Keep the twins' per-slot latency samples in the result (benchmarks)."""
    model: str | None = None
    """A model file (``cotwin calibrate``) the estimator and the controller are given instead of the plant's."""

    def __post_init__(self) -> None:
        if self.estimator not in ESTIMATOR_CHOICES:
            raise ValueError(f"estimator must be one of {ESTIMATOR_CHOICES}, got {self.estimator!r}")
        if not 1 <= self.buildings <= MAX_BUILDINGS:
            raise ValueError(f"buildings must be in 1..{MAX_BUILDINGS}, got {self.buildings}")
        if self.procs is not None and not 1 <= self.procs <= self.buildings:
            raise ValueError(f"procs must be in 1..{self.buildings} (the buildings), got {self.procs}")
        if self.secure and self.procs not in (None, self.buildings):
            raise ValueError(f"secure mode runs a process per building (each holds its building's certificate): "
                             f"drop --procs {self.procs} or make it {self.buildings}")
        if self.days < 1:
            raise ValueError(f"days must be >= 1, got {self.days}")
        if self.mode not in ("peer", "client"):
            raise ValueError(f"mode must be peer or client, got {self.mode!r}")
        if self.router and self.mode == "client":
            raise ValueError("--router starts a router and makes every process its client: drop --mode client "
                             "(--connect then names where the router itself connects)")
        if self.mode == "client" and not self.connect:
            raise ValueError("--mode client needs --connect with the router's endpoint")
        if self.serve and self.no_record:
            raise ValueError("--serve streams what the recorder records: it cannot go with --no-record")
        if self.serve_linger_s is not None and not (self.serve_linger_s >= 0 and math.isfinite(self.serve_linger_s)):
            raise ValueError(f"serve_linger_s must be >= 0 or None (until Ctrl-C), got {self.serve_linger_s!r}")


def local_listen(endpoint: str | None) -> list[str]:
    """``[endpoint]`` if its TCP port is free on this machine, else ``[]`` (a log line says why)."""
    if not endpoint:
        return []
    from .recorder import _port_free

    try:
        host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
        free = _port_free(host, int(port))
    except (ValueError, IndexError, OSError) as e:
        raise ValueError(f"local endpoint must look like tcp/127.0.0.1:7447, got {endpoint!r} ({e})") from None
    if not free:
        log.info("run: %s is taken (another run, or a Zenoh router): processes started without endpoints will not "
                 "join this run", endpoint)
        return []
    return [endpoint]


def resolve_controller(name: str, options: dict, params=None) -> tuple[str, int | None, str | None]:
    """(controller name to use, its forecast horizon in slots of ``params`` (None without them), a note if
    the default was replaced)."""
    from .controller_node import build_controller as make_controller

    def slots(ctrl) -> int | None:
        if params is None:
            return None
        return int(ctrl.forecast_slots(params)) if hasattr(ctrl, "forecast_slots") else params.slots_per_day

    try:
        ctrl = make_controller(name, **options)
        return name, slots(ctrl), None
    except ValueError as e:
        if name != DEFAULT_CONTROLLER or not str(e).startswith("unknown controller"):
            raise
        note = (f"controller {name!r} is not available in this installation ({e}); "
                f"running {FALLBACK_CONTROLLER!r} instead")
        log.warning("run: %s", note)
        ctrl = make_controller(FALLBACK_CONTROLLER)
        return FALLBACK_CONTROLLER, slots(ctrl), note


class Proc:
    """One child process: ``python -m bridge.cli <argv>`` with its output in a log file."""

    def __init__(self, role: str, building: str | None, argv: list[str], log_dir: Path, verbose: bool = True):
        self.role, self.building = role, building
        self.name = role if building is None else f"{role}-{building}"
        self.log_path = log_dir / f"{self.name}.log"
        self.out_path = log_dir / f"{self.name}.out"
        # -X faulthandler: a child killed by a signal (a fault in native code) leaves its Python stack in its log
        cmd = [sys.executable, "-X", "faulthandler", "-m", "bridge.cli"] + (["-v"] if verbose else []) + argv
        self.cmd = cmd
        self.endpoint: str | None = None  # where a router child listens
        self._log = open(self.log_path, "w")  # noqa: SIM115 - closed in wait()
        self._out = open(self.out_path, "w")  # noqa: SIM115
        self.popen = subprocess.Popen(cmd, stdout=self._out, stderr=self._log, stdin=subprocess.DEVNULL)

    @property
    def pid(self) -> int:
        return self.popen.pid

    def poll(self):
        return self.popen.poll()

    def terminate(self) -> None:
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGTERM)

    def wait(self, timeout: float) -> int | None:
        try:
            rc = self.popen.wait(timeout)
        except subprocess.TimeoutExpired:
            log.warning("run: %s (pid %d) did not stop within %.0f s: killing it", self.name, self.pid, timeout)
            self.popen.kill()
            rc = self.popen.wait(5)
        self._log.close()
        self._out.close()
        return rc

    def log_tail(self, lines: int = 15) -> str:
        try:
            return "\n".join(self.log_path.read_text().splitlines()[-lines:])
        except OSError:
            return ""


def stop_processes(procs: list[Proc], timeout: float = 10.0) -> dict[str, int | None]:
    for p in procs:
        p.terminate()
    return {p.name: p.wait(timeout) for p in procs}


def _zenoh_argv(listen: list[str], connect: list[str], mode: str, site: str, building: str | None,
                codec: str = "json", zenoh_file: str | None = None, secure: str | None = None) -> list[str]:
    argv = ["--site", site, "--mode", mode, "--codec", codec]
    if building is not None:
        argv += ["--building", building]
    if zenoh_file:
        argv += ["--zenoh-config", str(zenoh_file)]
    if secure:
        argv += ["--secure", str(secure)]
    for ep in listen:
        argv += ["--listen", ep]
    for ep in connect:
        argv += ["--connect", ep]
    return argv


def _controller_argv(options: dict) -> list[str]:
    """Controller options as the flags of ``cotwin control`` (:data:`controllers.registry.OPTIONS`)."""
    argv = []
    for k, v in options.items():
        if k not in OPTIONS:
            raise ValueError(f"controller option {k!r} cannot be passed to a controller process; "
                             f"known: {', '.join(OPTIONS)}")
        argv += [f"--{OPTIONS[k].flag}", str(v)]
    return argv


class _Watcher:
    """The launcher's own Zenoh session: progress from the twins, last diagnostics of every process."""

    def __init__(self, session, site: str, total: int, progress: bool):
        self.latest: dict[str, dict] = {}
        self.final: set[str] = set()
        self.rejected = 0
        self.total = total
        self.done_slots: dict[str, int] = {}
        self.bar = None
        if progress and sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc="cotwin run", unit="slot", file=sys.stderr, leave=False,
                            dynamic_ncols=True)
        self.sub = session.declare_subscriber(f"cotwin/{site}/*/diagnostics/*", self._cb)

    def _cb(self, sample) -> None:
        key = str(sample.key_expr)
        info = parse_key(key)
        if info is None:  # a key expression with wildcards, or not a cotwin key
            self.rejected += 1
            return
        try:
            msg = decode(sample.payload.to_bytes(), kind="diagnostics", site=info.site, building=info.building)
        except MessageError:
            self.rejected += 1
            return
        assert isinstance(msg, Diagnostics)
        name = f"{msg.role}/{msg.building}"
        if name in self.final and not msg.data.get("final"):
            return  # a process's closing diagnostics are its last word: nothing older replaces them
        self.latest[name] = msg.data
        if msg.data.get("final"):
            self.final.add(name)
        if msg.role == "twin":
            self.done_slots[msg.building] = msg.slot + 1
            if self.bar is not None:
                self.bar.n = sum(self.done_slots.values())
                self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        try:
            self.sub.undeclare()
        except Exception:  # noqa: BLE001
            pass


class Mesh:
    """Hands out endpoints: each new process listens on a fresh loopback port and connects to every
    process started before it (plus the user's ``--connect``); in client mode only to the routers."""

    def __init__(self, mode: str, connect: list[str], codec: str = "json", zenoh_file: str | None = None,
                 secure: str | None = None):
        self.mode = mode
        self.codec = codec
        self.extra = list(connect)
        self.listening: list[str] = []
        self.zenoh_file = zenoh_file
        self.secure = secure
        self.protocol = "tls" if secure else "tcp"

    def endpoints(self) -> tuple[list[str], list[str]]:
        if self.mode != "peer":
            return [], list(self.extra)
        mine = loopback_endpoint(protocol=self.protocol)
        earlier = list(self.listening) + self.extra
        self.listening.append(mine)
        return [mine], earlier

    def argv(self, listen: list[str], connect: list[str], site: str, building: str | None) -> list[str]:
        """The Zenoh options of one child process."""
        return _zenoh_argv(listen, connect, self.mode, site, building, self.codec, self.zenoh_file, self.secure)


def split_buildings(buildings: list[str], procs: int) -> list[list[str]]:
    """``buildings`` in ``procs`` consecutive groups of (nearly) equal size: the share of each process."""
    n, k = len(buildings), max(1, min(procs, len(buildings)))
    cuts = [round(i * n / k) for i in range(k + 1)]
    return [buildings[cuts[i]:cuts[i + 1]] for i in range(k)]


def _group_argv(group: list[str]) -> tuple[str, list[str]]:
    """(name of the process, its building options): ``--building b`` for one, ``--buildings b1,...`` for more."""
    if len(group) == 1:
        return group[0], ["--building", group[0]]
    name = group[0] if len(group) == 1 else f"{group[0]}-{group[-1]}"
    return name, ["--buildings", ",".join(group)]


def start_helpers(mesh: Mesh, *, site: str, buildings: list[str], record: Path | None, serve, estimator: str,
                  controller: str | None, seed: int, ctrl_argv: list[str], scenario: str | None, log_dir: Path,
                  verbose: bool, groups: list[list[str]] | None = None, model: str | None = None) -> list[Proc]:
    """Recorder (serving the live stream ``serve``, a :class:`bridge.recorder.LiveStream`, if given), then an
    estimator (unless ``none``) and a controller (unless None) per group of buildings (``groups``; default: a
    group per building)."""
    procs = []
    scen = ["--scenario", scenario] if scenario else []
    if model is not None:
        scen += ["--model", str(Path(model).resolve())]
    if record is not None:
        ls, cn = mesh.endpoints()
        argv = ["record", "--out", str(record), "--buildings", ",".join(buildings), "--drain-s", str(RUN_DRAIN_S),
                "--summary", str(log_dir / "summary-recorder.json")] + (serve.argv() if serve else [])
        zargs = mesh.argv(ls, cn, site, None)
        procs.append(Proc("recorder", None, argv + zargs, log_dir, verbose))
    for group in groups or [[b] for b in buildings]:
        name, bargs = _group_argv(group)
        if estimator != "none":
            ls, cn = mesh.endpoints()
            argv = ["estimate", "--estimator", estimator] + scen
            zargs = mesh.argv(ls, cn, site, None) + bargs
            procs.append(Proc("estimator", name, argv + zargs, log_dir, verbose))
        if controller is not None:
            ls, cn = mesh.endpoints()
            argv = ["control", "--controller", controller, "--seed", str(seed),
                    "--source", "measurement" if estimator == "none" else "estimate"] + ctrl_argv + scen
            zargs = mesh.argv(ls, cn, site, None) + bargs
            procs.append(Proc("controller", name, argv + zargs, log_dir, verbose))
    return procs


def exit_text(rc: int | None) -> str:
    """``exited with 1``; for a child killed by a signal, ``exited with -11 (SIGSEGV)``."""
    if rc is not None and rc < 0:
        try:
            return f"exited with {rc} ({signal.Signals(-rc).name})"
        except ValueError:
            pass
    return f"exited with {rc}"


def _died(p: Proc, rc: int | None) -> str:
    """What a child's early death says: how it ended and the end of its log (longer after a signal: the
    Python stack faulthandler wrote there)."""
    return f"{p.name} {exit_text(rc)} before the run started:\n{p.log_tail(60 if rc is not None and rc < 0 else 15)}"


def watch_startup(helpers: list[Proc], mains: list[Proc], started, reported: set[str]) -> None:
    """Raise if a helper died before the run started (``started()`` true); log it afterwards."""
    for p in helpers:
        rc = p.poll()
        if rc is None or p.name in reported:
            continue
        reported.add(p.name)
        if not started():
            raise RuntimeError(_died(p, rc))
        log.warning("run: %s %s during the run", p.name, exit_text(rc))
    for p in mains:
        rc = p.poll()
        if rc not in (None, 0) and p.name not in reported and not started():
            reported.add(p.name)
            raise RuntimeError(_died(p, rc))


#: how long the run's own recorder may empty its queue after the run (its messages are the run's, so
#: worth the wait: a recorder starved of CPU on a loaded machine was 3,900 messages behind at the end of a
#: 21-day lockstep run, and 30 s lost them; a recorder's own default, for a site's traffic, is 2 s) [s]
RUN_DRAIN_S = 600.0


def stop_helpers(helpers: list[Proc], recorder: bool = True) -> dict[str, int | None]:
    """Controllers and estimators first, then (after their last diagnostics are out) the recorder, unless
    ``recorder`` is False (it goes on serving the live stream)."""
    rcs = stop_processes([p for p in helpers if p.role != "recorder"])
    recorders = [p for p in helpers if p.role == "recorder"]
    if recorders and recorder:
        time.sleep(0.3)
        rcs.update(stop_processes(recorders, timeout=RUN_DRAIN_S + 30))
    return rcs


def start_router(site: str, listen: list[str], connect: list[str], log_dir: Path, verbose: bool,
                 zenoh_file: str | None, secure: str | None, timeout_s: float) -> Proc:
    """A ``cotwin router`` child on a free loopback port (plus ``listen``), connected to ``connect``; returns
    once it accepts connections (its ``endpoint`` attribute is where to connect)."""
    endpoint = loopback_endpoint(protocol="tls" if secure else "tcp")
    argv = ["router"]
    for ep in [endpoint] + listen:
        argv += ["--listen", ep]
    for ep in connect:
        argv += ["--connect", ep]
    argv += ["--site", site] + (["--zenoh-config", str(zenoh_file)] if zenoh_file else []) + \
        (["--secure", str(secure)] if secure else [])
    proc = Proc("router", None, argv, log_dir, verbose)
    proc.endpoint = endpoint
    port = int(endpoint.rsplit(":", 1)[1])
    deadline = time.monotonic() + timeout_s
    while True:
        rc = proc.poll()
        if rc is not None:
            raise RuntimeError(f"router exited with {rc} before the run started:\n{proc.log_tail()}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return proc
        except OSError:
            if time.monotonic() > deadline:
                proc.terminate()
                proc.wait(5)
                raise RuntimeError(f"the router did not listen on {endpoint} within {timeout_s:.0f} s:\n"
                                   f"{proc.log_tail()}") from None
            time.sleep(0.05)


def run(opts: RunOptions) -> dict:
    """Start the processes, run lockstep to the end, stop them; the KPIs and where things are."""
    import zenoh

    from twin.scenario import load_scenario
    from twin.sim import run_dates

    t_launch = time.time()
    sc = load_scenario(opts.scenario)
    dates = run_dates(sc, opts.days)  # checks days against the scenario
    controller, horizon, note = resolve_controller(opts.controller, dict(opts.options), sc.params)
    ctrl_argv = _controller_argv(opts.options)
    buildings = [f"b{i + 1}" for i in range(opts.buildings)]
    groups = split_buildings(buildings, opts.procs or (len(buildings) if opts.secure else 1))
    record = None
    if not opts.no_record:
        from .recorder import default_recording_path

        record = Path(opts.record) if opts.record else default_recording_path(f"run-{sc.name}-{controller}")
        if record.suffix != ".rrd":
            raise ValueError(f"--record must end in .rrd, got {str(record)!r}")
    keep_logs = opts.log_dir is not None
    log_dir = Path(opts.log_dir) if keep_logs else Path(tempfile.mkdtemp(prefix="cotwin-run-"))
    log_dir.mkdir(parents=True, exist_ok=True)
    result: dict = {"scenario": sc.name, "controller": controller, "controller_requested": opts.controller,
                    "estimator": opts.estimator, "days": opts.days, "seed": opts.seed, "site": opts.site,
                    "dates": [d.isoformat() for d in dates], "recording": str(record) if record else None,
                    "buildings": {}, "complete": False}
    if note:
        result["note"] = note
    if opts.secure:
        from .security import check_site

        check_site(opts.secure, opts.site, buildings)
    notify = opts.notify or (lambda text: log.warning("%s", text))
    live = None
    if opts.serve:
        from .recorder import LiveStream

        live = LiveStream(opts.grpc_bind, opts.grpc_port, opts.web, opts.web_port)  # a taken port fails here
        result["live"] = live.urls
    procs: list[Proc] = []
    session = watcher = None
    try:
        if opts.router:  # every process (and this one) a client of a router of our own
            router = start_router(opts.site, list(opts.listen), list(opts.connect), log_dir, opts.verbose,
                                  opts.zenoh_file, opts.secure, opts.start_timeout_s)
            procs.append(router)
            result["router"] = router.endpoint
            mesh = Mesh("client", [router.endpoint], opts.codec, opts.zenoh_file, opts.secure)
            extra_listen = []
        else:
            mesh = Mesh(opts.mode, opts.connect, opts.codec, opts.zenoh_file, opts.secure)
            extra_listen = list(opts.listen)
        my_listen, my_connect = mesh.endpoints()
        # the well-known local endpoint, for a `cotwin record` without endpoints (an open peer-to-peer run only:
        # a secure run's links are all TLS, a router run's processes join through the router)
        local = local_listen(opts.local_endpoint) if mesh.mode == "peer" and not opts.secure and not opts.router \
            else []
        if local:
            result["local_endpoint"] = local[0]
        session = zenoh.open(zenoh_config(my_listen + extra_listen + local, my_connect, mesh.mode,
                                          zenoh_file=opts.zenoh_file, secure=opts.secure, role="monitor",
                                          site=opts.site))
        watcher = _Watcher(session, opts.site, len(dates) * sc.params.slots_per_day * len(buildings), opts.progress)
        helpers = start_helpers(mesh, site=opts.site, buildings=buildings, record=record, serve=live,
                                estimator=opts.estimator, controller=controller, seed=opts.seed,
                                ctrl_argv=ctrl_argv, scenario=None, log_dir=log_dir, verbose=opts.verbose,
                                groups=groups, model=opts.model)
        procs.extend(helpers)
        if live is not None:  # say where to look once the stream is there
            _wait_for_stream(live, [p for p in helpers if p.role == "recorder"])
            notify(live.describe())
        twins: dict[str, Proc] = {}
        wait_for = ["controller"] + (["estimator"] if opts.estimator != "none" else []) + \
            (["recorder"] if record is not None else [])
        first_index = 0
        for group in groups:
            name, bargs = _group_argv(group)
            ls, cn = mesh.endpoints()
            argv = ["twin", "--scenario", opts.scenario, "--days", str(opts.days), "--seed", str(opts.seed),
                    "--clock", opts.clock, "--speed", str(opts.speed), "--timeout", str(opts.timeout_s),
                    "--absent-wait", str(opts.absent_wait_s), "--horizon-slots", str(horizon),
                    "--building-index", str(first_index), "--wait-for", ",".join(wait_for),
                    "--start-timeout", str(opts.start_timeout_s),
                    "--summary", str(log_dir / f"summary-{'{building}' if len(group) > 1 else name}.json")]
            if not opts.sensor_noise:
                argv.append("--no-sensor-noise")
            if opts.model is not None:  # the estimator and controller get the model file, never the plant's
                argv.append("--no-building-model")
            if opts.forecast_error:
                argv += ["--forecast-error", opts.forecast_error]
            zargs = mesh.argv(ls, cn, opts.site, None) + bargs
            proc = Proc("twin", name, argv + zargs, log_dir, opts.verbose)
            procs.append(proc)
            for b in group:
                twins[b] = proc
            first_index += len(group)
        log.info("run: %d processes, logs in %s", len(procs), log_dir)

        # the twins run to the end by themselves; a helper that dies before they start is fatal
        reported: set[str] = set()
        twin_procs = list(dict.fromkeys(twins.values()))
        while any(p.poll() is None for p in twin_procs):
            watch_startup(helpers, twin_procs, lambda: bool(watcher.done_slots), reported)
            time.sleep(0.05)
        proc_rc = {p.name: p.wait(5) for p in twin_procs}
        twin_rc = {b: proc_rc[p.name] for b, p in twins.items()}
        linger = live is not None and opts.serve_linger_s != 0
        rcs = stop_helpers(helpers, recorder=not linger)
        rcs.update(proc_rc)
        if opts.router:
            rcs.update(stop_processes([router]))
        result["exit_codes"] = rcs
        complete = True
        for b, p in twins.items():
            path = log_dir / f"summary-{b}.json"
            if twin_rc[b] != 0 or not path.exists():
                complete = False
                result["buildings"][b] = {"error": f"twin {b} exited with {twin_rc[b]}", "log": p.log_tail()}
                continue
            s = json.loads(path.read_text())
            if not opts.keep_samples:
                s.pop("latency_samples_ms", None)
                s.pop("transport_samples_ms", None)
                s.pop("slot_wall_samples_ms", None)
            result["buildings"][b] = s
            complete &= bool(s.get("complete"))
        result["complete"] = complete
        first = result["buildings"].get(buildings[0], {})
        result["kpis"] = first.get("kpis", {})
        starts = [s["t_start_epoch"] for s in result["buildings"].values() if s.get("t_start_epoch")]
        result["timing"] = {"startup_s": (min(starts) if starts else t_launch) - t_launch,
                            "loop_s": max((s.get("loop_s", 0.0) for s in result["buildings"].values()), default=0.0),
                            "total_s": time.time() - t_launch}
        result["diagnostics"] = {k: {"counters": v.get("counters"), "dropped": v.get("dropped"),
                                     **{n: x for n, x in v.items() if type(x) in (int, float, bool)}}
                                 for k, v in watcher.latest.items()}
        result["launcher_rejected"] = watcher.rejected
        rec_summary = log_dir / "summary-recorder.json"
        if rec_summary.exists():
            rec = json.loads(rec_summary.read_text())
            result["recorder"] = {k: rec.get(k) for k in ("messages", "dropped", "dropped_at_exit", "counters")}
            result["recording_complete"] = not rec.get("dropped_at_exit")
        failed = {k: rc for k, rc in rcs.items() if rc not in (0, None)}
        if failed:
            result["failed_processes"] = failed
        if failed or not complete:
            result["logs"] = str(log_dir)
            keep_logs = True
        if linger:
            _linger(opts, live, result, notify)
            recorders = [p for p in helpers if p.role == "recorder"]
            rcs.update(stop_processes(recorders, timeout=RUN_DRAIN_S + 30))
            failed = {k: rc for k, rc in rcs.items() if rc not in (0, None)}
            if failed:
                result["failed_processes"] = failed
                result["logs"] = str(log_dir)
                keep_logs = True
        return result
    except BaseException:
        keep_logs = True
        log.error("run: logs of the processes are in %s", log_dir)
        raise
    finally:
        if watcher is not None:
            watcher.close()
        leftover = [p for p in procs if p.poll() is None]
        if leftover:
            stop_processes(leftover, timeout=5)
        if session is not None:
            session.close()
        if not keep_logs:
            shutil.rmtree(log_dir, ignore_errors=True)


def _wait_for_stream(live, recorders: list[Proc], timeout_s: float = 120.0) -> None:
    """Until the recorder's live stream accepts connections; its death or silence is an error."""
    from .recorder import _wait_listening

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for p in recorders:
            if p.poll() is not None:
                raise RuntimeError(f"{p.name} exited with {p.poll()} before its live stream was up:\n{p.log_tail()}")
        if _wait_listening(live.grpc_bind, live.grpc_port, timeout_s=0.5):
            return
    raise RuntimeError(f"the live stream did not come up on {live.grpc_bind}:{live.grpc_port} within "
                       f"{timeout_s:.0f} s")


def _linger(opts: RunOptions, live, result: dict, notify) -> None:
    """The run is over: hand the result over, keep the live stream up (Ctrl-C or the linger time ends it)."""
    if opts.on_result is not None:
        opts.on_result(result)
    until = "until Ctrl-C" if opts.serve_linger_s is None else f"for {opts.serve_linger_s:g} s"
    notify(f"the run is over; the live stream stays up {until}: {live.urls['native']}")
    try:
        if opts.serve_linger_s is None:
            while True:
                time.sleep(3600)
        else:
            time.sleep(opts.serve_linger_s)
    except KeyboardInterrupt:
        log.info("run: interrupted while the live stream lingered: stopping")


def format_run(result: dict) -> str:
    from twin.kpi import format_kpi_table

    lines = []
    if result.get("note"):
        lines.append(f"note: {result['note']}")
    kpis = {b: s["kpis"] for b, s in result["buildings"].items() if isinstance(s, dict) and s.get("kpis")}
    title = (f"cotwin run: scenario {result['scenario']}, controller {result['controller']}, estimator "
             f"{result['estimator']}, {result['days']} day(s) from {result['dates'][0]}, seed {result['seed']}")
    if kpis:
        lines.append(format_kpi_table(kpis if len(kpis) > 1 else next(iter(kpis.values())), title))
    else:
        lines.append(title)
    for b, s in result["buildings"].items():
        if "error" in s:
            lines.append(f"\n{b}: {s['error']}\n{s.get('log', '')}")
            continue
        lat = s.get("latency_ms", {})
        fb = s.get("fallback_slots", [])
        lat_txt = (f"command latency p50 {lat['p50']:.2f} ms, p99 {lat['p99']:.2f} ms"
                   if lat.get("p50") is not None else "no commands")
        lines.append(f"\n{b}: {s['slots']} slots, {len(fb)} on fallback, {lat_txt}")
    t = result.get("timing", {})
    if t:
        lines.append(f"start-up {t['startup_s']:.1f} s, loop {t['loop_s']:.1f} s, total {t['total_s']:.1f} s")
    if result.get("recording"):
        lines.append(f"recording: {result['recording']}")
        lost = (result.get("recorder") or {}).get("dropped_at_exit") or 0
        if lost:
            lines.append(f"the recording is incomplete: {lost} message(s) still queued when the recorder stopped "
                         "were dropped (counted in its summary)")
    if result.get("live"):
        lines.append(f"live view: {result['live']['native']}")
    if result.get("logs"):
        lines.append(f"logs: {result['logs']}")
    if not result.get("complete"):
        lines.append("the run did not complete")
    return "\n".join(lines)
