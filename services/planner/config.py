"""Planner parameters (frozen, units in comments).  Defaults follow the paper (VI-A)."""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from common.reference import ReferenceConfig
from services.planner.optimizer import Mode, ReplanConfig


@dataclass(frozen=True)
class PlannerConfig:
    """What the planner core needs besides the scenario.

    ``knot_refinement``: the reference is built with about 2.5 m segments (paper VI-D) and
    the planner replans on that curve refined ``knot_refinement`` times (exact knot
    insertion).  With the start state fixed C4 (5 control points), a change takes about
    2-3 knot spacings to build up; at the reference's 0.6 s spacing that is longer than
    the 1 s guidance horizon (t_pred), at half of it guidance is followed (see
    BENCHMARKS.md, "Planner").  Flights (BENCHMARKS.md, "Flights") need a quarter: a
    pole on the reference is sensed 2.5 m (0.4-0.6 s) ahead and the click beside it lands
    about 0.7 s before it; at a x2 grid (0.36 s on short_course) the rigid start leaves
    too little of that to swerve within the 10 m/s^2 limit, at x4 (0.18 s) it suffices.
    ``replan.max_free`` is raised with it so the horizon keeps its length in seconds.

    ``brake*`` / ``resume*``: the safety stop (PlannerCore, "Braking").  An obstacle
    replan that finds no collision-free span leaves the vehicle on a trajectory known to
    come closer than ``brake_clearance`` to an obstacle; when that contact is within the
    stopping distance (plus ``brake_margin_s`` of travel) the planner switches to the same
    path slowed to a stop, and resumes once the vehicle has (nearly) stopped.  Soccer flights
    (BENCHMARKS.md) grazed at 0.17-0.20 m after such infeasible streaks, ~0.5 s before the
    contact, at 4-6 m/s with the 2.5 m sensing range."""

    reference: ReferenceConfig = field(default_factory=ReferenceConfig)
    # replan.max_tilt_rate stays off (the paper's L_fea): with the vehicle's 6 rad/s it took the rotated
    # gates' touches at 4.3 m/s from 7 to 0 in 30 lockstep runs, but made the optimizer ~1.5x slower
    # and the process flights were no cleaner (BENCHMARKS.md, "Tilt rate"); --planner-set
    # replan.max_tilt_rate=6 flies it (for_scenario then takes a scenario's max_body_rate)
    replan: ReplanConfig = field(default_factory=lambda: ReplanConfig(max_free=14))
    knot_refinement: int = 4          # working grid = reference grid / this
    mode: Mode = Mode.HTP             # default mode for automatic (obstacle-triggered) replans
    sensing_range: float = 2.5        # m of upcoming path checked for obstacles (paper VI-A)
    check_spacing: float = 0.05       # m between samples of that check (the EDF grid)
    min_latency_s: float = 0.02       # s, the new segment starts at least this far after "now"
    latency_safety: float = 2.0       # x the running mean optimization time is added to that
    guidance_ttl_s: float = 1.0       # s a guidance point stays in force for automatic replans (t_pred)
    auto_replan_interval_s: float = 0.1  # s between automatic replans of an unresolved obstacle
    request_budget_ms: float = 20.0   # ms, time budget (ReplanConfig.time_budget_ms) of a replan that
    #                                   answers a request -- a person waits for it; 0 = none.  Cuts the
    #                                   clicks whose replan runs every attempt (46 ms measured): click ->
    #                                   reply p99 39 -> 32 ms (BENCHMARKS.md, "Latency").  Off where wall
    #                                   time must not shape the result: lockstep without measured delay,
    #                                   offline replay, and the paper bench (it measures optimization to
    #                                   convergence, and would otherwise cap HTP's replans, not Non-HG's)
    brake: bool = True                # stop short of a known collision when no replan avoids it
    brake_clearance: float = 0.35     # m (+ the voxel bias): a trajectory nearer than this to an obstacle
    #                                   is a known collision: the hard check's epsilon + check_margin --
    #                                   flights planned 0.30-0.34 m past a gate bar and flew 0.19 m
    brake_contact: float = 0.25       # m (+ bias): nearer than this the vehicle (radius 0.2 m) touches
    brake_hopeless: bool = False      # brake also when even the emergency stop ends past the touch:
    #                                   measured (6 m/s, 2.5 m range) it only parks the vehicle in
    #                                   the contact, which then counts again as it leaves
    brake_decel_fraction: float = 0.9  # x max_accel, the stop's deceleration (the feasibility fraction)
    brake_emergency_factor: float = 1.3  # x max_accel, deceleration and peak of a stop that cannot end
    #                                   before the contact: max_accel is the planning limit, the thrust
    #                                   (thrust-to-weight ~3) allows ~2.8 g sideways; slower is better
    brake_onset_s: float = 0.15       # s over which the deceleration rises from 0 (and falls back at
    #                                   the stop): adds v0 x onset / 2 to the distance; on the x4 grid
    #                                   (0.15-0.18 s knots) a shorter onset overshoots the deceleration
    #                                   by 20-30 % in the fit, this one by 5-10 % (then scaled down)
    brake_emergency_onset_s: float = 0.25  # s, the onset of the emergency stop (brake_emergency_factor):
    #                                   the vehicle cannot follow 13 m/s^2 reached in 0.15 s -- it ran
    #                                   0.32 m past the planned stop at 6 m/s (0.26 m at 4.3 m/s), so
    #                                   the plan promised a clearance the flight did not have; with
    #                                   0.25 s it stops within 0.07 m of the plan, 0.05 m further on
    #                                   (htp bench brake, tracking table; BENCHMARKS.md).  On a coarse
    #                                   grid (short_course at 4 m/s, dt 0.21 s) the spline cannot rise in
    #                                   0.15 s at all: _fit_brake scaled the emergency deceleration down
    #                                   to 8.3 m/s^2 there, with 0.25 s it keeps 10.8
    brake_margin_s: float = 0.25      # s of travel added to the stopping distance when deciding to
    #                                   brake: the next chance is one check period (0.1 s) plus a
    #                                   replan's latency away, and the vehicle lags its trajectory
    brake_backoff_m: float = 0.15     # m, the stop aims this far before the first point the hard
    #                                   check objects to (epsilon + check_margin), for tracking error
    resume_speed: float = 0.3         # m/s: a braked vehicle slower than this resumes
    resume_timeout_s: float = 1.0     # s after the planned stop it resumes anyway
    resume_patience_s: float = 1.0    # s after the planned stop a resume whose replan from standstill
    #                                   finds no collision-free way waits, holding (the map fills in),
    #                                   before it goes on with the best it has
    resume_hold_s: float = 0.3        # s the resume holds position before it ramps up (retime)
    resume_gate_reach: float = 2.0    # m (0 = off): a vehicle stopped this near a gate's centre (as the
    #                                   map places its frame, else as the prior map has it), short of
    #                                   the frame's plane and more than resume_gate_lateral beside its
    #                                   axis, resumes back onto the course resume_gate_back_m before
    #                                   that gate -- moved with the gate where the map shows it moved --
    #                                   not on along the path it braked on (PlannerCore._gate_beside):
    #                                   lockstep at 4.3 m/s gate 6 missed 0 times in 80 instead of 2,
    #                                   and with the moved gates 146 -> 148 of 160 flights clean, none
    #                                   worse; nothing changed at 6 m/s; in 96 process flights 11 such
    #                                   resumes, all through (BENCHMARKS.md, "A resume beside a gate's frame")
    resume_gate_lateral: float = 0.4  # m
    resume_gate_back_m: float = 2.0   # m of the course before the gate
    resume_gate_moved_max: float = 3.0  # m: a frame the map places this near a prior gate's centre
    #                                   is that gate, moved (soccer_field_changed moves gates 8 and 9
    #                                   by 1.75 and 2.5 m; its gates stand 12 m apart and more)
    resume_gate_moved_min: float = 0.3  # m: a mapped centre nearer the prior one than this is the
    #                                   prior gate where it was (a frame seen in part reads off by
    #                                   up to a sample or two); the course is not moved
    max_brakes_per_site: int = 2      # brakes whose stops lie within brake_site_radius of each other;
    #                                   beyond, it flies on (a loop guard); each resume there ramps up
    #                                   1.5x slower than the one before
    brake_site_radius: float = 1.0    # m

    def __post_init__(self):
        object.__setattr__(self, "mode", Mode(self.mode))
        if isinstance(self.knot_refinement, bool) or not isinstance(self.knot_refinement, int) \
                or self.knot_refinement < 1:
            raise ValueError(f"PlannerConfig.knot_refinement must be an integer >= 1, got {self.knot_refinement!r}")
        for name in ("sensing_range", "check_spacing", "latency_safety", "guidance_ttl_s", "brake_clearance",
                     "brake_decel_fraction", "resume_speed", "brake_site_radius", "brake_emergency_factor",
                     "brake_contact", "resume_gate_back_m", "resume_gate_moved_max"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"PlannerConfig.{name} must be a positive number, got {v!r}")
        if self.brake_decel_fraction > 1.0 or self.brake_emergency_factor < 1.0:
            raise ValueError("PlannerConfig: brake_decel_fraction must be in (0, 1] and brake_emergency_factor >= 1, "
                             f"got {self.brake_decel_fraction!r}, {self.brake_emergency_factor!r}")
        if isinstance(self.max_brakes_per_site, bool) or not isinstance(self.max_brakes_per_site, int) \
                or self.max_brakes_per_site < 0:
            raise ValueError("PlannerConfig.max_brakes_per_site must be an integer >= 0, "
                             f"got {self.max_brakes_per_site!r}")
        for name in ("min_latency_s", "auto_replan_interval_s", "request_budget_ms", "brake_onset_s", "brake_emergency_onset_s",
                     "brake_margin_s", "brake_backoff_m",
                     "resume_timeout_s", "resume_hold_s", "resume_patience_s", "resume_gate_reach",
                     "resume_gate_lateral", "resume_gate_moved_min"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"PlannerConfig.{name} must be a number >= 0, got {v!r}")

    def without_time_budgets(self) -> "PlannerConfig":
        """This config with no wall-time budget (request_budget_ms, replan.time_budget_ms): for
        runs whose results must not depend on how fast the machine is."""
        return replace(self, request_budget_ms=0.0, replan=replace(self.replan, time_budget_ms=0.0))

    def for_scenario(self, scenario) -> "PlannerConfig":
        """This config with the scenario's vehicle limits (``[vehicle] max_speed / max_accel``, and
        ``max_body_rate`` as ``max_tilt_rate`` unless that term is off) and its world box (floor,
        ceiling, walls: ``ReplanConfig.world_box``)."""
        limits = {k: float(scenario.vehicle[k]) for k in ("max_speed", "max_accel") if k in scenario.vehicle}
        if self.replan.max_tilt_rate > 0 and "max_body_rate" in scenario.vehicle:
            limits["max_tilt_rate"] = float(scenario.vehicle["max_body_rate"])
        world = ((0.0, 0.0, 0.0), tuple(float(x) for x in scenario.world_size))
        return replace(self, replan=replace(self.replan, world_box=world, **limits))
