"""Sim node start / pause over Zenoh: ``--wait-start`` holds the clock until a start command,
a pause command freezes the clock and the vehicle (state and FPV keep coming), malformed
commands are rejected and counted."""
from __future__ import annotations

import argparse
import threading
import time

import msgpack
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


class _Seen:
    def __init__(self):
        self.lock = threading.Lock()
        self.states: list[m.State] = []
        self.fpv: list[m.FpvFrame] = []
        self.metrics: list[m.Metrics] = []

    def add(self, name):
        def cb(msg, key, ns):
            with self.lock:
                getattr(self, name).append(msg)
        return cb

    def since(self, name, n):
        with self.lock:
            return list(getattr(self, name)[n:])

    def count(self, name):
        with self.lock:
            return len(getattr(self, name))


@pytest.fixture
def held_sim():
    ep, ns = tr.loopback_endpoint(), "tcmd"
    p = argparse.ArgumentParser()
    sim_node.add_arguments(p)
    args = p.parse_args(["--scenario", SCENARIO, "--listen", ep, "--ns", ns, "--rtf", "1", "--wait-start",
                         "--set", "fpv_width=160", "--set", "fpv_height=120"])
    shutdown = tr.Shutdown(install=False)
    th = threading.Thread(target=sim_node.run, args=(args,), kwargs={"shutdown": shutdown}, daemon=True)
    th.start()
    client = tr.Bus.open(tr.TransportConfig(mode="peer", connect=(ep,), ns=ns), "client")
    assert not tr.wait_for_services(client.session, ns, {"sim"}, timeout=20.0)
    seen = _Seen()
    client.subscribe(m.State, seen.add("states"))
    client.subscribe(m.FpvFrame, seen.add("fpv"))
    client.subscribe(m.Metrics, seen.add("metrics"))
    pub = client.publisher(m.TrajectoryMsg, reliable_block=True)
    assert pub.wait_for_subscribers(5)
    pub.send(m.TrajectoryMsg(t=0.0, seq=0, trajectory=build_reference(load_scenario(SCENARIO)),
                             reason=m.TrajectoryReason.INITIAL))
    yield client, th, seen
    client.close()
    shutdown.request("test over")
    th.join(20)
    assert not th.is_alive()


def _held_for(seen: _Seen, wall_s: float) -> list[m.State]:
    """The states published over the next ``wall_s`` wall seconds."""
    n = seen.count("states")
    time.sleep(wall_s)
    return seen.since("states", n)


def _assert_frozen(states: list[m.State]) -> None:
    assert len(states) >= 3, "a held sim keeps publishing its state"
    t = np.array([s.t for s in states])
    p = np.array([s.p for s in states])
    assert np.all(t == t[0]), f"sim time advanced while paused: {t.min()} .. {t.max()}"
    assert np.all(p == p[0]), "the vehicle moved while paused"
    assert [s.seq for s in states] == list(range(states[0].seq, states[0].seq + len(states)))


def test_start_and_pause_commands_hold_and_release_the_clock(held_sim):
    client, th, seen = held_sim
    assert _wait(lambda: seen.count("states") >= 3 and seen.count("fpv") >= 1, 20), "held sim publishes state + fpv"
    held = _held_for(seen, 0.6)
    _assert_frozen(held)
    assert held[0].t == 0.0, "--wait-start holds the clock at zero"
    n_fpv = seen.count("fpv")
    time.sleep(0.4)
    assert seen.count("fpv") > n_fpv, "FPV keeps coming while held"

    cmd = client.publisher(m.Command, reliable_block=True)
    assert cmd.wait_for_subscribers(5)
    cmd.send(m.Command(t=0.0, seq=0, name=m.CommandName.START))
    assert _wait(lambda: seen.since("states", -1)[0].t > 0.3, 20), "start runs the clock"
    running = _held_for(seen, 0.3)
    assert np.all(np.diff([s.t for s in running]) > 0)

    cmd.send(m.Command(t=running[-1].t, seq=1, name=m.CommandName.PAUSE))
    # wait until the pause took effect: two states 0.2 wall s apart with the same time
    def stopped():
        a = seen.since("states", -1)[0].t
        time.sleep(0.2)
        return seen.since("states", -1)[0].t == a
    assert _wait(stopped, 10), "pause holds the clock"
    paused = _held_for(seen, 0.8)
    _assert_frozen(paused)
    t_pause = paused[0].t
    assert t_pause >= running[-1].t

    cmd.send(m.Command(t=t_pause, seq=2, name=m.CommandName.START))
    assert _wait(lambda: seen.since("states", -1)[0].t > t_pause + 0.2, 20), "start resumes the clock"
    resumed = _held_for(seen, 0.3)
    t = np.array([s.t for s in resumed])
    # resumes where it stopped, one step at a time (no catch-up jump for the paused wall time)
    assert np.all(np.diff(t) > 0) and np.allclose(np.diff(t), 0.01, atol=1e-6)
    assert th.is_alive()


def test_malformed_commands_are_rejected_and_counted(held_sim):
    client, th, seen = held_sim
    assert _wait(lambda: seen.count("states") >= 1, 20)
    key = client.keys.of(m.Command)
    good = m.Command(t=0.0, seq=0, name=m.CommandName.START, stamp_ns=1).to_wire()
    bad = [b"\x00garbage", b"", msgpack.packb([1, 2]), msgpack.packb({**good, "name": "launch"}),
           msgpack.packb({**good, "name": None}), msgpack.packb({k: v for k, v in good.items() if k != "name"}),
           msgpack.packb({**good, "seq": "one"})]
    time.sleep(0.3)
    for payload in bad:
        client.session.put(key, payload)
    # none of them started the clock, and the sim is still up and publishing
    held = _held_for(seen, 0.8)
    _assert_frozen(held)
    assert held[0].t == 0.0 and th.is_alive()

    def rejected():
        ms = seen.since("metrics", 0)
        return max((x.counters.get("rejected/Command", 0) for x in ms if x.service == "sim"), default=0)
    # the empty payload may be dropped before the subscriber; every other one is counted
    assert _wait(lambda: rejected() >= len(bad) - 1, 10), rejected()
    # a good one still works afterwards
    client.session.put(key, m.encode(m.Command(t=0.0, seq=1, name=m.CommandName.START)))
    assert _wait(lambda: seen.since("states", -1)[0].t > 0.2, 20)
