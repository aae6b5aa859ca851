"""What every cotwin process shares: the Zenoh configuration, a bounded inbox fed by Zenoh callbacks,
liveliness bookkeeping, rejection counters, clean shutdown on SIGINT/SIGTERM, and the command-line
fragment for endpoints.

Zenoh runs user callbacks on its own threads; a callback here only copies the payload into an
:class:`Inbox` (a bounded deque) and returns, so a slow process drops its oldest messages (and counts
them) instead of blocking the network.
"""

from __future__ import annotations

import collections
import json
import logging
import os
import signal
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from .keys import SITE_BUILDING, Keys, check_id, parse_key
from .messages import Context, Diagnostics, Message, MessageError, decode, encode, jsonable

__all__ = ["zenoh_config", "zenoh_settings", "read_zenoh_file", "free_port", "loopback_endpoint", "Inbox", "Received",
           "Counters", "Liveliness", "SlotGuard", "ACCEPTED", "REFUSED",
           "StopFlag", "add_zenoh_args", "zenoh_options", "NodeBase", "DEFAULT_SITE", "DEFAULT_BUILDING"]

log = logging.getLogger("cotwin.bridge")

DEFAULT_SITE = "kolkata"
#: roles that play the plant: their tokens' loss means no more measurements
PLANT_ROLES = ("twin", "replay")
DEFAULT_BUILDING = "b1"


#: cotwin's defaults under any configuration file: peer mode, no multicast scouting, no endpoints (Zenoh's own
#: default would listen on every interface), and no scouting delay in open() (with explicit endpoints there is
#: nothing to scout; links come up in the background and the processes wait for each other's tokens instead)
DEFAULT_SETTINGS = {"mode": "peer", "scouting": {"multicast": {"enabled": False}, "delay": 0},
                    "listen": {"endpoints": []}, "connect": {"endpoints": []}}
MODES = ("peer", "client", "router")


def _merge(base: dict, over: dict) -> dict:
    """``over`` merged into ``base`` (nested objects merged key by key, anything else replaced)."""
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(base.get(k), dict):
            _merge(base[k], v)
        else:
            base[k] = v
    return base


def read_zenoh_file(path: str | os.PathLike) -> dict:
    """A Zenoh configuration file (JSON5, Zenoh's own format) as a dict; clear errors naming the file."""
    import json5

    try:
        text = Path(path).read_text()
    except FileNotFoundError:
        raise FileNotFoundError(f"Zenoh configuration {str(path)!r}: no such file") from None
    try:
        conf = json5.loads(text)
    except ValueError as e:
        raise ValueError(f"Zenoh configuration {str(path)!r} is not valid JSON5: {e}") from None
    if not isinstance(conf, dict):
        raise ValueError(f"Zenoh configuration {str(path)!r} must hold one object, got {type(conf).__name__}")
    return conf


def _endpoints(settings: dict, section: str) -> list[str]:
    eps = settings.get(section, {}).get("endpoints", [])
    if isinstance(eps, dict):  # per-mode lists
        return [e for v in eps.values() for e in (v or [])]
    return list(eps or [])


def zenoh_settings(listen: list[str] | None = None, connect: list[str] | None = None, mode: str | None = None,
                   multicast: bool = False, *, zenoh_file: str | None = None, secure: str | None = None,
                   role: str | None = None, site: str | None = None, building: str | None = None) -> dict:
    """The settings a process opens its session with, as a dict, in order of precedence:

    1. cotwin's defaults (:data:`DEFAULT_SETTINGS`; ``multicast`` turns multicast scouting on);
    2. the file ``zenoh_file`` (``--zenoh-config``), else the file named by ``ZENOH_CONFIG``, if any;
    3. what the command line says: ``mode``, ``listen`` and ``connect`` endpoints (when given);
    4. secure mode (``--secure DIR``): TLS links only, the certificate of this process's identity (from
       ``role``, ``site`` and ``building``), the site's access control (:mod:`bridge.security`).
    """
    if mode is not None and mode not in MODES:
        raise ValueError(f"zenoh mode must be one of {', '.join(MODES)}, got {mode!r}")
    for ep in (listen or []) + (connect or []):
        if "/" not in ep:
            raise ValueError(f"a Zenoh endpoint looks like tcp/127.0.0.1:7447, got {ep!r}")
    settings = json.loads(json.dumps(DEFAULT_SETTINGS))
    settings["scouting"]["multicast"]["enabled"] = bool(multicast)
    path = zenoh_file or os.environ.get("ZENOH_CONFIG") or None
    if path:
        _merge(settings, read_zenoh_file(path))
    if mode is not None:
        settings["mode"] = mode
    if listen:
        if settings["mode"] == "client":
            raise ValueError(f"a Zenoh client does not listen; drop --listen {' '.join(listen)} or use peer mode")
        settings.setdefault("listen", {})["endpoints"] = list(listen)
    if connect:
        settings.setdefault("connect", {})["endpoints"] = list(connect)
    if settings["mode"] == "client":
        settings.setdefault("listen", {})["endpoints"] = []
    if secure:
        from .security import SECURE_PROTOCOLS, secure_settings

        if role is None or site is None:
            raise ValueError("secure mode needs the process's role and site to pick its certificate")
        _merge(settings, secure_settings(secure, role, site, building))
        for section in ("listen", "connect"):
            for ep in _endpoints(settings, section):
                if ep.split("/", 1)[0] not in SECURE_PROTOCOLS:
                    raise ValueError(f"secure mode: endpoint {ep!r} ({section}) is not TLS; use "
                                     f"tls/{ep.split('/', 1)[-1]}")
    return settings


def zenoh_config(listen: list[str] | None = None, connect: list[str] | None = None, mode: str | None = None,
                 multicast: bool = False, **kw) -> zenoh.Config:
    """A Zenoh configuration built by :func:`zenoh_settings` (same arguments). By default: peer mode,
    multicast scouting off, explicit endpoints only; ``mode`` may be ``client`` to go through a Zenoh router
    (then ``connect`` names the router) or ``router`` (``cotwin router``)."""
    settings = zenoh_settings(listen, connect, mode, multicast, **kw)
    try:
        return zenoh.Config.from_json5(json.dumps(settings))
    except Exception as e:  # zenoh.ZError: a field Zenoh does not know, a bad value
        src = kw.get("zenoh_file") or os.environ.get("ZENOH_CONFIG")
        raise ValueError(f"Zenoh rejected the configuration{f' (from {src})' if src else ''}: {e}") from None


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def loopback_endpoint(port: int | None = None, protocol: str = "tcp") -> str:
    """``tcp/127.0.0.1:<port>`` (a free port unless given); ``protocol`` ``tls`` for secure mode."""
    return f"{protocol}/127.0.0.1:{port or free_port()}"


@dataclass
class Received:
    key: str
    payload: bytes
    t_wall: float  # time.perf_counter() at arrival


class Inbox:
    """A bounded queue written by Zenoh callbacks: at most ``maxlen`` items and ``max_bytes`` of payload; when
    full, the oldest items are dropped and counted (``dropped``). Once sealed (:meth:`seal`), what arrives is
    counted (``after_seal``), not queued."""

    def __init__(self, maxlen: int = 10_000, max_bytes: int = 64 * 2**20):
        self._q: collections.deque[Received] = collections.deque()
        self._maxlen = maxlen
        self._max_bytes = max_bytes
        self._bytes = 0
        self._cv = threading.Condition()
        self.dropped = 0
        self.sealed = False
        self.after_seal = 0

    def callback(self, sample: zenoh.Sample) -> None:
        item = Received(str(sample.key_expr), sample.payload.to_bytes(), time.perf_counter())
        self.push(item)

    def push(self, item) -> None:
        size = len(getattr(item, "payload", b""))
        with self._cv:
            if self.sealed:
                self.after_seal += 1
                return
            while self._q and (len(self._q) >= self._maxlen or self._bytes + size > self._max_bytes):
                old = self._q.popleft()
                self._bytes -= len(getattr(old, "payload", b""))
                self.dropped += 1
            self._q.append(item)
            self._bytes += size
            self._cv.notify()

    def get(self, timeout: float | None) -> Received | None:
        """The next item, or None after ``timeout`` seconds (None waits forever)."""
        with self._cv:
            if not self._q:
                self._cv.wait(timeout)
            if not self._q:
                return None
            item = self._q.popleft()
            self._bytes -= len(getattr(item, "payload", b""))
            return item

    def discard(self) -> int:
        """Empty the queue, counting what it held as dropped; returns how many."""
        with self._cv:
            n = len(self._q)
            self._q.clear()
            self._bytes = 0
            self.dropped += n
            return n

    def seal(self) -> None:
        """Take nothing more: a process that stops empties what it holds, and a sender that goes on cannot keep
        it from ending. What arrives after is counted in ``after_seal``."""
        with self._cv:
            self.sealed = True

    def wake(self) -> None:
        with self._cv:
            self._cv.notify_all()

    def __len__(self) -> int:
        return len(self._q)


class Counters:
    """Per-key counts of received, rejected and ignored messages, with the last rejection reason.

    ``rejected``: payloads that did not decode or validate (``last_error`` says why); ``ignored``: valid
    messages not used -- replayed, stale or far-future slots, late ones, unknown buildings -- with ``why``
    counting the reasons; ``lost``: slots that never came, seen as gaps in a key's slots.
    """

    def __init__(self):
        self.received: collections.Counter = collections.Counter()
        self.rejected: collections.Counter = collections.Counter()
        self.ignored: collections.Counter = collections.Counter()
        self.why: collections.Counter = collections.Counter()
        self.lost: collections.Counter = collections.Counter()
        self.last_error: dict[str, str] = {}
        self._logged: collections.Counter = collections.Counter()

    def reject(self, label: str, reason: str, role: str) -> None:
        self.rejected[label] += 1
        self.last_error[label] = reason
        n = self.rejected[label]
        # one line per rejection, thinned out after the first few so that a flood cannot fill the log
        if n <= 5 or n & (n - 1) == 0:
            log.warning("%s: rejected a message on %s (%d so far): %s", role, label, n, reason)

    def ignore(self, label: str, reason: str, role: str, detail: str = "") -> None:
        """A valid message not used (``reason``: replayed, stale, future, late, unknown_building, ...)."""
        self.ignored[label] += 1
        self.why[reason] += 1
        n = self.why[reason]
        if n <= 5 or n & (n - 1) == 0:
            log.warning("%s: ignored a message on %s (%s, %d so far)%s", role, label, reason, n,
                        f": {detail}" if detail else "")

    def as_dict(self) -> dict:
        return {"received": dict(self.received), "rejected": dict(self.rejected), "ignored": dict(self.ignored),
                "ignored_why": dict(self.why), "lost_slots": dict(self.lost), "last_error": dict(self.last_error)}


#: verdicts of :meth:`SlotGuard.check` that take the message, and those that refuse it
ACCEPTED = ("first", "next", "gap", "same", "new_run", "jump")
REFUSED = ("replayed", "stale", "future")


class SlotGuard:
    """Which slots a receiver takes from one building, one stream (key) at a time.

    A stream's slots must go forward: a slot already seen is ``replayed``, an older one ``stale`` (both
    refused, so that a replayed slot 0 mid-run resets nothing); a slot more than ``window`` ahead of the
    last one is ``future`` and refused (one message with slot 10^6 must not make every real slot look
    stale, and no sequence of them moves the stream) -- unless the plant's token came back since the last
    one was taken (``epoch``): a plant that lost its links for longer than a day of slots and returns.
    Slots skipped forward are ``lost`` (a gap). A new run is believed when a slot goes back (to 0, or to
    any slot <= the last) after the plant's liveliness token came back (``epoch``: a restarted plant, a
    replay), or when slot 0 follows the plant's closing measurement (``final``; the closing measurement
    itself again is a replay). The ``lead`` stream (the measurement)
    starts the new run for every stream of the building; the others follow it.
    """

    def __init__(self, window: int):
        if window < 1:
            raise ValueError(f"window must be >= 1 slot, got {window}")
        self.window = int(window)
        self.run = 0
        self.closed = False
        self._streams: dict[str, list] = {}  # label -> [run, last slot taken, plant epoch then]

    def last(self, label: str) -> int | None:
        st = self._streams.get(label)
        return None if st is None or st[0] != self.run else st[1]

    def check(self, label: str, slot: int, epoch: int = 0, *, lead: bool = False, final: bool = False,
              same_ok: bool = False) -> tuple[str, int]:
        """The verdict on a message of stream ``label`` for ``slot`` (one of :data:`ACCEPTED` or
        :data:`REFUSED`) and the number of slots lost before it (a gap). An accepted slot becomes the stream's
        last; ``lead`` with ``new_run``: every stream of the building starts afresh."""
        st = self._streams.get(label)
        if st is None or st[0] != self.run:
            self._streams[label] = [self.run, slot, epoch]
            return self._taken(lead, final, "first"), 0
        _, last, seen_epoch = st
        if slot <= last:
            if epoch != seen_epoch or (self.closed and slot == 0 < last):
                if lead:
                    self.run += 1
                self._streams[label] = [self.run, slot, epoch]
                return self._taken(lead, final, "new_run"), 0
            if slot == last:
                return ("same", 0) if same_ok else ("replayed", 0)
            return "stale", 0
        if slot - last > self.window:
            if epoch == seen_epoch:
                return "future", 0
            self._streams[label] = [self.run, slot, epoch]  # the plant is back, far ahead
            return self._taken(lead, final, "jump"), 0
        self._streams[label] = [self.run, slot, epoch]
        lost = slot - last - 1
        return self._taken(lead, final, "gap" if lost else "next"), lost

    def _taken(self, lead: bool, final: bool, verdict: str) -> str:
        if lead:
            self.closed = bool(final)
        return verdict


class Liveliness:
    """The set of liveliness tokens alive under a key expression, kept by a liveliness subscriber."""

    def __init__(self, session: zenoh.Session, keyexpr: str, on_change=None):
        self._alive: set[str] = set()
        self._lock = threading.Lock()
        self._on_change = on_change
        self._sub = session.liveliness().declare_subscriber(keyexpr, self._cb, history=True)

    def _cb(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._lock:
            if (key in self._alive) == alive:
                return  # the same news again (a token heard over a second route): not a change
            if alive:
                self._alive.add(key)
            else:
                self._alive.discard(key)
        if self._on_change is not None:
            self._on_change(key, sample.kind == zenoh.SampleKind.PUT)

    def alive(self) -> set[str]:
        with self._lock:
            return set(self._alive)

    def has_role(self, site: str, building: str, role: str) -> bool:
        """Whether a ``role`` token is alive for ``building`` (or for the whole site)."""
        want = (f"cotwin/{site}/{building}/alive/{role}", f"cotwin/{site}/{SITE_BUILDING}/alive/{role}")
        with self._lock:  # no copy of the set: a fleet twin asks this for every building in every slot
            return want[0] in self._alive or want[1] in self._alive

    def undeclare(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:  # noqa: BLE001 - shutting down
            pass


class StopFlag:
    """Set by SIGINT or SIGTERM; wakes the inboxes registered with it."""

    def __init__(self):
        self._event = threading.Event()
        self._inboxes: list[Inbox] = []

    def install(self) -> StopFlag:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, self._handler)
        return self

    def _handler(self, signum, frame) -> None:
        log.info("signal %s: stopping", signal.Signals(signum).name)
        self.set()

    def set(self) -> None:
        self._event.set()
        for box in self._inboxes:
            box.wake()

    def watch(self, inbox: Inbox) -> None:
        self._inboxes.append(inbox)

    def __bool__(self) -> bool:
        return self._event.is_set()

    def wait(self, timeout: float) -> bool:
        return self._event.wait(timeout)


# ---------------------------------------------------------------------------------------------
def add_zenoh_args(p, *, building: bool = True, modes: tuple[str, ...] = ("peer", "client"),
                   codec: bool = True) -> None:
    """The endpoint, security and identity options every process takes (defined once)."""
    g = p.add_argument_group("zenoh")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint to listen on, e.g. tcp/127.0.0.1:7447 (tls/... in secure mode; repeatable)")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="endpoint of a peer or router to connect to (repeatable)")
    if len(modes) > 1:
        g.add_argument("--mode", choices=list(modes), default=None,
                       help=f"{' or '.join(modes)} (default: the configuration file's, else {modes[0]}); "
                            "client: through a Zenoh router given by --connect")
    g.add_argument("--zenoh-config", dest="zenoh_file", metavar="FILE",
                   help="a Zenoh configuration file (JSON5, Zenoh's own format; default: $ZENOH_CONFIG if set); "
                        "the options above override its mode and endpoints")
    g.add_argument("--secure", metavar="DIR",
                   help="secure mode: mutual TLS with this process's certificate and the site's access control, "
                        "from a folder made by 'cotwin certs' (endpoints must be tls/...)")
    g.add_argument("--site", default=DEFAULT_SITE, help=f"site id (default {DEFAULT_SITE})")
    if codec:
        g.add_argument("--codec", choices=["json", "compact"], default="json",
                       help="how this process publishes numeric arrays: plain JSON lists (default) or packed "
                            "base64 float64 (compact; every process decodes both)")
    if building:
        g.add_argument("--building", default=DEFAULT_BUILDING, help=f"building id (default {DEFAULT_BUILDING})")


def zenoh_options(args) -> dict:
    """The keyword arguments of a process's ``run_*`` function from the options of :func:`add_zenoh_args`."""
    set_codec(getattr(args, "codec", "json"))
    return dict(listen=list(args.listen), connect=list(args.connect), mode=getattr(args, "mode", None),
                zenoh_file=args.zenoh_file,
                secure=args.secure)


#: how this process publishes (one process, one choice): see :func:`bridge.messages.encode`
_COMPACT = False


def compact_codec() -> bool:
    """Whether this process publishes the compact form (:func:`set_codec`)."""
    return _COMPACT


def set_codec(name: str) -> None:
    """Publish with the ``json`` (plain lists) or ``compact`` (packed arrays) form from now on."""
    global _COMPACT
    if name not in ("json", "compact"):
        raise ValueError(f"codec must be 'json' or 'compact', got {name!r}")
    _COMPACT = name == "compact"


@dataclass
class NodeBase:
    """A process's Zenoh session, its liveliness token, its inbox and counters.

    Use as a context manager: the session opens on enter; on exit the token is undeclared, a last
    diagnostics message is published and the session closes.
    """

    role: str
    site: str
    building: str
    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    mode: str | None = "peer"
    """peer, client or router; None: the configuration file's (else peer)."""
    inbox_size: int = 10_000
    inbox_bytes: int = 64 * 2**20
    """Most payload bytes the inbox holds (beyond: the oldest are dropped and counted)."""
    announce_on_enter: bool = True
    """Declare the liveliness token on entry; False: the process calls :meth:`announce` once it is
    ready (peers take the token to mean "ready": the twin starts slot 0 when it sees it)."""
    zenoh_file: str | None = None
    """A Zenoh configuration file under the options above (``--zenoh-config``; else ``$ZENOH_CONFIG``)."""
    secure: str | None = None
    """A ``cotwin certs`` folder: mutual TLS as this process's identity, the site's access control."""
    shared: object | None = None
    """A :class:`bridge.fleet.FleetSession` whose session (and liveliness view) this building uses instead of
    opening its own: one process serving several buildings."""

    def __post_init__(self) -> None:
        check_id(self.role, "role")
        self.keys = Keys(self.site, self.building)
        self.inbox = Inbox(self.inbox_size, self.inbox_bytes)
        self.counters = Counters()
        self.stop = StopFlag()
        self.stop.watch(self.inbox)
        self.session: zenoh.Session | None = None
        self._token = None
        self._subs: list = []
        self._pubs: dict[str, zenoh.Publisher] = {}
        self.peers: Liveliness | None = None
        self._contexts: dict = {}
        self.n_zones: int | None = None
        self.horizon: int | None = None
        """The plant's forecast horizon, once known (from its config): forecasts must hold it."""
        self.slots: int | None = None
        """Slots of the run, once known (from the config): messages for later slots are refused."""
        self.extra_diagnostics: dict = {}
        self.last_header: dict | None = None
        self.lost: collections.Counter = collections.Counter()
        """Tokens of this building's other processes that vanished, by role."""
        self.plant_done = False
        """The last measurement seen was the plant's closing one (set by the processes that read them)."""
        self.plant_epochs: collections.Counter = collections.Counter()
        """How often a plant's liveliness token (twin or replay) appeared, by building: a new epoch means a
        restarted plant, whose slots may begin again (:class:`SlotGuard`)."""

    # -- lifecycle
    def __enter__(self) -> NodeBase:
        if self.shared is not None:  # a building of a fleet process: its session is open already
            self.session, self.peers = self.shared.session, self.shared.peers
            if self.announce_on_enter:
                self.announce()
            return self
        conf = zenoh_config(self.listen, self.connect, self.mode, zenoh_file=self.zenoh_file, secure=self.secure,
                            role=self.role, site=self.site, building=self.building)
        try:
            self.session = zenoh.open(conf)
        except zenoh.ZError as e:  # e.g. a client whose router is not there, an endpoint already in use
            raise ValueError(f"{self.role}: cannot open the Zenoh session (mode {conf.get_json('mode')}, listen "
                             f"{conf.get_json('listen/endpoints')}, connect {conf.get_json('connect/endpoints')}): "
                             f"{e}") from None
        if self.announce_on_enter:
            self.announce()
        self.peers = Liveliness(self.session, f"cotwin/{self.site}/*/alive/*", self._on_liveliness)
        log.info("%s: session %s open (listen %s, connect %s)", self.role, self.session.info.zid(), self.listen,
                 self.connect)
        return self

    def __exit__(self, *exc) -> None:
        self.inbox.discard()  # unread at the stop: dropped, and counted in the closing diagnostics
        try:
            self.publish_diagnostics(final=True)
        except Exception as e:  # noqa: BLE001 - best effort on the way out
            log.debug("%s: last diagnostics not sent: %s", self.role, e)
        for sub in self._subs:
            try:
                sub.undeclare()
            except Exception:  # noqa: BLE001
                pass
        if self.peers is not None and self.shared is None:
            self.peers.undeclare()
        if self._token is not None:
            try:
                self._token.undeclare()
            except Exception:  # noqa: BLE001
                pass
        for pub in self._pubs.values():
            try:
                pub.undeclare()
            except Exception:  # noqa: BLE001
                pass
        if self.session is not None and self.shared is None:
            self.session.close()
        self.session = None
        log.info("%s %s: closed", self.role, self.building)

    def announce(self) -> None:
        """Declare this process's liveliness token (once)."""
        if self._token is None:
            self._token = self.session.liveliness().declare_token(self.keys.alive(self.role))

    def _on_liveliness(self, key: str, alive: bool) -> None:
        """A token of this building's other processes that vanishes (a process that stopped, died, or lost its
        link) is a warning, and counted (``lost`` in diagnostics); the plant's after its closing measurement is
        not. A process never exits because another one is gone: it waits for it (or goes on without it)."""
        info = parse_key(key)
        if info is not None and alive and info.role in PLANT_ROLES:
            self.plant_epochs[info.building] += 1
        if info is None or info.building != self.building or info.role == self.role:
            log.info("%s: %s %s", self.role, key, "alive" if alive else "gone")
        elif not alive:
            self.lost[info.role] += 1
            if info.role in PLANT_ROLES and self.plant_done:
                log.info("%s %s: the %s left after its closing measurement", self.role, self.building, info.role)
            elif info.role in PLANT_ROLES:
                log.warning("%s %s: the plant (%s) is gone (its token %s vanished); waiting for it to come back "
                            "(a new run from slot 0 starts afresh; SIGINT/SIGTERM to stop)", self.role, self.building,
                            info.role, key)
            else:
                log.warning("%s %s: the %s is gone (its token %s vanished); going on without it",
                            self.role, self.building, info.role, key)
        else:
            if info.role in PLANT_ROLES:
                self.plant_done = False
            back = self.lost[info.role] > 0
            (log.warning if back else log.info)("%s %s: the %s is %s", self.role, self.building, info.role,
                                                "back" if back else "alive")
        self.inbox.wake()

    # -- traffic
    def subscribe(self, keyexpr: str) -> None:
        self._subs.append(self.session.declare_subscriber(keyexpr, self.inbox.callback))

    def declare(self, *keys: str) -> None:
        """Declare publishers ahead of the first put (so that the first slot does not pay for it)."""
        for key in keys:
            if key not in self._pubs:
                self._pubs[key] = self.session.declare_publisher(key)

    def put(self, key: str, msg: Message | bytes) -> float:
        """Publish; returns time.perf_counter() just before the payload was handed to Zenoh."""
        self.declare(key)
        payload = msg if isinstance(msg, bytes) else encode(msg, compact=_COMPACT)
        t = time.perf_counter()
        self._pubs[key].put(payload)
        return t

    def decode(self, item: Received, kind: str | None = None, n_zones: int | None = None, *,
               slots: int | None = None, horizon: int | None = None):
        """Decode a received payload for this building; on failure count, log and return None.

        The key must be a cotwin key of this site and (unless this process serves the whole site) of this
        building -- a put on a key expression with wildcards (``cotwin/<site>/*/command``) reaches every
        subscriber and is refused here -- and the payload must say the same site and building.
        """
        info = parse_key(item.key)
        if info is None or info.site != self.site or \
                (self.building != SITE_BUILDING and info.building != self.building):
            label = "invalid_key" if info is None else info.label
            self.counters.received[label] += 1
            self.counters.reject(label, f"a put on key {item.key[:120]!r}, not a key of "
                                        f"{self.site}/{self.building}", self.role)
            return None
        label = info.label
        self.counters.received[label] += 1
        ctx = self._context(info.building, n_zones or self.n_zones, slots or self.slots, horizon or self.horizon)
        n = self.counters.rejected[label] + 1  # the rejections that are logged get the full explanation
        try:
            return decode(item.payload, kind=kind or info.kind, context=ctx, explain=n <= 5 or n & (n - 1) == 0)
        except MessageError as e:
            self.counters.reject(label, str(e), self.role)
            return None

    def admit(self, guard: SlotGuard, label: str, msg: Message, *, lead: bool = False,
              same_ok: bool = False) -> str | None:
        """The :class:`SlotGuard` verdict on a decoded message, or None if refused (counted in
        ``counters.ignored`` with the reason; a gap is counted in ``counters.lost``)."""
        verdict, lost = guard.check(label, msg.slot, self.plant_epochs[msg.building], lead=lead,
                                    final=bool(getattr(msg, "final", False)), same_ok=same_ok)
        if verdict in REFUSED:
            self.counters.ignore(label, verdict, self.role, f"slot {msg.slot} of {msg.building}, the last taken "
                                                            f"{guard.last(label)}")
            return None
        if lost:
            self.counters.lost[label] += lost
        return verdict

    def _context(self, building: str, n_zones, slots, horizon) -> Context:
        key = (building, n_zones, slots, horizon)
        ctx = self._contexts.get(key)
        if ctx is None:
            if len(self._contexts) > 1024:  # a site recorder meets many buildings: keep the cache bounded
                self._contexts.clear()
            ctx = self._contexts[key] = Context(n_zones=n_zones, horizon=horizon, slots=slots, site=self.site,
                                                building=building)
        return ctx

    def alive(self, role: str, building: str | None = None) -> bool:
        return self.peers is not None and self.peers.has_role(self.site, building or self.building, role)

    def wait_for(self, roles: list[str], timeout: float, buildings: list[str] | None = None) -> list[str]:
        """Wait until every role's token is alive (for each building); returns the roles still missing."""
        deadline = time.monotonic() + timeout
        blds = buildings or [self.building]
        while True:
            missing = [r for r in roles for b in blds if not self.alive(r, b)]
            if not missing or self.stop or time.monotonic() > deadline:
                return sorted(set(missing))
            time.sleep(0.02)

    def diagnostics_message(self, header: dict, data: dict) -> Diagnostics:
        return Diagnostics(**header, role=self.role, data=jsonable(data))

    def diagnostics_data(self) -> dict:
        return {"counters": self.counters.as_dict(), "dropped": self.inbox.dropped, "lost": dict(self.lost),
                **self.extra_diagnostics}

    def publish_diagnostics(self, header: dict | None = None, final: bool = False, **data) -> None:
        if self.session is None or (header is None and self.last_header is None):
            return
        hdr = header or self.last_header
        body = self.diagnostics_data()
        body.update(data)
        if final:
            body["final"] = True
        self.put(self.keys.diagnostics(self.role), self.diagnostics_message(hdr, body))
