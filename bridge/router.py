"""``cotwin router``: a Zenoh router as a cotwin process (a zenoh-python session opened in router mode; no
``zenohd`` needed).

The other processes run as its clients (``--mode client --connect <endpoint>``) or as peers connected
to it; it forwards between them, and -- in secure mode -- it is where the site's access control filters
what each client may say before anything is forwarded (the processes behind it admit what the router
forwards: its identity ``router.<site>`` may send everything under ``cotwin/<site>/**``). It declares the
liveliness token ``cotwin/<site>/_site/alive/router`` and logs every change in the number of sessions it
holds (from its admin space: clients, peers and routers, with the certificate's common name in secure
mode). It stops on SIGINT/SIGTERM.
"""

from __future__ import annotations

import json
import logging
import time

import zenoh

from .keys import site_keys
from .session import StopFlag, zenoh_settings

__all__ = ["run_router", "sessions", "DEFAULT_ROUTER_PORT"]

log = logging.getLogger("cotwin.router")

DEFAULT_ROUTER_PORT = 7447


def sessions(session: zenoh.Session, timeout_s: float = 1.0) -> dict[str, dict]:
    """The sessions a router holds, from its own admin space: zid -> whatami (client, peer, router), the
    remote address and, over TLS, the common name of the remote certificate."""
    zid = str(session.info.zid())
    out: dict[str, dict] = {}
    for reply in session.get(f"@/{zid}/router", timeout=timeout_s):
        if reply.ok is not None:
            for s in json.loads(reply.ok.payload.to_bytes()).get("sessions", []):
                links = s.get("links") or [{}]
                out[s["peer"]] = {"whatami": s.get("whatami"), "from": links[0].get("dst"), "cn": None}
    for reply in session.get(f"@/{zid}/session/transport/unicast/*/link/*", timeout=timeout_s):
        if reply.ok is not None:
            peer = str(reply.ok.key_expr).split("/")[-3]
            if peer in out:
                out[peer]["cn"] = json.loads(reply.ok.payload.to_bytes()).get("auth_identifier")
    return out


def run_router(*, site: str, listen=(), connect=(), zenoh_file: str | None = None, secure: str | None = None,
               poll_s: float = 1.0, stop: StopFlag | None = None) -> dict:
    """Run the router until SIGINT/SIGTERM (or ``stop`` is set); returns what it saw."""
    listen = list(listen) or [f"{'tls' if secure else 'tcp'}/127.0.0.1:{DEFAULT_ROUTER_PORT}"]
    settings = zenoh_settings(listen, list(connect), "router", zenoh_file=zenoh_file, secure=secure, role="router",
                              site=site)
    # the admin space lists the router's sessions (and, over TLS, who they are); in secure mode the ACL keeps
    # remote queries out of it (only cotwin/<site>/** is allowed)
    settings.setdefault("adminspace", {}).update({"enabled": True, "permissions": {"read": True, "write": False}})
    conf = zenoh.Config.from_json5(json.dumps(settings))
    stop = stop or StopFlag().install()
    t0 = time.monotonic()
    seen: dict[str, dict] = {}
    most = 0
    with zenoh.open(conf) as session:
        token = session.liveliness().declare_token(site_keys(site).alive("router"))
        log.info("router %s for site %s: listening on %s%s%s", session.info.zid(), site, ", ".join(listen),
                 f", connected to {', '.join(connect)}" if connect else "", ", secure mode" if secure else "")
        now: dict[str, dict] = {}
        while not stop:
            try:
                current = sessions(session)
            except Exception as e:  # noqa: BLE001 - the listing is for the log; routing goes on regardless
                log.debug("router: admin space not readable: %s", e)
                current = now
            for zid in current.keys() - now.keys():
                s = current[zid]
                log.info("router: + %s %s%s from %s", s["whatami"], zid[:8], f" ({s['cn']})" if s["cn"] else "",
                         s["from"])
            for zid in now.keys() - current.keys():
                s = now[zid]
                log.info("router: - %s %s%s left", s["whatami"], zid[:8], f" ({s['cn']})" if s["cn"] else "")
            now = current
            seen.update(current)
            most = max(most, len(current))
            stop.wait(poll_s)
        token.undeclare()
    log.info("router: stopped after %.1f s (%d sessions seen)", time.monotonic() - t0, len(seen))
    return {"site": site, "listen": listen, "connect": list(connect), "secure": bool(secure), "most_sessions": most,
            "sessions_seen": len(seen), "identities": sorted({s["cn"] for s in seen.values() if s["cn"]}),
            "up_s": time.monotonic() - t0}
