"""Click -> 3-D guidance point (paper, section V-B).

A click (u, v) on an FPV frame is a direction, not a point: the ray from the camera through
the clicked pixel.  Its depth is the distance the drone covers in the human's prediction
time, ``speed * t_pred`` (t_pred = 1 s for fresh users), floored at ``min_depth`` so a slow
drone still gets a point ahead of it.  The ray is cast from the camera pose of the frame
the click was made on, never from the current pose: a click made 0.5 s ago on an old
frame must point where the person was looking.
"""
from __future__ import annotations

import math

import numpy as np

from common.geometry import quat_to_rot


def _finite_number(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ValueError(f"{name} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return value


def pose_arrays(pose) -> tuple[np.ndarray, np.ndarray]:
    """A camera pose (a ``common.geometry.Pose``, any object with ``.p``/``.q``, or a
    mapping ``{"p": [x, y, z], "q": [w, x, y, z]}``) -> (p (3,) m, q (4,) unit), validated."""
    if isinstance(pose, dict):
        p, q = pose.get("p"), pose.get("q")
    else:
        p, q = getattr(pose, "p", None), getattr(pose, "q", None)
    try:
        p = np.asarray(p, dtype=float).reshape(3)
        q = np.asarray(q, dtype=float).reshape(4)
    except (TypeError, ValueError):
        raise ValueError(f"pose must have p (3,) and q (4,), got {pose!r}") from None
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
        raise ValueError(f"pose must be finite, got p={p.tolist()}, q={q.tolist()}")
    norm = float(np.linalg.norm(q))
    if not abs(norm - 1.0) < 1e-3:
        raise ValueError(f"pose quaternion must be unit (w, x, y, z), got norm {norm:.6f}")
    return p, q / norm


def guidance_depth(speed: float, t_pred: float = 1.0, min_depth: float = 2.5,
                   max_depth: float = math.inf) -> float:
    """Distance (m) along the click ray: ``clip(speed * t_pred, min_depth, max_depth)``."""
    speed = _finite_number("speed", speed)
    if speed < 0:
        raise ValueError(f"speed must be >= 0 m/s, got {speed!r}")
    t_pred = _finite_number("t_pred", t_pred)
    if t_pred <= 0:
        raise ValueError(f"t_pred must be > 0 s, got {t_pred!r}")
    min_depth = _finite_number("min_depth", min_depth)
    if min_depth < 0:
        raise ValueError(f"min_depth must be >= 0 m, got {min_depth!r}")
    if not (max_depth >= min_depth):
        raise ValueError(f"max_depth must be >= min_depth ({min_depth} m), got {max_depth!r}")
    return float(min(max(speed * t_pred, min_depth), max_depth))


def box_exit(p: np.ndarray, d: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    """Distance s >= 0 (m) along the unit ray ``p + s d`` (world, m) at which it leaves the
    box ``[lo, hi]`` (3,) m; 0 when ``p`` is outside, inf for a ray that never leaves it."""
    if np.any(p < lo) or np.any(p > hi):
        return 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(d > 0, (hi - p) / d, np.where(d < 0, (lo - p) / d, np.inf))
    return float(np.min(s))


def click_to_guidance(u: float, v: float, camera, pose, speed: float, t_pred: float = 1.0,
                      min_depth: float = 2.5, max_depth: float = math.inf, now_position=None,
                      box=None) -> np.ndarray:
    """The guidance point (3,) in the world frame, m, for a click on one FPV frame.

    u, v: click in [0, 1]^2, origin top-left (pixel x = u * width, y = v * height).
    camera: a ``PinholeCamera`` (its ``click_ray(u, v)`` gives the unit camera-frame ray).
    pose: the camera pose of the frame the click was made on (camera frame -> world).
    speed: the drone's speed, m/s, >= 0.  The ray is cut at distance
    ``R = clip(speed * t_pred, min_depth, max_depth)`` m from the camera.
    now_position: where the camera is when the click lands, (3,) m (None: the frame's
    camera).  The frame is a reaction delay old and the drone has flown on, so the cut is
    made R from where the camera is now -- the point stays t_pred ahead of the drone, not
    of the pose the person saw -- on the ray from the frame's pose (the direction the
    person meant).  When the ray never comes within R of the current position (the drone
    flew off sideways by more than R), the cut is R from the frame's camera.
    box: (lo (3,), hi (3,)) m, the space a guidance point may lie in (the world box less a
    margin; None: no bound): a ray leaving it earlier -- a click on the floor ahead, or
    into the sky near the ceiling -- is cut where it leaves.  A frame camera outside the
    box gets the point it would get without one, moved into the box.
    Raises ValueError on non-finite or out-of-range input.
    """
    u = _finite_number("u", u)
    v = _finite_number("v", v)
    if not (0.0 <= u <= 1.0 and 0.0 <= v <= 1.0):
        raise ValueError(f"click (u, v) must lie in [0, 1]^2, got ({u}, {v})")
    depth = guidance_depth(speed, t_pred, min_depth, max_depth)
    p, q = pose_arrays(pose)
    ray_cam = np.asarray(camera.click_ray(u, v), dtype=float).reshape(3)
    ray_cam = ray_cam / np.linalg.norm(ray_cam)
    ray_world = quat_to_rot(q) @ ray_cam
    s_cut = depth
    if now_position is not None:
        c = np.asarray(now_position, dtype=float).reshape(3)
        if not np.all(np.isfinite(c)):
            raise ValueError(f"now_position must be finite, got {c.tolist()}")
        # |p + s d - c| = depth, the forward root: s = -b + sqrt(b^2 - (|p - c|^2 - depth^2))
        b = float(ray_world @ (p - c))
        disc = b * b - (float((p - c) @ (p - c)) - depth * depth)
        s_cut = max(-b + math.sqrt(disc), 0.0) if disc >= 0 else depth
    if box is None:
        return p + s_cut * ray_world
    lo, hi = (np.asarray(x, dtype=float).reshape(3) for x in box)
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo < hi)):
        raise ValueError(f"box must be finite (lo, hi) with lo < hi, got {lo.tolist()}, {hi.tolist()}")
    exit_s = box_exit(p, ray_world, lo, hi)
    if exit_s > 0.0:
        return p + min(s_cut, exit_s) * ray_world
    return np.clip(p + s_cut * ray_world, lo, hi)
