"""Tests of common/edf.py: layout maths, trilinear query and gradient, tile cache, wire encoding."""
import numpy as np
import pytest

from common.edf import (
    TiledEdf,
    TileSlotMap,
    TileLayout,
    TileUpdate,
    decode_tile,
    encode_tile,
    quantization_error_bound,
)

RES = 0.05


def _grid_centers(shape, origin=(0.0, 0.0, 0.0), res=RES):
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), axis=-1)
    return np.asarray(origin) + (idx + 0.5) * res


def _linear(p):
    return 0.4 + 0.08 * p[..., 0] - 0.05 * p[..., 1] + 0.1 * p[..., 2]


def _sphere(p, c=(1.3, 1.1, 0.9), radius=0.3, d_max=1.0):
    return np.clip(np.linalg.norm(p - np.asarray(c), axis=-1) - radius, 0.0, d_max)


def test_layout_voxel_and_tile_indices_round_trip():
    lay = TileLayout(0.05, 8, (-1.0, 2.0, 0.5))
    rng = np.random.default_rng(1)
    pts = rng.uniform(-5, 5, (500, 3))
    vox = lay.voxel_index(pts)
    centers = lay.voxel_center(vox)
    assert np.all(np.abs(centers - pts) <= lay.resolution / 2 + 1e-12)
    tiles = lay.tile_of_voxel(vox)
    first = lay.tile_first_voxel(tiles)
    assert np.all((vox >= first) & (vox < first + lay.tile_size))
    lo, hi = lay.tile_bounds(tuple(tiles[0]))
    assert np.all((pts[0] >= lo) & (pts[0] < hi))


def test_layout_rejects_bad_parameters():
    with pytest.raises(ValueError, match="resolution"):
        TileLayout(0.0)
    with pytest.raises(ValueError, match="tile_size"):
        TileLayout(0.05, 1)
    with pytest.raises(ValueError, match="origin"):
        TileLayout(0.05, 8, (0.0, np.nan, 0.0))


def test_linear_field_is_reproduced_across_tile_borders():
    # Trilinear interpolation is exact for a linear function, so any error would come
    # from the tile bookkeeping (wrong corner, wrong tile) -- tiles of 8 put many borders in.
    shape = (40, 30, 20)
    origin = (-0.3, 0.2, 0.1)
    dense = _linear(_grid_centers(shape, origin))
    edf = TiledEdf.from_dense(dense, origin=origin, resolution=RES, d_max=1.0, tile_size=8)
    assert edf.n_tiles == 5 * 4 * 3
    rng = np.random.default_rng(2)
    lo = np.asarray(origin) + RES / 2
    hi = np.asarray(origin) + (np.asarray(shape) - 0.5) * RES
    pts = rng.uniform(lo, hi, (3000, 3))
    # Include points exactly on tile borders and on voxel centres.
    border = np.asarray(origin) + np.array([8, 16, 8]) * RES
    pts = np.vstack([pts, border, border + RES / 2])
    dist, grad = edf.query(pts)
    tol = 2 * quantization_error_bound(1.0)
    assert np.max(np.abs(dist - _linear(pts))) <= tol
    assert np.allclose(grad, [0.08, -0.05, 0.1], atol=2 * tol / RES)


def test_gradient_matches_finite_differences():
    shape = (64, 48, 40)
    dense = _sphere(_grid_centers(shape))
    edf = TiledEdf.from_dense(dense, resolution=RES, d_max=1.0, tile_size=16)
    rng = np.random.default_rng(3)
    pts = rng.uniform(0.2, 1.8, (400, 3))
    _, grad = edf.query(pts)
    h = 1e-6  # far below a cell, so the FD stays inside one trilinear cell almost surely
    fd = np.empty_like(grad)
    for axis in range(3):
        step = np.zeros(3)
        step[axis] = h
        fd[:, axis] = (edf.distance(pts + step) - edf.distance(pts - step)) / (2 * h)
    assert np.allclose(grad, fd, atol=1e-4)
    # The interpolated field is a close approximation of the true distance, whose gradient is a unit vector.
    dist, grad = edf.query(pts)
    clear = (dist > 0.1) & (dist < 0.9)
    assert np.allclose(np.linalg.norm(grad[clear], axis=1), 1.0, atol=0.05)


def test_unobserved_policy_free_and_occupied():
    pts = np.array([[100.0, -50.0, 3.0], [0.5, 0.5, 0.5]])
    free = TiledEdf(TileLayout(), d_max=1.5)
    dist, grad = free.query(pts)
    assert np.all(dist == pytest.approx(1.5)) and np.all(grad == 0)
    occ = TiledEdf(TileLayout(), d_max=1.5, unobserved="occupied")
    dist, grad = occ.query(pts)
    assert np.all(dist == 0) and np.all(grad == 0)
    with pytest.raises(ValueError, match="unobserved"):
        TiledEdf(TileLayout(), unobserved="maybe")


def test_unobserved_neighbour_reads_d_max_next_to_an_observed_tile():
    lay = TileLayout(RES, 8)
    edf = TiledEdf(lay, d_max=1.0)
    edf.set_tile((0, 0, 0), np.full((8, 8, 8), 0.2, np.float32), version=1)
    inside = lay.voxel_center(np.array([[3, 3, 3]]))
    assert edf.distance(inside)[0] == pytest.approx(0.2, abs=1e-4)
    outside = lay.voxel_center(np.array([[12, 3, 3]]))
    assert edf.distance(outside)[0] == pytest.approx(1.0)


def test_stale_versions_are_ignored_and_newer_applied():
    lay = TileLayout(RES, 8)
    edf = TiledEdf(lay, d_max=1.0)
    p = lay.voxel_center(np.array([[2, 2, 2]]))
    assert edf.set_tile((0, 0, 0), np.full((8, 8, 8), 0.5), version=3)
    assert not edf.set_tile((0, 0, 0), np.full((8, 8, 8), 0.1), version=2)
    assert not edf.set_tile((0, 0, 0), np.full((8, 8, 8), 0.1), version=3)
    assert edf.distance(p)[0] == pytest.approx(0.5, abs=1e-4)
    assert edf.set_tile((0, 0, 0), np.full((8, 8, 8), 0.25), version=4)
    assert edf.distance(p)[0] == pytest.approx(0.25, abs=1e-4)
    assert edf.version((0, 0, 0)) == 4


def test_free_tiles_share_storage_and_slots_are_reused():
    lay = TileLayout(RES, 8)
    edf = TiledEdf(lay, d_max=1.0)
    for i in range(50):
        edf.set_tile((i, 0, 0), np.full((8, 8, 8), 1.0), version=0)
    pool_after_free = edf._pool.shape[0]
    assert edf.n_tiles == 50 and pool_after_free == 8  # no tile of its own for all-free tiles
    obstacle = np.full((8, 8, 8), 1.0)
    obstacle[4, 4, 4] = 0.0
    for i in range(5):
        edf.set_tile((i, 1, 0), obstacle, version=0)
    assert edf._pool.shape[0] == 8  # 2 constant slots + 5 tiles fit the initial pool
    for i in range(5):
        edf.set_tile((i, 1, 0), np.full((8, 8, 8), 1.0), version=1)  # obstacle gone: slot freed
        edf.set_tile((i, 2, 0), obstacle, version=0)  # ... and reused
    assert edf._pool.shape[0] == 8
    assert edf.remove_tile((0, 2, 0)) and not edf.remove_tile((0, 2, 0))
    assert edf.version((0, 2, 0)) is None
    assert edf.distance(lay.voxel_center(np.array([[4, 20, 4]])))[0] == pytest.approx(1.0)


def test_tiles_at_negative_indices_grow_the_slot_map():
    lay = TileLayout(RES, 8)
    edf = TiledEdf(lay, d_max=1.0)
    for index, value in [((0, 0, 0), 0.1), ((-3, 2, -1), 0.2), ((5, -4, 2), 0.3)]:
        edf.set_tile(index, np.full((8, 8, 8), value), version=0)
    for index, value in [((0, 0, 0), 0.1), ((-3, 2, -1), 0.2), ((5, -4, 2), 0.3)]:
        centre = lay.voxel_center(lay.tile_first_voxel(index) + 4)[None]
        assert edf.distance(centre)[0] == pytest.approx(value, abs=1e-4)
        assert np.allclose(edf.tile_distances(index), value, atol=1e-4)


def test_encode_decode_round_trip_within_quantization_bound():
    lay = TileLayout(RES, 16, (1.0, 2.0, 3.0))
    rng = np.random.default_rng(4)
    dist = rng.uniform(-0.1, 1.3, (16, 16, 16)).astype(np.float32)
    msg = encode_tile(TileUpdate((3, -2, 0), 7, dist), lay, d_max=1.2)
    assert msg["distances"].dtype == np.uint16 and msg["distances"].shape == (16, 16, 16)
    tile = decode_tile(msg)
    assert tile.layout == lay and tile.index == (3, -2, 0) and tile.version == 7 and tile.d_max == 1.2
    truth = np.clip(dist, 0.0, 1.2)
    assert np.max(np.abs(tile.distances - truth)) <= quantization_error_bound(1.2) * 1.01
    # Raw little-endian bytes (what the transport may hand over) decode the same.
    as_bytes = dict(msg, distances=msg["distances"].astype("<u2").tobytes())
    assert np.array_equal(decode_tile(as_bytes).codes, tile.codes)


@pytest.mark.parametrize(
    "change, match",
    [
        (lambda m: m.pop("version"), "version"),
        (lambda m: m.update(index=[1, 2]), "index"),
        (lambda m: m.update(index=[1.5, 2, 3]), "index"),
        (lambda m: m.update(version=-1), "version"),
        (lambda m: m.update(d_max=float("nan")), "d_max"),
        (lambda m: m.update(tile_size=1), "layout"),
        (lambda m: m.update(encoding="u8"), "encoding"),
        (lambda m: m.update(distances=np.zeros((8, 8, 8), np.float32)), "distances"),
        (lambda m: m.update(distances=b"\x00" * 10), "bytes"),
    ],
)
def test_decode_rejects_malformed_tiles(change, match):
    msg = encode_tile(TileUpdate((0, 0, 0), 1, np.zeros((8, 8, 8))), TileLayout(RES, 8), 1.0)
    change(msg)
    with pytest.raises(ValueError, match=match):
        decode_tile(msg)


def test_apply_wire_tiles_adopts_layout_when_empty_and_rejects_mismatch():
    lay = TileLayout(0.1, 8)
    msg = encode_tile(TileUpdate((1, 1, 1), 2, np.full((8, 8, 8), 0.3)), lay, d_max=2.0)
    edf = TiledEdf()  # defaults differ from the sender's
    assert edf.apply(msg)
    assert edf.layout == lay and edf.d_max == 2.0
    assert not edf.apply(msg)  # same version again: stale
    other = encode_tile(TileUpdate((0, 0, 0), 1, np.full((16, 16, 16), 0.3)), TileLayout(0.1, 16), d_max=2.0)
    with pytest.raises(ValueError, match="differ"):
        edf.apply(other)
    p = lay.voxel_center(lay.tile_first_voxel((1, 1, 1)) + 3)[None]
    assert edf.distance(p)[0] == pytest.approx(0.3, abs=1e-4)


def test_query_rejects_bad_points():
    edf = TiledEdf()
    with pytest.raises(ValueError, match="NaN"):
        edf.query(np.array([[0.0, np.nan, 0.0]]))
    with pytest.raises(ValueError, match="shape"):
        edf.query(np.zeros((4, 2)))
    assert edf.query(np.zeros((0, 3)))[0].shape == (0,)


def test_from_meshes_matches_raycasting_distance():
    o3d = pytest.importorskip("open3d")
    box = o3d.t.geometry.TriangleMesh.create_box(0.6, 0.4, 1.0)
    box.translate(o3d.core.Tensor([1.0, 1.0, 0.5], o3d.core.float32))
    d_max = 0.8
    edf = TiledEdf.from_meshes([box], ((0.0, 0.0, 0.0), (3.2, 3.2, 2.4)), resolution=RES, d_max=d_max, tile_size=16)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(box)
    rng = np.random.default_rng(5)
    pts = rng.uniform([0.0, 0.0, 0.0], [3.2, 3.2, 2.4], (4000, 3)).astype(np.float32)  # right up to the bounds
    truth = np.minimum(scene.compute_distance(o3d.core.Tensor(pts)).numpy(), d_max)
    dist = edf.distance(pts)
    # Trilinear interpolation of a 1-Lipschitz function errs by at most half a cell diagonal.
    assert np.max(np.abs(dist - truth)) <= np.sqrt(3) / 2 * RES
    assert np.mean(np.abs(dist - truth) < 0.01) > 0.9
    assert edf.n_tiles == 5 * 5 * 4  # tiles over the bounds grown by a voxel (0.8 m tiles, origin one voxel below)
    assert edf.memory_bytes < 60 * 16**3 * 2  # far tiles share the constant free tile


def test_slot_map_reads_default_outside_and_keeps_slots_when_growing():
    m = TileSlotMap(default=-1)
    assert m.get(np.array([[0, 0, 0], [5, -7, 2]])).tolist() == [-1, -1]
    rng = np.random.default_rng(6)
    tiles = rng.integers(-40, 40, (300, 3))
    truth = {}
    for i, tile in enumerate(tiles):
        m.set_one(tile, i)
        truth[tuple(tile)] = i
    keys = np.array(list(truth))
    assert m.get(keys).tolist() == list(truth.values())
    far = np.array([[10**6, 0, 0], [0, -(10**6), 0], [41, 41, 41]])
    assert m.get(far).tolist() == [-1, -1, -1] and m.get_one((10**6, 0, 0)) == -1
