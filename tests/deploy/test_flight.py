"""End to end: the real processes (router, sim, mapper, planner, operator) on free loopback
ports fly short_course_changed through ``htp fly``: with the synthetic pilot, and with a
recorded session's clicks replayed; the lockstep runner agrees on the outcome; a barrage of
malformed replan requests during a flight gets error replies while the planner keeps flying."""
from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import pytest

REPO = Path(__file__).resolve().parents[2]
SCENARIO = REPO / "services/sim/scenarios/short_course_changed.toml"
SESSIONS = sorted((REPO / "tests/data").glob("*.mcap"))

pytestmark = pytest.mark.timeout(300)


def _fly(tmp_path, *extra, name="flight"):
    report = tmp_path / f"{name}.json"
    cmd = [sys.executable, "-m", "services.cli", "fly", "--scenario", str(SCENARIO), "--mode", "htp",
           "--report", str(report), "--logs", str(tmp_path / f"{name}-logs"), *extra]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=280)
    assert report.exists(), f"no report\nstdout:\n{proc.stdout}\nstderr:\n{proc.stderr[-4000:]}"
    return json.loads(report.read_text()), proc


def _assert_good_flight(rep, proc):
    why = f"\n{proc.stdout}\n{proc.stderr[-3000:]}"
    assert rep["deployment"] == "processes"
    assert rep["finished"], why
    assert rep["gates_passed"] == rep["gates_total"] == 3, why
    assert rep["collisions"] == 0 and not rep["collided"], why
    lat = rep["latency_ms"]
    for name in ("depth_to_tile", "tile_to_planner", "replan_to_applied"):
        assert lat[name]["n"] > 0 and lat[name]["p50"] is not None and lat[name]["p50"] >= 0, name
    assert "gates 3/3" in proc.stdout and "latency:" in proc.stdout and "report:" in proc.stdout


def test_process_flight_with_the_synthetic_pilot_survives_malformed_replan_requests(tmp_path):
    from common import transport as tr

    # htp fly on a router we run, so the test can join the bus and fire garbage at the planner.
    ep = tr.loopback_endpoint()
    router = subprocess.Popen([sys.executable, "-m", "services.cli", "router", "--listen", ep], cwd=REPO,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    errors, stop = [], threading.Event()

    def barrage():
        bus = None
        try:
            time.sleep(1.0)
            bus = tr.Bus.open(tr.TransportConfig(mode="client", connect=(ep,), ns="x"), "fuzz")
            while not stop.is_set():
                for reply in bus.session.liveliness().get("htp/*/alive/planner", timeout=1.0):
                    if reply.ok is None:
                        continue
                    ns = str(reply.ok.key_expr).split("/")[1]
                    for payload in (b"\xc1", msgpack.packb({"seq": 1}),
                                    msgpack.packb({"seq": 1, "stamp_ns": 1, "mode": "htp", "guidance": [1e6, 0, 0]})):
                        for r in bus.session.get(f"htp/{ns}/planner/replan", payload=payload, timeout=2.0):
                            errors.append(None if r.err is None else msgpack.unpackb(r.err.payload.to_bytes()))
                time.sleep(0.3)
        finally:
            if bus is not None:
                bus.close()

    th = threading.Thread(target=barrage, daemon=True)
    th.start()
    try:
        rep, proc = _fly(tmp_path, "--pilot", "synthetic", "--connect", ep)
    finally:
        stop.set()
        th.join(10)
        router.terminate()
        router.wait(10)
    _assert_good_flight(rep, proc)
    assert rep["clicks"] > 0 and rep["latency_ms"]["click_to_reply"]["n"] > 0
    assert rep["replans_by_reason"].get("guidance", 0) > 0
    assert errors and all(e is not None and e["error"] in ("malformed", "missing_key", "out_of_range") for e in errors)
    assert rep["counters"].get("planner.requests_malformed", 0) >= len(errors)


@pytest.mark.skipif(not SESSIONS, reason="no recorded sessions in tests/data")
def test_process_flight_with_a_recorded_session_replayed(tmp_path):
    session = next(s for s in SESSIONS if "short_course_changed" in s.name)
    rep, proc = _fly(tmp_path, "--pilot", f"replay:{session}", name="replayed")
    _assert_good_flight(rep, proc)
    assert rep["clicks"] > 0 and rep["latency_ms"]["click_to_reply"]["n"] > 0
    assert all(c["source"] == "replay" for c in rep["click_log"])


@pytest.mark.slow
def test_lockstep_and_processes_agree_on_the_outcome(tmp_path):
    proc_rep, proc = _fly(tmp_path, "--pilot", "synthetic", name="proc")
    lock_rep, lproc = _fly(tmp_path, "--pilot", "synthetic", "--lockstep", name="lock")
    assert lock_rep["deployment"] == "lockstep"
    for key in ("finished", "collided", "gates_passed", "gates_total"):
        assert proc_rep[key] == lock_rep[key], (key, proc.stdout, lproc.stdout)
