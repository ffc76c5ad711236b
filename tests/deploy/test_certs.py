"""deploy/certs.py: the certificates and configs it writes (no network)."""
from __future__ import annotations

import ipaddress
import json
import stat

import pytest
from cryptography import x509
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from deploy import certs


@pytest.fixture(scope="module")
def bundles(tmp_path_factory):
    out = tmp_path_factory.mktemp("certs")
    return out, certs.generate(out, ns="uavx", hosts=("127.0.0.1", "gcs.local"), port=17001)


def _load(path):
    return x509.load_pem_x509_certificate(path.read_bytes())


def _json5(path):
    text = path.read_text()
    assert text.startswith("//")
    return json.loads(text.split("\n", 1)[1])


def test_every_identity_cert_is_signed_by_the_ca_and_named_by_identity(bundles):
    out, b = bundles
    ca = _load(out / "ca" / "ca.pem")
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    assert set(b) == set(certs.IDENTITIES)
    names = set()
    for identity, bundle in b.items():
        cert = _load(bundle.dir / "cert.pem")
        cert.verify_directly_issued_by(ca)  # raises if not signed by this CA
        cn = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value
        assert cn == certs.common_name(identity, "uavx") == bundle.common_name
        names.add(cn)
        assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
        eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
        assert ExtendedKeyUsageOID.CLIENT_AUTH in eku and ExtendedKeyUsageOID.SERVER_AUTH in eku
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert ipaddress.ip_address("127.0.0.1") in san.get_values_for_type(x509.IPAddress)
        assert "gcs.local" in san.get_values_for_type(x509.DNSName)
        assert (bundle.dir / "ca.pem").read_bytes() == (out / "ca" / "ca.pem").read_bytes()
    assert len(names) == len(b)  # identities are distinguishable


def test_private_keys_are_owner_only(bundles):
    out, b = bundles
    for path in [out / "ca" / "ca-key.pem"] + [bundle.dir / "key.pem" for bundle in b.values()]:
        assert stat.S_IMODE(path.stat().st_mode) & 0o077 == 0, path


def test_configs_use_mutual_tls_only_and_point_at_the_bundle(bundles):
    out, b = bundles
    for identity, bundle in b.items():
        cfg = _json5(bundle.config)
        link = cfg["transport"]["link"]
        assert link["protocols"] == ["tls"]
        tls = link["tls"]
        assert tls["enable_mtls"] is True and tls["verify_name_on_connect"] is True
        for k in ("root_ca_certificate", "connect_certificate", "connect_private_key",
                  "listen_certificate", "listen_private_key"):
            assert tls[k].startswith(str(bundle.dir.resolve()) + "/")
        assert cfg["scouting"]["multicast"]["enabled"] is False
        if identity == "router":
            assert cfg["mode"] == "router"
            assert cfg["listen"]["endpoints"] == ["tls/127.0.0.1:17001"]
            assert cfg["access_control"]["default_permission"] == "deny"
        else:
            # Clients only: every message passes the router, which enforces the ACL.
            assert cfg["mode"] == "client"
            assert cfg["connect"]["endpoints"] == ["tls/127.0.0.1:17001"]
            assert "access_control" not in cfg


def _allowed(acl, identity, message, flow, key):
    """Rules allowing ``message`` on exactly-listed ``key`` for ``identity`` (literal match
    of the key strings, enough to check the generated policy's intent)."""
    rules = {r["id"]: r for r in acl["rules"]}
    ids = [rid for p in acl["policies"] if identity in p["subjects"] for rid in p["rules"]]
    return any(message in rules[i]["messages"] and flow in rules[i]["flows"] and key in rules[i]["key_exprs"]
               for i in ids)


def test_acl_grants_the_sensitive_keys_to_one_identity_each():
    acl = certs.access_control("uav3")
    op_keys = "htp/uav3/operator/**"
    for identity in certs.IDENTITIES:
        assert _allowed(acl, identity, "put", "ingress", op_keys) == (identity in ("operator",))
        assert _allowed(acl, identity, "query", "ingress", "htp/uav3/planner/replan") == (identity == "operator")
        assert _allowed(acl, identity, "put", "ingress", "htp/uav3/planner/**") == (identity == "planner")
        assert _allowed(acl, identity, "declare_queryable", "ingress", "htp/uav3/planner/**") == (identity == "planner")
    # subjects are bound to the namespaced common names
    subj = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    assert subj["operator"] == ["htp-uav3-operator"]


def test_reusing_the_out_dir_keeps_the_ca(tmp_path):
    certs.generate(tmp_path, ns="a", identities=("router",))
    first = (tmp_path / "ca" / "ca.pem").read_bytes()
    certs.generate(tmp_path, ns="a", identities=("router", "sim"))
    assert (tmp_path / "ca" / "ca.pem").read_bytes() == first
    certs.generate(tmp_path, ns="a", identities=("router",), force_ca=True)
    assert (tmp_path / "ca" / "ca.pem").read_bytes() != first


@pytest.mark.parametrize("kwargs, match", [
    ({"ns": "a/b"}, "namespace"),
    ({"ns": "*"}, "namespace"),
    ({"port": 0}, "port"),
    ({"days": 0}, "validity"),
    ({"hosts": ()}, "host"),
    ({"identities": ("router", "pilot")}, "unknown identities"),
])
def test_bad_arguments_are_clear_errors(tmp_path, kwargs, match):
    with pytest.raises(ValueError, match=match):
        certs.generate(tmp_path, **kwargs)


def test_install_dir_rewrites_paths(tmp_path):
    b = certs.generate(tmp_path, ns="a", identities=("router", "sim"), install_dir="/etc/htp/")
    tls = _json5(b["sim"].config)["transport"]["link"]["tls"]
    assert tls["connect_certificate"] == "/etc/htp/sim/cert.pem"


def test_cli_writes_bundles(tmp_path, capsys):
    from services.cli import main
    assert main(["certs", "--out", str(tmp_path), "--ns", "cli0", "--port", "17002"]) == 0
    assert (tmp_path / "operator" / "zenoh.json5").exists()
    assert "htp-cli0-operator" in capsys.readouterr().out
    assert main(["certs", "--out", str(tmp_path), "--ns", "bad/ns"]) == 2
