"""``htp explain SESSION.mcap [...]``: why did a recorded flight collide?

For each collision event of a recorded session (``htp record`` / ``htp fly --record``) this
reads back what the system knew and did before it, all from the recording:

- **first in the map**: replaying the recorded EDF tiles in receive order, the first tile
  after which the map shows a surface within ``vehicle radius + SEEN_MARGIN_M`` of the
  vehicle's position at the collision -- the sim time of its depth frame (the tile's ``t``)
  and the sim time it was received, hence how long before the collision the planner could
  have known;
- **trajectories** received in the ``window`` s before the collision: each one's reason,
  the true clearance of its path around the collision time (against the scenario's meshes,
  ``services.sim.world.World``) and what the map said there when it was published;
- **tracking**: the vehicle's distance from the trajectory it was flying at the collision, and
  over the ``LAG_WINDOW_S`` before it how far the vehicle's acceleration trailed the reference's
  (the trajectory in force at each state) and the reference's largest jerk;
- **contact**: how long it lasted and how deep the vehicle's centre went (signed distance
  from the recorded states: a graze stays outside, a flight through a box goes inside);
- **replans** in the window (``planner/log``): reason, status, optimization time and, for
  the failed ones, the planner's own account (why infeasible, why it did not brake);
- **room to stop**: the vehicle's speed when the surface reached the map, the path it flew from
  then to the collision, and the path a stop from that speed takes with the planner's brake;
- **guidance** given in the window (``operator/guidance``): each point's true clearance, and that
  of the straight line to it from where the vehicle was at its click; and the same for the point
  the last successful guidance replan took (its ``planner/log``) -- did the person's point the
  plan followed lead clear of every surface (the plan did not follow it closely enough) or into one;
- a one-line **verdict** from those facts: the plan itself cleared the surface (the vehicle
  left it: *tracking*), the surface was never in the map (*unseen*), or it was in the map
  ``dt`` s before -- with more path to go than a stop takes (*seen in time*: the replans had
  room and did not clear it) or less (*seen late*: too late to stop, a swerve was all that was
  left) -- and what the replans after that did, and where the guidance followed led.

Each **missed gate** (crossed its plane outside the opening) is explained too
(``explain_misses``): where every trajectory of the window before it, and the one flown, crossed
the gate's plane, where each guidance point's line from the vehicle met that plane, and the
replans (a brake and resume before it show) -- verdict *planned outside* (the plan crossed outside
the opening), *tracking* (it crossed inside, the vehicle did not) or *planned past*.

With several sessions (``htp explain a.mcap b.mcap ...``, e.g. a bench's ``--sessions``) each is
explained and tables count the verdicts per surface hit and per gate missed.

Times: sim seconds.  A message's sim time of arrival is its recorder receive time mapped
through the recorded states (receive wall clock -> state ``t``), so it is the recorder's
view, within a few ms of the services'.  Needs ``map/edf``, ``sim/state``, ``sim/event``
and ``planner/trajectory`` in the recording (``htp fly --record`` keeps them by default).
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from common import messages as msgs
from common.recording import read_metadata, read_session
from deploy.report import contact_depths, surface_hit

log = logging.getLogger("htp.explain")

SEEN_MARGIN_M = 0.1     # m beyond the vehicle radius: a mapped surface this near the contact point "is seen"
CONTACT_HALF_S = 0.25   # s either side of the collision over which a trajectory's clearance is taken
LAG_WINDOW_S = 0.6      # s before a collision over which the vehicle's acceleration is compared with the
#                         reference's: the vehicle lags a reference whose acceleration turns faster than it
#                         can tilt (a 4.3 m/s flight drifted 0.34 m off after a 9 m/s^2 lag, jerk 124 m/s^3)


@dataclass
class TrajectoryLook:
    """One trajectory received before a collision."""

    seq: int
    reason: str
    t_received: float          # sim s (recorder's view)
    clearance_true: float      # m, least signed distance of its path to a surface around the collision
    #                            (centre line; < 0: through a solid)
    map_said: float            # m, the map's distance at that worst point when it was received


@dataclass
class GuidanceLook:
    """One guidance point given before a collision."""

    t: float                   # sim s of its click (of the replan, for the point a replan took)
    point: list[float]         # m, world frame
    clearance_point: float     # m, signed distance of the point to the nearest surface (true geometry)
    clearance_line: float      # m, least signed distance of the straight line to it from the vehicle's
    #                            position at ``t`` (would flying straight there have cleared?)


@dataclass
class ReplanLook:
    t: float
    reason: str
    status: str
    opt_ms: float
    message: str = ""          # the planner's account (why infeasible, why no brake)


@dataclass
class CollisionExplanation:
    """What was known and done before one collision (see the module docstring)."""

    t: float
    detail: str
    position: list[float]                     # m, vehicle centre at the collision
    radius: float                             # m, the vehicle's collision sphere
    seen_depth_t: float | None = None         # sim s of the depth frame of the first tile showing it
    seen_received_t: float | None = None      # sim s that tile was received
    tracked_seq: int | None = None            # the trajectory flown at the collision
    tracking_error: float | None = None       # m, vehicle position - that trajectory at the collision
    deepest: float | None = None              # m, least signed distance of the vehicle centre to a
    #                                           surface during the contact (< 0: inside the solid)
    contact_s: float | None = None            # s the contact lasted (states until sd > radius + 0.05)
    accel_lag: float | None = None            # m/s^2, largest |reference acceleration - the vehicle's| in
    #                                           the LAG_WINDOW_S before the collision (the reference: the
    #                                           trajectory in force at each state)
    accel_lag_t: float | None = None          # sim s it was largest
    ref_jerk: float | None = None             # m/s^3, the reference's largest jerk in that window
    seen_speed: float | None = None           # m/s, the vehicle's speed when the surface reached the map
    seen_path_m: float | None = None          # m flown from then to the collision
    stop_m: float | None = None               # m a stop from that speed takes (the planner's brake)
    trajectories: list[TrajectoryLook] = field(default_factory=list)
    replans: list[ReplanLook] = field(default_factory=list)
    guidance: list[GuidanceLook] = field(default_factory=list)    # given in the window
    guidance_followed: GuidanceLook | None = None   # the point of the last ok guidance replan in the window
    verdict: str = ""

    @property
    def seen_before_s(self) -> float | None:
        """s between the surface reaching the map and the collision (None: never before)."""
        if self.seen_received_t is None or self.seen_received_t > self.t:
            return None
        return self.t - self.seen_received_t


def explain_session(path: str | Path, scenario=None, window_s: float = 1.5) -> list[CollisionExplanation]:
    """The explanations of every collision in the session at ``path``, in time order.

    ``scenario``: a Scenario or a name/path (default: the one in the recording's metadata),
    for the true geometry and the vehicle radius.  ``window_s``: s before a collision whose
    trajectories and replans are listed.  Raises ValueError when the recording lacks what
    is needed (no states, or no scenario to be found).
    """
    from common.edf import TiledEdf
    from services.sim.vehicle import VehicleParams
    from services.sim.world import World

    if not (np.isfinite(window_s) and window_s > 0):
        raise ValueError(f"window must be > 0 s, got {window_s!r}")
    scenario = _scenario(path, scenario)
    vehicle = VehicleParams.from_overrides(scenario.vehicle)
    radius = float(vehicle.radius)

    # pass 1: states and events (small); pass 2 streams the rest in receive order (tiles
    # are 64 KiB each: a flight's are not held in memory)
    track, events, skipped = _states_and_events(path)
    _, st_t, st_p, st_a, st_v = track
    sim_time, position = _clocks(track)

    out = [CollisionExplanation(t=float(e.t), detail=e.detail, position=position(float(e.t)).tolist(), radius=radius)
           for e in sorted(events, key=lambda e: e.t) if e.kind is msgs.EventKind.COLLISION]
    if not out:
        return []
    world = World(scenario)
    points = np.array([c.position for c in out])
    edf = TiledEdf()
    flown: list[tuple[float, msgs.TrajectoryMsg]] = []   # (sim t received, message)
    for m in read_session(path):
        suffix = m.suffix()
        if not (suffix.startswith("map/edf") or suffix in ("planner/trajectory", "planner/log", "operator/guidance")):
            continue
        msg = _decoded(m)
        if msg is None:
            skipped += 1
        elif isinstance(msg, msgs.EdfTile):
            try:
                edf.apply(msg.to_edf_wire())
            except ValueError:          # a tile of another layout
                skipped += 1
                continue
            d, _ = edf.query(points)
            for c, di in zip(out, d):
                if c.seen_depth_t is None and di < radius + SEEN_MARGIN_M:
                    c.seen_depth_t, c.seen_received_t = float(msg.t), sim_time(m.log_time_ns)
        elif isinstance(msg, msgs.TrajectoryMsg):
            t_rx = sim_time(m.log_time_ns)
            _put_in_force(flown, t_rx, msg)
            for c in out:
                if c.t - window_s <= t_rx <= c.t:
                    c.trajectories.append(_look(msg, t_rx, c, world, edf))
        elif isinstance(msg, msgs.PlannerLog):
            for c in out:
                if c.t - window_s <= msg.t <= c.t:
                    c.replans.append(ReplanLook(float(msg.t), str(msg.reason), str(msg.status),
                                                float(msg.opt_ms), msg.message))
                    if msg.reason == "guidance" and msg.status == "ok" and msg.guidance is not None:
                        c.guidance_followed = _guidance_look(float(msg.t), msg.guidance, position(float(msg.t)),
                                                             world)
        elif isinstance(msg, msgs.Guidance):
            for c in out:
                if c.t - window_s <= msg.t <= c.t:
                    c.guidance.append(_guidance_look(float(msg.t), msg.p, position(float(msg.t)), world))
    if skipped:
        log.warning("%s: %d recorded messages could not be decoded and were skipped", path, skipped)
    for c in out:
        [contact] = contact_depths(st_t, st_p, [c.t], world.signed_distance, c.radius)
        c.deepest, c.contact_s = contact["deepest_m"], contact["duration_s"]
        before = [(t, tm) for t, tm in flown if t <= c.t]
        _accel_lag(c, before, st_t, st_a)
        if c.seen_before_s is not None:
            _room_to_stop(c, st_t, st_p, st_v, float(vehicle.max_accel))
        if before:
            traj = before[-1][1].trajectory
            c.tracked_seq = int(before[-1][1].seq)
            if traj.t0 <= c.t <= traj.t_end:
                c.tracking_error = float(np.linalg.norm(traj(c.t) - np.asarray(c.position)))
        c.verdict = _verdict(c)
    return out


def _scenario(path, scenario):
    """``scenario`` (a Scenario, a name or a path), or the one in the recording's metadata."""
    from common.scenario import Scenario, load_scenario

    if scenario is None:
        scenario = read_metadata(path).get("scenario")
        if not scenario:
            raise ValueError(f"{path}: no scenario in the recording's metadata; pass one")
    return scenario if isinstance(scenario, Scenario) else load_scenario(scenario)


def _put_in_force(flown: list, t_rx: float, msg: msgs.TrajectoryMsg) -> None:
    """Add trajectory ``msg`` received at sim ``t_rx`` s to ``flown`` ((sim s in force, message),
    in time order): in force from its receipt, or from its switch time (a start that keeps only
    pos .. acc); like the vehicle (SimCore.set_trajectory), it drops the ones still pending then."""
    t_force = t_rx if msg.t_apply is None else max(t_rx, float(msg.t_apply))
    while flown and flown[-1][0] >= t_force:
        flown.pop()
    flown.append((t_force, msg))


def _states_and_events(path) -> tuple[tuple[np.ndarray, ...], list, int]:
    """A session's states as arrays in sim-time order -- (receive wall ns, t s, p m, a m/s^2,
    v m/s) -- its referee events, and how many of those messages did not decode.  Raises
    ValueError without states."""
    states, events, skipped = [], [], 0
    for m in read_session(path, ("sim/state", "sim/event")):
        msg = _decoded(m)
        if msg is None:
            skipped += 1
        elif isinstance(msg, msgs.State):
            states.append((m.log_time_ns, msg))
        else:
            events.append(msg)
    if not states:
        raise ValueError(f"{path}: no sim/state messages recorded")
    track = (np.array([w for w, _ in states], dtype=np.float64), np.array([s.t for _, s in states]),
             np.array([s.p for _, s in states]), np.array([s.a for _, s in states]),
             np.array([s.v for _, s in states]))
    order = np.argsort(track[1], kind="stable")
    return tuple(x[order] for x in track), events, skipped


def _clocks(track):
    """(sim_time(receive wall ns) -> sim s, position(sim s) -> (3,) m) from the states."""
    st_w, st_t, st_p = track[:3]

    def sim_time(wall_ns: int) -> float:
        return float(np.interp(wall_ns, st_w, st_t))

    def position(t: float) -> np.ndarray:
        return np.array([np.interp(t, st_t, st_p[:, i]) for i in range(3)])
    return sim_time, position


@dataclass
class Crossing:
    """Where a path crosses a gate's plane (gate frame: lateral, up from its centre, m)."""

    t: float
    lateral: float
    up: float
    inside: bool               # inside the opening


@dataclass
class MissLook:
    """One trajectory received before a missed gate, and where it crossed the gate's plane."""

    seq: int
    reason: str
    t_received: float
    crossing: Crossing | None  # None: its path does not cross the plane around the miss


@dataclass
class MissExplanation:
    """What was planned and asked before a gate was missed (``htp explain``)."""

    t: float
    gate: int                                 # index into the scenario's gates
    detail: str
    tracked_seq: int | None = None            # the trajectory flown when the vehicle crossed the plane
    planned: Crossing | None = None           # where that trajectory crossed it
    trajectories: list[MissLook] = field(default_factory=list)
    replans: list[ReplanLook] = field(default_factory=list)
    guidance: list[tuple[float, list[float], Crossing | None]] = field(default_factory=list)
    #                                           (t, point, where the line from the vehicle through it
    #                                           crosses the plane)
    verdict: str = ""


def _plane_crossing(points: np.ndarray, times: np.ndarray, gate) -> Crossing | None:
    """The first crossing of ``gate``'s plane in its flight direction by the polyline ``points``
    (N, 3) m at ``times`` (N,) s, or None."""
    g = gate.to_gate_frame(points)
    k = np.flatnonzero((g[:-1, 0] < 0) & (g[1:, 0] >= 0))
    if k.size == 0:
        return None
    i = int(k[0])
    w = -g[i, 0] / (g[i + 1, 0] - g[i, 0])
    x = points[i] + w * (points[i + 1] - points[i])
    lat, up = (float(v) for v in gate.to_gate_frame(x)[1:])
    return Crossing(float(times[i] + w * (times[i + 1] - times[i])), lat, up, bool(gate.in_opening(x)))


def _trajectory_crossing(traj, gate, lo: float, hi: float) -> Crossing | None:
    lo, hi = max(lo, traj.t0), min(hi, traj.t_end)
    if hi <= lo:
        return None
    t = np.linspace(lo, hi, 401)
    return _plane_crossing(traj(t), t, gate)


def explain_misses(path: str | Path, scenario=None, window_s: float = 1.5) -> list[MissExplanation]:
    """The explanations of every gate missed in the session at ``path`` (crossed its plane
    outside the opening; not "skipped"), in time order: the trajectories received in the
    ``window_s`` before and where each crossed the gate's plane, the one flown, the replans, and
    where each guidance point aimed (the line from the vehicle through it, at the plane).  The
    verdict: *planned outside* (the trajectory flown crossed outside the opening), *tracking*
    (it crossed inside, the vehicle did not) or *planned past* (it did not cross the plane)."""
    if not (np.isfinite(window_s) and window_s > 0):
        raise ValueError(f"window must be > 0 s, got {window_s!r}")
    scenario = _scenario(path, scenario)
    track, events, skipped = _states_and_events(path)
    sim_time, position = _clocks(track)
    out = [MissExplanation(float(e.t), int(e.gate), e.detail) for e in sorted(events, key=lambda e: e.t)
           if e.kind is msgs.EventKind.GATE_MISSED and e.gate is not None and "missed" in e.detail
           and 0 <= int(e.gate) < len(scenario.gates)]
    if not out:
        return []
    flown: list[tuple[float, msgs.TrajectoryMsg]] = []
    for m in read_session(path, ("planner/trajectory", "planner/log", "operator/guidance")):
        msg = _decoded(m)
        if msg is None:
            skipped += 1
            continue
        t_rx = sim_time(m.log_time_ns) if isinstance(msg, msgs.TrajectoryMsg) else None
        for c in out:
            gate = scenario.gates[c.gate]
            if t_rx is not None:
                if c.t - window_s <= t_rx <= c.t:
                    c.trajectories.append(MissLook(int(msg.seq), msg.reason.value, t_rx,
                                                   _trajectory_crossing(msg.trajectory, gate, t_rx, c.t + 1.0)))
            elif c.t - window_s <= msg.t <= c.t:
                if isinstance(msg, msgs.PlannerLog):
                    c.replans.append(ReplanLook(float(msg.t), str(msg.reason), str(msg.status), float(msg.opt_ms),
                                                msg.message))
                elif isinstance(msg, msgs.Guidance):
                    start, point = position(float(msg.t)), np.asarray(msg.p, dtype=float)
                    far = start + 50.0 * (point - start) / max(float(np.linalg.norm(point - start)), 1e-9)
                    c.guidance.append((float(msg.t), point.tolist(),
                                       _plane_crossing(np.stack([start, far]), np.array([msg.t, msg.t]), gate)))
        if t_rx is not None:
            _put_in_force(flown, t_rx, msg)
    if skipped:
        log.warning("%s: %d recorded messages could not be decoded and were skipped", path, skipped)
    for c in out:
        before = [tm for t, tm in flown if t <= c.t]
        if before:
            c.tracked_seq = int(before[-1].seq)
            c.planned = _trajectory_crossing(before[-1].trajectory, scenario.gates[c.gate], c.t - window_s, c.t + 1.0)
        c.verdict = _miss_verdict(c)
    return out


def _miss_verdict(c: MissExplanation) -> str:
    if c.planned is None:
        kind = (f"planned past: the trajectory flown (seq {c.tracked_seq}) does not cross the gate's plane "
                "around the miss" if c.tracked_seq is not None else "no trajectory recorded")
    else:
        where = f"({c.planned.lateral:+.2f}, {c.planned.up:+.2f}) m from its centre"
        kind = (f"tracking: the trajectory flown (seq {c.tracked_seq}) crossed the plane inside the opening, at "
                f"{where}; the vehicle did not" if c.planned.inside else
                f"planned outside: the trajectory flown (seq {c.tracked_seq}) crossed the plane at {where}, outside "
                "the opening")
    stops = [r for r in c.replans if r.reason in ("brake", "resume")]
    if stops:
        kind += "; " + ", ".join(f"{r.reason} at t={r.t:.2f} s ({r.status})" for r in stops) + " before it"
    if c.guidance:
        t, _, aim = c.guidance[-1]
        kind += (f"; the last guidance (t={t:.2f} s) aimed " + ("past the plane" if aim is None else
                 f"{'inside' if aim.inside else 'outside'} the opening, at ({aim.lateral:+.2f}, {aim.up:+.2f}) m"))
    return kind


def _accel_lag(c: CollisionExplanation, flown: list, st_t: np.ndarray, st_a: np.ndarray) -> None:
    """Set ``c.accel_lag`` / ``accel_lag_t`` / ``ref_jerk`` over the LAG_WINDOW_S before the
    collision from the states' accelerations and the trajectories in force (``flown``: (sim s
    in force, TrajectoryMsg) in time order)."""
    idx = np.flatnonzero((st_t >= c.t - LAG_WINDOW_S) & (st_t <= c.t))
    starts = [t for t, _ in flown]
    lag = np.full(idx.size, -np.inf)
    jerk = np.zeros(idx.size)
    for n, i in enumerate(idx):
        k = int(np.searchsorted(starts, st_t[i], side="right")) - 1
        if k < 0:
            continue
        traj = flown[k][1].trajectory
        if traj.t0 <= st_t[i] <= traj.t_end:
            lag[n] = float(np.linalg.norm(traj(float(st_t[i]), 2) - st_a[i]))
            jerk[n] = float(np.linalg.norm(traj(float(st_t[i]), 3)))
    if idx.size and np.isfinite(lag.max()):
        n = int(np.argmax(lag))
        c.accel_lag, c.accel_lag_t, c.ref_jerk = float(lag[n]), float(st_t[idx[n]]), float(jerk.max())


def _room_to_stop(c: CollisionExplanation, st_t: np.ndarray, st_p: np.ndarray, st_v: np.ndarray,
                  max_accel: float) -> None:
    """The vehicle's speed when the surface reached the map, the path it flew from then to the
    collision, and how far a stop from that speed takes with the planner's brake
    (``PlannerConfig.brake_decel_fraction`` x ``max_accel`` m/s^2, ``brake_onset_s``): a surface
    seen with less path to go than that was seen too late to stop for."""
    from services.planner.config import PlannerConfig
    from services.planner.core import stop_warp

    k = int(np.clip(np.searchsorted(st_t, c.seen_received_t), 0, st_t.size - 1))
    c.seen_speed = float(np.linalg.norm(st_v[k]))
    inside = (st_t >= c.seen_received_t) & (st_t <= c.t)
    path = np.vstack([st_p[inside], np.asarray(c.position)[None, :]])
    c.seen_path_m = float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1)))
    cfg = PlannerConfig()
    _, sigma = stop_warp(c.seen_speed, cfg.brake_decel_fraction * max_accel, cfg.brake_onset_s)
    c.stop_m = c.seen_speed * float(sigma[-1])


def _decoded(m):
    """A recorded message's typed form, or None when it does not decode (it is skipped)."""
    try:
        return m.decode()
    except msgs.DecodeError:
        return None


def _look(traj_msg, t_rx: float, c: CollisionExplanation, world, edf) -> TrajectoryLook:
    traj = traj_msg.trajectory
    lo, hi = max(traj.t0, t_rx, c.t - CONTACT_HALF_S), min(traj.t_end, c.t + CONTACT_HALF_S)
    if hi <= lo:
        return TrajectoryLook(int(traj_msg.seq), traj_msg.reason.value, t_rx, float("nan"), float("nan"))
    pts = traj(np.linspace(lo, hi, 101))
    true = world.signed_distance(pts)      # signed: a path through a solid must not read as clear
    k = int(np.argmin(true))
    mapped, _ = edf.query(pts[k:k + 1])
    return TrajectoryLook(int(traj_msg.seq), traj_msg.reason.value, t_rx, float(true[k]), float(mapped[0]))


def _guidance_look(t: float, point, start: np.ndarray, world, samples: int = 200) -> GuidanceLook:
    """The true clearances of a guidance ``point`` (3,) m given at sim ``t`` s and of the straight
    line to it from ``start`` (3,) m, the vehicle's position then."""
    point = np.asarray(point, dtype=float)
    line = start + np.linspace(0.0, 1.0, samples)[:, None] * (point - start)
    sd = world.signed_distance(line)
    return GuidanceLook(float(t), point.tolist(), float(sd[-1]), float(sd.min()))


def _guidance_clause(c: CollisionExplanation) -> str:
    """Where the guidance the plan last followed led, for the verdict ("" without one)."""
    g = c.guidance_followed
    if g is None:
        return ""
    if g.clearance_line >= c.radius:
        return (f"; the guidance last followed (replan at t={g.t:.2f} s) led clear: a straight line to its point "
                f"cleared every surface by {g.clearance_line:.2f} m")
    return (f"; the guidance last followed (replan at t={g.t:.2f} s) led into a surface: a straight line to its "
            f"point came within {g.clearance_line:.2f} m of one, less than the {c.radius:.2f} m radius")


def guidance_kind(c: CollisionExplanation) -> str | None:
    """"clear" when a straight line to the point of the last ok guidance replan before the
    collision cleared every surface by the vehicle's radius, "into" when it did not, None
    when no guidance replan succeeded in the window."""
    g = c.guidance_followed
    if g is None:
        return None
    return "clear" if g.clearance_line >= c.radius else "into"


def _verdict(c: CollisionExplanation) -> str:
    return _verdict_core(c) + _guidance_clause(c)


def _verdict_core(c: CollisionExplanation) -> str:
    tracked = next((tl for tl in reversed(c.trajectories) if tl.seq == c.tracked_seq), None)
    if tracked is not None and np.isfinite(tracked.clearance_true) and tracked.clearance_true >= c.radius:
        err = "" if c.tracking_error is None else f"; the vehicle was {c.tracking_error:.2f} m off it"
        if c.accel_lag is not None:
            err += (f"; its acceleration trailed the reference's by up to {c.accel_lag:.1f} m/s^2 (t={c.accel_lag_t:.2f}"
                    f" s; the reference's jerk up to {c.ref_jerk:.0f} m/s^3)")
        return (f"tracking: the trajectory flown (seq {tracked.seq}) cleared every surface by "
                f"{tracked.clearance_true:.3f} m >= the {c.radius:.2f} m radius{err}")
    ahead = c.seen_before_s
    if ahead is None:
        return "unseen: the surface hit was not in the map before the collision"
    after = [r for r in c.replans if r.t >= c.seen_received_t]
    statuses = ", ".join(f"{r.reason} {r.status}" for r in after) or "none"
    kind, room = "seen late", ""
    if c.stop_m is not None:
        in_time = c.seen_path_m >= c.stop_m
        kind = "seen in time" if in_time else "seen late"
        room = (f", {c.seen_path_m:.1f} m of path to go: {'more' if in_time else 'less'} than the {c.stop_m:.1f} m "
                f"a stop from {c.seen_speed:.1f} m/s takes")
    return (f"{kind}: in the map {ahead:.2f} s before the collision (depth frame at t={c.seen_depth_t:.2f} s, "
            f"received {1e3 * (c.seen_received_t - c.seen_depth_t):.0f} ms later){room}; replans after that: {statuses}")


def report(explanations: list[CollisionExplanation]) -> str:
    """The explanations as text, one block per collision."""
    if not explanations:
        return "no collision in this session"
    lines = []
    for i, c in enumerate(explanations, 1):
        p = ", ".join(f"{x:.2f}" for x in c.position)
        lines.append(f"collision {i} at t={c.t:.2f} s, vehicle at ({p}): {c.detail}")
        lines.append(f"  verdict: {c.verdict}")
        if c.deepest is not None:
            depth = (f"{-c.deepest:.3f} m inside the solid" if c.deepest < 0
                     else f"{c.deepest:.3f} m from the surface (radius {c.radius:.2f} m)")
            lines.append(f"  contact: {c.contact_s:.2f} s, the centre at its deepest {depth}")
        if c.tracking_error is not None:
            lines.append(f"  flying trajectory {c.tracked_seq}, {c.tracking_error:.3f} m off it")
        if c.trajectories:
            lines.append("  trajectories received   seq  reason     at t s   path clearance m   map said m")
            for tl in c.trajectories:
                lines.append(f"  {'':22s}{tl.seq:5d}  {tl.reason:9s} {tl.t_received:7.2f}   {tl.clearance_true:16.3f}"
                             f"   {tl.map_said:10.3f}")
        if c.guidance or c.guidance_followed:
            lines.append("  guidance                t s   point                  point clearance m   straight line m")
            rows = [("given", g) for g in c.guidance]
            if c.guidance_followed is not None:
                rows.append(("last followed", c.guidance_followed))
            for name, g in rows:
                pt = "(" + ", ".join(f"{x:.1f}" for x in g.point) + ")"
                lines.append(f"  {name:>18s}  {g.t:7.2f}   {pt:22s}{g.clearance_point:17.2f}   {g.clearance_line:15.2f}")
        lines += _replan_lines(c.replans)
    return "\n".join(lines)


def _replan_lines(replans: list[ReplanLook]) -> list[str]:
    """The replans of a window as table lines, with the planner's account of each (a failed one's
    reason, a fallback or a brake; an ok one that waited for the gate being passed)."""
    if not replans:
        return []
    lines = ["  replans                 t s  reason     status        opt ms"]
    for r in replans:
        said = f"  {r.message[:160]}" if r.message else ""
        lines.append(f"  {'':20s}{r.t:7.2f}  {r.reason:9s}  {r.status:12s} {r.opt_ms:7.1f}{said}")
    return lines


def verdict_kind(c: CollisionExplanation) -> str:
    """The verdict's kind: "tracking", "seen in time", "seen late" or "unseen"."""
    return c.verdict.split(":", 1)[0]


def report_misses(misses: list[MissExplanation]) -> str:
    """The missed gates as text, one block each ("" when none)."""
    lines = []
    for i, c in enumerate(misses, 1):
        lines.append(f"missed gate {i} at t={c.t:.2f} s: {c.detail}")
        lines.append(f"  verdict: {c.verdict}")
        if c.trajectories:
            lines.append("  trajectories received   seq  reason     at t s   crosses the plane at (lateral, up) m")
            for tl in c.trajectories:
                x = tl.crossing
                where = "-" if x is None else f"({x.lateral:+.2f}, {x.up:+.2f}) {'inside' if x.inside else 'outside'}"
                lines.append(f"  {'':22s}{tl.seq:5d}  {tl.reason:9s} {tl.t_received:7.2f}   {where}")
        if c.guidance:
            lines.append("  guidance given          t s   aims at the plane (lateral, up) m")
            for t, _, x in c.guidance:
                where = "past it" if x is None else f"({x.lateral:+.2f}, {x.up:+.2f}) {'inside' if x.inside else 'outside'}"
                lines.append(f"  {'':20s}{t:7.2f}   {where}")
        lines += _replan_lines(c.replans)
    return "\n".join(lines)


def miss_kind(c: MissExplanation) -> str:
    """The missed gate's verdict kind: "planned outside", "tracking" or "planned past"."""
    return c.verdict.split(":", 1)[0]


def summary(explained: dict) -> str:
    """Over several sessions ({path: explanations}): how many collisions had each verdict,
    in all and per surface hit ("hit gate6")."""
    kinds = ("tracking", "seen in time", "seen late", "unseen")
    led = ("clear", "into")
    by_surface: dict[str, Counter] = {}
    for explanations in explained.values():
        for c in explanations:
            counts = by_surface.setdefault(surface_hit(c.detail), Counter())
            counts[verdict_kind(c)] += 1
            if guidance_kind(c) is not None:
                counts[guidance_kind(c)] += 1
    total = sum((counts for counts in by_surface.values()), Counter())
    flights = sum(1 for explanations in explained.values() if explanations)
    heads = kinds + tuple(f"guided {k}" for k in led)
    lines = [f"{sum(total[k] for k in kinds)} collision(s) in {flights} of {len(explained)} session(s); "
             "guided clear / into: the guidance the plan last followed before it led clear of every surface "
             "in a straight line, or into one",
             f"{'surface':<22}" + "".join(f"{k:>14}" for k in heads)]

    def row(name, counts):
        return f"{name:<22}" + "".join(f"{counts[k]:>14}" for k in kinds + led)
    for surface, counts in sorted(by_surface.items(), key=lambda item: -sum(item[1][k] for k in kinds)):
        lines.append(row(surface, counts))
    lines.append(row("all", total))
    return "\n".join(lines)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("sessions", nargs="+", metavar="session",
                   help="MCAP file written by htp record, htp fly --record or htp bench paper --sessions; with "
                        "several, each is explained and a table counts the verdicts")
    p.add_argument("--scenario", default=None, help="scenario name or TOML (default: the recording's metadata)")
    p.add_argument("--window", type=float, default=1.5, help="s before each collision to list (default 1.5)")
    p.add_argument("--json", dest="json_path", default=None,
                   help="also write the explanations as JSON here (one session: a list of collisions; "
                        "several: a list of {session, collisions, misses})")


def summary_misses(missed: dict) -> str:
    """Over several sessions ({path: miss explanations}): the missed gates per gate and verdict
    ("" when none)."""
    kinds = ("planned outside", "tracking", "planned past")
    by_gate: dict[str, Counter] = {}
    for misses in missed.values():
        for c in misses:
            by_gate.setdefault(c.detail.split(" ")[0], Counter())[miss_kind(c)] += 1
    if not by_gate:
        return ""
    total = sum(by_gate.values(), Counter())
    lines = [f"{sum(total.values())} gate(s) missed in {sum(1 for m in missed.values() if m)} of {len(missed)} "
             "session(s)", f"{'gate':<22}" + "".join(f"{k:>17}" for k in kinds)]
    for gate, counts in sorted(by_gate.items(), key=lambda item: -sum(item[1].values())):
        lines.append(f"{gate:<22}" + "".join(f"{counts[k]:>17}" for k in kinds))
    lines.append(f"{'all':<22}" + "".join(f"{total[k]:>17}" for k in kinds))
    return "\n".join(lines)


def run(args) -> int:
    explained, missed, failed = {}, {}, 0
    for path in args.sessions:
        try:
            explained[path] = explain_session(path, args.scenario, args.window)
            missed[path] = explain_misses(path, args.scenario, args.window)
        except (OSError, ValueError) as exc:
            print(f"htp explain: {exc}", file=sys.stderr)
            failed += 1
        except Exception as exc:   # a file that is not an MCAP session
            print(f"htp explain: cannot read {path}: {exc}", file=sys.stderr)
            failed += 1
    several = len(args.sessions) > 1
    for path, explanations in explained.items():
        text = report(explanations) + ("\n" + report_misses(missed[path]) if missed[path] else "")
        print(f"== {path}\n{text}\n" if several else text)
    if several and explained:
        print(summary(explained))
        if summary_misses(missed):
            print("\n" + summary_misses(missed))
    if args.json_path and explained:
        def rows(explanations):
            return [dict(asdict(c), seen_before_s=c.seen_before_s) for c in explanations]

        data = ([{"session": path, "collisions": rows(e), "misses": [asdict(c) for c in missed[path]]}
                 for path, e in explained.items()] if several else rows(next(iter(explained.values()))))
        Path(args.json_path).write_text(json.dumps(_finite(data), indent=1, allow_nan=False))
    return 2 if failed else 0


def _finite(obj):
    """``obj`` with every non-finite float replaced by None (JSON has no NaN)."""
    if isinstance(obj, float):
        return obj if np.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m deploy.explain", description=__doc__.split("\n\n")[0])
    add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
