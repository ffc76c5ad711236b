"""``htp up``: start the router and every service as separate processes, for interactive use.

Each process writes one log file (``out/logs/<service>.log``).  ``htp up`` waits for every
liveliness token (``htp/<ns>/alive/<service>``), prints where the console is, restarts a
service that crashes (at most ``--max-restarts`` times each), and on Ctrl-C (SIGINT) or
SIGTERM stops the services in reverse order (operator first, router last): SIGINT, then
SIGTERM, then SIGKILL for a process that does not exit within its grace period.

:class:`ProcessGroup` is shared with ``htp fly`` (deploy/fly.py).
"""
from __future__ import annotations

import argparse
import logging
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from common.transport import (DEFAULT_ROUTER_ENDPOINT, Shutdown, TransportConfig, open_session, transport_args,
                              wait_for_services)

log = logging.getLogger("htp.up")

SERVICES = ("router", "mapper", "planner", "operator", "sim")   # start order; stop order is the reverse

# The sim stands for the world (physics, cameras) and the synthetic pilot for a person: on a
# vehicle neither runs on its computer.  On one machine they share its cores with the system
# under test, and a frame rendered while a replan runs delays the replan (2 cores: the sim
# alone takes 40-70 % of one).  A lower CPU priority for them lets the system under test go
# first when both want a core (measured: within the run-to-run noise, BENCHMARKS.md "Latency")
# without starving them: the sim keeps its clock (it re-anchors only when 50 ms behind, counted
# as late_steps) and the CPU is 20-40 % idle in a flight.
SIMULATED_NICE = 5


@dataclass
class ServiceSpec:
    """One process: ``name`` (its liveliness name), the ``htp`` subcommand arguments and
    how many times it may be restarted after a crash."""

    name: str
    argv: list[str]
    max_restarts: int = 3
    restart: bool = True           # restart after a crash (not after a clean exit)
    grace_s: float = 5.0           # s between SIGINT and SIGTERM (and SIGTERM and SIGKILL)
    nice: int = 0                  # niceness added to the process (see SIMULATED_NICE)


@dataclass
class _Proc:
    spec: ServiceSpec
    popen: subprocess.Popen
    log_file: object
    restarts: int = 0
    started_at: float = field(default_factory=time.monotonic)


def htp_command(argv: list[str], log_level: str = "INFO") -> list[str]:
    """The command line running ``htp <argv>`` with this interpreter."""
    return [sys.executable, "-m", "services.cli", "--log-level", log_level, *argv]


class ProcessGroup:
    """Starts, watches and stops a set of ``htp`` service processes (one log file each)."""

    def __init__(self, log_dir: str | Path, log_level: str = "INFO", env: dict | None = None):
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.log_level = log_level
        self.env = {**os.environ, **(env or {})}
        self.env.setdefault("PYTHONUNBUFFERED", "1")
        self.procs: dict[str, _Proc] = {}
        self.crashes: list[tuple[str, int]] = []

    def log_path(self, name: str) -> Path:
        return self.log_dir / f"{name}.log"

    def start(self, spec: ServiceSpec) -> None:
        log_file = self.log_path(spec.name).open("ab")
        log_file.write(f"\n===== {time.strftime('%Y-%m-%d %H:%M:%S')} htp {' '.join(spec.argv)}\n".encode())
        log_file.flush()
        # Own session: a Ctrl-C in the terminal reaches only us, and we stop the children in order.
        popen = subprocess.Popen(htp_command(spec.argv, self.log_level), stdout=log_file, stderr=subprocess.STDOUT,
                                 stdin=subprocess.DEVNULL, env=self.env, start_new_session=True,
                                 cwd=Path(__file__).resolve().parent.parent)
        if spec.nice:
            try:
                os.setpriority(os.PRIO_PROCESS, popen.pid, os.getpriority(os.PRIO_PROCESS, 0) + spec.nice)
            except OSError as exc:      # not permitted here: it runs at our priority
                log.warning("%s: cannot set its niceness (+%d): %s", spec.name, spec.nice, exc)
        old = self.procs.get(spec.name)
        self.procs[spec.name] = _Proc(spec, popen, log_file, restarts=old.restarts if old else 0)
        log.debug("started %s (pid %d)", spec.name, popen.pid)

    def poll(self) -> list[str]:
        """Restart crashed services (bounded); returns the names that exited for good."""
        gone = []
        for name, proc in list(self.procs.items()):
            rc = proc.popen.poll()
            if rc is None:
                continue
            if rc == 0 or not proc.spec.restart:
                gone.append(name)
                continue
            self.crashes.append((name, rc))
            if proc.restarts >= proc.spec.max_restarts:
                log.error("%s exited with %s and has been restarted %d times: giving up (log: %s)",
                          name, rc, proc.restarts, self.log_path(name))
                proc.spec.restart = False
                gone.append(name)
                continue
            proc.restarts += 1
            log.warning("%s exited with %s; restarting (%d/%d, log: %s)", name, rc, proc.restarts,
                        proc.spec.max_restarts, self.log_path(name))
            proc.log_file.close()
            self.start(proc.spec)
        return gone

    def alive(self, name: str) -> bool:
        proc = self.procs.get(name)
        return proc is not None and proc.popen.poll() is None

    def returncode(self, name: str) -> int | None:
        proc = self.procs.get(name)
        return None if proc is None else proc.popen.poll()

    def stop(self, names: list[str] | None = None) -> dict[str, int | None]:
        """Stop ``names`` (default: all, in reverse start order): SIGINT, wait, SIGTERM, wait,
        SIGKILL.  Returns each one's exit code."""
        order = names if names is not None else list(reversed(list(self.procs)))
        codes = {}
        for name in order:
            proc = self.procs.get(name)
            if proc is None:
                continue
            proc.spec.restart = False
            codes[name] = self._stop_one(proc)
            proc.log_file.close()
        return codes

    def _stop_one(self, proc: _Proc) -> int | None:
        p = proc.popen
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            if p.poll() is not None:
                break
            try:
                p.send_signal(sig)
            except ProcessLookupError:
                break
            try:
                p.wait(timeout=proc.spec.grace_s)
            except subprocess.TimeoutExpired:
                log.warning("%s did not stop after %s; escalating", proc.spec.name, sig.name)
        try:
            return p.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            return None

    def tail(self, name: str, lines: int = 20) -> str:
        try:
            return "\n".join(self.log_path(name).read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""


def service_specs(*, scenario: str, mode: str, pilot: str, seed: int, total_time: float | None, rtf: float,
                  router_listen: list[str], connect: list[str], ns: str, console_port: int, max_restarts: int,
                  sim_extra: list[str] = (), operator_extra: list[str] = (), planner_extra: list[str] = (),
                  mapper_extra: list[str] = (), with_router: bool = True, wait_for_operator: bool = True,
                  zenoh_config_dir: Path | None = None) -> list[ServiceSpec]:
    """The router + four services, connected to the router (one spec each)."""
    def cfg(name):
        if zenoh_config_dir is None:
            return []
        return ["--zenoh-config", str(Path(zenoh_config_dir) / name / "zenoh.json5")]

    tc = TransportConfig(mode="client", connect=tuple(connect), ns=ns)
    t_args = transport_args(tc)
    tt = [] if total_time is None else ["--total-time", str(total_time)]
    specs = []
    if with_router:
        specs.append(ServiceSpec("router", ["router", *sum((["--listen", ep] for ep in router_listen), []),
                                            "--ns", ns, *cfg("router")], max_restarts))
    specs += [
        ServiceSpec("mapper", ["mapper", "--scenario", scenario, *t_args, *cfg("mapper"), *mapper_extra],
                    max_restarts),
        ServiceSpec("planner", ["planner", "--scenario", scenario, *tt, *t_args, *cfg("planner"), *planner_extra],
                    max_restarts),
        ServiceSpec("operator", ["operator", "--scenario", scenario, "--mode", mode, "--pilot", pilot,
                                 "--seed", str(seed), "--console-port", str(console_port), *t_args,
                                 *cfg("operator"), *operator_extra], max_restarts),
        ServiceSpec("sim", ["sim", "--scenario", scenario, "--seed", str(seed), "--rtf", str(rtf), *tt,
                            "--wait-for", "mapper,planner" + (",operator" if wait_for_operator else ""),
                            *t_args, *cfg("sim"), *sim_extra], max_restarts, nice=SIMULATED_NICE),
    ]
    return specs


def _console_url(group: ProcessGroup, _port: int | None = None, wait_s: float = 15.0) -> str:
    """The console URL the operator printed in its log (its own: the port may have been
    chosen freely, the token generated), or where to look if it has not printed one within
    ``wait_s``.  Only the current run counts: the log file is appended to, run after run.
    (``_port`` is unused, kept for the callers.)"""
    deadline = time.monotonic() + wait_s
    while True:
        lines = group.tail("operator", 200).splitlines()
        starts = [i for i, line in enumerate(lines) if line.startswith("===== ")]
        for line in reversed(lines[starts[-1] + 1:] if starts else lines):
            if "htp operator console:" in line:
                return line.split("htp operator console:", 1)[1].strip()
        if time.monotonic() >= deadline:
            return f"(not printed yet: see {group.log_path('operator')})"
        time.sleep(0.1)


def console_args(bind: str, token: str | None, no_token: bool = False) -> list[str]:
    """The operator's console options for ``htp up``.  Off loopback without a token, one is
    generated here (not by the operator) so that a restarted operator keeps the same URL.
    Raises ValueError (the reason) for --console-no-token off loopback or a bad token."""
    from services.operator.node import console_token

    token, _generated = console_token(bind, token, no_token)
    out = ["--console-bind", bind]
    if token is not None:
        out += ["--console-token", token]
    if no_token:
        out.append("--console-no-token")
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="services/sim/scenarios/soccer_field_changed.toml",
                        help="scenario name or TOML (default: the changed soccer field)")
    parser.add_argument("--mode", choices=("htp", "non_hg"), default="htp", help="htp or non_hg (default htp)")
    parser.add_argument("--pilot", default="console", help="synthetic | replay:PATH | console | none")
    parser.add_argument("--total-time", type=float, default=None, help="mission total time, s")
    parser.add_argument("--seed", type=int, default=0, help="seed of the pilot and the sim (default 0)")
    parser.add_argument("--rtf", type=float, default=1.0, help="sim real-time factor")
    parser.add_argument("--ns", default="uav0", help="key namespace htp/<ns>/... (default uav0)")
    parser.add_argument("--router", default=DEFAULT_ROUTER_ENDPOINT,
                        help=f"router endpoint to listen on and connect to (default {DEFAULT_ROUTER_ENDPOINT})")
    parser.add_argument("--console-port", type=int, default=8080, help="port of the browser console (default 8080)")
    parser.add_argument("--console-bind", default="127.0.0.1",
                        help="console HTTP bind address (off loopback a token is generated unless given)")
    parser.add_argument("--console-token", default=None, help="console access token (>= 16 characters)")
    parser.add_argument("--console-no-token", action="store_true",
                        help="no console token (refused unless the console binds loopback)")
    parser.add_argument("--logs", type=Path, default=Path("out/logs"), help="one log file per service here")
    parser.add_argument("--max-restarts", type=int, default=3, help="restarts per crashed service")
    parser.add_argument("--startup-timeout", type=float, default=120.0, help="s to wait for every token")


def run(args) -> int:
    try:
        operator_extra = console_args(args.console_bind, args.console_token, args.console_no_token)
    except ValueError as exc:
        print(f"htp up: {exc}", flush=True)
        return 2
    shutdown = Shutdown()
    group = ProcessGroup(args.logs, log_level=args.log_level)
    specs = service_specs(scenario=args.scenario, mode=args.mode, pilot=args.pilot, seed=args.seed,
                          total_time=args.total_time, rtf=args.rtf, router_listen=[args.router],
                          connect=[args.router], ns=args.ns, console_port=args.console_port,
                          max_restarts=args.max_restarts, operator_extra=operator_extra,
                          # a person flies: the sim clock waits for the page's start button
                          sim_extra=["--wait-start"] if args.pilot == "console" else [])
    for spec in specs:
        group.start(spec)
    print(f"htp up: logs in {args.logs}/ (router, mapper, planner, operator, sim)", flush=True)
    session = None
    try:
        time.sleep(0.3)
        session = open_session(TransportConfig(mode="client", connect=(args.router,), ns=args.ns))
        missing = wait_for_services(session, args.ns, [s.name for s in specs], args.startup_timeout, stop=shutdown)
        if shutdown.requested:
            return 130
        if missing:
            print(f"htp up: {', '.join(sorted(missing))} did not come up; see their logs", flush=True)
        else:
            print("htp up: all services alive", flush=True)
        if args.pilot == "console":
            print(f"htp up: console at {_console_url(group)}", flush=True)
            print("htp up: the mission starts from the page (Start button or S); the sim clock waits until then",
                  flush=True)
        print("htp up: Ctrl-C stops everything", flush=True)
        while not shutdown.wait(0.5):
            gone = group.poll()
            if "sim" in gone and group.returncode("sim") == 0:
                log.info("the sim exited cleanly")
            if set(gone) >= {s.name for s in specs}:
                print("htp up: every service has exited", flush=True)
                break
    finally:
        print("htp up: stopping", flush=True)
        if session is not None:
            session.close()
        codes = group.stop()
        print("htp up: stopped (" + ", ".join(f"{k} {v}" for k, v in codes.items()) + ")", flush=True)
    return 0
