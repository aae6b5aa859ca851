"""``cotwin replay``: publish a recording's measurements and forecasts again, on the same keys, so that any
estimator and controller can run against recorded data (from the twin or from hardware).

The replay plays the plant's part: for each recorded slot, in order, it publishes the exact recorded
payloads -- forecast, measurement, truth (if recorded) -- then, by default (lockstep), waits for the
command of that slot from every building's controller (at most ``timeout_s``; not at all while no
controller is alive), or, with ``speed``, holds each slot for ``slot_s / speed`` seconds of wall time.
It answers ``config`` queries with the recorded config, so estimators and controllers started without
``--scenario`` find the scenario as they would with a live twin.

Unless ``launch`` is off (``--external``), it starts an estimator (``--estimator``, default none), a
controller and a recorder itself, like ``cotwin run`` does, and the new recording holds what they
decided. The replay is open loop: the recorded plant does not react to the new commands. The result
compares the new commands with the recorded ones, slot by slot.
"""

from __future__ import annotations

import json
import logging
import math
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from .inspect_rrd import read_recording
from .keys import Keys, parse_key
from .launcher import Mesh, _controller_argv, resolve_controller, start_helpers, stop_helpers, stop_processes
from .messages import SCHEMA_VERSION, CommandMsg, MessageError, decode, encode
from .session import Inbox, Liveliness, StopFlag, zenoh_config

__all__ = ["ReplayOptions", "replay", "format_replay", "compare_commands"]

log = logging.getLogger("cotwin.replay")


@dataclass
class ReplayOptions:
    path: str
    speed: float | None = None
    """None: lockstep (wait for each slot's commands); else simulated seconds per wall second."""
    timeout_s: float = 30.0
    absent_wait_s: float = 0.2
    record: str | None = None
    no_record: bool = False
    controller: str = "rule"
    options: dict = field(default_factory=dict)
    seed: int = 0
    estimator: str = "none"
    launch: bool = True
    truth: bool = True
    """Publish the recorded truth too (lets the new recording judge an estimator)."""
    site: str | None = None
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    mode: str = "peer"
    zenoh_file: str | None = None
    """A Zenoh configuration file for the replay's session and the processes it starts."""
    secure: str | None = None
    """A ``cotwin certs`` folder: the replay runs as ``replay.<site>``, its processes as their identities."""
    log_dir: str | None = None
    start_timeout_s: float = 90.0
    verbose: bool = True
    scenario: str | None = None
    """Scenario for the estimator and controller when the recording holds no config."""

    def __post_init__(self) -> None:
        if self.speed is not None and not (self.speed > 0 and math.isfinite(self.speed)):
            raise ValueError(f"speed must be > 0, got {self.speed!r}")
        if self.estimator not in ("kalman", "passthrough", "none"):
            raise ValueError(f"estimator must be kalman, passthrough or none, got {self.estimator!r}")


def compare_commands(old: dict[int, CommandMsg], new: dict[int, CommandMsg]) -> dict:
    """Slot by slot: how many commands match exactly, and the largest difference."""
    both = sorted(set(old) & set(new))
    equal, worst, equal_same_source, source_differs = 0, 0.0, 0, []
    for k in both:
        a, b = old[k], new[k]
        d = max([abs(x - y) for x, y in zip(a.flow_kg_s, b.flow_kg_s, strict=True)] +
                [abs(a.battery_kw - b.battery_kw), abs(a.dg_kw - b.dg_kw)])
        worst = max(worst, d)
        equal += d == 0.0
        if a.source == b.source:  # both from an estimate, or both from the readings
            equal_same_source += d == 0.0
        else:
            source_differs.append(k)
    return {"compared": len(both), "equal": equal, "max_abs_diff": worst, "missing": sorted(set(old) - set(new)),
            "same_source": len(both) - len(source_differs), "equal_same_source": equal_same_source,
            "source_differs": source_differs}


def replay(opts: ReplayOptions) -> dict:
    rec = read_recording(opts.path)
    prefixes = rec.buildings
    if not prefixes:
        raise ValueError(f"{opts.path!r} holds no measurements to replay")
    sites = {p.split("/")[1] for p in prefixes}
    if len(sites) != 1:
        raise ValueError(f"{opts.path!r} holds several sites {sorted(sites)}; replay one at a time")
    site = sites.pop()
    if opts.site and opts.site != site:
        raise ValueError(f"the recording is of site {site!r}, not {opts.site!r} (replay uses the recorded keys)")
    keys = {p: Keys(site, p.split("/")[2]) for p in prefixes}
    # slot -> prefix -> [(key, payload)] in publishing order
    plan: dict[int, dict[str, list[tuple[str, bytes]]]] = {}
    finals: dict[str, set[int]] = {p: set() for p in prefixes}
    slot_s = None  # from the recorded measurements
    kinds = ("forecast", "measurement", "truth") if opts.truth else ("forecast", "measurement")
    for p in prefixes:
        cfg = rec.config(p)
        n = len(cfg.zone_names) if cfg is not None else None
        for kind in kinds:
            seen = set()
            for _slot, _t, text in rec.raw.get(f"{p}/{kind}", []):
                try:
                    m = decode(text, kind=kind, n_zones=n, building=p.split("/")[2], legacy=True)
                except MessageError:
                    continue  # the recorder took it, but it does not fit this building: not replayed
                if m.slot in seen:
                    continue  # a slot recorded twice (e.g. a recording of a replay): publish it once
                seen.add(m.slot)
                # the recorded payload as it is; one of an older schema goes out in the current one
                payload = text.encode() if _current(text) else encode(m)
                plan.setdefault(m.slot, {}).setdefault(p, []).append((f"{p}/{kind}", payload))
                if kind == "measurement":
                    slot_s = m.slot_s
                    if m.final:
                        finals[p].add(m.slot)
    if slot_s is None:
        raise ValueError(f"{opts.path!r} holds no measurement that decodes: nothing to replay")
    old_commands = {p: {m.slot: m for m in rec.messages(f"{p}/command")} for p in prefixes}
    configs = {p: rec.configs.get(p) for p in prefixes}
    for p, text in configs.items():  # a config of an older schema is served in the current one
        if text and not _current(text):
            cfg = rec.config(p)
            configs[p] = encode(cfg).decode() if cfg is not None else None
    if opts.launch and not all(configs.values()) and not opts.scenario:
        raise ValueError(f"{opts.path!r} holds no config for {[p for p, c in configs.items() if not c]}: "
                         "pass a scenario for the estimator and controller")

    keep_logs = opts.log_dir is not None
    log_dir = Path(opts.log_dir) if keep_logs else Path(tempfile.mkdtemp(prefix="cotwin-replay-"))
    log_dir.mkdir(parents=True, exist_ok=True)
    record = None
    if opts.launch and not opts.no_record:
        from .recorder import default_recording_path

        record = Path(opts.record) if opts.record else default_recording_path(f"replay-{Path(opts.path).stem}")
    controller = None
    if opts.launch:
        controller, _h, _note = resolve_controller(opts.controller, dict(opts.options))
    mesh = Mesh(opts.mode, opts.connect, zenoh_file=opts.zenoh_file, secure=opts.secure)
    ls, cn = mesh.endpoints()
    if opts.secure:
        from .security import check_site

        check_site(opts.secure, site, [k.building for k in keys.values()])
    session = zenoh.open(zenoh_config(ls + list(opts.listen), cn, opts.mode, zenoh_file=opts.zenoh_file,
                                      secure=opts.secure, role="replay", site=site))
    stop = StopFlag().install()
    inbox = Inbox()
    stop.watch(inbox)
    peers = Liveliness(session, f"cotwin/{site}/*/alive/*", lambda k, a: inbox.wake())
    tokens = [session.liveliness().declare_token(k.alive("replay")) for k in keys.values()]
    subs = [session.declare_subscriber(k.command, inbox.callback) for k in keys.values()]
    queryables = []
    for p, text in configs.items():
        if text:
            payload = text.encode()
            queryables.append(session.declare_queryable(keys[p].config,
                                                        lambda q, k=keys[p].config, b=payload: q.reply(k, b)))
    helpers = []
    new_commands: dict[str, dict[int, CommandMsg]] = {p: {} for p in prefixes}
    rejected = 0
    result: dict = {"source": str(opts.path), "recording": str(record) if record else None, "site": site,
                    "controller": controller, "estimator": opts.estimator if opts.launch else None}
    try:
        blds = [k.building for k in keys.values()]
        if opts.launch:
            helpers = start_helpers(mesh, site=site, buildings=blds, record=record, serve=False,
                                    estimator=opts.estimator, controller=controller, seed=opts.seed,
                                    ctrl_argv=_controller_argv(opts.options), scenario=opts.scenario,
                                    log_dir=log_dir, verbose=opts.verbose)
            need = ["controller"] + (["estimator"] if opts.estimator != "none" else [])
            deadline = time.monotonic() + opts.start_timeout_s
            while not stop and time.monotonic() < deadline:
                if all(peers.has_role(site, b, r) for b in blds for r in need) and \
                        (record is None or peers.has_role(site, "_site", "recorder")):
                    break
                for h in helpers:
                    if h.poll() is not None:
                        raise RuntimeError(f"{h.name} exited with {h.poll()} before the replay started:\n"
                                           f"{h.log_tail()}")
                time.sleep(0.02)
        t0 = time.perf_counter()
        for i, slot in enumerate(sorted(plan)):
            if stop:
                break
            t_slot = time.perf_counter()
            waiting = set()
            for p, items in plan[slot].items():
                for key, payload in items:
                    session.put(key, payload)
                if slot not in finals[p] and any(parse_key(k).kind == "measurement" for k, _ in items):
                    waiting.add(p)
            if opts.speed is None:
                deadline = t_slot + opts.timeout_s
                while waiting and not stop:
                    now = time.perf_counter()
                    alive = any(peers.has_role(site, keys[p].building, "controller") for p in waiting)
                    limit = deadline if alive else min(deadline, t_slot + opts.absent_wait_s)
                    if now >= limit:
                        break
                    item = inbox.get(limit - now)
                    if item is None:
                        continue
                    rejected += _take(item, new_commands, waiting, slot, site)
            else:
                end = t0 + (i + 1) * slot_s / opts.speed
                while not stop and time.perf_counter() < end:
                    item = inbox.get(max(end - time.perf_counter(), 0.0))
                    if item is not None:
                        rejected += _take(item, new_commands, set(prefixes), None, site)
        while len(inbox):  # commands that came in after their slot
            item = inbox.get(0)
            if item is not None:
                rejected += _take(item, new_commands, set(prefixes), None, site)
        result["wall_s"] = time.perf_counter() - t0
        result["slots"] = len(plan)
        result["rejected_commands"] = rejected
        result["buildings"] = {}
        for p in prefixes:
            result["buildings"][p] = {"commands": len(new_commands[p]),
                                      "versus_recorded": compare_commands(old_commands[p], new_commands[p])}
        time.sleep(0.3)
        if helpers:
            result["exit_codes"] = stop_helpers(helpers)
        result["commands"] = {p: {k: {"flow_kg_s": c.flow_kg_s, "battery_kw": c.battery_kw, "dg_kw": c.dg_kw}
                                  for k, c in sorted(cmds.items())} for p, cmds in new_commands.items()}
        return result
    except BaseException:
        keep_logs = True
        log.error("replay: logs of the processes are in %s", log_dir)
        raise
    finally:
        leftover = [p for p in helpers if p.poll() is None]
        if leftover:
            stop_processes(leftover, timeout=5)
        for q in queryables:
            q.undeclare()
        for s in subs:
            s.undeclare()
        for t in tokens:
            t.undeclare()
        peers.undeclare()
        session.close()
        if not keep_logs:
            shutil.rmtree(log_dir, ignore_errors=True)


def _current(text: str) -> bool:
    """Whether a recorded payload is of the current schema (the recorder wrote it as it came)."""
    try:
        return json.loads(text).get("schema") == SCHEMA_VERSION
    except (ValueError, AttributeError):
        return False


def _take(item, commands: dict, waiting: set, slot: int | None, site: str) -> int:
    """File a received command under its building; 1 if it was rejected."""
    info = parse_key(item.key)
    if info is None:
        return 1
    try:
        msg = decode(item.payload, kind="command", site=site, building=info.building)
    except MessageError as e:
        log.warning("replay: rejected a command on %s: %s", item.key, e)
        return 1
    prefix = f"cotwin/{info.site}/{info.building}"
    if prefix in commands:
        commands[prefix].setdefault(msg.slot, msg)
        if slot is None or msg.slot == slot:
            waiting.discard(prefix)
    return 0


def format_replay(result: dict) -> str:
    head = f"cotwin replay of {result['source']}: {result.get('slots', 0)} slots in {result.get('wall_s', 0):.1f} s"
    if result["controller"]:
        head += f", controller {result['controller']}, estimator {result['estimator']}"
    lines = [head]
    for p, b in result.get("buildings", {}).items():
        v = b["versus_recorded"]
        lines.append(f"{p}: {b['commands']} commands; against the recorded ones: {v['equal']} of {v['compared']} "
                     f"equal, largest difference {v['max_abs_diff']:.3g}")
    if result.get("recording"):
        lines.append(f"recording: {result['recording']}")
    return "\n".join(lines)
