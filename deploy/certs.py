"""``htp certs``: certificates and secured Zenoh configs for a multi-host deployment.

One run writes a private certificate authority, one certificate per identity, and one
Zenoh JSON5 config per identity that uses them:

```
DIR/
  ca/ca.pem  ca/ca-key.pem          the authority (keep ca-key.pem off the deployed hosts)
  <identity>/ca.pem cert.pem key.pem zenoh.json5
```

Each ``DIR/<identity>/`` folder is self-contained: copy it to the host that runs that
service and start the service with ``--zenoh-config DIR/<identity>/zenoh.json5``
(see SECURITY.md).

Security model (details in SECURITY.md):

- every link is TLS with *mutual* authentication (``enable_mtls``): a peer without a
  certificate signed by this CA cannot open a session; plain TCP is not accepted
  (``transport.link.protocols = ["tls"]``);
- the services run in ``client`` mode and reach each other only through the router,
  so the router's access control sees (and filters) every message;
- the router's ``access_control`` denies by default and allows, per identity (the
  certificate's common name), only what that service needs.  In particular only the
  operator identity may put on ``htp/<ns>/operator/**`` and query
  ``htp/<ns>/planner/replan``, and only the planner may put ``htp/<ns>/planner/**``
  (which holds ``planner/trajectory``).

Zenoh's ACL is enforced by the node that owns the link (here: the router, for the links
its clients open to it), so a client-side ACL would only filter what the router sends
to that client; the router config is the one that carries the policy.
"""
from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

log = logging.getLogger("htp.certs")

SERVICE_IDENTITIES: tuple[str, ...] = ("sim", "mapper", "planner", "operator", "recorder")
IDENTITIES: tuple[str, ...] = ("router",) + SERVICE_IDENTITIES
DEFAULT_PORT = 7447
DEFAULT_HOSTS: tuple[str, ...] = ("127.0.0.1", "localhost")


@dataclass(frozen=True)
class Grant:
    """What one identity may *send* into the router, as key expressions relative to
    ``htp/<ns>/``.  Receiving (subscribing, getting replies) is open to every identity
    holding a certificate of this CA: the fleet is one trust domain for reading.

    ``puts``: put and delete.  ``queries``: get.  ``queryables``: declare a queryable and
    answer queries on it.
    """

    puts: tuple[str, ...] = ()
    queries: tuple[str, ...] = ()
    queryables: tuple[str, ...] = ()
    alive: tuple[str, ...] = ()   # extra liveliness names besides the identity's own


# The least each service needs (DESIGN.md key table).  Each service may also put its own
# metrics on ``metrics/<identity>`` (common.transport.MetricsReporter) and hold the
# liveliness token ``alive/<identity>``.
GRANTS: dict[str, Grant] = {
    "sim": Grant(puts=("sim/**",)),
    "mapper": Grant(puts=("map/**",), queryables=("map/**",)),
    "planner": Grant(puts=("planner/**",), queries=("map/**",), queryables=("planner/**",)),
    "operator": Grant(puts=("operator/**",), queries=("planner/replan", "map/**")),
    "recorder": Grant(queries=("map/**",), alive=("record",)),  # `htp record` is service "record"
}


def common_name(identity: str, ns: str) -> str:
    """The certificate common name of ``identity`` in namespace ``ns``, e.g.
    ``htp-uav0-operator``.  The namespace is part of the name so that one CA can serve
    several vehicles without the operator of one steering another."""
    return f"htp-{ns}-{identity}"


def _check_ns(ns: str) -> None:
    if not ns or any(c in ns for c in "/*$?#@ ") or ns in (".", ".."):
        raise ValueError(f"namespace must be one plain key chunk (no '/', '*', '$', '?', '#', '@', spaces), got {ns!r}")


def access_control(ns: str) -> dict:
    """The router's Zenoh ``access_control`` section for namespace ``ns``.

    Default deny.  The router sees a message twice: *ingress* on the sender's link (the
    subject is the sender's certificate) and *egress* on each receiver's link (the subject
    is the receiver).  So: ingress rules say what an identity may send; one egress rule
    lets every identity receive anything in the namespace; declarations of subscribers
    and liveliness interest are allowed both ways for everyone.  Rules are matched by
    inclusion: a subscriber on ``htp/*/**`` (all namespaces) is not inside
    ``htp/<ns>/**`` and is denied.
    """
    _check_ns(ns)
    root = f"htp/{ns}"
    everything = [f"{root}/**"]
    rules: list[dict] = [
        {
            "id": "observe",
            "permission": "allow",
            "flows": ["ingress", "egress"],
            "messages": ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
            "key_exprs": everything,
        },
        {
            "id": "receive",
            "permission": "allow",
            "flows": ["egress"],
            "messages": ["put", "delete", "query", "reply", "declare_queryable", "liveliness_token"],
            "key_exprs": everything,
        },
        {
            # Router-to-router links (a router per site) carry everyone's traffic.
            "id": "bridge",
            "permission": "allow",
            "flows": ["ingress", "egress"],
            "messages": ["put", "delete", "query", "reply", "declare_subscriber", "declare_queryable",
                         "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"],
            "key_exprs": everything,
        },
    ]
    subjects: list[dict] = [
        {"id": identity, "cert_common_names": [common_name(identity, ns)]} for identity in IDENTITIES
    ]
    policies: list[dict] = [
        {"id": "everyone-observes", "rules": ["observe", "receive"], "subjects": list(IDENTITIES)},
        {"id": "router-bridges", "rules": ["bridge"], "subjects": ["router"]},
    ]
    for identity in SERVICE_IDENTITIES:
        grant = GRANTS[identity]
        own: list[str] = []
        puts = [f"{root}/{k}" for k in grant.puts] + [f"{root}/metrics/{identity}"]
        rules.append({"id": f"{identity}-puts", "permission": "allow", "flows": ["ingress"],
                      "messages": ["put", "delete"], "key_exprs": puts})
        own.append(f"{identity}-puts")
        rules.append({"id": f"{identity}-alive", "permission": "allow", "flows": ["ingress"],
                      "messages": ["liveliness_token"],
                      "key_exprs": [f"{root}/alive/{name}" for name in (identity,) + grant.alive]})
        own.append(f"{identity}-alive")
        if grant.queries:
            rules.append({"id": f"{identity}-queries", "permission": "allow", "flows": ["ingress"],
                          "messages": ["query"], "key_exprs": [f"{root}/{k}" for k in grant.queries]})
            own.append(f"{identity}-queries")
        if grant.queryables:
            rules.append({"id": f"{identity}-queryables", "permission": "allow", "flows": ["ingress"],
                          "messages": ["declare_queryable", "reply"],
                          "key_exprs": [f"{root}/{k}" for k in grant.queryables]})
            own.append(f"{identity}-queryables")
        policies.append({"id": f"{identity}-sends", "rules": own, "subjects": [identity]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def _endpoint(host: str, port: int) -> str:
    try:
        is_v6 = ipaddress.ip_address(host).version == 6
    except ValueError:
        is_v6 = False
    return f"tls/[{host}]:{port}" if is_v6 else f"tls/{host}:{port}"


def _tls_section(bundle_dir: str) -> dict:
    """The ``transport.link.tls`` section: one key and certificate used for both roles
    (a node may accept links as well as open them)."""
    return {
        "root_ca_certificate": f"{bundle_dir}/ca.pem",
        "listen_private_key": f"{bundle_dir}/key.pem",
        "listen_certificate": f"{bundle_dir}/cert.pem",
        "connect_private_key": f"{bundle_dir}/key.pem",
        "connect_certificate": f"{bundle_dir}/cert.pem",
        "enable_mtls": True,
        "verify_name_on_connect": True,
        "close_link_on_expiration": True,
    }


def _transport(bundle_dir: str) -> dict:
    return {"link": {"protocols": ["tls"], "tls": _tls_section(bundle_dir)}}


_NO_SCOUTING = {"multicast": {"enabled": False}, "gossip": {"enabled": False}}


def router_config(ns: str, bundle_dir: str, bind: str = "127.0.0.1", port: int = DEFAULT_PORT) -> dict:
    """Zenoh config (as a dict) for the secured router listening on ``tls/<bind>:<port>``."""
    return {
        "mode": "router",
        "listen": {"endpoints": [_endpoint(bind, port)]},
        "connect": {"endpoints": []},
        "scouting": _NO_SCOUTING,
        "transport": _transport(bundle_dir),
        "adminspace": {"enabled": False},
        "access_control": access_control(ns),
    }


def service_config(bundle_dir: str, router_host: str = "127.0.0.1", port: int = DEFAULT_PORT) -> dict:
    """Zenoh config for a service: a *client* of the router (clients never link to each
    other, so the router's access control sees every message), TLS only."""
    return {
        "mode": "client",
        "connect": {"endpoints": [_endpoint(router_host, port)]},
        "listen": {"endpoints": []},
        "scouting": _NO_SCOUTING,
        "transport": _transport(bundle_dir),
    }


# ---------------------------------------------------------------- certificates

@dataclass(frozen=True)
class CertOptions:
    days: int = 365                          # validity, days
    hosts: tuple[str, ...] = DEFAULT_HOSTS   # names/IPs put in each certificate's SAN


@dataclass
class Authority:
    key: ec.EllipticCurvePrivateKey
    cert: x509.Certificate


@dataclass
class Issued:
    identity: str
    common_name: str
    key: ec.EllipticCurvePrivateKey
    cert: x509.Certificate
    extra: dict = field(default_factory=dict)


def _now() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc)


def new_authority(name: str, days: int = 3650) -> Authority:
    """A self-signed CA (ECDSA P-256) that may sign leaf certificates only (path length 0)."""
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "HTP"),
                         x509.NameAttribute(NameOID.COMMON_NAME, name)])
    ski = x509.SubjectKeyIdentifier.from_public_key(key.public_key())
    cert = (
        x509.CertificateBuilder()
        .subject_name(subject).issuer_name(subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(_now() - dt.timedelta(minutes=5))
        .not_valid_after(_now() + dt.timedelta(days=days))
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=False, content_commitment=False, key_encipherment=False,
                                     data_encipherment=False, key_agreement=False, key_cert_sign=True,
                                     crl_sign=True, encipher_only=False, decipher_only=False), critical=True)
        .add_extension(ski, critical=False)
        .sign(key, hashes.SHA256())
    )
    return Authority(key, cert)


def _san(hosts: tuple[str, ...]) -> x509.SubjectAlternativeName:
    names: list[x509.GeneralName] = []
    for host in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    return x509.SubjectAlternativeName(names)


def issue(ca: Authority, cn: str, options: CertOptions) -> tuple[ec.EllipticCurvePrivateKey, x509.Certificate]:
    """A leaf certificate for ``cn`` signed by ``ca``, usable as TLS server and client
    (every node may both accept and open links).  Raises ValueError on no hosts or
    non-positive validity."""
    if options.days <= 0:
        raise ValueError(f"certificate validity must be at least one day, got {options.days}")
    if not options.hosts:
        raise ValueError("at least one host name or IP address is needed for the certificates")
    key = ec.generate_private_key(ec.SECP256R1())
    cert = (
        x509.CertificateBuilder()
        .subject_name(x509.Name([x509.NameAttribute(NameOID.ORGANIZATION_NAME, "HTP"),
                                 x509.NameAttribute(NameOID.COMMON_NAME, cn)]))
        .issuer_name(ca.cert.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(_now() - dt.timedelta(minutes=5))
        .not_valid_after(_now() + dt.timedelta(days=options.days))
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=False, key_encipherment=False,
                                     data_encipherment=False, key_agreement=False, key_cert_sign=False,
                                     crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                       critical=False)
        .add_extension(_san(options.hosts), critical=False)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(ca.key.public_key()), critical=False)
        .sign(ca.key, hashes.SHA256())
    )
    return key, cert


def _pem_cert(cert: x509.Certificate) -> bytes:
    return cert.public_bytes(serialization.Encoding.PEM)


def _pem_key(key: ec.EllipticCurvePrivateKey) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def _write(path: Path, data: bytes, private: bool = False) -> None:
    """Write ``data``; a private file is created with mode 0600 from the start (never
    world-readable, not even for a moment)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if private:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        os.fchmod(fd, 0o600)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
    else:
        path.write_bytes(data)


def _write_json5(path: Path, config: dict, header: str) -> None:
    # JSON is valid JSON5; the comment header says where it came from.
    _write(path, (f"// {header}\n" + json.dumps(config, indent=2) + "\n").encode())


def load_or_create_authority(ca_dir: Path, ns: str, force: bool = False) -> Authority:
    """Reuse ``ca_dir``'s CA when present (so adding hosts or re-issuing keeps deployed
    bundles valid), else create one.  ``force`` always creates a new CA."""
    cert_path, key_path = ca_dir / "ca.pem", ca_dir / "ca-key.pem"
    if cert_path.exists() and key_path.exists() and not force:
        key = serialization.load_pem_private_key(key_path.read_bytes(), password=None)
        if not isinstance(key, ec.EllipticCurvePrivateKey):
            raise ValueError(f"{key_path}: expected an EC private key")
        log.info("reusing the CA in %s", ca_dir)
        return Authority(key, x509.load_pem_x509_certificate(cert_path.read_bytes()))
    ca = new_authority(f"HTP {ns} CA")
    _write(cert_path, _pem_cert(ca.cert))
    _write(key_path, _pem_key(ca.key), private=True)
    return ca


@dataclass(frozen=True)
class Bundle:
    """Where one identity's files are."""

    identity: str
    common_name: str
    dir: Path
    config: Path


def generate(out: Path, ns: str = "uav0", hosts: tuple[str, ...] = DEFAULT_HOSTS, port: int = DEFAULT_PORT,
             bind: str = "127.0.0.1", days: int = 365, install_dir: str | None = None,
             force_ca: bool = False, identities: tuple[str, ...] = IDENTITIES) -> dict[str, Bundle]:
    """Write the CA, every identity's key, certificate and Zenoh config under ``out``.

    ``hosts``: how the router is reached (the first is the services' connect address);
    all go into the certificates' subject alternative names.  ``bind``: the router's
    listen address (``0.0.0.0`` to accept other hosts).  ``install_dir``: the path the
    bundles will have on the deployed hosts, written into the configs (default: ``out``
    itself, absolute).  Returns identity -> Bundle.
    """
    _check_ns(ns)
    unknown = set(identities) - set(IDENTITIES)
    if unknown:
        raise ValueError(f"unknown identities {sorted(unknown)}; known: {list(IDENTITIES)}")
    if not 0 < port < 65536:
        raise ValueError(f"port must be in 1..65535, got {port}")
    out = Path(out).resolve()
    options = CertOptions(days=days, hosts=tuple(hosts))
    ca = load_or_create_authority(out / "ca", ns, force=force_ca)
    root = (install_dir.rstrip("/") if install_dir else str(out))
    bundles: dict[str, Bundle] = {}
    for identity in identities:
        cn = common_name(identity, ns)
        key, cert = issue(ca, cn, options)
        bdir = out / identity
        _write(bdir / "ca.pem", _pem_cert(ca.cert))
        _write(bdir / "cert.pem", _pem_cert(cert))
        _write(bdir / "key.pem", _pem_key(key), private=True)
        paths = f"{root}/{identity}"
        if identity == "router":
            config = router_config(ns, paths, bind=bind, port=port)
        else:
            config = service_config(paths, router_host=hosts[0], port=port)
        cfg_path = bdir / "zenoh.json5"
        _write_json5(cfg_path, config, f"generated by `htp certs` for identity {cn} (namespace {ns})")
        bundles[identity] = Bundle(identity, cn, bdir, cfg_path)
    return bundles


# ---------------------------------------------------------------- CLI

def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, type=Path, help="output directory")
    parser.add_argument("--ns", default="uav0", help="vehicle namespace the access control is written for")
    parser.add_argument("--hosts", nargs="+", default=list(DEFAULT_HOSTS),
                        help="names / IPs of the router host (first one: the services' connect address; "
                             "all go into the certificates' subject alternative names)")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT, help="router TLS port")
    parser.add_argument("--bind", default="127.0.0.1",
                        help="router listen address (use 0.0.0.0 or the host's LAN address for multi-host)")
    parser.add_argument("--days", type=int, default=365, help="certificate validity (days)")
    parser.add_argument("--install-dir", default=None,
                        help="path of the output directory on the deployed hosts (written into the configs)")
    parser.add_argument("--new-ca", action="store_true", help="create a new CA even if DIR/ca exists")


def run(args: argparse.Namespace) -> int:
    try:
        bundles = generate(args.out, ns=args.ns, hosts=tuple(args.hosts), port=args.port, bind=args.bind,
                           days=args.days, install_dir=args.install_dir, force_ca=args.new_ca)
    except ValueError as exc:
        log.error("%s", exc)
        return 2
    out = Path(args.out).resolve()
    print(f"CA: {out / 'ca' / 'ca.pem'}  (keep {out / 'ca' / 'ca-key.pem'} off the deployed hosts)")
    for b in bundles.values():
        print(f"{b.identity:9s} CN={b.common_name:24s} config {b.config}")
    print(f"start the router with --zenoh-config {bundles['router'].config}; each service with "
          f"--zenoh-config DIR/<identity>/zenoh.json5 (no --listen)")
    return 0
