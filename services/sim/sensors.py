"""Cameras by ray casting: a depth camera (world-frame point cloud) and an FPV colour
camera for the person (shaded image + per-pixel object ids).

Both cameras use the same renderer:
- the floor (z = 0) is intersected analytically for every pixel (one division), and
- open3d's RaycastingScene (services/sim/world.py, floor excluded) is asked only about
  the pixels inside the screen-space bounds of the solid parts (gate bars, obstacles)
  that are in front of the camera and within range.
Casting every pixel costs ~55 ns per ray on one core (~17 ms for 640 x 480) even when
nearly all rays miss; gates and obstacles usually cover a small part of the view, so the
culled cast is several times cheaper and gives the same image (tests compare the two).
The FPV camera additionally works in 2 x 2 pixel blocks where that cannot lose detail
(floor, sky, parts at least 4 px thick on screen); the depth camera is always exact.
BENCHMARKS.md ("Simulator") has the costs.

Frames: camera frame x right, y down, z forward (common/camera.py); poses and points are
world frame, m.  Object ids: 0 sky, 1 floor, 100 + i gate i, 200 + j obstacle j.
"""
from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np

from common.camera import PinholeCamera
from common.geometry import Pose
from services.sim.world import GATE_ID0, OBSTACLE_ID0, World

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
    """Per-pixel result of a view over the N = H * W pixels (row-major).

    Rays are *unnormalized*: pixel (x, y) looks along ``dirs[:, n]`` = R_cam @
    ((x + 0.5 - cx) / fx, (y + 0.5 - cy) / fy, 1), whose camera-frame z is 1, so a hit
    at ``o + z * dirs[:, n]`` has camera-frame depth ``z``.
    ``dirs`` (3, N) float32 world frame; ``zdepth`` (N,) float32 camera-frame depth of the
    first surface in m (inf = nothing within range); ``object_ids`` (N,) int32; for the
    pixels that see a solid (gate or obstacle): flat indices ``solid_px`` (M,) and unit
    world normals ``solid_normals`` (M, 3).  The floor's normal is +z."""

    dirs: np.ndarray
    zdepth: np.ndarray
    object_ids: np.ndarray
    solid_px: np.ndarray
    solid_normals: np.ndarray


class _RayCache:
    """Per-camera constants: pixel-centre coordinates on the z = 1 plane and each pixel
    ray's length there (rotation-invariant), so a frame needs three full-size operations
    to get its world rays."""

    def __init__(self, camera: PinholeCamera):
        self.camera = camera
        self.xs = ((np.arange(camera.width) + 0.5 - camera.cx) / camera.fx).astype(np.float32)    # (W,)
        self.ys = ((np.arange(camera.height) + 0.5 - camera.cy) / camera.fy).astype(np.float32)   # (H,)
        norm = np.sqrt(self.xs[None, :] ** 2 + self.ys[:, None] ** 2 + 1.0).astype(np.float32)
        self.norm = norm.ravel()                 # (N,) range per unit of z-depth
        self.inv_norm = (1.0 / norm).ravel()     # (N,) camera-frame z of each unit ray

    def world_dirs(self, R: np.ndarray) -> np.ndarray:
        """World-frame rays (3, N) float32 with camera-frame z = 1, for camera rotation R.

        Each component is affine in the pixel coordinates: an outer sum of a column
        and a row term (one full-size add), instead of a (3, 3) x (3, N) product."""
        R = np.asarray(R, dtype=np.float32)
        h, w = self.ys.size, self.xs.size
        out = np.empty((3, h, w), dtype=np.float32)
        for i in range(3):
            np.add((R[i, 0] * self.xs)[None, :], (R[i, 1] * self.ys + R[i, 2])[:, None], out=out[i])
        return out.reshape(3, h * w)


def _screen_rects(world: World, camera: PinholeCamera, pose: Pose, max_range: float) -> list[tuple]:
    """Pixel rectangles (x0, x1, y0, y1, thin_px), end-exclusive, bounding each solid part
    (gate bar, obstacle) that lies in front of the camera within ``max_range`` m: exact
    bounds of its box clipped at the near plane, grown by one pixel.  ``thin_px`` is a
    lower bound of the part's on-screen thickness in pixels: its thinnest edge seen
    from its farthest corner's depth."""
    boxes = world.part_boxes                                     # (K, 8, 3)
    if len(boxes) == 0:
        return []
    gap = np.maximum(np.maximum(world.part_lo - pose.p, pose.p - world.part_hi), 0.0)
    near_enough = np.einsum("ij,ij->i", gap, gap) <= max_range * max_range
    cam_pts = pose.inverse_transform(boxes[near_enough])        # (K', 8, 3) camera frame
    z = cam_pts[..., 2]
    thin_px = world.part_thickness[near_enough] * min(camera.fx, camera.fy) / np.maximum(z.max(axis=1), NEAR)
    in_front = np.all(z >= NEAR, axis=1)
    rects = []
    # boxes wholly in front: project all corners at once
    if in_front.any():
        pts = cam_pts[in_front]
        zz = pts[..., 2]
        x = camera.fx * pts[..., 0] / zz + camera.cx
        y = camera.fy * pts[..., 1] / zz + camera.cy
        rects += zip(x.min(1), x.max(1), y.min(1), y.max(1), thin_px[in_front])
    # boxes straddling the near plane: clip their edges first
    straddling = ~in_front & np.any(z >= NEAR, axis=1)
    for pts, thin in zip(cam_pts[straddling], thin_px[straddling]):
        zp = pts[:, 2]
        a, b = pts[_EDGES[:, 0]], pts[_EDGES[:, 1]]
        za, zb = a[:, 2], b[:, 2]
        cut = (za < NEAR) != (zb < NEAR)
        s_ = (NEAR - za[cut]) / (zb[cut] - za[cut])
        clipped = np.vstack([pts[zp >= NEAR], a[cut] + (b[cut] - a[cut]) * s_[:, None]])
        px, _ = camera.project(clipped)
        rects.append((px[:, 0].min(), px[:, 0].max(), px[:, 1].min(), px[:, 1].max(), thin))
    out = []
    for x0, x1, y0, y1, thin in rects:
        x0, y0 = max(int(np.floor(x0)) - 1, 0), max(int(np.floor(y0)) - 1, 0)
        x1, y1 = min(int(np.ceil(x1)) + 1, camera.width), min(int(np.ceil(y1)) + 1, camera.height)
        if x0 < x1 and y0 < y1:
            out.append((x0, x1, y0, y1, float(thin)))
    return out


# the 12 edges of a box over corners indexed by (x, y, z) bits as in world.box_arrays
_EDGES = np.array([[0, 1], [2, 3], [4, 5], [6, 7], [0, 2], [1, 3], [4, 6], [5, 7], [0, 4], [1, 5], [2, 6], [3, 7]])


# FPV level of detail: a part is cast once per 2 x 2 pixel block when it is at least
# LOD_MIN_THICKNESS_PX pixels thick everywhere on screen (so no sliver of it can fall
# between block centres) and its bounds are large enough for blocks to pay off.
LOD_MIN_THICKNESS_PX = 4.0
LOD_MIN_AREA = 1024


@dataclass(frozen=True)
class SolidHits:
    """Pixels (flat indices ``px`` (M,)) where a gate or obstacle is the nearest surface
    within range, with camera-frame depth ``zdepth`` (M,) m, ``object_ids`` (M,) int32
    and unit world normals ``normals`` (M, 3)."""

    px: np.ndarray
    zdepth: np.ndarray
    object_ids: np.ndarray
    normals: np.ndarray


def _floor_depth(rays: _RayCache, R: np.ndarray, z0: float, xx: np.ndarray, yy: np.ndarray) -> np.ndarray:
    """Camera-frame depth (M,) at which pixels (xx, yy) (M,) see the floor z = 0 from
    height z0 (inf where they look up)."""
    dz = R[2, 0] * rays.xs[xx] + R[2, 1] * rays.ys[yy] + R[2, 2]
    out = np.full(xx.shape, np.inf, dtype=np.float32)
    if z0 > 0:
        np.divide(-np.float32(z0), dz, out=out, where=dz < -1e-6)
    return out


def _part_masks(world: World, cam: PinholeCamera, pose: Pose, max_range: float, cull: bool,
                lod: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """Which pixels (H, W) bool to cast one by one, and which 2 x 2 blocks (H/2, W/2)
    bool (None without ``lod``) to cast once per block."""
    w, h = cam.width, cam.height
    rects = _screen_rects(world, cam, pose, max_range) if cull else [(0, w, 0, h, 0.0)]
    fine = np.zeros((h, w), dtype=bool)
    coarse = np.zeros((h // 2, w // 2), dtype=bool) if lod else None
    for x0, x1, y0, y1, thin in rects:
        if lod and thin >= LOD_MIN_THICKNESS_PX and (x1 - x0) * (y1 - y0) >= LOD_MIN_AREA:
            coarse[y0 // 2:(y1 + 1) // 2, x0 // 2:(x1 + 1) // 2] = True
        else:
            fine[y0:y1, x0:x1] = True
    return fine, coarse


def _cast_camera_rays(world: World, pose: Pose, xs: np.ndarray, ys: np.ndarray):
    """Cast camera-frame rays (xs, ys, 1) (M,) each from the camera ``pose`` against the
    solids; ``t_hit`` is then camera-frame depth."""
    R = pose.rotation.astype(np.float32)
    r = np.empty((len(xs), 6), dtype=np.float32)
    r[:, :3] = pose.p.astype(np.float32)
    for i in range(3):
        r[:, 3 + i] = R[i, 0] * xs + R[i, 1] * ys + R[i, 2]
    return world.cast(r, include_floor=False)


def solid_hits(world: World, rays: _RayCache, pose: Pose, max_range: float, cull: bool = True) -> SolidHits:
    """Ray-cast the solids (floor excluded) for every pixel inside their parts' screen
    bounds (every pixel unless ``cull``), keeping hits nearer than the floor and within
    ``max_range`` m.  Exact, one ray per pixel."""
    cam = rays.camera
    if not world.solids:
        return SolidHits(np.zeros(0, np.int64), np.zeros(0, np.float32), np.zeros(0, np.int32),
                         np.zeros((0, 3), np.float32))
    fine, _ = _part_masks(world, cam, pose, max_range, cull, lod=False)
    px = np.flatnonzero(fine)
    yy, xx = np.divmod(px, cam.width)
    hits = _cast_camera_rays(world, pose, rays.xs[xx], rays.ys[yy])
    limit = np.minimum(_floor_depth(rays, pose.rotation, pose.p[2], xx, yy),
                       np.float32(max_range) * rays.inv_norm[px])
    keep = hits.t_hit < limit
    return SolidHits(px[keep], hits.t_hit[keep], hits.object_ids[keep], hits.normals[keep])


def cast_view(world: World, rays: _RayCache, pose: Pose, max_range: float, cull: bool = True) -> ViewHits:
    """Depth and object id of every pixel seen from camera ``pose``: the floor
    analytically, the solids by ray casting (``solid_hits``).  Surfaces farther than
    ``max_range`` m are not seen.  Exact: one ray per pixel."""
    cam = rays.camera
    n = cam.width * cam.height
    dirs = rays.world_dirs(pose.rotation)
    o = pose.p.astype(np.float32)
    zmax = np.float32(max_range) * rays.inv_norm                        # (N,) depth of the range sphere

    # the floor plane z = 0, seen from above: depth = -z0 / dz for rays going down
    zdepth = np.full(n, np.inf, dtype=np.float32)
    if o[2] > 0:
        np.divide(-o[2], dirs[2], out=zdepth, where=dirs[2] < -1e-6)
        zdepth[zdepth > zmax] = np.inf
    ids = np.isfinite(zdepth).astype(np.int32)                          # FLOOR_ID = 1, SKY_ID = 0
    solids = solid_hits(world, rays, pose, max_range, cull=cull)
    zdepth[solids.px] = solids.zdepth
    ids[solids.px] = solids.object_ids
    return ViewHits(dirs, zdepth, ids, solids.px, solids.normals)


class DepthCamera:
    """Pinhole depth camera with a range cut; returns world-frame points."""

    def __init__(self, camera: PinholeCamera, range_max: float = 2.5, noise_std: float = 0.0):
        if not range_max > 0:
            raise ValueError(f"depth range must be > 0 m, got {range_max!r}")
        if not noise_std >= 0:
            raise ValueError(f"depth noise std must be >= 0 m, got {noise_std!r}")
        self.camera, self.range_max, self.noise_std = camera, float(range_max), float(noise_std)
        self._rays = _RayCache(camera)

    def render(self, world: World, pose: Pose, t: float = 0.0, seq: int = 0,
               rng: np.random.Generator | None = None, cull: bool = True) -> DepthFrame:
        view = cast_view(world, self._rays, pose, self.range_max, cull=cull)
        valid = np.flatnonzero(np.isfinite(view.zdepth))
        z = view.zdepth[valid]
        if self.noise_std > 0:
            if rng is None:
                raise ValueError("depth noise needs a random generator (rng)")
            # Gaussian noise on the range along the ray = on z scaled by z / range
            noise = rng.normal(0.0, self.noise_std, size=z.shape).astype(np.float32)
            z = np.maximum(z + noise * self._rays.inv_norm[valid], 0.0)
            keep = z * self._rays.norm[valid] <= self.range_max
            valid, z = valid[keep], z[keep]
        points = (pose.p.astype(np.float32) + view.dirs[:, valid].T * z[:, None]).astype(np.float32)
        depth = np.full(view.zdepth.shape, np.inf, dtype=np.float32)
        depth[valid] = z
        shape = (self.camera.height, self.camera.width)
        return DepthFrame(float(t), int(seq), pose, points, self.range_max, self.camera, depth.reshape(shape))


class FpvCamera:
    """The person's colour camera: shaded by surface normal, gates orange, obstacles
    purple, checkered floor fading into the horizon, sky gradient.

    Sky and floor pixels are coloured through a lookup table indexed by quantized
    elevation / (checker parity, distance) -- one gather instead of a dozen full-frame
    float operations; only the solid pixels are shaded in floating point."""

    SKY_LEVELS = 128
    FADE_LEVELS = 64
    SHADE_LEVELS = 32
    FOG_LEVELS = 16
    AMBIENT = 0.30

    def __init__(self, camera: PinholeCamera, range_max: float = 100.0, palette: Palette = Palette()):
        if not range_max > 0:
            raise ValueError(f"FPV range must be > 0 m, got {range_max!r}")
        self.camera, self.range_max, self.palette = camera, float(range_max), palette
        self._rays = _RayCache(camera)
        even = camera.width % 2 == 0 and camera.height % 2 == 0
        self._half = _RayCache(camera.scaled(camera.width // 2, camera.height // 2)) if even else None
        pal = palette
        light = np.asarray(pal.light, dtype=np.float32)
        self._light = light / np.linalg.norm(light)
        self._hor = np.asarray(pal.sky_horizon, np.float32) / 255
        self._base = {GATE_ID0: np.asarray(pal.gate, np.float32) / 255,
                      OBSTACLE_ID0: np.asarray(pal.obstacle, np.float32) / 255}
        self._lut = self._build_lut()
        # per-pixel constants folding the quantization scales into the ray lengths
        # shade = AMBIENT + 0.45 |n.sun| + 0.35 |n.camera axis| in [AMBIENT, 1.1]; level 0 = ambient
        self._shade_scale = (self.SHADE_LEVELS - 1) / (1.1 - self.AMBIENT)
        self._fog_scale = self._rays.norm * np.float32((self.FOG_LEVELS - 1) / self.range_max)

    def _build_lut(self) -> np.ndarray:
        """Colour lookup table (K, 3) uint8: sky by elevation level (SKY_LEVELS), floor
        by checker parity and distance level (2 x FADE_LEVELS: contrast and fog fade),
        then solids by class (gate, obstacle) x shade level x fog level."""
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
        self._solid_base = self.SKY_LEVELS + 2 * self.FADE_LEVELS
        shade = self.AMBIENT + (1.1 - self.AMBIENT) * np.arange(self.SHADE_LEVELS) / (self.SHADE_LEVELS - 1)
        fog = (np.arange(self.FOG_LEVELS) / (self.FOG_LEVELS - 1)) ** 2
        solids = []
        for base in (self._base[GATE_ID0], self._base[OBSTACLE_ID0]):
            col = np.minimum(base[None, :] * shade[:, None], 1.0)                  # (S, 3)
            solids.append((col[:, None, :] + (self._hor - col[:, None, :]) * fog[None, :, None]).reshape(-1, 3))
        return (np.vstack([sky] + floors + solids) * 255 + 0.5).astype(np.uint8)

    def _background(self, rays: _RayCache, pose: Pose) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For every pixel of ``rays``' camera, as if there were no solids: LUT index (N,)
        int32, object id (N,) int32 (floor or sky) and depth (N,) float32 (floor depth,
        or the range sphere's where the floor is out of range or not seen)."""
        f32 = np.float32
        pal = self.palette
        dirs = rays.world_dirs(pose.rotation)
        z = np.full(dirs.shape[1], np.inf, dtype=np.float32)
        zcap = f32(self.range_max) * rays.inv_norm
        if pose.p[2] > 0:
            np.divide(-f32(pose.p[2]), dirs[2], out=z, where=dirs[2] < -1e-6)
        is_floor = z <= zcap
        # float32 scalars throughout, so numpy does not upcast whole frames to float64
        sky_idx = np.clip(dirs[2] * (rays.inv_norm * f32(self.SKY_LEVELS - 1)), f32(0),
                          f32(self.SKY_LEVELS - 1)).astype(np.int32)
        z = np.minimum(z, zcap)                                             # finite everywhere
        inv_cell = f32(1.0 / pal.floor_cell)
        zc = z * inv_cell
        fx = np.floor(f32(pose.p[0] * inv_cell) + dirs[0] * zc)
        fy = np.floor(f32(pose.p[1] * inv_cell) + dirs[1] * zc)
        parity = (fx + fy).astype(np.int32) & 1
        fade = np.minimum(z * (rays.norm * f32((self.FADE_LEVELS - 1) / self.range_max)),
                          f32(self.FADE_LEVELS - 1)).astype(np.int32)
        floor_idx = (self.SKY_LEVELS + parity * self.FADE_LEVELS) + fade
        return np.where(is_floor, floor_idx, sky_idx), is_floor.astype(np.int32), z

    def _solid_index(self, hits, keep: np.ndarray, norm: np.ndarray, pose: Pose) -> np.ndarray:
        """LUT indices of the kept solid hits: shade level from the normal (two-sided
        Lambert under the sun plus a head-light along the camera axis), fog level from
        the distance (``norm``: range per unit depth of each kept ray)."""
        f32 = np.float32
        nrm = hits.normals[keep]
        sun, axis = self._light, pose.rotation[:, 2].astype(np.float32)
        # explicit column sums: (M, 3) @ (3, 2) would go to multi-threaded BLAS
        lam = np.abs(nrm[:, 0] * sun[0] + nrm[:, 1] * sun[1] + nrm[:, 2] * sun[2])
        head = np.abs(nrm[:, 0] * axis[0] + nrm[:, 1] * axis[1] + nrm[:, 2] * axis[2])
        shade = lam * f32(0.45 * self._shade_scale) + head * f32(0.35 * self._shade_scale)
        shade_lvl = np.minimum(shade, f32(self.SHADE_LEVELS - 1)).astype(np.int32)
        fog = hits.t_hit[keep] * norm * f32((self.FOG_LEVELS - 1) / self.range_max)
        fog_lvl = np.minimum(fog, f32(self.FOG_LEVELS - 1)).astype(np.int32)
        cls = (hits.object_ids[keep] >= OBSTACLE_ID0).astype(np.int32)
        return self._solid_base + (cls * self.SHADE_LEVELS + shade_lvl) * self.FOG_LEVELS + fog_lvl

    def render(self, world: World, pose: Pose, t: float = 0.0, seq: int = 0, cull: bool = True,
               lod: bool = True) -> FpvFrame:
        """Render a frame.

        With ``lod`` (default) the floor and sky are computed per 2 x 2 pixel block (they
        are smooth: a checker and a gradient), and solid parts whose screen bounds exceed
        solid parts that are at least ``LOD_MIN_THICKNESS_PX`` thick everywhere on screen
        (near ones) are cast once per block: no sliver of them can fall between block
        centres, and a close pass through a gate costs a quarter of the rays.  Far, thin
        parts are always cast per pixel, so distant gates keep their exact outline.  Without ``lod`` every pixel is exact."""
        h, w = self.camera.height, self.camera.width
        lod = lod and self._half is not None
        blocks = self._half if lod else self._rays
        idx_b, ids_b, z_b = self._background(blocks, pose)
        fine, coarse = _part_masks(world, self.camera, pose, self.range_max, cull, lod) if world.solids \
            else (None, None)
        z_solid_b = None
        if coarse is not None and coarse.any():
            c = np.flatnonzero(coarse)
            by, bx = np.divmod(c, w // 2)
            hits = _cast_camera_rays(world, pose, blocks.xs[bx], blocks.ys[by])
            keep = hits.t_hit < z_b[c]
            ck = c[keep]
            idx_b[ck] = self._solid_index(hits, keep, blocks.norm[ck], pose)
            ids_b[ck] = hits.object_ids[keep]
            z_solid_b = np.full(z_b.shape, np.inf, dtype=np.float32)
            z_solid_b[ck] = hits.t_hit[keep]
        rgb = np.take(self._lut, idx_b, axis=0)                             # (N_blocks, 3) uint8
        if lod:
            hh, wh = h // 2, w // 2
            rgb = np.repeat(np.repeat(rgb.reshape(hh, wh, 3), 2, axis=0), 2, axis=1).reshape(-1, 3)
            ids = np.repeat(np.repeat(ids_b.reshape(hh, wh), 2, axis=0), 2, axis=1).reshape(-1)
        else:
            ids = ids_b
        if fine is not None and fine.any():
            px = np.flatnonzero(fine)
            yy, xx = np.divmod(px, w)
            hits = _cast_camera_rays(world, pose, self._rays.xs[xx], self._rays.ys[yy])
            limit = np.minimum(_floor_depth(self._rays, pose.rotation, pose.p[2], xx, yy),
                               np.float32(self.range_max) * self._rays.inv_norm[px])
            if z_solid_b is not None:
                limit = np.minimum(limit, z_solid_b[(yy // 2) * (w // 2) + xx // 2])
            keep = hits.t_hit < limit
            pk = px[keep]
            rgb[pk] = np.take(self._lut, self._solid_index(hits, keep, self._rays.norm[pk], pose), axis=0)
            ids[pk] = hits.object_ids[keep]
        return FpvFrame(float(t), int(seq), self.camera, pose, rgb.reshape(h, w, 3), ids.reshape(h, w))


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
