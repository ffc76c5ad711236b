"""``htp demo [--out DIR]``: offline planning demo, no services.

Builds the reference through the prior soccer-field gates, maps the changed world near
the pole that now stands on the reference at gate 3 (ground-truth EDF from the
simulator's meshes), replans one segment around it in both modes -- HTP with a click
beside the pole, Non-HG without -- prints the solver figures and writes a top-view plot
(``DIR/demo.png``; paper Fig. 3b legend: reference red, replanned yellow, guidance pink,
re-optimized control points green, reference control points black).
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="out/demo", help="output directory (default: out/demo)")
    parser.add_argument("--scenario", default="soccer_field_changed", help="course (default: soccer_field_changed)")
    parser.add_argument("--total-time", type=float, default=None, help="mission time T, s (default: the scenario's)")
    parser.add_argument("--lead", type=float, default=1.6, help="s before the obstacle the replan starts (default 1.6)")


def run(args) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from common.reference import build_reference, gate_crossings
    from common.scenario import load_scenario
    from services.planner.bench import _lateral, build_fields, click_guidance
    from services.planner.config import PlannerConfig
    from services.planner.optimizer import replan

    scenario = load_scenario(args.scenario)
    if args.total_time is not None:
        scenario = scenario.with_total_time(args.total_time)
    if not scenario.obstacles:
        print(f"{scenario.name} has no obstacle to avoid; use a changed course")
        return 2
    config = PlannerConfig().for_scenario(scenario)
    coarse = build_reference(scenario, None, config.reference)
    reference = coarse.refine(config.knot_refinement)
    prior = scenario.prior()
    print(f"reference: {prior.name} gates, T = {scenario.total_time_s:g} s, length {coarse.length():.1f} m, "
          f"{coarse.n_segments} segments of {coarse.length() / coarse.n_segments:.2f} m "
          f"(planner grid: dt = {reference.dt:.3f} s)")
    passed = sum(c.passes(0.3, g) for g, c in zip(prior.gates, gate_crossings(reference, prior.gates)))
    print(f"reference passes {passed}/{len(prior.gates)} prior gates through their openings")

    ob = scenario.obstacles[0]
    t = np.linspace(reference.t0, reference.t_end, 40001)
    t_ob = float(t[np.argmin(np.linalg.norm(reference(t)[:, :2] - ob.center[:2], axis=1))])
    field = build_fields(scenario, {"demo": reference(t_ob)})["demo"]
    half = ob.radius if ob.kind == "cylinder" else 0.5 * math.hypot(*ob.size[:2])
    beside = np.array([ob.center[0], ob.center[1], reference(t_ob)[2]]) + (half + 0.8) * _lateral(reference, t_ob)
    t_now = t_ob - args.lead
    guidance = click_guidance(reference, t_now, beside)
    d_ref, _ = field.query(reference(np.linspace(t_ob - 1.0, t_ob + 1.0, 400)))
    print(f"obstacle {ob.kind} at {np.round(ob.center[:2], 2).tolist()}: the reference comes within "
          f"{d_ref.min():.3f} m of it at t = {t_ob:.2f} s (epsilon {config.replan.epsilon} m)")
    print(f"replan from t = {t_now:.2f} s; guidance (click beside the obstacle) at {np.round(guidance, 2).tolist()}")

    results = {}
    for mode in ("htp", "non_hg"):
        replan(reference, reference, field, t_now, mode, guidance, config.replan)  # load kernels, fill caches
        res = replan(reference, reference, field, t_now, mode, guidance, config.replan)
        results[mode] = res
        miss = np.linalg.norm(res.trajectory(res.t_guidance) - guidance) if res.t_guidance is not None else math.nan
        costs = ", ".join(f"{k} {v:.3g}" for k, v in res.costs.items())
        print(f"{mode:7s} {res.status.value:10s} iterations {res.iterations:3d}  evaluations {res.evaluations:3d}  "
              f"opt {res.opt_ms:6.2f} ms (solver {res.solve_ms:5.2f} ms)  free ctrl {res.segment[0]}..{res.segment[1]}  "
              f"clearance {res.min_clearance:.3f} m" + (f"  guidance miss {miss:.2f} m" if mode == "htp" else ""))
        print(f"        costs: {costs}")

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, 2, figsize=(15, 6.5), gridspec_kw={"width_ratios": [1.3, 1]})
    tt = np.linspace(reference.t0, reference.t_end, 4000)
    for ax, zoom in zip(axes, (False, True)):
        ax.plot(*reference(tt)[:, :2].T, color="tab:red", lw=1.5, label="reference")
        for g in scenario.gates:
            a, b = g.center[:2] + 1.0 * g.lateral[:2], g.center[:2] - 1.0 * g.lateral[:2]
            ax.plot([a[0], b[0]], [a[1], b[1]], color="0.3", lw=3)
        for o in scenario.obstacles:
            if o.kind == "cylinder":
                ax.add_patch(plt.Circle(o.center[:2], o.radius, color="0.45"))
            else:
                ax.add_patch(plt.Rectangle(o.center[:2] - np.array(o.size[:2]) / 2, o.size[0], o.size[1],
                                           angle=math.degrees(o.yaw), rotation_point="center", color="0.45"))
        for mode, style in (("htp", dict(color="gold", lw=2.2)), ("non_hg", dict(color="tab:blue", lw=1.4, ls="--"))):
            res = results[mode]
            t_a, t_b = res.t_start, min(res.t_end + 3 * reference.dt, reference.t_end)
            span = np.linspace(t_a, t_b, 600)
            ax.plot(*res.trajectory(span)[:, :2].T, label=f"replanned ({mode}, {res.status.value})", **style)
        res = results["htp"]
        a, b = res.segment
        near = slice(max(a - 6, 0), min(b + 7, reference.n_ctrl))
        ax.scatter(*reference.ctrl[near, :2].T, s=14, color="black", zorder=3, label="reference control points")
        ax.scatter(*res.trajectory.ctrl[a:b + 1, :2].T, s=30, color="limegreen", edgecolor="darkgreen", zorder=4,
                   label="re-optimized control points")
        ax.scatter(*guidance[:2], s=90, color="hotpink", marker="X", zorder=5, label="guidance point")
        ax.scatter(*reference(t_now)[:2], s=40, color="tab:red", marker="o", zorder=5, label="replan request")
        ax.set_aspect("equal")
        ax.set_xlabel("x (m, east)")
        ax.set_ylabel("y (m, north)")
        if zoom:
            c = reference(t_ob)[:2]
            ax.set_xlim(c[0] - 6, c[0] + 6)
            ax.set_ylim(c[1] - 4, c[1] + 4)
            ax.set_title(f"replan around the obstacle (t = {t_now:.2f} s)")
            ax.legend(loc="lower left", fontsize=7)
        else:
            ax.set_xlim(0, scenario.world_size[0])
            ax.set_ylim(0, scenario.world_size[1])
            ax.set_title(f"{scenario.name}: reference through the prior gates, T = {scenario.total_time_s:g} s")
    fig.tight_layout()
    png = out / "demo.png"
    fig.savefig(png, dpi=120)
    plt.close(fig)
    print(f"plot: {png}")
    return 0 if all(r.ok for r in results.values()) else 1
