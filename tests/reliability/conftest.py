"""A live process deployment for the reliability tests: router + services as their own
processes (deploy.up.ProcessGroup, the same as ``htp up`` / ``htp fly``), plus an observer
on the bus that keeps every state, event, trajectory, planner log and metrics message."""
from __future__ import annotations

import os
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from common import messages as msgs
from common.transport import Bus, TransportConfig, free_port, wait_for_services

REPO = Path(__file__).resolve().parents[2]
SCENARIOS = REPO / "services" / "sim" / "scenarios"
TERMINAL = {"finished", "timeout", "out_of_bounds"}


@dataclass
class Observed:
    """What the observer heard (appended from zenoh threads; read under ``lock``)."""

    states: list = field(default_factory=list)         # msgs.State
    events: list = field(default_factory=list)         # msgs.Event
    trajectories: list = field(default_factory=list)   # (receive wall ns, msgs.TrajectoryMsg)
    planner_logs: list = field(default_factory=list)   # msgs.PlannerLog
    metrics: dict = field(default_factory=dict)        # service -> [msgs.Metrics]
    clicks: list = field(default_factory=list)         # (receive wall ns, msgs.Click)
    tiles: list = field(default_factory=list)          # (receive wall ns, tile seq)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def kinds(self) -> list[str]:
        with self.lock:
            return [e.kind.value for e in self.events]

    def last_state(self):
        with self.lock:
            return self.states[-1] if self.states else None

    def counters(self, service: str) -> dict:
        """The newest counters a service reported (its totals so far)."""
        with self.lock:
            ms = self.metrics.get(service) or []
            return dict(ms[-1].counters) if ms else {}


class LiveSystem:
    """Router + mapper + planner + operator + sim as processes on a free loopback port."""

    def __init__(self, tmp_path: Path, scenario: str = "short_course.toml", *, pilot: str = "synthetic",
                 mode: str = "htp", rtf: float = 1.0, total_time: float | None = None, max_restarts: int = 0,
                 seed: int = 0, sim_extra: list[str] = (), planner_extra: list[str] = (), secure: bool = False,
                 record: Path | None = None):
        from deploy.up import ProcessGroup, service_specs

        self.tmp_path = Path(tmp_path)
        self.ns = f"rel{os.getpid() % 1000}x{free_port() % 1000}"
        port = free_port()
        self.certs_dir: Path | None = None
        if secure:
            # mutual TLS + access control: every process uses its own bundle from `htp certs`
            from deploy import certs

            self.certs_dir = self.tmp_path / "certs"
            certs.generate(self.certs_dir, ns=self.ns, port=port)
            self.endpoint = f"tls/127.0.0.1:{port}"
        else:
            self.endpoint = f"tcp/127.0.0.1:{port}"
        self.group = ProcessGroup(self.tmp_path / "logs", log_level="INFO")
        specs = service_specs(scenario=str(SCENARIOS / scenario), mode=mode, pilot=pilot, seed=seed,
                              total_time=total_time, rtf=rtf, router_listen=[self.endpoint],
                              connect=[self.endpoint], ns=self.ns, console_port=0, max_restarts=max_restarts,
                              sim_extra=list(sim_extra), planner_extra=list(planner_extra),
                              zenoh_config_dir=self.certs_dir)
        self.specs = {s.name: s for s in specs}
        self.record_path = record
        if record is not None:
            # `htp record` as its own process, started before the services (so it hears
            # everything they publish) and stopped after them (their final metrics)
            from deploy.up import ServiceSpec

            self.specs["record"] = ServiceSpec("record", ["record", "--out", str(record), "--connect", self.endpoint,
                                                          "--ns", self.ns, "--zenoh-mode", "client"], max_restarts)
        self.observed = Observed()
        self.bus: Bus | None = None

    # -- life cycle ------------------------------------------------------------------
    def start(self, timeout: float = 120.0) -> None:
        self.group.start(self.specs["router"])
        time.sleep(0.5)
        self.bus = Bus.open(self.client_config("recorder"), "observer")
        o = self.observed

        def keep(target):
            def on(msg, key, recv_ns):
                with o.lock:
                    target(msg, recv_ns)
            return on

        self.bus.subscribe(msgs.State, keep(lambda m, _: o.states.append(m)))
        self.bus.subscribe(msgs.Event, keep(lambda m, _: o.events.append(m)))
        self.bus.subscribe(msgs.TrajectoryMsg, keep(lambda m, ns: o.trajectories.append((ns, m))))
        self.bus.subscribe(msgs.PlannerLog, keep(lambda m, _: o.planner_logs.append(m)))
        self.bus.subscribe(msgs.Metrics, keep(lambda m, _: o.metrics.setdefault(m.service, []).append(m)))
        self.bus.subscribe(msgs.Click, keep(lambda m, ns: o.clicks.append((ns, m))))
        self.bus.subscribe(msgs.EdfTile, keep(lambda m, ns: o.tiles.append((ns, m.seq))))
        if "record" in self.specs:
            self.group.start(self.specs["record"])
            missing = wait_for_services(self.bus.session, self.ns, ["record"], timeout)
            assert not missing, self.logs("record")
        for name in ("mapper", "planner", "operator", "sim"):
            self.group.start(self.specs[name])
        missing = wait_for_services(self.bus.session, self.ns, ["mapper", "planner", "operator", "sim"], timeout)
        assert not missing, f"{missing} did not come up:\n" + "\n".join(
            f"--- {n} ---\n{self.group.tail(n, 40)}" for n in missing)

    def client_config(self, identity: str) -> TransportConfig:
        """How a test process joins this system (with ``identity``'s bundle when secured)."""
        cfg = None if self.certs_dir is None else self.certs_dir / identity / "zenoh.json5"
        return TransportConfig(mode="client", connect=(self.endpoint,), ns=self.ns, config_file=cfg)

    def stop_services(self) -> None:
        """Stop the services (each flushes its final metrics), then the recorder, if any."""
        self.group.stop(["operator", "planner", "mapper", "sim"])
        if "record" in self.specs:
            time.sleep(0.5)
            self.group.stop(["record"])

    def close(self) -> None:
        try:
            self.group.stop()
        finally:
            if self.bus is not None:
                self.bus.close()

    # -- faults ----------------------------------------------------------------------
    def pid(self, name: str) -> int:
        return self.group.procs[name].popen.pid

    def kill(self, name: str) -> None:
        """SIGKILL one service process (by its pid) and reap it."""
        proc = self.group.procs[name].popen
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)

    def restart(self, name: str) -> None:
        self.group.start(self.specs[name])

    def alive(self) -> set[str]:
        assert self.bus is not None
        return self.bus.alive_services(timeout=1.0)

    # -- waiting ---------------------------------------------------------------------
    def wait_until(self, predicate, timeout: float, poll: float = 0.05) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return True
            time.sleep(poll)
        return predicate()

    def wait_sim_time(self, t: float, timeout: float) -> bool:
        return self.wait_until(lambda: (s := self.observed.last_state()) is not None and s.t >= t, timeout)

    def ended(self) -> bool:
        return bool(TERMINAL & set(self.observed.kinds()))

    def logs(self, *names: str, lines: int = 30) -> str:
        return "\n".join(f"--- {n} ---\n{self.group.tail(n, lines)}" for n in (names or self.specs))


def positions(states) -> np.ndarray:
    return np.array([s.p for s in states]) if states else np.zeros((0, 3))


@pytest.fixture
def live_system(tmp_path):
    """A factory: ``live_system(scenario=..., ...)`` -> started LiveSystem (closed after the test)."""
    systems: list[LiveSystem] = []

    def make(**kwargs) -> LiveSystem:
        system = LiveSystem(tmp_path, **kwargs)
        systems.append(system)
        system.start()
        return system

    yield make
    for s in systems:
        s.close()
