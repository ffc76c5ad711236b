"""Lossless recording: over a 60 s flight, ``htp record`` (its own process) gets every message
of every stream that must not drop — the per-stream ``seq`` has no gaps — and the audit
(deploy/gaps.py) states exactly how many messages of the others were dropped."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from deploy import gaps

REPO = Path(__file__).resolve().parents[2]

pytestmark = [pytest.mark.timeout(400), pytest.mark.slow]

# Newest-only streams: their publishers use congestion control DROP on purpose (a late FPV
# frame is worth nothing, and blocking the sim loop on a slow viewer would stall the flight).
MAY_DROP = {"sim/fpv"}


def test_sixty_second_flight_is_recorded_without_gaps(live_system, tmp_path):
    system = live_system(scenario="soccer_field.toml", total_time=60.0)
    out = tmp_path / "flight.mcap"
    with open(tmp_path / "record.log", "wb") as log_file:
        recorder = subprocess.Popen([sys.executable, "-m", "services.cli", "record", "--out", str(out), "--until-end",
                                     "--connect", system.endpoint, "--ns", system.ns],
                                    stdout=log_file, stderr=subprocess.STDOUT, cwd=REPO)
    try:
        assert system.wait_until(lambda: "record" in system.alive(), 30.0), (tmp_path / "record.log").read_text()
        assert system.wait_until(system.ended, 200.0), system.logs()
        recorder.wait(60)
    finally:
        if recorder.poll() is None:
            recorder.terminate()
            recorder.wait(10)
    audit = gaps.audit_session(out)
    print(gaps.table(audit))
    last = system.observed.last_state()
    assert last is not None and last.t >= 30.0, "the flight was too short to say anything"
    for stream in ("sim/state", "sim/event", "planner/trajectory", "map/edf"):
        assert stream in audit, f"nothing recorded on {stream}"
    lossy = {s: g.missing for s, g in audit.items() if not g.lossless}
    assert set(lossy) <= MAY_DROP, f"gaps in streams that must not drop: {lossy}"
    # the state stream is complete from the first recorded message on: 100 Hz over the flight
    state = audit["sim/state"]
    assert state.duplicates == 0 and state.restarts == 0
    assert state.received >= 0.95 * 100 * (last.t - 1.0)
