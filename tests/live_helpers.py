"""Helpers of the live tests: child processes of ``python -m bridge.cli``, a watcher of one building's
measurements and commands on a real Zenoh session, and readers of a recording's entities (Rerun's own
reader)."""

from __future__ import annotations

import datetime as dt
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import rerun.chunk as rc
import zenoh

from bridge.keys import Keys
from bridge.messages import CommandMsg, Measurement, decode
from bridge.session import zenoh_config

ROOT = Path(__file__).resolve().parents[1]
B1 = Keys("kolkata", "b1")


def spawn(*args, log: Path) -> subprocess.Popen:
    """``python -m bridge.cli -v ARGS`` with its output in ``log``."""
    f = open(log, "w")  # noqa: SIM115 - closed when the process is reaped by the OS
    return subprocess.Popen([sys.executable, "-m", "bridge.cli", "-v", *args], stdout=f, stderr=f, cwd=ROOT)


def end(p: subprocess.Popen) -> None:
    """SIGCONT (it may be stopped), SIGTERM, then SIGKILL if it does not go."""
    if p.poll() is None:
        os.kill(p.pid, signal.SIGCONT)
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(15)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)


class Watch:
    """A peer listening on ``endpoint`` that keeps the measurements and commands of one building by slot."""

    def __init__(self, endpoint: str, keys: Keys = B1, **conf):
        self.measurements: dict[int, Measurement] = {}
        self.commands: dict[int, list[CommandMsg]] = {}
        self.cv = threading.Condition()
        self.session = zenoh.open(zenoh_config([endpoint], [], "peer", **conf))
        self.subs = [self.session.declare_subscriber(keys.measurement, self._on),
                     self.session.declare_subscriber(keys.command, self._on)]

    def _on(self, sample) -> None:
        msg = decode(sample.payload.to_bytes())
        with self.cv:
            if isinstance(msg, Measurement):
                self.measurements[msg.slot] = msg
            elif isinstance(msg, CommandMsg):
                self.commands.setdefault(msg.slot, []).append(msg)
            self.cv.notify_all()

    @property
    def slot(self) -> int:
        """The newest measurement's slot (-1 before the first)."""
        with self.cv:
            return max(self.measurements, default=-1)

    def wait_until(self, pred, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        with self.cv:
            while not pred() and time.monotonic() < deadline:
                self.cv.wait(0.05)
            return pred()

    def wait_slot(self, k: int, timeout: float = 60.0) -> int:
        """Wait for the measurement of slot ``k`` (or later); the newest slot."""
        assert self.wait_until(lambda: max(self.measurements, default=-1) >= k, timeout), \
            f"no measurement of slot {k} within {timeout} s (newest {self.slot})"
        return self.slot

    def flagged_fallback(self) -> list[int]:
        """Slots the twin ran on its fallback, as its measurements say (measurement k+1 flags slot k)."""
        with self.cv:
            return sorted(k - 1 for k, m in self.measurements.items() if m.fallback)

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        self.session.close()


def pause(p: subprocess.Popen, seconds: float) -> None:
    """SIGSTOP the process for ``seconds``, then SIGCONT."""
    os.kill(p.pid, signal.SIGSTOP)
    try:
        time.sleep(seconds)
    finally:
        os.kill(p.pid, signal.SIGCONT)


def entity_columns(path: Path, entity: str, static: bool | None = None) -> dict[str, list]:
    """Every component column of one entity of a recording, rows concatenated, read with Rerun's own reader."""
    reader = rc.RrdReader(path)
    out: dict[str, list] = {}
    for chunk in reader.stream(store=reader.recordings()[0]):
        if chunk.entity_path != entity or (static is not None and chunk.is_static != static):
            continue
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            out.setdefault(name, []).extend(batch.column(name).to_pylist())
    return out


def texts(path: Path, entity: str) -> list[tuple[dt.datetime, str, str]]:
    """(sim_time, level, text) of a TextLog entity of a recording, in time order."""
    cols = entity_columns(path, entity)
    rows = [(t.to_pydatetime().replace(tzinfo=None) if hasattr(t, "to_pydatetime") else t.replace(tzinfo=None),
             lv[0], tx[0]) for t, lv, tx in zip(cols.get("sim_time", []), cols.get("TextLog:level", []),
                                                cols.get("TextLog:text", []), strict=True)]
    return sorted(rows, key=lambda r: r[0])
