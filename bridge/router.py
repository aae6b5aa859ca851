"""``cotwin router``: a Zenoh router as a cotwin process (a zenoh-python session opened in router mode; no
``zenohd`` needed).

The other processes run as its clients (``--mode client --connect <endpoint>``) or as peers connected
to it; it forwards between them, and -- in secure mode -- it is where the site's access control filters
what each client may say before anything is forwarded (the processes behind it admit what the router
forwards: its identity ``router.<site>`` may send everything under ``cotwin/<site>/**``). It declares the
liveliness token ``cotwin/<site>/_site/alive/router`` and logs every change in the number of sessions it
holds. It stops on SIGINT/SIGTERM.
"""

from __future__ import annotations

import logging
import time

import zenoh

from .keys import site_keys
from .session import StopFlag, zenoh_config

__all__ = ["run_router", "DEFAULT_ROUTER_PORT"]

log = logging.getLogger("cotwin.router")

DEFAULT_ROUTER_PORT = 7447


def _sessions(session: zenoh.Session) -> tuple[int, int]:
    """(peers, routers) this router holds sessions with; clients are not listed by Zenoh's info."""
    info = session.info
    return len(list(info.peers_zid())), len(list(info.routers_zid()))


def run_router(*, site: str, listen=(), connect=(), zenoh_file: str | None = None, secure: str | None = None,
               poll_s: float = 1.0, stop: StopFlag | None = None) -> dict:
    """Run the router until SIGINT/SIGTERM (or ``stop`` is set); returns what it saw."""
    listen = list(listen) or [f"{'tls' if secure else 'tcp'}/127.0.0.1:{DEFAULT_ROUTER_PORT}"]
    conf = zenoh_config(listen, list(connect), "router", zenoh_file=zenoh_file, secure=secure, role="router",
                        site=site)
    stop = stop or StopFlag().install()
    t0 = time.monotonic()
    most = (0, 0)
    with zenoh.open(conf) as session:
        token = session.liveliness().declare_token(site_keys(site).alive("router"))
        log.info("router %s for site %s: listening on %s%s%s", session.info.zid(), site, ", ".join(listen),
                 f", connected to {', '.join(connect)}" if connect else "", ", secure mode" if secure else "")
        last = None
        while not stop:
            now = _sessions(session)
            if now != last:
                log.info("router: %d peer and %d router sessions", *now)
                last = now
                most = (max(most[0], now[0]), max(most[1], now[1]))
            stop.wait(poll_s)
        token.undeclare()
    log.info("router: stopped after %.1f s", time.monotonic() - t0)
    return {"site": site, "listen": listen, "connect": list(connect), "secure": bool(secure),
            "most_peers": most[0], "most_routers": most[1], "up_s": time.monotonic() - t0}
