"""The console's WebSocket protocol between the browser and :class:`ConsoleServer`.

Pure functions and dataclasses, no networking, so every rule can be tested directly.

Browser -> server: JSON text messages, at most ``MAX_CLIENT_MESSAGE_BYTES`` bytes each:

- ``{"type": "click", "u": float, "v": float, "frame_seq": int}``: a click on the FPV
  image; ``(u, v)`` in ``[0, 1]^2``, origin top-left, normalized to the image (independent
  of the display size); ``frame_seq`` is the ``seq`` of the frame shown when clicked.
- ``{"type": "command", "name": "start" | "pause"}``: mission start / pause.
- ``{"type": "frame_ack", "seq": int}``: the page has decoded (or dropped) a frame; the
  server keeps at most a small window of unacknowledged frames in flight per browser, so
  a slow browser skips frames instead of queueing them.

Unknown keys are ignored (newer pages may add fields); anything else is rejected with a
:class:`RejectReason`.

Server -> browser:

- binary: one FPV frame, ``uint32 big-endian header length | header JSON (utf-8) | image``
  where the header holds ``seq, t, width, height, format, stamp_ns``;
- text: JSON objects with ``"type"`` in ``status``, ``overlay``, ``map``, ``hello``,
  ``click_ack``, ``error``.
"""
from __future__ import annotations

import json
import math
import struct
import time
from collections.abc import Mapping
from dataclasses import dataclass
from enum import Enum

import numpy as np

__all__ = [
    "MAX_CLIENT_MESSAGE_BYTES",
    "MAX_FRAME_BYTES",
    "ImageFormat",
    "CommandName",
    "RejectReason",
    "Rejected",
    "Click",
    "Command",
    "FrameAck",
    "FrameMeta",
    "parse_client_message",
    "encode_frame",
    "decode_frame",
    "to_json_message",
]

MAX_CLIENT_MESSAGE_BYTES = 4096  # bytes; a click is ~80
MAX_FRAME_BYTES = 8 * 1024 * 1024  # bytes of encoded image; 640x480 JPEG is ~40 kB
MAX_SEQ = 2**63 - 1


class ImageFormat(str, Enum):
    """Encodings a browser decodes natively."""

    JPEG = "jpeg"
    PNG = "png"


class CommandName(str, Enum):
    """Mission commands the page can send."""

    START = "start"
    PAUSE = "pause"


class RejectReason(str, Enum):
    """Why a browser message was rejected; the values are the counters' names."""

    OVERSIZE = "oversize"
    BINARY = "binary"
    MALFORMED_JSON = "malformed_json"
    NOT_AN_OBJECT = "not_an_object"
    UNKNOWN_TYPE = "unknown_type"
    MISSING_FIELD = "missing_field"
    WRONG_TYPE = "wrong_type"
    OUT_OF_RANGE = "out_of_range"
    RATE_LIMITED = "rate_limited"


class Rejected(ValueError):
    """A browser message that breaks the protocol; ``reason`` says which rule."""

    def __init__(self, reason: RejectReason, message: str):
        super().__init__(f"{reason.value}: {message}")
        self.reason = reason
        self.detail = message


@dataclass(frozen=True)
class Click:
    """A click on the FPV image: ``u``, ``v`` in [0, 1] (image width / height fractions,
    origin top-left) made on the frame numbered ``frame_seq``."""

    u: float
    v: float
    frame_seq: int


@dataclass(frozen=True)
class Command:
    """A mission command from the page."""

    name: CommandName


@dataclass(frozen=True)
class FrameAck:
    """The page finished with frame ``seq`` (decoded or dropped)."""

    seq: int


ClientMessage = Click | Command | FrameAck


def _reject_constant(name: str):
    raise Rejected(RejectReason.MALFORMED_JSON, f"{name} is not valid JSON")


def _field(obj: Mapping, key: str, msg_type: str):
    if key not in obj:
        raise Rejected(RejectReason.MISSING_FIELD, f"{msg_type!r} message needs {key!r}")
    return obj[key]


def _number(obj: Mapping, key: str, msg_type: str) -> float:
    value = _field(obj, key, msg_type)
    # bool is an int subclass in Python; true/false are not coordinates.
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise Rejected(RejectReason.WRONG_TYPE, f"{key!r} must be a number, got {type(value).__name__}")
    value = float(value)
    if not math.isfinite(value):
        raise Rejected(RejectReason.OUT_OF_RANGE, f"{key!r} must be finite")
    return value


def _seq(obj: Mapping, key: str, msg_type: str) -> int:
    value = _field(obj, key, msg_type)
    if isinstance(value, bool) or not isinstance(value, int):
        raise Rejected(RejectReason.WRONG_TYPE, f"{key!r} must be an integer, got {type(value).__name__}")
    if not 0 <= value <= MAX_SEQ:
        raise Rejected(RejectReason.OUT_OF_RANGE, f"{key!r} must be in [0, 2^63), got {value}")
    return value


def parse_client_message(data: str | bytes, max_bytes: int = MAX_CLIENT_MESSAGE_BYTES) -> ClientMessage:
    """Validate one browser text message and return it typed.

    Raises :class:`Rejected` (a ``ValueError``) on: more than ``max_bytes`` bytes, invalid
    UTF-8 or JSON (NaN / Infinity included), a non-object, an unknown ``type``, a missing
    field, a wrong field type, ``u`` / ``v`` outside [0, 1], a negative ``seq``.
    """
    size = len(data.encode("utf-8", "surrogatepass") if isinstance(data, str) else data)
    if size > max_bytes:
        raise Rejected(RejectReason.OVERSIZE, f"{size} bytes > limit {max_bytes}")
    try:
        obj = json.loads(data, parse_constant=_reject_constant)
    except Rejected:
        raise
    except (ValueError, RecursionError) as exc:  # JSONDecodeError and UnicodeDecodeError are ValueErrors
        raise Rejected(RejectReason.MALFORMED_JSON, str(exc)[:120]) from None
    if not isinstance(obj, dict):
        raise Rejected(RejectReason.NOT_AN_OBJECT, f"expected a JSON object, got {type(obj).__name__}")
    msg_type = obj.get("type")
    if msg_type == "click":
        u = _number(obj, "u", msg_type)
        v = _number(obj, "v", msg_type)
        if not (0.0 <= u <= 1.0 and 0.0 <= v <= 1.0):
            raise Rejected(RejectReason.OUT_OF_RANGE, f"click (u, v) = ({u:g}, {v:g}) outside [0, 1]^2")
        return Click(u, v, _seq(obj, "frame_seq", msg_type))
    if msg_type == "command":
        name = _field(obj, "name", msg_type)
        if not isinstance(name, str):
            raise Rejected(RejectReason.WRONG_TYPE, f"'name' must be a string, got {type(name).__name__}")
        try:
            return Command(CommandName(name))
        except ValueError:
            allowed = ", ".join(c.value for c in CommandName)
            raise Rejected(RejectReason.OUT_OF_RANGE, f"unknown command {name[:40]!r} (allowed: {allowed})") from None
    if msg_type == "frame_ack":
        return FrameAck(_seq(obj, "seq", msg_type))
    if msg_type is None:
        raise Rejected(RejectReason.MISSING_FIELD, "message needs a 'type'")
    shown = msg_type[:40] if isinstance(msg_type, str) else type(msg_type).__name__
    raise Rejected(RejectReason.UNKNOWN_TYPE, f"unknown message type {shown!r}")


@dataclass(frozen=True)
class FrameMeta:
    """What the page needs to know about one FPV frame: ``seq`` (stream counter), ``t``
    (sim time, s), image ``width`` x ``height`` (pixels), ``format``, ``stamp_ns`` (wall
    clock when published, ns)."""

    seq: int
    t: float
    width: int
    height: int
    format: ImageFormat
    stamp_ns: int

    @classmethod
    def from_mapping(cls, meta: Mapping) -> "FrameMeta":
        """Build from the node's meta dict (``seq, t, width, height, format`` and optional
        ``stamp_ns``, default now); raises ``ValueError`` naming the bad field."""
        if not isinstance(meta, Mapping):
            raise ValueError(f"frame meta must be a mapping, got {type(meta).__name__}")
        missing = [k for k in ("seq", "t", "width", "height", "format") if k not in meta]
        if missing:
            raise ValueError(f"frame meta is missing {missing}")
        seq = meta["seq"]
        if isinstance(seq, bool) or not isinstance(seq, (int, np.integer)) or not 0 <= seq <= MAX_SEQ:
            raise ValueError(f"frame meta 'seq' must be an integer in [0, 2^63), got {seq!r}")
        t = float(meta["t"])
        if not math.isfinite(t):
            raise ValueError(f"frame meta 't' must be finite, got {t!r}")
        size = []
        for key in ("width", "height"):
            value = meta[key]
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not 0 < value <= 16384:
                raise ValueError(f"frame meta {key!r} must be an integer in [1, 16384], got {value!r}")
            size.append(int(value))
        fmt = meta["format"]
        if isinstance(fmt, str) and fmt.lower() == "jpg":
            fmt = "jpeg"
        try:
            fmt = ImageFormat(fmt.lower() if isinstance(fmt, str) else fmt)
        except ValueError:
            raise ValueError(f"frame meta 'format' must be 'jpeg' or 'png', got {fmt!r}") from None
        stamp_ns = int(meta.get("stamp_ns") or time.time_ns())
        return cls(int(seq), t, size[0], size[1], fmt, stamp_ns)

    def to_json(self) -> dict:
        return {"seq": self.seq, "t": self.t, "width": self.width, "height": self.height,
                "format": self.format.value, "stamp_ns": self.stamp_ns}


_HEADER_LEN = struct.Struct(">I")


def encode_frame(image: bytes, meta: FrameMeta) -> bytes:
    """One binary WebSocket message: header length (uint32 BE), header JSON, image bytes."""
    if not isinstance(image, (bytes, bytearray, memoryview)):
        raise ValueError(f"frame image must be encoded bytes (JPEG or PNG), got {type(image).__name__}")
    if not 0 < len(image) <= MAX_FRAME_BYTES:
        raise ValueError(f"frame image must be 1..{MAX_FRAME_BYTES} bytes, got {len(image)}")
    header = json.dumps(meta.to_json(), separators=(",", ":")).encode()
    return _HEADER_LEN.pack(len(header)) + header + bytes(image)


def decode_frame(packet: bytes) -> tuple[dict, bytes]:
    """Inverse of :func:`encode_frame` (the page does this in JavaScript; used by tests)."""
    (n,) = _HEADER_LEN.unpack_from(packet)
    return json.loads(packet[4:4 + n]), packet[4 + n:]


def _jsonable(value, path: str):
    """Plain JSON types from numpy arrays / scalars, tuples and mappings; non-finite
    floats become null (JSON has no NaN) so a missing figure shows as a dash."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        value = float(value)
        return value if math.isfinite(value) else None
    if isinstance(value, Enum):
        return _jsonable(value.value, path)
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist(), path)
    if isinstance(value, Mapping):
        out = {}
        for key, item in value.items():
            if not isinstance(key, str):
                raise ValueError(f"{path}: keys must be strings, got {key!r}")
            out[key] = _jsonable(item, f"{path}.{key}")
        return out
    if isinstance(value, (list, tuple)):
        return [_jsonable(item, f"{path}[{i}]") for i, item in enumerate(value)]
    raise ValueError(f"{path}: cannot send {type(value).__name__} to the browser")


def to_json_message(msg_type: str, payload: Mapping) -> str:
    """A server -> browser text message ``{"type": msg_type, **payload}``; raises
    ``ValueError`` if ``payload`` is not a mapping of JSON-able values (numpy allowed)."""
    if not isinstance(payload, Mapping):
        raise ValueError(f"{msg_type} payload must be a mapping, got {type(payload).__name__}")
    body = _jsonable(payload, msg_type)
    body["type"] = msg_type
    return json.dumps(body, separators=(",", ":"), allow_nan=False)
