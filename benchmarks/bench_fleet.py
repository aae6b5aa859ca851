"""How a fleet scales: ``cotwin run --buildings N`` with one process per role for the whole site.

For each row (buildings x controller), one lockstep day of ``kolkata-summer`` through a ``cotwin router``
(every process its client): one twin process stepping all N buildings, one estimator (Kalman) and one
controller process serving all N, and (unless ``--no-record``) the recorder. Reported:

- start-up: from the launch to the twin's first slot (process start, imports, links, every building's
  config query, estimator and controller built, every token seen) [s];
- per-slot wall time of the twin (publish every building's messages, wait for every command, one batched
  plant step), median and p95 over the day's slots [ms];
- loop: the day after start-up [s]; total: launch to the end, processes stopped [s];
- peak memory: the largest sum, sampled every 0.25 s, of the resident set sizes of this process (the
  launcher) and every process it started [MB];
- fallback slots (commands that came too late or never) over all buildings, and late commands (those
  that came after their slot's deadline: a fallback slot without one is a command that never came).

Aims (issue 12): 256 buildings with the rule controller in <= 60 s after start-up and <= 4 GB in all;
64 buildings with the MPC in <= 120 s.

    nice -n 10 python benchmarks/bench_fleet.py [--rule 16,64,256] [--mpc 16,64] [--solver piqp] [--json]

Prints a table and, as its last line, one JSON object whose keys carry their units.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

PAGE_KB = os.sysconf("SC_PAGE_SIZE") // 1024


def _children() -> dict[int, int]:
    """pid -> parent pid of every process on the machine (from /proc)."""
    out = {}
    for name in os.listdir("/proc"):
        if not name.isdigit():
            continue
        try:
            with open(f"/proc/{name}/stat") as f:
                stat = f.read()
            out[int(name)] = int(stat.rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
    return out


def _role(pid: int) -> str:
    """The cotwin subcommand a process runs (twin, control, ...), or ``launcher`` for this one."""
    if pid == os.getpid():
        return "launcher"
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            argv = [a.decode(errors="replace") for a in f.read().split(b"\0") if a]
    except OSError:
        return "?"
    words = [a for a in argv[argv.index("bridge.cli") + 1:] if not a.startswith("-")] if "bridge.cli" in argv else []
    return words[0] if words else (argv[0] if argv else "?")


def _rss_kb(pid: int) -> int:
    try:
        with open(f"/proc/{pid}/statm") as f:
            return int(f.read().split()[1]) * PAGE_KB
    except (OSError, IndexError, ValueError):
        return 0


class MemorySampler:
    """Peak of the summed RSS of this process and all its descendants, sampled in a thread."""

    def __init__(self, period_s: float = 0.25):
        self.period_s = period_s
        self.peak_kb = 0
        self.peak_procs = 0
        self.by_role: dict[str, int] = {}
        """Largest RSS seen of each kind of process (the sum over processes of that kind). [kB]"""
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)

    def _loop(self) -> None:
        me = os.getpid()
        while not self._stop.is_set():
            parents = _children()
            family, frontier = {me}, [me]
            while frontier:
                p = frontier.pop()
                kids = [c for c, pp in parents.items() if pp == p and c not in family]
                family.update(kids)
                frontier.extend(kids)
            rss = {p: _rss_kb(p) for p in family}
            total = sum(rss.values())
            roles: dict[str, int] = {}
            for p, kb in rss.items():
                if kb:
                    r = _role(p)
                    roles[r] = roles.get(r, 0) + kb
            for r, kb in roles.items():
                self.by_role[r] = max(self.by_role.get(r, 0), kb)
            if total > self.peak_kb:
                self.peak_kb, self.peak_procs = total, len(family)
            self._stop.wait(self.period_s)

    def __enter__(self) -> MemorySampler:
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(5)


def bench(buildings: int, controller: str, options: dict, record: bool, estimator: str, codec: str = "json") -> dict:
    import tempfile

    from bridge.launcher import RunOptions, run

    with tempfile.TemporaryDirectory(prefix="bench-fleet-") as tmp:
        opts = RunOptions(scenario="kolkata-summer", controller=controller, options=dict(options), days=1,
                          buildings=buildings, estimator=estimator, router=True, no_record=not record,
                          record=str(Path(tmp) / "fleet.rrd") if record else None, keep_samples=True,
                          timeout_s=120.0, start_timeout_s=600.0, verbose=False, codec=codec)
        t0 = time.time()
        with MemorySampler() as mem:
            r = run(opts)
        wall = time.time() - t0
    blds = [s for s in r["buildings"].values() if isinstance(s, dict) and "slots" in s]
    slot = blds[0]["slot_wall_ms"] if blds else {}
    return {"buildings": buildings, "controller": controller + (f"/{options['solver']}" if "solver" in options else ""),
            "complete": bool(r.get("complete")), "processes": len(r.get("exit_codes", {})),
            "startup_s": r["timing"]["startup_s"], "loop_s": r["timing"]["loop_s"], "total_s": wall,
            "slot_median_ms": slot.get("p50"), "slot_p95_ms": slot.get("p95"),
            "peak_rss_mb": mem.peak_kb / 1024.0,
            "peak_rss_by_process_mb": {k: round(v / 1024.0) for k, v in sorted(mem.by_role.items())},
            "fallback_slots": sum(len(s["fallback_slots"]) for s in blds),
            "stale_commands": sum(s.get("stale_commands", 0) for s in blds),
            "cost_rs_mean": sum(s["kpis"]["cost_rs"] for s in blds) / max(len(blds), 1)}


def format_table(rows: list[dict]) -> str:
    hdr = (f"{'buildings':>9} {'controller':>12} {'procs':>5} {'start-up':>9} {'slot med':>9} {'slot p95':>9} "
           f"{'loop':>7} {'total':>7} {'peak RSS':>9} {'fallback':>8} {'late':>5}")
    lines = [hdr, "-" * len(hdr)]
    for r in rows:
        lines.append(f"{r['buildings']:>9} {r['controller']:>12} {r['processes']:>5} {r['startup_s']:>7.1f} s "
                     f"{r['slot_median_ms']:>6.0f} ms {r['slot_p95_ms']:>6.0f} ms {r['loop_s']:>5.1f} s "
                     f"{r['total_s']:>5.1f} s {r['peak_rss_mb']:>6.0f} MB {r['fallback_slots']:>8} "
                     f"{r['stale_commands']:>5}"
                     + ("" if r["complete"] else "  (incomplete)"))
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rule", default="16,64,256", help="fleet sizes with the rule controller")
    ap.add_argument("--mpc", default="16,64", help="fleet sizes with the integrated MPC")
    ap.add_argument("--solver", default=None, help="the MPC's QP solver (default: the MPC's own)")
    ap.add_argument("--estimator", default="kalman")
    ap.add_argument("--no-record", action="store_true", help="run without the recorder")
    ap.add_argument("--codec", choices=["json", "compact"], default="json",
                    help="how every process publishes numeric arrays (cotwin run --codec)")
    ap.add_argument("--json", action="store_true", help="print only the JSON line")
    args = ap.parse_args()
    plan = [(int(n), "rule", {}) for n in args.rule.split(",") if n]
    mpc_opts = {"solver": args.solver} if args.solver else {}
    plan += [(int(n), "mpc", mpc_opts) for n in args.mpc.split(",") if n]
    rows = []
    for n, ctrl, options in plan:
        if not args.json:
            print(f"... {n} buildings, {ctrl}", file=sys.stderr, flush=True)
        rows.append(bench(n, ctrl, options, not args.no_record, args.estimator, args.codec))
        if not args.json:
            print(format_table(rows[-1:]).splitlines()[-1], file=sys.stderr, flush=True)
    if not args.json:
        print(f"one lockstep day (48 slots) of kolkata-summer through a cotwin router, estimator {args.estimator}, "
              f"{'no recorder' if args.no_record else 'recorder on'}, codec {args.codec}, "
              f"{os.cpu_count()} cores (shared)")
        print(format_table(rows))
        for r in rows:
            print(f"peak RSS by process, {r['buildings']} {r['controller']}: "
                  + ", ".join(f"{k} {v} MB" for k, v in r["peak_rss_by_process_mb"].items()))
        print("procs: processes started (router, twin, estimator, controller, recorder); slot: the twin's wall time "
              "per slot for all buildings; peak RSS: summed over the launcher and every process it started")
    out = {}
    for r in rows:
        tag = f"{r['controller'].replace('/', '_')}_{r['buildings']}"
        out.update({f"{tag}_startup_s": r["startup_s"], f"{tag}_slot_median_ms": r["slot_median_ms"],
                    f"{tag}_slot_p95_ms": r["slot_p95_ms"], f"{tag}_loop_s": r["loop_s"],
                    f"{tag}_total_s": r["total_s"],
                    f"{tag}_peak_rss_mb": r["peak_rss_mb"], f"{tag}_fallback_slots": r["fallback_slots"],
                    f"{tag}_late_commands": r["stale_commands"],
                    f"{tag}_processes": r["processes"], f"{tag}_complete": r["complete"]})
    print(json.dumps(out))


if __name__ == "__main__":
    main()
