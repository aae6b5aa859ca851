"""Replayed, stale and far-future slots, bounded state and prompt shutdown (issue 12, items 3 and 4).

The unit tests hold :class:`bridge.session.SlotGuard` and :class:`bridge.session.Inbox` to their rules;
the live tests attack real processes over real Zenoh on loopback: a peer that replays what the plant
said (slot 0 mid-run, older slots, the current slot again) and sends far-future slots, and a recorder
flooded with made-up buildings that must stay bounded and stop on SIGINT within seconds.
"""

from __future__ import annotations

import json
import os
import signal
import threading
import time

import pytest
from live_helpers import end, spawn

from bridge.messages import Measurement, encode, header_for
from bridge.session import ACCEPTED, REFUSED, Inbox, Received, SlotGuard, loopback_endpoint, zenoh_config


# ---------------------------------------------------------------------------------------------
# SlotGuard
def _take(guard: SlotGuard, slots, label="measurement", epoch=0, **kw) -> list[str]:
    return [guard.check(label, k, epoch, lead=label == "measurement", **kw)[0] for k in slots]


def test_slots_go_forward_and_a_gap_is_counted_as_lost():
    g = SlotGuard(48)
    assert _take(g, [0, 1, 2]) == ["first", "next", "next"]
    assert g.check("measurement", 6, 0, lead=True) == ("gap", 3)
    assert g.last("measurement") == 6


def test_a_replayed_or_stale_slot_is_refused_and_slot_0_mid_run_resets_nothing():
    g = SlotGuard(48)
    _take(g, range(20))
    assert _take(g, [19, 5, 0]) == ["replayed", "stale", "stale"]
    assert g.last("measurement") == 19 and g.run == 0
    assert _take(g, [20]) == ["next"]


def test_a_far_future_slot_is_refused_and_does_not_silence_the_stream():
    g = SlotGuard(48)
    _take(g, range(10))
    assert _take(g, [10**6, 10, 11]) == ["future", "next", "next"]  # the real slots go on
    assert _take(g, [59 + 1]) == ["future"]                          # 49 ahead of 11: beyond the window
    assert _take(g, [58, 500, 700]) == ["gap", "future", "future"]  # within it (a gap); far slots
    assert _take(g, range(701, 801)) == ["future"] * 100             # no sequence of them moves the stream
    assert _take(g, [59]) == ["next"]
    assert _take(g, [900], epoch=1) == ["jump"]  # the plant's token came back: a plant back after a long gap
    assert g.last("measurement") == 900


def test_a_new_run_needs_the_plant_token_back_or_the_closing_measurement():
    g = SlotGuard(48)
    _take(g, range(30), epoch=1)
    assert _take(g, [0], epoch=1) == ["stale"]       # same plant, same run: a replay
    assert _take(g, [0], epoch=2) == ["new_run"]     # the plant's token came back: a restarted plant
    assert g.run == 1 and _take(g, [1, 2], epoch=2) == ["next", "next"]
    _take(g, range(3, 48), epoch=2)
    assert g.check("measurement", 48, 2, lead=True, final=True)[0] == "next"
    assert _take(g, [48, 20], epoch=2) == ["replayed", "stale"]  # the closing measurement again; an old slot
    assert _take(g, [0], epoch=2) == ["new_run"]     # slot 0 after the closing measurement: a new run (a replay)


def test_the_measurement_starts_the_new_run_for_every_stream():
    g = SlotGuard(48)
    for k in range(10):
        _take(g, [k])
        _take(g, [k], label="forecast")
        _take(g, [k], label="estimate")
    assert _take(g, [0], label="forecast", epoch=1) == ["new_run"]  # the new run's forecast comes first
    assert _take(g, [0], epoch=1) == ["new_run"]
    assert _take(g, [0], label="estimate", epoch=1) == ["first"]    # the old run's estimates are void
    assert _take(g, [1], label="forecast", epoch=1) == ["first"]


def test_diagnostics_may_repeat_their_slot():
    g = SlotGuard(48)
    assert _take(g, [3, 3], label="diagnostics/twin", same_ok=True) == ["first", "same"]
    assert _take(g, [2], label="diagnostics/twin", same_ok=True) == ["stale"]
    assert set(ACCEPTED).isdisjoint(REFUSED)
    with pytest.raises(ValueError, match="window must be >= 1 slot, got 0"):
        SlotGuard(0)


# ---------------------------------------------------------------------------------------------
# Inbox
def test_the_inbox_is_bounded_in_items_and_bytes_and_counts_what_it_drops():
    box = Inbox(maxlen=5, max_bytes=1000)
    for i in range(8):
        box.push(Received("k", bytes(10), float(i)))
    assert len(box) == 5 and box.dropped == 3 and box.get(0).t_wall == 3.0
    for i in range(3):
        box.push(Received("k", bytes(400), 10.0 + i))  # 1200 bytes: the oldest go until it fits
    assert box.dropped == 3 + 4 + 1 and len(box) == 2
    assert box.discard() == 2 and box.dropped == 10 and box.get(0) is None



def test_a_sealed_inbox_takes_nothing_more_and_counts_it():
    box = Inbox()
    box.push(Received("k", b"a", 0.0))
    box.seal()
    for i in range(3):
        box.push(Received("k", b"b", 1.0 + i))
    assert len(box) == 1 and box.after_seal == 3 and box.dropped == 0
    assert box.get(0).payload == b"a" and box.get(0) is None


# ---------------------------------------------------------------------------------------------
# live: a recorder flooded with made-up buildings stays bounded and stops on SIGINT
def _threads(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        return int(next(line for line in f if line.startswith("Threads:")).split()[1])


def _measurement(building: str, slot: int) -> bytes:
    day = __import__("datetime").date(2024, 5, 20)
    hdr = header_for("kolkata", building, day, slot % 48, slot, 1800, day)
    return encode(Measurement(**hdr, zone_temperature_c=[25.0] * 7, outdoor_temperature_c=30.0, soc=0.5,
                              dg_power_kw=0.0, price_rs_per_kwh=5.0, sell_price_rs_per_kwh=1.0, grid_available=True,
                              comfort_lower_c=21.0, comfort_upper_c=25.0, occupied=True))


@pytest.mark.timeout(180)
def test_a_flooded_recorder_keeps_to_its_buildings_and_stops_on_sigint_within_seconds(tmp_path):
    ep_rec, ep_me = loopback_endpoint(), loopback_endpoint()
    summary = tmp_path / "summary.json"
    rec = spawn("record", "--out", str(tmp_path / "flood.rrd"), "--max-buildings", "4", "--summary", str(summary),
                "--listen", ep_rec, "--connect", ep_me, log=tmp_path / "recorder.log")
    import zenoh

    sent = {"fake": 0, "b1": 0}
    try:
        with zenoh.open(zenoh_config([ep_me], [ep_rec])) as session:
            assert _wait(lambda: any(True for _ in session.liveliness().get("cotwin/kolkata/*/alive/recorder",
                                                                           timeout=1.0)), 120)
            first = _measurement("b1", 1)
            session.put("cotwin/kolkata/b1/measurement", first)  # b1 first: one of the four buildings kept
            sent["b1"] += 1
            time.sleep(1.0)
            threads0 = _threads(rec.pid)
            stop = threading.Event()

            def flood():
                i = 0
                while not stop.is_set():
                    for _ in range(200):
                        b = f"fake{i}"
                        session.put(f"cotwin/kolkata/{b}/measurement", _measurement(b, 1))
                        sent["fake"] += 1
                        i += 1
                    stop.wait(0.01)

            thread = threading.Thread(target=flood, daemon=True)
            thread.start()
            time.sleep(6.0)
            threads_flooded = _threads(rec.pid)
            rss_mb = _rss_mb(rec.pid)
            backlog = b'{"kind": "measurement", "schema": 2, "slot": 1e308}'  # each one a rejection to record
            for _ in range(60_000):
                session.put("cotwin/kolkata/b1/measurement", backlog)
            t0 = time.monotonic()
            rec.send_signal(signal.SIGINT)  # while the flood goes on, with a backlog of rejections to record
            rec.wait(30)
            took = time.monotonic() - t0
            stop.set()
            thread.join(5)
    finally:
        end(rec)
    assert rec.returncode == 0, (tmp_path / "recorder.log").read_text()[-3000:]
    assert took < 12.0, took  # SIGINT: its queue emptied for at most 2 s, the rest dropped (counted), closed
    out = json.loads(summary.read_text())
    c = out["counters"]
    assert out["buildings"] == ["b1", "fake0", "fake1", "fake2"], out["buildings"]
    assert out["dropped_at_exit"] > 0, out["dropped_at_exit"]  # the backlog it did not wait for
    assert out["messages"] == 4  # one measurement of each building it keeps
    assert threads_flooded <= threads0 + 16, (threads0, threads_flooded)  # no thread per building (5000+ met)
    assert rss_mb < 1500, rss_mb
    assert sent["fake"] > 5000
    received = c["received"]["measurement"]
    assert received + out["dropped"] <= sent["fake"] + sent["b1"] + 60_000 and received > 5000
    # every measurement it received is accounted for: recorded, refused for its building, or rejected
    why = c["ignored_why"]
    assert received == 4 + c["ignored"]["measurement"] + c["rejected"].get("measurement", 0), c
    assert why["unknown_building"] == c["ignored"]["measurement"] > 5000, c



@pytest.mark.timeout(180)
def test_a_recorder_told_to_drain_long_still_ends_when_a_flood_goes_on_after_its_stop(tmp_path):
    """The launcher gives its recorders 600 s to empty their queues. A sender that goes on after the stop (a
    forger, another run) must not keep one from ending: after a second it takes nothing more (counted)."""
    ep_rec, ep_me = loopback_endpoint(), loopback_endpoint()
    summary = tmp_path / "summary.json"
    rec = spawn("record", "--out", str(tmp_path / "flood.rrd"), "--buildings", "b1", "--summary", str(summary),
                "--drain-s", "600", "--listen", ep_rec, "--connect", ep_me, log=tmp_path / "recorder.log")
    import zenoh

    backlog = b'{"kind": "measurement", "schema": 2, "slot": 1e308}'  # each one a rejection to record
    sent = 0
    try:
        with zenoh.open(zenoh_config([ep_me], [ep_rec])) as session:
            assert _wait(lambda: any(True for _ in session.liveliness().get("cotwin/kolkata/*/alive/recorder",
                                                                           timeout=1.0)), 120)
            session.put("cotwin/kolkata/b1/measurement", _measurement("b1", 1))  # one message of the run
            for _ in range(20_000):  # a queue that takes it more than its grace to empty
                session.put("cotwin/kolkata/b1/measurement", backlog)
            sent += 20_001
            t0 = time.monotonic()
            rec.send_signal(signal.SIGINT)
            while rec.poll() is None and time.monotonic() - t0 < 120:  # the flood goes on until it has ended
                for _ in range(100):
                    session.put("cotwin/kolkata/b1/measurement", backlog)
                sent += 100
                time.sleep(0.005)
            took = time.monotonic() - t0
    finally:
        end(rec)
    assert rec.returncode == 0, (tmp_path / "recorder.log").read_text()[-3000:]
    assert took < 60.0, took
    out = json.loads(summary.read_text())
    assert out["after_stop"] > 0 and out["dropped_at_exit"] == 0, out  # the rest counted, what it took recorded
    received = out["counters"]["received"]["measurement"]
    # every put is accounted for: received (and rejected), dropped by the full queue, or after the stop
    assert received + out["dropped"] + out["after_stop"] <= sent, (received, out["dropped"], out["after_stop"], sent)
    assert out["counters"]["rejected"]["measurement"] == received - 1 and out["messages"] == 1


def _rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        return int(next(line for line in f if line.startswith("VmRSS:")).split()[1]) / 1024


def _wait(pred, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if pred():
                return True
        except Exception:  # noqa: BLE001 - not up yet
            pass
        time.sleep(0.2)
    return False



# ---------------------------------------------------------------------------------------------
# live: a peer replays what the plant says (slot 0 mid-run, the same slot again) and moves it far ahead
@pytest.mark.slow
@pytest.mark.timeout(420)
def test_replayed_stale_and_far_future_slots_reset_nothing_silence_nothing_and_are_counted(tmp_path):
    import queue
    import subprocess
    import sys
    from pathlib import Path

    import numpy as np
    import zenoh

    from bridge.cli import run_simulate

    ep = loopback_endpoint()
    first: dict[str, bytes] = {}
    sent = {"replayed_0": 0, "duplicate": 0, "future": 0, "diagnostics_copied": 0}
    diagnostics: set[bytes] = set()
    todo: queue.Queue = queue.Queue()
    newest = [0]  # the newest slot the run has said, as it arrives (the attacker's queue may lag behind it)
    with zenoh.open(zenoh_config([ep], [])) as session:
        def on(sample):
            payload = sample.payload.to_bytes()
            if str(sample.key_expr).endswith("/measurement"):
                newest[0] = max(newest[0], json.loads(payload)["slot"])
            todo.put((str(sample.key_expr), payload))

        subs = [session.declare_subscriber(f"cotwin/kolkata/b1/{k}", on, allowed_origin=zenoh.Locality.REMOTE)
                for k in ("measurement", "forecast", "diagnostics/twin")]
        stop = threading.Event()

        def attack():
            while not stop.is_set():
                try:
                    key, payload = todo.get(timeout=0.2)
                except queue.Empty:
                    continue
                block = zenoh.CongestionControl.BLOCK    # none lost on the way
                if "/diagnostics/" in key:                # a process's diagnostics, said again byte for byte
                    diagnostics.add(payload)
                    session.put(key, payload, congestion_control=block)
                    sent["diagnostics_copied"] += 1
                    continue
                obj = json.loads(payload)
                kind, k = key.rsplit("/", 1)[-1], obj["slot"]
                first.setdefault(kind, payload)
                if k < 3 or obj.get("final"):
                    continue
                session.put(key, first[kind], congestion_control=block)  # slot 0 again, mid-run
                session.put(key, payload, congestion_control=block)      # this slot again
                sent["replayed_0"] += 1
                sent["duplicate"] += 1
                # far ahead of the run (60 slots, the receivers' window being 48), yet within its 96 slots: ahead of
                # the newest slot, not of this message's, which a loaded attacker may take 12 slots late (then
                # "60 ahead" was 48 ahead of the run, taken as a gap, and the run's own forecasts were stale)
                if newest[0] + 60 < 96:
                    session.put(key, json.dumps(dict(obj, slot=newest[0] + 60)).encode(), congestion_control=block)
                    sent["future"] += 1

        thread = threading.Thread(target=attack, daemon=True)
        thread.start()
        try:
            out = subprocess.run([sys.executable, "-m", "bridge.cli", "run", "--scenario", "kolkata-summer",
                                  "--controller", "rule", "--estimator", "passthrough", "--no-sensor-noise",
                                  "--days", "2", "--record", str(tmp_path / "attack.rrd"), "--connect", ep, "--json",
                                  "--log-dir", str(tmp_path / "logs")], capture_output=True, text=True, timeout=400,
                                 cwd=Path(__file__).resolve().parents[1])
        finally:
            stop.set()
            thread.join(5)
            for s in subs:
                s.undeclare()
    assert out.returncode == 0, out.stderr[-3000:]
    r = json.loads(out.stdout)
    assert r["complete"] and r["buildings"]["b1"]["fallback_slots"] == [], r["buildings"]["b1"]["fallback_slots"]
    _, kpis = run_simulate("kolkata-summer", "rule", days=2, seed=0)
    for k, v in kpis.items():  # nothing the attacker said was applied: the KPIs of the simulation
        np.testing.assert_allclose(r["kpis"][k], v, rtol=1e-12, atol=1e-12, err_msg=k)
    assert sent["replayed_0"] > 150 and sent["future"] > 40, sent
    d = r["diagnostics"]
    ctl, est = d["controller/b1"], d["estimator/b1"]
    assert ctl["resets"] == 0 and ctl["commands"] == 96, ctl        # no reset, every slot commanded
    assert est["estimates"] == 97 and est["gaps"] == 0, est
    for node in (ctl, est, r["recorder"]):
        why = node["counters"]["ignored_why"]
        # each measurement and forecast replayed (slot 0 and the current slot) and moved ahead: all refused
        assert why.get("stale", 0) + why.get("replayed", 0) >= sent["replayed_0"] + sent["duplicate"], why
        assert why.get("future", 0) >= sent["future"], why
    rec = inspect_messages(tmp_path / "attack.rrd")
    assert rec["cotwin/kolkata/b1/measurement"] == 97 and rec["cotwin/kolkata/b1/forecast"] == 96, rec
    # each of the twin's diagnostics recorded once, its copy counted as a replay
    assert sent["diagnostics_copied"] > 90 and rec["cotwin/kolkata/b1/diagnostics/twin"] == len(diagnostics), \
        (sent, rec)
    assert r["recorder"]["counters"]["ignored"].get("diagnostics/twin", 0) >= sent["diagnostics_copied"], \
        r["recorder"]["counters"]


def inspect_messages(path) -> dict:
    from bridge.inspect_rrd import inspect_recording

    return inspect_recording(path)["messages"]


def test_a_token_heard_twice_is_one_epoch_of_the_plant():
    """Zenoh may report a token again over a second route: that is no restart (no new run may follow)."""
    import zenoh

    from bridge.session import Liveliness

    class Sample:
        def __init__(self, key, kind):
            self.key_expr, self.kind = key, kind

    seen = []
    live = Liveliness.__new__(Liveliness)
    live._alive, live._lock, live._on_change = set(), threading.Lock(), lambda k, a: seen.append((k, a))
    key = "cotwin/kolkata/b1/alive/twin"
    for kind in (zenoh.SampleKind.PUT, zenoh.SampleKind.PUT, zenoh.SampleKind.DELETE, zenoh.SampleKind.DELETE,
                 zenoh.SampleKind.PUT):
        live._cb(Sample(key, kind))
    assert seen == [(key, True), (key, False), (key, True)]


def test_a_node_counts_what_its_guard_refuses_and_the_slots_it_never_saw():
    from bridge.messages import decode
    from bridge.session import NodeBase

    node = NodeBase("estimator", "kolkata", "b1")  # no session: admit() is bookkeeping only
    guard = SlotGuard(48)
    verdicts = [node.admit(guard, "measurement", decode(_measurement("b1", k)), lead=True)
                for k in (0, 1, 5, 5, 2, 10**6 % 10**7)]
    assert verdicts == ["first", "next", "gap", None, None, None]
    c = node.counters.as_dict()
    assert c["lost_slots"] == {"measurement": 3} and c["ignored"] == {"measurement": 3}
    assert c["ignored_why"] == {"replayed": 1, "stale": 1, "future": 1}


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_50000_far_future_measurements_cost_a_controller_little_and_are_all_counted(tmp_path):
    import zenoh

    ep_ctl, ep_me = loopback_endpoint(), loopback_endpoint()
    log = tmp_path / "controller.log"
    ctl = spawn("control", "--controller", "rule", "--scenario", "kolkata-summer", "--json", "--listen", ep_ctl,
                "--connect", ep_me, log=log)
    n = 50_000
    try:
        with zenoh.open(zenoh_config([ep_me], [ep_ctl])) as session:
            assert _wait(lambda: any(True for _ in session.liveliness().get("cotwin/kolkata/b1/alive/controller",
                                                                           timeout=1.0)), 240)
            key = "cotwin/kolkata/b1/measurement"
            for k in range(3):  # a plant's first slots (no forecast: nothing to act on yet)
                session.put(key, _measurement("b1", k), congestion_control=zenoh.CongestionControl.BLOCK)
            rss0 = _rss_mb(ctl.pid)
            cpu0 = _cpu_s(ctl.pid)
            block = zenoh.CongestionControl.BLOCK  # none lost on the way: the controller must meet them all
            for i in range(n):  # distinct slots, each more than a day ahead
                session.put(key, _measurement("b1", 100 + 7 * i), congestion_control=block)
            time.sleep(3.0)  # let it read what is queued
            rss1, cpu1 = _rss_mb(ctl.pid), _cpu_s(ctl.pid)
            ctl.send_signal(signal.SIGTERM)
            ctl.wait(60)
    finally:
        end(ctl)
    assert ctl.returncode == 0, log.read_text()[-3000:]
    # its summary is the last JSON line: stdout and the log share the file, and a log line of a Zenoh callback
    # may come after it (seen in CI: "... alive/controller gone")
    out = json.loads([ln for ln in log.read_text().splitlines() if ln.startswith("{")][-1])
    why = out["counters"]["ignored_why"]
    assert out["counters"]["received"]["measurement"] == n + 3 - out.get("dropped", 0)
    assert why["future"] == n - out.get("dropped", 0), why
    assert rss1 - rss0 < 40, (rss0, rss1)   # nothing kept per slot
    assert cpu1 - cpu0 < 30, (cpu0, cpu1)   # ~50 us a message (the issue: ~60 s of CPU for 50,000)


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

