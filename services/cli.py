"""The ``htp`` command: one entry point, a subcommand per service or job.

Each subcommand lives in its own module, which provides ``add_arguments(parser)`` and
``run(args) -> int``.  Modules are imported only when their subcommand runs, so
``htp --help`` stays fast and one broken service cannot break the others' commands.
"""
from __future__ import annotations

import argparse
import importlib
import logging
import sys

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "fly": ("deploy.fly", "fly one mission to its end and write the flight report"),
    "up": ("deploy.up", "start router and all services as processes; runs until Ctrl-C"),
    "bench": ("deploy.bench", "benchmarks: planner, brake, sim, mapper, latency, paper, compare, console"),
    "demo": ("deploy.demo", "offline planning demo: one guided replan around an obstacle, with a plot"),
    "router": ("deploy.router", "run a Zenoh router"),
    "sim": ("services.sim.node", "run the simulator service"),
    "mapper": ("services.mapper.node", "run the mapper service"),
    "planner": ("services.planner.node", "run the planner service"),
    "operator": ("services.operator.node", "run the operator service (pilots and console)"),
    "record": ("deploy.record", "record every message of a namespace into an MCAP file"),
    "replay": ("deploy.replay", "replay a recorded session's clicks, or re-run its replans offline"),
    "fuzz": ("deploy.fuzz", "send malformed messages to a running system and check every one is rejected"),
    "explain": ("deploy.explain", "explain each collision of a recorded flight from what the system knew and did"),
    "gaps": ("deploy.gaps", "audit a recorded session for lost, duplicated or reordered messages"),
    "certs": ("deploy.certs", "generate TLS certificates and secured configs for a multi-host deployment"),
}


def build_parser(argv: list[str]) -> tuple[argparse.ArgumentParser, str | None]:
    parser = argparse.ArgumentParser(prog="htp", description="HTP: human-guided trajectory replanning for quadrotors.")
    parser.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    # Only the chosen subcommand's module is imported; the others get a bare help line.
    chosen = next((a for a in argv if a in COMMANDS), None)
    for name, (module_name, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == chosen:
            try:
                module = importlib.import_module(module_name)
            except ImportError as exc:
                parser.exit(2, f"htp {name}: cannot load {module_name}: {exc}\n")
            module.add_arguments(p)
            p.set_defaults(_run=module.run)
    return parser, chosen


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser, _ = build_parser(argv)
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return int(args._run(args) or 0)
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
