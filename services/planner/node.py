"""``htp planner --scenario PATH``: the planner service — PlannerCore on the bus.

- builds the reference from the prior map (in the core) and publishes it as the first
  trajectory (``reason = initial``), again every second until the vehicle's state shows up;
- subscribes ``sim/state``, ``map/edf/**`` (after a snapshot get on start) and
  ``operator/guidance``;
- serves ``planner/replan``: a request is validated on the zenoh thread (malformed ->
  ``reply_err {"error", "message"}``; no state / no map -> an immediate reply with that
  status), then queued for the worker; when the bounded queue is full the reply is ``busy``;
- replans on its own when the upcoming trajectory within the sensing range comes closer
  than epsilon to an obstacle of the current EDF (the core decides);
- publishes every new trajectory on ``planner/trajectory`` and every replan (also failed
  ones) on ``planner/log``.

The optimizer runs only on the worker thread, never on a zenoh callback.  State and tile
updates are handed to the worker through inboxes and applied between optimizations, so the
core is touched by one thread only.  Latency measured here: ``tile_to_planner`` (ms) = the
time a tile was applied to the planner's map - the tile's stamp.
"""
from __future__ import annotations

import argparse
import collections
import logging
import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from common import messages as msgs
from common.scenario import load_scenario
from common.transport import Bus, MetricsReporter, Shutdown, add_transport_arguments, transport_config_from_args

log = logging.getLogger("htp.planner")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", required=True, help="scenario TOML; the reference is built from its prior")
    parser.add_argument("--total-time", type=float, default=None, help="mission total time, s (default: scenario)")
    parser.add_argument("--mode", choices=("htp", "non_hg"), default="htp",
                        help="mode of the planner's own (obstacle) replans")
    parser.add_argument("--queue", type=int, default=2, help="replan requests waiting at most; beyond: busy")
    parser.add_argument("--check-period", type=float, default=0.05,
                        help="wall s between the planner's own obstacle checks")
    parser.add_argument("--guidance-ttl", type=float, default=1.0,
                        help="sim s a guidance point stays in use for the planner's own replans")
    add_transport_arguments(parser)


@dataclass
class _Job:
    """A queued replan request with its query (replied by the worker)."""

    request: msgs.ReplanRequest
    query: object
    received_ns: int


class PlannerNode:
    """The worker side: owns the core; everything else reaches it through inboxes."""

    def __init__(self, core, bus: Bus, metrics: MetricsReporter, args):
        self.core, self.bus, self.metrics, self.args = core, bus, metrics, args
        self.cv = threading.Condition()
        self.jobs: collections.deque[_Job] = collections.deque()
        self.tiles: list[msgs.EdfTile] = []
        self.state: msgs.State | None = None
        self.guidance: msgs.Guidance | None = None
        self.have_state = threading.Event()
        self.have_map = False
        self.traj_seq = 0
        self.log_seq = 0
        self.last_tile_stamp = 0
        self.pub_traj = bus.publisher(msgs.TrajectoryMsg, reliable_block=True)
        self.pub_log = bus.publisher(msgs.PlannerLog, reliable_block=True)

    # -- zenoh threads: hand over and return ------------------------------------------
    def on_state(self, msg: msgs.State, key, recv_ns) -> None:
        with self.cv:
            self.state = msg
        self.have_state.set()

    def on_tile(self, msg: msgs.EdfTile, key, recv_ns) -> None:
        with self.cv:
            self.tiles.append(msg)
            self.cv.notify()

    def on_guidance(self, msg: msgs.Guidance, key, recv_ns) -> None:
        with self.cv:
            self.guidance = msg

    def on_query(self, query) -> None:
        recv_ns = time.time_ns()
        payload = query.payload.to_bytes() if query.payload is not None else b""
        try:
            req = msgs.decode(msgs.ReplanRequest, payload, self.bus.limits)
        except msgs.DecodeError as err:
            self.metrics.count("requests_malformed")
            self.bus.reply_decode_error(query, err, "planner/replan")
            return
        self.metrics.count("requests")
        if not self.have_state.is_set():
            self._reply_now(query, req, msgs.ReplanStatus.NO_STATE)
            return
        if not self.have_map and not self._map_pending():
            self._reply_now(query, req, msgs.ReplanStatus.NO_MAP)
            return
        with self.cv:
            if len(self.jobs) >= self.args.queue:
                full = True
            else:
                full = False
                self.jobs.append(_Job(req, query, recv_ns))
                self.cv.notify()
        if full:
            self.metrics.count("requests_busy")
            self._reply_now(query, req, msgs.ReplanStatus.BUSY)

    def _map_pending(self) -> bool:
        with self.cv:
            return bool(self.tiles)

    def _reply_now(self, query, req: msgs.ReplanRequest, status: msgs.ReplanStatus) -> None:
        reply = msgs.ReplanReply(seq=req.seq, status=status, request_stamp_ns=req.stamp_ns,
                                 t=None if self.state is None else self.state.t)
        query.reply(self.bus.keys.replan, msgs.encode(reply))
        query.drop()

    # -- worker thread --------------------------------------------------------------
    def publish_trajectory(self, reason: msgs.TrajectoryReason, replan_seq=None, trigger_ns=None) -> int:
        seq = self.traj_seq
        self.traj_seq += 1
        t = 0.0 if self.state is None else self.state.t
        self.pub_traj.send(msgs.TrajectoryMsg(t=t, seq=seq, trajectory=self.core.trajectory, reason=reason,
                                              replan_seq=replan_seq, trigger_stamp_ns=trigger_ns))
        self.metrics.count("trajectories")
        return seq

    def _apply_inputs(self) -> None:
        with self.cv:
            tiles, self.tiles = self.tiles, []
            state = self.state
        if state is not None:
            self.core.on_state(state)
            self.metrics.t = state.t
        for tile in tiles:
            self.core.on_tile(tile)
            now = time.time_ns()
            self.metrics.latency("tile_to_planner", (now - tile.stamp_ns) / 1e6)
            self.last_tile_stamp = max(self.last_tile_stamp, tile.stamp_ns)
            self.have_map = True
        if tiles:
            self.metrics.count("tiles_applied", len(tiles))

    def _fresh_guidance(self) -> np.ndarray | None:
        g, s = self.guidance, self.state
        if g is None or s is None or self.args.mode != "htp":
            return None
        return np.asarray(g.p) if s.t - g.t <= self.args.guidance_ttl else None

    def run(self, shutdown: Shutdown) -> None:
        next_check = 0.0
        next_initial = 0.0
        while not shutdown.requested:
            with self.cv:
                if not self.jobs and not self.tiles:
                    self.cv.wait(timeout=self.args.check_period)
                job = self.jobs.popleft() if self.jobs else None
            try:
                self._apply_inputs()
                if not self.have_state.is_set() and time.monotonic() >= next_initial:
                    self.publish_trajectory(msgs.TrajectoryReason.INITIAL)
                    next_initial = time.monotonic() + 1.0
                if job is not None:
                    self._serve(job)
                elif time.monotonic() >= next_check and self.have_state.is_set() and self.have_map:
                    next_check = time.monotonic() + self.args.check_period
                    if self.core.needs_replan():
                        self._replan(msgs.ReplanMode(self.args.mode), self._fresh_guidance(), None, "obstacle",
                                     None, time.time_ns())
            except Exception:
                self.metrics.count("worker_errors")
                log.exception("planner worker step failed (the service keeps running)")
                if job is not None:
                    try:
                        job.query.reply_err(msgs.encode_map({"error": "internal", "message": "planner failed"}))
                        job.query.drop()
                    except Exception:
                        pass

    def _serve(self, job: _Job) -> None:
        req = job.request
        result, traj_seq = self._replan(req.mode, req.guidance, req.t, "guidance", req.seq, req.stamp_ns)
        reply = msgs.ReplanReply(seq=req.seq, status=msgs.ReplanStatus(_status(result)),
                                 trajectory=result.trajectory if _status(result) == "ok" else None,
                                 segment=tuple(int(i) for i in result.segment) if result.segment is not None else None,
                                 iterations=int(result.iterations), evaluations=int(result.evaluations),
                                 opt_ms=float(result.opt_ms), costs=_finite(result.costs),
                                 request_stamp_ns=req.stamp_ns, t=None if self.state is None else self.state.t)
        job.query.reply(self.bus.keys.replan, msgs.encode(reply))
        job.query.drop()

    def _replan(self, mode, guidance, t, reason: str, request_seq, trigger_ns):
        result = self.core.replan(mode=getattr(mode, "value", mode), guidance=guidance, t=t)
        status = _status(result)
        traj_seq = None
        if status == "ok":
            traj_seq = self.publish_trajectory(msgs.TrajectoryReason(reason), request_seq, trigger_ns)
        self.metrics.count(f"replans_{reason}_{status}")
        self.pub_log.send(msgs.PlannerLog(
            t=0.0 if self.state is None else self.state.t, seq=self.log_seq, reason=reason, status=status,
            request_seq=request_seq, trajectory_seq=traj_seq, opt_ms=float(result.opt_ms),
            iterations=int(result.iterations), evaluations=int(result.evaluations),
            segment=None if result.segment is None else tuple(int(i) for i in result.segment),
            costs=_finite(result.costs), guidance=None if guidance is None else np.asarray(guidance, dtype=float)))
        self.log_seq += 1
        return result, traj_seq


def _status(result) -> str:
    return str(getattr(result.status, "value", result.status))


def _finite(costs) -> dict:
    out = {}
    for k, v in dict(costs or {}).items():
        v = float(v)
        if np.isfinite(v):
            out[str(k)] = v
    return out


class InterimPlannerCore:
    """The planner state machine the node needs, built directly on the documented
    ``services.planner.optimizer.replan``: used only while ``services/planner/core.py``
    (PlannerCore) is not there.  Same interface as the node expects of PlannerCore:
    ``trajectory``, ``reference``, ``on_state``, ``on_tile``, ``set_trajectory``,
    ``needs_replan()``, ``replan(mode, guidance, t)``.

    ``latency_s``: sim time added to the vehicle's time for the replan start (the
    optimization and delivery take that long); ``sensing_range`` m: how far ahead along the
    trajectory the obstacle check looks (paper: 2.5 m).
    """

    def __init__(self, scenario, latency_s: float = 0.1, sensing_range: float = 2.5):
        from common.edf import TiledEdf
        from common.reference import build_reference
        from services.planner.optimizer import ReplanConfig

        self.reference = build_reference(scenario, scenario.total_time_s)
        self.trajectory = self.reference
        v = scenario.vehicle or {}
        self.config = ReplanConfig(max_speed=float(v.get("max_speed", 10.0)), max_accel=float(v.get("max_accel", 10.0)))
        self.edf = TiledEdf()
        self.state = None
        self.latency_s = latency_s
        self.sensing_range = sensing_range
        self._quiet_until = -1.0      # sim s: no own replans before (after an infeasible one)

    def on_state(self, state) -> None:
        self.state = state

    def on_tile(self, tile) -> None:
        self.edf.apply(tile.to_edf_wire() if hasattr(tile, "to_edf_wire") else tile)

    def set_trajectory(self, trajectory) -> None:
        self.trajectory = trajectory

    def _t_start(self, t=None) -> float:
        t_now = (0.0 if self.state is None else float(self.state.t)) + self.latency_s
        if t is not None:
            t_now = max(t_now, float(t))
        return min(max(t_now, self.trajectory.t0), self.trajectory.t_end)

    def needs_replan(self) -> bool:
        """Whether the trajectory ahead (``sensing_range`` m of path from now) comes closer
        than epsilon to an obstacle of the current map."""
        if self.state is None or self.edf.n_tiles == 0 or self.state.t < self._quiet_until:
            return False
        traj = self.trajectory
        t_vehicle = min(max(float(self.state.t), traj.t0), traj.t_end)
        # Only what a replan can still change: from the first knot after the replan start.
        t_start = self._t_start()
        t0 = min(traj.t0 + math.ceil((t_start - traj.t0) / traj.dt - 1e-9) * traj.dt, traj.t_end)
        speed = max(float(np.linalg.norm(self.state.v)), 0.5)
        t1 = min(traj.t_end, t_vehicle + 2.0 * self.sensing_range / speed)
        if t1 <= t0:
            return False
        t = np.linspace(t_vehicle, t1, 96)
        p = traj(t)
        along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
        ahead = (t >= t0) & (along <= self.sensing_range)
        if not ahead.any():
            return False
        d, _ = self.edf.query(p[ahead])
        return bool(np.any(d < self.config.epsilon))

    def warm_up(self) -> None:
        """One replan on an empty map, so the first real one does not pay for compilation."""
        from common.edf import TiledEdf
        from services.planner.optimizer import replan

        t = self.reference.t0 + 0.3 * (self.reference.t_end - self.reference.t0)
        replan(self.reference, self.reference, TiledEdf(), t, "htp", self.reference(t + 1.0), self.config)

    def replan(self, mode, guidance, t=None):
        from types import SimpleNamespace

        from services.planner.optimizer import replan

        try:
            result = replan(self.trajectory, self.reference, self.edf, self._t_start(t), mode,
                            None if guidance is None else np.asarray(guidance, dtype=float), self.config)
        except ValueError as exc:   # e.g. too close to the trajectory's end to free control points
            log.info("replan not possible: %s", exc)
            if self.state is not None:
                self._quiet_until = float(self.state.t) + 0.2
            return SimpleNamespace(status="infeasible", trajectory=self.trajectory, segment=None, iterations=0,
                                   evaluations=0, opt_ms=0.0, costs={}, message=str(exc))
        if str(getattr(result.status, "value", result.status)) == "ok":
            self.trajectory = result.trajectory
        elif self.state is not None:
            self._quiet_until = float(self.state.t) + 0.2
        return result


def make_core(scenario, args):
    """The planner core for a scenario (its reference built from the prior map):
    ``services.planner.core.PlannerCore``, or the interim one while that is missing."""
    try:
        from services.planner.core import PlannerCore
    except ImportError:
        log.warning("services.planner.core is not available; using the interim planner core")
        return InterimPlannerCore(scenario)
    return PlannerCore(scenario)


def run(args, core_factory=make_core, shutdown: Shutdown | None = None) -> int:
    scenario = load_scenario(args.scenario)
    if args.total_time is not None:
        scenario = scenario.with_total_time(args.total_time)
    core = core_factory(scenario, args)
    if hasattr(core, "warm_up"):
        t_warm = time.perf_counter()
        core.warm_up()
        log.info("planner warmed up in %.0f ms", (time.perf_counter() - t_warm) * 1e3)
    tc = transport_config_from_args(args)
    shutdown = shutdown or Shutdown()
    limits = msgs.Limits.for_world(scenario.world_size, margin=1.0)
    with Bus.open(tc, "planner", limits=limits) as bus:
        metrics = MetricsReporter(bus)
        node = PlannerNode(core, bus, metrics, args)
        bus.subscribe(msgs.State, node.on_state)
        bus.subscribe(msgs.EdfTile, node.on_tile)
        bus.subscribe(msgs.Guidance, node.on_guidance)
        bus.queryable(bus.keys.replan, node.on_query, label="planner/replan")

        def on_snapshot_reply(reply, recv_ns):
            if reply.ok is None:
                return
            try:
                node.on_tile(msgs.decode(msgs.EdfTile, reply.ok.payload.to_bytes(), limits), None, recv_ns)
            except msgs.DecodeError as exc:
                metrics.count("snapshot_bad_tiles")
                log.warning("bad tile in the snapshot: %s", exc)

        bus.get_async(bus.keys.edf_all, on_snapshot_reply, timeout=5.0, label="edf snapshot")
        bus.declare_alive()
        bus.start_stats_log(shutdown)
        metrics.start(shutdown)
        log.info("planner up: %s, mode %s", scenario.name, args.mode)
        try:
            node.run(shutdown)
        finally:
            metrics.flush()
            log.info("planner stopping (%s); %s", shutdown.reason or "done", bus.stats.summary())
    return 0
