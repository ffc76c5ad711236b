"""A whole flight over the secured deployment: every process (router, mapper, planner,
operator, sim) runs with its own `htp certs` bundle — mutual TLS, the router's access
control — and the mission still completes with every gate: the policy grants each
service everything it needs and nothing it does not."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from common import messages as msgs
from common.scenario import load_scenario
from common.transport import Bus

SCENARIOS_DIR = Path(__file__).resolve().parents[2] / "services" / "sim" / "scenarios"

pytestmark = [pytest.mark.timeout(300), pytest.mark.slow]


def test_secured_flight_completes_and_a_wrong_identity_cannot_steer(live_system):
    system = live_system(scenario="short_course.toml", secure=True)
    assert system.wait_sim_time(0.5, 60.0), system.logs()
    # the sim's identity tries to inject guidance and a trajectory: denied by the router
    with Bus.open(system.client_config("sim"), "intruder") as intruder:
        time.sleep(0.3)
        g = intruder.publisher(msgs.Guidance)
        tr = intruder.publisher(msgs.TrajectoryMsg)
        with system.observed.lock:
            seq = max(m.seq for _, m in system.observed.trajectories) + 10_000
            base = system.observed.trajectories[-1][1].trajectory
        for i in range(20):
            g.send(msgs.Guidance(t=1.0, seq=10_000 + i, p=np.array([1.0, 1.0, 1.0]), click_seq=0))
            tr.send(msgs.TrajectoryMsg(t=1.0, seq=seq + i, trajectory=base))
        time.sleep(0.5)
    with system.observed.lock:
        assert all(m.seq < seq for _, m in system.observed.trajectories), "a forged trajectory got through"
    assert system.wait_until(system.ended, 120.0), system.logs()
    kinds = system.observed.kinds()
    n_gates = len(load_scenario(str(SCENARIOS_DIR / "short_course.toml")).gates)
    assert "collision" not in kinds and "finished" in kinds, kinds
    assert kinds.count("gate_passed") == n_gates, kinds
    # the services talked: replans were answered through the policy
    with system.observed.lock:
        assert system.observed.planner_logs, "no replan went through the secured deployment"
