"""Wire messages (contract: ../shared/DESIGN.md, "Messages" and "Zenoh key expressions").

Every message on the bus is a msgpack map with string keys.  Inside a service nothing
passes those maps around: they become the frozen dataclasses below at the edge, through
:func:`decode`, and go back through :func:`encode`.

Conventions on the wire
- ``t`` is sim time (s), ``stamp_ns`` the sender's wall clock when sent (``time.time_ns()``),
  ``seq`` a per-stream counter.
- Arrays are maps ``{"dtype": "<f4", "shape": [N, 3], "data": <bytes>}``, little-endian.
  Vectors of 3 or 4 numbers are plain lists (an array map is accepted too).
- A pose is ``{"p": [x, y, z], "q": [w, x, y, z]}`` (the camera or body frame in the world).
- A trajectory is ``{"t0", "dt", "degree", "ctrl"}``: a uniform B-spline (``ctrl`` N x 3)
  valid on ``[t0, t0 + (N - degree) * dt]``; it decodes to :class:`common.bspline.UniformBSpline`.

Validation: :func:`decode` never raises anything but :class:`DecodeError`, whose ``code``
is one of :class:`ErrorCode` and whose message names the field and the reason.  Unknown
keys are ignored so newer senders can add fields.  Range checks that depend on the world
(a guidance point outside the field, say) use :class:`Limits`.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from enum import Enum
from typing import Any, ClassVar, TypeVar

import msgpack
import numpy as np


class ErrorCode(str, Enum):
    """Why a payload was rejected (also the ``error`` field of a replan ``reply_err``)."""

    MALFORMED = "malformed"          # not msgpack, or not a map at the top
    MISSING_KEY = "missing_key"      # a required key is absent
    WRONG_TYPE = "wrong_type"        # a value of the wrong type (a string for a float, ...)
    NOT_FINITE = "not_finite"        # NaN or infinity
    OUT_OF_RANGE = "out_of_range"    # a value outside its allowed range
    OVERSIZE = "oversize"            # payload or array larger than allowed
    BAD_ARRAY = "bad_array"          # array map inconsistent (dtype, shape vs data length)
    INTERNAL = "internal"            # the receiver failed on a valid message (queries only)


class DecodeError(ValueError):
    """A payload that cannot be used.  ``code`` is an :class:`ErrorCode`, ``message`` the text."""

    def __init__(self, code: ErrorCode, message: str):
        super().__init__(f"{code.value}: {message}")
        self.code = code
        self.message = message

    def to_reply(self) -> dict:
        """The ``reply_err`` payload: ``{"error": <code>, "message": <text>}``."""
        return {"error": self.code.value, "message": self.message}


@dataclass(frozen=True)
class Limits:
    """Plausibility limits applied while decoding.

    ``world_lo``/``world_hi`` (3,) m bound points that must lie in the world (guidance points,
    depth points, vehicle positions), grown by ``world_margin`` m.  The default box is a
    generous sanity bound; services that know their scenario pass :meth:`for_world`.
    """

    world_lo: tuple[float, float, float] = (-1.0e4, -1.0e4, -1.0e4)  # m
    world_hi: tuple[float, float, float] = (1.0e4, 1.0e4, 1.0e4)     # m
    world_margin: float = 1.0                # m, slack around the box
    max_payload_bytes: int = 64 * 1024 * 1024  # whole encoded message
    max_points: int = 2_000_000              # depth cloud points
    max_ctrl: int = 10_000                   # trajectory control points
    max_image_bytes: int = 16 * 1024 * 1024  # encoded FPV image
    max_image_side: int = 8192               # px
    max_tile_side: int = 256                 # voxels per EDF tile side
    max_time_s: float = 1.0e6                # sim time, s

    @classmethod
    def for_world(cls, size, margin: float = 1.0, **kwargs) -> "Limits":
        """Limits for a world box ``[0, size]`` (size (3,) m, field corner at the origin)."""
        s = [float(x) for x in size]
        return cls(world_lo=(0.0, 0.0, 0.0), world_hi=(s[0], s[1], s[2]), world_margin=margin, **kwargs)


DEFAULT_LIMITS = Limits()

# m: the slack the services give their scenario's world box when decoding (vehicle
# positions, depth points, trajectory control points).  The planner holds its own output
# to it before publishing: a trajectory the sim would drop must never become current.
WORLD_MARGIN_M = 10.0

# --------------------------------------------------------------------------------------
# Field readers: each takes the map, the key and the message name for the error text.
# --------------------------------------------------------------------------------------
_MISSING = object()
_ALLOWED_DTYPES = {"<f4", "<f8", "<f2", "<i4", "<i8", "<u2", "<u4", "|u1", "<u1", "u1", "|i1", "<i2", "|b1"}


def _err(code: ErrorCode, where: str, text: str) -> DecodeError:
    return DecodeError(code, f"{where}: {text}")


def _get(d: dict, key: str, where: str, default=_MISSING):
    if key in d:
        return d[key]
    if default is _MISSING:
        raise _err(ErrorCode.MISSING_KEY, where, f"missing required key {key!r}")
    return default


def _as_float(x, where: str, *, lo: float = -math.inf, hi: float = math.inf, lo_open: bool = False) -> float:
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        raise _err(ErrorCode.WRONG_TYPE, where, f"expected a number, got {type(x).__name__}")
    v = float(x)
    if not math.isfinite(v):
        raise _err(ErrorCode.NOT_FINITE, where, f"must be finite, got {v!r}")
    if v < lo or v > hi or (lo_open and v == lo):
        bracket = "(" if lo_open else "["
        raise _err(ErrorCode.OUT_OF_RANGE, where, f"{v!r} outside {bracket}{lo}, {hi}]")
    return v


def _as_int(x, where: str, *, lo: int = 0, hi: int = 2**63 - 1) -> int:
    if isinstance(x, bool) or not isinstance(x, int):
        raise _err(ErrorCode.WRONG_TYPE, where, f"expected an integer, got {type(x).__name__}")
    if x < lo or x > hi:
        raise _err(ErrorCode.OUT_OF_RANGE, where, f"{x} outside [{lo}, {hi}]")
    return int(x)


def _as_str(x, where: str, choices=None, max_len: int = 4096) -> str:
    if not isinstance(x, str):
        raise _err(ErrorCode.WRONG_TYPE, where, f"expected a string, got {type(x).__name__}")
    if len(x) > max_len:
        raise _err(ErrorCode.OVERSIZE, where, f"string of {len(x)} characters, at most {max_len}")
    if choices is not None and x not in choices:
        raise _err(ErrorCode.OUT_OF_RANGE, where, f"{x!r} not one of {sorted(choices)}")
    return x


def _as_map(x, where: str) -> dict:
    if not isinstance(x, dict):
        raise _err(ErrorCode.WRONG_TYPE, where, f"expected a map, got {type(x).__name__}")
    return x


def array_to_wire(a: np.ndarray) -> dict:
    """ndarray -> ``{"dtype", "shape", "data"}`` with little-endian data."""
    a = np.ascontiguousarray(a)
    if a.dtype.byteorder == ">":
        a = a.astype(a.dtype.newbyteorder("<"))
    return {"dtype": a.dtype.str, "shape": list(a.shape), "data": a.tobytes()}


def array_from_wire(obj, where: str, *, dtypes=None, ndim: int | None = None, trailing: tuple = (),
                    max_elems: int = 2**31, finite: bool = True) -> np.ndarray:
    """``{"dtype", "shape", "data"}`` -> read-only ndarray, validated.

    ``dtypes``: accepted dtype strings (None = any little-endian numeric); ``ndim`` and
    ``trailing`` (the last dimensions, e.g. ``(3,)`` for N x 3) constrain the shape.
    """
    m = _as_map(obj, where)
    dt_s = _as_str(_get(m, "dtype", where), f"{where}.dtype", max_len=8)
    if dt_s not in _ALLOWED_DTYPES or (dtypes is not None and dt_s not in dtypes):
        raise _err(ErrorCode.BAD_ARRAY, where, f"dtype {dt_s!r} not accepted"
                   + (f" (expected one of {sorted(dtypes)})" if dtypes else ""))
    shape_raw = _get(m, "shape", where)
    if not isinstance(shape_raw, list) or len(shape_raw) > 8:
        raise _err(ErrorCode.BAD_ARRAY, where, "shape must be a list of at most 8 integers")
    shape = tuple(_as_int(s, f"{where}.shape", hi=2**31) for s in shape_raw)
    if ndim is not None and len(shape) != ndim:
        raise _err(ErrorCode.BAD_ARRAY, where, f"expected {ndim} dimensions, got shape {list(shape)}")
    if trailing and tuple(shape[-len(trailing):]) != tuple(trailing):
        raise _err(ErrorCode.BAD_ARRAY, where, f"shape {list(shape)} must end in {list(trailing)}")
    n = math.prod(shape)
    if n > max_elems:
        raise _err(ErrorCode.OVERSIZE, where, f"{n} elements, at most {max_elems}")
    data = _get(m, "data", where)
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise _err(ErrorCode.WRONG_TYPE, where, f"data must be bytes, got {type(data).__name__}")
    dt = np.dtype(dt_s)
    if len(data) != n * dt.itemsize:
        raise _err(ErrorCode.BAD_ARRAY, where, f"{len(data)} data bytes for shape {list(shape)} of {dt_s} "
                   f"({n * dt.itemsize} expected)")
    a = np.frombuffer(bytes(data), dtype=dt).reshape(shape)
    if finite and dt.kind == "f" and not np.all(np.isfinite(a)):
        raise _err(ErrorCode.NOT_FINITE, where, f"{int(np.sum(~np.isfinite(a)))} NaN/inf values")
    return a


def _vec(x, where: str, n: int) -> np.ndarray:
    """A plain list of n numbers (or an array map of n floats) -> float64 (n,)."""
    if isinstance(x, dict):
        a = array_from_wire(x, where, ndim=1, trailing=(n,)).astype(float)
        return a
    if not isinstance(x, (list, tuple)) or len(x) != n:
        got = f"{len(x)} values" if isinstance(x, (list, tuple)) else type(x).__name__
        raise _err(ErrorCode.WRONG_TYPE, where, f"expected a list of {n} numbers, got {got}")
    a = np.array([_as_float(v, f"{where}[{i}]") for i, v in enumerate(x)], dtype=float)
    a.setflags(write=False)
    return a


def _in_world(p: np.ndarray, where: str, limits: Limits) -> None:
    lo = np.asarray(limits.world_lo) - limits.world_margin
    hi = np.asarray(limits.world_hi) + limits.world_margin
    bad = np.any((p < lo) | (p > hi), axis=-1)
    if np.any(bad):
        first = np.asarray(p).reshape(-1, 3)[np.flatnonzero(np.ravel(bad))[0]]
        # formatted, not np.round: rounding a 1e308 overflows (a bit-flipped payload)
        raise _err(ErrorCode.OUT_OF_RANGE, where, f"{int(np.sum(bad))} point(s) outside the world box "
                   f"{lo.tolist()}..{hi.tolist()}, e.g. [{', '.join(f'{v:.6g}' for v in first)}]")


def _unit_quat(x, where: str) -> np.ndarray:
    q = _vec(x, where, 4)
    largest = float(np.max(np.abs(q)))
    if largest > 2.0:                      # no unit quaternion; and its norm could overflow
        raise _err(ErrorCode.OUT_OF_RANGE, where, f"quaternion (w, x, y, z) must be unit, got components up to "
                   f"{largest:.6g}")
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > 1e-3:
        raise _err(ErrorCode.OUT_OF_RANGE, where, f"quaternion (w, x, y, z) must be unit, norm is {norm:.6g}")
    return q


def _time(d: dict, where: str, limits: Limits, key: str = "t") -> float:
    return _as_float(_get(d, key, where), f"{where}.{key}", lo=0.0, hi=limits.max_time_s)


def _stamp(d: dict, where: str) -> int:
    return _as_int(_get(d, "stamp_ns", where), f"{where}.stamp_ns")


def _seq(d: dict, where: str, required: bool = True) -> int:
    return _as_int(_get(d, "seq", where, _MISSING if required else 0), f"{where}.seq")


def _vlist(a) -> list[float]:
    return [float(x) for x in np.asarray(a, dtype=float).ravel()]


# --------------------------------------------------------------------------------------
# Pieces shared by several messages
# --------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class PoseMsg:
    """A frame's pose in the world: position ``p`` (3,) m and unit quaternion ``q`` (w, x, y, z)
    rotating frame vectors to world.  Duck-compatible with ``common.geometry.Pose`` (.p, .q)."""

    p: np.ndarray
    q: np.ndarray

    @classmethod
    def of(cls, pose) -> "PoseMsg":
        """From anything with ``.p`` and ``.q`` (e.g. ``common.geometry.Pose``)."""
        return cls(np.asarray(pose.p, dtype=float), np.asarray(pose.q, dtype=float))

    def to_wire(self) -> dict:
        return {"p": _vlist(self.p), "q": _vlist(self.q)}

    @classmethod
    def from_wire(cls, obj, where: str, limits: Limits) -> "PoseMsg":
        m = _as_map(obj, where)
        p = _vec(_get(m, "p", where), f"{where}.p", 3)
        _in_world(p, f"{where}.p", limits)
        return cls(p, _unit_quat(_get(m, "q", where), f"{where}.q"))

    def to_geometry(self):
        """As ``common.geometry.Pose``."""
        from common.geometry import Pose

        return Pose(np.array(self.p), np.array(self.q))


def trajectory_to_wire(traj) -> dict:
    """A uniform B-spline (anything with .t0, .dt, .degree, .ctrl (N, 3)) -> wire map."""
    return {"t0": float(traj.t0), "dt": float(traj.dt), "degree": int(traj.degree),
            "ctrl": array_to_wire(np.asarray(traj.ctrl, dtype="<f8"))}


def trajectory_from_wire(obj, where: str, limits: Limits = DEFAULT_LIMITS):
    """Wire map -> :class:`common.bspline.UniformBSpline`, validated (finite, in the world,
    enough control points for the degree)."""
    m = _as_map(obj, where)
    t0 = _as_float(_get(m, "t0", where), f"{where}.t0", lo=-limits.max_time_s, hi=limits.max_time_s)
    dt = _as_float(_get(m, "dt", where), f"{where}.dt", lo=0.0, hi=1.0e3, lo_open=True)
    degree = _as_int(_get(m, "degree", where), f"{where}.degree", lo=1, hi=7)
    ctrl = array_from_wire(_get(m, "ctrl", where), f"{where}.ctrl", dtypes={"<f8", "<f4"}, ndim=2,
                           trailing=(3,), max_elems=3 * limits.max_ctrl)
    if ctrl.shape[0] < degree + 1:
        raise _err(ErrorCode.OUT_OF_RANGE, f"{where}.ctrl",
                   f"{ctrl.shape[0]} control points, a degree-{degree} spline needs at least {degree + 1}")
    _in_world(ctrl, f"{where}.ctrl", replace(limits, world_margin=max(limits.world_margin, 5.0)))
    from common.bspline import UniformBSpline

    try:
        return UniformBSpline(t0, dt, np.array(ctrl, dtype=float), degree=degree)
    except ValueError as exc:
        raise _err(ErrorCode.OUT_OF_RANGE, where, str(exc)) from None


# --------------------------------------------------------------------------------------
# Messages
# --------------------------------------------------------------------------------------
class EventKind(str, Enum):
    """Referee events (contract)."""

    GATE_PASSED = "gate_passed"
    GATE_MISSED = "gate_missed"
    COLLISION = "collision"
    FINISHED = "finished"
    TIMEOUT = "timeout"
    OUT_OF_BOUNDS = "out_of_bounds"


class ClickSource(str, Enum):
    CONSOLE = "console"
    REPLAY = "replay"
    SYNTHETIC = "synthetic"


class ReplanMode(str, Enum):
    HTP = "htp"
    NON_HG = "non_hg"


class ReplanStatus(str, Enum):
    OK = "ok"
    INFEASIBLE = "infeasible"
    NO_STATE = "no_state"
    NO_MAP = "no_map"
    BUSY = "busy"


class Message:
    """Base of every wire message: ``KEY`` is the key suffix after ``htp/<ns>/``
    (None for query payloads), ``MAX_BYTES`` the largest accepted encoded payload."""

    KEY: ClassVar[str | None] = None
    MAX_BYTES: ClassVar[int] = 64 * 1024

    def to_wire(self) -> dict:  # pragma: no cover - every subclass overrides
        raise NotImplementedError

    @classmethod
    def from_wire(cls, d: dict, limits: Limits):  # pragma: no cover
        raise NotImplementedError


@dataclass(frozen=True, eq=False)
class State(Message):
    """Vehicle state: position ``p``, velocity ``v``, acceleration ``a`` (3,) world frame
    (m, m/s, m/s^2); attitude ``q`` (w, x, y, z) body -> world; body rates ``w`` (3,) rad/s."""

    KEY: ClassVar[str] = "sim/state"
    MAX_BYTES: ClassVar[int] = 4096
    t: float
    p: np.ndarray
    v: np.ndarray
    a: np.ndarray
    q: np.ndarray
    w: np.ndarray
    seq: int = 0
    stamp_ns: int = 0

    def to_wire(self) -> dict:
        return {"t": float(self.t), "stamp_ns": int(self.stamp_ns), "seq": int(self.seq), "p": _vlist(self.p),
                "v": _vlist(self.v), "a": _vlist(self.a), "q": _vlist(self.q), "w": _vlist(self.w)}

    @classmethod
    def from_wire(cls, d: dict, limits: Limits) -> "State":
        w = "state"
        p = _vec(_get(d, "p", w), f"{w}.p", 3)
        _in_world(p, f"{w}.p", replace(limits, world_margin=max(limits.world_margin, 50.0)))
        return cls(t=_time(d, w, limits), p=p, v=_vec(_get(d, "v", w), f"{w}.v", 3),
                   a=_vec(_get(d, "a", w), f"{w}.a", 3), q=_unit_quat(_get(d, "q", w), f"{w}.q"),
                   w=_vec(_get(d, "w", w), f"{w}.w", 3), seq=_seq(d, w, required=False), stamp_ns=_stamp(d, w))

    @classmethod
    def of(cls, s, seq: int = 0) -> "State":
        """From a ``VehicleState``-like object (t, p, v, a, q, w)."""
        f = lambda x: np.asarray(x, dtype=float)  # noqa: E731
        return cls(t=float(s.t), p=f(s.p), v=f(s.v), a=f(s.a), q=f(s.q), w=f(s.w), seq=seq)


@dataclass(frozen=True, eq=False)
class DepthCloud(Message):
    """One depth frame as a point cloud: ``points`` (N, 3) float32, world frame, m; the
    camera ``pose`` it was taken from; ``range_max`` m (returns beyond it are dropped).
    ``camera`` (optional extension): the depth camera's (width, height, fx, fy, cx, cy)
    (px), so the mapper can clear free space by projection instead of angular binning."""

    KEY: ClassVar[str] = "sim/depth"
    MAX_BYTES: ClassVar[int] = 64 * 1024 * 1024
    t: float
    seq: int
    pose: PoseMsg
    points: np.ndarray
    range_max: float
    camera: tuple | None = None
    stamp_ns: int = 0

    def to_wire(self) -> dict:
        d = {"t": float(self.t), "stamp_ns": int(self.stamp_ns), "seq": int(self.seq),
             "pose": self.pose.to_wire(), "points": array_to_wire(np.asarray(self.points, dtype="<f4")),
             "range_max": float(self.range_max)}
        if self.camera is not None:
            w, h, fx, fy, cx, cy = self.camera
            d["camera"] = {"width": int(w), "height": int(h), "K": [float(fx), float(fy), float(cx), float(cy)]}
        return d

    def pinhole(self):
        """The camera as ``common.camera.PinholeCamera`` (None when not sent)."""
        if self.camera is None:
            return None
        from common.camera import PinholeCamera

        return PinholeCamera(*self.camera)

    @classmethod
    def from_wire(cls, d: dict, limits: Limits) -> "DepthCloud":
        w = "depth"
        pts = array_from_wire(_get(d, "points", w), f"{w}.points", dtypes={"<f4"}, ndim=2, trailing=(3,),
                              max_elems=3 * limits.max_points)
        _in_world(pts, f"{w}.points", limits)
        cam = None
        if d.get("camera") is not None:
            c = _as_map(d["camera"], f"{w}.camera")
            cw = _as_int(_get(c, "width", f"{w}.camera"), f"{w}.camera.width", lo=1, hi=limits.max_image_side)
            ch = _as_int(_get(c, "height", f"{w}.camera"), f"{w}.camera.height", lo=1, hi=limits.max_image_side)
            k = _vec(_get(c, "K", f"{w}.camera"), f"{w}.camera.K", 4)
            if k[0] <= 0 or k[1] <= 0:
                raise _err(ErrorCode.OUT_OF_RANGE, f"{w}.camera.K", f"focal lengths must be positive, got {k[:2].tolist()}")
            cam = (cw, ch, *k.tolist())
        return cls(t=_time(d, w, limits), seq=_seq(d, w), pose=PoseMsg.from_wire(_get(d, "pose", w), f"{w}.pose",
                   replace(limits, world_margin=max(limits.world_margin, 50.0))), points=pts,
                   range_max=_as_float(_get(d, "range_max", w), f"{w}.range_max", lo=0.0, hi=1e4, lo_open=True),
                   camera=cam, stamp_ns=_stamp(d, w))


FPV_FORMATS = ("jpeg", "png", "rgb8")


@dataclass(frozen=True, eq=False)
class FpvFrame(Message):
    """A first-person-view colour frame: ``image`` encoded bytes in ``format`` ("jpeg", "png",
    or "rgb8" raw H x W x 3), intrinsics ``K`` = (fx, fy, cx, cy) px, camera ``pose``.

    ``object_ids`` (H, W) uint16 (extension key, optional): per-pixel object ids as the
    simulator renders them (0 none, 1 floor, 100 + i gate i, 200 + j obstacle j); the
    synthetic pilot uses them in place of a person's recognition.
    """

    KEY: ClassVar[str] = "sim/fpv"
    MAX_BYTES: ClassVar[int] = 64 * 1024 * 1024
    t: float
    seq: int
    width: int
    height: int
    K: tuple[float, float, float, float]
    pose: PoseMsg
    format: str
    image: bytes
    object_ids: np.ndarray | None = None
    stamp_ns: int = 0

    def to_wire(self) -> dict:
        d = {"t": float(self.t), "stamp_ns": int(self.stamp_ns), "seq": int(self.seq), "width": int(self.width),
             "height": int(self.height), "K": [float(k) for k in self.K], "pose": self.pose.to_wire(),
             "format": self.format, "image": bytes(self.image)}
        if self.object_ids is not None:
            d["object_ids"] = array_to_wire(np.asarray(self.object_ids, dtype="<u2"))
        return d

    @classmethod
    def from_wire(cls, d: dict, limits: Limits) -> "FpvFrame":
        w = "fpv"
        width = _as_int(_get(d, "width", w), f"{w}.width", lo=1, hi=limits.max_image_side)
        height = _as_int(_get(d, "height", w), f"{w}.height", lo=1, hi=limits.max_image_side)
        k = _vec(_get(d, "K", w), f"{w}.K", 4)
        if k[0] <= 0 or k[1] <= 0:
            raise _err(ErrorCode.OUT_OF_RANGE, f"{w}.K", f"focal lengths must be positive, got {k[:2].tolist()}")
        fmt = _as_str(_get(d, "format", w), f"{w}.format", FPV_FORMATS)
        image = _get(d, "image", w)
        if not isinstance(image, (bytes, bytearray)):
            raise _err(ErrorCode.WRONG_TYPE, f"{w}.image", f"expected bytes, got {type(image).__name__}")
        if len(image) > limits.max_image_bytes:
            raise _err(ErrorCode.OVERSIZE, f"{w}.image", f"{len(image)} bytes, at most {limits.max_image_bytes}")
        if fmt == "rgb8" and len(image) != width * height * 3:
            raise _err(ErrorCode.BAD_ARRAY, f"{w}.image", f"rgb8 needs {width * height * 3} bytes, got {len(image)}")
        ids = None
        if d.get("object_ids") is not None:
            ids = array_from_wire(d["object_ids"], f"{w}.object_ids", dtypes={"<u2"}, ndim=2)
            if ids.shape != (height, width):
                raise _err(ErrorCode.BAD_ARRAY, f"{w}.object_ids", f"shape {list(ids.shape)} is not [height, width] "
                           f"= {[height, width]}")
        return cls(t=_time(d, w, limits), seq=_seq(d, w), width=width, height=height, K=tuple(k.tolist()),
                   pose=PoseMsg.from_wire(_get(d, "pose", w), f"{w}.pose",
                                          replace(limits, world_margin=max(limits.world_margin, 50.0))),
                   format=fmt, image=bytes(image), object_ids=ids, stamp_ns=_stamp(d, w))

    def rgb(self) -> np.ndarray:
        """The decoded image, (H, W, 3) uint8."""
        if self.format == "rgb8":
            return np.frombuffer(self.image, dtype=np.uint8).reshape(self.height, self.width, 3)
        import io

        from PIL import Image

        return np.asarray(Image.open(io.BytesIO(self.image)).convert("RGB"))


@dataclass(frozen=True, eq=False)
class Event(Message):
    """A referee event: ``kind``, the ``gate`` index it concerns (or None), free ``detail`` text."""

    KEY: ClassVar[str] = "sim/event"
    t: float
    kind: EventKind
    gate: int | None = None
    detail: str = ""
    seq: int = 0
    stamp_ns: int = 0

    def to_wire(self) -> dict:
        return {"t": float(self.t), "stamp_ns": int(self.stamp_ns), "seq": int(self.seq),
                "kind": EventKind(self.kind).value, "gate": None if self.gate is None else int(self.gate),
                "detail": str(self.detail)}

    @classmethod
    def from_wire(cls, d: dict, limits: Limits) -> "Event":
        w = "event"
        kind = EventKind(_as_str(_get(d, "kind", w), f"{w}.kind", {k.value for k in EventKind}))
        gate = _get(d, "gate", w, None)
        detail = _get(d, "detail", w, "")
        return cls(t=_time(d, w, limits), kind=kind, gate=None if gate is None else _as_int(gate, f"{w}.gate", hi=10**6),
                   detail="" if detail is None else _as_str(detail, f"{w}.detail"), seq=_seq(d, w, required=False),
                   stamp_ns=_stamp(d, w))


@dataclass(frozen=True, eq=False)
class EdfTile(Message):
    """One EDF tile (key ``htp/<ns>/map/edf/<ix>/<iy>/<iz>``), the wire form of
    ``common.edf.encode_tile`` (see common/edf.py for the quantization).

    ``index`` (ix, iy, iz) integer tile indices; ``version`` increases with every change;
    ``resolution`` m per voxel, ``tile_size`` T voxels per side, ``origin`` (3,) m of the layout;
    ``d_max`` m truncation; ``codes`` (T, T, T) uint16, indexed [x, y, z], distance =
    ``codes * d_max / 65535`` m (``encoding`` "u16").  ``depth_seq``/``depth_stamp_ns``
    (optional extensions) name the depth cloud whose integration produced this version,
    for the depth -> tile latency.
    """

    KEY: ClassVar[str] = "map/edf"
    MAX_BYTES: ClassVar[int] = 64 * 1024 * 1024
    t: float
    index: tuple[int, int, int]
    version: int
    resolution: float
    tile_size: int
    origin: tuple[float, float, float]
    d_max: float
    codes: np.ndarray
    encoding: str = "u16"
    seq: int = 0
    depth_seq: int | None = None
    depth_stamp_ns: int | None = None
    stamp_ns: int = 0

    @property
    def key_suffix(self) -> str:
        return f"map/edf/{self.index[0]}/{self.index[1]}/{self.index[2]}"

    @classmethod
    def of(cls, update, layout, d_max: float, t: float, seq: int = 0, depth_seq: int | None = None,
           depth_stamp_ns: int | None = None) -> "EdfTile":
        """From a ``common.edf.TileUpdate`` and the mapper's layout and truncation."""
        from common.edf import encode_tile

        w = encode_tile(update, layout, d_max)
        return cls(t=float(t), index=tuple(w["index"]), version=w["version"], resolution=float(w["resolution"]),
                   tile_size=int(w["tile_size"]), origin=tuple(float(o) for o in w["origin"]), d_max=float(w["d_max"]),
                   codes=w["distances"], encoding=w["encoding"], seq=seq, depth_seq=depth_seq,
                   depth_stamp_ns=depth_stamp_ns)

    def to_edf_wire(self) -> dict:
        """The plain dict ``common.edf.decode_tile`` / ``TiledEdf.apply`` take."""
        return {"index": list(self.index), "version": self.version, "resolution": self.resolution,
                "tile_size": self.tile_size, "origin": list(self.origin), "d_max": self.d_max,
                "encoding": self.encoding, "distances": self.codes}

    def distances(self) -> np.ndarray:
        """Distances (T, T, T) float32, m."""
        return self.codes.astype(np.float32) * np.float32(self.d_max / 65535.0)

    def to_wire(self) -> dict:
        d = {"t": float(self.t), "stamp_ns": int(self.stamp_ns), "seq": int(self.seq),
             "index": [int(i) for i in self.index], "version": int(self.version),
             "resolution": float(self.resolution), "tile_size": int(self.tile_size),
             "origin": [float(o) for o in self.origin], "d_max": float(self.d_max), "encoding": self.encoding,
             "distances": array_to_wire(np.asarray(self.codes, dtype="<u2"))}
        if self.depth_seq is not None:
            d["depth_seq"] = int(self.depth_seq)
        if self.depth_stamp_ns is not None:
            d["depth_stamp_ns"] = int(self.depth_stamp_ns)
        return d

    @classmethod
    def from_wire(cls, d: dict, limits: Limits) -> "EdfTile":
        w = "edf_tile"
        idx = _get(d, "index", w)
        if not isinstance(idx, list) or len(idx) != 3:
            raise _err(ErrorCode.WRONG_TYPE, f"{w}.index", "expected a list of 3 integers")
        index = tuple(_as_int(i, f"{w}.index", lo=-(2**31), hi=2**31) for i in idx)
        ts = _as_int(_get(d, "tile_size", w), f"{w}.tile_size", lo=1, hi=limits.max_tile_side)
        enc = _as_str(d.get("encoding", "u16"), f"{w}.encoding", {"u16"})
        codes = array_from_wire(_get(d, "distances", w), f"{w}.distances", dtypes={"<u2"}, ndim=3)
        if codes.shape != (ts, ts, ts):
            raise _err(ErrorCode.BAD_ARRAY, f"{w}.distances",
                       f"shape {list(codes.shape)} is not tile_size^3 = {[ts] * 3}")
        dseq = d.get("depth_seq")
        dstamp = d.get("depth_stamp_ns")
        return cls(t=_time(d, w, limits), index=index, version=_as_int(_get(d, "version", w), f"{w}.version"),
                   resolution=_as_float(_get(d, "resolution", w), f"{w}.resolution", lo=0.0, hi=100.0, lo_open=True),
                   tile_size=ts, origin=tuple(_vec(d.get("origin", [0.0, 0.0, 0.0]), f"{w}.origin", 3).tolist()),
                   d_max=_as_float(_get(d, "d_max", w), f"{w}.d_max", lo=0.0, hi=1e4, lo_open=True), codes=codes,
                   encoding=enc, seq=_seq(d, w, required=False),
                   depth_seq=None if dseq is None else _as_int(dseq, f"{w}.depth_seq"),
                   depth_stamp_ns=None if dstamp is None else _as_int(dstamp, f"{w}.depth_stamp_ns"),
                   stamp_ns=_stamp(d, w))


@dataclass(frozen=True, eq=False)
class Click(Message):
    """A click on the FPV view at (u, v) in [0, 1]^2 (origin top-left).  ``frame_seq``
    (optional extension) is the seq of the FPV frame the click was made on."""

    KEY: ClassVar[str] = "operator/click"
    t: float
    seq: int
    u: float
    v: float
    source: ClickSource
    frame_seq: int | None = None
    stamp_ns: int = 0

    def to_wire(self) -> dict:
        d = {"t": float(self.t), "stamp_ns": int(self.stamp_ns), "seq": int(self.seq), "u": float(self.u),
             "v": float(self.v), "source": ClickSource(self.source).value}
        if self.frame_seq is not None:
            d["frame_seq"] = int(self.frame_seq)
        return d

    @classmethod
    def from_wire(cls, d: dict, limits: Limits) -> "Click":
        w = "click"
        fs = d.get("frame_seq")
        return cls(t=_time(d, w, limits), seq=_seq(d, w), u=_as_float(_get(d, "u", w), f"{w}.u", lo=0.0, hi=1.0),
                   v=_as_float(_get(d, "v", w), f"{w}.v", lo=0.0, hi=1.0),
                   source=ClickSource(_as_str(_get(d, "source", w), f"{w}.source", {s.value for s in ClickSource})),
                   frame_seq=None if fs is None else _as_int(fs, f"{w}.frame_seq"), stamp_ns=_stamp(d, w))


@dataclass(frozen=True, eq=False)
class Guidance(Message):
    """A 3-D guidance point ``p`` (3,) m, world frame, made from click ``click_seq``."""

    KEY: ClassVar[str] = "operator/guidance"
    t: float
    seq: int
    p: np.ndarray
    click_seq: int
    stamp_ns: int = 0

    def to_wire(self) -> dict:
        return {"t": float(self.t), "stamp_ns": int(self.stamp_ns), "seq": int(self.seq), "p": _vlist(self.p),
                "click_seq": int(self.click_seq)}

    @classmethod
    def from_wire(cls, d: dict, limits: Limits) -> "Guidance":
        w = "guidance"
        p = _vec(_get(d, "p", w), f"{w}.p", 3)
        _in_world(p, f"{w}.p", limits)
        return cls(t=_time(d, w, limits), seq=_seq(d, w), p=p,
                   click_seq=_as_int(_get(d, "click_seq", w), f"{w}.click_seq"), stamp_ns=_stamp(d, w))


@dataclass(frozen=True, eq=False)
class ReplanRequest(Message):
    """Payload of a get on ``htp/<ns>/planner/replan``.  ``guidance`` (3,) m or None; ``t`` the
    sim time the new trajectory starts from (None = as soon as possible).  ``click_seq`` and
    ``click_stamp_ns`` (optional extensions) tie the request to the click that caused it;
    ``guidance_origin`` (optional extension, (3,) m, only with ``guidance``) is the camera
    position the click's ray was cast from: the guidance point lies on that ray, and the
    planner follows the ray beyond it (services/planner/optimizer.py, ``_tail_offsets``)."""

    KEY: ClassVar[str] = "planner/replan"
    seq: int
    mode: ReplanMode
    guidance: np.ndarray | None = None
    t: float | None = None
    click_seq: int | None = None
    click_stamp_ns: int | None = None
    stamp_ns: int = 0
    guidance_origin: np.ndarray | None = None

    def to_wire(self) -> dict:
        d = {"seq": int(self.seq), "stamp_ns": int(self.stamp_ns), "mode": ReplanMode(self.mode).value,
             "guidance": None if self.guidance is None else _vlist(self.guidance),
             "t": None if self.t is None else float(self.t)}
        if self.click_seq is not None:
            d["click_seq"] = int(self.click_seq)
        if self.click_stamp_ns is not None:
            d["click_stamp_ns"] = int(self.click_stamp_ns)
        if self.guidance_origin is not None:
            d["guidance_origin"] = _vlist(self.guidance_origin)
        return d

    @classmethod
    def from_wire(cls, d: dict, limits: Limits) -> "ReplanRequest":
        w = "replan_request"
        g = d.get("guidance")
        if g is not None:
            g = _vec(g, f"{w}.guidance", 3)
            _in_world(g, f"{w}.guidance", limits)
        t = d.get("t")
        cs, cst = d.get("click_seq"), d.get("click_stamp_ns")
        origin = d.get("guidance_origin")
        if origin is not None:
            if g is None:
                raise _err(ErrorCode.MISSING_KEY, f"{w}.guidance", "guidance_origin given without a guidance point")
            origin = _vec(origin, f"{w}.guidance_origin", 3)
            _in_world(origin, f"{w}.guidance_origin", limits)
        return cls(seq=_seq(d, w), stamp_ns=_stamp(d, w), guidance_origin=origin,
                   mode=ReplanMode(_as_str(_get(d, "mode", w), f"{w}.mode", {m.value for m in ReplanMode})),
                   guidance=g, t=None if t is None else _as_float(t, f"{w}.t", lo=0.0, hi=limits.max_time_s),
                   click_seq=None if cs is None else _as_int(cs, f"{w}.click_seq"),
                   click_stamp_ns=None if cst is None else _as_int(cst, f"{w}.click_stamp_ns"))


COST_KEYS = ("hg", "col", "ref", "smooth", "fea", "total")


@dataclass(frozen=True, eq=False)
class ReplanReply(Message):
    """The planner's answer to a :class:`ReplanRequest` (same ``seq``).  ``trajectory`` is the
    new whole trajectory (a UniformBSpline) or None when ``status`` is not ok; ``segment`` the
    (first, last) optimized control point indices; ``opt_ms`` optimizer wall time, ms.
    Extensions: ``request_stamp_ns`` echoes the request's stamp; ``t`` is the planner's latest
    state time and ``t_start`` the sim time the change starts from (s)."""

    MAX_BYTES: ClassVar[int] = 4 * 1024 * 1024
    seq: int
    status: ReplanStatus
    trajectory: Any = None
    segment: tuple[int, int] | None = None
    iterations: int = 0
    evaluations: int = 0
    opt_ms: float = 0.0
    costs: dict = field(default_factory=dict)
    request_stamp_ns: int | None = None
    t: float | None = None
    t_start: float | None = None
    stamp_ns: int = 0

    def to_wire(self) -> dict:
        d = {"seq": int(self.seq), "stamp_ns": int(self.stamp_ns), "status": ReplanStatus(self.status).value,
             "trajectory": None if self.trajectory is None else trajectory_to_wire(self.trajectory),
             "segment": None if self.segment is None else [int(self.segment[0]), int(self.segment[1])],
             "iterations": int(self.iterations), "evaluations": int(self.evaluations),
             "opt_ms": float(self.opt_ms), "costs": {k: float(v) for k, v in self.costs.items()}}
        if self.request_stamp_ns is not None:
            d["request_stamp_ns"] = int(self.request_stamp_ns)
        if self.t is not None:
            d["t"] = float(self.t)
        if self.t_start is not None:
            d["t_start"] = float(self.t_start)
        return d

    @classmethod
    def from_wire(cls, d: dict, limits: Limits) -> "ReplanReply":
        w = "replan_reply"
        status = ReplanStatus(_as_str(_get(d, "status", w), f"{w}.status", {s.value for s in ReplanStatus}))
        traj = d.get("trajectory")
        traj = None if traj is None else trajectory_from_wire(traj, f"{w}.trajectory", limits)
        seg = d.get("segment")
        if seg is not None:
            if not isinstance(seg, list) or len(seg) != 2:
                raise _err(ErrorCode.WRONG_TYPE, f"{w}.segment", "expected [first_ctrl, last_ctrl]")
            seg = (_as_int(seg[0], f"{w}.segment"), _as_int(seg[1], f"{w}.segment"))
            if seg[1] < seg[0]:
                raise _err(ErrorCode.OUT_OF_RANGE, f"{w}.segment", f"last {seg[1]} before first {seg[0]}")
        costs_raw = _as_map(d.get("costs") or {}, f"{w}.costs")
        costs = {}
        for k, v in costs_raw.items():
            if isinstance(k, str) and len(costs) < 32:
                # An optimizer may report an infinite cost for an infeasible start; keep it readable.
                if isinstance(v, float) and not math.isfinite(v):
                    costs[k] = v
                else:
                    costs[k] = _as_float(v, f"{w}.costs.{k}")
        rs, t, ts = d.get("request_stamp_ns"), d.get("t"), d.get("t_start")
        return cls(seq=_seq(d, w), status=status, trajectory=traj, segment=seg,
                   iterations=_as_int(d.get("iterations", 0), f"{w}.iterations"),
                   evaluations=_as_int(d.get("evaluations", 0), f"{w}.evaluations"),
                   opt_ms=_as_float(d.get("opt_ms", 0.0), f"{w}.opt_ms", lo=0.0), costs=costs,
                   request_stamp_ns=None if rs is None else _as_int(rs, f"{w}.request_stamp_ns"),
                   t=None if t is None else _as_float(t, f"{w}.t", lo=0.0, hi=limits.max_time_s),
                   t_start=None if ts is None else _as_float(ts, f"{w}.t_start", lo=-limits.max_time_s,
                                                             hi=limits.max_time_s),
                   stamp_ns=_stamp(d, w))


class TrajectoryReason(str, Enum):
    """Why the planner published a trajectory (extension field ``reason``)."""

    INITIAL = "initial"      # the reference, published at start
    GUIDANCE = "guidance"    # a replan request (human guidance or non_hg query)
    OBSTACLE = "obstacle"    # the planner's own replan: the trajectory came too close to an obstacle


@dataclass(frozen=True, eq=False)
class TrajectoryMsg(Message):
    """A new whole trajectory for the vehicle (a UniformBSpline).  Extensions: ``reason``,
    ``replan_seq`` (the request it answers, if any), ``trigger_stamp_ns`` (wall clock of what
    triggered the replan: the request's stamp or the tile's), for the replan -> applied latency,
    and ``t_apply`` (sim time, s: the vehicle keeps flying its current trajectory until then and
    switches exactly then -- a replan that kept only position, velocity and acceleration at its
    start changed the curve before it; absent: switch as soon as it arrives)."""

    KEY: ClassVar[str] = "planner/trajectory"
    MAX_BYTES: ClassVar[int] = 4 * 1024 * 1024
    t: float
    seq: int
    trajectory: Any
    reason: TrajectoryReason = TrajectoryReason.GUIDANCE
    replan_seq: int | None = None
    trigger_stamp_ns: int | None = None
    stamp_ns: int = 0
    t_apply: float | None = None

    def to_wire(self) -> dict:
        d = {"t": float(self.t), "stamp_ns": int(self.stamp_ns), "seq": int(self.seq),
             "trajectory": trajectory_to_wire(self.trajectory), "reason": TrajectoryReason(self.reason).value}
        if self.replan_seq is not None:
            d["replan_seq"] = int(self.replan_seq)
        if self.trigger_stamp_ns is not None:
            d["trigger_stamp_ns"] = int(self.trigger_stamp_ns)
        if self.t_apply is not None:
            d["t_apply"] = float(self.t_apply)
        return d

    @classmethod
    def from_wire(cls, d: dict, limits: Limits) -> "TrajectoryMsg":
        w = "trajectory_msg"
        rs, ts = d.get("replan_seq"), d.get("trigger_stamp_ns")
        reason = d.get("reason", "guidance")
        return cls(t=_time(d, w, limits), seq=_seq(d, w),
                   trajectory=trajectory_from_wire(_get(d, "trajectory", w), f"{w}.trajectory", limits),
                   reason=TrajectoryReason(_as_str(reason, f"{w}.reason", {r.value for r in TrajectoryReason})),
                   replan_seq=None if rs is None else _as_int(rs, f"{w}.replan_seq"),
                   trigger_stamp_ns=None if ts is None else _as_int(ts, f"{w}.trigger_stamp_ns"),
                   stamp_ns=_stamp(d, w),
                   t_apply=None if d.get("t_apply") is None else _time(d, w, limits, "t_apply"))


# --------------------------------------------------------------------------------------
# Extension messages (not in the contract table; unknown keys to older tools)
# --------------------------------------------------------------------------------------
def _float_map(obj, where: str, max_items: int = 64) -> dict[str, float]:
    m = _as_map(obj or {}, where)
    if len(m) > max_items:
        raise _err(ErrorCode.OVERSIZE, where, f"{len(m)} entries, at most {max_items}")
    return {_as_str(k, where, max_len=64): _as_float(v, f"{where}.{k}") for k, v in m.items()}


@dataclass(frozen=True, eq=False)
class Metrics(Message):
    """A node's measurements since its previous Metrics message (key ``metrics/<service>``):
    ``latency_ms`` name -> samples (ms, wall clock), ``counters`` name -> totals so far.
    ``htp fly`` gathers these into the flight report."""

    KEY: ClassVar[str] = "metrics"
    MAX_BYTES: ClassVar[int] = 8 * 1024 * 1024
    t: float
    seq: int
    service: str
    latency_ms: dict = field(default_factory=dict)
    counters: dict = field(default_factory=dict)
    applied: tuple = ()          # (trajectory seq, sim time s applied) pairs (the sim)
    stamp_ns: int = 0

    def to_wire(self) -> dict:
        return {"t": float(self.t), "stamp_ns": int(self.stamp_ns), "seq": int(self.seq), "service": self.service,
                "latency_ms": {k: [float(x) for x in v] for k, v in self.latency_ms.items()},
                "counters": {k: int(v) for k, v in self.counters.items()},
                "applied": [[int(a), float(b)] for a, b in self.applied]}

    @classmethod
    def from_wire(cls, d: dict, limits: Limits) -> "Metrics":
        w = "metrics"
        lat = {}
        for k, v in _as_map(d.get("latency_ms") or {}, f"{w}.latency_ms").items():
            name = _as_str(k, f"{w}.latency_ms", max_len=64)
            if not isinstance(v, list) or len(v) > 1_000_000:
                raise _err(ErrorCode.WRONG_TYPE, f"{w}.latency_ms.{name}", "expected a list of numbers")
            lat[name] = [_as_float(x, f"{w}.latency_ms.{name}") for x in v]
        counters = {_as_str(k, f"{w}.counters", max_len=64): _as_int(v, f"{w}.counters.{k}")
                    for k, v in _as_map(d.get("counters") or {}, f"{w}.counters").items()}
        applied_raw = d.get("applied") or []
        if not isinstance(applied_raw, list):
            raise _err(ErrorCode.WRONG_TYPE, f"{w}.applied", "expected a list of [seq, t] pairs")
        applied = []
        for a in applied_raw:
            if not isinstance(a, list) or len(a) != 2:
                raise _err(ErrorCode.WRONG_TYPE, f"{w}.applied", "expected [seq, t] pairs")
            applied.append((_as_int(a[0], f"{w}.applied"), _as_float(a[1], f"{w}.applied", lo=0.0)))
        return cls(t=_time(d, w, limits), seq=_seq(d, w), service=_as_str(_get(d, "service", w), f"{w}.service",
                   max_len=64), latency_ms=lat, counters=counters, applied=tuple(applied), stamp_ns=_stamp(d, w))


MAX_LOG_MESSAGE = 1024   # characters of a PlannerLog's message


@dataclass(frozen=True, eq=False)
class PlannerLog(Message):
    """One replan as the planner ran it (key ``planner/log``), whether or not it produced a
    trajectory: ``reason`` (guidance / obstacle), ``status``, optimizer figures, the request
    it answered (``request_seq``) and the published trajectory's seq (``trajectory_seq``);
    ``message`` (extension): the planner's own account (why infeasible, why no brake)."""

    KEY: ClassVar[str] = "planner/log"
    t: float
    seq: int
    reason: str
    status: str
    request_seq: int | None = None
    trajectory_seq: int | None = None
    opt_ms: float = 0.0
    iterations: int = 0
    evaluations: int = 0
    segment: tuple[int, int] | None = None
    costs: dict = field(default_factory=dict)
    guidance: np.ndarray | None = None
    message: str = ""              # what the planner said of it (why infeasible, why no brake), <= 1024 chars
    stamp_ns: int = 0
    hg_point: np.ndarray | None = None   # (extension) the point L_hg pulled to when it is not ``guidance``
    #                                      (a click on a gate re-cut there: ReplanConfig.on_gate)

    def to_wire(self) -> dict:
        return {"t": float(self.t), "stamp_ns": int(self.stamp_ns), "seq": int(self.seq), "reason": str(self.reason),
                "status": str(getattr(self.status, "value", self.status)),
                "message": str(self.message)[:MAX_LOG_MESSAGE],
                "request_seq": self.request_seq, "trajectory_seq": self.trajectory_seq,
                "opt_ms": float(self.opt_ms), "iterations": int(self.iterations),
                "evaluations": int(self.evaluations),
                "segment": None if self.segment is None else [int(self.segment[0]), int(self.segment[1])],
                "costs": {k: float(v) for k, v in self.costs.items() if math.isfinite(float(v))},
                "guidance": None if self.guidance is None else _vlist(self.guidance),
                "hg_point": None if self.hg_point is None else _vlist(self.hg_point)}

    @classmethod
    def from_wire(cls, d: dict, limits: Limits) -> "PlannerLog":
        w = "planner_log"
        rs, ts, seg, g = d.get("request_seq"), d.get("trajectory_seq"), d.get("segment"), d.get("guidance")
        hg = d.get("hg_point")
        if seg is not None and (not isinstance(seg, list) or len(seg) != 2):
            raise _err(ErrorCode.WRONG_TYPE, f"{w}.segment", "expected [first_ctrl, last_ctrl]")
        return cls(t=_time(d, w, limits), seq=_seq(d, w), reason=_as_str(_get(d, "reason", w), f"{w}.reason", max_len=64),
                   status=_as_str(_get(d, "status", w), f"{w}.status", max_len=64),
                   request_seq=None if rs is None else _as_int(rs, f"{w}.request_seq"),
                   trajectory_seq=None if ts is None else _as_int(ts, f"{w}.trajectory_seq"),
                   opt_ms=_as_float(d.get("opt_ms", 0.0), f"{w}.opt_ms", lo=0.0),
                   iterations=_as_int(d.get("iterations", 0), f"{w}.iterations"),
                   evaluations=_as_int(d.get("evaluations", 0), f"{w}.evaluations"),
                   segment=None if seg is None else (_as_int(seg[0], f"{w}.segment"), _as_int(seg[1], f"{w}.segment")),
                   costs=_float_map(d.get("costs"), f"{w}.costs"),
                   guidance=None if g is None else _vec(g, f"{w}.guidance", 3),
                   message=_as_str(d.get("message") or "", f"{w}.message", max_len=MAX_LOG_MESSAGE),
                   stamp_ns=_stamp(d, w), hg_point=None if hg is None else _vec(hg, f"{w}.hg_point", 3))


class CommandName(str, Enum):
    START = "start"
    PAUSE = "pause"


@dataclass(frozen=True, eq=False)
class Command(Message):
    """A mission command from the operator (key ``operator/command``, additive to the
    contract): ``start`` runs the sim clock, ``pause`` holds it (the vehicle freezes)."""

    KEY: ClassVar[str] = "operator/command"
    t: float
    seq: int
    name: CommandName
    stamp_ns: int = 0

    def to_wire(self) -> dict:
        return {"t": float(self.t), "stamp_ns": int(self.stamp_ns), "seq": int(self.seq),
                "name": CommandName(self.name).value}

    @classmethod
    def from_wire(cls, d: dict, limits: Limits) -> "Command":
        w = "command"
        name = CommandName(_as_str(_get(d, "name", w), f"{w}.name", {c.value for c in CommandName}))
        return cls(t=_time(d, w, limits), seq=_seq(d, w), name=name, stamp_ns=_stamp(d, w))


# Keys under which the operator republishes what it asked and what came back, so that a
# recording of htp/<ns>/** holds the replan requests (for `htp replay --offline`).
OPERATOR_REQUEST_KEY = "operator/request"
OPERATOR_REPLY_KEY = "operator/reply"


# --------------------------------------------------------------------------------------
# Encode / decode
# --------------------------------------------------------------------------------------
M = TypeVar("M", bound=Message)

STREAM_TYPES: tuple[type[Message], ...] = (State, DepthCloud, FpvFrame, Event, EdfTile, Click, Guidance, TrajectoryMsg,
                                           Metrics, PlannerLog, Command)


def encode(msg: Message, stamp_ns: int | None = None) -> bytes:
    """Message -> msgpack bytes.  ``stamp_ns`` overrides the message's stamp; a message whose
    stamp is 0 is stamped with the wall clock now (the contract: "wall clock when sent")."""
    wire = msg.to_wire()
    if stamp_ns is not None:
        wire["stamp_ns"] = int(stamp_ns)
    elif not wire.get("stamp_ns"):
        wire["stamp_ns"] = time.time_ns()
    return msgpack.packb(wire, use_bin_type=True)


def encode_map(obj: dict) -> bytes:
    """Any plain map -> msgpack (for error replies and ad-hoc payloads)."""
    return msgpack.packb(obj, use_bin_type=True)


def unpack(data, max_bytes: int = DEFAULT_LIMITS.max_payload_bytes) -> dict:
    """msgpack bytes -> the top-level map, or DecodeError (malformed / oversize)."""
    if isinstance(data, memoryview):
        data = data.tobytes()
    if not isinstance(data, (bytes, bytearray)):
        raise DecodeError(ErrorCode.WRONG_TYPE, f"payload must be bytes, got {type(data).__name__}")
    if len(data) > max_bytes:
        raise DecodeError(ErrorCode.OVERSIZE, f"payload of {len(data)} bytes, at most {max_bytes}")
    if len(data) == 0:
        raise DecodeError(ErrorCode.MALFORMED, "empty payload")
    try:
        obj = msgpack.unpackb(bytes(data), raw=False, strict_map_key=True, use_list=True)
    except Exception as exc:  # msgpack raises many types (ExtraData, FormatError, ValueError, ...)
        raise DecodeError(ErrorCode.MALFORMED, f"not valid msgpack: {type(exc).__name__}: {exc}") from None
    if not isinstance(obj, dict):
        raise DecodeError(ErrorCode.MALFORMED, f"top level must be a map, got {type(obj).__name__}")
    return obj


def decode(cls: type[M], data, limits: Limits = DEFAULT_LIMITS) -> M:
    """msgpack bytes -> a ``cls`` instance; raises only :class:`DecodeError`."""
    obj = unpack(data, min(cls.MAX_BYTES, limits.max_payload_bytes))
    try:
        return cls.from_wire(obj, limits)
    except DecodeError:
        raise
    except (ValueError, TypeError, KeyError, IndexError, OverflowError) as exc:
        # Any check the readers above did not anticipate still ends as a clear rejection.
        raise DecodeError(ErrorCode.WRONG_TYPE, f"{cls.__name__}: {type(exc).__name__}: {exc}") from None


def type_for_key(key_suffix: str) -> type[Message] | None:
    """The message class for a key suffix after ``htp/<ns>/`` (``map/edf/1/2/0`` -> EdfTile)."""
    if key_suffix == OPERATOR_REQUEST_KEY:
        return ReplanRequest
    if key_suffix == OPERATOR_REPLY_KEY:
        return ReplanReply
    for cls in STREAM_TYPES + (ReplanRequest,):
        if key_suffix == cls.KEY or key_suffix.startswith(cls.KEY + "/"):
            return cls
    return None
