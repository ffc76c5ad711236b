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

    @property
    def lossless(self) -> bool:
        return self.missing == 0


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


def audit_session(path) -> dict[str, StreamGaps]:
    """:func:`audit` over an MCAP session file written by ``htp record``."""
    from common.recording import read_session

    # Arrival order at the recorder = log time order (read_session's order).
    return audit((m.suffix(), m.payload) for m in read_session(path))


def table(gaps: dict[str, StreamGaps]) -> str:
    rows = [f"{'stream':24s} {'received':>9s} {'missing':>8s} {'dup':>5s} {'reord':>6s} {'restarts':>8s}  ranges"]
    for g in gaps.values():
        ranges = ", ".join(f"{a}-{b}" if a != b else f"{a}" for a, b in g.missing_ranges)
        rows.append(f"{g.stream:24s} {g.received:9d} {g.missing:8d} {g.duplicates:5d} {g.reordered:6d} "
                    f"{g.restarts:8d}  {ranges}")
    total = sum(g.missing for g in gaps.values())
    rows.append(f"total missing: {total}")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deploy.gaps", description=__doc__.split("\n\n")[0])
    p.add_argument("session", help="MCAP file written by htp record")
    args = p.parse_args(argv)
    gaps = audit_session(args.session)
    print(table(gaps))
    return 0 if all(g.lossless for g in gaps.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
