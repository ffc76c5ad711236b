"""Service crashes mid-flight (kill -9), process deployment on loopback.

- planner killed: the vehicle keeps flying its last valid trajectory; when a trajectory
  runs out it brakes and holds position (no collision); the restarted planner comes back
  (reference, map snapshot) and the flight completes;
- mapper killed: the planner keeps its tiles and the flight goes on; the restarted mapper
  publishes tiles again;
- operator killed: the flight continues autonomously; the restarted operator resumes;
- ``htp up`` restarts a crashed service by itself, up to its limit, and says so.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from common import messages as msgs
from common.bspline import UniformBSpline, fit_uniform
from common.scenario import load_scenario
from common.transport import Bus, TransportConfig, free_port, wait_for_services

REPO = Path(__file__).resolve().parents[2]
SCENARIOS_DIR = REPO / "services" / "sim" / "scenarios"
SHORT = "short_course.toml"

pytestmark = [pytest.mark.timeout(300), pytest.mark.slow]


def _gates(name: str = SHORT) -> int:
    return len(load_scenario(str(SCENARIOS_DIR / name)).gates)


def _assert_completed(system, n_gates: int) -> None:
    assert system.wait_until(system.ended, 120.0), system.logs()
    kinds = system.observed.kinds()
    with system.observed.lock:
        told = [(round(e.t, 2), e.kind.value, e.gate, e.detail) for e in system.observed.events]
    assert "collision" not in kinds, told
    assert "finished" in kinds, kinds
    assert kinds.count("gate_passed") == n_gates, kinds


def _tracking_error(system, traj: UniformBSpline, t_from: float, t_to: float) -> float:
    with system.observed.lock:
        states = [s for s in system.observed.states if t_from <= s.t <= t_to]
    assert states, "no states in the window"
    t = np.array([s.t for s in states])
    p = np.array([s.p for s in states])
    return float(np.max(np.linalg.norm(p - traj(np.clip(t, traj.t0, traj.t_end)), axis=1)))


def test_planner_killed_vehicle_keeps_last_trajectory_and_restarted_planner_completes(live_system):
    # a slower mission (20 s): the restarted planner is back well before the end
    system = live_system(scenario=SHORT, total_time=20.0)
    assert system.wait_sim_time(2.0, 60.0), system.logs()
    system.kill("planner")
    t_kill = system.observed.last_state().t
    with system.observed.lock:
        last = system.observed.trajectories[-1][1]  # the newest one sent before the kill
    assert system.wait_sim_time(t_kill + 1.5, 30.0), system.logs("sim")
    assert "planner" not in system.alive()
    # the vehicle flies the last valid trajectory (PID tracking error stays small)
    assert _tracking_error(system, last.trajectory, t_kill + 0.2, t_kill + 1.5) < 0.5
    assert "collision" not in system.observed.kinds()
    restarted_ns = time.time_ns()
    system.restart("planner")
    assert system.wait_until(lambda: "planner" in system.alive(), 60.0), system.logs("planner")
    # the new planner takes part: it publishes trajectories (reference, then replans) again
    assert system.wait_until(lambda: any(ns > restarted_ns for ns, _ in system.observed.trajectories), 30.0), \
        system.logs("planner")
    assert not system.ended(), "the flight ended before the planner was back: the test proves nothing"
    # ... after taking the map snapshot from the mapper (one per planner start)
    assert system.wait_until(lambda: system.observed.counters("mapper").get("snapshots_served", 0) >= 2, 10.0), \
        system.observed.counters("mapper")
    _assert_completed(system, _gates())


def _coasting_trajectory(state: msgs.State, horizon_s: float, dt: float = 0.25) -> UniformBSpline:
    """A valid trajectory from the vehicle's state along its velocity, ``horizon_s`` long,
    that ends while still moving: whoever follows it must brake when it runs out."""
    n_ctrl = int(round(horizon_s / dt)) + 5
    t0 = float(state.t)
    times = np.linspace(t0, t0 + (n_ctrl - 5) * dt, 4 * n_ctrl)
    v = np.asarray(state.v, dtype=float)
    speed = float(np.linalg.norm(v))
    v = v if speed > 0.5 else np.array([1.0, 0.0, 0.0])
    points = np.asarray(state.p, dtype=float) + (times - t0)[:, None] * v[None, :]
    return fit_uniform(times, points, t0=t0, dt=dt, n_ctrl=n_ctrl, degree=5)


def _kill_planner_and_coast(system, horizon_s: float = 1.0):
    """Kill the planner 1 s into the flight and hand the sim a short coasting trajectory
    (as the planner's last one) that runs out ``horizon_s`` later; returns it."""
    assert system.wait_sim_time(1.0, 60.0), system.logs()
    system.kill("planner")
    state = system.observed.last_state()
    short = _coasting_trajectory(state, horizon_s=horizon_s)
    with system.observed.lock:
        seq = max(m.seq for _, m in system.observed.trajectories) + 1000
    system.bus.publisher(msgs.TrajectoryMsg, reliable_block=True).send(
        msgs.TrajectoryMsg(t=float(state.t), seq=seq, trajectory=short))
    return short


def test_trajectory_running_out_brakes_and_holds_without_collision(live_system):
    system = live_system(scenario=SHORT)
    short = _kill_planner_and_coast(system)
    assert system.wait_sim_time(short.t_end + 4.0, 30.0), system.logs("sim")
    with system.observed.lock:
        held = [s for s in system.observed.states if s.t >= short.t_end + 3.0]
        events = [e.kind.value for e in system.observed.events]
    assert held, "no states after the trajectory ran out"
    speeds = np.linalg.norm(np.array([s.v for s in held]), axis=1)
    p = np.array([s.p for s in held])
    assert float(np.max(speeds)) < 0.2, f"still moving {speeds.max():.2f} m/s after the trajectory ran out"
    assert float(np.max(np.linalg.norm(p - p[0], axis=1))) < 0.1, "drifting instead of holding"
    assert "collision" not in events and "out_of_bounds" not in events, events


def test_planner_restarted_after_a_hold_resumes_the_mission(live_system):
    system = live_system(scenario=SHORT)
    short = _kill_planner_and_coast(system)
    assert system.wait_sim_time(short.t_end + 2.0, 30.0), system.logs("sim")
    system.restart("planner")
    assert system.wait_until(lambda: "planner" in system.alive(), 60.0), system.logs("planner")
    _assert_completed(system, _gates())


def test_mapper_killed_planner_keeps_tiles_and_restarted_mapper_republishes(live_system):
    system = live_system(scenario=SHORT)
    assert system.wait_sim_time(1.5, 60.0), system.logs()
    assert system.wait_until(lambda: len(system.observed.tiles) > 0, 10.0), system.logs("mapper")
    system.kill("mapper")
    killed_ns = time.time_ns()
    t_kill = system.observed.last_state().t
    assert system.wait_sim_time(t_kill + 1.0, 30.0)
    assert system.group.alive("planner") and system.group.alive("sim")
    system.restart("mapper")
    assert system.wait_until(lambda: "mapper" in system.alive(), 60.0), system.logs("mapper")
    # while the mapper was away the planner kept its tiles: its replans still had a map
    with system.observed.lock:
        during = [pl.status for pl in system.observed.planner_logs if pl.t >= t_kill]
    assert "no_map" not in during and "ok" in during, during
    assert system.wait_until(lambda: any(ns > killed_ns for ns, _ in system.observed.tiles), 30.0), \
        system.logs("mapper")
    _assert_completed(system, _gates())


def test_operator_killed_flight_continues_and_restarted_operator_resumes(live_system):
    system = live_system(scenario=SHORT, total_time=14.0)
    assert system.wait_sim_time(1.0, 60.0), system.logs()
    system.kill("operator")
    killed_ns = time.time_ns()
    t_kill = system.observed.last_state().t
    assert system.wait_sim_time(t_kill + 2.0, 30.0), system.logs("sim")
    assert "collision" not in system.observed.kinds()
    system.restart("operator")
    assert system.wait_until(lambda: "operator" in system.alive(), 60.0), system.logs("operator")
    # resumed: the new operator's pilot clicks again (on the FPV frames it now receives)
    assert system.wait_until(lambda: any(ns > killed_ns for ns, _ in system.observed.clicks) or system.ended(),
                             60.0)
    _assert_completed(system, _gates())
    with system.observed.lock:
        resumed = [c for ns, c in system.observed.clicks if ns > killed_ns]
    assert resumed, "the restarted operator never clicked"


def _children(pid: int) -> list[int]:
    out: list[int] = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            out += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def _service_pid(up_pid: int, service: str) -> int | None:
    for child in _children(up_pid):
        try:
            argv = Path(f"/proc/{child}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"services.cli" in argv and service.encode() in argv:
            return child
    return None


def test_htp_up_restarts_a_crashed_service_up_to_its_limit_and_says_so(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    ns = f"up{free_port() % 10000}"
    log_path = tmp_path / "up.log"
    with open(log_path, "wb") as out:
        up = subprocess.Popen([sys.executable, "-m", "services.cli", "up", "--scenario", str(SCENARIOS_DIR / SHORT),
                               "--pilot", "synthetic", "--router", endpoint, "--ns", ns, "--logs", str(tmp_path / "logs"),
                               "--console-port", "0", "--max-restarts", "1"],
                              stdout=out, stderr=subprocess.STDOUT, cwd=REPO, start_new_session=True)
    bus = None
    try:
        deadline = time.monotonic() + 120.0
        while b"all services alive" not in log_path.read_bytes():
            assert up.poll() is None and time.monotonic() < deadline, log_path.read_text()
            time.sleep(0.2)
        bus = Bus.open(TransportConfig(mode="client", connect=(endpoint,), ns=ns), "observer")
        first = _service_pid(up.pid, "planner")
        assert first is not None
        os.kill(first, signal.SIGKILL)
        deadline = time.monotonic() + 60.0
        while b"restarting (1/1" not in log_path.read_bytes():
            assert time.monotonic() < deadline, log_path.read_text()
            time.sleep(0.2)
        assert not wait_for_services(bus.session, ns, ["planner"], 60.0), log_path.read_text()
        second = _service_pid(up.pid, "planner")
        assert second is not None and second != first
        os.kill(second, signal.SIGKILL)
        deadline = time.monotonic() + 30.0
        while b"giving up" not in log_path.read_bytes():
            assert time.monotonic() < deadline, log_path.read_text()
            time.sleep(0.2)
        time.sleep(1.0)
        assert _service_pid(up.pid, "planner") is None  # the limit holds: no third planner
        text = log_path.read_text()
        assert "planner exited with -9" in text and "restarting (1/1" in text and "giving up" in text
    finally:
        if bus is not None:
            bus.close()
        up.send_signal(signal.SIGINT)
        try:
            up.wait(60)
        except subprocess.TimeoutExpired:
            up.kill()
            up.wait(10)
