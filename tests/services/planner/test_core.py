"""Planner core: statuses, start time, obstacle check, automatic replans."""
import threading

import numpy as np
import pytest

from common.edf import TiledEdf
from common.reference import gate_crossings
from common.scenario import load_scenario
from services.planner.config import PlannerConfig
from services.planner.core import PlannerCore
from services.planner.optimizer import ReplanStatus


@pytest.fixture(scope="module")
def scenario():
    return load_scenario("short_course_changed")


@pytest.fixture(scope="module")
def pole_edf(scenario, pole_field):
    return pole_field(scenario.obstacles[0])


def put_vehicle_at(core, t):
    core.set_state(t, core.trajectory(t), core.trajectory(t, 1))


def test_starts_on_the_reference_through_the_prior_gates(scenario):
    core = PlannerCore(scenario)
    assert core.trajectory is core.reference
    assert core.reference.dt == pytest.approx(core.reference_coarse.dt / core.config.knot_refinement)
    for gate, c in zip(scenario.prior().gates, gate_crossings(core.reference, scenario.prior().gates)):
        assert c.passes(margin=0.5, gate=gate)
    assert core.config.replan.max_speed == scenario.vehicle["max_speed"]


def test_the_tilt_rate_limit_is_the_scenarios_vehicles_when_it_is_on(scenario):
    from dataclasses import replace

    from services.planner.optimizer import ReplanConfig

    agile = replace(scenario, vehicle={**scenario.vehicle, "max_body_rate": 9.0})
    assert PlannerCore(agile).config.replan.max_tilt_rate == 0.0          # off by default (the paper's L_fea)
    on = PlannerConfig(replan=ReplanConfig(max_free=14, max_tilt_rate=6.0))
    assert PlannerCore(scenario, on).config.replan.max_tilt_rate == 6.0
    assert PlannerCore(agile, on).config.replan.max_tilt_rate == 9.0


def test_status_no_state_then_no_map(scenario, pole_edf):
    core = PlannerCore(scenario)
    assert core.handle_replan("htp", None).status is ReplanStatus.NO_STATE
    put_vehicle_at(core, 1.0)
    assert core.handle_replan("htp", None).status is ReplanStatus.NO_MAP
    core.set_edf(TiledEdf())  # a field that holds no tile yet is no map either
    assert core.handle_replan("htp", None).status is ReplanStatus.NO_MAP
    core.set_edf(pole_edf)
    assert core.handle_replan("non_hg", None).status is ReplanStatus.OK


def test_busy_while_another_replan_runs(scenario, pole_edf):
    core = PlannerCore(scenario)
    put_vehicle_at(core, 1.0)
    core.set_edf(pole_edf)
    core._lock.acquire()
    try:
        out = {}
        worker = threading.Thread(target=lambda: out.setdefault("r", core.handle_replan("htp", None)))
        worker.start()
        worker.join(5.0)
        assert out["r"].status is ReplanStatus.BUSY
    finally:
        core._lock.release()


def test_replan_avoids_the_pole_and_starts_after_now(scenario, pole_edf, time_nearest):
    core = PlannerCore(scenario)
    core.set_edf(pole_edf)
    t_pole = time_nearest(core.reference, scenario.obstacles[0].center)
    t_now = t_pole - 2.0
    put_vehicle_at(core, t_now)
    out = core.handle_replan("non_hg", None)
    assert out.ok and out.version == 1 and core.trajectory is out.trajectory
    assert out.t_start >= t_now + core.config.min_latency_s
    d, _ = pole_edf.query(core.trajectory(np.linspace(t_now, core.trajectory.t_end, 3000)))
    assert d.min() >= core.config.replan.epsilon
    # the vehicle's upcoming state is untouched up to the replan start
    t = np.linspace(t_now, out.t_start, 50)
    np.testing.assert_allclose(core.trajectory(t), core.reference(t), atol=1e-9)


def test_a_replan_that_must_switch_at_its_knot_says_so_and_the_next_does_not_start_before_it(
        scenario, pole_edf, time_nearest):
    from dataclasses import replace

    cfg = PlannerConfig()
    core = PlannerCore(scenario, replace(cfg, replan=replace(cfg.replan, start_continuity=2)))
    core.set_edf(pole_edf)
    t_now = time_nearest(core.reference, scenario.obstacles[0].center) - 2.0
    put_vehicle_at(core, t_now)
    first = core.handle_replan("non_hg", None)
    assert first.ok and first.t_apply == first.t_start > t_now
    # the vehicle is still before that knot and on its old curve: a replan asked for at once
    # starts at the knot (or later), from the state the vehicle will have there
    put_vehicle_at(core, t_now + 0.005)
    assert core.start_time(t_now + 0.005) >= first.t_apply
    second = core.handle_replan("non_hg", None, t_request=t_now + 0.005)
    assert second.t_start >= first.t_apply
    # a trajectory applied at once (a replay, the brake) has no switch time to wait for
    core.set_trajectory(core.reference)
    assert core.start_time(t_now + 0.005) == pytest.approx(t_now + 0.005 + core.expected_latency_s())


def test_check_obstacle_sees_only_the_sensing_range(scenario, pole_edf, time_nearest):
    core = PlannerCore(scenario)
    core.set_edf(pole_edf)
    t_pole = time_nearest(core.reference, scenario.obstacles[0].center)
    speed = np.linalg.norm(core.reference(t_pole, 1))
    assert core.check_obstacle(t_pole - 1.5 / speed)       # pole 1.5 m ahead
    assert not core.check_obstacle(t_pole - 4.0 / speed)   # 4 m ahead: beyond 2.5 m
    assert not core.check_obstacle(t_pole + 2.0 / speed)   # passed


def test_from_inside_the_margin_the_obstacle_check_fires_only_when_the_course_comes_closer(scenario, pole_field):
    """Stopped or flying beside an obstacle closer than the hard check's margin, the check no
    longer fires on a course that keeps (or opens) that distance -- no replan could clear the
    margin from there -- but does on one that comes nearer."""
    from types import SimpleNamespace

    core = PlannerCore(scenario)
    t = 2.0
    p, v = core.trajectory(t), core.trajectory(t, 1)
    side = np.array([-v[1], v[0], 0.0]) / np.linalg.norm(v[:2])
    beside = SimpleNamespace(center=core.trajectory(t - 0.02) + 0.62 * side, radius=0.3)   # ~0.32 m off
    field = pole_field(beside)
    assert float(field.query(p[None])[0][0]) < 0.25 + 0.1 + 0.025          # inside the margin
    core.set_edf(field)
    assert not core.check_obstacle(t)          # the course goes on and away from it
    ahead = SimpleNamespace(center=core.trajectory(t + 0.05) + 0.55 * side, radius=0.3)
    field = pole_field(ahead)
    assert float(field.query(p[None])[0][0]) < 0.25 + 0.1 + 0.025          # inside, and nearer ahead
    core.set_edf(field)
    assert core.check_obstacle(t)


def test_auto_replan_resolves_the_obstacle(scenario, pole_edf, time_nearest):
    core = PlannerCore(scenario, PlannerConfig(sensing_range=8.0))
    core.set_edf(pole_edf)
    t_pole = time_nearest(core.reference, scenario.obstacles[0].center)
    speed = np.linalg.norm(core.reference(t_pole, 1))
    t_now = t_pole - 7.0 / speed  # pole 7 m ahead: inside the (widened) sensing range
    put_vehicle_at(core, t_now)
    out = core.auto_replan(t_now)
    assert out is not None and out.ok and out.trigger == "obstacle"
    assert not core.check_obstacle(t_now)
    assert core.auto_replan(t_now + 0.5) is None  # nothing left to avoid


def test_an_obstacle_replan_keeps_the_last_clicks_point_and_ray(scenario, pole_edf, time_nearest, monkeypatch):
    """In HTP mode an obstacle replan soon after a click steers by that click: its point and
    the camera its ray came from (optimizer.replan's guidance_origin)."""
    import services.planner.core as core_module

    seen = []
    real = core_module.replan

    def spy(*args, **kwargs):
        seen.append((args[5], args[8] if len(args) > 8 else kwargs.get("guidance_origin")))
        return real(*args, **kwargs)

    monkeypatch.setattr(core_module, "replan", spy)
    core = PlannerCore(scenario, PlannerConfig(sensing_range=8.0))
    core.set_edf(TiledEdf.from_dense(np.ones((8, 8, 8), np.float32), origin=(-100, -100, -100), d_max=1.0))
    t_pole = time_nearest(core.reference, scenario.obstacles[0].center)
    t_now = t_pole - 7.0 / np.linalg.norm(core.reference(t_pole, 1))
    put_vehicle_at(core, t_now - 0.2)
    p = core.reference(t_now - 0.2)
    point, origin = p + 4.0 * core.reference(t_now, 1) / np.linalg.norm(core.reference(t_now, 1)), p - [0.5, 0, 0]
    assert core.handle_replan("htp", point, guidance_origin=origin).ok    # a click before the pole is mapped
    core.set_edf(pole_edf)
    put_vehicle_at(core, t_now)
    out = core.auto_replan(t_now)
    assert out is not None and out.trigger == "obstacle"
    assert len(seen) == 2
    np.testing.assert_allclose(seen[1][0], point)
    np.testing.assert_allclose(seen[1][1], origin)


def test_replans_know_the_prior_maps_gates_not_the_changed_ones(monkeypatch):
    """The planner learns where gates are now from its sensing only: what optimizer.replan
    gets for ReplanConfig.on_gate is the prior map's gate centres (gate 9 of the changed
    soccer field moved 2.5 m)."""
    import services.planner.core as core_module

    seen = []
    real = core_module.replan

    def spy(*args, **kwargs):
        seen.append(kwargs.get("gates", args[9] if len(args) > 9 else None))
        return real(*args, **kwargs)

    monkeypatch.setattr(core_module, "replan", spy)
    changed = load_scenario("soccer_field_changed")
    core = PlannerCore(changed)
    core.set_edf(TiledEdf.from_dense(np.ones((8, 8, 8), np.float32), origin=(-100, -100, -100), d_max=1.0))
    put_vehicle_at(core, 5.0)
    assert core.handle_replan("htp", core.reference(6.0) + [0.0, 0.5, 0.0], guidance_origin=core.reference(5.0)).ok
    prior = np.array([g.center for g in changed.prior().gates])
    np.testing.assert_allclose(seen[0], prior)
    assert np.linalg.norm(prior[8] - changed.gates[8].center) > 2.0


def test_infeasible_keeps_the_trajectory(scenario, time_nearest):
    core = PlannerCore(scenario, PlannerConfig(replan=PlannerConfig().replan.__class__(max_retries=0, maxeval=30)))
    t_pole = time_nearest(core.reference, scenario.obstacles[0].center)
    lo, hi = core.reference(t_pole) - [4.0, 4.0, 3.0], core.reference(t_pole) + [4.0, 4.0, 3.0]
    wall = TiledEdf.from_dense(np.zeros(np.ceil((hi - lo) / 0.05).astype(int), np.float32), origin=lo, d_max=1.0)
    core.set_edf(wall)
    put_vehicle_at(core, t_pole - 2.0)
    before = core.trajectory
    out = core.handle_replan("non_hg", None)
    assert out.status is ReplanStatus.INFEASIBLE and out.trajectory is None
    assert core.trajectory is before and core.version == 0
    assert core.braking is None and core.brakes == 0     # a request never brakes: only obstacle replans do


def test_near_the_end_is_infeasible_not_an_exception(scenario, pole_edf):
    core = PlannerCore(scenario)
    core.set_edf(pole_edf)
    put_vehicle_at(core, core.reference.t_end - 0.1)
    out = core.handle_replan("htp", None)
    assert out.status is ReplanStatus.INFEASIBLE and "end" in out.message


def test_bad_requests_raise(scenario, pole_edf):
    core = PlannerCore(scenario)
    core.set_edf(pole_edf)
    put_vehicle_at(core, 1.0)
    with pytest.raises(ValueError, match="guidance"):
        core.handle_replan("htp", [np.nan, 0.0, 0.0])
    with pytest.raises(ValueError, match="outside"):
        core.handle_replan("htp", None, t_request=core.reference.t_end + 10.0)
    with pytest.raises(ValueError):
        core.handle_replan("autopilot", None)
    with pytest.raises(ValueError, match="guidance_origin"):
        core.handle_replan("htp", [5.0, 3.0, 1.5], guidance_origin=[np.inf, 0.0, 0.0])
    with pytest.raises(ValueError, match="guidance_origin"):
        core.handle_replan("htp", None, guidance_origin=[1.0, 3.0, 1.5])
    with pytest.raises(ValueError, match="set_state"):
        core.set_state(float("nan"), [0, 0, 0], [0, 0, 0])
    with pytest.raises(ValueError, match="knot_refinement"):
        PlannerConfig(knot_refinement=0)


def test_node_interface(scenario, pole_edf, time_nearest):
    """The names the planner node and the lockstep runner use."""
    from types import SimpleNamespace

    from common.edf import TileUpdate, encode_tile

    core = PlannerCore(scenario, PlannerConfig(sensing_range=8.0))
    assert core.warm_up() > 0 and core.version == 0
    t_pole = time_nearest(core.reference, scenario.obstacles[0].center)
    speed = np.linalg.norm(core.reference(t_pole, 1))
    t_now = t_pole - 7.0 / speed
    core.on_state(SimpleNamespace(t=t_now, p=core.reference(t_now), v=core.reference(t_now, 1)))
    for index in pole_edf.tile_indices:
        update = TileUpdate(index, 1, pole_edf.tile_distances(index))
        core.on_tile(encode_tile(update, pole_edf.layout, pole_edf.d_max))  # wire tiles carry the layout
    assert core.needs_replan()
    assert not core.needs_replan()  # rate-limited
    out = core.replan("htp", None, t=None)
    assert out.ok and core.trajectory is out.trajectory


def _path_distance(spline, points, n=20001):
    """Distance m of each point (M, 3) to the sampled curve of ``spline``."""
    curve = spline(np.linspace(spline.t0, spline.t_end, n))
    return np.min(np.linalg.norm(points[:, None, :] - curve[None, :, :], axis=2), axis=1)


def test_retime_a_vehicle_holding_halfway_starts_there_and_rejoins_the_reference_ahead(scenario, pole_edf):
    core = PlannerCore(scenario)
    ref0 = core.reference
    t_mid = 0.5 * (ref0.t0 + ref0.t_end)
    p = ref0(t_mid) + np.array([0.2, -0.3, 0.1])      # held a little off the course
    t_now = t_mid + 6.0                               # long after the reference passed there
    assert core.retime(t_now, p, np.zeros(3))
    traj = core.trajectory
    assert core.reference is traj and core.version == 1
    # starts at the vehicle, at rest
    assert traj.t0 <= t_now < traj.t_end
    assert np.linalg.norm(traj(t_now) - p) < 0.02
    assert np.linalg.norm(traj(t_now, 1)) < 0.05
    # within the limits all along
    x = np.linspace(t_now, traj.t_end, 6000)
    assert np.linalg.norm(traj(x, 1), axis=1).max() <= core.config.replan.max_speed
    assert np.linalg.norm(traj(x, 2), axis=1).max() <= core.config.replan.max_accel
    # moves on along the course (forwards) and, later, is the reference shifted in time
    shift = traj.t_end - ref0.t_end
    assert shift > 0
    late = np.linspace(traj.t_end - 0.5 * (ref0.t_end - t_mid), traj.t_end, 200)
    np.testing.assert_allclose(traj(late), ref0(late - shift), atol=1e-6)
    assert late[0] - shift > t_mid                    # the rejoined part lies ahead of where it held
    # in between it stays near the course (the offset fades out)
    mid = np.linspace(t_now, late[0], 300)
    assert _path_distance(ref0, traj(mid)).max() < 0.5
    # the re-timed timeline is replannable: a replan from the held state succeeds
    core.set_state(t_now, p, np.zeros(3))
    core.set_edf(pole_edf)
    out = core.handle_replan("non_hg", None)
    assert out.ok and out.t_start >= t_now


def test_retime_on_the_trajectory_changes_nothing(scenario):
    core = PlannerCore(scenario)
    t = 0.4 * core.reference.t_end
    assert not core.retime(t, core.trajectory(t), core.trajectory(t, 1))
    assert core.trajectory is core.reference and core.version == 0
    with pytest.raises(ValueError):
        core.retime(float("nan"), np.zeros(3))


def test_retime_a_moving_vehicle_keeps_its_velocity_at_the_start(scenario):
    core = PlannerCore(scenario)
    ref0 = core.reference
    t_q = 0.3 * ref0.t_end
    p, v = ref0(t_q) + np.array([0.0, 0.6, 0.0]), 0.5 * ref0(t_q, 1)   # beside the course, slower
    t_now = t_q + 3.0
    assert core.retime(t_now, p, v)
    traj = core.trajectory
    assert np.linalg.norm(traj(t_now) - p) < 0.02
    assert np.linalg.norm(traj(t_now, 1) - v) < 0.1
    x = np.linspace(t_now, traj.t_end, 6000)
    assert np.linalg.norm(traj(x, 2), axis=1).max() <= core.config.replan.max_accel


def test_a_ramp_from_a_fast_vehicle_stays_near_the_course_and_in_the_world():
    """Regression (soccer_field_changed at 6 m/s): a resume that timed out with the vehicle
    still moving at 6.7 m/s got a 26 s ramp whose velocity term carried it 18 m below the
    floor (unflyable: the planner held instead of resuming).  The velocity now fades over a
    time of its own, so the ramp's growth does not stretch it."""
    from services.planner.core import unflyable

    sc = load_scenario("soccer_field_changed").with_total_time(25.0)
    core = PlannerCore(sc)
    ref = core.reference
    tau = 17.0
    p, v = ref(tau), np.array([6.0, 0.0, -3.0])
    traj, _, t_up = core._ramp_from(tau + 0.5, p, v, 0.3, ref, tau, 1.0)
    assert unflyable(traj, sc) is None
    assert t_up - (tau + 0.5) < 10.0                                    # was 26 s
    assert np.linalg.norm(traj(tau + 0.5, 1) - v) < 0.1                 # it starts at the vehicle's velocity
    x = np.linspace(tau + 0.5, t_up, 2000)
    assert np.linalg.norm(traj(x, 2), axis=1).max() <= 1.02 * max(0.9 * core.config.replan.max_accel,
                                                                   np.linalg.norm(ref(x - x[0] + tau, 2), axis=1).max())
    # a slow vehicle (the usual resume) is unaffected: it holds and ramps onto the course
    slow, _, t_up_slow = core._ramp_from(tau + 0.5, p, np.array([0.2, 0.0, 0.0]), 0.3, ref, tau, 1.0)
    assert np.linalg.norm(slow(tau + 0.5) - p) < 0.02 and t_up_slow - (tau + 0.5) < 4.0


def test_a_replay_adopts_a_re_timed_trajectory_as_reference_and_trajectory(scenario):
    """A recording holds the flown trajectory after a re-time, not the planner's shifted
    reference: set_trajectory refuses it, adopt_retimed takes it as both."""
    flown = PlannerCore(scenario)
    ref0 = flown.reference
    t_mid = 0.5 * (ref0.t0 + ref0.t_end)
    assert flown.retime(t_mid + 4.0, ref0(t_mid), np.zeros(3))
    retimed = flown.trajectory
    core = PlannerCore(scenario)
    assert not core.shares_reference_grid(retimed)
    with pytest.raises(ValueError, match="adopt_retimed"):
        core.set_trajectory(retimed)
    core.adopt_retimed(retimed)
    assert core.reference is retimed and core.trajectory is retimed and core.version == 1
    core.set_trajectory(retimed)          # on the adopted grid now
    from common.bspline import UniformBSpline

    with pytest.raises(ValueError):
        core.adopt_retimed(UniformBSpline(retimed.t0, 2 * retimed.dt, retimed.ctrl))


def test_unflyable_names_control_points_far_outside_the_world(scenario):
    from services.planner.core import unflyable

    ref = PlannerCore(scenario).reference
    assert unflyable(ref, scenario) is None
    far = ref.ctrl.copy()
    far[7] = [-209.9, 84.4, 2.0]
    assert "1 control point(s) more than 10 m outside the world box" in unflyable(ref.replace_ctrl(0, far), scenario)
    near = ref.ctrl.copy()
    near[7] = [-9.0, 2.0, 2.0]    # outside the box, within the margin: flyable
    assert unflyable(ref.replace_ctrl(0, near), scenario) is None


def test_a_replan_result_outside_the_world_is_discarded_and_the_trajectory_stays(scenario, pole_edf,
                                                                                 time_nearest, monkeypatch):
    import dataclasses

    import services.planner.core as core_mod

    real = core_mod.replan

    def diverged(*args, **kwargs):   # an optimizer result the sim would drop (seen once in a flight)
        res = real(*args, **kwargs)
        ctrl = res.trajectory.ctrl.copy()
        ctrl[res.segment[0] + 1] += [-200.0, 80.0, 0.0]
        return dataclasses.replace(res, trajectory=res.trajectory.replace_ctrl(0, ctrl))

    monkeypatch.setattr(core_mod, "replan", diverged)
    core = PlannerCore(scenario)
    core.set_edf(pole_edf)
    put_vehicle_at(core, time_nearest(core.reference, scenario.obstacles[0].center) - 2.0)
    before = core.trajectory
    out = core.handle_replan("htp", core.reference(core.state.t + 1.5))
    assert out.status is ReplanStatus.INFEASIBLE and out.trajectory is None and out.fallback == "none"
    assert "result discarded" in out.message and "outside the world box" in out.message
    assert core.trajectory is before and core.version == 0


def test_the_request_budget_bounds_only_replans_that_answer_a_request(scenario, time_nearest, solid_slab):
    """``request_budget_ms``: a request's replan (a person waits for it) stops retrying once
    it is spent; the planner's own obstacle replans keep every attempt."""
    from dataclasses import replace

    ref = PlannerCore(scenario).reference
    pole = scenario.obstacles[0]
    t_pole = time_nearest(ref, pole.center)
    wall = solid_slab(ref(t_pole))              # no attempt clears it
    base = PlannerConfig(request_budget_ms=1e-3, brake=False)
    config = replace(base, replan=replace(base.replan, maxeval=30))
    core = PlannerCore(scenario, config)
    core.set_edf(wall)
    put_vehicle_at(core, t_pole - 1.2)          # the slab begins within the sensing range
    asked = core.handle_replan("htp", ref(t_pole) + [0.0, 1.0, 0.0])
    assert asked.status is ReplanStatus.INFEASIBLE and asked.result.attempts == 1
    assert "time budget" in asked.message
    own = core.auto_replan(t_pole - 1.2)
    assert own is not None and own.trigger == "obstacle"
    assert own.result.attempts == config.replan.max_retries + 1 and "time budget" not in own.message
    with pytest.raises(ValueError, match="request_budget_ms"):
        PlannerConfig(request_budget_ms=-1.0)


def test_runs_that_must_not_depend_on_the_machine_have_no_time_budget(scenario):
    from deploy.replay import offline_core

    cfg = PlannerConfig()
    assert cfg.request_budget_ms > 0 and cfg.replan.time_budget_ms == 0
    from dataclasses import replace
    both = replace(cfg, replan=replace(cfg.replan, time_budget_ms=5.0)).without_time_budgets()
    assert both.request_budget_ms == 0 and both.replan.time_budget_ms == 0
    assert offline_core(scenario).config.request_budget_ms == 0      # regression re-runs compare answers
