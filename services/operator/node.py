"""``htp operator``: the operator service — OperatorCore plus a pilot on the bus.

Subscribes ``sim/fpv``, ``sim/state`` and ``sim/event``.  A pilot clicks: ``synthetic``
(a seeded model of a fresh user, looking at the frames' object ids), ``replay:PATH`` (the
clicks of a recorded session, re-issued at their sim times), ``console`` (the browser
console; its URL is logged and printed) or ``none``.  Each click becomes guidance through
the core; the node publishes ``operator/click`` and ``operator/guidance``, sends the replan
request as a get on ``planner/replan`` (non-blocking) and records the reply.  The console's
start / pause buttons become :class:`common.messages.Command` on ``operator/command`` (the
sim holds or releases its clock).  For recording,
each request and reply is republished on ``operator/request`` / ``operator/reply``.  In
``non_hg`` mode the baseline ignores the person: clicks and guidance are published for
comparison, but no request is sent (``--query-non-hg`` sends guidance-free requests).

Latency measured here: ``click_to_reply`` (ms) = reply arrival - click stamp.  With
``--session-out PATH`` the session log (clicks, guidance, replies) is written as JSON at exit.
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import os
import queue
import sys
import threading
import time
from pathlib import Path

import numpy as np

from common import messages as msgs
from services.operator.config import operator_configs
from common.transport import (Bus, MetricsReporter, Shutdown, add_transport_arguments, transport_config_from_args,
                              tune_for_latency)

log = logging.getLogger("htp.operator")

PILOT_NICE = 5   # niceness added to the synthetic pilot's process (the same as deploy/up.py's SIMULATED_NICE)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default=None, help="scenario TOML (gate count, world box, console map)")
    parser.add_argument("--mode", choices=("htp", "non_hg"), default="htp", help="replan mode asked of the planner")
    parser.add_argument("--pilot", default="synthetic", help="synthetic | replay:PATH | console | none")
    parser.add_argument("--seed", type=int, default=0, help="seed of the synthetic pilot")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="override an OperatorConfig field (repeatable; dotted for nested ones), "
                             "e.g. --set guidance.t_pred=1.5")
    parser.add_argument("--pilot-set", action="append", default=[], metavar="FIELD=VALUE",
                        help="override a PilotConfig field of the synthetic pilot (repeatable), "
                             "e.g. --pilot-set pixel_noise_px=6")
    parser.add_argument("--pilot-in-process", dest="pilot_process", action="store_false",
                        help="run the synthetic pilot inside the operator process (default: its own process)")
    parser.add_argument("--console", action="store_true",
                        help="serve the browser console with any pilot (always on with --pilot console)")
    parser.add_argument("--console-bind", default="127.0.0.1", help="console HTTP bind address")
    parser.add_argument("--console-port", type=int, default=8080, help="console HTTP port (0 = any free)")
    parser.add_argument("--console-token", default=None,
                        help="console access token (off loopback one is generated when not given)")
    parser.add_argument("--console-no-token", action="store_true",
                        help="serve the console without a token (refused unless bound to loopback)")
    parser.add_argument("--replan-timeout", type=float, default=2.0, help="s to wait for a replan reply")
    parser.add_argument("--command-repeat", type=float, default=1.0,
                        help="s between re-sends of the last start / pause command, so a sim that subscribes "
                             "late (or restarts) still gets it (0 = send once)")
    parser.add_argument("--query-non-hg", action="store_true",
                        help="in non_hg mode still send each click as a replan request (without guidance)")
    parser.add_argument("--session-out", type=Path, default=None, help="write the session log (JSON) here at exit")
    add_transport_arguments(parser)


def pilot_view(frame):
    """What the pilot process is sent of an FPV frame: all the synthetic pilot looks at --
    time, seq, size, intrinsics ``K``, camera ``pose`` and object ids -- without the encoded
    image.  The pose and K matter: the pilot judges the drone's speed from the camera's travel
    between frames, and from it when an obstacle or a gate is being passed and how wide to
    click beside an obstacle (services/operator/pilot.py); without them it flew differently
    here than in lockstep, which hands it the sim's frames."""
    from types import SimpleNamespace

    pose = getattr(frame, "pose", None)
    k = getattr(frame, "K", None)
    return SimpleNamespace(t=float(frame.t), seq=int(frame.seq), width=int(frame.width), height=int(frame.height),
                           K=None if k is None else tuple(float(v) for v in k),
                           pose=None if pose is None else SimpleNamespace(p=np.asarray(pose.p, dtype=float),
                                                                         q=np.asarray(pose.q, dtype=float)),
                           object_ids=np.asarray(frame.object_ids))


class PilotProcess:
    """A pilot that runs in a child process, with the same ``observe`` / ``poll`` /
    ``on_event`` interface as the pilots of services/operator/pilot.py.

    Why: the synthetic pilot's look at a frame (labelling the object-id image) takes tens
    of ms, up to a few hundred, holding the interpreter lock; in the operator process it
    would hold up the zenoh callbacks -- replan replies would be taken late and every
    click -> reply latency would include the model's thinking.  A person is not part of
    the operator service either.  The child looks at the newest frame only (a frame that
    arrives while it is still looking at the previous one is skipped) and sends back the
    clicks it decides, with their due sim times; :meth:`poll` hands them out when due.
    The child is started with the ``spawn`` method before any zenoh session is opened.
    """

    def __init__(self, spec: str, seed: int, n_gates: int | None, config=None):
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_pilot_child, args=(child, spec, seed, n_gates, config), name="htp-pilot",
                                 daemon=True)
        self._proc.start()
        child.close()
        self._looking = False
        self._due: list = []
        self.skipped_frames = 0

    def _drain(self) -> None:
        while self._conn.poll():
            kind, payload = self._conn.recv()
            if kind == "clicks":
                self._due.extend(payload)
                self._due.sort(key=lambda c: c.t)
                self._looking = False
            elif kind == "error":
                log.error("the pilot process failed: %s", payload)
                self._looking = False

    def observe(self, frame, t: float | None = None) -> list:
        self._drain()
        if self._looking:
            self.skipped_frames += 1
        else:
            self._conn.send(("frame", (pilot_view(frame), None if t is None else float(t))))
            self._looking = True
        return self.poll(frame.t if t is None else t)

    def poll(self, t: float) -> list:
        self._drain()
        due = [c for c in self._due if c.t <= t]
        self._due = [c for c in self._due if c.t > t]
        return due

    def on_event(self, event) -> None:
        from types import SimpleNamespace

        self._conn.send(("event", SimpleNamespace(t=float(event.t), kind=getattr(event.kind, "value", event.kind),
                                                  gate=event.gate, detail=str(getattr(event, "detail", "")))))

    def close(self) -> None:
        try:
            self._conn.send(("stop", None))
        except (OSError, ValueError):
            pass
        self._proc.join(2.0)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(2.0)


def _pilot_child(conn, spec: str, seed: int, n_gates: int | None, config=None) -> None:
    """The pilot process: looks at the frames it is sent, answers with the clicks it decides."""
    import signal as _signal

    _signal.signal(_signal.SIGINT, _signal.SIG_IGN)   # the operator stops it
    try:   # it models a person, who costs the vehicle no CPU (deploy/up.py, SIMULATED_NICE)
        os.nice(PILOT_NICE)
    except OSError:
        pass
    pilot = make_pilot(spec, seed, n_gates, config)
    while True:
        try:
            kind, payload = conn.recv()
        except (EOFError, OSError):
            return
        try:
            if kind == "stop":
                return
            if kind == "event":
                pilot.on_event(payload)
            elif kind == "frame":
                frame, t = payload
                pilot.observe(frame, t)
                # everything it decided, due now or later; the operator hands them out on time
                conn.send(("clicks", pilot.poll(float("inf"))))
        except Exception as exc:  # the pilot's failure must not take the operator down
            conn.send(("error", f"{type(exc).__name__}: {exc}"))


def make_pilot(spec: str, seed: int, n_gates: int | None, config=None):
    """``synthetic`` | ``replay:PATH`` | ``console`` | ``none`` -> a pilot object (or None
    for console/none: console clicks arrive through the server's callback).  ``config``:
    the synthetic pilot's PilotConfig (default: the defaults)."""
    from services.operator.config import PilotConfig
    from services.operator.pilot import ReplayPilot, SyntheticPilot

    if spec == "synthetic":
        return SyntheticPilot(seed, config or PilotConfig(), n_gates=n_gates)
    if spec.startswith("replay:"):
        path = spec.split(":", 1)[1]
        if not path:
            raise SystemExit("--pilot replay:PATH needs a path")
        return ReplayPilot(path)
    if spec in ("console", "none"):
        return None
    raise SystemExit(f"--pilot must be synthetic, replay:PATH, console or none, got {spec!r}")


class _Latest:
    """Newest-only slot for a stream (frames, states) from zenoh threads to the main loop."""

    def __init__(self):
        self._lock = threading.Lock()
        self.value = None
        self.version = 0

    def put(self, msg, _key=None, _recv_ns=None) -> None:
        with self._lock:
            self.value = msg
            self.version += 1

    def get(self):
        with self._lock:
            return self.value, self.version


def console_token(bind: str, token: str | None, no_token: bool = False) -> tuple[str | None, bool]:
    """The console's access token for ``bind``: ``(token, generated)``.  On loopback the
    given one (or None); off loopback the given one, else a fresh one (``generated`` True).
    Raises ValueError with the reason when the user asked for no token off loopback, or
    gave both / a too short one."""
    from services.operator.console.server import MIN_TOKEN_LENGTH, generate_token, is_loopback

    if no_token and token is not None:
        raise ValueError("--console-token and --console-no-token exclude each other")
    if token is not None and len(token) < MIN_TOKEN_LENGTH:
        raise ValueError(f"--console-token must have at least {MIN_TOKEN_LENGTH} characters")
    if token is not None or is_loopback(bind):
        return token, False
    if no_token:
        raise ValueError(f"the console will not serve {bind} (reachable from other machines) without an access "
                         "token: drop --console-no-token (a token is then generated) or bind 127.0.0.1")
    return generate_token(), True


class _ConsoleClick:
    """A browser click in the shape OperatorCore.click takes."""

    def __init__(self, t, seq, u, v, frame_seq):
        self.t, self.seq, self.u, self.v, self.frame_seq = t, seq, u, v, frame_seq
        self.source = "console"


def run(args, shutdown: Shutdown | None = None) -> int:
    import zenoh

    from services.operator.core import ClickStatus, OperatorCore

    for name in ("replan_timeout", "command_repeat"):
        value = getattr(args, name, 0.0)
        if not (math.isfinite(value) and value >= 0):
            print(f"htp operator: --{name.replace('_', '-')} must be a finite number of seconds >= 0, got {value!r}",
                  file=sys.stderr, flush=True)
            return 2
    try:
        config, pilot_config = operator_configs(args.mode, getattr(args, "set", None), getattr(args, "pilot_set", None))
    except ValueError as exc:
        print(f"htp operator: {exc}", file=sys.stderr, flush=True)
        return 2
    token = None
    if args.pilot == "console" or args.console:
        try:
            token, generated = console_token(args.console_bind, args.console_token,
                                             getattr(args, "console_no_token", False))
        except ValueError as exc:
            log.error("console: %s", exc)
            print(f"htp operator: {exc}", file=sys.stderr, flush=True)
            return 2
        if generated:
            log.warning("console bound to %s without --console-token: generated an access token; the page needs "
                        "the URL printed below (it ends in ?token=...)", args.console_bind)
    scenario = None
    limits = msgs.DEFAULT_LIMITS
    if args.scenario:
        from common.scenario import load_scenario

        scenario = load_scenario(args.scenario)
        limits = msgs.Limits.for_world(scenario.world_size, margin=msgs.WORLD_MARGIN_M)
    n_gates = None if scenario is None else len(scenario.gates)
    # The synthetic pilot thinks in its own process (see PilotProcess); replay is cheap.
    pilot = (PilotProcess(args.pilot, args.seed, n_gates, pilot_config) if args.pilot == "synthetic" and args.pilot_process
             else make_pilot(args.pilot, args.seed, n_gates, pilot_config))
    core = OperatorCore(config, None if scenario is None else scenario.world_size)
    core_lock = threading.Lock()
    tc = transport_config_from_args(args)
    tune_for_latency()
    shutdown = shutdown or Shutdown()
    with Bus.open(tc, "operator", limits=limits) as bus:
        metrics = MetricsReporter(bus)
        pub_click = bus.publisher(msgs.Click, reliable_block=True)
        pub_guid = bus.publisher(msgs.Guidance, reliable_block=True)
        pub_req = bus.publisher(bus.keys.operator_request, label="operator/request", reliable_block=True)
        pub_rep = bus.publisher(bus.keys.operator_reply, label="operator/reply", reliable_block=True)
        pub_cmd = bus.publisher(msgs.Command, reliable_block=True)
        command_seq = [0]
        command_lock = threading.Lock()
        # The last start / pause, latched: re-sent every --command-repeat s (same seq: the same
        # command), because a put reaches only the subscribers matched at that moment -- a sim
        # that starts or restarts after the button press would otherwise never hear it.
        latched = {"command": None, "next_s": math.inf}
        fpv, state = _Latest(), _Latest()
        events: queue.Queue = queue.Queue()
        console_clicks: queue.Queue = queue.Queue()
        console = None

        feed = None

        def on_fpv(msg: msgs.FpvFrame, key, recv_ns):
            fpv.put(msg)
            if feed is not None:
                feed.on_fpv(msg)

        def on_state(msg: msgs.State, key, recv_ns):
            state.put(msg)
            if feed is not None:
                feed.on_state(msg)

        def on_event(msg: msgs.Event, key, recv_ns):
            events.put(msg)
            if feed is not None:
                feed.on_event(msg)

        bus.subscribe(msgs.FpvFrame, on_fpv)
        bus.subscribe(msgs.State, on_state)
        bus.subscribe(msgs.Event, on_event)

        if args.pilot == "console" or args.console:
            from services.operator.console.server import ConsoleServer

            def on_console_click(u, v, frame_seq):
                console_clicks.put((float(u), float(v), None if frame_seq is None else int(frame_seq)))

            def on_console_command(name):
                latest_state, _ = state.get()
                with command_lock:
                    seq, command_seq[0] = command_seq[0], command_seq[0] + 1
                command = msgs.Command(t=0.0 if latest_state is None else latest_state.t, seq=seq,
                                       name=msgs.CommandName(name))
                pub_cmd.send(command)
                with command_lock:
                    latched["command"] = command
                    latched["next_s"] = time.monotonic() + args.command_repeat if args.command_repeat > 0 else math.inf
                metrics.count(f"commands/{name}")
                if feed is not None:   # start: "running" again once the sim clock moves
                    feed.set_mission("paused" if name == "pause" else None)
                log.info("console command: %s (seq %d)", name, seq)

            try:
                console = ConsoleServer(args.console_bind, args.console_port, on_click=on_console_click,
                                        on_command=on_console_command, token=token).start()
            except (ValueError, OSError) as exc:   # a bad address, the port in use: say so, no traceback
                log.error("console cannot serve %s:%s: %s", args.console_bind, args.console_port, exc)
                print(f"htp operator: the console cannot serve {args.console_bind}:{args.console_port}: {exc}",
                      file=sys.stderr, flush=True)
                if isinstance(pilot, PilotProcess):
                    pilot.close()
                return 2
            print(f"htp operator console: {console.url}", flush=True)
            from services.operator.console.feed import ConsoleFeed

            feed = ConsoleFeed(console, scenario, mode=args.mode)
            bus.subscribe(msgs.TrajectoryMsg, lambda msg, key, ns: feed.on_trajectory(msg))
            bus.subscribe(msgs.EdfTile, lambda msg, key, ns: feed.on_edf_tile(msg))

        def on_reply(reply, recv_ns):
            if reply.ok is None:
                metrics.count("replan_errors")
                err = reply.err.payload.to_bytes() if reply.err is not None else b""
                log.warning("replan error reply: %s", _err_text(err))
                return
            payload = reply.ok.payload.to_bytes()
            try:
                rep = msgs.decode(msgs.ReplanReply, payload, limits)
            except msgs.DecodeError as exc:
                metrics.count("bad_replies")
                log.warning("undecodable replan reply: %s", exc)
                return
            latest_state, _ = state.get()
            with core_lock:
                record = core.on_reply(rep, received_ns=recv_ns, t=None if latest_state is None else latest_state.t)
            if record.latency_ms is not None:
                metrics.latency("click_to_reply", record.latency_ms)
            if rep.stamp_ns:      # the planner's send -> this callback (router hop, scheduling)
                metrics.latency("reply_transport", (recv_ns - rep.stamp_ns) / 1e6)
            if feed is not None:
                feed.on_reply(record)
            metrics.count(f"replies_{record.status}")
            # BLOCK like every recorded stream (a lost reply is a replan `htp replay --offline` cannot check)
            bus.session.put(bus.keys.operator_reply, payload, congestion_control=zenoh.CongestionControl.BLOCK)
            bus.stats.add("published", "operator/reply")

        def send_click(click) -> None:
            with core_lock:
                outcome = core.click(click)
            # The query goes out first (the records of click and guidance after it: two puts
            # fewer on the way to the planner); the request's own record just before it, so a
            # recording holds it before the trajectory it brings (htp replay --offline).
            # The baseline ignores the person: its guidance is published for comparison only.
            if outcome.status is ClickStatus.OK and (args.mode != "non_hg" or args.query_non_hg):
                payload = msgs.encode(outcome.request)
                pub_req.send(outcome.request, stamp_ns=outcome.request.stamp_ns)
                bus.get_async(bus.keys.replan, on_reply, payload=payload, timeout=args.replan_timeout,
                              label="replan")
                # click stamp -> query sent: the operator's own share of click_to_reply
                metrics.latency("operator_send", (time.time_ns() - outcome.request.stamp_ns) / 1e6)
            if outcome.click is not None:
                pub_click.send(outcome.click, stamp_ns=outcome.click.stamp_ns)
            metrics.count("clicks")
            if outcome.status is not ClickStatus.OK:
                metrics.count("clicks_rejected")
                log.info("click not used: %s", outcome.message)
                return
            pub_guid.send(outcome.guidance, stamp_ns=outcome.guidance.stamp_ns)
            if feed is not None:
                feed.on_guidance(outcome.guidance)

        bus.declare_alive()
        bus.start_stats_log(shutdown)
        metrics.start(shutdown)
        log.info("operator up: pilot %s, mode %s", args.pilot, args.mode)
        seen_fpv = 0
        console_seq = 0
        try:
            while not shutdown.wait(0.005):
                latest_state, _ = state.get()
                t_now = None if latest_state is None else latest_state.t
                if latest_state is not None:
                    with core_lock:
                        core.on_state(latest_state)
                    metrics.t = t_now
                while not events.empty():
                    ev = events.get_nowait()
                    if pilot is not None:
                        pilot.on_event(ev)
                frame, version = fpv.get()
                clicks = []
                if frame is not None and version != seen_fpv:
                    seen_fpv = version
                    with core_lock:
                        core.on_fpv(frame)
                    if pilot is not None:
                        clicks = pilot.observe(frame, t=max(frame.t, t_now or frame.t))
                elif pilot is not None and t_now is not None:
                    clicks = pilot.poll(t_now)
                while not console_clicks.empty():
                    u, v, frame_seq = console_clicks.get_nowait()
                    clicks.append(_ConsoleClick(t_now or 0.0, console_seq, u, v, frame_seq))
                    console_seq += 1
                for click in clicks:
                    send_click(click)
                with command_lock:
                    repeat = latched["command"] if time.monotonic() >= latched["next_s"] else None
                    if repeat is not None:
                        latched["next_s"] = time.monotonic() + args.command_repeat
                if repeat is not None:
                    pub_cmd.send(repeat)
                if feed is not None:
                    feed.tick()
        finally:
            if isinstance(pilot, PilotProcess):
                metrics.count("pilot_frames_skipped", pilot.skipped_frames)
                pilot.close()
            metrics.flush()
            if console is not None:
                console.stop()
            if args.session_out is not None:
                with core_lock:
                    session = core.session()
                args.session_out.parent.mkdir(parents=True, exist_ok=True)
                args.session_out.write_text(json.dumps(session, indent=1) + "\n", encoding="utf-8")
                log.info("session log written to %s", args.session_out)
            log.info("operator stopping (%s); %s", shutdown.reason or "done", bus.stats.summary())
    return 0


def _err_text(payload: bytes) -> str:
    try:
        d = msgs.unpack(payload)
        return f"{d.get('error')}: {d.get('message')}"
    except msgs.DecodeError:
        return repr(payload[:80])
