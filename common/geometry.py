"""Rotations and poses: quaternions (w, x, y, z), rotation matrices, rigid transforms.

One convention, stated once: a unit quaternion ``q = (w, x, y, z)`` rotates vectors of a
frame (body, camera, ...) into the world frame, ``v_world = R(q) @ v_frame``.  World frame
x east, y north, z up; angles in radians.

These are small closed-form vectorized numpy functions (broadcasting over leading axes)
rather than scipy.spatial.transform.Rotation, because the hot paths (controller at
200 Hz, camera poses) call them on single quaternions where the object overhead of
Rotation dominates, and because Rotation's default order is scalar-last.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "GRAVITY", "quat_normalize", "quat_conj", "quat_mul", "quat_rotate", "quat_to_rot", "rot_to_quat",
    "yaw_to_quat", "quat_to_yaw", "quat_from_rotvec", "quat_to_rotvec", "Pose",
]

GRAVITY = 9.81  # m/s^2, along -z of the world frame (the sim's vehicle, the planner's tilt bound)


def _as_quat(q) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    if q.shape[-1:] != (4,):
        raise ValueError(f"quaternion must have shape (..., 4) in (w, x, y, z) order, got {q.shape}")
    return q


def quat_normalize(q) -> np.ndarray:
    """Unit quaternion(s) (..., 4) with w >= 0 (the same rotation, canonical sign)."""
    q = _as_quat(q)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n == 0) or not np.all(np.isfinite(n)):
        raise ValueError("cannot normalize a zero or non-finite quaternion")
    q = q / n
    return np.where(q[..., :1] < 0, -q, q)


def quat_conj(q) -> np.ndarray:
    """Conjugate (..., 4): the inverse rotation of a unit quaternion."""
    q = _as_quat(q)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_mul(a, b) -> np.ndarray:
    """Hamilton product a * b (..., 4): rotate by b first, then by a."""
    a, b = _as_quat(a), _as_quat(b)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], axis=-1)


def quat_to_rot(q) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of unit quaternions (..., 4) (w, x, y, z)."""
    q = _as_quat(q)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=-1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1),
    ], axis=-2)


def rot_to_quat(R) -> np.ndarray:
    """Unit quaternions (..., 4), w >= 0, of rotation matrices (..., 3, 3).

    Shepperd's method: pick the largest of (w, x, y, z)^2 to divide by, which keeps the
    result accurate for every rotation (including 180 degrees)."""
    R = np.asarray(R, dtype=float)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"rotation matrix must have shape (..., 3, 3), got {R.shape}")
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    cand = np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1)
    k = np.argmax(cand, axis=-1)
    s = np.sqrt(np.maximum(np.take_along_axis(cand, k[..., None], -1)[..., 0], 1e-300)) * 2  # 4 * |largest|
    d21, d12 = R[..., 2, 1], R[..., 1, 2]
    d02, d20 = R[..., 0, 2], R[..., 2, 0]
    d10, d01 = R[..., 1, 0], R[..., 0, 1]
    q = np.stack([
        np.select([k == 0, k == 1, k == 2], [s / 4, (d21 - d12) / s, (d02 - d20) / s], (d10 - d01) / s),
        np.select([k == 0, k == 1, k == 2], [(d21 - d12) / s, s / 4, (d01 + d10) / s], (d02 + d20) / s),
        np.select([k == 0, k == 1, k == 2], [(d02 - d20) / s, (d01 + d10) / s, s / 4], (d12 + d21) / s),
        np.select([k == 0, k == 1, k == 2], [(d10 - d01) / s, (d02 + d20) / s, (d12 + d21) / s], s / 4),
    ], axis=-1)
    return quat_normalize(q)


def quat_rotate(q, v) -> np.ndarray:
    """Rotate vectors v (..., 3) by unit quaternions q (..., 4) (broadcasting)."""
    q = _as_quat(q)
    v = np.asarray(v, dtype=float)
    w = q[..., :1]
    u = q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def yaw_to_quat(yaw) -> np.ndarray:
    """Quaternion(s) (..., 4) of a rotation by ``yaw`` (rad, (...)) about world z."""
    yaw = np.asarray(yaw, dtype=float)
    h = yaw / 2
    z = np.zeros_like(h)
    return np.stack([np.cos(h), z, z, np.sin(h)], axis=-1)


def quat_to_yaw(q) -> np.ndarray:
    """Heading (rad, (...)) of the rotated x axis projected on the horizontal plane."""
    q = _as_quat(q)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def quat_from_rotvec(rv) -> np.ndarray:
    """Quaternion(s) (..., 4) of rotation vectors rv (..., 3) (axis * angle, rad)."""
    rv = np.asarray(rv, dtype=float)
    angle = np.linalg.norm(rv, axis=-1, keepdims=True)
    half = angle / 2
    # sin(half)/angle -> 1/2 as angle -> 0 (Taylor), avoiding 0/0
    small = angle < 1e-8
    k = np.where(small, 0.5 - angle ** 2 / 48, np.sin(half) / np.where(small, 1.0, angle))
    return np.concatenate([np.cos(half), rv * k], axis=-1)


def quat_to_rotvec(q) -> np.ndarray:
    """Rotation vectors (..., 3) (axis * angle, angle in [0, pi]) of unit quaternions."""
    q = quat_normalize(q)
    w = np.clip(q[..., :1], -1.0, 1.0)
    s = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    angle = 2 * np.arctan2(s, w)
    small = s < 1e-8
    k = np.where(small, 2.0 / np.maximum(w, 1e-300), angle / np.where(small, 1.0, s))
    return q[..., 1:] * k


@dataclass(frozen=True)
class Pose:
    """A frame's pose in the world: position ``p`` (3,) m and unit quaternion ``q`` (4,)
    (w, x, y, z) rotating frame vectors into the world frame."""

    p: np.ndarray
    q: np.ndarray

    def __post_init__(self):
        p = np.asarray(self.p, dtype=float).reshape(-1)
        q = np.asarray(self.q, dtype=float).reshape(-1)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"Pose.p must be 3 finite numbers, got {self.p!r}")
        if q.shape != (4,) or not np.all(np.isfinite(q)):
            raise ValueError(f"Pose.q must be 4 finite numbers (w, x, y, z), got {self.q!r}")
        norm = np.linalg.norm(q)
        if not abs(norm - 1.0) < 1e-3:
            raise ValueError(f"Pose.q must be a unit quaternion, got norm {norm:.6g}")
        object.__setattr__(self, "p", p)
        object.__setattr__(self, "q", q / norm)

    @classmethod
    def identity(cls) -> "Pose":
        return cls(np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]))

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) matrix mapping frame vectors to world vectors."""
        return quat_to_rot(self.q)

    def transform(self, points) -> np.ndarray:
        """Frame points (..., 3) -> world points (..., 3)."""
        return np.asarray(points, dtype=float) @ self.rotation.T + self.p

    def inverse_transform(self, points) -> np.ndarray:
        """World points (..., 3) -> frame points (..., 3)."""
        return (np.asarray(points, dtype=float) - self.p) @ self.rotation

    def compose(self, other: "Pose") -> "Pose":
        """This pose applied after ``other``: the world pose of a frame whose pose relative
        to this frame is ``other``."""
        return Pose(self.transform(other.p), quat_normalize(quat_mul(self.q, other.q)))

    def inverse(self) -> "Pose":
        qi = quat_conj(self.q)
        return Pose(-quat_rotate(qi, self.p), qi)

    def to_dict(self) -> dict:
        """The message form ``{"p": [x, y, z], "q": [w, x, y, z]}``."""
        return {"p": [float(x) for x in self.p], "q": [float(x) for x in self.q]}
