"""Mapper configuration: grid, truncation, sensing range, occupancy model, clearing, EDT engine.

Sources, later ones winning: the defaults below, a TOML config file (``--config PATH``;
keys at the top level or in a ``[mapper]`` table, names as the fields below), then
command-line flags.  The node uses :func:`add_config_arguments` and
:func:`config_from_args`; nothing else parses arguments.

Example file::

    [mapper]
    resolution = 0.05
    d_max = 0.6
    tile_size = 32
    range_max = 2.5
    world_max = [55.0, 40.0, 5.0]
"""
from __future__ import annotations

import argparse
import math
import tomllib
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

from services.mapper.occupancy import OccupancyParams

EDT_METHODS = ("auto", "edt", "scipy")
DOWNSAMPLE_METHODS = ("numpy", "open3d")


@dataclass(frozen=True)
class MapperConfig:
    """Every mapper parameter, with units.  Validated on construction (ValueError)."""

    resolution: float = 0.05  # m, voxel edge (paper: 0.05 m grid)
    tile_size: int = 32  # voxels per tile edge (1.6 m tiles at 0.05 m)
    # m, EDF truncation.  The planner acts on distances below epsilon + its cost margin + half a
    # voxel (0.25 + 0.20 + 0.025 = 0.475 m) and interpolates between voxel centres up to a voxel
    # diagonal (0.087 m) beyond: 0.6 m keeps every distance it uses exact, and each EDT box is
    # ~2.5x smaller than at 1.0 m (a frame's new-obstacle tiles p95 26 -> 13 ms, BENCHMARKS.md
    # "Mapper").  At least 2 x safety_epsilon + 2 voxels.
    d_max: float = 0.6
    safety_epsilon: float = 0.25  # m, the planner's safety threshold (only checked against d_max here)
    range_max: float = 2.5  # m, integration range (paper: 2.5 m sensing); a frame's own range_max caps it too
    max_points: int = 400_000  # points per frame; larger clouds are rejected (a 320x240 frame has <= 76 800)
    world_min: tuple[float, float, float] = (0.0, 0.0, 0.0)  # m, corner of the mapped box (field corner)
    world_max: tuple[float, float, float] = (55.0, 40.0, 5.0)  # m, opposite corner (paper: 55 x 40 x 5 m)
    world_margin: float = 0.05  # m, points this close outside the box are clamped in (floor returns at z = -1e-7)
    l_hit: float = 0.85  # log-odds per hit
    l_miss: float = -0.6  # log-odds per free observation
    l_min: float = -2.0  # log-odds clamp
    l_max: float = 2.0  # log-odds clamp (4 free observations clear a saturated voxel)
    l_occupied: float = 0.0  # occupied when log-odds > this
    clear_margin: float = 0.1  # m, a voxel must lie this far in front of the measured range to be seen free
    # m, hits are thickened this far *behind* the measured surface along the ray.  A depth camera
    # sees only the near shell of a solid; its unobserved inside reads as free, so a path through a
    # pole's middle would read ~its radius from the shell (> epsilon).  A few voxels of assumed
    # solid behind every return make solids read solid (0 = off).  Off by default: measured on the
    # test fly-by, 0.1-0.2 m moves 9 % of the near-surface distances by > 5 cm (up to 0.15 m) at
    # the 0.2 m gate bars (rays leave a thin bar through its side), and short_course_changed flights
    # were not better with 0.15 m (BENCHMARKS.md, "Flights"): every pole path crosses its seen shell.
    solid_depth: float = 0.0
    clear_block_px: int = 2  # px, range-image block edge for projective clearing (covers subsampled clouds)
    clear_bin_rad: float = 0.012  # rad, angular bins when a frame has no camera intrinsics (>= 2 pixel pitches, no holes)
    # Pixels without a return are free up to the range (the sim drops far returns).  Assumes the cloud
    # holds every pixel's return; a cloud subsampled with stride k needs clear_block_px >= k, or False.
    clear_no_return: bool = True
    edt_method: str = "auto"  # "edt" (PyPI edt), "scipy" (ndimage), "auto" = edt if installed
    downsample: str = "numpy"  # hit voxelization: "numpy" (sort-unique) or "open3d" (tensor voxel_down_sample)

    def __post_init__(self) -> None:
        for name in ("resolution", "d_max", "safety_epsilon", "range_max", "clear_margin", "clear_bin_rad"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ValueError(f"MapperConfig.{name} must be a positive finite number, got {value!r}")
        for name in ("tile_size", "max_points", "clear_block_px"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"MapperConfig.{name} must be a positive integer, got {value!r}")
        if self.tile_size < 4:
            raise ValueError(f"MapperConfig.tile_size must be >= 4, got {self.tile_size}")
        if self.d_max < 2 * self.safety_epsilon + 2 * self.resolution - 1e-9:
            raise ValueError(f"MapperConfig.d_max ({self.d_max} m) must be at least 2 x safety_epsilon + 2 voxels "
                             f"({2 * self.safety_epsilon + 2 * self.resolution:g} m): the planner uses distances up to "
                             "about that")
        for name in ("world_min", "world_max"):
            value = tuple(float(v) for v in getattr(self, name))
            if len(value) != 3 or not all(math.isfinite(v) for v in value):
                raise ValueError(f"MapperConfig.{name} must be 3 finite numbers, got {getattr(self, name)!r}")
            object.__setattr__(self, name, value)
        if not all(b > a for a, b in zip(self.world_min, self.world_max)):
            raise ValueError(f"MapperConfig: world_max {self.world_max} must exceed world_min {self.world_min}")
        if not (math.isfinite(self.solid_depth) and 0 <= self.solid_depth <= self.d_max):
            raise ValueError(f"MapperConfig.solid_depth must be in [0, d_max] m, got {self.solid_depth!r}")
        if not (math.isfinite(self.world_margin) and self.world_margin >= 0):
            raise ValueError(f"MapperConfig.world_margin must be >= 0, got {self.world_margin!r}")
        if self.edt_method not in EDT_METHODS:
            raise ValueError(f"MapperConfig.edt_method must be one of {EDT_METHODS}, got {self.edt_method!r}")
        if self.downsample not in DOWNSAMPLE_METHODS:
            raise ValueError(f"MapperConfig.downsample must be one of {DOWNSAMPLE_METHODS}, got {self.downsample!r}")
        self.occupancy  # validates the log-odds model

    @property
    def occupancy(self) -> OccupancyParams:
        return OccupancyParams(self.l_hit, self.l_miss, self.l_min, self.l_max, self.l_occupied)

    @classmethod
    def from_mapping(cls, data: dict[str, Any], where: str = "config") -> "MapperConfig":
        """From a dict of field values (unknown keys are an error: they are typos)."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"{where}: unknown mapper setting(s) {unknown}; known: {sorted(known)}")
        values = {k: (tuple(v) if isinstance(v, list) else v) for k, v in data.items()}
        try:
            return cls(**values)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{where}: {exc}") from None


def load_config(path: str | Path, base: MapperConfig | None = None) -> MapperConfig:
    """A TOML file's settings over ``base`` (default: the defaults)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except OSError as exc:
        raise ValueError(f"mapper config {path}: cannot read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"mapper config {path}: not valid TOML: {exc}") from None
    if "mapper" in data:
        if not isinstance(data["mapper"], dict):
            raise ValueError(f"mapper config {path}: [mapper] must be a table")
        data = data["mapper"]
    merged = {f.name: getattr(base or MapperConfig(), f.name) for f in fields(MapperConfig)}
    merged.update(data)
    known = {f.name for f in fields(MapperConfig)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"mapper config {path}: unknown setting(s) {unknown}; known: {sorted(known)}")
    return MapperConfig.from_mapping(merged, f"mapper config {path}")


# flag -> (field, type, help)
_FLAGS: dict[str, tuple[str, Any, str]] = {
    "--resolution": ("resolution", float, "voxel edge, m (default 0.05)"),
    "--d-max": ("d_max", float, "EDF truncation distance, m (default 0.6; >= 2 x epsilon + 2 voxels)"),
    "--tile-size": ("tile_size", int, "voxels per tile edge (default 32)"),
    "--range-max": ("range_max", float, "integration range, m (default 2.5)"),
    "--max-points": ("max_points", int, "reject clouds with more points (default 400000)"),
    "--edt-method": ("edt_method", str, f"EDT engine, one of {EDT_METHODS} (default auto)"),
}


def add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """Add ``--config PATH`` and one flag per common setting (all default to 'not given')."""
    group = parser.add_argument_group("mapper settings (override the config file)")
    group.add_argument("--config", type=Path, default=None, help="TOML file with mapper settings ([mapper] table)")
    for flag, (name, typ, help_text) in _FLAGS.items():
        kwargs: dict[str, Any] = {"type": typ, "default": None, "help": help_text, "dest": f"mapper_{name}"}
        if name == "edt_method":
            kwargs["choices"] = EDT_METHODS
        group.add_argument(flag, **kwargs)
    group.add_argument("--world-size", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                       help="mapped box from the origin, m (default 55 40 5; a scenario's [world] size)")


def config_from_args(args: argparse.Namespace, base: MapperConfig | None = None) -> MapperConfig:
    """Defaults (or ``base``), then ``--config``, then the flags that were given."""
    config = base or MapperConfig()
    if getattr(args, "config", None) is not None:
        config = load_config(args.config, config)
    overrides = {}
    for name, _, _ in _FLAGS.values():
        value = getattr(args, f"mapper_{name}", None)
        if value is not None:
            overrides[name] = value
    world = getattr(args, "world_size", None)
    if world is not None:
        overrides["world_min"] = (0.0, 0.0, 0.0)
        overrides["world_max"] = tuple(float(v) for v in world)
    try:
        return replace(config, **overrides)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"mapper flags: {exc}") from None
