"""Local replanning of a quintic uniform B-spline trajectory (paper, section V).

Problem
-------
The trajectory and the reference share one knot grid (``t0 + i * dt``).  A replan that
may take effect from time ``t_now`` (the caller adds the expected optimization latency):

* starts at the first knot ``t_s >= t_now`` (knot index ``s``).  The vehicle's state
  (position ... snap) at a knot depends on the 5 control points ``s .. s+4``; by default
  (``start_continuity`` 4) those and every earlier one are **fixed**, so the new
  trajectory equals the old one on ``[t0, t_s]`` and is C4 there -- the vehicle's state
  stays continuous whenever the new trajectory arrives before ``t_s``.  With
  ``start_continuity`` c < 4 only position .. the c-th derivative at ``t_s`` are kept:
  points ``s .. s+c`` follow the free ones (``_start_coupling``), the change acts sooner,
  and the vehicle must switch at ``t_s`` (``ReplanResult.t_apply``);
* frees control points ``a = s+c+1 .. b`` (``s+5`` by default).  ``b`` is chosen so the
  horizon covers the target time: the guidance time ``t_hg`` (``hg_time``: the time of the current
  trajectory's point nearest the guidance point, or its arrival time -- its distance from
  the vehicle along the path; the operator sets that distance to speed x t_pred) and the end of any
  collision of the current trajectory ahead, plus ``rejoin_spacings`` knot spacings;
  the control points after ``b`` stay as they were (the reference, unless an earlier
  replan changed them), which is where the new span rejoins;
* with a guidance point and a clear course ahead, shifts the control points from ``a``
  on across the path by the point's offset (at most ``tail_max_shift``), fading back to
  the old course after the horizon (``_guided_tail``, both modes): the span rejoins a
  course that keeps the correction past the point instead of bending back before it (an
  attempt with the shift that fails the check below is followed by ones without it).
  Given the camera the click's ray came from (``guidance_origin``), the shift past the
  point follows the ray back towards the course where the ray returns to it: a click on a
  gate the course already runs through does not move the course off it (``_tail_offsets``);
* minimises ``L_hg + L_col + L_ref + L_smooth + L_fea`` (common.costs; with
  ``max_tilt_rate`` L_fea also bounds the jerk by what the vehicle's tilt rate can follow,
  ``_tilt_excess``) over the free
  points, each bounded to a box of half-width ``box`` m around its initial value (the
  *feasible domain* of paper VI-E);  ``L_hg`` acts at ``t_hg``, ``L_ref`` at the horizon's
  end ``t_e`` (the Greville time of control point ``b``);
* checks the new span against the distance field at ``check_spacing`` m; a sample
  closer than ``epsilon + check_margin`` triggers a retry (collision weight x
  ``retry_col_factor``, box x ``retry_box_factor``), at most ``max_retries`` times; then
  the status is ``infeasible`` and the returned trajectory is the clearest attempt if it
  clears the obstacle strictly better than the input (``fallback = best_effort``: the
  caller flies it -- a trajectory known to collide is never kept when a clearer one
  exists), else the *unchanged* input (``fallback = none``).

Why guidance converges faster (paper VI-E) and how the comparison is kept honest
--------------------------------------------------------------------------------
``w_hg`` is an order of magnitude above ``w_ref``: with a guidance point the gradient
is dominated by one strong, consistent pull, the free control points run along it until
they reach the edge of the feasible box, where the bound is active and the KKT
conditions hold at once -- the solver stops after a few long steps.  Without guidance
the optimum lies *inside* the box, at the balance of the weaker, ill-conditioned
reference / smoothness / collision terms, and MMA approaches it with many short
conservative steps.  Both modes solve the identical problem except for ``L_hg``:
same free control points and horizon (computed from the guidance point in both modes
when one is given), same start policy (the minimum of the objective's own quadratic part,
``_quadratic_start`` -- in HTP mode it includes L_hg, so the start already leans towards
the guidance, which is where the guided mode's head start comes from; where that start
collides, its sideways-shifted guess of ``_detour_start``: the collision-free initial path
a front-end search gives the paper's baseline [6]; without it neither mode reliably
leaves an obstacle on the path, BENCHMARKS.md "Planner"), same box, same tolerances and
evaluation cap, same check and retries.

``iterations`` is NLopt's own count (``opt.get_numevals()``, what ``maxeval`` limits),
summed over the attempts: for these gradient algorithms one objective+gradient call each,
and what the paper's Fast-Planner-style baseline (ref. [6]) counts as an iteration (its
cost function counts its calls) -- the paper's time per iteration is the same in both
modes (38.49 / 22.38 vs 92.20 / 51.57 ms), as it is for this count and not for the next
one.  ``improving_steps`` counts the evaluations that improved the best objective (about
MMA's accepted outer iterates).  ``evaluations`` counts every objective+gradient call of
the optimizer (equal to ``iterations`` for NLopt's algorithms).  ``opt_ms`` is the wall
time of the whole call (set-up, solve, check and retries), ``solve_ms`` the NLopt part only.
"""
from __future__ import annotations

import enum
import math
import time
from dataclasses import dataclass, field
from functools import lru_cache

import nlopt
import numpy as np
from scipy.integrate import cumulative_trapezoid

from common.bspline import UniformBSpline, collocation_matrix, segment_weights, smoothness_matrix, smoothstep
from common.geometry import GRAVITY
from common.costs import (CostWeights, collision_samples, feasibility_samples, split_quadratic)

try:  # compiled kernels: optional, the numpy path gives the same numbers (tested)
    import numba
except ImportError:  # pragma: no cover - numba is a declared dependency
    numba = None


class Mode(str, enum.Enum):
    """Replanning mode: ``htp`` uses the guidance term, ``non_hg`` is the same without it."""

    HTP = "htp"
    NON_HG = "non_hg"


class Algorithm(str, enum.Enum):
    """NLopt gradient algorithms that accept bound constraints."""

    MMA = "mma"        # method of moving asymptotes (the paper's choice)
    LBFGS = "lbfgs"
    SLSQP = "slsqp"
    CCSAQ = "ccsaq"

    @property
    def nlopt_id(self) -> int:
        return {"mma": nlopt.LD_MMA, "lbfgs": nlopt.LD_LBFGS, "slsqp": nlopt.LD_SLSQP,
                "ccsaq": nlopt.LD_CCSAQ}[self.value]


class ReplanStatus(str, enum.Enum):
    """Outcome of a replan; values are the wire status strings (DESIGN.md, replan reply)."""

    OK = "ok"                    # new trajectory, checked collision-free
    INFEASIBLE = "infeasible"    # no collision-free solution within the retries
    NO_STATE = "no_state"        # (planner core) no vehicle state yet
    NO_MAP = "no_map"            # (planner core) no distance field yet
    BUSY = "busy"                # (planner core) a replan is already running


class Fallback(str, enum.Enum):
    """What an ``infeasible`` replan hands back instead of nothing.  A planner must never
    leave the vehicle on a trajectory it knows collides when it has a clearer one: when no
    attempt passes the check, the attempt with the largest clearance is returned if it
    clears the obstacle strictly better than the current trajectory does
    (``best_effort``); otherwise the current trajectory stays (``none``)."""

    NONE = "none"                # nothing better than the current trajectory: it stays
    BEST_EFFORT = "best_effort"  # below epsilon, but strictly clearer than the current trajectory


@dataclass(frozen=True)
class ReplanConfig:
    """Parameters of the local replan.  Defaults: paper values where it gives them."""

    weights: CostWeights = field(default_factory=CostWeights)
    epsilon: float = 0.25            # m, safety threshold of the collision check (paper VI-A)
    check_margin: float = 0.10       # m added to epsilon by the hard post-check (and the planner's
    #                                  obstacle check): the vehicle (radius 0.2 m) tracks its
    #                                  trajectory to a few cm, and epsilon 0.25 m alone left 5 cm --
    #                                  flights grazed gates at 0.18-0.19 m (BENCHMARKS.md, "Flights")
    epsilon_margin: float = 0.20     # m added to epsilon inside the cost: the penalty's optimum
    #                                  sits slightly inside its threshold, the check's must not
    max_speed: float = 10.0          # m/s, vehicle limit
    max_accel: float = 10.0          # m/s^2, vehicle limit
    feasibility_fraction: float = 0.9  # L_fea acts beyond this fraction of the limits (paper V-C-4)
    max_tilt_rate: float = 0.0       # rad/s, the vehicle's roll / pitch rate limit: L_fea also acts where
    #                                  |jerk| > fraction x rate x |a + g| (the thrust would have to turn
    #                                  faster, _tilt_excess); 0 = off (the paper's L_fea: speed and
    #                                  acceleration only)
    algorithm: Algorithm = Algorithm.MMA
    samples_per_segment: int = 10    # collision / feasibility samples per knot interval (eq. 12)
    start_continuity: int = 4        # derivatives of the vehicle's state kept at the replan's start
    #                                  knot t_s: 4 (position .. snap) fixes the 5 control points the
    #                                  state depends on, and the new curve equals the old one up to
    #                                  t_s whenever it arrives; 2 (position, velocity, acceleration,
    #                                  as the paper's baseline [6] keeps) lets jerk and snap jump
    #                                  there, so the change acts a knot or two sooner, but moves the
    #                                  curve before t_s: the vehicle must switch at t_s exactly
    #                                  (ReplanResult.t_apply)
    box: float = 0.75                # m, half-width of the feasible domain per control point (a
    #                                  replan moves a point at most this far; retries widen it)
    min_free: int = 3                # free control points at least
    max_free: int = 8                # and at most (bounds the problem size)
    rejoin_spacings: float = 2.0     # knot spacings of horizon beyond the target time
    min_guidance_lead: float = 2.0   # knot spacings: earliest guidance time after t_s
    world_box: tuple | None = None   # ((x, y, z) lo, (x, y, z) hi) m: the world's floor, ceiling and
    #                                  walls.  No control point a replan moves may end up outside it less
    #                                  epsilon + check_margin (+ the voxel bias) -- nor further out than it
    #                                  was -- so the trajectory stays inside too (a B-spline lies in its
    #                                  control points' convex hull).  The camera rarely sees the floor
    #                                  below or the walls, so the field alone let obstacle replans walk a
    #                                  path into the floor (measured, make demo).  None: unbounded;
    #                                  PlannerConfig.for_scenario sets the scenario's box.
    guided_tail: bool = True         # with a guidance point, shift the trajectory after the horizon
    #                                  across its path by the guidance point's offset from it
    #                                  (_guided_tail): the span rejoins a course that keeps the
    #                                  human's correction past the point instead of the old course.
    #                                  Not when the current trajectory runs into an obstacle within
    #                                  lookahead_s: a click beside an obstacle on the course says
    #                                  "around it", not "move the course" (a gate often stands right
    #                                  behind it: gate 3 of soccer_field_changed)
    tail_follows_ray: bool = True    # with the click's ray origin (guidance_origin), the shift after the
    #                                  guidance time follows the ray instead of keeping the point's
    #                                  offset (_tail_offsets): a click on a gate the course already
    #                                  passes through no longer moves the course off its centre
    on_gate: float = 0.4             # m, 0 = off: a click whose ray passes a gate of the prior map
    #                                  this close, on a course that runs through that gate, says "that
    #                                  gate", not "this point": a click on a gate's centre from the
    #                                  curve before it puts the point (speed x t_pred) inside the curve,
    #                                  and the course followed the straight line to the gate -- a
    #                                  rotated gate then came 65-80 deg off its normal (gate 6 of
    #                                  soccer_field_changed); one from close by puts it past the gate,
    #                                  towards the far bar.  The guidance becomes the course at t_hg
    #                                  moved by the ray's miss at the gate (_on_gate_guidance).  Needs
    #                                  the prior map's gates (replan(gates=); PlannerCore passes them)
    on_gate_angle: float = 20.0      # deg, 0 = off: ... but a click whose point lies short of that
    #                                  gate, with its ray meeting the course there within this angle
    #                                  of the course's direction, keeps its point: the straight line to
    #                                  the gate comes in as the course does, so the point's offset from
    #                                  the course says what the course does not -- an obstacle the map
    #                                  does not have yet (the pole 2.4 m before gate 3 of
    #                                  soccer_field_changed, clicked beside at 14-17 deg; re-cut onto
    #                                  the course that runs through the pole, the plan passed 0.08 m
    #                                  inside it, seed 11 at 6 m/s); the clicks on the rotated gate 6
    #                                  from the curve before it come in at 26-36 deg.  0: every such
    #                                  click re-cut.  On since 24 Dec: in lockstep at 4.3 m/s 153 of 160
    #                                  flights clean against 149 (gate 3 failed 0 times instead of 5),
    #                                  at 6 m/s no rate moved (the pole hit in 16 of 80 flights instead
    #                                  of 29, the flights then failing further on); through the
    #                                  processes at 4.3 m/s as clean as without it (BENCHMARKS.md,
    #                                  "Flights").  Off until then: on 20 Dec, before the resume beside
    #                                  a gate's frame, its brakes before gate 6 ended in misses through
    #                                  the processes (26 / 32 clean against 28)
    on_gate_keep: float = 0.75       # m: ... and lies at most this far from where it would be re-cut to
    #                                  (a sidestep; those pole clicks: 0.15-0.7 m; farther, it is the
    #                                  straight line cutting the course's curve into a rotated gate --
    #                                  gate 7 clicked from 17 m at 14-17 deg, 0.8-1.8 m)
    on_gate_room: float = 1.5        # m: ... and lies at least this far short of the gate (room for what
    #                                  it steps past): a point nearer the gate is a click on the gate --
    #                                  kept 0.5 m before the rotated gate 6, the course ran into its frame
    #                                  and braked there in 9 of 48 process flights, 4 then missing the
    #                                  gate (with the room: 4 of 32, all recovered)
    ray_weight: float = 0.3          # x w_hg per sample: with the click's ray origin (guidance_origin),
    #                                  the approach to the guidance point is pulled onto the ray too
    #                                  (_ray_targets): ray_samples points between t_s and t_hg, from
    #                                  ray_from of the way on, each towards the ray's point at that
    #                                  share of the way; 0 = off (the paper's L_hg: the point alone).
    #                                  L_hg pulls one point, and the curve to it, coming in with the
    #                                  vehicle's velocity, cuts across the line of sight: 27 of 38
    #                                  collisions at 6 m/s came after a point a straight line reached
    #                                  clear of every surface (htp explain, "guided clear")
    ray_off_map: bool = True         # ... only for a click aimed off the prior map (its ray passes no
    #                                  prior gate within unmapped_miss: beside an obstacle the map does
    #                                  not have, at a moved gate), whose line of sight says what the
    #                                  course does not; a click on a gate of the prior map keeps the
    #                                  course's approach.  On every click (False), 0.3 took the rotated
    #                                  gate 6's touches from 5 to 18 in 80 lockstep flights at 6 m/s;
    #                                  off the map only, the moved gate 9 was missed 14 times instead
    #                                  of 25 (all gates 53 / 80 against 42 without the ray approach,
    #                                  p 0.02), with no change at 4.3 m/s, in lockstep nor through the
    #                                  processes (30 / 32 clean either way; BENCHMARKS.md, "Flights").
    #                                  Needs the prior map's gates (replan(gates=)): without them, no
    #                                  ray approach
    ray_gate_angle: float = 0.0      # deg, 0 = off: with ray_off_map, also for a click whose ray passes
    #                                  a prior gate (within unmapped_miss) coming in within this angle of
    #                                  the course's direction where the course passes nearest the ray
    #                                  there: a line of sight through a gate as the course enters it
    #                                  (beside the pole in front of gate 3), not across it (the rotated
    #                                  gate 6 from the side).  20 deg took the pole's collisions at 6 m/s
    #                                  from 29 to 19 of 80 flights, but gates 3 and 6 were touched more
    #                                  and no rate beat the seeds' luck (BENCHMARKS.md, "Flights")
    ray_samples: int = 4             # approach samples on the ray
    ray_from: float = 0.5            # share of the way t_s -> t_hg where they start
    tail_hold_s: float = 0.25        # s after the horizon's end the shift stays whole (the gate a
    #                                  click aims at lies up to ~t_pred beyond the point: near t_e)
    tail_fade_s: float = 1.5         # s over which it then fades out (smoothstep) to the old course
    tail_ray_hold_s: float = 2.0     # s, 0 = off: for a click aimed off the prior map (its ray passes
    #                                  no prior gate within unmapped_miss), the whole shift is held
    #                                  longer, up to this much, while the ray still comes back towards
    #                                  the course (until its closest approach): a moved gate clicked
    #                                  from afar lies on the ray ~12 m out, 2.5 s ahead, and the shift
    #                                  had faded out before it.  Not for a click on a gate the prior
    #                                  map has there: held, the shift drew the straight line to a
    #                                  rotated gate (gate 6 of soccer_field_changed hit 10x in 26).
    #                                  Through the processes at 4.3 m/s, with on_gate: 29 / 32 flights
    #                                  clean against 24 / 32 (BENCHMARKS.md, "Flights")
    unmapped_miss: float = 1.0       # m: a ray passing no prior gate this close aims at something the
    #                                  prior map does not have there -- beside every gate's frame (1.6 m
    #                                  opening, 0.2 m bars: 1.0 m from the centre).  Measured on
    #                                  soccer_field_changed: clicks on unmoved gates pass their centres
    #                                  within 0.6 m, on gates moved 1.7-2.5 m 1.3-2.4 m off; a click
    #                                  beside the pole before gate 3 passes it 1.3 m off
    moved_gate: float = 0.0          # m, 0 = off: a click aimed off the prior map whose ray passes a
    #                                  prior gate closer than this (and at least unmapped_miss off), on a
    #                                  course that passes it within this too, moved_gate_depth or more
    #                                  ahead of the camera, aims at that gate moved: the shift follows the
    #                                  ray out to where the course passes the gate, beyond the point's
    #                                  offset, up to moved_gate_shift (_moved_gate_time).  A moved gate
    #                                  clicked from afar lies on the ray ~12 m out, the point (speed x
    #                                  t_pred) 6-8 m out and ~1 m off the course; the ray passes the old
    #                                  place 1.7-2.4 m off (gate 9 of soccer_field_changed, moved 2.5 m,
    #                                  reached over two clicks of 1 m each at 6 m/s: missed in half the runs).
    #                                  Off by default: 3 m took lockstep at 6 m/s from 10 to 17 collision-free
    #                                  runs of 40 (gate 8, moved 1.75 m, failed 12 -> 5 times) but not gate 9
    #                                  (24 -> 29 failed), and at 4.3 m/s 28 -> 26 of 30 clean: a click on a
    #                                  gate cut by the image's edge misses its centre by 1-1.6 m, and read
    #                                  as moved it led the course into gate 9's frame (BENCHMARKS.md, "Flights")
    moved_gate_shift: float = 2.5    # m, the largest shift such a click makes
    moved_gate_depth: float = 4.0    # m: ... for a gate this far along the ray or more: from nearer, a
    #                                  click on the next gate passes the one being passed 1.2-2 m off
    pass_gate_s: float = 0.0         # s, 0 = off: a click made as the course is about to pass a prior
    #                                  gate -- passing within pass_gate_reach of its centre within this
    #                                  time of t_now -- whose ray passes that centre more than
    #                                  pass_gate_miss off looks past the gate, at the next one: a person
    #                                  looks on when a gate is near, and the click lands after the
    #                                  reaction delay, 0.1-0.3 s before the gate.  The replan then starts
    #                                  pass_gate_after_s after the course's nearest approach to the gate
    #                                  (_past_the_gate), so the passage stays as planned -- turned
    #                                  towards the next gate at once, the course cleared the rotated
    #                                  gate 6's frame but asked a tilt the vehicle could not follow
    #                                  (touched, 4.3 m/s).  Not when the course up to pass_gate_s
    #                                  after that start comes within the replan's hard check of a
    #                                  surface (deferred past a rotated gate, an obstacle replan left
    #                                  the far bar in the way).  On the synthetic pilot's
    #                                  clicks (soccer_field_changed, seeds 0-39, 4.3 and 6 m/s): 0.35 s
    #                                  and 0.6 m catch 136 / 181 and 168 / 193 clicks on the next gate
    #                                  (all of those made passing gate 6), and 0 / 427 and 9 / 516 on
    #                                  the gate being passed
    pass_gate_reach: float = 1.2     # m: ... a course this near a gate's centre is passing it (the
    #                                  clicks past a gate came on courses 0.05-0.64 m from its centre)
    pass_gate_miss: float = 0.6      # m: ... a ray passing the centre further off looks past the gate
    #                                  (the clicks on the gate passed: 0.05-0.64 m, 10th-90th percentile)
    pass_gate_after_s: float = 0.1   # s after the nearest approach the replan starts (0 measured: all
    #                                  gates at 6 m/s in 41 of 80 lockstep flights, against 56)
    tail_max_shift: float = 1.0      # m, largest shift per replan: a larger one (1.5 m) followed
    #                                  clicks made on rotated gates from the side (their point lies
    #                                  off the opening, short of it) past the gate and moved the course
    #                                  out of the world beside a wall; a moved gate is reached over a
    #                                  few clicks (each shifts the current course)
    lookahead_s: float = 2.5         # s scanned ahead of t_s for collisions when choosing the horizon
    ftol_rel: float = 1e-4           # NLopt relative objective tolerance
    xtol_abs: float = 1e-3           # m, NLopt control-point step tolerance
    hg_time: str = "closest"         # t_hg, where L_hg acts: "closest" -- the time of the current
    #                                  trajectory's point nearest the guidance point (a click says
    #                                  "pass there": the nearest part of the path is pulled across to
    #                                  it); "arrival" -- when the path length from the vehicle equals
    #                                  the point's distance (in a turn the click's ray cuts the corner,
    #                                  so that time's point lies along the path from it as well and the
    #                                  pull re-times the course too).  Flights, "closest" vs "arrival",
    #                                  T=30 s 20 seeds: collision-free 10 vs 4, all gates 14 vs 10
    #                                  (BENCHMARKS.md, "Flights")
    hg_at_end: bool = False          # L_hg at the horizon's end t_e (paper V-B) instead of at the
    #                                  guidance's arrival time with the horizon reaching past it
    gtol: float = 0.0                # cost/m: stop when the bound-projected gradient's largest
    #                                  component is below this (0 = off; same for both modes)
    maxeval: int = 400               # NLopt evaluation cap per attempt
    max_retries: int = 3             # extra attempts after a failed collision check
    time_budget_ms: float = 0.0      # ms of wall time for the whole replan, attempts included (0 =
    #                                  none): an attempt gets what is left (NLopt maxtime, its best
    #                                  point so far) and none starts once it is spent; the status and
    #                                  fallback rules are unchanged.  Bounds the reply to a click and the
    #                                  time before an infeasible obstacle replan hands over to the brake
    retry_col_factor: float = 4.0    # collision weight multiplier per retry
    retry_box_factor: float = 1.5    # box multiplier per retry
    retry_min_gain: float = 0.0      # m: stop retrying when an attempt clears the obstacle by less than
    #                                  this more than the best attempt before it (0 = always retry).
    #                                  5 mm halved the in-flight p95 optimization time at 5-6 m/s (the
    #                                  infeasible streaks) but over 30 seeds the flights were no better
    #                                  (BENCHMARKS.md, "Flights", 2026-12-17): off by default
    check_spacing: float = 0.05      # m, spacing of the post-check samples (the EDF grid)
    use_compiled: bool = True        # numba kernels for TiledEdf fields (same numbers as numpy)
    detour_start: bool = True        # colliding span: start from a sideways-shifted guess (_detour_start)
    quad_start: bool = True          # start from the minimum of the objective's quadratic part
    #                                  (guidance, reference, smoothness; _quadratic_start), then the
    #                                  detour if that collides: MMA's iterations went 197 -> 78 (HTP)
    #                                  and 196 -> 118 (Non-HG) on the planner bench (BENCHMARKS.md)
    fallback: bool = True            # infeasible: return the clearest attempt if it beats the current
    #                                  trajectory's clearance by fallback_gain (ReplanResult.fallback)
    fallback_gain: float = 0.01      # m, least clearance gain of a best-effort fallback
    voxel_bias: bool = True          # treat the field as half a voxel nearer than it says: the EDF
    #                                  measures between voxel centres, so a surface inside a voxel can
    #                                  be up to resolution/2 nearer along an axis (more diagonally)
    #                                  than the interpolated distance.  Applied as resolution/2 added
    #                                  to every threshold (cost, scan, hard check), which is the same
    #                                  as subtracting it from every distance (_FieldQuery.bias)

    def __post_init__(self):
        object.__setattr__(self, "algorithm", Algorithm(self.algorithm))
        positive = ("epsilon", "max_speed", "max_accel", "feasibility_fraction", "box", "ftol_rel", "xtol_abs",
                    "check_spacing", "retry_col_factor", "retry_box_factor", "lookahead_s")
        for name in positive:
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"ReplanConfig.{name} must be a positive number, got {v!r}")
        if not (0 <= self.check_margin <= self.epsilon_margin):
            raise ValueError(f"ReplanConfig.check_margin must be in [0, epsilon_margin] m, got {self.check_margin!r}")
        if not (0 <= self.epsilon_margin < 1.0):
            raise ValueError(f"ReplanConfig.epsilon_margin must be in [0, 1) m, got {self.epsilon_margin!r}")
        if not (1 <= self.min_free <= self.max_free):
            raise ValueError(f"ReplanConfig: need 1 <= min_free <= max_free, got {self.min_free}, {self.max_free}")
        if not (math.isfinite(self.tail_hold_s) and self.tail_hold_s >= 0
                and math.isfinite(self.tail_fade_s) and self.tail_fade_s > 0
                and math.isfinite(self.tail_max_shift) and self.tail_max_shift >= 0
                and math.isfinite(self.tail_ray_hold_s) and self.tail_ray_hold_s >= 0
                and math.isfinite(self.unmapped_miss) and self.unmapped_miss > 0):
            raise ValueError(f"ReplanConfig: tail_hold_s >= 0 s, tail_fade_s > 0 s, tail_max_shift >= 0 m, "
                             f"tail_ray_hold_s >= 0 s and unmapped_miss > 0 m required, got {self.tail_hold_s!r}, "
                             f"{self.tail_fade_s!r}, {self.tail_max_shift!r}, {self.tail_ray_hold_s!r}, "
                             f"{self.unmapped_miss!r}")
        if not (isinstance(self.max_tilt_rate, (int, float)) and math.isfinite(self.max_tilt_rate)
                and self.max_tilt_rate >= 0):
            raise ValueError(f"ReplanConfig.max_tilt_rate must be a number >= 0 rad/s, got {self.max_tilt_rate!r}")
        if not (isinstance(self.ray_weight, (int, float)) and math.isfinite(self.ray_weight) and self.ray_weight >= 0
                and isinstance(self.ray_samples, int) and self.ray_samples >= 1 and 0 <= self.ray_from < 1):
            raise ValueError(f"ReplanConfig: ray_weight >= 0, ray_samples >= 1 and 0 <= ray_from < 1 required, got "
                             f"{self.ray_weight!r}, {self.ray_samples!r}, {self.ray_from!r}")
        for name in ("on_gate", "on_gate_keep", "on_gate_room", "moved_gate", "moved_gate_shift",
                     "moved_gate_depth", "pass_gate_s", "pass_gate_reach", "pass_gate_miss", "pass_gate_after_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0):
                raise ValueError(f"ReplanConfig.{name} must be a number >= 0 {'s' if name.endswith('_s') else 'm'}, "
                                 f"got {value!r}")
        for name in ("on_gate_angle", "ray_gate_angle"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and 0 <= value <= 90):
                raise ValueError(f"ReplanConfig.{name} must be 0 .. 90 deg, got {value!r}")
        if not (math.isfinite(self.retry_min_gain) and self.retry_min_gain >= 0):
            raise ValueError(f"ReplanConfig.retry_min_gain must be a number >= 0 m, got {self.retry_min_gain!r}")
        if self.hg_time not in ("closest", "arrival"):
            raise ValueError(f"ReplanConfig.hg_time must be 'closest' or 'arrival', got {self.hg_time!r}")
        if not (isinstance(self.time_budget_ms, (int, float)) and math.isfinite(self.time_budget_ms)
                and self.time_budget_ms >= 0):
            raise ValueError(f"ReplanConfig.time_budget_ms must be a number >= 0 ms, got {self.time_budget_ms!r}")
        if isinstance(self.start_continuity, bool) or self.start_continuity not in (0, 1, 2, 3, 4):
            raise ValueError(f"ReplanConfig.start_continuity must be an integer in 0..4, got {self.start_continuity!r}")
        if self.samples_per_segment < 2 or self.maxeval < 1 or self.max_retries < 0:
            raise ValueError("ReplanConfig: samples_per_segment >= 2, maxeval >= 1, max_retries >= 0 required")
        if self.world_box is not None:
            try:
                lo, hi = (np.asarray(b, dtype=float).reshape(3) for b in self.world_box)
            except (TypeError, ValueError):
                raise ValueError(f"ReplanConfig.world_box must be ((x, y, z), (x, y, z)) m, "
                                 f"got {self.world_box!r}") from None
            if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo < hi)):
                raise ValueError(f"ReplanConfig.world_box needs finite lo < hi, got {self.world_box!r}")
            object.__setattr__(self, "world_box", (tuple(lo.tolist()), tuple(hi.tolist())))

    def inner_world(self, bias: float = 0.0) -> tuple[np.ndarray, np.ndarray] | None:
        """(lo (3,), hi (3,)) m: ``world_box`` less epsilon + check_margin + ``bias`` on every
        side (a side too narrow for that keeps its middle), or None without a world box."""
        if self.world_box is None:
            return None
        lo, hi = (np.asarray(b, dtype=float) for b in self.world_box)
        inset = np.minimum(self.epsilon + self.check_margin + bias, 0.5 * (hi - lo))
        return lo + inset, hi - inset


@dataclass(frozen=True, eq=False)
class ReplanResult:
    """Result of :func:`replan`.  ``trajectory``: the new one (the input unchanged unless
    ``status`` is OK); ``segment``: (first, last) free control point index; ``costs``: the
    terms at the solution (keys hg, col, ref, smooth, fea, total) with the weights of the
    last attempt; ``min_clearance``: smallest EDF distance on the checked span, m (of the
    returned trajectory); ``fallback``: for an ``infeasible`` status, whether
    ``trajectory`` is a best-effort replacement the caller should fly (it is clearer than
    the input, ``prior_clearance`` m on the same span) or the unchanged input."""

    status: ReplanStatus
    trajectory: UniformBSpline
    segment: tuple[int, int]
    iterations: int
    evaluations: int
    opt_ms: float
    solve_ms: float
    costs: dict
    attempts: int
    min_clearance: float
    t_start: float
    t_guidance: float | None
    t_end: float
    message: str = ""
    fallback: Fallback = Fallback.NONE
    prior_clearance: float = math.nan
    improving_steps: int = 0    # evaluations that improved the best objective (see module doc)
    interrupted: bool = False   # ``interrupt`` stopped it before a collision-free attempt (see replan)
    guidance: np.ndarray | None = None   # (3,) m, the point L_hg pulled towards: the given one, or the
    #                                      course at t_hg moved by the ray's miss (ReplanConfig.on_gate)
    t_apply: float | None = None   # s: the vehicle must switch to ``trajectory`` exactly then (t_start),
    #                                not before -- its curve before t_start differs from the input's
    #                                (ReplanConfig.start_continuity < 4); None: any time before t_start
    passed_gate: int | None = None   # the prior gate (index) the replan let the course pass before it
    #                                  started: a click aimed past it (ReplanConfig.pass_gate_s)

    @property
    def ok(self) -> bool:
        return self.status is ReplanStatus.OK

    @property
    def applies(self) -> bool:
        """Whether ``trajectory`` replaces the current one: an ok result or a fallback."""
        return self.status is ReplanStatus.OK or self.fallback is not Fallback.NONE


# --------------------------------------------------------------------------- compiled kernels
# Profiling (BENCHMARKS.md, "Planner") showed the objective's cost was ~70 % the EDF query:
# TiledEdf.query is ~50 numpy operations on (N, 8, 3) arrays, dominated by per-call
# overhead for the ~100 samples of a replan.  A compiled kernel doing the same trilinear
# lookup on the TiledEdf's pool, plus the sample terms, is >10x faster per evaluation.
# It reads TiledEdf's pool and slot map (see _tiled_arrays); any other distance field,
# or a TiledEdf whose internals changed, takes the numpy path through ``edf.query``.

def _tiled_arrays(edf):
    """(pool (K,T,T,T) u16, slot map (X,Y,Z) i32, slot lo (3,) i64, default slot, origin (3,),
    1/resolution, tile size, scale) of a TiledEdf, or None when unavailable."""
    try:
        slots = edf._slots
        arrays = (np.ascontiguousarray(edf._pool), np.ascontiguousarray(slots.map, dtype=np.int32),
                  np.asarray(slots.lo, dtype=np.int64), int(slots.default),
                  np.asarray(edf.layout.origin_array, dtype=np.float64), 1.0 / float(edf.layout.resolution),
                  int(edf.layout.tile_size), float(edf._scale))
    except (AttributeError, TypeError, ValueError):
        return None
    if arrays[0].ndim != 4 or arrays[1].ndim != 3 or arrays[0].dtype != np.uint16:
        return None
    return arrays


def _njit(fn, inline: bool = False):
    # helpers are inlined: a call that passes arrays costs reference-count traffic per call
    if numba is None:
        return None
    return numba.njit(cache=True, nogil=True, inline="always" if inline else "never")(fn)


def _voxel_py(ix, iy, iz, pool, slot_map, slot_lo, slot_default, tile, scale):
    """Distance sample of global voxel (ix, iy, iz) through the tile slot map."""
    tx = ix // tile
    ty = iy // tile
    tz = iz // tile
    cx = tx - slot_lo[0]
    cy = ty - slot_lo[1]
    cz = tz - slot_lo[2]
    if 0 <= cx < slot_map.shape[0] and 0 <= cy < slot_map.shape[1] and 0 <= cz < slot_map.shape[2]:
        slot = slot_map[cx, cy, cz]
    else:
        slot = slot_default
    return pool[slot, ix - tx * tile, iy - ty * tile, iz - tz * tile] * scale


_voxel = _njit(_voxel_py, inline=True)


def _trilinear_py(p0, p1, p2, pool, slot_map, slot_lo, slot_default, origin, inv_res, tile, scale, out, k):
    """Distance at one point, gradient into out[k, :], exactly as TiledEdf.query (voxel
    samples at voxel centres; interpolate along z, then y, then x).  The 8 corners share
    one tile unless the cell straddles a tile border (1 cell in T per axis): then each
    corner finds its own slot."""
    c0 = (p0 - origin[0]) * inv_res - 0.5
    c1 = (p1 - origin[1]) * inv_res - 0.5
    c2 = (p2 - origin[2]) * inv_res - 0.5
    b0 = math.floor(c0)
    b1 = math.floor(c1)
    b2 = math.floor(c2)
    fx = c0 - b0
    fy = c1 - b1
    fz = c2 - b2
    i0 = int(b0)
    i1 = int(b1)
    i2 = int(b2)
    tx = i0 // tile
    ty = i1 // tile
    tz = i2 // tile
    l0 = i0 - tx * tile
    l1 = i1 - ty * tile
    l2 = i2 - tz * tile
    if l0 < tile - 1 and l1 < tile - 1 and l2 < tile - 1:
        cx = tx - slot_lo[0]
        cy = ty - slot_lo[1]
        cz = tz - slot_lo[2]
        if 0 <= cx < slot_map.shape[0] and 0 <= cy < slot_map.shape[1] and 0 <= cz < slot_map.shape[2]:
            slot = slot_map[cx, cy, cz]
        else:
            slot = slot_default
        v0 = pool[slot, l0, l1, l2] * scale
        v1 = pool[slot, l0, l1, l2 + 1] * scale
        v2 = pool[slot, l0, l1 + 1, l2] * scale
        v3 = pool[slot, l0, l1 + 1, l2 + 1] * scale
        v4 = pool[slot, l0 + 1, l1, l2] * scale
        v5 = pool[slot, l0 + 1, l1, l2 + 1] * scale
        v6 = pool[slot, l0 + 1, l1 + 1, l2] * scale
        v7 = pool[slot, l0 + 1, l1 + 1, l2 + 1] * scale
    else:
        v0 = _voxel(i0, i1, i2, pool, slot_map, slot_lo, slot_default, tile, scale)
        v1 = _voxel(i0, i1, i2 + 1, pool, slot_map, slot_lo, slot_default, tile, scale)
        v2 = _voxel(i0, i1 + 1, i2, pool, slot_map, slot_lo, slot_default, tile, scale)
        v3 = _voxel(i0, i1 + 1, i2 + 1, pool, slot_map, slot_lo, slot_default, tile, scale)
        v4 = _voxel(i0 + 1, i1, i2, pool, slot_map, slot_lo, slot_default, tile, scale)
        v5 = _voxel(i0 + 1, i1, i2 + 1, pool, slot_map, slot_lo, slot_default, tile, scale)
        v6 = _voxel(i0 + 1, i1 + 1, i2, pool, slot_map, slot_lo, slot_default, tile, scale)
        v7 = _voxel(i0 + 1, i1 + 1, i2 + 1, pool, slot_map, slot_lo, slot_default, tile, scale)
    gx = 1.0 - fx
    gy = 1.0 - fy
    gz = 1.0 - fz
    v00 = v0 * gz + v1 * fz
    v01 = v2 * gz + v3 * fz
    v10 = v4 * gz + v5 * fz
    v11 = v6 * gz + v7 * fz
    w0 = v00 * gy + v01 * fy
    w1 = v10 * gy + v11 * fy
    out[k, 0] = (w1 - w0) * inv_res
    out[k, 1] = ((v01 - v00) * gx + (v11 - v10) * fx) * inv_res
    out[k, 2] = (((v1 - v0) * gy + (v3 - v2) * fy) * gx + ((v5 - v4) * gy + (v7 - v6) * fy) * fx) * inv_res
    return w0 * gx + w1 * fx


_trilinear = _njit(_trilinear_py, inline=True)


def _query_py(points, pool, slot_map, slot_lo, slot_default, origin, inv_res, tile, scale):
    n = points.shape[0]
    d = np.empty(n)
    g = np.empty((n, 3))
    for k in range(n):
        d[k] = _trilinear(points[k, 0], points[k, 1], points[k, 2], pool, slot_map, slot_lo, slot_default,
                          origin, inv_res, tile, scale, g, k)
    return d, g


_query_kernel = _njit(_query_py)


def _tilt_excess(acc: np.ndarray, jrk: np.ndarray, rate2: float) -> tuple[np.ndarray, np.ndarray]:
    """The tilt-rate hinge's argument per sample, m^2/s^4: ``|j|^2 / rate2 - |a + g e_z|^2``
    for accelerations ``acc`` and jerks ``jrk`` (M, 3) (world, m/s^2 and m/s^3) and the squared
    rate limit ``rate2`` (rad/s)^2; and the thrust accelerations ``a + g e_z`` (M, 3).

    The thrust direction turns at |j_perp| / |a + g e_z| rad/s (differential flatness): a
    jerk beyond rate x |a + g e_z| asks the vehicle to tilt faster than it can (|j| bounds
    j_perp from above, so the hinge is conservative where the jerk runs along the thrust)."""
    thrust = acc + np.array([0.0, 0.0, GRAVITY])
    return np.einsum("ij,ij->i", jrk, jrk) / rate2 - np.einsum("ij,ij->i", thrust, thrust), thrust


def _objective_py(x, h, b, c, basis, offset, m, pool, slot_map, slot_lo, slot_default, origin, inv_res, tile,
                  scale, eps, w_col, v_lim2, a_lim2, w_fea, rate2, grad, parts):
    """Whole objective at free control points x (F, 3): merged quadratic + collision and
    feasibility over the m samples (``rate2`` > 0: with the tilt-rate hinge, see
    ``_Objective``); writes the gradient (F, 3) into ``grad`` and the collision and
    feasibility values into ``parts`` (2,)."""
    nf = x.shape[0]
    f = c
    for i in range(nf):
        for e in range(3):
            hx = 0.0
            for j in range(nf):
                hx += h[i, j] * x[j, e]
            f += x[i, e] * (hx + 2.0 * b[i, e])
            grad[i, e] = 2.0 * (hx + b[i, e])
    col = 0.0
    fea = 0.0
    gd = np.empty((1, 3))
    pos = np.empty(3)
    vel = np.empty(3)
    acc = np.empty(3)
    jrk = np.zeros(3)
    gp = np.empty(3)
    gv = np.empty(3)
    ga = np.empty(3)
    gj = np.zeros(3)
    for k in range(m):
        for e in range(3):
            sp = offset[k, e]
            sv = offset[m + k, e]
            sa = offset[2 * m + k, e]
            for j in range(nf):
                sp += basis[k, j] * x[j, e]
                sv += basis[m + k, j] * x[j, e]
                sa += basis[2 * m + k, j] * x[j, e]
            pos[e] = sp
            vel[e] = sv
            acc[e] = sa
            if rate2 > 0.0:
                sj = offset[3 * m + k, e]
                for j in range(nf):
                    sj += basis[3 * m + k, j] * x[j, e]
                jrk[e] = sj
        v2 = vel[0] * vel[0] + vel[1] * vel[1] + vel[2] * vel[2]
        a2 = acc[0] * acc[0] + acc[1] * acc[1] + acc[2] * acc[2]
        active = False
        for e in range(3):
            gp[e] = 0.0
            gv[e] = 0.0
            ga[e] = 0.0
        d = _trilinear(pos[0], pos[1], pos[2], pool, slot_map, slot_lo, slot_default, origin, inv_res, tile,
                       scale, gd, 0)
        if d < eps:
            active = True
            short = d - eps
            speed = math.sqrt(v2)
            wg = w_col * short * short / (2.0 * eps)
            f += wg * speed
            col += wg * speed
            kp = w_col * short / eps * speed
            kv = wg / max(speed, 1e-6)
            for e in range(3):
                gp[e] = kp * gd[0, e]
                gv[e] = kv * vel[e]
        ev = v2 - v_lim2
        if ev > 0.0:
            active = True
            f += w_fea * ev * ev * ev
            fea += w_fea * ev * ev * ev
            for e in range(3):
                gv[e] += 6.0 * w_fea * ev * ev * vel[e]
        ea = a2 - a_lim2
        if ea > 0.0:
            active = True
            f += w_fea * ea * ea * ea
            fea += w_fea * ea * ea * ea
            for e in range(3):
                ga[e] = 6.0 * w_fea * ea * ea * acc[e]
        tilt = False
        if rate2 > 0.0:
            fz = acc[2] + GRAVITY
            er = (jrk[0] * jrk[0] + jrk[1] * jrk[1] + jrk[2] * jrk[2]) / rate2 \
                - (acc[0] * acc[0] + acc[1] * acc[1] + fz * fz)
            if er > 0.0:
                active = True
                tilt = True
                f += w_fea * er * er * er
                fea += w_fea * er * er * er
                kr = 6.0 * w_fea * er * er
                for e in range(3):
                    gj[e] = kr * jrk[e] / rate2
                ga[0] -= kr * acc[0]
                ga[1] -= kr * acc[1]
                ga[2] -= kr * fz
        if active:
            for j in range(nf):
                bp = basis[k, j]
                bv = basis[m + k, j]
                ba = basis[2 * m + k, j]
                if bp != 0.0 or bv != 0.0 or ba != 0.0:
                    for e in range(3):
                        grad[j, e] += bp * gp[e] + bv * gv[e] + ba * ga[e]
                if tilt:
                    bj = basis[3 * m + k, j]
                    for e in range(3):
                        grad[j, e] += bj * gj[e]
    parts[0] = col
    parts[1] = fea
    return f


_objective_kernel = _njit(_objective_py)


def field_bias(edf) -> float:
    """Half the voxel edge (m) of a gridded distance field (``edf.layout.resolution`` or
    ``edf.resolution``), 0 for a field without one: the distance measured between voxel
    centres can overstate the distance to a surface by up to this much along an axis."""
    res = getattr(getattr(edf, "layout", None), "resolution", None)
    if res is None:
        res = getattr(edf, "resolution", None)
    try:
        res = float(res)
    except (TypeError, ValueError):
        return 0.0
    return 0.5 * res if math.isfinite(res) and res > 0 else 0.0


class _FieldQuery:
    """``query(points) -> (dist, grad)`` through the compiled kernel when the field is a
    TiledEdf (and numba is available), else through ``edf.query``."""

    def __init__(self, edf, use_kernel: bool = True, voxel_bias: bool = False):
        self.edf = edf
        self.arrays = _tiled_arrays(edf) if (use_kernel and numba is not None) else None
        #: m, how much nearer a surface may be than the field says (ReplanConfig.voxel_bias)
        self.bias = field_bias(edf) if voxel_bias else 0.0

    @property
    def compiled(self) -> bool:
        return self.arrays is not None

    def __call__(self, points: np.ndarray):
        if self.arrays is None:
            return self.edf.query(points)
        return _query_kernel(np.ascontiguousarray(points, dtype=np.float64), *self.arrays)


# --------------------------------------------------------------------------- problem set-up
@dataclass(eq=False)
class _Problem:
    """Everything constant during one solve: affine sample maps, quadratic smoothness form,
    end-point rows, targets.  Shapes: F free points, M samples, window of L control points."""

    x0: np.ndarray            # (F, 3) initial free control points
    basis: np.ndarray         # (3M, F): rows of position, velocity, acceleration samples
    offset: np.ndarray        # (3M, 3)
    n_samples: int            # M
    dt_sample: float          # s
    quad_a: np.ndarray        # (F, F) smoothness, weights included
    quad_b: np.ndarray        # (F, 3)
    quad_c: float
    hg_row: np.ndarray | None  # (F,) position row at t_hg
    hg_off: np.ndarray | None  # (3,)
    p_hg: np.ndarray | None
    ray_rows: np.ndarray | None  # (R, F) position rows of the approach samples on the click's ray
    ray_off: np.ndarray | None   # (R, 3)
    ray_target: np.ndarray | None  # (R, 3): the ray's points they are pulled to
    ray_weight: float            # each row's weight, in units of w_hg (ReplanConfig.ray_weight)
    ref_rows: np.ndarray      # (2, F): position and velocity rows at t_e
    ref_off: np.ndarray       # (2, 3)
    ref_target: np.ndarray    # (2, 3): reference position and velocity at t_e
    window_map: np.ndarray    # (L, F) E: the window's control points are E @ X + window_off
    window_off: np.ndarray    # (L, 3)
    window_first: int         # index of the window's first control point in the trajectory

    def trajectory(self, traj: UniformBSpline, x: np.ndarray) -> UniformBSpline:
        """``traj`` with the window's control points for the free points ``x`` (F, 3)."""
        return traj.replace_ctrl(self.window_first, self.window_map @ x + self.window_off)


def _first_knot_at_or_after(traj: UniformBSpline, t: float) -> int:
    k = math.ceil((t - traj.t0) / traj.dt - 1e-9)
    return max(k, 0)


def _knot_grid_samples(traj: UniformBSpline, t_a: float, t_b: float, per_spacing: int,
                       nus: tuple[int, ...]) -> tuple[np.ndarray, list[np.ndarray]]:
    """Samples of ``traj`` at ``per_spacing`` evenly spaced times per knot spacing (the grid
    ``t0 + (i + j / per_spacing) dt``) from the last grid time <= ``t_a`` to the first >=
    ``t_b`` (clipped to the domain): times (N,) s and, per order in ``nus``, the nu-th
    derivative (N, D).  One cached (per, k+1) weight block per order and one product over
    the segments' control point windows -- 5-10x cheaper than evaluating arbitrary times."""
    k = traj.degree
    x_a = (max(t_a, traj.t0) - traj.t0) / traj.dt
    x_b = (min(t_b, traj.t_end) - traj.t0) / traj.dt
    seg_a = min(int(math.floor(x_a)), traj.n_segments - 1)
    seg_b = max(min(int(math.ceil(x_b)) - 1, traj.n_segments - 1), seg_a)
    segs = np.arange(seg_a, seg_b + 1)
    windows = traj.ctrl[segs[:, None] + np.arange(k + 1)]                        # (S, k+1, D)
    j = np.arange(per_spacing) / per_spacing
    t = (traj.t0 + (segs[:, None] + j[None, :]) * traj.dt).ravel()
    t = np.append(t, traj.t0 + (seg_b + 1) * traj.dt)
    values = []
    for nu in nus:
        rows = _segment_rows(per_spacing, k, nu)                                  # (per + 1, k+1)
        v = np.einsum("pj,sjd->spd", rows[:-1], windows).reshape(-1, windows.shape[-1])
        end = rows[-1] @ windows[-1]
        values.append(np.vstack([v, end]) * (1.0 / traj.dt ** nu))
    lo = max(int(np.searchsorted(t, t_a, side="right")) - 1, 0)    # keep the last time <= t_a
    return t[lo:], [v[lo:] for v in values]


def _scan_ahead(traj: UniformBSpline, field, t_now: float, t_s: float, t_limit: float, lookahead_s: float,
                threshold: float, guidance_distance: float | None, per_spacing: int = 16,
                closest_to: np.ndarray | None = None):
    """One pass over the current trajectory from ``t_now`` to ``t_limit`` (``per_spacing``
    samples per knot spacing): the arrival time at path length ``guidance_distance`` m
    (None without guidance; with ``closest_to`` (3,) m instead the time after ``t_s`` of
    the sample nearest that point) and the last time in [t_s, t_s + lookahead_s] closer
    than ``threshold`` m to an obstacle (None when it never is)."""
    t_limit = min(t_limit, traj.t_end)
    t, (pos, vel) = _knot_grid_samples(traj, t_now, t_limit, per_spacing, (0, 1))
    t[0] = max(t[0], t_now)     # the first sample stands for t_now (at most dt / per earlier)
    n = t.size
    t_arrive = None
    if closest_to is not None:
        d2 = np.sum((pos - closest_to) ** 2, axis=1)
        d2[t < t_s] = np.inf
        t_arrive = float(t[int(np.argmin(d2))])
    elif guidance_distance is not None:
        length = cumulative_trapezoid(np.linalg.norm(vel, axis=1), t, initial=0.0)
        t_arrive = float(t[min(int(np.searchsorted(length, guidance_distance)), n - 1)])
    scan = (t >= t_s) & (t <= t_s + lookahead_s)
    t_col = None
    if scan.any():
        d, _ = field(pos[scan])
        hit = np.flatnonzero(d < threshold)
        if hit.size:
            t_col = float(t[scan][hit[-1]])
    return t_arrive, t_col


def _max_speed(traj: UniformBSpline, t_a: float, t_b: float) -> float:
    t = np.linspace(t_a, t_b, 33)
    return max(float(np.linalg.norm(traj(t, 1), axis=1).max()), 0.1)


def _check_inputs(traj, reference, edf, t_now, mode, guidance) -> tuple[Mode, np.ndarray | None]:
    if not isinstance(traj, UniformBSpline) or not isinstance(reference, UniformBSpline):
        raise ValueError("replan: trajectory and reference must be UniformBSpline instances")
    if traj.degree != reference.degree or not math.isclose(traj.dt, reference.dt, rel_tol=1e-9):
        raise ValueError(f"replan: trajectory (degree {traj.degree}, dt {traj.dt:.6g} s) and reference "
                         f"(degree {reference.degree}, dt {reference.dt:.6g} s) must share degree and knot spacing")
    shift = (traj.t0 - reference.t0) / traj.dt
    if abs(shift - round(shift)) > 1e-6:
        raise ValueError("replan: trajectory and reference knots are not aligned")
    if edf is None or not hasattr(edf, "query"):
        raise ValueError("replan: no distance field (need an object with .query(points) -> (dist, grad))")
    if not (isinstance(t_now, (int, float, np.floating)) and math.isfinite(t_now)):
        raise ValueError(f"replan: t_now must be a finite time, got {t_now!r}")
    if not (traj.t0 <= t_now <= traj.t_end):
        raise ValueError(f"replan: time {t_now:.6g} s outside the trajectory's domain "
                         f"[{traj.t0:.6g}, {traj.t_end:.6g}] s")
    try:
        mode = Mode(mode)
    except ValueError:
        raise ValueError(f"replan: mode must be 'htp' or 'non_hg', got {mode!r}") from None
    if guidance is not None:
        guidance = np.asarray(guidance, dtype=float)
        if guidance.shape != (3,) or not np.all(np.isfinite(guidance)):
            raise ValueError(f"replan: guidance must be a finite point (3,) m, got {guidance!r}")
    return mode, guidance


@lru_cache(maxsize=16)
def _start_coupling(degree: int, n_dep: int) -> np.ndarray:
    """(n_dep, degree - n_dep): how the first ``n_dep`` control points of a segment must move
    when the next ``degree - n_dep`` move by dC, for the segment's start state (position and
    the first ``n_dep - 1`` derivatives) to stay what it was: dC_dep = -M @ dC.  The state at
    a knot is D @ C over those ``degree`` points (D: the basis' derivatives at u = 0); M =
    D_dd^-1 D_dr, independent of the knot spacing (row scaling by dt^-nu cancels)."""
    d = np.stack([segment_weights(np.array(0.0), degree, 1.0, nu)[:degree] for nu in range(n_dep)])
    m = np.linalg.solve(d[:, :n_dep], d[:, n_dep:])
    m.setflags(write=False)
    return m


@lru_cache(maxsize=64)
def _window_matrices(n_w: int, n_free: int, first_free: int, samples: int, degree: int, dt: float,
                     w_acc: float, w_jerk: float):
    """Constant matrices of a window of ``n_w`` control points (``n_w - degree`` segments)
    whose points ``first_free .. first_free + n_free - 1`` are free and whose first
    ``first_free`` points depend on them (ReplanConfig.start_continuity: the window's start
    state up to derivative ``first_free - 1`` stays the given trajectory's).  They depend
    only on the window's shape, so they are computed once and reused by every replan.

    The window's control points are ``C = E @ X + F`` for the free points X (F, 3):
    ``E`` (n_w, F) here, ``F`` per problem (:func:`_build_problem`).  Returned: the sample
    rows (4M, n_w) of position, velocity, acceleration and jerk at ``samples`` midpoints per
    segment, ``E``, the samples' basis ``rows @ E`` (4M, F), the smoothness form ``A``
    (n_w, n_w) with ``E^T A E`` and ``A E``, and the number of samples M."""
    n_seg = n_w - degree
    u = (np.arange(samples) + 0.5) / samples
    t_local = (np.arange(n_seg)[:, None] + u).ravel() * dt
    rows = np.vstack([collocation_matrix(t_local, 0.0, dt, n_w, degree, nu) for nu in (0, 1, 2, 3)])
    e = np.zeros((n_w, n_free))
    e[first_free + np.arange(n_free), np.arange(n_free)] = 1.0
    n_dep = min(first_free, degree)
    if n_dep < degree:      # the dependent points follow the free ones among the start's points
        coupling = _start_coupling(degree, n_dep)
        e[:n_dep] = -coupling @ e[n_dep:degree]
    a_full = (w_acc * smoothness_matrix(2, n_w, degree, dt) + w_jerk * smoothness_matrix(3, n_w, degree, dt))
    a_e = a_full @ e
    out = (np.ascontiguousarray(rows), e, np.ascontiguousarray(rows @ e), a_full,
           np.ascontiguousarray(e.T @ a_e), a_e, t_local.size)
    for arr in out:
        if isinstance(arr, np.ndarray):
            arr.setflags(write=False)
    return out


def _row_at(t_local: float, n_w: int, degree: int, dt: float, nu: int) -> np.ndarray:
    """Collocation row (n_w,) of the nu-th derivative at window-local time t_local."""
    n_seg = n_w - degree
    x = t_local / dt
    seg = min(max(int(math.floor(x)), 0), n_seg - 1)
    row = np.zeros(n_w)
    row[seg:seg + degree + 1] = segment_weights(np.array(x - seg), degree, dt, nu)
    return row


@lru_cache(maxsize=64)
def _segment_rows(per_segment: int, degree: int, nu: int) -> np.ndarray:
    """Weights (per_segment + 1, k+1) of one segment's control points at evenly spaced u
    in [0, 1] (both ends), for the nu-th u-derivative (divide by dt^nu for time)."""
    u = np.linspace(0.0, 1.0, per_segment + 1)
    rows = segment_weights(u, degree, 1.0, nu)
    rows.setflags(write=False)
    return rows


@dataclass(frozen=True)
class _Plan:
    """Where and what a replan optimizes: free control points ``a .. b``, replan start
    ``t_s`` (knot s), guidance time, horizon end ``t_e``, and the span (t_a, t_b) the free
    points change."""

    s: int
    a: int
    b: int
    t_s: float
    t_hg: float | None
    t_e: float
    span: tuple[float, float]
    collides: bool = False    # the current trajectory comes near an obstacle within the lookahead


def _first_free(traj: UniformBSpline, t: float, config: ReplanConfig) -> tuple[int, int, bool]:
    """A replan acting from ``t`` s: its start knot s, its first free control point a, and
    whether ``config.min_free`` free points still fit before the trajectory's end."""
    s = _first_knot_at_or_after(traj, t)
    a = s + min(config.start_continuity, traj.degree - 1) + 1
    return s, a, a + config.min_free - 1 <= traj.n_ctrl - 1


def _plan_horizon(traj: UniformBSpline, field, t_now: float, guidance: np.ndarray | None,
                  config: ReplanConfig) -> _Plan:
    k = traj.degree
    s, a, fits = _first_free(traj, t_now, config)
    n = traj.n_ctrl
    if not fits:
        raise ValueError(f"replan: time {t_now:.6g} s is too close to the trajectory's end "
                         f"({traj.t_end:.6g} s) to free {config.min_free} control points")
    t_s = traj.t0 + s * traj.dt
    eps_cost = config.epsilon + config.epsilon_margin + getattr(field, "bias", 0.0)
    targets = [t_s + (config.min_guidance_lead + config.rejoin_spacings) * traj.dt]
    distance = None if guidance is None else float(np.linalg.norm(guidance - traj(t_now)))
    t_hg, t_col = _scan_ahead(traj, field, t_now, t_s, t_s + max(config.lookahead_s, (config.max_free + 3) * traj.dt),
                              config.lookahead_s, eps_cost, distance,
                              closest_to=guidance if config.hg_time == "closest" else None)
    if t_hg is not None:
        t_hg = min(max(t_hg, t_s + config.min_guidance_lead * traj.dt), traj.t_end)
        # paper V-B: the guidance acts on the end point of the replanned segment
        targets.append(t_hg if config.hg_at_end else t_hg + config.rejoin_spacings * traj.dt)
    if t_col is not None:
        targets.append(t_col + config.rejoin_spacings * traj.dt)
    t_target = max(targets)
    # Greville time of control point i is t0 + (i - (k-1)/2) dt: the first one at or after t_target
    b = int(math.ceil((t_target - traj.t0) / traj.dt + (k - 1) / 2.0 - 1e-9))
    b = min(max(b, a + config.min_free - 1), a + config.max_free - 1, n - 1)
    greville_b = traj.t0 + (b - (k - 1) / 2.0) * traj.dt
    t_e = float(min(max(greville_b, t_s), traj.t_end))
    if t_hg is not None:
        t_hg = min(t_hg, greville_b)
        if config.hg_at_end:
            t_e = t_hg
    seg_b = min(b, traj.n_segments - 1)
    return _Plan(s, a, b, t_s, t_hg, t_e, (t_s, traj.t0 + (seg_b + 1) * traj.dt), t_col is not None)


def _across(offset: np.ndarray, velocity: np.ndarray) -> np.ndarray:
    """``offset`` (..., 3) m without its component along ``velocity`` (..., 3) m/s (kept
    whole where the speed is below 1 mm/s)."""
    speed = np.linalg.norm(velocity, axis=-1, keepdims=True)
    n = np.divide(velocity, speed, out=np.zeros_like(velocity), where=speed > 1e-3)
    return offset - np.sum(offset * n, axis=-1, keepdims=True) * n


def _capped(offset: np.ndarray, size: float) -> np.ndarray:
    """``offset`` (..., 3) m scaled down to at most ``size`` m long."""
    norm = np.linalg.norm(offset, axis=-1, keepdims=True)
    return offset * np.minimum(1.0, size / np.maximum(norm, 1e-12))


def _ray_gate_misses(guidance: np.ndarray, origin: np.ndarray, gates: np.ndarray):
    """Where the click's ray (from the camera ``origin`` (3,) m through ``guidance`` (3,) m)
    passes the gate centres ``gates`` (N, 3) m: the distance along the ray to each one's foot
    (N,) m (negative behind the camera), the feet (N, 3) m and the miss (N,) m; None for a ray
    of no length or no gates."""
    ray = guidance - origin
    depth = float(np.linalg.norm(ray))
    if depth < 1e-6 or not len(gates):
        return None
    d = ray / depth
    foot = (gates - origin) @ d
    aim = origin + foot[:, None] * d
    return foot, aim, np.linalg.norm(aim - gates, axis=1)


def _aims_off_the_map(guidance: np.ndarray, origin: np.ndarray, gates: np.ndarray, miss: float) -> bool:
    """Whether the click's ray passes no gate of the prior map (``gates`` (N, 3) m) ahead of
    the camera within ``miss`` m: it aims at something the map does not have there."""
    misses = _ray_gate_misses(guidance, origin, gates)
    if misses is None:          # no map to tell, or no ray
        return False
    foot, _, off = misses
    return not bool(np.any((foot > 0.0) & (off < miss)))


def _ray_approach_origin(traj: UniformBSpline, plan: _Plan, guidance: np.ndarray | None, origin: np.ndarray | None,
                         gates: np.ndarray | None, config: ReplanConfig) -> np.ndarray | None:
    """The click's ray origin (3,) m for the approach on its ray (``_build_problem``), or None
    where that approach does not act: with ``config.ray_off_map``, only for a click aimed off
    the prior map (``gates`` (N, 3) m) or, by ``config.ray_gate_angle``, through a prior gate as
    the course ``traj`` enters it; never without the gates to tell."""
    if origin is None or guidance is None or config.ray_weight <= 0 or not config.ray_off_map:
        return origin
    if gates is not None and (_aims_off_the_map(guidance, origin, gates, config.unmapped_miss)
                              or _ray_enters_as_the_course(traj, plan, guidance, origin, gates, config)):
        return origin
    return None


def _ray_enters_as_the_course(traj: UniformBSpline, plan: _Plan, guidance: np.ndarray, origin: np.ndarray,
                              gates: np.ndarray, config: ReplanConfig) -> bool:
    """Whether the click's ray (from ``origin`` (3,) m through ``guidance`` (3,) m) passes a gate
    of the prior map (``gates`` (N, 3) m; within ``config.unmapped_miss``, ahead of the camera)
    within ``config.ray_gate_angle`` deg of the course's direction where the course from ``t_s``
    (``lookahead_s`` on) passes nearest the ray there -- the nearest such gate along the ray;
    False when off (0) or no gate counts."""
    if config.ray_gate_angle <= 0:
        return False
    misses = _ray_gate_misses(guidance, origin, gates)
    t_last = min(plan.t_s + config.lookahead_s, traj.t_end)
    if misses is None or t_last <= plan.t_s:
        return False
    foot, aim, off = misses
    near = np.flatnonzero((foot > 0.0) & (off < config.unmapped_miss))
    if near.size == 0:
        return False
    i = near[np.argmin(foot[near])]
    _, (course, velocity) = _knot_grid_samples(traj, plan.t_s, t_last, 10, (0, 1))
    k = int(np.argmin(np.linalg.norm(course - aim[i], axis=1)))
    speed = float(np.linalg.norm(velocity[k]))
    ray_dir = (guidance - origin) / float(np.linalg.norm(guidance - origin))
    return speed > 1e-3 and float(ray_dir @ velocity[k]) / speed > math.cos(math.radians(config.ray_gate_angle))


def _past_the_gate(traj: UniformBSpline, field, t_now: float, guidance: np.ndarray | None,
                   origin: np.ndarray | None, gates: np.ndarray | None, config: ReplanConfig,
                   threshold: float) -> tuple[float, int | None]:
    """Where a replan for a click aimed past the gate being passed starts: (t s, gate index),
    else (``t_now``, None).

    ``origin`` (3,) m: the camera the ray through ``guidance`` (3,) m was cast from; ``gates``
    (N, 3) m: the prior map's gate centres.  The gate is the first one the course ``traj`` comes
    nearest, within ``config.pass_gate_reach`` m of its centre, between ``t_now`` and
    ``t_now + pass_gate_s``; the click looks past it when its ray passes that centre more than
    ``pass_gate_miss`` m off.  The start is then ``pass_gate_after_s`` after that nearest
    approach -- provided the course from ``t_now`` to ``pass_gate_s`` after that start stays
    ``threshold`` m (the replan's hard check) or more from every surface in ``field``, and a
    replan still fits before the trajectory's end."""
    if config.pass_gate_s <= 0 or guidance is None or origin is None or gates is None or not len(gates):
        return t_now, None
    t_last = min(t_now + 2.0 * config.pass_gate_s + config.pass_gate_after_s, traj.t_end)
    misses = _ray_gate_misses(guidance, origin, gates)
    if misses is None or t_last <= t_now:
        return t_now, None
    times, (course,) = _knot_grid_samples(traj, t_now, t_last, 16, (0,))
    soon = times <= t_now + config.pass_gate_s + config.pass_gate_after_s
    gap = np.linalg.norm(course[soon, None, :] - gates[None, :, :], axis=2)     # (T, N) m
    k = np.argmin(gap, axis=0)                                                  # (N,)
    t_near = times[k]
    passing = ((gap[k, np.arange(len(gates))] < config.pass_gate_reach) & (t_near > t_now)
               & (t_near <= t_now + config.pass_gate_s) & (k < int(soon.sum()) - 1))
    if not passing.any():
        return t_now, None
    i = int(np.flatnonzero(passing)[np.argmin(t_near[passing])])
    if misses[2][i] <= config.pass_gate_miss:
        return t_now, None               # aimed through the gate being passed
    t_start = float(t_near[i]) + config.pass_gate_after_s
    if not _first_free(traj, t_start, config)[2]:
        return t_now, None               # no room left to replan after the gate
    held = course[(times >= t_now) & (times <= t_start + config.pass_gate_s)]
    if held.size and float(np.min(field(held)[0])) < threshold:
        return t_now, None               # something to avoid at the gate or just after it
    return t_start, i


def _on_gate_guidance(traj: UniformBSpline, plan: _Plan, guidance: np.ndarray, origin: np.ndarray,
                      gates: np.ndarray, config: ReplanConfig) -> np.ndarray | None:
    """The guidance (3,) m for a click aimed at a gate the course runs through, else None.

    ``origin`` (3,) m: the camera the ray through ``guidance`` was cast from; ``gates`` (N, 3) m:
    the prior map's gate centres.  A gate counts when the ray passes within ``config.on_gate`` m
    of its centre ahead of the camera (before the point or beyond it) and the course from
    ``t_s`` to ``t_s + lookahead_s`` passes within ``config.on_gate`` of the ray's point there --
    unless the gate lies ``config.on_gate_room`` or more beyond the point, the ray meets the
    course there within ``config.on_gate_angle`` of its direction and the re-cut would move the
    point no more than ``config.on_gate_keep`` (then None: the point is kept, a sidestep).
    The guidance is then ``traj(t_hg)`` plus the ray's miss of the course at that gate (across
    the path): what the click says about the course -- a little off at the gate -- without the
    straight line its point, cut at speed x t_pred, draws: inside the curve before a gate
    clicked from afar, past the gate and on to its far bar when clicked from close by.  A ray
    aimed at a moved gate passes the prior one too far off to count."""
    t_last = min(plan.t_s + config.lookahead_s, traj.t_end)
    misses = _ray_gate_misses(guidance, origin, gates)
    if plan.t_hg is None or misses is None or t_last <= plan.t_s:
        return None
    foot, aim, off = misses
    on_ray = (foot > 0.0) & (off < config.on_gate)
    if not on_ray.any():
        return None
    _, (course, velocity) = _knot_grid_samples(traj, plan.t_s, t_last, 10, (0, 1))
    depth = float(np.linalg.norm(guidance - origin))           # > 0: _ray_gate_misses answered
    ray_dir = (guidance - origin) / depth
    cos_max = math.cos(math.radians(config.on_gate_angle))
    for i in np.flatnonzero(on_ray)[np.argsort(foot[on_ray])]:       # the nearest such gate
        gap = np.linalg.norm(course - aim[i], axis=1)
        k = int(np.argmin(gap))
        if gap[k] < config.on_gate:
            speed = float(np.linalg.norm(velocity[k]))
            recut = traj(plan.t_hg) + _across(aim[i] - course[k], velocity[k])
            if (config.on_gate_angle > 0 and foot[i] >= depth + config.on_gate_room and speed > 1e-3
                    and float(ray_dir @ velocity[k]) / speed > cos_max
                    and float(np.linalg.norm(recut - guidance)) <= config.on_gate_keep):
                return None       # a sidestep short of a gate the straight line reaches as the course does
            return recut
    return None


def _moved_gate_time(traj: UniformBSpline, plan: _Plan, guidance: np.ndarray, origin: np.ndarray,
                     gates: np.ndarray, config: ReplanConfig) -> float | None:
    """The time s at which the course passes the prior-map gate a click aims at, moved; else None.

    ``origin`` (3,) m: the camera the ray through ``guidance`` (3,) m was cast from; ``gates``
    (N, 3) m: the prior map's gate centres.  A gate counts when the ray passes its centre at
    least ``config.unmapped_miss`` and less than ``config.moved_gate`` m off, ``moved_gate_depth``
    m or more ahead of the camera, and the course from ``t_hg`` on (as far as a guided tail
    reaches) passes it within ``moved_gate`` m: the nearest such gate along the ray.  A gate the
    course passes at ``t_hg`` or before (the point lies past it) gives ``t_hg``.  For a click
    the caller found aimed off the prior map (``_aims_off_the_map``); 0 = off."""
    if config.moved_gate <= 0 or plan.t_hg is None:
        return None
    misses = _ray_gate_misses(guidance, origin, gates)
    t_last = min(plan.t_e + config.tail_hold_s + config.tail_ray_hold_s + config.tail_fade_s, traj.t_end)
    if misses is None or t_last <= plan.t_hg:
        return None
    foot, _, off = misses
    near = (foot >= config.moved_gate_depth) & (off >= config.unmapped_miss) & (off < config.moved_gate)
    if not near.any():
        return None
    times, (course,) = _knot_grid_samples(traj, plan.t_hg, t_last, 10, (0,))
    for i in np.flatnonzero(near)[np.argsort(foot[near])]:
        gap = np.linalg.norm(course - gates[i], axis=1)
        k = int(np.argmin(gap))
        if gap[k] < config.moved_gate and k < len(times) - 1:      # passed within the window
            return max(float(times[k]), plan.t_hg)
    return None


def _tail_offsets(traj: UniformBSpline, plan: _Plan, guidance: np.ndarray, origin: np.ndarray | None,
                  times: np.ndarray, config: ReplanConfig, ray_hold: float = 0.0,
                  moved_gate_t: float | None = None) -> tuple[np.ndarray, float | None]:
    """The guided tail's shift (len(times), 3) m, across the path, of the course at ``times`` s,
    and the time s of the ray's closest approach to the course when it comes back towards it
    (else None).

    The guidance point's offset from ``traj(t_hg)`` -- unless the click's ray comes back
    towards the course beyond the point.  With the click's ``origin`` (3,) m (the camera the
    ray was cast from), after ``t_hg`` the shift is the offset of the ray's point abreast of
    ``traj(t)`` (in the plane across the path there, and no longer than the point's) up to the
    ray's closest approach to the course, and what it is there from then on.  The ray says where the
    person looks, the point only how far ahead the drone should be (speed x t_pred): a click
    on a gate the course already runs through, made from the curve before it, puts the point
    inside the curve, and its ray meets the course again at the gate -- carrying the point's
    offset on moved the crossing of a rotated gate 0.7-1.3 m off its centre while the ray
    crossed 0.1 m off (soccer_field_changed, gates 6 and 7).  A ray that leaves the course
    (a moved gate; or a point past the gate, where the course turns and the ray flies on)
    keeps the point's offset: it never adds to the shift -- unless it aims at a moved gate the
    course passes at ``moved_gate_t`` s (``_moved_gate_time``): then the shift follows the ray
    out to that time, past the point's offset, and stays what it is there.  Each shift is at
    most ``tail_max_shift`` m long (``moved_gate_shift`` for a moved gate)."""
    t_hg = plan.t_hg
    off_g = _across(guidance - traj(t_hg), traj(t_hg, 1))
    out = np.repeat(off_g[None, :], len(times), axis=0)
    t_meet = None
    ray = None if origin is None else guidance - origin
    if ray is not None and float(np.linalg.norm(ray)) > 1e-6:
        d = ray / np.linalg.norm(ray)
        t_last = min(plan.t_e + config.tail_hold_s + ray_hold + config.tail_fade_s,
                     traj.t_end)                                                   # the shifted tail
        n = max(2, int(math.ceil((t_last - t_hg) / (0.1 * traj.dt))) + 1)
        grid = np.linspace(t_hg, t_last, n)
        course, velocity = traj(grid), traj(grid, 1)
        tangent = velocity / np.maximum(np.linalg.norm(velocity, axis=1, keepdims=True), 1e-9)
        # the ray's point abreast of the course point; the nearest one where the ray runs
        # nearly across the path (no abreast point worth the name)
        cos = tangent @ d
        level = np.sum((course - guidance) * tangent, axis=1)
        along = np.where(np.abs(cos) > 0.3, level / np.where(np.abs(cos) > 0.3, cos, 1.0), (course - guidance) @ d)
        offs = _across(guidance + np.maximum(along, 0.0)[:, None] * d - course, velocity)
        if moved_gate_t is not None and moved_gate_t > t_hg:
            # out along the ray to the moved gate, and what it is there from then on
            offs[0] = off_g
            t_meet = float(moved_gate_t)
            after = times > t_hg
            tq = np.minimum(times[after], t_meet)
            out[after] = np.stack([np.interp(tq, grid, offs[:, j]) for j in range(3)], axis=1)
            return _capped(out, config.moved_gate_shift), t_meet
        offs = _capped(offs, float(np.linalg.norm(off_g)))       # never more than the point's
        offs[0] = off_g
        size = np.linalg.norm(offs, axis=1)
        i_min = int(np.argmin(size))                              # the ray's closest approach
        if size[i_min] < size[0] - 1e-3:
            t_meet = float(grid[i_min])
            after = times > t_hg
            tq = np.minimum(times[after], grid[i_min])
            out[after] = np.stack([np.interp(tq, grid[:i_min + 1], offs[:i_min + 1, j]) for j in range(3)], axis=1)
    return _capped(out, config.moved_gate_shift if moved_gate_t is not None else config.tail_max_shift), t_meet


def _guided_tail(traj: UniformBSpline, plan: _Plan, guidance: np.ndarray,
                 config: ReplanConfig, bias: float = 0.0,
                 origin: np.ndarray | None = None, ray_hold: float = 0.0,
                 moved_gate_t: float | None = None) -> tuple[UniformBSpline, np.ndarray]:
    """``traj`` with its control points from the first free one (``plan.a``) on shifted
    across the path towards the guidance (``_tail_offsets``: the guidance point's offset from
    ``traj(t_hg)``, following the click's ray beyond it when its ``origin`` is known).  The
    shift of a control point follows its Greville time t: it rises from 0 at ``t_s`` to whole at
    ``t_e`` (quintic smoothstep), stays whole until ``t_e + tail_hold_s`` (or on, by up to
    ``ray_hold`` s, to where the click's ray comes closest to the course), then fades out
    over ``tail_fade_s``.  Control points only move, the ones before ``plan.a`` not at all
    (with a C4 start the curve stays equal to ``traj`` up to ``t_s``; with a lower
    ``start_continuity`` the problem moves the dependent points back onto the start
    state).  The free points' start and feasible box are centred on the shifted ones; the control points after the
    horizon (where the span rejoins) are the shifted course.

    Why: the free span must rejoin the control points after the horizon.  Unshifted they
    are the old course -- for a moved gate the one through its old place -- and the span
    bent back to it 0.3-0.9 s after the guidance point, before the gate the click aimed at
    (gate 9 of soccer_field_changed was crossed 1.3-2.5 m off while the clicks landed on
    its axis).  Shifted, the span rejoins a course through the human's correction, and the
    old course itself only after the fade.
    Returns the shifted trajectory and the shift (3,) m at ``t_e`` (the L_ref target there
    moves with it)."""
    k = traj.degree
    if plan.t_hg is None or plan.a >= traj.n_ctrl:
        return traj, np.zeros(3)
    idx = np.arange(plan.a, traj.n_ctrl)
    greville = traj.t0 + (idx - (k - 1) / 2.0) * traj.dt
    offsets, t_meet = _tail_offsets(traj, plan, guidance, origin, np.append(greville, plan.t_e), config, ray_hold,
                                    moved_gate_t)
    offset, offsets = offsets[-1], offsets[:-1]
    rise = smoothstep((greville - plan.t_s) / max(plan.t_e - plan.t_s, 1e-9))
    hold_end = plan.t_e + config.tail_hold_s
    if t_meet is not None:
        hold_end = max(hold_end, min(t_meet, hold_end + ray_hold))
    fade = 1.0 - smoothstep((greville - hold_end) / config.tail_fade_s)
    weight = np.minimum(rise, fade)
    old = traj.ctrl[plan.a:]
    shifted = old + weight[:, None] * offsets
    world = config.inner_world(bias)
    if world is not None:     # no shift out of the world (less the margin) beyond where a point was
        shifted = np.clip(shifted, np.minimum(world[0], old), np.maximum(world[1], old))
    return traj.replace_ctrl(plan.a, shifted), offset


def _ray_targets(start: np.ndarray, guidance: np.ndarray, origin: np.ndarray, n: int,
                 share_from: float) -> tuple[np.ndarray, np.ndarray]:
    """Where the approach to a guidance point should be on the click's ray.

    ``start`` (3,) m: the trajectory at the replan's start t_s; ``guidance`` (3,) m: the
    point, on the ray from ``origin`` (3,) m (the camera the click was made from).  Returns
    the shares u (n,) of the way t_s -> t_hg, evenly from ``share_from`` (< 1, t_hg itself
    excluded: L_hg holds it), and the ray's points (n, 3) m at those shares of the way from
    the start's foot on the ray to the guidance point -- empty when the start is already level
    with or past the point.

    Why: L_hg pulls one point; the curve from the vehicle's state to it bows towards the
    old course in between, and a gate the click aimed through lies on the ray *before* the
    point when it is nearer than speed x t_pred: a rotated gate 7 was crossed 0.8 m off its
    centre (and its frame hit) by a replan whose ray crossed 0.05 m off it."""
    ray = guidance - origin
    length = float(np.linalg.norm(ray))
    if length < 1e-6:
        return np.empty(0), np.empty((0, 3))
    d = ray / length
    s0 = float((start - origin) @ d)
    if s0 >= length - 1e-6:
        return np.empty(0), np.empty((0, 3))
    u = share_from + (1.0 - share_from) * np.arange(n) / n
    return u, origin + (s0 + u * (length - s0))[:, None] * d


def _build_problem(traj: UniformBSpline, reference: UniformBSpline, plan: _Plan, mode: Mode,
                   guidance: np.ndarray | None, config: ReplanConfig, weights: CostWeights,
                   ref_shift: np.ndarray | None = None, given: UniformBSpline | None = None,
                   origin: np.ndarray | None = None) -> _Problem:
    """Precompute the constant parts of the objective for ``plan``; ``ref_shift`` (3,) m
    moves the L_ref position target at ``t_e`` (the guided tail's offset, _guided_tail).
    ``given``: the trajectory whose state at ``t_s`` the new one keeps (default ``traj``;
    ``traj`` may be its guided-tail shift, which moves points the start state depends on).
    ``origin`` (3,) m: the click's ray origin; with ``config.ray_weight`` > 0 the approach to
    the guidance point is pulled onto that ray (``_ray_targets``)."""
    k = traj.degree
    given = traj if given is None else given
    seg_b = min(plan.b, traj.n_segments - 1)
    w0, w1 = plan.s, seg_b + k            # window: every control point shaping segments s .. seg_b
    n_w = w1 - w0 + 1
    n_free = plan.b - plan.a + 1
    first_free = plan.a - w0
    rows, e, basis, a_full, quad_a, a_e, m = _window_matrices(
        n_w, n_free, first_free, config.samples_per_segment, k, traj.dt, weights.acc, weights.jerk)
    ctrl_w = traj.ctrl[w0:w1 + 1]
    x0 = np.array(ctrl_w[first_free:first_free + n_free])
    # C = E X + F: F holds the fixed points (E's rows are 0 there) and the dependent points'
    # constant part -- the given start points, moved against how the rest of the start's
    # points differ from the given ones beyond E (_start_coupling)
    f = np.array(ctrl_w, dtype=float)
    f[first_free:first_free + n_free] = 0.0
    n_dep = min(first_free, k)
    if n_dep < k:
        anchor = given.ctrl[w0:w0 + k]
        f[:n_dep] = anchor[:n_dep] + _start_coupling(k, n_dep) @ (anchor[n_dep:] - f[n_dep:k])
    offset = rows @ f
    quad_b = a_e.T @ f
    quad_c = float(np.sum(f * (a_full @ f)))

    def row(t, nu):
        r = _row_at(t - (traj.t0 + w0 * traj.dt), n_w, k, traj.dt, nu)
        return r @ e, r @ f

    if mode is Mode.HTP and guidance is not None:
        hg_row, hg_off = row(plan.t_hg, 0)
        p_hg = guidance
    else:
        hg_row = hg_off = p_hg = None
    ray_rows = ray_off = ray_target = None
    if hg_row is not None and origin is not None and config.ray_weight > 0 and plan.t_hg > plan.t_s:
        u, ray_target = _ray_targets(given(plan.t_s), guidance, origin, config.ray_samples, config.ray_from)
        if len(u):
            pairs = [row(plan.t_s + ui * (plan.t_hg - plan.t_s), 0) for ui in u]
            ray_rows, ray_off = np.array([r for r, _ in pairs]), np.array([o for _, o in pairs])
        else:
            ray_target = None
    rp, op = row(plan.t_e, 0)
    rv, ov = row(plan.t_e, 1)
    ref_target = np.stack([reference(plan.t_e), reference(plan.t_e, 1)])
    if ref_shift is not None:
        ref_target[0] += ref_shift
    return _Problem(x0=x0, basis=basis, offset=offset, n_samples=m,
                    dt_sample=traj.dt / config.samples_per_segment, quad_a=quad_a, quad_b=quad_b, quad_c=quad_c,
                    hg_row=hg_row, hg_off=hg_off, p_hg=p_hg, ray_rows=ray_rows, ray_off=ray_off,
                    ray_target=ray_target, ray_weight=config.ray_weight, ref_rows=np.stack([rp, rv]),
                    ref_off=np.stack([op, ov]), ref_target=ref_target, window_map=e, window_off=f, window_first=w0)


LIPSCHITZ = math.sqrt(3.0)  # bound on |grad| of a trilinear interpolant of a 1-Lipschitz grid


def _quadratic(problem: _Problem, weights: CostWeights) -> tuple[np.ndarray, np.ndarray, float]:
    """The objective's quadratic part -- smoothness plus the weighted end-point rows (L_ref
    position and velocity at t_e, L_hg at t_hg) -- as ``f(X) = sum(X * (h X + 2 b)) + c`` over
    the free control points X (F, 3): h (F, F), b (F, 3), c."""
    rows, offs, targets, wts = [problem.ref_rows[0], problem.ref_rows[1]], \
        [problem.ref_off[0], problem.ref_off[1]], [problem.ref_target[0], problem.ref_target[1]], \
        [weights.ref_p, weights.ref_v]
    if problem.hg_row is not None:
        rows.append(problem.hg_row)
        offs.append(problem.hg_off)
        targets.append(problem.p_hg)
        wts.append(weights.hg)
    if problem.ray_rows is not None:
        rows.extend(problem.ray_rows)
        offs.extend(problem.ray_off)
        targets.extend(problem.ray_target)
        wts.extend([weights.hg * problem.ray_weight] * len(problem.ray_rows))
    r = np.array(rows)                        # (E, F)
    e0 = np.array(offs) - np.array(targets)   # (E, 3)
    wv = np.array(wts)[:, None]
    h = problem.quad_a + r.T @ (wv * r)
    b = problem.quad_b + r.T @ (wv * e0)
    c = problem.quad_c + float(np.sum(wv * e0 * e0))
    return h, b, c


class _Objective:
    """Fused objective.  The guidance, reference and smoothness terms are quadratic in the
    free control points and are merged into one quadratic form at set-up; collision and
    feasibility act on samples (one stacked product gives positions, velocities and
    accelerations; one transposed product maps their gradients back).

    Distance queries are skipped where they provably cannot matter: the field is
    Lipschitz (|grad d| <= sqrt(3) for the trilinear interpolant of a distance grid), so a
    sample queried at p_q with distance d_q cannot come within eps of an obstacle while
    sqrt(3) |p - p_q| < d_q - eps, and its collision cost and gradient are exactly zero.
    Only samples that moved far enough, or are near an obstacle, are re-queried.
    """

    def __init__(self, problem: _Problem, field: "_FieldQuery", config: ReplanConfig, weights: CostWeights):
        self.p = problem
        self.field = field
        self.edf = field.edf
        self.w = weights
        self.eps = config.epsilon + config.epsilon_margin + field.bias
        self.v_lim2 = (config.feasibility_fraction * config.max_speed) ** 2
        self.a_lim2 = (config.feasibility_fraction * config.max_accel) ** 2
        self.rate2 = (config.feasibility_fraction * config.max_tilt_rate) ** 2
        self.evaluations = 0
        self.iterations = 0
        self.queries = 0
        self.best_f = math.inf
        self.best_x = problem.x0.ravel().copy()
        self.interrupted = False     # set when _solve's interrupt stopped the attempt
        self.h, self.b, self.c = _quadratic(problem, weights)
        m = problem.n_samples
        rows = (4 if self.rate2 > 0 else 3) * m   # the jerk samples only where the tilt-rate hinge reads them
        self.basis = problem.basis[:rows]
        self.basis_t = np.ascontiguousarray(self.basis.T)
        self.offset = problem.offset[:rows]
        self.m = m
        self.w_col = weights.col * problem.dt_sample
        self.w_fea = weights.fea * problem.dt_sample
        self.g_s = np.zeros((rows, 3))
        self.compiled = field.compiled
        if self.compiled:
            self.h = np.ascontiguousarray(self.h)
            self.b = np.ascontiguousarray(self.b)
            self.basis = np.ascontiguousarray(self.basis)
            self.offset = np.ascontiguousarray(self.offset)
            self.grad_buf = np.zeros((problem.x0.shape[0], 3))
            self.parts = np.zeros(2)
            self.kernel_tail = field.arrays + (self.eps, self.w_col, self.v_lim2, self.a_lim2, self.w_fea, self.rate2,
                                               self.grad_buf, self.parts)
        else:
            pos0 = (problem.basis[:m] @ problem.x0 + problem.offset[:m])
            d0, _ = field(pos0)
            self.queries += 1
            self.q_pos = pos0.copy()
            self.q_d = np.asarray(d0, dtype=float).copy()

    def __call__(self, x: np.ndarray, grad: np.ndarray) -> float:
        if self.compiled:
            f = _objective_kernel(x.reshape(-1, 3), self.h, self.b, self.c, self.basis, self.offset, self.m,
                                  *self.kernel_tail)
            self.evaluations += 1
            if f < self.best_f:
                self.best_f = f
                self.best_x = x.copy()
                self.iterations += 1
            if grad.size:
                grad[:] = self.grad_buf.ravel()
            return f
        return self.evaluate_numpy(x, grad)

    def evaluate_numpy(self, x: np.ndarray, grad: np.ndarray) -> float:
        """The same objective in numpy (fallback for fields other than TiledEdf)."""
        xm = x.reshape(-1, 3)
        hx = self.h @ xm
        f = float(np.sum(xm * (hx + 2.0 * self.b))) + self.c
        g = 2.0 * (hx + self.b)
        s = self.basis @ xm + self.offset
        m = self.m
        pos, vel, acc, jrk = s[:m], s[m:2 * m], s[2 * m:3 * m], s[3 * m:]
        g_s = None
        # collision (eq. 12-13) on the samples that may be near an obstacle
        delta = pos - self.q_pos
        moved2 = np.einsum("ij,ij->i", delta, delta)
        slack = self.q_d - self.eps
        need = (slack <= 0.0) | (3.0 * moved2 >= slack * slack)
        if need.any():
            idx = np.flatnonzero(need)
            d, gd = self.field(pos[idx])
            self.queries += 1
            self.q_pos[idx] = pos[idx]
            self.q_d[idx] = d
            near = d < self.eps
            if near.any():
                k = idx[near]
                short = d[near] - self.eps
                v = vel[k]
                speed = np.sqrt(np.einsum("ij,ij->i", v, v))
                wg = self.w_col * short * short / (2.0 * self.eps)
                f += float(np.sum(wg * speed))
                g_s = self.g_s
                g_s.fill(0.0)
                g_s[k] = (self.w_col * short / self.eps * speed)[:, None] * gd[near]
                g_s[m + k] = (wg / np.maximum(speed, 1e-6))[:, None] * v
        # feasibility (eq. 11): cubic hinge on squared speed and acceleration
        ev = np.einsum("ij,ij->i", vel, vel) - self.v_lim2
        ea = np.einsum("ij,ij->i", acc, acc) - self.a_lim2
        if ev.max() > 0.0 or ea.max() > 0.0:
            if g_s is None:
                g_s = self.g_s
                g_s.fill(0.0)
            ev = np.maximum(ev, 0.0)
            ea = np.maximum(ea, 0.0)
            f += self.w_fea * float(np.sum(ev ** 3) + np.sum(ea ** 3))
            g_s[m:2 * m] += (6.0 * self.w_fea * ev * ev)[:, None] * vel
            g_s[2 * m:3 * m] += (6.0 * self.w_fea * ea * ea)[:, None] * acc
        if self.rate2 > 0.0:
            er, thrust = _tilt_excess(acc, jrk, self.rate2)
            if er.max() > 0.0:
                if g_s is None:
                    g_s = self.g_s
                    g_s.fill(0.0)
                er = np.maximum(er, 0.0)
                kr = (6.0 * self.w_fea * er * er)[:, None]
                f += self.w_fea * float(np.sum(er ** 3))
                g_s[2 * m:3 * m] -= kr * thrust
                g_s[3 * m:] += kr * jrk / self.rate2
        if g_s is not None:
            g += self.basis_t @ g_s
        self.evaluations += 1
        if f < self.best_f:
            self.best_f = f
            self.best_x = x.copy()
            self.iterations += 1
        if grad.size:
            grad[:] = g.ravel()
        return f

    def terms(self, x: np.ndarray) -> dict:
        """Every term's value at x (keys hg, col, ref, smooth, fea, total)."""
        p, w = self.p, self.w
        xm = x.reshape(-1, 3)
        if self.compiled:
            total = self(x, np.empty(0))
            self.evaluations -= 1   # reporting, not an optimizer evaluation
            f_col, f_fea = float(self.parts[0]), float(self.parts[1])
        else:
            s = p.basis @ xm + p.offset
            m = p.n_samples
            pos, vel, acc, jrk = s[:m], s[m:2 * m], s[2 * m:3 * m], s[3 * m:]
            f_col = collision_samples(pos, vel, self.edf, self.eps, w.col, p.dt_sample, query=self.field(pos))[0]
            f_fea = feasibility_samples(vel, acc, math.sqrt(self.v_lim2), math.sqrt(self.a_lim2), w.fea,
                                        p.dt_sample)[0]
            if self.rate2 > 0.0:
                f_fea += self.w_fea * float(np.sum(np.maximum(_tilt_excess(acc, jrk, self.rate2)[0], 0.0) ** 3))
        f_smooth = float(np.sum(xm * (p.quad_a @ xm)) + 2.0 * np.sum(xm * p.quad_b) + p.quad_c)
        e = p.ref_rows @ xm + p.ref_off - p.ref_target
        f_ref = float(w.ref_p * (e[0] @ e[0]) + w.ref_v * (e[1] @ e[1]))
        f_hg = 0.0
        if p.hg_row is not None:
            r = p.hg_row @ xm + p.hg_off - p.p_hg
            f_hg = float(w.hg * (r @ r))
        if p.ray_rows is not None:     # the approach on the click's ray: part of the guidance term
            r = p.ray_rows @ xm + p.ray_off - p.ray_target
            f_hg += float(w.hg * p.ray_weight * np.sum(r * r))
        costs = {"hg": f_hg, "col": f_col, "ref": f_ref, "smooth": f_smooth, "fea": f_fea}
        costs["total"] = f_hg + f_col + f_ref + f_smooth + f_fea
        return costs


def _quadratic_start(problem: _Problem, weights: CostWeights, box: float) -> np.ndarray:
    """Initial free control points (F, 3): the minimum of the objective's quadratic part
    (``_quadratic``: smoothness, L_ref and, in HTP mode, L_hg -- one (F, F) solve shared by
    the three axes), clipped to the feasible box of half-width ``box`` m around ``x0``.

    Collision and feasibility are what is left for MMA; away from obstacles this start is
    already the optimum and the solver only confirms it.  From the current trajectory MMA,
    a first-order method with conservative separable steps, took hundreds of evaluations
    to cross this coupled quadratic (condition number of h 1e2-1.5e3 on the planner bench,
    10-300 with L_hg: the guidance row is what conditions it).  Returns ``x0`` if the
    system is singular (it is not while the first free point has fixed neighbours)."""
    h, b, _ = _quadratic(problem, weights)
    try:
        x = np.linalg.solve(h, -b)
    except np.linalg.LinAlgError:
        return problem.x0
    if not np.all(np.isfinite(x)):
        return problem.x0
    return np.clip(x, problem.x0 - box, problem.x0 + box)


def _detour_start(problem: _Problem, field, config: ReplanConfig, box: float,
                  side_hint: np.ndarray | None, base: np.ndarray | None = None) -> np.ndarray:
    """Initial free control points (F, 3) for a span that collides.

    A distance-field gradient cannot say which way to leave an obstacle the path runs
    straight into (at its axis the pushes cancel; an unsigned field even pulls samples
    inside a solid towards its middle).  Planners give the optimizer a collision-free
    initial path (the paper's baseline uses a search front-end); here: shift the colliding
    stretch sideways or vertically by the smallest offset (0.25 m steps, up to ``box``)
    at which the shifted samples clear ``epsilon + margin``.  The direction is the
    human's side when a guidance point is given (``side_hint``: guidance minus the
    colliding stretch's centre), otherwise the one that needs the smallest offset.
    ``base`` (F, 3): the guess to shift (default ``x0``, e.g. ``_quadratic_start``'s);
    returned unchanged when its span does not collide."""
    m = problem.n_samples
    x0 = problem.x0 if base is None else base
    pos = problem.basis[:m] @ x0 + problem.offset[:m]
    d, _ = field(pos)
    eps = config.epsilon + config.epsilon_margin + getattr(field, "bias", 0.0)
    hit = d < eps
    if not hit.any():
        return x0
    vel = problem.basis[m:2 * m] @ x0 + problem.offset[m:2 * m]
    v = vel[hit].mean(axis=0)
    v_h = np.array([v[0], v[1], 0.0])
    if np.linalg.norm(v_h) < 1e-6:
        v_h = np.array([1.0, 0.0, 0.0])
    v_h /= np.linalg.norm(v_h)
    lateral = np.array([-v_h[1], v_h[0], 0.0])
    directions = [lateral, -lateral, np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, -1.0])]
    centre = pos[hit].mean(axis=0)
    if side_hint is not None:
        toward = side_hint - centre
        directions.sort(key=lambda u: -float(u @ toward))
    steps = np.arange(0.25, box + 1e-9, 0.25) if box >= 0.25 else np.array([box])   # m, offsets tried
    probe = pos[hit]
    best = None
    for u in directions:
        shifted = (probe[None, :, :] + steps[:, None, None] * u).reshape(-1, 3)
        dd = field(shifted)[0].reshape(steps.size, -1).min(axis=1)
        ok = np.flatnonzero(dd >= eps)
        if ok.size:
            cand = (float(steps[ok[0]]), u)
            if side_hint is not None:
                best = cand
                break
            if best is None or cand[0] < best[0]:
                best = cand
    if best is None:
        return x0
    magnitude, u = best
    influence = problem.basis[:m][hit].max(axis=0)              # (F,) weight on the colliding samples
    share = np.clip(2.0 * influence / max(float(influence.max()), 1e-12), 0.0, 1.0)
    return x0 + np.minimum(1.3 * magnitude, box) * share[:, None] * u


def _solve(problem: _Problem, edf, config: ReplanConfig, weights: CostWeights, box: float,
           x_start: np.ndarray | None = None, world: tuple[np.ndarray, np.ndarray] | None = None,
           max_time_s: float | None = None, interrupt=None):
    obj = _Objective(problem, edf, config, weights)
    x0 = problem.x0.ravel()
    lb, ub = x0 - box, x0 + box
    if world is not None:     # inside the world less the margin, or no further out than now
        n = problem.x0.shape[0]
        lb = np.maximum(lb, np.minimum(np.tile(world[0], n), x0))
        ub = np.minimum(ub, np.maximum(np.tile(world[1], n), x0))
    start = x0.copy() if x_start is None else np.clip(np.asarray(x_start, dtype=float).ravel(), lb, ub)
    obj.best_x = start.copy()
    gtol = config.gtol

    def objective(x, grad):
        if interrupt is not None and interrupt():
            obj.interrupted = True
            raise nlopt.ForcedStop
        f = obj(x, grad)
        if gtol > 0 and grad.size and f <= obj.best_f:
            # KKT test: the gradient with the components that push against an active bound
            # removed.  A strong pull that drives points onto the box edge satisfies it at
            # once (paper VI-E); an interior optimum only when the gradient itself is small.
            pg = np.where(((x <= lb + 1e-9) & (grad > 0)) | ((x >= ub - 1e-9) & (grad < 0)), 0.0, grad)
            if np.max(np.abs(pg)) < gtol:
                raise nlopt.ForcedStop
        return f

    opt = nlopt.opt(config.algorithm.nlopt_id, x0.size)
    opt.set_min_objective(objective)
    opt.set_lower_bounds(lb)
    opt.set_upper_bounds(ub)
    opt.set_ftol_rel(config.ftol_rel)
    opt.set_xtol_abs(config.xtol_abs)
    opt.set_maxeval(config.maxeval)
    if max_time_s is not None:
        opt.set_maxtime(max(max_time_s, 1e-4))
    try:
        opt.optimize(start)
    except (nlopt.ForcedStop, nlopt.RoundoffLimited, RuntimeError, ValueError):
        pass  # the best point seen so far is used; the collision check decides
    obj.nlopt_evals = int(opt.get_numevals())
    costs = obj.terms(obj.best_x)
    return obj.best_x.reshape(-1, 3), costs, obj


COARSE_CHECK = 8  # samples per segment of the first check pass


def _min_clearance(traj: UniformBSpline, field, plan: "_Plan", spacing: float, threshold: float) -> float:
    """Smallest sampled distance to an obstacle along the span the free control points
    change, with samples at most ``spacing`` m apart wherever it could be below ``threshold``.

    Two passes: ``COARSE_CHECK`` samples per segment everywhere; a segment whose samples
    all exceed ``threshold + sqrt(3) h / 2`` (h: largest gap between its samples; sqrt(3)
    bounds the gradient of the interpolated field) cannot come below ``threshold`` in
    between and is done; the others are sampled again at ``spacing``."""
    k = traj.degree
    seg_b = min(plan.b, traj.n_segments - 1)
    segs = np.arange(plan.s, seg_b + 1)
    windows = traj.ctrl[segs[:, None] + np.arange(k + 1)]                 # (S, k+1, 3)
    pos = np.einsum("pj,sjd->spd", _segment_rows(COARSE_CHECK, k, 0), windows)       # (S, P, 3)
    vel = np.einsum("pj,sjd->spd", _segment_rows(COARSE_CHECK, k, 1), windows) / traj.dt
    d, _ = field(pos.reshape(-1, 3))
    seg_min = d.reshape(pos.shape[:2]).min(axis=1)
    # a bound on the gap: 5 % over the largest sampled speed (the speed varies little per segment)
    gap = 1.05 * np.sqrt(np.max(np.sum(vel * vel, axis=-1), axis=1)) * traj.dt / COARSE_CHECK
    refine = np.flatnonzero(seg_min - math.sqrt(3.0) * gap / 2.0 < threshold)
    if refine.size:
        per = 1 << max(3, int(math.ceil(math.log2(max(float(gap[refine].max()) * COARSE_CHECK / spacing, 1.0)))))
        fine = np.einsum("pj,sjd->spd", _segment_rows(per, k, 0), windows[refine])
        d_fine, _ = field(fine.reshape(-1, 3))
        seg_min[refine] = d_fine.reshape(refine.size, -1).min(axis=1)
    return float(seg_min.min())


def replan(traj: UniformBSpline, reference: UniformBSpline, edf, t_now: float, mode: str | Mode,
           guidance: np.ndarray | None, config: ReplanConfig = ReplanConfig(), interrupt=None,
           guidance_origin: np.ndarray | None = None, gates: np.ndarray | None = None) -> ReplanResult:
    """Replan the part of ``traj`` after ``t_now`` (see the module docstring).

    ``traj``: current trajectory; ``reference``: the reference (same knot grid); ``edf``:
    distance field with ``.query(points (N,3)) -> (dist (N,) m, grad (N,3))``; ``t_now`` s:
    earliest time the change may act; ``mode``: "htp" or "non_hg"; ``guidance``: (3,) m world
    point or None; ``guidance_origin``: (3,) m, the camera the click's ray was cast from
    (the guidance point lies on that ray), or None -- the guided tail follows the ray beyond
    the point when it is given (``_tail_offsets``); ``gates``: (N, 3) m, the prior map's
    gate centres, for ``config.on_gate`` (``_on_gate_guidance``) and ``config.pass_gate_s`` (a click
    aimed past the gate being passed replans after it: ``_past_the_gate``, ``passed_gate`` in the
    result).  Raises ValueError on bad input (NaN
    guidance or origin, missing field, t outside the trajectory, trajectory and reference on
    different knots).

    ``interrupt``: a callable polled before every objective evaluation; when it returns
    True the running attempt stops at its best point, is checked as usual, and no further
    attempt starts (``interrupted`` in the result when that left it without a
    collision-free span; the fallback rules still apply).  The planner node passes "a
    request is waiting" for its own obstacle replans: a click does not wait behind them."""
    t_wall = time.perf_counter()
    mode, guidance = _check_inputs(traj, reference, edf, t_now, mode, guidance)
    if guidance_origin is not None:
        guidance_origin = np.asarray(guidance_origin, dtype=float)
        if guidance_origin.shape != (3,) or not np.all(np.isfinite(guidance_origin)):
            raise ValueError(f"replan: guidance_origin must be a finite point (3,) m, got {guidance_origin!r}")
    if gates is not None:
        gates = np.asarray(gates, dtype=float)
        if gates.ndim != 2 or gates.shape[1] != 3 or not np.all(np.isfinite(gates)):
            raise ValueError(f"replan: gates must be finite gate centres (N, 3) m, got shape {gates.shape}")
    edf = _FieldQuery(edf, config.use_compiled, config.voxel_bias)
    weights = config.weights
    box = config.box
    iterations = evaluations = improving = 0
    solve_s = 0.0
    attempts = 0
    costs: dict = {}
    clearance = -math.inf
    candidate = traj
    status = ReplanStatus.INFEASIBLE
    # a click aimed past the gate being passed: the passage stays, the replan starts after it
    t_now, passed_gate = _past_the_gate(traj, edf, t_now, guidance, guidance_origin, gates, config,
                                        config.epsilon + config.check_margin + edf.bias)
    plan = _plan_horizon(traj, edf, t_now, guidance, config)
    if guidance is not None and guidance_origin is not None and gates is not None and config.on_gate > 0:
        on_gate = _on_gate_guidance(traj, plan, guidance, guidance_origin, gates, config)
        if on_gate is not None:
            guidance, guidance_origin = on_gate, None
            plan = _plan_horizon(traj, edf, t_now, guidance, config)
    segment = (plan.a, plan.b)
    given = traj
    ref_shift = None
    if guidance is not None and config.guided_tail and not config.hg_at_end and not plan.collides:
        # both modes: the same problem
        origin = guidance_origin if config.tail_follows_ray else None
        off_map = (origin is not None and gates is not None and (config.tail_ray_hold_s > 0 or config.moved_gate > 0)
                   and _aims_off_the_map(guidance, origin, gates, config.unmapped_miss))
        hold = config.tail_ray_hold_s if off_map else 0.0
        moved_t = _moved_gate_time(traj, plan, guidance, origin, gates, config) if off_map else None
        traj, ref_shift = _guided_tail(traj, plan, guidance, config, edf.bias, origin, hold, moved_t)
    problem = _build_problem(traj, reference, plan, mode, guidance, config, weights, ref_shift, given,
                             _ray_approach_origin(given, plan, guidance, guidance_origin, gates, config))
    hint = guidance if (mode is Mode.HTP and guidance is not None) else None
    best = None   # (clearance, trajectory, costs) of the clearest failed attempt
    threshold = config.epsilon + config.check_margin + edf.bias   # m, the hard check
    # A replan starts where the vehicle will be at t_s, which it cannot change: from inside the
    # margin (stopped beside a pole after a brake, passing a frame close) no span can clear it,
    # and every replan failed until the vehicle drifted out (a 2.7 s stop on short_course_changed).
    # There the check asks that the span come no closer than its start.
    start_clearance = float(edf(given(plan.t_s)[None, :])[0][0])
    inside = start_clearance < threshold
    if inside:
        threshold = start_clearance
    world = config.inner_world(edf.bias)
    deadline = t_wall + config.time_budget_ms / 1e3 if config.time_budget_ms > 0 else math.inf
    out_of_time = interrupted = False
    for attempt in range(config.max_retries + 1):
        t0 = time.perf_counter()
        if attempt > 0 and t0 >= deadline:
            out_of_time = True
            break
        attempts = attempt + 1
        base = _quadratic_start(problem, weights, box) if config.quad_start else None
        x_start = _detour_start(problem, edf, config, box, hint, base) if config.detour_start else base
        left = None if deadline == math.inf else deadline - time.perf_counter()
        x, costs, obj = _solve(problem, edf, config, weights, box, x_start, world, left, interrupt)
        solve_s += time.perf_counter() - t0
        iterations += obj.nlopt_evals
        improving += obj.iterations
        evaluations += obj.evaluations
        candidate = problem.trajectory(traj, x)
        clearance = _min_clearance(candidate, edf, plan, config.check_spacing, threshold)
        if clearance >= threshold:
            status = ReplanStatus.OK
            break
        interrupted = obj.interrupted      # (it ends the attempts: see below)
        stalled = best is not None and clearance < best[0] + config.retry_min_gain
        if best is None or clearance > best[0]:
            best = (clearance, candidate, costs)
        if interrupted or (stalled and config.retry_min_gain > 0):
            break
        if traj is not given:
            # the shifted course does not clear (an obstacle the scan ahead did not reach, a
            # gate's frame): the next attempts replan the course as it was, weights unchanged
            traj = given
            problem = _build_problem(traj, reference, plan, mode, guidance, config, weights,
                                     origin=guidance_origin)
            continue
        # only the collision weight changes between attempts: the problem's matrices stay
        weights = CostWeights(**{**weights.__dict__, "col": weights.col * config.retry_col_factor})
        box *= config.retry_box_factor
    t_s, t_hg, t_e = plan.t_s, plan.t_hg, plan.t_e
    fallback = Fallback.NONE
    prior = math.nan
    out = candidate
    if status is ReplanStatus.OK:
        message = ""
    else:
        prior = _min_clearance(given, edf, plan, config.check_spacing, threshold)
        clearance, out, costs = best
        spent = (f", time budget {config.time_budget_ms:g} ms spent" if out_of_time else
                 ", interrupted" if interrupted else "")
        limit = (f"its start's {threshold:.3f} m, inside epsilon {config.epsilon} m + margin {config.check_margin} m"
                 if inside else f"epsilon {config.epsilon} m + margin {config.check_margin} m")
        message = (f"no collision-free span after {attempts} attempts{spent} (clearance {clearance:.3f} m < "
                   f"{limit}; current trajectory {prior:.3f} m)")
        if config.fallback and clearance >= prior + config.fallback_gain:
            fallback = Fallback.BEST_EFFORT
            message += ": fallback best_effort, the clearest attempt replaces it"
        else:
            out, clearance = given, prior
            message += ": fallback none, no attempt clears it better; the current trajectory stays"
    if passed_gate is not None:
        waited = (f"the click aims past prior gate {passed_gate + 1}, which the course passes first: "
                  f"replanned from t={t_s:.2f} s")
        message = f"{waited}; {message}" if message else waited
    return ReplanResult(status=status, trajectory=out, segment=segment, iterations=iterations,
                        evaluations=evaluations, opt_ms=(time.perf_counter() - t_wall) * 1e3,
                        solve_ms=solve_s * 1e3, costs=costs, attempts=attempts, min_clearance=clearance,
                        t_start=t_s, t_guidance=t_hg, t_end=t_e, message=message, fallback=fallback,
                        prior_clearance=prior, improving_steps=improving, interrupted=interrupted,
                        guidance=guidance, t_apply=t_s if config.start_continuity < traj.degree - 1 else None,
                        passed_gate=passed_gate)
