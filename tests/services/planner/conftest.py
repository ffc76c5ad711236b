"""Shared fixtures of the planner tests: the distance field of a pole, and the time a
trajectory passes nearest to a point."""
import numpy as np
import pytest

from common.edf import TiledEdf


def _pole_field(obstacle, resolution=0.05, d_max=1.0) -> TiledEdf:
    """TiledEdf of a vertical cylinder obstacle (solid: distance 0 inside) over a box
    3 m around its axis, from 2.5 m below to 1.5 m above its centre."""
    lo = np.asarray(obstacle.center, float) - [3.0, 3.0, 2.5]
    hi = np.asarray(obstacle.center, float) + [3.0, 3.0, 1.5]
    shape = np.ceil((hi - lo) / resolution).astype(int)
    axes = [lo[i] + (np.arange(shape[i]) + 0.5) * resolution for i in range(3)]
    x, y = np.meshgrid(axes[0], axes[1], indexing="ij")
    d2 = np.clip(np.hypot(x - obstacle.center[0], y - obstacle.center[1]) - obstacle.radius, 0.0, d_max)
    dist = np.repeat(d2[:, :, None], shape[2], axis=2)
    return TiledEdf.from_dense(dist, origin=lo, resolution=resolution, d_max=d_max)


def _time_nearest(traj, xy) -> float:
    """Time (s) at which ``traj`` passes nearest to the horizontal point ``xy`` (2,), m."""
    t = np.linspace(traj.t0, traj.t_end, 20001)
    return float(t[np.argmin(np.linalg.norm(traj(t)[:, :2] - np.asarray(xy)[:2], axis=1))])


@pytest.fixture(scope="session")
def pole_field():
    """Builds the distance field around a cylinder obstacle: ``pole_field(obstacle)``."""
    return _pole_field


@pytest.fixture(scope="session")
def time_nearest():
    """``time_nearest(traj, xy)``: when a trajectory passes nearest to a point."""
    return _time_nearest


def _solid_slab(center, half=(4.0, 4.0, 3.0), resolution=0.05) -> TiledEdf:
    """TiledEdf that is solid (distance 0) everywhere in a box of half extents ``half`` m
    around ``center`` (3,) m: no replan through it clears anything."""
    lo, hi = np.asarray(center, float) - half, np.asarray(center, float) + half
    return TiledEdf.from_dense(np.zeros(np.ceil((hi - lo) / resolution).astype(int), np.float32), origin=lo,
                               resolution=resolution, d_max=1.0)


@pytest.fixture(scope="session")
def solid_slab():
    """``solid_slab(center)``: a distance field that is solid all around ``center``."""
    return _solid_slab
