"""``htp bench compare``: are two sets of flights different, or is it the seeds?

A closed loop with a person in it is chaotic: change one setting and most flights repeat
while a few go another way -- some better, some worse.  Over 40 seeds at 6 m/s a variant
can gain three flights and lose four (BENCHMARKS.md, "Flights").  Comparing rates alone
then reads noise as a result.  This command pairs the flights of two runs by (mode, total
time, seed), counts the pairs where only one side was ok, and gives the exact two-sided
McNemar p-value on those discordant pairs (a binomial test with p = 1/2: the chance of a
split at least this uneven if the two were the same), next to each side's rate with its
Wilson 95 % interval.  It also tallies what failed on each side (the referee's events).

Input: the output directories of ``htp bench paper`` (their ``reports/*.json``), or
directories of flight reports; several per side (one bench per seed range, say).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from collections import Counter
from pathlib import Path

from deploy.report import surface_hit

__all__ = ["add_arguments", "run", "load_flights", "flight_outcome", "compare", "wilson", "mcnemar_p", "failure_tags", "METRICS"]

METRICS = {
    "clean": "no collision and all gates",
    "collision_free": "no collision",
    "all_gates": "all gates passed",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--a", nargs="+", required=True, metavar="DIR",
                        help="the first side: bench output directories (their reports/) or report directories")
    parser.add_argument("--b", nargs="+", required=True, metavar="DIR", help="the second side, likewise")
    parser.add_argument("--names", nargs=2, default=("A", "B"), metavar=("NAME_A", "NAME_B"),
                        help="labels of the two sides in the tables (default A B)")
    parser.add_argument("--metric", choices=sorted(METRICS), default="clean",
                        help="what counts as an ok flight (default clean: " + METRICS["clean"] + ")")
    parser.add_argument("--json", type=Path, default=None, metavar="PATH", help="also write the rows as JSON")


# ----------------------------------------------------------------------------------------
# Statistics
# ----------------------------------------------------------------------------------------
def wilson(k: int, n: int, z: float = 1.959964) -> tuple[float, float]:
    """Wilson score interval (lo, hi) of a rate k / n (95 % by default); (0, 1) for n = 0."""
    if n <= 0:
        return 0.0, 1.0
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, centre - half), min(1.0, centre + half)


def mcnemar_p(b: int, c: int) -> float:
    """Exact two-sided McNemar p-value for ``b`` pairs ok only on one side and ``c`` only on the
    other: the binomial probability of a split at least as uneven with p = 1/2 (1.0 without
    discordant pairs)."""
    from scipy.stats import binomtest

    n = b + c
    return 1.0 if n == 0 else float(binomtest(min(b, c), n, 0.5).pvalue)


# ----------------------------------------------------------------------------------------
# Flights
# ----------------------------------------------------------------------------------------
def _report_files(directory: Path) -> list[Path]:
    reports = directory / "reports"
    return sorted((reports if reports.is_dir() else directory).glob("*.json"))


def flight_outcome(report: dict) -> dict:
    """A flight report's outcome: ``collision_free``, ``all_gates``, ``clean`` (both) and its
    ``failures`` (:func:`failure_tags`)."""
    collided = bool(report["collided"]) if "collided" in report else int(report["collisions"]) > 0
    all_gates = (bool(report["all_gates"]) if "all_gates" in report
                 else int(report["gates_passed"]) == int(report["gates_total"]))
    return {"collision_free": not collided, "all_gates": all_gates, "clean": all_gates and not collided,
            "failures": failure_tags(report)}


def failure_tags(report: dict) -> list[str]:
    """What went wrong in a flight, one tag per referee event: "hit gate6", "gate9 missed", ..."""
    tags = []
    for event in report.get("events") or []:
        if not isinstance(event, dict):
            continue
        kind, detail = event.get("kind"), str(event.get("detail") or "")
        if kind == "collision":
            tags.append(surface_hit(detail))
        elif kind == "gate_missed":
            tags.append(detail.split(":")[0].strip() or "gate missed")
        elif kind in ("out_of_bounds", "timeout"):
            tags.append(kind.replace("_", " "))
    return tags


def load_flights(directories, warn=print) -> dict:
    """Flights of one side: {(mode, total_time_s, seed): outcome} from the reports in
    ``directories``.  A file that is not a flight report is skipped with a warning; a
    flight found twice keeps its first report.  Raises ValueError when a directory does
    not exist or none holds a report."""
    flights, found = {}, 0
    for directory in map(Path, directories):
        if not directory.is_dir():
            raise ValueError(f"{directory}: no such directory")
        for path in _report_files(directory):
            try:
                report = json.loads(path.read_text())
                key = (str(report["mode"]), float(report["total_time_s"]), int(report["seed"]))
                outcome = flight_outcome(report)
            except (OSError, ValueError, KeyError, TypeError) as exc:
                warn(f"warning: {path}: not a flight report ({type(exc).__name__}: {exc}); skipped")
                continue
            found += 1
            if key in flights:
                warn(f"warning: {path}: {key[0]} T = {key[1]:g} s seed {key[2]} already read; skipped")
                continue
            flights[key] = outcome
    if not found:
        raise ValueError(f"no flight reports in {', '.join(map(str, directories))}")
    return flights


def compare(a: dict, b: dict, metric: str = "clean") -> list[dict]:
    """Rows per (mode, total time) and one pooled per mode, on the flights both sides flew:
    runs, ok on each side with its Wilson interval, discordant pairs and the McNemar p."""
    if metric not in METRICS:
        raise ValueError(f"metric must be one of {sorted(METRICS)}, got {metric!r}")
    paired = sorted(set(a) & set(b))
    groups: dict[tuple, list] = {}
    for key in paired:
        groups.setdefault((key[0], key[1]), []).append(key)
        groups.setdefault((key[0], None), []).append(key)
    rows = []
    for (mode, total), keys in sorted(groups.items(), key=lambda g: (g[0][0], g[0][1] is None, -(g[0][1] or 0))):
        if total is None and len({k[1] for k in keys}) < 2:
            continue       # one speed only: the pooled row would repeat it
        ok_a = sum(a[k][metric] for k in keys)
        ok_b = sum(b[k][metric] for k in keys)
        only_a = sum(a[k][metric] and not b[k][metric] for k in keys)
        only_b = sum(b[k][metric] and not a[k][metric] for k in keys)
        rows.append({"mode": mode, "total_time_s": total, "runs": len(keys), "seeds": sorted({k[2] for k in keys}),
                     "ok_a": ok_a, "ok_b": ok_b, "ci_a": wilson(ok_a, len(keys)), "ci_b": wilson(ok_b, len(keys)),
                     "only_a": only_a, "only_b": only_b, "p": mcnemar_p(only_a, only_b),
                     "failures_a": Counter(t for k in keys for t in a[k]["failures"]),
                     "failures_b": Counter(t for k in keys for t in b[k]["failures"])})
    return rows


# ----------------------------------------------------------------------------------------
# Output
# ----------------------------------------------------------------------------------------
def _seed_span(seeds: list[int]) -> str:
    if not seeds:
        return "-"
    if seeds == list(range(seeds[0], seeds[-1] + 1)):
        return f"{seeds[0]}-{seeds[-1]}" if len(seeds) > 1 else str(seeds[0])
    return f"{len(seeds)} seeds"


def _rate(k: int, n: int, ci: tuple[float, float]) -> str:
    return f"{k} / {n} ({100 * ci[0]:.0f}-{100 * ci[1]:.0f} %)"


def markdown(rows: list[dict], names=("A", "B"), metric: str = "clean") -> str:
    na, nb = names
    lines = [f"ok = {METRICS[metric]}; intervals: Wilson 95 %; p: exact McNemar on the pairs ok on one side only",
             "", f"| mode | T (s) | seeds | {na} ok | {nb} ok | ok only in {na} | ok only in {nb} | p |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        total = "all" if r["total_time_s"] is None else f"{r['total_time_s']:g}"
        lines.append(f"| {r['mode']} | {total} | {_seed_span(r['seeds'])} | {_rate(r['ok_a'], r['runs'], r['ci_a'])} | "
                     f"{_rate(r['ok_b'], r['runs'], r['ci_b'])} | {r['only_a']} | {r['only_b']} | {r['p']:.2f} |")
    tallies = [r for r in rows if r["total_time_s"] is not None and (r["failures_a"] or r["failures_b"])]
    if tallies:
        lines += ["", f"| mode | T (s) | what failed | {na} | {nb} |", "|---|---|---|---|---|"]
        for r in tallies:
            for tag in sorted(set(r["failures_a"]) | set(r["failures_b"]),
                              key=lambda t: -(r["failures_a"][t] + r["failures_b"][t])):
                lines.append(f"| {r['mode']} | {r['total_time_s']:g} | {tag} | {r['failures_a'][tag]} | "
                             f"{r['failures_b'][tag]} |")
    return "\n".join(lines)


def run(args) -> int:
    def warn(message):
        print(message, file=sys.stderr)

    try:
        a, b = load_flights(args.a, warn), load_flights(args.b, warn)
    except ValueError as exc:
        print(f"htp bench compare: {exc}", file=sys.stderr)
        return 2
    rows = compare(a, b, args.metric)
    if not rows:
        print(f"htp bench compare: the two sides share no flight (mode, total time, seed): {len(a)} and "
              f"{len(b)} flights", file=sys.stderr)
        return 2
    unpaired = len(set(a) ^ set(b))
    print(markdown(rows, tuple(args.names), args.metric))
    if unpaired:
        print(f"\n{unpaired} flights flown on one side only were left out.")
    if args.json is not None:
        out = [{**r, "failures_a": dict(r["failures_a"]), "failures_b": dict(r["failures_b"])} for r in rows]
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"metric": args.metric, "names": list(args.names), "rows": out}, indent=1))
    return 0
