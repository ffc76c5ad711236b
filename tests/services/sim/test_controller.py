import math

import numpy as np
import pytest

from common.bspline import UniformBSpline
from common.geometry import quat_to_yaw
from common.reference import build_reference
from common.scenario import load_scenario
from services.sim.controller import ControllerGains, ControlMode, TrackingController
from services.sim.vehicle import Quadrotor, VehicleParams

H = 1 / 200


def fly(prm, controller, quad, seconds, t0=0.0):
    """Closed loop for ``seconds``; returns times (N,), positions (N, 3), velocities, yaws."""
    ts, ps, vs, yaws = [], [], [], []
    t = t0
    for _ in range(int(round(seconds / H))):
        quad.step(controller.update(quad.state(t)), H)
        t += H
        ts.append(t), ps.append(quad.p.copy()), vs.append(quad.v.copy()), yaws.append(float(quat_to_yaw(quad.q)))
    return np.array(ts), np.array(ps), np.array(vs), np.array(yaws)


def constant_spline(point, t0=0.0, duration=20.0):
    return UniformBSpline(t0, duration / 4, np.tile(np.asarray(point, float), (9, 1)))


# The controller's model of the vehicle is off (3 % light, a third less drag), so the
# integral action has something to do.
MODEL = VehicleParams(mass=0.97, drag=0.1)


def test_hover_holds_within_5_cm_for_10_s_without_a_trajectory():
    quad = Quadrotor(VehicleParams(), [3.0, 3.0, 1.5])
    quad.v = np.array([0.3, -0.15, 0.0])          # a gust at the start
    ctl = TrackingController(MODEL)
    _, ps, _, _ = fly(None, ctl, quad, 10.0)
    assert ctl.mode is ControlMode.HOLDING
    dev = np.linalg.norm(ps - [3.0, 3.0, 1.5], axis=1)
    assert dev.max() <= 0.05
    assert dev[-1] <= 0.015


@pytest.mark.parametrize("step", [(1.0, 0, 0), (0, -2.0, 0), (0, 0, 1.0), (0, 0, -1.0), (1.5, 1.5, -0.5)])
def test_position_step_settles_without_overshoot_beyond_10_percent(step):
    prm = VehicleParams()
    start = np.array([5.0, 5.0, 2.0])
    quad = Quadrotor(prm, start)
    ctl = TrackingController(MODEL)
    target = start + step
    ctl.set_trajectory(constant_spline(target))
    _, ps, _, _ = fly(prm, ctl, quad, 6.0)
    size = np.linalg.norm(step)
    direction = np.asarray(step) / size
    progress = (ps - start) @ direction
    overshoot = (progress.max() - size) / size
    assert overshoot <= 0.10, overshoot
    assert np.linalg.norm(ps[-1] - target) <= 0.02 * size     # settled


def test_tracks_the_reference_through_the_short_course_at_6_mps():
    sc = load_scenario("short_course")
    length = build_reference(sc, sc.total_time_s).length()
    ref = build_reference(sc, length / 6.0)
    prm = VehicleParams.from_overrides(sc.vehicle)
    quad = Quadrotor(prm, sc.start_position, sc.start_yaw)
    ctl = TrackingController(MODEL, yaw0=sc.start_yaw)
    ctl.set_trajectory(ref)
    ts, ps, vs, yaws = fly(prm, ctl, quad, ref.t_end)
    ok = ts <= ref.t_end
    err = np.linalg.norm(ps[ok] - ref(ts[ok]), axis=1)
    mean_speed = length / ref.t_end
    assert mean_speed == pytest.approx(6.0, rel=0.01)
    assert np.sqrt(np.mean(err ** 2)) <= 0.15
    # the camera faces the direction of flight once moving
    fast = np.linalg.norm(vs[:, :2], axis=1) > 3.0
    heading_err = np.angle(np.exp(1j * (yaws[fast] - np.arctan2(vs[fast, 1], vs[fast, 0]))))
    assert np.max(np.abs(heading_err)) < math.radians(15)


class Circle:
    """A level circle of radius ``r`` m about the origin at ``speed`` m/s, counter-clockwise."""

    t0, t_end = 0.0, 30.0

    def __init__(self, r=10.0, speed=5.0, z=2.0):
        self.r, self.w, self.z = r, speed / r, z

    def __call__(self, t, nu=0):
        a = self.w * t
        c, s = math.cos(a), math.sin(a)
        k = self.r * self.w ** nu
        return np.array([(k * c, k * s, self.z), (-k * s, k * c, 0.0), (-k * c, -k * s, 0.0),
                         (k * s, -k * c, 0.0)][nu])


def test_with_a_yaw_look_ahead_the_camera_leads_a_bend_by_half_the_chord_s_turn():
    circle = Circle()                 # 0.5 rad/s
    tau = 0.4                         # the chord turns 0.2 rad: it points 0.1 rad ahead of the velocity
    prm = VehicleParams()
    yaws = {}
    for look in (0.0, tau):
        quad = Quadrotor(prm, circle(0.0), math.pi / 2)
        quad.v[:] = circle(0.0, 1)
        ctl = TrackingController(prm, ControllerGains(yaw_lookahead_s=look), yaw0=math.pi / 2)
        ctl.set_trajectory(circle)
        ts, ps, vs, yaw = fly(prm, ctl, quad, 8.0)
        settled = ts > 4.0
        velocity_yaw = np.arctan2(vs[settled, 1], vs[settled, 0])
        yaws[look] = np.angle(np.exp(1j * (yaw[settled] - velocity_yaw)))
        assert np.max(np.linalg.norm(ps[settled] - np.array([circle(t) for t in ts[settled]]), axis=1)) < 0.1
    assert np.max(np.abs(yaws[0.0])) < 0.02        # the yaw loop lags the heading by ~0.016 rad
    assert np.median(yaws[tau] - yaws[0.0]) == pytest.approx(0.5 * circle.w * tau, abs=0.015)
    with pytest.raises(ValueError, match="yaw_lookahead_s"):
        ControllerGains(yaw_lookahead_s=-0.1)


def test_brakes_and_holds_when_the_trajectory_ends():
    prm = VehicleParams()
    # straight line along x at 5 m/s for 2 s, then nothing
    ctrl = np.column_stack([np.linspace(-5.0, 15.0, 9), np.full(9, 5.0), np.full(9, 2.0)])
    line = UniformBSpline(0.0, 0.5, ctrl)
    quad = Quadrotor(prm, line(0.0))
    quad.v = line(0.0, 1)
    ctl = TrackingController(prm)
    ctl.set_trajectory(line)
    fly(prm, ctl, quad, line.t_end)
    assert ctl.mode is ControlMode.TRACKING
    p_end, v_end = quad.p.copy(), quad.v.copy()
    speed = np.linalg.norm(v_end)
    assert speed == pytest.approx(5.0, rel=0.02)
    ts, ps, vs, _ = fly(prm, ctl, quad, 6.0, t0=line.t_end)
    assert ctl.mode is ControlMode.HOLDING
    stop = speed ** 2 / (2 * ctl.gains.brake_fraction * prm.max_accel)
    assert np.linalg.norm(vs[-1]) < 0.05
    assert np.linalg.norm(ps[-1] - (p_end + v_end / speed * stop)) < 0.3
    # and it holds there
    assert np.ptp(ps[-200:], axis=0).max() < 0.01
    # it stops with little overshoot, without flying back and forth
    progress = (ps - p_end) @ (v_end / speed)
    assert progress.max() - progress[-1] < 0.1 * stop


def test_a_trajectory_that_starts_later_is_not_tracked_before_it_starts():
    prm = VehicleParams()
    quad = Quadrotor(prm, [2.0, 2.0, 2.0])
    ctl = TrackingController(prm)
    ctl.set_trajectory(constant_spline([4.0, 2.0, 2.0], t0=3.0))
    _, ps, _, _ = fly(prm, ctl, quad, 2.0)
    assert ctl.mode is ControlMode.HOLDING and np.allclose(ps[-1], [2.0, 2.0, 2.0], atol=0.02)
    _, ps, _, _ = fly(prm, ctl, quad, 4.0, t0=2.0)
    assert ctl.mode is ControlMode.TRACKING and np.allclose(ps[-1], [4.0, 2.0, 2.0], atol=0.05)


def test_rejects_objects_that_are_not_trajectories():
    ctl = TrackingController(VehicleParams())
    with pytest.raises(ValueError, match="t0, t_end"):
        ctl.set_trajectory(object())
