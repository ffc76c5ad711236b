"""Flight reports: a FlightLog accumulates what happened in one mission; ``build_report``
turns it into the report dict (contract keys: ../shared/DESIGN.md, "Flight report").

Both deployments fill the same log: the lockstep runner from its cores directly, ``htp
fly`` from the messages it records (stamps give the latencies).  A figure that was not
measured (click latency without clicks, optimizer time without replans) is ``None`` in
the report, ``null`` in the JSON.

Latency names (ms, wall clock): ``click_to_reply`` (click -> replan reply at the
operator), ``depth_to_tile`` (depth published -> tile published), ``tile_to_planner``
(tile published -> used by the planner), ``replan_to_applied`` (replan triggered ->
trajectory applied by the vehicle).
"""
from __future__ import annotations

import enum
import json
import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

LATENCY_NAMES = ("click_to_reply", "depth_to_tile", "tile_to_planner", "replan_to_applied")
RAN_STATUSES = ("ok", "infeasible")   # replies whose optimizer actually ran


def _name(x) -> str:
    """An Enum member or a string -> its string value."""
    return str(getattr(x, "value", x))


@dataclass(frozen=True)
class EventRecord:
    """A referee event: sim time ``t`` (s), ``kind`` (contract names), ``gate`` index or None."""

    t: float
    kind: str
    gate: int | None = None
    detail: str = ""


@dataclass(frozen=True)
class ReplanRecord:
    """One replan: sim time ``t`` (s) it was asked at; ``reason`` ("guidance", "obstacle",
    ...); optimizer figures; ``applied_t`` sim time the vehicle started flying it (None:
    never applied); ``segment`` (first, last) control point indices; ``message`` the
    planner's account (why it failed, a fallback or a brake, a wait for the gate being
    passed; "" for a plain ok)."""

    t: float
    reason: str
    status: str
    opt_ms: float = 0.0
    iterations: int = 0
    evaluations: int = 0
    segment: tuple[int, int] | None = None
    costs: dict = field(default_factory=dict)
    applied_t: float | None = None
    guidance: tuple[float, float, float] | None = None
    message: str = ""

    @property
    def ran(self) -> bool:
        return self.status in RAN_STATUSES


class FlightLog:
    """Everything a report is built from, appended as the mission runs."""

    def __init__(self) -> None:
        self.events: list[EventRecord] = []
        self.replans: list[ReplanRecord] = []
        self.latency_ms: dict[str, list[float]] = {name: [] for name in LATENCY_NAMES}
        self._t: list[float] = []
        self._p: list[np.ndarray] = []
        self._v: list[np.ndarray] = []
        self.clicks: list[dict] = []
        self.counters: Counter = Counter()

    def event(self, t: float, kind, gate: int | None = None, detail: str = "") -> EventRecord:
        rec = EventRecord(float(t), _name(kind), None if gate is None else int(gate), str(detail or ""))
        self.events.append(rec)
        return rec

    def replan(self, t: float, reason, status, opt_ms: float = 0.0, iterations: int = 0, evaluations: int = 0,
               segment=None, costs: dict | None = None, applied_t: float | None = None,
               guidance=None, message: str = "") -> ReplanRecord:
        rec = ReplanRecord(float(t), _name(reason), _name(status), float(opt_ms), int(iterations), int(evaluations),
                           None if segment is None else (int(segment[0]), int(segment[1])),
                           {k: float(v) for k, v in (costs or {}).items()},
                           None if applied_t is None else float(applied_t),
                           None if guidance is None else tuple(float(x) for x in guidance), str(message or ""))
        self.replans.append(rec)
        return rec

    def latency(self, name: str, ms: float) -> None:
        """One latency sample (ms); unknown names are kept too (reported as extras)."""
        ms = float(ms)
        if math.isfinite(ms):
            self.latency_ms.setdefault(name, []).append(ms)

    def sample(self, t: float, p, v=None) -> None:
        """One flown state: sim time (s), position (3,) m, velocity (3,) m/s."""
        self._t.append(float(t))
        self._p.append(np.asarray(p, dtype=float).reshape(3))
        self._v.append(np.zeros(3) if v is None else np.asarray(v, dtype=float).reshape(3))

    def click(self, record: dict) -> None:
        self.clicks.append(dict(record))

    def count(self, name: str, n: int = 1) -> None:
        self.counters[name] += n

    @property
    def flown(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(t (M,) s, p (M, 3) m, v (M, 3) m/s) of the flown samples."""
        if not self._t:
            return np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))
        return np.array(self._t), np.stack(self._p), np.stack(self._v)


def surface_hit(detail: str) -> str:
    """"hit obstacle0" from a referee collision detail such as "hit obstacle0:cylinder (clearance
    0.187 m < radius 0.2 m)": the object hit, without its shape or the figures."""
    name = str(detail).removeprefix("hit ").split(" ")[0].split(":")[0]
    return f"hit {name}" if name else "collision"


def contact_depths(t: np.ndarray, p: np.ndarray, t_collisions, signed_distance, radius: float,
                   hysteresis: float | None = None, longest_s: float = 5.0) -> list[dict]:
    """How deep each collision went, from the flown samples.

    ``t`` (M,) s and ``p`` (M, 3) m: the flown states; ``t_collisions``: the sim times the
    referee's collision events start; ``signed_distance(points (K, 3)) -> (K,)`` m, negative
    inside a solid (``World.signed_distance``); ``radius`` m: the vehicle's.  A contact lasts
    while the centre is nearer than ``radius + hysteresis`` to a surface or inside a solid
    (the referee's rule; ``hysteresis`` defaults to its ``CONTACT_HYSTERESIS_M``), at most
    ``longest_s``.  Returns per collision ``{"t", "deepest_m"
    (least signed distance of the centre: < 0 inside the solid, < radius overlapping it),
    "overlap_m" (radius - deepest_m: how far the sphere went into it), "duration_s"}``; the
    depth is that of the samples, so a coarse sampling sees a contact shallower than it was.
    """
    if hysteresis is None:
        from services.sim.referee import CONTACT_HYSTERESIS_M as hysteresis
    t, p = np.asarray(t, float), np.asarray(p, float).reshape(-1, 3)
    out = []
    for tc in t_collisions:
        k = (t >= float(tc) - 1e-9) & (t <= float(tc) + longest_s)
        if not k.any():
            out.append({"t": float(tc), "deepest_m": None, "overlap_m": None, "duration_s": None})
            continue
        tk = t[k]
        sd = np.asarray(signed_distance(p[k]), dtype=float)
        free = np.flatnonzero(sd > radius + hysteresis)
        end = int(free[0]) if free.size else sd.size
        deepest = float(sd[:max(end, 1)].min())
        out.append({"t": float(tc), "deepest_m": deepest, "overlap_m": radius - deepest,
                    "duration_s": float(tk[min(end, tk.size - 1)] - tk[0])})
    return out


def contact_extras(log: "FlightLog", scenario, world=None) -> dict:
    """Report extras from :func:`contact_depths` over a flight log's collisions: ``contacts``
    (one dict per collision) and ``max_overlap_m`` (None without a collision).  The
    scenario gives the vehicle radius and, unless ``world`` (a sim ``World``) is given, the
    geometry (built only when there is a collision)."""
    times = [e.t for e in log.events if e.kind == "collision"]
    if not times:
        return {"contacts": [], "max_overlap_m": None}
    from services.sim.vehicle import VehicleParams
    from services.sim.world import World

    world = world if world is not None else World(scenario)
    t, p, _ = log.flown
    contacts = contact_depths(t, p, times, world.signed_distance, VehicleParams.from_overrides(scenario.vehicle).radius)
    overlaps = [c["overlap_m"] for c in contacts if c["overlap_m"] is not None]
    return {"contacts": contacts, "max_overlap_m": max(overlaps) if overlaps else None}


def stats(values, keys=("mean", "median", "p95", "max")) -> dict:
    """Summary of a sample: mean, median, pNN (percentile NN), max, min; None when empty."""
    a = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    out = {}
    for k in keys:
        if a.size == 0:
            out[k] = None
        elif k == "mean":
            out[k] = float(a.mean())
        elif k == "median":
            out[k] = float(np.median(a))
        elif k == "max":
            out[k] = float(a.max())
        elif k == "min":
            out[k] = float(a.min())
        elif k.startswith("p"):
            out[k] = float(np.percentile(a, float(k[1:])))
        else:
            raise ValueError(f"unknown statistic {k!r}")
    return out


def build_report(log: FlightLog, *, scenario: str, mode: str, pilot: str, seed: int | None, deployment: str,
                 total_time_s: float, mean_speed_mps: float | None, gates_total: int,
                 end_time_s: float | None = None, include_flown: bool = True, flown_rate_hz: float = 20.0,
                 extras: dict | None = None) -> dict:
    """The flight report of one mission (contract keys first, then extras).

    ``mean_speed_mps``: the reference's mean speed (course length / total time).
    ``end_time_s``: sim time the run stopped (the flight time when it did not finish).
    ``include_flown``: add the flown path (``flown``: t, p decimated to ``flown_rate_hz``)
    for plots.  ``extras``: more keys to add (they never override contract keys).
    """
    if deployment not in ("processes", "lockstep"):
        raise ValueError(f"deployment must be 'processes' or 'lockstep', got {deployment!r}")
    kinds = Counter(e.kind for e in log.events)
    finished_at = next((e.t for e in log.events if e.kind == "finished"), None)
    passed = sorted({e.gate for e in log.events if e.kind == "gate_passed" and e.gate is not None})
    missed = sorted({e.gate for e in log.events if e.kind == "gate_missed" and e.gate is not None})
    t, p, v = log.flown
    flight_time = finished_at if finished_at is not None else (end_time_s if end_time_s is not None
                                                                 else (float(t[-1]) if t.size else None))
    ran = [r for r in log.replans if r.ran]
    latency = {}
    for name in dict.fromkeys(LATENCY_NAMES + tuple(log.latency_ms)):
        samples = log.latency_ms.get(name, [])
        latency[name] = {**stats(samples, ("p50", "p95", "p99")), "n": len(samples)}

    report = {
        "scenario": scenario,
        "mode": _name(mode),
        "pilot": pilot,
        "seed": seed,
        "deployment": deployment,
        "total_time_s": float(total_time_s),
        "mean_speed_mps": None if mean_speed_mps is None else float(mean_speed_mps),
        "finished": finished_at is not None,
        "collided": kinds["collision"] > 0,
        "collisions": int(kinds["collision"]),
        "gates_passed": len(passed),
        "gates_total": int(gates_total),
        "flight_time_s": None if flight_time is None else float(flight_time),
        "replans": len(ran),
        "opt_ms": stats([r.opt_ms for r in ran]),
        "iterations": stats([r.iterations for r in ran], ("mean", "median")),
        "latency_ms": latency,
        # extras
        "all_gates": len(passed) == int(gates_total),
        "gates_passed_list": passed,
        "gates_missed": missed,
        "out_of_bounds": kinds["out_of_bounds"] > 0,
        "timed_out": kinds["timeout"] > 0,
        "replans_by_reason": dict(Counter(r.reason for r in ran)),
        "replans_by_status": dict(Counter(r.status for r in log.replans)),
        "evaluations": stats([r.evaluations for r in ran], ("mean", "median")),
        "clicks": len(log.clicks),
        "path_length_m": float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum()) if len(p) > 1 else 0.0,
        "max_speed_mps": float(np.linalg.norm(v, axis=1).max()) if len(v) else None,
        "counters": dict(log.counters),
        "events": [{"t": e.t, "kind": e.kind, "gate": e.gate, "detail": e.detail} for e in log.events],
        "replan_log": [{"t": r.t, "reason": r.reason, "status": r.status, "opt_ms": r.opt_ms,
                        "iterations": r.iterations, "evaluations": r.evaluations,
                        "segment": None if r.segment is None else list(r.segment), "applied_t": r.applied_t,
                        "guidance": None if r.guidance is None else list(r.guidance), "costs": r.costs,
                        "message": r.message}
                       for r in log.replans],
        "click_log": log.clicks,
    }
    if include_flown and t.size:
        step = max(1, int(round((t.size / max(t[-1] - t[0], 1e-9)) / flown_rate_hz))) if t.size > 1 else 1
        idx = np.arange(0, t.size, step)
        report["flown"] = {"t": t[idx].round(4).tolist(), "p": p[idx].round(4).tolist()}
    for k, value in (extras or {}).items():
        report.setdefault(k, value)
    return report


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, Path):
        return str(x)
    if isinstance(x, enum.Enum):
        return x.value
    return x


def write_report(report: dict, path: str | Path) -> Path:
    """Write a report as JSON (parent directories created; NaN/inf -> null)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(_jsonable(report), indent=1) + "\n", encoding="utf-8")
    return path


def summary_line(report: dict) -> str:
    """A one-line human summary: gates, collisions, replans, optimizer and click latency."""
    def fmt(x, unit=""):
        return "n/a" if x is None else f"{x:.2f}{unit}"

    lat = (report.get("latency_ms") or {}).get("click_to_reply") or {}
    return (f"{report['scenario']} [{report['mode']}, {report['pilot']}, {report['deployment']}] "
            f"gates {report['gates_passed']}/{report['gates_total']}, collisions {report['collisions']}, "
            f"finished {report['finished']}, replans {report['replans']} "
            f"(opt median {fmt(report['opt_ms']['median'], ' ms')}, iters median "
            f"{fmt(report['iterations']['median'])}), click->reply p50 {fmt(lat.get('p50'), ' ms')}")
