"""Make the monitor's recordings and screenshots for the docs, from fresh runs (``docs/monitor.md``).

    python tools/monitor_figures.py                 # everything: 13 minutes on a shared 2-core machine
    python tools/monitor_figures.py --only live     # one of: sample mpc two killed live replay

Writes ``recordings/sample-noisy-summer-rule-kalman.rrd`` (the shipped sample) and, in
``docs/figures/monitor/``: ``overview.png`` and ``estimator.png`` (the sample), ``mpc-overview.png`` and
``mpc-controller.png`` (the default ``cotwin run``, the cursor at 14:00 so that the plan is the one made
then), ``two-buildings-site.png`` (two buildings, the site overview), ``killed-controller.png`` (a
controller killed and replaced mid-run: the event log and the lanes), ``live.png`` (a viewer on
``cotwin run --serve`` while the run goes on) and ``replay.png`` (the sample replayed into the MPC).
Each shot is taken by ``tools/screenshot.py`` (Rerun's own viewer, headless); the viewer's report on the
views is printed, and the script fails if it has one.
"""

from __future__ import annotations

import argparse
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
FIG = ROOT / "docs" / "figures" / "monitor"
SAMPLE = ROOT / "recordings" / "sample-noisy-summer-rule-kalman.rrd"
NOISY = "examples/noisy-summer.toml"


def cotwin(*args: str, timeout: float = 600.0) -> None:
    print("+ cotwin", " ".join(args), flush=True)
    done = subprocess.run([sys.executable, "-m", "bridge.cli", *args], cwd=ROOT, timeout=timeout,
                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    if done.returncode != 0:
        raise SystemExit(f"cotwin {' '.join(args)} failed ({done.returncode}):\n{done.stderr[-3000:]}")


def shot(source: Path | str, name: str, *extra: str) -> None:
    cmd = [sys.executable, str(ROOT / "tools" / "screenshot.py"), str(source), "--out", str(FIG / name), *extra]
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    print(done.stdout.strip() or done.stderr.strip()[-2000:], flush=True)
    if done.returncode != 0:
        raise SystemExit(f"screenshot {name} failed: {done.stderr[-2000:]}")


def sample(tmp: Path) -> None:
    cotwin("run", "--scenario", NOISY, "--controller", "rule", "--estimator", "kalman", "--record", str(SAMPLE))
    shot(SAMPLE, "overview.png")
    shot(SAMPLE, "estimator.png", "--tab", "estimator")


def mpc(tmp: Path) -> None:
    rec = tmp / "mpc.rrd"
    cotwin("run", "--record", str(rec))  # the default: kolkata-summer, the integrated MPC, the Kalman filter
    shot(rec, "mpc-overview.png", "--time", "14:00")
    shot(rec, "mpc-controller.png", "--tab", "controller", "--time", "14:00")


def two(tmp: Path) -> None:
    rec = tmp / "two.rrd"
    cotwin("run", "--scenario", NOISY, "--buildings", "2", "--record", str(rec))
    shot(rec, "two-buildings-site.png", "--tab", "site")


def replay(tmp: Path) -> None:
    rec = tmp / "replay.rrd"
    cotwin("replay", str(SAMPLE), "--estimator", "kalman", "--controller", "mpc", "--record", str(rec))
    shot(rec, "replay.png", "--time", "14:00")


def killed(tmp: Path) -> None:
    """Twin (realtime, 1.5 s a slot), recorder and a rule controller; the controller is killed (SIGKILL) at
    04:00 and a second one started once the twin has fallen back (its start-up takes seconds, more on a
    loaded machine: the twin runs on its fallback meanwhile). Fails if the second never took over."""
    import zenoh

    from bridge.messages import decode
    from bridge.session import loopback_endpoint, zenoh_config

    rec = tmp / "killed.rrd"
    eps = [loopback_endpoint() for _ in range(5)]  # twin, recorder, controller 1, controller 2, this script
    every = [a for ep in eps[:2] for a in ("--connect", ep)]
    seen: dict[int, bool] = {}
    session = zenoh.open(zenoh_config([eps[4]], []))
    sub = session.declare_subscriber("cotwin/kolkata/b1/measurement", lambda s: seen.__setitem__(
        (m := decode(s.payload.to_bytes(), kind="measurement")).slot, m.fallback))

    def until(pred, timeout_s: float = 120.0) -> None:
        deadline = time.monotonic() + timeout_s
        while not pred():
            if time.monotonic() > deadline:
                raise SystemExit("the run with a killed controller did not go as planned")
            time.sleep(0.05)
    logs = tmp / "killed-logs"
    logs.mkdir(exist_ok=True)

    def start(name, *args):
        f = open(logs / f"{name}.log", "w")  # noqa: SIM115 - closed by the OS with the process
        return subprocess.Popen([sys.executable, "-m", "bridge.cli", "-v", *args], cwd=ROOT, stdout=f, stderr=f)

    recorder = start("recorder", "record", "--out", str(rec), "--listen", eps[1], "--connect", eps[0])
    twin = start("twin", "twin", "--scenario", NOISY, "--clock", "realtime", "--speed", "1200", "--timeout", "0.3",
                 "--absent-wait", "0.3", "--wait-for", "controller,recorder", "--listen", eps[0], "--connect", eps[1],
                 "--connect", eps[4])
    first = start("controller1", "control", "--controller", "rule", "--listen", eps[2], *every)
    until(lambda: max(seen, default=-1) >= 8)  # 04:00
    first.send_signal(signal.SIGKILL)
    until(lambda: sum(seen.values()) >= 1)  # the twin is on its fallback
    second = start("controller2", "control", "--controller", "rule", "--listen", eps[3], *every)
    twin.wait(300)
    for p in (second, recorder):
        p.send_signal(signal.SIGINT)
        p.wait(60)
    sub.undeclare()
    session.close()
    if seen.get(48, True):  # the closing measurement flags the last slot: the replacement never took over
        raise SystemExit(f"the second controller did not take over before the end of the day (logs in {logs})")
    shot(rec, "killed-controller.png", "--time", "08:00")


def live(tmp: Path) -> None:
    """``cotwin run --serve`` at 1800 simulated seconds a wall second; a viewer opens the printed URL once
    the run has reached 14:00 (watched through the run's local endpoint, as ``cotwin record`` joins)."""
    import zenoh

    from bridge.launcher import LOCAL_ENDPOINT
    from bridge.messages import decode
    from bridge.session import zenoh_config

    slots: list[int] = []
    session = zenoh.open(zenoh_config([], [LOCAL_ENDPOINT]))
    sub = session.declare_subscriber("cotwin/kolkata/b1/measurement",
                                     lambda s: slots.append(decode(s.payload.to_bytes(), kind="measurement").slot))
    p = subprocess.Popen([sys.executable, "-m", "bridge.cli", "run", "--serve", "--no-web", "--clock", "realtime",
                          "--speed", "1800", "--serve-linger", "2", "--record", str(tmp / "live.rrd")], cwd=ROOT,
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    url = None
    for line in p.stderr:
        m = re.search(r"live view: rerun (rerun\+http://\S+)", line)
        if m:
            url = m.group(1)
            break
    if url is None:
        raise SystemExit("cotwin run --serve printed no URL")
    deadline = time.monotonic() + 300
    while max(slots, default=-1) < 28 and time.monotonic() < deadline:  # 14:00
        time.sleep(0.1)
    shot(url, "live.png")
    sub.undeclare()
    session.close()
    p.stderr.close()
    p.wait(120)


STEPS = {"sample": sample, "mpc": mpc, "two": two, "killed": killed, "live": live, "replay": replay}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--only", choices=list(STEPS), action="append", help="make only these (repeatable)")
    args = ap.parse_args()
    FIG.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="cotwin-figures-") as d:
        for name in args.only or list(STEPS):
            t0 = time.perf_counter()
            STEPS[name](Path(d))
            print(f"{name}: {time.perf_counter() - t0:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
