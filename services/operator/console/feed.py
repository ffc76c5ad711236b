"""ConsoleFeed: turns what the operator node receives into what the console shows.

The node owns the transport; it calls ``on_*`` from its Zenoh callbacks (any thread) and
:meth:`ConsoleFeed.tick` from its main loop.  The feed keeps the newest of everything and
publishes to the :class:`ConsoleServer`:

- every FPV frame (JPEG / PNG as is; raw ``rgb8`` is encoded to JPEG here), followed by
  the overlay projected with *that* frame's camera and pose: the latest guidance point,
  the current trajectory and the reference over the next ``lookahead_s`` seconds;
- the status (speed, gates, collisions, planner status and figures, mission) every
  ``status_period_s``;
- the mini-map (gates, observed obstacles from the EDF tiles, reference, trajectory,
  vehicle, guidance) every ``map_period_s``.

No transport here: the inputs are the wire message dataclasses of ``common.messages``
(or anything with the same attributes).
"""
from __future__ import annotations

import io
import logging
import threading
import time
from dataclasses import dataclass

import numpy as np

from common.camera import PinholeCamera
from services.operator.console.views import ObservedObstacles, map_payload, overlay_payload, sample_xy, sample_xyz

__all__ = ["FeedConfig", "ConsoleFeed"]

log = logging.getLogger("htp.operator.console")


@dataclass(frozen=True)
class FeedConfig:
    """Rates and horizons of what the console is shown."""

    status_period_s: float = 0.2  # s (wall) between status updates
    map_period_s: float = 0.5  # s (wall) between mini-map updates
    lookahead_s: float = 4.0  # s (sim) of trajectory / reference drawn over the FPV view
    path_step_s: float = 0.05  # s (sim) between drawn path samples
    guidance_hold_s: float = 3.0  # s (sim) a guidance point stays drawn
    jpeg_quality: int = 85  # for frames that arrive as raw rgb8
    stall_s: float = 1.0  # s (wall) without the sim clock advancing: the mission shows "stopped"

    def __post_init__(self):
        for name in ("status_period_s", "map_period_s", "lookahead_s", "path_step_s", "guidance_hold_s", "stall_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"FeedConfig.{name} must be > 0, got {getattr(self, name)!r}")


class ConsoleFeed:
    """Feeds one :class:`ConsoleServer` (or anything with its ``publish_*`` methods).

    ``scenario``: the flown scenario (``common.scenario.Scenario``) for the gates and the
    world box; ``reference``: the reference trajectory (a ``UniformBSpline``; default: the
    planner's reference, rebuilt from ``scenario.prior()`` with ``common.reference``);
    ``mode``: the replan mode shown.
    """

    def __init__(self, console, scenario=None, mode: str = "htp", reference=None, config: FeedConfig = FeedConfig()):
        self.console = console
        self.scenario = scenario
        self.mode = mode
        self.config = config
        if reference is None and scenario is not None:
            from common.reference import build_reference

            reference = build_reference(scenario)
        self.reference = reference
        self._lock = threading.Lock()
        self._state = None
        self._frame = None  # (seq, camera, p, q)
        self._trajectory = None
        self._guidance = None  # (t, p (3,))
        self._obstacles = ObservedObstacles()
        self._gates_passed: set[int] = set()
        self._last_gate = -1  # highest gate index passed or missed
        self._collisions = 0
        self._mission: str | None = None  # set by set_mission or a terminal event
        self._clock_moved_at: float | None = None  # monotonic s when the sim time last advanced
        self._reply = None  # latest reply record
        self._replans = 0
        self._next_status = 0.0
        self._next_map = 0.0
        self._map_dirty = True

    # ------------------------------------------------------------------ inputs (any thread)
    def on_fpv(self, frame) -> None:
        """A wire ``FpvFrame``: shown at once, with the overlay projected for it."""
        image, fmt = frame.image, frame.format
        if fmt == "rgb8":
            from PIL import Image

            rgb = np.frombuffer(frame.image, dtype=np.uint8).reshape(frame.height, frame.width, 3)
            out = io.BytesIO()
            Image.fromarray(rgb).save(out, format="JPEG", quality=self.config.jpeg_quality)
            image, fmt = out.getvalue(), "jpeg"
        self.console.publish_frame(image, {"seq": frame.seq, "t": frame.t, "width": frame.width,
                                           "height": frame.height, "format": fmt,
                                           "stamp_ns": getattr(frame, "stamp_ns", 0) or None})
        fx, fy, cx, cy = frame.K
        camera = PinholeCamera(frame.width, frame.height, fx, fy, cx, cy)
        pose = frame.pose
        with self._lock:
            self._frame = (int(frame.seq), camera, np.asarray(pose.p, dtype=float), np.asarray(pose.q, dtype=float))
        self._publish_overlay()

    def on_state(self, state) -> None:
        """A vehicle ``State`` (``t``, ``p``, ``v``, ``q``)."""
        now = time.monotonic()
        with self._lock:
            previous = self._state
            if previous is None or float(state.t) != float(previous.t):
                self._clock_moved_at = now
            self._state = state
            self._map_dirty = True

    def on_event(self, event) -> None:
        """A referee ``Event``: gates passed, collisions, the mission's end."""
        kind = getattr(event.kind, "value", event.kind)
        with self._lock:
            if kind in ("gate_passed", "gate_missed") and event.gate is not None:
                if kind == "gate_passed":
                    self._gates_passed.add(int(event.gate))
                self._last_gate = max(self._last_gate, int(event.gate))
                self._map_dirty = True
            elif kind == "collision":
                self._collisions += 1
            elif kind in ("finished", "timeout", "out_of_bounds"):
                self._mission = "finished" if kind == "finished" else kind
            self._next_status = 0.0

    def on_trajectory(self, trajectory) -> None:
        """The planner's current trajectory (a ``UniformBSpline``, or a wire message with
        ``.trajectory``)."""
        traj = getattr(trajectory, "trajectory", trajectory)
        reason = getattr(getattr(trajectory, "reason", None), "value", None)
        with self._lock:
            if self.reference is None and reason == "initial":
                self.reference = traj  # the planner starts by publishing its reference
            self._trajectory = traj
            self._map_dirty = True

    def on_edf_tile(self, tile) -> None:
        """An ``EdfTile``: its occupied cells become map obstacles."""
        self._obstacles.update(tile.index, tile.distances(), tile.origin, tile.resolution, tile.tile_size)
        with self._lock:
            self._map_dirty = True

    def on_depth_points(self, points) -> None:
        """Occupied world points (N, 3) m (e.g. a depth cloud) straight onto the map."""
        self._obstacles.add_points(points)
        with self._lock:
            self._map_dirty = True

    def on_guidance(self, guidance) -> None:
        """A ``Guidance`` message (``t``, ``p``) made from a click: drawn for a while."""
        with self._lock:
            self._guidance = (float(guidance.t), np.asarray(guidance.p, dtype=float).reshape(3))
            self._map_dirty = True
        self._publish_overlay()

    def on_reply(self, record) -> None:
        """A replan reply as the operator core logs it (``status``, ``opt_ms``,
        ``iterations``, ``latency_ms``)."""
        with self._lock:
            self._reply = record
            self._replans += 1
            self._next_status = 0.0

    def set_mission(self, mission: str | None) -> None:
        """What the mission is doing: ``"running"``, ``"paused"``, ... (None: infer it from
        the states: ``"waiting"`` before the first, ``"running"`` while the sim clock
        advances, ``"stopped"`` when it has not for ``stall_s`` (``"ready"`` if it is held at
        t = 0: the sim waits for the start button); a terminal event wins)."""
        with self._lock:
            self._mission = mission
            self._next_status = 0.0

    # ------------------------------------------------------------------ output
    def tick(self, now: float | None = None) -> None:
        """Publish the status and map when due (``now``: ``time.monotonic()``)."""
        now = time.monotonic() if now is None else now
        if now >= self._next_status:
            self._next_status = now + self.config.status_period_s
            self.console.publish_status(self.status())
        if now >= self._next_map and self._map_dirty and self.scenario is not None:
            self._next_map = now + self.config.map_period_s
            self._map_dirty = False
            self.console.publish_map(self.map())

    def _t_now(self):
        state = self._state
        return None if state is None else float(state.t)

    def _current_guidance(self, t_now):
        if self._guidance is None:
            return None
        t_g, p = self._guidance
        if t_now is not None and t_now - t_g > self.config.guidance_hold_s:
            return None
        return p

    def status(self) -> dict:
        """The status panel's payload (see ``ConsoleServer.publish_status``)."""
        with self._lock:
            state, reply = self._state, self._reply
            n_gates = None if self.scenario is None else len(self.scenario.gates)
            passed = set(self._gates_passed)
            last_gate = self._last_gate
            collisions, mission, replans = self._collisions, self._mission, self._replans
            moved_at = self._clock_moved_at
        if mission is None:
            if state is None:
                mission = "waiting"
            else:
                if time.monotonic() - moved_at < self.config.stall_s:
                    mission = "running"
                else:   # a clock held at zero has not started yet (htp sim --wait-start: press Start)
                    mission = "ready" if float(state.t) == 0.0 else "stopped"
        # gates are flown in order: the next one follows the last passed or missed
        next_gate = None if n_gates is None or last_gate + 1 >= n_gates else last_gate + 1
        return {
            "speed": None if state is None else float(np.linalg.norm(np.asarray(state.v, dtype=float))),
            "next_gate": next_gate,
            "gates_passed": len(passed),
            "gates_total": n_gates,
            "gate_names": None if self.scenario is None else [g.name for g in self.scenario.gates],
            "collisions": collisions,
            "planner_status": None if reply is None else str(getattr(reply.status, "value", reply.status)),
            "last_replan_ms": None if reply is None else float(reply.opt_ms),
            "iterations": None if reply is None else int(reply.iterations),
            "click_to_reply_ms": None if reply is None else getattr(reply, "latency_ms", None),
            "replans": replans,
            "mode": self.mode,
            "mission": mission,
            "t": None if state is None else float(state.t),
        }

    def map(self) -> dict:
        """The mini-map's payload (needs a scenario)."""
        with self._lock:
            state, traj = self._state, self._trajectory
            guidance = self._current_guidance(self._t_now())
        reference = None if self.reference is None else sample_xy(self.reference, step_s=0.2)
        trajectory = None if traj is None else sample_xy(traj, step_s=0.1)
        return map_payload(self.scenario, vehicle_p=None if state is None else state.p,
                           vehicle_q=None if state is None else state.q, reference=reference,
                           trajectory=trajectory, obstacles=self._obstacles.points(), guidance=guidance)

    def _publish_overlay(self) -> None:
        with self._lock:
            frame, traj, t_now = self._frame, self._trajectory, self._t_now()
            guidance = self._current_guidance(t_now)
        if frame is None:
            return
        seq, camera, p, q = frame
        t_a = t_now
        t_b = None if t_now is None else t_now + self.config.lookahead_s
        path = None if traj is None or t_now is None else sample_xyz(traj, t_a, t_b, self.config.path_step_s)
        reference = None
        if self.reference is not None and t_now is not None:
            reference = sample_xyz(self.reference, t_a, t_b, self.config.path_step_s)
        self.console.publish_overlay(overlay_payload(camera, p, q, seq, guidance=guidance, path=path,
                                                     reference=reference))
