import math
import textwrap

import numpy as np
import pytest

from common.scenario import load_scenario
from services.sim.world import FLOOR_ID, SKY_ID, ObjectKind, World, build_world_meshes, gate_id, obstacle_id

SCENE = """
name = "w"
[world]
size = [30.0, 20.0, 5.0]
[start]
position = [1.0, 1.0, 1.5]
[mission]
total_time_s = 5.0
[[gates]]
center = [10.0, 10.0, 2.0]
yaw_deg = 30.0
inner = [1.6, 1.2]
frame = 0.2
[[obstacles]]
kind = "box"
center = [20.0, 5.0, 1.0]
size = [2.0, 1.0, 2.0]
yaw_deg = 90.0
[[obstacles]]
kind = "cylinder"
center = [25.0, 15.0, 2.5]
radius = 0.5
height = 5.0
"""


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    path = tmp_path_factory.mktemp("w") / "w.toml"
    path.write_text(textwrap.dedent(SCENE))
    return World(load_scenario(path), nthreads=1)


def test_objects_have_the_documented_ids_and_kinds(world):
    objs = build_world_meshes(world.scenario)
    assert [(o.object_id, o.kind) for o in objs] == [
        (FLOOR_ID, ObjectKind.FLOOR), (gate_id(0), ObjectKind.GATE),
        (obstacle_id(0), ObjectKind.OBSTACLE), (obstacle_id(1), ObjectKind.OBSTACLE)]
    assert (gate_id(0), obstacle_id(1)) == (100, 201)
    for o in objs:
        assert o.mesh.triangle.indices.shape[0] > 0


def test_distance_is_exact_for_box_floor_and_cylinder(world):
    # the box is rotated 90 deg: its 2 m side runs along y, 1 m along x
    d = world.distance(np.array([[22.0, 5.0, 1.8],     # 1.5 m from its +x face (floor: 1.8 m)
                                 [20.0, 6.8, 1.5],     # 0.8 m from its +y face
                                 [5.0, 5.0, 0.7],      # floor
                                 [25.0, 17.0, 2.0]]))  # cylinder side, 1.5 m
    assert d[:3] == pytest.approx([1.5, 0.8, 0.7], abs=1e-5)
    assert d[3] == pytest.approx(1.5, abs=0.5 * (1 - math.cos(math.pi / 32)) + 1e-5)


def test_the_gate_opening_is_free_and_its_bars_are_solid(world):
    g = world.scenario.gates[0]
    # a horizontal ray along the normal through the centre passes the opening
    origin = g.center - 5 * g.normal
    rays = np.array([np.r_[origin, g.normal],
                     np.r_[origin + g.lateral * (0.8 + 0.1), g.normal],     # left bar
                     np.r_[origin - g.lateral * (0.8 + 0.1), g.normal],     # right bar
                     np.r_[origin + [0, 0, 0.6 + 0.1], g.normal]])          # top bar
    hits = world.cast(rays)
    assert hits.object_ids[0] != gate_id(0)
    assert list(hits.object_ids[1:]) == [gate_id(0)] * 3
    assert hits.t_hit[1:] == pytest.approx([4.9] * 3, abs=1e-4)       # front face at 0.1 m before the plane
    assert np.allclose(np.abs(hits.normals[1] @ g.normal), 1.0, atol=1e-5)
    # the opening is inner-sized: distance from the centre to the bars
    assert world.distance(g.center[None])[0] == pytest.approx(0.6, abs=1e-5)   # half the 1.2 m height


def test_rays_into_the_sky_hit_nothing(world):
    hits = world.cast(np.array([[5.0, 5.0, 1.0, 0.0, 0.0, 1.0]]))
    assert hits.object_ids[0] == SKY_ID and np.isinf(hits.t_hit[0])
    hits = world.cast(np.array([[5.0, 5.0, 1.0, 0.0, 0.0, 1.0]]), include_floor=False)
    assert hits.object_ids[0] == SKY_ID


def test_closest_reports_the_object(world):
    d, cp, ids = world.closest(np.array([[20.0, 5.0, 2.5], [3.0, 3.0, 0.4]]))
    assert list(ids) == [obstacle_id(0), FLOOR_ID]
    assert d == pytest.approx([0.5, 0.4], abs=1e-5)
    assert world.name_of(SKY_ID) == "sky" and world.name_of(gate_id(0)) == "gate1"


def test_bad_rays_are_rejected(world):
    with pytest.raises(ValueError, match="origin \\+ direction"):
        world.cast(np.zeros((3, 5)))


def test_bundled_worlds_build():
    for name in ("soccer_field", "soccer_field_changed", "short_course_changed"):
        sc = load_scenario(name)
        w = World(sc)
        assert len(w.objects) == 1 + len(sc.gates) + len(sc.obstacles)
        # the start is clear of everything
        assert w.distance(sc.start_position[None])[0] > 0.5


def test_inside_is_exact_at_every_face_and_never_in_a_gate_opening():
    # soccer_field_changed: ten yawed gates, a box and a cylinder (open3d's ray parity called
    # points in gate 5's opening inside there)
    from services.sim.world import gate_bars

    w = World(load_scenario("soccer_field_changed"), nthreads=1)
    rng = np.random.default_rng(3)
    for g in w.scenario.gates:
        up = np.array([0.0, 0.0, 1.0])
        k = rng.uniform(-1, 1, (500, 3)) * [0.3, g.inner[0] / 2 - 0.01, g.inner[1] / 2 - 0.01]
        opening = g.center + k[:, :1] * g.normal + k[:, 1:2] * g.lateral + k[:, 2:] * up
        assert not w.inside(opening).any(), g.name
        for c, size, yaw in gate_bars(g):
            axes = np.array([[math.cos(yaw), math.sin(yaw), 0.0], [-math.sin(yaw), math.cos(yaw), 0.0], up])
            assert w.inside(c[None])[0]
            for i, (a, half) in enumerate(zip(axes, np.asarray(size) / 2)):
                for sign in (-1, 1):
                    assert w.inside((c + sign * (half - 0.01) * a)[None])[0]
                    if i == 0:   # across the frame's thickness (along the other axes a bar meets its neighbour)
                        assert not w.inside((c + sign * (half + 0.01) * a)[None])[0]
    box, cyl = w.scenario.obstacles[1], w.scenario.obstacles[0]
    assert box.kind == "box" and cyl.kind == "cylinder"
    for sign in (-1, 1):
        for i in range(3):
            e = np.eye(3)[i] * sign * box.size[i] / 2
            assert w.inside((box.center + 0.99 * e)[None])[0] and not w.inside((box.center + 1.01 * e)[None])[0]
    ang = rng.uniform(0, 2 * math.pi, 200)
    ring = np.column_stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)])
    assert w.inside(cyl.center + (cyl.radius - 0.01) * ring).all()
    assert not w.inside(cyl.center + (cyl.radius + 0.01) * ring).any()
    assert not w.inside(cyl.center + np.array([[0.0, 0.0, cyl.height / 2 + 0.01]]))[0]
    # far from every solid, and on the floor: outside
    assert not w.inside(np.array([[1.0, 1.0, 1.0], [20.0, 20.0, 0.0]])).any()
