"""``htp mapper``: the mapping service — MapperCore on the bus.

Subscribes ``sim/depth``; integrates each cloud on a worker thread (never on a zenoh
callback); publishes every changed tile on ``map/edf/<ix>/<iy>/<iz>``; answers a get on
``map/edf/**`` with every current tile (from the last encoded payloads, so a snapshot
query never waits for an integration).

The depth inbox is bounded (``--queue``); when integration falls behind, the oldest
cloud is dropped (counted as ``depth_dropped``).  Latency measured here, once per cloud
that changed the map: ``depth_to_tile`` (ms) = publish stamp of its last changed tile - the
depth cloud's stamp.
"""
from __future__ import annotations

import argparse
import collections
import logging
import threading
import time

from common import messages as msgs
from common.transport import (Bus, MetricsReporter, Shutdown, add_transport_arguments, transport_config_from_args,
                              tune_for_latency)

log = logging.getLogger("htp.mapper")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default=None,
                        help="scenario TOML: bounds plausibility checks on incoming clouds (optional)")
    parser.add_argument("--queue", type=int, default=2,
                        help="depth clouds waiting at most; the oldest is dropped (default 2: latency over coverage)")
    from services.mapper.config import add_config_arguments

    add_config_arguments(parser)
    add_transport_arguments(parser)


class DepthInbox:
    """A bounded FIFO of depth clouds between the zenoh thread and the worker."""

    def __init__(self, capacity: int, metrics: MetricsReporter):
        self._q: collections.deque = collections.deque()
        self._cv = threading.Condition()
        self.capacity = max(1, capacity)
        self.metrics = metrics

    def put(self, msg: msgs.DepthCloud, _key: str, _recv_ns: int) -> None:
        with self._cv:
            if len(self._q) >= self.capacity:
                self._q.popleft()
                self.metrics.count("depth_dropped")
            self._q.append(msg)
            self._cv.notify()

    def get(self, timeout: float) -> msgs.DepthCloud | None:
        with self._cv:
            if not self._q:
                self._cv.wait(timeout)
            return self._q.popleft() if self._q else None


class _CloudFrame:
    """The DepthFrame-like view MapperCore.integrate takes (t, seq, pose, points, range_max, camera)."""

    def __init__(self, msg: msgs.DepthCloud):
        self.t, self.seq, self.points, self.range_max = msg.t, msg.seq, msg.points, msg.range_max
        self.pose = msg.pose.to_geometry()
        self.camera = msg.pinhole()


def run(args, shutdown: Shutdown | None = None) -> int:
    from dataclasses import replace

    import zenoh

    from services.mapper.config import MapperConfig, config_from_args
    from services.mapper.core import MapperCore

    limits = msgs.DEFAULT_LIMITS
    base = MapperConfig()
    if args.scenario:
        from common.scenario import load_scenario

        size = load_scenario(args.scenario).world_size
        limits = msgs.Limits.for_world(size, margin=msgs.WORLD_MARGIN_M)
        base = replace(base, world_min=(0.0, 0.0, 0.0), world_max=tuple(float(x) for x in size))
    # Wall-clock version base: a restarted mapper's tiles supersede those a running planner holds.
    core = MapperCore(config_from_args(args, base), version_base=time.time_ns() // 1000)
    tc = transport_config_from_args(args)
    tune_for_latency()
    shutdown = shutdown or Shutdown()
    with Bus.open(tc, "mapper", limits=limits) as bus:
        metrics = MetricsReporter(bus)
        tiles_lock = threading.Lock()
        tiles: dict[str, bytes] = {}        # key -> newest encoded tile

        def serve_snapshot(query) -> None:
            with tiles_lock:
                items = list(tiles.items())
            for key, payload in items:
                query.reply(key, payload)
            metrics.count("snapshots_served")

        inbox = DepthInbox(args.queue, metrics)
        bus.subscribe(msgs.DepthCloud, inbox.put)
        bus.queryable(bus.keys.edf_all, serve_snapshot, label="map/edf snapshot")
        bus.declare_alive()
        bus.start_stats_log(shutdown)
        metrics.start(shutdown)
        log.info("mapper up")
        tile_seq = 0

        def publish(updates, msg) -> int:
            """Encode, remember (for snapshots) and put ``updates`` of depth cloud ``msg``;
            returns the stamp of the last one (ns)."""
            nonlocal tile_seq
            stamp = time.time_ns()
            for update in updates:
                tile = msgs.EdfTile.of(update, core.layout, core.d_max, t=msg.t, seq=tile_seq,
                                       depth_seq=msg.seq, depth_stamp_ns=msg.stamp_ns)
                tile_seq += 1
                stamp = time.time_ns()
                payload = msgs.encode(tile, stamp_ns=stamp)
                key = bus.keys.key(tile.key_suffix)
                with tiles_lock:
                    tiles[key] = payload
                # BLOCK: a dropped tile would leave the planner's map (and recordings) stale
                bus.session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
                bus.stats.add("published", "map/edf")
            metrics.count("tiles_published", len(updates))
            return stamp

        try:
            while not shutdown.requested:
                msg = inbox.get(timeout=0.2)
                if msg is None:
                    continue
                t_start_ns = time.time_ns()
                metrics.latency("depth_wait", (t_start_ns - msg.stamp_ns) / 1e6)
                last_stamp = None

                def publish_added(updates, msg=msg) -> None:
                    # new obstacles go out before the clearing is done (MapperCore.integrate)
                    nonlocal last_stamp
                    last_stamp = publish(updates, msg)
                    metrics.latency("depth_to_added", (last_stamp - msg.stamp_ns) / 1e6)

                try:
                    updates = core.integrate(_CloudFrame(msg), on_added=publish_added)
                except ValueError as exc:  # a cloud the core refuses is dropped, not fatal
                    metrics.count("depth_rejected")
                    log.warning("depth %d rejected by the mapper core: %s", msg.seq, exc)
                    continue
                metrics.t = msg.t
                metrics.count("clouds_integrated")
                metrics.latency("depth_integrate", (time.time_ns() - t_start_ns) / 1e6)
                if updates:
                    last_stamp = publish(updates, msg)
                if last_stamp is not None:
                    # one sample per cloud: until its last changed tile was out
                    metrics.latency("depth_to_tile", (last_stamp - msg.stamp_ns) / 1e6)
        finally:
            metrics.flush()
            log.info("mapper stopping (%s); %s", shutdown.reason or "done", bus.stats.summary())
    return 0
