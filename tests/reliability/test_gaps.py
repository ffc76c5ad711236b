"""deploy/gaps.py: the sequence audit finds exactly the messages a recording lacks."""
from __future__ import annotations

import numpy as np
import pytest

from common import messages as m
from deploy import gaps


def _payload(seq: int) -> bytes:
    return m.encode_map({"t": 0.0, "seq": seq, "stamp_ns": 1})


def _samples(suffix, seqs):
    return [(suffix, _payload(s)) for s in seqs]


def test_complete_stream_has_no_gaps():
    g = gaps.audit(_samples("sim/state", range(500)))["sim/state"]
    assert (g.received, g.missing, g.duplicates, g.reordered, g.restarts) == (500, 0, 0, 0, 0)
    assert g.lossless


@pytest.mark.parametrize("seed", range(5))
def test_randomly_dropped_messages_are_counted_exactly(seed):
    rng = np.random.default_rng(seed)
    n = 1000
    kept = np.sort(rng.choice(n, size=int(rng.integers(500, 999)), replace=False))
    kept = np.concatenate([[0], kept[kept > 0]])  # the first one is recorded
    g = gaps.audit(_samples("sim/depth", kept.tolist()))["sim/depth"]
    assert g.missing == int(kept[-1]) + 1 - len(kept)
    assert g.received == len(kept)
    # the listed ranges are exactly the holes (when they fit in the list)
    holes = sorted(set(range(int(kept[-1]) + 1)) - set(kept.tolist()))
    listed = [s for a, b in g.missing_ranges for s in range(a, b + 1)]
    assert listed == holes[: len(listed)]


def test_late_start_is_not_a_loss_but_a_restart_gap_is():
    # recorder started at seq 40; the publisher restarted and its 0..2 were lost
    seqs = list(range(40, 200)) + list(range(3, 50))
    g = gaps.audit(_samples("planner/trajectory", seqs))["planner/trajectory"]
    assert g.restarts == 1
    assert g.missing == 3 and g.missing_ranges == ((0, 2),)


def test_duplicates_and_reordering_are_not_losses():
    seqs = [0, 1, 3, 2, 4, 4, 5]
    g = gaps.audit(_samples("operator/click", seqs))["operator/click"]
    assert (g.missing, g.duplicates, g.reordered) == (0, 1, 1)


def test_tiles_are_one_stream_and_unsequenced_payloads_are_skipped():
    samples = [(f"map/edf/{i % 3}/0/0", _payload(i)) for i in range(30) if i != 17]
    samples += [("planner/replan", b"\xc1"), ("sim/event", m.encode_map({"t": 1.0}))]
    result = gaps.audit(samples)
    assert set(result) == {"map/edf"}
    assert result["map/edf"].missing == 1 and result["map/edf"].missing_ranges == ((17, 17),)


def test_audit_of_a_recorded_session_file(tmp_path):
    from common.recording import SessionWriter

    path = tmp_path / "s.mcap"
    with SessionWriter(path, {"ns": "g0"}) as w:
        for i in range(100):
            if i not in (10, 11, 50):
                w.write("htp/g0/sim/state", _payload(i), log_time_ns=1_000 + i)
            w.write("htp/g0/sim/event", _payload(i), log_time_ns=1_000 + i)
    result = gaps.audit_session(path)
    assert result["sim/state"].missing == 3 and result["sim/event"].missing == 0
    assert gaps.main([str(path)]) == 1
    assert "total lost: 3" in gaps.table(result)


def test_publishers_counts_tell_losses_from_sender_numbering(tmp_path):
    from common.recording import SessionWriter

    path = tmp_path / "p.mcap"
    clicks = [0, 1, 3, 4, 7]          # the pilot numbered 8 clicks but published only these 5
    with SessionWriter(path, {"ns": "g1"}) as w:
        for s in clicks:
            w.write("htp/g1/operator/click", _payload(s), log_time_ns=10 + s)
        for i in range(20):
            if i != 5:                # one tile lost on the way
                w.write(f"htp/g1/map/edf/{i}/0/0", _payload(i), log_time_ns=100 + i)
        w.write("htp/g1/metrics/operator", m.encode(m.Metrics(t=1.0, seq=0, service="operator",
                counters={"published/operator/click": 5, "published/metrics": 0})), log_time_ns=500)
        w.write("htp/g1/metrics/mapper", m.encode(m.Metrics(t=1.0, seq=3, service="mapper",
                counters={"published/map/edf": 20})), log_time_ns=501)
        w.write("htp/g1/metrics/mapper", m.encode(m.Metrics(t=0.5, seq=2, service="mapper",
                counters={"published/map/edf": 9})), log_time_ns=502)   # older, arrived late
    result = gaps.audit_session(path)
    click, tile = result["operator/click"], result["map/edf"]
    assert click.missing == 3 and click.lost == 0 and click.lossless
    assert tile.published == 20 and tile.lost == 1 and not tile.lossless
    assert result["metrics/operator"].published is None


def test_streams_left_out_on_purpose_are_not_counted_as_lost(tmp_path):
    """A recorder told to --exclude sim/fpv still sees the sim's published count for it in
    the metrics; the audit must not call those frames lost (and the table says why)."""
    from common.recording import SessionWriter

    def session(path, meta):
        with SessionWriter(path, meta) as w:
            for s in range(10):
                w.write("htp/g2/sim/state", _payload(s), log_time_ns=10 + s)
            w.write("htp/g2/metrics/sim", m.encode(m.Metrics(t=1.0, seq=0, service="sim",
                    counters={"published/sim/state": 10, "published/sim/fpv": 15})), log_time_ns=100)

    session(tmp_path / "excluded.mcap", {"ns": "g2", "excluded": "sim/fpv,sim/depth"})
    result = gaps.audit_session(tmp_path / "excluded.mcap")
    assert set(result) == {"sim/state", "metrics/sim"} and all(g.lossless for g in result.values())
    text = gaps.table(result, gaps.excluded_suffixes(tmp_path / "excluded.mcap"))
    assert "total lost: 0" in text and "sim/fpv" in text.splitlines()[-1]

    session(tmp_path / "old.mcap", {"ns": "g2"})   # no record of an exclusion: the frames are lost
    old = gaps.audit_session(tmp_path / "old.mcap")
    assert old["sim/fpv"].lost == 15 and not old["sim/fpv"].lossless
