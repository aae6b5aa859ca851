"""Render a cotwin recording (or a live stream) in the real Rerun viewer, headless, to a PNG.

    python tools/screenshot.py recordings/sample-noisy-summer-rule-kalman.rrd --out docs/figures/monitor/overview.png
    python tools/screenshot.py run.rrd --tab controller --out controller.png       # another tab of the layout
    python tools/screenshot.py run.rrd --tab site --out site.png                   # the site overview
    python tools/screenshot.py rerun+http://127.0.0.1:9876/proxy --out live.png    # a live stream

The viewer is Rerun's own (``python -m rerun``, the one ``pip install rerun-sdk`` brings), started with
``--screenshot-to`` in a virtual X display (Xvfb) on the Vulkan software renderer (Mesa's
lavapipe): on Debian ``apt-get install -y xvfb mesa-vulkan-drivers``. A shot takes 10-25 s on two cores.

Two details make the shot show what a user sees once the file is open: the recording is streamed into
the viewer on its standard input (a file opened by path is loaded lazily, chunk by chunk, and the shot
can come before some panels have their data), and the pointer is moved to the screen's corner before the
viewer starts (in the middle it would hover over a panel and open a tooltip).

With ``--tab`` the layout is rebuilt from what the recording holds (:func:`bridge.blueprint.build_root`,
as the recorder builds it) with that tab open, saved as a blueprint (``.rbl``) and streamed after the
recording, so that it is the one shown. The image
is taken at the viewer's pixel density (2x) and scaled to ``--width`` pixels.

Not part of the test suite (CI has no X server); the tests check the layout itself
(``tests/test_monitor.py``: no panel of a fresh recording is empty).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def layout_file(recording: Path, tab: str, out: Path) -> Path:
    """A blueprint (.rbl) of the recording's layout with ``tab`` open."""
    from bridge.blueprint import build_blueprint
    from bridge.inspect_rrd import logged_buildings, read_recording
    from bridge.recorder import APPLICATION_ID

    buildings = logged_buildings(read_recording(recording))
    if not buildings:
        raise SystemExit(f"{recording}: no cotwin building in the recording")
    bp = build_blueprint(buildings, active=tab)
    bp.save(APPLICATION_ID, str(out))
    return out


def shoot(source: str, out: Path, *, size: tuple[int, int] = (1600, 1000), blueprint: Path | None = None,
          timeout_s: float = 180.0) -> float:
    """Take the shot; returns the seconds it took."""
    w, h = size
    live = "://" in source
    cmd = [sys.executable, "-m", "rerun", "--renderer", "vulkan", "--window-size", f"{w}x{h}",
           "--screenshot-to", str(out), "--hide-welcome-screen", "--port", str(_free_port()),
           source if live else "-"]
    env = dict(os.environ, RUST_LOG="error")  # warnings would show as notifications over the panels
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.exists():
        out.unlink()
    stdin = None
    if not live:
        stdin = Path(source).read_bytes() + (blueprint.read_bytes() if blueprint is not None else b"")
    t0 = time.perf_counter()
    with _display(w, h) as display:
        env["DISPLAY"] = display
        done = subprocess.run(cmd, input=stdin, capture_output=True, timeout=timeout_s, env=env)
    if done.returncode != 0 or not out.exists():
        err = done.stderr.decode("utf-8", errors="replace")[-2000:]
        raise SystemExit(f"the viewer did not write {out} (exit {done.returncode}):\n{err}")
    return time.perf_counter() - t0


@contextlib.contextmanager
def _display(w: int, h: int):
    """The X display to draw on: $DISPLAY, or a fresh Xvfb (stopped afterwards); the pointer in a corner."""
    if os.environ.get("DISPLAY"):
        yield os.environ["DISPLAY"]
        return
    if shutil.which("Xvfb") is None:
        raise SystemExit("no X display and no Xvfb: apt-get install -y xvfb mesa-vulkan-drivers")
    number = next(n for n in range(99, 200) if not Path(f"/tmp/.X11-unix/X{n}").exists()
                  and not Path(f"/tmp/.X{n}-lock").exists())
    xvfb = subprocess.Popen(["Xvfb", f":{number}", "-screen", "0", f"{w}x{h}x24", "-nolisten", "tcp"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 10
        while not Path(f"/tmp/.X11-unix/X{number}").exists():
            if xvfb.poll() is not None or time.monotonic() > deadline:
                raise SystemExit(f"Xvfb :{number} did not start")
            time.sleep(0.05)
        _pointer_to_corner(f":{number}")
        yield f":{number}"
    finally:
        xvfb.terminate()
        try:
            xvfb.wait(5)
        except subprocess.TimeoutExpired:
            xvfb.kill()


def _pointer_to_corner(display: str) -> None:
    """XWarpPointer to (0, 0) through libX11 (Xvfb brings it): a tooltip-free shot."""
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("X11") or "libX11.so.6"
    try:
        x11 = ctypes.cdll.LoadLibrary(name)
    except OSError:
        return  # no libX11: the shot may show a tooltip
    x11.XOpenDisplay.restype = ctypes.c_void_p
    x11.XOpenDisplay.argtypes = [ctypes.c_char_p]
    x11.XDefaultRootWindow.restype = ctypes.c_ulong
    x11.XDefaultRootWindow.argtypes = [ctypes.c_void_p]
    x11.XWarpPointer.argtypes = [ctypes.c_void_p, ctypes.c_ulong, ctypes.c_ulong] + [ctypes.c_int] * 2 + \
        [ctypes.c_uint] * 2 + [ctypes.c_int] * 2
    x11.XFlush.argtypes = [ctypes.c_void_p]
    x11.XCloseDisplay.argtypes = [ctypes.c_void_p]
    d = x11.XOpenDisplay(display.encode())
    if not d:
        return
    root = x11.XDefaultRootWindow(d)
    x11.XWarpPointer(d, 0, root, 0, 0, 0, 0, 0, 0)
    x11.XFlush(d)
    x11.XCloseDisplay(d)


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def scale(path: Path, width: int) -> tuple[int, int]:
    """Scale the PNG to ``width`` pixels wide (the viewer renders at twice the window size)."""
    from PIL import Image

    with Image.open(path) as im:
        if im.width == width:
            return im.size
        h = round(im.height * width / im.width)
        small = im.convert("RGB").resize((width, h), Image.LANCZOS)
    small.save(path, optimize=True)
    return width, h


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("source", help="a .rrd recording, or a live stream's rerun+http://... URL")
    p.add_argument("--out", required=True, help="the PNG to write")
    p.add_argument("--tab", help="open this tab: site, b2, controller, b2/estimator (a recording only)")
    p.add_argument("--size", default="1600x1000", help="viewer window in points (default 1600x1000)")
    p.add_argument("--width", type=int, default=1600, help="width of the PNG in pixels (default 1600)")
    p.add_argument("--json", action="store_true", help="print one JSON line with what was done")
    args = p.parse_args(argv)
    out = Path(args.out)
    size = tuple(int(x) for x in args.size.lower().split("x"))
    blueprint = None
    if args.tab:
        if "://" in args.source:
            raise SystemExit("--tab needs a recording file (a live stream sends its own layout)")
        blueprint = layout_file(Path(args.source), args.tab, Path(tempfile.mkdtemp(prefix="cotwin-shot-")) / "tab.rbl")
    seconds = shoot(args.source, out, size=size, blueprint=blueprint)
    w, h = scale(out, args.width)
    info = {"source": args.source, "out": str(out), "tab": args.tab, "seconds": round(seconds, 1),
            "png_px": [w, h], "png_bytes": out.stat().st_size}
    print(json.dumps(info) if args.json else f"{out}: {w}x{h} px, {out.stat().st_size / 1e3:.0f} kB, "
          f"rendered in {seconds:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
