"""The prior map's gates as the distance field sees them now (pure: no transport).

The planner knows the gates of the prior map (the reference runs through their centres);
the changed world may have turned them.  Once a frame is in the field, its plane can be read
off it: the occupied samples near the prior centre spread ~2 m along the frame's width and
only its 0.2 m depth across it, so their horizontal principal axes give the plane.
"""
from __future__ import annotations

import numpy as np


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
    centre = np.asarray(centre, dtype=float)
    xs = np.arange(-half_width, half_width + 1e-9, step)
    zs = np.arange(-half_height, half_height + 1e-9, step)
    grid = np.stack(np.meshgrid(xs, xs, zs, indexing="ij"), axis=-1).reshape(-1, 3) + centre
    occupied = grid[edf.query(grid)[0] < 0.5 * step]
    if len(occupied) < min_samples:
        return None
    xy = occupied[:, :2] - occupied[:, :2].mean(axis=0)
    spread, axes = np.linalg.eigh(xy.T @ xy / len(xy))      # ascending: across, then along the plane
    if spread[0] > flatness * spread[1]:
        return None
    along = axes[:, 1]
    normal = np.array([along[1], -along[0], 0.0])
    return normal if normal @ np.asarray(prior_normal, dtype=float) >= 0.0 else -normal


def time_before(traj, point, distance: float, step_s: float = 0.005) -> float:
    """The time (s) at which ``traj`` (a UniformBSpline) is ``distance`` m of path before it
    passes nearest ``point`` (3,) m; its start time when it has less path than that before."""
    t = np.linspace(traj.t0, traj.t_end, max(2, int(traj.duration / step_s) + 1))
    k = int(np.argmin(np.linalg.norm(traj(t) - np.asarray(point, dtype=float), axis=1)))
    to_go = traj.path_length(t[:k + 1])
    to_go = to_go[-1] - to_go                               # m of path from each sample to the nearest
    return float(t[int(np.flatnonzero(to_go >= distance)[-1])]) if to_go[0] >= distance else float(traj.t0)
