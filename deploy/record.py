"""``htp record --out PATH``: record every message under ``htp/<ns>/**`` into an MCAP file
(message encoding msgpack, log time = receive time).  Runs until SIGINT/SIGTERM, ``--duration``
wall seconds, or (with ``--until-end``) a terminal sim event (finished, timeout, out of bounds).

``--exclude SUFFIX`` (repeatable) leaves out keys ending in SUFFIX, e.g. ``--exclude sim/fpv
--exclude sim/depth`` for small session files that still replay (clicks) and re-run offline
(requests, states, tiles, trajectories).
"""
from __future__ import annotations

import argparse
import logging
import threading
import time
from pathlib import Path

from common import messages as msgs
from common.recording import SessionWriter
from common.transport import Bus, Shutdown, add_transport_arguments, transport_config_from_args

log = logging.getLogger("htp.record")

TERMINAL = {"finished", "timeout", "out_of_bounds"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, required=True, help="MCAP file to write")
    parser.add_argument("--exclude", action="append", default=[], metavar="SUFFIX",
                        help="skip keys ending in SUFFIX (repeatable), e.g. sim/fpv")
    parser.add_argument("--duration", type=float, default=None, help="stop after this many wall seconds")
    parser.add_argument("--until-end", action="store_true", help="stop shortly after a terminal sim event")
    parser.add_argument("--meta", action="append", default=[], metavar="KEY=VALUE",
                        help="metadata to store in the file (repeatable), e.g. scenario=short_course_changed")
    add_transport_arguments(parser)


class Recorder:
    """Subscribes ``htp/<ns>/**`` on a bus and writes what arrives; ``ended`` is set on a
    terminal sim event."""

    def __init__(self, bus: Bus, writer: SessionWriter, exclude: tuple[str, ...] = ()):
        self.bus, self.writer, self.exclude = bus, writer, tuple(exclude)
        self.ended = threading.Event()
        self._event_key = bus.keys.event
        bus.subscribe_raw(bus.keys.everything, self._on_sample, label="recorded")

    def _on_sample(self, key: str, payload: bytes, recv_ns: int) -> None:
        if self.exclude and key.endswith(self.exclude):
            return
        self.writer.write(key, payload, recv_ns)
        if key == self._event_key:
            try:
                ev = msgs.decode(msgs.Event, payload)
            except msgs.DecodeError:
                return
            if ev.kind.value in TERMINAL:
                self.ended.set()


def run(args) -> int:
    tc = transport_config_from_args(args)
    meta = {"ns": tc.ns, "started_ns": str(time.time_ns()), "excluded": ",".join(args.exclude)}
    for item in args.meta:
        k, _, v = item.partition("=")
        meta[k] = v
    shutdown = Shutdown()
    deadline = None if args.duration is None else time.monotonic() + args.duration
    with SessionWriter(args.out, meta) as writer, Bus.open(tc, "record") as bus:
        rec = Recorder(bus, writer, tuple(args.exclude))
        bus.declare_alive()
        log.info("recording htp/%s/** into %s", tc.ns, args.out)
        while not shutdown.wait(0.1):
            if deadline is not None and time.monotonic() >= deadline:
                break
            if args.until_end and rec.ended.is_set():
                shutdown.wait(1.0)  # the last metrics and logs
                break
        bus.close()
        log.info("recorded %d messages into %s", writer.count, args.out)
    print(f"recorded {writer.count} messages into {args.out}", flush=True)
    return 0
