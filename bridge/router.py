"""``cotwin router``: a Zenoh router as a cotwin process (a zenoh-python session opened in router mode; no
``zenohd`` needed).

The other processes run as its clients (``--mode client --connect <endpoint>``) or as peers connected
to it; it forwards between them, and -- in secure mode -- it is where the site's access control filters
what each client may say before anything is forwarded (the processes behind it admit what the router
forwards: its identity ``router.<site>`` may send everything under ``cotwin/<site>/**``). It declares the
liveliness token ``cotwin/<site>/_site/alive/router`` and logs every change in the number of sessions it
holds, as Zenoh reports it (clients, peers and routers, with the certificate's common name in secure
mode). It stops on SIGINT/SIGTERM.
"""

from __future__ import annotations

import logging
import threading
import time

import zenoh

from .keys import site_keys
from .session import StopFlag, zenoh_config

__all__ = ["run_router", "SessionLog", "DEFAULT_ROUTER_PORT"]

log = logging.getLogger("cotwin.router")

DEFAULT_ROUTER_PORT = 7447


class SessionLog:
    """Logs every session the router gains or loses, as Zenoh reports it (transport and link events): what
    the remote is (client, peer, router), where it comes from and, over TLS, its certificate's name."""

    def __init__(self, session: zenoh.Session):
        self._lock = threading.Lock()
        self.whatami: dict[str, str] = {}
        self.now: dict[str, dict] = {}
        self.seen: dict[str, dict] = {}
        self.most = 0
        self._listeners = [session.info.declare_transport_events_listener(self._transport, history=True),
                           session.info.declare_link_events_listener(self._link, history=True)]

    def _transport(self, event) -> None:
        with self._lock:
            self.whatami[str(event.transport.zid)] = str(event.transport.whatami).lower().rsplit(".", 1)[-1]

    def _link(self, event) -> None:
        link = event.link
        zid = str(link.zid)
        with self._lock:
            info = {"whatami": self.whatami.get(zid, "?"), "from": str(link.dst), "cn": link.auth_identifier}
            name = f"{info['whatami']} {zid[:8]}" + (f" ({info['cn']})" if info["cn"] else "")
            if event.kind == zenoh.SampleKind.PUT:
                self.now[zid] = self.seen[zid] = info
                self.most = max(self.most, len(self.now))
                log.info("router: + %s from %s (%d sessions)", name, info["from"], len(self.now))
            else:
                self.now.pop(zid, None)
                log.info("router: - %s left (%d sessions)", name, len(self.now))

    def close(self) -> None:
        for listener in self._listeners:
            try:
                listener.undeclare()
            except Exception:  # noqa: BLE001 - shutting down
                pass


def run_router(*, site: str, listen=(), connect=(), zenoh_file: str | None = None, secure: str | None = None,
               stop: StopFlag | None = None) -> dict:
    """Run the router until SIGINT/SIGTERM (or ``stop`` is set); returns what it saw."""
    listen = list(listen) or [f"{'tls' if secure else 'tcp'}/127.0.0.1:{DEFAULT_ROUTER_PORT}"]
    conf = zenoh_config(listen, list(connect), "router", zenoh_file=zenoh_file, secure=secure, role="router",
                        site=site)
    stop = stop or StopFlag().install()
    t0 = time.monotonic()
    with zenoh.open(conf) as session:
        sessions = SessionLog(session)
        token = session.liveliness().declare_token(site_keys(site).alive("router"))
        log.info("router %s for site %s: listening on %s%s%s", session.info.zid(), site, ", ".join(listen),
                 f", connected to {', '.join(connect)}" if connect else "", ", secure mode" if secure else "")
        while not stop:
            stop.wait(1.0)
        token.undeclare()
        sessions.close()
    log.info("router: stopped after %.1f s (%d sessions seen)", time.monotonic() - t0, len(sessions.seen))
    return {"site": site, "listen": listen, "connect": list(connect), "secure": bool(secure),
            "most_sessions": sessions.most, "sessions_seen": len(sessions.seen),
            "identities": sorted({s["cn"] for s in sessions.seen.values() if s["cn"]}), "up_s": time.monotonic() - t0}
