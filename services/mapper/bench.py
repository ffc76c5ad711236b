"""``htp bench mapper``: the mapper core on a 320 x 240 depth stream at 20 Hz.

The depth frames are rendered first with the simulator's depth camera along the
reference path of a course (default: the soccer field, flown at its mission time with
the camera looking along the velocity), so the figures are the mapper's alone.  Then:

- **latency**: wall time from a frame entering ``MapperCore.integrate`` to its tile
  updates encoded for the wire (p50, p95, max), per stage;
- **backlog**: the frames replayed against a 20 Hz clock through a FIFO (a frame waits
  while the previous one is processed): the largest queue and the latency trend;
- **memory** of the mapper's maps and of a client ``TiledEdf`` after the course;
- **EDT comparison**: ``scipy.ndimage.distance_transform_edt`` vs the ``edt`` package on
  tile-plus-halo boxes of the final occupancy (and that the two agree);
- **voxelization**: sort-unique (numpy) vs open3d ``voxel_down_sample`` on the frames.
"""
from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="soccer_field", help="course whose reference path is flown")
    parser.add_argument("--total-time", type=float, default=None, help="mission time, s (default: the scenario's)")
    parser.add_argument("--hz", type=float, default=20.0, help="depth frame rate, Hz")
    parser.add_argument("--width", type=int, default=320, help="depth image width, px")
    parser.add_argument("--height", type=int, default=240, help="depth image height, px")
    parser.add_argument("--hfov-deg", type=float, default=90.0, help="depth camera horizontal field of view, deg")
    parser.add_argument("--pitch-deg", type=float, default=0.0,
                        help="extra nose-down camera pitch, deg (20 keeps the floor in view: a heavier map)")
    parser.add_argument("--max-seconds", type=float, default=None, help="fly only the first S seconds")
    parser.add_argument("--quick", action="store_true", help="first 8 s of the course, fewer EDT samples")
    parser.add_argument("--no-camera", action="store_true",
                        help="frames without intrinsics (angular range-image fallback for clearing)")
    parser.add_argument("--json", type=Path, default=None, help="write the figures as JSON")
    from services.mapper.config import add_config_arguments

    add_config_arguments(parser)


def _pct(values, q) -> float:
    return float(np.percentile(np.asarray(values, dtype=float), q)) if len(values) else float("nan")


class _Frame:
    def __init__(self, frame, with_camera: bool):
        self.t, self.seq, self.points, self.pose, self.range_max = frame.t, frame.seq, frame.points, frame.pose, frame.range_max
        self.camera = frame.camera if with_camera else None


def flat_attitude(acc: np.ndarray, yaw: float, pitch: float = 0.0) -> np.ndarray:
    """Quadrotor attitude (w, x, y, z) flying acceleration ``acc`` (3,) m/s^2 with heading
    ``yaw``: thrust axis along acc + g (differential flatness), then ``pitch`` rad nose-down."""
    from common.geometry import GRAVITY, quat_from_rotvec, quat_mul, rot_to_quat

    z_b = acc + np.array([0.0, 0.0, GRAVITY])
    z_b /= np.linalg.norm(z_b)
    y_b = np.cross(z_b, [math.cos(yaw), math.sin(yaw), 0.0])
    y_b /= np.linalg.norm(y_b)
    rot = np.column_stack([np.cross(y_b, z_b), y_b, z_b])
    return quat_mul(rot_to_quat(rot), quat_from_rotvec(np.array([0.0, pitch, 0.0])))


def render_course(scenario_name: str, total_time: float | None, hz: float, width: int, height: int,
                  hfov_deg: float, range_max: float, max_seconds: float | None, pitch_deg: float = 0.0):
    """Depth frames (sim DepthFrame) along the course's reference; the body follows the
    reference's velocity heading with the attitude its acceleration needs."""
    from common.camera import PinholeCamera, camera_pose_from_body
    from common.geometry import Pose
    from common.reference import build_reference
    from common.scenario import load_scenario
    from services.sim.sensors import DepthCamera
    from services.sim.world import World

    scenario = load_scenario(scenario_name)
    reference = build_reference(scenario, total_time)
    world = World(scenario)
    render_course.world = world  # kept for the accuracy check
    camera = DepthCamera(PinholeCamera.from_fov(width, height, math.radians(hfov_deg)), range_max)
    t_end = reference.t_end if max_seconds is None else min(reference.t_end, max_seconds)
    times = np.arange(reference.t0, t_end, 1.0 / hz)
    pos, vel, acc = reference(times), reference(times, nu=1), reference(times, nu=2)
    frames = []
    yaw = float(getattr(scenario, "start_yaw", 0.0))
    for i, t in enumerate(times):
        if np.linalg.norm(vel[i, :2]) > 0.2:
            yaw = math.atan2(vel[i, 1], vel[i, 0])
        pose = camera_pose_from_body(Pose(pos[i], flat_attitude(acc[i], yaw, math.radians(pitch_deg))))
        frames.append(camera.render(world, pose, t=float(t), seq=i))
    return scenario, frames


def replay_stream(service_ms: list[float], period_ms: float) -> dict:
    """Frames arriving every ``period_ms`` through a FIFO served one at a time with the given
    service times: latency (arrival -> done) p50 / p95, the longest queue, the latency trend
    (mean of the second half minus the first: > 0 is a growing backlog), the busy fraction."""
    finish, queue_max, lat, finishes = 0.0, 0, [], []
    for i, service in enumerate(service_ms):
        arrival = i * period_ms
        finish = max(arrival, finish) + service
        finishes.append(finish)
        lat.append(finish - arrival)
        queue_max = max(queue_max, sum(1 for f in finishes[-200:-1] if f > arrival))
    half = max(len(lat) // 2, 1)
    return {"latency_p50": _pct(lat, 50), "latency_p95": _pct(lat, 95), "queue_max": queue_max,
            "latency_trend_ms": float(np.mean(lat[-half:]) - np.mean(lat[:half])),
            "busy_fraction": float(np.sum(service_ms) / (len(service_ms) * period_ms))}


def edt_comparison(core, n_boxes: int, rng: np.random.Generator) -> dict:
    """CPU time of scipy vs edt on tile + halo boxes around occupied voxels of the final map."""
    from services.mapper.core import _edt_pkg, truncated_edt

    t = core.layout.tile_size
    h = core._halo
    tiles = [tile for tile, (_, codes) in core._edf.items() if codes is not None]
    if not tiles:
        return {}
    picks = [tiles[i] for i in rng.choice(len(tiles), size=min(n_boxes, len(tiles)), replace=False)]
    res = {"box_voxels": (t + 2 * h) ** 3, "boxes": len(picks)}
    methods = ["scipy"] + (["edt"] if _edt_pkg is not None else [])
    times = {m: [] for m in methods}
    max_diff = 0.0
    for tile in picks:
        lo = np.asarray(tile) * t - h
        occ = core.grid.occupied_dense(lo, lo + t + 2 * h)
        out = {}
        for m in methods:
            c0 = time.process_time()
            out[m] = truncated_edt(occ, core.config.resolution, core.d_max, m)
            times[m].append((time.process_time() - c0) * 1e3)  # CPU: robust to a loaded machine
        if "edt" in out:
            max_diff = max(max_diff, float(np.max(np.abs(out["edt"] - out["scipy"]))))
    for m in methods:
        res[f"{m}_ms_median"] = _pct(times[m], 50)
        res[f"{m}_ms_p95"] = _pct(times[m], 95)
    res["max_abs_diff_m"] = max_diff
    return res


def edf_accuracy(world, frames, edf, rng: np.random.Generator, n: int = 200_000) -> dict:
    """|EDF - truth| at random points within d_max of a surface point that was observed
    (a return within 5 cm of it); truth is RaycastingScene's exact distance."""
    from scipy.spatial import cKDTree

    hits = np.concatenate([f.points for f in frames if len(f.points)])
    hits = hits[rng.choice(len(hits), size=min(len(hits), 400_000), replace=False)]
    pts = hits[rng.integers(0, len(hits), n)] + rng.uniform(-edf.d_max, edf.d_max, (n, 3))
    pts = pts[pts[:, 2] > 0.0]
    dist, closest, _ = world.closest(pts)
    seen = (dist < edf.d_max) & (cKDTree(hits).query(closest, distance_upper_bound=0.05)[0] < 0.05)
    err = np.abs(edf.query(pts[seen])[0] - dist[seen])
    return {"points": int(seen.sum()), "err_p50_m": _pct(err, 50), "err_p95_m": _pct(err, 95),
            "within_5cm": float(np.mean(err <= 0.05))}


def run(args) -> int:
    from common.edf import TiledEdf
    from services.mapper.config import config_from_args
    from services.mapper.core import MapperCore, _edt_pkg
    from services.mapper.occupancy import unique_voxels

    config = config_from_args(args)
    max_seconds = 8.0 if args.quick and args.max_seconds is None else args.max_seconds
    t0 = time.perf_counter()
    scenario, frames = render_course(args.scenario, args.total_time, args.hz, args.width, args.height,
                                     args.hfov_deg, config.range_max, max_seconds, args.pitch_deg)
    render_s = time.perf_counter() - t0
    if args.world_size is None:
        from dataclasses import replace

        config = replace(config, world_min=(0.0, 0.0, 0.0), world_max=tuple(float(v) for v in scenario.world_size))
    core = MapperCore(config)
    client = TiledEdf(core.layout, core.d_max)
    cpu: list[float] = []
    latency, stages, n_updates, n_points = [], {k: [] for k in ("hits", "added", "occupancy", "edf", "encode")}, [], []
    for frame in frames:
        f = _Frame(frame, not args.no_camera)
        start, cpu_start = time.perf_counter(), time.process_time()
        updates = core.integrate(f)
        t_enc = time.perf_counter()
        wire = [core.encode(u) for u in updates]
        done = time.perf_counter()
        latency.append((done - start) * 1e3)
        cpu.append((time.process_time() - cpu_start) * 1e3)
        for k in ("hits", "added", "occupancy", "edf"):   # added: frame in -> its new obstacles' tiles ready
            stages[k].append(core.last_timing_ms[k])
        stages["encode"].append((done - t_enc) * 1e3)
        n_updates.append(len(updates))
        n_points.append(len(frame.points))
        for w in wire:
            client.apply(w)
    period = 1e3 / args.hz
    wall_stream = replay_stream(latency, period)
    cpu_stream = replay_stream(cpu, period)

    # Voxelization methods on a sample of frames.
    import open3d as o3d

    vox = {"numpy": [], "open3d": []}
    for frame in [f for f in frames if len(f.points)][:: max(1, len(frames) // 40)]:
        pts = frame.points.astype(np.float64)
        s = time.perf_counter()
        unique_voxels(core.layout.voxel_index(pts))
        vox["numpy"].append((time.perf_counter() - s) * 1e3)
        s = time.perf_counter()
        o3d.t.geometry.PointCloud(o3d.core.Tensor(frame.points)).voxel_down_sample(config.resolution)
        vox["open3d"].append((time.perf_counter() - s) * 1e3)
    edt_cmp = edt_comparison(core, 6 if args.quick else 24, np.random.default_rng(0))
    accuracy = edf_accuracy(render_course.world, frames, client, np.random.default_rng(1))

    stats = core.stats
    result = {
        "scenario": args.scenario, "pitch_deg": args.pitch_deg, "frames": len(frames), "hz": args.hz, "resolution": [args.width, args.height],
        "course_s": len(frames) / args.hz, "render_s": render_s, "points_mean": float(np.mean(n_points)),
        "camera_intrinsics": not args.no_camera, "edt_method": config.edt_method if config.edt_method != "auto"
        else ("edt" if _edt_pkg is not None else "scipy"),
        "latency_ms": {"p50": _pct(latency, 50), "p95": _pct(latency, 95), "max": float(np.max(latency))},
        "cpu_ms": {"p50": _pct(cpu, 50), "p95": _pct(cpu, 95), "max": float(np.max(cpu))},
        "load_average": _load(),
        "stages_ms_p50": {k: _pct(v, 50) for k, v in stages.items()},
        "stages_ms_p95": {k: _pct(v, 95) for k, v in stages.items()},
        "stream": wall_stream,
        "stream_cpu": cpu_stream,
        "updates_per_frame_mean": float(np.mean(n_updates)), "tiles_published": stats.tiles_published,
        "memory": {"mapper_bytes": stats.memory_bytes, "tiles": stats.tiles,
                   "occupancy_blocks": stats.occupancy_blocks, "client_bytes": client.memory_bytes},
        "voxelize_ms_median": {k: _pct(v, 50) for k, v in vox.items()},
        "edt_comparison": edt_cmp,
        "accuracy": accuracy,
    }
    _print_table(result)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2))
    return 0


def _load() -> list[float] | None:
    try:
        import os

        return [round(v, 2) for v in os.getloadavg()]
    except OSError:  # pragma: no cover
        return None


def _print_table(r: dict) -> None:
    lat = r["latency_ms"]
    rows = [
        ("course", f"{r['scenario']} (+{r['pitch_deg']:g} deg pitch), {r['frames']} frames at {r['hz']:g} Hz ({r['course_s']:.1f} s), "
                   f"{r['resolution'][0]}x{r['resolution'][1]}, {r['points_mean']:.0f} points/frame"),
        ("clearing", "pinhole range image" if r["camera_intrinsics"] else "angular range image (no intrinsics)"),
        ("integrate->tiles p50 / p95 / max", f"{lat['p50']:.1f} / {lat['p95']:.1f} / {lat['max']:.1f} ms "
                                             f"(targets 30 / 60)"),
    ]
    rows.append(("  process CPU p50 / p95 / max", f"{r['cpu_ms']['p50']:.1f} / {r['cpu_ms']['p95']:.1f} / "
                                                 f"{r['cpu_ms']['max']:.1f} ms (load average {r['load_average']})"))
    for k in r["stages_ms_p50"]:
        rows.append((f"  {k} p50 / p95", f"{r['stages_ms_p50'][k]:.2f} / {r['stages_ms_p95'][k]:.2f} ms"))
    for label, st in (("wall", r["stream"]), ("CPU", r["stream_cpu"])):
        rows += [
            (f"20 Hz stream ({label} times) latency p50 / p95", f"{st['latency_p50']:.1f} / {st['latency_p95']:.1f} ms"),
            ("  backlog: max queue, trend, busy", f"{st['queue_max']} frames, {st['latency_trend_ms']:+.1f} ms, "
                                               f"{100 * st['busy_fraction']:.0f} % of the frame period"),
        ]
    rows += [
        ("tile updates / frame (total)", f"{r['updates_per_frame_mean']:.1f} ({r['tiles_published']})"),
        ("memory after course", f"mapper {r['memory']['mapper_bytes'] / 2**20:.1f} MiB "
                                f"({r['memory']['tiles']} tiles, {r['memory']['occupancy_blocks']} occupancy blocks), "
                                f"client {r['memory']['client_bytes'] / 2**20:.1f} MiB"),
        ("voxelize median: numpy / open3d", f"{r['voxelize_ms_median']['numpy']:.2f} / "
                                            f"{r['voxelize_ms_median']['open3d']:.2f} ms"),
    ]
    a = r["accuracy"]
    rows.append(("EDF |error| near observed surfaces", f"p50 {100 * a['err_p50_m']:.1f} cm, p95 {100 * a['err_p95_m']:.1f} cm, "
                                                    f"{100 * a['within_5cm']:.1f} % <= 5 cm ({a['points']} points)"))
    e = r["edt_comparison"]
    if e:
        line = f"CPU scipy {e['scipy_ms_median']:.1f} (p95 {e['scipy_ms_p95']:.1f}) ms"
        if "edt_ms_median" in e:
            line += f", edt {e['edt_ms_median']:.1f} (p95 {e['edt_ms_p95']:.1f}) ms, max diff {e['max_abs_diff_m']:.1e} m"
        rows.append((f"EDT on {e['boxes']} boxes of {e['box_voxels']} voxels", line))
    width = max(len(k) for k, _ in rows)
    print(f"{'mapper benchmark':<{width}}  value")
    print("-" * (width + 60))
    for k, v in rows:
        print(f"{k:<{width}}  {v}")


if __name__ == "__main__":  # `python -m services.mapper.bench` until `htp bench mapper` dispatches here
    import sys

    _parser = argparse.ArgumentParser(prog="htp bench mapper", description=__doc__.splitlines()[0])
    add_arguments(_parser)
    sys.exit(run(_parser.parse_args()))
