import math

import numpy as np
import pytest

from common.camera import Q_BODY_CAM, R_BODY_CAM, PinholeCamera, camera_pose_from_body
from common.geometry import Pose, quat_to_rot, yaw_to_quat


def test_from_fov_edges_of_the_image_span_the_field_of_view():
    cam = PinholeCamera.from_fov(320, 240, math.radians(90))
    assert cam.hfov == pytest.approx(math.radians(90))
    left, right = cam.click_ray(0.0, 0.5), cam.click_ray(1.0, 0.5)
    assert math.degrees(math.acos(left @ right)) == pytest.approx(90.0)
    assert np.allclose(cam.click_ray(0.5, 0.5), [0, 0, 1])


def test_pixel_rays_project_back_to_pixel_centres():
    cam = PinholeCamera(64, 48, 50.0, 55.0, 30.0, 25.0)
    rays = cam.pixel_rays()
    assert rays.shape == (48, 64, 3) and np.all(rays[..., 2] == 1)
    depth = np.random.default_rng(0).uniform(0.5, 20, size=(48 * 64, 1))
    px, z = cam.project(rays.reshape(-1, 3) * depth)
    jj, ii = np.meshgrid(np.arange(64) + 0.5, np.arange(48) + 0.5)
    assert np.allclose(px, np.stack([jj.ravel(), ii.ravel()], -1))
    assert np.allclose(z, depth[:, 0])
    assert cam.in_image(px).all()


def test_click_ray_agrees_with_projection():
    cam = PinholeCamera.from_fov(640, 480, math.radians(90))
    for u, v in [(0.1, 0.2), (0.7, 0.9), (0.5, 0.5)]:
        px, _ = cam.project(cam.click_ray(u, v)[None] * 7.0)
        assert np.allclose(px[0], [u * 640, v * 480])


def test_points_behind_the_camera_do_not_project():
    cam = PinholeCamera.from_fov(32, 24, 1.0)
    px, z = cam.project(np.array([[0.0, 0.0, -1.0], [0.1, 0.0, 0.0]]))
    assert np.isnan(px).all() and not cam.in_image(px).any()


def test_body_to_camera_mount_looks_forward_with_image_x_to_the_right():
    assert np.allclose(R_BODY_CAM @ [0, 0, 1], [1, 0, 0])   # optical axis = body forward
    assert np.allclose(R_BODY_CAM @ [1, 0, 0], [0, -1, 0])  # image right = body right (-y)
    assert np.allclose(R_BODY_CAM @ [0, 1, 0], [0, 0, -1])  # image down = body down
    assert np.allclose(quat_to_rot(Q_BODY_CAM), R_BODY_CAM)
    body = Pose(np.array([1.0, 2.0, 3.0]), yaw_to_quat(math.pi / 2))   # facing north
    cam = camera_pose_from_body(body, offset=(0.1, 0.0, 0.0))
    assert np.allclose(cam.p, [1.0, 2.1, 3.0])
    assert np.allclose(cam.rotation @ [0, 0, 1], [0, 1, 0])
    # a point straight ahead projects to the image centre
    px, z = PinholeCamera.from_fov(64, 48, 1.2).project(cam.inverse_transform(np.array([[1.0, 12.0, 3.0]])))
    assert np.allclose(px[0], [32, 24]) and z[0] == pytest.approx(9.9)


def test_an_uptilted_mount_looks_above_the_body_s_nose_by_the_tilt():
    body = Pose(np.zeros(3), yaw_to_quat(math.pi / 2))                 # facing north, level
    cam = camera_pose_from_body(body, uptilt=math.radians(15))
    assert np.allclose(cam.rotation @ [0, 0, 1], [0, math.cos(math.radians(15)), math.sin(math.radians(15))])
    assert np.allclose(cam.rotation @ [1, 0, 0], [1, 0, 0])            # image right stays level (east)
    # a point level ahead of the body now shows below the image centre, by fy tan(tilt)
    cam_model = PinholeCamera.from_fov(640, 480, math.radians(90))
    px, _ = cam_model.project(cam.inverse_transform(np.array([[0.0, 10.0, 0.0]])))
    assert px[0, 0] == pytest.approx(320) and px[0, 1] == pytest.approx(240 + 320 * math.tan(math.radians(15)))


@pytest.mark.parametrize("kwargs", [dict(width=0, height=10, fx=1, fy=1, cx=0, cy=0),
                                    dict(width=10, height=10, fx=-1, fy=1, cx=0, cy=0),
                                    dict(width=10, height=10, fx=1, fy=1, cx=float("nan"), cy=0)])
def test_bad_intrinsics_are_rejected(kwargs):
    with pytest.raises(ValueError, match="PinholeCamera"):
        PinholeCamera(**kwargs)


def test_bad_clicks_and_fov_are_rejected():
    cam = PinholeCamera.from_fov(32, 24, 1.0)
    with pytest.raises(ValueError, match="click"):
        cam.click_ray(1.2, 0.5)
    with pytest.raises(ValueError, match="field of view"):
        PinholeCamera.from_fov(32, 24, math.pi)
