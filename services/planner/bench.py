"""``htp bench planner [--json PATH]``: a fixed suite of replan cases on the changed soccer
field, both modes in one run, printed as a table.

Cases (all on the reference built from the prior map, EDF = ground truth of the changed
world's gates and obstacles, computed from the simulator's meshes):

* ``obstacle:*`` -- an obstacle placed on the reference (the pole at gate 3, the box
  between gates 4 and 5).  HTP gets a guidance point beside the obstacle (where a pilot
  would click), Non-HG none.
* ``gate:*`` -- a moved gate with guidance at its new centre: gate 8 (the reference now
  runs into its side bar, paper Fig. 6) and gate 9 (the reference misses it).
* ``followup:*`` -- guidance without obstacle, the paper's simplified case (VI-E): the
  vehicle is already on a trajectory a previous guided replan bent towards the moved
  gate; the next click continues to the gate.  Non-HG, from the same trajectory, only
  has the reference to return to.
* ``onpath:*`` -- the most common click in flight: the synthetic pilot clicks the centre of
  every next gate at 1-3 Hz, also of the unchanged ones the trajectory already passes
  (gates 2 and 10).  The guidance then lies within the box's reach; Non-HG has nothing to
  do (and in flight would not replan).  Not in the *guided* ratios (they compare replans
  where the guidance asks for a change), reported in the table and in *all*.

Every case is run at several lead times before the event.  Guidance points are made as
in flight (services.operator.guidance with the operator's defaults): the synthetic pilot
decides on a frame a reaction delay old (``REACTION_S``, the middle of its 0.3-0.6 s),
its ray from that frame's camera through the target is cut ``speed * t_pred`` (floored at
``min_depth``) from where the camera is when the click lands.  Both modes solve the same
problem (same horizon, start policy, box, tolerances), Non-HG without L_hg.  ``opt_ms`` is
the wall time of the whole replan call, ``solve_ms`` its NLopt part; ``it`` is NLopt's
evaluation count (the paper's iterations, see services.planner.optimizer), ``steps`` the
evaluations that improved the best value.  The *guided* ratios compare the two modes on the
cases where HTP has a guidance point that Non-HG lacks (``gate`` and ``followup``); the
*guided, colliding* ratios on those of them whose current trajectory runs into an obstacle
ahead -- the only ones where the baseline would replan at all in flight (it is triggered by
a collision ahead; elsewhere it keeps its trajectory and its rows here measure MMA
confirming a start point that is already optimal).
"""
from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import os
import platform
import time
from dataclasses import dataclass, replace

import numpy as np

from common.reference import build_reference
from common.scenario import load_scenario
from services.operator.config import GuidanceConfig
from services.operator.guidance import guidance_depth
from services.planner.config import PlannerConfig
from services.planner.optimizer import Algorithm, ReplanConfig, replan

LEADS_S = (1.2, 1.6, 2.0)       # s before an obstacle the replan starts from
GATE_LEADS_S = (1.5, 2.0, 2.5)  # s before a moved gate (a pilot sees a gate from farther)
FIELD_HALF = np.array([7.0, 7.0, 2.5])  # m, half-size of each case's local EDF box (z: whole height)
REACTION_S = 0.45               # s, frame seen -> click landed (middle of PilotConfig.reaction_delay_s)


@dataclass(frozen=True)
class Case:
    name: str
    kind: str                 # obstacle | gate | followup
    t_now: float
    guidance: np.ndarray
    field_key: str
    start: object = None      # current trajectory (None: the reference)
    collides: bool = False    # the current trajectory comes within epsilon of an obstacle ahead


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", metavar="PATH", help="write the summary as JSON here")
    parser.add_argument("--scenario", default="soccer_field_changed", help="course (default: soccer_field_changed)")
    parser.add_argument("--total-time", type=float, default=None, help="mission time T, s (default: the scenario's)")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per case and mode (default 5)")
    parser.add_argument("--algorithm", choices=[a.value for a in Algorithm], default="mma",
                        help="NLopt algorithm (default mma, the paper's)")
    parser.add_argument("--refinement", type=int, default=PlannerConfig().knot_refinement,
                        help="planner knot refinement of the reference grid (default: PlannerConfig's)")


def _time_of_closest(traj, point) -> float:
    t = np.linspace(traj.t0, traj.t_end, 40001)
    return float(t[np.argmin(np.linalg.norm(traj(t) - point, axis=1))])


def _lateral(traj, t) -> np.ndarray:
    v = traj(t, 1)
    return np.array([-v[1], v[0], 0.0]) / max(np.linalg.norm(v[:2]), 1e-9)


def build_fields(scenario, centers: dict[str, np.ndarray], resolution: float = 0.05, d_max: float = 1.0) -> dict:
    """Ground-truth EDF (TiledEdf.from_meshes of the world's gates and obstacles, floor
    excluded: the flight stays above 1 m) in a box around each named centre."""
    from common.edf import TiledEdf
    from services.sim.world import ObjectKind, build_world_meshes

    meshes = [o.mesh for o in build_world_meshes(scenario) if o.kind is not ObjectKind.FLOOR]
    fields = {}
    for key, c in centers.items():
        lo = np.maximum(c - FIELD_HALF, 0.0)
        hi = np.minimum(c + FIELD_HALF, scenario.world_size)
        lo[2], hi[2] = 0.0, scenario.world_size[2]
        fields[key] = TiledEdf.from_meshes(meshes, (lo, hi), resolution=resolution, d_max=d_max)
    return fields


def click_guidance(traj, t_now: float, target: np.ndarray, guidance: GuidanceConfig = GuidanceConfig(),
                   reaction_s: float = REACTION_S) -> np.ndarray:
    """The guidance point (3,) m a click on ``target`` landing at ``t_now`` gives, as the
    operator makes it (services.operator.guidance.click_to_guidance, DESIGN.md): the pilot
    saw the frame at ``t_now - reaction_s``; the ray from that frame's camera (at the body
    origin) through the target is cut at depth ``clip(speed * t_pred, min_depth, max_depth)``
    from the camera's position at ``t_now`` (speed at ``t_now``)."""
    p = traj(max(t_now - reaction_s, traj.t0))
    c = traj(t_now)
    ray = (target - p) / np.linalg.norm(target - p)
    depth = guidance_depth(float(np.linalg.norm(traj(t_now, 1))), guidance.t_pred, guidance.min_depth,
                           guidance.max_depth)
    if not guidance.from_current_position:
        return p + depth * ray
    b = float(ray @ (p - c))
    disc = b * b - (float((p - c) @ (p - c)) - depth * depth)
    s_cut = -b + math.sqrt(disc) if disc >= 0 else depth
    return p + max(s_cut, 0.0) * ray


def _collides_ahead(traj, field, t_now: float, config: ReplanConfig) -> bool:
    """Whether ``traj`` comes within ``epsilon`` of an obstacle in the replan's look-ahead."""
    t = np.linspace(t_now, min(t_now + config.lookahead_s, traj.t_end), 400)
    return bool(np.min(field.query(traj(t))[0]) < config.epsilon)


def make_cases(scenario, reference, config: ReplanConfig):
    """The fixed suite: (cases, fields)."""
    prior = scenario.prior()
    centers = {}
    cases = []
    tt = np.linspace(reference.t0, reference.t_end, 40001)
    obstacles = {"gate3_pole": scenario.obstacles[0], "gates4_5_box": scenario.obstacles[1]}
    for key, ob in obstacles.items():
        t_ev = float(tt[np.argmin(np.linalg.norm(reference(tt)[:, :2] - ob.center[:2], axis=1))])
        half_width = ob.radius if ob.kind == "cylinder" else 0.5 * math.hypot(ob.size[0], ob.size[1])
        # the pilot clicks just beside the obstacle
        beside = np.array([ob.center[0], ob.center[1], reference(t_ev)[2]]) + (half_width + 0.8) * _lateral(reference, t_ev)
        centers[key] = reference(t_ev)
        for lead in LEADS_S:
            t_now = t_ev - lead
            cases.append(Case(f"obstacle:{key}@{lead:.1f}s", "obstacle", t_now,
                              click_guidance(reference, t_now, beside), key))
    gates = {}
    for i in (7, 8):  # gates 8 and 9 (0-based 7, 8): moved in the changed map
        gate = scenario.gates[i]
        gates[gate.name] = (gate, _time_of_closest(reference, prior.gates[i].center))
        centers[gate.name] = gate.center
    for key, (gate, t_ev) in gates.items():
        for lead in GATE_LEADS_S:
            t_now = t_ev - lead
            cases.append(Case(f"gate:{key}@{lead:.1f}s", "gate", t_now, click_guidance(reference, t_now, gate.center),
                              key))
    for i in (1, 9):  # gates 2 and 10: unchanged, the reference runs through their centres
        gate = scenario.gates[i]
        t_ev = _time_of_closest(reference, gate.center)
        centers[gate.name] = gate.center
        for lead in GATE_LEADS_S:
            t_now = t_ev - lead
            cases.append(Case(f"onpath:{gate.name}@{lead:.1f}s", "onpath", t_now,
                              click_guidance(reference, t_now, gate.center), gate.name))
    fields = build_fields(scenario, centers)
    # follow-ups: a first guided replan 0.4 s earlier, from which both modes continue
    for key, (gate, t_ev) in gates.items():
        for lead in GATE_LEADS_S:
            t_now = t_ev - lead
            t_first = t_now - 0.4
            first = replan(reference, reference, fields[key], t_first, "htp",
                           click_guidance(reference, t_first, gate.center), config)
            if not first.ok:
                continue
            cases.append(Case(f"followup:{key}@{lead:.1f}s", "followup", t_now,
                              click_guidance(first.trajectory, t_now, gate.center), key, first.trajectory))
    cases = [replace(c, collides=_collides_ahead(reference if c.start is None else c.start, fields[c.field_key],
                                                 c.t_now, config)) for c in cases]
    return cases, fields


def _run_case(case: Case, reference, fields, mode: str, config: ReplanConfig, repeats: int):
    start = reference if case.start is None else case.start
    guidance = case.guidance
    times, solve, cpu = [], [], []
    res = None
    for _ in range(repeats):
        c0 = time.thread_time()
        res = replan(start, reference, fields[case.field_key], case.t_now, mode, guidance, config)
        cpu.append((time.thread_time() - c0) * 1e3)
        times.append(res.opt_ms)
        solve.append(res.solve_ms)
    hg_dist = None
    if res.t_guidance is not None:
        hg_dist = float(np.linalg.norm(res.trajectory(res.t_guidance) - guidance))
    return {"case": case.name, "kind": case.kind, "mode": mode, "status": res.status.value, "collides": case.collides,
            "iterations": res.iterations, "evaluations": res.evaluations, "attempts": res.attempts,
            "improving_steps": res.improving_steps,
            "opt_ms_median": float(np.median(times)), "opt_ms_min": float(np.min(times)),
            "solve_ms_median": float(np.median(solve)), "cpu_ms_median": float(np.median(cpu)), "cpu": cpu, "free_points": res.segment[1] - res.segment[0] + 1,
            "clearance_m": res.min_clearance, "guidance_miss_m": hg_dist, "times": times, "solve": solve}


def _summary(rows, mode: str, kinds=None, colliding_only: bool = False) -> dict:
    sel = [r for r in rows if r["mode"] == mode and (kinds is None or r["kind"] in kinds)
           and (r["collides"] or not colliding_only)]
    all_times = np.concatenate([r["times"] for r in sel]) if sel else np.array([np.nan])
    all_cpu = np.concatenate([r["cpu"] for r in sel]) if sel else np.array([np.nan])
    all_solve = np.concatenate([r["solve"] for r in sel]) if sel else np.array([np.nan])
    return {"opt_ms_median": float(np.median(all_times)), "opt_ms_p95": float(np.percentile(all_times, 95)),
            "cpu_ms_median": float(np.median(all_cpu)), "cpu_ms_p95": float(np.percentile(all_cpu, 95)),
            "solve_ms_median": float(np.median(all_solve)),
            "iterations_mean": float(np.mean([r["iterations"] for r in sel])) if sel else float("nan"),
            "improving_steps_mean": float(np.mean([r["improving_steps"] for r in sel])) if sel else float("nan"),
            "evaluations_mean": float(np.mean([r["evaluations"] for r in sel])) if sel else float("nan"),
            "ok_rate": float(np.mean([r["status"] == "ok" for r in sel])) if sel else float("nan"),
            "cases": len(sel)}


def _ratios(h: dict, n: dict) -> dict:
    return {"htp": h, "non_hg": n, "time_ratio": h["opt_ms_median"] / n["opt_ms_median"],
            "cpu_time_ratio": h["cpu_ms_median"] / n["cpu_ms_median"],
            "solve_time_ratio": h["solve_ms_median"] / n["solve_ms_median"],
            "iteration_ratio": h["iterations_mean"] / n["iterations_mean"],
            "improving_step_ratio": h["improving_steps_mean"] / n["improving_steps_mean"],
            "evaluation_ratio": h["evaluations_mean"] / n["evaluations_mean"]}


def run(args) -> int:
    scenario = load_scenario(args.scenario)
    if args.total_time is not None:
        scenario = scenario.with_total_time(args.total_time)
    pconf = PlannerConfig(knot_refinement=args.refinement).for_scenario(scenario)
    config = replace(pconf.replan, algorithm=Algorithm(args.algorithm))
    reference = build_reference(scenario, None, pconf.reference).refine(pconf.knot_refinement)
    t_build = time.perf_counter()
    cases, fields = make_cases(scenario, reference, config)
    build_s = time.perf_counter() - t_build
    # warm-up: load the compiled kernels and fill the window caches outside the timing
    for case in cases[:2]:
        for mode in ("htp", "non_hg"):
            _run_case(case, reference, fields, mode, config, 1)
    rows = []
    for case in cases:
        for mode in ("htp", "non_hg"):
            rows.append(_run_case(case, reference, fields, mode, config, max(1, args.repeats)))
    guided = ("gate", "followup")
    summary = {"htp": _summary(rows, "htp"), "non_hg": _summary(rows, "non_hg")}
    g_htp, g_non = _summary(rows, "htp", guided), _summary(rows, "non_hg", guided)
    summary["guided"] = _ratios(g_htp, g_non)
    summary["guided_colliding"] = _ratios(_summary(rows, "htp", guided, True), _summary(rows, "non_hg", guided, True))
    summary["onpath"] = _ratios(_summary(rows, "htp", ("onpath",)), _summary(rows, "non_hg", ("onpath",)))
    summary["all_time_ratio"] = summary["htp"]["opt_ms_median"] / summary["non_hg"]["opt_ms_median"]
    summary["all_iteration_ratio"] = summary["htp"]["iterations_mean"] / summary["non_hg"]["iterations_mean"]
    summary["setup"] = {"scenario": scenario.name, "total_time_s": scenario.total_time_s,
                        "algorithm": config.algorithm.value, "knot_refinement": pconf.knot_refinement,
                        "reference_segments": reference.n_segments // pconf.knot_refinement,
                        "dt_s": reference.dt, "repeats": args.repeats, "cases": len(cases),
                        "field_build_s": build_s}
    summary["machine"] = {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
                          "cpus": os.cpu_count(), "python": platform.python_version(),
                          "loadavg": os.getloadavg() if hasattr(os, "getloadavg") else None}
    summary["date"] = _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")
    summary["rows"] = [{k: v for k, v in r.items() if k not in ("times", "cpu", "solve")} for r in rows]
    _print(rows, summary)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(summary, fh, indent=2)
    return 0


def _print(rows, summary) -> None:
    print(f"htp bench planner  {summary['setup']['scenario']}  T={summary['setup']['total_time_s']:g}s  "
          f"{summary['setup']['algorithm']}  dt={summary['setup']['dt_s']:.3f}s  repeats={summary['setup']['repeats']}")
    head = f"{'case':30s} {'mode':7s} {'status':10s} {'col':>3s} {'it':>4s} {'steps':>5s} {'free':>4s} {'ms med':>8s} " \
           f"{'solve ms':>8s} {'cpu ms':>8s} {'clear m':>8s} {'hg miss':>8s}"
    print(head)
    print("-" * len(head))
    for r in rows:
        miss = "" if r["guidance_miss_m"] is None or r["mode"] == "non_hg" else f"{r['guidance_miss_m']:.2f}"
        print(f"{r['case']:30s} {r['mode']:7s} {r['status']:10s} {'yes' if r['collides'] else 'no':>3s} "
              f"{r['iterations']:4d} {r['improving_steps']:5d} {r['free_points']:4d} {r['opt_ms_median']:8.2f} "
              f"{r['solve_ms_median']:8.2f} {r['cpu_ms_median']:8.2f} {r['clearance_m']:8.3f} {miss:>8s}")
    print("(col: the current trajectory runs into an obstacle ahead; it: NLopt evaluations = the paper's "
          "iterations; steps: evaluations that improved the best value)")
    print()
    print(f"{'':26s} {'cases':>5s} {'ms median':>10s} {'ms p95':>8s} {'cpu med':>8s} {'cpu p95':>8s} {'solve med':>9s} "
          f"{'it mean':>8s} {'steps':>6s} {'ok':>5s}")
    groups = (("all", summary["htp"], summary["non_hg"]),
              ("guided", summary["guided"]["htp"], summary["guided"]["non_hg"]),
              ("guided, colliding", summary["guided_colliding"]["htp"], summary["guided_colliding"]["non_hg"]),
              ("on-path clicks", summary["onpath"]["htp"], summary["onpath"]["non_hg"]))
    for name, h, n in groups:
        for mode, s in (("htp", h), ("non_hg", n)):
            print(f"{mode + ' (' + name + ')':26s} {s['cases']:5d} {s['opt_ms_median']:10.2f} {s['opt_ms_p95']:8.2f} "
                  f"{s['cpu_ms_median']:8.2f} {s['cpu_ms_p95']:8.2f} {s['solve_ms_median']:9.2f} "
                  f"{s['iterations_mean']:8.1f} {s['improving_steps_mean']:6.1f} {s['ok_rate']:5.2f}")
    load = summary["machine"]["loadavg"]
    if load:
        print(f"load average during the run: {load[0]:.1f} on {summary['machine']['cpus']} CPUs "
              "(wall times include waiting for a CPU; 'cpu' columns are this thread's CPU time)")
    for label, key in (("guided", "guided"), ("guided, colliding", "guided_colliding"), ("on-path clicks", "onpath")):
        g = summary[key]
        print(f"{label} htp/non_hg: time ratio {g['time_ratio']:.2f} (cpu {g['cpu_time_ratio']:.2f}, NLopt part "
              f"{g['solve_time_ratio']:.2f}; target <= 0.45), iteration ratio {g['iteration_ratio']:.2f} "
              f"(target <= 0.5), improving-step ratio {g['improving_step_ratio']:.2f}")
    print(f"all cases htp/non_hg: time ratio {summary['all_time_ratio']:.2f}, iteration ratio "
          f"{summary['all_iteration_ratio']:.2f}")
