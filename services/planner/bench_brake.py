"""``htp bench brake``: the safety stop's spline fit over random switch times, one row per course.

A brake (``services.planner.core._fit_brake``) replaces the trajectory from a switch time
on; the vehicle flies the new one from the moment it arrives, a few tens of ms before
the switch.  Per course and sample: switch time uniform over the mission (1 s margins),
deceleration 0.9 or 1.3 x the acceleration limit (nominal and emergency stop), onset
0.15 s.  Columns:

- ``left box %``: fits the planner refuses as unflyable (a control point farther than
  ``messages.WORLD_MARGIN_M`` outside the world box: the sim drops such a trajectory);
- ``before p50/p99/max mm``: distance between the brake and the old trajectory over the
  60 ms before the switch (what the vehicle flies between receipt and switch);
- ``C3 err``: largest mismatch of position..jerk at the switch;
- ``hold mm p99``: distance from the stop point 0.5 s after the planned stop;
- ``peak/allowed``: largest fitted acceleration over the allowed one;
- ``fit ms``: median wall time of one ``_fit_brake``.

A second table (``--tracking``, on by default) flies such brakes with the simulator's
vehicle and tracking controller (``services.sim``: the planner's promise against what the
vehicle does): a straight course at speed v0 on the x4 knot grid of a 2.5 m reference
(dt = 2.5 m / v0 / 4), the brake switched in 20 ms before its switch time, 400 Hz
physics, no wind.  Per speed, deceleration and onset: the planned stopping distance, how
far the vehicle runs past the planned stop point (``overshoot``), and the largest
distance from the brake trajectory on the way (``max err``).
"""
from __future__ import annotations

import argparse
import math
import time

import numpy as np

from common.scenario import load_scenario
from services.planner.core import PlannerCore, _fit_brake, unflyable

COURSES = ("short_course_changed:10", "soccer_field_changed:25", "soccer_field_changed:40")


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _course(text: str) -> tuple[str, float | None]:
    """``NAME`` or ``NAME:T`` -> (scenario name, total time s or None)."""
    name, _, t = text.partition(":")
    try:
        total = float(t) if t else None
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: T must be a number of seconds") from None
    if not name or (total is not None and not total > 0):
        raise argparse.ArgumentTypeError(f"{text!r}: want NAME or NAME:T with T > 0")
    return name, total


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--samples", type=_positive_int, default=600, help="brakes per course (default 600)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument("--courses", nargs="+", type=_course, default=[_course(c) for c in COURSES],
                        metavar="NAME[:T]", help="scenario name and total time s (default: "
                        + " ".join(COURSES) + ")")
    parser.add_argument("--no-tracking", dest="tracking", action="store_false",
                        help="skip the table of brakes flown by the simulator's vehicle and controller")


def measure(name: str, total_time: float | None, samples: int, seed: int) -> dict:
    """The figures of one course (see the module docstring)."""
    sc = load_scenario(name)
    core = PlannerCore(sc, total_time_s=total_time)
    ref, limit = core.reference, core.config.replan.max_accel
    rng = np.random.default_rng(seed)
    left, before, c3, hold, peak_ratio, wall = [], [], [], [], [], []
    for _ in range(samples):
        t_switch = float(rng.uniform(ref.t0 + 1.0, ref.t_end - 1.0))
        decel = limit * float(rng.choice([0.9, 1.3]))
        w0 = time.perf_counter()
        brake, t_stop, sigma_stop, peak, _ = _fit_brake(ref, t_switch, decel, decel, 0.15)
        wall.append(time.perf_counter() - w0)
        left.append(unflyable(brake, sc) is not None)
        x = np.linspace(t_switch - 0.06, t_switch, 30)
        before.append(float(np.max(np.linalg.norm(brake(x) - ref(x), axis=1))))
        c3.append(max(float(np.linalg.norm(brake(t_switch, nu) - ref(t_switch, nu))) for nu in range(4)))
        hold.append(float(np.linalg.norm(brake(min(brake.t_end, t_stop + 0.5)) - ref(sigma_stop))))
        peak_ratio.append(peak / decel)
    b = np.array(before) * 1e3
    return {"course": f"{name} T={ref.t_end - ref.t0:g}", "dt": ref.dt, "left_pct": 100.0 * float(np.mean(left)),
            "before": np.percentile(b, [50, 99, 100]), "c3": float(np.max(c3)),
            "hold_p99": 1e3 * float(np.percentile(hold, 99)), "peak": float(np.max(peak_ratio)),
            "fit_ms": 1e3 * float(np.median(wall))}


TRACK_SPEEDS = (4.3, 6.0)            # m/s, the paper's middle and top mean speeds
TRACK_DECELS = (0.9, 1.3)            # x max_accel: the planner's nominal and emergency stops
TRACK_ONSETS = (0.1, 0.15, 0.2, 0.25, 0.3)   # s


def track_brake(speed: float, decel: float, onset_s: float, h: float = 1.0 / 400.0) -> dict:
    """A brake at ``decel`` m/s^2 with ``onset_s`` from ``speed`` m/s on a straight course,
    flown by the simulator's vehicle and controller (imported here: a bench of the
    planner's brake against the vehicle, not planner code).  Returns planned stopping
    distance, overshoot past the planned stop point and largest tracking error, m."""
    from common.bspline import fit_uniform
    from services.planner.core import brake_trajectory
    from services.sim.controller import ControllerGains, TrackingController
    from services.sim.vehicle import Quadrotor, VehicleParams

    dt = 2.5 / speed / 4.0
    t_switch, ramp = 3.0, 1.5                    # s: the switch, the speed-up from rest before it
    n_seg = int(math.ceil(8.0 / dt))
    t = np.linspace(0.0, n_seg * dt, 4000)
    s = np.where(t < ramp, speed * t ** 2 / (2.0 * ramp), speed * (t - ramp / 2.0))
    course = fit_uniform(t, np.stack([s, np.zeros_like(s), np.full_like(s, 2.0)], axis=1), 0.0, dt, n_seg + 5,
                         regularization=1e-8)
    brake, t_stop, _ = brake_trajectory(course, t_switch, decel, onset_s)
    params = VehicleParams()
    vehicle = Quadrotor(params, course(0.0), 0.0)
    controller = TrackingController(params, ControllerGains())
    controller.set_trajectory(course)
    p_stop, switched, far, err, tt = brake(brake.t_end), False, -math.inf, 0.0, 0.0
    while tt < t_stop + 1.5:
        if not switched and tt >= t_switch - 0.02:
            controller.set_trajectory(brake)
            switched = True
        vehicle.step(controller.update(vehicle.state(tt)), h)
        tt += h
        if switched:
            far = max(far, float(vehicle.p[0]))
            err = max(err, float(np.linalg.norm(vehicle.p - brake(min(tt, brake.t_end)))))
    return {"stop_m": float(p_stop[0] - course(t_switch)[0]), "overshoot_m": far - float(p_stop[0]), "max_err_m": err}


def _print_tracking(limit: float) -> None:
    print("\nbrakes flown by the simulator's vehicle and controller (straight course, x4 grid):\n")
    print("| v0 m/s | decel m/s^2 | onset s | planned stop m | overshoot m | stop + overshoot m | max err m |")
    print("|---|---|---|---|---|---|---|")
    for speed in TRACK_SPEEDS:
        for fraction in TRACK_DECELS:
            for onset in TRACK_ONSETS:
                r = track_brake(speed, fraction * limit, onset)
                print(f"| {speed:g} | {fraction * limit:g} | {onset:g} | {r['stop_m']:.2f} | {r['overshoot_m']:.3f} | "
                      f"{r['stop_m'] + r['overshoot_m']:.2f} | {r['max_err_m']:.3f} |")


def run(args) -> int:
    print(f"brake fits: {args.samples} random switches per course, seed {args.seed}\n")
    print("| course | dt s | left box % | before p50/p99/max mm | C3 err | hold mm p99 | peak/allowed | fit ms |")
    print("|---|---|---|---|---|---|---|---|")
    for name, total in args.courses:
        try:
            r = measure(name, total, args.samples, args.seed)
        except (OSError, ValueError) as exc:
            print(f"htp bench brake: {exc}")
            return 2
        p50, p99, mx = r["before"]
        print(f"| {r['course']} | {r['dt']:.3f} | {r['left_pct']:.1f} | {p50:.2f} / {p99:.2f} / {mx:.2f} | "
              f"{r['c3']:.1e} | {r['hold_p99']:.1f} | {r['peak']:.3f} | {r['fit_ms']:.1f} |")
    if getattr(args, "tracking", True):
        from services.planner.config import PlannerConfig

        _print_tracking(PlannerConfig().replan.max_accel)
    return 0
