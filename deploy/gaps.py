"""Sequence-gap audit of a recorded session: did the recorder get every message?

Every stream message carries a per-stream ``seq`` (DESIGN.md, "Messages").  Grouping the
recorded messages by stream and walking their ``seq`` tells exactly how many messages the
recording lacks, which ones, and whether a publisher restarted (its ``seq`` started over).

A stream is a key suffix after ``htp/<ns>/``, with the EDF tile keys merged into one stream
``map/edf`` (the mapper numbers all its tile messages with one counter).  Messages that
arrived before the first recorded one are not counted as lost: the recorder may start after
the publisher.  After a restart, the messages below the first recorded ``seq`` are.
Messages lost after the last recorded one of a stream cannot be seen from ``seq`` alone;
compare with the publisher's own count (its metrics) for those.

``python -m deploy.gaps SESSION.mcap`` prints the table; exit status 1 when anything is missing.
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from typing import Iterable

from common import messages as msgs

# A seq this far below the highest seen so far is a publisher restart, not a late arrival.
REORDER_WINDOW = 64


def stream_of(suffix: str) -> str:
    """``map/edf/1/-2/0`` -> ``map/edf``; every other suffix is its own stream."""
    return "map/edf" if suffix.startswith("map/edf/") else suffix


@dataclass(frozen=True)
class StreamGaps:
    """The sequence audit of one stream.

    ``received``: messages recorded; ``missing``: seq numbers never recorded inside the
    recorded span (per publisher run); ``duplicates``: seq numbers recorded twice (same
    run); ``reordered``: messages that arrived after a higher seq; ``restarts``: times the
    publisher's seq started over; ``missing_ranges``: the first few missing [a, b] ranges.
    """

    stream: str
    received: int
    missing: int
    duplicates: int
    reordered: int
    restarts: int
    missing_ranges: tuple[tuple[int, int], ...]
    published: int | None = None   # what the publishers say they sent (their metrics), if known

    @property
    def lost(self) -> int | None:
        """Published but never recorded (None when the publishers' count is unknown)."""
        return None if self.published is None else self.published - (self.received - self.duplicates)

    @property
    def lossless(self) -> bool:
        """Nothing lost: by the publishers' own count when known, else by the seq holes.
        (A sender may number its messages with gaps — the operator's clicks carry the
        pilot's click counter — so holes alone are not proof of a loss.)"""
        return self.lost == 0 if self.lost is not None else self.missing == 0


class _Run:
    """One publisher run of a stream (between restarts)."""

    def __init__(self, first: int, after_restart: bool):
        self.seen: set[int] = {first}
        self.lo = self.hi = first
        self.after_restart = after_restart
        self.duplicates = 0
        self.reordered = 0

    def add(self, seq: int) -> None:
        if seq in self.seen:
            self.duplicates += 1
            return
        if seq < self.hi:
            self.reordered += 1
        self.seen.add(seq)
        self.lo, self.hi = min(self.lo, seq), max(self.hi, seq)

    def missing_ranges(self) -> list[tuple[int, int]]:
        start = 0 if self.after_restart else self.lo
        out: list[tuple[int, int]] = []
        prev = start - 1
        for s in sorted(self.seen):
            if s > prev + 1:
                out.append((prev + 1, s - 1))
            prev = s
        return out


def audit(samples: Iterable[tuple[str, bytes]], max_ranges: int = 8) -> dict[str, StreamGaps]:
    """Per-stream sequence audit of ``(key suffix, payload)`` pairs in arrival order.
    Payloads without an integer ``seq`` (or that are not msgpack maps) are skipped."""
    runs: dict[str, list[_Run]] = {}
    for suffix, payload in samples:
        try:
            seq = msgs.unpack(payload).get("seq")
        except msgs.DecodeError:
            continue
        if not isinstance(seq, int) or isinstance(seq, bool) or seq < 0:
            continue
        stream = stream_of(suffix)
        stream_runs = runs.setdefault(stream, [])
        if not stream_runs:
            stream_runs.append(_Run(seq, after_restart=False))
            continue
        run = stream_runs[-1]
        if seq <= run.hi - REORDER_WINDOW or (seq == 0 and 0 in run.seen):
            stream_runs.append(_Run(seq, after_restart=True))
        else:
            run.add(seq)
    result: dict[str, StreamGaps] = {}
    for stream, stream_runs in sorted(runs.items()):
        ranges = [r for run in stream_runs for r in run.missing_ranges()]
        result[stream] = StreamGaps(
            stream=stream,
            received=sum(len(r.seen) + r.duplicates for r in stream_runs),
            missing=sum(b - a + 1 for a, b in ranges),
            duplicates=sum(r.duplicates for r in stream_runs),
            reordered=sum(r.reordered for r in stream_runs),
            restarts=len(stream_runs) - 1,
            missing_ranges=tuple(ranges[:max_ranges]),
        )
    return result


def published_counts(metrics: Iterable[msgs.Metrics]) -> dict[str, int]:
    """Per stream, what its publishers say they sent: the ``published/<stream>`` counters
    of each service's newest metrics message, summed over services.  The metrics streams
    themselves are left out (a metrics message cannot count itself)."""
    newest: dict[str, msgs.Metrics] = {}
    for m in metrics:
        if m.service not in newest or m.seq >= newest[m.service].seq:
            newest[m.service] = m
    out: dict[str, int] = {}
    for m in newest.values():
        for name, n in m.counters.items():
            if name.startswith("published/") and name != "published/metrics":
                stream = stream_of(name[len("published/"):])
                out[stream] = out.get(stream, 0) + int(n)
    return out


def audit_session(path, with_publishers: bool = True) -> dict[str, StreamGaps]:
    """:func:`audit` over an MCAP session file written by ``htp record``; with
    ``with_publishers``, each stream's ``published`` comes from the recorded metrics — exact
    when the recording started before the publishers and ended after their final metrics."""
    from dataclasses import replace

    from common.recording import read_session

    samples, metrics = [], []
    # Arrival order at the recorder = log time order (read_session's order).
    for rec in read_session(path):
        suffix = rec.suffix()
        samples.append((suffix, rec.payload))
        if with_publishers and suffix.startswith("metrics/"):
            try:
                metrics.append(msgs.decode(msgs.Metrics, rec.payload))
            except msgs.DecodeError:
                pass
    result = audit(samples)
    excluded = excluded_suffixes(path)
    if with_publishers:
        for stream, n in published_counts(metrics).items():
            if stream.endswith(excluded) and excluded:
                continue   # left out of the recording on purpose (--exclude): not lost
            if stream in result:
                result[stream] = replace(result[stream], published=n)
            else:
                result[stream] = StreamGaps(stream, 0, 0, 0, 0, 0, (), published=n)
    return result


def excluded_suffixes(path) -> tuple[str, ...]:
    """The key suffixes the recorder was told to leave out (its ``excluded`` metadata:
    comma-separated; older sessions have none)."""
    from common.recording import read_metadata

    return tuple(s for s in read_metadata(path).get("excluded", "").split(",") if s)


def table(gaps: dict[str, StreamGaps], excluded: tuple[str, ...] = ()) -> str:
    """The audit as a text table: per stream, received, published (publishers' count),
    lost (published - received), seq holes, duplicates, reordered, restarts, hole ranges."""
    rows = [f"{'stream':22s} {'received':>8s} {'published':>9s} {'lost':>5s} {'holes':>6s} {'dup':>4s} "
            f"{'reord':>5s} {'restarts':>8s}  hole ranges"]
    for g in gaps.values():
        ranges = ", ".join(f"{a}-{b}" if a != b else f"{a}" for a, b in g.missing_ranges)
        pub = "-" if g.published is None else str(g.published)
        lost = "-" if g.lost is None else str(g.lost)
        rows.append(f"{g.stream:22s} {g.received:8d} {pub:>9s} {lost:>5s} {g.missing:6d} {g.duplicates:4d} "
                    f"{g.reordered:5d} {g.restarts:8d}  {ranges}")
    lost_total = sum(g.lost if g.lost is not None else g.missing for g in gaps.values())
    rows.append(f"total lost: {lost_total} (by the publishers' counts where known, else by seq holes)")
    if excluded:
        rows.append(f"not recorded on purpose (--exclude): {', '.join(excluded)}")
    return "\n".join(rows)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("session", help="MCAP file written by htp record")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deploy.gaps", description=__doc__.split("\n\n")[0])
    add_arguments(p)
    return run(p.parse_args(argv))


def run(args) -> int:
    gaps = audit_session(args.session)
    print(table(gaps, excluded_suffixes(args.session)))
    return 0 if all(g.lossless for g in gaps.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
