"""Fuzz a live run: generated payloads at every key of a real ``cotwin run``, then crashes, counts and KPIs.

1. **Clean run**: ``cotwin run`` (twin, estimator, controller, recorder as processes, lockstep, peers on
   loopback, multicast scouting off) of the scenario; its KPIs and its receivers' counters are the
   reference. A peer watches it and keeps every message as a template.
2. **Fuzzed run**: the same run with one more peer (the fuzzer: every process connects to its endpoint),
   which fires ``--payloads`` payloads while the run goes on, paced by the run's progress (none in its
   last quarter, so that each reaches its receivers while they run; at most ``--rate`` a second). What it
   sends (each payload one of these):

   - *field mutations* (structure-aware): a real message of that key (from the clean run) with one field
     anywhere in it (header, body, nested ``last_slot``, a row of a matrix, a diagnostics entry) replaced
     by a hostile value -- integers of 19 to 400 digits, 2^64, +-1e308, ``"NaN"``/``"inf"`` strings, bare
     ``NaN``/``Infinity`` tokens, wrong types, empty or ragged lists, wrong building ids, wildcards -- or a
     list made ragged or shortened; each is checked locally to be refused by the protocol (a mutation
     that stays valid is not sent, and counted as such);
   - *slot attacks*: a message the run published a moment ago, sent again (replayed), an older one
     (stale: slot 0 mid-run included), or one moved to a far-future slot (beyond the run, or 10^18);
   - *key attacks*: real messages put on a wildcard key expression (``cotwin/<site>/*/command``,
     ``cotwin/<site>/b1/*``), for an unknown building (``b9``), on the ``config`` and ``alive`` keys, on a
     key that is no cotwin key;
   - *raw garbage*: random bytes, cut-off JSON, non-UTF-8, deep nesting, empty payloads, JSON arrays;
   - and garbage answers to every ``config`` query the processes make.

3. **Report**: the processes alive at the end (crashes), per receiver and counter label the payloads it
   must have met (from the key expressions each process subscribes to), the increase of its
   ``rejected`` + ``ignored`` counters over the clean run (counted) and of ``received`` (delivered), and
   the deviation of the fuzzed run's KPIs from the clean run's. A table, then one JSON line whose keys
   carry their units.

    python benchmarks/fuzz_live.py [--payloads 100000] [--days 1] [--rate 3000] [--clock realtime --speed 1200]
                                   [--json]

A lockstep run of the rule controller takes ~10 ms a slot here: for 10^5 payloads at a few thousand a
second, run on the realtime clock (``--speed 1200``: 1.5 s a 30-minute slot, 72 s a day).
"""

from __future__ import annotations

import argparse
import collections
import copy
import json
import logging
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgspec
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

log = logging.getLogger("cotwin.fuzz")

SITE, BUILDING = "kolkata", "b1"
#: hostile values a field is replaced with
HOSTILE_INTS = [10**18, 2**63, 2**64, -(2**64), 10**19 + 7, int("9" * 309), int("9" * 400), -int("9" * 330)]
HOSTILE_FLOATS = [1e308, -1e308, 1.7976931348623157e308, -1e300, 5e-324 * -1]
HOSTILE_OTHER = ["NaN", "nan", "inf", "-Infinity", "", "x" * 300, "*", "**", "$*", "b1/*", "b9", None, True, False,
                 [], [None], [[1.0], [1.0, 2.0]], {}, {"f8": "AAAA", "shape": [1]}, {"*": 1}, -1, -0.5, 0.5e30]
#: bare JSON tokens (not valid JSON; written into the text)
TOKENS = ["NaN", "Infinity", "-Infinity", "1e999", "9" * 4300, "-" + "9" * 5000]
#: the processes of one building and the key expressions they subscribe to (``cotwin run`` with an estimator)
SUBSCRIPTIONS = {
    "twin": ["{p}/command"],
    "estimator": ["{p}/measurement", "{p}/forecast"],
    "controller": ["{p}/measurement", "{p}/forecast", "{p}/estimate"],
    "recorder": ["cotwin/{site}/**"],
}
KINDS = ("measurement", "forecast", "estimate", "command", "truth", "diagnostics/twin", "diagnostics/estimator",
         "diagnostics/controller")


# ---------------------------------------------------------------------------------------------
# generation
class Templates:
    """Real payloads of the run by key label, as JSON objects, in arrival order (bounded)."""

    def __init__(self, keep: int = 200):
        self.by_label: dict[str, collections.deque] = collections.defaultdict(lambda: collections.deque(maxlen=keep))
        self.lock = threading.Lock()
        self.slot = -1
        self.seen: collections.Counter = collections.Counter()  # the real messages met, by key label

    def add(self, label: str, payload: bytes) -> None:
        with self.lock:
            self.seen[label] += 1
        try:
            obj = json.loads(payload)
        except (ValueError, RecursionError):
            return
        if not isinstance(obj, dict):
            return
        with self.lock:
            self.by_label[label].append((payload, obj))
            if label == "measurement":
                self.slot = max(self.slot, int(obj.get("slot", -1)))

    def latest(self, label: str):
        with self.lock:
            q = self.by_label.get(label)
            return q[-1] if q else None

    def older(self, label: str, rng, min_age: int = 2):
        """A message of ``label`` at least ``min_age`` slots older than the newest one of its kind."""
        with self.lock:
            q = self.by_label.get(label)
            if not q:
                return None
            newest = q[-1][1].get("slot", 0)
            old = [x for x in q if x[1].get("slot", 0) <= newest - min_age]
            return old[rng.integers(len(old))] if old else None


def _paths(obj, prefix=()):
    """Every path into a JSON value (dict keys and list indices), the value itself excluded."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield (*prefix, k)
            yield from _paths(v, (*prefix, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj[:64]):  # long lists: the first elements stand for the rest
            yield (*prefix, i)
            yield from _paths(v, (*prefix, i))


def _set(obj, path, value):
    for p in path[:-1]:
        obj = obj[p]
    obj[path[-1]] = value


def _dumps(obj) -> bytes:
    """JSON text of a (mutated) message: msgspec (fast; integers of any length), JSON's own for the rest."""
    try:
        return msgspec.json.encode(obj)
    except (TypeError, OverflowError, ValueError):
        return json.dumps(obj).encode()


def _get(obj, path):
    for p in path:
        obj = obj[p]
    return obj


_PATHS: dict[int, list] = {}


def _copied_along(obj, path):
    """A copy of ``obj`` in which the containers along ``path`` are new (the rest shared): cheap to mutate."""
    root = copy.copy(obj)
    node = root
    for p in path[:-1]:
        node[p] = copy.copy(node[p])
        node = node[p]
    return root


def mutate_field(obj: dict, rng) -> bytes:
    """One field of a real message replaced by a hostile value (or a list made ragged, or a bare token)."""
    paths = _PATHS.get(id(obj))
    if paths is None:
        if len(_PATHS) > 4096:
            _PATHS.clear()
        paths = _PATHS[id(obj)] = list(_paths(obj))
    path = paths[rng.integers(len(paths))]
    obj = _copied_along(obj, path)
    old = _get(obj, path)
    r = rng.random()
    if isinstance(old, list) and old and r < 0.3:  # ragged or short
        old = list(old)
        _set(obj, path, old)
        if isinstance(old[0], list) and len(old) > 1:
            old[rng.integers(len(old))] = old[0][:-1] if old[0] else [1.0]
        else:
            del old[rng.integers(len(old))]
        return _dumps(obj)
    if r < 0.45:  # a bare token: JSON that msgspec must refuse, or an integer of thousands of digits
        marker = "__FUZZ__"
        _set(obj, path, marker)
        return _dumps(obj).replace(f'"{marker}"'.encode(), TOKENS[rng.integers(len(TOKENS))].encode())
    pool = HOSTILE_INTS if r < 0.6 else HOSTILE_FLOATS if r < 0.72 else HOSTILE_OTHER
    _set(obj, path, copy.deepcopy(pool[rng.integers(len(pool))]))
    return _dumps(obj)


def garbage(rng, template: bytes | None) -> bytes:
    r = rng.random()
    if r < 0.25:
        return bytes(rng.integers(0, 256, int(rng.integers(0, 400)), dtype=np.uint8))
    if r < 0.45 and template:
        return template[: int(rng.integers(1, max(len(template) - 1, 2)))]  # cut off
    if r < 0.55 and template:
        return template.replace(b'"', b"\xff\xfe", 1)  # not UTF-8
    if r < 0.65:
        depth = int(rng.integers(10, 5000))
        return ("[" * depth + "]" * depth).encode() if rng.random() < 0.5 else \
            ('{"a":' * depth + "1" + "}" * depth).encode()
    if r < 0.75:
        return [b"", b"null", b"[]", b"{}", b"0", b'"measurement"', b"true"][int(rng.integers(7))]
    if r < 0.9 and template:
        obj = msgspec.json.decode(template)
        obj[["schema", "kind", "site", "building", "extra_field"][int(rng.integers(5))]] = \
            [1, 3, "garbage", "Measurement", "*", 0, None][int(rng.integers(7))]
        return _dumps(obj)
    return json.dumps([1, 2, 3] * int(rng.integers(1, 50))).encode()


def refused(payload: bytes, kind: str, n_zones: int, slots: int, horizon: int, site: str = SITE) -> bool:
    """Whether the protocol refuses ``payload`` on a ``kind`` key of this building (decode fails)."""
    from bridge.messages import Context, MessageError, decode

    ctx = Context(n_zones=n_zones, horizon=horizon, slots=slots, site=site, building=BUILDING)
    try:
        decode(payload, kind=kind.split("/")[0], context=ctx, explain=False)
    except MessageError:
        return True
    return False


def with_slot(obj: dict, slot: int) -> bytes:
    obj = dict(obj)
    obj["slot"] = slot
    return _dumps(obj)


class Fuzzer:
    """Generates and fires payloads at the run's keys from one Zenoh peer; counts what it sent per key."""

    def __init__(self, session, clean: Templates, live: Templates, n: int, slots: int, n_zones: int, horizon: int,
                 rate: float, seed: int, site: str = SITE):
        self.session = session
        self.site = site
        self.clean, self.live = clean, live
        self.n, self.slots, self.n_zones, self.horizon = n, slots, n_zones, horizon
        self.rate = rate
        self.rng = np.random.default_rng(seed)
        self.sent: collections.Counter = collections.Counter()
        self.classes: collections.Counter = collections.Counter()
        self.stayed_valid = 0
        self.replies = 0
        self.stop = threading.Event()
        self.prefix = f"cotwin/{site}/{BUILDING}"
        self.done_at_slot: int | None = None
        self.firing_s = 0.0
        import zenoh

        self.block, self.remote = zenoh.CongestionControl.BLOCK, zenoh.Locality.REMOTE

    # -- what goes out
    def _template(self, label: str, live_first: bool = False):
        t = (self.live.latest(label) if live_first else None) or self.clean.latest(label)
        if t is None:
            t = self.clean.latest("measurement")
        return t

    def _one(self) -> tuple[str, bytes]:
        rng = self.rng
        r = rng.random()
        label = KINDS[int(rng.integers(len(KINDS)))]
        key = f"{self.prefix}/{label}"
        if r < 0.5:  # a field mutation of a real message of this key, refused by the protocol
            payload, obj = self._template(label)
            for _ in range(20):
                p = mutate_field(obj, rng)
                if refused(p, label, self.n_zones, self.slots, self.horizon, self.site):
                    self.classes["field"] += 1
                    return key, p
                self.stayed_valid += 1
            self.classes["garbage"] += 1
            return key, garbage(rng, payload)
        if r < 0.75:  # slot attacks on what the run just said
            t = self.live.latest(label)
            if t is None:
                self.classes["garbage"] += 1
                return key, garbage(rng, self._template(label)[0])
            payload, obj = t
            s = rng.random()
            if s < 0.3 and not label.startswith("diagnostics"):  # the same message again
                self.classes["replayed"] += 1
                return key, payload
            if s < 0.6:
                old = self.live.older(label, rng)
                if old is not None:
                    self.classes["stale"] += 1
                    return key, old[0]
            if s < 0.7:
                self.classes["stale"] += 1  # slot 0 mid-run (the message of a later slot, moved)
                old = self.live.older(label, rng, 3)
                if old is not None and old[1].get("slot", 0) > 0:
                    return key, with_slot(old[1], 0)
            self.classes["future"] += 1
            far = [self.slots + 1 + int(rng.integers(0, 10**6)), 10**18, 2**64,
                   int(rng.integers(self.slots + 1, 10**7 + 1))]  # beyond the run, within the static bound
            return key, with_slot(obj, far[int(rng.integers(len(far)))])
        if r < 0.87:  # key attacks
            self.classes["key"] += 1
            payload, obj = self._template(label, live_first=True)
            k = int(rng.integers(7))
            if k == 0:
                return f"cotwin/{self.site}/*/command", self._template("command", True)[0]
            if k == 1:
                return f"{self.prefix}/*", payload
            if k == 2:
                o = dict(obj)
                o["building"] = "b9"
                return f"cotwin/{self.site}/b9/{label}", json.dumps(o).encode()
            if k == 3:
                return f"{self.prefix}/config", self.clean.latest("config")[0] if self.clean.latest("config") \
                    else payload
            if k == 4:
                return f"{self.prefix}/alive/twin", payload
            if k == 5:
                return f"{self.prefix}/bogus", payload
            return f"cotwin/{self.site}/**", payload
        self.classes["garbage"] += 1
        return key, garbage(rng, self._template(label)[0])

    def answer(self, query) -> None:
        """Every config query gets a garbage answer too (the twin's real one races it)."""
        try:
            payload = garbage(self.rng, self.clean.latest("config")[0] if self.clean.latest("config") else None)
            query.reply(f"{self.prefix}/config", payload)
            self.replies += 1
        except Exception as e:  # noqa: BLE001 - the fuzzer goes on
            log.debug("fuzz: config reply failed: %s", e)

    def run(self) -> None:
        """Fire all payloads, paced by the run's progress (all of them by 65 % of its slots) and ``rate``;
        nothing from 75 % of its slots on: the receivers must still be running when the last one arrives (a
        lockstep slot lasts ~10 ms; four slots of margin were too few on a loaded machine, where one payload
        of ~2,000 reached the twin after its closing count)."""
        total = 0
        t0 = None
        last_report = time.perf_counter()
        stop_at = max(self.slots - max(4, self.slots // 4), 1)
        while total < self.n and not self.stop.is_set():
            k = self.live.slot
            if k < 1:
                self.stop.wait(0.02)
                continue
            if t0 is None:
                t0 = time.perf_counter()
            if k >= stop_at:
                break
            target = min(self.n, int(self.n * (k + 1) / (0.65 * self.slots)) + 100)
            by_rate = int((time.perf_counter() - t0) * self.rate) + 100
            burst = min(target, by_rate) - total
            if burst <= 0:
                self.stop.wait(0.005)
                continue
            for _ in range(min(burst, 50)):
                if self.live.slot >= stop_at:  # a starved fuzzer thread must not fire into the run's last slots
                    break
                key, payload = self._one()
                self.session.put(key, payload, congestion_control=self.block, allowed_destination=self.remote)
                self.sent[key] += 1
                total += 1
            if time.perf_counter() - last_report > 5:
                last_report = time.perf_counter()
                log.warning("fuzz: %d of %d payloads sent, slot %d of %d", total, self.n, k, self.slots)
        self.done_at_slot = self.live.slot
        self.firing_s = time.perf_counter() - t0 if t0 is not None else 0.0


# ---------------------------------------------------------------------------------------------
# accounting
def expected_counts(sent: dict[str, int], site: str = SITE, building: str = BUILDING) -> dict[str, dict[str, int]]:
    """Per receiver and counter label, how many of the sent payloads reach it (by key-expression
    intersection with what it subscribes to) and under which label it counts them."""
    import zenoh

    from bridge.keys import parse_key

    out: dict[str, dict[str, int]] = {}
    prefix = f"cotwin/{site}/{building}"
    for role, subs in SUBSCRIPTIONS.items():
        exprs = [zenoh.KeyExpr(s.format(p=prefix, site=site)) for s in subs]
        per: collections.Counter = collections.Counter()
        for key, n in sent.items():
            hits = sum(e.intersects(zenoh.KeyExpr(key)) for e in exprs)  # one delivery per matching subscriber
            if not hits:
                continue
            info = parse_key(key)
            if info is None or (role != "recorder" and info.building != building):
                per["invalid_key"] += n * hits
            else:
                per[info.label] += n * hits
        out[role] = dict(per)
    return out


def counters_of(result: dict) -> dict[str, dict]:
    """Each receiver's counters at the end of a ``cotwin run`` result."""
    d = result.get("diagnostics", {})
    out = {"twin": result["buildings"].get(BUILDING, {}).get("counters", {}),
           "estimator": (d.get(f"estimator/{BUILDING}") or {}).get("counters") or {},
           "controller": (d.get(f"controller/{BUILDING}") or {}).get("counters") or {},
           "recorder": (result.get("recorder") or {}).get("counters") or {}}
    return out


def _n(c: dict, field: str, label: str) -> int:
    return int((c.get(field) or {}).get(label, 0))


def account(sent: dict, clean: dict, fuzzed: dict, site: str = SITE) -> list[dict]:
    rows = []
    for role, per in expected_counts(sent, site).items():
        c0, c1 = clean.get(role, {}), fuzzed.get(role, {})
        for label, n in sorted(per.items()):
            delivered = _n(c1, "received", label) - _n(c0, "received", label)
            counted = (_n(c1, "rejected", label) + _n(c1, "ignored", label)) - \
                (_n(c0, "rejected", label) + _n(c0, "ignored", label))
            rows.append({"receiver": role, "label": label, "sent": n, "delivered": delivered, "counted": counted})
    return rows


def kpi_deviation(clean: dict, fuzzed: dict) -> dict[str, float]:
    out = {}
    for k, v in clean.items():
        w = fuzzed.get(k)
        if isinstance(v, (int, float)) and isinstance(w, (int, float)):
            out[k] = abs(w - v) / max(abs(v), 1e-9) * 100.0
    return out


# ---------------------------------------------------------------------------------------------
def _watch(session, templates: Templates, site: str):
    def on(sample):
        from bridge.keys import parse_key

        info = parse_key(str(sample.key_expr))
        if info is not None and info.building == BUILDING:
            templates.add(info.label, sample.payload.to_bytes())

    import zenoh

    return session.declare_subscriber(f"cotwin/{site}/{BUILDING}/**", on, allowed_origin=zenoh.Locality.REMOTE)


class PeerCensus:
    """Every Zenoh peer a session met during a run (sampled every 20 ms): a run of one building has the
    launcher's session and its four processes; any more is a session of another run on this host that
    joined this mesh (its messages on the same keys would then be counted here as the fuzzer's)."""

    def __init__(self, session):
        self.session = session
        self.zids: set[str] = set()
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._sample, daemon=True, name="census")
        self.thread.start()

    def _sample(self) -> None:
        while not self.stop.is_set():
            try:
                self.zids.update(str(z) for z in self.session.info.peers_zid())
            except Exception:  # noqa: BLE001 - a closing session
                return
            self.stop.wait(0.02)

    def close(self) -> int:
        self.stop.set()
        self.thread.join(2)
        return len(self.zids)


def _run(opts, fuzz_ep: str | None, templates: Templates, tmp: Path, tag: str) -> dict:
    import zenoh

    from bridge.launcher import RunOptions, run
    from bridge.session import zenoh_config

    ro = RunOptions(site=opts.site, scenario=opts.scenario, controller=opts.controller, estimator=opts.estimator,
                    days=opts.days, seed=opts.seed, record=str(tmp / f"{tag}.rrd"), log_dir=str(tmp / f"logs-{tag}"),
                    connect=[fuzz_ep] if fuzz_ep else [], timeout_s=opts.timeout, verbose=True, clock=opts.clock,
                    speed=opts.speed)
    if fuzz_ep is None:  # a watcher peer that keeps the clean run's messages as templates
        ep = __import__("bridge.session", fromlist=["loopback_endpoint"]).loopback_endpoint()
        ro.connect = [ep]
        with zenoh.open(zenoh_config([ep], [])) as session:
            sub = _watch(session, templates, opts.site)
            cfg_done = threading.Event()

            def fetch_config():  # the twin's config answer, once it is up
                while not cfg_done.is_set():
                    for reply in session.get(f"cotwin/{opts.site}/{BUILDING}/config", timeout=1.0):
                        if reply.ok is not None:
                            templates.add("config", reply.ok.payload.to_bytes())
                            cfg_done.set()
                    cfg_done.wait(0.2)

            th = threading.Thread(target=fetch_config, daemon=True)
            th.start()
            census = PeerCensus(session)
            result = run(ro)
            result["peers_met"] = census.close()
            cfg_done.set()
            sub.undeclare()
        return result
    return run(ro)


def fuzz(opts) -> dict:
    import zenoh

    from bridge.session import loopback_endpoint, zenoh_config
    from twin.scenario import load_scenario

    sc = load_scenario(opts.scenario)
    slots = opts.days * sc.params.slots_per_day
    tmp = Path(tempfile.mkdtemp(prefix="cotwin-fuzz-"))
    clean_t = Templates()
    t0 = time.perf_counter()
    log.warning("fuzz: clean run of %s (%d slots)", opts.scenario, slots)
    clean = _run(opts, None, clean_t, tmp, "clean")
    t_clean = time.perf_counter() - t0
    if not clean.get("complete"):
        raise RuntimeError(f"the clean run did not complete: {json.dumps(clean)[:2000]}")
    live_t = Templates()
    ep = loopback_endpoint()
    log.warning("fuzz: fuzzed run, %d payloads", opts.payloads)
    with zenoh.open(zenoh_config([ep], [])) as session:
        fz = Fuzzer(session, clean_t, live_t, opts.payloads, slots, sc.n_zones, len(
            json.loads(clean_t.latest("forecast")[0])["outdoor_c"]) if clean_t.latest("forecast") else 48,
            opts.rate, opts.seed, opts.site)
        sub = _watch(session, live_t, opts.site)
        queryable = session.declare_queryable(f"cotwin/{opts.site}/{BUILDING}/config", fz.answer)
        thread = threading.Thread(target=fz.run, daemon=True, name="fuzzer")
        thread.start()
        t1 = time.perf_counter()
        census = PeerCensus(session)
        fuzzed = _run(opts, ep, live_t, tmp, "fuzzed")
        fuzzed["peers_met"] = census.close()
        t_fuzzed = time.perf_counter() - t1
        fz.stop.set()
        thread.join(10)
        queryable.undeclare()
        sub.undeclare()
    c_clean, c_fuzzed = counters_of(clean), counters_of(fuzzed)
    rows = account(dict(fz.sent), c_clean, c_fuzzed, opts.site)
    exit_codes = fuzzed.get("exit_codes", {})
    crashed = {k: rc for k, rc in exit_codes.items() if rc not in (0, None)}
    sent_total = sum(fz.sent.values())
    must = sum(r["sent"] for r in rows)
    counted = sum(min(r["counted"], r["sent"]) for r in rows)
    dev = kpi_deviation(clean.get("kpis", {}), fuzzed.get("kpis", {}))
    fb = len(fuzzed.get("buildings", {}).get(BUILDING, {}).get("fallback_slots", []))
    fb0 = len(clean.get("buildings", {}).get(BUILDING, {}).get("fallback_slots", []))
    return {
        "site": opts.site, "scenario": opts.scenario, "controller": clean.get("controller"),
        "estimator": opts.estimator,
        "clock": opts.clock, "speed": opts.speed,
        "days": opts.days, "slots": slots, "payloads_asked": opts.payloads, "payloads_sent": sent_total,
        "stayed_valid_not_sent": fz.stayed_valid, "config_replies_sent": fz.replies, "classes": dict(fz.classes),
        "sent_by_key": dict(fz.sent), "fuzz_stopped_at_slot": fz.done_at_slot,
        "complete": bool(fuzzed.get("complete")), "exit_codes": exit_codes, "crashed": crashed,
        "rows": rows, "to_count": must, "counted": counted,
        "counted_pct": 100.0 * counted / must if must else 100.0,
        "over_counted": sum(max(r["counted"] - r["sent"], 0) for r in rows),
        "dropped": {role: (fuzzed.get("diagnostics", {}).get(f"{role}/{BUILDING}") or {}).get("dropped")
                    for role in ("twin", "estimator", "controller")} |
                   {"recorder": (fuzzed.get("recorder") or {}).get("dropped")},
        "kpis_clean": clean.get("kpis", {}), "kpis_fuzzed": fuzzed.get("kpis", {}), "kpi_dev_pct": dev,
        "fallback_slots": {"clean": fb0, "fuzzed": fb},
        "clean_s": t_clean, "fuzzed_s": t_fuzzed,
        "rate_per_s": sent_total / fz.firing_s if fz.firing_s else 0.0,
        "recorder_config_rejected": _n((fuzzed.get("recorder") or {}).get("counters") or {}, "rejected",
                                       "config_reply"),
        "firing_s": fz.firing_s,
        "logs": str(tmp),
        "counters_clean": c_clean, "counters_fuzzed": c_fuzzed,
        "real_seen": {"clean": dict(clean_t.seen), "fuzzed": dict(live_t.seen)},
        "peers_met": {"clean": clean.get("peers_met"), "fuzzed": fuzzed.get("peers_met")},
    }


def format_report(r: dict) -> str:
    lines = [f"fuzz_live: {r['scenario']}, controller {r['controller']}, estimator {r['estimator']}, "
             f"{r['days']} day(s) ({r['slots']} slots, clock {r['clock']}"
             f"{'' if r['clock'] == 'lockstep' else ' x' + format(r['speed'], 'g')}); "
             f"{r['payloads_sent']} payloads sent of {r['payloads_asked']} "
             f"asked, over {r['firing_s']:.0f} s ({r['rate_per_s']:.0f}/s; stopped at slot "
             f"{r['fuzz_stopped_at_slot']}); "
             f"runs: clean {r['clean_s']:.0f} s, fuzzed {r['fuzzed_s']:.0f} s (with start-up)",
             "payload classes: " + ", ".join(f"{k} {v}" for k, v in sorted(r["classes"].items())) +
             f"; mutations that stayed valid (not sent): {r['stayed_valid_not_sent']}; "
             f"garbage config replies: {r['config_replies_sent']}", "",
             f"{'receiver':11} {'label':24} {'sent':>8} {'delivered':>9} {'counted':>8} {'counted %':>9}"]
    for row in r["rows"]:
        pct = 100.0 * row["counted"] / row["sent"] if row["sent"] else 100.0
        lines.append(f"{row['receiver']:11} {row['label']:24} {row['sent']:8d} {row['delivered']:9d} "
                     f"{row['counted']:8d} {pct:9.2f}")
    lines += ["", f"processes: {len(r['exit_codes'])}, crashed: {len(r['crashed'])} {r['crashed'] or ''}; "
              f"run complete: {r['complete']}; inbox drops: {r['dropped']}",
              f"counted: {r['counted']} of {r['to_count']} ({r['counted_pct']:.3f} %), "
              f"over-counted {r['over_counted']}; garbage config replies {r['config_replies_sent']}, rejected "
              f"by the recorder {r['recorder_config_rejected']}",
              f"fallback slots: clean {r['fallback_slots']['clean']}, fuzzed {r['fallback_slots']['fuzzed']}", "",
              f"{'KPI':28} {'clean':>12} {'fuzzed':>12} {'dev %':>8}"]
    for k, v in r["kpi_dev_pct"].items():
        lines.append(f"{k:28} {r['kpis_clean'][k]:12.4f} {r['kpis_fuzzed'][k]:12.4f} {v:8.4f}")
    return "\n".join(lines)


def summary_json(r: dict) -> dict:
    return {"payloads_sent": r["payloads_sent"], "payloads_asked": r["payloads_asked"], "crashed_processes":
            len(r["crashed"]), "run_complete": r["complete"], "to_count_payload_deliveries": r["to_count"],
            "counted_payload_deliveries": r["counted"], "counted_pct": round(r["counted_pct"], 4),
            "over_counted": r["over_counted"],
            "kpi_max_dev_pct": round(max(r["kpi_dev_pct"].values(), default=0.0), 6),
            "fallback_slots_fuzzed": r["fallback_slots"]["fuzzed"],
            "fallback_slots_clean": r["fallback_slots"]["clean"],
            "fuzzed_run_s": round(r["fuzzed_s"], 1), "clean_run_s": round(r["clean_s"], 1),
            "rate_payloads_per_s": round(r["rate_per_s"], 1), "firing_s": round(r["firing_s"], 1),
            "slots": r["slots"],
            "stayed_valid_not_sent": r["stayed_valid_not_sent"]}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--payloads", type=int, default=100_000, help="payloads to fire in the fuzzed run")
    p.add_argument("--scenario", default="kolkata-summer")
    p.add_argument("--site", default=SITE, help="the run's site (a name of its own keeps other runs on this host "
                                                "off its keys, should their links meet; docs/protocol.md)")
    p.add_argument("--controller", default="rule")
    p.add_argument("--estimator", default="kalman")
    p.add_argument("--days", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rate", type=float, default=3000.0, help="most payloads a second")
    p.add_argument("--timeout", type=float, default=30.0, help="the twin's wait for a command [s]")
    p.add_argument("--clock", choices=["lockstep", "realtime"], default="lockstep",
                   help="the twin's clock; realtime with --speed gives the fuzzer a run of known length")
    p.add_argument("--speed", type=float, default=1.0, help="simulated seconds per wall second (realtime)")
    p.add_argument("--json", action="store_true", help="print the full report as JSON instead of the table")
    args = p.parse_args(argv)
    if args.payloads < 1:
        p.error(f"--payloads must be >= 1, got {args.payloads}")
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    r = fuzz(args)
    if args.json:
        print(json.dumps(r, default=str))
    else:
        print(format_report(r))
        print(json.dumps(summary_json(r)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
