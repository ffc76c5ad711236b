"""Tiled, truncated Euclidean distance field (EDF): layout, wire encoding, client cache, query.

The mapper computes the EDF of what the drone has sensed in fixed-size cubic *tiles*
and publishes each changed tile on ``htp/<ns>/map/edf/<ix>/<iy>/<iz>``; the planner
holds them in a :class:`TiledEdf` and asks it for the distance to the nearest obstacle
and its gradient (paper, section III: "trilinear interpolation to query the closest
distance ... and the gradient of distance with respect to grid position").

Layout
------
World frame, metres.  A :class:`TileLayout` fixes ``resolution`` r (m, default 0.05),
``tile_size`` T (voxels per tile edge, default 32, so a tile is 1.6 m) and ``origin``
o (world point of the corner of voxel (0, 0, 0), default (0, 0, 0)).  Voxel
``(i, j, k)`` is the cube ``o + [i, i+1) r x [j, j+1) r x [k, k+1) r``; its distance
sample sits at its *centre* ``o + (index + 0.5) r``.  Tile ``(ix, iy, iz)`` holds the
voxels ``ix*T .. ix*T + T - 1`` (and likewise in y, z); indices may be negative.

Query and the policy for unobserved space
-----------------------------------------
``TiledEdf.query(points (N,3))`` interpolates trilinearly between the 8 voxel centres
around each point; the corners may lie in different tiles, so tile borders are
seamless (the mapper computes each tile with a halo, so neighbouring tiles agree).
The gradient is the exact gradient of that trilinear interpolant (piecewise
polynomial, continuous value, gradient continuous inside a cell).

Unobserved tiles read as ``d_max`` with zero gradient (policy ``"free"``, the
default): space the drone has not seen is treated as free.  This is the optimistic
policy of sensing-based local planners: the collision term only pushes on what has
been seen, the reference path (built from the prior map) governs elsewhere, and the
near field (the 2.5 m sensing range) is observed before the drone gets there, so an
obstacle is in the map before the planner must avoid it.  The pessimistic policy
``"occupied"`` (unobserved reads 0) is available for analysis; it would make every
replan into unseen space infeasible, so the planner does not use it.  Points outside
every tile obey the same policy.

Tile pool
---------
Tiles live in one pool array ``(K, T, T, T)`` of uint16 quantized distances plus an
int32 *slot map* over the bounding box of tile indices seen so far, so a query is pure
numpy fancy indexing (voxel index -> tile index -> slot -> value) with no Python loop
over tiles.  Slot 0 is a constant tile holding the unobserved value and slot 1 a
constant ``d_max`` tile: an observed tile whose every voxel is at ``d_max`` (free
space, by far the most common) shares slot 1 and costs no memory.  The pool stores
the wire's uint16 codes rather than float32 because that halves the memory of the
planner's map and a received tile is copied in without conversion; the quantization
error (below) is 4 orders of magnitude under the grid resolution.

Wire encoding (one tile; the transport wraps the arrays as msgpack
``{"dtype", "shape", "data"}``)
---------------------------------------------------------------------------------
``encode_tile`` returns a plain dict::

    {"index": [ix, iy, iz],            # int tile indices
     "version": int,                   # per-tile, strictly increasing; stale copies are ignored
     "resolution": float,              # m, voxel edge
     "tile_size": int,                 # T
     "origin": [x, y, z],              # m, layout origin
     "d_max": float,                   # m, truncation distance
     "encoding": "u16",
     "distances": ndarray uint16 (T, T, T)}   # [ix_local, iy_local, iz_local]

Distances are quantized uniformly over ``[0, d_max]`` to uint16:
``code = round(clip(d, 0, d_max) / d_max * 65535)``, ``d = code * d_max / 65535``.  The
maximum quantization error is ``d_max / 131070`` (7.6e-6 m at d_max = 1 m), far below
the 0.05 m accuracy target; the gradient error it causes is below 3e-4 (unit-free).
uint8 (error 2 mm, but ~8 % gradient noise across a 5 cm cell) was rejected because
the planner differentiates the field.  A tile is 64 KiB on the wire.
"""
from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

QUANT_MAX = 65535  # uint16 code of d_max
WIRE_ENCODING = "u16"


_SLOT_UNOBSERVED = 0
_SLOT_FREE = 1
_N_CONST_SLOTS = 2


class Unobserved(enum.Enum):
    """What the field reads where no tile has been received."""

    FREE = "free"  # d_max, zero gradient (default; see module docstring)
    OCCUPIED = "occupied"  # 0, zero gradient


@dataclass(frozen=True)
class TileLayout:
    """Voxel and tile index maths.

    ``resolution``: voxel edge, m.  ``tile_size``: voxels per tile edge.  ``origin``:
    world point (m) of the lower corner of voxel (0, 0, 0).
    """

    resolution: float = 0.05  # m
    tile_size: int = 32  # voxels per tile edge
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m, world frame

    def __post_init__(self) -> None:
        if not (np.isfinite(self.resolution) and self.resolution > 0):
            raise ValueError(f"TileLayout: resolution must be a positive finite number of metres, got {self.resolution!r}")
        if int(self.tile_size) != self.tile_size or self.tile_size < 2:
            raise ValueError(f"TileLayout: tile_size must be an integer >= 2, got {self.tile_size!r}")
        origin = tuple(float(v) for v in self.origin)
        if len(origin) != 3 or not all(np.isfinite(origin)):
            raise ValueError(f"TileLayout: origin must be 3 finite numbers, got {self.origin!r}")
        object.__setattr__(self, "origin", origin)
        object.__setattr__(self, "tile_size", int(self.tile_size))
        object.__setattr__(self, "resolution", float(self.resolution))

    @property
    def tile_extent(self) -> float:
        """Edge length of one tile, m."""
        return self.resolution * self.tile_size

    @property
    def origin_array(self) -> np.ndarray:
        return np.asarray(self.origin, dtype=np.float64)

    def voxel_index(self, points: np.ndarray) -> np.ndarray:
        """Voxels containing world points (..., 3) m -> int64 indices (..., 3)."""
        return np.floor((np.asarray(points, dtype=np.float64) - self.origin_array) / self.resolution).astype(np.int64)

    def voxel_center(self, index: np.ndarray) -> np.ndarray:
        """Voxel indices (..., 3) -> world centres (..., 3) m."""
        return self.origin_array + (np.asarray(index, dtype=np.float64) + 0.5) * self.resolution

    def tile_of_voxel(self, index: np.ndarray) -> np.ndarray:
        """Voxel indices (..., 3) -> indices of the tiles holding them (..., 3) (floor division)."""
        return np.floor_divide(index, self.tile_size)

    def tile_of_point(self, points: np.ndarray) -> np.ndarray:
        """World points (..., 3) m -> tile indices (..., 3)."""
        return self.tile_of_voxel(self.voxel_index(points))

    def tile_first_voxel(self, tile: Sequence[int] | np.ndarray) -> np.ndarray:
        """Tile index (..., 3) -> global index of its voxel with the lowest indices (..., 3)."""
        return np.asarray(tile, dtype=np.int64) * self.tile_size

    def tile_bounds(self, tile: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
        """World box (lo (3,), hi (3,)) m covered by a tile."""
        lo = self.origin_array + np.asarray(tile, dtype=np.float64) * self.tile_extent
        return lo, lo + self.tile_extent

    def tile_voxel_centers(self, tile: Sequence[int]) -> np.ndarray:
        """World centres (T, T, T, 3) m of a tile's voxels, indexed [x, y, z]."""
        t = self.tile_size
        r = np.arange(t)
        local = np.stack(np.meshgrid(r, r, r, indexing="ij"), axis=-1)
        return self.voxel_center(local + self.tile_first_voxel(tile))

    def tiles_overlapping(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Indices (M, 3) of every tile that overlaps the world box [lo, hi] (m)."""
        t_lo = self.tile_of_point(np.asarray(lo, dtype=np.float64))
        t_hi = self.tile_of_point(np.asarray(hi, dtype=np.float64))
        axes = [np.arange(a, b + 1) for a, b in zip(t_lo, t_hi)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


class TileSlotMap:
    """Dense int32 map from tile indices (3 ints, any sign) to pool slots.

    Covers the bounding box of the tiles set so far (grown with a margin, so a map
    built tile by tile reallocates O(log n) times); tiles outside it read ``default``.
    The array is stored with a one-cell border of ``default`` (``padded``), so a lookup
    clips indices into the padded array instead of masking: any tile outside the box
    lands on the border.  Lookups are vectorized, which lets the EDF query and the
    occupancy grid address every tile's voxels in one fancy-indexing step.
    """

    def __init__(self, default: int = 0):
        self.default = int(default)
        self.lo = np.zeros(3, dtype=np.int64)  # tile index of map cell (0, 0, 0)
        self.padded = np.full((2, 2, 2), self.default, dtype=np.int32)

    @property
    def map(self) -> np.ndarray:
        """The map without its border, (X, Y, Z) int32 (a view)."""
        return self.padded[1:-1, 1:-1, 1:-1]

    @property
    def nbytes(self) -> int:
        return int(self.padded.nbytes)

    def padded_cells(self, tiles: np.ndarray, axis: int) -> np.ndarray:
        """Indices into ``padded`` along ``axis`` of tile indices (any shape) on that axis."""
        return np.clip(tiles - (self.lo[axis] - 1), 0, self.padded.shape[axis] - 1)

    def get(self, tiles: np.ndarray) -> np.ndarray:
        """Slots (...) int32 of tile indices (..., 3); ``default`` outside the map."""
        tiles = np.asarray(tiles, dtype=np.int64)
        return self.padded[self.padded_cells(tiles[..., 0], 0), self.padded_cells(tiles[..., 1], 1),
                           self.padded_cells(tiles[..., 2], 2)]

    def get_one(self, tile: Sequence[int]) -> int:
        cell = np.asarray(tile, dtype=np.int64) - self.lo
        if np.any(cell < 0) or np.any(cell >= self.map.shape):
            return self.default
        return int(self.map[tuple(cell)])

    def set_one(self, tile: Sequence[int], slot: int) -> None:
        key = np.asarray(tile, dtype=np.int64)
        self._ensure(key)
        self.map[tuple(key - self.lo)] = slot

    def _ensure(self, key: np.ndarray) -> None:
        shape = np.asarray(self.map.shape, dtype=np.int64)
        empty = self.map.size == 0
        if not empty and np.all(key >= self.lo) and np.all(key < self.lo + shape):
            return
        if empty:
            lo, hi = key, key + 1
        else:
            lo = np.minimum(self.lo, key)
            hi = np.maximum(self.lo + shape, key + 1)
            margin = np.maximum(2, (hi - lo) // 4)
            lo = np.where(key < self.lo, lo - margin, lo)
            hi = np.where(key >= self.lo + shape, hi + margin, hi)
        grown = np.full(tuple(hi - lo + 2), self.default, dtype=np.int32)
        if not empty:
            off = self.lo - lo + 1
            grown[off[0] : off[0] + shape[0], off[1] : off[1] + shape[1], off[2] : off[2] + shape[2]] = self.map
        self.padded, self.lo = grown, lo


@dataclass(frozen=True)
class TileUpdate:
    """One tile's new content: ``index`` (ix, iy, iz), ``version`` (per tile, increasing),
    ``distances`` float32 (T, T, T) m, truncated to [0, d_max], indexed [x, y, z]."""

    index: tuple[int, int, int]
    version: int
    distances: np.ndarray = field(repr=False)


def quantize(distances: np.ndarray, d_max: float) -> np.ndarray:
    """Distances (...) m -> uint16 codes (...) over [0, d_max] (values outside are clipped)."""
    scaled = np.clip(np.asarray(distances, dtype=np.float32), 0.0, d_max) * np.float32(QUANT_MAX / d_max)
    return np.rint(scaled).astype(np.uint16)


def dequantize(codes: np.ndarray, d_max: float) -> np.ndarray:
    """uint16 codes (...) -> float32 distances (...) m."""
    return codes.astype(np.float32) * np.float32(d_max / QUANT_MAX)


def quantization_error_bound(d_max: float) -> float:
    """Largest |decoded - true| distance for values in [0, d_max], m."""
    return d_max / (2 * QUANT_MAX)


def encode_tile(update: TileUpdate, layout: TileLayout, d_max: float) -> dict[str, Any]:
    """A tile update -> the wire dict documented in the module docstring (arrays stay numpy)."""
    dist = np.asarray(update.distances)
    t = layout.tile_size
    if dist.shape != (t, t, t):
        raise ValueError(f"encode_tile: distances must have shape {(t, t, t)}, got {dist.shape}")
    return {
        "index": [int(v) for v in update.index],
        "version": int(update.version),
        "resolution": layout.resolution,
        "tile_size": t,
        "origin": list(layout.origin),
        "d_max": float(d_max),
        "encoding": WIRE_ENCODING,
        "distances": quantize(dist, d_max),
    }


@dataclass(frozen=True)
class DecodedTile:
    """A validated wire tile: layout and d_max it was computed with, index, version and
    the uint16 codes (T, T, T) (dequantize with :func:`dequantize` or :attr:`distances`)."""

    layout: TileLayout
    d_max: float
    index: tuple[int, int, int]
    version: int
    codes: np.ndarray = field(repr=False)

    @property
    def distances(self) -> np.ndarray:
        """Float32 (T, T, T) distances, m."""
        return dequantize(self.codes, self.d_max)

    def to_update(self) -> TileUpdate:
        return TileUpdate(self.index, self.version, self.distances)


def _int_triple(value: Any, name: str) -> tuple[int, int, int]:
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if not isinstance(value, (list, tuple)) or len(value) != 3 or not all(
        isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in value
    ):
        raise ValueError(f"decode_tile: '{name}' must be a list of 3 integers, got {value!r}")
    return (int(value[0]), int(value[1]), int(value[2]))


def decode_tile(msg: Mapping[str, Any]) -> DecodedTile:
    """Validate a wire dict (see module docstring) -> :class:`DecodedTile`.

    ``distances`` may be a numpy uint16 array or raw little-endian bytes of T^3 codes.
    Raises ValueError naming the bad field; unknown keys are ignored.
    """
    if not isinstance(msg, Mapping):
        raise ValueError(f"decode_tile: expected a map, got {type(msg).__name__}")
    for key in ("index", "version", "resolution", "tile_size", "d_max", "distances"):
        if key not in msg:
            raise ValueError(f"decode_tile: missing required key '{key}'")
    encoding = msg.get("encoding", WIRE_ENCODING)
    if encoding != WIRE_ENCODING:
        raise ValueError(f"decode_tile: unsupported encoding {encoding!r} (expected {WIRE_ENCODING!r})")
    index = _int_triple(msg["index"], "index")
    version = msg["version"]
    if not isinstance(version, (int, np.integer)) or isinstance(version, bool) or version < 0:
        raise ValueError(f"decode_tile: 'version' must be a non-negative integer, got {version!r}")
    try:
        resolution = float(msg["resolution"])
        d_max = float(msg["d_max"])
        tile_size = msg["tile_size"]
        if not isinstance(tile_size, (int, np.integer)) or isinstance(tile_size, bool):
            raise TypeError
        origin = msg.get("origin", (0.0, 0.0, 0.0))
        layout = TileLayout(resolution, int(tile_size), tuple(float(v) for v in origin))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"decode_tile: bad layout fields (resolution, tile_size, origin): {exc}") from None
    if not (np.isfinite(d_max) and d_max > 0):
        raise ValueError(f"decode_tile: 'd_max' must be positive and finite, got {d_max!r}")
    t = layout.tile_size
    raw = msg["distances"]
    if isinstance(raw, (bytes, bytearray, memoryview)):
        if len(raw) != 2 * t**3:
            raise ValueError(f"decode_tile: 'distances' must hold {2 * t**3} bytes, got {len(raw)}")
        codes = np.frombuffer(raw, dtype="<u2").reshape(t, t, t)
    elif isinstance(raw, np.ndarray):
        if raw.dtype != np.uint16 or raw.shape != (t, t, t):
            raise ValueError(f"decode_tile: 'distances' must be uint16 {(t, t, t)}, got {raw.dtype} {raw.shape}")
        codes = raw
    else:
        raise ValueError(f"decode_tile: 'distances' must be a uint16 array or bytes, got {type(raw).__name__}")
    return DecodedTile(layout, d_max, index, int(version), codes)


class TiledEdf:
    """Client-side cache of EDF tiles with a vectorized trilinear query.

    ``layout``: the :class:`TileLayout`; ``d_max``: truncation distance, m; ``unobserved``:
    policy for space without a tile (``"free"``: d_max, the default, see module docstring).

    Feed it with :meth:`set_tile` / :meth:`apply` (versions: an update whose version is not
    newer than the held one is ignored, so out-of-order or duplicated deliveries from the
    subscription and the snapshot query are harmless) and query it with :meth:`query`.
    The planner accepts any object with ``.query(points)`` and ``.d_max``.

    Not thread-safe: applying a tile may reallocate the pool and the slot map, so apply
    and query from one thread (e.g. queue received tiles and apply them between replans)
    or guard both with one lock.
    """

    def __init__(self, layout: TileLayout | None = None, d_max: float = 1.0, unobserved: str | Unobserved = "free"):
        self.layout = layout if layout is not None else TileLayout()
        if not (np.isfinite(d_max) and d_max > 0):
            raise ValueError(f"TiledEdf: d_max must be positive and finite, got {d_max!r}")
        self.d_max = float(d_max)
        try:
            self.unobserved = Unobserved(unobserved)
        except ValueError:
            raise ValueError(f"TiledEdf: unobserved must be one of {[u.value for u in Unobserved]}, got {unobserved!r}") from None
        t = self.layout.tile_size
        self._pool = np.empty((8, t, t, t), dtype=np.uint16)
        self._pool[_SLOT_UNOBSERVED] = QUANT_MAX if self.unobserved is Unobserved.FREE else 0
        self._pool[_SLOT_FREE] = QUANT_MAX
        self._free_slots: list[int] = list(range(len(self._pool) - 1, _N_CONST_SLOTS - 1, -1))
        self._slots = TileSlotMap(default=_SLOT_UNOBSERVED)
        self._versions: dict[tuple[int, int, int], int] = {}
        self._scale = np.float32(self.d_max / QUANT_MAX)

    # ----------------------------------------------------------------- construction
    @classmethod
    def from_dense(
        cls,
        dist: np.ndarray,
        origin: Sequence[float] = (0.0, 0.0, 0.0),
        resolution: float = 0.05,
        d_max: float = 1.0,
        tile_size: int = 32,
        unobserved: str = "free",
    ) -> "TiledEdf":
        """A field from a dense grid ``dist`` (X, Y, Z) m, indexed [x, y, z].

        ``dist[i, j, k]`` is the distance at the centre of voxel (i, j, k), i.e. at world
        ``origin + (i + 0.5, j + 0.5, k + 0.5) * resolution``; the layout's origin is
        ``origin``.  Values are clipped to [0, d_max]; space outside the grid is unobserved.
        """
        dist = np.asarray(dist, dtype=np.float32)
        if dist.ndim != 3 or min(dist.shape) < 1:
            raise ValueError(f"from_dense: dist must be a non-empty 3-D array, got shape {dist.shape}")
        if not np.isfinite(dist).all():
            raise ValueError("from_dense: dist contains NaN or inf")
        edf = cls(TileLayout(resolution, tile_size, tuple(origin)), d_max, unobserved)
        t = edf.layout.tile_size
        n_tiles = [-(-s // t) for s in dist.shape]
        fill = d_max if edf.unobserved is Unobserved.FREE else 0.0
        padded = np.full([n * t for n in n_tiles], fill, dtype=np.float32)
        padded[: dist.shape[0], : dist.shape[1], : dist.shape[2]] = dist
        for ix in range(n_tiles[0]):
            for iy in range(n_tiles[1]):
                for iz in range(n_tiles[2]):
                    block = padded[ix * t : (ix + 1) * t, iy * t : (iy + 1) * t, iz * t : (iz + 1) * t]
                    edf.set_tile((ix, iy, iz), block, version=0)
        return edf

    @classmethod
    def from_meshes(
        cls,
        meshes: Iterable[Any],
        bounds: tuple[Sequence[float], Sequence[float]],
        resolution: float = 0.05,
        d_max: float = 1.0,
        tile_size: int = 32,
        origin: Sequence[float] | None = None,
    ) -> "TiledEdf":
        """Ground-truth field of open3d meshes (``open3d.t.geometry.TriangleMesh``, legacy
        ``open3d.geometry.TriangleMesh``, or objects with a ``.mesh`` such as
        ``services.sim.world.WorldObject``) over the world box ``bounds`` = (lo (3,), hi (3,)) m.

        Exact unsigned distances at voxel centres (``RaycastingScene.compute_distance``),
        truncated at d_max.  Cost is kept to the near field: the distance at the centre of
        every block of 8^3 voxels decides whether the block can hold a distance below d_max
        (centre distance <= d_max + half the block diagonal); only those blocks' voxels are
        queried (one call, open3d's threads), the rest are d_max.  Tiles overlapping
        ``bounds`` grown by one voxel (so queries right up to the bounds interpolate exact
        samples) with no near block are stored as the shared all-free tile.  ``origin``
        (layout origin, m) defaults to one voxel below ``bounds``' lower corner, so that
        margin costs no extra tile layer.
        """
        import open3d as o3d

        scene = o3d.t.geometry.RaycastingScene()
        n_meshes = 0
        for mesh in meshes:
            mesh = getattr(mesh, "mesh", mesh)
            if isinstance(mesh, o3d.geometry.TriangleMesh):
                mesh = o3d.t.geometry.TriangleMesh.from_legacy(mesh)
            scene.add_triangles(mesh)
            n_meshes += 1
        lo, hi = (np.asarray(b, dtype=np.float64) for b in bounds)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(hi > lo):
            raise ValueError(f"from_meshes: bounds must be (lo (3,), hi (3,)) with hi > lo, got {bounds!r}")
        layout = TileLayout(resolution, tile_size, tuple(lo - resolution) if origin is None else tuple(origin))
        edf = cls(layout, d_max)
        # One voxel of margin, so that queries up to the bounds interpolate between exact samples.
        tiles = layout.tiles_overlapping(lo - 0.5 * resolution, hi + 0.5 * resolution)
        t = layout.tile_size
        free = np.full((t, t, t), d_max, np.float32)
        if n_meshes == 0:
            for tile in tiles:
                edf.set_tile(tuple(tile), free, 0)
            return edf

        def distance(points: np.ndarray) -> np.ndarray:
            return scene.compute_distance(o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float32))).numpy()

        b = 8 if t % 8 == 0 else t  # block edge, voxels
        nb = t // b
        r = np.arange(nb)
        block_local = np.stack(np.meshgrid(r, r, r, indexing="ij"), axis=-1).reshape(-1, 3)  # (nb^3, 3)
        block_first = (tiles[:, None, :] * t + block_local[None] * b).reshape(-1, 3)  # first voxel of each block
        block_centre = layout.origin_array + (block_first + 0.5 * b) * layout.resolution
        block_lo = layout.origin_array + block_first * layout.resolution
        overlaps = np.all((block_lo < hi + resolution) & (block_lo + b * layout.resolution > lo - resolution), axis=1)
        near = np.zeros(len(block_first), dtype=bool)
        near[overlaps] = distance(block_centre[overlaps]) <= d_max + 0.5 * np.sqrt(3.0) * b * layout.resolution
        rb = np.arange(b)
        in_block = np.stack(np.meshgrid(rb, rb, rb, indexing="ij"), axis=-1).reshape(-1, 3)  # (b^3, 3)
        voxels = (block_first[near][:, None, :] + in_block[None]).reshape(-1, 3)
        dist = np.minimum(distance(layout.voxel_center(voxels)), d_max).reshape(-1, b, b, b)
        grids = np.full((len(tiles), nb, nb, nb, b, b, b), d_max, np.float32)
        grids.reshape(-1, b, b, b)[near] = dist
        # (tile, bx, by, bz, x, y, z) -> (tile, bx, x, by, y, bz, z) -> (tile, T, T, T)
        grids = grids.transpose(0, 1, 4, 2, 5, 3, 6).reshape(len(tiles), t, t, t)
        for tile, grid in zip(tiles, grids):
            edf.set_tile(tuple(tile), grid, 0)
        return edf

    # ----------------------------------------------------------------- tile cache
    @property
    def n_tiles(self) -> int:
        """Number of tiles held (including all-free ones)."""
        return len(self._versions)

    @property
    def tile_indices(self) -> list[tuple[int, int, int]]:
        return list(self._versions)

    def version(self, index: Sequence[int]) -> int | None:
        """The held version of a tile, or None if it has none."""
        return self._versions.get(tuple(int(v) for v in index))

    @property
    def memory_bytes(self) -> int:
        """Bytes of the pool and slot map."""
        return int(self._pool.nbytes + self._slots.nbytes)

    def set_tile(self, index: Sequence[int], distances: np.ndarray, version: int) -> bool:
        """Store float distances (T, T, T) m for tile ``index``; returns False (and changes
        nothing) when ``version`` is not newer than the held one."""
        t = self.layout.tile_size
        distances = np.asarray(distances)
        if distances.shape != (t, t, t):
            raise ValueError(f"set_tile: distances must have shape {(t, t, t)}, got {distances.shape}")
        if not np.isfinite(distances).all():
            raise ValueError("set_tile: distances contain NaN or inf")
        return self.set_codes(index, quantize(distances, self.d_max), version)

    def set_codes(self, index: Sequence[int], codes: np.ndarray, version: int) -> bool:
        """Store uint16 codes (T, T, T) (see :func:`quantize`); False if stale."""
        key = (int(index[0]), int(index[1]), int(index[2]))
        held = self._versions.get(key)
        if held is not None and version <= held:
            return False
        slot = self._slots.get_one(key)
        if codes.min() == QUANT_MAX:
            if slot >= _N_CONST_SLOTS:
                self._free_slots.append(slot)
            self._slots.set_one(key, _SLOT_FREE)
        else:
            if slot < _N_CONST_SLOTS:
                slot = self._allocate_slot()
                self._slots.set_one(key, slot)
            self._pool[slot] = codes
        self._versions[key] = int(version)
        return True

    def apply(self, update: TileUpdate | DecodedTile | Mapping[str, Any]) -> bool:
        """Apply a :class:`TileUpdate`, a :class:`DecodedTile` or a wire dict; returns
        whether it was newer than the held tile.  A wire tile whose layout or d_max differ
        from this cache's raises ValueError, unless the cache is still empty, in which case
        it adopts them (a planner started with default settings follows the mapper's)."""
        if isinstance(update, TileUpdate):
            return self.set_tile(update.index, update.distances, update.version)
        tile = update if isinstance(update, DecodedTile) else decode_tile(update)
        if tile.layout != self.layout or tile.d_max != self.d_max:
            if self.n_tiles:
                raise ValueError(
                    f"TiledEdf.apply: tile layout {tile.layout}, d_max {tile.d_max} differ from the cache's "
                    f"{self.layout}, d_max {self.d_max}; reset() first"
                )
            self.__init__(tile.layout, tile.d_max, self.unobserved)
        return self.set_codes(tile.index, tile.codes, tile.version)

    def remove_tile(self, index: Sequence[int]) -> bool:
        """Forget a tile (it reads as unobserved again); False if it was not held."""
        key = (int(index[0]), int(index[1]), int(index[2]))
        if self._versions.pop(key, None) is None:
            return False
        slot = self._slots.get_one(key)
        if slot >= _N_CONST_SLOTS:
            self._free_slots.append(slot)
        self._slots.set_one(key, _SLOT_UNOBSERVED)
        return True

    def reset(self) -> None:
        """Drop every tile."""
        self.__init__(self.layout, self.d_max, self.unobserved)

    def tile_distances(self, index: Sequence[int]) -> np.ndarray | None:
        """Float32 (T, T, T) distances of a held tile, m, or None."""
        key = (int(index[0]), int(index[1]), int(index[2]))
        if key not in self._versions:
            return None
        return dequantize(self._pool[self._slots.get_one(key)], self.d_max)

    def _allocate_slot(self) -> int:
        if not self._free_slots:
            old = len(self._pool)
            size = old + max(8, old // 2)  # grow by half: bounded over-allocation for a large map
            grown = np.empty((size,) + self._pool.shape[1:], dtype=np.uint16)
            grown[:old] = self._pool
            self._pool = grown
            self._free_slots = list(range(size - 1, old - 1, -1))
        return self._free_slots.pop()

    # ----------------------------------------------------------------- query
    def _corner_values(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Points (N, 3) -> (fractional position in the cell (N, 3), corner values (N, 8) m)."""
        points = np.asarray(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"TiledEdf.query: points must have shape (N, 3), got {points.shape}")
        if not np.isfinite(points).all():
            raise ValueError("TiledEdf.query: points contain NaN or inf")
        lay = self.layout
        c = (points - lay.origin_array) * (1.0 / lay.resolution) - 0.5  # continuous index of voxel centres
        base = np.floor(c)
        frac = c - base
        lo = base.astype(np.int64)
        t = lay.tile_size
        # Per axis, the two corner voxels' tile (as padded slot-map cells) and local index: (N, 2).
        cells, local = [], []
        for axis in range(3):
            v = np.stack([lo[:, axis], lo[:, axis] + 1], axis=1)
            tile = v // t
            cells.append(self._slots.padded_cells(tile, axis))
            local.append(v - tile * t)
        slot = self._slots.padded[cells[0][:, :, None, None], cells[1][:, None, :, None], cells[2][:, None, None, :]]
        flat = ((slot.astype(np.int64) * t + local[0][:, :, None, None]) * t + local[1][:, None, :, None]) * t \
            + local[2][:, None, None, :]
        values = self._pool.reshape(-1)[flat.reshape(-1, 8)].astype(np.float64) * float(self._scale)
        return frac, values

    def query(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Trilinear distance and its analytic gradient at world points.

        ``points`` (N, 3) m, world frame -> ``dist`` (N,) m in [0, d_max] and ``grad`` (N, 3)
        (dimensionless, d dist / d point).  Unobserved space follows the ``unobserved`` policy.
        """
        frac, v = self._corner_values(points)
        fx, fy, fz = frac[:, 0], frac[:, 1], frac[:, 2]
        gx, gy, gz = 1.0 - fx, 1.0 - fy, 1.0 - fz
        # Corner order: bit 2 = x, bit 1 = y, bit 0 = z.  Interpolate along z, then y, then x.
        v00 = v[:, 0] * gz + v[:, 1] * fz  # x0 y0
        v01 = v[:, 2] * gz + v[:, 3] * fz  # x0 y1
        v10 = v[:, 4] * gz + v[:, 5] * fz  # x1 y0
        v11 = v[:, 6] * gz + v[:, 7] * fz  # x1 y1
        v0 = v00 * gy + v01 * fy
        v1 = v10 * gy + v11 * fy
        dist = v0 * gx + v1 * fx
        d_dx = v1 - v0
        d_dy = (v01 - v00) * gx + (v11 - v10) * fx
        dz00 = v[:, 1] - v[:, 0]
        dz01 = v[:, 3] - v[:, 2]
        dz10 = v[:, 5] - v[:, 4]
        dz11 = v[:, 7] - v[:, 6]
        d_dz = (dz00 * gy + dz01 * fy) * gx + (dz10 * gy + dz11 * fy) * fx
        grad = np.stack([d_dx, d_dy, d_dz], axis=-1) * (1.0 / self.layout.resolution)
        return dist, grad

    def distance(self, points: np.ndarray) -> np.ndarray:
        """Trilinear distance only, (N, 3) m -> (N,) m (cheaper than :meth:`query`)."""
        return self.query(points)[0]
