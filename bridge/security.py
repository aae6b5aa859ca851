"""Secure mode: a site's certificate authority, one certificate per role and building, and the access-control
list that Zenoh itself enforces (mutual TLS on every link, ``access_control`` with certificate common names).

Identities (the roles of the design's "trust on the wire"):

============== ============================ ===============================================================
identity       common name                  may publish (ingress at every other process)
============== ============================ ===============================================================
``plant``      ``plant.<b>.<site>``         ``<b>/measurement``, ``forecast``, ``truth``, ``diagnostics/twin``,
                                            token ``alive/twin``, the ``config`` queryable and its replies
``estimator``  ``estimator.<b>.<site>``     ``<b>/estimate``, ``diagnostics/estimator``, token ``alive/estimator``
``controller`` ``controller.<b>.<site>``    ``<b>/command``, ``diagnostics/controller``, token ``alive/controller``
``recorder``   ``recorder.<site>``          ``_site/diagnostics/recorder``, token ``_site/alive/recorder``
``replay``     ``replay.<site>``            what the plant publishes, for every building, and token ``alive/replay``
``router``     ``router.<site>``            everything under ``cotwin/<site>/**`` (it forwards what it admitted)
``monitor``    ``monitor.<site>``           nothing (``cotwin run``'s own session, operators' read-only tools)
============== ============================ ===============================================================

(keys relative to ``cotwin/<site>/``). What an identity may *read* -- which subscriptions and queries it may
declare, which samples, replies and tokens are sent to it -- is its building's keys plus every liveliness
token of the site for the building roles, the whole site for the others. Anything else is denied
(``default_permission: deny``): a peer without a certificate of the site's CA gets no link at all, a peer
with another role's certificate gets a link but Zenoh drops what it is not allowed to say.

The same ACL is installed in every process (peers filter what reaches them) and in ``cotwin router``
(which filters what its clients say, so the processes behind it admit everything the router forwards).

``cotwin certs`` writes (see :func:`make_certs`)::

    DIR/site.json              site, buildings and identities (read back by --secure)
    DIR/ca.crt                 the site CA's certificate: every process needs it
    DIR/acl.json5              the access_control section (Zenoh's own format)
    DIR/private/ca.key         the CA's private key (0600): keep it offline once the certificates are made
    DIR/<cn>/cert.pem          one identity's certificate ...
    DIR/<cn>/key.pem           ... its private key (0600): only on the machine that runs that process
    DIR/<cn>/zenoh.json5       a complete Zenoh configuration for that identity (absolute paths), for
                               --zenoh-config, zenohd or an adapter written in another language; its ACL
                               is cut to the identities that have business with it (:func:`acl_for`)

``--secure DIR`` builds the configuration at start-up from the files found in DIR (so a folder can be
copied to another machine), with the whole of ``acl.json5`` (the site's list, which a site may edit),
after checking that the identity's certificate is there, is signed by the site CA, carries the expected
common name and has not expired.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

from .keys import SITE_BUILDING, check_id

__all__ = ["BUILDING_ROLES", "SITE_ROLES", "ROLES", "PROCESS_IDENTITY", "Identity", "common_name", "identity_for",
           "site_identities", "access_control", "acl_for", "tls_settings", "secure_settings", "make_certs", "load_site",
           "check_identity", "check_site", "SECURE_PROTOCOLS", "SiteFiles"]

log = logging.getLogger("cotwin.security")

BUILDING_ROLES = ("plant", "estimator", "controller")
SITE_ROLES = ("recorder", "replay", "router", "monitor")
ROLES = BUILDING_ROLES + SITE_ROLES
#: process role (the name in keys ``alive/<role>``, ``diagnostics/<role>``) -> identity role
PROCESS_IDENTITY = {"twin": "plant", "estimator": "estimator", "controller": "controller", "recorder": "recorder",
                    "replay": "replay", "router": "router", "monitor": "monitor"}
#: link protocols allowed in secure mode (both authenticate with the certificates)
SECURE_PROTOCOLS = ("tls", "quic")
FORMAT = 1

_INTEREST = ["declare_subscriber", "declare_liveliness_subscriber", "query", "liveliness_query"]
_TO_READER = ["put", "reply", "liveliness_token", "declare_queryable"]
_DEFAULT_SANS = ("localhost", "127.0.0.1", "::1")


def _check_cn_id(value: str, what: str) -> str:
    check_id(value, what)
    if "." in value:
        raise ValueError(f"{what} must not contain '.' in secure mode (common names are <role>.<building>.<site>), "
                         f"got {value!r}")
    return value


def common_name(role: str, site: str, building: str | None = None) -> str:
    """``controller.b1.kolkata`` for a building role, ``recorder.kolkata`` for a site role."""
    if role not in ROLES:
        raise ValueError(f"role must be one of {', '.join(ROLES)}, got {role!r}")
    _check_cn_id(site, "site")
    if role in BUILDING_ROLES:
        if building is None or building == SITE_BUILDING:
            raise ValueError(f"role {role!r} needs a building")
        return f"{role}.{_check_cn_id(building, 'building')}.{site}"
    return f"{role}.{site}"


@dataclass(frozen=True)
class Identity:
    role: str
    site: str
    building: str | None = None

    @property
    def cn(self) -> str:
        return common_name(self.role, self.site, self.building)


def identity_for(process_role: str, site: str, building: str | None) -> Identity:
    """The identity a process runs as: the twin is a ``plant``, the recorder a site-wide ``recorder``, ..."""
    role = PROCESS_IDENTITY.get(process_role)
    if role is None:
        raise ValueError(f"no identity for a process of role {process_role!r}; known: {', '.join(PROCESS_IDENTITY)}")
    return Identity(role, site, building if role in BUILDING_ROLES else None)


def site_identities(site: str, buildings: list[str]) -> list[Identity]:
    out = [Identity(r, site, b) for b in buildings for r in BUILDING_ROLES]
    return out + [Identity(r, site) for r in SITE_ROLES]


def _grants(ident: Identity, buildings: list[str]) -> dict[str, list[str]]:
    """message kind -> key expressions this identity may send (what other processes admit from it)."""
    s = f"cotwin/{ident.site}"
    if ident.role == "router":
        return {m: [f"{s}/**"] for m in ("put", "reply", "liveliness_token", "declare_queryable")}
    if ident.role == "monitor":
        return {}
    if ident.role == "recorder":
        return {"put": [f"{s}/{SITE_BUILDING}/diagnostics/recorder"],
                "liveliness_token": [f"{s}/{SITE_BUILDING}/alive/recorder"]}
    if ident.role == "replay":
        return {"put": [f"{s}/{b}/{k}" for b in buildings for k in ("measurement", "forecast", "truth")],
                "liveliness_token": [f"{s}/{b}/alive/replay" for b in buildings],
                "declare_queryable": [f"{s}/{b}/config" for b in buildings],
                "reply": [f"{s}/{b}/config" for b in buildings]}
    b = f"{s}/{ident.building}"
    if ident.role == "plant":
        return {"put": [f"{b}/measurement", f"{b}/forecast", f"{b}/truth", f"{b}/diagnostics/twin"],
                "liveliness_token": [f"{b}/alive/twin"],
                "declare_queryable": [f"{b}/config"], "reply": [f"{b}/config"]}
    own = {"estimator": "estimate", "controller": "command"}[ident.role]
    return {"put": [f"{b}/{own}", f"{b}/diagnostics/{ident.role}"], "liveliness_token": [f"{b}/alive/{ident.role}"]}


def _reads(ident: Identity) -> list[str]:
    s = f"cotwin/{ident.site}"
    if ident.role in BUILDING_ROLES:
        return [f"{s}/{ident.building}/**", f"{s}/*/alive/*"]
    return [f"{s}/**"]


def access_control(site: str, buildings: list[str], identities: list[Identity] | None = None) -> dict:
    """Zenoh 1.x ``access_control`` for the site: default deny; one subject per certificate common name.

    Per identity: *ingress* of what it may publish (:func:`_grants`), *ingress* of the subscriptions and
    queries it may declare and *egress* of the samples, replies, tokens and queryables it may receive
    (its read scope). Every process may tell any identity of the site what it subscribes to (egress of
    declarations): that reveals nothing and lets the recorder's ``cotwin/<site>/**`` reach a plant.
    """
    for b in buildings:
        _check_cn_id(b, "building")
    idents = identities if identities is not None else site_identities(site, buildings)
    rules: list[dict] = [{"id": "interest-out", "messages": _INTEREST, "flows": ["egress"], "permission": "allow",
                          "key_exprs": [f"cotwin/{site}/**"]}]
    subjects, policies = [], []
    for ident in idents:
        cn = ident.cn
        mine = ["interest-out"]
        for msg, keys in _grants(ident, buildings).items():
            rules.append({"id": f"{cn}:sends-{msg}", "messages": [msg], "flows": ["ingress"], "permission": "allow",
                          "key_exprs": keys})
            mine.append(rules[-1]["id"])
        reads = _reads(ident)
        rules.append({"id": f"{cn}:asks", "messages": _INTEREST, "flows": ["ingress"], "permission": "allow",
                      "key_exprs": reads})
        rules.append({"id": f"{cn}:receives", "messages": _TO_READER, "flows": ["egress"], "permission": "allow",
                      "key_exprs": reads})
        mine += [f"{cn}:asks", f"{cn}:receives"]
        subjects.append({"id": cn, "cert_common_names": [cn]})
        policies.append({"id": cn, "rules": mine, "subjects": [cn]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def acl_for(ident: Identity, site: str, buildings: list[str], identities: list[Identity]) -> dict:
    """The ACL for one identity's own configuration file: the site's, cut to the identities that have business
    with it (its building's and the site-wide ones; all of them for a site-wide identity). Whoever else
    connects matches no subject and is denied by default, so the file stays the same size whatever the
    number of buildings (the whole site's ACL in every file grows with the square of it)."""
    if ident.role in SITE_ROLES:
        return access_control(site, buildings, identities)
    return access_control(site, buildings, [i for i in identities if i.building in (None, ident.building)])


# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SiteFiles:
    """Where ``cotwin certs`` puts things (one definition for the writer and the readers)."""

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))

    @property
    def site_json(self) -> Path:
        return self.root / "site.json"

    @property
    def ca_cert(self) -> Path:
        return self.root / "ca.crt"

    @property
    def ca_key(self) -> Path:
        return self.root / "private" / "ca.key"

    @property
    def acl(self) -> Path:
        return self.root / "acl.json5"

    def cert(self, cn: str) -> Path:
        return self.root / cn / "cert.pem"

    def key(self, cn: str) -> Path:
        return self.root / cn / "key.pem"

    def zenoh_config(self, cn: str) -> Path:
        return self.root / cn / "zenoh.json5"


def tls_settings(files: SiteFiles, cn: str) -> dict:
    """``transport/link/tls`` for one identity: mutual TLS, the site CA as the only root, name check on."""
    cert, key = str(files.cert(cn).resolve()), str(files.key(cn).resolve())
    return {"root_ca_certificate": str(files.ca_cert.resolve()), "enable_mtls": True,
            "listen_certificate": cert, "listen_private_key": key,
            "connect_certificate": cert, "connect_private_key": key,
            "verify_name_on_connect": True, "close_link_on_expiration": True}


def _secure_section(files: SiteFiles, cn: str, acl: dict) -> dict:
    return {"transport": {"link": {"protocols": list(SECURE_PROTOCOLS), "tls": tls_settings(files, cn)}},
            "access_control": acl}


def load_site(root: str | Path) -> dict:
    """``site.json`` of a ``cotwin certs`` folder (clear errors when it is not one)."""
    files = SiteFiles(Path(root))
    if not files.root.is_dir():
        raise FileNotFoundError(f"--secure {root}: no such folder (make one with: cotwin certs --out {root})")
    if not files.site_json.exists():
        raise FileNotFoundError(f"--secure {root}: no site.json there; is it a folder made by cotwin certs?")
    try:
        site = json.loads(files.site_json.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"--secure {root}: site.json is not valid JSON: {e}") from None
    if site.get("format") != FORMAT:
        raise ValueError(f"--secure {root}: site.json format {site.get('format')!r}, this cotwin reads {FORMAT}")
    return site


def check_identity(files: SiteFiles, cn: str, now: dt.datetime | None = None) -> None:
    """The identity's certificate and key exist, the certificate carries ``cn``, is signed by the site CA and
    is valid now: say what is wrong before Zenoh fails a handshake with a vaguer message."""
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    now = now or dt.datetime.now(dt.UTC)
    for path in (files.ca_cert, files.cert(cn), files.key(cn)):
        if not path.exists():
            raise FileNotFoundError(f"secure mode: {path} is missing (the identity {cn!r}: cotwin certs makes it)")
    ca = x509.load_pem_x509_certificate(files.ca_cert.read_bytes())
    cert = x509.load_pem_x509_certificate(files.cert(cn).read_bytes())
    got = [a.value for a in cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)]
    if got != [cn]:
        raise ValueError(f"secure mode: {files.cert(cn)} is for {got}, not {cn!r}")
    try:
        cert.verify_directly_issued_by(ca)
    except Exception as e:  # noqa: BLE001 - ValueError, TypeError or InvalidSignature: one message
        raise ValueError(f"secure mode: {files.cert(cn)} is not signed by the site CA {files.ca_cert}: {e}") from None
    for what, c in (("the site CA", ca), (cn, cert)):
        if not c.not_valid_before_utc <= now <= c.not_valid_after_utc:
            raise ValueError(f"secure mode: the certificate of {what} is valid from {c.not_valid_before_utc:%Y-%m-%d} "
                             f"to {c.not_valid_after_utc:%Y-%m-%d}, not now ({now:%Y-%m-%d}); make new ones with "
                             "cotwin certs")


def secure_settings(root: str | Path, process_role: str, site: str, building: str | None) -> dict:
    """The Zenoh settings of secure mode for one process (merged over its configuration): TLS links only,
    this process's certificate, the site's ACL."""
    files = SiteFiles(Path(root))
    info = load_site(root)
    if info["site"] != site:
        raise ValueError(f"--secure {root} holds the certificates of site {info['site']!r}, not {site!r}")
    ident = identity_for(process_role, site, building)
    if ident.role in BUILDING_ROLES and ident.building not in info["buildings"]:
        raise ValueError(f"--secure {root} has no certificates for building {ident.building!r} (it has "
                         f"{', '.join(info['buildings'])}): cotwin certs --site {site} --buildings "
                         f"{','.join(info['buildings'] + [str(ident.building)])} --out {root}")
    check_identity(files, ident.cn)
    try:
        acl = _read_acl(files.acl)
    except FileNotFoundError:
        raise FileNotFoundError(f"--secure {root}: {files.acl} is missing (cotwin certs writes it)") from None
    except ValueError as e:
        raise ValueError(f"--secure {root}: {files.acl} is not valid JSON5: {e}") from None
    return _secure_section(files, ident.cn, acl)


def check_site(root: str | Path, site: str, buildings: list[str], roles: tuple[str, ...] = ROLES) -> None:
    """Before starting processes in secure mode: the folder is of ``site``, holds the certificates of
    ``roles`` for every building, and they are valid (clear errors otherwise)."""
    files = SiteFiles(Path(root))
    info = load_site(root)
    if info["site"] != site:
        raise ValueError(f"--secure {root} holds the certificates of site {info['site']!r}, not {site!r}")
    missing = [b for b in buildings if b not in info["buildings"]]
    if missing:
        raise ValueError(f"--secure {root} has no certificates for building(s) {', '.join(missing)} (it has "
                         f"{', '.join(info['buildings'])}): cotwin certs --site {site} --buildings "
                         f"{','.join(info['buildings'] + missing)} --out {root}")
    for ident in site_identities(site, buildings):
        if ident.role in roles:
            check_identity(files, ident.cn)
    if not files.acl.exists():
        raise FileNotFoundError(f"--secure {root}: {files.acl} is missing (cotwin certs writes it)")


def _read_acl(path: Path) -> dict:
    """The ACL file: JSON after its comment lines as cotwin writes it (fast), else any JSON5."""
    text = path.read_text()
    body = "\n".join(line for line in text.splitlines() if not line.lstrip().startswith("//"))
    try:
        return json.loads(body)
    except json.JSONDecodeError:
        import json5

        return json5.loads(text)


# ---------------------------------------------------------------------------------------------
def _write_private(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, 0o600)


def _san_entries(names: list[str]):
    from cryptography import x509

    out = []
    for n in names:
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(n)))
        except ValueError:
            out.append(x509.DNSName(n))
    return out


def make_certs(site: str, buildings: list[str], out: str | Path, *, days: int = 365, ca_days: int = 3650,
               sans: list[str] | None = None, now: dt.datetime | None = None) -> dict:
    """Create (or extend) a site's certificate folder: CA, one certificate per identity, the ACL, and a Zenoh
    configuration per identity. Returns what was made.

    A folder made before for the same site keeps its CA and its existing certificates; the buildings named
    now are added to those it had, and the ACL and configurations are written again for all of them.
    Keys are ECDSA P-256; every certificate is good for TLS server and client use, with the subject
    alternative names ``localhost``, ``127.0.0.1``, ``::1`` and ``sans`` (the host names or addresses
    that processes connect to: Zenoh checks them, ``verify_name_on_connect``).
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    _check_cn_id(site, "site")
    if not buildings:
        raise ValueError("buildings must name at least one building, got none")
    for b in buildings:
        _check_cn_id(b, "building")
    if len(set(buildings)) != len(buildings):
        raise ValueError(f"buildings must be distinct, got {buildings}")
    if days < 1 or ca_days < days:
        raise ValueError(f"days must be >= 1 and ca_days >= days, got days={days}, ca_days={ca_days}")
    files = SiteFiles(Path(out))
    now = now or dt.datetime.now(dt.UTC)
    previous = None
    if files.site_json.exists():
        previous = load_site(files.root)
        if previous["site"] != site:
            raise ValueError(f"{files.root} holds the certificates of site {previous['site']!r}, not {site!r}; "
                             "use another folder")
        if not files.ca_key.exists():
            raise FileNotFoundError(f"{files.root}: the CA key {files.ca_key} is not there (kept offline?): put it "
                                    "back to issue certificates")
    all_buildings = list(previous["buildings"]) if previous else []
    all_buildings += [b for b in buildings if b not in all_buildings]
    names = list(dict.fromkeys(list(_DEFAULT_SANS) + list(previous.get("sans", []) if previous else []) +
                               list(sans or [])))
    pem = serialization.Encoding.PEM

    def private_bytes(k) -> bytes:
        return k.private_bytes(pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())

    def usage(ca: bool) -> x509.KeyUsage:
        return x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                             data_encipherment=False, key_agreement=False, key_cert_sign=ca, crl_sign=ca,
                             encipher_only=False, decipher_only=False)

    if previous:
        ca_key = serialization.load_pem_private_key(files.ca_key.read_bytes(), password=None)
        ca_cert = x509.load_pem_x509_certificate(files.ca_cert.read_bytes())
        made_ca = False
    else:
        files.root.mkdir(parents=True, exist_ok=True)
        ca_key = ec.generate_private_key(ec.SECP256R1())
        name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"cotwin site CA {site}"),
                          x509.NameAttribute(NameOID.ORGANIZATION_NAME, f"cotwin {site}")])
        ca_cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(ca_key.public_key())
                   .serial_number(x509.random_serial_number())
                   .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=ca_days))
                   .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
                   .add_extension(usage(True), critical=True)
                   .add_extension(x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key()), critical=False)
                   .sign(ca_key, hashes.SHA256()))
        (files.root / "private").mkdir(exist_ok=True)
        os.chmod(files.root / "private", 0o700)
        _write_private(files.ca_key, private_bytes(ca_key))
        files.ca_cert.write_bytes(ca_cert.public_bytes(pem))
        made_ca = True

    idents = site_identities(site, all_buildings)
    issued, kept = [], []
    for ident in idents:
        cn = ident.cn
        if files.cert(cn).exists() and files.key(cn).exists():
            kept.append(cn)
            continue
        key = ec.generate_private_key(ec.SECP256R1())
        cert = (x509.CertificateBuilder()
                .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, cn),
                                         x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, ident.role)]))
                .issuer_name(ca_cert.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(now - dt.timedelta(minutes=5)).not_valid_after(now + dt.timedelta(days=days))
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(usage(False), critical=True)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                                      ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
                .add_extension(x509.SubjectAlternativeName(_san_entries(names)), critical=False)
                .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca_key.public_key()), critical=False)
                .sign(ca_key, hashes.SHA256()))
        _write_private(files.key(cn), private_bytes(key))
        files.cert(cn).write_bytes(cert.public_bytes(pem))
        issued.append(cn)

    acl = access_control(site, all_buildings, idents)
    files.acl.write_text("// cotwin access control for site " + site + " (Zenoh 1.x access_control; made by "
                         "cotwin certs; every process and the router load it)\n" + json.dumps(acl, indent=2) + "\n")
    for ident in idents:
        conf = {"mode": "peer", "scouting": {"multicast": {"enabled": False}},
                "listen": {"endpoints": []}, "connect": {"endpoints": []},
                **_secure_section(files, ident.cn, acl_for(ident, site, all_buildings, idents))}
        head = (f"// Zenoh configuration of {ident.cn} (role {ident.role}) made by cotwin certs.\n"
                "// Add this process's endpoints (tls/<host>:<port>) under listen and connect, or pass them on\n"
                "// the cotwin command line (--listen/--connect/--mode); paths are absolute.\n")
        files.zenoh_config(ident.cn).write_text(head + json.dumps(conf, indent=2) + "\n")
    info = {"format": FORMAT, "site": site, "buildings": all_buildings, "sans": names,
            "identities": {i.cn: {"role": i.role, "building": i.building} for i in idents},
            "ca": f"cotwin site CA {site}"}
    files.site_json.write_text(json.dumps(info, indent=2) + "\n")
    log.info("certs: %s: %d issued, %d kept, CA %s", files.root, len(issued), len(kept), "new" if made_ca else "kept")
    return {"out": str(files.root), "site": site, "buildings": all_buildings, "ca": "new" if made_ca else "kept",
            "issued": issued, "kept": kept, "sans": names, "acl": str(files.acl),
            "expires": (now + dt.timedelta(days=days)).date().isoformat() if issued else None}
