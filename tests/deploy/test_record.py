"""`htp record` as a process: records every message under htp/<ns>/** (not other
namespaces, not excluded keys) with its metadata, and stops at a terminal sim event."""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from common import messages as m
from common import transport as tr
from common.recording import read_metadata, read_session

REPO = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.timeout(90)


def test_htp_record_writes_the_namespace_and_stops_at_the_end(tmp_path):
    ep = tr.loopback_endpoint()
    router = tr.open_session(tr.TransportConfig(mode="router", listen=(ep,)))
    out = tmp_path / "s.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "services.cli", "record", "--out", str(out), "--until-end",
                             "--exclude", "sim/fpv", "--meta", "scenario=short_course_changed",
                             "--connect", ep, "--ns", "rec"], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    pub = tr.Bus.open(tr.TransportConfig(mode="client", connect=(ep,), ns="rec"), "sim")
    other = tr.Bus.open(tr.TransportConfig(mode="client", connect=(ep,), ns="other"), "sim")
    try:
        assert not tr.wait_for_services(pub.session, "rec", {"record"}, timeout=30)
        p_click = pub.publisher(m.Click, reliable_block=True)
        p_event = pub.publisher(m.Event, reliable_block=True)
        p_other = other.publisher(m.Click, reliable_block=True)
        assert p_click.wait_for_subscribers(10)
        for i in range(100):
            p_click.send(m.Click(t=0.01 * i, seq=i, u=0.5, v=0.5, source="synthetic"))
            p_other.send(m.Click(t=0.01 * i, seq=i, u=0.5, v=0.5, source="synthetic"))
        pub.session.put(pub.keys.fpv, b"not recorded")
        time.sleep(0.2)
        p_event.send(m.Event(t=1.0, kind="finished"))
        text, _ = proc.communicate(timeout=30)
        assert proc.returncode == 0, text
    finally:
        if proc.poll() is None:
            proc.kill()
        other.close()
        pub.close()
        router.close()
    keys = [r.key for r in read_session(out)]
    assert keys.count("htp/rec/operator/click") == 100 and keys.count("htp/rec/sim/event") == 1
    assert not any(k.startswith("htp/other/") or k.endswith("sim/fpv") for k in keys)
    assert read_metadata(out)["scenario"] == "short_course_changed" and read_metadata(out)["ns"] == "rec"
    assert "recorded" in text
