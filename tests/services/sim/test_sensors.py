import math
import textwrap

import numpy as np
import pytest

from common.camera import PinholeCamera, camera_pose_from_body
from common.geometry import Pose, quat_mul, yaw_to_quat, quat_from_rotvec
from common.scenario import load_scenario
from services.sim.sensors import DepthCamera, FpvCamera, cast_view, _RayCache, decode_image, encode_image
from services.sim.world import FLOOR_ID, SKY_ID, World, gate_id

WALL = """
name = "wall"
[world]
size = [30.0, 20.0, 5.0]
[start]
position = [1.0, 10.0, 2.5]
[mission]
total_time_s = 5.0
[[gates]]
center = [20.0, 10.0, 2.0]
[[obstacles]]
kind = "box"
center = [{x}, 10.0, 2.5]
size = [0.2, 12.0, 5.0]
"""

DEPTH_CAM = PinholeCamera.from_fov(320, 240, math.radians(90))


def wall_world(tmp_path, face_x):
    path = tmp_path / "wall.toml"
    path.write_text(textwrap.dedent(WALL.format(x=face_x + 0.1)))
    return World(load_scenario(path), nthreads=1)


def facing_east(p):
    return camera_pose_from_body(Pose(np.asarray(p, float), yaw_to_quat(0.0)))


def test_depth_of_a_wall_at_known_distance(tmp_path):
    world = wall_world(tmp_path, face_x=7.0)
    frame = DepthCamera(DEPTH_CAM, range_max=2.5).render(world, facing_east([5.0, 10.0, 2.5]))
    # a wall 2 m ahead, perpendicular to the optical axis: camera z-depth 2 m wherever seen
    seen = np.isfinite(frame.depth)
    assert frame.depth[120, 160] == pytest.approx(2.0, abs=1e-4)
    assert np.allclose(frame.depth[seen], 2.0, atol=1e-4)
    # exactly the pixels whose range 2 m * |ray| / z is within the 2.5 m sensing distance
    rays = DEPTH_CAM.pixel_rays()
    expected = 2.0 * np.linalg.norm(rays, axis=-1) / rays[..., 2] <= 2.5
    assert np.mean(seen == expected) > 0.999
    # world-frame points lie on the wall's face
    assert len(frame.points) == seen.sum() and frame.points.dtype == np.float32
    assert np.allclose(frame.points[:, 0], 7.0, atol=1e-4)
    assert np.all(np.linalg.norm(frame.points - frame.pose.p, axis=1) <= 2.5 + 1e-5)


def test_depth_noise_has_the_configured_spread(tmp_path):
    world = wall_world(tmp_path, face_x=7.0)
    cam = DepthCamera(DEPTH_CAM, range_max=2.5, noise_std=0.02)
    pose = facing_east([5.0, 10.0, 2.5])
    frame = cam.render(world, pose, rng=np.random.default_rng(1))
    ranges = np.linalg.norm(frame.points - pose.p, axis=1)
    true = 2.0 / ((frame.points - pose.p) @ [1.0, 0, 0] / ranges)      # 2 m / cos(angle off the axis)
    resid = ranges - true
    assert abs(resid.mean()) < 0.002 and resid.std() == pytest.approx(0.02, rel=0.1)
    with pytest.raises(ValueError, match="rng"):
        cam.render(world, pose)


def test_nothing_beyond_the_sensing_distance(tmp_path):
    world = wall_world(tmp_path, face_x=8.0)   # 3 m ahead; the floor is > 3.3 m away in view
    frame = DepthCamera(DEPTH_CAM, range_max=2.5).render(world, facing_east([5.0, 10.0, 2.5]))
    assert frame.points.shape == (0, 3) and np.isinf(frame.depth).all()


def random_poses(world, n, seed):
    rng = np.random.default_rng(seed)
    size = world.scenario.world_size
    poses = []
    for i in range(n):
        p = rng.uniform([0, 0, 0.3], size - [0, 0, 0.3])
        q = quat_mul(yaw_to_quat(rng.uniform(-np.pi, np.pi)), quat_from_rotvec([0.0, rng.uniform(-0.5, 0.5), 0.0]))
        poses.append(camera_pose_from_body(Pose(p, q)))
    # and from inside gate bounding boxes (near-plane clipping of the culling bounds)
    for g in world.scenario.gates[:4]:
        poses.append(camera_pose_from_body(Pose(g.center - 0.05 * g.normal, yaw_to_quat(g.yaw + 0.3))))
        poses.append(camera_pose_from_body(Pose(g.center + 0.1 * g.lateral, yaw_to_quat(g.yaw + 1.6))))
    return poses


def test_culled_rendering_equals_casting_every_pixel():
    world = World(load_scenario("soccer_field_changed"), nthreads=0)
    rays = _RayCache(PinholeCamera.from_fov(160, 120, math.radians(90)))
    seen_solid = 0
    for pose in random_poses(world, 12, seed=3):
        a = cast_view(world, rays, pose, 100.0, cull=True)
        b = cast_view(world, rays, pose, 100.0, cull=False)
        assert np.array_equal(a.object_ids, b.object_ids)
        assert np.array_equal(a.zdepth, b.zdepth)
        seen_solid += a.solid_px.size
    assert seen_solid > 0


def test_fpv_block_rendering_changes_only_edge_pixels():
    world = World(load_scenario("soccer_field_changed"), nthreads=0)
    fpv = FpvCamera(PinholeCamera.from_fov(640, 480, math.radians(90)))
    compared = 0
    for pose in random_poses(world, 4, seed=0):      # includes views from inside gates: near bars fill the view
        a = fpv.render(world, pose, lod=True)
        b = fpv.render(world, pose, lod=False)
        solid = b.object_ids >= 100
        compared += solid.sum()
        assert np.mean(a.object_ids == b.object_ids) > 0.99
        assert np.mean(a.object_ids[solid] == b.object_ids[solid]) > 0.97
        assert np.abs(a.rgb.astype(int) - b.rgb.astype(int)).max(axis=-1).mean() < 3
        # every object seen exactly (beyond a sliver at another's edge) is also seen in blocks
        ids, counts = np.unique(b.object_ids, return_counts=True)
        assert set(ids[counts > 50]) <= set(np.unique(a.object_ids))
    assert compared > 10000


def test_exact_fpv_agrees_with_the_exact_view():
    world = World(load_scenario("soccer_field_changed"), nthreads=0)
    cam = PinholeCamera.from_fov(160, 120, math.radians(90))
    fpv, rays = FpvCamera(cam), _RayCache(cam)
    for pose in random_poses(world, 3, seed=5):
        assert np.array_equal(fpv.render(world, pose, lod=False).object_ids.ravel(),
                              cast_view(world, rays, pose, 100.0).object_ids)


def test_fpv_shows_gates_in_their_colour_where_they_project():
    sc = load_scenario("short_course")
    world = World(sc, nthreads=1)
    cam = PinholeCamera.from_fov(640, 480, math.radians(90))
    fpv = FpvCamera(cam, range_max=100.0)
    g = sc.gates[0]
    body = Pose(g.center - 6.0 * g.normal, yaw_to_quat(g.yaw))
    pose = camera_pose_from_body(body)
    frame = fpv.render(world, pose, t=1.5, seq=7)
    assert frame.rgb.shape == (480, 640, 3) and frame.rgb.dtype == np.uint8
    assert frame.object_ids.shape == (480, 640) and (frame.t, frame.seq) == (1.5, 7)
    # the middles of the four bars' front faces project onto gate pixels
    w, h = g.inner
    f = g.frame
    front = g.center - g.normal * f / 2
    bars = np.array([front + g.lateral * (w + f) / 2, front - g.lateral * (w + f) / 2,
                     front + [0, 0, (h + f) / 2], front - [0, 0, (h + f) / 2]])
    px, _ = cam.project(pose.inverse_transform(bars))
    for x, y in px.astype(int):
        assert frame.object_ids[y, x] == gate_id(0)
        r, gg, b = frame.rgb[y, x].astype(int)
        assert r > 150 and r > gg + 40 and gg > b
    # the opening's centre shows what is behind the gate, not the gate
    cx, cy = cam.project(pose.inverse_transform(g.center[None]))[0][0].astype(int)
    assert frame.object_ids[cy, cx] != gate_id(0)
    # every gate pixel is orange, floor pixels green, sky pixels blue
    rgb = frame.rgb.astype(int)
    gate = frame.object_ids >= 100
    assert np.mean((rgb[gate, 0] > rgb[gate, 1]) & (rgb[gate, 1] > rgb[gate, 2])) > 0.99
    floor_px = rgb[(frame.object_ids == FLOOR_ID) & (np.arange(480)[:, None] > 400)]
    assert np.all(floor_px[:, 1] > floor_px[:, 0]) and np.all(floor_px[:, 1] > floor_px[:, 2])
    sky = rgb[frame.object_ids == SKY_ID]
    assert np.all(sky[:, 2] > sky[:, 0])
    # the horizon splits sky from floor when looking level
    assert frame.object_ids[0, 320] == SKY_ID and frame.object_ids[479, 320] == FLOOR_ID


def test_fpv_sees_gates_from_far_away():
    sc = load_scenario("soccer_field")
    world = World(sc, nthreads=1)
    fpv = FpvCamera(PinholeCamera.from_fov(640, 480, math.radians(90)), range_max=100.0)
    g = sc.gates[0]
    pose = camera_pose_from_body(Pose(g.center - 60.0 * g.normal, yaw_to_quat(g.yaw)))
    ids = fpv.render(world, pose).object_ids
    assert np.any(ids == gate_id(0))


def test_image_encoding_round_trips():
    rgb = np.random.default_rng(0).integers(0, 256, size=(48, 64, 3), dtype=np.uint8)
    assert np.array_equal(decode_image(encode_image(rgb, "png")), rgb)
    smooth = np.repeat(np.linspace(0, 255, 64, dtype=np.uint8)[None, :, None], 48, axis=0).repeat(3, axis=2)
    assert np.abs(decode_image(encode_image(smooth, "jpeg", 90)).astype(int) - smooth).mean() < 3
    with pytest.raises(ValueError, match="format"):
        encode_image(rgb, "gif")
    with pytest.raises(ValueError, match="uint8"):
        encode_image(rgb.astype(float), "png")
