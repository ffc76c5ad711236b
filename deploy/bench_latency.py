"""``htp bench latency``: end-to-end latencies of the process deployment, as a table.

Flies whole missions through ``htp fly`` (separate processes over Zenoh, free loopback
ports) and prints, per latency, the sample count, median, p95, p99 and max in ms, from the
message stamps the nodes measure (see deploy/fly.py), plus the flight outcome:

- click_to_reply: click stamp -> replan reply at the operator (target p50 <= 10 ms, p99 <= 30 ms);
- depth_to_tile: depth cloud stamp -> its last changed tile published (target p50 <= 30 ms);
- tile_to_planner: tile stamp -> applied to the planner's map;
- replan_to_applied: replan request (or obstacle detection) -> trajectory taken by the sim.

Default: the changed soccer field at T = 35 s (4.30 m/s), synthetic pilot, one run.
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from common.settings import add_variant_arguments

NAMES = ("click_to_reply", "depth_to_tile", "tile_to_planner", "replan_to_applied")
# their parts, as the nodes measure them: click stamp -> query sent (operator), -> query received,
# queued, optimized and replied (planner), reply sent -> received (operator); depth stamp ->
# integration start, integration, and depth stamp -> the tiles of its new obstacle voxels out
# (published before the clearing: MapperCore.integrate) (mapper)
PARTS = ("operator_send", "request_to_planner", "planner_queue", "planner_serve", "reply_transport",
         "depth_wait", "depth_integrate", "depth_to_added")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="services/sim/scenarios/soccer_field_changed.toml",
                        help="scenario name or TOML (default: the changed soccer field)")
    parser.add_argument("--total-time", type=float, default=35.0, help="mission time, s (35 s = 4.30 m/s)")
    parser.add_argument("--mode", choices=("htp", "non_hg"), default="htp",
                        help="htp: guided by the pilot; non_hg: the baseline, no guidance (default htp)")
    parser.add_argument("--pilot", default="synthetic", help="synthetic | replay:PATH | none (default synthetic)")
    parser.add_argument("--runs", type=int, default=1, help="flights, one per seed (default 1)")
    parser.add_argument("--seed", type=int, default=0, help="first seed; run i uses seed + i")
    parser.add_argument("--quick", action="store_true", help="short_course_changed at its own mission time")
    parser.add_argument("--out", type=Path, default=Path("out/bench-latency"), help="reports and logs here")
    parser.add_argument("--sessions", action="store_true",
                        help="also record every flight's session beside its report (OUT/runN.mcap, FPV and "
                             "depth left out: for htp explain OUT/*.mcap); the recorder is one more subscriber")
    add_variant_arguments(parser)
    parser.add_argument("--transport", action="store_true",
                        help="only the bus: get round trips through a router to a worker-thread queryable")


def transport_round_trips(n: int = 500) -> dict[str, np.ndarray]:
    """Round-trip times (ms) of gets through a router between two client sessions: a
    queryable replying on the zenoh thread, and one handing the query to a worker thread
    that replies (the planner's pattern); blocking and callback gets."""
    import threading
    import time

    from common.transport import Bus, TransportConfig, loopback_endpoint, open_session

    ep = loopback_endpoint()
    router = open_session(TransportConfig(mode="router", listen=(ep,)))
    a = Bus.open(TransportConfig(mode="client", connect=(ep,), ns="bench"), "server")
    b = Bus.open(TransportConfig(mode="client", connect=(ep,), ns="bench"), "client")
    cv, jobs = threading.Condition(), []

    def worker():
        while True:
            with cv:
                while not jobs:
                    cv.wait()
                q = jobs.pop()
            if q is None:
                return
            q.reply(a.keys.key("worker"), b"reply")
            q.drop()

    th = threading.Thread(target=worker, daemon=True)
    th.start()

    def to_worker(q):
        with cv:
            jobs.append(q)
            cv.notify()

    a.queryable(a.keys.key("direct"), lambda q: q.reply(a.keys.key("direct"), b"reply"))
    a.queryable(a.keys.key("worker"), to_worker)
    time.sleep(0.5)
    out = {}
    try:
        for name in ("direct", "worker"):
            ts = []
            for _ in range(n):
                t0 = time.perf_counter()
                b.get(b.keys.key(name), b"request", timeout=2.0)
                ts.append((time.perf_counter() - t0) * 1e3)
            out[f"get -> {name} queryable"] = np.array(ts[20:])
        ts, done = [], threading.Event()
        for _ in range(n):
            done.clear()
            t0 = time.perf_counter()
            got = []
            b.get_async(b.keys.key("worker"), lambda r, ns: (got.append(time.perf_counter()), done.set()),
                        payload=b"request")
            done.wait(2.0)
            if got:
                ts.append((got[0] - t0) * 1e3)
        out["callback get -> worker queryable"] = np.array(ts[20:])
    finally:
        with cv:
            jobs.append(None)
            cv.notify()
        b.close()
        a.close()
        router.close()
    return out


def run(args) -> int:
    from tqdm import tqdm
    from tqdm.contrib.logging import logging_redirect_tqdm

    from deploy import fly

    if args.transport:
        rows = transport_round_trips()
        print(f"{'round trip, ms':<36}{'n':>6}{'median':>9}{'p95':>9}{'p99':>9}")
        for name, a in rows.items():
            print(f"{name:<36}{a.size:>6}{np.median(a):>9.2f}{np.percentile(a, 95):>9.2f}{np.percentile(a, 99):>9.2f}")
        return 0

    fly.check_settings(args, prog="htp bench latency")
    scenario, total = args.scenario, args.total_time
    if args.quick:
        scenario, total = "services/sim/scenarios/short_course_changed.toml", None
    samples = {name: [] for name in NAMES + PARTS}
    outcomes = []
    # a bar over the flights (a 32-flight bench takes half an hour); the flights' own log lines
    # go through it, above the bar
    with logging_redirect_tqdm(), tqdm(total=args.runs, desc="bench latency", unit="flight",
                                       dynamic_ncols=True) as bar:
        for i in range(args.runs):
            report = _fly_one(args, i, scenario, total)
            if report is None:
                print(f"run {i}: the deployment did not come up (logs in {args.out / f'run{i}-logs'})")
                return 1
            outcomes.append(report)
            # the raw samples are not in the report; re-read them from the per-run summary
            for name in NAMES + PARTS:
                samples[name].extend(_samples(report, name))
            bar.set_postfix_str(f"seed {report['seed']}: gates {report['gates_passed']}/{report['gates_total']}"
                                f"{' COLLISION' if report['collisions'] else ''}")
            bar.update()
    variant = "".join(f", {what} {' '.join(items)}" for what, items in (
        ("planner", args.planner_set), ("sim", args.sim_set), ("operator", args.operator_set),
        ("pilot", args.pilot_set)) if items)
    print(f"\nlatency, ms ({args.runs} run(s) of {Path(scenario).stem}, {args.mode}, {args.pilot} pilot, "
          f"processes{variant})")
    print(f"{'latency':<20}{'n':>7}{'median':>9}{'p95':>9}{'p99':>9}{'max':>9}")
    for name in NAMES + PARTS:
        if name == PARTS[0]:
            print("  parts:")
        a = np.asarray(samples[name], dtype=float)
        if a.size == 0:
            print(f"{name:<20}{0:>7}{'-':>9}{'-':>9}{'-':>9}{'-':>9}")
            continue
        print(f"{name:<20}{a.size:>7}{np.median(a):>9.1f}{np.percentile(a, 95):>9.1f}"
              f"{np.percentile(a, 99):>9.1f}{a.max():>9.1f}")
    print(f"\n{'run':<5}{'seed':>5}{'gates':>8}{'collisions':>12}{'finished':>10}{'replans':>9}{'wall s':>8}")
    for i, r in enumerate(outcomes):
        print(f"{i:<5}{r['seed']:>5}{r['gates_passed']:>5}/{r['gates_total']:<2}{r['collisions']:>12}"
              f"{str(r['finished']):>10}{r['replans']:>9}{r.get('wall_time_s', math.nan):>8.0f}")
    (args.out / "latency.json").write_text(json.dumps({n: samples[n] for n in NAMES + PARTS}) + "\n")
    return 0


def _fly_one(args, i: int, scenario: str, total: float | None) -> dict | None:
    """Flight ``i`` of the bench (seed ``args.seed + i``) through ``htp fly``; its report, or None
    when the deployment did not come up."""
    from deploy import fly

    fa = argparse.Namespace(scenario=scenario, mode=args.mode, pilot=args.pilot, total_time=total,
                            seed=args.seed + i, lockstep=False, report=args.out / f"run{i}.json", rtf=1.0,
                            timeout=None, logs=args.out / f"run{i}-logs",
                            record=args.out / f"run{i}.mcap" if args.sessions else None,
                            record_exclude=None,
                            connect=None, console_port=0, sim_set=list(args.sim_set),
                            planner_set=list(args.planner_set), operator_set=list(args.operator_set),
                            pilot_set=list(args.pilot_set))
    return fly.fly_processes(fa)


def _samples(report: dict, name: str) -> list[float]:
    return list(report.get("latency_samples_ms", {}).get(name, []))
