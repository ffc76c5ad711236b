"""Cameras by ray casting: a depth camera (world-frame point cloud) and an FPV colour
camera for the person (shaded image + per-pixel object ids).

Both cameras use the same renderer:
- the floor (z = 0) is intersected analytically for every pixel (one division), and
- open3d's RaycastingScene (services/sim/world.py, floor excluded) is asked only about
  the pixels inside the screen-space bounds of the solids that are in front of the camera
  and within range.
Casting every pixel costs ~55 ns per ray on one core (~17 ms for 640 x 480) even when
nearly all rays miss; gates and obstacles usually cover a small part of the view, so the
culled cast is several times cheaper and gives the same image (tests compare the two).

Frames: camera frame x right, y down, z forward (common/camera.py); poses and points are
world frame, m.  Object ids: 0 sky, 1 floor, 100 + i gate i, 200 + j obstacle j.
"""
from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np

from common.camera import PinholeCamera
from common.geometry import Pose
from services.sim.world import FLOOR_ID, GATE_ID0, OBSTACLE_ID0, SKY_ID, World

__all__ = ["DepthFrame", "FpvFrame", "DepthCamera", "FpvCamera", "Palette", "encode_image", "decode_image",
           "cast_view"]

NEAR = 0.01   # m, near plane for culling


@dataclass(frozen=True)
class DepthFrame:
    """One depth image as a world-frame cloud: ``points`` (N, 3) float32 m, the returns
    within ``range_max`` m of the camera; ``pose`` the camera pose; ``camera`` its
    intrinsics; ``depth`` (H, W) float32 camera-frame z in m (inf: no return in range)."""

    t: float
    seq: int
    pose: Pose
    points: np.ndarray
    range_max: float
    camera: PinholeCamera
    depth: np.ndarray | None = None


@dataclass(frozen=True)
class FpvFrame:
    """One FPV frame: ``rgb`` (H, W, 3) uint8 and ``object_ids`` (H, W) int32, seen from
    camera ``pose`` with intrinsics ``camera`` at sim time ``t`` s."""

    t: float
    seq: int
    camera: PinholeCamera
    pose: Pose
    rgb: np.ndarray
    object_ids: np.ndarray


@dataclass(frozen=True)
class Palette:
    """FPV colours (RGB 0..255)."""

    gate: tuple = (255, 120, 0)           # orange
    obstacle: tuple = (150, 40, 170)      # purple
    floor_a: tuple = (96, 150, 72)        # checker squares
    floor_b: tuple = (70, 118, 54)
    floor_cell: float = 2.0               # m, checker square size
    sky_horizon: tuple = (200, 222, 240)
    sky_zenith: tuple = (90, 140, 215)
    light: tuple = (0.35, 0.45, 0.82)     # direction towards the sun (world)


@dataclass(frozen=True)
class ViewHits:
    """Per-pixel result of a view over the N = H * W pixels (row-major):
    ``dirs`` (3, N) float32 world-frame unit ray directions (planar, one row per axis);
    ``dist`` (N,) float32 range along the ray in m to the first surface (inf = nothing
    within range); ``object_ids`` (N,) int32; and, for the pixels that see a solid (gate
    or obstacle), their flat indices ``solid_px`` (M,) and unit world normals
    ``solid_normals`` (M, 3).  The floor's normal is +z."""

    dirs: np.ndarray
    dist: np.ndarray
    object_ids: np.ndarray
    solid_px: np.ndarray
    solid_normals: np.ndarray


class _RayCache:
    """Camera-frame unit ray directions of a camera, computed once, planar (3, N)."""

    def __init__(self, camera: PinholeCamera):
        rays = camera.pixel_rays().reshape(-1, 3)
        self.camera = camera
        self.unit_t = np.ascontiguousarray((rays / np.linalg.norm(rays, axis=-1, keepdims=True)).T, dtype=np.float32)
        self._tmp = np.empty(self.unit_t.shape[1], dtype=np.float32)

    def world_dirs(self, R: np.ndarray) -> np.ndarray:
        """World-frame unit directions (3, N) float32 for camera rotation R (3, 3).

        Written as nine scaled adds rather than ``R @ unit_t``: a (3,3) x (3,N) product
        goes to multi-threaded OpenBLAS, which is slower than this on a loaded machine."""
        out = np.empty_like(self.unit_t)
        R = np.asarray(R, dtype=np.float32)
        for i in range(3):
            np.multiply(self.unit_t[0], R[i, 0], out=out[i])
            for j in (1, 2):
                np.multiply(self.unit_t[j], R[i, j], out=self._tmp)
                out[i] += self._tmp
        return out


def _screen_rects(world: World, camera: PinholeCamera, pose: Pose, max_range: float) -> list[tuple[int, int, int, int]]:
    """Pixel rectangles (x0, x1, y0, y1), end-exclusive, bounding each solid that lies in
    front of the camera within ``max_range`` m: exact bounds of its bounding box clipped
    at the near plane, grown by one pixel."""
    boxes = world.solid_boxes                                    # (K, 8, 3)
    if len(boxes) == 0:
        return []
    lo, hi = boxes[:, 0, :], boxes[:, 7, :]
    gap = np.maximum(np.maximum(lo - pose.p, pose.p - hi), 0.0)
    near_enough = np.linalg.norm(gap, axis=-1) <= max_range
    rects = []
    for pts in pose.inverse_transform(boxes[near_enough]):      # (8, 3) camera frame each
        z = pts[:, 2]
        if np.all(z < NEAR):
            continue
        keep = [pts[z >= NEAR]]
        if np.any(z < NEAR):
            a, b = pts[_EDGES[:, 0]], pts[_EDGES[:, 1]]
            za, zb = a[:, 2], b[:, 2]
            cut = (za < NEAR) != (zb < NEAR)
            s = (NEAR - za[cut]) / (zb[cut] - za[cut])
            keep.append(a[cut] + (b[cut] - a[cut]) * s[:, None])
        px, _ = camera.project(np.vstack(keep))
        x0, y0 = np.floor(px.min(axis=0)).astype(int) - 1
        x1, y1 = np.ceil(px.max(axis=0)).astype(int) + 1
        x0, y0 = max(x0, 0), max(y0, 0)
        x1, y1 = min(x1, camera.width), min(y1, camera.height)
        if x0 < x1 and y0 < y1:
            rects.append((x0, x1, y0, y1))
    return rects


# the 12 edges of a box over corners indexed (x, y, z) bits as in world._aabb_corners
_EDGES = np.array([[0, 1], [2, 3], [4, 5], [6, 7], [0, 2], [1, 3], [4, 6], [5, 7], [0, 4], [1, 5], [2, 6], [3, 7]])


def cast_view(world: World, rays: _RayCache, pose: Pose, max_range: float, cull: bool = True) -> ViewHits:
    """Range and object id of every pixel seen from camera ``pose``: the floor
    analytically, the solids by ray casting (only inside their screen bounds, unless
    ``cull=False``)."""
    cam = rays.camera
    n = cam.width * cam.height
    dirs = rays.world_dirs(pose.rotation)                               # (3, N) world, unit
    o = pose.p.astype(np.float32)

    # the floor plane z = 0, seen from above: range = -z0 / dz for rays going down
    dist = np.full(n, np.inf, dtype=np.float32)
    if o[2] > 0:
        np.divide(-o[2], dirs[2], out=dist, where=dirs[2] < -1e-6)
        dist[dist > max_range] = np.inf
    ids = np.isfinite(dist).astype(np.int32)                            # FLOOR_ID = 1, SKY_ID = 0

    solid_px = np.zeros(0, dtype=np.int64)
    solid_normals = np.zeros((0, 3), dtype=np.float32)
    if world.solids:
        if cull:
            mask = np.zeros((cam.height, cam.width), dtype=bool)
            for x0, x1, y0, y1 in _screen_rects(world, cam, pose, max_range):
                mask[y0:y1, x0:x1] = True
            cand = np.flatnonzero(mask)
        else:
            cand = np.arange(n)
        if cand.size:
            r = np.empty((cand.size, 6), dtype=np.float32)
            r[:, :3] = o
            r[:, 3:] = dirs[:, cand].T
            hits = world.cast(r, include_floor=False)
            closer = hits.t_hit < np.minimum(dist[cand], max_range)
            solid_px = cand[closer]
            dist[solid_px] = hits.t_hit[closer]
            ids[solid_px] = hits.object_ids[closer]
            solid_normals = hits.normals[closer]
    return ViewHits(dirs, dist, ids, solid_px, solid_normals)


class DepthCamera:
    """Pinhole depth camera with a range cut; returns world-frame points."""

    def __init__(self, camera: PinholeCamera, range_max: float = 2.5, noise_std: float = 0.0):
        if not range_max > 0:
            raise ValueError(f"depth range must be > 0 m, got {range_max!r}")
        if not noise_std >= 0:
            raise ValueError(f"depth noise std must be >= 0 m, got {noise_std!r}")
        self.camera, self.range_max, self.noise_std = camera, float(range_max), float(noise_std)
        self._rays = _RayCache(camera)
        self._z_of_unit = self._rays.unit_t[2]       # camera-frame z of each unit ray: depth = range * z

    def render(self, world: World, pose: Pose, t: float = 0.0, seq: int = 0,
               rng: np.random.Generator | None = None, cull: bool = True) -> DepthFrame:
        view = cast_view(world, self._rays, pose, self.range_max, cull=cull)
        valid = np.flatnonzero(np.isfinite(view.dist))
        rng_ = view.dist[valid]
        if self.noise_std > 0:
            if rng is None:
                raise ValueError("depth noise needs a random generator (rng)")
            rng_ = np.maximum(rng_ + rng.normal(0.0, self.noise_std, size=rng_.shape).astype(np.float32), 0.0)
            keep = rng_ <= self.range_max
            valid, rng_ = valid[keep], rng_[keep]
        points = (pose.p.astype(np.float32) + view.dirs[:, valid].T * rng_[:, None]).astype(np.float32)
        depth = np.full(view.dist.shape, np.inf, dtype=np.float32)
        depth[valid] = rng_ * self._z_of_unit[valid]
        shape = (self.camera.height, self.camera.width)
        return DepthFrame(float(t), int(seq), pose, points, self.range_max, self.camera, depth.reshape(shape))


class FpvCamera:
    """The person's colour camera: shaded by surface normal, gates orange, obstacles
    purple, checkered floor fading into the horizon, sky gradient.

    Sky and floor pixels are coloured through a lookup table indexed by quantized
    elevation / (checker parity, distance) — one gather instead of a dozen full-frame
    float operations; only the (few) solid pixels are shaded in floating point."""

    SKY_LEVELS = 128
    FADE_LEVELS = 64

    def __init__(self, camera: PinholeCamera, range_max: float = 100.0, palette: Palette = Palette()):
        if not range_max > 0:
            raise ValueError(f"FPV range must be > 0 m, got {range_max!r}")
        self.camera, self.range_max, self.palette = camera, float(range_max), palette
        self._rays = _RayCache(camera)
        pal = palette
        light = np.asarray(pal.light, dtype=np.float32)
        self._light = light / np.linalg.norm(light)
        self._hor = np.asarray(pal.sky_horizon, np.float32) / 255
        self._base = {GATE_ID0: np.asarray(pal.gate, np.float32) / 255,
                      OBSTACLE_ID0: np.asarray(pal.obstacle, np.float32) / 255}
        self._lut = self._build_lut()

    def _build_lut(self) -> np.ndarray:
        """(SKY_LEVELS + 2 * FADE_LEVELS, 3) uint8: sky by elevation level, then floor
        colours for parity 0 and 1 by distance level (checker contrast and fog fade)."""
        pal = self.palette
        zen = np.asarray(pal.sky_zenith, np.float32) / 255
        elev = (np.arange(self.SKY_LEVELS) / (self.SKY_LEVELS - 1))[:, None] ** 0.6
        sky = self._hor + (zen - self._hor) * elev
        a, b = np.asarray(pal.floor_a, np.float32) / 255, np.asarray(pal.floor_b, np.float32) / 255
        mid = (a + b) / 2
        fade = (np.arange(self.FADE_LEVELS) / (self.FADE_LEVELS - 1))[:, None]
        floors = []
        for c in (b, a):
            col = mid + (c - mid) * (1 - fade) ** 2
            floors.append(col + (self._hor - col) * fade ** 1.5)
        return (np.vstack([sky] + floors) * 255 + 0.5).astype(np.uint8)

    def render(self, world: World, pose: Pose, t: float = 0.0, seq: int = 0, cull: bool = True) -> FpvFrame:
        t_sim, pal = t, self.palette
        view = cast_view(world, self._rays, pose, self.range_max, cull=cull)
        dirs, dist = view.dirs, view.dist
        is_floor = (view.object_ids == FLOOR_ID)

        # lookup index: sky by elevation; floor by checker parity and distance (float32
        # scalars throughout, so numpy does not upcast whole frames to float64)
        f32 = np.float32
        sky_idx = (np.clip(dirs[2], f32(0), f32(1)) * f32(self.SKY_LEVELS - 1)).astype(np.int32)
        t = np.minimum(dist, f32(self.range_max))
        inv_cell = f32(1.0 / pal.floor_cell)
        fx = np.floor((f32(pose.p[0]) + dirs[0] * t) * inv_cell)
        fy = np.floor((f32(pose.p[1]) + dirs[1] * t) * inv_cell)
        parity = (fx + fy).astype(np.int32) & 1
        fade = (t * f32((self.FADE_LEVELS - 1) / self.range_max)).astype(np.int32)
        floor_idx = self.SKY_LEVELS + parity * self.FADE_LEVELS + fade
        idx = np.where(is_floor, floor_idx, sky_idx)
        rgb = np.take(self._lut, idx, axis=0)                               # (N, 3) uint8

        # solids: base colour by class, Lambert (sun, two-sided) + head-light by normal
        px = view.solid_px
        if px.size:
            oid = view.object_ids[px]
            base = np.where((oid >= OBSTACLE_ID0)[:, None], self._base[OBSTACLE_ID0], self._base[GATE_ID0])
            nrm = view.solid_normals
            lam = np.abs(nrm @ self._light)
            head = np.abs(np.einsum("ij,ji->i", nrm, dirs[:, px]))
            shade = (0.30 + 0.45 * lam + 0.35 * head)[:, None]
            fog = (np.minimum(dist[px] / self.range_max, 1.0) ** 2)[:, None]
            col = np.minimum(base * shade, 1.0)
            rgb[px] = ((col + (self._hor - col) * fog) * 255 + 0.5).astype(np.uint8)

        h, w = self.camera.height, self.camera.width
        return FpvFrame(float(t_sim), int(seq), self.camera, pose, rgb.reshape(h, w, 3),
                        view.object_ids.reshape(h, w))


def encode_image(rgb: np.ndarray, fmt: str = "jpeg", quality: int = 85) -> bytes:
    """Encode an (H, W, 3) uint8 image as JPEG or PNG bytes (pillow)."""
    from PIL import Image

    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"image must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    buf = io.BytesIO()
    if fmt == "jpeg":
        Image.fromarray(rgb).save(buf, format="JPEG", quality=int(quality))
    elif fmt == "png":
        Image.fromarray(rgb).save(buf, format="PNG", compress_level=1)
    else:
        raise ValueError(f"image format must be 'jpeg' or 'png', got {fmt!r}")
    return buf.getvalue()


def decode_image(data: bytes) -> np.ndarray:
    """Decode JPEG or PNG bytes into an (H, W, 3) uint8 array."""
    from PIL import Image

    with Image.open(io.BytesIO(data)) as im:
        return np.asarray(im.convert("RGB"))
