"""Pilots: who clicks.  A synthetic model of a fresh user, and a replay of recorded clicks.

Both pilots speak the same small interface, so the operator node and the lockstep runner
drive them alike:

- ``observe(frame, t) -> list[Click]``: the pilot sees an FPV frame at sim time ``t``
  (s); returns the clicks that are due by ``t``;
- ``poll(t) -> list[Click]``: the clicks due by ``t`` without a new frame (call it every
  sim step for exact due times);
- ``on_event(event)``: referee events (gate passed / missed, finished) tell the pilot
  which gate is next.

A ``Click`` carries the seq of the frame it was made on and its due sim time: the person
looks at frame ``frame_seq`` and the click lands ``reaction delay`` later, so the operator
must cast its ray from that frame's camera pose (see ``guidance.click_to_guidance``).
"""
from __future__ import annotations

import enum
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage

from services.operator.config import PilotConfig

GATE_ID_BASE = 100       # object id of gate i in FPV frames: 100 + i
OBSTACLE_ID_BASE = 200   # object id of obstacle j: 200 + j


class ClickIntent(enum.Enum):
    """Why the synthetic pilot clicked where it did."""

    GATE = "through the next gate's opening"
    AVOID = "free space beside an obstacle in the way"
    REPLAY = "a recorded click"


@dataclass(frozen=True)
class Click:
    """One click.  ``t``: sim time (s) at which it is issued; ``u, v`` in [0, 1] (origin
    top-left); ``frame_seq``: the FPV frame it was made on (None: the latest one);
    ``seq``: the pilot's own click counter; ``source``: "synthetic", "replay" or "console"."""

    t: float
    u: float
    v: float
    frame_seq: int | None
    seq: int
    source: str = "synthetic"
    intent: ClickIntent = ClickIntent.GATE
    gate: int | None = None

    def to_dict(self) -> dict:
        return {"t": self.t, "u": self.u, "v": self.v, "frame_seq": self.frame_seq, "seq": self.seq,
                "source": self.source, "intent": self.intent.name.lower(), "gate": self.gate}


def _event_kind(event) -> str:
    kind = getattr(event, "kind", None)
    if kind is None and isinstance(event, dict):
        kind = event.get("kind")
    return str(getattr(kind, "value", kind))


def _event_gate(event):
    return event.get("gate") if isinstance(event, dict) else getattr(event, "gate", None)


@dataclass(frozen=True)
class AimPoint:
    """Where the pilot wants to click, in pixels (x right, y down) of an (H, W) frame."""

    x: float
    y: float
    intent: ClickIntent


def _blocking_obstacle(ids: np.ndarray, row: float, col: float, config: PilotConfig):
    """The obstacle blob (bool mask (H, W)) in the way of an aim at pixel (row, col): an
    obstacle component that covers the aim's neighbourhood in the image and looks big
    (apparent width >= obstacle_in_way_frac * W, i.e. it is near).  None if the way is clear."""
    h, w = ids.shape
    obstacle = ids >= OBSTACLE_ID_BASE
    if not obstacle.any():
        return None
    band = max(1, int(round(config.center_band_frac * w * 0.5)))
    r = int(np.clip(round(row), 0, h - 1))
    c0, c1 = max(0, int(col) - band), min(w, int(col) + band + 1)
    r0, r1 = max(0, r - band), min(h, r + band + 1)
    if not obstacle[r0:r1, c0:c1].any():
        return None
    labels, _ = ndimage.label(obstacle)
    candidates = np.unique(labels[r0:r1, c0:c1])
    best, best_width = None, 0
    for lab in candidates[candidates > 0]:
        cols = np.nonzero((labels == lab).any(axis=0))[0]
        width = cols[-1] - cols[0] + 1
        if width > best_width:
            best, best_width = lab, width
    if best is None or best_width < config.obstacle_in_way_frac * w:
        return None
    return labels == best


def _beside(blob: np.ndarray, row: float, prefer_x: float | None, config: PilotConfig) -> AimPoint | None:
    """A click in free space beside an obstacle blob (bool (H, W)), at image row ``row``:
    just past its left or right edge by ``side_margin_frac`` of its apparent width, on the
    side of ``prefer_x`` (px) when given, else on the side with more room in the image."""
    h, w = blob.shape
    r = int(np.clip(round(row), 0, h - 1))
    cols = np.nonzero(blob[r])[0]
    if cols.size == 0:
        cols = np.nonzero(blob.any(axis=0))[0]
    left, right = float(cols[0]), float(cols[-1])
    margin = config.side_margin_frac * (right - left + 1)
    x_left, x_right = left - margin, right + margin
    if prefer_x is not None:
        order = [x_left, x_right] if prefer_x < 0.5 * (left + right) else [x_right, x_left]
    else:
        order = [x_left, x_right] if left > (w - 1 - right) else [x_right, x_left]
    for x in order:
        if 0.0 <= x <= w - 1:
            return AimPoint(x, float(r), ClickIntent.AVOID)
    return None


def gate_aim(ids: np.ndarray, gate: int, config: PilotConfig = PilotConfig(),
             last_gate_x: float | None = None) -> AimPoint | None:
    """Where a person aims for gate ``gate`` on a frame of object ids (H, W) int.

    The opening is the hole inside the bounding box of the gate's pixels: the region the
    frame bars (and any obstacle in front) enclose.  The aim is the visible opening pixel
    nearest the opening's centre that keeps ``clearance_frac`` of the opening's apparent
    size from bars and obstacles (else the most open visible pixel).  A gate cut by the
    image border is aimed at its pixels' bbox centre.  A gate hidden behind a near
    obstacle (or not seen at all while an obstacle blocks the way ahead) gives a click in
    free space beside that obstacle.  None: nothing worth a click.
    """
    ids = np.asarray(ids)
    if ids.ndim != 2:
        raise ValueError(f"object ids must be (H, W), got shape {ids.shape}")
    h, w = ids.shape
    gate_mask = ids == GATE_ID_BASE + gate
    obstacle = ids >= OBSTACLE_ID_BASE
    if int(gate_mask.sum()) < config.min_gate_pixels:
        # Gate not seen: only an obstacle filling the way ahead is worth a click.
        blob = _blocking_obstacle(ids, 0.5 * (h - 1), 0.5 * (w - 1), config)
        return None if blob is None else _beside(blob, 0.5 * (h - 1), last_gate_x, config)

    rows, cols = np.nonzero(gate_mask)
    r0, r1, c0, c1 = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
    bbox_centre = (0.5 * (c0 + c1 - 1), 0.5 * (r0 + r1 - 1))
    cut_by_border = r0 == 0 or c0 == 0 or r1 == h or c1 == w
    solid = gate_mask[r0:r1, c0:c1] | obstacle[r0:r1, c0:c1]
    enclosed = ndimage.binary_fill_holes(solid)
    opening = enclosed & ~gate_mask[r0:r1, c0:c1]          # the hole, occluded parts included
    visible = enclosed & ~solid                             # the part of it one sees through
    if int(visible.sum()) < config.min_opening_pixels:
        blob = _blocking_obstacle(ids, bbox_centre[1], bbox_centre[0], config)
        if blob is not None:
            return _beside(blob, bbox_centre[1], bbox_centre[0], config)
        if cut_by_border or not opening.any():
            # The gate is at the image's edge (the drone still turns towards it) or seen
            # edge-on: aim at where its frame is.
            return AimPoint(bbox_centre[0], bbox_centre[1], ClickIntent.GATE)
        return None
    orow, ocol = np.nonzero(opening)
    centre = np.array([ocol.mean(), orow.mean()])
    vrow, vcol = np.nonzero(visible)
    # Distance of each visible pixel to the nearest bar or obstacle pixel (or bbox edge).
    room = ndimage.distance_transform_edt(np.pad(visible, 1))[1:-1, 1:-1][vrow, vcol]
    want = config.clearance_frac * math.sqrt(opening.sum())
    ok = room >= min(want, room.max())
    d2 = (vcol[ok] - centre[0]) ** 2 + (vrow[ok] - centre[1]) ** 2
    k = int(np.argmin(d2))
    intent = ClickIntent.AVOID if (obstacle[r0:r1, c0:c1] & opening).any() else ClickIntent.GATE
    return AimPoint(float(vcol[ok][k] + c0), float(vrow[ok][k] + r0), intent)


class SyntheticPilot:
    """A fresh user in the loop: sees only FPV frames (and their object ids), clicks the
    visible centre of the next gate's opening, or free space beside an obstacle that hides
    it or stands in the way.

    Every click is decided on one frame and issued a reaction delay later (uniform in
    ``reaction_delay_s``); the aim has Gaussian pixel noise; after a click the next one is
    decided no sooner than 1/rate later, the rate drawn uniformly from ``click_rate_hz``.
    Everything random comes from ``seed``, so a run is reproducible.  The next gate is the
    first one not yet passed (or missed), learnt from referee events (``on_event``) or set
    from state (``set_next_gate``).
    """

    source = "synthetic"

    def __init__(self, seed: int, config: PilotConfig = PilotConfig(), n_gates: int | None = None):
        self.config = config
        self.n_gates = n_gates
        self._rng = np.random.default_rng(seed)
        self.next_gate = 0
        self.finished = False
        self._next_decision = -math.inf
        self._pending: list[Click] = []
        self._seq = 0
        self._last_gate_x: float | None = None   # px, where the next gate was last seen

    # -- what the pilot learns ---------------------------------------------------------
    def on_event(self, event) -> None:
        """A referee event (object with ``kind``/``gate`` or a dict): a passed or missed
        gate makes the following one the next; ``finished`` stops the clicking."""
        kind = _event_kind(event)
        gate = _event_gate(event)
        if kind in ("gate_passed", "gate_missed") and gate is not None:
            self.set_next_gate(int(gate) + 1)
        elif kind in ("finished", "timeout"):
            self.finished = True

    def set_next_gate(self, gate: int) -> None:
        """The first gate not yet passed (from state); never moves backwards."""
        if gate > self.next_gate:
            self.next_gate = gate
            self._last_gate_x = None
        if self.n_gates is not None and self.next_gate >= self.n_gates:
            self.finished = True

    # -- what the pilot does -----------------------------------------------------------
    def observe(self, frame, t: float | None = None) -> list[Click]:
        """Look at an FPV frame (``t``, ``seq``, ``object_ids`` (H, W)) at sim time ``t``
        (default: the frame's time); maybe decide a click; return the clicks due by ``t``."""
        t = float(frame.t if t is None else t)
        if not self.finished and t >= self._next_decision:
            aim = gate_aim(frame.object_ids, self.next_gate, self.config, self._last_gate_x)
            if aim is not None:
                self._decide(frame, aim)
                self._next_decision = t + 1.0 / self._rng.uniform(*self.config.click_rate_hz)
        return self.poll(t)

    def _decide(self, frame, aim: AimPoint) -> None:
        h, w = np.shape(frame.object_ids)
        if aim.intent is ClickIntent.GATE:
            self._last_gate_x = aim.x
        delay = self._rng.uniform(*self.config.reaction_delay_s)
        noise = self._rng.normal(0.0, self.config.pixel_noise_px, size=2)
        # Pixel centres: pixel x = u * W, so pixel column c has its centre at u = (c + 0.5) / W.
        u = float(np.clip((aim.x + 0.5 + noise[0]) / w, 0.0, 1.0))
        v = float(np.clip((aim.y + 0.5 + noise[1]) / h, 0.0, 1.0))
        self._pending.append(Click(t=float(frame.t) + delay, u=u, v=v, frame_seq=int(frame.seq),
                                   seq=self._seq, source=self.source, intent=aim.intent,
                                   gate=self.next_gate))
        self._seq += 1
        self._pending.sort(key=lambda c: c.t)

    def poll(self, t: float) -> list[Click]:
        """The clicks due by sim time ``t`` (s), oldest first; they leave the queue."""
        due = [c for c in self._pending if c.t <= t]
        self._pending = [c for c in self._pending if c.t > t]
        return due

    def next_due(self) -> float | None:
        """Sim time of the next pending click, or None."""
        return self._pending[0].t if self._pending else None


def _click_from_record(record, i: int) -> Click:
    if isinstance(record, Click):
        return record
    if not isinstance(record, dict):
        raise ValueError(f"recorded click {i}: must be a map with t, u, v, got {record!r}")
    try:
        t, u, v = float(record["t"]), float(record["u"]), float(record["v"])
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"recorded click {i}: needs numbers t, u, v, got {record!r}") from None
    if not (math.isfinite(t) and 0.0 <= u <= 1.0 and 0.0 <= v <= 1.0):
        raise ValueError(f"recorded click {i}: t must be finite and u, v in [0, 1], got {record!r}")
    return Click(t=t, u=u, v=v, frame_seq=None, seq=int(record.get("seq", i)), source="replay",
                 intent=ClickIntent.REPLAY, gate=record.get("gate"))


def load_clicks(path: str | Path) -> list[dict]:
    """Recorded clicks from a file: an MCAP session (messages on ``.../operator/click``,
    msgpack), a flight report or any JSON with a ``clicks`` list, a JSON list, or JSON lines."""
    path = Path(path)
    if path.suffix == ".mcap":
        import msgpack
        from mcap.reader import make_reader

        clicks = []
        with path.open("rb") as f:
            for _schema, channel, message in make_reader(f).iter_messages():
                if channel.topic.endswith("/operator/click"):
                    clicks.append(msgpack.unpackb(message.data, raw=False))
        return clicks
    text = path.read_text(encoding="utf-8")
    if path.suffix == ".jsonl":
        return [json.loads(line) for line in text.splitlines() if line.strip()]
    data = json.loads(text)
    return data["clicks"] if isinstance(data, dict) else data


class ReplayPilot:
    """Re-issues recorded clicks at their sim times against the live system (closed loop):
    each click is cast from the frame current when it is issued (the live camera pose),
    since the recorded frames belong to another flight."""

    source = "replay"

    def __init__(self, clicks):
        records = load_clicks(clicks) if isinstance(clicks, (str, Path)) else list(clicks)
        self._pending = sorted((_click_from_record(r, i) for i, r in enumerate(records)), key=lambda c: c.t)
        self._frame_seq: int | None = None
        self.finished = False

    def on_event(self, event) -> None:
        if _event_kind(event) in ("finished", "timeout"):
            self.finished = True

    def set_next_gate(self, gate: int) -> None:  # the recording already knows where it went
        pass

    def observe(self, frame, t: float | None = None) -> list[Click]:
        self._frame_seq = int(frame.seq)
        return self.poll(float(frame.t if t is None else t))

    def poll(self, t: float) -> list[Click]:
        due = [c for c in self._pending if c.t <= t]
        self._pending = [c for c in self._pending if c.t > t]
        return [Click(t=c.t, u=c.u, v=c.v, frame_seq=self._frame_seq, seq=c.seq, source=self.source,
                      intent=ClickIntent.REPLAY, gate=c.gate) for c in due]

    def next_due(self) -> float | None:
        return self._pending[0].t if self._pending else None

    def __len__(self) -> int:
        return len(self._pending)
