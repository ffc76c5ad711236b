"""The mapper core: depth frames -> occupancy with free-space clearing -> truncated EDF tiles.

Pure (no transport), deterministic given its inputs.  Per frame (:meth:`MapperCore.integrate`):

1. **Validate** the frame (points (N, 3) finite, N <= ``max_points``, pose, range): a bad
   frame raises ValueError and changes nothing (the node logs, counts and drops it).
2. **Hits**: points within the sensing range of the camera and inside the mapped box
   -> distinct voxels.  Sort-unique on packed int64 keys (numpy, no Python loop) rather
   than open3d's tensor ``voxel_down_sample``: the two give the same voxels (open3d's grid
   is aligned at the origin too), but open3d takes ~10x longer here (0.8 vs 9 ms on a
   9 000-point frame, 30+ ms on a full 76 800-point frame; ``htp bench mapper``), and
   the stage must fit a 30 ms budget.  ``downsample = "open3d"`` selects it anyway.
3. **Clearing**: the occupied voxels near the camera are projected into the frame's
   range image and those seen through lose log-odds (see services/mapper/occupancy.py).
4. **EDF**: only voxels whose occupied *state* flipped cause work (log-odds reinforcement
   of an already occupied voxel changes nothing).  They are grouped into connected
   clusters (on 0.4 m blocks).  A cluster of voxels that became *free* gets its d_max
   neighbourhood recomputed by one exact EDT over that box grown by a halo of
   ``ceil(d_max / resolution)`` voxels (cropped to the occupied voxels that matter).  A
   cluster of voxels that became *occupied* needs no halo: distances can only drop, so
   the new field is ``min(old, distance to the new voxels)``, evaluated over the new
   voxels' d_max neighbourhood -- by an EDT of that box, or, for a handful of voxels,
   directly (a separable sum of squares per voxel), whichever is cheaper.  EDT engine:
   the ``edt`` package (1.6-2x faster than ``scipy.ndimage.distance_transform_edt`` here,
   BENCHMARKS.md), scipy as the fallback.  Everything is truncated at ``d_max``, so
   distances are exact across tile borders and equal a from-scratch EDT of the current
   occupancy (tested).  A tile whose quantized distances did not change is not
   re-published.

EDF values are distances between voxel centres (the occupied voxel's centre stands for
the surface inside it), at most half a voxel diagonal (0.043 m at 0.05 m) from the true
surface distance; a surface on a voxel boundary (the floor at z = 0, whose returns are
clamped into the z = 0 voxel layer) reads half a voxel (0.025 m) too close, which errs on
the safe side.  Measured on the soccer-field course: |error| p50 1.9-2.5 cm, 98-99.6 % <= 5 cm.

Tile existence: a tile is created the first time it holds a distance below ``d_max``;
tiles that were never near an obstacle do not exist (they read as free under the
client's policy, which is what they are).  A tile whose obstacle went away is kept and
re-published as all-``d_max`` so clients drop the old obstacle.

Versions: the updates of frame k carry version ``version_base + 2k`` (tiles near new
obstacle voxels, published first) or ``version_base + 2k + 1`` (tiles near cleared ones), so
a tile's versions strictly increase.  A node should pass a wall-clock ``version_base``
(e.g. ``time.time_ns() // 1000``) so a restarted mapper's tiles supersede those a
running planner still holds.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
from scipy import ndimage

from common.camera import PinholeCamera
from common.edf import QUANT_MAX, TileLayout, TileUpdate, dequantize, encode_tile, quantize
from common.geometry import Pose
from services.mapper.config import MapperConfig
from services.mapper.occupancy import OccupancyGrid, RangeImage, pack_keys, unique_voxels

BRUTE_FORCE_RATIO = 8  # direct distances when (added voxels x cube volume) <= this x EDT box volume
CLUSTER_BLOCK = 8  # voxels; changed voxels are grouped on blocks this big (0.4 m) into EDT boxes

try:  # the faster EDT (measured in `htp bench mapper`); scipy is the fallback
    import edt as _edt_pkg
except ImportError:  # pragma: no cover - depends on the environment
    _edt_pkg = None


def truncated_edt(occupied: np.ndarray, resolution: float, d_max: float, method: str = "auto") -> np.ndarray:
    """Exact Euclidean distance (m, float32, same shape) from every voxel centre of the
    bool grid ``occupied`` (X, Y, Z) to the nearest occupied voxel centre, truncated at
    ``d_max``.  Space outside the grid counts as free.  ``method``: "edt", "scipy" or "auto"."""
    if not occupied.any():
        return np.full(occupied.shape, d_max, dtype=np.float32)
    if method == "auto":
        method = "edt" if _edt_pkg is not None else "scipy"
    if method == "edt":
        if _edt_pkg is None:
            raise ValueError("edt_method 'edt' needs the edt package (pip install edt)")
        free = np.ascontiguousarray(~occupied, dtype=np.uint8)
        dist = _edt_pkg.edt(free, anisotropy=(resolution,) * 3, black_border=False, parallel=1)
    elif method == "scipy":
        dist = ndimage.distance_transform_edt(~occupied, sampling=resolution)
    else:
        raise ValueError(f"unknown EDT method {method!r} (edt, scipy, auto)")
    return np.minimum(dist, d_max).astype(np.float32, copy=False)


@dataclass(frozen=True)
class MapperStats:
    """Counters: frames integrated, frames rejected, EDF tiles held, occupancy blocks,
    tiles published in total, memory held by the maps (bytes)."""

    frames: int
    rejected: int
    tiles: int
    occupancy_blocks: int
    tiles_published: int
    memory_bytes: int


@dataclass(frozen=True)
class _Frame:
    points: np.ndarray  # (N, 3) float64, finite, world frame, m
    pose: Pose  # camera pose
    range_max: float  # m
    camera: PinholeCamera | None


def _as_pose(pose: Any) -> Pose:
    if isinstance(pose, Pose):
        return pose
    if isinstance(pose, dict):
        p, q = pose.get("p"), pose.get("q")
    else:
        p, q = getattr(pose, "p", None), getattr(pose, "q", None)
    if p is None or q is None:
        raise ValueError(f"depth frame: pose must have p (3,) and q (w, x, y, z), got {type(pose).__name__}")
    try:
        return Pose(np.asarray(p, dtype=float), np.asarray(q, dtype=float))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"depth frame: bad pose: {exc}") from None


def _as_camera(frame: Any) -> PinholeCamera | None:
    camera = getattr(frame, "camera", None)
    if camera is None and getattr(frame, "K", None) is not None:
        try:
            fx, fy, cx, cy = (float(v) for v in frame.K)
            camera = PinholeCamera(int(frame.width), int(frame.height), fx, fy, cx, cy)
        except (TypeError, ValueError, AttributeError) as exc:
            raise ValueError(f"depth frame: bad camera intrinsics (K, width, height): {exc}") from None
    if camera is not None and not isinstance(camera, PinholeCamera):
        raise ValueError(f"depth frame: camera must be a PinholeCamera, got {type(camera).__name__}")
    return camera


class MapperCore:
    """Depth frames in, EDF tile updates out.  ``config``: :class:`MapperConfig`;
    ``version_base``: added to every tile version (see the module docstring)."""

    def __init__(self, config: MapperConfig | None = None, version_base: int = 0):
        self.config = config or MapperConfig()
        c = self.config
        # Layout origin one voxel below the mapped box's corner: the voxel layer under the
        # floor (and beside the box's low walls) then lies in the first tiles, so queries
        # right down to z = 0 interpolate between computed samples at no extra tile.
        self._world_lo = np.asarray(c.world_min, dtype=np.float64)
        self._world_hi = np.asarray(c.world_max, dtype=np.float64)
        self.layout = TileLayout(c.resolution, c.tile_size, tuple(self._world_lo - c.resolution))
        self.d_max = float(c.d_max)
        self.version_base = int(version_base)
        vox_lo = np.full(3, 1, dtype=np.int64)  # the box's first voxel
        vox_hi = 1 + np.ceil((self._world_hi - self._world_lo) / c.resolution - 1e-9).astype(np.int64)
        self.grid = OccupancyGrid(self.layout, c.occupancy, vox_lo, vox_hi)
        self._tile_lo = (vox_lo - 1) // c.tile_size  # tiles overlapping the box grown by a voxel
        self._tile_hi = vox_hi // c.tile_size + 1
        self._halo = int(math.ceil(c.d_max / c.resolution - 1e-9))  # voxels
        self._edf: dict[tuple[int, int, int], tuple[int, np.ndarray | None]] = {}  # tile -> (version, codes|None=free)
        self._frames = 0
        self._rejected = 0
        self._published = 0
        self.last_timing_ms: dict[str, float] = {}
        self.last_dirty_tiles = 0
        self.last_edt_boxes = 0
        self.last_changed = (0, 0)  # voxels that became occupied, free in the last frame

    # ------------------------------------------------------------------ validation
    def _validate(self, frame: Any) -> _Frame:
        c = self.config
        points = getattr(frame, "points", None)
        if points is None:
            raise ValueError("depth frame: missing points")
        try:
            points = np.asarray(points)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"depth frame: points are not an array: {exc}") from None
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"depth frame: points must have shape (N, 3), got {points.shape}")
        if not np.issubdtype(points.dtype, np.floating):
            raise ValueError(f"depth frame: points must be floating point, got {points.dtype}")
        if len(points) > c.max_points:
            raise ValueError(f"depth frame: {len(points)} points, at most {c.max_points} accepted")
        if not np.isfinite(points).all():
            raise ValueError("depth frame: points contain NaN or inf")
        range_max = getattr(frame, "range_max", c.range_max)
        try:
            range_max = float(range_max)
        except (TypeError, ValueError):
            raise ValueError(f"depth frame: range_max must be a number, got {range_max!r}") from None
        if not (math.isfinite(range_max) and range_max > 0):
            raise ValueError(f"depth frame: range_max must be positive and finite, got {range_max!r}")
        pose = _as_pose(getattr(frame, "pose", None))
        camera = _as_camera(frame)
        return _Frame(points.astype(np.float64, copy=False), pose, min(range_max, c.range_max), camera)

    # ------------------------------------------------------------------ per frame
    def integrate(self, frame: Any, on_added: Callable[[list[TileUpdate]], None] | None = None) -> list[TileUpdate]:
        """Integrate one depth frame (anything with ``points`` (N, 3) world m, ``pose``
        (camera pose, .p/.q), ``range_max`` m and optionally ``camera`` (PinholeCamera) or
        ``K``/``width``/``height``); returns the tiles whose distances changed.
        Raises ValueError (nothing changed) for a malformed or oversize frame.

        New obstacles first: the hits and the tiles near the voxels that became occupied
        are done before the free-space clearing (which takes 4 ms a frame at its median
        in flight, BENCHMARKS.md "Mapper") and the tiles near the voxels it frees.  With
        ``on_added``, the first batch is handed to it as soon as it is ready (a node
        publishes it at once) and only the second is returned; without, both are
        returned together.  The second batch's versions are higher, so a tile in both
        ends at its final distances either way."""
        t0 = time.perf_counter()
        try:
            f = self._validate(frame)
        except ValueError:
            self._rejected += 1
            raise
        self._frames += 1
        self.last_dirty_tiles = self.last_edt_boxes = 0
        t1 = time.perf_counter()
        hits = self._hit_voxels(f)
        # Hits before clearing: the two touch disjoint voxels (a voxel hit now is never
        # seen free), so the occupancy is the same in either order.
        occupied = self.grid.integrate_hits(hits)
        t2 = time.perf_counter()
        added = self._update_edf(occupied, np.zeros((0, 3), dtype=np.int64), phase=0)
        t3 = time.perf_counter()
        if on_added is not None and added:
            on_added(added)
        t4 = time.perf_counter()
        cleared = self._clear(f, hits)
        t5 = time.perf_counter()
        removed = self._update_edf(np.zeros((0, 3), dtype=np.int64), cleared, phase=1)
        t6 = time.perf_counter()
        self.last_changed = (len(occupied), len(cleared))
        self._published += len(added) + len(removed)
        self.last_timing_ms = {"validate": (t1 - t0) * 1e3, "hits": (t2 - t1) * 1e3, "added": (t3 - t1) * 1e3,
                               "occupancy": (t5 - t4) * 1e3, "edf": (t3 - t2 + t6 - t5) * 1e3,
                               "total": (t6 - t0) * 1e3}
        return removed if on_added is not None else added + removed

    def _hit_voxels(self, f: _Frame) -> np.ndarray:
        """Distinct voxels (M, 3) of the points within range and inside the mapped box."""
        c = self.config
        pts = f.points
        in_range = np.einsum("ij,ij->i", pts - f.pose.p, pts - f.pose.p) <= f.range_max**2
        margin = c.world_margin
        in_box = np.all((pts >= self._world_lo - margin) & (pts <= self._world_hi + margin), axis=1)
        pts = pts[in_range & in_box]
        # Clamp the returns just outside the box (the floor at z = -1e-7) into its boundary voxels.
        pts = np.clip(pts, self._world_lo, self._world_hi - 1e-6 * c.resolution)
        if c.downsample == "open3d":
            import open3d as o3d

            cloud = o3d.t.geometry.PointCloud(o3d.core.Tensor(pts.astype(np.float32)))
            pts = cloud.voxel_down_sample(c.resolution).point.positions.numpy().astype(np.float64)
            return self._thicken(f, self.layout.voxel_index(pts))  # centroids stay in their voxel
        return self._thicken(f, unique_voxels(self.layout.voxel_index(pts)))

    def _thicken(self, f: _Frame, hits: np.ndarray) -> np.ndarray:
        """``hits`` (M, 3) voxel indices plus the voxels up to ``solid_depth`` m behind each
        along its ray from the camera (steps of one voxel), clipped to the mapped box.

        Why: a depth camera sees only the near shell of a solid.  With unobserved space
        free, a pole reads as a thin arc, and a path through its middle is ~its radius
        from that arc -- above the planner's epsilon, so it would be judged safe.  Solids
        the vehicle can meet are thicker than ``solid_depth`` (0.2 m: gate bars are 0.2 m,
        poles >= 0.4 m across), so assuming a few voxels of solid behind each return makes
        them read solid, and seldom closes free space (an extension never reaches past a
        surface the camera saw in front of it: that surface would have returned instead)."""
        c = self.config
        n = int(math.floor(c.solid_depth / c.resolution + 1e-9))
        if n <= 0 or len(hits) == 0:
            return hits
        centers = self.layout.voxel_center(hits)
        ray = centers - f.pose.p
        ray /= np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-9)
        steps = np.arange(1, n + 1, dtype=float) * c.resolution
        behind = (centers[None, :, :] + steps[:, None, None] * ray[None, :, :]).reshape(-1, 3)
        behind = np.clip(behind, self._world_lo, self._world_hi - 1e-6 * c.resolution)
        return unique_voxels(np.concatenate([hits, self.layout.voxel_index(behind)]))

    def _clear(self, f: _Frame, hits: np.ndarray) -> np.ndarray:
        """Projective free-space clearing of the occupied voxels near the camera; returns the
        voxels that became free."""
        c = self.config
        rot = f.pose.rotation
        cand = self.grid.occupied_in_view(f.pose.p, rot[:, 2], f.range_max + c.resolution)
        if len(cand) == 0 or (len(f.points) == 0 and (f.camera is None or not c.clear_no_return)):
            return np.zeros((0, 3), dtype=np.int64)  # nothing to clear, or no evidence
        cand_cam = (self.layout.voxel_center(cand) - f.pose.p) @ rot
        points_cam = (f.points - f.pose.p) @ rot
        if f.camera is not None:
            no_return = f.range_max if c.clear_no_return else 0.0
            image = RangeImage.pinhole(points_cam, f.camera, c.clear_block_px, no_return)
        else:
            image = RangeImage.angular(points_cam, c.clear_bin_rad)
        voxel_radius = 0.5 * math.sqrt(3.0) * c.resolution
        free = image.observed_free(cand_cam, voxel_radius, c.clear_margin, f.range_max)
        seen = cand[free]
        if len(seen) and len(hits):
            seen = seen[~np.isin(pack_keys(seen), pack_keys(hits))]  # a voxel hit now is not free
        return self.grid.integrate_misses(seen)

    # ------------------------------------------------------------------ EDF
    def _clusters(self, voxels: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """Voxel boxes [lo, hi) around the connected groups of ``voxels`` (M, 3), grouped on
        blocks of :data:`CLUSTER_BLOCK` voxels (26-connectivity), so that separate objects
        get separate (small) EDT boxes."""
        blocks = unique_voxels(voxels // CLUSTER_BLOCK)
        b_lo = blocks.min(axis=0)
        mask = np.zeros(tuple(blocks.max(axis=0) - b_lo + 1), dtype=bool)
        mask[tuple((blocks - b_lo).T)] = True
        labels, _ = ndimage.label(mask, structure=np.ones((3, 3, 3), dtype=bool))
        label_of = labels[tuple((voxels // CLUSTER_BLOCK - b_lo).T)]
        order = np.argsort(label_of, kind="stable")
        starts = np.flatnonzero(np.r_[True, np.diff(label_of[order]) != 0])
        groups = np.split(voxels[order], starts[1:])
        return [(g.min(axis=0), g.max(axis=0) + 1) for g in groups]

    def _update_edf(self, added: np.ndarray, removed: np.ndarray, phase: int = 0) -> list[TileUpdate]:
        """Update the tiles near voxels that became occupied (``added``) or free (``removed``).

        Removals: the box within d_max of the removed voxels is recomputed from the
        occupancy of that box plus a d_max halo.  Additions need no halo: the new field is
        ``min(old, distance to the added voxels)`` (exact for a truncated EDT), and the
        distance to the added voxels only matters within d_max of them.  Given both, removals
        go first, so the additions are merged into already-exact values; :meth:`integrate`
        calls it with the additions (``phase`` 0) and then with the removals (``phase`` 1),
        whose boxes are recomputed from the occupancy, the new voxels included.  The updates
        carry version ``version_base + 2 * frames + phase``."""
        h = self._halo
        work: dict[tuple[int, int, int], np.ndarray] = {}
        n_boxes = 0
        if len(removed):
            for lo, hi in self._clusters(removed):
                out_lo, out_hi = self._clip_to_tiles(lo - h, hi + h)
                if np.any(out_hi <= out_lo):
                    continue
                self._write_box(work, out_lo, self._edt_box(out_lo, out_hi), merge_min=False)
                n_boxes += 1
        if len(added):
            for lo, hi in self._clusters(added):
                out_lo, out_hi = self._clip_to_tiles(lo - h, hi + h)
                if np.any(out_hi <= out_lo):
                    continue
                inside = added[np.all((added >= out_lo) & (added < out_hi), axis=1)]
                # Direct distances cost ~5 ns per voxel of each added voxel's d_max cube, an EDT
                # ~40 ns per voxel of the box (measured): pick the cheaper.
                if len(inside) * (2 * h + 1) ** 3 <= BRUTE_FORCE_RATIO * np.prod(out_hi - out_lo):
                    dist = self._distance_to_voxels(out_lo, out_hi, inside)
                else:
                    occ = np.zeros(tuple(out_hi - out_lo), dtype=bool)
                    occ[tuple((inside - out_lo).T)] = True
                    dist = truncated_edt(occ, self.config.resolution, self.d_max, self.config.edt_method)
                self._write_box(work, out_lo, dist, merge_min=True)
                n_boxes += 1
        self.last_dirty_tiles += len(work)
        self.last_edt_boxes += n_boxes
        version = self.version_base + 2 * self._frames + phase
        updates = []
        for tile, codes in work.items():
            update = self._store(tile, codes, version)
            if update is not None:
                updates.append(update)
        return updates

    def _distance_to_voxels(self, lo: np.ndarray, hi: np.ndarray, voxels: np.ndarray) -> np.ndarray:
        """Exact truncated distance (float32, m) over the voxel box [lo, hi) to a few voxels
        (M, 3): each voxel lowers the squared distance inside its own d_max cube, a
        separable sum of three 1-D squares.  Cheaper than an EDT of the whole box for a
        handful of voxels (the common case: a surface growing by a few voxels a frame)."""
        h = self._halo
        cap = (h + 1) ** 2
        d2 = np.full(tuple(hi - lo), cap, dtype=np.int32)
        for v in voxels:
            a = np.maximum(v - h, lo)
            b = np.minimum(v + h + 1, hi)
            sq = [(np.arange(a[i], b[i]) - v[i]) ** 2 for i in range(3)]
            cube = sq[0][:, None, None] + sq[1][None, :, None] + sq[2][None, None, :]
            view = d2[a[0] - lo[0] : b[0] - lo[0], a[1] - lo[1] : b[1] - lo[1], a[2] - lo[2] : b[2] - lo[2]]
            np.minimum(view, cube, out=view)
        return np.minimum(np.sqrt(d2, dtype=np.float32) * np.float32(self.config.resolution), np.float32(self.d_max))

    def _clip_to_tiles(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A voxel box clipped to the tiles that overlap the mapped box."""
        t = self.layout.tile_size
        return np.maximum(lo, self._tile_lo * t), np.minimum(hi, self._tile_hi * t)

    def _write_box(self, work: dict, lo: np.ndarray, values: np.ndarray, merge_min: bool) -> None:
        """Write float distances over the voxel box starting at ``lo`` into the working
        copies of the tiles it overlaps (replace, or keep the minimum)."""
        t = self.layout.tile_size
        hi = lo + np.asarray(values.shape)
        codes = quantize(values, self.d_max)
        t_lo, t_hi = lo // t, (hi - 1) // t
        for ix in range(t_lo[0], t_hi[0] + 1):
            for iy in range(t_lo[1], t_hi[1] + 1):
                for iz in range(t_lo[2], t_hi[2] + 1):
                    tile = (ix, iy, iz)
                    first = np.array(tile, dtype=np.int64) * t
                    a, b = np.maximum(lo, first), np.minimum(hi, first + t)
                    src = codes[a[0] - lo[0] : b[0] - lo[0], a[1] - lo[1] : b[1] - lo[1], a[2] - lo[2] : b[2] - lo[2]]
                    block = work.get(tile)
                    if block is None:
                        if merge_min and src.min() == QUANT_MAX:
                            continue  # nothing near: min() would change nothing
                        held = self._edf.get(tile)
                        block = held[1].copy() if held is not None and held[1] is not None else \
                            np.full((t, t, t), QUANT_MAX, dtype=np.uint16)
                        work[tile] = block
                    dst = block[a[0] - first[0] : b[0] - first[0], a[1] - first[1] : b[1] - first[1],
                                a[2] - first[2] : b[2] - first[2]]
                    if merge_min:
                        np.minimum(dst, src, out=dst)
                    else:
                        dst[...] = src

    def _edt_box(self, out_lo: np.ndarray, out_hi: np.ndarray) -> np.ndarray:
        """Truncated distances (float32, m) over the voxel box [out_lo, out_hi), from the
        occupancy of the box grown by the d_max halo."""
        h = self._halo
        in_lo, in_hi = out_lo - h, out_hi + h
        occ = self.grid.occupied_dense(in_lo, in_hi)
        if not occ.any():
            return np.full(tuple(out_hi - out_lo), self.d_max, dtype=np.float32)
        # Crop the input to the output box plus the occupied voxels of the halo: exact,
        # since voxels outside the crop are free and free voxels do not change distances.
        axes_lo, axes_hi = [], []
        for axis in range(3):
            other = tuple(i for i in range(3) if i != axis)
            nz = np.flatnonzero(occ.any(axis=other))
            axes_lo.append(min(nz[0], h))
            axes_hi.append(max(nz[-1] + 1, occ.shape[axis] - h))
        sub = occ[axes_lo[0] : axes_hi[0], axes_lo[1] : axes_hi[1], axes_lo[2] : axes_hi[2]]
        dist = truncated_edt(sub, self.config.resolution, self.d_max, self.config.edt_method)
        o = [h - axes_lo[i] for i in range(3)]
        n = out_hi - out_lo
        return dist[o[0] : o[0] + n[0], o[1] : o[1] + n[1], o[2] : o[2] + n[2]]

    def _store(self, tile: tuple[int, int, int], codes: np.ndarray, version: int) -> TileUpdate | None:
        all_free = bool(codes.min() == QUANT_MAX)
        held = self._edf.get(tile)
        if held is None:
            if all_free:
                return None  # never near an obstacle: the tile need not exist
        else:
            old = held[1]
            if (old is None and all_free) or (old is not None and np.array_equal(old, codes)):
                return None
        self._edf[tile] = (version, None if all_free else codes)
        return TileUpdate(tile, version, self._distances(codes if not all_free else None))

    def _distances(self, codes: np.ndarray | None) -> np.ndarray:
        t = self.layout.tile_size
        if codes is None:
            return np.full((t, t, t), self.d_max, dtype=np.float32)
        return dequantize(codes, self.d_max)

    # ------------------------------------------------------------------ outputs
    def snapshot(self) -> list[TileUpdate]:
        """Every current tile (including all-free tiles that once held an obstacle)."""
        return [TileUpdate(tile, version, self._distances(codes)) for tile, (version, codes) in self._edf.items()]

    def encode(self, update: TileUpdate) -> dict[str, Any]:
        """The wire dict of an update (common.edf.encode_tile with this mapper's layout)."""
        return encode_tile(update, self.layout, self.d_max)

    @property
    def stats(self) -> MapperStats:
        edf_bytes = sum(codes.nbytes for _, codes in self._edf.values() if codes is not None)
        return MapperStats(frames=self._frames, rejected=self._rejected, tiles=len(self._edf),
                           occupancy_blocks=self.grid.n_blocks, tiles_published=self._published,
                           memory_bytes=int(self.grid.memory_bytes + edf_bytes))
