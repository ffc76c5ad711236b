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


def _running_sim(rtf: str):
    """A sim node on a loopback bus at ``rtf`` (0 = as fast as it can), and a client bus;
    yields (client, thread) and stops both."""
    ep, ns = tr.loopback_endpoint(), "ts"
    p = argparse.ArgumentParser()
    sim_node.add_arguments(p)
    args = p.parse_args(["--scenario", SCENARIO, "--listen", ep, "--ns", ns, "--rtf", rtf, "--exit-on-finish",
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


@pytest.fixture
def sim():
    yield from _running_sim("0")


@pytest.fixture
def sim_real_time():
    yield from _running_sim("1")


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


def test_a_trajectory_with_a_switch_time_is_flown_from_then_not_before(sim_real_time):
    client, th = sim_real_time
    scenario = load_scenario(SCENARIO)
    ref = build_reference(scenario)
    states = []
    client.subscribe(m.State, lambda msg, k, ns: states.append(msg))
    pub = client.publisher(m.TrajectoryMsg, reliable_block=True)
    assert pub.wait_for_subscribers(5)
    pub.send(m.TrajectoryMsg(t=0.0, seq=0, trajectory=ref, reason=m.TrajectoryReason.INITIAL))
    assert _wait(lambda: states and states[-1].t > 1.0, 20)
    t_sent = states[-1].t
    t_apply = t_sent + 1.5
    up = ref.replace_ctrl(0, ref.ctrl + [0.0, 0.0, 1.0])      # the same course 1 m higher
    pub.send(m.TrajectoryMsg(t=t_sent, seq=1, trajectory=up, t_apply=t_apply))
    assert _wait(lambda: states[-1].t > t_apply + 1.5, 20)
    t = np.array([s.t for s in states])
    dz = np.array([s.p[2] for s in states]) - ref(t)[:, 2]
    before = (t > t_sent) & (t < t_apply)
    after = (t > t_apply + 1.0) & (t < t_apply + 1.5)
    assert before.sum() > 50 and after.sum() > 20
    assert np.abs(dz[before]).max() < 0.1        # the old course until the switch
    assert dz[after].min() > 0.6                 # the new one after it
