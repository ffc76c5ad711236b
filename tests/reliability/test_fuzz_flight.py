"""10,000 malformed messages to every subscriber and queryable while a flight runs
(process deployment): no service dies, every bad query gets a well-formed ``reply_err``,
the flight still passes every gate, and each service counts and reports what it rejected."""
from __future__ import annotations

import re
import time
from pathlib import Path

import pytest
import zenoh

from common.scenario import load_scenario
from deploy import fuzz

SCENARIOS_DIR = Path(__file__).resolve().parents[2] / "services" / "sim" / "scenarios"

pytestmark = [pytest.mark.timeout(300), pytest.mark.slow]

SERVICES = ("mapper", "planner", "operator", "sim")


def _rejections_in_log(text: str) -> int:
    """Sum of the ``bad <label>=<n>`` counts in the newest stats line of a service log."""
    lines = [ln for ln in text.splitlines() if "bad " in ln and ("stats:" in ln or "stopping" in ln)]
    if not lines:
        return 0
    part = lines[-1].split("bad ", 1)[1].split(";")[0]
    return sum(int(n) for n in re.findall(r"=(\d+)", part))


def test_flight_survives_ten_thousand_malformed_messages(live_system):
    scenario = load_scenario(str(SCENARIOS_DIR / "short_course.toml"))
    t_start = time.monotonic()
    system = live_system(scenario="short_course.toml")
    assert system.wait_sim_time(0.2, 60.0), system.logs()
    t_flying = time.monotonic()
    attacker = zenoh.open(_client_config(system.endpoint))
    try:
        # ~1,200 messages per wall second: the whole fuzz run fits inside the flight.
        result = fuzz.run_fuzz(attacker, system.ns, 10_000, seed=7, rate_hz=1200.0, query_every=10)
    finally:
        attacker.close()
    t_fuzzed = time.monotonic()
    print(result.table())
    print(f"startup {t_flying - t_start:.1f} s, fuzzing {t_fuzzed - t_flying:.1f} s, "
          f"sim time at the end of fuzzing {system.observed.last_state().t:.1f} s")
    assert result.total == 10_000
    # every bad query answered with an error, never accepted, never left without a reply
    assert result.ok_replies == 0 and result.unanswered == 0 and result.bad_err_payloads == 0
    assert result.err_replies == result.queries
    assert system.wait_until(system.ended, 120.0), system.logs()
    time.sleep(1.5)  # final metrics
    for name in SERVICES:
        assert system.group.alive(name), f"{name} died:\n{system.logs(name)}"
    kinds = system.observed.kinds()
    assert "collision" not in kinds and "finished" in kinds, kinds
    assert kinds.count("gate_passed") == len(scenario.gates), kinds
    # each service counted what it rejected, and says so: in its status (metrics) ...
    for name in SERVICES:
        rejected = {k: v for k, v in system.observed.counters(name).items() if k.startswith("rejected/")}
        assert sum(rejected.values()) > 0, f"{name} reports no rejections in its metrics"
    # ... and in its log
    system.group.stop(["operator", "planner", "mapper", "sim"])
    for name in SERVICES:
        text = system.group.log_path(name).read_text(errors="replace")
        assert _rejections_in_log(text) > 0, f"{name} reports no rejections:\n{system.logs(name)}"


def _client_config(endpoint: str) -> zenoh.Config:
    import json

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return conf

