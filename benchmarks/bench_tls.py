"""What secure mode costs in latency: mutual TLS and the access-control list against plain TCP, measured in
the same run on this machine.

1. **Per hop** (ping-pong between two processes): the bench publishes a real measurement payload of the
   twin (slot 20, about 1.4 kB of JSON; ``--payload forecast``: its forecast) on
   ``cotwin/<site>/b1/measurement`` as the plant; an echo process (the controller's identity) answers each
   one on ``cotwin/<site>/b1/command`` with the same bytes.
   Per hop = round trip / 2. Three links: ``open`` (tcp), ``tls`` (mutual TLS, no ACL) and ``secure``
   (mutual TLS plus the site's ACL, i.e. ``--secure``); and the same through a ``cotwin router`` (two hops
   each way, open and secure; per hop = round trip / 4). The links take turns, ``--block`` ping-pongs
   each, so that they share the machine's state; the differences are also given block by block (paired),
   which is what to read on a busy machine.
2. **In the loop**: ``cotwin run`` lockstep (twin and rule controller, no estimator, no recorder), open and
   ``--secure``, alternately, ``--repeats`` times each: the twin's measurement-to-command latency
   (slots 1.. of every repeat), which crosses two hops and includes the controller's work.

Prints a table and, as its last line, one JSON object whose keys say their units.

    python benchmarks/bench_tls.py [--rounds 3000] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SITE = "bench"


def _payload(kind: str = "measurement") -> bytes:
    """A real measurement (or forecast, H = 48) of the twin: slot 20 of the default scenario, sensor noise on."""
    from bridge.convert import forecast_to_msg
    from bridge.messages import encode
    from bridge.twin_node import TwinOptions, _Twin

    class _Node:  # the twin's message building needs only these from its node
        site, building, n_zones = SITE, "b1", None

    twin = _Twin(TwinOptions(), _Node())
    for _ in range(20):
        twin.sim.step(twin.fallback_ctrl.safe_setpoints(twin.sim.observe()))
    obs = twin.sim.observe()
    if kind == "forecast":
        return encode(forecast_to_msg(twin.sim.forecast(48), twin.header(20)))
    return encode(twin.measurement(20, obs, False))


def _conf(kind: str, role: str, listen: list[str], connect: list[str], certs: str, mode: str = "peer"):
    """A Zenoh configuration: ``open`` tcp, ``tls`` mutual TLS without ACL, ``secure`` mTLS plus the ACL."""
    from bridge.session import zenoh_settings

    secure = certs if kind in ("tls", "secure") else None
    s = zenoh_settings(listen, connect, mode, secure=secure, role=role, site=SITE, building="b1")
    if kind == "tls":
        s.pop("access_control")
    return s


def echo_main(kind: str, listen: str, connect: str | None, certs: str, ready: str) -> int:
    """The echo process: every measurement comes straight back as a command (same bytes)."""
    import zenoh

    from bridge.keys import Keys

    keys = Keys(SITE, "b1")
    conf = _conf(kind, "controller", [listen] if listen else [], [connect] if connect else [], certs,
                 "client" if connect else "peer")
    with zenoh.open(zenoh.Config.from_json5(json.dumps(conf))) as session:
        pub = session.declare_publisher(keys.command)
        sub = session.declare_subscriber(keys.measurement, lambda s: pub.put(s.payload.to_bytes()))
        Path(ready).write_text("ready")
        try:
            while True:
                time.sleep(1)
        except KeyboardInterrupt:
            pass
        sub.undeclare()
    return 0


class Pinger:
    def __init__(self, name: str, conf: dict, payload: bytes):
        import zenoh

        from bridge.keys import Keys

        keys = Keys(SITE, "b1")
        self.name = name
        self.session = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
        self.pub = self.session.declare_publisher(keys.measurement)
        self.got = threading.Event()
        self.expect = b""
        self.sub = self.session.declare_subscriber(keys.command, self._pong)
        self.payload = payload
        self.samples_ms: list[float] = []

    def _pong(self, sample) -> None:
        if sample.payload.to_bytes()[:24] == self.expect:
            self.got.set()

    def ping(self, i: int, timeout: float = 2.0) -> float | None:
        tag = f"{i:024d}".encode()
        self.expect = tag
        self.got.clear()
        t0 = time.perf_counter()
        self.pub.put(tag + self.payload[24:])
        if not self.got.wait(timeout):
            return None
        return (time.perf_counter() - t0) * 1e3

    def warm(self, n: int = 50, timeout_s: float = 30.0) -> None:
        deadline = time.monotonic() + timeout_s
        ok = 0
        while ok < n:
            if time.monotonic() > deadline:
                raise RuntimeError(f"{self.name}: no echo within {timeout_s:.0f} s")
            ok += self.ping(-1 - ok, 0.2) is not None

    def close(self) -> None:
        self.sub.undeclare()
        self.pub.undeclare()
        self.session.close()


def bench_hops(rounds: int, block: int, certs: str, tmp: Path, payload_kind: str = "measurement") -> dict:
    from bridge.session import loopback_endpoint

    payload = _payload(payload_kind)
    procs, pingers = [], {}
    try:
        routers = {}
        for kind in ("open", "secure"):  # a router per kind, for the two-hop rows
            ep = loopback_endpoint(protocol="tcp" if kind == "open" else "tls")
            argv = [sys.executable, "-m", "bridge.cli", "router", "--site", SITE, "--listen", ep]
            if kind == "secure":
                argv += ["--secure", certs]
            procs.append(subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
            routers[kind] = ep
        links = [("open", "open", None), ("tls", "tls", None), ("secure", "secure", None),
                 ("open via router", "open", routers["open"]), ("secure via router", "secure", routers["secure"])]
        for name, kind, router in links:
            ready = tmp / f"ready-{name.replace(' ', '-')}"
            ep = None if router else loopback_endpoint(protocol="tcp" if kind == "open" else "tls")
            argv = [sys.executable, str(Path(__file__).resolve()), "--echo", kind, "--listen", ep or "",
                    "--certs", certs, "--ready", str(ready)] + (["--connect", router] if router else [])
            procs.append(subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
            deadline = time.monotonic() + 60
            while not ready.exists():
                if time.monotonic() > deadline:
                    raise RuntimeError(f"the echo of {name!r} did not start")
                time.sleep(0.05)
            conf = _conf(kind, "twin", [], [router or ep], certs, "client" if router else "peer")
            pingers[name] = Pinger(name, conf, payload)
            pingers[name].warm()
        lost = dict.fromkeys(pingers, 0)
        blocks: dict[str, list[float]] = {name: [] for name in pingers}  # median RTT of each block, per link
        done = 0
        while done < rounds:
            for name, p in pingers.items():
                got = []
                for i in range(block):
                    ms = p.ping(done + i)
                    if ms is None:
                        lost[name] += 1
                    else:
                        got.append(ms)
                p.samples_ms.extend(got)
                blocks[name].append(float(np.median(got)) if got else float("nan"))
            done += block
    finally:
        for p in pingers.values():
            p.close()
        for proc in procs:
            proc.terminate()
        for proc in procs:
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()
    out = {"payload_bytes": len(payload)}

    def paired(a: str, b: str) -> dict:
        """Per hop, b minus a: median and quartiles over the blocks (each pair of blocks ran back to back)."""
        hops = 2 if "router" in a else 1
        d = (np.asarray(blocks[b]) - np.asarray(blocks[a])) / (2 * hops)
        d = d[np.isfinite(d)]
        return {"median_ms": float(np.median(d)), "q25_ms": float(np.percentile(d, 25)),
                "q75_ms": float(np.percentile(d, 75)), "blocks": int(d.size)}

    out["diff"] = {"tls-open": paired("open", "tls"), "secure-open": paired("open", "secure"),
                   "secure-tls": paired("tls", "secure"),
                   "router secure-open": paired("open via router", "secure via router")}
    for name, p in pingers.items():
        hops = 2 if "router" in name else 1
        rtt = np.asarray(p.samples_ms)
        out[name] = {"hops": hops, "rtt_p50_ms": float(np.percentile(rtt, 50)),
                     "rtt_p99_ms": float(np.percentile(rtt, 99)),
                     "hop_p50_ms": float(np.percentile(rtt, 50)) / (2 * hops),
                     "hop_p99_ms": float(np.percentile(rtt, 99)) / (2 * hops), "samples": len(rtt), "lost": lost[name]}
    return out


def bench_loop(repeats: int, certs: str, tmp: Path) -> dict:
    from bridge.launcher import RunOptions, run

    lat = {"open": [], "secure": []}
    startup = {"open": [], "secure": []}
    for i in range(repeats):
        for kind in ("open", "secure"):
            r = run(RunOptions(scenario="kolkata-summer", controller="rule", estimator="none", sensor_noise=False,
                               no_record=True, keep_samples=True, verbose=False, site=SITE,
                               secure=certs if kind == "secure" else None, log_dir=str(tmp / f"run-{kind}-{i}")))
            if not r["complete"]:
                raise RuntimeError(f"{kind} run {i} did not complete: {r.get('logs')}")
            lat[kind].extend(r["buildings"]["b1"]["latency_samples_ms"][1:])
            startup[kind].append(r["timing"]["startup_s"])
    return {k: {"p50_ms": float(np.percentile(v, 50)), "p99_ms": float(np.percentile(v, 99)), "samples": len(v),
                "startup_s": float(np.median(startup[k]))} for k, v in lat.items()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--rounds", type=int, default=3000, help="ping-pongs per link")
    p.add_argument("--block", type=int, default=20, help="ping-pongs per link before moving to the next")
    p.add_argument("--repeats", type=int, default=3, help="cotwin run days per mode")
    p.add_argument("--payload", choices=["measurement", "forecast"], default="measurement",
                   help="what the ping carries (default a measurement; a forecast is the largest message)")
    p.add_argument("--echo", choices=["open", "tls", "secure"], help=argparse.SUPPRESS)
    p.add_argument("--listen", help=argparse.SUPPRESS)
    p.add_argument("--connect", help=argparse.SUPPRESS)
    p.add_argument("--certs", help=argparse.SUPPRESS)
    p.add_argument("--ready", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.echo:
        return echo_main(args.echo, args.listen, args.connect, args.certs, args.ready)

    from bridge.security import make_certs

    tmp = Path(tempfile.mkdtemp(prefix="cotwin-bench-tls-"))
    certs = make_certs(SITE, ["b1"], tmp / "certs")["out"]
    print(f"per hop: {args.rounds} ping-pongs per link ...", file=sys.stderr)
    hops = bench_hops(args.rounds, args.block, certs, tmp, args.payload)
    print(f"in the loop: {args.repeats} lockstep days per mode ...", file=sys.stderr)
    loop = bench_loop(args.repeats, certs, tmp)

    print(f"cotwin TLS benchmark: {os.cpu_count()} CPUs, Python {platform.python_version()}, "
          f"payload {hops['payload_bytes']} bytes (a {args.payload})")
    print(f"{'link':<20}{'hops':>5}{'RTT p50':>11}{'RTT p99':>11}{'hop p50':>11}{'hop p99':>11}{'lost':>6}")
    for name in ("open", "tls", "secure", "open via router", "secure via router"):
        h = hops[name]
        print(f"{name:<20}{h['hops']:>5}{h['rtt_p50_ms']:>8.3f} ms{h['rtt_p99_ms']:>8.3f} ms{h['hop_p50_ms']:>8.3f} ms"
              f"{h['hop_p99_ms']:>8.3f} ms{h['lost']:>6}")
    d50 = hops["secure"]["hop_p50_ms"] - hops["open"]["hop_p50_ms"]
    d99 = hops["secure"]["hop_p99_ms"] - hops["open"]["hop_p99_ms"]
    print(f"\nsecure minus open, per hop: p50 {d50 * 1e3:+.0f} us, p99 {d99 * 1e3:+.0f} us (all samples)")
    print(f"paired blocks of {args.block} back to back, per hop (median [quartiles] of the differences of the "
          "block medians):")
    for name, d in hops["diff"].items():
        print(f"  {name:<20}{d['median_ms'] * 1e3:+7.1f} us  [{d['q25_ms'] * 1e3:+.1f}, {d['q75_ms'] * 1e3:+.1f}]"
              f"  over {d['blocks']} blocks")
    print(f"\n{'cotwin run, lockstep':<26}{'latency p50':>13}{'latency p99':>13}{'start-up':>10}")
    for kind in ("open", "secure"):
        x = loop[kind]
        print(f"{kind:<26}{x['p50_ms']:>10.2f} ms{x['p99_ms']:>10.2f} ms{x['startup_s']:>8.1f} s")
    out = {"payload": args.payload, "payload_bytes": hops["payload_bytes"], "rounds": args.rounds,
           "repeats": args.repeats, "cpus": os.cpu_count()}
    for name, h in hops.items():
        if isinstance(h, dict) and "hops" in h:
            key = name.replace(" ", "_")
            out.update({f"{key}_hop_p50_ms": h["hop_p50_ms"], f"{key}_hop_p99_ms": h["hop_p99_ms"],
                        f"{key}_lost": h["lost"]})
    for name, d in hops["diff"].items():
        key = name.replace(" ", "_").replace("-", "_minus_")
        out.update({f"paired_{key}_hop_median_ms": d["median_ms"], f"paired_{key}_hop_q25_ms": d["q25_ms"],
                    f"paired_{key}_hop_q75_ms": d["q75_ms"]})
    out.update({"secure_minus_open_hop_p50_ms": d50, "secure_minus_open_hop_p99_ms": d99,
                "run_open_latency_p50_ms": loop["open"]["p50_ms"], "run_open_latency_p99_ms": loop["open"]["p99_ms"],
                "run_secure_latency_p50_ms": loop["secure"]["p50_ms"],
                "run_secure_latency_p99_ms": loop["secure"]["p99_ms"],
                "run_open_startup_s": loop["open"]["startup_s"], "run_secure_startup_s": loop["secure"]["startup_s"]})
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
