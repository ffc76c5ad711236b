"""Recorded sessions: MCAP round trip (topics, times, payloads, metadata), the recorder on a
live bus with exact counts and exclusions, and typed decoding of recorded messages."""
from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from common import messages as m
from common import transport as tr
from common.recording import SessionWriter, read_metadata, read_session

pytestmark = pytest.mark.timeout(60)


def test_round_trip_keeps_order_times_payloads_and_metadata(tmp_path):
    path = tmp_path / "s.mcap"
    msgs_in = []
    with SessionWriter(path, {"scenario": "short_course_changed", "seed": 3}) as w:
        for i in range(50):
            key = "htp/uav0/operator/click" if i % 2 else "htp/uav0/sim/state"
            msg = (m.Click(t=i * 0.1, seq=i, u=0.5, v=0.5, source="replay") if i % 2 else
                   m.State(t=i * 0.1, p=np.ones(3), v=np.zeros(3), a=np.zeros(3), q=np.array([1.0, 0, 0, 0]),
                           w=np.zeros(3), seq=i))
            payload = m.encode(msg, stamp_ns=1_000 + i)
            w.write(key, payload, log_time_ns=2_000 + i)
            msgs_in.append((key, payload))
    out = list(read_session(path))
    assert [(r.key, r.payload) for r in out] == msgs_in
    assert [r.log_time_ns for r in out] == [2_000 + i for i in range(50)]
    assert [r.publish_time_ns for r in out] == [1_000 + i for i in range(50)]
    assert read_metadata(path) == {"scenario": "short_course_changed", "seed": "3"}
    clicks = list(read_session(path, ("operator/click",)))
    assert len(clicks) == 25 and all(isinstance(r.decode(), m.Click) for r in clicks)
    assert out[0].suffix() == "sim/state" and isinstance(out[0].decode(), m.State)


def test_pilot_loader_reads_the_clicks_of_a_session(tmp_path):
    from services.operator.pilot import ReplayPilot

    path = tmp_path / "s.mcap"
    with SessionWriter(path) as w:
        for i in range(3):
            w.write("htp/uav0/operator/click", m.encode(m.Click(t=1.0 + i, seq=i, u=0.1 * (i + 1), v=0.5,
                                                                source="synthetic")), time.time_ns())
    pilot = ReplayPilot(path)
    assert len(pilot) == 3
    assert [c.u for c in pilot.poll(2.5)] == pytest.approx([0.1, 0.2])


def test_recorder_on_a_live_bus_counts_exactly_and_excludes(tmp_path):
    from deploy.record import Recorder

    ep = tr.loopback_endpoint()
    a = tr.Bus.open(tr.TransportConfig(mode="peer", listen=(ep,), ns="tr"), "a")
    b = tr.Bus.open(tr.TransportConfig(mode="peer", connect=(ep,), ns="tr"), "record")
    path = tmp_path / "live.mcap"
    try:
        with SessionWriter(path) as w:
            rec = Recorder(b, w, exclude=("sim/fpv",))
            pub_c = a.publisher(m.Click, reliable_block=True)
            pub_e = a.publisher(m.Event, reliable_block=True)
            pub_f = a.publisher(m.FpvFrame, reliable_block=True)
            assert pub_c.wait_for_subscribers(5) and pub_e.wait_for_subscribers(5) and pub_f.wait_for_subscribers(5)
            for i in range(200):
                pub_c.send(m.Click(t=0.0, seq=i, u=0.5, v=0.5, source="console"))
            pub_f.send(m.FpvFrame(t=0.0, seq=0, width=2, height=1, K=(1.0, 1.0, 1.0, 0.5),
                                  pose=m.PoseMsg(np.zeros(3), np.array([1.0, 0, 0, 0])), format="rgb8",
                                  image=bytes(6)))
            pub_e.send(m.Event(t=1.0, kind="finished"))
            assert rec.ended.wait(5)
            time.sleep(0.2)
    finally:
        b.close()
        a.close()
    keys = [r.key for r in read_session(path)]
    assert keys.count("htp/tr/operator/click") == 200 and keys.count("htp/tr/sim/event") == 1
    assert "htp/tr/sim/fpv" not in keys
    seqs = [r.decode().seq for r in read_session(path, ("operator/click",))]
    assert seqs == list(range(200))
