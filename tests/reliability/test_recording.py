"""Lossless recording: over a 60 s flight, ``htp record`` (its own process, started before
the services and stopped after them) gets every message of every stream that must not
drop, and the audit (deploy/gaps.py) states exactly how many messages of each stream were
lost: per stream, the publishers' own count (their metrics) against what was recorded,
and the holes in the stream's ``seq``."""
from __future__ import annotations

import pytest

from deploy import gaps

pytestmark = [pytest.mark.timeout(400), pytest.mark.slow]

# Newest-only streams: their publishers use congestion control DROP on purpose (a late FPV
# frame is worth nothing, and blocking the sim loop on a slow viewer would stall the flight).
MAY_DROP = {"sim/fpv"}
# Streams whose seq is not a per-message counter: a click carries the pilot's click number,
# and the pilot drops superseded clicks before they are published.
SENDER_NUMBERED = {"operator/click"}


def test_sixty_second_flight_is_recorded_without_losses(live_system, tmp_path):
    out = tmp_path / "flight.mcap"
    system = live_system(scenario="soccer_field.toml", total_time=60.0, record=out)
    assert system.wait_until(system.ended, 240.0), system.logs()
    system.stop_services()
    audit = gaps.audit_session(out)
    print(gaps.table(audit))
    last = system.observed.last_state()
    assert last is not None and last.t >= 30.0, "the flight was too short to say anything"
    for stream in ("sim/state", "sim/depth", "sim/event", "planner/trajectory", "map/edf", "operator/click"):
        assert stream in audit and audit[stream].received > 0, f"nothing recorded on {stream}"
        assert audit[stream].published is not None, f"no publisher count for {stream}"
    lost = {s: g.lost for s, g in audit.items() if not g.lossless and s not in MAY_DROP}
    assert not lost, f"messages lost on streams that must not drop: {lost}"
    holes = {s: g.missing for s, g in audit.items() if g.missing and s not in MAY_DROP | SENDER_NUMBERED}
    assert not holes, f"seq holes: {holes}"
    state = audit["sim/state"]
    assert state.duplicates == 0 and state.restarts == 0
    assert state.received >= 100 * (last.t - 1.0)   # 100 Hz over the whole flight
