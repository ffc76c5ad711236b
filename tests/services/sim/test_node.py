"""Sim node on a loopback bus: waits for a trajectory, then publishes state / depth / fpv /
events with consistent sequence numbers and rates, applies new trajectories, survives garbage."""
from __future__ import annotations

import argparse
import threading
import time

import numpy as np
import pytest

from common import messages as m
from common import transport as tr
from common.reference import build_reference
from common.scenario import load_scenario
from services.sim import node as sim_node

pytestmark = pytest.mark.timeout(120)
SCENARIO = "services/sim/scenarios/short_course_changed.toml"


def _wait(pred, timeout):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not pred():
        time.sleep(0.02)
    return pred()


@pytest.fixture
def sim():
    ep, ns = tr.loopback_endpoint(), "ts"
    p = argparse.ArgumentParser()
    sim_node.add_arguments(p)
    args = p.parse_args(["--scenario", SCENARIO, "--listen", ep, "--ns", ns, "--rtf", "0", "--exit-on-finish",
                         "--linger", "0.2", "--set", "fpv_width=160", "--set", "fpv_height=120"])
    shutdown = tr.Shutdown(install=False)
    th = threading.Thread(target=sim_node.run, args=(args,), kwargs={"shutdown": shutdown}, daemon=True)
    th.start()
    client = tr.Bus.open(tr.TransportConfig(mode="peer", connect=(ep,), ns=ns), "client")
    assert not tr.wait_for_services(client.session, ns, {"sim"}, timeout=20.0)
    yield client, th
    client.close()
    shutdown.request("test over")
    th.join(20)
    assert not th.is_alive()


def test_sim_flies_the_reference_and_publishes_every_stream(sim):
    client, th = sim
    got = {k: [] for k in ("state", "depth", "fpv", "event", "metrics")}
    lock = threading.Lock()

    def keep(name):
        def cb(msg, key, ns):
            with lock:
                got[name].append(msg)
        return cb

    client.subscribe(m.State, keep("state"))
    client.subscribe(m.DepthCloud, keep("depth"))
    client.subscribe(m.FpvFrame, keep("fpv"))
    client.subscribe(m.Event, keep("event"))
    client.subscribe(m.Metrics, keep("metrics"))
    time.sleep(0.5)
    assert not got["state"], "the clock must wait for a first trajectory"
    # Garbage on the trajectory key is dropped, not fatal.
    client.session.put(client.keys.trajectory, b"\x00garbage")
    scenario = load_scenario(SCENARIO)
    pub = client.publisher(m.TrajectoryMsg, reliable_block=True)
    assert pub.wait_for_subscribers(5)
    pub.send(m.TrajectoryMsg(t=0.0, seq=0, trajectory=build_reference(scenario), reason=m.TrajectoryReason.INITIAL,
                             trigger_stamp_ns=time.time_ns()))
    th.join(90)   # --exit-on-finish: the thread ends after a terminal event
    assert not th.is_alive()
    time.sleep(0.3)
    states = got["state"]
    assert [s.seq for s in states] == list(range(len(states)))
    t = np.array([s.t for s in states])
    assert np.all(np.diff(t) > 0) and np.allclose(np.diff(t), 0.01, atol=1e-6)
    span = t[-1] - t[0]
    assert abs(len(got["depth"]) - span * 20) <= 2
    # FPV frames are newest-only (congestion control drop): some may be skipped, never extra.
    assert 0 < len(got["fpv"]) <= span * 15 + 2
    assert [f.seq for f in got["fpv"]] == sorted({f.seq for f in got["fpv"]})
    assert all(d.camera is not None and d.points.shape[1] == 3 for d in got["depth"])
    f = got["fpv"][-1]
    assert (f.width, f.height) == (160, 120) and f.object_ids.shape == (120, 160) and f.rgb().shape == (120, 160, 3)
    kinds = [e.kind for e in got["event"]]
    assert kinds[-1] in (m.EventKind.FINISHED, m.EventKind.TIMEOUT, m.EventKind.OUT_OF_BOUNDS)
    assert m.EventKind.GATE_PASSED in kinds
    applied = [a for mm in got["metrics"] for a in mm.applied]
    assert applied and applied[0][0] == 0
    lat = [x for mm in got["metrics"] for x in mm.latency_ms.get("replan_to_applied", [])]
    assert lat and all(x >= 0 for x in lat)


def test_a_sim_that_joins_late_asks_the_planner_for_the_current_trajectory(sim):
    client, th = sim
    scenario = load_scenario(SCENARIO)
    current = m.TrajectoryMsg(t=0.0, seq=4, trajectory=build_reference(scenario), reason=m.TrajectoryReason.GUIDANCE,
                              trigger_stamp_ns=1)
    asked = []

    def serve(query):
        asked.append(time.monotonic())
        query.reply(client.keys.key("planner/current"), m.encode(current))

    states = []
    client.subscribe(m.State, lambda msg, k, ns: states.append(msg.t))
    client.queryable(client.keys.key("planner/current"), serve)
    th.join(90)      # no trajectory is ever published: the sim flies the one it asked for
    assert not th.is_alive() and asked and states
