"""The prior map's gates as the distance field sees them now (pure: no transport).

The planner knows the gates of the prior map (the reference runs through their centres);
the changed world may have turned or moved them.  Once a frame is in the field, its plane
can be read off it: the occupied samples near the frame spread ~2 m along its width and
only its 0.2 m depth across it, so their horizontal principal axes give the plane.  Its
centre takes more: the prior map's frame (a square ring of known size) fitted to the
samples in that plane, which needs one whole side bar and part of the top or bottom.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from common.bspline import smoothstep


@dataclass(frozen=True, eq=False)
class MappedGate:
    """A gate frame as the field shows it: ``centre`` (3,) m (world) of its opening,
    ``normal`` (3,) the unit horizontal flight direction through it, ``fit`` the share of the
    frame's occupied samples the fitted ring holds."""

    centre: np.ndarray
    normal: np.ndarray
    fit: float


def _occupied_grid(edf, around, half_width: float, half_height: float, step: float) -> tuple[np.ndarray, np.ndarray]:
    """The sample grid (nx, ny, nz, 3) m every ``step`` m in a box ``2 half_width`` x ``2
    half_width`` x ``2 half_height`` m around ``around`` (3,) m, and its occupied mask
    (nx, ny, nz) bool: the samples nearer than ``step / 2`` to a surface of ``edf``."""
    xs = np.arange(-half_width, half_width + 1e-9, step)
    zs = np.arange(-half_height, half_height + 1e-9, step)
    grid = np.stack(np.meshgrid(xs, xs, zs, indexing="ij"), axis=-1) + np.asarray(around, dtype=float)
    occupied = edf.query(grid.reshape(-1, 3))[0].reshape(grid.shape[:3]) < 0.5 * step
    return grid, occupied


def _frame_normal(points: np.ndarray, flatness: float) -> np.ndarray | None:
    """The horizontal normal (3,) (either sign) of the vertical plane the points (N, 3) m
    lie in, or None when their horizontal spread across it is more than ``flatness`` x the
    spread along it (not one flat frame: a corner, a pole, a scrap of a bar)."""
    xy = points[:, :2] - points[:, :2].mean(axis=0)
    spread, axes = np.linalg.eigh(xy.T @ xy / len(xy))      # ascending: across, then along the plane
    if spread[0] > flatness * spread[1]:
        return None
    along = axes[:, 1]
    return np.array([along[1], -along[0], 0.0])


def facing(normal: np.ndarray, direction) -> np.ndarray:
    """``normal`` (3,) or its opposite, whichever points along ``direction`` (3,) (a gate's
    prior flight direction: a plane read from samples has either sign)."""
    return normal if normal @ np.asarray(direction, dtype=float) >= 0.0 else -normal


def mapped_gate_normal(edf, centre, prior_normal, half_width: float = 1.4, half_height: float = 1.2,
                       step: float = 0.1, min_samples: int = 30, flatness: float = 0.1) -> np.ndarray | None:
    """The horizontal flight direction through the gate frame the field ``edf`` holds near
    ``centre`` (3,) m, world frame: a unit (3,) vector, the sign of ``prior_normal`` (3,) (the
    prior map's flight direction), or None where the field does not show a frame there.

    Samples a box ``2 half_width`` x ``2 half_width`` x ``2 half_height`` m around the centre
    every ``step`` m; a sample nearer than ``step / 2`` to a surface is occupied.  None with
    fewer than ``min_samples`` occupied, or when their horizontal spread across the plane is
    more than ``flatness`` x the spread along it (not one flat frame: a corner, a pole, a
    scrap of a bar).  ``edf``: any field with ``.query(points (N, 3)) -> (dist (N,) m, ...)``.
    """
    grid, occupied = _occupied_grid(edf, centre, half_width, half_height, step)
    if int(occupied.sum()) < min_samples:
        return None
    normal = _frame_normal(grid[occupied], flatness)
    return None if normal is None else facing(normal, prior_normal)


def mapped_gate(edf, around, prior_normal, inner=(1.6, 1.6), frame: float = 0.2, half_width: float = 2.0,
                half_height: float = 1.5, step: float = 0.1, min_samples: int = 30, flatness: float = 0.1,
                min_fit: float = 0.9, min_span: float = 1.2) -> MappedGate | None:
    """The gate frame the field ``edf`` holds near ``around`` (3,) m (world), its centre and
    plane, or None where the field does not show enough of one.

    The occupied samples in a box ``2 half_width`` x ``2 half_width`` x ``2 half_height`` m
    around ``around`` (every ``step`` m, nearer than ``step / 2`` to a surface) fall into
    connected pieces; the largest flat one (:func:`_frame_normal`) is taken for the frame
    (a pole in front of the gate is a piece of its own).  In its plane, a square ring of the
    prior map's size -- opening ``inner`` (width, height) m, bars ``frame`` m -- is slid over
    the samples: the centre is where the ring holds the most of them, less those that would
    lie in its opening.  None unless the samples span at least ``min_span`` m both across and
    up (one bar alone does not place a ring), the best ring holds ``min_fit`` of them, and the
    best places agree within a step (a lone side bar could be either side of the opening).
    The normal has the sign of ``prior_normal`` (3,) (the prior map's flight direction).
    """
    grid, occupied = _occupied_grid(edf, around, half_width, half_height, step)
    if int(occupied.sum()) < min_samples:
        return None
    labels, n = ndimage.label(occupied, structure=np.ones((3, 3, 3)))
    sizes = np.bincount(labels.ravel(), minlength=n + 1)[1:]
    for lab in np.argsort(sizes)[::-1] + 1:
        if sizes[lab - 1] < min_samples:
            return None
        points = grid[labels == lab]
        normal = _frame_normal(points, flatness)
        if normal is not None:
            return _fit_ring(points, facing(normal, prior_normal), inner, frame, step, min_fit, min_span)
    return None


def _fit_ring(points: np.ndarray, normal: np.ndarray, inner, frame: float, step: float,
              min_fit: float, min_span: float) -> MappedGate | None:
    """The ring of :func:`mapped_gate` fitted to a flat piece ``points`` (N, 3) m whose plane
    has the horizontal ``normal`` (3,): every candidate centre on a half-step grid scored at
    once (a template match of our own: open3d's plane segmentation finds a plane, not where in
    it a ring of known size sits; a few hundred samples by a few thousand candidates)."""
    along = np.array([-normal[1], normal[0], 0.0])
    mean = points.mean(axis=0)
    u = (points - mean) @ along
    z = points[:, 2] - mean[2]
    if np.ptp(u) < min_span or np.ptp(z) < min_span:
        return None
    half_in = 0.5 * np.asarray(inner, dtype=float) - 0.5 * step       # a sample on a bar's inner face is on the bar
    half_out = half_in + frame + step
    res = 0.5 * step
    cu = np.arange(u.min() - 0.5, u.max() + 0.5 + 1e-9, res)
    cz = np.arange(z.min() - 0.5, z.max() + 0.5 + 1e-9, res)
    du = np.abs(u[None, :] - cu[:, None])                             # (candidates across, N)
    dz = np.abs(z[None, :] - cz[:, None])                             # (candidates up, N)
    inside_out = (du[:, None, :] <= half_out[0]) & (dz[None, :, :] <= half_out[1])
    in_hole = (du[:, None, :] < half_in[0]) & (dz[None, :, :] < half_in[1])
    held = (inside_out & ~in_hole).sum(axis=2)
    score = held - in_hole.sum(axis=2)
    best = np.argwhere(score == score.max())
    if held[tuple(best[0])] < min_fit * len(points) or np.ptp(cu[best[:, 0]]) > step or np.ptp(cz[best[:, 1]]) > step:
        return None
    centre = mean + along * float(cu[best[:, 0]].mean()) + np.array([0.0, 0.0, float(cz[best[:, 1]].mean())])
    return MappedGate(centre, normal, float(held[tuple(best[0])]) / len(points))


def shifted_course(course, shift, t_gate: float, hold_s: float = 0.25, fade_s: float = 1.5):
    """``course`` (a UniformBSpline) moved by ``shift`` (3,) m up to ``hold_s`` s after
    ``t_gate`` s, then back onto itself over ``fade_s`` s (quintic smoothstep): the course
    through a gate the map shows moved, on the same knot grid.  Each control point moves by
    the weight at its Greville time."""
    weight = 1.0 - smoothstep((course.greville() - t_gate - hold_s) / max(fade_s, 1e-9))
    return course.with_ctrl(course.ctrl + weight[:, None] * np.asarray(shift, dtype=float)[None, :])


def time_before(traj, point, distance: float, step_s: float = 0.005) -> float:
    """The time (s) at which ``traj`` (a UniformBSpline) is ``distance`` m of path before it
    passes nearest ``point`` (3,) m; its start time when it has less path than that before."""
    t = np.linspace(traj.t0, traj.t_end, max(2, int(traj.duration / step_s) + 1))
    k = int(np.argmin(np.linalg.norm(traj(t) - np.asarray(point, dtype=float), axis=1)))
    to_go = traj.path_length(t[:k + 1])
    to_go = to_go[-1] - to_go                               # m of path from each sample to the nearest
    return float(t[int(np.flatnonzero(to_go >= distance)[-1])]) if to_go[0] >= distance else float(traj.t0)
