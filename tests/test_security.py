"""Secure mode, piece by piece: the certificates ``cotwin certs`` makes, the Zenoh settings every process
builds (file, command line, secure mode), and the access-control list as Zenoh enforces it -- real
sessions over mutual TLS on loopback, one identity after another, against a hub that tries to hear all.
"""

from __future__ import annotations

import datetime as dt
import json
import shutil
import stat
import threading
import time

import pytest
import zenoh
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from bridge.security import SiteFiles, check_identity, make_certs, secure_settings
from bridge.session import loopback_endpoint, read_zenoh_file, zenoh_config, zenoh_settings

SITE = "s1"
ALL_CNS = ["plant.b1.s1", "estimator.b1.s1", "controller.b1.s1", "plant.b2.s1", "estimator.b2.s1",
           "controller.b2.s1", "recorder.s1", "replay.s1", "router.s1", "monitor.s1"]
pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def site_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("certs") / "site"
    made = make_certs(SITE, ["b1", "b2"], out)
    assert made["ca"] == "new" and sorted(made["issued"]) == sorted(ALL_CNS)
    return out


def _cert(path) -> x509.Certificate:
    return x509.load_pem_x509_certificate(path.read_bytes())


# ---------------------------------------------------------------------------------------------
def test_certs_are_one_per_identity_signed_by_the_site_ca(site_dir):
    files = SiteFiles(site_dir)
    ca = _cert(files.ca_cert)
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    assert stat.S_IMODE(files.ca_key.stat().st_mode) == 0o600
    for cn in ALL_CNS:
        cert = _cert(files.cert(cn))
        cert.verify_directly_issued_by(ca)  # raises if not
        assert [a.value for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)] == [cn]
        assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert {ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH} <= set(eku)
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert "localhost" in san.get_values_for_type(x509.DNSName)
        assert "127.0.0.1" in {str(ip) for ip in san.get_values_for_type(x509.IPAddress)}
        life = cert.not_valid_after_utc - cert.not_valid_before_utc
        assert dt.timedelta(days=365) <= life <= dt.timedelta(days=365, minutes=10)
        assert stat.S_IMODE(files.key(cn).stat().st_mode) == 0o600
        conf = json.loads("\n".join(x for x in files.zenoh_config(cn).read_text().splitlines()
                                    if not x.startswith("//")))
        assert conf["transport"]["link"]["tls"]["connect_certificate"] == str(files.cert(cn).resolve())
        assert conf["transport"]["link"]["tls"]["enable_mtls"] is True
        zenoh.Config.from_file(str(files.zenoh_config(cn)))  # Zenoh itself reads the generated file
        subjects = {x["id"] for x in conf["access_control"]["subjects"]}
        if cn.count(".") == 2:  # a building's identity: its building's and the site-wide ones, nobody else
            b = cn.split(".")[1]
            assert subjects == {f"plant.{b}.s1", f"estimator.{b}.s1", f"controller.{b}.s1", "recorder.s1",
                                "replay.s1", "router.s1", "monitor.s1"}, (cn, subjects)
        else:
            assert subjects == set(ALL_CNS), (cn, subjects)
    site = json.loads(files.site_json.read_text())
    assert site["site"] == SITE and site["buildings"] == ["b1", "b2"]


def test_certs_extend_a_site_keeping_its_ca_and_certificates(tmp_path):
    out = tmp_path / "site"
    make_certs("s2", ["b1"], out, sans=["gw.example.org", "10.0.0.5"])
    files = SiteFiles(out)
    ca_before, b1_before = files.ca_cert.read_bytes(), files.cert("controller.b1.s2").read_bytes()
    made = make_certs("s2", ["b2"], out)
    assert made["ca"] == "kept" and made["buildings"] == ["b1", "b2"]
    assert sorted(made["issued"]) == ["controller.b2.s2", "estimator.b2.s2", "plant.b2.s2"]
    assert files.ca_cert.read_bytes() == ca_before and files.cert("controller.b1.s2").read_bytes() == b1_before
    _cert(files.cert("plant.b2.s2")).verify_directly_issued_by(_cert(files.ca_cert))
    san = _cert(files.cert("plant.b2.s2")).extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "gw.example.org" in san.get_values_for_type(x509.DNSName)  # the names given the first time are kept
    acl = json.loads("\n".join(x for x in files.acl.read_text().splitlines() if not x.startswith("//")))
    assert {"controller.b1.s2", "controller.b2.s2"} <= {s["id"] for s in acl["subjects"]}
    with pytest.raises(ValueError, match="site 's2', not 'other'"):
        make_certs("other", ["b1"], out)
    with pytest.raises(ValueError, match="must not contain '.'"):
        make_certs("s2", ["b.3"], out)
    with pytest.raises(ValueError, match="distinct"):
        make_certs("s3", ["b1", "b1"], tmp_path / "s3")


def test_a_certificate_that_is_missing_expired_swapped_or_foreign_is_refused_before_zenoh(site_dir, tmp_path):
    with pytest.raises(ValueError, match="no certificates for building 'b7'.*cotwin certs"):
        secure_settings(site_dir, "controller", SITE, "b7")
    with pytest.raises(ValueError, match="not 'other'"):
        secure_settings(site_dir, "controller", "other", "b1")
    with pytest.raises(FileNotFoundError, match="no site.json"):
        secure_settings(tmp_path, "controller", SITE, "b1")
    copy = tmp_path / "copy"
    shutil.copytree(site_dir, copy)
    files = SiteFiles(copy)
    shutil.copy(files.cert("controller.b1.s1"), files.cert("plant.b1.s1"))  # a certificate in the wrong place
    with pytest.raises(ValueError, match=r"is for \['controller.b1.s1'\], not 'plant.b1.s1'"):
        check_identity(files, "plant.b1.s1")
    foreign = make_certs(SITE, ["b1"], tmp_path / "foreign")  # same names, another CA
    shutil.copy(SiteFiles(foreign["out"]).cert("estimator.b1.s1"), files.cert("estimator.b1.s1"))
    with pytest.raises(ValueError, match="not signed by the site CA"):
        check_identity(files, "estimator.b1.s1")
    old = make_certs(SITE, ["b1"], tmp_path / "old", days=1, now=dt.datetime.now(dt.UTC) - dt.timedelta(days=3))
    with pytest.raises(ValueError, match="valid from .* not now"):
        check_identity(SiteFiles(old["out"]), "controller.b1.s1")
    shutil.rmtree(files.root / "recorder.s1")
    with pytest.raises(FileNotFoundError, match="recorder.s1/cert.pem is missing"):
        secure_settings(copy, "recorder", SITE, "_site")


def test_zenoh_settings_file_then_command_line_then_secure_mode(site_dir, tmp_path, monkeypatch):
    f = tmp_path / "z.json5"
    f.write_text("""// a site's own tuning
    { mode: "client", connect: { endpoints: ["tcp/10.1.1.1:7447"] },
      transport: { link: { tx: { lease: 2500 } } }, }""")
    s = zenoh_settings(zenoh_file=str(f))
    assert s["mode"] == "client" and s["connect"]["endpoints"] == ["tcp/10.1.1.1:7447"]
    assert s["scouting"]["multicast"]["enabled"] is False  # cotwin's default survives a file that says nothing
    assert s["transport"]["link"]["tx"]["lease"] == 2500
    s = zenoh_settings(["tcp/127.0.0.1:7000"], ["tcp/127.0.0.1:7001"], "peer", zenoh_file=str(f))
    assert (s["mode"], s["listen"]["endpoints"], s["connect"]["endpoints"]) == (
        "peer", ["tcp/127.0.0.1:7000"], ["tcp/127.0.0.1:7001"])
    monkeypatch.setenv("ZENOH_CONFIG", str(f))
    assert zenoh_settings()["transport"]["link"]["tx"]["lease"] == 2500  # ZENOH_CONFIG is honoured
    assert zenoh_config().get_json("transport/link/tx/lease") == "2500"
    monkeypatch.delenv("ZENOH_CONFIG")
    with pytest.raises(ValueError, match="client does not listen"):
        zenoh_settings(["tcp/127.0.0.1:7000"], zenoh_file=str(f))
    with pytest.raises(ValueError, match="'tcp/10.1.1.1:7447' .connect. is not TLS"):  # the file's endpoint
        zenoh_settings(secure=str(site_dir), zenoh_file=str(f), role="controller", site=SITE, building="b1")
    sec = zenoh_settings(["tls/127.0.0.1:7000"], ["tls/127.0.0.1:7001"], "peer", zenoh_file=str(f),
                         secure=str(site_dir), role="controller", site=SITE, building="b1")
    tls = sec["transport"]["link"]["tls"]
    assert tls["listen_certificate"].endswith("controller.b1.s1/cert.pem") and tls["enable_mtls"] is True
    assert sec["transport"]["link"]["protocols"] == ["tls", "quic"] and sec["transport"]["link"]["tx"]["lease"] == 2500
    assert sec["access_control"]["default_permission"] == "deny"
    with pytest.raises(ValueError, match="'tcp/127.0.0.1:7000' .* is not TLS; use tls/127.0.0.1:7000"):
        zenoh_settings(["tcp/127.0.0.1:7000"], secure=str(site_dir), role="twin", site=SITE, building="b1")
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: peer }")
    with pytest.raises(ValueError, match="bad.json5' is not valid JSON5"):
        read_zenoh_file(bad)
    bad.write_text('{ "transport": { "link": { "tx": { "lease": "soon" } } } }')
    with pytest.raises(ValueError, match="Zenoh rejected the configuration .from .*bad.json5"):
        zenoh_config(zenoh_file=str(bad))
    with pytest.raises(FileNotFoundError, match="no such file"):
        zenoh_settings(zenoh_file=str(tmp_path / "none.json5"))


# ---------------------------------------------------------------------------------------------
B1 = f"cotwin/{SITE}/b1"
#: what each identity tries to publish on building b1 (and the recorder's own key)
TRIED = ["measurement", "forecast", "estimate", "command", "truth", "diagnostics/twin", "diagnostics/estimator",
         "diagnostics/controller"]
TOKENS = ["alive/twin", "alive/estimator", "alive/controller", "alive/replay"]
#: by hand, from docs/protocol.md's table of identities: what gets through from each
ADMITTED = {
    "plant.b1.s1": ({"measurement", "forecast", "truth", "diagnostics/twin"}, {"alive/twin"}, True),
    "estimator.b1.s1": ({"estimate", "diagnostics/estimator"}, {"alive/estimator"}, False),
    "controller.b1.s1": ({"command", "diagnostics/controller"}, {"alive/controller"}, False),
    "controller.b2.s1": (set(), set(), False),
    "plant.b2.s1": (set(), set(), False),
    "recorder.s1": ({"_site/diagnostics/recorder"}, {"_site/alive/recorder"}, False),
    "replay.s1": ({"measurement", "forecast", "truth"}, {"alive/replay"}, True),
    "monitor.s1": (set(), set(), False),
}
#: what each identity hears of what the hub publishes on b1, b2 and the site's own keys
HEARS = {"plant.b1.s1": {"b1"}, "estimator.b1.s1": {"b1"}, "controller.b1.s1": {"b1"}, "controller.b2.s1": {"b2"},
         "plant.b2.s1": {"b2"}, "recorder.s1": {"b1", "b2", "_site"}, "replay.s1": {"b1", "b2", "_site"},
         "monitor.s1": {"b1", "b2", "_site"}}
HUB_KEYS = ("b1/measurement", "b2/measurement", "_site/diagnostics/recorder")
ROLE_OF = {"plant": "twin", "estimator": "estimator", "controller": "controller", "recorder": "recorder",
           "replay": "replay", "monitor": "monitor"}


def _settle(pred, timeout=5.0) -> bool:
    deadline = time.monotonic() + timeout
    while not pred() and time.monotonic() < deadline:
        time.sleep(0.02)
    return pred()


def test_the_acl_lets_each_identity_say_only_its_own_keys_and_hear_only_its_scope(site_dir):
    """A hub (the router's identity: it may hear and say everything) listens; each identity in turn
    connects over mutual TLS and tries to publish on every key, declare every token and answer the config
    query; the hub publishes on b1, b2 and the site's keys and each identity records what reached it."""
    ep = loopback_endpoint(protocol="tls")
    got: list[tuple[str, str]] = []
    lock = threading.Lock()

    def on_sample(s):
        with lock:
            got.append((str(s.key_expr), s.payload.to_bytes().decode()))

    hub = zenoh.open(zenoh_config([ep], [], "peer", secure=str(site_dir), role="router", site=SITE))
    sub = hub.declare_subscriber(f"cotwin/{SITE}/**", on_sample)
    try:
        for cn, (puts, tokens, answers) in ADMITTED.items():
            role, *rest = cn.split(".")
            building = rest[0] if len(rest) == 2 else None
            heard: list[str] = []
            me = zenoh.open(zenoh_config([], [ep], "peer", secure=str(site_dir), role=ROLE_OF[role], site=SITE,
                                         building=building))
            try:
                assert _settle(lambda: len(list(hub.info.peers_zid())) == 1), f"{cn}: no link to the hub"
                # one subscriber per key (a subscription wider than an identity's scope is dropped whole)
                def hear(s, heard=heard):
                    if s.payload.to_bytes() == b"hub":
                        heard.append(str(s.key_expr))

                me_subs = [me.declare_subscriber(f"cotwin/{SITE}/{k}", hear) for k in HUB_KEYS]
                queryable = me.declare_queryable(f"{B1}/config", lambda q, c=cn: q.reply(f"{B1}/config", c.encode()))
                toks = [me.liveliness().declare_token(f"{B1}/{t}") for t in TOKENS] + \
                    [me.liveliness().declare_token(f"cotwin/{SITE}/_site/alive/recorder")]
                time.sleep(0.3)
                with lock:
                    got.clear()
                for k in TRIED:
                    me.put(f"{B1}/{k}", cn.encode())
                me.put(f"cotwin/{SITE}/_site/diagnostics/recorder", cn.encode())
                for k in HUB_KEYS:
                    hub.put(f"cotwin/{SITE}/{k}", b"hub")
                answered = [r.ok.payload.to_bytes().decode() for r in
                            hub.get(f"{B1}/config", consolidation=zenoh.ConsolidationMode.NONE, timeout=1.0)
                            if r.ok is not None]
                alive = {str(r.ok.key_expr).removeprefix(f"{B1}/").removeprefix(f"cotwin/{SITE}/")
                         for r in hub.liveliness().get(f"cotwin/{SITE}/*/alive/*", timeout=1.0) if r.ok is not None}
                time.sleep(0.3)
                with lock:
                    admitted = {k.removeprefix(f"{B1}/").removeprefix(f"cotwin/{SITE}/") for k, v in got if v == cn}
                assert admitted == puts, (cn, admitted)
                assert alive == tokens, (cn, alive)
                assert answered == ([cn] if answers else []), (cn, answered)
                assert {k.split("/")[2] for k in heard} == HEARS[cn], (cn, heard)
                for t in toks:
                    t.undeclare()
                queryable.undeclare()
                for x in me_subs:
                    x.undeclare()
            finally:
                me.close()
            assert _settle(lambda: len(list(hub.info.peers_zid())) == 0)
    finally:
        sub.undeclare()
        hub.close()


# ---------------------------------------------------------------------------------------------
def _cli(*args, env=None):
    import os
    import subprocess
    import sys
    from pathlib import Path

    return subprocess.run([sys.executable, "-m", "bridge.cli", *args], capture_output=True, text=True, timeout=120,
                          cwd=Path(__file__).resolve().parents[1], env={**os.environ, **(env or {})})


def test_cotwin_certs_prints_what_it_made_and_refuses_bad_ids(tmp_path):
    out = _cli("certs", "--site", "s9", "--buildings", "b1", "--out", str(tmp_path / "c"))
    assert out.returncode == 0, out.stderr
    assert "controller.b1.s9" in out.stdout and "issued, valid until" in out.stdout and "keep it offline" in out.stdout
    again = _cli("certs", "--site", "s9", "--buildings", "b2", "--out", str(tmp_path / "c"), "--json")
    made = json.loads(again.stdout)
    assert made["ca"] == "kept" and "plant.b2.s9" in made["issued"] and "plant.b1.s9" in made["kept"]
    bad = _cli("certs", "--site", "s.9", "--buildings", "b1", "--out", str(tmp_path / "d"))
    assert bad.returncode == 2 and "site must not contain '.'" in bad.stderr, bad.stderr


def test_a_process_opens_its_session_from_the_zenoh_file_given_or_named_by_zenoh_config(tmp_path):
    """A real process takes the file's mode and endpoint: a client of a router that is not there cannot start,
    and says so in one line (with the flag, and with ZENOH_CONFIG)."""
    f = tmp_path / "client.json5"
    f.write_text('// a client of a router that is not there\n{ mode: "client", connect: { endpoints: '
                 '["tcp/127.0.0.1:9"] } }\n')
    for args, env in (((["--zenoh-config", str(f)]), None), ([], {"ZENOH_CONFIG": str(f)})):
        out = _cli("control", "--scenario", "kolkata-summer", *args, env=env)
        assert out.returncode == 2, out.stderr
        assert 'cannot open the Zenoh session (mode "client", listen [], connect ["tcp/127.0.0.1:9"])' in out.stderr
