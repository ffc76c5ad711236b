"""``htp planner --scenario PATH``: the planner service — PlannerCore on the bus.

- builds the reference from the prior map (in the core) and publishes it as the first
  trajectory (``reason = initial``), again every second until the vehicle's state shows up;
- (re)started mid-flight: when the first state shows the vehicle off the trajectory
  (e.g. holding after its last trajectory ran out), the core re-times the reference and
  the re-timed trajectory is published (``initial``) and re-sent (same seq) every
  ``CONFIRM_PERIOD_S`` until the vehicle's states show it tracking it (a publication
  sent before the router routes it to the sim is lost otherwise);
- subscribes ``sim/state``, ``map/edf/**`` (after a snapshot get on start) and
  ``operator/guidance``;
- serves ``planner/replan``: a request is validated on the zenoh thread (malformed ->
  ``reply_err {"error", "message"}``; no state / no map -> an immediate reply with that
  status; braking or resuming -> ``busy`` at once, as the core would answer it), then
  queued for the worker; when the bounded queue is full, the oldest waiting request is
  answered ``busy`` and the new one queued (the newest guidance wins);
- replans on its own when the upcoming trajectory within the sensing range comes closer
  than epsilon to an obstacle of the current EDF (the core decides); checked whenever
  tiles have been applied and at least every ``--check-period`` s.  Such a replan gives
  way to a request that arrives while it runs: it stops at its best point (applied if it
  is collision-free, never braking on it), the request is served, and the obstacle is
  checked again right after;
- publishes every new trajectory on ``planner/trajectory`` and every replan (also failed
  ones) on ``planner/log``; a get on ``planner/current`` answers the last one (a sim that
  restarts mid-flight asks for it).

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
import sys
import time
from dataclasses import dataclass

import numpy as np

from common import messages as msgs
from common.scenario import load_scenario
from common.settings import apply_settings
from common.transport import (Bus, MetricsReporter, Shutdown, add_transport_arguments, transport_config_from_args,
                              tune_for_latency)
from services.planner.core import REFUSED_WHILE_BRAKING
from services.planner.optimizer import field_bias

log = logging.getLogger("htp.planner")

# Extension key: a get answers the last published trajectory (a restarted sim asks for it).
CURRENT_KEY = "planner/current"
CONFIRM_PERIOD_S = 0.5     # wall s between re-sends of a re-timed trajectory not yet tracked
CONFIRM_TRIES = 40         # re-sends at most
CONFIRM_TOL_M = 0.3        # m: a state this close to the trajectory, after it was sent, confirms it
MAP_SETTLE_S = 0.005       # wall s from a tile's arrival to the obstacle check it brings forward
SLOW_QUEUE_MS = 10.0       # a request that waited longer for the worker is logged with what held it
SLOW_SERVE_MS = 15.0       # a request served slower than this is logged with where the time went
WARM_UP_RESEND_S = 0.05    # s after the first state the current trajectory is sent once more.  A zenoh
#                            session spends ~10 ms of CPU once, in the put that follows its first large
#                            *transmitted* one by more than ~10 ms (measured with bare zenoh: 6 kB
#                            payloads, none at 100 B).  Without the resend that was the first click's
#                            trajectory -- "request 0 served in 17-23 ms: trajectory published 12-18
#                            ms" in 4 of 10 flights; repeating the initial trajectory 50 ms after the
#                            first did it in 2 of 16 (before the sim subscribes nothing is transmitted)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", required=True, help="scenario TOML; the reference is built from its prior")
    parser.add_argument("--total-time", type=float, default=None, help="mission total time, s (default: scenario)")
    parser.add_argument("--mode", choices=("htp", "non_hg"), default="htp",
                        help="mode of the planner's own (obstacle) replans")
    parser.add_argument("--queue", type=int, default=1,
                        help="replan requests waiting at most (default 1); when full, the oldest is answered busy")
    parser.add_argument("--check-period", type=float, default=0.05,
                        help="wall s between the planner's own obstacle checks (it also checks "
                             "whenever new map tiles arrive)")
    parser.add_argument("--no-warm-up", dest="warm_up", action="store_false",
                        help="skip the optimizer warm-up call before going live")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="override a PlannerConfig field (repeatable; dotted for nested ones), "
                             "e.g. --set replan.hg_time=arrival --set knot_refinement=2")
    add_transport_arguments(parser)


@dataclass
class _Job:
    """A queued replan request with its query (replied by the worker)."""

    request: msgs.ReplanRequest
    query: object
    received_ns: int
    behind: str = "idle"       # what the worker was doing when the request arrived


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
        self.log_lock = threading.Lock()   # planner/log entries come from two threads
        self.current: msgs.TrajectoryMsg | None = None   # the last published trajectory
        self.last_tile_stamp = 0
        self.retime_checked = False
        self.confirm: dict | None = None   # a re-timed trajectory awaiting the vehicle's tracking
        self._warm_up_at: float | None = None   # monotonic s of the warm-up resend (WARM_UP_RESEND_S)
        self._steps: collections.deque = collections.deque(maxlen=64)   # (ns, label): the worker's last steps
        self.doing = "idle"                # the worker's current step (a waiting request logs it)
        from common.edf import TiledEdf

        self.edf = TiledEdf()          # the planner's map; follows the mapper's layout (first tile)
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
        self.metrics.latency("request_to_planner", (recv_ns - req.stamp_ns) / 1e6)
        if not self.have_state.is_set():
            self._reply_now(query, req, msgs.ReplanStatus.NO_STATE)
            return
        if not self.have_map and not self._map_pending():
            self._reply_now(query, req, msgs.ReplanStatus.NO_MAP)
            return
        refuses = getattr(self.core, "refuses_requests", None)
        if refuses is not None and refuses():
            # braking or resuming: the core would answer busy -- at once, not after the
            # obstacle replans that keep the worker busy meanwhile (a click waited 40-50 ms)
            self.metrics.count("requests_busy_braking")
            self._reply_now(query, req, msgs.ReplanStatus.BUSY)
            self._publish_log(reason="guidance", status="busy", request_seq=req.seq, trajectory_seq=None,
                              opt_ms=0.0, iterations=0, evaluations=0, segment=None, costs={},
                              guidance=req.guidance, message=REFUSED_WHILE_BRAKING)
            return
        with self.cv:
            # Newest guidance wins: when the queue is full, the oldest waiting request is
            # answered busy and the new one takes its place (as in the lockstep runner).
            dropped = self.jobs.popleft() if len(self.jobs) >= self.args.queue else None
            self.jobs.append(_Job(req, query, recv_ns, self.doing))
            self.cv.notify()
        if dropped is not None:
            self.metrics.count("requests_busy")
            self._reply_now(dropped.query, dropped.request, msgs.ReplanStatus.BUSY)

    def on_current_query(self, query) -> None:
        """``planner/current``: the last published trajectory (a sim that (re)starts asks)."""
        cur = self.current
        if cur is not None:
            query.reply(self.bus.keys.key(CURRENT_KEY), msgs.encode(cur, stamp_ns=time.time_ns()))

    def _request_waiting(self) -> bool:
        """Whether a replan request waits for the worker (polled by its obstacle replans,
        which give way: a person's click is not kept waiting behind them).  Unlocked: a
        deque's length is read atomically."""
        return bool(self.jobs)

    def _map_pending(self) -> bool:
        with self.cv:
            return bool(self.tiles)

    def _reply_now(self, query, req: msgs.ReplanRequest, status: msgs.ReplanStatus) -> None:
        reply = msgs.ReplanReply(seq=req.seq, status=status, request_stamp_ns=req.stamp_ns,
                                 t=None if self.state is None else self.state.t)
        query.reply(self.bus.keys.replan, msgs.encode(reply))
        query.drop()

    # -- worker thread --------------------------------------------------------------
    def publish_trajectory(self, reason: msgs.TrajectoryReason, replan_seq=None, trigger_ns=None,
                           t_apply: float | None = None) -> int:
        seq = self.traj_seq
        self.traj_seq += 1
        t = 0.0 if self.state is None else self.state.t
        msg = msgs.TrajectoryMsg(t=t, seq=seq, trajectory=self.core.trajectory, reason=reason,
                                 replan_seq=replan_seq, trigger_stamp_ns=trigger_ns, t_apply=t_apply)
        self.current = msg
        self.pub_traj.send(msg)
        self.metrics.count("trajectories")
        return seq

    def _apply_inputs(self, with_tiles: bool = True) -> int:
        """Hand the latest state and (``with_tiles``) the waiting tiles to the core; returns
        the number of tiles applied.  A request that arrives meanwhile goes first: the tiles
        not yet applied go back to the front of the inbox (measured: requests waited up to
        43 ms behind a burst of tiles)."""
        applied, had_map = 0, self.have_map
        with self.cv:
            if with_tiles:
                tiles, self.tiles = self.tiles, []
            else:
                tiles = []
            state = self.state
        if state is not None:
            self.core.set_state(state.t, state.p, state.v)
            self.metrics.t = state.t
        for i, tile in enumerate(tiles):
            if self.jobs and had_map:      # (the first map is applied whole: the request needs it)
                with self.cv:
                    self.tiles[:0] = tiles[i:]
                break
            try:
                self.edf.apply(tile.to_edf_wire())
            except ValueError as exc:   # a tile of another layout: dropped, counted
                self.metrics.count("tiles_rejected")
                log.warning("tile %s rejected: %s", tile.index, exc)
                continue
            if self.core.edf is not self.edf:
                self.core.set_edf(self.edf)
                self._check_truncation()
            now = time.time_ns()
            self.metrics.latency("tile_to_planner", (now - tile.stamp_ns) / 1e6)
            self.last_tile_stamp = max(self.last_tile_stamp, tile.stamp_ns)
            self.have_map = True
            applied += 1
        if applied:
            self.metrics.count("tiles_applied", applied)
        return applied

    @property
    def doing(self) -> str:
        """The worker's current step; setting it also notes the time, for :meth:`_trail`."""
        return self._doing

    @doing.setter
    def doing(self, label: str) -> None:
        self._doing = label
        self._steps.append((time.time_ns(), label))

    def _trail(self, since_ns: int, until_ns: int) -> str:
        """The worker's steps between two wall times (ns), each with the ms it took of that
        span, in order: "obstacle check 30.2 ms, inputs 0.4 ms" (what a request waited for)."""
        steps = list(self._steps) + [(until_ns, None)]
        spent: dict[str, float] = {}
        for (start, label), (end, _) in zip(steps, steps[1:]):
            overlap = min(end, until_ns) - max(start, since_ns)
            if overlap > 0:
                spent[label] = spent.get(label, 0.0) + overlap / 1e6
        return ", ".join(f"{label} {ms:.1f} ms" for label, ms in spent.items()) or "nothing noted"

    def _check_truncation(self) -> None:
        """Warn when the map is truncated below the distances the planner acts on (its cost's
        epsilon + margin + half a voxel, plus a voxel diagonal for the interpolation): beyond
        d_max every place reads as d_max, so a map truncated too short hides obstacles from
        the cost and the check (MapperConfig.d_max)."""
        r = self.core.config.replan
        needed = r.epsilon + r.epsilon_margin + field_bias(self.edf) + math.sqrt(3.0) * self.edf.layout.resolution
        if self.edf.d_max < needed - 1e-9:
            log.warning("the map is truncated at d_max %.3f m, below the %.3f m the planner's collision cost "
                        "and check read (epsilon %.2f + margin %.2f + voxel): raise the mapper's --d-max",
                        self.edf.d_max, needed, r.epsilon, r.epsilon_margin)

    def run(self, shutdown: Shutdown) -> None:
        next_check = 0.0
        next_initial = 0.0
        while not shutdown.requested:
            with self.cv:
                if not self.jobs and not self.tiles:
                    # woken by a request or a tile, else at the next check (at most 0.1 s
                    # on, so that a shutdown is seen)
                    self.cv.wait(timeout=min(max(next_check - time.monotonic(), 0.001), 0.1))
                job = self.jobs.popleft() if self.jobs else None
                self.doing = "inputs"
            try:
                # A waiting request goes first: the tiles of the last few ms wait for it
                # (they are applied right after), the newest state does not.
                if self._apply_inputs(with_tiles=job is None or not self.have_map):
                    # the map changed: check it soon, not only at the period -- MAP_SETTLE_S
                    # on, so that the tiles of one depth cloud (published together) make one check
                    next_check = min(next_check, time.monotonic() + MAP_SETTLE_S)
                if not self.have_state.is_set() and time.monotonic() >= next_initial:
                    self.publish_trajectory(msgs.TrajectoryReason.INITIAL)
                    next_initial = time.monotonic() + 1.0
                if self.have_state.is_set() and not self.retime_checked:
                    self._retime_on_first_state()
                    self._warm_up_at = time.monotonic() + WARM_UP_RESEND_S
                if self._warm_up_at is not None and time.monotonic() >= self._warm_up_at:
                    # the vehicle flies: send its trajectory once more (same seq, it changes
                    # nothing), so that the session's one-time cost is paid now (WARM_UP_RESEND_S)
                    self._warm_up_at = None
                    if self.current is not None:
                        self.pub_traj.send(self.current)
                        self.metrics.count("trajectory_resends")
                if self.confirm is not None:
                    self._confirm_tracking()
                if job is not None:
                    self.doing = "request"
                    self._serve(job)
                elif time.monotonic() >= next_check and self.have_state.is_set() and self.have_map:
                    self.doing = "obstacle check"
                    next_check = time.monotonic() + self.args.check_period
                    trigger_ns = time.time_ns()
                    # it gives way to a waiting request, and to a shutdown (Ctrl-C does not wait
                    # for a replan that is being cut short anyway)
                    outcome = self.core.auto_replan(
                        interrupt=lambda: self._request_waiting() or shutdown.requested)
                    if shutdown.requested:
                        break
                    if getattr(getattr(outcome, "result", None), "interrupted", False):
                        # a click came in: it is served next, and the obstacle checked right after it
                        self.metrics.count("obstacle_replans_interrupted")
                        next_check = time.monotonic()
                    if outcome is not None:
                        self.doing = "publish"
                        # the safety stop and its resume publish as obstacle trajectories, log their trigger
                        trigger = getattr(outcome, "trigger", "obstacle")
                        self._record(outcome, "obstacle", None, trigger_ns, None,
                                     log_reason=trigger if trigger in ("brake", "resume") else "obstacle")
            except Exception:
                self.metrics.count("worker_errors")
                log.exception("planner worker step failed (the service keeps running)")
                if job is not None:
                    try:
                        job.query.reply_err(msgs.encode_map({"error": "internal", "message": "planner failed"}))
                        job.query.drop()
                    except Exception:
                        pass
            finally:
                self.doing = "idle"

    def _retime_on_first_state(self) -> None:
        """First state: re-time the core if the vehicle is off its trajectory, publish."""
        self.retime_checked = True
        state = self.state
        if state is None or not hasattr(self.core, "retime"):
            return
        if self.core.retime(float(state.t), state.p, state.v):
            log.info("vehicle off the trajectory at t=%.2f s (p %s): reference re-timed", state.t,
                     np.round(state.p, 2))
            self.metrics.count("retimed")
            self.publish_trajectory(msgs.TrajectoryReason.INITIAL)
            # checked once the re-timed trajectory moves (the hold before it proves nothing)
            self.confirm = {"t": float(state.t) + 1.0, "next": time.monotonic() + CONFIRM_PERIOD_S, "tries": 0}

    def _confirm_tracking(self) -> None:
        """Re-send the current trajectory (same seq: the sim takes it again, unchanged)
        until a state after it was sent lies on it."""
        state, cur, c = self.state, self.current, self.confirm
        traj = self.core.trajectory
        if state is not None and state.t > c["t"] and traj.t0 <= state.t <= traj.t_end \
                and np.linalg.norm(traj(float(state.t)) - state.p) < CONFIRM_TOL_M \
                and np.linalg.norm(traj(float(state.t), 1) - state.v) < 1.0:
            log.info("re-timed trajectory tracked at t=%.2f s", state.t)
            self.confirm = None
            return
        if time.monotonic() >= c["next"] and cur is not None:
            if c["tries"] >= CONFIRM_TRIES:
                log.warning("the vehicle does not track the re-timed trajectory; giving up re-sending")
                self.confirm = None
                return
            c["tries"] += 1
            c["next"] = time.monotonic() + CONFIRM_PERIOD_S
            self.pub_traj.send(cur)
            self.metrics.count("trajectory_resends")

    def _serve(self, job: _Job) -> None:
        req = job.request
        t_serve_ns = time.time_ns()
        waited_ms = (t_serve_ns - job.received_ns) / 1e6
        self.metrics.latency("planner_queue", waited_ms)
        if waited_ms > SLOW_QUEUE_MS:
            self.metrics.count(f"requests_waited_behind_{job.behind.replace(' ', '_')}")
            log.info("request %d waited %.1f ms for the worker (busy with: %s; spent on: %s)", job.request.seq,
                     waited_ms, job.behind, self._trail(job.received_ns, t_serve_ns))
        cpu0_ns = time.thread_time_ns()
        try:
            outcome = self.core.handle_replan(req.mode.value, req.guidance, req.t, trigger="request",
                                              guidance_origin=req.guidance_origin)
        except ValueError as exc:   # a request the core refuses (time outside the trajectory, ...)
            self.metrics.count("requests_refused")
            job.query.reply_err(msgs.encode_map({"error": msgs.ErrorCode.OUT_OF_RANGE.value, "message": str(exc)}))
            job.query.drop()
            return
        result = outcome
        t_replanned_ns = time.time_ns()
        # the vehicle's trajectory first, then the person's reply; the log entry waits for both
        traj_seq = self._publish_result(outcome, "guidance", req.seq, req.stamp_ns)
        t_published_ns = time.time_ns()
        reply = msgs.ReplanReply(seq=req.seq, status=msgs.ReplanStatus(_status(result)),
                                 trajectory=result.trajectory if getattr(result, "applies", _status(result) == "ok")
                                 else None,
                                 segment=tuple(int(i) for i in result.segment) if result.segment is not None else None,
                                 iterations=int(result.iterations), evaluations=int(result.evaluations),
                                 opt_ms=float(result.opt_ms), costs=_finite(result.costs),
                                 request_stamp_ns=req.stamp_ns, t=None if self.state is None else self.state.t,
                                 t_start=_finite_or_none(getattr(result, "t_start", None)))
        job.query.reply(self.bus.keys.replan, msgs.encode(reply))
        job.query.drop()
        t_replied_ns = time.time_ns()
        serve_ms = (t_replied_ns - t_serve_ns) / 1e6
        self.metrics.latency("planner_serve", serve_ms)
        if serve_ms > SLOW_SERVE_MS:
            # the worker's own CPU time says whether it computed or waited for a core (or the GIL)
            cpu_ms = (time.thread_time_ns() - cpu0_ns) / 1e6
            self.metrics.count("requests_served_slowly")
            log.info("request %d served in %.1f ms: replan %.1f ms (optimizer %.1f ms, %d evaluations), "
                     "trajectory published %.1f ms, reply sent %.1f ms; the worker ran %.1f ms of it (%.0f %%)",
                     req.seq, serve_ms, (t_replanned_ns - t_serve_ns) / 1e6, float(result.opt_ms),
                     int(result.evaluations), (t_published_ns - t_replanned_ns) / 1e6,
                     (t_replied_ns - t_published_ns) / 1e6, cpu_ms, 100.0 * cpu_ms / serve_ms)
        self._publish_log_of(outcome, "guidance", req.seq, traj_seq, req.guidance)

    def _record(self, result, reason: str, request_seq, trigger_ns, guidance,
                log_reason: str | None = None) -> int | None:
        """Publish the new trajectory (if any) and the replan's log entry (its reason
        ``log_reason``, default ``reason``: "brake" / "resume" for the core's safety stop)."""
        traj_seq = self._publish_result(result, reason, request_seq, trigger_ns)
        self._publish_log_of(result, reason if log_reason is None else log_reason, request_seq, traj_seq, guidance)
        return traj_seq

    def _publish_result(self, result, reason: str, request_seq, trigger_ns) -> int | None:
        """Publish the replan's trajectory if it has one to fly (ok, or the core's fallback);
        returns its seq, else None."""
        if _status(result) == "ok" or getattr(result, "applies", False):
            return self.publish_trajectory(msgs.TrajectoryReason(reason), request_seq, trigger_ns,
                                           getattr(result, "t_apply", None))
        return None

    def _publish_log_of(self, result, log_reason: str, request_seq, traj_seq, guidance) -> None:
        used = getattr(getattr(result, "result", None), "guidance", None)     # the optimizer's L_hg point
        if used is not None and guidance is not None and np.allclose(used, guidance):
            used = None
        self._publish_log(reason=log_reason, status=_status(result), request_seq=request_seq,
                          trajectory_seq=traj_seq, opt_ms=result.opt_ms, iterations=result.iterations,
                          evaluations=result.evaluations, segment=result.segment, costs=result.costs,
                          guidance=guidance, message=str(getattr(result, "message", "") or ""), hg_point=used)

    def _publish_log(self, *, reason, status, request_seq, trajectory_seq, opt_ms, iterations, evaluations,
                     segment, costs, guidance, message, hg_point=None) -> None:
        """One ``planner/log`` entry (from the worker, or the zenoh thread for a busy reply)."""
        self.metrics.count(f"replans_{reason}_{status}")
        with self.log_lock:
            seq, self.log_seq = self.log_seq, self.log_seq + 1
            self.pub_log.send(msgs.PlannerLog(
                t=0.0 if self.state is None else self.state.t, seq=seq, reason=reason, status=status,
                request_seq=request_seq, trajectory_seq=trajectory_seq, opt_ms=float(opt_ms),
                iterations=int(iterations), evaluations=int(evaluations),
                segment=None if segment is None else tuple(int(i) for i in segment),
                costs=_finite(costs), guidance=None if guidance is None else np.asarray(guidance, dtype=float),
                message=message, hg_point=None if hg_point is None else np.asarray(hg_point, dtype=float)))


def _finite_or_none(x) -> float | None:
    return None if x is None or not np.isfinite(float(x)) else float(x)


def _status(result) -> str:
    return str(getattr(result.status, "value", result.status))


def _finite(costs) -> dict:
    out = {}
    for k, v in dict(costs or {}).items():
        v = float(v)
        if np.isfinite(v):
            out[str(k)] = v
    return out


def make_core(scenario, args):
    """The planner core for a scenario (its reference built from the prior map)."""
    from dataclasses import replace

    from services.planner.config import PlannerConfig
    from services.planner.core import PlannerCore

    config = replace(PlannerConfig(), mode=getattr(args, "mode", None) or "htp")
    settings = list(getattr(args, "set", None) or [])
    try:
        config = apply_settings(config, settings)
        if settings:
            log.info("planner settings: %s", ", ".join(settings))
    except ValueError as exc:
        print(f"htp planner: --set: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    return PlannerCore(scenario, config)


def warm_up(core) -> None:
    """One optimizer call on an empty map, so the first real replan does not pay for the
    compilation of the optimizer's kernels (seconds).  The core's state is not touched."""
    from common.edf import TiledEdf
    from services.planner.optimizer import replan

    ref = core.reference
    t = ref.t0 + 0.3 * (ref.t_end - ref.t0)
    replan(ref, ref, TiledEdf(), t, "htp", ref(t + 1.0), core.config.replan)


def run(args, core_factory=make_core, shutdown: Shutdown | None = None) -> int:
    scenario = load_scenario(args.scenario)
    if args.total_time is not None:
        scenario = scenario.with_total_time(args.total_time)
    core = core_factory(scenario, args)
    if getattr(args, "warm_up", True) and hasattr(core, "reference") and hasattr(core, "config"):
        t_warm = time.perf_counter()
        try:
            core.warm_up() if hasattr(core, "warm_up") else warm_up(core)
            log.info("planner warmed up in %.0f ms", (time.perf_counter() - t_warm) * 1e3)
        except Exception as exc:  # only a first-call delay is at stake
            log.warning("warm-up failed: %s", exc)
    tc = transport_config_from_args(args)
    tune_for_latency()
    shutdown = shutdown or Shutdown()
    limits = msgs.Limits.for_world(scenario.world_size, margin=1.0)
    with Bus.open(tc, "planner", limits=limits) as bus:
        metrics = MetricsReporter(bus)
        node = PlannerNode(core, bus, metrics, args)
        bus.subscribe(msgs.State, node.on_state)
        bus.subscribe(msgs.EdfTile, node.on_tile)
        bus.subscribe(msgs.Guidance, node.on_guidance)
        bus.queryable(bus.keys.replan, node.on_query, label="planner/replan")
        bus.queryable(bus.keys.key(CURRENT_KEY), node.on_current_query, label=CURRENT_KEY)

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
