"""Click -> guidance geometry: the point lies on the pixel's ray, at speed * t_pred."""
import math

import numpy as np
import pytest

from common.camera import PinholeCamera
from common.geometry import Pose, quat_from_rotvec, quat_to_rot
from services.operator.guidance import click_to_guidance, guidance_depth

CAM = PinholeCamera.from_fov(640, 480, math.radians(90))


def random_pose(rng):
    return Pose(rng.uniform(0, 20, 3), quat_from_rotvec(rng.normal(0, 1.5, 3)))


def test_centre_click_lands_on_optical_axis_at_speed_times_t_pred():
    rng = np.random.default_rng(1)
    for _ in range(20):
        pose = random_pose(rng)
        speed, t_pred = rng.uniform(3, 8), rng.uniform(0.5, 1.5)
        u, v = CAM.cx / CAM.width, CAM.cy / CAM.height
        p = click_to_guidance(u, v, CAM, pose, speed, t_pred=t_pred, min_depth=0.0)
        axis = quat_to_rot(pose.q) @ np.array([0.0, 0.0, 1.0])
        np.testing.assert_allclose(p, pose.p + speed * t_pred * axis, atol=1e-9)


def test_any_click_projects_back_to_its_pixel_at_the_cut_distance():
    rng = np.random.default_rng(2)
    for _ in range(50):
        pose = random_pose(rng)
        u, v = rng.uniform(0, 1, 2)
        speed = rng.uniform(0, 10)
        p = click_to_guidance(u, v, CAM, pose, speed, t_pred=1.0, min_depth=2.5)
        assert np.linalg.norm(p - pose.p) == pytest.approx(max(speed, 2.5))
        px, depth = CAM.project(pose.inverse_transform(p[None]))
        assert depth[0] > 0
        np.testing.assert_allclose(px[0], [u * CAM.width, v * CAM.height], atol=1e-6)


def test_depth_is_floored_and_capped():
    assert guidance_depth(0.0, 1.0, min_depth=2.5) == 2.5
    assert guidance_depth(4.3, 1.0, min_depth=2.5) == pytest.approx(4.3)
    assert guidance_depth(30.0, 1.0, min_depth=2.5, max_depth=12.0) == 12.0


@pytest.mark.parametrize("u, v", [(-0.01, 0.5), (0.5, 1.01), (math.nan, 0.5), (0.5, math.inf), ("a", 0.5)])
def test_bad_clicks_are_rejected(u, v):
    with pytest.raises(ValueError):
        click_to_guidance(u, v, CAM, Pose.identity(), 5.0)


@pytest.mark.parametrize("speed, t_pred, min_depth", [(-1.0, 1.0, 2.5), (math.nan, 1.0, 2.5), (5.0, 0.0, 2.5),
                                                      (5.0, 1.0, -1.0)])
def test_bad_depth_parameters_are_rejected(speed, t_pred, min_depth):
    with pytest.raises(ValueError):
        click_to_guidance(0.5, 0.5, CAM, Pose.identity(), speed, t_pred=t_pred, min_depth=min_depth)


def test_bad_pose_is_rejected():
    with pytest.raises(ValueError):
        click_to_guidance(0.5, 0.5, CAM, {"p": [0, 0, 0], "q": [2, 0, 0, 0]}, 5.0)
    with pytest.raises(ValueError):
        click_to_guidance(0.5, 0.5, CAM, {"p": [0, math.nan, 0], "q": [1, 0, 0, 0]}, 5.0)


def test_the_cut_is_made_speed_times_t_pred_from_where_the_camera_is_now():
    rng = np.random.default_rng(3)
    for _ in range(30):
        pose = random_pose(rng)
        u, v = rng.uniform(0.1, 0.9, 2)
        speed = rng.uniform(2, 8)
        fresh = click_to_guidance(u, v, CAM, pose, speed, min_depth=0.0)
        ray = (fresh - pose.p) / np.linalg.norm(fresh - pose.p)
        now = pose.p + rng.uniform(0.5, 0.8) * speed * ray + rng.normal(0, 0.2, 3)   # flown on since
        p = click_to_guidance(u, v, CAM, pose, speed, min_depth=0.0, now_position=now)
        assert np.linalg.norm(p - now) == pytest.approx(speed)          # t_pred = 1 s ahead of now
        np.testing.assert_allclose(np.cross(p - pose.p, ray), 0.0, atol=1e-9)   # on the frame's ray
        assert (p - pose.p) @ ray > np.linalg.norm(fresh - pose.p)       # and farther out along it
    # unmoved: the plain cut
    pose = random_pose(rng)
    np.testing.assert_allclose(click_to_guidance(0.3, 0.7, CAM, pose, 5.0, now_position=pose.p),
                               click_to_guidance(0.3, 0.7, CAM, pose, 5.0), atol=1e-9)


def test_a_box_cuts_the_ray_where_it_leaves_and_leaves_inside_points_alone():
    from services.operator.guidance import box_exit

    lo, hi = np.full(3, 0.3), np.array([54.7, 39.7, 4.7])
    rng = np.random.default_rng(3)
    cut = 0
    for _ in range(200):
        pose = Pose(rng.uniform(lo + 0.5, hi - 0.5), quat_from_rotvec(rng.normal(0, 1.5, 3)))
        u, v = rng.uniform(0, 1, 2)
        speed = rng.uniform(0, 8)
        free = click_to_guidance(u, v, CAM, pose, speed, min_depth=2.5)
        boxed = click_to_guidance(u, v, CAM, pose, speed, min_depth=2.5, box=(lo, hi))
        assert np.all(boxed >= lo - 1e-9) and np.all(boxed <= hi + 1e-9)
        if np.all((free >= lo) & (free <= hi)):
            np.testing.assert_allclose(boxed, free, atol=1e-12)
        else:   # on the same ray, where it leaves the box
            cut += 1
            d = (free - pose.p) / np.linalg.norm(free - pose.p)
            np.testing.assert_allclose(boxed, pose.p + box_exit(pose.p, d, lo, hi) * d, atol=1e-9)
            px, _ = CAM.project(pose.inverse_transform(boxed[None]))
            np.testing.assert_allclose(px[0], [u * CAM.width, v * CAM.height], atol=1e-6)
    assert cut > 20      # the 5 m ceiling and the floor cut many random rays


def test_a_click_on_the_floor_ahead_is_cut_above_it():
    # camera 1.5 m up looking along +x, pitched 30 degrees down; bottom of the frame at 6 m/s
    from common.camera import camera_pose_from_body

    body = Pose(np.array([10.0, 10.0, 1.5]), quat_from_rotvec(np.array([0.0, math.radians(30.0), 0.0])))
    pose = camera_pose_from_body(body)
    axis = quat_to_rot(pose.q) @ np.array([0.0, 0.0, 1.0])      # the optical axis
    assert axis[0] > 0.8 and axis[2] < -0.4
    free = click_to_guidance(0.5, 1.0, CAM, pose, 6.0)
    boxed = click_to_guidance(0.5, 1.0, CAM, pose, 6.0, box=(np.full(3, 0.3), np.array([55.0, 40.0, 5.0]) - 0.3))
    assert free[2] < 0.0 and boxed[2] == pytest.approx(0.3)


def test_a_bad_box_is_rejected():
    with pytest.raises(ValueError):
        click_to_guidance(0.5, 0.5, CAM, Pose.identity(), 5.0, box=(np.ones(3), np.zeros(3)))
