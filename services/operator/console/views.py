"""What the console shows, computed from the operator's data: pure functions, no transport.

The operator node calls these and hands the results to :class:`ConsoleServer`
(``publish_overlay`` / ``publish_map``):

- :func:`overlay_payload`: the guidance point and the replanned (and reference) path
  projected into the FPV frame, in normalized image coordinates (u, v);
- :func:`map_payload`: the top-down mini-map (gates, observed obstacles, reference and
  current trajectories, vehicle), world frame x east, y north, metres;
- :class:`ObservedObstacles`: occupied cells of the mapper's EDF tiles, flattened to a
  coarse 2-D grid for the map.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from common.camera import PinholeCamera
from common.geometry import quat_to_rot, quat_to_yaw

__all__ = ["project_to_image", "overlay_payload", "sample_xy", "sample_xyz", "map_payload", "ObservedObstacles"]

MIN_DEPTH_M = 0.05  # points closer to (or behind) the camera plane are not drawn


def project_to_image(points_world, camera: PinholeCamera, cam_p, cam_q) -> np.ndarray:
    """World points (N, 3) m -> normalized image coordinates (N, 2) ``(u, v)`` (fractions of
    width / height, origin top-left; may lie outside [0, 1]) seen by ``camera`` at pose
    ``cam_p`` (3,) m, ``cam_q`` (4,) (w, x, y, z) camera frame -> world. Points less than
    ``MIN_DEPTH_M`` in front of the camera get NaN."""
    pts = np.asarray(points_world, dtype=float).reshape(-1, 3)
    rot = quat_to_rot(np.asarray(cam_q, dtype=float))
    in_cam = (pts - np.asarray(cam_p, dtype=float)) @ rot  # row-vector form of R^T (p - c)
    pixels, depth = camera.project(in_cam)
    uv = pixels / np.array([camera.width, camera.height], dtype=float)
    uv[~(depth > MIN_DEPTH_M)] = np.nan
    return uv


def _polyline(uv: np.ndarray) -> list:
    """(N, 2) with NaN rows -> a JSON list where unusable points are None (a pen lift)."""
    return [None if not np.all(np.isfinite(row)) else [float(row[0]), float(row[1])] for row in uv]


def overlay_payload(camera: PinholeCamera, cam_p, cam_q, frame_seq: int, guidance=None, path=None,
                    reference=None) -> dict:
    """The FPV overlay for one frame: ``guidance`` (3,) m world point or None, ``path`` /
    ``reference`` (N, 3) m world polylines or None, all projected with the frame's camera
    and pose. Returns ``{"frame_seq", "guidance": [u, v] | None, "path": [...],
    "reference": [...]}`` for ``ConsoleServer.publish_overlay``."""
    out = {"frame_seq": int(frame_seq), "guidance": None, "path": [], "reference": []}
    if guidance is not None:
        uv = project_to_image(np.asarray(guidance, dtype=float).reshape(1, 3), camera, cam_p, cam_q)[0]
        out["guidance"] = [float(uv[0]), float(uv[1])] if np.all(np.isfinite(uv)) else None
    for key, points in (("path", path), ("reference", reference)):
        if points is not None and len(points):
            out[key] = _polyline(project_to_image(points, camera, cam_p, cam_q))
    return out


def sample_xyz(trajectory, t_from: float | None = None, t_to: float | None = None, step_s: float = 0.1) -> np.ndarray:
    """Positions (M, 3) m of a trajectory (anything with ``t0``, ``t_end`` and
    ``__call__(t (M,)) -> (M, 3)``, e.g. ``UniformBSpline``) every ``step_s`` s on
    ``[t_from, t_to]`` clipped to its valid span."""
    if not step_s > 0:
        raise ValueError(f"step_s must be > 0 s, got {step_s!r}")
    t0, t1 = float(trajectory.t0), float(trajectory.t_end)
    a = t0 if t_from is None else min(max(float(t_from), t0), t1)
    b = t1 if t_to is None else min(max(float(t_to), t0), t1)
    if b <= a:
        return np.empty((0, 3))
    n = max(2, int(math.ceil((b - a) / step_s)) + 1)
    return np.asarray(trajectory(np.linspace(a, b, n)), dtype=float).reshape(n, 3)


def sample_xy(trajectory, t_from: float | None = None, t_to: float | None = None, step_s: float = 0.1) -> np.ndarray:
    """:func:`sample_xyz` flattened to the map: (M, 2) m."""
    return sample_xyz(trajectory, t_from, t_to, step_s)[:, :2]


def _xy_list(points) -> list:
    if points is None:
        return []
    pts = np.asarray(points, dtype=float)
    if pts.size == 0:
        return []
    pts = pts.reshape(len(pts), -1)[:, :2]
    return np.round(pts[np.all(np.isfinite(pts), axis=1)], 3).tolist()


def map_payload(scenario, vehicle_p=None, vehicle_q=None, reference=None, trajectory=None, obstacles=None,
                guidance=None) -> dict:
    """The mini-map: the ``scenario``'s world size and gates (``common.scenario.Scenario``),
    ``vehicle_p`` (3,) m and attitude ``vehicle_q`` (4,) (w, x, y, z; only the yaw is
    drawn), ``reference`` / ``trajectory`` (M, 2 or 3) m polylines, ``obstacles`` (K, 2)
    m observed occupied points, ``guidance`` (3,) m. For ``ConsoleServer.publish_map``."""
    out = {
        "world_size": [float(x) for x in scenario.world_size],
        "gates": [[float(g.center[0]), float(g.center[1]), float(g.yaw), float(g.inner[0] + 2 * g.frame)]
                  for g in scenario.gates],
        "gate_names": [g.name for g in scenario.gates],
        "reference": _xy_list(reference),
        "trajectory": _xy_list(trajectory),
        "obstacles": _xy_list(obstacles),
        "vehicle": None,
        "guidance": None,
    }
    if vehicle_p is not None:
        p = np.asarray(vehicle_p, dtype=float).reshape(3)
        yaw = 0.0 if vehicle_q is None else float(quat_to_yaw(np.asarray(vehicle_q, dtype=float)))
        if np.all(np.isfinite(p)) and math.isfinite(yaw):
            out["vehicle"] = [float(p[0]), float(p[1]), yaw]
    if guidance is not None:
        g = np.asarray(guidance, dtype=float).reshape(3)
        if np.all(np.isfinite(g)):
            out["guidance"] = [float(g[0]), float(g[1])]
    return out


class ObservedObstacles:
    """What the mapper has seen as occupied, for the map: per EDF tile, the (x, y) centres
    of the ``cell``-sized map cells that hold an occupied voxel between ``z_range``.

    A tile update replaces that tile's cells (space cleared by the mapper disappears).
    """

    def __init__(self, cell: float = 0.25, z_range: tuple[float, float] = (0.15, 10.0), max_points: int = 20000):
        if not cell > 0:
            raise ValueError(f"cell must be > 0 m, got {cell!r}")
        self.cell = float(cell)  # m, map grid cell
        self.z_range = (float(z_range[0]), float(z_range[1]))  # m, heights that count (the floor does not)
        self.max_points = int(max_points)
        self._tiles: dict[tuple, np.ndarray] = {}  # tile index (or ('points',)) -> (K, 2) cell centres

    def update(self, index: Sequence[int], distances: np.ndarray, origin, resolution: float, tile_size: int) -> None:
        """One tile: ``index`` (ix, iy, iz), ``distances`` (T, T, T) m indexed [x, y, z],
        layout ``origin`` (3,) m, ``resolution`` m per voxel, ``tile_size`` T."""
        d = np.asarray(distances, dtype=np.float32)
        occupied = np.argwhere(d <= 0.5 * resolution)
        key = tuple(int(i) for i in index)
        if occupied.size == 0:
            self._tiles.pop(key, None)
            return
        corner = np.asarray(origin, dtype=float) + np.asarray(key, dtype=float) * tile_size * resolution
        centres = corner + (occupied + 0.5) * resolution
        keep = (centres[:, 2] >= self.z_range[0]) & (centres[:, 2] <= self.z_range[1])
        cells = np.unique(np.floor(centres[keep, :2] / self.cell).astype(np.int64), axis=0)
        if len(cells) == 0:
            self._tiles.pop(key, None)
        else:
            self._tiles[key] = (cells + 0.5) * self.cell

    def add_points(self, points) -> None:
        """Occupied world points (N, 3) m seen directly (a depth cloud, say): their cells
        are added for good (no tile will clear them)."""
        pts = np.asarray(points, dtype=float).reshape(-1, 3)
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        pts = pts[(pts[:, 2] >= self.z_range[0]) & (pts[:, 2] <= self.z_range[1])]
        if len(pts) == 0:
            return
        cells = (np.floor(pts[:, :2] / self.cell) + 0.5) * self.cell
        old = self._tiles.get(("points",))
        self._tiles[("points",)] = np.unique(cells if old is None else np.concatenate([old, cells]), axis=0)

    def points(self) -> np.ndarray:
        """(K, 2) m, at most ``max_points`` (evenly thinned when there are more)."""
        if not self._tiles:
            return np.empty((0, 2))
        pts = np.unique(np.concatenate(list(self._tiles.values())), axis=0)
        if len(pts) > self.max_points:
            pts = pts[np.linspace(0, len(pts) - 1, self.max_points).astype(int)]
        return pts
