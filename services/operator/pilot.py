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
    side: int = 0        # AVOID: -1 left of the obstacle in the image, +1 right of it


@dataclass(frozen=True, eq=False)
class _Blob:
    """One obstacle as seen: its pixels (bool (H, W)) and its apparent thickness (px, the
    diameter of the largest disc inside it: a pole's apparent width, whatever the roll)."""

    mask: np.ndarray
    thickness: float


def _view_width_px(ids: np.ndarray, fx: float | None) -> float:
    """The width (px) a 90 deg view would have at focal length ``fx`` (px; None: the
    frame's own width, i.e. a 90 deg view).  The pilot's sizes given as fractions of the
    image width are fractions of this: a person judges how near a thing is from the angle
    it fills, so a wider camera does not make obstacles look farther (2 fx px = 2 rad
    near the axis; equal to W for the default 90 deg FPV)."""
    return float(np.shape(ids)[1]) if fx is None else 2.0 * float(fx)


def _near_obstacles(ids: np.ndarray, config: PilotConfig, fx: float | None = None) -> list[_Blob]:
    """The obstacles that look near: apparent thickness >= ``near_obstacle_frac`` x the
    width of a 90 deg view (:func:`_view_width_px`)."""
    obstacle = ids >= OBSTACLE_ID_BASE
    if not obstacle.any():
        return []
    labels, _ = ndimage.label(obstacle)
    out = []
    for lab, sl in enumerate(ndimage.find_objects(labels), start=1):
        if sl is None:
            continue
        sub = labels[sl] == lab
        thickness = 2.0 * float(ndimage.distance_transform_edt(np.pad(sub, 1)).max())
        if thickness >= config.near_obstacle_frac * _view_width_px(ids, fx):
            mask = np.zeros(ids.shape, bool)
            mask[sl] = sub
            out.append(_Blob(mask, thickness))
    return out


def _gap(blob: _Blob, config: PilotConfig, min_gap_px: float) -> float:
    """The gap (px) a person keeps from a near obstacle's edge: ``obstacle_gap_widths`` x
    its apparent thickness, and at least ``min_gap_px`` (the angle at which the guidance
    point, cut at its expected depth, clears the obstacle by ``obstacle_clearance_m``) and
    the angle at which the click ray clears it by that much at the obstacle's own distance,
    judged from its apparent thickness and a typical size: ``D = fx w / T`` px, so the gap
    is ``fx c / D = c T / w`` px (c the clearance, w ``typical_obstacle_width_m``)."""
    at_obstacle = config.obstacle_clearance_m * blob.thickness / config.typical_obstacle_width_m
    return max(config.obstacle_gap_widths * blob.thickness, float(min_gap_px), at_obstacle)


def _blocking(blobs: list[_Blob], row: float, col: float, config: PilotConfig,
              min_gap_px: float = 0.0) -> _Blob | None:
    """The near obstacle closest to the aim (row, col) px if it comes within its gap
    (:func:`_gap`) of the aim; None if the way is clear."""
    r, c = int(round(row)), int(round(col))
    best, best_excess = None, 0.0
    for blob in blobs:
        rows, cols = np.nonzero(blob.mask)
        dist = float(np.sqrt(np.min((rows - r) ** 2 + (cols - c) ** 2)))
        excess = _gap(blob, config, min_gap_px) - dist
        if excess > best_excess:
            best, best_excess = blob, excess
    return best


def _beside(blob: _Blob, row: float, col: float, prefer: tuple[float, float] | None,
            config: PilotConfig, side: int | None = None, min_gap_px: float = 0.0,
            allow_clip: bool = True) -> AimPoint | None:
    """A click in free space beside an obstacle: from the point of the obstacle's image
    axis nearest the aim (``row``, ``col`` px), sideways (perpendicular to that axis, so
    horizontally in the world for a pole, whatever the camera's roll) by half its
    thickness plus its gap (:func:`_gap`).  The side of ``prefer`` (x, y px)
    when given, else the side with more room in the image; ``side`` (-1 left, +1 right in
    the image), when given, wins over both: a person who chose a side keeps it.  None if
    both fall outside (``allow_clip``: a point a little outside may be moved into the view)."""
    h, w = blob.mask.shape
    ys, xs = np.nonzero(blob.mask)
    pts = np.stack([xs, ys], axis=1).astype(float)
    mean = pts.mean(axis=0)
    cov = np.cov(pts.T) if len(pts) > 2 else np.eye(2)
    evals, evecs = np.linalg.eigh(cov)
    axis = evecs[:, 1] if evals[1] > 1.5 * evals[0] else np.array([0.0, 1.0])   # blob's long axis
    normal = np.array([-axis[1], axis[0]])
    foot = mean + ((np.array([col, row]) - mean) @ axis) * axis
    gap = _gap(blob, config, min_gap_px)
    reach = 0.5 * blob.thickness + gap
    # the obstacle's extent across its axis at the foot may exceed the thickness (a box seen
    # from its corner): measure it on the pixels near the foot
    near = np.abs((pts - foot) @ axis) <= max(2.0, 0.5 * blob.thickness)
    across = (pts[near] - foot) @ normal if near.any() else np.array([0.0])
    sides = [foot + normal * (across.max() + reach - 0.5 * blob.thickness),
             foot + normal * (across.min() - reach + 0.5 * blob.thickness)]
    if side:
        order = sorted(sides, key=lambda p: -side * (p[0] - foot[0]))
    elif prefer is not None:
        sign = (np.asarray(prefer, dtype=float) - foot) @ normal
        order = sides if sign >= 0 else sides[::-1]
    else:
        def room(p):
            return min(p[0], w - 1 - p[0], p[1], h - 1 - p[1])
        order = sorted(sides, key=room, reverse=True)
    def aim(p):
        return AimPoint(float(p[0]), float(p[1]), ClickIntent.AVOID, 1 if p[0] >= foot[0] else -1)

    def clipped(p):
        """p moved into the image -- if it lies only a little outside (less than half the
        gap) and still clears the obstacle by a quarter thickness; else None (a click in
        a corner of the view, beside an obstacle the drone is flying past, means nothing)."""
        q = np.clip(p, [0.0, 0.0], [w - 1.0, h - 1.0])
        if np.linalg.norm(q - p) > 0.5 * gap:
            return None
        if np.sqrt(np.min((pts[:, 0] - q[0]) ** 2 + (pts[:, 1] - q[1]) ** 2)) >= 0.25 * blob.thickness:
            return q
        return None

    # A kept side is tried as far out as the view allows before the other side; otherwise
    # either full gap first, then as far out as the image allows.
    tries = [order[0], clipped(order[0]), order[1], clipped(order[1])] if side else \
        [order[0], order[1], clipped(order[0]), clipped(order[1])]
    if not allow_clip:
        tries = [order[0], order[1]] if not side else [order[0]]
    for p in tries:
        if p is not None and 0.0 <= p[0] <= w - 1 and 0.0 <= p[1] <= h - 1:
            return aim(p)
    return None


def _cut_gate_centre(r0: int, r1: int, c0: int, c1: int, h: int, w: int) -> tuple[float, float]:
    """Where the centre of a square gate cut by the image border lies (px, maybe outside
    the image): its uncut extent gives its size, the uncut edge its place."""
    side = max(r1 - r0, c1 - c0)
    x, y = 0.5 * (c0 + c1 - 1), 0.5 * (r0 + r1 - 1)
    if c0 == 0 and c1 < w:
        x = c1 - 1 - 0.5 * side
    elif c1 == w and c0 > 0:
        x = c0 + 0.5 * side
    if r0 == 0 and r1 < h:
        y = r1 - 1 - 0.5 * side
    elif r1 == h and r0 > 0:
        y = r0 + 0.5 * side
    return x, y


def gate_aim(ids: np.ndarray, gate: int, config: PilotConfig = PilotConfig(),
             last_gate_x: float | None = None, avoid_side: int | None = None,
             min_gap_px: float = 0.0, max_thickness_px: float = math.inf,
             fx: float | None = None) -> AimPoint | None:
    """Where a person aims for gate ``gate`` on a frame of object ids (H, W) int.

    The opening is the hole inside the bounding box of the gate's pixels: the region the
    frame bars (and any obstacle in front) enclose.  The aim is the visible opening pixel
    nearest the opening's centre that keeps ``clearance_frac`` of the opening's apparent
    size from the bars (else the most open one) and a gap of ``obstacle_gap_widths`` times
    their apparent thickness from near obstacles.  When no such pixel exists but part of
    the opening is seen beside the obstacle, the click goes into that part where it keeps
    the most of both gaps (at least ``beside_gate_gap_frac`` of each); else the near
    obstacle stands in the way: the click goes to free space beside it.  A gate cut by
    the image border is aimed at its estimated centre, clipped to the image.  A gate not
    seen gives a click only when a near obstacle fills the way ahead (beside it, on the
    side the gate was last seen).  ``avoid_side`` (-1 / +1: left / right in the image)
    keeps the side chosen for an earlier avoiding click.  ``min_gap_px``: the least gap
    kept from a near obstacle's edge (see :meth:`SyntheticPilot.min_gap_px`);
    ``max_thickness_px``: obstacles that look thicker are being passed and are ignored
    (see :meth:`SyntheticPilot.passing_thickness_px`); ``fx``: the frame's focal length
    (px; None: a 90 deg view), which scales the sizes given as fractions of the image
    width (:func:`_view_width_px`).  None: nothing worth a click.
    """
    ids = np.asarray(ids)
    if ids.ndim != 2:
        raise ValueError(f"object ids must be (H, W), got shape {ids.shape}")
    h, w = ids.shape
    gate_mask = ids == GATE_ID_BASE + gate
    obstacle = ids >= OBSTACLE_ID_BASE
    view = _view_width_px(ids, fx)
    blobs = [b for b in _near_obstacles(ids, config, fx) if b.thickness <= max_thickness_px]
    if int(gate_mask.sum()) < config.min_gate_pixels:
        # Gate not seen: only an obstacle filling the way ahead is worth a click.
        half = view * config.center_band_frac
        band = slice(max(0, int(0.5 * w - half)), int(0.5 * w + half))
        centre_band = [b for b in blobs
                       if b.mask[:, band].any() and b.thickness >= config.obstacle_in_way_frac * view]
        if not centre_band:
            return None
        blob = max(centre_band, key=lambda b: b.thickness)
        prefer = None if last_gate_x is None else (last_gate_x, 0.5 * (h - 1))
        return _beside(blob, 0.5 * (h - 1), 0.5 * (w - 1), prefer, config, avoid_side, min_gap_px)

    rows, cols = np.nonzero(gate_mask)
    r0, r1, c0, c1 = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
    bbox_centre = (0.5 * (c0 + c1 - 1), 0.5 * (r0 + r1 - 1))
    cut_by_border = r0 == 0 or c0 == 0 or r1 == h or c1 == w
    solid = gate_mask[r0:r1, c0:c1] | obstacle[r0:r1, c0:c1]
    enclosed = ndimage.binary_fill_holes(solid)
    opening = enclosed & ~gate_mask[r0:r1, c0:c1]          # the hole, occluded parts included
    visible = enclosed & ~solid                             # the part of it one sees through
    if int(visible.sum()) < config.min_opening_pixels:
        if cut_by_border:
            # At the image's edge (the drone still turns towards it): aim where its centre is.
            x, y = _cut_gate_centre(r0, r1, c0, c1, h, w)
            x, y = float(np.clip(x, 0, w - 1)), float(np.clip(y, 0, h - 1))
        elif opening.any():
            return None            # the opening is hidden behind the bars (seen edge-on): wait
        else:
            x, y = bbox_centre
        blob = _blocking(blobs, y, x, config, min_gap_px)
        if blob is not None:
            return _beside(blob, y, x, (x, y), config, avoid_side, min_gap_px)
        return AimPoint(x, y, ClickIntent.GATE)

    orow, ocol = np.nonzero(opening)
    centre = np.array([ocol.mean(), orow.mean()])
    vrow, vcol = np.nonzero(visible)
    # Distance of each visible pixel to the nearest bar or obstacle pixel (or bbox edge).
    room = ndimage.distance_transform_edt(np.pad(visible, 1))[1:-1, 1:-1][vrow, vcol]
    want = config.clearance_frac * math.sqrt(opening.sum())
    ok = room >= min(want, room.max())
    gap_ratio = np.full(vrow.shape, np.inf)    # min over near obstacles of distance / wanted gap
    base_ratio = np.full(vrow.shape, np.inf)   # the same for the gap of obstacle_gap_widths thicknesses
    for blob in blobs:
        d = ndimage.distance_transform_edt(~blob.mask)[vrow + r0, vcol + c0]
        gap_ratio = np.minimum(gap_ratio, d / max(_gap(blob, config, min_gap_px), 1e-9))
        base_ratio = np.minimum(base_ratio, d / max(config.obstacle_gap_widths * blob.thickness, 1e-9))
    clear = ok & (gap_ratio >= 1.0)
    if not clear.any() and (ok & (base_ratio >= 1.0)).any():
        # No part of the opening keeps the full gap, but some keeps the basic one: a person
        # aims at the part of the opening farthest from the obstacle, not beside it (which
        # would lead the drone away from the gate).
        k = int(np.argmax(np.where(ok & (base_ratio >= 1.0), gap_ratio, -np.inf)))
        return AimPoint(float(vcol[k] + c0), float(vrow[k] + r0), ClickIntent.AVOID)
    if not clear.any() and config.beside_gate_gap_frac > 0 and blobs:
        # The gate is seen beside the obstacle in front of it (a strip of the opening between
        # the obstacle and a bar): a person clicks into that strip, where it keeps the most of
        # both gaps -- not far out beside the obstacle, which leads the drone past the gate
        # (gate 3 of soccer_field_changed: a pole 2.4 m in front, crossed 1.1-1.9 m off).
        score = np.minimum(room / max(want, 1e-9), base_ratio)
        k = int(np.argmax(score))
        if score[k] >= config.beside_gate_gap_frac:
            return AimPoint(float(vcol[k] + c0), float(vrow[k] + r0), ClickIntent.AVOID)
    if not clear.any():
        # A near obstacle stands in the way of every open part of the gate: go beside it.
        cy, cx = centre[1] + r0, centre[0] + c0
        blob = _blocking(blobs, cy, cx, config, min_gap_px)
        beside = None if blob is None else _beside(blob, cy, cx, (cx, cy), config, avoid_side, min_gap_px)
        if beside is not None:
            return beside
        k = int(np.argmax(np.where(ok, gap_ratio, -np.inf)))          # the least bad open pixel
        return AimPoint(float(vcol[k] + c0), float(vrow[k] + r0), ClickIntent.AVOID)
    d2 = np.where(clear, (vcol - centre[0]) ** 2 + (vrow - centre[1]) ** 2, np.inf)
    k = int(np.argmin(d2))
    # AVOID when an obstacle pushed the aim off the opening's centre (one merely seen far
    # behind, through the opening, does not).
    moved = math.sqrt(float(d2[k])) > 0.1 * math.sqrt(opening.sum())
    intent = ClickIntent.AVOID if moved and (blobs or (obstacle[r0:r1, c0:c1] & opening).any()) else ClickIntent.GATE
    return AimPoint(float(vcol[k] + c0), float(vrow[k] + r0), intent)


def _intrinsics(frame) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) px of a frame: its ``camera.K`` or ``K``, else a 90 deg horizontal
    field of view centred on the image (square pixels)."""
    for source in (getattr(frame, "camera", None), frame):
        try:
            fx, fy, cx, cy = (float(k) for k in source.K)
            if fx > 0 and fy > 0:
                return fx, fy, cx, cy
        except (AttributeError, TypeError, ValueError):
            continue
    h, w = np.shape(frame.object_ids)
    return 0.5 * w, 0.5 * w, 0.5 * w, 0.5 * h


def _ray_angles(a: np.ndarray, b: np.ndarray, intrinsics: tuple[float, float, float, float]) -> np.ndarray:
    """Angles (rad) between the camera rays through pixel points ``a`` and ``b`` (N, 2) (x, y px)."""
    fx, fy, cx, cy = intrinsics

    def rays(p):
        r = np.column_stack([(p[:, 0] - cx) / fx, (p[:, 1] - cy) / fy, np.ones(len(p))])
        return r / np.linalg.norm(r, axis=1, keepdims=True)

    return np.arccos(np.clip(np.sum(rays(a) * rays(b), axis=1), -1.0, 1.0))


def angular_extent(mask: np.ndarray, intrinsics: tuple[float, float, float, float]) -> float:
    """The largest angular extent (rad) of the pixels ``mask`` (H, W) bool along a pixel
    column or row: for every column the angle between the camera rays through the top
    edge of its topmost and the bottom edge of its bottommost pixel, likewise for every
    row from left to right, the largest of them.  Rays, not pixel counts: the same object
    spans more pixels off the optical axis (a pinhole view stretches it by up to
    1/cos^2 of the angle); per column and row, not over the bounding box, whose corners a
    gate seen off-axis (a trapezoid) does not fill."""
    cols = np.flatnonzero(mask.any(axis=0))
    rows = np.flatnonzero(mask.any(axis=1))
    if not cols.size:
        return 0.0
    m = mask[:, cols]
    top = np.argmax(m, axis=0).astype(float)
    bottom = (mask.shape[0] - np.argmax(m[::-1], axis=0)).astype(float)
    x = cols + 0.5
    vertical = _ray_angles(np.column_stack([x, top]), np.column_stack([x, bottom]), intrinsics)
    m = mask[rows]
    left = np.argmax(m, axis=1).astype(float)
    right = (mask.shape[1] - np.argmax(m[:, ::-1], axis=1)).astype(float)
    y = rows + 0.5
    horizontal = _ray_angles(np.column_stack([left, y]), np.column_stack([right, y]), intrinsics)
    return float(max(vertical.max(), horizontal.max()))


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
        self._avoid_side: int | None = None      # the side chosen around an obstacle for this gate
        self._last_view: tuple[float, np.ndarray] | None = None   # (t s, camera position m) of the last frame
        self.speed: float | None = None          # m/s, the speed the person perceives (from the frames)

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
            self._avoid_side = None
            # the person looks for the new next gate at once (a decision for it is due now)
            self._next_decision = -math.inf
            if self.config.drop_stale_clicks:
                self._pending = [c for c in self._pending if c.gate is None or c.gate >= gate]
        if self.n_gates is not None and self.next_gate >= self.n_gates:
            self.finished = True

    # -- what the pilot does -----------------------------------------------------------
    def observe(self, frame, t: float | None = None) -> list[Click]:
        """Look at an FPV frame (``t``, ``seq``, ``object_ids`` (H, W)) at sim time ``t``
        (default: the frame's time); maybe decide a click; return the clicks due by ``t``."""
        t = float(frame.t if t is None else t)
        self._perceive_motion(frame)
        if not self.finished and (self._being_passed(frame) or self._gate_near(frame)):
            self.set_next_gate(self.next_gate + 1)
        if not self.finished and t >= self._next_decision:
            aim = gate_aim(frame.object_ids, self.next_gate, self.config, self._last_gate_x, self._avoid_side,
                           self.min_gap_px(frame), self.passing_thickness_px(frame), self._fx(frame))
            if aim is not None:
                self._decide(frame, aim)
                self._next_decision = t + 1.0 / self._rng.uniform(*self.config.click_rate_hz)
        return self.poll(t)

    def _being_passed(self, frame) -> bool:
        """Whether the next gate is about to be passed: its frame spans at least
        ``look_ahead_gate_frac`` of the width of a 90 deg view (:func:`_view_width_px`).  A
        person then already looks past it for the following gate (and what stands in the way
        there); the last gate is kept."""
        frac = self.config.look_ahead_gate_frac
        if frac <= 0 or (self.n_gates is not None and self.next_gate >= self.n_gates - 1):
            return False
        ids = np.asarray(frame.object_ids)
        cols = np.flatnonzero((ids == GATE_ID_BASE + self.next_gate).any(axis=0))
        return cols.size > 0 and (cols[-1] - cols[0] + 1) >= frac * _view_width_px(ids, self._fx(frame))

    def _gate_near(self, frame) -> bool:
        """Whether the next gate looks nearer than speed x ``gate_passing_s``: its distance
        judged from its larger angular extent (:func:`angular_extent`, rad) as
        ``typical_gate_size_m / (2 tan(extent / 2))``.  Angles, not pixels: a pinhole view
        stretches what lies off its axis (a gate at the edge of a 90 deg view spans up to
        twice the pixels it would in the middle), and a person judges distance from how big
        a thing looks, not from where it sits in the frame -- by pixels, a gate seen at the
        edge while the drone turns towards it was judged 2.5 m away at 4.6 m and dropped
        1 s early.  A gate seen obliquely or cut by the image edge looks smaller, hence
        farther, so the judgement errs towards still aiming at it.  A click aimed at so
        near a gate lands as guidance after the reaction delay, when the drone is at the
        gate, and pulls it sideways towards the frame; a person by then looks on to the next
        gate.  The last gate is kept (nothing to look on to)."""
        c = self.config
        if c.gate_passing_s <= 0 or not self.speed or (self.n_gates is not None
                                                         and self.next_gate >= self.n_gates - 1):
            return False
        mask = np.asarray(frame.object_ids) == GATE_ID_BASE + self.next_gate
        if mask.sum() < c.min_gate_pixels:
            return False
        extent = angular_extent(mask, _intrinsics(frame))
        distance = c.typical_gate_size_m / (2.0 * math.tan(0.5 * min(extent, 3.0)))
        return distance < self.speed * c.gate_passing_s

    def _perceive_motion(self, frame) -> None:
        """The speed a person watching the frames perceives: camera travel between the last
        two frames (smoothed).  Frames without a pose or time leave it unchanged."""
        try:
            from services.operator.guidance import pose_arrays

            p, _ = pose_arrays(frame.pose)
            t = float(frame.t)
        except (AttributeError, TypeError, ValueError):
            return
        if self._last_view is not None and t > self._last_view[0]:
            v = float(np.linalg.norm(p - self._last_view[1]) / (t - self._last_view[0]))
            self.speed = v if self.speed is None else 0.5 * (self.speed + v)
        self._last_view = (t, p)

    @staticmethod
    def _fx(frame) -> float:
        """Focal length (px) of a frame: its ``camera.K`` or ``K`` (the process
        deployment's frames carry ``K``), else a 90 deg field of view."""
        return _intrinsics(frame)[0]

    def passing_thickness_px(self, frame) -> float:
        """Apparent thickness (px) above which an obstacle is judged nearer than speed x
        ``obstacle_passing_s`` (distance from a typical width: fx w / T): it is being passed
        and a click beside it would land too late.  inf while the speed is unknown."""
        c = self.config
        if not self.speed or c.obstacle_passing_s <= 0:
            return math.inf
        return self._fx(frame) * c.typical_obstacle_width_m / (self.speed * c.obstacle_passing_s)

    def min_gap_px(self, frame) -> float:
        """Least gap (px) from a near obstacle's edge to a click beside it: the angle at which
        a point at the expected guidance depth ``R = max(speed x t_pred, min_depth)`` lies
        ``obstacle_clearance_m`` beside the obstacle's edge, ``fx * clearance / R`` (fx from
        the frame's camera, else a 90 deg field of view).  A person aims further out the
        nearer the guidance point will land, i.e. the slower the drone."""
        c = self.config
        if c.obstacle_clearance_m <= 0:
            return 0.0
        fx = self._fx(frame)
        depth = max((self.speed or 0.0) * c.expected_t_pred_s, c.expected_min_depth_m, 1e-3)
        return fx * c.obstacle_clearance_m / depth

    def _decide(self, frame, aim: AimPoint) -> None:
        h, w = np.shape(frame.object_ids)
        if aim.intent is ClickIntent.GATE:
            self._last_gate_x = aim.x
        elif aim.side:
            self._avoid_side = aim.side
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
    frame_seq = record.get("frame_seq")
    if frame_seq is not None and (isinstance(frame_seq, bool) or not isinstance(frame_seq, int) or frame_seq < 0):
        raise ValueError(f"recorded click {i}: frame_seq must be a non-negative integer or absent, got {record!r}")
    return Click(t=t, u=u, v=v, frame_seq=frame_seq, seq=int(record.get("seq", i)), source="replay",
                 intent=ClickIntent.REPLAY, gate=record.get("gate"))


def load_clicks(path: str | Path) -> list[dict]:
    """Recorded clicks from a file: an MCAP session (messages on ``.../operator/click``,
    msgpack), a flight report (its ``click_log``), any JSON with a ``clicks`` list, a JSON list,
    or JSON lines.  Raises ValueError for a JSON map that holds no list of clicks."""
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
    if not isinstance(data, dict):
        return data
    for key in ("click_log", "clicks"):       # a flight report counts its clicks in "clicks"
        if isinstance(data.get(key), list):
            return data[key]
    raise ValueError(f"{path}: no list of clicks in it (a flight report's click_log, or a clicks list)")


class ReplayPilot:
    """Re-issues recorded clicks at their sim times against the live system (closed loop).

    Each click is cast from the live frame with the recorded click's ``frame_seq``: the
    frame the person decided on, a reaction delay (0.3-0.6 s) before the click.  Frames
    come at a fixed rate from t = 0, so that seq is the same sim time in the live flight;
    its camera pose is where the live drone was then.  Casting from the frame current at
    the click instead turned every ray by what the drone turned in the reaction delay
    (short_course_changed seed 5: gate 3 missed by 2.6-3.3 m).  A click recorded without a
    frame_seq, or on a frame the live run has not shown yet, is cast from the current frame."""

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
        return [Click(t=c.t, u=c.u, v=c.v, frame_seq=self._cast_from(c.frame_seq), seq=c.seq,
                      source=self.source, intent=ClickIntent.REPLAY, gate=c.gate) for c in due]

    def _cast_from(self, recorded: int | None) -> int | None:
        """The live frame a replayed click is cast from (see the class docstring)."""
        if recorded is None or self._frame_seq is None or recorded > self._frame_seq:
            return self._frame_seq
        return recorded

    def next_due(self) -> float | None:
        return self._pending[0].t if self._pending else None

    def __len__(self) -> int:
        return len(self._pending)
