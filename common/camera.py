"""Pinhole cameras: pixel rays, projection, click -> ray, and the body-to-camera mount.

Frames (docs/ARCHITECTURE.md): camera frame x right, y down, z forward; body frame FLU
(x forward, y left, z up).  The camera looks along body +x.  Pixel coordinates are
continuous: pixel (i, j) (row, column) covers x in [j, j+1), y in [i, i+1) and its centre
is (j + 0.5, i + 0.5).  A click (u, v) in [0, 1]^2 (origin top-left) is pixel
(u * width, v * height).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from common.geometry import Pose, quat_from_rotvec, quat_mul, quat_normalize, rot_to_quat

__all__ = ["PinholeCamera", "R_BODY_CAM", "Q_BODY_CAM", "camera_pose_from_body"]

# Columns are the camera axes (x right, y down, z forward) written in the body frame (FLU):
# maps camera-frame vectors to body-frame vectors.
R_BODY_CAM = np.array([[0.0, 0.0, 1.0],
                       [-1.0, 0.0, 0.0],
                       [0.0, -1.0, 0.0]])
Q_BODY_CAM = rot_to_quat(R_BODY_CAM)


@dataclass(frozen=True)
class PinholeCamera:
    """An ideal pinhole camera: image ``width`` x ``height`` pixels, focal lengths ``fx``,
    ``fy`` and principal point ``cx``, ``cy`` in pixels."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self):
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or value <= 0:
                raise ValueError(f"PinholeCamera.{name} must be a positive integer, got {value!r}")
            object.__setattr__(self, name, int(value))
        for name in ("fx", "fy", "cx", "cy"):
            value = float(getattr(self, name))
            if not math.isfinite(value):
                raise ValueError(f"PinholeCamera.{name} must be finite, got {value!r}")
            object.__setattr__(self, name, value)
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"PinholeCamera focal lengths must be > 0, got fx={self.fx}, fy={self.fy}")

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_rad: float) -> "PinholeCamera":
        """Square pixels, principal point at the image centre, horizontal field of view
        ``hfov_rad`` in (0, pi)."""
        if not (0 < hfov_rad < math.pi):
            raise ValueError(f"horizontal field of view must be in (0, pi) rad, got {hfov_rad!r}")
        f = (width / 2) / math.tan(hfov_rad / 2)
        return cls(width, height, f, f, width / 2, height / 2)

    @property
    def K(self) -> tuple[float, float, float, float]:
        """(fx, fy, cx, cy) in pixels, the message form of the intrinsics."""
        return (self.fx, self.fy, self.cx, self.cy)

    @property
    def matrix(self) -> np.ndarray:
        """The 3 x 3 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def hfov(self) -> float:
        """Horizontal field of view (rad) across the full image width."""
        return math.atan(self.cx / self.fx) + math.atan((self.width - self.cx) / self.fx)

    def scaled(self, width: int, height: int) -> "PinholeCamera":
        """The same field of view at another resolution."""
        sx, sy = width / self.width, height / self.height
        return PinholeCamera(width, height, self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy)

    def pixel_rays(self) -> np.ndarray:
        """Camera-frame ray directions through every pixel centre, (H, W, 3) with z = 1."""
        x = (np.arange(self.width) + 0.5 - self.cx) / self.fx
        y = (np.arange(self.height) + 0.5 - self.cy) / self.fy
        xx, yy = np.meshgrid(x, y)
        return np.stack([xx, yy, np.ones_like(xx)], axis=-1)

    def click_ray(self, u: float, v: float) -> np.ndarray:
        """Unit camera-frame direction (3,) of a click (u, v) in [0, 1]^2 (origin top-left)."""
        u, v = float(u), float(v)
        if not (math.isfinite(u) and math.isfinite(v) and 0.0 <= u <= 1.0 and 0.0 <= v <= 1.0):
            raise ValueError(f"click (u, v) must lie in [0, 1]^2, got ({u!r}, {v!r})")
        d = np.array([(u * self.width - self.cx) / self.fx, (v * self.height - self.cy) / self.fy, 1.0])
        return d / np.linalg.norm(d)

    def project(self, points_cam) -> tuple[np.ndarray, np.ndarray]:
        """Camera-frame points (N, 3) m -> pixel coordinates (N, 2) (x, y; continuous, see
        the module docstring) and depth z (N,) m.  Points with z <= 0 get NaN pixels."""
        p = np.asarray(points_cam, dtype=float).reshape(-1, 3)
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = np.where(z > 0, 1.0 / z, np.nan)
        px = np.stack([self.fx * p[:, 0] * inv + self.cx, self.fy * p[:, 1] * inv + self.cy], axis=-1)
        return px, z

    def in_image(self, pixels) -> np.ndarray:
        """Whether continuous pixel coordinates (N, 2) fall inside the image, (N,) bool."""
        px = np.asarray(pixels, dtype=float)
        with np.errstate(invalid="ignore"):
            return (px[:, 0] >= 0) & (px[:, 0] < self.width) & (px[:, 1] >= 0) & (px[:, 1] < self.height)


def camera_pose_from_body(body: Pose, offset=(0.0, 0.0, 0.0), uptilt: float = 0.0) -> Pose:
    """World pose of a camera looking along body +x, mounted at ``offset`` (3,) m in the
    body frame (FLU) and pitched up by ``uptilt`` rad (about the camera's x axis, which is
    body right: the optical axis turns from body +x towards body +z)."""
    q = quat_mul(body.q, Q_BODY_CAM)
    if uptilt:
        q = quat_mul(q, quat_from_rotvec([float(uptilt), 0.0, 0.0]))
    return Pose(body.transform(np.asarray(offset, dtype=float)), quat_normalize(q))
