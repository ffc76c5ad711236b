"""Mapper node on a loopback bus: depth clouds in, changed EDF tiles out (with the depth
stamp for the latency), a snapshot get answers every current tile, garbage is dropped."""
from __future__ import annotations

import argparse
import threading
import time

import numpy as np
import pytest

from common import messages as m
from common import transport as tr
from common.edf import TiledEdf, TileLayout
from common.reference import build_reference
from common.scenario import load_scenario
from services.mapper import node as mapper_node
from services.sim.config import SimConfig
from services.sim.core import SimCore
from services.sim.node import to_depth_msg

pytestmark = pytest.mark.timeout(120)
SCENARIO = "services/sim/scenarios/short_course_changed.toml"


@pytest.fixture
def mapper():
    ep, ns = tr.loopback_endpoint(), "tm"
    p = argparse.ArgumentParser()
    mapper_node.add_arguments(p)
    args = p.parse_args(["--scenario", SCENARIO, "--listen", ep, "--ns", ns, "--queue", "100"])
    shutdown = tr.Shutdown(install=False)
    th = threading.Thread(target=mapper_node.run, args=(args,), kwargs={"shutdown": shutdown}, daemon=True)
    th.start()
    client = tr.Bus.open(tr.TransportConfig(mode="peer", connect=(ep,), ns=ns), "client")
    assert not tr.wait_for_services(client.session, ns, {"mapper"}, timeout=20.0)
    yield client
    client.close()
    shutdown.request("test over")
    th.join(20)
    assert not th.is_alive()


def _clouds(n):
    scenario = load_scenario(SCENARIO)
    core = SimCore(scenario, SimConfig())
    core.set_trajectory(build_reference(scenario))
    out = []
    while len(out) < n:
        core.step(0.01)
        if core.depth_due():
            out.append(to_depth_msg(core.depth_frame()))
    return out


def test_tiles_from_clouds_and_a_complete_snapshot(mapper):
    client = mapper
    tiles, lock = [], threading.Lock()

    def on_tile(msg, key, ns):
        with lock:
            tiles.append((key, msg))

    client.subscribe(m.EdfTile, on_tile)
    pub = client.publisher(m.DepthCloud, reliable_block=True)
    assert pub.wait_for_subscribers(5)
    client.session.put(client.keys.depth, b"\x91\x01")            # garbage: dropped and counted
    clouds = _clouds(30)
    stamps = {}
    for c in clouds:
        stamps[c.seq] = pub.send(c)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        with lock:
            done = any(t.depth_seq == clouds[-1].seq for _, t in tiles)
        if done:
            break
        time.sleep(0.05)
    time.sleep(0.3)
    assert tiles, "the course's floor and gates must produce tiles"
    for key, t in tiles:
        assert key == client.keys.key(t.key_suffix)
        assert t.depth_stamp_ns == stamps[t.depth_seq] and t.stamp_ns >= t.depth_stamp_ns
    # Snapshot: exactly one reply per tile index, each the newest version seen on the stream.
    newest = {}
    for _, t in tiles:
        if t.index not in newest or t.version > newest[t.index].version:
            newest[t.index] = t
    replies = client.get(client.keys.edf_all, timeout=10.0)
    snap = {}
    for r in replies:
        t = m.decode(m.EdfTile, r.ok.payload.to_bytes())
        assert t.index not in snap
        snap[t.index] = t
    assert set(snap) == set(newest)
    assert all(snap[i].version == newest[i].version for i in snap)
    # The tiles describe the world: something near the floor is closer than d_max.
    edf = TiledEdf(TileLayout(snap_any(snap).resolution, snap_any(snap).tile_size), d_max=snap_any(snap).d_max)
    for t in snap.values():
        edf.apply(t.to_edf_wire())
    d, _ = edf.query(np.array([[6.0, 3.2, 0.02]]))
    assert d[0] < snap_any(snap).d_max


def snap_any(snap):
    return next(iter(snap.values()))
