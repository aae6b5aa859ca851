"""The ``cotwin certs`` and ``cotwin router`` subcommands (registered by :mod:`bridge.cli`)."""

from __future__ import annotations

import json

from .session import add_zenoh_args

__all__ = ["add_subcommands", "cmd_certs", "cmd_router"]


def _buildings(text: str) -> list[str]:
    out = [b.strip() for b in text.split(",") if b.strip()]
    if not out:
        raise ValueError(f"--buildings must list building ids separated by commas, got {text!r}")
    return out


def cmd_certs(args) -> int:
    from .security import make_certs

    out = make_certs(args.site, _buildings(args.buildings), args.out, days=args.days, ca_days=args.ca_days,
                     sans=args.san)
    if args.json:
        print(json.dumps(out))
        return 0
    print(f"cotwin certs: site {out['site']}, buildings {', '.join(out['buildings'])}, in {out['out']}")
    print(f"site CA: {out['ca']} ({out['out']}/ca.crt; its key {out['out']}/private/ca.key: keep it offline)")
    w = max(len(cn) for cn in out["issued"] + out["kept"]) + 2
    for cn in out["issued"]:
        print(f"  {cn:<{w}}issued, valid until {out['expires']}")
    for cn in out["kept"]:
        print(f"  {cn:<{w}}kept")
    print(f"names the certificates answer to: {', '.join(out['sans'])}")
    print(f"access control: {out['acl']}; a Zenoh configuration per identity: {out['out']}/<name>/zenoh.json5")
    return 0


def cmd_router(args) -> int:
    from .router import run_router

    out = run_router(site=args.site, listen=args.listen, connect=args.connect, zenoh_file=args.zenoh_file,
                     secure=args.secure)
    print(json.dumps(out) if args.json else f"cotwin router: stopped after {out['up_s']:.1f} s")
    return 0


def add_subcommands(sub, add_controller_args=None) -> None:
    s = sub.add_parser("certs", help="make a site CA, a certificate per role and building, the access control "
                                     "and Zenoh configurations for secure mode")
    s.add_argument("--site", required=True, help="site id (no '.')")
    s.add_argument("--buildings", required=True, help="building ids separated by commas, e.g. b1,b2")
    s.add_argument("--out", required=True, help="folder to write (an existing one of the same site is extended)")
    s.add_argument("--days", type=int, default=365, help="validity of the certificates [days] (default 365)")
    s.add_argument("--ca-days", type=int, default=3650, help="validity of a new site CA [days] (default 3650)")
    s.add_argument("--san", action="append", default=[], metavar="NAME",
                   help="host name or address the processes are reached at, added to every certificate "
                        "(repeatable; localhost, 127.0.0.1 and ::1 always are)")
    s.add_argument("--json", action="store_true")
    s.set_defaults(func=cmd_certs)

    s = sub.add_parser("router", help="a Zenoh router for the site (clients connect to it), with the same security")
    s.add_argument("--json", action="store_true")
    add_zenoh_args(s, building=False, modes=("router",), codec=False)
    s.set_defaults(func=cmd_router)
