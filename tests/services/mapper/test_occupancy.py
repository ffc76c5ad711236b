"""Occupancy grid bookkeeping and the range-image free-space test."""
import math

import numpy as np
import pytest

from common.camera import PinholeCamera
from common.edf import TileLayout
from services.mapper.occupancy import (
    OccupancyGrid,
    OccupancyParams,
    RangeImage,
    pack_keys,
    unique_voxels,
    unpack_keys,
)

CAMERA = PinholeCamera.from_fov(320, 240, math.radians(90.0))


def grid(tile=8):
    return OccupancyGrid(TileLayout(0.05, tile), OccupancyParams(), np.array([-100, -100, -100]), np.array([100, 100, 100]))


def test_pack_unpack_and_unique_match_numpy():
    rng = np.random.default_rng(0)
    keys = rng.integers(-3000, 3000, (5000, 3))
    keys = np.vstack([keys, keys[:700]])
    assert np.array_equal(unpack_keys(pack_keys(keys)), keys)
    assert np.array_equal(np.sort(pack_keys(unique_voxels(keys))), np.sort(pack_keys(np.unique(keys, axis=0))))
    assert len(unique_voxels(keys)) == len(np.unique(keys, axis=0))
    assert unique_voxels(np.zeros((0, 3), np.int64)).shape == (0, 3)


def test_hits_make_voxels_occupied_and_misses_clear_them():
    g = grid()
    p = OccupancyParams()
    keys = np.array([[0, 0, 0], [7, 8, -1], [-9, 3, 20]])
    assert len(g.integrate_hits(keys)) == 3  # one hit suffices
    assert g.is_occupied(keys).all()
    assert len(g.integrate_hits(keys)) == 0  # reinforcement flips nothing
    for _ in range(10):
        g.integrate_hits(keys)
    assert np.allclose(g.logodds(keys), p.l_max)  # clamped
    n = math.ceil((p.l_max - p.l_occupied) / -p.l_miss)
    flipped = [len(g.integrate_misses(keys[:2])) for _ in range(n)]
    assert flipped[-1] == 2 and sum(flipped) == 2  # free exactly after n misses
    assert not g.is_occupied(keys[:2]).any() and g.is_occupied(keys[2:]).all()
    assert g.n_blocks == 3  # one block per touched tile (8-voxel tiles)


def test_misses_never_create_blocks_and_bounds_are_respected():
    g = OccupancyGrid(TileLayout(0.05, 8), OccupancyParams(), np.array([0, 0, 0]), np.array([10, 10, 10]))
    g.integrate_misses(np.array([[1, 1, 1]]))
    assert g.n_blocks == 0
    g.integrate_hits(np.array([[1, 1, 1], [10, 1, 1], [-1, 0, 0]]))
    assert g.occupied_in_box(np.array([-50] * 3), np.array([50] * 3)).tolist() == [[1, 1, 1]]


def test_dense_view_and_box_query_agree():
    g = grid(8)
    rng = np.random.default_rng(1)
    keys = unique_voxels(rng.integers(-20, 20, (300, 3)))
    g.integrate_hits(keys)
    lo, hi = np.array([-13, -5, -20]), np.array([11, 17, 3])
    dense = g.occupied_dense(lo, hi)
    inside = keys[np.all((keys >= lo) & (keys < hi), axis=1)]
    assert dense.sum() == len(inside)
    assert dense[tuple((inside - lo).T)].all()
    boxed = g.occupied_in_box(lo, hi)
    assert {tuple(k) for k in boxed} == {tuple(k) for k in inside}


def test_voxels_in_view_follow_every_flip():
    """occupied_in_view keeps each block's occupied voxels between calls; hits and misses
    that flip voxels must show in the next call, reinforcements change nothing."""
    g = grid(8)
    rng = np.random.default_rng(2)
    eye, forward = np.zeros(3), np.array([1.0, 0.0, 0.0])
    held: set = set()
    steps = math.ceil((OccupancyParams().l_max - OccupancyParams().l_occupied) / -OccupancyParams().l_miss)
    for round_ in range(12):
        keys = unique_voxels(rng.integers(-30, 30, (80, 3)))
        if round_ % 3 == 2:        # free some held voxels (a saturated voxel needs `steps` misses)
            gone = np.array(sorted(held)[: len(held) // 2]).reshape(-1, 3)
            for _ in range(steps + 1):
                g.integrate_misses(gone)
            held -= {tuple(k) for k in gone}
        else:
            for _ in range(4):     # saturate them
                g.integrate_hits(keys)
            held |= {tuple(k) for k in keys}
        got = {tuple(k) for k in g.occupied_in_view(eye, forward, reach=10.0)}
        all_occupied = {tuple(k) for k in g.occupied_in_box(np.array([-50] * 3), np.array([50] * 3))}
        assert all_occupied == held
        # the tiles in reach and not behind: every occupied voxel in front lies in one of them
        assert {k for k in held if k[0] >= 8} <= got <= held


def _wall_image(depth=2.0, hole=None):
    """Camera-frame points of a wall at z = depth filling the view (optionally with a hole of
    (col0, col1) pixel columns without return)."""
    rays = CAMERA.pixel_rays()
    if hole is not None:
        rays = np.concatenate([rays[:, : hole[0]], rays[:, hole[1]:]], axis=1)
    return (rays * depth).reshape(-1, 3)


def test_range_image_frees_voxels_in_front_of_the_wall_only():
    img = RangeImage.pinhole(_wall_image(2.0), CAMERA, 2, no_return=2.5)
    z = np.array([0.5, 1.5, 1.85, 1.95, 2.0, 2.3])
    vox = np.stack([np.zeros_like(z), np.zeros_like(z), z], axis=1)
    free = img.observed_free(vox, 0.0433, 0.1, 2.5)
    assert free.tolist() == [True, True, True, False, False, False]  # margin 0.1 m before the wall


def test_no_return_pixels_are_free_with_a_camera_model_and_unknown_without():
    pts = _wall_image(2.0, hole=(150, 170))  # the centre columns see nothing within range
    vox = np.array([[0.0, 0.0, 2.2], [0.0, 0.0, 1.0]])
    with_model = RangeImage.pinhole(pts, CAMERA, 2, no_return=2.5).observed_free(vox, 0.0433, 0.1, 2.5)
    assert with_model.tolist() == [True, True]
    angular = RangeImage.angular(pts, 0.012).observed_free(vox, 0.0433, 0.1, 2.5)
    assert angular.tolist() == [False, False]  # the hole could be outside the field of view
    unknown = RangeImage.pinhole(pts, CAMERA, 2, no_return=0.0).observed_free(vox, 0.0433, 0.1, 2.5)
    assert unknown.tolist() == [False, False]


def test_voxels_next_to_a_closer_silhouette_are_not_cleared():
    # A near post covers the left half of the view at 1.0 m, a wall the rest at 2.0 m.
    rays = CAMERA.pixel_rays()
    depth = np.where(np.arange(CAMERA.width)[None, :] < CAMERA.width // 2, 1.0, 2.0)
    pts = (rays * depth[..., None]).reshape(-1, 3)
    img = RangeImage.pinhole(pts, CAMERA, 2, no_return=2.5)
    # Voxel centres at 1.5 m projecting just right of the edge: their footprint overlaps the post.
    x_edge = 1.5 * (CAMERA.width // 2 - CAMERA.cx) / CAMERA.fx
    vox = np.array([[x_edge + 0.01, 0.0, 1.5], [x_edge + 0.3, 0.0, 1.5]])
    assert img.observed_free(vox, 0.0433, 0.1, 2.5).tolist() == [False, True]


def test_params_are_validated():
    with pytest.raises(ValueError):
        OccupancyParams(l_hit=-1.0)
    with pytest.raises(ValueError):
        OccupancyParams(l_max=10.0)
    with pytest.raises(ValueError):
        OccupancyParams(l_hit=0.5, l_occupied=0.6, l_max=1.0)
