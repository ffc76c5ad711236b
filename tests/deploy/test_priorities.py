"""CPU priorities of the process deployment: the simulated world and the simulated person
(sim, synthetic pilot) run below the system under test (deploy/up.py, SIMULATED_NICE)."""
from __future__ import annotations

import os
import time

from common.transport import free_port
from deploy import up


def _specs():
    return up.service_specs(scenario="s.toml", mode="htp", pilot="synthetic", seed=0, total_time=None, rtf=1.0,
                            router_listen=["tcp/127.0.0.1:1"], connect=["tcp/127.0.0.1:1"], ns="t",
                            console_port=0, max_restarts=0)


def test_only_the_sim_runs_below_the_services():
    nice = {s.name: s.nice for s in _specs()}
    assert up.SIMULATED_NICE > 0
    assert nice == {"router": 0, "mapper": 0, "planner": 0, "operator": 0, "sim": up.SIMULATED_NICE}


def test_a_spec_with_nice_starts_its_process_that_much_nicer(tmp_path):
    group = up.ProcessGroup(tmp_path)
    base = os.getpriority(os.PRIO_PROCESS, 0)
    group.start(up.ServiceSpec("router", ["router", "--listen", f"tcp/127.0.0.1:{free_port()}", "--ns", "t"],
                               max_restarts=0, nice=3))
    group.start(up.ServiceSpec("plain", ["router", "--listen", f"tcp/127.0.0.1:{free_port()}", "--ns", "t"],
                               max_restarts=0))
    try:
        time.sleep(0.2)
        assert group.alive("router") and group.alive("plain")
        assert os.getpriority(os.PRIO_PROCESS, group.procs["router"].popen.pid) == min(base + 3, 19)
        assert os.getpriority(os.PRIO_PROCESS, group.procs["plain"].popen.pid) == base
    finally:
        codes = group.stop()
    assert set(codes) == {"router", "plain"}


def test_the_synthetic_pilot_process_runs_below_the_operator():
    from services.operator.node import PILOT_NICE, PilotProcess

    assert PILOT_NICE == up.SIMULATED_NICE
    pilot = PilotProcess("synthetic", seed=0, n_gates=3)
    try:
        base = os.getpriority(os.PRIO_PROCESS, 0)
        want = min(base + PILOT_NICE, 19)
        deadline = time.monotonic() + 10.0      # the child lowers its own priority as it starts
        while os.getpriority(os.PRIO_PROCESS, pilot._proc.pid) != want and time.monotonic() < deadline:
            time.sleep(0.05)
        assert os.getpriority(os.PRIO_PROCESS, pilot._proc.pid) == want
        assert os.getpriority(os.PRIO_PROCESS, 0) == base
    finally:
        pilot.close()
