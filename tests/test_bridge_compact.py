"""The compact form of the codec: packed float64 arrays decode to exactly what the plain JSON lists do."""

from __future__ import annotations

import base64
import json

import numpy as np
import pytest
from hypothesis import given
from test_bridge_messages import ALL  # the message strategies of the codec tests

from bridge.messages import MessageError, decode, encode


@given(ALL)
def test_compact_and_plain_forms_decode_to_the_same_message(msg):
    plain = decode(encode(msg))
    packed = encode(msg, compact=True)
    assert decode(packed) == plain == msg
    assert json.loads(packed)["schema"] == 2


def _forecast_payload():
    from bridge.convert import forecast_to_msg
    from bridge.messages import header_for
    from twin.scenario import load_scenario
    from twin.sim import Simulator

    sc = load_scenario("kolkata-summer")
    sim = Simulator(sc, sc.test_days[:1])
    msg = forecast_to_msg(sim.forecast(48), header_for("kolkata", "b1", sc.test_days[0], 0, 0, 1800,
                                                       sc.test_days[0]))
    return msg, json.loads(encode(msg, compact=True))


def test_compact_forecast_is_smaller_and_exact():
    msg, body = _forecast_payload()
    assert set(body["solar_gains_kw"]) == {"f8", "shape"} and body["solar_gains_kw"]["shape"] == [48, 7]
    assert len(json.dumps(body)) < 0.85 * len(encode(msg))
    back = decode(json.dumps(body).encode(), kind="forecast", n_zones=7)
    assert back.solar_gains_kw == msg.solar_gains_kw  # bit for bit


def _packed(a):
    a = np.asarray(a, "<f8")
    return {"f8": base64.b64encode(a.tobytes()).decode(), "shape": list(a.shape)}


@pytest.mark.parametrize("field, value, match", [
    ("outdoor_c", {"f8": "!!!", "shape": [48]},
     r"outdoor_c.f8 must be base64 \(RFC 4648, standard alphabet, padded\), got '!!!'"),
    ("outdoor_c", {"f8": _packed(np.zeros(3))["f8"], "shape": [48]}, r"outdoor_c.f8 holds 24 bytes"),
    ("outdoor_c", _packed(np.zeros(47)), r"outdoor_c must hold 48 values \(the horizon\), got 47"),
    ("outdoor_c", _packed(np.full(48, np.nan)), r"outdoor_c\[0\] must be a number in \[-80, 70\], got nan"),
    ("ghi_w_m2", _packed(np.r_[np.zeros(5), -5.0, np.zeros(42)]), r"ghi_w_m2\[5\] must be a number in \[0, 2000\], "
                                                                 r"got -5.0"),
    ("solar_gains_kw", _packed(np.zeros((48, 6))), r"solar_gains_kw\[0\] must hold 7 values \(one per zone\), got 6"),
    ("solar_gains_kw", _packed(np.full((48, 7), 1e308)), r"solar_gains_kw\[0\]\[0\] must be a number in \[-10000, "
                                                         r"10000\], got 1e\+308"),
    ("solar_gains_kw", _packed(np.zeros(48)), r"solar_gains_kw.shape must be 2 sizes"),
    ("pv_kw", {"f8": "", "shape": [48], "extra": 1}, r"unknown field 'extra' in pv_kw"),
    ("pv_kw", {"f8": "", "shape": [10**9]}, r"pv_kw.shape\[0\] must be an integer in \[0, 4096\]"),
])
def test_malformed_packed_arrays_are_rejected_by_name(field, value, match):
    _, body = _forecast_payload()
    body[field] = value
    with pytest.raises(MessageError, match=match):
        decode(json.dumps(body).encode(), kind="forecast", n_zones=7)


def test_compact_encoding_refuses_non_finite_numbers():
    msg, _ = _forecast_payload()
    msg.outdoor_c[3] = float("nan")
    with pytest.raises(ValueError, match="outdoor_c holds a non-finite number"):
        encode(msg, compact=True)


def test_a_lockstep_day_with_the_compact_codec_gives_the_kpis_of_simulate():
    """Real processes on loopback, every one publishing packed arrays: the transport still changes nothing."""
    from bridge.launcher import RunOptions, run
    from controllers.rule import RuleBasedController
    from twin.kpi import compute_kpis
    from twin.scenario import load_scenario
    from twin.sim import simulate

    r = run(RunOptions(scenario="kolkata-summer", controller="rule", estimator="none", sensor_noise=False,
                       no_record=True, codec="compact", verbose=False))
    assert r["complete"]
    live = r["buildings"]["b1"]["kpis"]
    ref = compute_kpis(simulate(load_scenario("kolkata-summer"), RuleBasedController(), days=1))
    for k in ("cost_rs", "tdis_kh", "energy_kwh", "battery_throughput_kwh", "paper_rmse_k"):
        assert live[k] == pytest.approx(ref[k], rel=1e-12), k
