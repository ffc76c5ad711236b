"""The paper's comparison on its own course, as flights whose outcome is asserted.

soccer_field_changed at T = 35 s (4.3 m/s) in lockstep, with the optimizer's delay fixed
(4 ms, as ``htp bench paper --opt-delay 4``) so that a flight repeats exactly whatever the
machine's load: the person in the loop (HTP, the synthetic pilot) passes every gate,
including the moved one the planner alone (Non-HG) misses, and its guided replans converge
in fewer iterations (paper VI-E).  The seed is one whose flight was clean in the lockstep
benches of 24 Dec (BENCHMARKS.md, "Flights"); 37 of seeds 0-39 were.
"""
import numpy as np
import pytest

from deploy.lockstep import LockstepConfig, run_lockstep

pytestmark = pytest.mark.timeout(600)

SEED = 0
FIXED = LockstepConfig(opt_delay=0.004)
MOVED_GATE = 8          # gate9, moved 2.5 m since the prior map the reference was built on


@pytest.fixture(scope="module")
def flights():
    return {mode: run_lockstep("soccer_field_changed", mode, "synthetic", total_time=35.0, seed=SEED, config=FIXED)
            for mode in ("htp", "non_hg")}


def test_htp_passes_all_ten_gates_of_the_changed_course_without_collision(flights):
    r = flights["htp"]
    events = [(e["kind"], e["detail"]) for e in r["events"] if e["kind"] != "gate_passed"]
    assert r["finished"] and r["gates_total"] == 10
    assert r["gates_passed"] == 10 and r["collisions"] == 0, events
    assert r["replans_by_reason"].get("guidance", 0) > 10 and r["clicks"] > 10


def test_non_hg_misses_the_moved_gate_that_htp_passes(flights):
    htp, non_hg = flights["htp"], flights["non_hg"]
    assert non_hg["clicks"] == 0 and "guidance" not in non_hg["replans_by_reason"]
    assert MOVED_GATE in non_hg["gates_missed"], non_hg["events"]
    assert MOVED_GATE in htp["gates_passed_list"]
    # the reference the planner alone keeps to runs beside the moved gate: it is missed by metres
    miss = next(e for e in non_hg["events"] if e["kind"] == "gate_missed" and e["gate"] == MOVED_GATE)
    assert "outside the opening" in miss["detail"]


def test_guided_replans_converge_in_fewer_iterations_than_the_planner_alone(flights):
    htp = np.array([x["iterations"] for x in flights["htp"]["replan_log"] if x["status"] != "busy"])
    non_hg = np.array([x["iterations"] for x in flights["non_hg"]["replan_log"] if x["status"] != "busy"])
    assert htp.size > 10 and non_hg.size > 0
    assert np.median(htp) < 0.5 * np.median(non_hg)


def test_the_flight_repeats_exactly_with_the_delay_fixed(flights):
    again = run_lockstep("soccer_field_changed", "htp", "synthetic", total_time=35.0, seed=SEED,
                         config=LockstepConfig(opt_delay=0.004, max_time_s=6.0))
    first = flights["htp"]
    clicks = [c for c in first["click_log"] if c["t"] <= 6.0]
    assert clicks and again["click_log"][:len(clicks)] == clicks
    n = len(again["flown"]["p"])
    np.testing.assert_array_equal(np.array(again["flown"]["p"]), np.array(first["flown"]["p"][:n]))
