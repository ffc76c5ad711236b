"""Sparse log-odds occupancy at the EDF's voxel grid, with projective free-space clearing.

Storage
-------
Voxels use the :class:`common.edf.TileLayout` of the EDF (0.05 m, 32^3 tiles).  A tile's
log-odds live in a dense int8 block (32 KiB) created on the first *hit* inside it; the
blocks sit in one pool array ``(K, T, T, T)`` addressed through a
:class:`common.edf.TileSlotMap`, so an update of thousands of voxels is one fancy-indexing
step.  Only tiles that contain a measured surface get a block, so the memory is bounded
by the observed surface area, not by the 55 x 40 x 5 m field (the whole field would be
3 500 blocks = 115 MB; a course's fly-by touches a few hundred).

Log-odds are stored in steps of :data:`LOGODDS_STEP` (0.05) in int8.  A voxel is
*occupied* when its log-odds exceed ``l_occupied``; unknown voxels are 0.

Free-space evidence is recorded only for voxels that hold occupied evidence.  Unknown
and free voxels read the same to the EDF (not occupied), and the EDF client treats
unobserved space as free, so marking the (hundreds of thousands of) free voxels of
every frustum would cost time and memory without changing a single distance.  What
matters -- a moved gate's old cells becoming free -- is exactly the update of occupied
voxels that the camera now sees through.

Projective clearing
-------------------
Instead of marching every ray (76 800 per 320 x 240 frame), the occupied voxels near
the camera are projected into a *range image* built from the frame's points, the way
TSDF integration projects voxels: a voxel at range ``rho`` whose pixel block saw a
surface at ``rho_meas`` is observed free when ``rho + margin < rho_meas``.  To be safe
at silhouettes and grazing angles the measured range is the *minimum* over the voxel's
image footprint (min-filtered images at a few footprint sizes), and voxels hit in the
same frame are never cleared.  Pixels without a return read as free up to the sensor
range when the camera model is known (the simulator drops returns beyond
``range_max``); without intrinsics the range image is binned over ray angles and
pixels without a return are unknown.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from common.camera import PinholeCamera
from common.edf import TileLayout, TileSlotMap

LOGODDS_STEP = 0.05  # log-odds per int8 unit
# Min-filter half-widths (in range-image blocks) of the footprint levels.
_FOOTPRINT_LEVELS = (0, 1, 2, 3, 4, 6, 8)
_NO_BLOCK = 0  # slot of "no block yet" (pool slot 0 is never written)


@dataclass(frozen=True)
class OccupancyParams:
    """Log-odds model.  Defaults: a single hit makes an unknown voxel occupied (the sim's
    depth is exact, and an obstacle must enter the map in the frame it is first seen);
    a saturated voxel seen through four times is free (0.2 s at 20 Hz)."""

    l_hit: float = 0.85  # log-odds added by a hit
    l_miss: float = -0.6  # log-odds added by a free observation
    l_min: float = -2.0  # clamp
    l_max: float = 2.0  # clamp
    l_occupied: float = 0.0  # occupied when log-odds > this

    def __post_init__(self) -> None:
        if not (self.l_hit > 0 and self.l_miss < 0):
            raise ValueError(f"OccupancyParams: need l_hit > 0 > l_miss, got {self.l_hit}, {self.l_miss}")
        if not (self.l_min <= self.l_occupied < self.l_max):
            raise ValueError("OccupancyParams: need l_min <= l_occupied < l_max")
        if max(abs(self.l_min), abs(self.l_max)) / LOGODDS_STEP > 127:
            raise ValueError(f"OccupancyParams: |l_min|, |l_max| must be <= {127 * LOGODDS_STEP}")
        if self.l_hit <= self.l_occupied:
            raise ValueError("OccupancyParams: a hit on an unknown voxel must make it occupied (l_hit > l_occupied)")

    def steps(self, value: float) -> int:
        return int(round(value / LOGODDS_STEP))


def pack_keys(keys: np.ndarray) -> np.ndarray:
    """Voxel indices (M, 3) int64 (|index| < 2^20) -> one sortable int64 per voxel (M,)."""
    k = keys.astype(np.int64) + (1 << 20)
    return (k[:, 0] << 42) | (k[:, 1] << 21) | k[:, 2]


def unpack_keys(packed: np.ndarray) -> np.ndarray:
    mask = (1 << 21) - 1
    return np.stack([(packed >> 42) & mask, (packed >> 21) & mask, packed & mask], axis=-1) - (1 << 20)


def unique_voxels(keys: np.ndarray) -> np.ndarray:
    """Distinct rows of voxel indices (M, 3) int64, sorted by packed key.

    Sort-and-compare on packed keys: ~1 ms for 76 800 points here, where ``np.unique(axis=0)``
    and open3d's voxel_down_sample take 8-35 ms (measured in ``htp bench mapper``)."""
    if len(keys) == 0:
        return keys.reshape(0, 3).astype(np.int64)
    packed = np.sort(pack_keys(keys))
    keep = np.empty(len(packed), dtype=bool)
    keep[0] = True
    np.not_equal(packed[1:], packed[:-1], out=keep[1:])
    return unpack_keys(packed[keep])


class OccupancyGrid:
    """Sparse log-odds grid over ``layout``'s voxels, restricted to the voxel box
    ``[vox_lo, vox_hi)`` (voxels outside are never stored)."""

    def __init__(self, layout: TileLayout, params: OccupancyParams, vox_lo: np.ndarray, vox_hi: np.ndarray):
        self.layout = layout
        self.params = params
        self.vox_lo = np.asarray(vox_lo, dtype=np.int64)
        self.vox_hi = np.asarray(vox_hi, dtype=np.int64)
        t = layout.tile_size
        self._pool = np.zeros((8, t, t, t), dtype=np.int8)
        self._count = np.zeros(8, dtype=np.int64)  # occupied voxels per slot
        self._tile_of_slot: dict[int, tuple[int, int, int]] = {}
        self._slot_first = np.zeros((8, 3), dtype=np.int64)  # first voxel index of each slot's tile
        self._slots = TileSlotMap(default=_NO_BLOCK)
        self._next_slot = 1
        self._hit = params.steps(params.l_hit)
        self._miss = params.steps(params.l_miss)
        self._lo = params.steps(params.l_min)
        self._hi = params.steps(params.l_max)
        self._thr = params.steps(params.l_occupied)
        # slot -> its occupied voxels' local indices (K, 3), dropped when one of them flips:
        # scanning a 32^3 block for them costs ~0.1 ms, and a frame's clearing asks for every
        # block in view while its voxels rarely change from one frame to the next
        self._occupied_local: dict[int, np.ndarray] = {}

    # -- bookkeeping ---------------------------------------------------------------
    @property
    def n_blocks(self) -> int:
        return len(self._tile_of_slot)

    @property
    def memory_bytes(self) -> int:
        return int(self._pool.nbytes + self._count.nbytes + self._slots.nbytes)

    def in_bounds(self, keys: np.ndarray) -> np.ndarray:
        """(M,) bool: voxels inside the stored box."""
        return np.all((keys >= self.vox_lo) & (keys < self.vox_hi), axis=-1)

    def _allocate(self, tiles: np.ndarray) -> None:
        for tile in tiles:
            if self._next_slot == len(self._pool):
                n = len(self._pool)
                self._pool = np.concatenate([self._pool, np.zeros_like(self._pool)])
                self._count = np.concatenate([self._count, np.zeros(n, dtype=np.int64)])
                self._slot_first = np.concatenate([self._slot_first, np.zeros((n, 3), dtype=np.int64)])
            slot = self._next_slot
            self._next_slot += 1
            key = (int(tile[0]), int(tile[1]), int(tile[2]))
            self._slots.set_one(key, slot)
            self._tile_of_slot[slot] = key
            self._slot_first[slot] = np.asarray(key, dtype=np.int64) * self.layout.tile_size

    def _flat(self, keys: np.ndarray, allocate: bool) -> np.ndarray:
        """Flat pool indices (M,) of voxels (M, 3); -1 for voxels without a block."""
        t = self.layout.tile_size
        tiles = keys // t
        slots = self._slots.get(tiles).astype(np.int64)
        if allocate and np.any(slots == _NO_BLOCK):
            missing = unique_voxels(tiles[slots == _NO_BLOCK])
            self._allocate(missing)
            slots = self._slots.get(tiles).astype(np.int64)
        local = keys - tiles * t
        flat = ((slots * t + local[:, 0]) * t + local[:, 1]) * t + local[:, 2]
        return np.where(slots == _NO_BLOCK, -1, flat)

    # -- queries -------------------------------------------------------------------
    def logodds(self, keys: np.ndarray) -> np.ndarray:
        """Log-odds (M,) of voxels (M, 3) (0 for unknown)."""
        flat = self._flat(np.asarray(keys, dtype=np.int64).reshape(-1, 3), allocate=False)
        vals = self._pool.reshape(-1)[np.maximum(flat, 0)].astype(np.float64) * LOGODDS_STEP
        return np.where(flat < 0, 0.0, vals)

    def is_occupied(self, keys: np.ndarray) -> np.ndarray:
        flat = self._flat(np.asarray(keys, dtype=np.int64).reshape(-1, 3), allocate=False)
        return (flat >= 0) & (self._pool.reshape(-1)[np.maximum(flat, 0)] > self._thr)

    def _occupied_slots(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Slots holding occupied voxels whose tiles overlap the voxel box [lo, hi)."""
        t = self.layout.tile_size
        first = self._slot_first[: self._next_slot]
        hit = (self._count[: self._next_slot] > 0) & np.all((first < hi) & (first + t > lo), axis=1)
        hit[_NO_BLOCK] = False
        return np.flatnonzero(hit)

    def occupied_in_box(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Indices (M, 3) of the occupied voxels in the voxel box [lo, hi)."""
        t = self.layout.tile_size
        lo = np.maximum(np.asarray(lo, dtype=np.int64), self.vox_lo)
        hi = np.minimum(np.asarray(hi, dtype=np.int64), self.vox_hi)
        if np.any(hi <= lo):
            return np.zeros((0, 3), dtype=np.int64)
        out = []
        for slot in self._occupied_slots(lo, hi):
            first = self._slot_first[slot]
            a = np.minimum(np.maximum(lo - first, 0), t)
            b = np.minimum(np.maximum(hi - first, 0), t)
            block = self._pool[slot, a[0] : b[0], a[1] : b[1], a[2] : b[2]]
            local = np.argwhere(block > self._thr)
            if len(local):
                out.append(local + first + a)
        return np.concatenate(out) if out else np.zeros((0, 3), dtype=np.int64)

    def occupied_in_view(self, eye: np.ndarray, forward: np.ndarray, reach: float) -> np.ndarray:
        """Indices (M, 3) of the occupied voxels in tiles that may hold points within
        ``reach`` m of ``eye`` (3,) m and not entirely behind the plane through ``eye``
        normal to the unit ``forward`` (3,): the candidates a camera there can see."""
        t = self.layout.tile_size
        res = self.layout.resolution
        half_diag = 0.5 * math.sqrt(3.0) * self.layout.tile_extent
        first = self._slot_first[: self._next_slot]
        centre = self.layout.origin_array + (first + 0.5 * t) * res - eye
        keep = (self._count[: self._next_slot] > 0) & (np.linalg.norm(centre, axis=1) <= reach + half_diag)
        keep &= centre @ forward >= -half_diag
        keep[_NO_BLOCK] = False
        out = []
        for slot in np.flatnonzero(keep):
            local = self._occupied_local.get(slot)
            if local is None:
                local = self._occupied_local[slot] = np.argwhere(self._pool[slot] > self._thr)
            if len(local):
                out.append(local + self._slot_first[slot])
        return np.concatenate(out) if out else np.zeros((0, 3), dtype=np.int64)

    def occupied_dense(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Bool array (hi - lo) of occupancy over the voxel box [lo, hi) (may exceed the
        stored box; outside it nothing is occupied)."""
        t = self.layout.tile_size
        lo = np.asarray(lo, dtype=np.int64)
        hi = np.asarray(hi, dtype=np.int64)
        out = np.zeros(tuple(hi - lo), dtype=bool)
        for slot in self._occupied_slots(lo, hi):
            first = self._slot_first[slot]
            a = np.maximum(lo, first)
            b = np.minimum(hi, first + t)
            src = self._pool[slot, a[0] - first[0] : b[0] - first[0], a[1] - first[1] : b[1] - first[1],
                             a[2] - first[2] : b[2] - first[2]]
            out[a[0] - lo[0] : b[0] - lo[0], a[1] - lo[1] : b[1] - lo[1], a[2] - lo[2] : b[2] - lo[2]] = src > self._thr
        return out

    # -- updates -------------------------------------------------------------------
    def _apply(self, keys: np.ndarray, steps: int, allocate: bool) -> np.ndarray:
        """Add ``steps`` to distinct voxels (M, 3); returns the voxels whose occupied state flipped."""
        keys = np.asarray(keys, dtype=np.int64).reshape(-1, 3)
        if len(keys) == 0:
            return keys
        flat = self._flat(keys, allocate)
        have = flat >= 0
        keys, flat = keys[have], flat[have]
        pool = self._pool.reshape(-1)
        old = pool[flat].astype(np.int16)
        new = np.clip(old + steps, self._lo, self._hi)
        pool[flat] = new.astype(np.int8)
        was, now = old > self._thr, new > self._thr
        flipped = was != now
        if np.any(flipped):
            t3 = self.layout.tile_size**3
            slots = flat[flipped] // t3
            delta = np.where(now[flipped], 1, -1)
            np.add.at(self._count, slots, delta)
            for slot in np.unique(slots):
                self._occupied_local.pop(int(slot), None)
        return keys[flipped]

    def integrate_hits(self, keys: np.ndarray) -> np.ndarray:
        """Hits at distinct voxels (M, 3) (outside the stored box are dropped); returns the
        voxels that became occupied."""
        keys = np.asarray(keys, dtype=np.int64).reshape(-1, 3)
        return self._apply(keys[self.in_bounds(keys)], self._hit, allocate=True)

    def integrate_misses(self, keys: np.ndarray) -> np.ndarray:
        """Free observations at distinct voxels (M, 3); returns the voxels that became free."""
        return self._apply(keys, self._miss, allocate=False)


class RangeImage:
    """Minimum measured range per pixel block of one frame, at several footprint sizes.

    Built by :meth:`pinhole` (camera intrinsics known) or :meth:`angular` (only the
    camera pose known: bins over azimuth / elevation).  ``levels[k]`` (stacked, (L, H, W)) is the range image
    min-filtered over ``2 * _FOOTPRINT_LEVELS[k] + 1`` blocks, float32 m; no-return
    blocks hold ``no_return`` (the sensor range, or 0 = unknown, never cleared).
    """

    def __init__(self, image: np.ndarray, project, scale: float):
        self._project = project
        self.scale = scale  # blocks per (m of lateral size at 1 m range)
        if image.size and image.min() == image.max():
            # uniform (a frame with no return in range: half the frames in flight): every
            # min filter is the image itself
            self.levels = np.broadcast_to(image, (len(_FOOTPRINT_LEVELS),) + image.shape)
        else:
            self.levels = np.stack([image if k == 0 else ndimage.minimum_filter(image, size=2 * k + 1, mode="nearest")
                                    for k in _FOOTPRINT_LEVELS])

    @staticmethod
    def _min_image(rows: np.ndarray, cols: np.ndarray, ranges: np.ndarray, shape: tuple[int, int],
                   no_return: float) -> np.ndarray:
        img = np.full(shape, np.inf, dtype=np.float32)
        np.minimum.at(img, (rows, cols), ranges.astype(np.float32))
        img[np.isinf(img)] = no_return
        return img

    @classmethod
    def pinhole(cls, points_cam: np.ndarray, camera: PinholeCamera, block: int, no_return: float) -> "RangeImage":
        """``points_cam`` (N, 3) m in the camera frame (x right, y down, z forward)."""
        hb, wb = -(-camera.height // block), -(-camera.width // block)

        def project(p: np.ndarray):
            z = p[:, 2]
            ok = z > 1e-6
            zs = np.where(ok, z, 1.0)
            col = np.floor((camera.fx * p[:, 0] / zs + camera.cx) / block)
            row = np.floor((camera.fy * p[:, 1] / zs + camera.cy) / block)
            ok &= (col >= 0) & (col < wb) & (row >= 0) & (row < hb)
            return np.where(ok, row, 0).astype(np.int64), np.where(ok, col, 0).astype(np.int64), ok

        rows, cols, ok = project(points_cam)
        ranges = np.linalg.norm(points_cam, axis=1)
        img = cls._min_image(rows[ok], cols[ok], ranges[ok], (hb, wb), no_return)
        return cls(img, project, min(camera.fx, camera.fy) / block)

    @classmethod
    def angular(cls, points_cam: np.ndarray, bin_rad: float) -> "RangeImage":
        """Bins of ``bin_rad`` over azimuth and elevation in (-pi/2, pi/2) (the camera's
        forward hemisphere); no-return bins are unknown."""
        n = int(math.ceil(math.pi / bin_rad))

        def project(p: np.ndarray):
            ok = p[:, 2] > 1e-6
            az = np.arctan2(p[:, 0], p[:, 2])
            el = np.arctan2(p[:, 1], np.hypot(p[:, 0], p[:, 2]))
            col = np.floor((az + math.pi / 2) / bin_rad)
            row = np.floor((el + math.pi / 2) / bin_rad)
            ok &= (col >= 0) & (col < n) & (row >= 0) & (row < n)
            return np.where(ok, row, 0).astype(np.int64), np.where(ok, col, 0).astype(np.int64), ok

        rows, cols, ok = project(points_cam)
        ranges = np.linalg.norm(points_cam, axis=1)
        img = cls._min_image(rows[ok], cols[ok], ranges[ok], (n, n), 0.0)
        return cls(img, project, 1.0 / bin_rad)

    def observed_free(self, voxels_cam: np.ndarray, voxel_radius: float, margin: float, range_max: float) -> np.ndarray:
        """Which voxel centres (M, 3) m (camera frame) were seen through: (M,) bool.

        ``voxel_radius``: half the voxel diagonal, m; ``margin``: m a voxel must lie in
        front of the measured range; voxels beyond ``range_max`` - margin are never free."""
        rows, cols, ok = self._project(voxels_cam)
        rho = np.linalg.norm(voxels_cam, axis=1)
        footprint = self.scale * voxel_radius / np.maximum(rho, 1e-6)  # blocks
        level = np.searchsorted(np.asarray(_FOOTPRINT_LEVELS, dtype=np.float64), footprint)
        ok &= level < len(_FOOTPRINT_LEVELS)  # too close to the camera to judge
        level = np.minimum(level, len(_FOOTPRINT_LEVELS) - 1)
        measured = self.levels[level, rows, cols]
        return ok & (rho + margin < measured) & (rho < range_max - margin)
