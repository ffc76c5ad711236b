"""Lockstep flights: the sim, mapper, planner and operator cores wired in one process.

``htp fly --lockstep`` and ``htp bench paper`` (default) fly with this.  The same cores as
the process deployment, called directly in sim-time order:

- the sim steps at its physics rate; the planner and the operator see every state at
  ``state_hz``;
- depth frames (when due) -> ``MapperCore.integrate`` -> tile updates straight into the
  ``PlannerCore``'s distance field;
- FPV frames (when due, only when a pilot watches) -> the pilot -> clicks (at their due
  sim time) -> ``OperatorCore`` -> guidance + replan request -> ``PlannerCore.replan``
  (mode ``htp``); mode ``non_hg`` has no clicks: the planner replans only on obstacles;
- the planner's own check (``needs_replan``) every ``check_period_s`` of sim time; its
  safety stop (a braking trajectory when no replan avoids a known contact) and the resume
  after it are logged with reasons ``brake`` / ``resume`` and counted (``counters``:
  ``brakes``, ``brakes_late``, ``resumes``).

Optimization time is real: a replan started at sim time t takes its *measured* wall time
w, and its trajectory reaches the vehicle at t + w (the vehicle keeps flying the old one
meanwhile), while the planner is busy until then (a click arriving meanwhile waits in a
queue of one; a newer one replaces it, the older is answered ``busy``).  So a slow
optimizer flies worse, as it would in flight.  Everything else is deterministic given
the seed; ``opt_delay="none"`` (or a fixed number of seconds) makes the whole run
reproducible bit for bit.

``htp fly --lockstep --record PATH`` writes the flight as an MCAP session on the sim's clock
(states, tiles, trajectories, planner logs, events; no clicks): ``htp explain PATH`` reads it.

Stops at the sim's terminal event (finished, timeout, out of bounds).  A collision is
recorded and the flight goes on (``stop_on_collision`` ends it instead): the referee
decides, the report counts.
"""
from __future__ import annotations

import argparse
import collections
import logging
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from common import messages as msgs
from common.scenario import Scenario, load_scenario
from common.settings import add_variant_arguments, apply_settings
from deploy.report import FlightLog, build_report, contact_extras, write_report

log = logging.getLogger("htp.lockstep")

TERMINAL = ("finished", "timeout", "out_of_bounds")


@dataclass(frozen=True)
class LockstepConfig:
    """How the cores are stepped together."""

    state_hz: float = 100.0          # Hz, planner/operator state updates and the flown-path samples
    check_period_s: float = 0.1      # s (sim), the planner's own obstacle check period
    guidance_ttl_s: float = 1.0      # s (sim), a guidance point older than this no longer steers obstacle replans
    opt_delay: str | float = "measured"   # "measured" (optimizer wall time), "none", or a fixed delay in s
    map_delay_s: float = 0.0         # s (sim) from a depth frame to its tiles in the planner's map: the
    #                                  process deployment's depth -> tile -> planner latency (0: at once)
    stop_on_collision: bool = False
    max_time_s: float | None = None  # s (sim), hard stop (default: the sim's own timeout)
    settle_s: float = 3.0            # s (sim) past the trajectory's end after which an unfinished
    #                                  run stops (the referee would only time out at 2 T + 10 s)
    warm_up: bool = True             # one throwaway replan before the flight (JIT caches, imports)
    sim_overrides: dict = field(default_factory=dict)      # SimConfig field -> value
    mapper_overrides: dict = field(default_factory=dict)   # MapperConfig field -> value
    sim_settings: tuple = ()         # "FIELD=VALUE" for SimConfig (common.settings), after sim_overrides
    planner_settings: tuple = ()     # "FIELD=VALUE" for the default planner's PlannerConfig (dotted
    #                                  for nested ones: "replan.hg_time=arrival"); not with a planner_factory
    operator_settings: tuple = ()    # "FIELD=VALUE" for the OperatorConfig ("guidance.t_pred=1.5")
    pilot_settings: tuple = ()       # "FIELD=VALUE" for the synthetic pilot's PilotConfig

    def __post_init__(self):
        if not (self.state_hz > 0 and self.check_period_s > 0 and self.guidance_ttl_s >= 0):
            raise ValueError("LockstepConfig: state_hz and check_period_s must be > 0, guidance_ttl_s >= 0")
        if isinstance(self.opt_delay, str):
            if self.opt_delay not in ("measured", "none"):
                raise ValueError(f"opt_delay must be 'measured', 'none' or seconds, got {self.opt_delay!r}")
        elif not (math.isfinite(self.opt_delay) and self.opt_delay >= 0):
            raise ValueError(f"opt_delay must be >= 0 s, got {self.opt_delay!r}")
        if not (isinstance(self.map_delay_s, (int, float)) and math.isfinite(self.map_delay_s)
                and self.map_delay_s >= 0):
            raise ValueError(f"map_delay_s must be a number >= 0 s, got {self.map_delay_s!r}")


@dataclass
class _Job:
    """A replan request waiting for the planner."""

    request: msgs.ReplanRequest
    t_click: float          # sim time the click was issued (s)


def make_pilot(spec, seed: int, n_gates: int, config=None):
    """A pilot from a spec: "synthetic", "replay:PATH", "none"/None, or a pilot object;
    ``config``: the synthetic pilot's PilotConfig (default: the defaults)."""
    from services.operator.config import PilotConfig
    from services.operator.pilot import ReplayPilot, SyntheticPilot

    if spec is None or spec == "none":
        return None, "none"
    if not isinstance(spec, str):
        return spec, getattr(spec, "source", type(spec).__name__)
    if spec == "synthetic":
        return SyntheticPilot(seed, config or PilotConfig(), n_gates=n_gates), "synthetic"
    if spec.startswith("replay:"):
        path = spec.split(":", 1)[1]
        if not path:
            raise ValueError("pilot replay:PATH needs a path")
        return ReplayPilot(path), spec
    if spec == "console":
        raise ValueError("the console pilot needs a person in real time: use the process deployment (htp fly "
                         "without --lockstep, or htp up)")
    raise ValueError(f"pilot must be synthetic, replay:PATH or none, got {spec!r}")


def _delay_s(config: LockstepConfig, opt_ms: float) -> float:
    if config.opt_delay == "measured":
        return max(0.0, float(opt_ms)) / 1e3
    if config.opt_delay == "none":
        return 0.0
    return float(config.opt_delay)


def warm_up(reference) -> float:
    """One throwaway replan near an obstacle on ``reference`` so the optimizer's one-time
    costs (numba kernels loaded from cache, lazy imports: ~0.7 s) are not charged to the
    first replan of the flight.  Touches no planner state.  Returns its wall time, ms."""
    from common.edf import TiledEdf
    from services.planner.optimizer import replan

    w0 = time.perf_counter()
    t_mid = reference.t0 + 0.5 * (reference.t_end - reference.t0)
    p = reference(t_mid + 0.5)
    res = 0.05
    n = 40
    origin = np.floor((p - 1.0) / res) * res
    axes = [origin[i] + (np.arange(n) + 0.5) * res for i in range(3)]
    gx, gy, gz = np.meshgrid(*axes, indexing="ij")
    dist = np.sqrt((gx - p[0]) ** 2 + (gy - p[1]) ** 2 + (gz - p[2]) ** 2) - 0.3
    edf = TiledEdf.from_dense(np.clip(dist, 0.0, 1.0).astype(np.float32), origin, res, 1.0)
    for mode, g in (("htp", p + np.array([0.0, 0.0, 0.6])), ("non_hg", None)):
        try:
            replan(reference, reference, edf, t_mid, mode, g)
        except ValueError as exc:  # a warm-up must never stop a flight
            log.debug("warm-up replan: %s", exc)
    return (time.perf_counter() - w0) * 1e3


def _status(result) -> str:
    return str(getattr(result.status, "value", result.status))


def _costs(result) -> dict:
    return {str(k): float(v) for k, v in dict(getattr(result, "costs", {}) or {}).items() if np.isfinite(float(v))}


class _PlannerPort:
    """The planner core as the lockstep loop drives it.

    ``PlannerCore`` (services/planner/core.py): ``set_state(t, p, v)``, ``set_edf(field)``,
    ``handle_replan(mode, guidance, t_request, trigger)``, ``auto_replan(t)`` (it keeps
    the last guidance point for obstacle replans itself).  A core with the node-side
    interface (``on_state``, ``on_tile``, ``needs_replan``, ``replan(mode, guidance, t)``)
    is accepted too, with the lockstep keeping the guidance for it."""

    def __init__(self, core, mapper, mode: str, guidance_ttl_s: float):
        from common.edf import TiledEdf

        self.core = core
        self.mode = mode
        self.guidance_ttl_s = guidance_ttl_s
        self.native = hasattr(core, "handle_replan")
        self.edf = None
        if self.native:
            self.edf = TiledEdf(mapper.layout, d_max=mapper.d_max)
            core.set_edf(self.edf)
        self._guidance: tuple[float, np.ndarray] | None = None

    @property
    def trajectory(self):
        return self.core.trajectory

    @property
    def reference(self):
        return getattr(self.core, "reference_coarse", None) or self.core.reference

    def state(self, s) -> None:
        if self.native:
            self.core.set_state(float(s.t), s.p, s.v)
        else:
            self.core.on_state(s)

    def tile(self, update) -> None:
        if self.native:
            self.edf.apply(update)
        else:
            self.core.on_tile(update)

    def request(self, t: float, guidance, t_request, guidance_origin=None):
        """A click's replan; ``guidance_origin`` (the ray's camera) goes to a native core only
        (the node-side interface has no such argument)."""
        if guidance is not None:
            self._guidance = (t, np.asarray(guidance, dtype=float))
        if self.native:
            return self.core.handle_replan(self.mode, guidance, t_request, trigger="request",
                                           guidance_origin=guidance_origin)
        return self.core.replan(mode=self.mode, guidance=guidance, t=t_request)

    def auto(self, t: float):
        """The outcome of an obstacle replan, or None when none was needed; and the
        guidance point it used."""
        if self.native:
            out = self.core.auto_replan(t)
            if out is None:
                return None, None
            used = None
            res = getattr(out, "result", None)
            if res is not None and getattr(res, "t_guidance", None) is not None and self._guidance is not None:
                used = self._guidance[1]
            return out, used
        if not self.core.needs_replan():
            return None, None
        g = None
        if self.mode == "htp" and self._guidance is not None and t - self._guidance[0] <= self.guidance_ttl_s:
            g = self._guidance[1]
        return self.core.replan(mode=self.mode, guidance=g, t=None), g


class _SessionTap:
    """Writes a lockstep flight into an MCAP session laid out as ``htp record`` writes the bus
    (keys ``htp/lockstep/<suffix>``, msgpack): states, EDF tiles, trajectories (at the time
    they reach the vehicle), planner logs, referee events, and the person's clicks and guidance
    points -- what ``htp explain`` reads and ``replay:PATH`` re-issues; no FPV, depth, or
    replan requests and replies.  The clock is the sim's: every stamp and log time is
    ``T0_NS + t`` (there is no wall clock to speak of in lockstep)."""

    T0_NS = 1_000_000_000_000_000_000

    def __init__(self, path, metadata: dict):
        from common.recording import SessionWriter

        self.writer = SessionWriter(path, metadata)
        self.seq: dict[str, int] = {}

    def put(self, msg, t: float, keep_seq: bool = False) -> None:
        """Write ``msg`` at sim time ``t``, numbered per stream as a publisher does -- or, with
        ``keep_seq``, under its own seq (a click's and a guidance point's are their identity:
        ``Guidance.click_seq`` names the click)."""
        suffix = getattr(msg, "key_suffix", None) or msg.KEY
        stream = "map/edf" if suffix.startswith("map/edf") else suffix
        n = self.seq.get(stream, 0)
        self.seq[stream] = n + 1
        if not keep_seq:
            msg = replace(msg, seq=n)
        ns = self.T0_NS + int(round(t * 1e9))
        self.writer.write(f"htp/lockstep/{suffix}", msgs.encode(msg, stamp_ns=ns), ns)

    def close(self) -> None:
        self.writer.close()


def run_lockstep(scenario: str | Path | Scenario, mode: str = "htp", pilot="synthetic", total_time: float | None = None,
                 seed: int = 0, config: LockstepConfig = LockstepConfig(), planner_factory=None,
                 progress=None, session_path: str | Path | None = None) -> dict:
    """Fly one mission with all cores in this process; returns the flight report dict.

    ``scenario``: a Scenario, a path or a bundled name; ``mode``: "htp" or "non_hg";
    ``pilot``: "synthetic" | "replay:PATH" | "none" | a pilot object (ignored in non_hg:
    the baseline has no person); ``total_time``: mission time T, s (default: the
    scenario's); ``seed``: the pilot's and the sim's seed.  ``planner_factory(scenario)``
    builds the planner core (default ``PlannerCore(scenario)``).  ``progress(t)`` is called
    with the sim time now and then.  ``session_path``: also write the flight into this MCAP session
    (``_SessionTap``: for ``htp explain``).
    """
    from services.mapper.config import MapperConfig
    from services.mapper.core import MapperCore
    from services.operator.config import operator_configs
    from services.operator.core import ClickStatus, OperatorCore
    from services.sim.config import SimConfig
    from services.sim.core import SimCore

    if mode not in ("htp", "non_hg"):
        raise ValueError(f"mode must be 'htp' or 'non_hg', got {mode!r}")
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    if total_time is not None:
        sc = sc.with_total_time(total_time)
    wall0 = time.perf_counter()
    sim = SimCore(sc, apply_settings(replace(SimConfig(), **config.sim_overrides), config.sim_settings), seed=seed)
    mapper_cfg = replace(MapperConfig(), world_max=tuple(float(x) for x in sc.world_size),
                         range_max=sim.config.depth_range, **config.mapper_overrides)
    mapper = MapperCore(mapper_cfg)
    if planner_factory is not None and config.planner_settings:
        raise ValueError("LockstepConfig.planner_settings apply to the default planner, not to a planner_factory")
    if planner_factory is None:
        from services.planner.config import PlannerConfig
        from services.planner.core import PlannerCore, frozen_clock

        pcfg = apply_settings(PlannerConfig(mode=mode), config.planner_settings)
        brake_clock = time.perf_counter
        if config.opt_delay != "measured":
            # Reproducible runs: the planner's start-time margin must not follow measured
            # optimizer times either (PlannerConfig wants latency_safety > 0: a negligible one),
            # nor the brake's switch (charged with its own decision's wall time otherwise).
            brake_clock = frozen_clock
            fixed = 0.0 if config.opt_delay == "none" else float(config.opt_delay)
            pcfg = replace(pcfg, latency_safety=1e-9, min_latency_s=max(pcfg.min_latency_s, fixed))
            pcfg = pcfg.without_time_budgets()

        def planner_factory(s):
            return PlannerCore(s, pcfg, brake_clock=brake_clock)
    planner = _PlannerPort(planner_factory(sc), mapper, mode, config.guidance_ttl_s)
    operator_config, pilot_config = operator_configs(mode, config.operator_settings, config.pilot_settings)
    operator = OperatorCore(operator_config, sc.world_size)
    person, pilot_name = make_pilot(pilot if mode == "htp" else None, seed, len(sc.gates), pilot_config)
    if mode == "non_hg":
        pilot_name = "none"
    flight = FlightLog()

    reference = planner.reference
    warm_ms = warm_up(planner.core.reference) if config.warm_up else None
    sim.set_trajectory(planner.trajectory)
    reference_speed = reference.length() / sc.total_time_s

    dt = 1.0 / config.state_hz
    t_stop = config.max_time_s if config.max_time_s is not None else math.inf
    busy_until = -math.inf          # sim time the planner's current optimization ends
    queued: _Job | None = None
    next_check = 0.0
    end_kind = None
    next_progress = 0.0

    def record(t: float, reason: str, result, guidance, req: msgs.ReplanRequest | None, t_click: float | None):
        """Log one replan, hand its trajectory to the sim after the optimization time,
        answer the operator."""
        nonlocal busy_until
        status = _status(result)
        opt_ms = float(result.opt_ms)
        ran = status in ("ok", "infeasible")
        delay = _delay_s(config, opt_ms) if ran else 0.0
        busy_until = t + delay
        applied = None
        if status == "ok" or getattr(result, "applies", False):   # ok, or the planner's fallback
            applied = t + delay
            switch = getattr(result, "t_apply", None)    # a start that must switch at its knot
            sim.set_trajectory(result.trajectory, t_apply=applied if switch is None else max(applied, switch))
            flight.latency("replan_to_applied", delay * 1e3)
        segment = getattr(result, "segment", None)
        segment = None if segment is None else tuple(int(i) for i in segment)
        message = str(getattr(result, "message", "") or "")
        flight.replan(t, reason, status, opt_ms, int(result.iterations), int(result.evaluations), segment,
                      _costs(result), applied, None if guidance is None else np.asarray(guidance, dtype=float),
                      message)
        if tap is not None:
            if applied is not None:
                why = msgs.TrajectoryReason.GUIDANCE if reason == "guidance" else msgs.TrajectoryReason.OBSTACLE
                tap.put(msgs.TrajectoryMsg(t=t, seq=0, trajectory=result.trajectory, reason=why), applied)
            tap.put(msgs.PlannerLog(t=t, seq=0, reason=reason, status=status, opt_ms=opt_ms,
                                    iterations=int(result.iterations), evaluations=int(result.evaluations),
                                    segment=segment, costs=_costs(result),
                                    guidance=None if guidance is None else np.asarray(guidance, dtype=float),
                                    message=message), t)
        if req is not None:
            reply = msgs.ReplanReply(seq=req.seq, status=msgs.ReplanStatus(status), segment=segment,
                                     iterations=int(result.iterations), evaluations=int(result.evaluations),
                                     opt_ms=opt_ms, costs=_costs(result), request_stamp_ns=req.stamp_ns, t=t + delay)
            # Modelled click -> reply latency: waiting in the queue (sim time) + the optimization.
            latency_ms = (t - t_click + delay) * 1e3
            operator.on_reply(reply, received_ns=req.click_stamp_ns + int(latency_ms * 1e6), t=t + delay)
            flight.latency("click_to_reply", latency_ms)

    spent = dict.fromkeys(("sim", "depth_render", "mapper", "fpv_render", "pilot_operator", "planner"), 0.0)
    in_transit: collections.deque = collections.deque()   # (due sim time, frame time, tile updates)

    def deliver_tiles(now: float) -> None:
        """Hand the mapper's tile updates due by sim time ``now`` to the planner (and the
        recording): at their frame's time, or ``map_delay_s`` later."""
        while in_transit and in_transit[0][0] <= now:
            _, frame_t, updates = in_transit.popleft()
            for u in updates:
                planner.tile(u)
                if tap is not None:
                    tap.put(msgs.EdfTile.of(u, mapper.layout, mapper.d_max, t=frame_t), now)
    tap = None
    if session_path is not None:
        tap = _SessionTap(session_path, {"ns": "lockstep", "scenario": sc.name, "mode": mode, "pilot": pilot_name,
                                   "seed": str(seed), "total_time_s": str(sc.total_time_s), "deployment": "lockstep",
                                   "fpv_hfov_deg": str(float(sim.config.fpv_hfov_deg)),
                                   "excluded": "operator/request,operator/reply,sim/fpv,sim/depth"})
        tap.put(msgs.TrajectoryMsg(t=sim.t, seq=0, trajectory=planner.trajectory,
                                   reason=msgs.TrajectoryReason.INITIAL), sim.t)

    try:
        while not sim.done and sim.t < t_stop:
            w_step = time.perf_counter()
            sim.step(dt)
            spent["sim"] += time.perf_counter() - w_step
            t = sim.t
            state = sim.state()
            flight.sample(t, state.p, state.v)
            operator.on_state(state)
            planner.state(state)
            if tap is not None:
                tap.put(msgs.State.of(state), t)

            for ev in sim.events():
                kind = str(getattr(ev.kind, "value", ev.kind))
                flight.event(ev.t, kind, ev.gate, ev.detail)
                if tap is not None:
                    tap.put(msgs.Event(t=ev.t, kind=msgs.EventKind(kind), gate=ev.gate, detail=ev.detail), ev.t)
                if person is not None:
                    person.on_event(ev)
                if kind in TERMINAL:
                    end_kind = kind
                elif kind == "collision" and config.stop_on_collision:
                    end_kind = "collision"
            if end_kind is not None:
                break
            if t > planner.trajectory.t_end + config.settle_s:
                end_kind = "trajectory_end"
                break

            deliver_tiles(t)
            if sim.depth_due():
                w_r = time.perf_counter()
                frame = sim.depth_frame()
                w0 = time.perf_counter()
                spent["depth_render"] += w0 - w_r
                updates = mapper.integrate(frame)
                w1 = time.perf_counter()
                in_transit.append((t + config.map_delay_s, frame.t, updates))
                deliver_tiles(t)
                w2 = time.perf_counter()
                spent["mapper"] += w2 - w0
                if updates:
                    flight.latency("depth_to_tile", (w1 - w0) * 1e3)
                    if not config.map_delay_s:
                        flight.latency("tile_to_planner", (w2 - w1) * 1e3)
                    flight.count("tiles", len(updates))
                flight.count("depth_frames")

            clicks = []
            w_p = time.perf_counter()
            if person is not None:
                if sim.fpv_due():
                    fpv = sim.fpv_frame()
                    w_f = time.perf_counter()
                    spent["fpv_render"] += w_f - w_p
                    w_p = w_f
                    operator.on_fpv(fpv)
                    clicks = person.observe(fpv, t)
                    flight.count("fpv_frames")
                else:
                    clicks = person.poll(t)
            elif sim.fpv_due():
                sim.skip_fpv()
            for click in clicks:
                outcome = operator.click(click)
                if tap is not None:
                    for m in (outcome.click, outcome.guidance):
                        if m is not None:
                            tap.put(m, t, keep_seq=True)
                rec = click.to_dict() if hasattr(click, "to_dict") else dict(vars(click))
                rec["status"] = outcome.status.name.lower()
                flight.click(rec)
                if outcome.status is not ClickStatus.OK:
                    flight.count("clicks_rejected")
                    continue
                if queued is not None:   # a newer click replaces the one waiting for the planner
                    flight.replan(t, "guidance", "busy", guidance=queued.request.guidance,
                                  message="replaced by a newer click before the planner took it")
                    operator.on_reply(msgs.ReplanReply(seq=queued.request.seq, status=msgs.ReplanStatus.BUSY),
                                      received_ns=queued.request.click_stamp_ns, t=t)
                queued = _Job(outcome.request, t)
            w_pl = time.perf_counter()
            spent["pilot_operator"] += w_pl - w_p

            if t >= busy_until:
                if queued is not None:
                    job, queued = queued, None
                    g = None if job.request.guidance is None else np.asarray(job.request.guidance, dtype=float)
                    record(t, "guidance", planner.request(t, g, job.request.t, job.request.guidance_origin), g,
                           job.request, job.t_click)
                elif t >= next_check:
                    next_check = t + config.check_period_s
                    outcome, used = planner.auto(t)
                    if outcome is not None:
                        # the planner's safety stop and its resume are obstacle replans with their own trigger
                        trigger = str(getattr(outcome, "trigger", "obstacle"))
                        reason = trigger if trigger in ("brake", "resume") else "obstacle"
                        if reason != "obstacle":
                            flight.count(f"{reason}s")
                            if getattr(getattr(outcome, "brake", None), "late", False):
                                flight.count("brakes_late")
                        record(t, reason, outcome, used, None, None)
            spent["planner"] += time.perf_counter() - w_pl
            if progress is not None and t >= next_progress:
                progress(t)
                next_progress = t + 1.0
    finally:
        if tap is not None:
            tap.close()

    if end_kind is None and not sim.done:
        end_kind = "max_time"
    wall = time.perf_counter() - wall0
    extras = {"end": end_kind, "wall_time_s": wall, "rtf_achieved": sim.t / wall if wall > 0 else None,
              "opt_delay": config.opt_delay, "sim_time_s": sim.t, "warm_up_ms": warm_ms,
              "wall_s_by_part": {k: round(v, 3) for k, v in spent.items()},
              "session": operator.session(), **contact_extras(flight, sc, sim.world)}
    return build_report(flight, scenario=sc.name, mode=mode, pilot=pilot_name, seed=seed, deployment="lockstep",
                        total_time_s=sc.total_time_s, mean_speed_mps=reference_speed, gates_total=len(sc.gates),
                        end_time_s=sim.t, extras=extras)


# ----------------------------------------------------------------------------------------
# htp fly --lockstep
# ----------------------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments when run on its own (``htp fly --lockstep`` uses deploy/fly.py's)."""
    parser.add_argument("--scenario", required=True, help="scenario name or TOML")
    parser.add_argument("--mode", choices=("htp", "non_hg"), default="htp", help="htp or non_hg (default htp)")
    parser.add_argument("--pilot", default="synthetic", help="synthetic | replay:PATH | none")
    parser.add_argument("--total-time", type=float, default=None, help="mission time T, s (default: the scenario's)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the pilot and the sim")
    parser.add_argument("--report", type=Path, default=Path("out/flight.json"))
    add_variant_arguments(parser)
    parser.add_argument("--record", type=Path, default=None, help="also write the flight as an MCAP session")


def run(args) -> int:
    """``htp fly --lockstep``: fly, write the report, print the summary."""
    from deploy.report import summary_line

    try:
        cfg = LockstepConfig(sim_settings=tuple(getattr(args, "sim_set", None) or ()),
                             planner_settings=tuple(getattr(args, "planner_set", None) or ()),
                             operator_settings=tuple(getattr(args, "operator_set", None) or ()),
                             pilot_settings=tuple(getattr(args, "pilot_set", None) or ()))
        report = run_lockstep(args.scenario, args.mode, args.pilot, args.total_time, args.seed, cfg,
                              session_path=getattr(args, "record", None))
    except ValueError as exc:
        raise SystemExit(f"htp fly --lockstep: {exc}") from None
    path = write_report(report, args.report)
    try:
        from deploy.fly import print_summary

        print_summary(report, path)
    except ImportError:
        print(summary_line(report))
        print(f"report: {path}")
    return 0 if report.get("finished") else 3
