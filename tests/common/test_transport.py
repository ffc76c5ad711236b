"""Transport: sessions on loopback free ports, exact message counts, liveliness, queries,
bad payloads counted (never raised), flags and config files, signal handling."""
from __future__ import annotations

import argparse
import os
import signal
import threading
import time

import msgpack
import numpy as np
import pytest

from common import messages as m
from common import transport as tr

pytestmark = pytest.mark.timeout(60)


def _wait(pred, timeout=5.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


@pytest.fixture
def two_peers():
    """Peer a listens on a free loopback port, peer b connects to it."""
    ep = tr.loopback_endpoint()
    a = tr.Bus.open(tr.TransportConfig(mode="peer", listen=(ep,), ns="t1"), "a")
    b = tr.Bus.open(tr.TransportConfig(mode="peer", connect=(ep,), ns="t1"), "b")
    yield a, b
    b.close()
    a.close()


@pytest.fixture
def router_and_clients():
    ep = tr.loopback_endpoint()
    router = tr.open_session(tr.TransportConfig(mode="router", listen=(ep,), ns="t2"))
    a = tr.Bus.open(tr.TransportConfig(mode="client", connect=(ep,), ns="t2"), "a")
    b = tr.Bus.open(tr.TransportConfig(mode="client", connect=(ep,), ns="t2"), "b")
    yield a, b
    b.close()
    a.close()
    router.close()


def _click(i):
    return m.Click(t=0.01 * i, seq=i, u=0.5, v=0.25, source=m.ClickSource.CONSOLE)


@pytest.mark.parametrize("topology", ["two_peers", "router_and_clients"])
def test_exact_counts_and_no_errors(topology, request):
    a, b = request.getfixturevalue(topology)
    got = []
    lock = threading.Lock()

    def on_click(msg, key, recv_ns):
        with lock:
            got.append((msg.seq, key, recv_ns >= msg.stamp_ns))

    b.subscribe(m.Click, on_click)
    pub = a.publisher(m.Click, reliable_block=True)
    assert pub.wait_for_subscribers(5.0)
    n = 500
    for i in range(n):
        pub.send(_click(i))
    assert _wait(lambda: len(got) >= n)
    time.sleep(0.2)  # nothing extra arrives
    assert [s for s, _, _ in got] == list(range(n))
    assert all(k == "htp/t1/operator/click" or k == "htp/t2/operator/click" for _, k, _ in got)
    assert all(ok for _, _, ok in got)
    sb, sa = b.stats.snapshot(), a.stats.snapshot()
    assert sb["received"] == {"Click": n} and sa["published"] == {"operator/click": n}
    assert not sb["decode_errors"] and not sb["handler_errors"]


def test_bad_payloads_are_counted_and_dropped_and_handler_errors_do_not_kill(two_peers):
    a, b = two_peers
    good, seen = [], []

    def handler(msg, key, recv_ns):
        seen.append(msg.seq)
        if msg.seq == 1:
            raise RuntimeError("boom")
        good.append(msg.seq)

    b.subscribe(m.Click, handler)
    pub = a.publisher(m.Click, reliable_block=True)
    assert pub.wait_for_subscribers(5.0)
    a.session.put(a.keys.click, b"\xc1garbage")
    a.session.put(a.keys.click, msgpack.packb({"seq": "x"}))
    a.session.put(a.keys.click, msgpack.packb([1, 2, 3]))
    for i in range(3):
        pub.send(_click(i))
    assert _wait(lambda: len(seen) == 3)
    s = b.stats.snapshot()
    assert good == [0, 2]
    assert s["decode_errors"] == {"Click": 3} and s["handler_errors"] == {"Click": 1}
    assert s["received"] == {"Click": 6}


def test_query_reply_and_reply_err(router_and_clients):
    a, b = router_and_clients
    limits = m.Limits.for_world([10.0, 10.0, 5.0])

    def serve(query):
        try:
            req = m.decode(m.ReplanRequest, query.payload.to_bytes() if query.payload else b"", limits)
        except m.DecodeError as err:
            a.reply_decode_error(query, err, "replan")
            return
        query.reply(query.key_expr, m.encode(m.ReplanReply(seq=req.seq, status=m.ReplanStatus.NO_MAP)))

    a.queryable(a.keys.replan, serve)
    a.declare_alive()
    assert not tr.wait_for_services(b.session, "t2", {"a"}, timeout=5.0)

    ok = b.get(b.keys.replan, m.encode(m.ReplanRequest(seq=3, mode=m.ReplanMode.HTP)), timeout=5.0)
    assert len(ok) == 1 and ok[0].ok is not None
    reply = m.decode(m.ReplanReply, ok[0].ok.payload.to_bytes())
    assert reply.seq == 3 and reply.status is m.ReplanStatus.NO_MAP

    bad = b.get(b.keys.replan, m.encode_map({"seq": 4, "stamp_ns": 1, "mode": "htp", "guidance": [50.0, 1.0, 1.0]}))
    assert len(bad) == 1 and bad[0].err is not None
    err = msgpack.unpackb(bad[0].err.payload.to_bytes())
    assert err["error"] == "out_of_range" and "guidance" in err["message"]
    assert a.stats.snapshot()["decode_errors"] == {"replan": 1}


def test_queryable_handler_exception_becomes_internal_error(two_peers):
    a, b = two_peers

    def broken(query):
        raise ZeroDivisionError("oops")

    a.queryable(a.keys.replan, broken)
    time.sleep(0.3)
    replies = b.get(b.keys.replan, b"x", timeout=5.0)
    assert len(replies) == 1 and replies[0].err is not None
    assert msgpack.unpackb(replies[0].err.payload.to_bytes())["error"] == "internal"


def test_async_get_delivers_replies_then_done(two_peers):
    a, b = two_peers
    a.queryable(a.keys.key("map/edf/**"),
                lambda q: [q.reply(a.keys.edf_tile(i, 0, 0), b"tile%d" % i) for i in range(4)])
    time.sleep(0.3)
    got, done = [], threading.Event()
    b.get_async(b.keys.edf_all, lambda r, ns: got.append(r.ok.payload.to_bytes()), on_done=done.set)
    assert done.wait(5.0)
    assert sorted(got) == [b"tile%d" % i for i in range(4)]


def test_liveliness_tokens_come_and_go(router_and_clients):
    a, b = router_and_clients
    a.declare_alive()
    assert not tr.wait_for_services(b.session, "t2", {"a"}, timeout=5.0)
    assert "a" in b.alive_services()
    a.close()
    assert _wait(lambda: "a" not in b.alive_services(timeout=0.5), timeout=5.0)


def test_keys():
    k = tr.Keys("uav3")
    assert k.state == "htp/uav3/sim/state"
    assert k.edf_tile(1, -2, 0) == "htp/uav3/map/edf/1/-2/0"
    assert k.of(m.EdfTile) == "htp/uav3/map/edf/**"
    assert k.of(m.TrajectoryMsg) == "htp/uav3/planner/trajectory"
    assert k.alive("planner") == "htp/uav3/alive/planner"
    assert k.suffix(k.fpv) == "sim/fpv"
    with pytest.raises(ValueError):
        k.suffix("htp/other/sim/fpv")
    for bad in ("", "a/b", "*", "x y"):
        with pytest.raises(ValueError):
            tr.Keys(bad)


def _parse(argv, router=False):
    p = argparse.ArgumentParser()
    tr.add_transport_arguments(p, router=router)
    return tr.transport_config_from_args(p.parse_args(argv), router=router)


def test_flags_defaults_and_overrides():
    tc = _parse([])
    assert tc.connect == (tr.DEFAULT_ROUTER_ENDPOINT,) and tc.listen == () and tc.mode == "client"
    assert tc.ns == "uav0"
    r = _parse([], router=True)
    assert r.mode == "router" and r.listen == (tr.DEFAULT_ROUTER_ENDPOINT,)
    tc = _parse(["--listen", "tcp/127.0.0.1:1", "--connect", "tcp/127.0.0.1:2", "--connect", "tcp/127.0.0.1:3",
                 "--ns", "v2"])
    assert tc.mode == "peer" and tc.connect == ("tcp/127.0.0.1:2", "tcp/127.0.0.1:3") and tc.ns == "v2"
    assert _parse(tr.transport_args(tc)) == tc
    with pytest.raises(ValueError):
        tr.TransportConfig(connect=("localhost",))


def test_config_file_is_applied_and_flags_override_it(tmp_path):
    ep = tr.loopback_endpoint()
    cfg = tmp_path / "a.json5"
    cfg.write_text('{\n  // a listening peer\n  mode: "peer",\n  listen: { endpoints: ["%s"] },\n'
                   '  scouting: { multicast: { enabled: false } },\n}\n' % ep)
    conf = tr.zenoh_config(tr.TransportConfig(mode="peer", config_file=cfg))
    assert ep in conf.get_json("listen/endpoints")
    assert conf.get_json("scouting/multicast/enabled") in ("false", False)
    a = tr.Bus.open(tr.TransportConfig(mode="peer", config_file=cfg, ns="t3"), "a")
    b = tr.Bus.open(tr.TransportConfig(mode="peer", connect=(ep,), ns="t3"), "b")
    try:
        a.declare_alive()
        assert not tr.wait_for_services(b.session, "t3", {"a"}, timeout=5.0)
    finally:
        b.close()
        a.close()
    other = tr.loopback_endpoint()
    conf = tr.zenoh_config(tr.TransportConfig(mode="peer", config_file=cfg, listen=(other,)))
    assert other in conf.get_json("listen/endpoints") and ep not in conf.get_json("listen/endpoints")


def test_shutdown_on_sigterm():
    sd = tr.Shutdown()
    try:
        assert not sd.requested
        os.kill(os.getpid(), signal.SIGTERM)
        assert sd.wait(2.0) and sd.reason == "SIGTERM"
    finally:
        sd.restore()


def test_free_port_is_bindable():
    import socket

    port = tr.free_port()
    with socket.socket() as s:
        s.bind(("127.0.0.1", port))


def test_big_arrays_cross_the_bus(two_peers):
    a, b = two_peers
    got = []
    b.subscribe(m.DepthCloud, lambda msg, k, ns: got.append(msg))
    pub = a.publisher(m.DepthCloud, reliable_block=True)
    assert pub.wait_for_subscribers(5.0)
    pts = np.random.default_rng(0).uniform(0, 5, (60_000, 3)).astype(np.float32)
    pose = m.PoseMsg(np.zeros(3), np.array([1.0, 0, 0, 0]))
    pub.send(m.DepthCloud(t=1.0, seq=0, pose=pose, points=pts, range_max=2.5))
    assert _wait(lambda: got)
    assert np.array_equal(got[0].points, pts)
