"""Scenario files: the world a mission flies in (contract: ../shared/DESIGN.md, "Scenario files").

A scenario is TOML.  It is parsed once, at the edge, into frozen dataclasses; nothing
inside a service passes the raw dict around.  Every error names the file, the field
and the reason, so a researcher editing a course finds the typo at once.

Frames and units: world frame x east, y north, z up, metres; angles are radians in
the dataclasses and degrees in the file (fields ending in ``_deg``).
"""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

SCENARIO_DIR = Path(__file__).resolve().parent.parent / "services" / "sim" / "scenarios"

VEHICLE_OVERRIDE_KEYS = frozenset(
    {"mass", "max_speed", "max_accel", "max_thrust", "max_body_rate", "drag", "thrust_tau", "radius"}
)


_TOP_KEYS = frozenset({"name", "prior", "world", "start", "mission", "vehicle", "gates", "obstacles"})
_OBSTACLE_KEYS = {"box": frozenset({"name", "kind", "center", "size", "yaw_deg"}),
                  "cylinder": frozenset({"name", "kind", "center", "radius", "height", "yaw_deg"})}


class ScenarioError(ValueError):
    """A scenario file that cannot be used; the message names file, field and reason."""


@dataclass(frozen=True)
class Gate:
    """A racing gate: a square frame of four bars around an opening.

    ``center`` (3,) m is the centre of the opening; ``yaw`` (rad) is the heading of the
    flight direction through it (the gate plane's normal is (cos yaw, sin yaw, 0));
    ``inner`` is the opening's (width, height) in m; ``frame`` is the bar thickness and
    depth in m.
    """

    name: str
    center: np.ndarray
    yaw: float
    inner: tuple[float, float] = (1.6, 1.6)
    frame: float = 0.2

    @property
    def normal(self) -> np.ndarray:
        """Unit flight direction through the gate, (3,), world frame."""
        return np.array([math.cos(self.yaw), math.sin(self.yaw), 0.0])

    @property
    def lateral(self) -> np.ndarray:
        """Unit vector along the opening's width (left of the flight direction), (3,)."""
        return np.array([-math.sin(self.yaw), math.cos(self.yaw), 0.0])

    def to_gate_frame(self, points: np.ndarray) -> np.ndarray:
        """World points (..., 3) -> gate coordinates (..., 3): (along normal, lateral, up), m."""
        rel = np.asarray(points, dtype=float) - self.center
        return np.stack([rel @ self.normal, rel @ self.lateral, rel[..., 2]], axis=-1)

    def in_opening(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Whether points (..., 3) lie inside the opening's rectangle shrunk by ``margin`` m
        (ignoring the distance along the normal).  Returns a bool array (...)."""
        g = self.to_gate_frame(points)
        half_w, half_h = self.inner[0] / 2 - margin, self.inner[1] / 2 - margin
        return (np.abs(g[..., 1]) <= half_w) & (np.abs(g[..., 2]) <= half_h)


@dataclass(frozen=True)
class Obstacle:
    """A box or a vertical cylinder.  ``center`` (3,) m is the solid's centre.

    Box: ``size`` = (x, y, z) extent in m before rotation by ``yaw`` (rad) about z.
    Cylinder: ``radius`` and ``height`` in m, axis along z.
    """

    kind: str
    center: np.ndarray
    size: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw: float = 0.0
    radius: float = 0.0
    height: float = 0.0


@dataclass(frozen=True)
class Scenario:
    """One parsed scenario file.  ``prior_path`` is the scenario whose gates the reference
    path is built from (itself when the file names no prior)."""

    name: str
    path: Path
    world_size: np.ndarray
    start_position: np.ndarray
    start_yaw: float
    total_time_s: float
    gates: tuple[Gate, ...]
    obstacles: tuple[Obstacle, ...] = ()
    vehicle: dict = field(default_factory=dict)
    prior_path: Path | None = None

    def prior(self) -> "Scenario":
        """The known map before it changed (the scenario itself when there is no prior)."""
        if self.prior_path is None or self.prior_path == self.path:
            return self
        return load_scenario(self.prior_path)

    def with_total_time(self, total_time_s: float) -> "Scenario":
        """The same world flown with another total mission time (s)."""
        if not (math.isfinite(total_time_s) and total_time_s > 0):
            raise ScenarioError(f"{self.path}: total time must be a positive number, got {total_time_s!r}")
        return _replace(self, total_time_s=float(total_time_s))

    def contains(self, points: np.ndarray, margin: float = 0.0) -> np.ndarray:
        """Whether points (..., 3) m lie inside the world box grown by ``margin`` m."""
        p = np.asarray(points, dtype=float)
        return np.all((p >= -margin) & (p <= self.world_size + margin), axis=-1)


def _replace(obj, **changes):
    from dataclasses import replace

    return replace(obj, **changes)


def resolve_scenario_path(name_or_path: str | Path) -> Path:
    """A path as given if it exists, else a bundled scenario by file name or stem
    (``soccer_field_changed`` -> services/sim/scenarios/soccer_field_changed.toml)."""
    p = Path(name_or_path)
    if p.exists():
        return p.resolve()
    for candidate in (SCENARIO_DIR / p.name, SCENARIO_DIR / f"{p.name}.toml"):
        if candidate.exists():
            return candidate
    raise ScenarioError(f"{name_or_path}: no such scenario file (bundled ones: "
                        f"{', '.join(sorted(q.stem for q in SCENARIO_DIR.glob('*.toml')))})")


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Parse and validate a scenario file; raises ScenarioError naming file, field, reason."""
    path = resolve_scenario_path(name_or_path)
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read: {exc}") from None
    return _parse(raw, path)


class _Fields:
    """Typed access to one TOML table, with errors that name the file and field."""

    def __init__(self, table: dict, path: Path, where: str):
        if not isinstance(table, dict):
            raise ScenarioError(f"{path}: {where}: must be a table, got {type(table).__name__}")
        self.table, self.path, self.where = table, path, where

    def only(self, known: set[str] | frozenset[str]) -> "_Fields":
        """Reject keys outside ``known``: a misspelt field must not silently fall back to
        its default (``yaw = 30`` instead of ``yaw_deg = 30`` would fly a 0 degree gate)."""
        unknown = sorted(set(self.table) - set(known))
        if unknown:
            raise self._err(unknown[0], f"unknown field (known here: {', '.join(sorted(known))})")
        return self

    def _err(self, key: str, why: str) -> ScenarioError:
        return ScenarioError(f"{self.path}: {self.where}{'.' if self.where else ''}{key}: {why}")

    def number(self, key: str, default: float | None = None, *, positive: bool = False,
               minimum: float | None = None) -> float:
        if key not in self.table:
            if default is None:
                raise self._err(key, "required field is missing")
            return float(default)
        value = self.table[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self._err(key, f"must be a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise self._err(key, f"must be finite, got {value!r}")
        if positive and value <= 0:
            raise self._err(key, f"must be > 0, got {value!r}")
        if minimum is not None and value < minimum:
            raise self._err(key, f"must be >= {minimum}, got {value!r}")
        return value

    def vector(self, key: str, length: int, default=None, *, positive: bool = False) -> np.ndarray:
        if key not in self.table:
            if default is None:
                raise self._err(key, "required field is missing")
            return np.asarray(default, dtype=float)
        value = self.table[key]
        if not isinstance(value, list) or len(value) != length:
            raise self._err(key, f"must be a list of {length} numbers, got {value!r}")
        if any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in value):
            raise self._err(key, f"must be a list of {length} numbers, got {value!r}")
        arr = np.asarray(value, dtype=float)
        if not np.all(np.isfinite(arr)):
            raise self._err(key, f"must be finite, got {value!r}")
        if positive and np.any(arr <= 0):
            raise self._err(key, f"every entry must be > 0, got {value!r}")
        return arr

    def string(self, key: str, default: str | None = None, choices: tuple[str, ...] | None = None) -> str:
        if key not in self.table:
            if default is None:
                raise self._err(key, "required field is missing")
            return default
        value = self.table[key]
        if not isinstance(value, str) or not value:
            raise self._err(key, f"must be a non-empty string, got {value!r}")
        if choices is not None and value not in choices:
            raise self._err(key, f"must be one of {', '.join(choices)}, got {value!r}")
        return value


def _parse(raw: dict, path: Path) -> Scenario:
    top = _Fields(raw, path, "").only(_TOP_KEYS)
    name = top.string("name", default=path.stem)
    world = _Fields(raw.get("world", {}), path, "world").only({"size"})
    size = world.vector("size", 3, default=[55.0, 40.0, 5.0], positive=True)
    start = _Fields(raw.get("start", {}), path, "start").only({"position", "yaw_deg"})
    start_position = start.vector("position", 3)
    start_yaw = math.radians(start.number("yaw_deg", 0.0))
    mission = _Fields(raw.get("mission", {}), path, "mission").only({"total_time_s"})
    total_time = mission.number("total_time_s", positive=True)

    vehicle_table = raw.get("vehicle", {})
    vehicle_fields = _Fields(vehicle_table, path, "vehicle")
    vehicle = {}
    for key in vehicle_table:
        if key not in VEHICLE_OVERRIDE_KEYS:
            raise vehicle_fields._err(key, f"unknown vehicle parameter (known: {', '.join(sorted(VEHICLE_OVERRIDE_KEYS))})")
        vehicle[key] = vehicle_fields.number(key, positive=True)

    raw_gates = raw.get("gates")
    if not isinstance(raw_gates, list) or not raw_gates:
        raise ScenarioError(f"{path}: gates: at least one [[gates]] entry is required")
    gates = []
    for i, g in enumerate(raw_gates):
        f = _Fields(g, path, f"gates[{i}]").only({"name", "center", "yaw_deg", "inner", "frame"})
        inner = f.vector("inner", 2, default=[1.6, 1.6], positive=True)
        gates.append(Gate(
            name=f.string("name", default=f"gate{i + 1}"),
            center=f.vector("center", 3),
            yaw=math.radians(f.number("yaw_deg", 0.0)),
            inner=(float(inner[0]), float(inner[1])),
            frame=f.number("frame", 0.2, positive=True),
        ))

    obstacles = []
    raw_obstacles = raw.get("obstacles", [])
    if not isinstance(raw_obstacles, list):
        raise ScenarioError(f"{path}: obstacles: must be an array of [[obstacles]] tables, "
                            f"got {type(raw_obstacles).__name__}")
    for i, o in enumerate(raw_obstacles):
        f = _Fields(o, path, f"obstacles[{i}]")
        kind = f.string("kind", choices=("box", "cylinder"))
        f.only(_OBSTACLE_KEYS[kind])
        center = f.vector("center", 3)
        yaw = math.radians(f.number("yaw_deg", 0.0))
        if kind == "box":
            s = f.vector("size", 3, positive=True)
            obstacles.append(Obstacle("box", center, size=(float(s[0]), float(s[1]), float(s[2])), yaw=yaw))
        else:
            obstacles.append(Obstacle("cylinder", center, yaw=yaw, radius=f.number("radius", positive=True),
                                      height=f.number("height", positive=True)))

    prior_path = path
    if "prior" in raw:
        prior_path = (path.parent / top.string("prior")).resolve()
        if not prior_path.exists():
            raise top._err("prior", f"no such file {prior_path}")

    scenario = Scenario(name=name, path=path, world_size=size, start_position=start_position,
                        start_yaw=start_yaw, total_time_s=total_time, gates=tuple(gates),
                        obstacles=tuple(obstacles), vehicle=vehicle, prior_path=prior_path)
    for label, p in [("start.position", start_position)] + [(f"gates[{i}].center", g.center) for i, g in enumerate(gates)] \
            + [(f"obstacles[{i}].center", o.center) for i, o in enumerate(obstacles)]:
        if not scenario.contains(p):
            raise ScenarioError(f"{path}: {label}: {p.tolist()} lies outside the world box 0..{size.tolist()}")
    return scenario
