"""`htp router` as a process, and the deployment configs in deploy/configs/: each parses, and
the multi-host layout (router + vehicle clients + ground client) carries messages both ways
when its endpoints are pointed at a loopback port."""
from __future__ import annotations

import argparse
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from common import messages as m
from common import transport as tr

pytestmark = pytest.mark.timeout(60)
CONFIGS = Path(__file__).resolve().parents[2] / "deploy" / "configs"


def _tc(argv, router=False):
    p = argparse.ArgumentParser()
    tr.add_transport_arguments(p, router=router)
    return tr.transport_config_from_args(p.parse_args(argv), router=router)


@pytest.mark.parametrize("name", ["router", "loopback", "vehicle", "ground"])
def test_config_files_parse_and_keep_multicast_off(name):
    path = CONFIGS / f"{name}.json5"
    tc = _tc(["--zenoh-config", str(path)], router=name == "router")
    conf = tr.zenoh_config(tc)
    assert conf.get_json("scouting/multicast/enabled") in (False, "false")
    assert tc.mode == ("router" if name == "router" else "client")


def test_multi_host_layout_on_loopback():
    ep = tr.loopback_endpoint()
    router = tr.open_session(_tc(["--zenoh-config", str(CONFIGS / "router.json5"), "--listen", ep], router=True))
    vehicle = tr.Bus.open(_tc(["--zenoh-config", str(CONFIGS / "vehicle.json5"), "--connect", ep, "--ns", "mh"]),
                          "planner")
    ground = tr.Bus.open(_tc(["--zenoh-config", str(CONFIGS / "ground.json5"), "--connect", ep, "--ns", "mh"]),
                         "operator")
    try:
        vehicle.declare_alive()
        ground.declare_alive()
        assert not tr.wait_for_services(ground.session, "mh", {"planner", "operator"}, timeout=10)
        got_v, got_g = [], []
        vehicle.subscribe(m.Guidance, lambda msg, k, ns: got_v.append(msg.seq))
        ground.subscribe(m.Event, lambda msg, k, ns: got_g.append(msg.seq))
        pg = ground.publisher(m.Guidance, reliable_block=True)
        pv = vehicle.publisher(m.Event, reliable_block=True)
        assert pg.wait_for_subscribers(5) and pv.wait_for_subscribers(5)
        for i in range(20):
            pg.send(m.Guidance(t=0.0, seq=i, p=[1.0, 2.0, 1.0], click_seq=i))
            pv.send(m.Event(t=0.0, kind="gate_passed", gate=0, seq=i))
        deadline = time.monotonic() + 5
        while (len(got_v) < 20 or len(got_g) < 20) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert got_v == list(range(20)) and got_g == list(range(20))
    finally:
        ground.close()
        vehicle.close()
        router.close()


def test_htp_router_process_serves_and_stops_on_sigint():
    port = tr.free_port()
    ep = f"tcp/127.0.0.1:{port}"
    proc = subprocess.Popen([sys.executable, "-m", "services.cli", "router", "--listen", ep, "--ns", "rt"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        a = tr.Bus.open(tr.TransportConfig(mode="client", connect=(ep,), ns="rt"), "a")
        b = tr.Bus.open(tr.TransportConfig(mode="client", connect=(ep,), ns="rt"), "b")
        try:
            b.declare_alive()
            assert not tr.wait_for_services(a.session, "rt", {"router", "b"}, timeout=20)
            got = []
            b.subscribe(m.Click, lambda msg, k, ns: got.append(msg.seq))
            pub = a.publisher(m.Click, reliable_block=True)
            assert pub.wait_for_subscribers(5)
            for i in range(50):
                pub.send(m.Click(t=0.0, seq=i, u=0.5, v=0.5, source="console"))
            deadline = time.monotonic() + 5
            while len(got) < 50 and time.monotonic() < deadline:
                time.sleep(0.02)
            assert got == list(range(50))
        finally:
            b.close()
            a.close()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=15) == 0
        assert b"router up" in proc.stdout.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
