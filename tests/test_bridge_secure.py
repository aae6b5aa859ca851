"""``cotwin run`` in secure mode against intruders, and through ``cotwin router`` -- real processes, real
Zenoh over mutual TLS on loopback (multicast off, explicit endpoints), a real recording read back.

The intruder is a forger: an extra peer that answers every measurement of building b1 it hears, at once,
with a command of its own for that slot (distinctive airflows of 0.0123 kg/s in every zone), and also
sends commands for every slot blind, over and over. The recording's measurements tell which slots ran
on its command (the applied airflows of slot k are in measurement k+1).

- open mode (the control): the forger commands most slots -- the attack is real;
- secure mode: forgers without a certificate, with a certificate of another CA under the controller's
  name, with the estimator's certificate and with another building's controller certificate command
  nothing (0 slots) while the run completes with the KPIs of ``cotwin simulate`` (as an open run does);
- ``cotwin replay --secure`` of that recording reproduces its commands;
- ``cotwin run --secure --router``: every process a client of a ``cotwin router``, end to end;
- the example plant adapter in secure mode with the Zenoh configuration ``cotwin certs`` made for it.
"""

from __future__ import annotations

import json
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import zenoh

from bridge.inspect_rrd import read_recording
from bridge.keys import Keys
from bridge.launcher import RunOptions, run
from bridge.messages import CommandMsg, encode, header_for
from bridge.security import SiteFiles, make_certs
from bridge.session import loopback_endpoint, zenoh_config, zenoh_settings

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = "kolkata-summer"
SITE = "kolkata"
KEYS = Keys(SITE, "b1")
FORGED_FLOW = 0.0123
pytestmark = pytest.mark.timeout(180)


@pytest.fixture(scope="module")
def site_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("secure") / "site"
    make_certs(SITE, ["b1", "b2"], out)
    return out


@pytest.fixture(scope="module")
def simulated():
    from bridge.cli import run_simulate

    _, kpis = run_simulate(SCENARIO, "rule", days=1, seed=0)
    return kpis


def assert_kpis_equal(a: dict, b: dict) -> None:
    assert set(a) == set(b)
    for k in a:
        np.testing.assert_allclose(a[k], b[k], rtol=1e-12, atol=1e-12, err_msg=k)


class Forger:
    """An extra peer that tries to command building b1 (see the module docstring)."""

    def __init__(self, name: str, conf: zenoh.Config):
        from twin.scenario import load_scenario

        self.name = name
        day = load_scenario(SCENARIO).test_days[0]
        self.commands = [encode(CommandMsg(**header_for(SITE, "b1", day, k, k, 1800, day), flow_kg_s=[FORGED_FLOW] * 7,
                                           battery_kw=0.0, dg_kw=0.0, controller="forger")) for k in range(48)]
        self.heard = self.sent = 0
        self.most_links = 0
        self.session = zenoh.open(conf)
        self.pub = self.session.declare_publisher(KEYS.command)
        self.sub = self.session.declare_subscriber(KEYS.measurement, self._answer)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._blind, daemon=True)
        self._thread.start()

    def _answer(self, sample) -> None:
        self.heard += 1
        slot = json.loads(sample.payload.to_bytes()).get("slot")
        if isinstance(slot, int) and 0 <= slot < len(self.commands):
            self.pub.put(self.commands[slot])
            self.sent += 1

    def _blind(self) -> None:
        i = 0
        while not self._stop.is_set():
            self.pub.put(self.commands[i % len(self.commands)])
            self.sent += 1
            i += 1
            self.most_links = max(self.most_links, len(list(self.session.info.peers_zid())))
            self._stop.wait(0.005)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.sub.undeclare()
        self.pub.undeclare()
        self.session.close()


def obeyed_slots(recording) -> list[int]:
    """Slots whose applied airflows were the forger's (from the next measurement's meters)."""
    out = []
    for m in read_recording(recording).messages(KEYS.measurement):
        if m.last_slot is not None and list(m.last_slot.flow_kg_s) == [FORGED_FLOW] * 7:
            out.append(m.slot - 1)
    return sorted(out)


def _run(tmp_path, name, **kw) -> dict:
    result = run(RunOptions(scenario=SCENARIO, controller="rule", estimator="none", sensor_noise=False,
                            record=str(tmp_path / f"{name}.rrd"), log_dir=str(tmp_path / f"logs-{name}"), **kw))
    return result


# ---------------------------------------------------------------------------------------------
def test_open_mode_control_a_forger_on_the_link_commands_the_plant(tmp_path, simulated):
    ep = loopback_endpoint()
    forger = Forger("open", zenoh_config([ep], [], "peer"))
    try:
        result = _run(tmp_path, "open", connect=[ep])
    finally:
        forger.close()
    assert result["complete"]
    obeyed = obeyed_slots(result["recording"])
    assert len(obeyed) >= 10, obeyed  # the forger answers faster than the rule controller (43 of 48 here)
    assert result["kpis"]["cost_rs"] != pytest.approx(simulated["cost_rs"], rel=1e-6)


@pytest.fixture(scope="module")
def secure_run(tmp_path_factory, site_dir):
    """A secure run with four forgers on the link; (the run's result, the forgers)."""
    tmp_path = tmp_path_factory.mktemp("forgers")
    files = SiteFiles(site_dir)
    rogue = make_certs(SITE, ["b1"], tmp_path / "rogue")["out"]  # the controller's name, another CA
    launcher_ep = loopback_endpoint(protocol="tls")
    eps = {n: loopback_endpoint(protocol="tls") for n in ("rogue", "estimator", "other-building")}
    no_cert = zenoh_settings([], [launcher_ep], "peer")
    no_cert["transport"] = {"link": {"tls": {"root_ca_certificate": str(files.ca_cert)}}}  # trusts the CA, has no cert
    forgers = [
        Forger("no certificate", zenoh.Config.from_json5(json.dumps(no_cert))),
        Forger("another CA", zenoh_config([eps["rogue"]], [launcher_ep], "peer", secure=rogue, role="controller",
                                          site=SITE, building="b1")),
        Forger("estimator's certificate", zenoh_config([eps["estimator"]], [], "peer", secure=str(site_dir),
                                                       role="estimator", site=SITE, building="b1")),
        Forger("b2's controller", zenoh_config([eps["other-building"]], [], "peer", secure=str(site_dir),
                                               role="controller", site=SITE, building="b2")),
    ]
    try:
        result = _run(tmp_path, "secure", secure=str(site_dir), listen=[launcher_ep], connect=list(eps.values()))
    finally:
        for f in forgers:
            f.close()
    return result, forgers


def test_secure_mode_forgers_without_the_controllers_certificate_command_nothing(secure_run, simulated):
    result, forgers = secure_run
    assert result["complete"], result.get("logs")
    b1 = result["buildings"]["b1"]
    assert b1["slots"] == 48 and b1["fallback_slots"] == []
    assert obeyed_slots(result["recording"]) == []
    assert_kpis_equal(result["kpis"], simulated)  # the KPIs of an open run without intruders
    # the forged commands never reached the twin's decoder: Zenoh dropped them (or had no link to carry them)
    assert b1["counters"]["rejected"] == {} and b1["counters"]["received"]["command"] == 48
    links = {f.name: f.most_links for f in forgers}
    heard = {f.name: f.heard for f in forgers}
    assert links["no certificate"] == 0 and links["another CA"] == 0, links
    # the holders of the site's certificates were linked to every process (launcher, recorder, controller, twin)
    assert links["estimator's certificate"] >= 4 and links["b2's controller"] >= 4, links
    assert heard["estimator's certificate"] == 49  # b1's estimator may read b1: it answered every slot, in vain
    assert heard["b2's controller"] == heard["no certificate"] == heard["another CA"] == 0, heard
    assert all(f.sent > 100 for f in forgers)


def test_replay_in_secure_mode_reproduces_the_recorded_commands(secure_run, site_dir, tmp_path):
    """cotwin replay --secure: the replay publishes as replay.kolkata, its controller and recorder as theirs."""
    from bridge.replay import ReplayOptions, replay

    result, _ = secure_run
    out = replay(ReplayOptions(path=result["recording"], record=str(tmp_path / "replay.rrd"), controller="rule",
                               estimator="none", secure=str(site_dir), log_dir=str(tmp_path / "logs")))
    v = out["buildings"]["cotwin/kolkata/b1"]["versus_recorded"]
    assert v["compared"] == 48 and v["equal"] == 48 and v["missing"] == [], v
    assert out["exit_codes"] == {"controller-b1": 0, "recorder": 0}
    assert obeyed_slots(tmp_path / "replay.rrd") == []


def test_cotwin_run_secure_through_a_router_end_to_end(tmp_path, site_dir, simulated):
    out = subprocess.run([sys.executable, "-m", "bridge.cli", "run", "--scenario", SCENARIO, "--controller", "rule",
                          "--estimator", "passthrough", "--no-sensor-noise", "--secure", str(site_dir), "--router",
                          "--record", str(tmp_path / "router.rrd"), "--log-dir", str(tmp_path / "logs"), "--json"],
                         capture_output=True, text=True, timeout=150, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout)
    assert result["complete"] and result["router"].startswith("tls/127.0.0.1:")
    assert "router" in result["exit_codes"] and result["exit_codes"]["twin-b1"] == 0, result["exit_codes"]
    assert result["buildings"]["b1"]["fallback_slots"] == []
    assert_kpis_equal(result["kpis"], simulated)
    rec = read_recording(tmp_path / "router.rrd")
    assert sorted(m.slot for m in rec.messages(KEYS.measurement)) == list(range(49))
    assert len(list(rec.messages(KEYS.estimate))) == 49
    log = (tmp_path / "logs" / "router.log").read_text()
    for cn in ("plant.b1.kolkata", "controller.b1.kolkata", "estimator.b1.kolkata", "recorder.kolkata",
               "monitor.kolkata"):
        assert f"({cn}) from tls/127.0.0.1:" in log, cn  # every process came in as a client with its identity


def test_the_example_plant_adapter_runs_secure_with_its_generated_zenoh_config(tmp_path, site_dir):
    """docs/hil.md's secure session: the adapter (no cotwin import) loads plant.b1.kolkata/zenoh.json5 as made by
    cotwin certs; the controller runs with --secure; every slot gets a command over mutual TLS."""
    from live_helpers import end, spawn

    ep_hw, ep_ctl = loopback_endpoint(protocol="tls"), loopback_endpoint(protocol="tls")
    ctl = spawn("control", "--scenario", SCENARIO, "--controller", "rule", "--source", "measurement",
                "--secure", str(site_dir), "--listen", ep_ctl, log=tmp_path / "controller.log")
    try:
        hw = subprocess.run([sys.executable, str(ROOT / "examples" / "hil_adapter.py"), "--slots", "12",
                             "--zenoh-config", str(SiteFiles(site_dir).zenoh_config("plant.b1.kolkata")),
                             "--listen", ep_hw, "--connect", ep_ctl, "--summary", str(tmp_path / "hil.json")],
                            capture_output=True, text=True, timeout=120)
        assert hw.returncode == 0, hw.stderr
    finally:
        end(ctl)
    summary = json.loads((tmp_path / "hil.json").read_text())
    assert summary["commands"] == 12 and summary["fallback_slots"] == [] and summary["rejected"] == 0, summary
    log = (tmp_path / "controller.log").read_text()
    assert f"listen ['{ep_ctl}']" in log
