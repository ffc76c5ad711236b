"""Operator node on a loopback bus with a scripted planner: pilot clicks become click +
guidance messages and replan queries; replies are recorded (and republished) with the
click -> reply latency; replayed clicks are re-issued at their sim times; garbage is dropped."""
from __future__ import annotations

import argparse
import json
import threading
import time

import numpy as np
import pytest

from common import messages as m
from common import transport as tr
from common.reference import build_reference
from common.scenario import load_scenario
from services.operator import node as operator_node
from services.sim.config import SimConfig
from services.sim.core import SimCore
from services.sim.node import to_fpv_msg

pytestmark = pytest.mark.timeout(120)
SCENARIO = "services/sim/scenarios/short_course_changed.toml"


@pytest.fixture
def operator(tmp_path):
    made = []

    def start(pilot, *extra):
        ep, ns = tr.loopback_endpoint(), "to"
        p = argparse.ArgumentParser()
        operator_node.add_arguments(p)
        args = p.parse_args(["--scenario", SCENARIO, "--pilot", pilot, "--listen", ep, "--ns", ns,
                             "--session-out", str(tmp_path / "session.json"), *extra])
        shutdown = tr.Shutdown(install=False)
        th = threading.Thread(target=operator_node.run, args=(args,), kwargs={"shutdown": shutdown}, daemon=True)
        th.start()
        client = tr.Bus.open(tr.TransportConfig(mode="peer", connect=(ep,), ns=ns), "client")
        assert not tr.wait_for_services(client.session, ns, {"operator"}, timeout=20.0)
        made.append((shutdown, th, client))
        return client

    yield start
    for shutdown, th, client in made:
        client.close()
        shutdown.request("test over")
        th.join(20)
        assert not th.is_alive()


class Recorder:
    def __init__(self, client):
        self.lock = threading.Lock()
        self.got = {"click": [], "guidance": [], "request": [], "reply": [], "metrics": []}
        client.subscribe(m.Click, self._keep("click"))
        client.subscribe(m.Guidance, self._keep("guidance"))
        client.subscribe(m.ReplanRequest, self._keep("request"), key=client.keys.operator_request)
        client.subscribe(m.ReplanReply, self._keep("reply"), key=client.keys.operator_reply)
        client.subscribe(m.Metrics, self._keep("metrics"))
        self.queries = []

        def serve(query):
            req = m.decode(m.ReplanRequest, query.payload.to_bytes())
            with self.lock:
                self.queries.append(req)
            query.reply(client.keys.replan, m.encode(m.ReplanReply(seq=req.seq, status=m.ReplanStatus.OK,
                                                                   iterations=3, opt_ms=2.0)))

        client.queryable(client.keys.replan, serve)

    def _keep(self, name):
        def cb(msg, key, ns):
            with self.lock:
                self.got[name].append(msg)
        return cb


def _fly(client, seconds, garbage=False):
    """Publish FPV frames and states of a sim flying the reference for ``seconds`` sim s."""
    scenario = load_scenario(SCENARIO)
    core = SimCore(scenario, SimConfig(fpv_width=320, fpv_height=240))
    core.set_trajectory(build_reference(scenario))
    pub_f = client.publisher(m.FpvFrame, reliable_block=True)
    pub_s = client.publisher(m.State, reliable_block=True)
    assert pub_f.wait_for_subscribers(5)
    if garbage:
        client.session.put(client.keys.fpv, b"\x00\x01")
        client.session.put(client.keys.state, m.encode_map({"t": "x"}))
    seq = 0
    while core.t < seconds:
        core.step(0.02)
        pub_s.send(m.State.of(core.state(), seq))
        seq += 1
        if core.fpv_due():
            pub_f.send(to_fpv_msg(core.fpv_frame()))
        time.sleep(0.004)


def _wait(pred, timeout=10.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not pred():
        time.sleep(0.05)
    return pred()


def test_synthetic_clicks_become_guidance_queries_and_recorded_replies(operator, tmp_path):
    client = operator("synthetic")
    rec = Recorder(client)
    _fly(client, 5.0, garbage=True)
    assert _wait(lambda: len(rec.got["reply"]) >= 3 and len(rec.got["reply"]) == len(rec.got["request"]), 20)

    def latencies():
        with rec.lock:
            return [x for mm in rec.got["metrics"] for x in mm.latency_ms.get("click_to_reply", [])]

    assert _wait(lambda: len(latencies()) >= len(rec.got["reply"]), 10)   # metrics flush every second
    g = rec.got
    assert len(g["click"]) >= 3 and all(c.source is m.ClickSource.SYNTHETIC for c in g["click"])
    # Every click that made guidance was asked of the planner, with the same seq chain.
    assert [q.click_seq for q in rec.queries] == [x.click_seq for x in g["guidance"]]
    assert [q.seq for q in rec.queries] == [r.seq for r in g["request"]] == sorted(r.seq for r in g["reply"])
    assert all(q.guidance is not None and np.all(np.isfinite(q.guidance)) for q in rec.queries)
    lat = latencies()
    assert len(lat) == len(g["reply"]) and all(x > 0 for x in lat)


def test_replayed_clicks_are_reissued_at_their_sim_times(operator, tmp_path):
    clicks = [{"t": 0.5, "u": 0.5, "v": 0.5, "seq": 0}, {"t": 1.5, "u": 0.6, "v": 0.4, "seq": 1},
              {"t": 9.0, "u": 0.5, "v": 0.5, "seq": 2}]
    path = tmp_path / "clicks.json"
    path.write_text(json.dumps({"clicks": clicks}))
    client = operator(f"replay:{path}")
    rec = Recorder(client)
    _fly(client, 2.5)
    assert _wait(lambda: len(rec.got["reply"]) == 2)
    time.sleep(0.3)
    got = rec.got["click"]
    assert [c.seq for c in got] == [0, 1]          # the third one is due later than the flight
    assert all(c.source is m.ClickSource.REPLAY for c in got)
    assert [c.u for c in got] == [0.5, 0.6]
    assert all(c.t >= want["t"] for c, want in zip(got, clicks))


def test_console_pilot_serves_the_page_and_turns_browser_clicks_into_queries(operator):
    import asyncio

    import aiohttp

    port = tr.free_port()
    client = operator("console", "--console-port", str(port))
    rec = Recorder(client)
    _fly(client, 0.5)

    async def browse():
        async with aiohttp.ClientSession() as http:
            async with http.get(f"http://127.0.0.1:{port}/") as resp:
                assert resp.status == 200
            async with http.ws_connect(f"http://127.0.0.1:{port}/ws") as ws:
                frame_seq = None
                for _ in range(50):
                    msg = await asyncio.wait_for(ws.receive(), 5)
                    if msg.type == aiohttp.WSMsgType.BINARY:
                        from services.operator.console.protocol import decode_frame

                        frame_seq = decode_frame(msg.data)[0]["seq"]
                        break
                assert frame_seq is not None
                await ws.send_str(json.dumps({"type": "click", "u": 0.5, "v": 0.5, "frame_seq": frame_seq}))
                await asyncio.sleep(1.0)

    asyncio.run(browse())
    assert _wait(lambda: len(rec.got["reply"]) == 1)
    assert rec.got["click"][0].source is m.ClickSource.CONSOLE


def test_the_pilot_process_sees_what_the_lockstep_pilot_sees():
    """pilot_view (what PilotProcess sends its child) of a frame that went over the wire makes
    the synthetic pilot perceive the same speed and decide the same clicks as the sim's own
    frame does in lockstep -- before, the view had no pose, so the child never knew the speed."""
    from services.operator.pilot import SyntheticPilot

    scenario = load_scenario(SCENARIO)
    core = SimCore(scenario, SimConfig(fpv_width=320, fpv_height=240))
    core.set_trajectory(build_reference(scenario))
    lockstep = SyntheticPilot(3, n_gates=len(scenario.gates))
    child = SyntheticPilot(3, n_gates=len(scenario.gates))
    clicks = {"lockstep": [], "child": []}
    while core.t < 6.0:
        core.step(0.02)
        if core.fpv_due():
            frame = core.fpv_frame()
            wire = m.decode(m.FpvFrame, m.encode(to_fpv_msg(frame)))
            clicks["lockstep"] += lockstep.observe(frame)
            clicks["child"] += child.observe(operator_node.pilot_view(wire))
            assert child.speed == pytest.approx(lockstep.speed, rel=1e-6) if lockstep.speed else child.speed is None
    assert lockstep.speed and lockstep.speed > 1.0
    assert len(clicks["lockstep"]) >= 3
    key = lambda c: (round(c.t, 6), round(c.u, 4), round(c.v, 4), c.intent, c.gate)   # noqa: E731
    assert [key(c) for c in clicks["child"]] == [key(c) for c in clicks["lockstep"]]


@pytest.mark.parametrize("flag, item, config", [("--set", "guidance.t_pred=-1", "OperatorConfig"),
                                                ("--set", "nope=1", "OperatorConfig"),
                                                ("--pilot-set", "click_rate_hz=fast", "PilotConfig")])
def test_a_bad_operator_or_pilot_setting_is_refused_before_the_service_starts(capsys, flag, item, config):
    p = argparse.ArgumentParser()
    operator_node.add_arguments(p)
    args = p.parse_args(["--scenario", SCENARIO, "--listen", tr.loopback_endpoint(), "--ns", "tb", flag, item])
    assert operator_node.run(args, shutdown=tr.Shutdown(install=False)) == 2
    err = capsys.readouterr().err
    assert err.startswith("htp operator: ") and config in err and item.split("=")[0] in err


def test_operator_and_pilot_settings_reach_the_core_and_the_synthetic_pilot():
    from services.operator.config import operator_configs

    config, pilot = operator_configs("non_hg", ["guidance.edge_ray=0.02", "frame_ring=16"], ["pixel_noise_px=0"])
    assert config.mode == "non_hg" and config.guidance.edge_ray == 0.02 and config.frame_ring == 16
    assert operator_node.make_pilot("synthetic", 3, 5, pilot).config.pixel_noise_px == 0.0
    assert operator_node.make_pilot("synthetic", 3, 5).config.pixel_noise_px == 3.0     # the default
