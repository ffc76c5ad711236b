"""``htp sim``: the simulator service — SimCore on the bus.

Publishes ``sim/state`` (100 Hz), ``sim/depth`` (20 Hz), ``sim/fpv`` (~15 Hz) and
``sim/event``; subscribes ``planner/trajectory`` and hands the newest one to the vehicle
controller at the next step, or at its ``t_apply`` when it names one (the vehicle flies the
trajectory it has until that knot).  The clock starts once a first trajectory has arrived (and the
services named by ``--wait-for`` are up), then runs at ``--rtf`` sim seconds per wall second
(0 = as fast as the machine allows).  After a terminal event (finished, timeout, out of
bounds) it stops stepping and stays up until SIGINT/SIGTERM (or exits with
``--exit-on-finish``).

Start / pause: ``operator/command`` messages (:class:`common.messages.Command`) hold and
release the clock.  While paused the sim takes no physics steps (the clock and the vehicle
freeze; new trajectories wait in the inbox) but keeps publishing the frozen state and the
last FPV frame, both at the FPV rate, so the console still shows the view.  With
``--wait-start`` the clock is held from the start until a ``start`` command arrives.

Latency measured here: ``replan_to_applied`` (ms) = wall time the vehicle took a trajectory
over - the trajectory's ``trigger_stamp_ns`` (the replan request or obstacle tile that caused it).
"""
from __future__ import annotations

import argparse
import dataclasses
import logging
import threading
import sys
import time

from common import messages as msgs
from common.scenario import load_scenario
from common.settings import apply_settings
from common.transport import (Bus, MetricsReporter, Shutdown, add_transport_arguments, transport_config_from_args,
                              tune_for_latency, wait_for_services)

log = logging.getLogger("htp.sim")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", required=True, help="scenario TOML (path or bundled name)")
    parser.add_argument("--total-time", type=float, default=None, help="mission total time, s (default: scenario)")
    parser.add_argument("--seed", type=int, default=0, help="sim seed: depth noise and wind gusts (default 0)")
    parser.add_argument("--rtf", type=float, default=1.0,
                        help="real-time factor: sim seconds per wall second (0 = as fast as possible)")
    parser.add_argument("--wait-for", default="", metavar="SERVICES",
                        help="comma-separated services whose liveliness tokens must be up before the clock starts")
    parser.add_argument("--exit-on-finish", action="store_true", help="exit after a terminal event")
    parser.add_argument("--wait-start", action="store_true",
                        help="hold the clock until a start command arrives on operator/command (the console)")
    parser.add_argument("--linger", type=float, default=1.0,
                        help="with --exit-on-finish: wall seconds to keep publishing metrics after the end")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="override a SimConfig field (repeatable), e.g. --set fpv_width=320")
    add_transport_arguments(parser)


def _sim_config(overrides: list[str]):
    """SimConfig with the ``--set FIELD=VALUE`` overrides (common.settings); a bad one exits."""
    from services.sim.config import SimConfig

    try:
        return apply_settings(SimConfig(), overrides)
    except ValueError as exc:
        print(f"htp sim: --set: {exc}", file=sys.stderr)
        raise SystemExit(2) from None


class _Inbox:
    """The newest trajectory message, handed from the zenoh thread to the sim loop."""

    def __init__(self):
        self._lock = threading.Lock()
        self._msg: msgs.TrajectoryMsg | None = None
        self.arrived = threading.Event()

    def put(self, msg: msgs.TrajectoryMsg, _key: str, _recv_ns: int) -> None:
        with self._lock:
            if self._msg is None or msg.seq >= self._msg.seq or msg.reason == msgs.TrajectoryReason.INITIAL:
                self._msg = msg
        self.arrived.set()

    def take(self) -> msgs.TrajectoryMsg | None:
        with self._lock:
            msg, self._msg = self._msg, None
        return msg


class _Control:
    """The paused flag, set by ``operator/command`` messages from the zenoh thread."""

    def __init__(self, paused: bool = False):
        self._lock = threading.Lock()
        self._paused = bool(paused)
        self.changed = threading.Event()

    @property
    def paused(self) -> bool:
        with self._lock:
            return self._paused

    def on_command(self, msg: msgs.Command, _key: str, _recv_ns: int) -> None:
        with self._lock:
            was, self._paused = self._paused, msg.name is msgs.CommandName.PAUSE
        if was != self._paused:
            self.changed.set()
            log.info("command %s (seq %d): clock %s", msg.name.value, msg.seq, "held" if self._paused else "running")
        else:   # the operator re-sends its last command (latched); nothing changes
            log.debug("command %s (seq %d) again: clock stays %s", msg.name.value, msg.seq,
                      "held" if self._paused else "running")


def _take_current(reply, inbox: "_Inbox", limits) -> None:
    if reply.ok is None:
        return
    try:
        msg = msgs.decode(msgs.TrajectoryMsg, reply.ok.payload.to_bytes(), limits)
    except msgs.DecodeError as exc:
        log.warning("bad planner/current reply: %s", exc)
        return
    # not a new replan: its trigger latency was measured when it was first applied
    inbox.put(dataclasses.replace(msg, trigger_stamp_ns=None), "", 0)


def to_depth_msg(frame) -> msgs.DepthCloud:
    cam = frame.camera
    return msgs.DepthCloud(t=float(frame.t), seq=int(frame.seq), pose=msgs.PoseMsg.of(frame.pose),
                           points=frame.points, range_max=float(frame.range_max),
                           camera=None if cam is None else (int(cam.width), int(cam.height), *map(float, cam.K)))


def to_fpv_msg(frame, fmt: str = "jpeg", quality: int = 85) -> msgs.FpvFrame:
    from services.sim.sensors import encode_image

    cam = frame.camera
    return msgs.FpvFrame(t=float(frame.t), seq=int(frame.seq), width=int(cam.width), height=int(cam.height),
                         K=tuple(float(k) for k in cam.K), pose=msgs.PoseMsg.of(frame.pose), format=fmt,
                         image=encode_image(frame.rgb, fmt, quality), object_ids=frame.object_ids.astype("<u2"))


def to_event_msg(ev, seq: int) -> msgs.Event:
    return msgs.Event(t=float(ev.t), kind=msgs.EventKind(getattr(ev.kind, "value", ev.kind)), gate=ev.gate,
                      detail=str(ev.detail or ""), seq=seq)


def run(args, shutdown: Shutdown | None = None) -> int:
    from services.sim.core import SimCore

    scenario = load_scenario(args.scenario)
    if args.total_time is not None:
        scenario = scenario.with_total_time(args.total_time)
    config = _sim_config(args.set)
    core = SimCore(scenario, config, seed=args.seed)
    tc = transport_config_from_args(args)
    tune_for_latency()
    shutdown = shutdown or Shutdown()
    limits = msgs.Limits.for_world(scenario.world_size, margin=msgs.WORLD_MARGIN_M)
    with Bus.open(tc, "sim", limits=limits) as bus:
        metrics = MetricsReporter(bus)
        pub_state = bus.publisher(msgs.State, reliable_block=True, express=True)
        pub_depth = bus.publisher(msgs.DepthCloud, reliable_block=True)
        pub_fpv = bus.publisher(msgs.FpvFrame)
        pub_event = bus.publisher(msgs.Event, reliable_block=True)
        inbox = _Inbox()
        bus.subscribe(msgs.TrajectoryMsg, inbox.put)
        control = _Control(paused=getattr(args, "wait_start", False))
        bus.subscribe(msgs.Command, control.on_command)
        bus.declare_alive()
        bus.start_stats_log(shutdown)
        metrics.start(shutdown)
        log.info("sim up: %s, %d gates, rtf %s", scenario.name, len(scenario.gates), args.rtf)

        waits = {s for s in args.wait_for.split(",") if s}
        if waits:
            missing = wait_for_services(bus.session, tc.ns, waits, timeout=120.0, stop=shutdown)
            if missing:
                log.error("services %s never came up; starting anyway", sorted(missing))
        next_ask = time.monotonic() + 1.0
        while not inbox.arrived.wait(0.1):
            if shutdown.requested:
                return 0
            if time.monotonic() >= next_ask:   # joined late (or restarted): ask for the current one
                next_ask = time.monotonic() + 1.0
                bus.get_async(bus.keys.key("planner/current"), lambda reply, ns: _take_current(reply, inbox, limits),
                              timeout=1.0, label="planner/current")
        log.info("first trajectory received; %s", "clock held until a start command" if control.paused
                 else "clock starts")
        try:
            _loop(core, config, args, bus, metrics, inbox, shutdown, pub_state, pub_depth, pub_fpv, pub_event,
                  control)
        finally:
            metrics.flush()
            log.info("sim stopping (%s); %s", shutdown.reason or "done", bus.stats.summary())
    return 0


def _loop(core, config, args, bus, metrics, inbox, shutdown, pub_state, pub_depth, pub_fpv, pub_event,
          control: _Control | None = None) -> None:
    dt = 1.0 / config.state_hz
    state_seq = event_seq = 0
    wall0 = time.monotonic()
    t0 = core.t
    last_fpv: msgs.FpvFrame | None = None
    while not shutdown.requested:
        if control is not None and control.paused and not core.done:
            # Held: no physics steps and no trajectory taken; the frozen state and the last
            # view keep going out so the console shows where the vehicle is.
            metrics.count("paused_ticks")
            if last_fpv is None:
                last_fpv = to_fpv_msg(core.fpv_frame(), config.fpv_format, config.fpv_jpeg_quality)
            pub_state.send(msgs.State.of(core.state(), seq=state_seq))
            state_seq += 1
            pub_fpv.send(last_fpv)
            control.changed.clear()
            if control.paused:
                control.changed.wait(1.0 / config.fpv_hz)
            # resume where the clock stopped: no catch-up sprint for the time spent paused
            wall0 = time.monotonic() - (core.t - t0) / args.rtf if args.rtf > 0 else time.monotonic()
            continue
        msg = inbox.take()
        if msg is not None:
            try:
                core.set_trajectory(msg.trajectory, t_apply=msg.t_apply)
                if msg.t_apply is not None and msg.t_apply < core.t:
                    # it came after the knot it was planned from: taken now, a small jump
                    metrics.count("trajectories_late_for_their_switch")
            except ValueError as exc:   # a trajectory the vehicle cannot take is refused, not fatal
                metrics.count("rejected/trajectory")
                log.warning("trajectory %d refused: %s", msg.seq, exc)
                msg = None
        if msg is not None:
            metrics.applied(msg.seq, core.t)
            metrics.count("trajectories_applied")
            if msg.trigger_stamp_ns:
                metrics.latency("replan_to_applied", (time.time_ns() - msg.trigger_stamp_ns) / 1e6)
        if core.done:
            if args.exit_on_finish:
                metrics.flush()
                shutdown.wait(args.linger)
                return
            shutdown.wait(0.05)
            continue
        core.step(dt)
        state = core.state()
        metrics.t = state.t
        pub_state.send(msgs.State.of(state, seq=state_seq))
        state_seq += 1
        if core.depth_due():
            pub_depth.send(to_depth_msg(core.depth_frame()))
        if core.fpv_due():
            last_fpv = to_fpv_msg(core.fpv_frame(), config.fpv_format, config.fpv_jpeg_quality)
            pub_fpv.send(last_fpv)
        for ev in core.events():
            pub_event.send(to_event_msg(ev, event_seq))
            event_seq += 1
            log.info("event t=%.2f %s gate=%s %s", ev.t, getattr(ev.kind, "value", ev.kind), ev.gate, ev.detail)
        if args.rtf > 0:
            ahead = (state.t - t0) / args.rtf - (time.monotonic() - wall0)
            if ahead > 0:
                time.sleep(ahead)
            elif ahead < -0.05:
                # Behind the wall clock (CPU contention): re-anchor instead of sprinting to
                # catch up, so the sim never runs faster than rtf and the planner and
                # operator never get less wall time per sim second than in real time.
                wall0 += -ahead
                metrics.count("late_steps")
