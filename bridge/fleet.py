"""One process, many buildings: the session a fleet process shares between its buildings.

A twin, estimator or controller process may serve a list of buildings (``--buildings b1,b2,...`` or a
count). It opens one Zenoh session and one liveliness subscriber, and gives each building a
:class:`bridge.session.NodeBase` of its own on that session: its own keys, subscriptions, publishers,
counters, liveliness token and diagnostics. On the wire nothing changes (the key space of
``docs/protocol.md`` is per building), so a fleet process and single-building processes are
interchangeable, building by building.

The estimator and the controller run each building's loop -- the very loop of the single-building
process -- in a thread of its own (:func:`serve_buildings`); the twin steps all its buildings together
(:mod:`bridge.twin_node`).
"""

from __future__ import annotations

import logging
import threading

import zenoh

from .keys import SITE_BUILDING, check_id, parse_key
from .session import Inbox, Liveliness, NodeBase, StopFlag, zenoh_config

__all__ = ["FleetSession", "parse_buildings", "serve_buildings", "MAX_BUILDINGS"]

log = logging.getLogger("cotwin.fleet")

#: the most buildings one process (or ``cotwin run``) serves
MAX_BUILDINGS = 1024


def parse_buildings(spec: str | int | list[str] | None, default: str | None = None) -> list[str]:
    """Building ids from ``b1,b2,...``, a count ``N`` (``b1`` .. ``bN``), or a list; ``default`` alone if
    ``spec`` is None or empty. Ids are checked; a repeated id is an error."""
    if spec is None or spec == "" or spec == []:
        if default is None:
            raise ValueError("buildings: give a count or a list of building ids")
        return [check_id(default, "building")]
    if isinstance(spec, int) or (isinstance(spec, str) and spec.strip().isdigit()):
        n = int(spec)
        if not 1 <= n <= MAX_BUILDINGS:
            raise ValueError(f"buildings must be a count in 1..{MAX_BUILDINGS} or a list of ids, got {spec!r}")
        return [f"b{i + 1}" for i in range(n)]
    items = spec if isinstance(spec, list) else [s.strip() for s in str(spec).split(",")]
    ids = [check_id(b, "building") for b in items]
    if len(set(ids)) != len(ids):
        dup = sorted({b for b in ids if ids.count(b) > 1})
        raise ValueError(f"buildings: each id once, got {', '.join(dup)} more than once")
    if len(ids) > MAX_BUILDINGS:
        raise ValueError(f"buildings: at most {MAX_BUILDINGS} per process, got {len(ids)}")
    return ids


class FleetSession:
    """A process's one Zenoh session and liveliness view, shared by a :class:`NodeBase` per building.

    Use as a context manager around the nodes' own ``with node:`` blocks: it opens the session (as the
    one building's identity in secure mode, which therefore allows one building only), then each node
    attaches to it; on exit (after the nodes have left) the session closes. ``shared_inbox``: every
    building's subscriptions feed one :class:`Inbox` (the twin waits on all its buildings' commands at once);
    otherwise each building keeps its own (a thread per building waits on it).
    """

    def __init__(self, role: str, site: str, buildings: list[str], listen=(), connect=(), mode: str | None = "peer",
                 *, zenoh_file: str | None = None, secure: str | None = None, announce_on_enter: bool = True,
                 shared_inbox: bool = False, inbox_size: int = 10_000):
        if not buildings:
            raise ValueError(f"{role}: a fleet process needs at least one building")
        if secure and len(buildings) > 1:
            raise ValueError(f"{role}: secure mode gives a process the certificate of one building; "
                             f"{len(buildings)} buildings need a process each (cotwin run --procs {len(buildings)})")
        self.role, self.site, self.buildings = role, site, list(buildings)
        self.listen, self.connect, self.mode = list(listen), list(connect), mode
        self.zenoh_file, self.secure = zenoh_file, secure
        self.stop = StopFlag()
        self.session: zenoh.Session | None = None
        self.peers: Liveliness | None = None
        self.inbox = Inbox(inbox_size * len(buildings)) if shared_inbox else None
        self.nodes: dict[str, NodeBase] = {}
        for b in self.buildings:
            node = NodeBase(role, site, b, self.listen, self.connect, mode, announce_on_enter=announce_on_enter,
                            zenoh_file=zenoh_file, secure=secure, shared=self, inbox_size=inbox_size)
            if self.inbox is not None:
                node.inbox = self.inbox
            node.stop = self.stop
            self.stop.watch(node.inbox)
            self.nodes[b] = node

    def __enter__(self) -> FleetSession:
        conf = zenoh_config(self.listen, self.connect, self.mode, zenoh_file=self.zenoh_file, secure=self.secure,
                            role=self.role, site=self.site, building=self.buildings[0])
        try:
            self.session = zenoh.open(conf)
        except zenoh.ZError as e:
            raise ValueError(f"{self.role}: cannot open the Zenoh session (mode {conf.get_json('mode')}, listen "
                             f"{conf.get_json('listen/endpoints')}, connect {conf.get_json('connect/endpoints')}): "
                             f"{e}") from None
        self.peers = Liveliness(self.session, f"cotwin/{self.site}/*/alive/*", self._on_liveliness)
        log.info("%s: session %s open for %d building(s) (listen %s, connect %s)", self.role,
                 self.session.info.zid(), len(self.buildings), self.listen, self.connect)
        return self

    def __exit__(self, *exc) -> None:
        if self.peers is not None:
            self.peers.undeclare()
        if self.session is not None:
            self.session.close()
            self.session = None
        log.info("%s: fleet session closed", self.role)

    def _on_liveliness(self, key: str, alive: bool) -> None:
        """A token change goes to the node of its building (which logs and counts it as a single-building
        process would); tokens of other buildings and of the site's processes are logged once here."""
        info = parse_key(key)
        node = None if info is None or info.building == SITE_BUILDING else self.nodes.get(info.building)
        if node is not None:
            node._on_liveliness(key, alive)
        else:
            log.debug("%s: %s %s", self.role, key, "alive" if alive else "gone")
            if info is not None and info.building == SITE_BUILDING:
                for n in self.nodes.values():
                    n.inbox.wake()


def serve_buildings(fleet: FleetSession, serve, name: str) -> dict[str, dict]:
    """Run ``serve(node)`` -- one building's whole loop (entering its node), as the single-building process runs
    it -- for every
    building of ``fleet``: on the calling thread for one building, else in a thread each. Returns each
    building's result; a building whose loop raised gets ``{"error": ...}`` (the others go on), and when
    every building's loop has ended the process stops."""
    results: dict[str, dict] = {}
    lock = threading.Lock()

    def one(b: str) -> None:
        node = fleet.nodes[b]
        try:
            out = serve(node)
        except Exception as e:  # noqa: BLE001 - one building's failure must not take the others down
            log.exception("%s %s: stopped by an error: %s", fleet.role, b, e)
            out = {"error": f"{type(e).__name__}: {e}"}
        with lock:
            results[b] = out

    if len(fleet.buildings) == 1:
        b = fleet.buildings[0]
        results[b] = serve(fleet.nodes[b])
        return results
    threads = [threading.Thread(target=one, args=(b,), name=f"{name}-{b}", daemon=True) for b in fleet.buildings]
    for t in threads:
        t.start()
    for t in threads:
        while t.is_alive():
            t.join(0.5)
    return results
