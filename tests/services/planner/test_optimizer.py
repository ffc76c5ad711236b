"""Local replan: continuity, avoidance, guidance, limits, HTP vs Non-HG, bad inputs."""
import math
from dataclasses import replace

import numpy as np
import pytest

from common.edf import TiledEdf
from common.reference import build_reference
from common.scenario import load_scenario
from common.bspline import UniformBSpline, smoothstep
from services.planner.optimizer import (Algorithm, Fallback, Mode, ReplanConfig, ReplanStatus, _build_problem, _FieldQuery,
                                        _Objective, _Plan, _on_gate_guidance, _past_the_gate, _plan_horizon, _ray_targets,
                                        _tail_offsets, replan)

EPS = 0.25


@pytest.fixture(scope="module")
def course(pole_field, time_nearest):
    sc = load_scenario("short_course_changed")
    ref = build_reference(sc).refine(2)  # the planner works on the reference refined x2
    pole = sc.obstacles[0]
    return sc, ref, pole_field(pole), pole, time_nearest(ref, pole.center)


@pytest.fixture(scope="module")
def empty_field():
    return TiledEdf.from_dense(np.ones((8, 8, 8), np.float32), origin=(-100, -100, -100), d_max=1.0)


def guidance_beside(ref, pole, t_pole, offset=1.0):
    v = ref(t_pole, 1)
    lateral = np.array([-v[1], v[0], 0.0]) / np.linalg.norm(v[:2])
    return np.array([pole.center[0], pole.center[1], ref(t_pole)[2]]) + offset * lateral


def clearance(traj, edf, t_a, t_b):
    d, _ = edf.query(traj(np.linspace(t_a, t_b, 4000)))
    return d.min()


@pytest.mark.parametrize("mode", ["htp", "non_hg"])
def test_obstacle_on_reference_is_avoided(course, mode):
    sc, ref, edf, pole, t_pole = course
    assert clearance(ref, edf, t_pole - 1, t_pole + 1) < EPS  # the reference does hit the pole
    guidance = guidance_beside(ref, pole, t_pole) if mode == "htp" else None
    res = replan(ref, ref, edf, t_pole - 2.0, mode, guidance)
    assert res.status is ReplanStatus.OK, res.message
    assert clearance(res.trajectory, edf, ref.t0, ref.t_end) >= EPS
    assert res.min_clearance >= EPS


def test_new_trajectory_is_continuous_with_the_old_at_the_start(course):
    sc, ref, edf, pole, t_pole = course
    t_now = t_pole - 2.0
    res = replan(ref, ref, edf, t_now, "htp", guidance_beside(ref, pole, t_pole))
    assert res.ok and res.t_start >= t_now
    before = np.linspace(ref.t0, res.t_start, 200)
    np.testing.assert_allclose(res.trajectory(before), ref(before), atol=1e-9)
    for nu in range(5):  # C4 at the replan start: the vehicle's state does not jump
        np.testing.assert_allclose(res.trajectory(res.t_start, nu), ref(res.t_start, nu), atol=1e-7)
    a, b = res.segment
    assert a == round((res.t_start - ref.t0) / ref.dt) + ref.degree
    # the pole is on the course: a click beside it means "around it", the course after the
    # horizon is not shifted (ReplanConfig.guided_tail) -- the span rejoins the old trajectory
    np.testing.assert_allclose(res.trajectory.ctrl[b + 1:], ref.ctrl[b + 1:])


@pytest.mark.parametrize("c", [2, 3])
def test_a_lower_start_continuity_keeps_that_many_derivatives_and_asks_for_a_switch_at_the_knot(course, c):
    sc, ref, edf, pole, t_pole = course
    res = replan(ref, ref, edf, t_pole - 2.0, "htp", guidance_beside(ref, pole, t_pole),
                 ReplanConfig(start_continuity=c))
    assert res.ok and res.t_apply == res.t_start
    for nu in range(c + 1):     # the vehicle's state up to the c-th derivative does not jump at t_s
        np.testing.assert_allclose(res.trajectory(res.t_start, nu), ref(res.t_start, nu), atol=1e-6)
    # the next derivative may, and the points before the free ones moved: the curve before t_s is
    # no longer the old one (why the vehicle must not take it before t_apply)
    assert np.abs(res.trajectory(res.t_start + 1e-9, c + 1) - ref(res.t_start, c + 1)).max() > 1.0
    s_knot = round((res.t_start - ref.t0) / ref.dt)
    assert res.segment[0] == s_knot + c + 1
    assert not np.allclose(res.trajectory.ctrl[s_knot:s_knot + c + 1], ref.ctrl[s_knot:s_knot + c + 1])
    np.testing.assert_allclose(res.trajectory.ctrl[:s_knot], ref.ctrl[:s_knot])


def test_the_default_c4_start_needs_no_switch_time(course):
    sc, ref, edf, pole, t_pole = course
    res = replan(ref, ref, edf, t_pole - 2.0, "htp", guidance_beside(ref, pole, t_pole))
    assert res.ok and res.t_apply is None


def test_a_c2_start_still_clears_a_pole_the_c4_start_sees_too_late(course):
    """One second before the pole (x2 grid, 0.36 s knots) the C4 start leaves too little
    of the span to swerve; keeping only position, velocity and acceleration bends sooner."""
    sc, ref, edf, pole, t_pole = course
    g = guidance_beside(ref, pole, t_pole)
    late = {c: replan(ref, ref, edf, t_pole - 1.0, "htp", g, ReplanConfig(start_continuity=c)) for c in (4, 2)}
    assert late[4].status is ReplanStatus.INFEASIBLE
    assert late[2].ok, late[2].message
    assert clearance(late[2].trajectory, edf, late[2].t_start, late[2].t_start + 2.0) >= EPS


def test_guidance_pulls_the_segment_end_towards_the_guidance_point(course, empty_field):
    sc, ref, edf, pole, t_pole = course
    t_now = 2.0
    p = ref(t_now + 1.2) + np.array([0.0, 0.0, 0.0])
    v = ref(t_now + 1.2, 1)
    guidance = p + 1.2 * np.array([-v[1], v[0], 0.0]) / np.linalg.norm(v[:2])
    res = replan(ref, ref, empty_field, t_now, "htp", guidance)
    assert res.ok
    before = np.linalg.norm(ref(res.t_guidance) - guidance)
    after = np.linalg.norm(res.trajectory(res.t_guidance) - guidance)
    assert after < 0.6 * before
    assert res.costs["hg"] > 0


def test_without_guidance_or_obstacle_the_trajectory_stays_on_the_reference(course, empty_field):
    """Only smoothness acts against the reference term (eq. 9 pins the horizon's end, eq. 10
    smooths between): the trajectory stays within a few centimetres of the reference."""
    sc, ref, edf, pole, t_pole = course
    res = replan(ref, ref, empty_field, 2.0, "non_hg", None)
    assert res.ok
    t = np.linspace(ref.t0, ref.t_end, 3000)
    assert np.linalg.norm(res.trajectory(t) - ref(t), axis=1).max() < 0.1


@pytest.mark.parametrize("mode", ["htp", "non_hg"])
def test_speed_and_acceleration_stay_within_limits(course, mode):
    sc, ref, edf, pole, t_pole = course
    cfg = ReplanConfig(max_speed=sc.vehicle["max_speed"], max_accel=sc.vehicle["max_accel"])
    guidance = guidance_beside(ref, pole, t_pole) if mode == "htp" else None
    res = replan(ref, ref, edf, t_pole - 2.0, mode, guidance, cfg)
    assert res.ok
    t = np.linspace(ref.t0, ref.t_end, 5000)
    assert np.linalg.norm(res.trajectory(t, 1), axis=1).max() <= 1.1 * cfg.max_speed
    assert np.linalg.norm(res.trajectory(t, 2), axis=1).max() <= 1.1 * cfg.max_accel


def test_htp_needs_fewer_iterations_than_non_hg_on_a_guided_case(course):
    """The paper's mechanism (VI-E): a strong pull to the guidance point drives the free
    points to the edge of the feasible box, where the solver stops."""
    sc, ref, edf, pole, t_pole = course
    guidance = guidance_beside(ref, pole, t_pole, offset=1.5)
    htp = replan(ref, ref, edf, t_pole - 2.0, "htp", guidance)
    non_hg = replan(ref, ref, edf, t_pole - 2.0, "non_hg", guidance)  # same horizon, no L_hg
    assert htp.ok and non_hg.ok
    assert htp.segment == non_hg.segment
    assert htp.iterations < non_hg.iterations
    assert htp.evaluations < non_hg.evaluations


def test_unavoidable_obstacle_is_infeasible_and_returns_the_input(course, solid_slab):
    sc, ref, edf, pole, t_pole = course
    # a solid slab across the whole corridor: every detour collides
    wall = solid_slab(ref(t_pole))
    res = replan(ref, ref, wall, t_pole - 2.0, "non_hg", None, ReplanConfig(max_retries=1, maxeval=50))
    assert res.status is ReplanStatus.INFEASIBLE
    assert res.trajectory is ref
    assert res.attempts == 2
    assert "epsilon" in res.message


def test_retries_stop_when_they_stop_gaining_clearance(course, solid_slab):
    """``retry_min_gain``: an attempt that clears the obstacle by less than that much more than
    the best before it ends the retries (inside a solid slab every attempt has clearance 0)."""
    sc, ref, edf, pole, t_pole = course
    wall = solid_slab(ref(t_pole))
    always = replan(ref, ref, wall, t_pole - 2.0, "non_hg", None, ReplanConfig(max_retries=3, maxeval=30))
    early = replan(ref, ref, wall, t_pole - 2.0, "non_hg", None,
                   ReplanConfig(max_retries=3, maxeval=30, retry_min_gain=0.005))
    assert always.status is early.status is ReplanStatus.INFEASIBLE
    assert always.attempts == 4 and early.attempts == 2 and early.iterations < always.iterations
    with pytest.raises(ValueError, match="retry_min_gain"):
        ReplanConfig(retry_min_gain=-0.01)
    # a replan that succeeds is not affected: the pole is cleared on the same attempt
    ok = replan(ref, ref, edf, t_pole - 2.0, "non_hg", None, ReplanConfig(retry_min_gain=0.005))
    assert ok.ok and ok.attempts == replan(ref, ref, edf, t_pole - 2.0, "non_hg", None).attempts


@pytest.mark.parametrize("algorithm", list(Algorithm))
def test_every_algorithm_avoids_the_pole(course, algorithm):
    sc, ref, edf, pole, t_pole = course
    res = replan(ref, ref, edf, t_pole - 2.0, "htp", guidance_beside(ref, pole, t_pole),
                 ReplanConfig(algorithm=algorithm))
    assert res.ok, (algorithm, res.message)
    assert res.evaluations >= res.iterations >= 1


@pytest.mark.parametrize("mode", [Mode.HTP, Mode.NON_HG])
@pytest.mark.parametrize("start_continuity, tilt_rate, ray", [(4, 0.0, False), (2, 0.0, False), (4, 0.5, False),
                                                              (4, 0.0, True)])
def test_fused_objective_gradient_matches_finite_differences(course, mode, start_continuity, tilt_rate, ray):
    """Both paths (compiled kernel, numpy) against central differences and each other; with a
    tilt-rate limit low enough (0.5 rad/s) that its hinge acts on the perturbed samples; with
    the approach on the click's ray (HTP only)."""
    sc, ref, edf, pole, t_pole = course
    cfg = ReplanConfig(start_continuity=start_continuity, max_tilt_rate=tilt_rate, ray_weight=0.3 if ray else 0.0)
    guidance = guidance_beside(ref, pole, t_pole)
    origin = ref(t_pole - 2.5) if ray else None
    values = []
    for compiled in (True, False):
        field = _FieldQuery(edf, compiled)
        assert field.compiled is compiled
        plan = _plan_horizon(ref, field, t_pole - 2.0, guidance, cfg)
        problem = _build_problem(ref, ref, plan, mode, guidance, cfg, cfg.weights, origin=origin)
        assert (problem.ray_rows is not None) == (ray and mode is Mode.HTP)
        obj = _Objective(problem, field, cfg, cfg.weights)
        rng = np.random.default_rng(1)
        x = problem.x0.ravel() + rng.normal(scale=0.2, size=problem.x0.size)
        g = np.zeros_like(x)
        f0 = obj(x, g)
        values.append((f0, obj.terms(x)["fea"]))
        assert f0 == pytest.approx(obj.terms(x)["total"], rel=1e-9)
        h = 1e-6
        fd = np.array([(obj(x + h * e, np.empty(0)) - obj(x - h * e, np.empty(0))) / (2 * h) for e in np.eye(x.size)])
        np.testing.assert_allclose(g, fd, rtol=2e-4, atol=2e-4 * max(1.0, np.abs(fd).max()))
    assert values[0] == pytest.approx(values[1], rel=1e-9)
    if tilt_rate:
        plain = ReplanConfig(start_continuity=start_continuity)
        obj = _Objective(_build_problem(ref, ref, plan, mode, guidance, plain, plain.weights), field, plain, plain.weights)
        assert values[1][1] > obj.terms(x)["fea"]          # the hinge is acting


def test_tilt_excess_is_the_jerk_beyond_what_the_thrust_can_turn_at_the_rate():
    from services.planner.optimizer import _tilt_excess

    acc = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.19]])       # hover; a turn, |a + g| = sqrt(9 + 100)
    jrk = np.array([[0.0, 30.0, 0.0], [0.0, 0.0, 0.0]])
    er, thrust = _tilt_excess(acc, jrk, 4.0)                   # 2 rad/s
    np.testing.assert_allclose(thrust, [[0, 0, 9.81], [3.0, 0, 10.0]])
    np.testing.assert_allclose(er, [900 / 4 - 9.81 ** 2, -109.0])
    with pytest.raises(ValueError, match="max_tilt_rate"):
        ReplanConfig(max_tilt_rate=-1.0)


def test_compiled_field_query_matches_tiled_edf(course):
    sc, ref, edf, pole, t_pole = course
    pts = pole.center + np.random.default_rng(3).uniform(-2.5, 2.5, (500, 3))
    d1, g1 = _FieldQuery(edf, True)(pts)
    d2, g2 = edf.query(pts)
    np.testing.assert_allclose(d1, d2, atol=1e-12)
    np.testing.assert_allclose(g1, g2, atol=1e-9)


def test_duck_typed_field_is_accepted(course):
    sc, ref, edf, pole, t_pole = course

    class Wrapped:  # not a TiledEdf: goes through .query (numpy path)
        d_max = edf.d_max

        def query(self, points):
            return edf.query(points)

    res = replan(ref, ref, Wrapped(), t_pole - 2.0, "htp", guidance_beside(ref, pole, t_pole))
    assert res.ok and clearance(res.trajectory, edf, ref.t0, ref.t_end) >= EPS


@pytest.mark.parametrize("kwargs, match", [
    (dict(guidance=np.array([np.nan, 0.0, 1.0])), "guidance"),
    (dict(guidance=np.array([1.0, 2.0])), "guidance"),
    (dict(t_now=-5.0), "outside"),
    (dict(t_now=1e6), "outside"),
    (dict(t_now=float("nan")), "finite"),
    (dict(edf=None), "distance field"),
    (dict(mode="fast"), "mode"),
])
def test_bad_inputs_raise_clear_errors(course, kwargs, match):
    sc, ref, edf, pole, t_pole = course
    args = dict(traj=ref, reference=ref, edf=edf, t_now=1.0, mode="htp", guidance=None)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        replan(**args)


def test_too_close_to_the_end_is_an_error(course):
    sc, ref, edf, pole, t_pole = course
    with pytest.raises(ValueError, match="too close"):
        replan(ref, ref, edf, ref.t_end - 0.5 * ref.dt, "non_hg", None)


def test_trajectory_and_reference_on_different_knots_are_rejected(course):
    sc, ref, edf, pole, t_pole = course
    other = build_reference(sc, total_time_s=12.0).refine(2)
    with pytest.raises(ValueError, match="knot"):
        replan(ref, other, edf, 1.0, "non_hg", None)


def test_config_validation():
    with pytest.raises(ValueError, match="epsilon"):
        ReplanConfig(epsilon=0.0)
    with pytest.raises(ValueError, match="min_free"):
        ReplanConfig(min_free=5, max_free=3)
    with pytest.raises(ValueError):
        ReplanConfig(algorithm="newton")
    assert ReplanConfig(algorithm="lbfgs").algorithm is Algorithm.LBFGS
    for bad in ({"tail_fade_s": 0.0}, {"tail_hold_s": -1.0}, {"tail_max_shift": math.nan}):
        with pytest.raises(ValueError, match="tail_"):
            ReplanConfig(**bad)
    for bad in (5, -1, True, 2.5):
        with pytest.raises(ValueError, match="start_continuity"):
            ReplanConfig(start_continuity=bad)
    for bad in ({"ray_weight": -0.1}, {"ray_weight": math.inf}, {"ray_samples": 0}, {"ray_samples": 2.0},
                {"ray_from": 1.0}, {"ray_from": -0.1}):
        with pytest.raises(ValueError, match="ray_"):
            ReplanConfig(**bad)
    for bad in (-0.1, math.nan, "0.4"):
        with pytest.raises(ValueError, match="on_gate"):
            ReplanConfig(on_gate=bad)
    for bad in ({"on_gate_angle": -1.0}, {"on_gate_angle": 91.0}, {"on_gate_angle": math.nan},
                {"on_gate_keep": -0.1}, {"on_gate_keep": math.inf}, {"on_gate_keep": "1"},
                {"on_gate_room": -1.0}, {"on_gate_room": math.nan}):
        with pytest.raises(ValueError, match="on_gate_"):
            ReplanConfig(**bad)


# --------------------------------------------------------------- infeasible: fallback


def test_a_spent_time_budget_starts_no_further_attempt(course, solid_slab):
    """``time_budget_ms``: once the replan's wall-time budget is spent no retry starts (and the
    running attempt stops at it, NLopt maxtime); the infeasible outcome keeps its rules."""
    sc, ref, edf, pole, t_pole = course
    wall = solid_slab(ref(t_pole))
    free = replan(ref, ref, wall, t_pole - 2.0, "non_hg", None, ReplanConfig(max_retries=3, maxeval=30))
    tight = replan(ref, ref, wall, t_pole - 2.0, "non_hg", None,
                   ReplanConfig(max_retries=3, maxeval=400, time_budget_ms=1e-3))
    assert free.attempts == 4 and "time budget" not in free.message
    assert tight.status is ReplanStatus.INFEASIBLE and tight.attempts == 1
    assert "time budget 0.001 ms spent" in tight.message and tight.trajectory is ref
    assert 1 <= tight.iterations < 400          # maxtime cut the attempt short of maxeval
    # a replan that succeeds within its budget is the same as without one
    ok = replan(ref, ref, edf, t_pole - 2.0, "non_hg", None, ReplanConfig(time_budget_ms=10_000))
    same = replan(ref, ref, edf, t_pole - 2.0, "non_hg", None)
    assert ok.ok and ok.iterations == same.iterations
    np.testing.assert_allclose(ok.trajectory.ctrl, same.trajectory.ctrl)
    for bad in (-1.0, math.nan, "10"):
        with pytest.raises(ValueError, match="time_budget_ms"):
            ReplanConfig(time_budget_ms=bad)


def test_an_interrupt_stops_the_running_attempt_and_starts_no_other(course, solid_slab):
    """``interrupt``: polled before every evaluation; once it says stop, the attempt ends at its
    best point, is checked as usual, and no retry follows."""
    sc, ref, edf, pole, t_pole = course
    wall = solid_slab(ref(t_pole))
    calls = []

    def after(n):
        def interrupt():
            calls.append(1)
            return len(calls) > n
        return interrupt

    cut = replan(ref, ref, wall, t_pole - 2.0, "non_hg", None, ReplanConfig(max_retries=3, maxeval=30), after(5))
    assert cut.status is ReplanStatus.INFEASIBLE and cut.interrupted and cut.attempts == 1
    assert cut.iterations <= 6 and "interrupted" in cut.message and cut.trajectory is ref
    calls.clear()
    never = replan(ref, ref, wall, t_pole - 2.0, "non_hg", None, ReplanConfig(max_retries=3, maxeval=30),
                   lambda: False)
    assert never.attempts == 4 and not never.interrupted and "interrupted" not in never.message
    # an attempt that is collision-free when interrupted is an ordinary ok result
    ok = replan(ref, ref, edf, t_pole - 2.0, "non_hg", None, ReplanConfig(), lambda: True)
    plain = replan(ref, ref, edf, t_pole - 2.0, "non_hg", None)
    assert plain.ok and plain.iterations > 1
    assert ok.iterations <= 1 and ok.attempts == 1
    assert ok.interrupted is (not ok.ok)


@pytest.fixture(scope="module")
def fine_course(pole_field, time_nearest):
    sc = load_scenario("short_course_changed")
    ref = build_reference(sc).refine(4)
    pole = sc.obstacles[0]
    return ref, pole_field(pole), time_nearest(ref, pole.center)


def _clearance(traj, edf, t_a, t_b):
    return float(edf.query(traj(np.linspace(t_a, t_b, 4000)))[0].min())


def test_too_late_to_clear_the_pole_flies_the_clearest_attempt(fine_course):
    ref, edf, t_pole = fine_course
    # 0.65 s before the pole: the rigid start leaves too little time to clear epsilon
    cfg = ReplanConfig(max_free=14, max_retries=1)
    res = replan(ref, ref, edf, t_pole - 0.65, "non_hg", None, cfg)
    assert res.status is ReplanStatus.INFEASIBLE
    assert res.fallback is Fallback.BEST_EFFORT and res.applies
    assert res.trajectory is not ref and "best_effort" in res.message
    before, after = _clearance(ref, edf, t_pole - 1, t_pole + 1), _clearance(res.trajectory, edf, t_pole - 1, t_pole + 1)
    assert after >= before + cfg.fallback_gain - 1e-3
    assert res.min_clearance > res.prior_clearance
    # the fallback equals the current trajectory up to the replan's start (continuity)
    t = np.linspace(ref.t0, res.t_start, 200)
    np.testing.assert_allclose(res.trajectory(t), ref(t), atol=1e-9)


def test_without_fallback_the_input_stays(fine_course):
    ref, edf, t_pole = fine_course
    res = replan(ref, ref, edf, t_pole - 0.45, "non_hg", None, ReplanConfig(max_free=14, max_retries=1, fallback=False))
    assert res.status is ReplanStatus.INFEASIBLE and res.fallback is Fallback.NONE
    assert res.trajectory is ref and not res.applies


def test_iterations_are_nlopt_evaluations_and_improving_steps_a_subset(course):
    """``iterations`` is NLopt's own evaluation count (the paper's iterations); the
    evaluations that improved the best value are at most that many."""
    sc, ref, edf, pole, t_pole = course
    cfg = ReplanConfig(maxeval=30)
    for mode in ("htp", "non_hg"):
        res = replan(ref, ref, edf, t_pole - 2.0, mode, guidance_beside(ref, pole, t_pole), cfg)
        assert res.iterations == res.evaluations
        assert 1 <= res.improving_steps <= res.iterations <= cfg.maxeval * res.attempts


def test_the_voxel_bias_is_half_the_fields_resolution_and_zero_without_a_grid():
    """The EDF measures between voxel centres: the planner treats surfaces as resolution/2 nearer."""
    from types import SimpleNamespace

    from services.planner.optimizer import field_bias

    for res in (0.05, 0.1):
        grid = SimpleNamespace(layout=SimpleNamespace(resolution=res), query=None)
        assert field_bias(grid) == pytest.approx(res / 2)
        assert _FieldQuery(grid, use_kernel=False, voxel_bias=True).bias == pytest.approx(res / 2)
        assert _FieldQuery(grid, use_kernel=False, voxel_bias=False).bias == 0.0
    assert field_bias(SimpleNamespace(query=None)) == 0.0           # an analytic field: exact
    assert ReplanConfig().voxel_bias


# --------------------------------------------------------------- guided tail: a moved gate


def _gate_crossing(traj, gate, t_a, t_b):
    """Where ``traj`` first crosses ``gate``'s plane in its flight direction on [t_a, t_b]:
    (lateral, vertical) offset from the gate's centre, m; None if it does not."""
    t = np.linspace(t_a, t_b, 8001)
    s = (traj(t) - gate.center) @ gate.normal
    idx = np.flatnonzero((s[:-1] < 0) & (s[1:] >= 0))
    if not idx.size:
        return None
    i = idx[0]
    p = traj(t[i] + (t[i + 1] - t[i]) * (-s[i]) / (s[i + 1] - s[i]))
    return np.array([(p - gate.center) @ gate.lateral, p[2] - gate.center[2]])


@pytest.fixture(scope="module")
def moved_gate():
    """The prior soccer field's reference (the planner's x4 grid) and gate 9 of the changed
    map (moved 2.5 m across its old place), with the vehicle ``lead`` s before the old gate."""
    prior = load_scenario("soccer_field")
    changed = load_scenario("soccer_field_changed")
    ref = build_reference(prior, total_time_s=35.0).refine(4)
    gate = changed.gates[8]
    t = np.linspace(ref.t0, ref.t_end, 40001)
    s = (ref(t) - gate.center) @ gate.normal
    old = prior.gates[8]
    near = np.linalg.norm(ref(t) - old.center, axis=1) < 1.0
    t_cross = float(t[np.flatnonzero(near & (np.abs(s) == np.abs(s[near]).min()))[0]])
    return ref, gate, t_cross


def _clicks_on_gate(ref, gate, field, t_first, n, gap, config):
    """``n`` replans ``gap`` s apart from ``t_first``, each a person's click on ``gate``'s
    centre: guidance on the line of sight from the vehicle (on the current trajectory) to
    the centre, speed x t_pred (1 s) ahead.  Returns the last result."""
    traj, res = ref, None
    for i in range(n):
        t_now = t_first + i * gap
        p = traj(t_now)
        speed = float(np.linalg.norm(traj(t_now, 1)))
        guidance = p + speed * 1.0 * (gate.center - p) / np.linalg.norm(gate.center - p)
        res = replan(traj, ref, field, t_now, "htp", guidance, config)
        assert res.ok, res.message
        traj = res.trajectory
    return res


@pytest.mark.parametrize("lead", [2.2, 1.8])
def test_guided_replans_towards_a_moved_gate_go_through_its_opening(moved_gate, empty_field, lead):
    """Three clicks 0.4 s apart on the moved gate's centre (the synthetic pilot clicks at
    1-3 Hz).  Rejoining the old course right after each guidance point, the replanned path
    crosses the gate's plane outside its opening (less the vehicle's 0.2 m radius); with
    the course after the horizon shifted by the guidance (``guided_tail``), inside it."""
    ref, gate, t_cross = moved_gate
    t_now = t_cross - lead
    half = 0.5 * gate.inner[0] - 0.2
    old = _gate_crossing(ref, gate, t_now, t_now + 4.0)
    assert old is not None and np.max(np.abs(old)) > half        # the old course misses it
    plain = _clicks_on_gate(ref, gate, empty_field, t_now, 3, 0.4, ReplanConfig(max_free=14, guided_tail=False))
    tail = _clicks_on_gate(ref, gate, empty_field, t_now, 3, 0.4, ReplanConfig(max_free=14))
    before = _gate_crossing(plain.trajectory, gate, t_now, t_now + 4.0)
    after = _gate_crossing(tail.trajectory, gate, t_now, t_now + 4.0)
    assert before is None or np.max(np.abs(before)) > half, before
    assert after is not None and np.max(np.abs(after)) <= half, after
    # the shifted course rejoins the old one after the fade: the same trajectory from there on
    cfg = ReplanConfig()
    t_back = tail.t_end + cfg.tail_hold_s + cfg.tail_fade_s + 3 * ref.dt
    later = np.linspace(t_back, min(t_back + 3.0, ref.t_end), 50)
    np.testing.assert_allclose(tail.trajectory(later), ref(later), atol=1e-9)


def _straight_course():
    """4 m/s along +x at height 1.5 m from x = 0 (t = 0), 0.2 s knots; and a plan with the
    guidance time at 1 s (x = 4 m) and the horizon's end at 1.4 s."""
    x = 4.0 * 0.2 * (np.arange(40) - 2.0)
    traj = UniformBSpline(0.0, 0.2, np.column_stack([x, np.zeros(40), np.full(40, 1.5)]))
    return traj, _Plan(s=0, a=5, b=10, t_s=0.0, t_hg=1.0, t_e=1.4, span=(0.0, 2.2))


@pytest.mark.parametrize("origin_y, expect", [
    (2.0, lambda t: np.clip(2.0 - t, 0.0, None)),   # the ray comes back to the course at x = 8 m (t = 2 s)
    (1.2, lambda t: 1.2 - 0.2 * t),                 # towards it, closest at the tail's end (x = 15.6 m)
    (-1.0, lambda t: np.ones_like(t)),              # it leaves the course: never more than the point's
])
def test_the_guided_tail_follows_the_clicks_ray_back_to_the_course(origin_y, expect):
    """The guidance point 1 m beside the course at x = 4 m (t_hg = 1 s), cast from a camera at
    x = 0: after t_hg the tail's shift is the ray's offset from the course abreast of it, up to
    the ray's closest approach (at most t_e + tail_hold_s + tail_fade_s = 3.9 s) and frozen
    there; a ray that leaves the course keeps the point's offset.  Without the origin it is the
    point's 1 m throughout, at most tail_max_shift."""
    traj, plan = _straight_course()
    g = np.array([4.0, 1.0, 1.5])
    cfg = ReplanConfig(tail_hold_s=1.0)
    times = np.array([0.5, 1.0, 1.25, 1.5, 1.75, 2.0, 2.5, 3.0, 3.9, 4.5])
    off, _ = _tail_offsets(traj, plan, g, np.array([0.0, origin_y, 1.5]), times, cfg)
    np.testing.assert_allclose(off[:, [0, 2]], 0.0, atol=1e-9)        # across the path, level here
    want = np.where(times <= 1.0, 1.0, expect(np.minimum(times, 3.9)))
    np.testing.assert_allclose(off[:, 1], want, atol=0.01)
    plain, _ = _tail_offsets(traj, plan, g, None, times, cfg)
    np.testing.assert_allclose(plain[:, 1], 1.0, atol=1e-9)
    capped, _ = _tail_offsets(traj, plan, g, None, times, ReplanConfig(tail_max_shift=0.5))
    np.testing.assert_allclose(capped[:, 1], 0.5, atol=1e-9)


@pytest.mark.parametrize("origin_y, held", [(1.2, True), (2.0, False), (-1.0, False)])
def test_the_guided_tail_is_held_while_the_clicks_ray_still_comes_back_towards_the_course(origin_y, held):
    """tail_ray_hold_s: on the straight course the ray from (0, 1.2) through the point (4, 1)
    comes closest at the end of the longer tail (t = 5.15 s), so the shift stays whole up to
    t_e + tail_hold_s + tail_ray_hold_s = 3.65 s instead of fading out from 1.65 s; a ray that
    meets the course at x = 8 m (t = 2 s) leaves no shift there to hold, and one that leaves
    the course changes nothing."""
    from services.planner.optimizer import _guided_tail

    traj, plan = _straight_course()
    g, origin = np.array([4.0, 1.0, 1.5]), np.array([0.0, origin_y, 1.5])
    base, _ = _guided_tail(traj, plan, g, ReplanConfig(), origin=origin)
    longer, _ = _guided_tail(traj, plan, g, ReplanConfig(), origin=origin, ray_hold=2.0)
    greville = traj.t0 + (np.arange(traj.n_ctrl) - 2.0) * traj.dt
    late = (greville > 2.2) & (greville < 3.6)
    if held:
        want = 1.2 - 0.2 * greville[late]                 # the ray abreast of the course, whole
        np.testing.assert_allclose(longer.ctrl[late, 1], want, atol=0.02)
        assert np.all(base.ctrl[late, 1] < want - 0.1)    # faded without the hold
    elif origin_y > 0:
        np.testing.assert_allclose(longer.ctrl[late], traj.ctrl[late], atol=0.01)
    else:
        np.testing.assert_allclose(longer.ctrl, base.ctrl, atol=1e-12)
    np.testing.assert_allclose(longer.ctrl[greville > 3.65 + 1.5], traj.ctrl[greville > 3.65 + 1.5], atol=1e-12)
    with pytest.raises(ValueError, match="tail_ray_hold_s"):
        ReplanConfig(tail_ray_hold_s=-1.0)


@pytest.mark.parametrize("gate, aim, cfg, want", [
    ((12.0, 0.0), (12.0, 2.0), dict(moved_gate=3.0), 3.0),      # passed 1.97 m off: the course passes it at 3 s
    ((12.0, 0.0), (12.0, 2.0), dict(), None),                   # off by default
    ((12.0, 0.0), (12.0, 2.0), dict(moved_gate=1.5), None),     # farther off than moved_gate
    ((12.0, 0.0), (12.0, 0.5), dict(moved_gate=3.0), None),     # within unmapped_miss: a gate of the map
    ((3.0, 0.0), (3.0, 1.5), dict(moved_gate=3.0), None),       # nearer than moved_gate_depth (4 m)
    ((12.0, 3.5), (12.0, 5.5), dict(moved_gate=3.0), None),     # a gate the course does not pass
    ((3.6, -1.2), (1.0, 0.0), dict(moved_gate=3.0, moved_gate_depth=3.5), 1.0),   # passed before the point: t_hg
])
def test_a_click_aims_at_a_moved_gate_when_its_ray_passes_a_gate_of_the_course_a_little_off(gate, aim, cfg, want):
    """The straight course (4 m/s along +x, t_hg 1 s) and a prior gate on or beside it; the
    click's ray from the camera at the start towards ``aim``, its point 4 m out.
    ``_moved_gate_time`` is when the course passes the gate the ray aims at, moved."""
    from services.planner.optimizer import _moved_gate_time

    traj, plan = _straight_course()
    origin = np.array([0.0, 0.0, 1.5])
    d = np.array([aim[0], aim[1], 0.0]) / np.hypot(*aim)
    t = _moved_gate_time(traj, plan, origin + 4.0 * d, origin, np.array([[gate[0], gate[1], 1.5]]),
                         ReplanConfig(**cfg))
    assert t == (None if want is None else pytest.approx(want, abs=0.03))


def test_the_guided_tail_follows_the_ray_out_to_a_moved_gate_and_holds_there():
    """The ray from (0, 0) towards (12, 2) and its point 4 m out (0.66 m beside the course):
    aimed at a moved gate the course passes at 3 s, the shift after t_hg is the ray's offset
    abreast of the course (2/12 of x = 0.67 t) out to 3 s, beyond the point's, and 2 m from then
    on; at most moved_gate_shift.  Without the gate it never exceeds the point's offset."""
    traj, plan = _straight_course()
    origin = np.array([0.0, 0.0, 1.5])
    d = np.array([12.0, 2.0, 0.0]) / np.hypot(12.0, 2.0)
    g = origin + 4.0 * d
    times = np.array([0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.5])
    cfg = ReplanConfig(moved_gate=3.0)
    off, t_meet = _tail_offsets(traj, plan, g, origin, times, cfg, moved_gate_t=3.0)
    assert t_meet == 3.0
    np.testing.assert_allclose(off[:, [0, 2]], 0.0, atol=0.02)
    want = np.where(times <= 1.0, g[1], 2.0 / 3.0 * np.minimum(times, 3.0))
    np.testing.assert_allclose(off[:, 1], want, atol=0.02)
    capped, _ = _tail_offsets(traj, plan, g, origin, times, replace(cfg, moved_gate_shift=1.5), moved_gate_t=3.0)
    np.testing.assert_allclose(capped[:, 1], np.minimum(want, 1.5), atol=0.02)
    plain, _ = _tail_offsets(traj, plan, g, origin, times, cfg)
    np.testing.assert_allclose(plain[:, 1], g[1], atol=0.02)


def test_a_click_aims_off_the_map_when_its_ray_passes_no_prior_gate_ahead_closely():
    from services.planner.optimizer import _aims_off_the_map

    origin, point = np.zeros(3), np.array([4.0, 0.0, 0.0])           # the ray along +x
    gates = np.array([[10.0, 0.5, 0.0], [-5.0, 0.0, 0.0]])         # 0.5 m beside it; one behind
    assert not _aims_off_the_map(point, origin, gates, 1.0)
    assert _aims_off_the_map(point, origin, gates + [0.0, 1.0, 0.0], 1.0)   # 1.5 m beside
    assert _aims_off_the_map(point, origin, gates[1:], 1.0)          # only behind the camera
    assert not _aims_off_the_map(point, origin, np.zeros((0, 3)), 1.0)      # no map, no telling
    assert not _aims_off_the_map(origin, origin, gates + [0.0, 1.0, 0.0], 1.0)   # no ray


def test_a_click_on_a_rotated_gate_keeps_the_course_through_its_centre(empty_field):
    """Gate 7 of the changed soccer field is rotated in place: the prior course still runs
    through its centre.  Clicks on that centre from the curve before it put the guidance
    point beside the course; carrying the point's offset past it moved the course's crossing
    of the gate 0.7-1.3 m off the centre (half the opening less the radius: 0.6 m).  The
    tail that follows the click's ray (its origin: the camera) keeps it near the centre."""
    prior, changed = load_scenario("soccer_field"), load_scenario("soccer_field_changed")
    ref = build_reference(prior, total_time_s=35.0).refine(4)
    gate = changed.gates[6]
    t = np.linspace(ref.t0, ref.t_end, 40001)
    t_cross = float(t[np.argmin(np.linalg.norm(ref(t) - gate.center, axis=1))])
    results = {}
    for follow in (False, True):
        traj = ref
        t_now = t_cross - 2.0
        p = traj(t_now)
        g = p + float(np.linalg.norm(traj(t_now, 1))) * (gate.center - p) / np.linalg.norm(gate.center - p)
        res = replan(traj, ref, empty_field, t_now, "htp", g, ReplanConfig(tail_follows_ray=follow),
                     guidance_origin=p)
        assert res.ok, res.message
        results[follow] = _gate_crossing(res.trajectory, gate, t_now, t_now + 4.0)
    half = 0.5 * gate.inner[0] - 0.2
    assert np.max(np.abs(results[False])) > half, results
    assert np.max(np.abs(results[True])) < 0.5 * half, results


@pytest.mark.parametrize("origin, aim, gate, expect", [
    # clicked from 2 m beside the course at x = 0 on the gate at x = 8 m the course runs through:
    # the point (4 m along the ray) lies 1 m beside the course; the guidance is the course at t_hg
    ((0, 2), (8, 0), (8, 0), (4, 0)),
    ((0, 2), (8, 0.2), (8, 0.2), (4, 0.2)),    # the gate 0.2 m beside the course: that much moved
    ((0, 1), (2, 0), (2, 0), (4, 0)),          # a gate 2.2 m ahead, the point cut 4 m out, past it
    ((0, 2), (8, 1.5), (8, 0), None),          # a moved gate: the ray passes the prior one 1.5 m off
    ((0, 2), (8, -1), (8, -1), None),          # the course 1 m from the gate: a course of its own
    ((2, 1), (4, 2), (0, 0), None),            # the gate on the ray's line, behind the camera
])
def test_a_click_on_a_gate_the_course_runs_through_guides_the_course_not_the_straight_line(
        origin, aim, gate, expect):
    """``_on_gate_guidance``: a click whose ray passes a prior map's gate ahead of the camera, on
    a course that runs through it, becomes the course at t_hg moved by the ray's miss there."""
    traj, plan = _straight_course()
    o, a = np.array([*origin, 1.5]), np.array([*aim, 1.5])
    g = o + 4.0 * (a - o) / np.linalg.norm(a - o)
    got = _on_gate_guidance(traj, plan, g, o, np.array([[*gate, 1.5]]), ReplanConfig(on_gate=0.4))
    if expect is None:
        assert got is None
    else:
        np.testing.assert_allclose(got, [*expect, 1.5], atol=0.02)
    assert _on_gate_guidance(traj, plan, g, o, np.zeros((0, 3)), ReplanConfig(on_gate=0.4)) is None


@pytest.mark.parametrize("origin_y, gate_x, along, settings, expect", [
    (0.6, 8.0, 4.0, {}, None),                           # 0.3 m beside, 4 deg off the course: kept
    (0.6, 8.0, 4.0, {"on_gate_angle": 0.0}, (4, 0)),     # off: re-cut as every other
    (0.6, 8.0, 4.0, {"on_gate_keep": 0.2}, (4, 0)),      # more than on_gate_keep beside: re-cut
    (2.0, 8.0, 4.0, {"on_gate_angle": 30.0}, (4, 0)),    # 1 m beside (a corner cut, not a sidestep)
    (1.2, 3.0, 1.5, {}, (4, 0)),                         # 0.64 m beside, but 22 deg off: re-cut
    (0.6, 2.0, 4.0, {}, (4, 0)),                         # the point past the gate: re-cut
    (0.6, 5.0, 4.0, {}, (4, 0)),                         # 1 m short of it (< on_gate_room): a click on the gate
    (0.6, 5.0, 4.0, {"on_gate_room": 0.5}, None),        # ... unless the room asked for is less
])
def test_a_sidestep_short_of_a_gate_the_straight_line_reaches_like_the_course_is_kept(
        origin_y, gate_x, along, settings, expect):
    """``on_gate_angle`` / ``on_gate_keep`` / ``on_gate_room``: a point well short of the gate, a
    little beside a course that comes into the gate as the click's ray does, is what the person
    meant (beside something the map does not have yet); a steeper ray, a larger offset, a point
    near the gate or past it is re-cut onto the course."""
    traj, plan = _straight_course()
    o, a = np.array([0.0, origin_y, 1.5]), np.array([gate_x, 0.0, 1.5])
    g = o + along * (a - o) / np.linalg.norm(a - o)
    got = _on_gate_guidance(traj, plan, g, o, a[None], ReplanConfig(**{"on_gate": 0.4, "on_gate_angle": 20.0, **settings}))
    if expect is None:
        assert got is None
    else:
        np.testing.assert_allclose(got, [*expect, 1.5], atol=0.02)


def test_a_click_beside_a_pole_the_map_does_not_have_yet_keeps_the_drone_off_it(empty_field):
    """The pole 2.4 m before gate 3 of the changed soccer field, on the course: clicked from
    afar the person aims through the gate's opening beside it, the ray 0.3 m off the gate's
    centre and 0.64 m off the pole's.  The field has no pole yet (it is sensed 2.5 m ahead,
    0.4 s at 6 m/s).  Re-cut onto the course, the replan runs through the pole; kept, it
    passes it by more than the vehicle's 0.2 m radius."""
    drop, pole = 1.5, np.array([6.0, -1.5])
    x = 4.0 * 0.2 * (np.arange(40) - 2.0)
    traj = UniformBSpline(0.0, 0.2, np.column_stack([x, -drop * smoothstep(x / 6.0), np.full(40, 1.5)]))
    gate = np.array([8.4, -drop, 1.5])
    o, aim = traj(0.0), gate + [0.0, 0.3, 0.0]
    g = o + 4.0 * (aim - o) / np.linalg.norm(aim - o)
    t = np.linspace(0.0, 6.0, 6001)

    def clearance(result):
        p = result.trajectory(t)
        return float(np.min(np.hypot(p[:, 0] - pole[0], p[:, 1] - pole[1])) - 0.35)

    kept, recut = (replan(traj, traj, empty_field, 0.0, "htp", g, config, guidance_origin=o, gates=gate[None])
                   for config in (ReplanConfig(), ReplanConfig(on_gate_angle=0.0)))     # the defaults keep it
    assert kept.ok and recut.ok
    np.testing.assert_allclose(kept.guidance, g)
    assert np.linalg.norm(recut.guidance - g) > 0.2
    assert clearance(recut) < 0.0 and clearance(kept) > 0.2, (clearance(recut), clearance(kept))
    assert ReplanConfig().on_gate_angle == 20.0 and ReplanConfig().on_gate_keep == 0.75    # the defaults: on


def test_a_click_on_a_rotated_gate_from_the_curve_before_it_keeps_the_courses_approach(empty_field):
    """Gate 6 of the changed soccer field is rotated in place, 40 deg against the course's
    crossing.  A click on its centre 2 s before it, from the curve after gate 5, puts the point
    (speed x 1 s on the ray) inside the curve: pulled there, the course comes at the gate along
    the straight line from the curve, steeper than the reference's approach; with the prior
    map's gates the click guides the course through the gate instead, and the approach stays
    the reference's."""
    prior, changed = load_scenario("soccer_field"), load_scenario("soccer_field_changed")
    ref = build_reference(prior, total_time_s=35.0).refine(4)
    gate = changed.gates[5]
    gates = np.array([g.center for g in prior.gates])
    t = np.linspace(ref.t0, ref.t_end, 40001)
    t_cross = float(t[np.argmin(np.linalg.norm(ref(t) - gate.center, axis=1))])
    t_now = t_cross - 2.0
    p = ref(t_now)
    g = p + float(np.linalg.norm(ref(t_now, 1))) * (gate.center - p) / np.linalg.norm(gate.center - p)

    def approach(traj):
        """Angle (deg) between the course and the gate's normal 0.5 s before it crosses."""
        tt = np.linspace(t_now, t_now + 3.0, 30001)
        k = int(np.argmin(np.linalg.norm(traj(tt) - gate.center, axis=1)))
        v = traj(tt[k] - 0.5, 1)
        return float(np.degrees(np.arccos(abs(v @ gate.normal) / np.linalg.norm(v))))

    straight = replan(ref, ref, empty_field, t_now, "htp", g, ReplanConfig(), guidance_origin=p)
    on_gate = replan(ref, ref, empty_field, t_now, "htp", g, ReplanConfig(on_gate=0.4), guidance_origin=p,
                     gates=gates)
    assert straight.ok and on_gate.ok
    assert approach(on_gate.trajectory) < approach(ref) + 3.0
    assert approach(straight.trajectory) > approach(on_gate.trajectory) + 5.0, (
        approach(straight.trajectory), approach(on_gate.trajectory))
    gap = np.linalg.norm(on_gate.trajectory(on_gate.t_guidance) - ref(on_gate.t_guidance))
    assert gap < 0.15 < np.linalg.norm(g - ref(straight.t_guidance))
    np.testing.assert_allclose(straight.guidance, g)                 # the point L_hg pulled to
    assert np.linalg.norm(on_gate.guidance - ref(on_gate.t_guidance)) < 0.4
    for bad in (np.array([[0.0, 0.0]]), np.array([[np.nan, 0.0, 0.0]])):
        with pytest.raises(ValueError, match="gates"):
            replan(ref, ref, empty_field, t_now, "htp", g, ReplanConfig(on_gate=0.4), guidance_origin=p, gates=bad)


def test_a_moved_gate_clicked_from_afar_is_reached_further_with_the_ray_hold(moved_gate, empty_field):
    """Gate 9 of the changed soccer field is moved 2.5 m.  Clicked on its new centre from 12 m,
    2.6 s before the course crosses its plane, the point (speed x 1 s on the ray) lies beside
    the course right ahead of the vehicle and the guided tail's shift had faded out before the
    gate; held while the ray still comes back towards the course (``tail_ray_hold_s``) the
    crossing moves towards the gate.  Only for a click aimed off the prior map: with a gate of
    the map on the ray (the changed map's centres passed as if prior) nothing is held."""
    ref, gate, t_cross = moved_gate
    prior, changed = load_scenario("soccer_field"), load_scenario("soccer_field_changed")
    t_now = t_cross - 2.6
    p = ref(t_now)
    g = p + float(np.linalg.norm(ref(t_now, 1))) * (gate.center - p) / np.linalg.norm(gate.center - p)

    def miss(traj):
        """How far beside the gate's centre (m, along its width) the course crosses its plane."""
        return abs(float(_gate_crossing(traj, gate, t_now, t_now + 4.0)[0]))

    prior_gates = np.array([gt.center for gt in prior.gates])
    run = dict(guidance_origin=p)
    plain = replan(ref, ref, empty_field, t_now, "htp", g, ReplanConfig(tail_ray_hold_s=0.0), gates=prior_gates, **run)
    held = replan(ref, ref, empty_field, t_now, "htp", g, ReplanConfig(tail_ray_hold_s=2.0), gates=prior_gates, **run)
    mapped = replan(ref, ref, empty_field, t_now, "htp", g, ReplanConfig(tail_ray_hold_s=2.0),
                    gates=np.array([gt.center for gt in changed.gates]), **run)
    assert ReplanConfig().tail_ray_hold_s == 2.0 and ReplanConfig().on_gate == 0.4    # the defaults
    assert plain.ok and held.ok and mapped.ok
    assert miss(ref) > 2.0
    assert miss(held.trajectory) < miss(plain.trajectory) - 0.5, (miss(plain.trajectory), miss(held.trajectory))
    assert miss(mapped.trajectory) == pytest.approx(miss(plain.trajectory), abs=1e-6)


def test_a_moved_gate_clicked_from_afar_is_reached_in_one_click_when_read_as_moved(moved_gate, empty_field):
    """The same click on gate 9's new centre from 12 m: held, the shift is the point's (1 m at
    most) and the course still crosses the gate's plane outside the opening; read as aimed at
    the prior gate moved (``moved_gate``), the shift follows the ray out to the gate and the
    crossing comes inside the opening (less the vehicle's 0.2 m radius)."""
    ref, gate, t_cross = moved_gate
    prior = load_scenario("soccer_field")
    t_now = t_cross - 2.6
    p = ref(t_now)
    g = p + float(np.linalg.norm(ref(t_now, 1))) * (gate.center - p) / np.linalg.norm(gate.center - p)
    prior_gates = np.array([gt.center for gt in prior.gates])
    half = 0.5 * gate.inner[0] - 0.2
    crossing = {}
    for cfg in (ReplanConfig(), ReplanConfig(moved_gate=3.0)):
        res = replan(ref, ref, empty_field, t_now, "htp", g, cfg, gates=prior_gates, guidance_origin=p)
        assert res.ok, res.message
        crossing[cfg.moved_gate] = _gate_crossing(res.trajectory, gate, t_now, t_now + 4.0)
    assert crossing[0.0] is not None and np.max(np.abs(crossing[0.0])) > half, crossing
    assert crossing[3.0] is not None and np.max(np.abs(crossing[3.0])) <= half, crossing


def test_ray_targets_lie_on_the_ray_at_their_share_of_the_way_from_the_start():
    origin, g = np.array([0.0, 0.0, 1.0]), np.array([8.0, 6.0, 1.0])       # a 10 m ray
    start = np.array([3.2, 2.4, 1.0]) + np.array([-0.6, 0.8, 0.0])        # 4 m along it, 1 m beside
    u, pts = _ray_targets(start, g, origin, 4, 0.5)
    np.testing.assert_allclose(u, [0.5, 0.625, 0.75, 0.875])
    along = (pts - origin) @ np.array([0.8, 0.6, 0.0])
    np.testing.assert_allclose(along, 4.0 + u * 6.0)
    np.testing.assert_allclose(pts, origin + along[:, None] * np.array([0.8, 0.6, 0.0]), atol=1e-12)
    for past in (g, g + np.array([0.8, 0.6, 0.0])):      # level with the point, or beyond it
        u, pts = _ray_targets(past, g, origin, 4, 0.5)
        assert u.shape == (0,) and pts.shape == (0, 3)
    assert _ray_targets(start, origin, origin, 4, 0.5)[0].shape == (0,)   # no ray


def test_the_ray_approach_crosses_a_gate_before_the_guidance_point_on_the_ray(empty_field):
    """The vehicle flies +x at 4 m/s; a gate 1 m to its left 4 m ahead is clicked from right
    here, and the point (cut further out on the ray) lies 3 m beyond the gate.  L_hg
    alone bends the course late: it crosses x = 4 m well short of the ray, towards the old
    course.  The ray approach puts the crossing on the ray; the guidance point itself is
    reached as before, and without the origin the weight changes nothing.  The gate stood 2 m
    further left in the prior map (the click aims off it: ``ray_off_map``); a click on a gate
    where the prior map has it keeps the plain approach, as does one with no map to tell."""
    traj, _ = _straight_course()
    t_now = 0.05
    origin = traj(t_now)
    gate = origin + np.array([4.0, 1.0, 0.0])
    g = gate + 3.0 * (gate - origin) / np.linalg.norm(gate - origin)

    def crossing(res):
        t = np.linspace(t_now, t_now + 2.0, 20001)
        p = res.trajectory(t)
        return p[np.argmin(np.abs(p[:, 0] - gate[0]))]

    prior = (gate + np.array([0.0, 2.0, 0.0]))[None, :]
    point_only = ReplanConfig(ray_weight=0.0)
    plain = replan(traj, traj, empty_field, t_now, "htp", g, point_only, guidance_origin=origin, gates=prior)
    ray = replan(traj, traj, empty_field, t_now, "htp", g, ReplanConfig(ray_off_map=False), guidance_origin=origin,
                 gates=prior)
    no_origin = replan(traj, traj, empty_field, t_now, "htp", g, ReplanConfig(), gates=prior)
    off_map = ReplanConfig()                       # the default: 0.3, for clicks aimed off the prior map
    assert off_map.ray_weight == 0.3 and off_map.ray_off_map
    off = replan(traj, traj, empty_field, t_now, "htp", g, off_map, guidance_origin=origin, gates=prior)
    np.testing.assert_allclose(off.trajectory.ctrl, ray.trajectory.ctrl)
    for on_map in (gate[None, :], None):
        kept = replan(traj, traj, empty_field, t_now, "htp", g, off_map, guidance_origin=origin, gates=on_map)
        np.testing.assert_allclose(kept.trajectory.ctrl, replan(traj, traj, empty_field, t_now, "htp", g, point_only,
                                                                guidance_origin=origin, gates=on_map).trajectory.ctrl)
    everywhere = replan(traj, traj, empty_field, t_now, "htp", g, ReplanConfig(ray_off_map=False),
                        guidance_origin=origin, gates=gate[None, :])
    assert abs(crossing(everywhere)[1] - gate[1]) < 0.15
    # a prior gate 0.5 m beside the clicked one: the ray (14 deg off the course's +x) passes it
    # within unmapped_miss, so it is on the map -- followed only with ray_gate_angle above 14 deg
    beside = (gate + np.array([0.0, 0.5, 0.0]))[None, :]
    for angle, follows in ((20.0, True), (10.0, False)):
        res = replan(traj, traj, empty_field, t_now, "htp", g, replace(off_map, ray_gate_angle=angle),
                     guidance_origin=origin, gates=beside)
        assert bool(abs(crossing(res)[1] - gate[1]) < 0.15) is follows, angle
    assert plain.ok and ray.ok and no_origin.ok
    miss_plain, miss_ray = (abs(crossing(r)[1] - gate[1]) for r in (plain, ray))
    assert miss_plain > 0.25, miss_plain
    assert miss_ray < min(0.15, 0.4 * miss_plain), (miss_ray, miss_plain)
    for res in (plain, ray):
        assert np.linalg.norm(res.trajectory(res.t_guidance) - g) < 0.3
    neither = replan(traj, traj, empty_field, t_now, "htp", g, point_only, gates=prior)
    np.testing.assert_allclose(no_origin.trajectory.ctrl, neither.trajectory.ctrl)
    assert ray.costs["hg"] > 0.0


def _clear(points):
    """A field with every surface 5 m away."""
    return np.full(len(points), 5.0), np.zeros((len(points), 3))


@pytest.mark.parametrize("gate_x, aim_y, cfg, passed", [
    (2.8, 2.5, {}, True),             # 0.25 s to the gate; the ray passes it 1 m off: aimed past it
    (2.8, 0.3, {}, False),            # the ray through the gate's opening: aimed at it
    (4.0, 2.5, {}, False),            # 0.55 s to the gate: time to turn before it
    (2.8, 2.5, {"pass_gate_s": 0.0}, False),       # off
    (2.8, 2.5, {"pass_gate_miss": 1.5}, False),     # the ray within the (wider) miss
])
def test_a_click_aimed_past_the_gate_being_passed_replans_after_it(gate_x, aim_y, cfg, passed):
    """``_past_the_gate``: the course (+x at 4 m/s, at x = 1.8 m at t_now = 0.45 s) passes a
    prior gate on its line; the click was made on the frame of 0.4 s before (the camera at
    x = 0.2 m), at a point 6 m ahead of it and ``aim_y`` m to the side.  Aimed past a gate
    0.25 s away, the replan starts 0.1 s after the course passes its centre; aimed through it,
    with the gate further ahead, or with the check off, at t_now."""
    traj, _ = _straight_course()
    t_now = 0.45
    origin = traj(0.05)
    gates = np.array([[gate_x, 0.0, 1.5], [12.0, 4.0, 1.5]])
    g = origin + np.array([6.0, aim_y, 0.0])
    config = replace(ReplanConfig(pass_gate_s=0.35), **cfg)
    t_start, gate = _past_the_gate(traj, _clear, t_now, g, origin, gates, config, 0.35)
    if passed:
        assert gate == 0
        assert t_start == pytest.approx(gate_x / 4.0 + 0.1, abs=0.01)
    else:
        assert (t_start, gate) == (t_now, None)


@pytest.mark.parametrize("surface_x, waits", [(2.0, False), (3.5, False), (5.0, True)])
def test_a_click_aimed_past_the_gate_waits_only_while_the_course_is_clear(surface_x, waits):
    """Surfaces within the hard check's 0.35 m of the course from x = ``surface_x`` on: before
    the gate, or just after it (within pass_gate_s of the deferred start at x = 3.2 m: a rotated
    gate's far bar), the replan starts at once; 2.2 m past the gate, it still waits."""
    traj, _ = _straight_course()
    origin = traj(0.05)
    gates = np.array([[2.8, 0.0, 1.5]])
    g = origin + np.array([6.0, 2.5, 0.0])

    def field(points):
        return np.where(points[:, 0] >= surface_x, 0.2, 5.0), np.zeros((len(points), 3))

    got = _past_the_gate(traj, field, 0.45, g, origin, gates, ReplanConfig(pass_gate_s=0.35), 0.35)
    assert (got[1] == 0) is waits, got


def test_a_click_aimed_past_the_gate_replans_at_once_without_room_after_it():
    """No replan fits after the gate before the trajectory's end: the replan starts at t_now."""
    traj, _ = _straight_course()
    config = ReplanConfig(pass_gate_s=0.35)
    last_s = traj.n_ctrl - 1 - min(config.start_continuity, traj.degree - 1) - config.min_free
    late = traj.t0 + (last_s - 0.5) * traj.dt      # the last knot a replan may start at is just ahead
    p, back = traj(late), traj(late - 0.4)
    gate = p[None, :] + [1.0, 0.0, 0.0]             # 0.25 s ahead
    assert _past_the_gate(traj, _clear, late, back + [6.0, 2.5, 0.0], back, gate, config, 0.35) == (late, None)
    early = traj.t0 + 4.5 * traj.dt
    p, back = traj(early), traj(early - 0.4)
    assert _past_the_gate(traj, _clear, early, back + [6.0, 2.5, 0.0], back, p[None, :] + [1.0, 0.0, 0.0], config,
                          0.35)[1] == 0


def test_the_replan_for_a_click_past_the_gate_leaves_the_passage_as_it_was(empty_field):
    """Through ``replan``: the course passes a gate 0.25 s ahead and the click aims past it.
    With ``pass_gate_s`` the trajectory is the old one until after the gate (the result says
    which gate it waited for) and turns towards the point after it; without, it leaves the
    course before the gate."""
    traj, _ = _straight_course()
    t_now = 0.45
    origin = traj(0.05)
    gates = np.array([[2.8, 0.0, 1.5]])
    g = origin + np.array([6.0, 2.5, 0.0])
    at_once = replan(traj, traj, empty_field, t_now, "htp", g, ReplanConfig(), guidance_origin=origin, gates=gates)
    after = replan(traj, traj, empty_field, t_now, "htp", g, ReplanConfig(pass_gate_s=0.35),
                   guidance_origin=origin, gates=gates)
    assert at_once.ok and after.ok and at_once.passed_gate is None and after.passed_gate == 0
    assert after.message.startswith("the click aims past prior gate 1") and at_once.message == ""
    t_pass = 0.7
    assert after.t_start >= t_pass + 0.1 > at_once.t_start
    before = np.linspace(t_now, t_pass + 0.1, 50)
    np.testing.assert_allclose(after.trajectory(before), traj(before), atol=1e-9)
    assert abs(float(at_once.trajectory(t_pass + 0.2)[1])) > 0.02 > abs(float(after.trajectory(t_pass + 0.2)[1]))
    # both turn towards the point, 2.5 m to the side 1.1 s on: about 1 m of the way (1.47 m at once)
    assert float(after.trajectory(after.t_guidance)[1]) > 0.9
    assert float(at_once.trajectory(at_once.t_guidance)[1]) > float(after.trajectory(after.t_guidance)[1])


def test_a_replan_past_the_gate_does_not_wait_when_the_course_has_something_to_avoid(pole_field):
    """A pole 1 m after the gate, 0.1 m beside the course -- within pass_gate_s of the start the
    deferral would take: the replan (an obstacle replan with the click's guidance still in
    force, or the click's own) starts at once, to clear it."""
    from types import SimpleNamespace

    traj, _ = _straight_course()
    t_now = 0.45
    origin = traj(0.05)
    gates = np.array([[2.8, 0.0, 1.5]])
    g = origin + np.array([6.0, 2.5, 0.0])
    pole = SimpleNamespace(center=np.array([3.8, 0.35, 1.5]), radius=0.25)
    res = replan(traj, traj, pole_field(pole), t_now, "htp", g, ReplanConfig(pass_gate_s=0.35),
                 guidance_origin=origin, gates=gates)
    assert res.passed_gate is None and res.t_start < 0.7


def test_a_replan_that_starts_inside_the_margin_must_come_no_closer_than_its_start(pole_field):
    """The vehicle at t_s is 0.30 m from a pole (inside epsilon + margin + bias, 0.375 m) and
    flies past it on a course that keeps that distance or opens it: no replan can clear the
    full margin from that start (it is given), so the check asks for no closer than the
    start -- and still fails a course that runs nearer the pole than that."""
    from types import SimpleNamespace

    traj, _ = _straight_course()                   # +x at 4 m/s, y = 0; t_s = 0.2 s at x = 0.8 m
    t_now = 0.15
    level = SimpleNamespace(center=np.array([0.8, 0.6, 1.5]), radius=0.3)     # abreast of t_s
    res = replan(traj, traj, pole_field(level), t_now, "non_hg", None, ReplanConfig(max_retries=0))
    assert res.ok, res.message
    assert res.min_clearance >= 0.3 - 0.01
    ahead = SimpleNamespace(center=np.array([1.1, 0.5, 1.5]), radius=0.3)     # the course runs 0.2 m off it
    field = pole_field(ahead)
    start = float(field.query(traj(0.2)[None])[0][0])
    assert 0.25 < start < 0.375
    res = replan(traj, traj, field, t_now, "non_hg", None, ReplanConfig(max_retries=0, fallback=False,
                                                                        detour_start=False, maxeval=1))
    assert res.status is ReplanStatus.INFEASIBLE and f"its start's {start:.3f} m" in res.message


def test_a_shifted_course_that_does_not_clear_is_replanned_unshifted(course, pole_field):
    """A pole 1 m beside the reference (which clears it) and a click 1 m to that side
    before it: the course shifted by the click runs into the pole.  The only attempt of a
    replan without retries flies that shifted problem and fails the check; with retries the
    next attempt replans the unshifted course and clears the pole."""
    from dataclasses import replace

    sc, ref, _, pole, t_pole = course
    v = ref(t_pole, 1)
    lateral = np.array([-v[1], v[0], 0.0]) / np.linalg.norm(v[:2])
    beside = replace(pole, center=np.asarray(pole.center, float) + 1.0 * lateral, radius=0.45)
    edf = pole_field(beside)
    t_now = t_pole - 2.0
    assert clearance(ref, edf, t_now, t_pole + 1.5) > EPS + 0.25         # the course ahead is clear
    guidance = ref(t_pole - 0.8) + 1.0 * lateral
    once = replan(ref, ref, edf, t_now, "htp", guidance, ReplanConfig(max_retries=0))
    assert not once.ok
    res = replan(ref, ref, edf, t_now, "htp", guidance)
    assert res.ok and res.attempts >= 2, res.message
    assert clearance(res.trajectory, edf, ref.t0, ref.t_end) >= EPS


@pytest.mark.parametrize("box", [0.1, 0.2])
def test_a_feasible_box_narrower_than_a_detour_step_still_replans(course, box):
    """The detour start tries offsets in 0.25 m steps; a smaller box tries the box itself
    (it used to fail with an empty reshape)."""
    sc, ref, edf, pole, t_pole = course
    res = replan(ref, ref, edf, t_pole - 2.0, "non_hg", None, ReplanConfig(box=box, max_retries=0))
    assert res.status in (ReplanStatus.OK, ReplanStatus.INFEASIBLE), res.message
    moved = np.abs(res.trajectory.ctrl - ref.ctrl).max() if res.trajectory is not None else 0.0
    assert moved <= box + 1e-6   # never beyond the feasible domain


def test_a_world_box_keeps_a_replan_off_the_floor_it_cannot_see(course, empty_field):
    # a guidance point 0.5 m below the floor (the field knows nothing there): unbounded, the
    # span dives under z = 0.3; with the world box every moved control point, and so the
    # whole trajectory (convex hull), keeps epsilon + check_margin above the floor
    sc, ref, _, pole, t_pole = course
    t_now = t_pole - 3.0
    below = ref(t_now + 1.2) * [1.0, 1.0, 0.0] + [0.0, 0.0, -0.5]
    free = replan(ref, ref, empty_field, t_now, "htp", below, ReplanConfig())
    world = ((0.0, 0.0, 0.0), tuple(sc.world_size))
    boxed = replan(ref, ref, empty_field, t_now, "htp", below, ReplanConfig(world_box=world))
    assert free.ok and boxed.ok
    t = np.linspace(t_now, ref.t_end, 3000)
    assert free.trajectory(t)[:, 2].min() < 0.3
    floor = ReplanConfig().epsilon + ReplanConfig().check_margin
    a, b = boxed.segment
    assert boxed.trajectory.ctrl[a:b + 1, 2].min() >= floor - 1e-9
    assert boxed.trajectory(t)[:, 2].min() >= floor - 1e-9


def test_a_control_point_already_outside_the_world_box_may_stay_but_not_go_further(course, empty_field):
    from services.planner.optimizer import _solve

    sc, ref, _, pole, t_pole = course
    cfg = ReplanConfig(world_box=((0.0, 0.0, 0.0), tuple(sc.world_size)))
    inner = cfg.inner_world()
    np.testing.assert_allclose(inner[0], [0.35, 0.35, 0.35])
    np.testing.assert_allclose(inner[1], np.asarray(sc.world_size) - 0.35)
    with pytest.raises(ValueError):
        ReplanConfig(world_box=((0.0, 0.0, 0.0), (1.0, -1.0, 1.0)))
    with pytest.raises(ValueError):
        ReplanConfig(world_box=((0.0, 0.0), (1.0, 1.0)))
    field = _FieldQuery(empty_field)
    plan = _plan_horizon(ref, field, t_pole - 3.0, None, cfg)
    problem = _build_problem(ref, ref, plan, Mode.NON_HG, None, cfg, cfg.weights)
    low = problem.x0.copy()
    low[:, 2] = 0.1                     # below the inner floor already
    problem.x0 = low
    x, _, _ = _solve(problem, field, cfg, cfg.weights, cfg.box, None, inner)
    assert np.all(x[:, 2] >= 0.1 - 1e-9)    # never further down than they were


def _guided_problem(course, empty_field, box=ReplanConfig().box):
    """A guided problem with no obstacle (guidance 1.2 m beside the course): (cfg, field, problem)."""
    sc, ref, _, pole, t_pole = course
    cfg = ReplanConfig(box=box)
    field = _FieldQuery(empty_field)
    t_now = 2.0
    v = ref(t_now + 1.2, 1)
    guidance = ref(t_now + 1.2) + 1.2 * np.array([-v[1], v[0], 0.0]) / np.linalg.norm(v[:2])
    plan = _plan_horizon(ref, field, t_now, guidance, cfg)
    return cfg, field, _build_problem(ref, ref, plan, Mode.HTP, guidance, cfg, cfg.weights)


def test_the_quadratic_start_is_the_minimum_of_the_quadratic_terms(course, empty_field):
    from services.planner.optimizer import _quadratic, _quadratic_start

    cfg, field, problem = _guided_problem(course, empty_field, box=10.0)    # a box that does not clip
    h, b, c = _quadratic(problem, cfg.weights)
    x = _quadratic_start(problem, cfg.weights, 10.0)
    np.testing.assert_allclose(h @ x + b, 0.0, atol=1e-8 * np.abs(b).max())    # stationary
    f = lambda xm: float(np.sum(xm * (h @ xm + 2 * b)) + c)
    rng = np.random.default_rng(0)
    assert all(f(x) < f(x + 0.01 * rng.normal(size=x.shape)) for _ in range(20))   # and a minimum
    # the quadratic part is the objective's guidance + reference + smoothness terms
    terms = _Objective(problem, field, cfg, cfg.weights).terms(x.ravel())
    assert terms["hg"] > 0 and terms["col"] == 0
    assert terms["hg"] + terms["ref"] + terms["smooth"] == pytest.approx(f(x), rel=1e-9)
    # clipped to the feasible box around x0
    tight = _quadratic_start(problem, cfg.weights, 0.1)
    assert np.abs(tight - problem.x0).max() <= 0.1 + 1e-12
    assert np.abs(x - problem.x0).max() > 0.1          # the clip did act


def test_the_quadratic_start_saves_iterations_and_reaches_the_same_optimum(course, empty_field):
    sc, ref, _, pole, t_pole = course
    t_now = 2.0
    v = ref(t_now + 1.2, 1)
    guidance = ref(t_now + 1.2) + 1.2 * np.array([-v[1], v[0], 0.0]) / np.linalg.norm(v[:2])
    cold = replan(ref, ref, empty_field, t_now, "htp", guidance, ReplanConfig(quad_start=False))
    warm = replan(ref, ref, empty_field, t_now, "htp", guidance)
    assert cold.ok and warm.ok
    assert warm.iterations < 0.5 * cold.iterations
    assert warm.costs["total"] <= cold.costs["total"] * (1 + 1e-3)
    t = np.linspace(warm.t_start, warm.t_end, 500)
    assert np.abs(warm.trajectory(t) - cold.trajectory(t)).max() < 0.05     # m


def test_a_quadratic_start_on_the_obstacle_is_shifted_off_it(course):
    """Non-HG's quadratic start is the course itself, through the pole: the detour moves it."""
    from services.planner.optimizer import _detour_start, _quadratic_start

    sc, ref, edf, pole, t_pole = course
    cfg = ReplanConfig()
    field = _FieldQuery(edf, voxel_bias=True)
    plan = _plan_horizon(ref, field, t_pole - 2.0, None, cfg)
    problem = _build_problem(ref, ref, plan, Mode.NON_HG, None, cfg, cfg.weights)
    base = _quadratic_start(problem, cfg.weights, cfg.box)
    start = _detour_start(problem, field, cfg, cfg.box, None, base)
    m = problem.n_samples
    d_base = field(problem.basis[:m] @ base + problem.offset[:m])[0].min()
    d_start = field(problem.basis[:m] @ start + problem.offset[:m])[0].min()
    assert d_base < cfg.epsilon and d_start > d_base + 0.1


def test_knot_grid_samples_are_the_trajectory_at_their_times(course):
    from services.planner.optimizer import _knot_grid_samples

    sc, ref, *_ = course
    t_a, t_b = ref.t0 + 1.234, ref.t0 + 3.21
    t, (pos, vel, acc) = _knot_grid_samples(ref, t_a, t_b, 16, (0, 1, 2))
    assert t[0] <= t_a < t[1] and t[-1] >= t_b and np.allclose(np.diff(t), ref.dt / 16)
    for nu, v in enumerate((pos, vel, acc)):
        np.testing.assert_allclose(v, ref(t, nu), atol=1e-9)
    t_end, (p_end,) = _knot_grid_samples(ref, ref.t_end - 0.05, ref.t_end + 1.0, 8, (0,))
    assert t_end[-1] == pytest.approx(ref.t_end) and np.allclose(p_end[-1], ref(ref.t_end))


def test_the_guidance_time_is_the_nearest_point_or_the_arrival_by_path_length(course, empty_field):
    sc, ref, _, pole, t_pole = course
    field = _FieldQuery(empty_field)
    t_now = 2.0
    t_mark = t_now + 1.5
    v = ref(t_mark, 1)
    side = np.array([-v[1], v[0], 0.0]) / np.linalg.norm(v[:2])
    guidance = ref(t_mark) + 3.0 * side          # 3 m beside the course at t_mark
    closest = _plan_horizon(ref, field, t_now, guidance, ReplanConfig(hg_time="closest")).t_hg
    arrival = _plan_horizon(ref, field, t_now, guidance, ReplanConfig(hg_time="arrival")).t_hg
    tol = ref.dt / 16 + 1e-3
    t_grid = np.linspace(t_now, t_now + 3.0, 3001)
    nearest = t_grid[np.argmin(np.linalg.norm(ref(t_grid) - guidance, axis=1))]
    assert closest == pytest.approx(nearest, abs=tol)
    # the path length from the vehicle equals the point's distance: later than the nearest point
    length = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(ref(t_grid), axis=0), axis=1))])
    t_len = t_grid[np.searchsorted(length, np.linalg.norm(guidance - ref(t_now)))]
    assert arrival == pytest.approx(t_len, abs=tol)
    assert arrival - closest > 3 * tol
    with pytest.raises(ValueError, match="hg_time"):
        ReplanConfig(hg_time="soon")
