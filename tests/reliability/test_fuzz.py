"""The fuzzer (deploy/fuzz.py): every payload it draws is garbage to the decoder, it covers
every kind of malformation, and against the never-die Bus every bad message is counted as
rejected and every bad query is answered with a well-formed ``reply_err``."""
from __future__ import annotations

import threading
import time
from collections import Counter

import pytest

from common import messages as m
from common import transport as tr
from deploy import fuzz

pytestmark = pytest.mark.timeout(120)


@pytest.mark.filterwarnings("error::RuntimeWarning")     # rejected cleanly: no overflow on the way
def test_drawn_payloads_are_rejected_and_cover_every_kind():
    factory = fuzz.PayloadFactory(seed=3)
    kinds: Counter = Counter()
    for _ in range(150):
        for _, cls in fuzz.STREAM_TARGETS + fuzz.QUERY_TARGETS:
            payload = factory.draw(cls)
            with pytest.raises(m.DecodeError):
                m.decode(cls, payload.data)
            kinds[payload.kind.split(":")[0]] += 1
    assert set(kinds) == set(fuzz.PayloadFactory.KINDS)


def test_every_message_type_has_a_valid_seed():
    # The mutations start from valid messages, so "rejected" means "the mutation broke it".
    for cls, msg in fuzz.examples().items():
        assert isinstance(m.decode(cls, m.encode(msg)), cls)


def test_unknown_mutation_kind_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown mutation kind"):
        fuzz.PayloadFactory()._mutate(m.Click, "gamma_rays")


def test_fuzzing_the_bus_counts_every_rejection_and_answers_every_bad_query():
    ns = "fz0"
    ep = tr.loopback_endpoint()
    router = tr.open_session(tr.TransportConfig(mode="router", listen=(ep,), ns=ns))
    victim = tr.Bus.open(tr.TransportConfig(mode="client", connect=(ep,), ns=ns), "victim")
    attacker = tr.open_session(tr.TransportConfig(mode="client", connect=(ep,), ns=ns))
    accepted: list[str] = []
    lock = threading.Lock()
    try:
        for _, cls in fuzz.STREAM_TARGETS:
            victim.subscribe(cls, lambda msg, key, recv_ns: accepted.append(key))

        def on_replan(query):
            try:
                m.decode(m.ReplanRequest, query.payload.to_bytes() if query.payload is not None else b"")
            except m.DecodeError as exc:
                victim.reply_decode_error(query, exc, "replan")
                return
            with lock:
                accepted.append("replan")
            query.reply(query.key_expr, m.encode_map({"status": "ok"}))

        victim.queryable(victim.keys.replan, on_replan)
        time.sleep(0.3)
        n = 2000
        result = fuzz.run_fuzz(attacker, ns, n, seed=1, rate_hz=4000.0, query_every=10, block=True)
        assert result.total == n and result.queries == n // 10
        assert result.ok_replies == 0 and result.unanswered == 0 and result.bad_err_payloads == 0
        assert result.err_replies == result.queries
        assert set(result.error_codes) <= {c.value for c in m.ErrorCode} - {"internal"}
        stats = victim.stats.snapshot()
        streams = n - result.queries
        deadline = time.monotonic() + 10.0
        while sum(stats["received"].values()) < streams + result.queries and time.monotonic() < deadline:
            time.sleep(0.05)
            stats = victim.stats.snapshot()
        # exact: every stream message arrived (BLOCK) and was rejected; nothing was accepted
        assert accepted == []
        by_class = {cls.__name__: result.sent[suffix] for suffix, cls in fuzz.STREAM_TARGETS}
        assert {k: v for k, v in stats["received"].items() if k in by_class} == by_class
        assert {k: v for k, v in stats["decode_errors"].items() if k in by_class} == by_class
        assert stats["decode_errors"].get("replan") == result.queries
        assert not stats["handler_errors"]
    finally:
        attacker.close()
        victim.close()
        router.close()


def test_rejections_are_reported_in_the_metrics_status():
    ns = "fz1"
    ep = tr.loopback_endpoint()
    router = tr.open_session(tr.TransportConfig(mode="router", listen=(ep,), ns=ns))
    victim = tr.Bus.open(tr.TransportConfig(mode="client", connect=(ep,), ns=ns), "victim")
    watcher = tr.Bus.open(tr.TransportConfig(mode="client", connect=(ep,), ns=ns), "watcher")
    attacker = tr.open_session(tr.TransportConfig(mode="client", connect=(ep,), ns=ns))
    reports: list[m.Metrics] = []
    try:
        victim.subscribe(m.Click, lambda msg, key, recv_ns: None)
        metrics = tr.MetricsReporter(victim)
        watcher.subscribe(m.Metrics, lambda msg, key, recv_ns: reports.append(msg))
        time.sleep(0.3)
        factory = fuzz.PayloadFactory(seed=5)
        import zenoh

        for _ in range(50):  # BLOCK: none dropped on the way, for an exact count
            attacker.put(victim.keys.click, factory.draw(m.Click).data, congestion_control=zenoh.CongestionControl.BLOCK)
        deadline = time.monotonic() + 5.0
        while victim.stats.snapshot()["decode_errors"].get("Click", 0) < 50 and time.monotonic() < deadline:
            time.sleep(0.02)
        metrics.flush()
        deadline = time.monotonic() + 5.0
        while not reports and time.monotonic() < deadline:
            time.sleep(0.02)
        assert reports and reports[-1].service == "victim"
        assert reports[-1].counters.get("rejected/Click") == 50
    finally:
        attacker.close()
        watcher.close()
        victim.close()
        router.close()
