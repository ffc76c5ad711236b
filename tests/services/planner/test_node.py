"""Planner node on a real loopback bus with a scripted core: validation replies, busy when
the bounded queue is full, optimization on the worker thread only, published trajectories
and logs, own obstacle replans, and a planner that keeps serving after garbage."""
from __future__ import annotations

import argparse
import re
import threading
import time
from types import SimpleNamespace

import msgpack
import numpy as np
import pytest

from common import messages as m
from common import transport as tr
from common.bspline import UniformBSpline
from services.planner import node as planner_node
from services.planner.config import PlannerConfig

pytestmark = pytest.mark.timeout(60)
SCENARIO = "services/sim/scenarios/short_course_changed.toml"


class ScriptedCore:
    """Stands in for PlannerCore (same methods the node calls): records the threads it
    runs on, sleeps ``delay`` s per replan."""

    def __init__(self, delay=0.0):
        self.delay = delay
        self.config = PlannerConfig()
        self.trajectory = UniformBSpline(0.0, 0.5, np.column_stack([np.linspace(3, 30, 26), np.full(26, 3.0),
                                                                    np.full(26, 1.5)]))
        self.threads = set()
        self.states = 0
        self.edf = None
        self.obstacle = False
        self.replans = []
        self.origins = []
        self.started = threading.Event()
        self.obstacle_s = 0.0      # s an obstacle replan takes unless interrupted
        self.auto_calls = []       # monotonic times of the obstacle replans begun

    @property
    def tiles(self):
        return 0 if self.edf is None else self.edf.n_tiles

    def set_state(self, t, p, v):
        self.states += 1

    def set_edf(self, edf):
        self.edf = edf

    def auto_replan(self, interrupt=None):
        if not self.obstacle:
            return None
        self.obstacle = False
        self.auto_calls.append(time.monotonic())
        end = time.monotonic() + self.obstacle_s
        while time.monotonic() < end:      # a long obstacle replan that gives way to a request
            if interrupt is not None and interrupt():
                self.obstacle = True        # still there: the node must check again
                return SimpleNamespace(status="infeasible", trajectory=None, segment=None, iterations=3,
                                       evaluations=3, opt_ms=1.0, costs={}, message="interrupted",
                                       result=SimpleNamespace(interrupted=True))
            time.sleep(0.005)
        return self.handle_replan("htp", None, None, trigger="obstacle")

    def handle_replan(self, mode, guidance=None, t_request=None, trigger="request", guidance_origin=None):
        self.threads.add(threading.current_thread().name)
        self.origins.append(None if guidance_origin is None else np.asarray(guidance_origin).tolist())
        self.started.set()
        time.sleep(self.delay)
        self.replans.append((mode, None if guidance is None else np.asarray(guidance).tolist(), t_request))
        self.trajectory = UniformBSpline(self.trajectory.t0, self.trajectory.dt, self.trajectory.ctrl + 0.01)
        # a guidance point comes back moved, as ReplanConfig.on_gate re-cuts one
        used = None if guidance is None else np.asarray(guidance, dtype=float) + [0.0, 0.5, 0.0]
        return SimpleNamespace(status="ok", trajectory=self.trajectory, segment=(3, 8), iterations=5, evaluations=9,
                               opt_ms=1.5, costs={"total": 1.0, "hg": float("nan")},
                               result=SimpleNamespace(interrupted=False, guidance=used))


def _args(ep, ns, queue=2, check_period=0.02):
    p = argparse.ArgumentParser()
    planner_node.add_arguments(p)
    return p.parse_args(["--scenario", SCENARIO, "--listen", ep, "--ns", ns, "--queue", str(queue),
                         "--check-period", str(check_period)])


@pytest.fixture
def planner():
    """A planner node (scripted core) in a thread, and a client bus connected to it."""
    made = []

    def start(delay=0.0, queue=2, check_period=0.02):
        ep, ns = tr.loopback_endpoint(), "tp"
        core = ScriptedCore(delay)
        shutdown = tr.Shutdown(install=False)
        th = threading.Thread(target=planner_node.run, args=(_args(ep, ns, queue, check_period),),
                              kwargs={"core_factory": lambda sc, a: core, "shutdown": shutdown},
                              name="planner-main", daemon=True)
        th.start()
        client = tr.Bus.open(tr.TransportConfig(mode="peer", connect=(ep,), ns=ns), "client")
        assert not tr.wait_for_services(client.session, ns, {"planner"}, timeout=10.0)
        made.append((shutdown, th, client))
        return core, client

    start.made = made
    yield start
    for shutdown, th, client in made:
        client.close()
        shutdown.request("test over")
        th.join(10.0)
        assert not th.is_alive()


def _state(t=1.0):
    return m.State(t=t, p=np.array([5.0, 3.0, 1.5]), v=np.array([4.0, 0, 0]), a=np.zeros(3),
                   q=np.array([1.0, 0, 0, 0]), w=np.zeros(3))


def _tile():
    return m.EdfTile(t=1.0, index=(0, 0, 0), version=1, resolution=0.05, tile_size=4, origin=(0.0, 0.0, 0.0),
                     d_max=1.0, codes=np.full((4, 4, 4), 65535, np.uint16))


def _ask(client, payload, timeout=10.0):
    replies = client.get(client.keys.replan, payload, timeout=timeout)
    assert len(replies) == 1
    r = replies[0]
    if r.ok is not None:
        return "ok", m.decode(m.ReplanReply, r.ok.payload.to_bytes())
    return "err", msgpack.unpackb(r.err.payload.to_bytes())


def _feed(client, core):
    pub_s = client.publisher(m.State, reliable_block=True)
    pub_s.wait_for_subscribers()
    pub_s.send(_state())
    client.put(client.keys.edf_tile(0, 0, 0), _tile())
    deadline = time.monotonic() + 5
    while (core.states == 0 or core.tiles == 0) and time.monotonic() < deadline:
        time.sleep(0.02)
    assert core.states and core.tiles


def _ask_until(client, seq, done, timeout=10.0):
    """Ask (same seq) until ``done(reply)``: the node takes a published input a moment later."""
    deadline = time.monotonic() + timeout
    while True:
        kind, reply = _ask(client, _req(seq))
        if done(reply) or time.monotonic() > deadline:
            return reply
        time.sleep(0.05)


def _req(seq, guidance=(10.0, 3.0, 1.5), mode="htp", origin=None):
    return m.encode(m.ReplanRequest(seq=seq, mode=mode, guidance=None if guidance is None else np.array(guidance),
                                    guidance_origin=None if origin is None else np.array(origin)))


MALFORMED = [
    (b"", "malformed"),
    (b"\xc1\xc1", "malformed"),
    (msgpack.packb([1, 2]), "malformed"),
    (msgpack.packb({"seq": 1, "mode": "htp"}), "missing_key"),
    (msgpack.packb({"seq": "1", "stamp_ns": 1, "mode": "htp"}), "wrong_type"),
    (msgpack.packb({"seq": 1, "stamp_ns": 1, "mode": "warp"}), "out_of_range"),
    (msgpack.packb({"seq": 1, "stamp_ns": 1, "mode": "htp", "guidance": [float("nan"), 1.0, 1.0]}), "not_finite"),
    (msgpack.packb({"seq": 1, "stamp_ns": 1, "mode": "htp", "guidance": [500.0, 1.0, 1.0]}), "out_of_range"),
    (msgpack.packb({"seq": 1, "stamp_ns": 1, "mode": "htp", "guidance": [1.0, 1.0]}), "wrong_type"),
]


def test_malformed_requests_get_error_replies_and_the_planner_keeps_serving(planner):
    core, client = planner()
    _feed(client, core)
    for payload, code in MALFORMED:
        kind, body = _ask(client, payload)
        assert kind == "err" and body["error"] == code, (payload, body)
        assert body["message"]
    kind, reply = _ask(client, _req(7))
    assert kind == "ok" and reply.seq == 7 and reply.status is m.ReplanStatus.OK
    assert reply.trajectory is not None and reply.segment == (3, 8) and "hg" not in reply.costs
    assert len(core.replans) == 1


def test_no_state_then_no_map_then_ok(planner):
    core, client = planner()
    kind, reply = _ask(client, _req(1))
    assert kind == "ok" and reply.status is m.ReplanStatus.NO_STATE
    pub_s = client.publisher(m.State, reliable_block=True)
    pub_s.wait_for_subscribers()
    pub_s.send(_state())
    reply = _ask_until(client, 2, lambda r: r.status is not m.ReplanStatus.NO_STATE)
    assert reply.status is m.ReplanStatus.NO_MAP
    client.put(client.keys.edf_tile(0, 0, 0), _tile())
    reply = _ask_until(client, 3, lambda r: r.status is not m.ReplanStatus.NO_MAP)
    assert reply.status is m.ReplanStatus.OK
    assert core.replans == [("htp", [10.0, 3.0, 1.5], None)]


def test_busy_for_the_displaced_request_when_the_queue_is_full_and_optimization_never_on_a_zenoh_thread(planner):
    core, client = planner(delay=1.0, queue=1)
    _feed(client, core)
    results = {}

    def ask(seq):
        results[seq] = _ask(client, _req(seq))

    threads = [threading.Thread(target=ask, args=(i,)) for i in range(4)]
    threads[0].start()
    assert core.started.wait(10)          # request 0 is being optimized ...
    for th in threads[1:]:                # ... while 1, 2 and 3 arrive one after the other
        th.start()
        time.sleep(0.1)
    for th in threads:
        th.join(20)
    status = {seq: r.status.value for seq, (kind, r) in results.items()}
    # 0 runs; each newer request displaces the one waiting in the queue of 1: the newest wins
    assert status == {0: "ok", 1: "busy", 2: "busy", 3: "ok"}, status
    assert core.threads == {"planner-main"}


def test_publishes_initial_trajectory_then_replans_and_logs(planner):
    core, client = planner()
    trajs, logs = [], []
    client.subscribe(m.TrajectoryMsg, lambda msg, k, ns: trajs.append(msg))
    client.subscribe(m.PlannerLog, lambda msg, k, ns: logs.append(msg))
    deadline = time.monotonic() + 5
    while not trajs and time.monotonic() < deadline:
        time.sleep(0.05)
    assert trajs and trajs[0].reason is m.TrajectoryReason.INITIAL
    _feed(client, core)
    _ask(client, _req(4, origin=(6.0, 3.0, 1.5)))
    core.obstacle = True
    deadline = time.monotonic() + 5
    while len(logs) < 2 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert [(lg.reason, lg.status, lg.request_seq) for lg in logs] == [("guidance", "ok", 4), ("obstacle", "ok", None)]
    assert core.origins[0] == [6.0, 3.0, 1.5]         # the click ray's camera reaches the core
    # the log keeps the request's point and, apart, the one the optimizer pulled to
    assert np.allclose(logs[0].hg_point, logs[0].guidance + [0.0, 0.5, 0.0]) and logs[1].hg_point is None
    guided = [t for t in trajs if t.reason is m.TrajectoryReason.GUIDANCE]
    assert len(guided) == 1 and guided[0].replan_seq == 4 and guided[0].trigger_stamp_ns > 0
    assert logs[0].trajectory_seq == guided[0].seq
    assert any(t.reason is m.TrajectoryReason.OBSTACLE for t in trajs)


def test_new_tiles_trigger_the_obstacle_check_without_waiting_for_the_period(planner):
    # a 30 s check period: only the arrival of a tile can make the node look again in time
    core, client = planner(check_period=30.0)
    logs = []
    client.subscribe(m.PlannerLog, lambda msg, k, ns: logs.append(msg))
    _feed(client, core)          # the first check runs now (nothing there) ...
    time.sleep(0.3)
    core.obstacle = True         # ... then an obstacle: the next periodic check is 30 s away
    time.sleep(0.5)
    assert logs == []
    client.put(client.keys.edf_tile(0, 0, 0), _tile())
    deadline = time.monotonic() + 5
    while not logs and time.monotonic() < deadline:
        time.sleep(0.02)
    assert [(lg.reason, lg.status) for lg in logs] == [("obstacle", "ok")]


def _start_obstacle_replan(client, core) -> None:
    """Give the node a state and a map, then an obstacle: a tile brings the check forward, and
    the scripted obstacle replan (``core.obstacle_s`` long) is running when this returns."""
    _feed(client, core)
    time.sleep(0.3)
    core.obstacle = True
    client.put(client.keys.edf_tile(0, 0, 0), _tile())
    deadline = time.monotonic() + 5
    while not core.auto_calls and time.monotonic() < deadline:
        time.sleep(0.01)
    assert core.auto_calls, "the obstacle replan did not start"


def test_a_request_interrupts_a_running_obstacle_replan_which_is_checked_again_right_after(planner):
    # a 30 s check period and a 10 s obstacle replan: only the interrupt serves the click in
    # time, and only the re-check it schedules brings the obstacle replan back soon (the bounds,
    # half the replan's time, leave room for a loaded machine: once 2.5 s of a 5 s replan were not)
    core, client = planner(check_period=30.0)
    core.obstacle_s = 10.0
    logs = []
    client.subscribe(m.PlannerLog, lambda msg, k, ns: logs.append(msg))
    _start_obstacle_replan(client, core)
    t0 = time.monotonic()
    kind, reply = _ask(client, _req(7))
    assert kind == "ok" and reply.status.value == "ok", (kind, reply)
    assert time.monotonic() - t0 < 5.0
    deadline = time.monotonic() + 8
    while len(core.auto_calls) < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert len(core.auto_calls) >= 2 and core.auto_calls[1] - t0 < 5.0, [c - t0 for c in core.auto_calls]
    assert ("obstacle", "infeasible") in [(lg.reason, lg.status) for lg in logs]
    assert ("guidance", "ok") in [(lg.reason, lg.status) for lg in logs]


def test_a_shutdown_cuts_a_running_obstacle_replan_short_and_publishes_nothing_after(planner):
    core, client = planner(check_period=30.0)
    core.obstacle_s = 30.0
    trajectories = []
    client.subscribe(m.TrajectoryMsg, lambda msg, k, ns: trajectories.append(msg))
    _start_obstacle_replan(client, core)
    shutdown, th, _ = planner.made[-1]
    published = len(trajectories)
    t0 = time.monotonic()
    shutdown.request("test")
    th.join(10.0)
    assert not th.is_alive() and time.monotonic() - t0 < 5.0      # not the replan's 30 s
    time.sleep(0.2)
    assert len(trajectories) == published


def _offline_node(sent: list | None = None, core=None) -> planner_node.PlannerNode:
    """A PlannerNode on a ScriptedCore with no bus behind it; what it publishes is appended
    to ``sent`` (the message objects), if given."""
    class _Pub:
        def send(self, msg, *a, **k):
            if sent is not None:
                sent.append(msg)

    bus = SimpleNamespace(publisher=lambda *a, **k: _Pub(), keys=SimpleNamespace(replan="htp/t/planner/replan"))
    metrics = SimpleNamespace(count=lambda *a, **k: None, latency=lambda *a, **k: None, t=None)
    return planner_node.PlannerNode(core or ScriptedCore(), bus, metrics, SimpleNamespace())


def _free_tile(index, t=1.0, d_max=1.0) -> m.EdfTile:
    """An all-free 4^3 tile (every code at d_max)."""
    return m.EdfTile(t=t, index=index, version=1, resolution=0.05, tile_size=4, origin=(0.0, 0.0, 0.0),
                     d_max=d_max, codes=np.full((4, 4, 4), 65535, np.uint16))


def test_a_waiting_request_goes_before_the_tiles_not_yet_applied():
    """_apply_inputs stops between tiles when a request waits (and a map exists): the rest go
    back to the front of the inbox, in order, for after the request."""
    node = _offline_node()
    tiles = [_free_tile((i, 0, 0)) for i in range(3)]
    node.tiles = list(tiles)
    node.jobs.append(planner_node._Job(None, None, 0))
    assert node._apply_inputs() == 3 and node.tiles == []        # no map yet: the request needs them
    later = [_free_tile((i, 1, 0), t=2.0) for i in range(3)]
    node.tiles = list(later)
    assert node._apply_inputs() == 0 and node.tiles == later      # a map and a waiting request: later
    node.jobs.clear()
    assert node._apply_inputs() == 3 and node.tiles == []


def test_while_the_core_brakes_a_request_is_answered_busy_at_once_and_logged(planner):
    # the worker is held for 3 s by an obstacle replan; a braking core refuses requests, and
    # the node says so from its zenoh thread instead of queueing the request behind that
    core, client = planner(check_period=30.0)
    core.obstacle_s = 3.0
    core.refuses_requests = lambda: True
    logs = []
    client.subscribe(m.PlannerLog, lambda msg, k, ns: logs.append(msg))
    _start_obstacle_replan(client, core)
    t0 = time.monotonic()
    kind, reply = _ask(client, _req(9))
    assert kind == "ok" and reply.status.value == "busy" and time.monotonic() - t0 < 1.0
    deadline = time.monotonic() + 5
    while not any(lg.request_seq == 9 for lg in logs) and time.monotonic() < deadline:
        time.sleep(0.02)
    entry = next(lg for lg in logs if lg.request_seq == 9)
    assert entry.status == "busy" and "braking" in entry.message
    assert len(core.auto_calls) == 1          # the obstacle replan was not interrupted for it


@pytest.mark.parametrize("d_max, warned", [(0.3, True), (0.6, False)])
def test_a_map_truncated_below_what_the_planner_reads_is_named_in_the_log(caplog, d_max, warned):
    """The cost and the check read distances up to epsilon + margin + a voxel (0.56 m by
    default): a mapper run with a shorter --d-max would hide obstacles from both."""
    node = _offline_node()
    node.tiles = [_free_tile((0, 0, 0), d_max=d_max)]
    with caplog.at_level("WARNING", logger=planner_node.log.name):
        assert node._apply_inputs() == 1
    assert any("truncated at d_max" in r.getMessage() for r in caplog.records) == warned


def test_a_slow_request_is_logged_with_what_the_worker_spent_its_wait_on():
    """_trail: the worker's steps overlapping the wait, each with its share, in order."""
    node = _offline_node()
    node._steps.clear()
    ms = 1_000_000
    for t, label in ((0, "inputs"), (10 * ms, "obstacle check"), (40 * ms, "inputs"), (41 * ms, "request")):
        node._steps.append((t, label))
    assert node._trail(5 * ms, 41 * ms) == "inputs 6.0 ms, obstacle check 30.0 ms"
    assert node._trail(45 * ms, 47 * ms) == "request 2.0 ms"
    node.doing = "publish"                       # setting the step notes it
    assert node._steps[-1][1] == "publish" and node.doing == "publish"


def test_a_request_is_answered_after_its_trajectory_goes_out_and_before_its_log_entry(caplog):
    """The vehicle gets the trajectory first, the person the reply next; the log entry (for
    recorders) waits for both.  A slow serve is logged with where its time went, and the
    worker's CPU share says whether it computed or waited (here it sleeps: a small share)."""
    sent = []

    class _Query:
        def reply(self, key, payload):
            sent.append(m.decode(m.ReplanReply, payload))

        def drop(self):
            sent.append("dropped")

    node = _offline_node(sent, ScriptedCore(delay=0.03))
    req = m.ReplanRequest(seq=7, stamp_ns=time.time_ns(), mode=m.ReplanMode.HTP, guidance=np.array([5.0, 3.0, 1.5]))
    with caplog.at_level("INFO", logger="htp.planner"):
        node._serve(planner_node._Job(req, _Query(), time.time_ns()))
    kinds = [type(x).__name__ if not isinstance(x, str) else x for x in sent]
    assert kinds == ["TrajectoryMsg", "ReplanReply", "dropped", "PlannerLog"]
    assert sent[1].seq == 7 and sent[1].status is m.ReplanStatus.OK and sent[3].request_seq == 7
    line = next(r.getMessage() for r in caplog.records if "request 7 served in" in r.getMessage())
    assert float(re.search(r"replan ([\d.]+) ms", line).group(1)) >= 30.0
    assert "trajectory published" in line and "reply sent" in line
    share = float(line.rsplit("(", 1)[1].split("%")[0])
    assert share < 50


def test_once_the_vehicle_flies_its_trajectory_is_sent_once_more_then_not_again():
    """The resend takes a zenoh session's one-time cost off the first click
    (planner_node.WARM_UP_RESEND_S); it is the same message, which the sim takes unchanged."""
    times = []

    class _Sent(list):
        def append(self, msg):
            times.append(time.monotonic())
            super().append(msg)

    sent = _Sent()
    node = _offline_node(sent)
    node.args = SimpleNamespace(check_period=0.02)
    shutdown = tr.Shutdown(install=False)
    th = threading.Thread(target=node.run, args=(shutdown,), daemon=True)
    th.start()
    try:
        assert _wait_for(lambda: len(sent) >= 1, 2.0)
        time.sleep(0.2)
        assert len(sent) == 1           # no state yet: the initial trajectory only (again after 1 s)
        node.on_state(_state(), "", time.time_ns())
        t_state = time.monotonic()
        time.sleep(0.5)
    finally:
        shutdown.request("test over")
        th.join(5)
    trajs = [(t, s) for t, s in zip(times, sent) if isinstance(s, m.TrajectoryMsg)]
    assert [s.reason for _, s in trajs] == [m.TrajectoryReason.INITIAL] * 2
    assert trajs[1][1] is trajs[0][1]                       # the same message, same seq
    assert trajs[1][0] - t_state == pytest.approx(planner_node.WARM_UP_RESEND_S, abs=0.04)


def _wait_for(pred, timeout):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not pred():
        time.sleep(0.01)
    return pred()
