"""``htp bench paper``: the paper's evaluation (section VI) in one command.

HTP (synthetic pilot) against Non-HG (no clicks) on ``soccer_field_changed`` at total
times T = 40, 35, 30, 25 s (3.75, 4.30, 5.00, 6.00 m/s on the paper's 150 m course),
``--runs`` seeded runs per setting.  Lockstep by default (one process, same cores; the
optimizer's measured wall time still delays each new trajectory, see deploy/lockstep.py);
``--processes`` flies every run through the real process deployment (``htp fly``).

Writes to ``--out`` (default ``out/bench_paper``):
- ``bench.json``: ``{"rows": [{"mode", "total_time_s", "mean_speed_mps", "runs",
  "success_rate", "all_gates_rate", "opt_ms_mean", "opt_ms_median", "iterations_mean",
  ...}], "simplified": {...}, "meta": {...}, "runs": [...]}`` (contract keys in DESIGN.md);
- ``bench.md``: the table, beside the paper's numbers;
- ``reports/``: every run's flight report;
- ``fig3a_top_view.png`` (course, reference and flown paths of both modes),
  ``fig4_per_segment.png`` (optimization time and iterations per segment, both modes),
  ``fig6_gate8.png`` (the gate 8 close-up, both modes).

``success_rate`` is the paper's "success rate of avoiding obstacles": the share of runs
without a collision.  ``all_gates_rate``: the share passing every gate.  ``overlap_m_median``
(the table's "overlap m"): how deep the collisions went -- over the collided runs, the median
of each run's worst overlap (vehicle radius - least signed distance of its centre to a
surface, from the flown path: up to 0.2 m the centre stayed outside, beyond it went inside).

The simplified case (section VI-E): one replan of a displaced segment with no obstacle
in the map, HTP (the person clicks back onto the course) against Non-HG (no click),
repeated to give a median time and iteration count per mode.
"""
from __future__ import annotations

import argparse
import datetime
import json
import logging
import math
import os
import platform
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.settings import add_variant_arguments, apply_settings
from deploy.bench_compare import flight_outcome, wilson
from deploy.report import RAN_STATUSES, write_report

log = logging.getLogger("htp.bench.paper")

SCENARIO = "soccer_field_changed"
TOTAL_TIMES = (40.0, 35.0, 30.0, 25.0)
QUICK_TIME = 35.0
MODES = ("htp", "non_hg")
PAPER_COURSE_M = 150.0
# Paper, section VI: per-segment optimization (ms, iterations); success at each speed as stated
# in the text (HTP > 50 % at 6.00 m/s; Non-HG avoids obstacles only up to 4.30 m/s).
PAPER = {
    "htp": {"opt_ms_mean": 38.49, "iterations_mean": 22.38, "simplified_ms": 26.30},
    "non_hg": {"opt_ms_mean": 92.20, "iterations_mean": 51.57, "simplified_ms": 91.94},
}
PAPER_SUCCESS = {("htp", 25.0): "> 50 %", ("non_hg", 35.0): "yes (misses gate 8)", ("non_hg", 30.0): "no",
                 ("non_hg", 25.0): "no"}


@dataclass(frozen=True)
class RunSpec:
    """One mission of the bench."""

    mode: str
    total_time_s: float
    seed: int
    processes: bool = False
    planner_settings: tuple = ()    # "FIELD=VALUE" PlannerConfig overrides (--planner-set)
    map_delay_s: float = 0.0        # lockstep: s from a depth frame to its tiles in the planner's map
    opt_delay_s: float | None = None   # lockstep: a fixed delay before a new trajectory acts, s, instead
    #                                    of the optimizer's measured time (None): runs that do not
    #                                    depend on the machine's timing, for comparing planner variants
    sim_settings: tuple = ()        # "FIELD=VALUE" SimConfig overrides (--sim-set)
    operator_settings: tuple = ()   # "FIELD=VALUE" OperatorConfig overrides (--operator-set)
    pilot_settings: tuple = ()      # "FIELD=VALUE" PilotConfig overrides (--pilot-set)
    session: bool = False           # also record the run's session beside its report (NAME.mcap, for htp explain)

    @property
    def name(self) -> str:
        return f"{self.mode}_T{self.total_time_s:g}_s{self.seed}"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--runs", type=int, default=10, help="seeded runs per mode and speed (default 10)")
    parser.add_argument("--quick", action="store_true",
                        help=f"one speed (T = {QUICK_TIME:g} s), two runs per mode; a smoke test of the bench")
    parser.add_argument("--processes", action="store_true",
                        help="fly every run through the process deployment (htp fly) instead of lockstep")
    parser.add_argument("--out", type=Path, default=Path("out/bench_paper"), help="output directory")
    parser.add_argument("--scenario", default=SCENARIO, help=f"scenario (default {SCENARIO})")
    parser.add_argument("--times", type=float, nargs="+", default=None,
                        help="total mission times T, s (default 40 35 30 25)")
    parser.add_argument("--modes", nargs="+", choices=MODES, default=list(MODES),
                        help="modes to fly (default: both, htp and non_hg)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first run (run k uses seed + k)")
    parser.add_argument("--jobs", type=int, default=1,
                        help="runs in parallel (lockstep only; > 1 shares CPUs and inflates optimizer times)")
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    parser.add_argument("--simplified-reps", type=int, default=30,
                        help="repetitions of the simplified case (section VI-E) per mode")
    parser.add_argument("--resume", action="store_true",
                        help="keep the runs whose report is already in OUT/reports, fly only the missing ones")
    add_variant_arguments(parser)
    parser.add_argument("--map-delay", type=float, default=0.0, metavar="S",
                        help="lockstep: s (sim) from a depth frame to its tiles in the planner's map, to play "
                             "the process deployment's depth -> planner latency (default 0)")
    parser.add_argument("--opt-delay", type=float, default=None, metavar="MS",
                        help="lockstep: a fixed delay, ms, before each new trajectory acts instead of the "
                             "optimizer's measured time: runs that repeat exactly whatever the machine's load, "
                             "for comparing planner variants (default: measured, as in flight)")
    parser.add_argument("--sessions", action="store_true",
                        help="also record every run's session as OUT/reports/NAME.mcap (about 3 MB per lockstep run), "
                             "so that htp explain can say why each collision happened")
    parser.add_argument("--from-reports", action="store_true",
                        help="fly nothing: rebuild bench.json, the table and the figures from OUT/reports")


# ----------------------------------------------------------------------------------------
# Running missions
# ----------------------------------------------------------------------------------------
def run_one(spec: RunSpec, scenario: str, report_dir: Path) -> dict:
    """Fly one mission (lockstep or processes); write and return its flight report."""
    path = report_dir / f"{spec.name}.json"
    pilot = "synthetic" if spec.mode == "htp" else "none"
    if spec.processes:
        cmd = [sys.executable, "-m", "services.cli", "fly", "--scenario", scenario, "--mode", spec.mode,
               "--pilot", pilot, "--total-time", f"{spec.total_time_s:g}", "--seed", str(spec.seed),
               "--report", str(path)]
        for flag, items in (("--planner-set", spec.planner_settings), ("--sim-set", spec.sim_settings),
                            ("--operator-set", spec.operator_settings), ("--pilot-set", spec.pilot_settings)):
            cmd += [word for item in items for word in (flag, item)]
        if spec.session:
            cmd += ["--record", str(path.with_suffix(".mcap"))]
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode != 0 or not path.exists():
            raise RuntimeError(f"htp fly failed for {spec.name} (exit {done.returncode}): {done.stderr[-2000:]}")
        return json.loads(path.read_text())
    from deploy.lockstep import LockstepConfig, run_lockstep

    report = run_lockstep(scenario, spec.mode, pilot, total_time=spec.total_time_s, seed=spec.seed,
                          config=LockstepConfig(planner_settings=spec.planner_settings,
                                                sim_settings=spec.sim_settings,
                                                operator_settings=spec.operator_settings,
                                                pilot_settings=spec.pilot_settings,
                                                map_delay_s=spec.map_delay_s,
                                                opt_delay="measured" if spec.opt_delay_s is None
                                                else spec.opt_delay_s),
                          session_path=path.with_suffix(".mcap") if spec.session else None)
    write_report(report, path)
    return json.loads(path.read_text())


def _run_one_star(args):
    spec, scenario, report_dir = args
    try:
        return spec, run_one(spec, scenario, report_dir), None
    except Exception as exc:  # one failed run must not lose the others: it is reported
        log.exception("run %s failed", spec.name)
        return spec, None, f"{type(exc).__name__}: {exc}"


def run_all(specs: list[RunSpec], scenario: str, report_dir: Path, jobs: int = 1, progress: bool = True,
            resume: bool = False):
    """Fly every spec (in ``jobs`` worker processes when > 1) with a tqdm progress bar;
    ``resume``: reuse the reports already in ``report_dir``.
    Returns [(spec, report | None, error | None)] in spec order."""
    from tqdm import tqdm

    report_dir.mkdir(parents=True, exist_ok=True)
    results = {}
    if resume:
        for spec, rep, err in load_reports(specs, report_dir):
            if rep is not None:
                results[spec] = (spec, rep, None)
    tasks = [(s, scenario, report_dir) for s in specs if s not in results]
    bar = tqdm(total=len(tasks), desc="bench paper", unit="run", disable=not progress, dynamic_ncols=True)
    if jobs > 1 and not any(s.processes for s in specs):
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(jobs) as pool:
            for spec, report, err in pool.imap_unordered(_run_one_star, tasks):
                results[spec] = (spec, report, err)
                bar.set_postfix_str(_postfix(spec, report, err))
                bar.update()
    else:
        for task in tasks:
            spec, report, err = _run_one_star(task)
            results[spec] = (spec, report, err)
            bar.set_postfix_str(_postfix(spec, report, err))
            bar.update()
    bar.close()
    return [results[s] for s in specs]


def _postfix(spec, report, err) -> str:
    if report is None:
        return f"{spec.name}: FAILED"
    return (f"{spec.name}: gates {report['gates_passed']}/{report['gates_total']}"
            f"{' COLLISION' if report['collided'] else ''}")


# ----------------------------------------------------------------------------------------
# Aggregation
# ----------------------------------------------------------------------------------------
def _ran(report: dict) -> list[dict]:
    return [r for r in report.get("replan_log", []) if r["status"] in RAN_STATUSES]


def aggregate(results, course_length_m: float | None = None) -> list[dict]:
    """Rows of bench.json: one per (mode, total time), pooled over its runs."""
    groups: dict[tuple[str, float], list[dict]] = {}
    failed: dict[tuple[str, float], int] = {}
    for spec, report, err in results:
        key = (spec.mode, spec.total_time_s)
        groups.setdefault(key, [])
        if report is None:
            failed[key] = failed.get(key, 0) + 1
        else:
            groups[key].append(report)
    rows = []
    for (mode, total), reports in groups.items():
        opt = np.array([r["opt_ms"] for rep in reports for r in _ran(rep)], dtype=float)
        iters = np.array([r["iterations"] for rep in reports for r in _ran(rep)], dtype=float)
        n = len(reports)
        speed = None
        if reports and reports[0].get("mean_speed_mps") is not None:
            speed = float(reports[0]["mean_speed_mps"])
        elif course_length_m:
            speed = course_length_m / total

        outcomes = [flight_outcome(r) for r in reports]

        def rate(pred):
            return None if n == 0 else float(np.mean([bool(pred(r)) for r in reports]))

        def share(key):
            return None if n == 0 else float(np.mean([o[key] for o in outcomes]))

        def interval(key):      # Wilson 95 %: ten runs per setting tell rates apart only roughly
            return None if n == 0 else list(wilson(sum(o[key] for o in outcomes), n))

        def fnum(a, f):
            return None if a.size == 0 else float(f(a))

        rows.append({
            "mode": mode, "total_time_s": total, "mean_speed_mps": speed, "runs": n,
            "success_rate": share("collision_free"),
            "all_gates_rate": share("all_gates"),
            "opt_ms_mean": fnum(opt, np.mean), "opt_ms_median": fnum(opt, np.median),
            "iterations_mean": fnum(iters, np.mean),
            # extras
            "paper_speed_mps": PAPER_COURSE_M / total,
            "opt_ms_p95": fnum(opt, lambda a: np.percentile(a, 95)),
            "iterations_median": fnum(iters, np.median),
            "replans": int(opt.size), "replans_per_run": None if n == 0 else opt.size / n,
            "gates_passed_mean": None if n == 0 else float(np.mean([r["gates_passed"] for r in reports])),
            "collisions_mean": None if n == 0 else float(np.mean([r["collisions"] for r in reports])),
            # how deep the collided runs went: the median over them of each run's worst overlap
            # (radius - least signed distance of the centre; > radius: the centre went inside)
            "overlap_m_median": _median([r.get("max_overlap_m") for r in reports]),
            "finished_rate": rate(lambda r: r["finished"]),
            "clean_rate": share("clean"),
            "success_ci95": interval("collision_free"),
            "all_gates_ci95": interval("all_gates"),
            "clean_ci95": interval("clean"),
            "click_to_reply_p50_ms": _median_of(reports, "click_to_reply", "p50"),
            "failed_runs": failed.get((mode, total), 0),
        })
    rows.sort(key=lambda r: (-r["total_time_s"], MODES.index(r["mode"]) if r["mode"] in MODES else 9))
    return rows


def _median(values) -> float | None:
    vals = [float(v) for v in values if v is not None]
    return float(np.median(vals)) if vals else None


def _median_of(reports, name, key):
    return _median([((r.get("latency_ms") or {}).get(name) or {}).get(key) for r in reports])


def ratios(rows: list[dict]) -> dict:
    """HTP / Non-HG ratios of median optimization time and mean iterations, pooled over
    all speeds (the targets of issue 7), plus per speed."""
    def pooled(mode, key):
        vals = [(r[key], r["replans"]) for r in rows if r["mode"] == mode and r[key] is not None]
        if not vals:
            return None
        w = np.array([n for _, n in vals], dtype=float)
        return float(np.average([v for v, _ in vals], weights=w)) if w.sum() > 0 else None

    out = {}
    for key in ("opt_ms_median", "opt_ms_mean", "iterations_mean"):
        h, n = pooled("htp", key), pooled("non_hg", key)
        out[key] = None if (h is None or not n) else h / n
    per = {}
    for total in sorted({r["total_time_s"] for r in rows}, reverse=True):
        h = next((r for r in rows if r["mode"] == "htp" and r["total_time_s"] == total), None)
        n = next((r for r in rows if r["mode"] == "non_hg" and r["total_time_s"] == total), None)
        if h and n and h["opt_ms_median"] and n["opt_ms_median"] and h["iterations_mean"] and n["iterations_mean"]:
            per[f"{total:g}"] = {"opt_ms_median": h["opt_ms_median"] / n["opt_ms_median"],
                                 "iterations_mean": h["iterations_mean"] / n["iterations_mean"]}
    out["per_total_time"] = per
    return out


# ----------------------------------------------------------------------------------------
# The simplified case (section VI-E): guidance with no obstacle
# ----------------------------------------------------------------------------------------
def simplified_case(scenario_name: str = SCENARIO, total_time_s: float = QUICK_TIME, reps: int = 30,
                    offset_m: float = 1.0, planner_settings=()) -> dict:
    """The paper's simplified case (VI-E): guidance with no obstacle.

    The vehicle is on a trajectory a previous guided replan bent ``offset_m`` sideways
    (the control points acting 0.5..2.5 s ahead of ``t_now``, e.g. towards a moved gate);
    the map is empty.  HTP gets the next click, which continues the detour (the guidance
    point 1 s ahead on the reference, 1.5 x ``offset_m`` to the same side); Non-HG, from
    the same trajectory, has only the reference to return to.  Both solve the planner's
    own problem (``PlannerCore``'s reference and replan config).  Repeated at ``reps``
    instants spread along the course after one warm-up replan; returns per-mode opt_ms
    and iterations (median, mean) and the HTP / Non-HG ratios."""
    from common.bspline import UniformBSpline
    from common.edf import TiledEdf
    from common.scenario import load_scenario
    from services.planner.core import PlannerCore
    from services.planner.optimizer import replan

    from deploy.lockstep import warm_up

    scenario = load_scenario(scenario_name).with_total_time(total_time_s)
    from services.planner.config import PlannerConfig

    core = PlannerCore(scenario, apply_settings(PlannerConfig(), planner_settings))
    reference, config = core.reference, core.config.replan
    warm_up(reference)
    edf = TiledEdf(d_max=1.0)          # nothing observed: free everywhere
    t_lo, t_hi = reference.t0 + 3.0, reference.t_end - 4.0
    out = {"scenario": scenario.name, "total_time_s": total_time_s, "offset_m": offset_m, "reps": reps}
    per_mode = {m: {"opt_ms": [], "iterations": [], "status": []} for m in MODES}
    greville = reference.greville()
    for k in range(reps):
        t_now = t_lo + (t_hi - t_lo) * (k + 0.5) / reps
        v = reference(t_now, 1)
        side = np.array([-v[1], v[0], 0.0]) / max(np.linalg.norm(v[:2]), 1e-9)
        ctrl = np.array(reference.ctrl, dtype=float)
        bump = (greville >= t_now + 0.5) & (greville <= t_now + 2.5)
        ctrl[bump] += offset_m * side
        traj = UniformBSpline(reference.t0, reference.dt, ctrl, degree=reference.degree)
        guidance = reference(min(t_now + 1.0, reference.t_end)) + 1.5 * offset_m * side
        for mode in MODES:
            res = replan(traj, reference, edf, t_now, mode, guidance if mode == "htp" else None, config)
            per_mode[mode]["opt_ms"].append(float(res.opt_ms))
            per_mode[mode]["iterations"].append(int(res.iterations))
            per_mode[mode]["status"].append(str(getattr(res.status, "value", res.status)))
    for mode, d in per_mode.items():
        opt, it = np.array(d["opt_ms"]), np.array(d["iterations"])
        out[mode] = {"opt_ms_median": float(np.median(opt)), "opt_ms_mean": float(opt.mean()),
                     "iterations_median": float(np.median(it)), "iterations_mean": float(it.mean()),
                     "ok": int(sum(s == "ok" for s in d["status"]))}
    out["ratio_opt_ms_median"] = out["htp"]["opt_ms_median"] / max(out["non_hg"]["opt_ms_median"], 1e-12)
    out["ratio_iterations_mean"] = out["htp"]["iterations_mean"] / max(out["non_hg"]["iterations_mean"], 1e-12)
    return out


# ----------------------------------------------------------------------------------------
# Table and figures
# ----------------------------------------------------------------------------------------
def _f(x, fmt="{:.2f}", none="–"):
    return none if x is None else fmt.format(x)


def _rate(row: dict, key: str, ci_key: str) -> str:
    """"50 % (24-76)": a rate and its interval (rows rebuilt from older reports may lack either)."""
    rate, ci = row.get(key), row.get(ci_key)
    if rate is None:
        return "–"
    return f"{rate:.0%}" if not ci else f"{rate:.0%} ({100 * ci[0]:.0f}-{100 * ci[1]:.0f})"


def markdown_table(rows: list[dict], simplified: dict | None, ratio: dict, meta: dict) -> str:
    variant = meta.get("planner_settings") or []
    others = [(what, meta.get(key) or []) for what, key in (("Simulator", "sim_settings"),
                                                            ("Operator", "operator_settings"),
                                                            ("Pilot", "pilot_settings"))]
    lines = [f"Paper bench: `{meta['command']}` — {meta['date']}, {meta['machine']}", "",
             *([f"Planner variant: {', '.join(f'`{v}`' for v in variant)}", ""] if variant else []),
             *sum(([f"{what} variant: {', '.join(f'`{v}`' for v in items)}", ""] for what, items in others
                   if items), []),
             *([f"Map delay (lockstep): {meta['map_delay_s']:g} s from a depth frame to its tiles in the planner's "
                "map", ""] if meta.get("map_delay_s") else []),
             *([f"Optimizer delay (lockstep): fixed {1e3 * meta['opt_delay_s']:g} ms, not the measured time; the "
                "optimization times in the table are still measured", ""]
               if meta.get("opt_delay_s") is not None else []),
             "Rates with their Wilson 95 % intervals; clean: collision-free and all gates.  "
             "Compare variants seed by seed with `htp bench compare`.", "",
             "| mode | T (s) | mean speed (m/s) | paper speed (m/s) | runs | collision-free | all gates | clean | "
             "overlap m | opt ms mean | opt ms median | opt ms p95 | iterations mean | replans/run | paper |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        paper = PAPER.get(r["mode"], {})
        paper_txt = f"{paper.get('opt_ms_mean', '–')} ms, {paper.get('iterations_mean', '–')} it"
        extra = PAPER_SUCCESS.get((r["mode"], r["total_time_s"]))
        if extra:
            paper_txt += f"; avoids: {extra}"
        lines.append(
            f"| {r['mode']} | {r['total_time_s']:g} | {_f(r['mean_speed_mps'])} | {r['paper_speed_mps']:.2f} | "
            f"{r['runs']} | {_rate(r, 'success_rate', 'success_ci95')} | {_rate(r, 'all_gates_rate', 'all_gates_ci95')} | "
            f"{_rate(r, 'clean_rate', 'clean_ci95')} | "
            f"{_f(r.get('overlap_m_median'))} | {_f(r['opt_ms_mean'])} | {_f(r['opt_ms_median'])} | {_f(r['opt_ms_p95'])} | "
            f"{_f(r['iterations_mean'], '{:.1f}')} | {_f(r['replans_per_run'], '{:.1f}')} | {paper_txt} |")
    lines += ["", f"HTP / Non-HG (pooled over speeds): median opt time {_f(ratio.get('opt_ms_median'))}, "
              f"mean opt time {_f(ratio.get('opt_ms_mean'))}, mean iterations {_f(ratio.get('iterations_mean'))} "
              f"(paper: {PAPER['htp']['opt_ms_mean'] / PAPER['non_hg']['opt_ms_mean']:.2f} and "
              f"{PAPER['htp']['iterations_mean'] / PAPER['non_hg']['iterations_mean']:.2f})."]
    if simplified:
        s = simplified
        lines += ["", f"Simplified case (VI-E: one replan with no obstacle, trajectory bent {s['offset_m']:g} m, "
                  f"HTP's click continues the bend, "
                  f"{s['reps']} reps): HTP {s['htp']['opt_ms_median']:.2f} ms / {s['htp']['iterations_median']:.0f} it "
                  f"(median), Non-HG {s['non_hg']['opt_ms_median']:.2f} ms / {s['non_hg']['iterations_median']:.0f} it; "
                  f"ratio {s['ratio_opt_ms_median']:.2f} (paper: 26.30 vs 91.94 ms, ratio 0.29)."]
    return "\n".join(lines) + "\n"


def _draw_course(ax, scenario, prior, *, gates_only=None):
    import matplotlib.patches as mpatches

    def gate_segment(g):
        half = g.inner[0] / 2 + g.frame
        return np.stack([g.center - half * g.lateral, g.center + half * g.lateral])

    for i, g in enumerate(prior.gates):
        if gates_only is not None and i not in gates_only:
            continue
        s = gate_segment(g)
        ax.plot(s[:, 0], s[:, 1], color="0.6", lw=2, ls=":", zorder=2)
    for i, g in enumerate(scenario.gates):
        if gates_only is not None and i not in gates_only:
            continue
        s = gate_segment(g)
        ax.plot(s[:, 0], s[:, 1], color="tab:blue", lw=3, zorder=3)
        ax.annotate(f"G{i + 1}", g.center[:2], textcoords="offset points", xytext=(4, 4), fontsize=7, color="tab:blue")
    for ob in scenario.obstacles:
        if ob.kind == "cylinder":
            ax.add_patch(mpatches.Circle(ob.center[:2], ob.radius, color="k", zorder=3))
        else:
            w, h = ob.size[0], ob.size[1]
            ax.add_patch(mpatches.Rectangle((ob.center[0] - w / 2, ob.center[1] - h / 2), w, h,
                                            angle=math.degrees(ob.yaw), rotation_point="center", color="k", zorder=3))


def _pick(reports: dict, mode: str, total: float):
    runs = [r for (m, t), rs in reports.items() if m == mode and t == total for r in rs]
    # Show a typical run: the first seed's.
    return sorted(runs, key=lambda r: r.get("seed") or 0)[0] if runs else None


def make_figures(out: Path, scenario_name: str, results, totals) -> list[Path]:
    """The three PNG figures; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from common.reference import build_reference
    from common.scenario import load_scenario

    scenario = load_scenario(scenario_name)
    prior = scenario.prior()
    reports: dict = {}
    for spec, rep, _ in results:
        if rep is not None:
            reports.setdefault((spec.mode, spec.total_time_s), []).append(rep)
    colours = {"htp": "gold", "non_hg": "tab:purple"}
    paths = []
    show_t = QUICK_TIME if QUICK_TIME in totals else max(totals)

    # Fig. 3a: top view.
    ref = build_reference(scenario.with_total_time(show_t))
    tr = np.linspace(ref.t0, ref.t_end, 2000)
    pr = ref(tr)
    fig, ax = plt.subplots(figsize=(9, 7))
    _draw_course(ax, scenario, prior)
    ax.plot(pr[:, 0], pr[:, 1], color="tab:red", lw=1.2, ls="--", zorder=5, label="reference (prior map)")
    for mode in MODES:
        rep = _pick(reports, mode, show_t)
        if rep and rep.get("flown"):
            p = np.array(rep["flown"]["p"])
            ax.plot(p[:, 0], p[:, 1], color=colours[mode], lw=1.5,
                    label=f"flown {mode} (seed {rep.get('seed')}, gates {rep['gates_passed']}/{rep['gates_total']}"
                          f"{', collision' if rep['collided'] else ''})")
            hits = [e for e in rep.get("events", []) if e["kind"] == "collision"]
            if hits:
                tf = np.array(rep["flown"]["t"])
                for e in hits:
                    k = int(np.clip(np.searchsorted(tf, e["t"]), 0, len(tf) - 1))
                    ax.plot(*p[k, :2], "x", color="tab:red", ms=9, mew=2)
    ax.set_xlim(0, scenario.world_size[0])
    ax.set_ylim(0, scenario.world_size[1])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"{scenario.name}, T = {show_t:g} s: blue gates = changed map, dotted = prior map")
    ax.legend(loc="upper center", fontsize=7)
    fig.tight_layout()
    paths.append(out / "fig3a_top_view.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    # Fig. 4: per-segment optimization time and iterations.
    fig, axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    width = 0.4
    for j, mode in enumerate(MODES):
        seg_ms, seg_it = {}, {}
        for (m, _t), reps in reports.items():
            if m != mode:
                continue
            for rep in reps:
                for r in _ran(rep):
                    if r.get("segment") is None:
                        continue
                    s = int(r["segment"][0])
                    seg_ms.setdefault(s, []).append(r["opt_ms"])
                    seg_it.setdefault(s, []).append(r["iterations"])
        if not seg_ms:
            continue
        xs = np.array(sorted(seg_ms))
        all_ms = [x for v in seg_ms.values() for x in v]
        all_it = [x for v in seg_it.values() for x in v]
        axes[0].bar(xs + (j - 0.5) * width, [np.mean(seg_ms[s]) for s in xs], width, color=colours[mode],
                    label=f"{mode}: mean {np.mean(all_ms):.2f} ms over {len(all_ms)} replans")
        axes[1].bar(xs + (j - 0.5) * width, [np.mean(seg_it[s]) for s in xs], width, color=colours[mode],
                    label=f"{mode}: mean {np.mean(all_it):.1f} iterations")
    axes[0].set_ylabel("optimization time (ms)")
    axes[1].set_ylabel("iterations")
    axes[1].set_xlabel("first optimized control point (the planner's knot grid)")
    for a in axes:
        a.legend(fontsize=8)
        a.grid(alpha=0.3)
    axes[0].set_title("per-segment optimization, all runs and speeds (paper Fig. 4: HTP 38.49 ms / 22.38 it, "
                      "Non-HG 92.20 ms / 51.57 it)", fontsize=9)
    fig.tight_layout()
    paths.append(out / "fig4_per_segment.png")
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)

    # Fig. 6: gate 8 close-up, both modes, fastest and T = 35 s.
    g8 = 7
    if len(scenario.gates) > g8:
        panels = []
        fastest = min(totals)
        for mode, total in (("htp", fastest), ("non_hg", fastest), ("htp", show_t), ("non_hg", show_t)):
            if (mode, total) not in panels and (mode, total) in reports:
                panels.append((mode, total))
        panels = panels or [(m, t) for (m, t) in reports]
        fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 4.4), squeeze=False)
        centre = scenario.gates[g8].center
        for ax, (mode, total) in zip(axes[0], panels):
            _draw_course(ax, scenario, prior, gates_only={g8 - 1, g8, g8 + 1})
            ref = build_reference(scenario.with_total_time(total))
            pr = ref(np.linspace(ref.t0, ref.t_end, 3000))
            ax.plot(pr[:, 0], pr[:, 1], color="tab:red", lw=1.5, label="reference")
            ax.plot(ref.ctrl[:, 0], ref.ctrl[:, 1], ".", color="k", ms=4, label="reference ctrl")
            rep = _pick(reports, mode, total)
            if rep and rep.get("flown"):
                p = np.array(rep["flown"]["p"])
                ax.plot(p[:, 0], p[:, 1], color=colours[mode], lw=2, label=f"flown {mode}")
                g = np.array([r["guidance"] for r in rep.get("replan_log", []) if r.get("guidance")])
                if g.size:
                    near = np.linalg.norm(g[:, :2] - centre[:2], axis=1) < 6
                    ax.plot(g[near, 0], g[near, 1], "o", color="hotpink", ms=4, label="guidance")
                passed = g8 in rep.get("gates_passed_list", [])
                hit = any(e["kind"] == "collision" and abs(e["t"]) >= 0 and
                          _near_gate(rep, e["t"], centre) for e in rep.get("events", []))
                verdict = ("passes gate 8" if passed else "misses gate 8") + (", collision here" if hit else "")
            else:
                verdict = "no run"
            ax.set_xlim(centre[0] - 6, centre[0] + 6)
            ax.set_ylim(centre[1] - 6, centre[1] + 6)
            ax.set_aspect("equal")
            ax.set_title(f"{mode}, T = {total:g} s: {verdict}", fontsize=9)
            ax.legend(fontsize=6, loc="lower left")
        fig.suptitle("gate 8 close-up (paper Fig. 6)")
        fig.tight_layout()
        paths.append(out / "fig6_gate8.png")
        fig.savefig(paths[-1], dpi=120)
        plt.close(fig)
    return paths


def _near_gate(rep, t, centre, radius=4.0) -> bool:
    flown = rep.get("flown")
    if not flown:
        return False
    tf = np.array(flown["t"])
    k = int(np.clip(np.searchsorted(tf, t), 0, len(tf) - 1))
    return float(np.linalg.norm(np.array(flown["p"][k]) - centre)) < radius


# ----------------------------------------------------------------------------------------
# The command
# ----------------------------------------------------------------------------------------
def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def load_reports(specs: list[RunSpec], report_dir: Path):
    """The results of earlier runs, read back from their flight reports."""
    results = []
    for spec in specs:
        path = report_dir / f"{spec.name}.json"
        if path.exists():
            results.append((spec, json.loads(path.read_text()), None))
        else:
            results.append((spec, None, f"no report {path}"))
    return results


def bench(scenario: str = SCENARIO, totals=TOTAL_TIMES, runs: int = 10, modes=MODES, out: Path = Path("out/bench_paper"),
          processes: bool = False, seed: int = 0, jobs: int = 1, figures: bool = True, simplified_reps: int = 30,
          command: str = "htp bench paper", progress: bool = True, from_reports: bool = False,
          resume: bool = False, planner_settings=(), map_delay_s: float = 0.0,
          opt_delay_s: float | None = None, sim_settings=(), operator_settings=(), pilot_settings=(),
          sessions: bool = False) -> dict:
    """Run the bench; write bench.json, bench.md, reports/ and the figures into ``out``.
    ``from_reports``: fly nothing, rebuild everything from ``out/reports``.
    ``planner_settings``: "FIELD=VALUE" PlannerConfig overrides for every run and for the
    simplified case (a planner variant; ValueError on a bad one, before anything flies);
    ``sim_settings``, ``operator_settings``, ``pilot_settings``: SimConfig, OperatorConfig and
    PilotConfig overrides for every run (checked alike).  ``sessions``: also record every run's
    session beside its report (``reports/NAME.mcap``)."""
    from services.operator.config import operator_configs
    from services.planner.config import PlannerConfig
    from services.sim.config import SimConfig

    planner_settings = tuple(planner_settings)
    if not any(s.split("=", 1)[0].strip() == "request_budget_ms" for s in planner_settings):
        # the paper compares optimization to convergence: no budget on HTP's click replans
        # (Non-HG makes none) unless the variant asks for one
        planner_settings = ("request_budget_ms=0",) + planner_settings
    apply_settings(PlannerConfig(), planner_settings)     # refuse a bad variant up front
    sim_settings = tuple(sim_settings)
    apply_settings(SimConfig(), sim_settings)
    operator_settings, pilot_settings = tuple(operator_settings), tuple(pilot_settings)
    operator_configs("htp", operator_settings, pilot_settings)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if not (math.isfinite(map_delay_s) and map_delay_s >= 0):
        raise ValueError(f"map_delay_s must be >= 0 s, got {map_delay_s!r}")
    if map_delay_s and processes:
        raise ValueError("map_delay_s plays the deployment's map latency in lockstep; --processes has its own")
    if opt_delay_s is not None:
        if not (isinstance(opt_delay_s, (int, float)) and math.isfinite(opt_delay_s) and opt_delay_s >= 0):
            raise ValueError(f"opt_delay_s must be >= 0 s, got {opt_delay_s!r}")
        if processes:
            raise ValueError("opt_delay_s fixes the optimizer's delay in lockstep; --processes has the real one")
        opt_delay_s = float(opt_delay_s)
    specs = [RunSpec(m, float(t), seed + k, processes, planner_settings, float(map_delay_s), opt_delay_s, sim_settings,
                     operator_settings, pilot_settings, sessions)
             for t in totals for m in modes for k in range(runs)]
    t_start = time.perf_counter()
    if from_reports:
        results = load_reports(specs, out / "reports")
    else:
        results = run_all(specs, scenario, out / "reports", jobs=jobs, progress=progress, resume=resume)
    rows = aggregate(results)
    ratio = ratios(rows)
    simplified = (simplified_case(scenario, reps=simplified_reps, planner_settings=planner_settings)
                  if simplified_reps > 0 else None)
    meta = {"command": command, "date": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
            "machine": f"{_cpu_model()}, {os.cpu_count()} CPUs, {platform.machine()}, Python {platform.python_version()}",
            "scenario": scenario, "deployment": "processes" if processes else "lockstep", "jobs": jobs,
            "wall_s": round(time.perf_counter() - t_start, 1), "from_reports": from_reports,
            "planner_settings": list(planner_settings), "sim_settings": list(sim_settings),
            "operator_settings": list(operator_settings), "pilot_settings": list(pilot_settings),
            "map_delay_s": float(map_delay_s),
            "opt_delay_s": opt_delay_s}
    result = {"rows": rows, "ratios": ratio, "simplified": simplified, "meta": meta,
              "errors": [{"run": s.name, "error": e} for s, _, e in results if e],
              "runs": [{"run": s.name, "mode": s.mode, "total_time_s": s.total_time_s, "seed": s.seed,
                        **({k: rep[k] for k in ("gates_passed", "gates_total", "collided", "collisions", "finished",
                                                "replans", "flight_time_s")} if rep else {"error": e})}
                       for s, rep, e in results]}
    if figures:
        result["figures"] = [str(p.name) for p in make_figures(out, scenario, results, sorted(set(totals)))]
    write_report(result, out / "bench.json")
    (out / "bench.md").write_text(markdown_table(rows, simplified, ratio, meta), encoding="utf-8")
    return result


def run(args) -> int:
    totals = [QUICK_TIME] if args.quick and args.times is None else (args.times or list(TOTAL_TIMES))
    runs = 2 if args.quick else args.runs
    if runs < 1:
        raise SystemExit("--runs must be >= 1")
    for flag, value in (("--map-delay", args.map_delay), ("--opt-delay", args.opt_delay)):
        if value is not None and not (math.isfinite(value) and value >= 0):
            raise SystemExit(f"htp bench paper: {flag} must be a number >= 0, got {value:g}")
        if value and args.processes:
            raise SystemExit(f"htp bench paper: {flag} is for lockstep runs; --processes has the real delays")
    from deploy.fly import check_settings

    check_settings(args, prog="htp bench paper")      # a bad variant exits 2 before anything flies
    argv = " ".join(sys.argv[1:]) if sys.argv and sys.argv[0].endswith("htp") else "bench paper"
    result = bench(args.scenario, totals, runs, tuple(args.modes), args.out, args.processes, args.seed, args.jobs,
                   not args.no_figures, 5 if args.quick and args.simplified_reps == 30 else args.simplified_reps,
                   command=f"htp {argv}", from_reports=args.from_reports, resume=args.resume,
                   planner_settings=tuple(args.planner_set), map_delay_s=args.map_delay,
                   opt_delay_s=None if args.opt_delay is None else args.opt_delay / 1e3,
                   sim_settings=tuple(args.sim_set), operator_settings=tuple(args.operator_set),
                   pilot_settings=tuple(args.pilot_set), sessions=args.sessions)
    print((args.out / "bench.md").read_text(), end="")
    print(f"written: {args.out / 'bench.json'}, {args.out / 'bench.md'}"
          + (f", figures {', '.join(result.get('figures', []))}" if result.get("figures") else ""))
    if result["errors"]:
        print(f"{len(result['errors'])} run(s) failed: " + "; ".join(f"{e['run']}: {e['error']}" for e in result["errors"]))
        return 1
    return 0
