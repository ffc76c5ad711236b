"""``htp replay PATH``: replay a recorded session (an MCAP file from ``htp record`` or
``htp fly --record``).

Closed loop (default): fly the session's scenario again through the process deployment
with the recorded clicks re-issued at their sim times (``htp fly --pilot replay:PATH``);
the live system reacts to them, so the flight may differ from the recorded one.

``--offline``: no processes.  Re-run every recorded replan request against a local
PlannerCore rebuilt from the recording (the state, EDF tiles and trajectory in effect when
the request was made) and compare with the recorded reply: status, optimized segment and
the largest distance between the recorded and the re-planned trajectories.  Prints a
table and exits non-zero when a status differs or a trajectory deviates by more than
``--tolerance`` m (a regression check for the planner).
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common import messages as msgs
from common.recording import read_metadata, read_session
from common.settings import parse_assignment

log = logging.getLogger("htp.replay")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("path", type=Path, help="recorded session (.mcap)")
    parser.add_argument("--offline", action="store_true",
                        help="re-run the recorded replan requests against a local planner and compare")
    parser.add_argument("--scenario", default=None, help="scenario (default: the one named in the recording)")
    parser.add_argument("--mode", choices=("htp", "non_hg"), default=None, help="default: the recorded mode")
    parser.add_argument("--seed", type=int, default=None, help="sim seed (default: the recording's)")
    parser.add_argument("--total-time", type=float, default=None, help="mission time, s (default: the recording's)")
    parser.add_argument("--report", type=Path, default=Path("out/replay.json"), help="flight report / comparison JSON")
    parser.add_argument("--rtf", type=float, default=1.0, help="sim real-time factor (default 1)")
    parser.add_argument("--timeout", type=float, default=None, help="wall-clock limit, s (default: 3 x total time / rtf + 120)")
    parser.add_argument("--planner-set", action="append", default=[], metavar="FIELD=VALUE",
                        help="replay against a planner variant: PlannerConfig override (repeatable; dotted for "
                             "nested fields), e.g. --planner-set replan.hg_time=arrival")
    parser.add_argument("--sim-set", action="append", default=[], metavar="FIELD=VALUE",
                        help="SimConfig override for the closed-loop flight (repeatable); by default the FPV "
                             "lens is the recording's (fpv_hfov_deg in its metadata)")
    parser.add_argument("--tolerance", type=float, default=0.1,
                        help="--offline: largest accepted trajectory deviation, m")


def _scenario_of(args, meta: dict) -> str:
    if args.scenario:
        return args.scenario
    name = meta.get("scenario_path") or meta.get("scenario")
    if not name:
        raise SystemExit(f"{args.path}: the recording names no scenario; pass --scenario")
    return name


def run(args) -> int:
    from deploy.fly import check_settings

    check_settings(args)
    meta = read_metadata(args.path)
    if args.offline:
        return run_offline(args, meta)
    from deploy import fly

    total = args.total_time if args.total_time is not None else (
        float(meta["total_time_s"]) if meta.get("total_time_s") else None)
    sim_set = list(getattr(args, "sim_set", None) or [])
    lens = fly.recorded_lens(meta.get("fpv_hfov_deg"))
    if lens is not None and not any(parse_assignment(s)[0] == "fpv_hfov_deg" for s in sim_set):
        # the clicks' (u, v) are directions with the camera they were made on: fly that one
        sim_set.insert(0, f"fpv_hfov_deg={lens:g}")
    elif note := fly.lens_note(meta.get("fpv_hfov_deg"), sim_set):
        print(f"htp replay: warning: {note}", file=sys.stderr)
    fly_args = argparse.Namespace(
        scenario=_scenario_of(args, meta), mode=args.mode or meta.get("mode", "htp"),
        pilot=f"replay:{args.path}", total_time=total,
        seed=args.seed if args.seed is not None else int(meta.get("seed", 0)), lockstep=False,
        report=args.report, rtf=args.rtf, timeout=args.timeout, logs=None, record=None, record_exclude=None,
        connect=None, console_port=0, sim_set=sim_set, planner_set=list(getattr(args, "planner_set", None) or []))
    report = fly.fly_processes(fly_args)
    if report is None:
        return 1
    fly.print_summary(report, args.report)
    return 0 if report.get("finished") else 3


@dataclass(frozen=True)
class Comparison:
    """One recorded request re-run offline."""

    seq: int
    t: float | None
    recorded_status: str
    replayed_status: str
    recorded_segment: tuple | None
    replayed_segment: tuple | None
    max_deviation_m: float | None
    recorded_opt_ms: float
    replayed_opt_ms: float

    @property
    def same_status(self) -> bool:
        return self.recorded_status == self.replayed_status

    @property
    def compared(self) -> bool:
        """False for a request the recorded planner answered ``busy``: that says it was
        occupied (another replan, a brake), not what it would plan -- nothing to compare."""
        return self.recorded_status != "busy"


def trajectory_deviation(a, b, samples: int = 400) -> float:
    """Largest distance (m) between two trajectories over their common time span."""
    t0, t1 = max(a.t0, b.t0), min(a.t_end, b.t_end)
    if t1 <= t0:
        return math.inf
    t = np.linspace(t0, t1, samples)
    return float(np.max(np.linalg.norm(a(t) - b(t), axis=1)))


def offline_comparisons(path: Path, core_factory) -> list[Comparison]:
    """Re-run each recorded request (``operator/request``, answered on ``operator/reply``)
    against ``core_factory()`` fed with the recorded state, tiles and trajectory in effect."""
    from common.edf import TiledEdf

    core = core_factory()
    edf = TiledEdf()
    replies: dict[int, msgs.ReplanReply] = {}
    requests: list[tuple[msgs.ReplanRequest, msgs.State | None, list, object]] = []
    state, tiles, traj = None, [], None
    events = []
    for rec in read_session(path):
        suffix = rec.suffix()
        try:
            if suffix == msgs.OPERATOR_REPLY_KEY:
                rep = msgs.decode(msgs.ReplanReply, rec.payload)
                replies[rep.seq] = rep
            elif suffix == msgs.OPERATOR_REQUEST_KEY:
                events.append(("request", msgs.decode(msgs.ReplanRequest, rec.payload)))
            elif suffix == msgs.State.KEY:
                events.append(("state", msgs.decode(msgs.State, rec.payload)))
            elif suffix.startswith("map/edf/"):
                events.append(("tile", msgs.decode(msgs.EdfTile, rec.payload)))
            elif suffix == msgs.TrajectoryMsg.KEY:
                events.append(("trajectory", msgs.decode(msgs.TrajectoryMsg, rec.payload)))
        except msgs.DecodeError as exc:
            log.warning("skipping a bad recorded %s: %s", suffix, exc)
    out = []
    for kind, msg in events:
        if kind == "state":
            state = msg
        elif kind == "tile":
            edf.apply(msg.to_edf_wire())
            if core.edf is not edf:
                core.set_edf(edf)
        elif kind == "trajectory":
            traj = msg.trajectory
        elif kind == "request":
            recorded = replies.get(msg.seq)
            if recorded is None:
                continue
            if recorded.status.value == "busy":
                out.append(Comparison(msg.seq, None if state is None else state.t, "busy", "-", None, None, None,
                                      recorded.opt_ms, 0.0))
                continue
            if state is not None:
                core.set_state(state.t, state.p, state.v)
            if traj is not None:
                if core.shares_reference_grid(traj):
                    core.set_trajectory(traj)
                else:   # the planner re-timed (a resume after a brake): its reference moved too
                    core.adopt_retimed(traj)
            # the recorded start time makes the re-run independent of this machine's timing
            t_request = recorded.t_start if recorded.t_start is not None else msg.t
            result = core.handle_replan(msg.mode.value, msg.guidance, t_request,
                                        guidance_origin=msg.guidance_origin)
            status = str(getattr(result.status, "value", result.status))
            dev = None
            if status == "ok" and recorded.trajectory is not None and result.trajectory is not None:
                dev = trajectory_deviation(recorded.trajectory, result.trajectory)
            out.append(Comparison(msg.seq, None if state is None else state.t, recorded.status.value, status,
                                  recorded.segment, None if result.segment is None else tuple(result.segment),
                                  dev, recorded.opt_ms, float(result.opt_ms)))
    return out


def offline_core(scenario, mode: str = "htp", planner_settings=()):
    """A PlannerCore for re-running recorded requests: warmed up, and with no start-time
    margin of its own (the recorded start time is passed in), so the re-run does not depend
    on how fast this machine optimizes.  ``planner_settings``: "FIELD=VALUE" overrides (a
    planner variant to compare against the recording)."""
    from dataclasses import replace

    from common.settings import apply_settings
    from services.planner.config import PlannerConfig
    from services.planner.core import PlannerCore

    config = apply_settings(PlannerConfig(mode=mode), planner_settings)
    core = PlannerCore(scenario, replace(config, min_latency_s=0.0, latency_safety=1e-9).without_time_budgets())
    core.warm_up()
    return core


def run_offline(args, meta: dict) -> int:
    from common.scenario import load_scenario

    scenario = load_scenario(_scenario_of(args, meta))
    total = args.total_time if args.total_time is not None else (
        float(meta["total_time_s"]) if meta.get("total_time_s") else None)
    if total is not None:
        scenario = scenario.with_total_time(total)
    def factory():
        return offline_core(scenario, args.mode or meta.get("mode", "htp"), getattr(args, "planner_set", None) or ())

    rows = offline_comparisons(args.path, factory)
    if not rows:
        print(f"htp replay --offline: {args.path} holds no replan request with its reply (operator/request, "
              "operator/reply): record a process flight (htp fly --record); a lockstep session has none",
              file=sys.stderr)
    bad = [r for r in rows if r.compared and (not r.same_status or (r.max_deviation_m is not None
                                                                      and r.max_deviation_m > args.tolerance))]
    compared = sum(r.compared for r in rows)
    print(f"{'seq':>4} {'t':>7} {'recorded':>10} {'replayed':>10} {'dev m':>8} {'rec ms':>8} {'new ms':>8}")
    for r in rows:
        dev = "-" if r.max_deviation_m is None else f"{r.max_deviation_m:.3f}"
        t = "-" if r.t is None else f"{r.t:.2f}"
        print(f"{r.seq:>4} {t:>7} {r.recorded_status:>10} {r.replayed_status:>10} {dev:>8} "
              f"{r.recorded_opt_ms:>8.1f} {r.replayed_opt_ms:>8.1f}")
    print(f"{compared} requests re-run, {compared - len(bad)} agree, {len(bad)} differ "
          f"(tolerance {args.tolerance} m); {len(rows) - compared} recorded 'busy' not compared")
    args.report.parent.mkdir(parents=True, exist_ok=True)
    args.report.write_text(json.dumps({"session": str(args.path), "requests": compared, "differ": len(bad),
                                       "busy_not_compared": len(rows) - compared,
                                       "tolerance_m": args.tolerance,
                                       "rows": [r.__dict__ for r in rows]}, indent=1, default=str) + "\n")
    return 0 if not bad and compared else (1 if bad else 2)
