"""Planner bench helpers: guidance points made as the operator makes them in flight."""
import math

import numpy as np

from common.bspline import UniformBSpline
from services.operator.config import GuidanceConfig
from services.planner.bench import click_guidance


def _line(speed=5.0, degree=5, n_ctrl=20, dt=0.3):
    """A straight quintic B-spline along x at constant ``speed`` m/s (equally spaced control points)."""
    ctrl = np.zeros((n_ctrl, 3))
    ctrl[:, 0] = speed * dt * np.arange(n_ctrl)
    ctrl[:, 2] = 2.0
    return UniformBSpline(t0=0.0, dt=dt, ctrl=ctrl, degree=degree)


def _on_ray(point, origin, target):
    d = (target - origin) / np.linalg.norm(target - origin)
    v = point - origin
    return float(np.linalg.norm(v - (v @ d) * d)), float(v @ d)


def test_guidance_is_on_the_frame_ray_at_speed_times_t_pred_from_the_current_position():
    traj = _line(speed=5.0)
    t_now, reaction = 2.0, 0.45
    target = traj(t_now) + np.array([8.0, 3.0, 0.5])
    g = click_guidance(traj, t_now, target, GuidanceConfig(), reaction)
    off, along = _on_ray(g, traj(t_now - reaction), target)
    assert off < 1e-9 and along > 0                      # on the ray the pilot saw, ahead
    speed = float(np.linalg.norm(traj(t_now, 1)))
    assert math.isclose(float(np.linalg.norm(g - traj(t_now))), speed * GuidanceConfig().t_pred, rel_tol=1e-9)


def test_slow_vehicle_gets_the_depth_floor_and_no_delay_casts_from_the_current_camera():
    traj = _line(speed=0.5)
    t_now = 2.0
    target = traj(t_now) + np.array([6.0, -2.0, 0.0])
    cfg = GuidanceConfig()
    g = click_guidance(traj, t_now, target, cfg, reaction_s=0.0)
    off, along = _on_ray(g, traj(t_now), target)
    assert off < 1e-9
    assert math.isclose(along, cfg.min_depth, rel_tol=1e-9)
