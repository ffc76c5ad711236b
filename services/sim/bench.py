"""``htp bench sim``: what one simulated second costs, by part, in lockstep.

Flies the scenario's reference (at the mission's mean speed) in a SimCore and times every
physics step (vehicle + controller + referee), every depth frame, every FPV frame and its
encoding.  Prints a table of wall and CPU milliseconds (median, p95) and the real-time
factor the parts add up to at the configured rates.  CPU time is the process's (all
threads), so it is the cost on the machine whatever else is running; wall time shows
what a loaded machine makes of it.
"""
from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np

__all__ = ["add_arguments", "run", "measure"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="soccer_field_changed", help="scenario name or path")
    parser.add_argument("--seconds", type=float, default=10.0, help="sim seconds to fly (default 10)")
    parser.add_argument("--total-time", type=float, default=25.0,
                        help="reference total time, s (25 = 6 m/s on the soccer field)")
    parser.add_argument("--threads", type=int, default=1, help="open3d ray-casting threads (0 = all cores)")
    parser.add_argument("--fpv-size", default="640x480", help="FPV WxH (default 640x480)")
    parser.add_argument("--depth-size", default="320x240", help="depth WxH (default 320x240)")
    parser.add_argument("--encode", choices=["jpeg", "png", "none"], default="jpeg", help="FPV encoding to time")
    parser.add_argument("--fpv-mode", choices=["lod", "exact", "naive"], default="lod",
                        help="FPV renderer: lod (default: 2x2 blocks near the camera), exact (every pixel, "
                             "culled casts), naive (every pixel cast, no culling) -- for comparison")
    parser.add_argument("--seed", type=int, default=0, help="sim seed (default 0)")


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise SystemExit(f"size must look like 640x480, got {text!r}") from None
    return w, h


class _Timer:
    def __init__(self):
        self.wall: list[float] = []
        self.cpu: list[float] = []

    def __enter__(self):
        self._w, self._c = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *exc):
        self.cpu.append(time.process_time() - self._c)
        self.wall.append(time.perf_counter() - self._w)


def measure(scenario_name: str = "soccer_field_changed", seconds: float = 10.0, total_time: float = 25.0,
            threads: int = 1, fpv_size=(640, 480), depth_size=(320, 240), encode: str = "jpeg",
            seed: int = 0, fpv_mode: str = "lod") -> dict:
    """Fly ``seconds`` of sim time; returns {part: _Timer} plus the config used."""
    from common.reference import build_reference
    from common.scenario import load_scenario
    from services.sim.config import SimConfig
    from services.sim.core import SimCore
    from services.sim.sensors import encode_image

    scenario = load_scenario(scenario_name)
    config = replace(SimConfig(), nthreads=threads, fpv_width=fpv_size[0], fpv_height=fpv_size[1],
                     depth_width=depth_size[0], depth_height=depth_size[1], timeout_s=1e9)
    core = SimCore(scenario, config, seed=seed)
    core.set_trajectory(build_reference(scenario, total_time))
    parts = {"physics": _Timer(), "depth": _Timer(), "fpv": _Timer(), "encode": _Timer()}
    points = []
    h = core.h
    # warm-up: first casts build caches
    core.depth_frame(), core.fpv_frame()
    core = SimCore(scenario, config, seed=seed)
    core.set_trajectory(build_reference(scenario, total_time))
    n_steps = int(round(seconds / h))
    for _ in range(n_steps):
        if core.depth_due():
            with parts["depth"]:
                frame = core.depth_frame()
            points.append(len(frame.points))
        if core.fpv_due():
            with parts["fpv"]:
                if fpv_mode == "lod":
                    fpv = core.fpv_frame()
                else:   # the same frame without the shortcuts, for comparison
                    fpv = core.fpv_camera.render(core.world, core.fpv_pose(), core.t, cull=fpv_mode == "exact",
                                                 lod=False)
                    core.skip_fpv()
            if encode != "none":
                with parts["encode"]:
                    encode_image(fpv.rgb, encode, config.fpv_jpeg_quality)
        with parts["physics"]:
            core.step(h)
    return {"parts": parts, "config": config, "sim_seconds": core.t, "points": points, "encode": encode,
            "fpv_mode": fpv_mode,
            "events": [e.kind.value for e in core.events()]}


def _row(name, rate_hz, t: _Timer):
    if not t.cpu:
        return f"| {name:<34} | {rate_hz:>6.0f} | {0:>5} | {'-':>9} | {'-':>9} | {'-':>9} | {'-':>9} | {'-':>10} |", 0.0
    w, c = np.array(t.wall) * 1e3, np.array(t.cpu) * 1e3
    per_sim_s = float(np.mean(c)) * rate_hz
    return (f"| {name:<34} | {rate_hz:>6.0f} | {len(c):>5} | {np.median(w):>9.3f} | {np.percentile(w, 95):>9.3f} "
            f"| {np.median(c):>9.3f} | {np.percentile(c, 95):>9.3f} | {per_sim_s:>10.1f} |"), per_sim_s


def format_table(result: dict) -> str:
    cfg = result["config"]
    p = result["parts"]
    enc = result["encode"]
    rows = [("physics step (dyn+ctl+ref)", cfg.physics_hz, p["physics"]),
            (f"depth {cfg.depth_width}x{cfg.depth_height}", cfg.depth_hz, p["depth"]),
            (f"fpv {cfg.fpv_width}x{cfg.fpv_height} render ({result['fpv_mode']})", cfg.fpv_hz, p["fpv"]),
            (f"fpv encode {enc}", cfg.fpv_hz, p["encode"])]
    lines = ["| part                               | rate Hz |     n | wall med  | wall p95  | cpu med   | cpu p95   | cpu ms/sim-s |",
             "|------------------------------------|--------:|------:|----------:|----------:|----------:|----------:|-------------:|"]
    totals = {}
    for name, rate, timer in rows:
        line, per = _row(name, rate, timer)
        lines.append(line.replace(f"| {rate:>6.0f} |", f"| {rate:>7.0f} |", 1))
        totals[name] = per
    core_ms = sum(v for k, v in totals.items() if "encode" not in k)
    all_ms = sum(totals.values())
    wall_total = sum(sum(t.wall) for t in p.values()) / result["sim_seconds"] * 1e3
    lines.append("")
    lines.append(f"lockstep core (physics + depth + fpv render): {core_ms:.0f} cpu ms per sim second "
                 f"-> real-time factor {1e3 / core_ms:.2f}x on one core")
    lines.append(f"with FPV encoding ({enc}): {all_ms:.0f} cpu ms per sim second -> {1e3 / max(all_ms, 1e-9):.2f}x; "
                 f"wall clock: {wall_total:.0f} ms per sim second -> {1e3 / wall_total:.2f}x")
    phys_depth = totals[rows[0][0]] + totals[rows[1][0]]
    lines.append(f"without FPV (nobody watching): {phys_depth:.0f} cpu ms per sim second -> {1e3 / phys_depth:.2f}x")
    if result["points"]:
        lines.append(f"depth points per frame: median {int(np.median(result['points']))}, max {max(result['points'])}; "
                     f"open3d threads: {cfg.nthreads}")
    return "\n".join(lines)


def run(args) -> int:
    result = measure(args.scenario, args.seconds, args.total_time, args.threads, _size(args.fpv_size),
                     _size(args.depth_size), args.encode, args.seed, args.fpv_mode)
    print(f"htp bench sim: {args.scenario}, {result['sim_seconds']:.1f} sim s, reference T = {args.total_time} s")
    print(format_table(result))
    return 0


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(p)
    raise SystemExit(run(p.parse_args()))
