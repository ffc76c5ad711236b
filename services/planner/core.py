"""The planner core: reference, current trajectory, latest state and distance field, and
the replan logic behind the ``htp/<ns>/planner/replan`` queryable.  No transport here.

Life cycle: ``PlannerCore(scenario, config)`` builds the reference from the scenario's
*prior* map (the known map before it changed) and starts with trajectory = reference.
The node feeds it vehicle states (:meth:`set_state`) and a distance field
(:meth:`set_edf`, any object with ``.query(points) -> (dist, grad)`` and ``.d_max``);
a replan query calls :meth:`handle_replan`; a timer calls :meth:`auto_replan`, which
replans when :meth:`check_obstacle` sees the upcoming path too close to an obstacle.

Statuses (DESIGN.md, replan reply): ``no_state`` before the first state, ``no_map``
without a field (or one holding no tile), ``busy`` while another replan runs (the core
is thread-safe: one replan at a time, the others are answered at once), ``infeasible``
when the optimizer found no collision-free span, ``ok`` with the new trajectory.  An
``infeasible`` outcome may still carry a trajectory: the optimizer's best-effort
fallback, clearer than the current one (``fallback``, said in ``message``); it becomes
the current trajectory (``applies``) -- the vehicle must never be left on a trajectory
known to collide when a clearer one exists.  Without a fallback the trajectory is
unchanged.

Start time: a replan asked for "now" (``t_request`` None or in the past) starts at the
latest state's time plus the expected latency -- ``min_latency_s`` plus
``latency_safety`` x the running mean optimization time -- so the vehicle is still on
the unchanged part of the trajectory when the new one arrives; the optimizer then
starts the change at the first knot after that, C4-continuous.

Re-timing (:meth:`retime`): the reference is indexed by mission time.  A planner that
(re)starts while the vehicle is not where the current trajectory says (it held position
after its last trajectory ran out, say) re-times: the reference is shifted in time so the
course point nearest the vehicle lies a little ahead, and the new trajectory holds the
vehicle's position, then speeds up smoothly along the course onto the shifted reference
(within the speed / acceleration limits).

Braking (:meth:`auto_replan`, ``PlannerConfig.brake*``): the sensing range is short (2.5
m, 0.4-0.6 s at 4-6 m/s), and an obstacle replan can find no collision-free span within
its local horizon.  The vehicle must then not fly on at full speed into a contact it
knows of.  When an obstacle replan comes back ``infeasible`` and the trajectory it leaves
(the unchanged one, or the best-effort fallback) comes closer than ``brake_clearance`` to
an obstacle within the stopping distance plus ``brake_margin_s`` of travel, the planner
switches to a braking trajectory: the same path, slowed to a stop (:func:`stop_warp`,
:func:`brake_trajectory`; C3 at the switch, within the acceleration limit) that ends
``brake_backoff_m`` before the first point the hard check objects to.  When that point
is too near, the stop uses ``brake_emergency_factor`` x the limit (``BrakeInfo.late``);
when even that stop would end past the first touch (``brake_contact``) it does not brake
(``brake_hopeless``: measured, it only parks the vehicle in the contact).  The outcome's
status stays ``infeasible`` (DESIGN.md); it carries the trajectory (``applies``),
``trigger`` "brake" and a ``brake`` record.  While braking, requests are answered
``busy`` and obstacle replans go on until the planned stop (from the lower speed a swerve
may fit; they rejoin the stop and never brake again).  Once the vehicle is slower than
``resume_speed`` (or ``resume_timeout_s`` after the planned stop) it resumes: it holds,
then ramps up (as :meth:`retime`) onto the path it braked on, from the stop point, with
the reference shifted by the time lost, and runs the obstacle replan at once from
standstill, where a detour has room (``trigger`` "resume").  A stop beside a gate's frame,
short of its plane (the frame's centre and plane read from the map: :meth:`_gate_beside`),
ramps instead back onto the course ``resume_gate_back_m`` before that gate -- the course
moved with the gate where the map shows it moved: on along the braked path it would cross
the plane beside the opening.  If the replan from standstill finds no
collision-free way, it keeps holding and tries again at the next check, for up to
``resume_patience_s``.  Until the ramp is back up to speed requests are answered
``busy`` and guidance is not used: the operator cuts its ray at speed x t_pred (at least
2.5 m), which from standstill held the vehicle to 0.3-3 m/s for seconds (measured).
At most ``max_brakes_per_site`` brakes stop within ``brake_site_radius`` of each other;
each resume there ramps up 1.5x slower.
"""
from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass, field, replace

import numpy as np

from common.bspline import UniformBSpline, collocation_matrix, smoothstep
from common.messages import WORLD_MARGIN_M
from common.reference import build_reference
from common.scenario import Scenario
from services.planner.config import PlannerConfig
from services.planner.gates import facing, mapped_gate, mapped_gate_normal, shifted_course, time_before
from services.planner.optimizer import Mode, ReplanResult, ReplanStatus, field_bias, replan

log = logging.getLogger("htp.planner")

# A brake switching after this fraction of its knot segment keeps the segment's first
# control point (see brake_trajectory).  Measured on random stops: from 0.4 on a few fits
# still left the world box; at 0.2 the fit overshot the deceleration enough to make a
# test's nominal stop late; 0.3 does neither.
BRAKE_FREE_PHASE = 0.3

# m: from inside the hard check's margin, the obstacle check fires only when the trajectory
# ahead comes this much closer than the vehicle is (a replan cannot clear a start it is given;
# the slack keeps a course that runs level with an obstacle from replanning at every check)
INSIDE_MARGIN_SLACK = 0.01

EMPTY_COSTS = {"hg": 0.0, "col": 0.0, "ref": 0.0, "smooth": 0.0, "fea": 0.0, "total": 0.0}


@dataclass(frozen=True, eq=False)
class GateResume:
    """Where a resume beside a gate's frame goes (:meth:`PlannerCore._gate_beside`): prior
    gate ``gate`` (index), onto ``course`` (a UniformBSpline on the reference's knot grid;
    None: the reference) from its time ``tau`` s; ``shift`` (3,) m, how far the map shows
    the gate moved (zeros: where the prior map has it)."""

    gate: int
    tau: float
    course: UniformBSpline | None
    shift: np.ndarray


@dataclass(frozen=True)
class PlannerState:
    """The latest vehicle state the planner knows: time s, position m, velocity m/s (world)."""

    t: float
    p: np.ndarray
    v: np.ndarray


@dataclass(frozen=True, eq=False)
class BrakeInfo:
    """A braking trajectory the planner switched to (module docstring, "Braking"): the
    stop's deceleration ``decel`` m/s^2 and the trajectory's peak acceleration
    ``peak_accel`` m/s^2; it leaves the old trajectory at ``t_switch`` s and stands still
    from ``t_stop`` s at ``p_stop`` (3,) m (world), which the old one passed at
    ``sigma_stop`` s; ``v0`` m/s at the switch; path lengths from the switch to the stop
    (``stop_m``) and to the first touch (``contact_m``, distance < brake_contact; inf:
    none seen), m;
    ``clearance`` m at the stop point (field distance less the voxel bias); ``late``: the
    stop is past the point the hard check objects to (it could not stop before);
    ``site_brakes``: brakes at this site, this one included."""

    t_switch: float
    t_stop: float
    p_stop: np.ndarray
    sigma_stop: float
    v0: float
    decel: float
    peak_accel: float
    stop_m: float
    contact_m: float
    clearance: float
    late: bool
    site_brakes: int


@dataclass(frozen=True, eq=False)
class ReplanOutcome:
    """What a replan produced, shaped like the replan reply (DESIGN.md).  ``trajectory`` is
    the new whole trajectory when ``status`` is OK, else None; ``version`` counts accepted
    trajectories; ``t_start`` s is when the change begins; ``message`` explains a non-ok
    status; ``result`` is the optimizer's full result (None when it did not run).  An
    ``infeasible`` outcome with a best-effort fallback carries that trajectory
    (``fallback`` "best_effort"; ``applies`` is then True).  A braking outcome is
    ``infeasible`` with trigger "brake", the braking trajectory and ``brake`` (BrakeInfo);
    a resume has trigger "resume" and always carries a trajectory."""

    status: ReplanStatus
    trajectory: UniformBSpline | None = None
    segment: tuple[int, int] | None = None
    iterations: int = 0
    evaluations: int = 0
    opt_ms: float = 0.0
    costs: dict = field(default_factory=lambda: dict(EMPTY_COSTS))
    t_start: float | None = None
    version: int = 0
    mode: Mode | None = None
    trigger: str = "request"
    message: str = ""
    result: ReplanResult | None = None
    fallback: str = "none"
    brake: BrakeInfo | None = None
    t_apply: float | None = None    # s: the vehicle switches to ``trajectory`` exactly then, not
    #                                 before (ReplanResult.t_apply); None: as soon as it arrives

    @property
    def ok(self) -> bool:
        return self.status is ReplanStatus.OK

    @property
    def applies(self) -> bool:
        """Whether ``trajectory`` is the new current trajectory (ok, or a fallback)."""
        return self.trajectory is not None


REFUSED_WHILE_BRAKING = ("braking before an obstacle, or resuming after it: requests are taken again once the "
                         "vehicle is back up to speed")


def unflyable(traj: UniformBSpline, scenario: Scenario) -> str | None:
    """Why ``traj`` must not become the current trajectory, or None: a control point
    farther than ``WORLD_MARGIN_M`` m outside the world box (the sim drops such a message;
    a planner that kept it as current would plan on from a trajectory nobody flies).  A
    UniformBSpline is finite by construction."""
    ctrl = np.asarray(traj.ctrl, dtype=float)
    out = ~scenario.contains(ctrl, margin=WORLD_MARGIN_M)
    if np.any(out):
        first = np.round(ctrl[np.flatnonzero(out)[0]], 3).tolist()
        return (f"{int(np.sum(out))} control point(s) more than {WORLD_MARGIN_M:g} m outside the world box, "
                f"e.g. {first}")
    return None


def _has_map(edf) -> bool:
    if edf is None:
        return False
    n_tiles = getattr(edf, "n_tiles", None)
    return n_tiles is None or n_tiles > 0


def frozen_clock() -> float:
    """A wall clock that never moves (s): for ``PlannerCore(brake_clock=...)`` where the
    brake's switch must not depend on the machine's load (tests, reproducible lockstep)."""
    return 0.0


class PlannerCore:
    """See the module docstring.  ``total_time_s`` overrides the scenario's mission time.
    ``brake_clock`` (s, monotonic) times the brake decision that its switch must wait for
    (``_plan_brake``): the wall clock in flight, ``frozen_clock`` to charge it nothing."""

    def __init__(self, scenario: Scenario, config: PlannerConfig = PlannerConfig(),
                 total_time_s: float | None = None, brake_clock=time.perf_counter):
        self.scenario = scenario
        self._brake_clock = brake_clock
        self.config = config.for_scenario(scenario)
        # the prior map's gates (the reference runs through them; where they are now, the planner
        # learns from its sensing only)
        self._prior_gates = tuple(scenario.prior().gates)
        self._gate_centres = np.array([g.center for g in self._prior_gates], dtype=float).reshape(-1, 3)
        budget = self.config.request_budget_ms
        # the replan settings of a request (a person waits for it): the request budget, unless a
        # budget for every replan is set already
        self._request_replan = (replace(self.config.replan, time_budget_ms=budget)
                                if budget > 0 and not self.config.replan.time_budget_ms else self.config.replan)
        coarse = build_reference(scenario, total_time_s, self.config.reference)
        self.reference_coarse = coarse
        self.reference = coarse.refine(self.config.knot_refinement)
        # m/s, the course's top speed (a resume's ramp is at least 2 x this / max_accel long): of
        # the reference as built -- once a resume has made the reference its ramp, the reference's
        # past holds control points nobody flies, whose speed stretched the next ramp to 10 s
        self._top_speed = float(np.max(np.linalg.norm(
            self.reference(np.linspace(self.reference.t0, self.reference.t_end, 2001), 1), axis=1)))
        self._trajectory = self.reference
        self._version = 0
        self._state: PlannerState | None = None
        self._edf = None
        self._lock = threading.Lock()           # one replan at a time
        self._data_lock = threading.Lock()      # trajectory / state / field swaps
        self._mean_opt_s = 0.0
        self._n_opt = 0
        # (time given, point, the click ray's origin or None) of the last guidance
        self._guidance: tuple[float, np.ndarray, np.ndarray | None] | None = None
        self._last_auto_t = -math.inf
        # (trajectory, t_apply) of a replan that must take effect exactly at its start knot: while
        # that trajectory is current, no replan may start earlier (the vehicle flies the one before)
        self._switch: tuple[UniformBSpline, float] | None = None
        self.history: list[ReplanOutcome] = []
        self._brake: BrakeInfo | None = None           # set while braking (until the resume)
        self._resume_until = -math.inf                  # s: the resume ramp is up to speed then
        self._braked_from: UniformBSpline | None = None  # the trajectory the brake slowed down
        self._brake_sites: list[list] = []              # [stop point (3,), brakes there]
        self.brakes = 0                                 # braking trajectories switched to
        self.resumes = 0

    @property
    def braking(self) -> BrakeInfo | None:
        """The brake in force (the vehicle stops, then resumes), or None."""
        return self._brake

    # ------------------------------------------------------------------ inputs
    @property
    def trajectory(self) -> UniformBSpline:
        """The current trajectory (whole mission, same knots as ``reference``)."""
        return self._trajectory

    @property
    def version(self) -> int:
        """Number of accepted replans (the trajectory's version)."""
        return self._version

    @property
    def state(self) -> PlannerState | None:
        return self._state

    @property
    def edf(self):
        return self._edf

    def set_state(self, t: float, p, v) -> None:
        """Latest vehicle state: time s, position (3,) m, velocity (3,) m/s."""
        p = np.asarray(p, dtype=float)
        v = np.asarray(v, dtype=float)
        if not (math.isfinite(t) and p.shape == (3,) and v.shape == (3,) and np.all(np.isfinite(p))
                and np.all(np.isfinite(v))):
            raise ValueError(f"set_state: need finite t, p (3,), v (3,), got {t!r}, {p!r}, {v!r}")
        with self._data_lock:
            self._state = PlannerState(float(t), p, v)

    def set_edf(self, edf) -> None:
        """The distance field replans and obstacle checks use (any DistanceField, or None)."""
        if edf is not None and not hasattr(edf, "query"):
            raise ValueError("set_edf: the field needs a .query(points) -> (dist, grad) method")
        with self._data_lock:
            self._edf = edf

    def set_trajectory(self, trajectory: UniformBSpline) -> None:
        """Replace the current trajectory (same knot grid as the reference), e.g. a replay."""
        if not self.shares_reference_grid(trajectory):
            raise ValueError("set_trajectory: the trajectory must share the reference's knots and size "
                             "(a re-timed one: adopt_retimed)")
        with self._data_lock:
            self._trajectory = trajectory
            self._version += 1

    def shares_reference_grid(self, trajectory: UniformBSpline) -> bool:
        """Whether ``trajectory`` lies on the reference's knot grid (what :meth:`set_trajectory` takes)."""
        ref = self.reference
        return (isinstance(trajectory, UniformBSpline) and trajectory.degree == ref.degree
                and math.isclose(trajectory.dt, ref.dt) and trajectory.n_ctrl == ref.n_ctrl
                and math.isclose(trajectory.t0, ref.t0))

    def adopt_retimed(self, trajectory: UniformBSpline) -> None:
        """Take a trajectory on another knot grid as both the reference and the current
        trajectory, as :meth:`retime` and the resume after a brake leave them (a replay
        rebuilding a planner from a recording cannot see the shifted reference; the flown
        trajectory is its best stand-in).  Raises ValueError for another degree or spacing."""
        if not (isinstance(trajectory, UniformBSpline) and trajectory.degree == self.reference.degree
                and math.isclose(trajectory.dt, self.reference.dt)):
            raise ValueError("adopt_retimed: need a B-spline of the reference's degree and knot spacing")
        with self._data_lock:
            self.reference = trajectory
            self._trajectory = trajectory
            self._version += 1

    def refuses_requests(self) -> bool:
        """Whether a request would be answered ``busy`` now: while braking or resuming
        (REFUSED_WHILE_BRAKING).  Reads two references only, so the planner node may ask from
        its zenoh thread and answer at once instead of queueing the request behind the
        obstacle replans that go on meanwhile."""
        state = self._state
        return self._brake is not None or (state is not None and state.t < self._resume_until)

    # ------------------------------------------------------------------ timing
    def expected_latency_s(self) -> float:
        """How far after 'now' a replan should start: min_latency + safety x mean opt time."""
        return self.config.min_latency_s + self.config.latency_safety * self._mean_opt_s

    def start_time(self, t_request: float | None) -> float:
        """The time a replan asked for at ``t_request`` (None = now) starts from, s: not before
        the current trajectory's switch time (``ReplanOutcome.t_apply``) either, since up to it
        the vehicle flies a curve the current trajectory no longer holds."""
        t_now = self._state.t if self._state is not None else self.reference.t0
        switch = self._switch
        t_switch = switch[1] if switch is not None and switch[0] is self._trajectory else -math.inf
        earliest = max(t_now + self.expected_latency_s(), t_switch)
        return earliest if t_request is None else max(float(t_request), earliest)

    # ------------------------------------------------------------------ re-timing
    def is_off_trajectory(self, t: float, p, v, tol_m: float = 0.5, tol_v: float = 1.0) -> bool:
        """Whether a vehicle at time ``t`` s, position ``p`` (3,) m, velocity ``v`` (3,) m/s
        is not where the current trajectory says: outside its domain, more than ``tol_m`` m
        away, or its velocity more than ``tol_v`` m/s off (e.g. holding)."""
        traj = self._trajectory
        if not (traj.t0 <= t <= traj.t_end):
            return True
        return bool(np.linalg.norm(traj(t) - np.asarray(p, float)) > tol_m
                    or np.linalg.norm(traj(t, 1) - np.asarray(v, float)) > tol_v)

    def retime(self, t: float, p, v=None, hold_s: float = 0.3, tol_m: float = 0.5) -> bool:
        """Re-time the reference and the trajectory to a vehicle at ``t`` s, ``p`` (3,) m
        (world), velocity ``v`` (3,) m/s (default zero), if it is off the current
        trajectory (:meth:`is_off_trajectory`).  Returns whether it re-timed.

        The course point nearest ``p`` (over the whole reference, searched from its start)
        at reference time tau; the new trajectory H(x) holds ``p`` until ``t + hold_s``,
        then over a ramp of T s follows the course with a path speed rising smoothly from 0
        (quintic smoothstep S) while the offset p - R(tau) fades out:
        ``H(x) = R(tau + T * I(u)) + (p - R(tau)) * (1 - S(u))``, u = (x - t_a) / T, I the
        integral of S.  A moving vehicle's velocity ``v`` fades out over the ramp too
        (``+ v T_v phi((x - t) / T_v)``, phi(w) = w (1 - S(w)): H'(t) = v, over its own
        T_v = max(1 s, 8 |v| / max_accel)).  After the ramp H is the reference shifted by ``s = t_a + T/2 - tau``:
        its control points are the reference's, unchanged, on the shifted knot grid (extended
        at the front to cover ``t``); the ones before are a least-squares fit of H.  T grows
        until H keeps within 0.9 x the speed and acceleration limits.  The new H is both the
        reference and the current trajectory (the version counts it)."""
        p = np.asarray(p, dtype=float)
        v = np.zeros(3) if v is None else np.asarray(v, dtype=float)
        if not (math.isfinite(t) and p.shape == (3,) and v.shape == (3,) and np.all(np.isfinite(p))
                and np.all(np.isfinite(v))):
            raise ValueError(f"retime: need finite t, p (3,), v (3,), got {t!r}, {p!r}, {v!r}")
        if not self.is_off_trajectory(t, p, v, tol_m):
            return False
        with self._lock:
            traj, _, _ = self._ramp_from(float(t), p, v, hold_s)
            if bad := unflyable(traj, self.scenario):
                log.warning("re-timing at t=%.2f s discarded: %s", float(t), bad)
                return False
            with self._data_lock:
                self.reference = traj
                self._trajectory = traj
                self._version += 1
            self._last_auto_t = -math.inf
        return True

    def _ramp_from(self, t: float, p: np.ndarray, v: np.ndarray, hold_s: float,
                   base: UniformBSpline | None = None, tau: float | None = None,
                   ramp_scale: float = 1.0) -> tuple[UniformBSpline, UniformBSpline, float]:
        """The hold-then-ramp trajectory of :meth:`retime` for a vehicle at ``t`` s, ``p``
        (3,) m, ``v`` (3,) m/s: (trajectory, the reference shifted to it, time s its ramp
        ends).  It ramps onto ``base`` (default: the reference; same knot grid) from its
        time ``tau`` s (default: where the reference passes nearest ``p``); the ramp is at
        least ``ramp_scale`` x the default length and grows until the trajectory keeps
        within 0.9 x the limits (or what ``base`` itself demands there, if more)."""
        ref, cfg = self.reference, self.config.replan
        base = ref if base is None else base
        if tau is None:
            ts = np.linspace(ref.t0, ref.t_end, max(2001, int(ref.duration / 0.005)))
            tau = float(ts[int(np.argmin(np.linalg.norm(ref(ts) - p, axis=1)))])
        tau = min(max(float(tau), base.t0), base.t_end)
        offset = p - base(tau)
        t_a = t + hold_s
        ramp = max(1.0, 2.0 * self._top_speed / cfg.max_accel) * ramp_scale
        ahead = np.linspace(tau, min(base.t_end, tau + 4.0), 200)
        v_lim = max(0.9 * cfg.max_speed, 1.02 * float(np.max(np.linalg.norm(base(ahead, 1), axis=1))))
        a_lim = max(0.9 * cfg.max_accel, 1.02 * float(np.max(np.linalg.norm(base(ahead, 2), axis=1))))
        # the vehicle's own velocity fades out over a time of its own: it carries the vehicle
        # ~0.27 x fade x |v| on and needs ~4 |v| / fade of acceleration (here half the limit).
        # Tied to the ramp, which grows below until the limits hold, a vehicle still moving
        # at 6 m/s when a resume timed out was carried 18 m below the floor (a 26 s ramp)
        v_fade = max(1.0, 8.0 * float(np.linalg.norm(v)) / cfg.max_accel)
        traj = None
        for _ in range(8):
            traj = _ramp_onto(base, tau, offset, t_a, ramp, t_cover=t - 1.0, t_now=t, v=v, v_fade_s=v_fade)
            x = np.linspace(max(traj.t0, t), min(traj.t_end, t_a + ramp + ref.dt), 400)   # flown from t on
            if (np.max(np.linalg.norm(traj(x, 1), axis=1)) <= v_lim
                    and np.max(np.linalg.norm(traj(x, 2), axis=1)) <= a_lim):
                break
            ramp *= 1.5
        if base is ref:
            shifted = traj
        else:   # the reference on the same shifted grid (_ramp_onto prepends copies of the first point)
            j = traj.n_ctrl - ref.n_ctrl
            shifted = UniformBSpline(traj.t0, ref.dt, np.vstack([np.repeat(ref.ctrl[:1], j, axis=0), ref.ctrl]),
                                     ref.degree)
        return traj, shifted, t_a + ramp

    # ------------------------------------------------------------------ replanning
    def handle_replan(self, mode: str | Mode, guidance=None, t_request: float | None = None,
                      trigger: str = "request", interrupt=None, guidance_origin=None) -> ReplanOutcome:
        """Replan for a request: ``mode`` "htp" | "non_hg", ``guidance`` (3,) m or None,
        ``t_request`` s or None (as soon as possible), ``guidance_origin`` (3,) m or None: the
        camera the click's ray was cast from (optimizer.replan).  Raises ValueError for a bad
        mode, a non-finite guidance point or origin or a time outside the trajectory; every other outcome is
        a status (see the module docstring).  ``interrupt``: see :func:`replan`; an
        interrupted obstacle replan does not brake (the request that interrupted it replans
        next, and the obstacle check after it may)."""
        mode = Mode(mode)
        if guidance is not None:
            guidance = np.asarray(guidance, dtype=float)
            if guidance.shape != (3,) or not np.all(np.isfinite(guidance)):
                raise ValueError(f"handle_replan: guidance must be a finite point (3,) m, got {guidance!r}")
        if guidance_origin is not None:
            guidance_origin = np.asarray(guidance_origin, dtype=float)
            if guidance is None or guidance_origin.shape != (3,) or not np.all(np.isfinite(guidance_origin)):
                raise ValueError(f"handle_replan: guidance_origin must be a finite point (3,) m given with a "
                                 f"guidance point, got {guidance_origin!r}")
        if t_request is not None and not (math.isfinite(t_request)
                                          and self.reference.t0 <= t_request <= self.reference.t_end):
            raise ValueError(f"handle_replan: time {t_request!r} s outside the trajectory's domain "
                             f"[{self.reference.t0:.6g}, {self.reference.t_end:.6g}] s")
        if self._state is None:
            return ReplanOutcome(ReplanStatus.NO_STATE, mode=mode, trigger=trigger, message="no vehicle state yet")
        if not _has_map(self._edf):
            return ReplanOutcome(ReplanStatus.NO_MAP, mode=mode, trigger=trigger, message="no distance field yet")
        if trigger != "obstacle" and self.refuses_requests():
            return ReplanOutcome(ReplanStatus.BUSY, mode=mode, trigger=trigger, version=self._version,
                                 message=REFUSED_WHILE_BRAKING)
        if not self._lock.acquire(blocking=False):
            return ReplanOutcome(ReplanStatus.BUSY, mode=mode, trigger=trigger, message="a replan is running")
        try:
            if guidance is not None:
                self._guidance = (self._state.t, guidance, guidance_origin)
            return self._replan_locked(mode, guidance, t_request, trigger, interrupt, guidance_origin)
        finally:
            self._lock.release()

    def _replan_locked(self, mode: Mode, guidance, t_request, trigger: str, interrupt=None,
                       guidance_origin=None) -> ReplanOutcome:
        w_entry = time.perf_counter()
        c_entry = self._brake_clock()
        t_entry = self._state.t if self._state is not None else self.reference.t0
        with self._data_lock:
            traj, edf = self._trajectory, self._edf
        t_start = self.start_time(t_request)
        last_start = traj.t_end - (self.config.replan.min_free + 1) * traj.dt
        if t_start > last_start:
            out = ReplanOutcome(ReplanStatus.INFEASIBLE, t_start=t_start, mode=mode, trigger=trigger,
                                version=self._version, message="too close to the end of the trajectory to replan")
            self.history.append(out)
            return out
        config = self._request_replan if trigger == "request" else self.config.replan
        result = replan(traj, self.reference, edf, t_start, mode, guidance, config, interrupt, guidance_origin,
                        self._gate_centres)
        if result.interrupted:
            self._last_auto_t = -math.inf     # not an attempt: the next check may replan at once
        else:
            self._n_opt += 1
            # running mean of the optimization time, s (sets the start-time margin)
            self._mean_opt_s += (result.opt_ms / 1e3 - self._mean_opt_s) / min(self._n_opt, 20)
        applies, status, discarded = result.applies, result.status, ""
        bad = unflyable(result.trajectory, self.scenario) if applies else None
        if bad:
            log.warning("%s replan at t=%.2f s: result discarded, %s", trigger, t_start, bad)
            applies, status, discarded = False, ReplanStatus.INFEASIBLE, f"; result discarded: {bad}"
        fallback = result.fallback.value if applies else "none"
        if (trigger == "obstacle" and self.config.brake and self._brake is None
                and status is ReplanStatus.INFEASIBLE and not result.interrupted):
            left = result.trajectory if applies else traj      # what the vehicle would fly on
            brake = self._plan_brake(left, edf, t_entry, c_entry)
            if isinstance(brake, tuple) and (bad := unflyable(brake[0], self.scenario)):
                log.warning("brake at t=%.2f s discarded: %s", t_start, bad)
                brake = f"the braking trajectory is unflyable ({bad})"
            if isinstance(brake, tuple):
                spline, info, segment = brake
                with self._data_lock:
                    self._trajectory = spline
                    self._version += 1
                    self._brake = info
                    self._braked_from = left
                self.brakes += 1
                message = (f"{result.message}{discarded}; brake: {'late, ' if info.late else ''}stop {info.stop_m:.2f} m "
                           f"ahead at {info.decel:.1f} m/s^2 (peak {info.peak_accel:.1f}) from {info.v0:.2f} m/s, "
                           f"contact {info.contact_m:.2f} m ahead, clearance at the stop {info.clearance:.3f} m")
                out = ReplanOutcome(result.status, spline, segment, result.iterations, result.evaluations,
                                    (time.perf_counter() - w_entry) * 1e3, dict(result.costs), info.t_switch,
                                    self._version, mode, "brake", message, result,
                                    fallback=fallback, brake=info)
                self.history.append(out)
                return out
            result_message = f"{result.message}{discarded}; no brake: {brake}"
        else:
            result_message = result.message + discarded
        if applies:
            with self._data_lock:
                self._trajectory = result.trajectory
                self._version += 1
                self._switch = None if result.t_apply is None else (result.trajectory, result.t_apply)
        out = ReplanOutcome(status, result.trajectory if applies else None, result.segment,
                            result.iterations, result.evaluations, result.opt_ms, dict(result.costs),
                            result.t_start, self._version, mode, trigger, result_message, result,
                            fallback=fallback, t_apply=result.t_apply if applies else None)
        self.history.append(out)
        return out

    # ------------------------------------------------------------------ braking
    def _plan_brake(self, traj: UniformBSpline, edf, t_entry: float, c_entry: float):
        """The braking trajectory for ``traj`` (module docstring, "Braking"), as
        (spline, BrakeInfo, (first, last) changed control point), or a string saying why
        there is none.  ``t_entry`` s / ``c_entry`` (``brake_clock`` s): the state's time and
        the clock when the replan began (the switch waits for this computation)."""
        cfg, lim = self.config, self.config.replan
        t_now = self._state.t if self._state is not None else t_entry
        # the vehicle flies the old trajectory until the new one arrives: after the replan's
        # wall time so far (a lockstep runner charges it), the minimum latency and ~10 ms for this
        t_switch = max(t_now + cfg.min_latency_s,
                       t_entry + (self._brake_clock() - c_entry) + cfg.min_latency_s + 0.01)
        if not traj.t0 <= t_switch < traj.t_end - traj.dt:
            return "too close to the end of the trajectory"
        v0 = float(np.linalg.norm(traj(t_switch, 1)))
        if v0 < cfg.resume_speed:
            return f"slow already ({v0:.2f} m/s)"
        a_nom = cfg.brake_decel_fraction * lim.max_accel
        bias = field_bias(edf) if lim.voxel_bias else 0.0
        # the path ahead: far enough for the stop at the nominal deceleration plus the margin
        x_rel, sigma_rel = stop_warp(v0, a_nom, cfg.brake_onset_s)
        reach = v0 * v0 / (2.0 * a_nom) + v0 * (cfg.brake_onset_s + cfg.brake_margin_s) + cfg.brake_backoff_m + 0.5
        t_hi = min(traj.t_end, t_switch + max(3.0 * float(sigma_rel[-1]), 1.0))
        t = np.linspace(t_switch, t_hi, max(50, int(math.ceil(reach / (0.5 * lim.check_spacing)))))
        length = traj.path_length(t)
        inside = length <= reach
        dist, _ = edf.query(traj(t[inside]))
        dist = np.asarray(dist, dtype=float) - bias
        hits = np.flatnonzero(dist < cfg.brake_clearance)
        if hits.size == 0:
            return f"nothing closer than {cfg.brake_clearance} m within {reach:.2f} m ahead"
        touch = np.flatnonzero(dist < cfg.brake_contact)
        contact_m = float(length[int(touch[0])]) if touch.size else math.inf      # m to the first touch
        if contact_m < v0 * cfg.brake_onset_s:
            return f"in contact already ({contact_m:.2f} m ahead): too late to brake"
        objected = np.flatnonzero(dist < lim.epsilon + lim.check_margin)
        i_goal = int(objected[0]) if objected.size and objected[0] <= hits[0] else int(hits[0])
        goal_m = float(length[i_goal]) - cfg.brake_backoff_m
        stop_nom = float(np.interp(t_switch + sigma_rel[-1], t, length))
        if goal_m > stop_nom + v0 * cfg.brake_margin_s:
            return (f"{length[int(hits[0])]:.2f} m to the first point closer than {cfg.brake_clearance} m, beyond the "
                    f"stopping distance {stop_nom:.2f} m + margin: the next replan may still clear it")
        # the limit on the braking trajectory's acceleration; what the old trajectory already
        # demands at the switch (a swerve of a fallback, say) stays allowed: the brake cannot undo it
        x_old = np.linspace(t_switch, min(traj.t_end, t_switch + cfg.brake_onset_s + traj.dt), 40)
        allowed = max(lim.max_accel, float(np.max(np.linalg.norm(traj(x_old, 2), axis=1))))
        late = stop_nom > goal_m
        if not late:
            spline, t_stop, sigma_stop, peak, decel = _fit_brake(traj, t_switch, a_nom, allowed, cfg.brake_onset_s)
            late = float(np.interp(sigma_stop, t, length)) > goal_m     # the fit's scaling made it late
        if late:
            spline, t_stop, sigma_stop, peak, decel = _fit_brake(
                traj, t_switch, cfg.brake_emergency_factor * lim.max_accel, cfg.brake_emergency_factor * allowed,
                cfg.brake_emergency_onset_s)
            stop_m = float(np.interp(sigma_stop, t, length))
            if stop_m > contact_m and not cfg.brake_hopeless:
                return (f"hopeless: even the emergency stop ({stop_m:.2f} m) ends past the contact ({contact_m:.2f} m "
                        f"ahead); braking would only park the vehicle in it")
        p_nominal = traj(min(t_switch + sigma_rel[-1], traj.t_end))
        site = next((s for s in self._brake_sites if np.linalg.norm(s[0] - p_nominal) <= cfg.brake_site_radius), None)
        if site is not None and site[1] >= cfg.max_brakes_per_site:
            return f"{site[1]} brakes at this site already (max_brakes_per_site)"
        p_stop = np.asarray(spline(t_stop), dtype=float)
        d_stop, _ = edf.query(p_stop[None, :])
        if site is None:
            site = [p_stop, 0]
            self._brake_sites.append(site)
        site[1] += 1
        info = BrakeInfo(t_switch=t_switch, t_stop=t_stop, p_stop=p_stop, sigma_stop=sigma_stop, v0=v0, decel=decel,
                         peak_accel=peak, stop_m=float(np.interp(sigma_stop, t, length)), contact_m=contact_m,
                         clearance=float(d_stop[0]) - bias, late=late, site_brakes=int(site[1]))
        k = int(traj.segment_of(t_switch))
        return spline, info, (k, min(traj.n_ctrl - 1, int(math.ceil((t_stop - traj.t0) / traj.dt)) + 1))

    def _resume_if_stopped(self, t_now: float) -> ReplanOutcome | None:
        """Braking: once the vehicle is slower than ``resume_speed`` (or ``resume_timeout_s``
        after the planned stop), re-time onto the course from where it stands and run the
        obstacle replan from there.  None while it still brakes (or another replan runs)."""
        cfg, brake, state = self.config, self._brake, self._state
        if brake is None or state is None:
            return None
        if float(np.linalg.norm(state.v)) > cfg.resume_speed and t_now < brake.t_stop + cfg.resume_timeout_s:
            return None
        if not self._lock.acquire(blocking=False):
            return None
        try:
            w0 = time.perf_counter()
            scale = 1.5 ** max(0, brake.site_brakes - 1)
            beside = self._gate_beside(state.p)
            if beside is None:
                # onto the path it braked on (with the detour the last replans found), from the stop
                ramp, shifted, t_up = self._ramp_from(float(state.t), state.p, state.v, cfg.resume_hold_s,
                                                      self._braked_from, brake.sigma_stop, scale)
                how = ""
            else:
                # stopped beside a gate's frame, short of its plane: back onto the course before it
                ramp, shifted, t_up = self._ramp_from(float(state.t), state.p, state.v, cfg.resume_hold_s,
                                                      beside.course, beside.tau, scale)
                moved = float(np.linalg.norm(beside.shift))
                how = (f", back onto the course {cfg.resume_gate_back_m:g} m before prior gate {beside.gate + 1}"
                       + (f", moved {moved:.2f} m as mapped" if moved else "")
                       + " (stopped beside its mapped frame)")
            if bad := unflyable(ramp, self.scenario):
                log.warning("resume at t=%.2f s: ramp discarded (%s); holding", float(state.t), bad)
                return None
            with self._data_lock:
                saved = (self.reference, self._trajectory, self._version, len(self.history))
                self.reference = shifted
                self._trajectory = ramp
                self._version += 1
            retime_ms = (time.perf_counter() - w0) * 1e3
            if not (_has_map(self._edf) and self.check_obstacle(t_now)):
                out = ReplanOutcome(ReplanStatus.OK, ramp, None, 0, 0, retime_ms, dict(EMPTY_COSTS), float(state.t),
                                    self._version, self.config.mode, "resume",
                                    f"resumed after the brake (ramp scale {scale:.2f}{how}); the way ahead is clear")
                return self._resumed(out, t_now, t_up)
            # no guidance from standstill: its depth (speed x t_pred) means nothing there
            inner = self._replan_locked(self.config.mode, None, None, "resume")
            traj = inner.trajectory if inner.applies else ramp
            if not inner.ok and t_now < brake.t_stop + cfg.resume_patience_s:
                # no collision-free way on from standstill yet: keep holding (the map fills in,
                # guidance may come) and try again at the next check
                with self._data_lock:
                    self.reference, self._trajectory, self._version = saved[:3]
                del self.history[saved[3]:]
                return None
            if not np.all(self.scenario.contains(traj(np.linspace(t_now, min(traj.t_end, t_now + 4.0), 80)),
                                                 margin=-self.config.replan.epsilon)):
                traj = ramp      # a best effort that leaves the world box is worse than the course
                with self._data_lock:
                    self._trajectory = ramp
            out = ReplanOutcome(inner.status, traj, inner.segment, inner.iterations, inner.evaluations,
                                (time.perf_counter() - w0) * 1e3, inner.costs, inner.t_start, self._version,
                                inner.mode, "resume", f"resumed after the brake (ramp scale {scale:.2f}{how}); "
                                f"obstacle replan from standstill: {inner.status.value} {inner.message}".rstrip(),
                                inner.result, fallback=inner.fallback)
            del self.history[saved[3]:]
            return self._resumed(out, t_now, t_up)
        finally:
            self._lock.release()

    def _gate_beside(self, p: np.ndarray) -> GateResume | None:
        """Where a vehicle stopped at ``p`` (3,) m resumes to when it stands beside a gate's
        frame: within ``resume_gate_reach`` of the gate's centre, short of the frame's plane
        and more than ``resume_gate_lateral`` beside its axis; None otherwise (or when off, or
        the field shows no frame there).

        The frame is read from the field around the stop (:func:`mapped_gate`: its centre
        and plane, the prior map's frame fitted to it) and taken for the prior gate nearest
        it, within ``resume_gate_moved_max``.  Moved by more than ``resume_gate_moved_min``,
        the course resumed onto is the reference moved with it (:func:`shifted_course`).
        Where the field does not place a whole frame yet, the prior gate within reach with
        the plane the field shows there (:func:`mapped_gate_normal`) is used.

        Why: a brake before a turned gate stops the vehicle beside its frame, flying nearly
        along its plane (the prior map's gate faced 40 deg the other way), and one before a
        moved gate beside the bar the prior course runs into.  The path it braked on leads on
        through the plane beside the opening, and the replan from standstill found its way
        round the frame, outside it: the gate was missed (BENCHMARKS.md, "Flights")."""
        cfg = self.config
        if cfg.resume_gate_reach <= 0 or not _has_map(self._edf) or not len(self._gate_centres):
            return None
        p = np.asarray(p, dtype=float)
        nearest = int(np.argmin(np.linalg.norm(self._gate_centres - p, axis=1)))
        if np.linalg.norm(self._gate_centres[nearest] - p) > cfg.resume_gate_reach + cfg.resume_gate_moved_max:
            return None      # no gate, moved or not, can stand within reach: skip reading the field
        prior = self._prior_gates[nearest]
        seen = mapped_gate(self._edf, p, prior.normal, prior.inner, prior.frame,
                           half_width=cfg.resume_gate_reach + 0.5 * max(prior.inner) + prior.frame)
        j, centre, normal = nearest, None, None
        if seen is not None:
            j = int(np.argmin(np.linalg.norm(self._gate_centres - seen.centre, axis=1)))
            if (np.linalg.norm(self._gate_centres[j] - seen.centre) <= cfg.resume_gate_moved_max
                    and np.linalg.norm(seen.centre - p) <= cfg.resume_gate_reach):
                centre = seen.centre
                normal = facing(seen.normal, self._prior_gates[j].normal)
        if centre is None:
            j, centre = nearest, self._gate_centres[nearest]
            if np.linalg.norm(centre - p) > cfg.resume_gate_reach:
                return None
            normal = mapped_gate_normal(self._edf, centre, prior.normal)
            if normal is None:
                return None
        off = p - centre
        lateral = abs(off[0] * -normal[1] + off[1] * normal[0])
        if off @ normal >= 0.0 or lateral <= cfg.resume_gate_lateral:
            return None
        shift = centre - self._gate_centres[j]
        if np.linalg.norm(shift) <= cfg.resume_gate_moved_min:
            return GateResume(j, time_before(self.reference, self._gate_centres[j], cfg.resume_gate_back_m),
                              None, np.zeros(3))
        t_gate = time_before(self.reference, self._gate_centres[j], 0.0)
        course = shifted_course(self.reference, shift, t_gate)
        return GateResume(j, time_before(course, centre, cfg.resume_gate_back_m), course, shift)

    def _resumed(self, out: ReplanOutcome, t_now: float, t_up: float) -> ReplanOutcome:
        """Book a resume: the brake is over; guidance is taken again from ``t_up`` s."""
        with self._data_lock:
            self._brake = None
            self._resume_until = t_up
            self._guidance = None
        self.resumes += 1
        self._last_auto_t = t_now
        self.history.append(out)
        return out

    def check_obstacle(self, t_now: float | None = None) -> bool:
        """Whether the upcoming trajectory within ``sensing_range`` m of path from ``t_now``
        (default: the latest state's time) comes closer than epsilon + check_margin (the
        optimizer's hard check) to an obstacle -- or, where it is already inside that margin
        at ``t_now``, more than ``INSIDE_MARGIN_SLACK`` m closer than it is there (the hard check
        then asks a replan to come no closer than its start: see optimizer.replan)."""
        edf = self._edf
        if not _has_map(edf):
            return False
        traj = self._trajectory
        t_now = (self._state.t if self._state is not None else traj.t0) if t_now is None else float(t_now)
        if not (traj.t0 <= t_now < traj.t_end):
            return False
        # time window covering the sensing range at the slowest plausible speed, then cut by length
        t = np.linspace(t_now, min(traj.t_end, t_now + 4.0), 161)
        t_far = float(t[min(int(np.searchsorted(traj.path_length(t), self.config.sensing_range)), t.size - 1)])
        n = int(math.ceil(self.config.sensing_range / self.config.check_spacing)) + 1
        d, _ = edf.query(traj(np.linspace(t_now, t_far, n)))
        bias = field_bias(edf) if self.config.replan.voxel_bias else 0.0   # m, as the hard check
        limit = self.config.replan.epsilon + self.config.replan.check_margin + bias
        if d[0] < limit:
            limit = float(d[0]) - INSIDE_MARGIN_SLACK
        return bool(np.min(d) < limit)

    def auto_replan(self, t_now: float | None = None, interrupt=None) -> ReplanOutcome | None:
        """Replan if :meth:`check_obstacle` fires (at most every ``auto_replan_interval_s``).
        In HTP mode a guidance point given within ``guidance_ttl_s`` that is still ahead of
        the vehicle is kept.  Returns the outcome, or None when nothing was needed."""
        t_now = (self._state.t if self._state is not None else None) if t_now is None else float(t_now)
        if t_now is not None and self._brake is not None:
            resumed = self._resume_if_stopped(t_now)
            if resumed is not None or t_now >= self._brake.t_stop:
                return resumed
            # still braking: obstacle replans go on (they rejoin the stop; no second brake) --
            # from the lower speed a swerve may fit where it did not before
        if t_now is None or t_now - self._last_auto_t < self.config.auto_replan_interval_s:
            return None
        if not self.check_obstacle(t_now):
            return None
        self._last_auto_t = t_now
        guidance = origin = None
        if self.config.mode is Mode.HTP and self._guidance is not None and self._state is not None:
            t_given, point, ray_origin = self._guidance
            if t_now - t_given <= self.config.guidance_ttl_s and (point - self._state.p) @ self._state.v > 0:
                guidance, origin = point, ray_origin
        return self.handle_replan(self.config.mode, guidance, None, trigger="obstacle", interrupt=interrupt,
                                  guidance_origin=origin)

    # ------------------------------------------------------------------ node / lockstep interface
    # The planner node (services/planner/node.py) and the lockstep runner drive the core
    # through these names; they map onto the methods above.
    def on_state(self, state) -> None:
        """A vehicle state object with ``t``, ``p``, ``v`` (sim VehicleState or State message)."""
        self.set_state(float(state.t), state.p, state.v)

    def on_tile(self, tile) -> None:
        """An EDF tile (EdfTile message, TileUpdate, DecodedTile or wire dict) into the held
        TiledEdf (created on the first tile; the field adopts the tile's layout)."""
        from common.edf import TiledEdf

        if not isinstance(self._edf, TiledEdf):
            self.set_edf(TiledEdf())
        self._edf.apply(tile.to_edf_wire() if hasattr(tile, "to_edf_wire") else tile)

    def needs_replan(self) -> bool:
        """check_obstacle at the latest state's time, at most every auto_replan_interval_s."""
        if self._state is None:
            return False
        t = self._state.t
        if t - self._last_auto_t < self.config.auto_replan_interval_s or not self.check_obstacle(t):
            return False
        self._last_auto_t = t
        return True

    def replan(self, mode, guidance=None, t: float | None = None, guidance_origin=None) -> ReplanOutcome:
        """handle_replan(mode, guidance, t, guidance_origin=...); a time outside the trajectory
        is clamped to its domain (the node validates requests before this)."""
        if t is not None:
            t = min(max(float(t), self.reference.t0), self.reference.t_end)
        return self.handle_replan(mode, guidance, t, guidance_origin=guidance_origin)

    def warm_up(self) -> float:
        """One throwaway replan on a small synthetic field so numba's kernels are loaded
        (or compiled) before the first real replan.  Touches no state.  Returns ms."""
        import time

        from common.edf import TiledEdf

        w0 = time.perf_counter()
        ref = self.reference
        t_mid = ref.t0 + 0.5 * (ref.t_end - ref.t0)
        p = ref(t_mid + 0.5)
        origin = np.floor((p - 1.0) / 0.05) * 0.05
        axes = [origin[i] + (np.arange(40) + 0.5) * 0.05 for i in range(3)]
        gx, gy, gz = np.meshgrid(*axes, indexing="ij")
        dist = np.sqrt((gx - p[0]) ** 2 + (gy - p[1]) ** 2 + (gz - p[2]) ** 2) - 0.3
        field = TiledEdf.from_dense(np.clip(dist, 0.0, 1.0).astype(np.float32), origin, 0.05, 1.0)
        for mode, g in ((Mode.HTP, p + np.array([0.0, 0.0, 0.6])), (Mode.NON_HG, None)):
            try:
                replan(ref, ref, field, t_mid, mode, g, self.config.replan)
            except ValueError:
                pass
        return (time.perf_counter() - w0) * 1e3


def _smoothstep_integral(u: np.ndarray) -> np.ndarray:
    """Integral of S from 0 to u (u >= 0; 1/2 + (u - 1) beyond 1), dimensionless."""
    uc = np.clip(u, 0.0, 1.0)
    return uc ** 4 * (2.5 - 3.0 * uc + uc ** 2) + np.maximum(u - 1.0, 0.0)


def _ramp_onto(ref: UniformBSpline, tau: float, offset: np.ndarray, t_a: float, ramp: float,
               t_cover: float, t_now: float, v: np.ndarray, v_fade_s: float | None = None) -> UniformBSpline:
    """The hold-then-ramp trajectory of :meth:`PlannerCore.retime`: reference ``ref``,
    nearest reference time ``tau`` s, ``offset`` (3,) m = vehicle - ref(tau), ramp start
    ``t_a`` s and length ``ramp`` s, domain start at or before ``t_cover`` s, the vehicle's
    velocity ``v`` (3,) m/s at ``t_now`` s (fading out over ``v_fade_s`` s, default the ramp)."""
    d, dt, n = ref.degree, ref.dt, ref.n_ctrl
    shift = t_a + 0.5 * ramp - tau
    t0_shift = ref.t0 + shift
    j = max(0, int(math.ceil((t0_shift - t_cover) / dt)))          # control points prepended
    t0_new = t0_shift - j * dt
    n_new = n + j
    # control point i acts on [t0_new + (i - d) dt, t0_new + (i + 1) dt]: fixed once it acts after the ramp
    i_fix = min(n_new, max(d + 1, int(math.ceil((t_a + ramp - t0_new) / dt)) + d))
    ctrl = np.vstack([np.repeat(ref.ctrl[:1], j, axis=0), ref.ctrl])
    t_hi = min(t0_new + (n_new - d) * dt, t0_new + (i_fix + 1) * dt)
    # only the control points acting from t_cover on are fitted (those before shape times
    # nobody flies; fitting the whole prefix of a long course took ~1 s of lstsq)
    i_lo = min(max(0, int(math.floor((t_cover - t0_new) / dt)) - 1), max(0, i_fix - d - 1))
    x_lo = t0_new + i_lo * dt
    x = np.linspace(x_lo, t_hi, 6 * (i_fix - i_lo + 2))
    u = (x - t_a) / ramp
    sigma = np.clip(tau + ramp * _smoothstep_integral(u), ref.t0, ref.t_end)
    fade = ramp if v_fade_s is None else v_fade_s
    w = (x - t_now) / fade
    phi = np.where(w < 0.0, w, w * (1.0 - smoothstep(w)))      # phi(0) = 0, phi'(0) = 1, 0 after 1
    target = ref(sigma) + offset[None, :] * (1.0 - smoothstep(u))[:, None] + fade * phi[:, None] * v[None, :]
    b = collocation_matrix(x, t0_new, dt, n_new, d)
    rhs = target - b[:, i_fix:] @ ctrl[i_fix:] - b[:, :i_lo] @ ctrl[:i_lo]
    free, *_ = np.linalg.lstsq(b[:, i_lo:i_fix], rhs, rcond=None)
    ctrl[i_lo:i_fix] = free
    return UniformBSpline(t0_new, dt, ctrl, d)


def stop_warp(v0: float, decel: float, onset_s: float, step_s: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """The time warp of a smooth stop along a path flown at ``v0`` m/s.

    Returns (x (M,) s, sigma (M,) s): after x s of braking the path has advanced by sigma
    s of its own time; sigma' falls from 1 to 0 (the stop) at x[-1].  Deceleration
    a = ``decel`` m/s^2 (in path time: sigma'' = -a/v0 g(x)), where g rises from 0 to 1
    over ``onset_s`` s (quintic smoothstep), stays 1 and falls back to 0 over ``onset_s``
    s before the stop: sigma' = 1 - a/v0 G, G = integral of g, so sigma' = 1, sigma'' =
    sigma''' = 0 at the switch (the warped path is C3 to the unwarped one there) and
    sigma' = sigma'' = 0 at the stop.  Stop time T = v0/a + onset (onset cut to v0/a at
    low speed); distance ~ v0^2 / (2a) + v0 onset / 2."""
    if not (math.isfinite(v0) and v0 >= 0 and math.isfinite(decel) and decel > 0 and onset_s >= 0):
        raise ValueError(f"stop_warp: need v0 >= 0, decel > 0, onset >= 0, got {v0!r}, {decel!r}, {onset_s!r}")
    if v0 < 1e-6:
        return np.zeros(1), np.zeros(1)
    tau = max(min(float(onset_s), v0 / decel), 1e-6)
    t_stop = v0 / decel + tau
    x = np.linspace(0.0, t_stop, max(3, int(math.ceil(t_stop / step_s)) + 1))
    g_int = np.where(x <= 0.5 * t_stop, tau * _smoothstep_integral(x / tau),
                     (t_stop - tau) - tau * _smoothstep_integral(np.maximum(t_stop - x, 0.0) / tau))
    w = np.clip(1.0 - decel / v0 * g_int, 0.0, 1.0)
    sigma = np.concatenate([[0.0], np.cumsum(0.5 * (w[1:] + w[:-1]) * np.diff(x))])
    return x, sigma


def brake_trajectory(traj: UniformBSpline, t_switch: float, decel: float, onset_s: float,
                     samples_per_segment: int = 20) -> tuple[UniformBSpline, float, float]:
    """``traj``'s path slowed to a stop from ``t_switch`` s (see :func:`stop_warp`; the
    speed there sets v0), on ``traj``'s knot grid.  Returns (brake trajectory, t_stop s it
    stands still from, sigma_stop s: the time ``traj`` passes the stop point).

    The target B(x) = traj(sigma(x)) is fitted by least squares on the control points
    acting after ``t_switch`` (those before are kept), with B and its first three
    derivatives equal to ``traj``'s at ``t_switch`` (C3 at the switch; the spline is C4
    everywhere); the control points acting only after the stop are the stop point, so
    the brake trajectory holds it to the end of the domain."""
    d, dt, n = traj.degree, traj.dt, traj.n_ctrl
    if not traj.t0 <= t_switch < traj.t_end:
        raise ValueError(f"brake_trajectory: switch time {t_switch!r} s outside [{traj.t0}, {traj.t_end})")
    v0 = float(np.linalg.norm(traj(t_switch, 1)))
    x_rel, sigma_rel = stop_warp(v0, decel, onset_s)
    sigma_stop = min(t_switch + float(sigma_rel[-1]), traj.t_end)
    t_stop = t_switch + float(x_rel[-1])
    p_stop = traj(sigma_stop)
    k = int(traj.segment_of(t_switch))
    # the first free point: the switch segment's first one only while it still acts there
    # (late in the segment its basis is ~ (1 - u)^5, and left free the fit sent it
    # kilometres away: measured on 2000 random stops of the short course, 21 % of the
    # brakes left the world box and bent the trajectory before the switch -- the part the
    # vehicle flies between receiving the brake and the switch -- by up to metres)
    first = k if (t_switch - traj.t0) / dt - k < BRAKE_FREE_PHASE else k + 1
    # ctrl[i_fix:] = the stop point, none acting at the switch but the last one while it
    # barely does (a short stop pinned them there and the C3 match drove the free ones off)
    i_fix = min(n, max(int(math.ceil((t_stop - traj.t0) / dt)) + 2, first + d))
    ctrl = traj.ctrl.copy()
    ctrl[i_fix:] = p_stop
    t_hi = min(traj.t_end, traj.t0 + i_fix * dt)
    x = np.linspace(t_switch, t_hi, max(8, int(math.ceil((t_hi - t_switch) / dt * samples_per_segment)) + 1))
    sigma = np.minimum(t_switch + np.interp(x - t_switch, x_rel, sigma_rel), sigma_stop)
    target = traj(sigma)
    # solved for the change of the free points, with a small ridge on it (weakly acting
    # points stay where they were)
    free = slice(first, i_fix)
    a = traj.basis_rows(x)
    e = np.vstack([traj.basis_rows([t_switch], nu) for nu in range(4)])     # (4, n)
    r = target - a @ ctrl                                                   # what the change must fit
    g = np.stack([traj(t_switch, nu) for nu in range(4)]) - e @ ctrl        # C3 at the switch
    af, ef = a[:, free], e[:, free]
    nf = af.shape[1]
    ata = af.T @ af
    ridge = 1e-6 * float(np.max(np.diag(ata)))
    kkt = np.block([[ata + ridge * np.eye(nf), ef.T], [ef, np.zeros((4, 4))]])
    sol, *_ = np.linalg.lstsq(kkt, np.vstack([af.T @ r, g]), rcond=None)
    ctrl[free] += sol[:nf]
    return UniformBSpline(traj.t0, dt, ctrl, d), t_stop, sigma_stop


def _fit_brake(traj: UniformBSpline, t_switch: float, decel: float, allowed: float, onset_s: float,
               tries: int = 4) -> tuple[UniformBSpline, float, float, float, float]:
    """:func:`brake_trajectory` at ``decel`` m/s^2, scaled down (up to ``tries`` fits) until
    the fitted trajectory's peak acceleration is within ``allowed`` m/s^2 (+2 %): the
    spline fit overshoots the warp's deceleration by 5-30 %.  Returns (spline, t_stop s,
    sigma_stop s, peak acceleration m/s^2, the deceleration used m/s^2)."""
    spline = t_stop = sigma_stop = peak = None
    for _ in range(tries):
        spline, t_stop, sigma_stop = brake_trajectory(traj, t_switch, decel, onset_s)
        x = np.linspace(t_switch, min(spline.t_end, t_stop + spline.dt), 200)
        peak = float(np.max(np.linalg.norm(spline(x, 2), axis=1)))
        if peak <= 1.02 * allowed:
            break
        # floored: a fit gone wrong must not shrink the deceleration (and grow the stop's
        # sample count, t_stop / 1 ms) without bound
        decel = max(decel * allowed / peak, 0.25 * allowed)
    return spline, t_stop, sigma_stop, peak, decel
