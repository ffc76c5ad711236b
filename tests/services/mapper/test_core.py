"""MapperCore against ground truth: fly-by accuracy, exact tile borders, clearing of a moved
gate, validation, snapshot and versions."""
import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from common.camera import PinholeCamera, camera_pose_from_body
from common.edf import TiledEdf, decode_tile
from common.geometry import Pose, quat_mul, quat_from_rotvec, yaw_to_quat
from common.scenario import load_scenario
from services.mapper.config import MapperConfig
from services.mapper.core import MapperCore, truncated_edt
from services.sim.sensors import DepthCamera
from services.sim.world import World

CAMERA = PinholeCamera.from_fov(320, 240, math.radians(90.0))
RANGE = 2.5


def body_camera(p, yaw, pitch=0.0) -> Pose:
    """Camera pose of a body at ``p`` with ``yaw`` and nose-down ``pitch`` (rad)."""
    q = quat_mul(yaw_to_quat(yaw), quat_from_rotvec(np.array([0.0, pitch, 0.0])))
    return camera_pose_from_body(Pose(np.asarray(p, float), q))


class NoIntrinsics:
    """A frame as the node builds it from a DepthCloud without K: no camera model."""

    def __init__(self, frame):
        self.t, self.seq, self.points, self.pose, self.range_max = frame.t, frame.seq, frame.points, frame.pose, frame.range_max
        self.camera = None


def fly_by(world, scenario, n=36):
    """Frames along a straight pass through gate 1, slightly nose-down so the floor shows."""
    gate = scenario.gates[0]
    start = gate.center - 5.0 * gate.normal + np.array([0.0, 0.0, -0.3])
    end = gate.center + 1.5 * gate.normal
    cam = DepthCamera(CAMERA, RANGE)
    return [cam.render(world, body_camera(start + (end - start) * s, gate.yaw, math.radians(25.0)), t=0.05 * i, seq=i)
            for i, s in enumerate(np.linspace(0.0, 1.0, n))]


@pytest.fixture(scope="module")
def course():
    scenario = load_scenario("short_course")
    return scenario, World(scenario)


@pytest.fixture(scope="module")
def mapped(course):
    """A fly-by integrated by the core, streamed through the wire encoding into a client."""
    scenario, world = course
    frames = fly_by(world, scenario)
    core = MapperCore(MapperConfig(world_max=tuple(scenario.world_size)))
    client = TiledEdf()
    stream = []
    for frame in frames:
        for update in core.integrate(frame):
            wire = core.encode(update)
            stream.append(wire)
            client.apply(wire)
    return frames, core, client, stream


def test_fly_by_matches_ground_truth_near_observed_surfaces(course, mapped):
    scenario, world = course
    frames, core, client, _ = mapped
    hits = np.concatenate([f.points for f in frames])
    gate = scenario.gates[0]
    rng = np.random.default_rng(0)
    pts = gate.center + rng.uniform([-3.5, -3.0, -1.6], [2.0, 3.0, 1.5], (60000, 3))
    pts = pts[pts[:, 2] > 0.0]
    dist, closest, _ = world.closest(pts)
    # Within d_max of a surface, and that surface point was observed (a return lies next to it).
    near_seen = (dist < core.d_max) & (cKDTree(hits).query(closest, distance_upper_bound=0.05)[0] < 0.05)
    assert near_seen.sum() > 5000
    est, _ = client.query(pts[near_seen])
    err = np.abs(est - dist[near_seen])
    assert np.mean(err <= 0.05) >= 0.95, f"only {np.mean(err <= 0.05):.3f} within 0.05 m (p95 {np.percentile(err, 95):.3f} m)"
    # Right at the observed floor (0 <= z <= 2.5 cm, below the lowest voxel centres) the field
    # still reads the floor: the voxel layer under it is computed too.
    floor = hits[np.abs(hits[:, 2]) < 1e-3][::50].astype(np.float64)
    floor[:, 2] = rng.uniform(0.0, 0.025, len(floor))
    assert len(floor) > 50 and np.all(client.query(floor)[0] <= 0.05)


def test_tile_borders_and_incremental_updates_are_exact(mapped):
    """The tiles, built frame by frame, equal one EDT of the final occupancy over a box
    spanning every tile (so neither tile borders nor incremental updates change a value)."""
    _, core, client, _ = mapped
    t = core.layout.tile_size
    all_tiles = np.array([u.index for u in core.snapshot()])
    centre = np.median(all_tiles, axis=0).astype(np.int64)  # a 3 x 3 x 2 block of tiles around the gate
    tiles = all_tiles[np.all(np.abs(all_tiles - centre) <= [1, 1, 0], axis=1) | np.all(
        (all_tiles - centre >= [-1, -1, 0]) & (all_tiles - centre <= [1, 1, 1]), axis=1)]
    lo, hi = tiles.min(axis=0) * t, (tiles.max(axis=0) + 1) * t
    h = core._halo
    occ = core.grid.occupied_dense(lo - h, hi + h)
    dense = truncated_edt(occ, core.config.resolution, core.d_max)[h:-h, h:-h, h:-h]
    tol = 1.01 * core.d_max / 65535
    chosen = {tuple(v) for v in tiles}
    for u in core.snapshot():
        if u.index not in chosen:
            continue
        a = np.asarray(u.index) * t - lo
        ref = dense[a[0] : a[0] + t, a[1] : a[1] + t, a[2] : a[2] + t]
        assert np.max(np.abs(u.distances - ref)) <= tol, f"tile {u.index} differs from the global EDT"
    # Queries straddling tile borders agree with a single dense grid of the same values.
    whole = TiledEdf.from_dense(dense, origin=tuple(core.layout.voxel_center(lo) - core.config.resolution / 2),
                                resolution=core.config.resolution,
                                d_max=core.d_max, tile_size=max(dense.shape))
    rng = np.random.default_rng(1)
    corner = tiles[rng.integers(0, len(tiles), 2000)] * t + rng.integers(0, 2, (2000, 3)) * t
    border = core.layout.voxel_center(corner) - core.config.resolution / 2  # tile corners, m
    pts = border + rng.uniform(-0.06, 0.06, border.shape)
    lo_m, hi_m = core.layout.voxel_center(lo + 1), core.layout.voxel_center(hi - 2)
    pts = pts[np.all((pts > lo_m) & (pts < hi_m), axis=1)]
    d_tiled, g_tiled = client.query(pts)
    d_dense, g_dense = whole.query(pts)
    assert np.max(np.abs(d_tiled - d_dense)) <= 2 * tol
    assert np.max(np.abs(g_tiled - g_dense)) <= 4 * tol / core.config.resolution


def test_only_tiles_near_surfaces_exist(mapped):
    frames, core, client, _ = mapped
    hits = np.concatenate([f.points for f in frames])
    centres = np.array([core.layout.tile_bounds(u.index)[0] + core.layout.tile_extent / 2 for u in core.snapshot()])
    reach = core.d_max + math.sqrt(3) / 2 * core.layout.tile_extent + core.config.resolution
    assert np.all(cKDTree(hits).query(centres)[0] <= reach)
    assert core.stats.tiles == len(core.snapshot()) == client.n_tiles
    assert core.stats.memory_bytes > 0 and core.stats.frames == len(frames)


def test_snapshot_returns_every_tile_with_current_versions(mapped):
    _, core, client, stream = mapped
    snap = core.snapshot()
    published = {tuple(m["index"]) for m in stream}
    assert {u.index for u in snap} == published
    for u in snap:
        assert client.version(u.index) == u.version
    # A planner restarted after the fly-by recovers the same field from the snapshot alone.
    fresh = TiledEdf()
    for u in snap:
        assert fresh.apply(core.encode(u))
    rng = np.random.default_rng(2)
    lo = np.min([core.layout.tile_bounds(u.index)[0] for u in snap], axis=0)
    hi = np.max([core.layout.tile_bounds(u.index)[1] for u in snap], axis=0)
    pts = rng.uniform(lo, hi, (5000, 3))
    assert np.allclose(fresh.query(pts)[0], client.query(pts)[0])


def test_out_of_order_delivery_converges_to_the_same_field(mapped):
    _, core, client, stream = mapped
    versions = {}
    for m in stream:
        key = tuple(m["index"])
        assert m["version"] > versions.get(key, -1), "a tile's versions must increase"
        versions[key] = m["version"]
    shuffled = TiledEdf()
    for i in np.random.default_rng(3).permutation(len(stream)):
        shuffled.apply(stream[i])
    for index in versions:
        assert np.array_equal(shuffled.tile_distances(index), client.tile_distances(index))


def test_wire_tiles_decode_with_the_mapper_layout(mapped):
    _, core, _, stream = mapped
    tile = decode_tile(stream[0])
    assert tile.layout == core.layout and tile.d_max == core.d_max


def test_without_intrinsics_the_angular_fallback_keeps_accuracy(course):
    scenario, world = course
    frames = fly_by(world, scenario, n=18)
    core = MapperCore(MapperConfig(world_max=tuple(scenario.world_size)))
    with_cam = MapperCore(MapperConfig(world_max=tuple(scenario.world_size)))
    for f in frames:
        core.integrate(NoIntrinsics(f))
        with_cam.integrate(f)
    assert core.last_changed is not None
    # Same surfaces observed: the two occupancy maps agree (no spurious clearing either way).
    a = {u.index: u.distances for u in core.snapshot()}
    b = {u.index: u.distances for u in with_cam.snapshot()}
    assert a.keys() == b.keys()
    assert max(np.max(np.abs(a[k] - b[k])) for k in a) < 1e-3


def _hover_frames(world, pose, n, t0=0.0):
    cam = DepthCamera(CAMERA, RANGE)
    return [cam.render(world, pose, t=t0 + 0.05 * i, seq=i) for i in range(n)]


def test_moved_gate_old_cells_clear_within_a_few_frames():
    """The old place is seen against the sky and far floor (no returns in range): clearing it
    needs the camera model (with the angular fallback, no-return pixels are unknown)."""
    before = load_scenario("short_course")
    after = load_scenario("short_course_changed")  # gate 3 moved 1.5 m along -y
    old, new = before.gates[2], after.gates[2]
    # Look at the gate from where both positions are in view, in front of the floor.
    pose = body_camera(old.center - 2.0 * old.normal, old.yaw, math.radians(20))
    config = MapperConfig(world_max=tuple(before.world_size))
    core = MapperCore(config)
    for f in _hover_frames(World(before), pose, 6):
        core.integrate(f)
    lay = core.layout
    old_cells = core.grid.occupied_in_box(lay.voxel_index(old.center - 1.5), lay.voxel_index(old.center + 1.5) + 1)
    floor_lo, floor_hi = lay.voxel_index(pose.p - RANGE), lay.voxel_index(pose.p + RANGE) + 1
    floor_lo[2] = lay.voxel_index(np.array([0.0, 0.0, 0.01]))[2]  # the floor voxel layer
    floor_hi[2] = floor_lo[2] + 1
    floor_cells = core.grid.occupied_in_box(floor_lo, floor_hi)
    assert len(old_cells) > 200 and len(floor_cells) > 200
    world_after = World(after)
    # Old cells that the camera now sees through: in view, in range, and the rays to the
    # centre and to 8 points a voxel edge away (the voxel's image footprint, with a margin)
    # pass them unobstructed in the new world.
    centres = lay.voxel_center(old_cells)
    d, _, _ = world_after.closest(centres)
    offsets = np.array([[0, 0, 0]] + [[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * lay.resolution
    visible = (d > 0.1) & CAMERA.in_image(CAMERA.project(pose.inverse_transform(centres))[0])
    for off in offsets:
        vec = centres + off - pose.p
        rng_to = np.linalg.norm(vec, axis=1)
        rays = np.hstack([np.repeat(pose.p[None], len(vec), 0), vec / rng_to[:, None]])
        visible &= (world_after.cast(rays).t_hit > rng_to + 0.15) & (rng_to < RANGE - 0.15)
    assert visible.sum() > 500
    n_frames = math.ceil((config.l_max - config.l_occupied) / -config.l_miss) + 1
    for f in _hover_frames(world_after, pose, n_frames, t0=1.0):
        core.integrate(f)
    still = core.grid.is_occupied(old_cells[visible])
    assert still.mean() <= 0.02, f"{still.sum()} of {visible.sum()} seen-through old cells still occupied"
    # The gate's new place is in the map, and the unchanged floor was not cleared.
    assert len(core.grid.occupied_in_box(lay.voxel_index(new.center - 1.2), lay.voxel_index(new.center + 1.2) + 1)) > 200
    assert core.grid.is_occupied(floor_cells).mean() >= 0.98


@pytest.mark.parametrize("intrinsics, wall", [(True, False), (True, True), (False, True)])
def test_removed_box_clears_and_edf_follows(intrinsics, wall):
    """A box in front of a camera, then gone (sky or a wall behind): its cells clear after
    ceil(l_max / |l_miss|) frames and the published field reads d_max there again."""
    import open3d as o3d

    class Scene:
        def __init__(self, meshes):
            self.scene = o3d.t.geometry.RaycastingScene()
            for m in meshes:
                self.scene.add_triangles(m)

        def frame(self, pose):
            rays = CAMERA.pixel_rays().reshape(-1, 3)
            dirs = (rays / np.linalg.norm(rays, axis=1, keepdims=True)) @ pose.rotation.T
            r = np.hstack([np.repeat(pose.p[None], len(dirs), 0), dirs]).astype(np.float32)
            t_hit = self.scene.cast_rays(o3d.core.Tensor(r))["t_hit"].numpy()
            ok = t_hit <= RANGE
            return type("F", (), dict(points=(pose.p + dirs[ok] * t_hit[ok, None]).astype(np.float32), pose=pose,
                                      range_max=RANGE, camera=CAMERA if intrinsics else None))()

    box = o3d.t.geometry.TriangleMesh.create_box(0.5, 0.5, 0.5)
    box.translate(o3d.core.Tensor([4.75, 4.75, 1.25], o3d.core.float32))
    pose = body_camera([3.5, 5.0, 1.5], 0.0)
    config = MapperConfig(d_max=1.0)   # the wall behind lies 0.8 m from the probe
    core, client = MapperCore(config), TiledEdf()
    back = o3d.t.geometry.TriangleMesh.create_box(0.2, 6.0, 4.0)
    back.translate(o3d.core.Tensor([5.5, 2.0, 0.0], o3d.core.float32))
    behind = [back] if wall else []
    with_box, empty = Scene([box] + behind), Scene(behind)
    for _ in range(5):
        for u in core.integrate(with_box.frame(pose)):
            client.apply(core.encode(u))
    probe = np.array([[4.7, 5.0, 1.5]])  # 5 cm in front of the box face
    assert client.distance(probe)[0] < 0.1
    n_frames = math.ceil((config.l_max - config.l_occupied) / -config.l_miss)
    for _ in range(n_frames):
        for u in core.integrate(empty.frame(pose)):
            client.apply(core.encode(u))
    left = core.grid.occupied_in_box(np.array([80, 80, 10]), np.array([108, 120, 50]))
    assert len(left) == 0, (left.min(0), left.max(0), core.grid.logodds(left)[:5])
    truth = 5.5 - probe[0, 0] if wall else config.d_max  # probe to the wall face at x = 5.5
    assert client.distance(probe)[0] == pytest.approx(truth, abs=0.05)
    assert core.stats.tiles == len(core.snapshot()) > 0  # emptied tiles are kept (all d_max)


class Frame:
    def __init__(self, points, pose=None, range_max=RANGE, camera=None):
        self.points, self.range_max, self.camera = points, range_max, camera
        self.pose = pose if pose is not None else Pose(np.array([1.0, 1.0, 1.0]), np.array([1.0, 0, 0, 0]))


@pytest.mark.parametrize(
    "frame, match",
    [
        (Frame(np.array([[1.0, np.nan, 1.0]])), "NaN"),
        (Frame(np.array([[1.0, np.inf, 1.0]])), "NaN"),
        (Frame(np.zeros((10, 2))), "shape"),
        (Frame(np.zeros((2, 10, 3))), "shape"),
        (Frame(np.zeros((10, 3), dtype=np.int32)), "floating"),
        (Frame(np.zeros((1001, 3))), "at most"),
        (Frame(np.zeros((10, 3)), range_max=float("nan")), "range_max"),
        (Frame(np.zeros((10, 3)), range_max=-1.0), "range_max"),
        (Frame(np.zeros((10, 3)), pose={"p": [0, 0, 0], "q": [2, 0, 0, 0]}), "pose"),
        (Frame(np.zeros((10, 3)), pose=object()), "pose"),
        (Frame(None), "points"),
        (Frame(np.zeros((10, 3)), camera="pinhole"), "camera"),
    ],
)
def test_malformed_or_oversize_clouds_are_rejected(frame, match):
    core = MapperCore(MapperConfig(max_points=1000))
    good = Frame(np.random.default_rng(0).uniform(1.5, 3.0, (500, 3)))
    core.integrate(good)
    before = {u.index: (u.version, u.distances.copy()) for u in core.snapshot()}
    with pytest.raises(ValueError, match=match):
        core.integrate(frame)
    assert core.stats.rejected == 1 and core.stats.frames == 1
    after = {u.index: (u.version, u.distances) for u in core.snapshot()}
    assert before.keys() == after.keys()
    assert all(before[k][0] == after[k][0] and np.array_equal(before[k][1], after[k][1]) for k in before)
    core.integrate(good)  # the core keeps working
    assert core.stats.frames == 2


def test_points_outside_the_world_box_are_ignored():
    core = MapperCore(MapperConfig(world_min=(0, 0, 0), world_max=(10, 10, 5)))
    pose = Pose(np.array([1.0, 1.0, 1.0]), np.array([1.0, 0, 0, 0]))
    pts = np.array([[1.5, 1.0, -1.0], [1.0, 1.0, -1e-7], [-0.5, 1.0, 1.0]])
    core.integrate(Frame(pts, pose))
    occ = core.grid.occupied_in_box(np.array([-100, -100, -100]), np.array([300, 300, 300]))
    # only the floor return just below z = 0, clamped into the floor voxel layer
    assert occ.tolist() == core.layout.voxel_index(np.array([[1.0, 1.0, 0.01]])).tolist()


def test_edt_methods_agree_with_brute_force():
    rng = np.random.default_rng(4)
    occ = rng.random((20, 17, 12)) < 0.01
    occ[3, 4, 5] = True
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in occ.shape], indexing="ij"), -1).reshape(-1, 3)
    occupied = np.argwhere(occ)
    brute = np.sqrt(((idx[:, None, :] - occupied[None]) ** 2).sum(-1).min(1)).reshape(occ.shape) * 0.05
    brute = np.minimum(brute, 0.3)
    methods = ["scipy"] + (["edt"] if pytest.importorskip("edt") else [])
    for m in methods:
        assert np.allclose(truncated_edt(occ, 0.05, 0.3, m), brute, atol=1e-6), m
    core = MapperCore(MapperConfig(d_max=0.3, safety_epsilon=0.05))
    direct = core._distance_to_voxels(np.zeros(3, np.int64), np.array(occ.shape), occupied)
    assert np.allclose(direct, brute, atol=1e-6)


def test_solid_depth_makes_the_inside_behind_a_seen_surface_read_solid():
    """A depth camera sees a pole's near shell only; ``solid_depth`` thickens each return
    along its ray, so points just behind the surface read (near) zero instead of the
    distance to the thin shell."""
    scenario = load_scenario("short_course_changed")
    world = World(scenario)
    pole = scenario.obstacles[0]
    eye = np.array([pole.center[0] - 2.0, pole.center[1], 1.5])
    frame = DepthCamera(CAMERA, RANGE).render(world, body_camera(eye, 0.0), t=0.0, seq=0)
    behind = np.array([[pole.center[0] - pole.radius + 0.12, pole.center[1], 1.5]])   # 12 cm inside
    reads = {}
    for depth in (0.0, 0.2):
        core = MapperCore(MapperConfig(world_max=tuple(scenario.world_size), solid_depth=depth))
        client = TiledEdf()
        for u in core.integrate(frame):
            client.apply(core.encode(u))
        reads[depth] = float(client.query(behind)[0][0])
    assert reads[0.0] >= 0.08           # the shell is ~12 cm away
    assert reads[0.2] <= 0.03           # solid
    with pytest.raises(ValueError):
        MapperConfig(solid_depth=-0.1)


def test_new_obstacles_are_handed_out_before_the_clearing_and_the_field_is_the_same():
    """integrate(on_added=...): the tiles near voxels that became occupied reach the callback
    before the free-space clearing runs; the clearing's tiles follow with a higher version;
    and the two batches together leave a client exactly where one batch per frame does."""
    before, after = load_scenario("short_course"), load_scenario("short_course_changed")
    old, new = before.gates[2], after.gates[2]        # gate 3 moved 1.5 m along -y
    pose = body_camera(old.center - 2.0 * old.normal, old.yaw, math.radians(20))
    config = MapperConfig(world_max=tuple(before.world_size))
    split, whole = MapperCore(config), MapperCore(config)
    cam = DepthCamera(CAMERA, RANGE)
    frames = _hover_frames(World(before), pose, 4) + [   # then closing in: new surfaces keep appearing
        cam.render(World(after), body_camera(old.center - (2.0 - 0.1 * i) * old.normal, old.yaw, math.radians(20)),
                   t=1.0 + 0.05 * i, seq=10 + i) for i in range(10)]
    order: list[str] = []
    clear = split._clear

    def spy_clear(*args):
        order.append("clear")
        return clear(*args)

    split._clear = spy_clear
    client_split, client_whole = TiledEdf(), TiledEdf()
    saw_both = False
    for frame in frames:
        order.clear()
        first: list = []

        def on_added(updates):
            order.append("added")
            first.extend(updates)

        rest = split.integrate(frame, on_added=on_added)
        added_voxels, cleared_voxels = split.last_changed
        assert bool(first) == (added_voxels > 0)
        if first:
            assert order == ["added", "clear"]
            for u in first:
                client_split.apply(split.encode(u))
            # before the clearing's tiles, the client already reads every occupied voxel as occupied
            lay = split.layout
            occupied = split.grid.occupied_in_box(lay.voxel_index(pose.p - RANGE), lay.voxel_index(pose.p + RANGE) + 1)
            assert np.all(client_split.query(lay.voxel_center(occupied))[0] < 1e-6)
        if first and rest:
            saw_both = True
            assert min(u.version for u in rest) == max(u.version for u in first) + 1
        for u in rest:
            client_split.apply(split.encode(u))
        for u in whole.integrate(frame):
            client_whole.apply(whole.encode(u))
    assert saw_both                                   # the moved gate: new place added, old cleared
    snap_split = {u.index: u.distances for u in split.snapshot()}
    snap_whole = {u.index: u.distances for u in whole.snapshot()}
    assert snap_split.keys() == snap_whole.keys()
    assert all(np.array_equal(snap_split[k], snap_whole[k]) for k in snap_split)
    pts = np.random.default_rng(1).uniform(new.center - 2.0, new.center + 2.0, (4000, 3))
    np.testing.assert_array_equal(client_split.query(pts)[0], client_whole.query(pts)[0])
