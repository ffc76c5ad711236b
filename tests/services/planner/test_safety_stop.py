"""The planner's safety stop: brake along the path when no replan avoids a known contact,
then resume from standstill (services/planner/core.py, "Braking")."""
from dataclasses import replace

import numpy as np
import pytest

from common.scenario import load_scenario
from services.planner.config import PlannerConfig
from services.planner.core import PlannerCore, brake_trajectory, frozen_clock, stop_warp
from services.planner.optimizer import ReplanStatus

RADIUS = 0.2   # m, the vehicle's collision sphere (VehicleParams.radius)


def pole_clearance(pole, points) -> np.ndarray:
    """Exact distance (m) from points (N, 3) to the surface of a vertical cylinder."""
    p = np.asarray(points, float)
    return np.hypot(p[:, 0] - pole.center[0], p[:, 1] - pole.center[1]) - pole.radius


def fly(core, t0, t1, step=0.05):
    """A perfect tracker: the vehicle is where the planner's current trajectory says, every
    ``step`` s from ``t0`` to ``t1``; the planner checks (``auto_replan``) at each step.
    Returns (times, flown positions (N, 3), [(t, trajectory before, outcome)])."""
    times, flown, outcomes = [], [], []
    t = t0
    while t <= t1:
        traj = core.trajectory
        t_in = min(max(t, traj.t0), traj.t_end)
        core.set_state(t, traj(t_in), traj(t_in, 1) if t_in == t else np.zeros(3))
        times.append(t)
        flown.append(traj(t_in))
        out = core.auto_replan(t)
        if out is not None:
            outcomes.append((t, traj, out))
        t += step
    return np.array(times), np.array(flown), outcomes


@pytest.fixture(scope="module")
def course(pole_field):
    """The changed short course flown at ~4 m/s (T = 12 s), its pole and that pole's field."""
    sc = load_scenario("short_course_changed").with_total_time(12.0)
    return sc, sc.obstacles[0], pole_field(sc.obstacles[0])


def no_detour_config() -> PlannerConfig:
    """Replans may move a control point 0.25 m at most, once: no detour around the pole fits."""
    base = PlannerConfig()
    return replace(base, replan=replace(base.replan, box=0.25, max_retries=0))


def blocked_core(course, time_nearest, brake_clock=frozen_clock):
    """A warmed-up planner on the course whose replans cannot get round the pole:
    (core, pole, time the reference passes it s).  The brake decision is charged no wall
    time (``frozen_clock``) unless ``brake_clock`` says otherwise, so a loaded machine
    cannot make the stop late."""
    sc, pole, edf = course
    core = PlannerCore(sc, no_detour_config(), brake_clock=brake_clock)
    core.warm_up()
    core.set_edf(edf)
    return core, pole, time_nearest(core.reference, pole.center)


@pytest.fixture(scope="module")
def blocked_flight(course, time_nearest):
    core, pole, t_pole = blocked_core(course, time_nearest)
    times, flown, outcomes = fly(core, t_pole - 2.0, t_pole + 4.0)
    return core, pole, times, flown, outcomes


def test_stop_warp_decelerates_smoothly_within_its_limit():
    v0, a, onset = 6.0, 9.0, 0.15
    x, sigma = stop_warp(v0, a, onset)
    w = np.gradient(sigma, x)                   # sigma' (path speed / v0)
    acc = np.gradient(w * v0, x)                # path acceleration, m/s^2
    assert w[0] == pytest.approx(1.0, abs=1e-3) and w[-1] == pytest.approx(0.0, abs=1e-3)
    assert np.all(np.diff(w) <= 1e-9)           # never speeds up, never reverses
    assert acc.min() >= -a * 1.01 and abs(acc[0]) < 0.05 * a and abs(acc[-1]) < 0.05 * a
    distance = v0 * sigma[-1]
    assert v0 ** 2 / (2 * a) < distance < v0 ** 2 / (2 * a) + v0 * onset
    with pytest.raises(ValueError):
        stop_warp(-1.0, a, onset)


def test_brake_trajectory_keeps_the_path_and_the_state_at_the_switch(course):
    sc, _, _ = course
    ref = PlannerCore(sc).reference
    t_switch = 0.5 * (ref.t0 + ref.t_end) + 0.01
    brake, t_stop, sigma_stop = brake_trajectory(ref, t_switch, 9.0, 0.15)
    for nu in range(4):                         # C3 at the switch
        np.testing.assert_allclose(brake(t_switch, nu), ref(t_switch, nu), atol=1e-6 * 10 ** nu)
    x = np.linspace(t_switch, t_stop, 400)
    # on the old path: every braking point lies on the old curve between the switch and the stop
    path = ref(np.linspace(t_switch, sigma_stop, 4000))
    gap = np.min(np.linalg.norm(brake(x)[:, None, :] - path[None, :, :], axis=2), axis=1)
    assert gap.max() < 0.02
    # then stands still at the stop point until the end (exactly once only the stop point's
    # copies act, two knots on; the fit leaves mm/s before)
    after = np.linspace(t_stop + brake.dt, brake.t_end, 200)
    assert np.linalg.norm(brake(after, 1), axis=1).max() < 0.01
    assert np.linalg.norm(brake(after[after >= t_stop + 3 * brake.dt], 1), axis=1).max() < 1e-9
    np.testing.assert_allclose(brake(after), np.repeat(ref(sigma_stop)[None], after.size, axis=0), atol=0.01)


def test_a_blocked_pole_brakes_to_a_stop_before_it(blocked_flight):
    core, pole, _, _, outcomes = blocked_flight
    brakes = [(t, old, out) for t, old, out in outcomes if out.trigger == "brake"]
    assert brakes, [(t, o.trigger, o.status.value, o.message) for t, _, o in outcomes]
    t, old, out = brakes[0]
    info, traj = out.brake, out.trajectory
    assert out.status is ReplanStatus.INFEASIBLE and out.applies and "brake" in out.message
    assert not info.late and info.stop_m < info.contact_m
    # the vehicle flies the old trajectory until the switch; there the two agree to jerk
    assert t < info.t_switch
    for nu in range(4):
        np.testing.assert_allclose(traj(info.t_switch, nu), old(info.t_switch, nu), atol=1e-6 * 10 ** nu)
    # within the acceleration limit (10 % for the fit), down to a standstill before the pole
    x = np.linspace(info.t_switch, info.t_stop + 0.5, 600)
    limit = core.config.replan.max_accel
    assert np.linalg.norm(traj(x, 2), axis=1).max() <= 1.1 * limit
    assert np.linalg.norm(traj(info.t_stop + 0.3, 1)) < 0.05
    assert pole_clearance(pole, traj(x)).min() >= RADIUS
    assert pole_clearance(pole, info.p_stop[None]).min() >= RADIUS


def test_the_brake_switch_waits_for_the_decision_s_wall_time(blocked_flight, course, time_nearest):
    # In flight the vehicle flies on while the planner decides: a decision that takes 0.15 s
    # (a clock that jumps 0.15 s between reads) switches 0.15 s later than a free one, and so
    # must brake sooner (at the replan before: the free one judged the pole still clearable).
    core, _, _, _, outcomes = blocked_flight
    latency = core.config.min_latency_s + 0.01
    t_free, free = next((t, o) for t, _, o in outcomes if o.trigger == "brake")
    assert free.brake.t_switch == pytest.approx(t_free + latency, abs=1e-9)
    ticks = iter(np.arange(0.0, 1000.0, 0.15))
    core, _, t_pole = blocked_core(course, time_nearest, brake_clock=lambda: float(next(ticks)))
    _, _, slow = fly(core, t_pole - 2.0, t_free + 0.01)
    t_slow, brake = next((t, o) for t, _, o in slow if o.trigger == "brake")
    assert brake.brake.t_switch == pytest.approx(t_slow + 0.15 + latency, abs=1e-9)
    assert t_slow < t_free and not brake.brake.late and brake.brake.stop_m < brake.brake.contact_m


@pytest.mark.parametrize("name", ["short_course_changed", "soccer_field_changed"])
def test_brakes_anywhere_in_a_segment_stay_in_the_world_and_leave_the_past_alone(name):
    # Regression: a switch late in its knot segment (or a stop shorter than a few knots)
    # once sent a control point kilometres off; the sim dropped the message while the
    # planner flew on with it, and the trajectory before the switch was bent.
    from services.planner.core import _fit_brake, unflyable

    sc = load_scenario(name)
    ref = PlannerCore(sc).reference
    rng = np.random.default_rng(7)
    limit = 10.0
    for _ in range(120):
        t_switch = float(rng.uniform(ref.t0 + 1.0, ref.t_end - 1.0))
        decel = limit * float(rng.choice([0.9, 1.3]))
        brake, t_stop, sigma_stop, _, _ = _fit_brake(ref, t_switch, decel, decel, 0.15)
        assert unflyable(brake, sc) is None, (t_switch, decel)
        before = np.linspace(t_switch - 0.06, t_switch, 20)    # flown between receipt and switch
        assert np.linalg.norm(brake(before) - ref(before), axis=1).max() < 5e-3, (t_switch, decel)
        for nu in range(4):
            np.testing.assert_allclose(brake(t_switch, nu), ref(t_switch, nu), atol=1e-6 * 10 ** nu)
        hold = min(brake.t_end, t_stop + 0.5)
        assert np.linalg.norm(brake(hold) - ref(sigma_stop)) < 0.02, (t_switch, decel)


def test_requests_while_braking_are_busy(course, time_nearest):
    core, pole, t_pole = blocked_core(course, time_nearest)
    _, _, outcomes = fly(core, t_pole - 2.0, t_pole)
    assert core.braking is not None, [(o.trigger, o.message) for _, _, o in outcomes]
    out = core.handle_replan("htp", core.trajectory(t_pole) + [0.0, 1.0, 0.0])
    assert out.status is ReplanStatus.BUSY and out.trajectory is None and "brak" in out.message


def test_after_the_stop_it_resumes_from_standstill_and_moves_on(blocked_flight):
    core, pole, times, flown, outcomes = blocked_flight
    brake = next(out.brake for _, _, out in outcomes if out.trigger == "brake")
    t_res, _, res = next((t, old, out) for t, old, out in outcomes if out.trigger == "resume")
    cfg = core.config
    # once stopped, within the patience for a way on plus one check
    assert brake.t_stop <= t_res <= brake.t_stop + cfg.resume_timeout_s + cfg.resume_patience_s + 0.1
    traj = res.trajectory
    assert res.applies and traj is not None
    i = int(np.searchsorted(times, t_res))
    assert np.linalg.norm(traj(t_res) - flown[i]) < 0.05            # from where it stands
    assert np.linalg.norm(traj(t_res, 1)) <= cfg.resume_speed + 0.05   # at (nearly) rest
    # and then on along the course, forwards: a reference shifted by the time lost
    ahead = traj(min(traj.t_end, t_res + 3.0)) - brake.p_stop
    heading = core._braked_from(brake.sigma_stop, 1)
    assert ahead @ heading / np.linalg.norm(heading) > 1.0
    assert core.reference.t_end > core.reference_coarse.t_end
    # the loop guard: the blocked pole is braked for at most max_brakes_per_site times
    assert sum(out.trigger == "brake" for _, _, out in outcomes) <= cfg.max_brakes_per_site


def test_a_fast_vehicle_stops_then_detours_the_pole_from_standstill(pole_field, time_nearest):
    """At 4.8 m/s the pole (2.5 m sensing range) leaves no room for a swerve; from
    standstill there is.  A perfect tracker never touches it."""
    sc = load_scenario("short_course_changed")
    pole = sc.obstacles[0]
    core = PlannerCore(sc)
    core.warm_up()
    core.set_edf(pole_field(pole))
    t_pole = time_nearest(core.reference, pole.center)
    times, flown, outcomes = fly(core, t_pole - 2.0, t_pole + 5.0)
    assert pole_clearance(pole, flown).min() >= RADIUS, [(t, o.trigger, o.message) for t, _, o in outcomes]
    assert core.braking is None
    assert core.brakes == core.resumes
    # it got past the pole: the last flown point is farther along the course than the pole
    heading = core.reference_coarse(t_pole, 1)
    assert (flown[-1] - np.asarray(pole.center)) @ heading > 1.0


def test_no_brake_when_a_feasible_replan_exists(course, time_nearest):
    sc, pole, edf = course
    core = PlannerCore(sc)
    core.warm_up()
    core.set_edf(edf)
    t_pole = time_nearest(core.reference, pole.center)
    _, flown, outcomes = fly(core, t_pole - 2.0, t_pole + 2.0)
    assert any(out.ok and out.trigger == "obstacle" for _, _, out in outcomes)
    assert core.brakes == 0 and not any(out.trigger == "brake" for _, _, out in outcomes)
    assert pole_clearance(pole, flown).min() >= RADIUS


def test_brake_off_flies_on(course, time_nearest):
    sc, pole, edf = course
    core = PlannerCore(sc, replace(no_detour_config(), brake=False))
    core.warm_up()
    core.set_edf(edf)
    t_pole = time_nearest(core.reference, pole.center)
    _, flown, outcomes = fly(core, t_pole - 2.0, t_pole + 1.0)
    assert core.brakes == 0 and any(out.status is ReplanStatus.INFEASIBLE for _, _, out in outcomes)
    assert pole_clearance(pole, flown).min() < RADIUS     # what the brake is there for


def test_while_braking_requests_are_refused_and_the_core_says_so_to_any_thread(course, time_nearest):
    from services.planner.core import REFUSED_WHILE_BRAKING

    core, pole, t_pole = blocked_core(course, time_nearest)
    assert not core.refuses_requests()
    t, brake = t_pole - 2.0, None
    while t <= t_pole and brake is None:
        traj = core.trajectory
        core.set_state(t, traj(t), traj(t, 1))
        out = core.auto_replan(t)
        if out is not None and out.trigger == "brake":
            brake = out
        else:
            assert not core.refuses_requests()
        t += 0.02
    assert brake is not None and core.braking is not None and core.refuses_requests()
    out = core.handle_replan("htp", core.trajectory(t + 1.0))
    assert out.status is ReplanStatus.BUSY and out.message == REFUSED_WHILE_BRAKING


def test_an_interrupted_obstacle_replan_does_not_brake_and_the_next_check_goes_at_once(course, time_nearest):
    """The node's obstacle replans give way to a waiting request (``interrupt``): such a one
    must not brake on its unfinished result, nor hold the next check off for
    ``auto_replan_interval_s``; the uninterrupted check right after it brakes as before."""
    core, pole, t_pole = blocked_core(course, time_nearest)
    t, cuts, brake = t_pole - 2.0, 0, None
    while t <= t_pole and brake is None:
        traj = core.trajectory
        core.set_state(t, traj(t), traj(t, 1))
        cut = core.auto_replan(t, interrupt=lambda: True)
        if cut is not None:
            assert cut.trigger == "obstacle" and cut.result.interrupted and "interrupted" in cut.message
            assert core.braking is None and core.brakes == 0
            cuts += 1
            again = core.auto_replan(t)            # the same time: not held off by the interval
            assert again is not None and not again.result.interrupted
            if again.trigger == "brake":
                brake = again
        t += 0.02
    assert cuts >= 1 and brake is not None and core.brakes == 1
    assert pole_clearance(pole, brake.trajectory(np.linspace(t - 0.02, brake.brake.t_stop, 200))).min() >= RADIUS


def _first_brake(course, time_nearest, lead_s, **settings):
    sc, pole, edf = course
    core = PlannerCore(sc, replace(no_detour_config(), **settings))
    core.warm_up()
    core.set_edf(edf)
    t_pole = time_nearest(core.reference, pole.center)
    _, _, outcomes = fly(core, t_pole - lead_s, t_pole + 0.5, step=0.02)
    brakes = [out for _, _, out in outcomes if out.trigger == "brake"]
    return brakes[0] if brakes else None


def test_a_late_brake_ramps_up_over_the_emergency_onset(course, time_nearest, monkeypatch):
    """The pole mapped only 0.55 s ahead: the nominal stop would end past it, so the
    emergency stop (1.3 x the limit) is fitted -- with ``brake_emergency_onset_s``, since the
    vehicle cannot follow a faster rise (htp bench brake: 0.3 m past the planned stop)."""
    import services.planner.core as core_module

    calls = []
    real = core_module._fit_brake

    def recording(traj, t_switch, decel, allowed, onset_s, *args, **kwargs):
        calls.append((decel, onset_s))
        return real(traj, t_switch, decel, allowed, onset_s, *args, **kwargs)

    monkeypatch.setattr(core_module, "_fit_brake", recording)
    cfg = PlannerConfig()
    out = _first_brake(course, time_nearest, 0.55, brake_emergency_onset_s=0.3)
    assert out is not None and out.brake.late and out.brake.stop_m < out.brake.contact_m
    emergency = cfg.brake_emergency_factor * cfg.replan.max_accel
    assert calls[-1] == (pytest.approx(emergency), 0.3)
    assert all(onset == cfg.brake_onset_s for decel, onset in calls[:-1])     # a nominal fit first, if any
    calls.clear()
    nominal = _first_brake(course, time_nearest, 0.9, brake_emergency_onset_s=0.3)
    assert not nominal.brake.late and calls and all(onset == cfg.brake_onset_s for _, onset in calls)
    assert cfg.brake_emergency_onset_s == 0.25
    with pytest.raises(ValueError, match="brake_emergency_onset_s"):
        PlannerConfig(brake_emergency_onset_s=-0.1)
