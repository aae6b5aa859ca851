"""Render a cotwin recording (or a live stream) in the real Rerun viewer, headless, to a PNG.

    python tools/screenshot.py recordings/sample-noisy-summer-rule-kalman.rrd --out docs/figures/monitor/overview.png
    python tools/screenshot.py run.rrd --tab controller --time 14:00 --out plan.png   # a tab, the cursor at 14:00
    python tools/screenshot.py run.rrd --tab site --out site.png                      # the site overview
    python tools/screenshot.py rerun+http://127.0.0.1:9876/proxy --wait 5 --out live.png   # a live stream

The viewer is Rerun's own (``python -m rerun``, the one ``pip install rerun-sdk`` brings) in its headless
mode (``--headless``: no window, no X server), drawing with Vulkan on the CPU (Mesa's lavapipe; on
Debian ``apt-get install -y mesa-vulkan-drivers``). The script drives it with Rerun's viewer client
(``rerun.experimental.ViewerClient``): it streams the recording into the viewer's standard input (a
file opened by path would be loaded lazily, chunk by chunk), waits until the viewer holds the whole run
(the ``sim_time`` timeline reaches the recording's last time), sets the time cursor, and asks for the
shot. With ``--tab`` the layout is rebuilt from what the recording holds
(:func:`bridge.blueprint.build_root`, as the recorder builds it) with that tab open and streamed after
the recording, so that it is the one shown. The viewer's own report on every view (what failed to
visualize) is printed with the result: a shot of a layout with a broken panel says so.

A shot takes 2-5 s here (two cores). Not part of the test suite (CI has no Vulkan driver); the tests check
the layout itself (``tests/test_monitor.py``: no panel of a fresh recording is empty).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

#: pause after the data are in and after moving the cursor, before the shot [s]
SETTLE_S = 1.0


def layout_file(recording: Path, tab: str, out: Path) -> tuple[Path, str]:
    """A blueprint (.rbl) of the recording's layout with ``tab`` open, and its root container's id."""
    from bridge.blueprint import build_blueprint
    from bridge.inspect_rrd import logged_buildings, read_recording
    from bridge.recorder import APPLICATION_ID

    buildings = logged_buildings(read_recording(recording))
    if not buildings:
        raise SystemExit(f"{recording}: no cotwin building in the recording")
    blueprint = build_blueprint(buildings, active=tab)
    blueprint.save(APPLICATION_ID, str(out))
    return out, str(blueprint.root_container.id)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ns(t: dt.datetime) -> int:
    """A site-clock time as the viewer holds it (the recorder stamps the wall clock as UTC)."""
    return int(t.replace(tzinfo=dt.UTC).timestamp() * 1e9)


def shoot(source: str, out: Path, *, size: tuple[int, int] = (1600, 1000), tab: str | None = None,
          at: str | None = None, wait_s: float = 0.0, timeout_s: float = 120.0) -> dict:
    """Take the shot; returns what was done (seconds, the views and what the viewer reported on them)."""
    from rerun.experimental import ViewerClient

    live = "://" in source
    end = first = None
    payload = root_id = None
    if not live:
        from bridge.inspect_rrd import read_recording

        rec = read_recording(source)
        if rec.time_range is None:
            raise SystemExit(f"{source}: no sim_time in the recording (an empty or older recording?)")
        first, end = rec.time_range
        payload = Path(source).read_bytes()
        if tab:
            rbl, root_id = layout_file(Path(source), tab, Path(tempfile.mkdtemp(prefix="cotwin-shot-")) / "tab.rbl")
            payload += rbl.read_bytes()
    elif tab:
        raise SystemExit("--tab needs a recording file (a live stream sends its own layout)")
    port = _free_port()
    w, h = size
    cmd = [sys.executable, "-m", "rerun", "--headless", "--port", str(port), "--window-size", f"{w}x{h}",
           "--renderer", "vulkan", "--hide-welcome-screen", source if live else "-"]
    env = dict(os.environ, RUST_LOG="error")
    t0 = time.perf_counter()
    viewer = subprocess.Popen(cmd, env=env, stdin=subprocess.PIPE if payload else subprocess.DEVNULL,
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        if payload:
            viewer.stdin.write(payload)
            viewer.stdin.close()
        client = _connect(ViewerClient, f"rerun+http://127.0.0.1:{port}/proxy", viewer, t0 + timeout_s)
        state = _wait_loaded(client, _ns(end) if end else None, t0 + timeout_s)
        if root_id is not None:  # the layout streamed after the data: until the viewer shows it (a loaded
            _wait_layout(client, root_id, t0 + timeout_s)  # machine takes its time)
        time.sleep(SETTLE_S + wait_s)  # a few frames to lay it out
        if at:
            when = _cursor(at, first)
            client.set_time("sim_time", timestamp=when.replace(tzinfo=dt.UTC), play_state="paused")
            time.sleep(SETTLE_S)
        out.parent.mkdir(parents=True, exist_ok=True)
        client.save_screenshot(str(out.resolve()))
        state = client.get_state()
    finally:
        viewer.terminate()
        try:
            viewer.wait(10)
        except subprocess.TimeoutExpired:
            viewer.kill()
    reports = [{"view": v.name, "class": v.view_class, "reports": [r.summary for r in v.reports]}
               for v in state.views if v.reports]
    return {"source": source, "out": str(out), "tab": tab, "time": at, "seconds": round(time.perf_counter() - t0, 1),
            "views": len(state.views), "view_reports": reports}


def _connect(cls, url: str, viewer: subprocess.Popen, deadline: float):
    while True:
        try:
            client = cls(url)
            client.get_state()
            return client
        except Exception as e:  # noqa: BLE001 - not listening yet
            if viewer.poll() is not None:
                raise SystemExit(f"the viewer exited with {viewer.returncode}: "
                                 f"{viewer.stderr.read().decode(errors='replace')[-2000:]}") from None
            if time.perf_counter() > deadline:
                raise SystemExit(f"no viewer at {url}: {e}") from None
            time.sleep(0.2)


def _wait_loaded(client, end_ns: int | None, deadline: float):
    """Until nothing is loading and (for a file) the sim_time timeline reaches the recording's end."""
    while True:
        state = client.get_state()
        ends = {t.name: t.end for r in state.recordings for t in r.timelines}
        done = not state.loading and "sim_time" in ends and (end_ns is None or (ends["sim_time"] or 0) >= end_ns)
        if done:
            return state
        if time.perf_counter() > deadline:
            raise SystemExit(f"the viewer did not finish loading (timelines {ends}, loading {state.loading})")
        time.sleep(0.2)


def _wait_layout(client, root_id: str, deadline: float) -> None:
    """Until the viewer's blueprint is the one whose root container is ``root_id``."""
    while True:
        try:
            if root_id in json.dumps(client.get_blueprint().blueprint):
                return
        except Exception:  # noqa: BLE001 - the recording's own blueprint not settled yet
            pass
        if time.perf_counter() > deadline:
            raise SystemExit("the viewer did not take the layout with the tab asked for")
        time.sleep(0.3)


def _cursor(at: str, first: dt.datetime | None) -> dt.datetime:
    """``14:00`` (on the run's first date) or an ISO date-time, on the site's clock."""
    if len(at) <= 5 and ":" in at:
        hh, mm = (int(x) for x in at.split(":"))
        base = (first or dt.datetime(2000, 1, 1)).replace(hour=0, minute=0, second=0, microsecond=0)
        return base + dt.timedelta(hours=hh, minutes=mm)
    return dt.datetime.fromisoformat(at).replace(tzinfo=None)


def scale(path: Path, width: int, colours: int = 256) -> tuple[int, int]:
    """Scale the PNG to ``width`` pixels wide (if it is wider) and save it with a palette of ``colours``
    (a user interface has few: a third of the bytes, no visible change; 0 keeps full colour)."""
    from PIL import Image

    with Image.open(path) as im:
        img = im.convert("RGB")
    if img.width > width:
        img = img.resize((width, round(img.height * width / img.width)), Image.LANCZOS)
    if colours:
        img = img.quantize(colors=colours, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE)
    img.save(path, optimize=True)
    return img.size


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("source", help="a .rrd recording, or a live stream's rerun+http://.../proxy URL")
    p.add_argument("--out", required=True, help="the PNG to write")
    p.add_argument("--tab", help="open this tab: site, b2, controller, b2/estimator (a recording only)")
    p.add_argument("--time", help="put the time cursor here: 14:00 (the run's first date) or 2024-05-20T14:00")
    p.add_argument("--wait", type=float, default=0.0, help="wait this long before the shot (a live stream) [s]")
    p.add_argument("--size", default="1600x1000", help="viewer window in points (default 1600x1000)")
    p.add_argument("--width", type=int, default=1600, help="largest width of the PNG in pixels (default 1600)")
    p.add_argument("--colours", type=int, default=256, help="palette size of the PNG (0: full colour)")
    p.add_argument("--json", action="store_true", help="print one JSON line with what was done")
    args = p.parse_args(argv)
    out = Path(args.out)
    size = tuple(int(x) for x in args.size.lower().split("x"))
    info = shoot(args.source, out, size=size, tab=args.tab, at=args.time, wait_s=args.wait)
    w, h = scale(out, args.width, args.colours)
    info.update(png_px=[w, h], png_bytes=out.stat().st_size)
    if args.json:
        print(json.dumps(info))
    else:
        print(f"{out}: {w}x{h} px, {info['png_bytes'] / 1e3:.0f} kB, {info['views']} views, rendered in "
              f"{info['seconds']:.1f} s")
        for r in info["view_reports"]:
            print(f"  the viewer reports on {r['class']} view {r['view']!r}: {'; '.join(r['reports'])}")
    return 1 if info["view_reports"] else 0


if __name__ == "__main__":
    sys.exit(main())
