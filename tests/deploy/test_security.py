"""Secured deployment, end to end with real Zenoh sessions on loopback.

A router runs with the config ``htp certs`` writes (mutual TLS + access control); the
services connect with their own bundles.  Asserted: a session without a certificate of
the deployment's CA cannot connect and delivers nothing; a session with a valid
certificate but the wrong identity is denied by the router's access control (its
guidance never reaches the planner, its replan query is never answered, it cannot put
a trajectory nor impersonate the planner's queryable); the right identities get through.
"""
from __future__ import annotations

import contextlib
import json
import shutil
import socket
import threading
import time
from pathlib import Path

import pytest
import zenoh

from deploy import certs

NS = "sec0"
ROOT = f"htp/{NS}"
pytestmark = pytest.mark.timeout(30)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _config(path: Path) -> dict:
    return json.loads(path.read_text().split("\n", 1)[1])


def _open(config: dict) -> zenoh.Session:
    return zenoh.open(zenoh.Config.from_json5(json.dumps(config)))


def _put(session: zenoh.Session, key: str, payload: bytes) -> None:
    # BLOCK: nothing is dropped on the way, so a message that does not arrive was denied
    session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)


class Inbox:
    """Thread-safe list of payloads received by a subscriber callback."""

    def __init__(self) -> None:
        self._items: list[bytes] = []
        self._lock = threading.Lock()

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._lock:
            self._items.append(sample.payload.to_bytes())

    @property
    def items(self) -> list[bytes]:
        with self._lock:
            return list(self._items)

    def wait_for(self, payload: bytes, timeout: float = 5.0) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if payload in self.items:
                return True
            time.sleep(0.02)
        return False


@pytest.fixture(scope="module")
def deployment(tmp_path_factory):
    """(bundles dir, identity -> config dict) with the secured router running."""
    out = tmp_path_factory.mktemp("secure")
    port = _free_port()
    bundles = certs.generate(out, ns=NS, port=port)
    configs = {identity: _config(b.config) for identity, b in bundles.items()}
    router = _open(configs["router"])
    try:
        yield out, configs, port
    finally:
        router.close()


@pytest.fixture
def sessions(deployment):
    """Open sessions by identity name (closed after the test)."""
    _, configs, _ = deployment
    with contextlib.ExitStack() as stack:
        def open_as(identity: str, config: dict | None = None) -> zenoh.Session:
            session = _open(config if config is not None else configs[identity])
            stack.callback(session.close)
            return session
        yield open_as


def _settle() -> None:
    # Declarations travel router-wards asynchronously; give them a moment.
    time.sleep(0.3)


def _foreign_config(deployment, tmp_path: Path, mode: str) -> dict:
    """A config that trusts the deployment's CA (so it accepts the router) but presents
    an operator certificate signed by another CA."""
    out, configs, _ = deployment
    other = certs.generate(tmp_path / "other", ns=NS, identities=("operator",))["operator"]
    config = json.loads(json.dumps(configs["operator"]))
    tls = config["transport"]["link"]["tls"]
    tls["root_ca_certificate"] = str(out / "ca" / "ca.pem")
    for role in ("connect", "listen"):
        tls[f"{role}_certificate"] = str(other.dir / "cert.pem")
        tls[f"{role}_private_key"] = str(other.dir / "key.pem")
    config["mode"] = mode
    return config


def test_operator_guidance_and_replan_reach_the_planner(sessions):
    planner = sessions("planner")
    inbox = Inbox()
    planner.declare_subscriber(f"{ROOT}/operator/guidance", inbox)
    planner.declare_queryable(f"{ROOT}/planner/replan", lambda q: q.reply(q.key_expr, b"planned"))
    operator = sessions("operator")
    _settle()
    _put(operator, f"{ROOT}/operator/guidance", b"guidance-from-operator")
    assert inbox.wait_for(b"guidance-from-operator")
    replies = list(operator.get(f"{ROOT}/planner/replan", timeout=5.0))
    assert [r.ok.payload.to_bytes() for r in replies if r.ok is not None] == [b"planned"]


def test_session_with_certificate_of_another_ca_cannot_connect(deployment, sessions, tmp_path):
    with pytest.raises(zenoh.ZError):
        sessions("intruder", _foreign_config(deployment, tmp_path, "client"))


def test_peer_with_certificate_of_another_ca_delivers_nothing(deployment, sessions, tmp_path):
    planner = sessions("planner")
    inbox = Inbox()
    planner.declare_subscriber(f"{ROOT}/operator/guidance", inbox)
    # A peer does not fail to open when its link is refused; it just stays alone.
    intruder = sessions("intruder", _foreign_config(deployment, tmp_path, "peer"))
    _settle()
    assert list(intruder.info.routers_zid()) == [] and list(intruder.info.peers_zid()) == []
    _put(intruder, f"{ROOT}/operator/guidance", b"guidance-from-intruder")
    operator = sessions("operator")
    _settle()
    _put(operator, f"{ROOT}/operator/guidance", b"guidance-from-operator")
    assert inbox.wait_for(b"guidance-from-operator")
    time.sleep(0.3)
    assert b"guidance-from-intruder" not in inbox.items


def test_session_without_client_certificate_cannot_connect(deployment, sessions):
    _, configs, _ = deployment
    config = json.loads(json.dumps(configs["operator"]))
    tls = config["transport"]["link"]["tls"]
    for k in ("connect_certificate", "connect_private_key", "listen_certificate", "listen_private_key"):
        del tls[k]
    with pytest.raises(zenoh.ZError):
        sessions("anonymous", config)


def test_plain_tcp_is_not_accepted(deployment, sessions):
    _, _, port = deployment
    config = {"mode": "client", "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
              "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}
    with pytest.raises(zenoh.ZError):
        sessions("plaintext", config)


def test_wrong_identity_guidance_never_reaches_the_planner(sessions):
    planner = sessions("planner")
    guidance, clicks = Inbox(), Inbox()
    planner.declare_subscriber(f"{ROOT}/operator/guidance", guidance)
    planner.declare_subscriber(f"{ROOT}/operator/click", clicks)
    sim = sessions("sim")
    operator = sessions("operator")
    _settle()
    _put(sim, f"{ROOT}/operator/guidance", b"guidance-from-sim")
    _put(sim, f"{ROOT}/operator/click", b"click-from-sim")
    _put(operator, f"{ROOT}/operator/guidance", b"guidance-from-operator")
    _put(operator, f"{ROOT}/operator/click", b"click-from-operator")
    assert guidance.wait_for(b"guidance-from-operator") and clicks.wait_for(b"click-from-operator")
    time.sleep(0.3)
    assert guidance.items == [b"guidance-from-operator"]
    assert clicks.items == [b"click-from-operator"]


def test_wrong_identity_replan_query_gets_no_reply(sessions):
    planner = sessions("planner")
    queries: list[str] = []

    def answer(query: zenoh.Query) -> None:
        queries.append(str(query.key_expr))
        query.reply(query.key_expr, b"planned")

    planner.declare_queryable(f"{ROOT}/planner/replan", answer)
    sim, mapper = sessions("sim"), sessions("mapper")
    _settle()
    for intruder in (sim, mapper):
        assert list(intruder.get(f"{ROOT}/planner/replan", timeout=2.0)) == []
    assert queries == []  # denied at the router: the planner never saw them
    replies = list(sessions("operator").get(f"{ROOT}/planner/replan", timeout=5.0))
    assert [r.ok.payload.to_bytes() for r in replies if r.ok is not None] == [b"planned"]
    assert len(queries) == 1


def test_only_the_planner_may_publish_trajectories(sessions):
    sim = sessions("sim")
    inbox = Inbox()
    sim.declare_subscriber(f"{ROOT}/planner/trajectory", inbox)
    operator, mapper, planner = sessions("operator"), sessions("mapper"), sessions("planner")
    _settle()
    _put(operator, f"{ROOT}/planner/trajectory", b"trajectory-from-operator")
    _put(mapper, f"{ROOT}/planner/trajectory", b"trajectory-from-mapper")
    _put(planner, f"{ROOT}/planner/trajectory", b"trajectory-from-planner")
    assert inbox.wait_for(b"trajectory-from-planner")
    time.sleep(0.3)
    assert inbox.items == [b"trajectory-from-planner"]


def test_wrong_identity_cannot_impersonate_the_replan_queryable(sessions):
    sim = sessions("sim")
    answered: list[str] = []

    def impostor(query: zenoh.Query) -> None:
        answered.append(str(query.key_expr))
        query.reply(query.key_expr, b"bogus-trajectory")

    sim.declare_queryable(f"{ROOT}/planner/replan", impostor)
    _settle()
    replies = list(sessions("operator").get(f"{ROOT}/planner/replan", timeout=2.0))
    assert [r.ok.payload.to_bytes() for r in replies if r.ok is not None] == []
    assert answered == []


def test_operator_of_another_namespace_cannot_steer_this_one(deployment, sessions, tmp_path):
    out, configs, port = deployment
    # Same CA, other namespace: a valid certificate whose identity this router does not know.
    shutil.copytree(out / "ca", tmp_path / "ca")
    other = certs.generate(tmp_path, ns="sec1", port=port, identities=("operator",))["operator"]
    planner = sessions("planner")
    inbox = Inbox()
    planner.declare_subscriber(f"{ROOT}/operator/**", inbox)
    stranger = sessions("stranger", _config(other.config))  # connects: the CA is the same
    operator = sessions("operator")
    _settle()
    assert list(stranger.info.routers_zid()) != []
    _put(stranger, f"{ROOT}/operator/guidance", b"guidance-from-other-ns")
    _put(operator, f"{ROOT}/operator/guidance", b"guidance-from-operator")
    assert inbox.wait_for(b"guidance-from-operator")
    time.sleep(0.3)
    assert inbox.items == [b"guidance-from-operator"]


def _alive(session: zenoh.Session) -> set[str]:
    return {str(r.ok.key_expr) for r in session.liveliness().get(f"{ROOT}/alive/*", timeout=2.0) if r.ok is not None}


def test_liveliness_tokens_only_under_the_own_name(sessions):
    sim, planner = sessions("sim"), sessions("planner")
    own = sim.liveliness().declare_token(f"{ROOT}/alive/sim")
    forged = sim.liveliness().declare_token(f"{ROOT}/alive/planner")  # the sim posing as a live planner
    _settle()
    try:
        assert _alive(planner) == {f"{ROOT}/alive/sim"}
    finally:
        own.undeclare()
        forged.undeclare()


def test_services_join_through_common_transport_with_their_bundle(deployment):
    """The services' own transport (common/transport.py) loads a bundle's config: the
    operator's typed guidance reaches the planner, the sim's does not."""
    import argparse

    import numpy as np

    from common import messages as msgs
    from common.transport import Bus, transport_config_from_args

    out, _, _ = deployment

    def tc(identity):
        args = argparse.Namespace(connect=None, listen=None, ns=NS, zenoh_config=out / identity / "zenoh.json5",
                                  zenoh_mode="auto")
        tc = transport_config_from_args(args)
        assert tc.mode == "client"  # the bundle's mode: every message passes the router
        return tc

    got: list[msgs.Guidance] = []
    with Bus.open(tc("planner"), "planner") as planner, Bus.open(tc("operator"), "operator") as operator, \
            Bus.open(tc("sim"), "sim") as sim:
        planner.subscribe(msgs.Guidance, lambda g, key, ns: got.append(g))
        operator.declare_alive()
        sim.declare_alive()
        _settle()
        sim.publisher(msgs.Guidance).send(msgs.Guidance(t=1.0, seq=66, p=np.array([1.0, 1.0, 1.0]), click_seq=1))
        operator.publisher(msgs.Guidance).send(msgs.Guidance(t=1.0, seq=7, p=np.array([1.0, 1.0, 1.0]), click_seq=1))
        deadline = time.monotonic() + 5.0
        while not got and time.monotonic() < deadline:
            time.sleep(0.02)
        time.sleep(0.3)
        assert [g.seq for g in got] == [7]
        assert {"operator", "sim"} <= planner.alive_services(timeout=2.0)


def test_htp_router_command_serves_the_secured_config(tmp_path):
    """``htp router --config router/zenoh.json5`` as its own process enforces the policy."""
    import subprocess
    import sys

    port = _free_port()
    bundles = certs.generate(tmp_path, ns=NS, port=port, identities=("router", "planner", "operator", "sim"))
    log_path = tmp_path / "router.log"
    with open(log_path, "wb") as log_file:
        proc = subprocess.Popen([sys.executable, "-m", "services.cli", "router", "--zenoh-config", str(bundles["router"].config),
                                 "--ns", NS], stdout=log_file, stderr=subprocess.STDOUT,
                                cwd=Path(__file__).resolve().parents[2])
    sessions: list[zenoh.Session] = []
    try:
        deadline = time.monotonic() + 15.0
        planner = None
        while planner is None:
            try:
                planner = _open(_config(bundles["planner"].config))
            except zenoh.ZError:
                assert proc.poll() is None and time.monotonic() < deadline, log_path.read_text()
                time.sleep(0.2)
        sessions.append(planner)
        inbox = Inbox()
        planner.declare_subscriber(f"{ROOT}/operator/guidance", inbox)
        operator, sim = _open(_config(bundles["operator"].config)), _open(_config(bundles["sim"].config))
        sessions += [operator, sim]
        _settle()
        _put(sim, f"{ROOT}/operator/guidance", b"guidance-from-sim")
        _put(operator, f"{ROOT}/operator/guidance", b"guidance-from-operator")
        assert inbox.wait_for(b"guidance-from-operator")
        time.sleep(0.3)
        assert inbox.items == [b"guidance-from-operator"]
        alive = {str(r.ok.key_expr) for r in operator.liveliness().get(f"{ROOT}/alive/*", timeout=2.0)
                 if r.ok is not None}
        assert f"{ROOT}/alive/router" in alive
    finally:
        for s in sessions:
            s.close()
        proc.terminate()
        proc.wait(10)
