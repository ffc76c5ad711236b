"""``htp bench planner|brake|sim|mapper|paper|compare|latency|console ...``: benchmark commands, each a table on stdout.

Each subcommand's module provides ``add_arguments(parser)`` and ``run(args) -> int`` and is
imported only when chosen (a benchmark's heavy imports never slow the others down).
"""
from __future__ import annotations

import argparse
import importlib

BENCHES: dict[str, tuple[str, str]] = {
    "planner": ("services.planner.bench", "replan suite on the changed soccer field, HTP vs Non-HG"),
    "brake": ("services.planner.bench_brake", "the safety stop's spline fit over random switch times"),
    "sim": ("services.sim.bench", "simulator step and sensor rates"),
    "mapper": ("services.mapper.bench", "depth integration and EDF tile rates"),
    "paper": ("deploy.bench_paper", "the paper's experiment: success rates and optimization times vs speed"),
    "compare": ("deploy.bench_compare", "two sets of flights, seed by seed: rates, discordant pairs, McNemar p"),
    "latency": ("deploy.bench_latency", "end-to-end latencies of the process deployment (htp fly)"),
    "console": ("services.operator.console.bench", "console video in headless chromium: shown fps and frame age"),
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="bench", metavar="BENCH", required=True)
    for name, (module_name, help_text) in BENCHES.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_bench_module=module_name)
        # every benchmark's own options; a module that fails to import only breaks its own bench
        try:
            importlib.import_module(module_name).add_arguments(p)
        except ImportError as exc:
            p.set_defaults(_bench_error=f"{module_name} is not available: {exc}")


def run(args) -> int:
    error = getattr(args, "_bench_error", None)
    if error:
        print(error)
        return 2
    return int(importlib.import_module(args._bench_module).run(args) or 0)
