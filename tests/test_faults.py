"""Fault injection with real processes over real Zenoh on loopback: each live process is paused (SIGSTOP,
then SIGCONT) and killed (SIGKILL: no goodbye, its token vanishes with its links) in the middle of a run,
and the outcome docs/protocol.md promises is checked (section "Faults: what each process does when another
one stops").

The twin runs on the realtime clock, 0.5 s of wall time per 30-minute slot (``--speed 3600``), so that
a fault lands mid-run and a loaded 2-core machine still answers every slot in time; a pause lasts 2 s
(four slots), well inside Zenoh's 10 s link lease.

Each outcome is asserted inside its fault's window of slots (what must happen there, and that it ends
when it should). A heavily loaded machine bends two things, and the tests allow for both: outside the
windows it may make a slot late (a command or an estimate after its deadline: the documented reaction,
caused by the scheduler, not the fault), ``STRAY`` = 2 such slots per run; and the test's own view of the
current slot, taken when it injects a fault, may lag the twin's by a slot (``LAG`` = 1).
"""

from __future__ import annotations

import datetime as dt
import json
import signal

import pytest
from live_helpers import Watch, end, entity_columns, pause, spawn, texts

from bridge.inspect_rrd import inspect_recording, read_recording
from bridge.session import loopback_endpoint

SCENARIO = "kolkata-summer"
SPEED = "3600"  # 1800 s slots in 0.5 s
PAUSE_S = 2.0
STRAY = 2
LAG = 1
pytestmark = [pytest.mark.timeout(420), pytest.mark.slow]  # about 30 s each: a 48-slot day at 0.5 s a slot


def _twin(tmp_path, ep_twin, connect, summary="summary.json", log="twin.log", wait_for="controller",
          timeout="0.4", clock="realtime"):
    args = ["twin", "--scenario", SCENARIO, "--no-sensor-noise", "--clock", clock, "--speed", SPEED,
            "--timeout", timeout, "--absent-wait", "0.3", "--wait-for", wait_for, "--start-timeout", "240",
            "--summary", str(tmp_path / summary), "--listen", ep_twin]
    for ep in connect:
        args += ["--connect", ep]
    return spawn(*args, log=tmp_path / log)


def _controller(tmp_path, ep, connect, log, source="measurement", extra=()):
    args = ["control", "--controller", "rule", "--source", source, "--listen", ep, *extra]
    for c in connect:
        args += ["--connect", c]
    return spawn(*args, log=tmp_path / log)


def _outside(slots, *windows: range) -> list[int]:
    return [k for k in slots if not any(k in w for w in windows)]


def _run_from(slots: list[int], first: int) -> range:
    """The run of consecutive slots of ``slots`` that starts at ``first``."""
    last = first
    while last + 1 in slots:
        last += 1
    return range(first, last + 1)


# ---------------------------------------------------------------------------------------------
def test_controller_killed_then_paused_the_twin_falls_back_and_hands_back(tmp_path):
    """... and the recording's event log and state lanes tell it: the controller gone, fallback on and off,
    the successor alive (the monitor's view of a killed controller, docs/monitor.md)."""
    ep_watch, ep_twin, ep_c1, ep_c2, ep_r = (loopback_endpoint() for _ in range(5))
    watch = Watch(ep_watch)
    rrd = tmp_path / "killed.rrd"
    procs = []
    try:
        twin = _twin(tmp_path, ep_twin, [ep_watch], wait_for="controller,recorder")
        procs.append(twin)
        rec = spawn("record", "--out", str(rrd), "--listen", ep_r, "--connect", ep_twin, "--connect", ep_watch,
                    log=tmp_path / "recorder.log")
        procs.append(rec)
        first = _controller(tmp_path, ep_c1, [ep_twin, ep_watch, ep_r], "controller1.log")
        procs.append(first)
        watch.wait_slot(3, timeout=240)  # start-up: a minute or more on a loaded machine
        first.send_signal(signal.SIGKILL)          # gone: the token vanishes with the link
        first.wait(10)
        killed_at = watch.slot
        second = _controller(tmp_path, ep_c2, [ep_twin, ep_watch, ep_r], "controller2.log")
        procs.append(second)
        assert watch.wait_until(lambda: any(k - 1 > killed_at and not m.fallback
                                            for k, m in watch.measurements.items()), 60), \
            f"the new controller did not take over (newest slot {watch.slot})"
        watch.wait_slot(watch.slot + 2)
        stopped_at = watch.slot
        pause(second, PAUSE_S)                     # alive (its token stays) but silent
        resumed_at = watch.slot
        twin.wait(240)
        assert twin.returncode == 0, (tmp_path / "twin.log").read_text()[-3000:]
        end(second)
        rec.send_signal(signal.SIGINT)             # Ctrl-C: a clean stop, the file closed
        assert rec.wait(60) == 0, (tmp_path / "recorder.log").read_text()[-3000:]
    finally:
        for p in procs:
            end(p)
        watch.close()
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["complete"] and summary["slots"] == 48
    fb = summary["fallback_slots"]
    assert watch.flagged_fallback() == fb        # the measurements say so, slot by slot
    # killed: fallback in the slot it died in (or the next, if it had answered that one) until the new one
    first = min((k for k in fb if k >= killed_at), default=None)
    assert first is not None and killed_at <= first <= killed_at + 1 + LAG, (fb, killed_at)
    killed = _run_from(fb, first)
    assert killed[-1] < stopped_at, (fb, killed_at, stopped_at)   # ... which took over
    # paused: every slot it was stopped through ran on the fallback, and control came back within a slot
    assert set(range(stopped_at + 1 + LAG, resumed_at)) <= set(fb), (fb, stopped_at, resumed_at)
    paused = range(stopped_at, resumed_at + 2)
    assert len(_outside(fb, killed, paused)) <= STRAY, (fb, killed_at, stopped_at, resumed_at)
    log = (tmp_path / "twin.log").read_text()
    assert "no valid command in time (controller gone)" in log   # the kill: it knew at once
    assert "no valid command in time (controller alive)" in log  # the pause: it waited the slot out
    assert log.count("commands are back") >= 2

    # the recording: an event per change, at the time it happened
    assert "Traceback" not in (tmp_path / "recorder.log").read_text()
    key = "/cotwin/kolkata/b1"
    fallback = texts(rrd, f"{key}/events/fallback")
    alive = [(t, lv, tx) for t, lv, tx in texts(rrd, f"{key}/events/liveliness") if "controller" in tx]
    gone = [t for t, lv, tx in alive if lv == "WARN" and tx.endswith("controller gone")]
    back = [t for t, lv, tx in alive if tx.endswith("controller alive")]
    assert len(gone) == 1 and len(back) == 2 and back[0] < gone[0] < back[1], alive  # the first, then the second
    starts = [k for i, k in enumerate(fb) if i == 0 or fb[i - 1] != k - 1]  # each run of fallback slots
    assert [lv for _, lv, _ in fallback] == ["WARN", "INFO"] * len(starts), (fallback, fb)  # on, then off, each time
    t_on = [t for t, lv, _ in fallback if lv == "WARN"]
    midnight = t_on[0].replace(hour=0, minute=0)
    assert [round((t - midnight).total_seconds() / 1800) for t in t_on] == starts, (t_on, fb)  # at its slot
    i = starts.index(first)
    t_kill, t_back = t_on[i], [t for t, lv, _ in fallback if lv == "INFO"][i]
    half = dt.timedelta(minutes=30)
    # the death is seen within the slot the fallback starts in; the successor is alive before its commands are back
    assert t_kill - half <= gone[0] <= t_kill + half and back[1] <= t_back + half, (alive, t_kill, t_back)
    modes = entity_columns(rrd, f"{key}/status/mode", static=False)["StateChange:state"]
    assert [m[0] for m in modes] == ["controller"] + ["fallback", "controller"] * len(starts), (modes, fb)
    info = inspect_recording(rrd)
    assert info["status"] == "complete" and info["buildings"]["cotwin/kolkata/b1"]["fallback_slots"] == fb


def test_estimator_killed_then_paused_the_controller_uses_the_measurements_meanwhile(tmp_path):
    ep_watch, ep_twin, ep_e1, ep_e2, ep_c = (loopback_endpoint() for _ in range(5))
    watch = Watch(ep_watch)
    procs = []
    estimator_args = ["estimate", "--scenario", SCENARIO, "--estimator", "kalman", "--connect", ep_twin,
                      "--connect", ep_watch, "--connect", ep_c]
    try:
        twin = _twin(tmp_path, ep_twin, [ep_watch], wait_for="controller,estimator", timeout="1.0")
        procs.append(twin)
        est = spawn(*estimator_args, "--listen", ep_e1, log=tmp_path / "estimator1.log")
        procs.append(est)
        ctl = _controller(tmp_path, ep_c, [ep_twin, ep_watch], "controller.log", source="estimate",
                          extra=("--scenario", SCENARIO, "--estimate-wait", "0.15"))
        procs.append(ctl)
        watch.wait_slot(3, timeout=240)  # start-up: a minute or more on a loaded machine
        est.send_signal(signal.SIGKILL)
        est.wait(10)
        killed_at = watch.slot
        est2 = spawn(*estimator_args, "--listen", ep_e2, log=tmp_path / "estimator2.log")
        procs.append(est2)
        restarted_at = watch.slot

        def estimates_again():
            return any(k > killed_at + 1 and c[0].source == "estimate" for k, c in watch.commands.items())

        assert watch.wait_until(estimates_again, 60), f"no estimates from the new estimator (slot {watch.slot})"
        watch.wait_slot(watch.slot + 2)
        stopped_at = watch.slot
        pause(est2, PAUSE_S)
        resumed_at = watch.slot
        twin.wait(240)
        assert twin.returncode == 0, (tmp_path / "twin.log").read_text()[-3000:]
    finally:
        for p in procs:
            end(p)
        watch.close()
    summary = json.loads((tmp_path / "summary.json").read_text())
    source = {k: c[0].source for k, c in watch.commands.items()}
    missing = sorted(set(range(48)) - set(source))  # a slot the controller skipped (it acts on the newest)
    assert summary["complete"] and len(missing) <= STRAY, missing
    on_meas = sorted(k for k, v in source.items() if v == "measurement")
    # killed: from the measurement at once, until the new estimator is up; then from its estimates
    first = min((k for k in on_meas if k >= killed_at), default=None)
    assert first is not None and killed_at <= first <= killed_at + 1 + LAG and \
        set(range(first, restarted_at + 1)) <= set(on_meas), (on_meas, killed_at, restarted_at)
    killed = _run_from(on_meas, first)
    assert killed[-1] < stopped_at, (on_meas, killed, stopped_at)
    # paused: the slots it was stopped through were commanded from the measurement, then estimates again
    assert set(range(stopped_at + 1 + LAG, resumed_at)) <= set(on_meas), (on_meas, stopped_at, resumed_at)
    paused = range(stopped_at, resumed_at + 2)
    assert len(_outside(on_meas + missing, killed, paused)) <= STRAY, (on_meas, missing, killed_at, stopped_at)
    # the plant never went without a command because of the estimator
    fb = summary["fallback_slots"]
    assert not [k for k in fb if k in paused or k in killed] and len(fb) <= STRAY, fb
    log = (tmp_path / "controller.log").read_text()
    assert "the estimator is gone" in log and "the estimator is back" in log


def test_recorder_paused_then_killed_the_run_goes_on_and_the_recording_stays_readable(tmp_path):
    ep_watch, ep_twin, ep_c, ep_r = (loopback_endpoint() for _ in range(4))
    watch = Watch(ep_watch)
    rrd = tmp_path / "killed.rrd"
    procs = []
    try:
        twin = _twin(tmp_path, ep_twin, [ep_watch], wait_for="controller,recorder")
        procs.append(twin)
        procs.append(_controller(tmp_path, ep_c, [ep_twin, ep_watch], "controller.log"))
        rec = spawn("record", "--out", str(rrd), "--listen", ep_r, "--connect", ep_twin, "--connect", ep_c,
                    "--connect", ep_watch, log=tmp_path / "recorder.log")
        procs.append(rec)
        watch.wait_slot(4, timeout=240)  # start-up: a minute or more on a loaded machine
        stopped_at = watch.slot
        pause(rec, PAUSE_S)
        resumed_at = watch.slot
        watch.wait_slot(resumed_at + 6)
        rec.send_signal(signal.SIGKILL)
        rec.wait(10)
        killed_at = watch.slot
        twin.wait(240)
        assert twin.returncode == 0, (tmp_path / "twin.log").read_text()[-3000:]
    finally:
        for p in procs:
            end(p)
        watch.close()
    summary = json.loads((tmp_path / "summary.json").read_text())
    fb = summary["fallback_slots"]                                   # nobody waits for the recorder
    assert summary["complete"] and not [k for k in fb if stopped_at <= k <= resumed_at + 1] and len(fb) <= STRAY, fb
    info = inspect_recording(rrd)                                    # not closed: the kill was abrupt ...
    assert info["status"] == "truncated" and "no footer" in info["truncated"], info["truncated"]
    slots = sorted(m.slot for m in read_recording(rrd).messages("cotwin/kolkata/b1/measurement"))  # ... yet readable
    assert set(range(stopped_at)) <= set(slots), slots              # what came before the pause is there
    assert any(resumed_at < k < killed_at for k in slots), (slots, resumed_at, killed_at)  # and it went on after it
    assert max(slots) <= killed_at and info["buildings"]["cotwin/kolkata/b1"]["config"]


def test_twin_paused_then_killed_the_others_wait_and_a_new_run_starts_afresh(tmp_path):
    ep_watch, ep_twin, ep_twin2, ep_e, ep_c = (loopback_endpoint() for _ in range(5))
    watch = Watch(ep_watch)
    procs = []
    try:
        twin = _twin(tmp_path, ep_twin, [ep_watch, ep_e, ep_c], wait_for="controller,estimator", timeout="1.0")
        procs.append(twin)
        est = spawn("estimate", "--scenario", SCENARIO, "--listen", ep_e, "--connect", ep_watch,
                    log=tmp_path / "estimator.log")
        ctl = _controller(tmp_path, ep_c, [ep_watch, ep_e], "controller.log", source="estimate",
                          extra=("--scenario", SCENARIO, "--estimate-wait", "0.15"))
        procs += [est, ctl]
        watch.wait_slot(4, timeout=240)  # start-up: a minute or more on a loaded machine
        stopped_at = watch.slot
        pause(twin, PAUSE_S)
        watch.wait_slot(stopped_at + 8)
        caught_up = watch.slot
        watch.wait_slot(caught_up + 4)
        twin.send_signal(signal.SIGKILL)
        twin.wait(10)
        killed_at = watch.slot
        # the others notice, say so, and wait (they do not exit)
        assert watch.wait_until(lambda: "the plant (twin) is gone" in (tmp_path / "controller.log").read_text()
                                and "the plant (twin) is gone" in (tmp_path / "estimator.log").read_text(), 10)
        watch.wait_until(lambda: False, 1.0)
        assert est.poll() is None and ctl.poll() is None
        first_run = {k: m for k, m in watch.measurements.items()}
        watch.measurements.clear()
        watch.commands.clear()
        # a new twin: a new run from slot 0, lockstep; the same estimator and controller take it
        twin2 = _twin(tmp_path, ep_twin2, [ep_watch, ep_e, ep_c], summary="summary2.json", log="twin2.log",
                      wait_for="controller,estimator", timeout="10", clock="lockstep")
        procs.append(twin2)
        twin2.wait(240)
        assert twin2.returncode == 0, (tmp_path / "twin2.log").read_text()[-3000:]
    finally:
        for p in procs:
            end(p)
        watch.close()
    # the pause: the slots whose time went by while the twin was stopped ran on its fallback as it caught up
    fb1 = sorted(k - 1 for k, m in first_run.items() if m.fallback)
    first = min((k for k in fb1 if k >= stopped_at), default=None)
    assert first is not None, (fb1, stopped_at)
    behind = _run_from(fb1, first)
    assert first <= stopped_at + 1 + LAG and len(behind) >= 2 and behind[-1] < caught_up + 2, \
        (fb1, stopped_at, caught_up)
    assert len(_outside(fb1, behind)) <= STRAY and killed_at <= max(first_run) <= killed_at + LAG, (fb1, killed_at)
    second = json.loads((tmp_path / "summary2.json").read_text())
    assert second["complete"] and second["fallback_slots"] == [], second["fallback_slots"]
    off = [k for k in range(48) if k not in watch.commands or watch.commands[k][0].source != "estimate"]
    assert len(off) <= STRAY, off  # the controller answered every slot, from the estimator's estimates
    assert "slot 0 again: a new run, resetting" in (tmp_path / "controller.log").read_text()
    assert "slot 0 again: a new run, resetting" in (tmp_path / "estimator.log").read_text()
    assert "the twin is back" in (tmp_path / "controller.log").read_text()


def test_a_child_killed_by_a_signal_leaves_its_python_stack_and_the_signal_is_named(tmp_path):
    """A child of ``cotwin run`` that dies in native code (a SIGSEGV seen once in CI: an MPC controller at
    start-up, no trace left) writes its Python stack into its log (``-X faulthandler``), and the launcher's
    error names the signal."""
    import time

    from bridge.launcher import Proc, watch_startup

    p = Proc("recorder", None, ["record", "--out", str(tmp_path / "r.rrd"), "--listen", loopback_endpoint()], tmp_path)
    try:
        deadline = time.monotonic() + 60
        while "open" not in p.log_path.read_text() and time.monotonic() < deadline:  # its session is up
            time.sleep(0.1)
        p.popen.send_signal(signal.SIGSEGV)
    finally:
        rc = p.wait(30)
    assert rc == -signal.SIGSEGV
    with pytest.raises(RuntimeError) as e:
        watch_startup([p], [], lambda: False, set())
    msg = str(e.value)
    assert msg.startswith("recorder exited with -11 (SIGSEGV) before the run started"), msg[:200]
    assert "Fatal Python error: Segmentation fault" in msg and 'File "' in msg, msg[-2000:]
