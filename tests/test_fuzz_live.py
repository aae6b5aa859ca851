"""The fuzz harness on a small scale: 2,000 generated payloads at every key of a live ``cotwin run``
(benchmarks/fuzz_live.py; the full run fires 10^5 and its report is in docs/protocol.md)."""

from __future__ import annotations

import os
import sys
from argparse import Namespace
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

import fuzz_live  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.timeout(600)]


def test_expected_counts_follow_the_subscriptions_one_delivery_per_matching_subscriber():
    sent = {"cotwin/kolkata/b1/measurement": 3, "cotwin/kolkata/b1/*": 2, "cotwin/kolkata/*/command": 5,
            "cotwin/kolkata/b9/measurement": 7, "cotwin/kolkata/b1/truth": 1}
    e = fuzz_live.expected_counts(sent)
    assert e["twin"] == {"invalid_key": 2 + 5}                           # wildcards: no cotwin key
    assert e["estimator"] == {"measurement": 3, "invalid_key": 2 * 2}    # b1/* meets both its subscriptions
    assert e["controller"] == {"measurement": 3, "invalid_key": 2 * 3}
    assert e["recorder"] == {"measurement": 3 + 7, "invalid_key": 2 + 5, "truth": 1}


def test_2000_payloads_at_every_key_crash_nothing_are_all_counted_and_change_no_kpi():
    # a site of its own: the suite runs other live tests beside this one, and two runs on one host join when
    # a process retries an endpoint of its own run that another run took over (docs/protocol.md); their
    # messages on the same keys were then counted here (a twin took 45 commands from another test's run)
    site = f"fuzz{os.getpid()}"
    # the realtime clock at 0.3 s a slot: the fuzzer stops at 75 % of the run, which leaves its last payloads
    # 3.6 s to arrive before the twin's closing count (a lockstep day of ~10 ms slots left 0.12 s: in CI a
    # starved fuzzer fired its last 17 commands after the twin had finished, and they were never counted)
    r = fuzz_live.fuzz(Namespace(payloads=2000, scenario="kolkata-summer", controller="rule", estimator="kalman",
                                 days=1, seed=0, rate=3000.0, timeout=30.0, clock="realtime", speed=6000.0,
                                 site=site))
    assert r["crashed"] == {} and r["complete"], (r["crashed"], r["exit_codes"])
    assert r["payloads_sent"] >= 1500, r["payloads_sent"]  # 65 % of 14 s at most 3,000 a second: all, normally
    assert set(r["classes"]) >= {"field", "replayed", "stale", "future", "key", "garbage"}, r["classes"]
    seen = {k: r[k] for k in ("peers_met", "real_seen", "dropped", "fuzz_stopped_at_slot")}
    receivers = {row["receiver"] for row in r["rows"]}
    assert receivers == {"twin", "estimator", "controller", "recorder"}
    for row in r["rows"]:
        assert row["delivered"] == row["sent"], (row, seen)  # every one met its receiver
        # ... and what was delivered was counted; a replay may overtake the plant's own copy on another link
        # (the same bytes: the copy is recorded, the original counted as the replay), and a copy of slot k that
        # reaches a lagging recorder before the plant's slot k-1 makes both originals count (230 counted of 224
        # commands sent once, with three CPU burners on two cores): a few over, never under
        assert row["delivered"] <= row["counted"] <= row["sent"] + max(2, row["sent"] // 20), (row, seen)
    assert r["counted_pct"] >= 99.0
    assert max(r["kpi_dev_pct"].values()) == 0.0, r["kpi_dev_pct"]   # nothing the fuzzer said was applied
    assert r["fallback_slots"]["fuzzed"] == r["fallback_slots"]["clean"] == 0
