"""``htp fly``: fly one mission to its end and write the flight report.

Default deployment: separate processes over Zenoh.  ``htp fly`` picks a free loopback port,
starts a router on it, then the mapper, planner, operator and sim (each its own process,
one log file each), joins the bus itself as a collector, waits for every liveliness token,
and runs until the sim reports a terminal event (finished, timeout, out of bounds) or the
wall-clock timeout.  It then stops the services (each publishes its final metrics) and
builds the report with ``deploy.report``: events, the flown path, every replan (from
``planner/log``), clicks, and the latencies each node measured from message stamps:

- ``click_to_reply``: click stamp -> replan reply received, at the operator;
- ``depth_to_tile``: depth cloud stamp -> tile published, at the mapper;
- ``tile_to_planner``: tile stamp -> tile applied to the planner's map;
- ``replan_to_applied``: replan trigger stamp -> trajectory taken over by the sim.

``--lockstep`` runs the same cores in one process instead (deploy/lockstep.py).
"""
from __future__ import annotations

import argparse
import logging
import math
import socket
import sys
import threading
import time
from pathlib import Path

from common import messages as msgs
from common.scenario import load_scenario
from common.settings import add_variant_arguments, apply_settings
from common.transport import Bus, Shutdown, TransportConfig, free_port, wait_for_services
from deploy.up import ProcessGroup, service_specs

log = logging.getLogger("htp.fly")

TERMINAL = {"finished", "timeout", "out_of_bounds"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", required=True, help="scenario TOML (path or bundled name)")
    parser.add_argument("--mode", choices=("htp", "non_hg"), default="htp",
                        help="htp: guided by the pilot; non_hg: the baseline, clicks logged but not sent (default htp)")
    parser.add_argument("--pilot", default="synthetic", help="synthetic | replay:PATH | console | none")
    parser.add_argument("--total-time", type=float, default=None, help="mission total time, s (default: scenario)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the pilot and the sim (default 0)")
    parser.add_argument("--lockstep", action="store_true", help="run the cores in one process, in lockstep")
    parser.add_argument("--report", type=Path, default=Path("out/flight.json"), help="flight report JSON")
    parser.add_argument("--rtf", type=float, default=1.0, help="sim real-time factor (process deployment)")
    parser.add_argument("--timeout", type=float, default=None,
                        help="wall-clock limit, s (default: 3 x total time / rtf + 120)")
    parser.add_argument("--logs", type=Path, default=None, help="service logs directory (default: next to the report)")
    parser.add_argument("--record", type=Path, default=None, help="also record the session into this MCAP file")
    parser.add_argument("--record-exclude", action="append", default=None, metavar="SUFFIX",
                        help="keys left out of --record (default: sim/fpv and sim/depth)")
    parser.add_argument("--connect", default=None, metavar="ENDPOINT",
                        help="use a running router at ENDPOINT instead of starting one on a free port")
    parser.add_argument("--console-port", type=int, default=0, help="console port for --pilot console (0 = free)")
    add_variant_arguments(parser)


def fpv_hfov_of(sim_settings) -> float:
    """The FPV camera's horizontal field of view (deg) of a flight with these ``--sim-set``
    items: a recorded click's (u, v) is a direction only with the camera it was made on."""
    from services.sim.config import SimConfig

    return float(apply_settings(SimConfig(), list(sim_settings or ())).fpv_hfov_deg)


def replay_camera_note(pilot: str, sim_settings) -> str | None:
    """A warning when ``pilot`` replays an MCAP session recorded with another FPV lens than
    this flight's (:func:`lens_note`).  None when they match or the pilot replays nothing
    readable."""
    if not pilot.startswith("replay:") or not pilot.endswith(".mcap"):
        return None
    from common.recording import read_metadata

    try:
        recorded = read_metadata(pilot.split(":", 1)[1]).get("fpv_hfov_deg")
    except Exception:                    # noqa: BLE001 -- advisory: not a readable session (mcap raises
        return None                      # its own errors); the replay pilot says what is wrong with it
    return lens_note(recorded, sim_settings)


def recorded_lens(value) -> float | None:
    """A session's ``fpv_hfov_deg`` metadata as deg, or None when absent or not a lens
    (a number in (0, 180))."""
    try:
        deg = float(value)
    except (TypeError, ValueError):
        return None
    return deg if 0.0 < deg < 180.0 else None


def lens_note(recorded: str | None, sim_settings) -> str | None:
    """A warning when a session's FPV lens (``fpv_hfov_deg`` of its metadata, deg; None: the
    session predates 24 Dec 2026 and was made with 90 deg) is not this flight's: its clicks
    would be cast as other rays.  None when they match."""
    flown = fpv_hfov_of(sim_settings)
    deg = recorded_lens(recorded)
    if recorded is not None and deg is None:
        return (f"the replayed session's FPV lens {recorded!r} is not a field of view in degrees; its clicks "
                f"are cast with this flight's {flown:g} deg")
    recorded = deg
    if recorded is None and not math.isclose(flown, 90.0):
        return (f"the replayed session names no FPV lens (sessions recorded before 24 Dec 2026 were made "
                f"with 90 deg); its clicks are cast with this flight's {flown:g} deg -- add --sim-set "
                "fpv_hfov_deg=90 to fly it with the camera it was recorded on")
    if recorded is not None and not math.isclose(recorded, flown):
        return (f"the replayed session was recorded with a {recorded:g} deg FPV lens, this flight's is "
                f"{flown:g} deg: its clicks are cast as other rays -- add --sim-set fpv_hfov_deg={recorded:g} "
                "to fly it with the camera it was recorded on")
    return None


def check_settings(args, prog: str = "htp fly") -> None:
    """Refuse bad --sim-set / --planner-set / --operator-set / --pilot-set before anything
    starts (SystemExit 2)."""
    from services.operator.config import OperatorConfig, PilotConfig
    from services.planner.config import PlannerConfig
    from services.sim.config import SimConfig

    for flag, config, items in (("--sim-set", SimConfig(), getattr(args, "sim_set", None)),
                                ("--planner-set", PlannerConfig(), getattr(args, "planner_set", None)),
                                ("--operator-set", OperatorConfig(), getattr(args, "operator_set", None)),
                                ("--pilot-set", PilotConfig(), getattr(args, "pilot_set", None))):
        try:
            apply_settings(config, items)
        except ValueError as exc:
            print(f"{prog}: {flag}: {exc}", file=sys.stderr)
            raise SystemExit(2) from None


# options of the process deployment that a lockstep flight (one process, no bus, as fast as it
# can) cannot honour and whose silent loss would surprise: refused with --lockstep (--logs and
# --timeout lose nothing there and are let through; --record writes the lockstep's own session)
PROCESS_ONLY = (("record_exclude", None), ("connect", None), ("rtf", 1.0), ("console_port", 0))


def run(args) -> int:
    check_settings(args)
    if note := replay_camera_note(args.pilot, getattr(args, "sim_set", None)):
        print(f"htp fly: warning: {note}", file=sys.stderr)
    if args.lockstep:
        from deploy import lockstep

        given = [name for name, default in PROCESS_ONLY if getattr(args, name, default) != default]
        if given:
            flags = ", ".join("--" + name.replace("_", "-") for name in given)
            print(f"htp fly: {flags}: only for the process deployment (a --lockstep flight has no bus "
                  "to connect to or filter and runs as fast as it can); drop --lockstep or the option",
                  file=sys.stderr)
            raise SystemExit(2)
        return lockstep.run(args)
    report = fly_processes(args)
    if report is None:
        return 1
    print_summary(report, args.report)
    return 0 if report.get("finished") else 3


class Collector:
    """Everything ``htp fly`` hears on the bus during a flight, kept for the report."""

    def __init__(self, bus: Bus):
        from deploy.report import FlightLog

        self.log = FlightLog()
        self.lock = threading.Lock()
        self.ended = threading.Event()
        self.end_kind: str | None = None
        self.t_last = 0.0
        self.planner_logs: list[msgs.PlannerLog] = []
        self.applied: dict[int, float] = {}
        self.trajectories = 0
        bus.subscribe(msgs.Event, self._on_event)
        bus.subscribe(msgs.State, self._on_state)
        bus.subscribe(msgs.PlannerLog, self._on_planner_log)
        bus.subscribe(msgs.Metrics, self._on_metrics)
        bus.subscribe(msgs.Click, self._on_click)
        bus.subscribe(msgs.TrajectoryMsg, self._on_trajectory)

    def _on_event(self, ev: msgs.Event, key, recv_ns) -> None:
        with self.lock:
            self.log.event(ev.t, ev.kind.value, ev.gate, ev.detail)
        log.info("event t=%.2f %s gate=%s %s", ev.t, ev.kind.value, ev.gate, ev.detail)
        if ev.kind.value in TERMINAL:
            self.end_kind = ev.kind.value
            self.ended.set()

    def _on_state(self, st: msgs.State, key, recv_ns) -> None:
        with self.lock:
            self.log.sample(st.t, st.p, st.v)
            self.t_last = max(self.t_last, st.t)

    def _on_planner_log(self, pl: msgs.PlannerLog, key, recv_ns) -> None:
        with self.lock:
            self.planner_logs.append(pl)

    def _on_metrics(self, m: msgs.Metrics, key, recv_ns) -> None:
        with self.lock:
            for name, samples in m.latency_ms.items():
                for ms in samples:
                    self.log.latency(name, ms)
            for seq, t in m.applied:
                self.applied.setdefault(seq, t)
            for name, value in m.counters.items():
                self.log.counters[f"{m.service}.{name}"] = value

    def _on_click(self, c: msgs.Click, key, recv_ns) -> None:
        with self.lock:
            self.log.click({"t": c.t, "seq": c.seq, "u": c.u, "v": c.v, "source": c.source.value,
                            "frame_seq": c.frame_seq})

    def _on_trajectory(self, tr: msgs.TrajectoryMsg, key, recv_ns) -> None:
        with self.lock:
            self.trajectories += 1

    def finish(self) -> None:
        """Turn the planner logs into replan records (with the time the sim applied them)."""
        with self.lock:
            for pl in sorted(self.planner_logs, key=lambda p: (p.t, p.seq)):
                applied = None if pl.trajectory_seq is None else self.applied.get(pl.trajectory_seq)
                self.log.replan(pl.t, pl.reason, pl.status, pl.opt_ms, pl.iterations, pl.evaluations, pl.segment,
                                pl.costs, applied, None if pl.guidance is None else pl.guidance.tolist(), pl.message)
            self.log.count("trajectories_published", self.trajectories)


def _wait_port(port: int, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with socket.socket() as s:
            s.settimeout(0.2)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return True
        time.sleep(0.05)
    return False


def mean_speed(scenario) -> float | None:
    """Reference length / total time (m/s), the report's ``mean_speed_mps``."""
    try:
        from common.reference import build_reference

        ref = build_reference(scenario, scenario.total_time_s)
        return ref.length() / scenario.total_time_s
    except Exception as exc:  # the report still has everything else
        log.warning("could not compute the reference's mean speed: %s", exc)
        return None


def fly_processes(args) -> dict | None:
    """Fly one mission through the process deployment; returns the report (also written)."""
    from deploy.report import build_report, contact_extras, write_report

    scenario = load_scenario(args.scenario)
    if args.total_time is not None:
        scenario = scenario.with_total_time(args.total_time)
    rtf = args.rtf if args.rtf > 0 else 1.0
    timeout = args.timeout if args.timeout is not None else 3.0 * scenario.total_time_s / rtf + 120.0
    log_dir = args.logs or Path(args.report).with_suffix("").parent / f"{Path(args.report).stem}-logs"
    ns = f"fly{free_port() % 10000}"
    shutdown = Shutdown()
    group = ProcessGroup(log_dir, log_level="INFO")
    if args.connect:
        endpoint = args.connect
    else:
        port = free_port()
        endpoint = f"tcp/127.0.0.1:{port}"
    specs = service_specs(scenario=str(scenario.path), mode=args.mode, pilot=args.pilot, seed=args.seed,
                          total_time=args.total_time, rtf=args.rtf, router_listen=[endpoint], connect=[endpoint],
                          ns=ns, console_port=args.console_port, max_restarts=0,
                          sim_extra=["--exit-on-finish", *sum((["--set", s] for s in args.sim_set), [])],
                          planner_extra=sum((["--set", s] for s in getattr(args, "planner_set", None) or []), []),
                          operator_extra=[*sum((["--set", s] for s in getattr(args, "operator_set", None) or []), []),
                                          *sum((["--pilot-set", s] for s in getattr(args, "pilot_set", None) or []),
                                               [])],
                          with_router=not args.connect)
    by_name = {s.name: s for s in specs}
    writer = None
    codes: dict = {}
    started = time.monotonic()
    try:
        if "router" in by_name:
            group.start(by_name["router"])
            if not _wait_port(int(endpoint.rsplit(":", 1)[1]), 20.0):
                print(f"htp fly: the router did not open {endpoint}; see {group.log_path('router')}")
                return None
        bus = Bus.open(TransportConfig(mode="client", connect=(endpoint,), ns=ns), "fly")
        collector = Collector(bus)
        if args.record is not None:
            from common.recording import SessionWriter
            from deploy.record import Recorder

            exclude = tuple(args.record_exclude if args.record_exclude is not None else ["sim/fpv", "sim/depth"])
            writer = SessionWriter(args.record, {"ns": ns, "scenario": scenario.name, "mode": args.mode,
                                                 "pilot": args.pilot, "seed": str(args.seed),
                                                 "total_time_s": str(scenario.total_time_s),
                                                 "fpv_hfov_deg": str(fpv_hfov_of(args.sim_set)),
                                                 "excluded": ",".join(exclude)})
            Recorder(bus, writer, exclude)
        for name in ("mapper", "planner", "operator", "sim"):
            group.start(by_name[name])
        missing = wait_for_services(bus.session, ns, ["mapper", "planner", "operator", "sim"], 120.0, stop=shutdown)
        if missing:
            print(f"htp fly: {', '.join(sorted(missing))} did not come up; logs in {log_dir}/")
            for name in sorted(missing):
                print(f"--- {name} ---\n{group.tail(name)}")
            return None
        log.info("all services alive after %.1f s; flying", time.monotonic() - started)
        if args.pilot == "console":
            from deploy.up import _console_url

            print(f"htp fly: console at {_console_url(group, args.console_port)}", flush=True)
        deadline = time.monotonic() + timeout
        crashed = None
        while not collector.ended.wait(0.2):
            if shutdown.requested or time.monotonic() > deadline:
                break
            for name in group.poll():
                if name != "sim" or group.returncode("sim") != 0:
                    crashed = name
            if crashed:
                print(f"htp fly: {crashed} exited (code {group.returncode(crashed)}); log {group.log_path(crashed)}")
                print(group.tail(crashed))
                break
        if not collector.ended.is_set():
            log.warning("flight did not end (%s)", "interrupted" if shutdown.requested else
                        crashed and f"{crashed} exited" or f"wall timeout {timeout:.0f} s")
        # The sim ends by itself after a terminal event (--exit-on-finish, with a linger for
        # its last metrics); wait for that, then stop the others (they publish their final
        # metrics on the way out).
        sim_proc = group.procs["sim"].popen
        try:
            sim_proc.wait(timeout=10.0 if collector.ended.is_set() else 0.1)
        except Exception:
            pass
        time.sleep(0.2)
        codes = group.stop(["operator", "planner", "mapper", "sim"])
        time.sleep(0.3)   # final metrics published at shutdown
        bus.close()
        collector.finish()
    finally:
        if writer is not None:
            writer.close()
        group.stop()
    report = build_report(collector.log, scenario=scenario.name, mode=args.mode, pilot=args.pilot, seed=args.seed,
                          deployment="processes", total_time_s=scenario.total_time_s,
                          mean_speed_mps=mean_speed(scenario), gates_total=len(scenario.gates),
                          end_time_s=collector.t_last,
                          extras={"end": collector.end_kind, "wall_time_s": time.monotonic() - started,
                                  "rtf": args.rtf, "exit_codes": codes, "logs": str(log_dir),
                                  "recording": None if args.record is None else str(args.record),
                                  "latency_samples_ms": {k: [round(x, 3) for x in v]
                                                         for k, v in collector.log.latency_ms.items()},
                                  **contact_extras(collector.log, scenario)})
    write_report(report, args.report)
    return report


def print_summary(report: dict, path) -> None:
    """The short summary: gates, collisions, latencies, report path."""
    from deploy.report import summary_line

    print(summary_line(report))
    lat = report.get("latency_ms") or {}
    parts = []
    for name in ("click_to_reply", "depth_to_tile", "tile_to_planner", "replan_to_applied"):
        s = lat.get(name) or {}
        if s.get("p50") is not None:
            parts.append(f"{name} p50 {s['p50']:.1f} / p95 {s['p95']:.1f} / p99 {s['p99']:.1f} ms (n={s.get('n', 0)})")
        else:
            parts.append(f"{name} n/a")
    print("latency: " + "; ".join(parts))
    contacts = [c for c in report.get("contacts") or [] if c.get("overlap_m") is not None]
    if contacts:
        print("contacts: " + "; ".join(
            f"t={c['t']:.2f} s overlap {c['overlap_m']:.2f} m{' (centre inside)' if c['deepest_m'] < 0 else ''}"
            for c in contacts) + "  (htp explain on a --record session says why)")
    print(f"report: {path}")
