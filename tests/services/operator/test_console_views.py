"""What the console draws: projections into the FPV frame agree with the click geometry,
map payloads follow the scenario, observed obstacles follow the EDF tiles."""
import json
from pathlib import Path

import numpy as np
import pytest

from common.bspline import UniformBSpline
from common.camera import PinholeCamera, camera_pose_from_body
from common.geometry import Pose, yaw_to_quat
from common.scenario import load_scenario
from services.operator.console.protocol import to_json_message
from services.operator.console.views import ObservedObstacles, map_payload, overlay_payload, project_to_image, sample_xy
from services.operator.guidance import click_to_guidance

SCENARIOS = Path(__file__).resolve().parents[3] / "services" / "sim" / "scenarios"
CAMERA = PinholeCamera.from_fov(640, 480, np.deg2rad(90.0))


def camera_pose(p=(3.0, 4.0, 1.5), yaw=0.6):
    return camera_pose_from_body(Pose(np.asarray(p, dtype=float), yaw_to_quat(yaw)))


def test_a_point_straight_ahead_is_the_image_centre():
    pose = camera_pose(yaw=0.6)
    ahead = pose.p + 5.0 * np.array([np.cos(0.6), np.sin(0.6), 0.0])
    uv = project_to_image(ahead[None], CAMERA, pose.p, pose.q)[0]
    assert np.allclose(uv, [0.5, 0.5], atol=1e-9)


def test_projecting_a_guidance_point_gives_back_the_click():
    """click -> guidance (the operator's geometry) -> projection (the overlay) is the identity."""
    rng = np.random.default_rng(3)
    for _ in range(50):
        pose = camera_pose(p=rng.uniform([0, 0, 0.5], [50, 40, 4]), yaw=rng.uniform(-np.pi, np.pi))
        u, v = rng.uniform(0, 1, 2)
        point = click_to_guidance(u, v, CAMERA, {"p": pose.p, "q": pose.q}, speed=rng.uniform(0, 8))
        overlay = overlay_payload(CAMERA, pose.p, pose.q, 7, guidance=point)
        assert np.allclose(overlay["guidance"], [u, v], atol=1e-9)
        assert overlay["frame_seq"] == 7


def test_left_of_the_camera_is_the_left_of_the_image():
    pose = camera_pose(yaw=0.0)  # looking east: north (+y) is to the left
    uv = project_to_image(pose.p + np.array([[5.0, 1.0, 0.0], [5.0, -1.0, 0.0], [5.0, 0.0, 1.0]]), CAMERA, pose.p, pose.q)
    assert uv[0, 0] < 0.5 < uv[1, 0]  # north is left, south right
    assert uv[2, 1] < 0.5  # up is the top of the image


def test_points_behind_the_camera_lift_the_pen():
    pose = camera_pose(yaw=0.0)
    path = pose.p + np.array([[-2.0, 0, 0], [2.0, 0.5, 0], [4.0, 0.5, 0], [-1.0, 0, 0]])
    overlay = overlay_payload(CAMERA, pose.p, pose.q, 1, guidance=pose.p - [3.0, 0, 0], path=path)
    assert overlay["guidance"] is None
    assert overlay["path"][0] is None and overlay["path"][3] is None
    assert all(isinstance(x, float) for x in overlay["path"][1] + overlay["path"][2])
    json.loads(to_json_message("overlay", overlay))  # JSON-able as is


def test_sampled_trajectory_spans_the_asked_time_and_starts_on_the_curve():
    rng = np.random.default_rng(1)
    spline = UniformBSpline(0.0, 0.5, rng.normal(size=(12, 3)))
    xy = sample_xy(spline, 1.0, 2.0, step_s=0.1)
    assert len(xy) == 11
    assert np.allclose(xy[0], spline(np.array([1.0]))[0, :2]) and np.allclose(xy[-1], spline(np.array([2.0]))[0, :2])
    full = sample_xy(spline, -10.0, 100.0, step_s=0.25)  # clipped to the valid span
    assert np.allclose(full[-1], spline(np.array([spline.t_end]))[0, :2])
    assert len(sample_xy(spline, 2.0, 1.0)) == 0
    with pytest.raises(ValueError):
        sample_xy(spline, step_s=0.0)


def test_map_payload_follows_the_scenario():
    scenario = load_scenario(SCENARIOS / "soccer_field_changed.toml")
    payload = map_payload(scenario, vehicle_p=[3, 3, 1.5], vehicle_q=yaw_to_quat(0.7),
                          trajectory=np.array([[1, 2, 3], [4, 5, 6], [np.nan, 0, 0]]), guidance=[10.0, 5.0, 1.5])
    assert payload["world_size"] == pytest.approx(list(scenario.world_size))
    assert len(payload["gates"]) == len(scenario.gates)
    for row, gate in zip(payload["gates"], scenario.gates):
        assert row[:3] == pytest.approx([gate.center[0], gate.center[1], gate.yaw])
        assert row[3] > gate.inner[0]
    assert payload["vehicle"] == pytest.approx([3, 3, 0.7])
    assert payload["trajectory"] == [[1, 2], [4, 5]]  # non-finite points dropped
    assert payload["guidance"] == [10.0, 5.0]
    json.loads(to_json_message("map", payload))


def test_observed_obstacles_follow_tile_updates():
    res, size = 0.05, 32
    obstacles = ObservedObstacles(cell=0.25, z_range=(0.15, 10.0))
    free = np.full((size, size, size), 1.0, dtype=np.float32)
    tile = free.copy()
    tile[10:14, 20:22, 5:30] = 0.0  # a thin post at x in [0.5, 0.7), y in [1.0, 1.1) within tile (1, 0, 0)
    tile[:, :, 0:2] = 0.0  # the floor (z < 0.1 m) does not count
    obstacles.update((1, 0, 0), tile, origin=(0.0, 0.0, 0.0), resolution=res, tile_size=size)
    pts = obstacles.points()
    x0 = 1 * size * res
    assert len(pts) >= 1
    half = 0.25 / 2  # a cell centre is within half a cell of the voxels it stands for
    assert np.all((pts[:, 0] >= x0 + 0.5 - half) & (pts[:, 0] <= x0 + 0.7 + half))
    assert np.all((pts[:, 1] >= 1.0 - half) & (pts[:, 1] <= 1.1 + half))
    obstacles.update((1, 0, 0), free, origin=(0.0, 0.0, 0.0), resolution=res, tile_size=size)
    assert len(obstacles.points()) == 0  # cleared space disappears
