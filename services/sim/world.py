"""The scenario's world as triangle meshes, and exact distance / ray queries on them.

Object ids (docs/ARCHITECTURE.md): 0 = sky / nothing, 1 = floor, 100 + i = gate i,
200 + j = obstacle j (i, j zero-based indices into the scenario's gates and obstacles).
World frame x east, y north, z up, metres.

The solids are built as plain numpy vertex / triangle arrays (a box is 8 vertices and 12
triangles; a gate frame is four boxes) and handed to open3d's tensor TriangleMesh, so
every object is one mesh with one id.  Queries go through
``open3d.t.geometry.RaycastingScene`` (Embree BVH): exact unsigned distance and ray casts.
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np
import open3d as o3d

from common.scenario import Gate, Obstacle, Scenario

__all__ = ["ObjectKind", "WorldObject", "World", "build_world_meshes", "SKY_ID", "FLOOR_ID",
           "GATE_ID0", "OBSTACLE_ID0", "gate_id", "obstacle_id"]

SKY_ID = 0
FLOOR_ID = 1
GATE_ID0 = 100
OBSTACLE_ID0 = 200
FLOOR_MARGIN = 150.0      # m the floor extends beyond the world box, so the FPV sees a horizon
CYLINDER_SEGMENTS = 32    # facets around a cylinder: < 0.5 % radius error


def gate_id(i: int) -> int:
    return GATE_ID0 + int(i)


def obstacle_id(j: int) -> int:
    return OBSTACLE_ID0 + int(j)


class ObjectKind(Enum):
    FLOOR = "floor"
    GATE = "gate"
    OBSTACLE = "obstacle"


@dataclass(frozen=True)
class WorldObject:
    """One solid of the world: ``mesh`` is an open3d.t TriangleMesh in world coordinates."""

    name: str
    object_id: int
    kind: ObjectKind
    mesh: o3d.t.geometry.TriangleMesh


# -- mesh primitives (numpy) ------------------------------------------------------------
_BOX_CORNERS = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
# 12 outward-facing triangles (counter-clockwise seen from outside) over the corners above
_BOX_TRIANGLES = np.array([
    [0, 1, 3], [0, 3, 2],   # x = -0.5
    [4, 6, 7], [4, 7, 5],   # x = +0.5
    [0, 4, 5], [0, 5, 1],   # y = -0.5
    [2, 3, 7], [2, 7, 6],   # y = +0.5
    [0, 2, 6], [0, 6, 4],   # z = -0.5
    [1, 5, 7], [1, 7, 3],   # z = +0.5
])


def _rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def box_arrays(center, size, yaw: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """A box of extent ``size`` (3,) m, rotated by ``yaw`` rad about z, centred at
    ``center`` (3,) m: vertices (8, 3) and triangles (12, 3)."""
    v = (_BOX_CORNERS * np.asarray(size, float)) @ _rot_z(yaw).T + np.asarray(center, float)
    return v, _BOX_TRIANGLES.copy()


def cylinder_arrays(center, radius: float, height: float, segments: int = CYLINDER_SEGMENTS):
    """A closed vertical cylinder (axis along z through ``center``): vertices, triangles."""
    a = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    ring = np.stack([radius * np.cos(a), radius * np.sin(a)], -1)
    c = np.asarray(center, float)
    bottom = np.column_stack([ring, np.full(segments, -height / 2)])
    top = np.column_stack([ring, np.full(segments, height / 2)])
    v = np.vstack([bottom, top, [[0, 0, -height / 2], [0, 0, height / 2]]]) + c
    i = np.arange(segments)
    j = (i + 1) % segments
    nb, nt = 2 * segments, 2 * segments + 1
    tris = np.vstack([
        np.stack([i, j, segments + j], -1), np.stack([i, segments + j, segments + i], -1),   # side
        np.stack([np.full(segments, nb), j, i], -1),                                         # bottom
        np.stack([np.full(segments, nt), segments + i, segments + j], -1),                   # top
    ])
    return v, tris


def gate_bars(gate: Gate) -> list[tuple[np.ndarray, tuple[float, float, float], float]]:
    """The four bars of a gate frame around its opening, as boxes (centre (3,) m, size in
    gate axes (normal, lateral, up) m, yaw rad)."""
    w, h = gate.inner
    f = gate.frame
    lat, up = gate.lateral, np.array([0.0, 0.0, 1.0])
    bars = [  # (offset from the opening centre, size in gate axes (normal, lateral, up))
        (lat * (w / 2 + f / 2), (f, f, h + 2 * f)),
        (-lat * (w / 2 + f / 2), (f, f, h + 2 * f)),
        (up * (h / 2 + f / 2), (f, w, f)),
        (-up * (h / 2 + f / 2), (f, w, f)),
    ]
    return [(np.asarray(gate.center, float) + off, size, gate.yaw) for off, size in bars]


def gate_arrays(gate: Gate) -> tuple[np.ndarray, np.ndarray]:
    """The four bars of a gate frame around its opening: vertices, triangles."""
    return _merge([box_arrays(c, size, yaw) for c, size, yaw in gate_bars(gate)])


@dataclass(frozen=True)
class SolidShapes:
    """The solids' analytic shapes, for inside tests: oriented boxes (gate bars, box
    obstacles) -- centres (M, 3) m, half extents (M, 3) m in their own axes, yaws (M,) rad
    about z -- and upright cylinders -- centres (K, 3) m, radii (K,) m, half heights (K,) m."""

    box_c: np.ndarray
    box_h: np.ndarray
    box_yaw: np.ndarray
    cyl_c: np.ndarray
    cyl_r: np.ndarray
    cyl_h: np.ndarray

    @classmethod
    def of(cls, scenario: Scenario) -> "SolidShapes":
        boxes = [b for g in scenario.gates for b in gate_bars(g)]
        boxes += [(np.asarray(o.center, float), o.size, o.yaw) for o in scenario.obstacles if o.kind == "box"]
        cyls = [o for o in scenario.obstacles if o.kind == "cylinder"]
        return cls(np.array([b[0] for b in boxes], float).reshape(-1, 3),
                   0.5 * np.array([b[1] for b in boxes], float).reshape(-1, 3),
                   np.array([b[2] for b in boxes], float),
                   np.array([o.center for o in cyls], float).reshape(-1, 3),
                   np.array([o.radius for o in cyls], float), 0.5 * np.array([o.height for o in cyls], float))

    def inside(self, points: np.ndarray) -> np.ndarray:
        """Whether world points (N, 3) m lie inside (or on) any solid: bool (N,)."""
        p = np.asarray(points, float).reshape(-1, 3)
        d = p[:, None, :] - self.box_c[None]                              # (N, M, 3)
        c, s = np.cos(self.box_yaw), np.sin(self.box_yaw)
        local = np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1], d[..., 2]], axis=-1)
        in_box = np.all(np.abs(local) <= self.box_h[None], axis=-1).any(axis=1)
        e = p[:, None, :] - self.cyl_c[None]                              # (N, K, 3)
        in_cyl = ((np.hypot(e[..., 0], e[..., 1]) <= self.cyl_r[None])
                  & (np.abs(e[..., 2]) <= self.cyl_h[None])).any(axis=1)
        return in_box | in_cyl


def obstacle_arrays(ob: Obstacle) -> tuple[np.ndarray, np.ndarray]:
    if ob.kind == "box":
        return box_arrays(ob.center, ob.size, ob.yaw)
    if ob.kind == "cylinder":
        return cylinder_arrays(ob.center, ob.radius, ob.height)
    raise ValueError(f"unknown obstacle kind {ob.kind!r} (known: box, cylinder)")


def floor_arrays(world_size, margin: float = FLOOR_MARGIN) -> tuple[np.ndarray, np.ndarray]:
    """The ground plane z = 0 as one quad (two upward-facing triangles), grown by ``margin``."""
    x0, y0 = -margin, -margin
    x1, y1 = world_size[0] + margin, world_size[1] + margin
    v = np.array([[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]])
    return v, np.array([[0, 1, 2], [0, 2, 3]])


def _merge(parts):
    verts, tris, n = [], [], 0
    for v, t in parts:
        verts.append(v)
        tris.append(t + n)
        n += len(v)
    return np.vstack(verts), np.vstack(tris)


def _to_mesh(vertices: np.ndarray, triangles: np.ndarray) -> o3d.t.geometry.TriangleMesh:
    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32))
    mesh.triangle.indices = o3d.core.Tensor(np.ascontiguousarray(triangles, dtype=np.int32))
    return mesh


def build_world_meshes(scenario: Scenario) -> list[WorldObject]:
    """The floor, every gate frame and every obstacle of ``scenario`` as meshes, in id order."""
    objects = [WorldObject("floor", FLOOR_ID, ObjectKind.FLOOR, _to_mesh(*floor_arrays(scenario.world_size)))]
    for i, g in enumerate(scenario.gates):
        objects.append(WorldObject(g.name, gate_id(i), ObjectKind.GATE, _to_mesh(*gate_arrays(g))))
    for j, ob in enumerate(scenario.obstacles):
        objects.append(WorldObject(f"obstacle{j}:{ob.kind}", obstacle_id(j), ObjectKind.OBSTACLE,
                                   _to_mesh(*obstacle_arrays(ob))))
    return objects


@dataclass(frozen=True)
class RayHits:
    """Result of a ray cast over rays of shape (...): ``t_hit`` (...) float32 in units of
    the ray direction's length (inf where nothing is hit), ``object_ids`` (...) int32,
    ``normals`` (...,3) float32 unit world-frame face normals (zero where nothing is hit)."""

    t_hit: np.ndarray
    object_ids: np.ndarray
    normals: np.ndarray


class World:
    """The scenario's solids in RaycastingScenes: exact distances and ray casts.

    ``scene`` holds every object including the floor (distance queries, generic casts);
    ``object_scene`` holds everything but the floor, for the cameras, which intersect the
    floor plane z = 0 analytically and cast only the rays that can meet an object (see
    services/sim/sensors.py).  ``nthreads`` (0 = all cores) is passed to open3d."""

    def __init__(self, scenario: Scenario, nthreads: int = 0):
        self.scenario = scenario
        self.nthreads = int(nthreads)
        self.objects = build_world_meshes(scenario)
        self.scene = o3d.t.geometry.RaycastingScene(nthreads=self.nthreads)
        self.object_scene = o3d.t.geometry.RaycastingScene(nthreads=self.nthreads)
        self._id_lut = self._fill(self.scene, self.objects)
        self.solids = [o for o in self.objects if o.kind is not ObjectKind.FLOOR]
        self._solid_lut = self._fill(self.object_scene, self.solids)
        # corners (K, 8, 3) of the boxes bounding each solid part (gate bar, box, cylinder),
        # their world-aligned bounds (K, 3) and owning object ids (K,): for view culling
        parts = [(obj.object_id, corners) for obj, part in zip(self.solids, self._solid_sources())
                 for corners in part_boxes(part)]
        self.part_ids = np.array([pid for pid, _ in parts], dtype=np.int32)
        self.part_boxes = np.array([c for _, c in parts], dtype=float).reshape(-1, 8, 3)
        self.part_lo = self.part_boxes.min(axis=1)
        self.part_hi = self.part_boxes.max(axis=1)
        # thinnest edge (K,) m of each part box (corner 0 to its x, y, z neighbours 4, 2, 1)
        edges = self.part_boxes[:, [4, 2, 1], :] - self.part_boxes[:, :1, :]
        self.part_thickness = np.linalg.norm(edges, axis=-1).min(axis=1) if len(parts) else np.zeros(0)
        self._by_id = {obj.object_id: obj for obj in self.objects}
        self.shapes = SolidShapes.of(scenario)

    def _solid_sources(self):
        return list(self.scenario.gates) + list(self.scenario.obstacles)

    @staticmethod
    def _fill(scene, objects) -> np.ndarray:
        """Add meshes to a scene; returns the geometry id -> object id lookup, whose extra
        last slot is where open3d's INVALID_ID (no hit) is clipped to (-> sky)."""
        ids = [scene.add_triangles(obj.mesh) for obj in objects]
        lut = np.full(max(ids, default=-1) + 2, SKY_ID, dtype=np.int32)
        for gid, obj in zip(ids, objects):
            lut[gid] = obj.object_id
        return lut

    def object(self, object_id: int) -> WorldObject:
        return self._by_id[object_id]

    def name_of(self, object_id: int) -> str:
        return "sky" if object_id == SKY_ID else self._by_id[object_id].name

    def distance(self, points) -> np.ndarray:
        """Exact unsigned distance (N,) m from world points (N, 3) to the nearest surface."""
        p = np.ascontiguousarray(np.asarray(points, dtype=np.float32).reshape(-1, 3))
        return self.scene.compute_distance(o3d.core.Tensor(p), nthreads=self.nthreads).numpy()

    def inside(self, points) -> np.ndarray:
        """Whether world points (N, 3) m lie inside a solid (gate bar, obstacle): bool (N,);
        the floor is no solid (below it is out of bounds).  From the solids' analytic
        shapes, not open3d's ``compute_occupancy``: its ray-parity test called points in
        gate openings inside (measured: up to 24 of 2 000 random points in gate 5's opening
        of soccer_field_changed, with 1 or 3 rays)."""
        return self.shapes.inside(points)

    def signed_distance(self, points) -> np.ndarray:
        """Distance (N,) m from world points (N, 3) to the nearest surface, negative inside
        a solid (:meth:`distance` with the sign of :meth:`inside`)."""
        d = self.distance(points).astype(np.float64)
        d[self.inside(points)] *= -1.0
        return d

    def closest(self, points) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For world points (N, 3): distance (N,) m, closest surface points (N, 3), and the
        object ids (N,) int32 of the surfaces they lie on."""
        p = np.ascontiguousarray(np.asarray(points, dtype=np.float32).reshape(-1, 3))
        ans = self.scene.compute_closest_points(o3d.core.Tensor(p), nthreads=self.nthreads)
        cp = ans["points"].numpy()
        gid = np.minimum(ans["geometry_ids"].numpy().astype(np.int64), len(self._id_lut) - 1)
        return np.linalg.norm(cp - p, axis=-1), cp, self._id_lut[gid]

    def cast(self, rays, *, include_floor: bool = True) -> RayHits:
        """Cast rays (..., 6) = (origin xyz, direction xyz), world frame.  Directions need
        not be unit; ``t_hit`` is in multiples of each direction's length.  With
        ``include_floor=False`` the floor is invisible (the cameras add it analytically)."""
        r = np.asarray(rays, dtype=np.float32)
        if r.shape[-1] != 6:
            raise ValueError(f"rays must have shape (..., 6) = origin + direction, got {r.shape}")
        shape = r.shape[:-1]
        scene, lut = (self.scene, self._id_lut) if include_floor else (self.object_scene, self._solid_lut)
        if r.size == 0 or (not include_floor and not self.solids):
            return RayHits(np.full(shape, np.inf, np.float32), np.zeros(shape, np.int32),
                           np.zeros(shape + (3,), np.float32))
        ans = scene.cast_rays(o3d.core.Tensor(np.ascontiguousarray(r.reshape(-1, 6))), nthreads=self.nthreads)
        t_hit = ans["t_hit"].numpy()
        gid = np.where(np.isfinite(t_hit), np.minimum(ans["geometry_ids"].numpy().astype(np.int64), len(lut) - 1),
                       len(lut) - 1)
        return RayHits(t_hit.reshape(shape), lut[gid].reshape(shape),
                       ans["primitive_normals"].numpy().reshape(shape + (3,)))


def part_boxes(source) -> list[np.ndarray]:
    """Corner arrays (8, 3) of boxes that together bound a gate (its four bars) or an
    obstacle (its box; a cylinder's bounding box), corners ordered by (x, y, z) bits."""
    if isinstance(source, Gate):
        verts, _ = gate_arrays(source)
        return [verts[8 * k:8 * (k + 1)] for k in range(4)]
    if source.kind == "box":
        return [box_arrays(source.center, source.size, source.yaw)[0]]
    d = 2 * source.radius
    return [box_arrays(source.center, (d, d, source.height))[0]]
