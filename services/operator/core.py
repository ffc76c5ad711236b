"""The operator's pure core: clicks -> guidance points -> replan requests, and a session log.

No transport here.  The node (or the lockstep runner) feeds it FPV frames, vehicle states,
clicks and replan replies; it answers with typed messages (``common.messages``) to send.

A click refers to the frame it was made on (``frame_seq``): the core keeps the camera
and pose of the last ``frame_ring`` frames, so a click that arrives a reaction delay
late is still cast from the pose the person saw.  The guidance depth uses the latest
known speed (paper, section V-B: depth = speed x t_pred), measured from where the drone
is when the click lands, so the point is t_pred ahead of the drone, not of the pose the
person saw.
"""
from __future__ import annotations

import enum
import math
import time
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from common.camera import PinholeCamera
from common.messages import Click as ClickMsg
from common.messages import ClickSource, Guidance, ReplanMode, ReplanReply, ReplanRequest
from services.operator.config import OperatorConfig
from services.operator.guidance import click_to_guidance, pose_arrays


class ClickStatus(enum.Enum):
    """What became of a click."""

    OK = "guidance made and a replan requested"
    NO_FRAME = "no FPV frame seen yet"
    UNKNOWN_FRAME = "the frame the click was made on is no longer (or never was) known"
    INVALID = "the click or its frame is not usable"


@dataclass(frozen=True)
class FrameMeta:
    """What the core remembers of one FPV frame: its seq, sim time (s), camera and the
    camera pose (p (3,) m, q (4,) (w, x, y, z), camera frame -> world)."""

    seq: int
    t: float
    camera: PinholeCamera
    p: np.ndarray
    q: np.ndarray


@dataclass(frozen=True)
class ClickOutcome:
    """The messages one click produced: the click as published, and on success the
    guidance point and the replan request to send."""

    status: ClickStatus
    click: ClickMsg | None
    guidance: Guidance | None = None
    request: ReplanRequest | None = None
    message: str = ""


@dataclass(frozen=True)
class ReplyRecord:
    """One replan reply as logged: request seq, status, optimizer figures and the
    click -> reply latency (ms, wall clock; None when the request had no click)."""

    seq: int
    t: float | None
    status: str
    opt_ms: float
    iterations: int
    evaluations: int
    click_seq: int | None
    latency_ms: float | None
    segment: tuple[int, int] | None = None
    costs: dict = field(default_factory=dict)


def frame_meta(frame) -> FrameMeta:
    """A sim ``FpvFrame`` (with ``.camera``) or a wire ``FpvFrame`` (``width``, ``height``,
    ``K``) -> FrameMeta.  Raises ValueError when the pose or intrinsics are unusable."""
    camera = getattr(frame, "camera", None)
    if camera is None:
        fx, fy, cx, cy = frame.K
        camera = PinholeCamera(frame.width, frame.height, fx, fy, cx, cy)
    p, q = pose_arrays(frame.pose)
    t = float(frame.t)
    if not math.isfinite(t):
        raise ValueError(f"frame time must be finite, got {t!r}")
    return FrameMeta(seq=int(frame.seq), t=t, camera=camera, p=p, q=q)


class OperatorCore:
    """Clicks in, guidance and replan requests out; replies recorded in a session log.

    ``on_fpv(frame)`` / ``on_state(state)`` keep what a click needs; ``click(click)``
    returns a ClickOutcome; ``on_reply(reply)`` logs the planner's answer.  In ``non_hg``
    mode a click still produces its guidance point (logged and published, for comparison)
    but the replan request carries none: the baseline ignores the person.
    ``world_size`` (3,) m: the scenario's world box ``[0, size]``; guidance points are
    kept ``GuidanceConfig.world_inset`` inside it (None: unbounded).
    """

    def __init__(self, config: OperatorConfig = OperatorConfig(), world_size=None):
        self.config = config
        self._box = None
        if world_size is not None:
            size, inset = np.asarray(world_size, dtype=float).reshape(3), config.guidance.world_inset
            if not (np.all(np.isfinite(size)) and np.all(size > 2.0 * inset)):
                raise ValueError(f"world_size must be finite and larger than twice the inset, got {size.tolist()}")
            self._box = (np.full(3, inset), size - inset)
        self._frames: OrderedDict[int, FrameMeta] = OrderedDict()
        self.speed: float | None = None        # m/s, latest known
        self.position: np.ndarray | None = None  # m, latest known vehicle position (3,)
        self.state_t: float | None = None      # s, sim time of that state
        self._guidance_seq = 0
        self._request_seq = 0
        self._pending: dict[int, tuple[ReplanRequest, ClickMsg | None]] = {}
        self.clicks: list[ClickMsg] = []
        self.rejected: list[tuple[ClickMsg | None, ClickStatus, str]] = []
        self.guidance: list[Guidance] = []
        self.requests: list[ReplanRequest] = []
        self.replies: list[ReplyRecord] = []

    # -- inputs ------------------------------------------------------------------------
    def on_fpv(self, frame) -> FrameMeta:
        """Remember one FPV frame's camera and pose under its seq (a ring of ``frame_ring``)."""
        meta = frame_meta(frame)
        self._frames[meta.seq] = meta
        self._frames.move_to_end(meta.seq)
        while len(self._frames) > self.config.frame_ring:
            self._frames.popitem(last=False)
        return meta

    def on_state(self, state) -> None:
        """Latest vehicle state (``t`` s, ``p`` (3,) m, ``v`` (3,) m/s): speed and position.
        The cameras sit at the body origin (the sim's default mount), so the body position
        stands for the camera's."""
        v = np.asarray(state.v, dtype=float).reshape(3)
        p = getattr(state, "p", None)
        p = np.full(3, np.nan) if p is None else np.asarray(p, dtype=float).reshape(3)
        if np.all(np.isfinite(v)):
            self.speed = float(np.linalg.norm(v))
            self.state_t = float(state.t)
        self.position = p if np.all(np.isfinite(p)) else None

    def frame(self, seq: int | None) -> FrameMeta | None:
        """The remembered frame ``seq`` (None: the latest), or None."""
        if seq is None:
            return next(reversed(self._frames.values())) if self._frames else None
        return self._frames.get(int(seq))

    # -- a click -----------------------------------------------------------------------
    def click(self, click, stamp_ns: int | None = None) -> ClickOutcome:
        """Turn one click (a pilot ``Click`` or a wire ``Click``: ``t``, ``seq``, ``u``,
        ``v``, ``source``, ``frame_seq``) into guidance + a replan request.

        ``stamp_ns``: wall clock of the click (default now); the request carries it so the
        click -> reply latency can be measured."""
        stamp_ns = time.time_ns() if stamp_ns is None else int(stamp_ns)
        try:
            msg = ClickMsg(t=float(click.t), seq=int(click.seq), u=float(click.u), v=float(click.v),
                           source=ClickSource(getattr(click.source, "value", click.source)),
                           frame_seq=None if click.frame_seq is None else int(click.frame_seq),
                           stamp_ns=stamp_ns)
        except (AttributeError, TypeError, ValueError) as exc:
            return self._reject(None, ClickStatus.INVALID, f"not a usable click: {exc}")
        meta = self.frame(msg.frame_seq)
        if meta is None:
            status = ClickStatus.NO_FRAME if not self._frames else ClickStatus.UNKNOWN_FRAME
            return self._reject(msg, status, f"click {msg.seq} on frame {msg.frame_seq}: {status.value}")
        g = self.config.guidance
        try:
            now = self.position if g.from_current_position else None
            point = click_to_guidance(msg.u, msg.v, meta.camera, {"p": meta.p, "q": meta.q},
                                      self.speed or 0.0, g.t_pred, g.min_depth, g.max_depth, now_position=now,
                                      box=self._box)
        except ValueError as exc:
            return self._reject(msg, ClickStatus.INVALID, f"click {msg.seq}: {exc}")
        guidance = Guidance(t=msg.t, seq=self._guidance_seq, p=point, click_seq=msg.seq, stamp_ns=stamp_ns)
        self._guidance_seq += 1
        mode = ReplanMode(self.config.mode)
        htp = mode is ReplanMode.HTP
        at_edge = min(msg.u, 1.0 - msg.u, msg.v, 1.0 - msg.v) < g.edge_ray
        request = ReplanRequest(seq=self._request_seq, mode=mode, guidance=point if htp else None, t=None,
                                click_seq=msg.seq, click_stamp_ns=stamp_ns, stamp_ns=stamp_ns,
                                guidance_origin=np.array(meta.p, dtype=float) if htp and not at_edge else None)
        self._request_seq += 1
        self._pending[request.seq] = (request, msg)
        self.clicks.append(msg)
        self.guidance.append(guidance)
        self.requests.append(request)
        return ClickOutcome(ClickStatus.OK, msg, guidance, request)

    def _reject(self, msg, status: ClickStatus, text: str) -> ClickOutcome:
        self.rejected.append((msg, status, text))
        return ClickOutcome(status, msg, message=text)

    # -- replies -----------------------------------------------------------------------
    def on_reply(self, reply: ReplanReply, received_ns: int | None = None, t: float | None = None) -> ReplyRecord:
        """Log a replan reply.  ``received_ns``: wall clock of its arrival (default now);
        ``t``: sim time of its arrival.  The latency is measured from the click's stamp."""
        received_ns = time.time_ns() if received_ns is None else int(received_ns)
        request, click = self._pending.pop(int(reply.seq), (None, None))
        latency = None
        if request is not None and request.click_stamp_ns is not None:
            latency = (received_ns - request.click_stamp_ns) / 1e6
        record = ReplyRecord(seq=int(reply.seq), t=t if t is not None else reply.t,
                             status=str(getattr(reply.status, "value", reply.status)),
                             opt_ms=float(reply.opt_ms), iterations=int(reply.iterations),
                             evaluations=int(reply.evaluations),
                             click_seq=None if click is None else click.seq, latency_ms=latency,
                             segment=None if reply.segment is None else tuple(reply.segment),
                             costs=dict(reply.costs))
        self.replies.append(record)
        return record

    @property
    def pending(self) -> int:
        """Requests sent and not yet answered."""
        return len(self._pending)

    def session(self) -> dict:
        """The session log as plain data (JSON-ready): clicks (replayable by ``ReplayPilot``),
        guidance points, rejected clicks and replies."""
        return {
            "clicks": [{"t": c.t, "seq": c.seq, "u": c.u, "v": c.v, "source": c.source.value,
                        "frame_seq": c.frame_seq} for c in self.clicks],
            "guidance": [{"t": g.t, "seq": g.seq, "p": [float(x) for x in g.p], "click_seq": g.click_seq}
                         for g in self.guidance],
            "rejected": [{"seq": None if c is None else c.seq, "status": s.name.lower(), "message": m}
                         for c, s, m in self.rejected],
            "replies": [{"seq": r.seq, "t": r.t, "status": r.status, "opt_ms": r.opt_ms,
                         "iterations": r.iterations, "evaluations": r.evaluations, "click_seq": r.click_seq,
                         "latency_ms": r.latency_ms} for r in self.replies],
        }
